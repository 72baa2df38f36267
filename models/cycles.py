"""Drive-cycle segmentation from the voltage, for any periodic drive.

The self-heating estimators (thesis ch. 6, "Influence of self-heating on the
current", Table 1) compare the current cycle by cycle, so a window is cut
into complete drive cycles first. A cycle starts at each rising crossing of
the voltage's mid level (half-way between its robust low and high levels);
hysteresis of ``hysteresis_frac`` of the half-amplitude keeps noise from
making false crossings, and a 3-sample median filter removes isolated
spikes before the thresholds are applied. Crossing times are interpolated to
a fraction of a sample, so the frequency is exact to ~1e-5 over a 0.5 s
window. Works for triangle, sine, square, trapezoid, unipolar or bipolar
drives: any waveform crossing its mid level once upwards per period.

Parameters: ``hysteresis_frac`` (0.1), ``min_vpp_v`` (below it there is no
drive, 1 V).

>>> import numpy as np
>>> fs = 20_000.0
>>> t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 123.0 * t)     # unipolar 0..200 V sine
>>> seg = segment_cycles(v, fs)
>>> seg.n_cycles, round(seg.drive_hz, 3)
(60, 123.0)
>>> segment_cycles(np.full(1000, 50.0), fs).n_cycles     # DC: no drive cycles
0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Cycles:
    """Complete drive cycles of one window.

    ``bounds`` are sample indices; cycle k spans ``[bounds[k], bounds[k+1])``.
    ``crossings_s`` are the interpolated rising mid-level crossings (seconds
    from the window's first sample), one more than there are cycles.
    """

    bounds: np.ndarray        # int64, n_cycles + 1 (empty when no cycle)
    crossings_s: np.ndarray   # float64, same length
    mid_v: float
    half_amp_v: float

    @property
    def n_cycles(self) -> int:
        return max(int(self.bounds.size) - 1, 0)

    @property
    def periods_s(self) -> np.ndarray:
        return np.diff(self.crossings_s)

    @property
    def drive_hz(self) -> float | None:
        if self.n_cycles < 1:
            return None
        return float(self.n_cycles / (self.crossings_s[-1] - self.crossings_s[0]))


_EMPTY = np.zeros(0, dtype=np.int64)
_OFFS = np.arange(4)


def _med3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def _majority(x: np.ndarray) -> np.ndarray:
    """Of a boolean array padded by its end values, whether 2 of each 3 neighbours are set:
    ``median3(v) > t`` is ``majority(v > t)``, so the thresholds need no filtered copy of v."""
    a, b, c = x[:-2], x[1:-1], x[2:]
    return (a & b) | (c & (a | b))


def segment_cycles(voltage_v: np.ndarray, sample_rate_hz: float, hysteresis_frac: float = 0.1,
                   min_vpp_v: float = 1.0) -> Cycles:
    """Cut ``voltage_v`` into complete cycles at its rising mid-level crossings (vectorised)."""
    v = np.asarray(voltage_v, dtype=np.float64)
    # A finite sum means finite samples (an overflow of huge samples falls back to the exact test).
    if v.size < 8 or not (np.isfinite(v.sum()) or np.all(np.isfinite(v))):
        return Cycles(_EMPTY, np.zeros(0), float("nan"), 0.0)
    return _segment(v, sample_rate_hz, hysteresis_frac, min_vpp_v)


def _segment(v: np.ndarray, sample_rate_hz: float, hysteresis_frac: float, min_vpp_v: float) -> Cycles:
    """:func:`segment_cycles` of a float64 array known finite, of at least 8 samples."""
    n = v.size
    # The 3-sample median (isolated spikes cannot cross both thresholds) is never formed
    # whole: the levels take it at a subsample, the thresholds by majority of 3 booleans,
    # the interpolation at the few crossing samples. v padded by its end values keeps the
    # ends (the median of (a, a, b) is a).
    vp = np.empty(n + 2)
    vp[1:-1] = v
    vp[0], vp[-1] = v[0], v[-1]
    st = max(1, n // 4096)                       # levels from a subsample: same answer, 4x cheaper
    sub = _med3(vp[0:n:st], vp[1:n + 1:st], vp[2:n + 2:st])
    k_lo, k_hi = int(0.005 * (sub.size - 1)), int(0.995 * (sub.size - 1))
    part = np.partition(sub, [k_lo, k_hi])
    lo, hi = float(part[k_lo]), float(part[k_hi])
    if hi - lo < min_vpp_v:
        return Cycles(_EMPTY, np.zeros(0), float((hi + lo) / 2), float((hi - lo) / 2))
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    # Thresholds on v itself (no centred copy): median3(v) > t is majority(v > t).
    h = hysteresis_frac * half
    high = _majority(vp > mid + h)
    low = _majority(vp < mid - h)
    # Hysteresis without a loop: among the ends of low runs and the starts of high runs (in
    # sample order), an edge is a high start right after a low end: the last sample beyond a
    # threshold before it was low. The state before the first such sample is unknown.
    ev = np.empty(n, dtype=bool)
    np.greater(high[1:], high[:-1], out=ev[1:])          # starts of high runs
    ev[0] = False
    ev[:-1] |= low[:-1] > low[1:]                        # ends of low runs
    at = np.flatnonzero(ev)
    up = high[at]
    edges = at[1:][up[1:] > up[:-1]]                     # first sample above +h after being low
    if edges.size < 2:
        return Cycles(_EMPTY, np.zeros(0), float(mid), float(half))
    # The last sample at or below mid before each edge, the end of a run at or below mid: one
    # exists (a low sample precedes every edge), and the sample after it is above mid, so
    # x1 > x0 and 0 <= frac < 1.
    neg = _majority(vp <= mid)
    r = np.flatnonzero(neg[:-1] > neg[1:])
    j = r[np.searchsorted(r, edges) - 1]
    w = vp[j[:, None] + _OFFS]                   # the filtered x at j and j + 1
    x01 = _med3(w[:, :2], w[:, 1:3], w[:, 2:]) - mid
    x0, x1 = x01[:, 0], x01[:, 1]
    frac = np.minimum(np.maximum(-x0 / (x1 - x0), 0.0), 1.0)
    cross = (j + frac) / sample_rate_hz
    bounds = j + 1                               # the cycle starts at the first sample above mid
    keep = np.empty(bounds.size, dtype=bool)
    keep[0] = True
    np.greater(bounds[1:] - bounds[:-1], 1, out=keep[1:])
    return Cycles(bounds[keep].astype(np.int64), cross[keep], float(mid), float(half))


def per_cycle_range(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Peak-to-peak of ``x`` in each cycle ``[bounds[k], bounds[k+1])`` (vectorised reduceat).

    >>> per_cycle_range(np.array([0., 2., 1., 5., 3., 4.]), np.array([0, 3, 6]))
    array([2., 2.])
    """
    if bounds.size < 2:
        return np.zeros(0)
    seg = x[bounds[0]:bounds[-1]]
    starts = bounds[:-1] - bounds[0]
    return np.maximum.reduceat(seg, starts) - np.minimum.reduceat(seg, starts)
