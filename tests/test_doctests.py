"""Every module's docstring examples run (estimators and rules carry one each)."""

import doctest
import importlib
import pkgutil

import pytest

import piezowatch

SKIP = {"piezowatch.monitor.cli"}


def modules():
    for info in pkgutil.walk_packages(piezowatch.__path__, "piezowatch."):
        if info.name.split(".")[1] in {"tests", "bench", "deploy"} or info.name in SKIP:
            continue
        yield info.name


@pytest.mark.parametrize("name", sorted(modules()))
def test_doctests(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"
