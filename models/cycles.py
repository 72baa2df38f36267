"""The drive's cycles in a window of voltage samples: where each starts, its period and swing.

A periodic drive crosses its mid level upwards once per cycle. The crossings are found
on the voltage's 3-sample running median (an isolated spike in the measured voltage is
gone, a waveform's edge is kept) with a hysteresis of a tenth of the half swing, so noise
on the voltage does not make extra ones, and placed between samples by linear interpolation, so the period is exact
to a fraction of a sample. A cycle is the span between two consecutive crossings; the
partial cycles at the window's ends are not cycles. Per cycle the voltage swing
(max − min, by ``np.maximum.reduceat``) tells whether the drive was steady.

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> c = find_cycles(100 * np.sin(2 * np.pi * 123.0 * t), fs)
>>> c.n_cycles, round(c.drive_hz, 3), round(c.vpp_v, 1), c.steady
(60, 123.0, 200.0, True)
>>> find_cycles(np.full(1000, 5.0), fs).n_cycles     # no drive, no cycles
0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HYSTERESIS_FRAC = 0.1   # of the half swing


@dataclass(frozen=True)
class Cycles:
    """The complete cycles of one window (all empty when there are fewer than one)."""

    starts: np.ndarray        # sample index where each cycle starts (n_cycles + 1 boundaries)
    crossing_t: np.ndarray    # the same boundaries in fractional samples
    vpp_cycle: np.ndarray     # voltage swing of each cycle
    v_min: float
    v_max: float
    steady: bool              # periods and swings agree within the tolerance
    fs: float                 # sample rate [Hz]

    @property
    def n_cycles(self) -> int:
        return max(self.starts.size - 1, 0)

    @property
    def span(self) -> slice:
        """The samples of the complete cycles."""
        return slice(int(self.starts[0]), int(self.starts[-1])) if self.n_cycles else slice(0, 0)

    @property
    def period_samples(self) -> float | None:
        if self.n_cycles == 0:
            return None
        return float(self.crossing_t[-1] - self.crossing_t[0]) / self.n_cycles

    @property
    def drive_hz(self) -> float | None:
        p = self.period_samples
        return self.fs / p if p else None

    @property
    def vpp_v(self) -> float:
        """The swing: of the cycles whose samples came nearest their peaks (the 90th
        percentile: a peak falls between samples, so most cycles read a little short); the
        window's range when it holds no complete cycle."""
        if not self.vpp_cycle.size:
            return self.v_max - self.v_min
        return float(np.percentile(self.vpp_cycle, 90))


def _rising(v: np.ndarray, mid: float, hyst: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the first sample above ``mid + hyst`` after one below ``mid - hyst``, and the
    interpolated crossing of ``mid`` before each."""
    state = (v > mid + hyst).astype(np.int8) - (v < mid - hyst)
    marked = np.flatnonzero(state)
    if marked.size < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    s = state[marked]
    turn = np.flatnonzero((s[1:] == 1) & (s[:-1] == -1))
    hi, lo = marked[turn + 1], marked[turn]
    # Between the last sample below the band and the first above it, the last sample at or
    # below mid and the one after it bracket the crossing.
    vb = v[lo]
    frac = (mid - vb) / np.maximum(v[hi] - vb, 1e-300)
    return hi, lo + frac * (hi - lo)


def median3(x: np.ndarray) -> np.ndarray:
    """The 3-sample running median, its end samples kept (four vector min/max passes).

    >>> median3(np.array([0.0, 9.0, 1.0, 2.0, 3.0])).tolist()
    [0.0, 1.0, 2.0, 2.0, 3.0]
    """
    if x.size < 3:
        return x
    a, b, c = x[:-2], x[1:-1], x[2:]
    out = x.copy()
    out[1:-1] = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))
    return out


def find_cycles(v: np.ndarray, fs: float, min_vpp_v: float = 1.0, steady_tol: float = 0.01) -> Cycles:
    """The complete cycles of the drive voltage ``v`` (none below ``min_vpp_v`` of swing)."""
    empty = np.zeros(0, np.int64)
    raw, v = v, median3(v)
    v_min, v_max = (float(v.min()), float(v.max())) if v.size else (0.0, 0.0)
    if v_max - v_min < min_vpp_v:
        return Cycles(empty, np.zeros(0), np.zeros(0), v_min, v_max, False, fs)
    mid = 0.5 * (v_max + v_min)
    starts, crossing = _rising(v, mid, HYSTERESIS_FRAC * 0.5 * (v_max - v_min))
    if starts.size < 2:
        return Cycles(empty, np.zeros(0), np.zeros(0), v_min, v_max, False, fs)
    # The swing of the samples themselves (the median trims a sine's sampled peak); a spike
    # moves its own cycle's only, which the median over cycles ignores.
    span, idx = raw[starts[0]:starts[-1]], starts[:-1] - starts[0]
    vpp = np.maximum.reduceat(span, idx) - np.minimum.reduceat(span, idx)
    periods = np.diff(crossing)
    # A drive step inside the window moves one of them; a sample of period jitter does not,
    # nor does the sampling of the peaks: a peak falls between samples, so a cycle's swing is
    # short of the true one by up to about a sample's voltage step.
    step_v = float(np.max(np.abs(np.diff(v[starts[0]:starts[-1]]))))
    steady = bool(np.all(np.abs(periods - np.median(periods)) <= steady_tol * np.median(periods) + 1.0)
                  and np.all(np.abs(vpp - np.median(vpp)) <= steady_tol * np.median(vpp) + 2.0 * step_v))
    return Cycles(starts, crossing, vpp, v_min, v_max, steady, fs)
