"""Checks of the measurement chain itself: a channel stuck, on a rail, not finite, or the
driver held at its current limit.

Every other fault signal reads the current through the sensor; when the sensor lies, the
rules are blind, so these come first (thesis ch. 7: the diagnostics trust the current
measurement). The code is a bit field:

- 1: the current (or displacement) channel reads one value over the whole window (of 16
  samples or more) while the voltage swings. A constant *voltage* is not flagged: a driver holding a DC level
  looks the same.
- 2: a channel sits on a rail: more than ``rail_frac`` of its samples exactly at the
  window's maximum or minimum, in runs of 3 or more. For the current, the capacitor
  model (:mod:`piezowatch.models.current_fit`) must also say the true current lies beyond
  the rail there (the measured one short of the fit by 3 noise sigmas on average): a
  square-wave current with little noise sits on its plateau too, without being clipped.
- 4: non-finite samples (NaN, infinity) in any channel.

``flat_at_limit`` is the fraction of the window the current spends within 3 % of the
driver's current limit, in runs of 3 samples or more: held at the limit, not passing
through it.

>>> t = np.arange(2000) / 20_000.0
>>> i = 0.05 * np.sin(2 * np.pi * 100 * t)
>>> ch = {"voltage": 100 * np.cos(2 * np.pi * 100 * t), "current": i}
>>> sensor_code(ch, True), sensor_code({**ch, "current": np.full(2000, 0.01)}, True)
(0, 1)
>>> bad = i.copy(); bad[7] = np.nan
>>> sensor_code({**ch, "current": bad}, True), round(flat_at_limit(np.clip(i, -0.03, 0.03), None, 0.03), 2)
(4, 0.61)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from piezowatch.models.robust import runs


MIN_SAMPLES = 16


def _in_runs(mask: np.ndarray, min_run: int = 3) -> np.ndarray:
    """``mask`` with its runs shorter than ``min_run`` cleared."""
    starts, ends = runs(mask)
    keep = np.zeros(mask.size + 1, np.int32)
    long = (ends - starts) >= min_run
    np.add.at(keep, starts[long], 1)
    np.add.at(keep, ends[long], -1)
    return np.cumsum(keep[:-1]) > 0


def _rail(x: np.ndarray, frac: float, resid: np.ndarray | None, noise: float) -> bool:
    """More than ``frac`` of ``x`` exactly at its max or min in runs >= 3 (module docstring);
    ``resid`` (measured − fitted, interior samples) confirms the clipping when given."""
    if x.size < MIN_SAMPLES:
        return False
    hi, lo = float(x.max()), float(x.min())
    if hi == lo:
        return False
    for level, sign in ((hi, 1.0), (lo, -1.0)):
        at = x == level
        if int(np.count_nonzero(at)) <= frac * x.size:
            continue                  # the usual case: an extreme is met a few times
        on = _in_runs(at)
        if on.sum() <= frac * x.size:
            continue
        if resid is None or resid.size != x.size - 2:
            return True
        inner = on[1:-1]
        if inner.any() and -sign * float(np.mean(resid[inner])) > 3.0 * noise:
            return True
    return False


def sensor_code(channels: dict[str, np.ndarray], drive_present: bool, fit: Any = None, noise_a: float = 0.0,
                rail_frac: float = 0.01) -> int:
    """The bit code of the module docstring for one window's ``channels``."""
    code = 0
    for name, x in channels.items():
        if x.size and not np.all(np.isfinite(x)):
            code |= 4
    for name in ("current", "displacement"):
        x = channels.get(name)
        if x is None or x.size < MIN_SAMPLES:
            continue                  # a window cut short by a gap is too short to judge
        x = x[np.isfinite(x)]
        if x.size >= MIN_SAMPLES and drive_present and float(x.max()) == float(x.min()):
            code |= 1
        resid = fit.residual if name == "current" and fit is not None and x.size == channels[name].size else None
        if name == "current" and fit is None:
            continue              # no model to tell a clipped current from a flat one
        if _rail(x, rail_frac, resid, noise_a):
            code |= 2
    return code


def flat_at_limit(i: np.ndarray, fit: Any, limit_a: float) -> float:
    """Fraction of the window the current (mains pickup removed when fitted) spends within
    3 % of ``limit_a`` in runs >= 3 (module docstring)."""
    x = i[1:-1] - fit.mains if fit is not None and fit.mains.size == i.size - 2 else i
    if x.size == 0:
        return 0.0
    near = np.abs(np.abs(x) / limit_a - 1.0) <= 0.03
    return float(_in_runs(near).sum()) / x.size
