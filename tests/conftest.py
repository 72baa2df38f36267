"""Shared by the suite: every report.json a test makes is checked against the published schema,
and a small faulty fleet recording for the forensics output tests."""

import json
from pathlib import Path

import pytest


def validate_reports(folder: Path) -> int:
    """Validate every report.json under ``folder`` against docs/report.schema.json; how many."""
    import piezowatch.report as report

    paths = list(Path(folder).rglob("report.json"))
    for path in paths:
        report.validate(json.loads(path.read_bytes()))
    return len(paths)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    """After each passing test with a tmp_path, every report.json it wrote there validates
    against the schema (the contract's same-keys rule included)."""
    outcome = yield
    tmp = getattr(item, "funcargs", {}).get("tmp_path")
    if tmp is not None and outcome.excinfo is None:
        validate_reports(tmp)


@pytest.fixture(scope="session")
def faulty_recording(tmp_path_factory):
    """3 simulated stacks over 20 s at 20 kS/s: a broken wire, a breakdown, a healthy one with
    impacts; (path of the MCAP, its ground truth)."""
    from piezowatch.models.sim.fleet import Fleet

    path = tmp_path_factory.mktemp("rec") / "fleet.mcap"
    fleet = Fleet(3, seed=7, duration_s=20.0, faults=["broken_wire@12", "breakdown@10"], impact_rate_hz=0.0)
    fleet.members[2].sim.impact_rate_hz = 1.0
    truth = fleet.write_mcap(str(path))
    return path, json.loads(Path(truth).read_text())
