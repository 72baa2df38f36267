"""Impact detection from the drive current (thesis 7.2).

Thesis 7.2: an impact shows in the current as a peak whose size correlates
with the impact strength; under voltage drive the direct piezoelectric
effect moves a charge ``q ≈ d_eff·F`` through the driver (DOMAIN.md). The
detector subtracts what the drive explains and looks for what is left:

- periodic drive with >= 5 cycles per window (the period from the window's
  rising mid-level crossings, the features stage's ``Window.derived["cycles"]``
  or our own, all within 5 % + 2 samples of their median): a cycle-synchronous
  template, the median of the current two and one cycles before and after at
  the same phase (mains pickup removed first: the diagnostics stage's capacitor fit
  of the window, ``Window.derived["window_mains_a"]``, or without it our own
  :func:`piezowatch.models.diagnostics.fit_capacitor`; the context from the
  last window is kept cleaned); the measured voltage's derivative is too
  noisy at 20 kHz to explain the current sample by sample. Drive changes
  (amplitude, frequency, waveform, start, stop) show as a template mismatch
  of V itself (checked at every 4th sample) and are masked two cycles
  around; the last two cycles of a window wait for the next window's context;
- slow drive (a bender's 1 Hz) or none: a robust cubic Savitzky-Golay
  baseline over 20 ms (impacts last a few ms), its disagreement with a
  running median (large at a slow triangle's current jumps) added to the
  threshold;
- waveform corners (outliers of V's second difference) are masked too; an
  impact under voltage drive leaves V alone;
- noise ``σ``: 1.4826·MAD of the residual per 25 ms block (the larger of a
  block and its neighbours; the window's, and the masks' levels, as 1.4826·
  median |residual|: it is zero-centred by construction); samples beyond ``k_sigma`` (6) σ are impact
  candidates, grouped when closer than ``merge_s`` (4 ms).

Each event: ``t_ns`` (first sample over the threshold: the pulse's onset,
within a sample or two), ``peak_t_ns``, ``peak_a`` (largest |residual|,
signed), ``charge_c`` (largest excursion of the integrated residual over the
event ± 2 ms: ``d_eff·F_peak`` for a force pulse), ``force_n`` = charge /
``d_eff_c_per_n`` (descriptor; None without it), ``snr`` (peak / σ).

Parameters (``ctx.config["models"]["impacts"]``): ``k_sigma`` (6.0),
``merge_s`` (0.004), ``min_sigma_a`` (0: a floor for σ, e.g. the ADC step).

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 100 * t)
>>> i = 1e-6 * 100 * 2 * np.pi * 100 * np.cos(2 * np.pi * 100 * t)
>>> i = i + 2e-4 * np.random.default_rng(0).standard_normal(t.size)
>>> f = np.where((t >= 0.2) & (t < 0.201), 50 * np.sin(np.pi * (t - 0.2) / 0.001), 0.0)   # 50 N, 1 ms
>>> i = i + 9.5e-8 * np.gradient(f, 1 / fs)                   # direct effect: d_eff·dF/dt
>>> ev, st = detect(v, i, fs, ImpactState(), t0_ns=0, d_eff_c_per_n=9.5e-8)
>>> len(ev), abs(ev[0]["t_ns"] - 200_000_000) < 1_000_000, round(ev[0]["force_n"], -1)
(1, True, 50.0)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from piezowatch.models.diagnostics import _abs_dev_median, _median, _median_of_scratch, fit_capacitor
from piezowatch.models.features import _section

DEFAULTS = {"k_sigma": 6.0, "merge_s": 0.004, "min_sigma_a": 0.0, "mains_hz": [50.0, 60.0]}


@dataclass
class ImpactState:
    """Across windows: the end of the last event (an impact cut by a window edge is one event)."""

    last_end_ns: int | None = None
    count: int = 0
    noise_a: float | None = None   # the last window's residual σ
    # The last samples, as context for the template (two cycles each side); the
    # last ``tail_unreported`` of them were not searched yet (their right-hand
    # neighbours were still to come).
    # ``tail_i_clean``: the same current less its mains pickup (the template's input; empty
    # when the window had no mains wave), so the context needs no refit. The tails are lists
    # or, between windows, numpy arrays (to_dict gives lists).
    tail_v: list = field(default_factory=list)
    tail_i: list = field(default_factory=list)
    tail_i_clean: list = field(default_factory=list)
    tail_end_ns: int | None = None
    tail_fs: float | None = None
    tail_unreported: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("tail_v", "tail_i", "tail_i_clean"):
            d[k] = np.asarray(d[k], dtype=np.float64).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ImpactState":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (d or {}).items() if k in names})


def _mad_sigma(x: np.ndarray) -> float:
    """Robust σ (1.4826 MAD) from a regular subsample of at least 4096 samples: the same
    estimate within its own statistical error (~1 %), a third of the partitions' cost on a
    window with its context."""
    if not x.size:
        return 0.0
    x = x[::max(1, x.size // 4096)]
    return 1.4826 * _abs_dev_median(x, _median(x))


def _zero_sigma(x: np.ndarray) -> float:
    """:func:`_mad_sigma` of a residual zero-centred by construction (a cycle template or a
    baseline subtracted): 1.4826 median |x|, its MAD about zero rather than about its median
    (~1e-4 apart on a bench window; the window σ moved by < 1 % with the masks built from
    it), one partition instead of two, in x's type (a float32 order statistic is exact)."""
    if not x.size:
        return 0.0
    return 1.4826 * _median_of_scratch(np.abs(x[::max(1, x.size // 4096)]))   # a new array: scratch


def drive_period_samples(v: np.ndarray, ptp: float | None = None) -> float | None:
    """Mean drive period [samples] from the upward crossings of V - mean (interpolated), or None.
    ``ptp``: V's peak-to-peak when the caller has it already."""
    n = v.size
    if n < 2:
        return None
    amp = float(v.max()) - float(v.min()) if ptp is None else float(ptp)
    if not amp > 0:
        return None
    mean = float(v.sum()) / n                    # np.mean's value
    # Hysteresis against noise: a crossing counts only after the signal went below -10 % of
    # the swing: a rising edge of "high" whose last run before it was "low", not "high".
    # Found from the runs' edges (sparse), not by indexing every sample.
    hi = v > mean + 0.1 * amp / 2
    lo = v < mean - 0.1 * amp / 2
    rise = np.nonzero(hi[1:] & ~hi[:-1])[0] + 1
    if rise.size < 3:
        return None
    hi_end = np.nonzero(hi[:-1] & ~hi[1:])[0]    # the last sample of each run
    lo_end = np.nonzero(lo[:-1] & ~lo[1:])[0]
    if not lo_end.size:
        return None
    il = np.searchsorted(lo_end, rise) - 1       # the last run end before the edge
    last_lo = np.where(il >= 0, lo_end[np.maximum(il, 0)], -1)
    if hi_end.size:
        ih = np.searchsorted(hi_end, rise) - 1
        last_hi = np.where(ih >= 0, hi_end[np.maximum(ih, 0)], -1)
        up = rise[last_lo > last_hi]
    else:
        up = rise[last_lo >= 0]
    if up.size < 3:
        return None
    # Interpolate the zero crossing just before each of those samples: the last sample <= 0
    # before u, the end of a run of them.
    le = v <= mean                               # V - mean <= 0, exactly
    z = np.nonzero(le[:-1] & ~le[1:])[0]
    pos = np.searchsorted(z, up) - 1
    k = np.where(pos >= 0, z[np.maximum(pos, 0)], up)
    x0, x1 = v[k] - mean, v[np.minimum(k + 1, n - 1)] - mean
    frac = np.where(x1 != x0, -x0 / np.where(x1 != x0, x1 - x0, 1.0), 0.0)
    tc = k + frac
    per = np.diff(tc)
    srt = np.sort(per)
    h = per.size // 2
    med = float(srt[h]) if per.size % 2 else float((srt[h - 1] + srt[h]) / 2)   # np.median's value
    return med if np.all(np.abs(per - med) < 0.05 * med + 2) else None


def _shift_range(n: int, d: float) -> tuple[int, int, int, float]:
    """For x(t + d) over n samples: the output samples [a, b) inside x, floor(d), frac(d)."""
    fl = math.floor(d)
    f = d - fl
    return max(0, -fl), min(n, n - fl - (1 if f > 0 else 0)), fl, f


def _shifted(x: np.ndarray, dx: np.ndarray, s0: int, s1: int, fl: int, f: float, step: int = 1) -> np.ndarray:
    """x(t + fl + f) for output samples s0, s0 + step, ... < s1 (inside x), by linear
    interpolation; ``dx`` = np.diff(x), shared by the shifts. A new array (the caller may
    write it)."""
    lo = x[s0 + fl:s1 + fl:step]
    if f > 0:
        out = np.multiply(dx[s0 + fl:s1 + fl:step], f)   # (x[j+1] - x[j])·f + x[j]
        out += lo
        return out
    return lo.copy()


def _median_rows(rows: list[np.ndarray], k: int, spread: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Elementwise median of the rows (np.nanmedian's value over the neighbours present) and,
    when all ``k`` are present, the spread of the middle two (else None: zero). The rows
    are scratch: overwritten."""
    c = len(rows)
    if c == 0:
        return None, None
    if c == 1:
        return rows[0], None
    if c == 2:
        t = np.add(rows[0], rows[1])
        t *= 0.5
        return t, None
    if c == 3:
        a, b, d = rows
        t = np.minimum(a, b)
        u = np.maximum(a, b)
        np.minimum(u, d, out=u)
        return np.maximum(t, u, out=t), None
    if c == 4:
        # The middle two of four: max of the pairs' minima, min of their maxima (6 elementwise
        # ops, no sort): the median is their mean, the spread their distance.
        # In the rows' own buffers, one more array.
        a, b, d, e = rows
        p = np.minimum(a, b)
        np.maximum(a, b, out=a)                  # a: max(a, b)
        np.minimum(d, e, out=b)                  # b: min(d, e)
        np.maximum(d, e, out=d)                  # d: max(d, e)
        np.maximum(p, b, out=p)                  # the middle two: p ...
        np.minimum(a, d, out=a)                  # ... and a
        sp = None
        if spread and c == k:
            sp = np.subtract(a, p, out=b)
            np.abs(sp, out=sp)
        t = np.add(p, a, out=p)
        t *= 0.5
        return t, sp
    srt = np.sort(np.vstack(rows), axis=0)
    t = (srt[(c - 1) // 2] + srt[c // 2]) / 2
    return t, (srt[2] - srt[1] if spread and c == k and k > 2 else None)


def _template_residual(x: np.ndarray, period: float, cycles=(-2, -1, 1, 2), spread: bool = True,
                       dx: np.ndarray | None = None, step: int = 1
                       ) -> tuple[np.ndarray, tuple[int, np.ndarray] | None, bool]:
    """x less the median of its neighbouring cycles at the same phase (a cycle-synchronous
    template, robust to an impact in one of them), the spread of the two middle neighbours
    (large where the template cannot be trusted: a current jump smeared by a fractional
    shift, a changing drive) where all neighbours exist, as (first output sample, values)
    (zero elsewhere; None unless ``spread``), and whether every sample had a neighbour
    (else NaN there). ``step``: only at samples 0, step, 2·step, ... (the output has
    ceil(n / step) of them).

    The span is cut where a neighbour enters or leaves it: each piece takes the neighbours
    it has as slices (no fill values, no NaN handling), the interior all of them. Each
    neighbour is interpolated once over all the samples it covers; a piece takes views of
    them (pieces are disjoint, so the median may overwrite its views)."""
    n = x.size
    ranges = [_shift_range(n, k * period) for k in cycles]
    if dx is None and any(r[3] > 0 for r in ranges):
        dx = np.diff(x)
    cuts = sorted({0, n, *(min(max(r[j], 0), n) for r in ranges for j in (0, 1))})
    ns = -(-n // step)
    res = np.empty(ns, dtype=x.dtype)
    sp = (0, np.zeros(0, dtype=x.dtype)) if spread else None
    full = True
    nbrs = []                                    # (first output index, values) per neighbour
    for a, b, fl, f in ranges:
        a0 = -(-a // step) * step
        if a0 < b:
            nbrs.append((a, b, a0 // step, _shifted(x, dx, a0, b, fl, f, step)))
    for s0, s1 in zip(cuts[:-1], cuts[1:]):
        s0 = -(-s0 // step) * step               # the first output sample of the piece
        if s1 <= s0:
            continue
        q0, q1 = s0 // step, (s1 - 1) // step + 1
        rows = [y[q0 - qa:q1 - qa] for a, b, qa, y in nbrs if a <= s0 and s1 <= b]
        tmpl, spr = _median_rows(rows, len(cycles), spread)
        if tmpl is None:
            res[q0:q1] = np.nan
            full = False
            continue
        np.subtract(x[s0:s1:step], tmpl, out=res[q0:q1])
        if spr is not None:
            sp = (q0, spr)
    return res, sp, full


def _block_sigma(r: np.ndarray, mask: np.ndarray, block: int, fallback: float) -> np.ndarray:
    """Robust σ per block of samples (``mask``ed samples ignored), one value per block."""
    m = r.size
    nb = -(-m // block)
    # In float32 (for residuals within its range): its sort is twice as fast, and σ comes
    # out within ~1e-7 (relative) of the float64 one.
    dtype = np.float32 if r.dtype == np.float32 or max(-float(r.min()), float(r.max())) < 1e30 else np.float64
    x = np.empty(nb * block, dtype=dtype)
    x[:m] = r
    x[m:] = np.inf
    np.copyto(x[:m], np.inf, where=mask)
    rows = x.reshape(nb, block)
    # Kept samples per block, from the mask (r is finite).
    starts = np.arange(0, nb * block, block)
    cnt = np.minimum(block, m - starts) - np.add.reduceat(mask.view(np.uint8), starts, dtype=np.int32)
    # Per-row medians of the kept samples, as np.nanmedian but by one sort per row
    # (masked samples are +inf: they sort last, and stay +inf as deviations).
    # Sorted in place: the deviations need no order, one buffer serves both medians,
    # read at the middle two kept samples' flat positions.
    rows.sort(axis=1)
    at_lo = starts + np.maximum((cnt - 1) // 2, 0)
    at_hi = starts + np.minimum(np.maximum(cnt // 2, 0), block - 1)
    med = (x[at_lo].astype(np.float64) + x[at_hi]) / 2
    med[cnt <= 0] = 0.0                          # no kept sample: all +inf, σ +inf (not finite)
    np.subtract(rows, med[:, None].astype(dtype), out=rows)
    np.abs(x, out=x)
    rows.sort(axis=1)
    sig = 1.4826 * ((x[at_lo].astype(np.float64) + x[at_hi]) / 2)
    sig[(cnt < 32) | ~np.isfinite(sig)] = fallback
    # A block's σ is the largest of it and its neighbours: at the edge between a quiet and a
    # busy stretch (drive stopping), the busy one's noise is not judged by the quiet one's.
    out = sig.copy()
    np.maximum(out[1:], sig[:-1], out=out[1:])
    np.maximum(out[:-1], sig[1:], out=out[:-1])
    return out


def _slow_width(fs: float) -> int:
    return max(int(0.02 * fs) | 1, 5)


def _slow_reach(fs: float) -> int:
    return _slow_width(fs) // 2 + 2


def _dilate(mask: np.ndarray, reach: int) -> np.ndarray:
    """True within ``reach`` samples of a True: the mask OR-ed with copies of itself shifted
    both ways, the reach growing to up to three times per step (log(reach) passes over bytes)."""
    out = mask.copy()
    r, n = max(int(reach), 0), mask.size
    done = 0
    while done < r and done < n:
        s = min(2 * done + 1, r - done)         # a reach-`done` mask shifted by <= 2·done+1 leaves no gap
        prev = out.copy()
        out[s:] |= prev[:n - s]
        out[:n - s] |= prev[s:]
        done += s
    return out


def _kinks(v: np.ndarray, dv: np.ndarray | None = None) -> np.ndarray:
    """Kinks of V (corners, steps, drive start/stop): outliers of its second difference
    (``dv`` = np.diff(v) when the caller has it)."""
    d2 = np.diff(np.diff(v) if dv is None else dv)
    np.abs(d2, out=d2)
    kink = np.zeros(v.size, dtype=bool)
    if d2.size:
        sub = d2[::max(1, d2.size // 4096)]     # the levels from a subsample (see _mad_sigma)
        med = _median_of_scratch(sub.copy())     # in d2's type (float32 from the template branch)
        np.greater(d2, med + 10 * 1.4826 * _abs_dev_median(sub, med) + 1e-12, out=kink[1:-1])
    return kink


def _template_period(v: Any, ptp: float, cycles: Any = None, fs: float | None = None,
                     size: int | None = None) -> float | None:
    """The drive period [samples] when the template branch applies (>= 5 cycles, >= 8 samples each).
    ``cycles``: the window's :class:`~piezowatch.models.cycles.Cycles` (rising mid-level crossings
    with hysteresis, as ours) when an earlier stage segmented it, sampled at ``fs``. ``v``: the
    span's V, or a function giving it (called only when the cycles do not tell), of ``size``
    samples."""
    period = _cycles_period(cycles, fs)
    if period is None:
        if callable(v):
            v = v()
        period = drive_period_samples(v, ptp) if ptp > 0 else None
    elif period < 0:
        period = None                            # the crossings disagree: no steady drive
    size = v.size if size is None else size
    return period if period is not None and 5 * period <= size and period >= 8 else None


def _cycles_period(cycles: Any, fs: float | None) -> float | None:
    """The median period [samples] of a Cycles' crossings, -1 when they disagree (the acceptance
    rule of :func:`drive_period_samples`), None when it has fewer than 3 (or is no Cycles): the
    caller looks for its own. The context's crossings were checked by the last window; a drive
    change at the window's edge shows in V's template mismatch."""
    cr = getattr(cycles, "crossings_s", None)
    if not isinstance(cr, np.ndarray) or cr.ndim != 1 or cr.size < 3 or not fs or not math.isfinite(fs):
        return None
    per = np.diff(cr) * fs
    srt = np.sort(per)
    h = per.size // 2
    med = float(srt[h]) if per.size % 2 else float((srt[h - 1] + srt[h]) / 2)
    if not math.isfinite(med):
        return None
    # All within 5 % + 2 samples of the median: the extremes are.
    tol = 0.05 * med + 2
    return med if float(srt[-1]) - med < tol and med - float(srt[0]) < tol else -1.0


# V's template mismatch is looked for at every _V_STEP-th sample: a drive change lasts
# longer, and its mask reaches two cycles around it anyway (widened by the step).
_V_STEP = 4


def _template_branch(v: np.ndarray, i_clean: np.ndarray, period: float, ptp: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Residual and mask of the periodic-drive branch (``i_clean``: the current less mains)."""
    n = v.size
    dv = np.diff(v)
    r, spread, full_i = _template_residual(i_clean, period)
    rv, _, full_v = _template_residual(v, period, spread=False, dx=dv, step=_V_STEP)
    # A drive change anywhere in the template's reach (two cycles) spoils it. The three
    # masks' common 3-sample dilation is taken once (dilations compose and distribute over OR).
    if full_i and full_v:
        # Every sample has a neighbour cycle (always, with 5 cycles in the span): all finite.
        sv, si = _zero_sigma(rv), _zero_sigma(r)
        bad_s = np.abs(rv, out=rv) > 6 * sv + 1e-9 * ptp
        core = np.zeros(n, dtype=bool)
        if bad_s.any():
            core[::_V_STEP] = bad_s
            core = _dilate(core, int(2 * period) + _V_STEP - 1)
    else:
        rv, _, _ = _template_residual(v, period, spread=False, dx=dv)
        ok = np.isfinite(rv) & np.isfinite(r)
        sv = _zero_sigma(rv[ok]) if ok.any() else 0.0
        si = _zero_sigma(r[ok]) if ok.any() else 0.0
        bad = ~ok | (np.abs(np.nan_to_num(rv)) > 6 * sv + 1e-9 * ptp)
        r = np.nan_to_num(r)
        core = _dilate(bad, int(2 * period))
    s0, spr = spread
    core[s0:s0 + spr.size] |= spr > 4 * si
    # Kinks of V (waveform corners): the current jumps there and a fractional
    # cycle shift smears the jump.
    core |= _kinks(v, dv)
    return r, _dilate(core, 3)


def _slow_branch(v: np.ndarray, i: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual, mask and baseline uncertainty of the slow-drive (or no drive) branch."""
    # Slow drive (or none): the drive's current changes little within 20 ms, an impact
    # lasts a few ms. Two baselines: a robust (outlier-reweighted) cubic Savitzky-Golay
    # fit, unbiased on smooth currents, and a running median, exact at the jumps of a
    # slow triangle's current. Where they disagree the baseline is uncertain by that much;
    # the detector's threshold is raised by it (``uncertainty``).
    # scipy.signal and scipy.ndimage take ~1 s to import: only when a slow drive needs them.
    n = v.size
    width = _slow_width(fs)
    reach = _slow_reach(fs)
    if 2 * reach >= n:
        # The ends' mask covers every sample (a window shorter than the filters, or an absurd
        # sample rate whose 20 ms filters would need GiB): nothing to search, no filtering.
        return np.zeros(n), np.ones(n, dtype=bool), np.zeros(n)
    from scipy.ndimage import median_filter
    from scipy.signal import savgol_filter
    b0 = median_filter(i, size=width, mode="nearest")
    if i.size > 2 * width:
        b1 = savgol_filter(i, width, 3, mode="interp")
        r1 = i - b1
        out = np.abs(r1) > 4 * _mad_sigma(r1)
        b2 = savgol_filter(np.where(out, b1, i), width, 3, mode="interp")
    else:
        b2 = b0
    r = i - b2
    mask = _dilate(_kinks(v), reach)
    mask[:reach] = mask[-reach:] = True  # the window's ends: one-sided filters
    return r, mask, np.abs(b2 - b0)


def residual(v: np.ndarray, i: np.ndarray, fs: float, mains_hz=(50.0, 60.0), *,
             i_clean: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, float | None, np.ndarray]:
    """The current the drive does not explain, the mask of samples not to trust, the period
    used (None: slow branch) and the baseline's uncertainty per sample [A].

    A periodic drive with >= 5 cycles in the window: cycle-synchronous
    template (the measured voltage's derivative is too noisy at high sample
    rates to explain the current sample by sample) of the current less its
    mains pickup (``i_clean`` when given, else the capacitor fit's mains wave
    is subtracted); drive changes show as a template mismatch of V itself and
    are masked. Otherwise (slow drives, no drive): a robust 20 ms cubic
    Savitzky-Golay baseline of the current, kinks of V masked, and the
    baseline's uncertainty (its disagreement with a running median).
    """
    ptp = float(v.max()) - float(v.min()) if v.size else 0.0
    period = _template_period(v, ptp)
    if period is not None:
        if i_clean is None:
            # Mains pickup is not cycle-synchronous with the drive: remove it first.
            i_clean = i - fit_capacitor(v, i, fs, mains_hz, noise=False)["mains_wave_a"]
        r, mask = _template_branch(v, i_clean, period, ptp)
        return r, mask, period, np.zeros(v.size)
    r, mask, unc = _slow_branch(v, i, fs)
    return r, mask, None, unc


def _mains_of(mains_a: Any, n: int) -> np.ndarray | None:
    """The window's mains pickup from an earlier stage, if it is one (floats, n samples, finite)."""
    if (isinstance(mains_a, np.ndarray) and mains_a.dtype.kind == "f" and mains_a.shape == (n,)
            and math.isfinite(float(mains_a.sum()))):   # a finite sum: finite samples
        return mains_a
    return None


_EMPTY = np.zeros(0)


def detect(v: np.ndarray, i: np.ndarray, fs: float, state: ImpactState, *, t0_ns: int = 0,
           d_eff_c_per_n: float | None = None, config: dict[str, Any] | None = None,
           mains_a: np.ndarray | None = None, cycles: Any = None
           ) -> tuple[list[dict[str, Any]], ImpactState]:
    """Impact events in one window (module docstring); returns (events, new state).

    ``mains_a``: the window's mains pickup [A] as an earlier stage fitted it (the
    diagnostics stage's ``window_mains_a``); without it the detector fits its own
    where the template needs it. ``cycles``: the window's drive cycles as the features
    stage segmented them (``Window.derived["cycles"]``); their crossings give the drive
    period (without them, or with fewer than 3, the detector finds its own)."""
    cfg = {**DEFAULTS, **(config or {})}
    # A shallow copy (detect rebinds the tails, never mutates them), without copy.copy's
    # reduce protocol.
    st = object.__new__(ImpactState)
    st.__dict__.update(state.__dict__)
    st.noise_a = None
    v = np.asarray(v, dtype=np.float64)
    i = np.asarray(i, dtype=np.float64)
    n = v.size
    if n < 32:
        st.tail_v, st.tail_i, st.tail_i_clean, st.tail_unreported, st.tail_end_ns = [], [], [], 0, None
        return [], st
    # Finite extremes: finite samples (a NaN propagates into them); they are needed anyway.
    v_hi, v_lo, i_hi, i_lo = float(v.max()), float(v.min()), float(i.max()), float(i.min())
    if not (math.isfinite(v_hi) and math.isfinite(v_lo) and math.isfinite(i_hi) and math.isfinite(i_lo)):
        st.tail_v, st.tail_i, st.tail_i_clean, st.tail_unreported, st.tail_end_ns = [], [], [], 0, None
        return [], st
    contiguous = (st.tail_end_ns is not None and st.tail_fs == fs and len(st.tail_v)
                  and len(st.tail_i) == len(st.tail_v) and abs(st.tail_end_ns - t0_ns) <= 0.5e9 / fs)
    nc = len(st.tail_v) if contiguous else 0
    tv = np.asarray(st.tail_v, dtype=np.float64) if nc else None
    m = nc + n
    xv = None if nc else v

    def span_v() -> np.ndarray:   # V over the span in float64, built when a path needs it
        nonlocal xv
        if xv is None:
            xv = np.concatenate((tv, v))
        return xv

    # The raw current over the span: only the slow branch (or a refit) needs it whole.
    xi = None if nc else i
    # The context's current less mains, kept from the last window (none: an older checkpoint,
    # or a last window that had no mains wave).
    tail_clean = np.asarray(st.tail_i_clean, dtype=np.float64) if nc and len(st.tail_i_clean) == nc else None
    clean_ok = nc == 0 or tail_clean is not None
    mains = _mains_of(mains_a, n)
    if nc:   # the span's extremes (a NaN in a restored context propagates, as np.max's would)
        t_hi, t_lo = float(tv.max()), float(tv.min())
        v_hi = v_hi if v_hi >= t_hi else t_hi
        v_lo = v_lo if v_lo <= t_lo else t_lo
    ptp = v_hi - v_lo
    period = _template_period(span_v, ptp, cycles, fs, m)

    def raw_span() -> np.ndarray:
        return np.concatenate((np.asarray(st.tail_i, dtype=np.float64), i)) if nc else i

    # The template works in float32 when the samples fit it: they came as float32 (the frame
    # codec's samples), so it holds them exactly, and half the bytes make every pass over
    # them cheaper. (The mains wave subtracted rounds to ~1e-7 of the current's scale, far
    # below its noise.)
    work = np.float32 if max(-v_lo, v_hi, -i_lo, i_hi) < 1e30 else np.float64

    def clean_span() -> np.ndarray:   # the context as kept, the window less its mains wave
        out = np.empty(m, dtype=work)
        out[:nc] = tail_clean if nc else 0.0
        np.subtract(i, mains, out=out[nc:])
        return out

    xic = None
    if period is not None:
        if clean_ok:
            if mains is None:
                # Mains pickup is not cycle-synchronous with the drive: remove it first.
                mains = fit_capacitor(v, i, fs, tuple(cfg["mains_hz"]), noise=False)["mains_wave_a"]
            xic = clean_span()
        else:
            xi = raw_span()
            xic = (xi - fit_capacitor(span_v(), xi, fs, tuple(cfg["mains_hz"]), noise=False)["mains_wave_a"]).astype(work)
        if xv is not None:
            xvw = xv.astype(work)
        else:                                    # the same values without the float64 span
            xvw = np.empty(m, dtype=work)
            xvw[:nc] = tv
            xvw[nc:] = v
        r, mask = _template_branch(xvw, xic, period, ptp)
        unc = None
    else:
        xi = raw_span()
        r, mask, unc = _slow_branch(span_v(), xi, fs)
        if mains is not None and clean_ok:   # the next window's template context
            xic = clean_span()
    # Samples whose right-hand context is still to come wait for the next window.
    hold = int(math.ceil(2 * period)) + 4 if period is not None else _slow_reach(fs)
    # Without context the template (or the median) has no left-hand side: those samples
    # are not searched (a drive start right at a window edge must not look like an impact).
    lo = nc - st.tail_unreported if nc else min(hold, m)
    hi = max(lo, m - hold)
    keep = min(m, 2 * hold)
    # Tails as arrays (copies, not views of the span); to_dict makes them lists.
    if xi is None and keep > n:
        xi = raw_span()
    st.tail_v = v[n - keep:].copy() if keep <= n else span_v()[m - keep:].copy()
    st.tail_i = xi[m - keep:].copy() if xi is not None else i[n - keep:].copy()
    st.tail_i_clean = xic[m - keep:].copy() if xic is not None else _EMPTY
    st.tail_unreported, st.tail_end_ns, st.tail_fs = m - hi, t0_ns + int(round(n * 1e9 / fs)), fs

    def t_of(j: int) -> int:
        return t0_ns + int(round((j - nc) * 1e9 / fs))

    n_good = m - int(np.count_nonzero(mask))
    if n_good < 16:
        return [], st
    good = ~mask
    # The span's σ from a regular subsample of its kept samples (see _mad_sigma).
    step = max(1, n_good // 4096)
    sub = r[::step][good[::step]]
    floor = max(float(cfg["min_sigma_a"]), 1e-18)
    sigma = max(_zero_sigma(sub), floor)
    st.noise_a = sigma
    # The noise is local: a drive stopping or changing inside the span changes it.
    # At most the whole span (one block): the same medians, no huge padding at absurd rates.
    block = min(max(int(0.025 * fs), 4 * int(period or 0), 64), m)
    local = np.maximum(_block_sigma(r, mask, block, sigma), floor)   # per block
    thr = cfg["k_sigma"] * local
    if unc is None:
        # |r| > threshold block by block, as two comparisons of r (no |r| or per-sample
        # threshold arrays), in r's type.
        thr = thr.astype(r.dtype)
        over, below = np.empty(m, dtype=bool), np.empty(m, dtype=bool)
        nf = m // block
        for th, part in ((thr[:nf, None], slice(0, nf * block)), (thr[nf:nf + 1], slice(nf * block, m))):
            rp = r[part].reshape(-1, block) if th.ndim == 2 else r[part]
            np.greater(rp, th, out=over[part].reshape(rp.shape))
            np.less(rp, -th, out=below[part].reshape(rp.shape))
        over |= below
    else:
        over = np.abs(r) > np.repeat(thr, block)[:m] + unc
    over &= good
    idx = np.flatnonzero(over)
    events: list[dict[str, Any]] = []
    if idx.size == 0:
        return events, st
    gap = max(1, int(round(cfg["merge_s"] * fs)))
    splits = np.flatnonzero(np.diff(idx) > gap) + 1
    groups = np.split(idx, splits)
    peaks = np.array([int(g[np.argmax(np.abs(r[g]))]) for g in groups])
    amp = np.abs(r[peaks])
    pad = int(round(0.002 * fs))
    q = np.cumsum(r, dtype=np.float64) / fs
    echo_reach = (2 * period + gap) if period is not None else 0
    for grp, k in zip(groups, peaks):   # one iteration per event, not per sample
        a, b = int(grp[0]), int(grp[-1])
        if not lo <= a < hi:
            continue  # context already searched, or waiting for its right-hand context
        # A template carries a strong impact's echo to the cycles around it.
        near = (np.abs(peaks - k) <= echo_reach) & (amp >= 1.3 * abs(r[k]))
        if echo_reach and near.any():
            continue
        t_on = t_of(a)
        if st.last_end_ns is not None and t_on - st.last_end_ns <= cfg["merge_s"] * 1e9:
            st.last_end_ns = max(st.last_end_ns, t_of(b))
            continue  # the tail of an event already reported
        k = int(k)
        s0, s1 = max(0, a - pad), min(m, b + pad + 1)
        seg = q[s0:s1] - (q[s0 - 1] if s0 > 0 else 0.0)
        charge = float(np.max(np.abs(seg)))
        loc = float(local[k // block])
        events.append({"kind": "impact", "t_ns": t_on, "peak_t_ns": t_of(k),
                       "peak_a": float(r[k]), "charge_c": charge,
                       "force_n": charge / d_eff_c_per_n if d_eff_c_per_n else None,
                       "duration_s": (b - a + 1) / fs, "snr": float(abs(r[k]) / max(loc, 1e-18)),
                       "noise_a": loc})
        st.last_end_ns = t_of(b)
        st.count += 1
    return events, st


class ImpactStage:
    """Pipeline stage ``impacts``: appends impact events to ``ctx.events``.

    Record keys: ``impacts`` (events in this window), ``impact_noise_a``
    (the residual's robust σ, the detector's floor is ``k_sigma`` times it),
    ``impacts_total``. Force from the descriptor's ``d_eff_c_per_n``.
    """

    name = "impacts"

    def __init__(self, ctx: Any = None, config: dict[str, Any] | None = None):
        self.config = dict(config) if config is not None else _section(ctx, "impacts")
        self.state = ImpactState()

    def process(self, window: Any, record: dict[str, Any], ctx: Any) -> None:
        if window.after_discontinuity:
            # No template context across a hole in the data.
            self.state.last_end_ns, self.state.tail_end_ns = None, None
            self.state.tail_v, self.state.tail_i, self.state.tail_i_clean = [], [], []
            self.state.tail_unreported = 0
        derived = getattr(window, "derived", None) or {}
        ev, self.state = detect(window.voltage_v, window.current_a, window.sample_rate_hz, self.state,
                                t0_ns=window.t0_ns, d_eff_c_per_n=ctx.descriptor.d_eff_c_per_n,
                                config=self.config, mains_a=derived.get("window_mains_a"),
                                cycles=derived.get("cycles"))
        ctx.events.extend(ev)
        record["impacts"] = float(len(ev))
        record["impact_noise_a"] = self.state.noise_a
        record["impacts_total"] = float(self.state.count)

    def to_dict(self) -> dict[str, Any]:
        return self.state.to_dict()

    def load(self, state: dict[str, Any]) -> None:
        self.state = ImpactState.from_dict(state)
