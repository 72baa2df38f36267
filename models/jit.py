"""Compiled per-sample kernels: numba's ``njit`` with the project's settings.

Why compiled kernels at all: a window of 10k samples costs numpy 5-10 µs per
elementwise pass and about 25 µs per partition, and a stage written in numpy
makes tens of such passes (temporaries, masks, reductions) where one loop over
the samples does the same work once. The kernels stay pure functions of numpy
arrays, state in and out, as the rest of ``models``.

Settings, and why:

- ``cache=True``: compiled once per machine, into ``__pycache__`` beside the
  source (or ``$NUMBA_CACHE_DIR``, which the systemd unit sets): the first
  compile of all the kernels takes about 45 s on 2 cores (``make setup`` does
  it, :func:`compile_all`), a later process loads them in about a second.
- explicit signatures where the caller's dtypes are fixed: compiled (or loaded)
  when the module is imported, not inside the first window, so a live monitor
  does not stall on its first block and a benchmark does not time a compiler.
- ``error_model="numpy"``: a division by zero gives inf/nan as numpy does,
  not an exception in the middle of a window.
- no ``fastmath``: the reports must not depend on how the compiler
  reassociates a sum, and NaN checks must stay NaN checks.

>>> import numpy as np
>>> @kernel("float64(float64[::1])", cache=False)   # typed at a prompt: no file to cache beside
... def total(x):
...     s = 0.0
...     for v in x:
...         s += v
...     return s
>>> total(np.arange(4.0))
6.0
"""

from __future__ import annotations

import numba


def kernel(signature=None, cache: bool = True):
    """``numba.njit`` with cache, nogil and numpy's error model; ``signature`` compiles eagerly."""
    opts = dict(cache=cache, nogil=True, error_model="numpy")
    return numba.njit(signature, **opts) if signature is not None else numba.njit(**opts)


def compile_all() -> list[str]:
    """Import every pipeline stage's module, so each kernel's signature compiles (or loads
    from the cache) now: ``make setup`` runs it once, so the first demo, test run or
    monitor start does not wait for the compiler. Returns the modules imported."""
    import importlib

    from piezowatch.monitor.pipeline import STAGE_REGISTRY

    modules = sorted({spec.partition(":")[0] for spec in STAGE_REGISTRY.values()})
    for name in modules:
        importlib.import_module(name)
    return modules


if __name__ == "__main__":
    print("kernels ready:", ", ".join(compile_all()))
