"""Impacts: the charge pulses an impact drives through the voltage driver (thesis 7.2).

Under voltage drive the direct piezoelectric effect turns a force ``F(t)`` on the actuator
into a charge ``q ≈ d_eff·F`` through the driver: a current pulse ``d_eff·dF/dt`` on the
drive's current, whose integral peaks at ``d_eff·F_peak`` (docs/physics.md). What the drive
explains is taken away, not as ``C·dV/dt`` (at 20 kS/s the voltage's derivative is ten
times noisier than the current) but from the drive repeating itself:

- **periodic drive** (3 cycles or more in the window, of 8 samples or more): a sample's
  *template* is the median of the current one, two and three periods before (interpolated;
  the mains pickup taken away first; the last window's cycles kept as context), which an
  impact in one of them does not move. A drive change shows as a mismatch of the voltage's
  own template, masked a period around; where the three disagree (a corner between samples)
  the samples are masked;
- **slow drive** (a bender at 1 Hz): a running median of 1 ms block medians smoothed by a
  cubic, their disagreement (a step of the current) added to the threshold; **no drive**:
  the window's median. The voltage's abrupt changes are masked.

The noise σ is 1.4826 × median |residual| per block of 25 ms (or 4 periods), the larger of
it and its neighbours'; samples beyond ``k_sigma`` σ closer than ``merge_s`` are one event.
A drop-out of the current (an intermittent wire) is none, though its edges look like one:
the features stage's spans, and runs where the current vanished while the drive should give
it (an impact adds charge, it cannot stop the current), are masked with ``dropout_guard_s``
either side (the dielectric's relaxation after the reconnect's step lasts milliseconds) and
filled with their template, which would otherwise learn the silence; the
pickup the spoiled capacitor fit removed is refitted. The first three periods after a gap
have no template; samples near a window's end wait for the next window.

Events (``ctx.events``): ``t_ns`` (the first sample over the threshold: the onset),
``peak_t_ns``, ``peak_a`` (signed), ``charge_c`` (the integrated residual's largest excursion
from its level before the onset, peaking between samples by a parabola), ``force_n`` (with
``--params``, the calibrated force network's or the charge / the calibrated ``d_eff``
(:mod:`.force_model`); else charge / the descriptor's ``d_eff_c_per_n``; None without it),
``duration_s``, ``snr`` (peak / σ).
Record keys: ``impacts``, ``impacts_total``, ``impact_noise_a`` (σ, at least half the ADC's
step; None when nothing was searched), ``impact_masked_s`` (time not searched: drop-outs and
their guard, drive changes, the start after a gap; not a waveform corner's few samples).

Config (``[models.impacts]``): ``k_sigma`` (6), ``merge_s`` (0.004), ``min_sigma_a`` (0: a
floor for σ, e.g. the ADC's step), ``mains_hz`` ([50, 60]: the pickup fitted where the
features stage fitted none, or a drop-out spoiled its fit), ``dropout_guard_s`` (0.005).

A 50 N, 1 ms impact on a 1 µF stack driven at 100 Hz, with 0.2 mA of current noise:

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 100 * t)
>>> i = 1e-6 * 100 * 2 * np.pi * 100 * np.cos(2 * np.pi * 100 * t)
>>> i += 2e-4 * np.random.default_rng(0).standard_normal(t.size)
>>> f = np.where((t >= 0.2) & (t < 0.201), 50 * np.sin(np.pi * (t - 0.2) / 0.001), 0.0)
>>> i += 9.5e-8 * np.gradient(f, 1 / fs)                  # direct effect: d_eff·dF/dt
>>> det = ImpactDetector(d_eff_c_per_n=9.5e-8)
>>> events, noise_a, masked_s = det.detect(v, i, fs, t0_ns=0, period_samples=200.0)
>>> len(events), events[0]["t_ns"], round(events[0]["force_n"]), round(noise_a * 1e4, 1)
(1, 200000000, 50, 2.4)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.current_fit import _mains_table, fit_mains
from piezowatch.models.features import WindowFeatures
from piezowatch.models.force_model import EventForce, calibrated_force
from piezowatch.models.robust import dilate, thin
from piezowatch.monitor.stages import Product

DEFAULTS: dict[str, Any] = {"k_sigma": 6.0, "merge_s": 0.004, "min_sigma_a": 0.0, "mains_hz": [50.0, 60.0],
                            "dropout_guard_s": 0.005}
N_BACK = 3                         # drive cycles in the template
MIN_PERIOD, CUBIC_BELOW = 8, 128   # samples a period: too fast for a template; interpolated cubically
REFINE_N = 4096                    # samples aligning the period
RESOLUTION = 2.0 ** -22            # of a channel's peak: 4 ulps of the frames' float32 samples
BLOCK_S = 0.025                    # noise blocks (at least 4 periods)
PRE_S, PAD_S = 0.001, 0.002        # the charge's baseline before an onset, its reach after the end
SLOW_BLOCK_S, SLOW_MEDIAN, SLOW_FIT = 0.001, 7, 7   # the slow baseline's blocks, median and cubic (blocks)
SLOW_MAX_HZ = 10.0                 # its 14 ms follow drives of periods 7 times as long
SILENT_FRAC, SILENT_MIN_S = 0.2, 0.0005   # the current vanished (of its template) this long: a drop-out
MIN_SAMPLES, MAX_FILLS = 32, 8            # the shortest window searched; rounds of drop-out filling


@dataclass(frozen=True)
class Impacts(Product):
    impacts: float
    impacts_total: float
    impact_noise_a: float | None
    impact_masked_s: float


def widen(x: np.ndarray) -> np.ndarray:
    """Each value the largest of it and its two neighbours'."""
    out = x.copy()
    np.maximum(out[1:], x[:-1], out=out[1:])
    np.maximum(out[:-1], x[1:], out=out[:-1])
    return out


def median_of(x: np.ndarray, max_n: int = 1024) -> float:
    """The upper median of about ``max_n`` of ``x`` evenly (0 for none): a level's scale."""
    if x.size == 0:
        return 0.0
    sub = thin(x, max_n)
    return float(np.partition(sub, sub.size // 2)[sub.size // 2])


def adc_step(x: np.ndarray, last: float | None) -> float | None:
    """The smallest gap between distinct values of a subsample of ``x`` and ``last`` (the
    last windows'): a quantised channel's step, from above (about nothing for one that is
    not quantised); None before there are two values."""
    u = np.unique(thin(x, 512))
    gap = float(np.min(np.diff(u))) if u.size > 1 else None
    return gap if last is None else (last if gap is None else min(gap, last))


def _peak(x: np.ndarray) -> float:
    x = thin(x, 2048)                  # about the largest |x|: a floor's scale
    return max(float(x.max()), -float(x.min())) if x.size else 0.0


def _shifted(x: np.ndarray, shift: float, start: int, step: int, cubic: bool) -> np.ndarray:
    """x at ``j - shift`` for j = start, start + step, ...: by linear interpolation, or by
    cubic (Lagrange, four samples) for a fast drive, whose curvature the linear one leaks
    (0.6 V of a 700 Hz sine of 200 Vpp at 20 kS/s)."""
    q = int(round(shift))
    if abs(shift - q) < 2e-5 * shift:  # a whole number of samples, near enough: the error is
        return x[start - q:x.size - q:step]   # 1e-4 of a sine's amplitude (k periods of it)
    q = math.floor(shift)
    hi, lo = x[start - q:x.size - q:step], x[start - q - 1:x.size - q - 1:step]
    if not cubic:
        return hi - x.dtype.type(shift - q) * (hi - lo)
    g = 1.0 + q - shift                # the position past ``lo``
    w0, w1 = -g * (g - 1) * (g - 2) / 6, (g + 1) * (g - 1) * (g - 2) / 2
    w2, w3 = -(g + 1) * g * (g - 2) / 2, (g + 1) * g * (g - 1) / 6
    return w0 * x[start - q - 2:x.size - q - 2:step] + w1 * lo + w2 * hi + w3 * x[start - q + 1:x.size - q + 1:step]


def cycle_template(x: np.ndarray, period: float, start: int, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The median of ``x`` one, two and three periods before each sample from ``start`` on
    (every ``step``-th; three periods and two samples before it), and the three's range."""
    a, b, c = (_shifted(x, k * period, start, step, period < CUBIC_BELOW) for k in range(1, N_BACK + 1))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    spread = np.maximum(hi, c)
    np.minimum(hi, c, out=hi)
    np.maximum(lo, hi, out=hi)         # median of three: max(min(a, b), min(max(a, b), c))
    np.minimum(lo, c, out=lo)
    np.subtract(spread, lo, out=spread)
    return hi, spread


def refine_period(v: np.ndarray, period: float, start: int) -> float:
    """``period`` corrected by the shift that aligns the voltage with itself a period before:
    the median over the steep of ``REFINE_N`` samples from ``start`` of −(v(t) − v(t − P)) / v′.
    A fixed level's crossings drift while the amplitude moves (0.07 samples a period on a
    triangle slewing 33 V/s), the alignment does not. Kept within a sample."""
    end = min(v.size - 1, start + REFINE_N)
    e = v[start:end] - _shifted(v[:end], period, start, 1, period < CUBIC_BELOW)
    slope = 0.5 * (v[start + 1:end + 1] - v[start - 1:end - 1])
    steep = np.abs(slope) > 0.5 * float(np.max(np.abs(slope), initial=0.0))
    if np.count_nonzero(steep) < 16:
        return period
    delta = -median_of(e[steep] / slope[steep], REFINE_N)
    return period + delta if abs(delta) < 1.0 else period


_SG_WEIGHTS = np.linalg.pinv(np.vander(np.arange(SLOW_FIT) - SLOW_FIT // 2, 4, increasing=True))[0]


def slow_baseline(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """A robust local baseline of ``x`` and its uncertainty (NaN within reach of the ends):
    the running median of block medians smoothed by a local cubic; uncertain by the step a
    block either side (the median's second difference) and twice the two's disagreement (a
    step of the current, which the median keeps and the cubic smears; an impact moves neither)."""
    b = _slow_block(fs)
    nb = x.size // b
    base, unc = np.full(x.size, np.nan), np.full(x.size, np.nan)
    if nb < SLOW_MEDIAN + SLOW_FIT:
        return base, unc
    blocks = x[:nb * b].reshape(nb, b)
    if b <= 3:                         # a partition costs 0.3 µs a row: medians of 1-3 by hand
        lo, hi = np.minimum(blocks[:, 0], blocks[:, -1]), np.maximum(blocks[:, 0], blocks[:, -1])
        med = np.maximum(lo, np.minimum(hi, blocks[:, 1])) if b == 3 else 0.5 * (lo + hi)
    else:
        med = np.partition(blocks, b // 2, axis=1)[:, b // 2]
    h, m = SLOW_FIT // 2, SLOW_MEDIAN // 2
    runmed = np.partition(np.lib.stride_tricks.sliding_window_view(med, SLOW_MEDIAN), m, axis=1)[:, m]
    smooth = np.convolve(runmed, _SG_WEIGHTS[::-1], "valid")
    dis = np.maximum(2.0 * np.abs(smooth - runmed[h:-h]), np.abs(np.diff(runmed, 2))[h - 1:runmed.size - h - 1])
    c0 = (m + h) * b + 0.5 * (b - 1)   # the centre of smooth[0]'s block
    lo, hi = int(math.ceil(c0)), int(math.floor(c0 + (smooth.size - 1) * b)) + 1
    base[lo:hi], unc[lo:hi] = _between(smooth, b, lo - c0, hi - lo), _between(widen(dis), b, lo - c0, hi - lo)
    return base, unc


def _between(y: np.ndarray, b: int, offset: float, n: int) -> np.ndarray:
    """``y`` (a value every ``b`` samples) interpolated at ``n`` samples from ``offset``."""
    out = (y[:-1, None] + np.diff(y)[:, None] * ((offset + np.arange(b)) / b)[None, :]).ravel()
    return np.concatenate((out, y[-1:]))[:n] if out.size < n else out[:n]


def _slow_block(fs: float) -> int:
    b = max(1, int(round(SLOW_BLOCK_S * fs)))
    return b | 1 if b > 3 else b       # odd beyond 3: one partition a row gives the median


def _slow_reach(fs: float) -> int:
    return (SLOW_MEDIAN // 2 + SLOW_FIT // 2 + 1) * _slow_block(fs)


def kinks(v: np.ndarray) -> np.ndarray:
    """Samples where the voltage's slope changes abruptly (a step, a fast edge's corner): its
    second difference beyond a quarter of the largest step over two samples and 8 σ of noise."""
    d2 = np.abs(v[2:] - 2.0 * v[1:-1] + v[:-2])
    out = np.zeros(v.size, bool)
    if d2.size:                        # |d2| of white noise is zero-centred: 1.4826 median is σ
        out[1:-1] = d2 > max(0.25 * float(np.max(np.abs(v[2:] - v[:-2]))), 8.0 * 1.4826 * median_of(d2))
    return out


def block_sigma(a: np.ndarray, mask: np.ndarray, block: int) -> tuple[np.ndarray, float | None]:
    """Robust σ (1.4826 × median) of ``a`` = |residual| per block of samples, ``mask``ed ones
    left out, each the larger of it and its neighbours'; and the median of the blocks' own
    (None when no block has a quarter of its samples left)."""
    nb = -(-a.size // block)
    buf = np.empty(nb * block, a.dtype)
    buf[:a.size] = a
    # Masked samples (and the padding) alternate 0 and +inf: as many below any median as
    # above, so each block's median is that of its kept samples, from one partition.
    alt = _alternating(buf.size, a.dtype)
    np.copyto(buf[:a.size], alt[:a.size], where=mask)
    buf[a.size:] = alt[a.size:]
    rows = buf.reshape(nb, block)
    rows.partition(block // 2, axis=1)
    sig = 1.4826 * rows[:, block // 2].astype(np.float64)
    kept = np.full(nb, block) - np.add.reduceat(mask.view(np.int8), np.arange(0, a.size, block), dtype=np.int64)
    kept[-1] -= nb * block - a.size
    ok = kept >= block // 4
    if not ok.any():
        return np.full(nb, np.inf), None
    sig[~ok] = window = median_of(sig[ok])
    return widen(sig), window


@functools.lru_cache(maxsize=16)
def _alternating(n: int, dtype) -> np.ndarray:
    alt = np.zeros(n, dtype)
    alt[1::2] = np.inf
    alt.setflags(write=False)
    return alt


def pickup_left(x: np.ndarray, period: float, start: int, n0: int, fs: float, mains_hz,
                keep: np.ndarray) -> np.ndarray | None:
    """The mains pickup left in the span ``x`` over its samples from ``n0`` on (a window's
    own): least squares on the residual against the mean of the three periods before (linear
    in the pickup, shifted by a known phase each period), at every 4th sample from ``start``
    where ``keep``. None without a frequency to fit (one periodic with the drive's the template's)."""
    j = np.arange(start, x.size, 4)
    j = j[keep[j - start]]
    cols, rows = [], []
    for hz in mains_hz:
        w = 2 * np.pi * hz / fs
        mc = sum(math.cos(k * period * w) for k in range(1, N_BACK + 1)) / N_BACK
        ms = sum(math.sin(k * period * w) for k in range(1, N_BACK + 1)) / N_BACK
        if not 0 < hz < fs / 2 or math.hypot(1.0 - mc, ms) < 0.2:
            continue
        table = _mains_table(x.size - n0, fs, float(hz))
        c, sn = table[0][j - n0], table[1][j - n0]
        cols += [c - (c * mc + sn * ms), sn - (sn * mc - c * ms)]   # cos, sin less their mean shifted
        rows += [table[0], table[1]]
    if not cols or j.size < 4 * len(cols):
        return None
    lin = x[j] - sum(_shifted(x, k * period, start, 4, period < CUBIC_BELOW)[(j - start) // 4]
                     for k in range(1, N_BACK + 1)) / N_BACK
    coef, *_ = np.linalg.lstsq(np.vstack(cols).T, lin, rcond=None)
    return coef @ np.vstack(rows)


def group(cand: np.ndarray, gap: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last of each run of ``cand`` (ascending) whose steps are <= ``gap``."""
    split = np.flatnonzero(np.diff(cand) > gap)
    return cand[np.concatenate(([0], split + 1))], cand[np.concatenate((split, [cand.size - 1]))]


def charge_of(r: np.ndarray, first: int, last: int, fs: float) -> float:
    """The largest excursion of the integrated residual over ``first..last`` and ``PAD_S``
    after, from its mean over the ``PRE_S`` before [C]; the force peaks between samples: the
    peak from a parabola through the three around it."""
    s0, s1 = max(0, first - max(1, int(round(PRE_S * fs)))), min(r.size, last + max(1, int(round(PAD_S * fs))) + 1)
    q = np.cumsum(r[s0:s1], dtype=np.float64) / fs
    dq = np.abs(q[first - s0:] - (float(np.mean(q[:first - s0])) if first > s0 else 0.0))
    k = int(np.argmax(dq))
    peak = float(dq[k])
    if 0 < k < dq.size - 1:
        y0, y2 = float(dq[k - 1]), float(dq[k + 1])
        if y0 - 2.0 * peak + y2 < 0:
            peak -= (y2 - y0) ** 2 / (8.0 * (y0 - 2.0 * peak + y2))
    return peak


@dataclass
class _Span:
    """A window after the last one's context (samples [0, nc)); ``i``: the current less its
    pickup; ``lo``: the first sample not searched yet; ``t0_ns``: the time of sample nc."""

    v: np.ndarray
    i: np.ndarray
    nc: int
    lo: int
    t0_ns: int
    fs: float

    def t_ns(self, j: int) -> int:
        return self.t0_ns + int(round((j - self.nc) * 1e9 / self.fs))


class ImpactDetector:
    """Impacts in a stream of windows of voltage and current (module docstring).

    Parameters
    ----------
    k_sigma : float
        Threshold, in robust noise σ of the residual (6).
    merge_s : float
        Samples over the threshold closer than this [s] are one event (0.004).
    min_sigma_a : float
        Floor of σ [A] (0; half the current's ADC step, found, is one already).
    mains_hz : sequence of float
        Pickup frequencies fitted where the caller gives no pickup ([50, 60]).
    dropout_guard_s : float
        Masked either side of a current drop-out [s] (0.002).
    d_eff_c_per_n : float or None
        Direct-effect charge per newton [C/N]: an event's force is its charge over it.

    State between windows (:meth:`to_dict`, :meth:`load`): the last window's last samples
    (the context; the last of them not searched yet), the drop-outs that can still reach
    samples to search, the last event's end, the count, the channels' ADC steps.
    """

    _STATE = ("count", "last_end_ns", "dropouts_ns", "open_level", "tail_end_ns", "tail_fs", "tail_unreported",
              "period", "period_given", "idle", "step_i", "step_v")

    def __init__(self, k_sigma: float = 6.0, merge_s: float = 0.004, min_sigma_a: float = 0.0,
                 mains_hz=(50.0, 60.0), dropout_guard_s: float = 0.005, d_eff_c_per_n: float | None = None):
        self.k_sigma, self.merge_s, self.min_sigma_a = float(k_sigma), float(merge_s), float(min_sigma_a)
        self.mains_hz, self.dropout_guard_s = tuple(mains_hz), float(dropout_guard_s)
        self.d_eff_c_per_n = d_eff_c_per_n
        self.count, self.last_end_ns = 0, None
        self.dropouts_ns: list[list[int]] = []
        self.open_level: float | None = None    # the last drop-out's, while it lasts
        self.step_i = self.step_v = None        # the channels' ADC steps (adc_step)
        self.reset()

    def reset(self) -> None:
        """Forget the context: the next window starts afresh (a gap in the data)."""
        self.tail_v, self.tail_i, self.tail_unreported = np.zeros(0, np.float32), np.zeros(0, np.float32), 0
        self.tail_end_ns: int | None = None
        self.tail_fs: float | None = None
        self.period: float | None = None
        self.period_given: float | None = None
        self.idle = False

    def detect(self, v: np.ndarray, i: np.ndarray, fs: float, t0_ns: int = 0, period_samples: float | None = None,
               mains: np.ndarray | None = None, dropouts=((), ()), v_noise_v: float | None = None,
               idle: bool = False, last: bool = False) -> tuple[list[dict[str, Any]], float | None, float]:
        """The events of one window, its noise σ [A] and the time not searched [s]. ``period_samples``:
        the drive's period (the template), None for the slow baseline (``idle``, no drive: the
        median); ``mains``: the window's pickup [A] (None: fitted here); ``dropouts``: its
        drop-outs as (starts, ends) sample indices; ``v_noise_v``: the voltage's noise σ; ``last``:
        no window follows (the end of the data, a gap), its last samples are searched now."""
        if v.size < MIN_SAMPLES:
            self.reset()
            return [], None, v.size / fs
        sp = self._span(np.asarray(v, np.float64), np.asarray(i, np.float64), fs, t0_ns, mains)
        # σ's floor: the residual of quantised samples is lumpy at their step (half of it),
        # a noise-free current's is its float32 rounding.
        self.step_i, self.step_v = adc_step(i, self.step_i), adc_step(v, self.step_v)
        floor = max(self.min_sigma_a, 0.5 * (self.step_i or 0.0), RESOLUTION * _peak(sp.i), 1e-300)
        if self.open_level is not None and self.dropouts_ns:    # a drop-out still silent at the last end
            self.dropouts_ns[-1][1] = sp.t_ns(self._comes_back(sp, sp.nc, self.open_level))
        # The features stage's drop-outs (the part in the next window of one at the edge shows
        # there as silent: ``_silent``).
        runs = [(sp.nc + int(a), sp.nc + int(b)) for a, b in zip(*dropouts)]
        self.dropouts_ns += [[sp.t_ns(a), sp.t_ns(b)] for a, b in runs]
        m, gap = sp.v.size, max(1, int(round(self.merge_s * fs)))
        if period_samples is not None:
            period_samples = self._refined(sp, period_samples)
            start, reach = int(math.ceil(N_BACK * period_samples)) + 2, 0
        else:
            reach = _slow_reach(fs)
            start = 0 if idle and self.idle else reach
        # Idle after a drive, the window holds the drive current's end: the slow baseline's.
        idle, self.idle = idle and self.idle, idle
        hold = 0 if last else max(gap + max(1, int(round(PAD_S * fs))), reach)
        s = min(max(start, sp.lo), m)
        hi = max(m - hold, s)
        events, noise, masked = [], None, s - sp.lo
        if hi > s:
            r, a, mask, unsearched, unc = self._residual(sp, s, period_samples, v_noise_v, gap, runs, idle)
            self._mask_dropouts(sp, (mask, unsearched), s, reach)
            events, noise = self._search(sp, s, hi, r, a, mask, unc, gap, period_samples, floor)
            masked += int(np.count_nonzero(unsearched[:hi - s]))
        self._keep(sp, max(hi, s), hold, period_samples)
        return events, noise, masked / fs

    def _refined(self, sp: _Span, period: float) -> float:
        """The period aligned (:func:`refine_period`); the last window's while the crossings
        give the same (to 0.005 samples: their jitter is 0.001 over a window of 50 cycles)."""
        given, self.period_given = self.period_given, period
        if sp.nc and self.period is not None and given is not None and abs(period - given) < 0.005:
            return self.period
        return refine_period(sp.v, period, min(max(sp.lo, int(period) + 3), sp.v.size - 1))

    def _span(self, v, i, fs, t0_ns, mains) -> _Span:
        # In float32, the frames' samples' type: it holds them exactly, the pickup removed to
        # 6e-8 of the current's peak (below RESOLUTION), and halves every pass's bytes.
        v = v.astype(np.float32)
        ic = (i - (mains if mains is not None else fit_mains(i, fs, self.mains_hz))).astype(np.float32)
        end = self.tail_end_ns
        if end is None or self.tail_fs != fs or abs(end - t0_ns) > 0.5e9 / fs or not self.tail_v.size:
            return _Span(v, ic, 0, 0, t0_ns, fs)
        nc = self.tail_v.size
        return _Span(np.concatenate((self.tail_v, v)), np.concatenate((self.tail_i, ic)), nc,
                     nc - self.tail_unreported, t0_ns, fs)

    def _residual(self, sp: _Span, s: int, period: float | None, v_noise: float | None, gap: int,
                  runs: list[tuple[int, int]], idle: bool):
        """(r, |r|, mask, its not-searched part, the baseline's uncertainty) from sample ``s`` on.
        Under a periodic drive each drop-out is filled with its template, which would hold the
        wire's silence two periods (and hide a drop-out following), and the residual redone."""
        if period is None:
            r, mask, unsearched, unc = self._slow(sp, s, idle)
            a = np.abs(r)
            self._silent(sp, s, r, a, mask, gap, False)
            return r, a, mask, unsearched, unc
        found, corrected = list(runs), False
        for rounds in range(MAX_FILLS + 2):
            for first, end in runs:
                self._fill(sp, first, end, period)
            r, mask, unsearched = self._template(sp, s, period, v_noise)
            a = np.abs(r)
            runs = self._silent(sp, s, r, a, mask, gap, True) if rounds < MAX_FILLS else []
            found += runs
            if not runs and found and not corrected:
                corrected = True
                if self._correct_pickup(sp, s, period, a, mask, found):
                    runs = sorted(found)          # filled again from the corrected current
            if not runs:
                break
        return r, a, mask, unsearched, None

    def _correct_pickup(self, sp: _Span, s: int, period: float, a: np.ndarray, mask: np.ndarray,
                        found: list[tuple[int, int]]) -> bool:
        """Take the pickup left from the window's current (True if any was fitted): a drop-out
        spoils the window's capacitor fit, and its pickup (ten times the true one, measured)."""
        n0 = max(s, sp.nc + int(math.ceil(N_BACK * period)) + 2)
        if n0 >= sp.i.size:
            return False
        keep = ~mask & (a < 4.0 * 1.4826 * median_of(a))
        for first, end in found:                  # filled from the context, which had no such error
            keep[max(first - s, 0):max(end + N_BACK * int(period) + 3 - s, 0)] = False
        wave = pickup_left(sp.i, period, n0, sp.nc, sp.fs, self.mains_hz, keep[n0 - s:])
        if wave is not None:
            sp.i[sp.nc:] -= wave
        return wave is not None

    def _fill(self, sp: _Span, first: int, end: int, period: float) -> None:
        step = max(1, int(period) - 1)
        for c in range(max(first, int(math.ceil(N_BACK * period)) + 2), min(end, sp.i.size), step):
            stop = min(c + step, end, sp.i.size)       # [first, end) by its template, a period at a time
            sp.i[c:stop] = cycle_template(sp.i[:stop], period, c)[0]

    def _template(self, sp: _Span, s: int, period: float, v_noise: float | None):
        """Residual, mask and the drive changes' part of it from sample ``s`` on, against the
        cycle template; ``v_noise``: the voltage's noise σ (None: from its mismatch's median)."""
        # The voltage's own template (16 samples a period or more): a mismatch beyond 6 σ of
        # its noise (a median of three adds 0.45 of its variance) on two samples running is
        # a drive change; on one, the interpolation at a waveform corner.
        step = max(1, min(8, int(period) // 16))
        rv = np.abs(sp.v[s::step] - cycle_template(sp.v, period, s, step=step)[0])
        scale = max(1.2 * v_noise if v_noise is not None else 1.4826 * median_of(rv), 0.5 * (self.step_v or 0.0))
        over = rv > 6.0 * scale + RESOLUTION * _peak(sp.v)
        pair = np.flatnonzero(over[:-1] & over[1:]) if over.any() else over[:0]
        tmpl, spread = cycle_template(sp.i, period, s)
        r = sp.i[s:] - tmpl
        change = np.zeros(r.size, bool)
        if pair.size:
            change[pair * step] = change[(pair + 1) * step] = True
            change = dilate(change, int(math.ceil(period)) + step)
        # Where the three cycles disagree (a current jump between samples) the median is no
        # template: beyond 2.5 times their typical range away from drive changes (4 σ of
        # white noise; at a corner the median is off by about the range).
        level = 2.5 * median_of(spread[~change] if pair.size else spread)
        mask = spread > level + RESOLUTION * _peak(tmpl)
        for _ in range(2 if period < CUBIC_BELOW else 1):   # a jump rings two samples through the cubic
            mask[1:] |= mask[:-1]
            mask[:-1] |= mask[1:]
        return r, mask | change, change

    def _slow(self, sp: _Span, s: int, idle: bool):
        """Residual, mask, its not-searched part and the baseline's uncertainty from ``s`` on,
        against the slow baseline (idle: the median); the voltage's abrupt changes masked as
        far as the baseline reaches."""
        change = dilate(kinks(sp.v), _slow_reach(sp.fs))[s:]
        if idle:
            return sp.i[s:] - np.float32(median_of(sp.i[s:])), change.copy(), change, None
        base, unc = slow_baseline(sp.i, sp.fs)
        r, unc = sp.i[s:] - base[s:], unc[s:]
        mask = np.isnan(r)
        r[mask], unc[mask] = 0.0, 0.0
        return r, mask | change, change, unc

    def _mask_dropouts(self, sp: _Span, masks, s: int, reach: int) -> None:
        """Mask each drop-out with its guard (and ``reach``, the slow baseline's), from ``s`` on."""
        guard, to_j = int(math.ceil(self.dropout_guard_s * sp.fs)) + reach, sp.fs / 1e9
        for a_ns, b_ns in self.dropouts_ns:
            j0 = sp.nc + int(math.floor((a_ns - sp.t0_ns) * to_j)) - guard - s
            j1 = sp.nc + int(math.ceil((b_ns - sp.t0_ns) * to_j)) + guard - s
            for mask in masks:
                if j1 > 0 and j0 < mask.size:
                    mask[max(j0, 0):j1] = True

    def _search(self, sp: _Span, s: int, hi: int, r: np.ndarray, a: np.ndarray, mask: np.ndarray,
                unc: np.ndarray | None, gap: int, period: float | None, floor: float
                ) -> tuple[list[dict[str, Any]], float | None]:
        """The events with an onset in [s, hi) and the noise σ (``a``: |r|); ``unc``: the
        baseline's uncertainty, added to the threshold (beyond 3 σ, a step: out of the noise)."""
        block = min(max(int(BLOCK_S * sp.fs), int(4 * (period or 0)), 64), a.size)
        quiet = mask if unc is None else mask | (unc > 3.0 * 1.4826 * median_of(a))
        sig, noise = block_sigma(a, quiet, block)
        if noise is None:
            return [], None
        sig = np.maximum(sig, floor)
        thr = np.repeat(self.k_sigma * sig, block)[:a.size]
        cand = np.flatnonzero(a > (thr if unc is None else thr + unc))
        cand = cand[~mask[cand]]
        events = []
        for first, last in zip(*group(cand, gap)) if cand.size else ():
            if first >= hi - s:
                break                          # waits for the next window's samples
            seg = cand[np.searchsorted(cand, first):np.searchsorted(cand, last, "right")]
            ev = self._event(sp, s, r, mask, seg, float(sig[seg[0] // block]), period)
            if ev is not None:
                events.append(ev)
        return events, max(noise, floor)

    def _silent(self, sp: _Span, s: int, r: np.ndarray, a: np.ndarray, mask: np.ndarray,
                gap: int, periodic: bool) -> list[tuple[int, int]]:
        """The drop-outs from ``s`` on (span indices), remembered: runs of samples beyond
        ``k_sigma`` σ (of the residual's median) where the current is under ``SILENT_FRAC`` of
        what the drive should give, ``SILENT_MIN_S`` or more (an impact's pulse may cross zero
        against the drive current a sample or two). Before the noise blocks, which they swamp."""
        over = np.flatnonzero(a > self.k_sigma * 1.4826 * median_of(a))
        if over.size < 3:
            return []
        over = over[~mask[over]]
        current = sp.i[s + over]
        expected = np.abs(current - r[over])
        quiet = np.abs(current) < SILENT_FRAC * expected
        silent, found = over[quiet], []
        for first, last in zip(*group(silent, gap)) if silent.size >= 3 else ():
            inside = (silent >= first) & (silent <= last)
            if np.count_nonzero(inside) >= max(3, SILENT_MIN_S * sp.fs):
                # Two periods in, the template is silent too: the drop-out ends where the current
                # comes back. (The slow baseline follows one within its reach: its ends are all.)
                level = SILENT_FRAC * median_of(expected[quiet][inside])
                end = self._comes_back(sp, s + int(last) + 1, level) if periodic else s + int(last) + 1
                self.dropouts_ns.append([sp.t_ns(s + int(first)), sp.t_ns(end)])
                found.append((s + int(first), end))
        return found

    def _comes_back(self, sp: _Span, j: int, level: float) -> int:
        """The first sample from ``j`` with |current| >= ``level``; else the span's end (open)."""
        back = np.flatnonzero(np.abs(sp.i[j:]) >= level)
        self.open_level = None if back.size else level
        return j + int(back[0]) if back.size else sp.i.size

    def _event(self, sp: _Span, s: int, r: np.ndarray, mask: np.ndarray, seg: np.ndarray, sigma: float,
               period: float | None) -> dict[str, Any] | None:
        """The group ``seg`` (over the threshold, from ``s``) as an event; None if it continues one."""
        first, last = int(seg[0]), int(seg[-1])
        t_on, t_end = sp.t_ns(s + first), sp.t_ns(s + last)
        if self.last_end_ns is not None and t_on - self.last_end_ns <= self.merge_s * 1e9:
            self.last_end_ns = max(self.last_end_ns, t_end)
            return None
        k = int(seg[np.argmax(np.abs(r[seg]))])
        lo, hi = max(0, first - int(round(PRE_S * sp.fs)) - 1), min(r.size, last + int(round(PAD_S * sp.fs)) + 2)
        piece, bad = r[lo:hi], mask[lo:hi].copy()
        if period is not None and bad.any():
            # A waveform corner repeats every cycle; the disagreement an impact longer than a
            # period makes in its own template does not, and there the median holds.
            back = np.arange(lo, hi) - int(round(period))
            bad &= np.where(back >= 0, mask[np.maximum(back, 0)], True)
        if bad.any():                          # bridged linearly
            idx = np.arange(piece.size)
            piece = piece.copy()
            piece[bad] = np.interp(idx[bad], idx[~bad], piece[~bad]) if (~bad).any() else 0.0
        charge = charge_of(piece, first - lo, last - lo, sp.fs)
        self.last_end_ns, self.count = t_end, self.count + 1
        return {"kind": "impact", "t_ns": t_on, "peak_t_ns": sp.t_ns(s + k), "peak_a": float(r[k]),
                "charge_c": charge, "force_n": charge / self.d_eff_c_per_n if self.d_eff_c_per_n else None,
                "duration_s": (last - first + 1) / sp.fs, "snr": float(abs(r[k]) / sigma)}

    def _keep(self, sp: _Span, next_lo: int, hold: int, period: float | None) -> None:
        m, fs = sp.v.size, sp.fs                       # the last samples: the next window's context
        need = max(int(math.ceil(N_BACK * period)) + 2 if period else 0, _slow_reach(fs))
        keep = min(m, need + hold)
        self.tail_v, self.tail_i = sp.v[m - keep:].copy(), sp.i[m - keep:].copy()
        self.tail_unreported = min(m - next_lo, keep)
        self.tail_end_ns, self.tail_fs, self.period = sp.t_ns(m), fs, period
        horizon = sp.t_ns(m - keep) - int(round((need + self.dropout_guard_s * fs) * 1e9 / fs))
        self.dropouts_ns = [d for d in self.dropouts_ns if d[1] >= horizon]

    def to_dict(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in self._STATE}, "tail_v": self.tail_v.tolist(),
                "tail_i": self.tail_i.tolist()}

    def load(self, d: dict[str, Any]) -> None:
        for k in self._STATE:
            setattr(self, k, d.get(k, getattr(self, k)))
        # (A checkpoint of the old detector keeps the context less its pickup as tail_i_clean.)
        self.tail_v, self.tail_i = (np.asarray(x, np.float32) for x in (d.get("tail_v", []),
                                                                       d.get("tail_i_clean") or d.get("tail_i", [])))
        if self.tail_v.size != self.tail_i.size:
            self.reset()


def drive_period(feat: WindowFeatures, n: int, fs: float, carried: float | None) -> tuple[str, float | None]:
    """How to explain a window's drive current: ("template", period [samples]), ("slow",
    None), ("idle", None) (no drive) or ("skip", None) (a drive too fast, or of unknown
    speed, for either)."""
    cyc = feat.cycles
    if not feat.drive_present:
        return "idle", None
    if cyc is not None and cyc.n_cycles >= N_BACK:
        # A steady drive's from its first and last crossings; else their median, one side of a change.
        period = cyc.period_samples if cyc.steady else float(np.median(np.diff(cyc.crossing_t)))
        return ("template", period) if period >= MIN_PERIOD else ("skip", None)
    hz = cyc.drive_hz if cyc is not None else None
    if (hz is not None and hz <= SLOW_MAX_HZ) or (hz is None and n / fs >= 2.0 / SLOW_MAX_HZ):
        return "slow", None
    # A window too short for 3 cycles: the last one's period (a change shows in the voltage's).
    return ("template", carried) if carried is not None else ("skip", None)


class ImpactStage:
    """Pipeline stage ``impacts``: :class:`Impacts` of each window, the events to ``ctx.events``."""

    name = "impacts"
    requires = (WindowFeatures,)
    provides = Impacts

    def __init__(self, ctx: Any = None):
        self.config = ctx.section("impacts") if ctx is not None else {}
        self.detector = ImpactDetector(**{**DEFAULTS, **self.config})
        self.event_force = EventForce()
        self.d_eff_c_per_n, self.force_model = calibrated_force(ctx)   # --params: d_eff, force_mlp

    def process(self, window: Any, inputs: Any, ctx: Any) -> Impacts:
        feat: WindowFeatures = inputs[WindowFeatures]
        det = self.detector
        det.d_eff_c_per_n = self.d_eff_c_per_n or ctx.descriptor.d_eff_c_per_n
        if window.after_discontinuity:
            det.reset()
            det.last_end_ns = None
        v, i, fs = window.channels["voltage"], window.channels["current"], window.sample_rate_hz
        contiguous = det.tail_end_ns is not None and abs(det.tail_end_ns - window.t0_ns) <= 0.5e9 / fs
        how, period = drive_period(feat, v.size, fs, det.period if contiguous else None)
        fit = feat.fit
        if how == "skip":                       # a drive too fast for a template: no context kept
            det.reset()
            events, noise, masked = [], None, v.size / fs
        elif fit is None:
            events, noise, masked = det.detect(v, i, fs, window.t0_ns, period, idle=how == "idle",
                                               last=not window.complete)
        else:
            mains = np.concatenate((fit.mains[:1], fit.mains, fit.mains[-1:])) if fit.mains.size else None
            drops = (fit.dropout_starts, fit.dropout_ends)
            events, noise, masked = det.detect(v, i, fs, window.t0_ns, period, mains, drops, fit.v_noise_v,
                                               how == "idle", not window.complete)
        if self.force_model is not None:
            self.event_force.apply(events, window, self.force_model)
        ctx.events.extend(events)
        return Impacts(float(len(events)), float(det.count), noise, masked)

    def to_dict(self) -> dict[str, Any]:
        return {**self.detector.to_dict(), "event_force": self.event_force.to_dict()}

    def load(self, state: dict[str, Any]) -> None:
        state = dict(state)
        self.event_force.load(state.pop("event_force", None))
        self.detector.load(state)
