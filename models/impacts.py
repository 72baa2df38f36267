"""Impact detection from the drive current (thesis 7.2).

Thesis 7.2: an impact shows in the current as a peak whose size correlates
with the impact strength; under voltage drive the direct piezoelectric
effect moves a charge ``q ≈ d_eff·F`` through the driver (DOMAIN.md). The
detector subtracts what the drive explains and looks for what is left:

- periodic drive with >= 5 cycles per window: a cycle-synchronous template,
  the median of the current two and one cycles before and after at the same
  phase (mains pickup removed first with the capacitor fit of
  :func:`piezowatch.models.diagnostics.fit_capacitor`); the measured
  voltage's derivative is too noisy at 20 kHz to explain the current sample
  by sample. Drive changes (amplitude, frequency, waveform, start, stop)
  show as a template mismatch of V itself and are masked two cycles around;
  the last two cycles of a window wait for the next window's context;
- slow drive (a bender's 1 Hz) or none: a robust cubic Savitzky-Golay
  baseline over 20 ms (impacts last a few ms), its disagreement with a
  running median (large at a slow triangle's current jumps) added to the
  threshold;
- waveform corners (outliers of V's second difference) are masked too; an
  impact under voltage drive leaves V alone;
- noise ``σ``: 1.4826·MAD of the residual per 25 ms block (the larger of a
  block and its neighbours); samples beyond ``k_sigma`` (6) σ are impact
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

import copy
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from piezowatch.models.diagnostics import _median, fit_capacitor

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
    tail_v: list = field(default_factory=list)
    tail_i: list = field(default_factory=list)
    tail_end_ns: int | None = None
    tail_fs: float | None = None
    tail_unreported: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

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
    return 1.4826 * _median(np.abs(x - _median(x)))


def drive_period_samples(v: np.ndarray) -> float | None:
    """Mean drive period [samples] from the upward crossings of V - mean (interpolated), or None."""
    x = v - float(np.mean(v))
    amp = float(np.ptp(v))
    if amp <= 0:
        return None
    # Hysteresis against noise: a crossing counts only after the signal went below -10 % of the swing.
    lo = x < -0.1 * amp / 2
    hi = x > 0.1 * amp / 2
    state = np.where(lo, -1, np.where(hi, 1, 0))
    nz = np.flatnonzero(state)
    if nz.size < 2:
        return None
    s = state[nz]
    up = nz[1:][(s[1:] == 1) & (s[:-1] == -1)]   # first "high" sample after a "low" one
    if up.size < 3:
        return None
    # Interpolate the zero crossing just before each of those samples.
    z = np.flatnonzero(x <= 0)
    pos = np.searchsorted(z, up, side="right") - 1      # the last sample <= 0 at or before u
    k = np.where(pos >= 0, z[np.maximum(pos, 0)], up)
    x0, x1 = x[k], x[np.minimum(k + 1, x.size - 1)]
    frac = np.where(x1 != x0, -x0 / np.where(x1 != x0, x1 - x0, 1.0), 0.0)
    tc = k + frac
    per = np.diff(tc)
    med = float(np.sort(per)[per.size // 2]) if per.size % 2 else float(np.median(per))
    return med if np.all(np.abs(per - med) < 0.05 * med + 2) else None


def _shift_range(n: int, d: float) -> tuple[int, int, int, float]:
    """For x(t + d) over n samples: the output samples [a, b) inside x, floor(d), frac(d)."""
    fl = math.floor(d)
    f = d - fl
    return max(0, -fl), min(n, n - fl - (1 if f > 0 else 0)), fl, f


def _shift(x: np.ndarray, d: float, fill: float = np.nan) -> np.ndarray:
    """x(t + d) by linear interpolation, ``fill`` (NaN) outside; a constant shift is two slices."""
    n = x.size
    a, b, fl, f = _shift_range(n, d)
    out = np.full(n, fill)
    # Output sample j reads x[j + fl] and x[j + fl + 1] with weights 1 - f and f.
    if b > a:
        lo = x[a + fl:b + fl]
        if f > 0:
            hi = x[a + fl + 1:b + fl + 1]
            np.subtract(hi, lo, out=out[a:b])
            out[a:b] *= f
            out[a:b] += lo
        else:
            out[a:b] = lo
    return out


def _median_cols(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of a column-sorted stack (+inf for missing, sorted last): the median of the
    finite values (np.nanmedian's value; NaN when none) and the spread of the middle two
    (0 unless the column is full)."""
    k = stack.shape[0]
    cnt = np.isfinite(stack).sum(axis=0)
    j = np.arange(stack.shape[1])
    lo_i, hi_i = np.maximum((cnt - 1) // 2, 0), np.minimum(np.maximum(cnt // 2, 0), k - 1)
    tmpl = np.where(cnt > 0, (stack[lo_i, j] + stack[hi_i, j]) / 2, np.nan)
    with np.errstate(invalid="ignore"):   # inf - inf where a column is not full: not used
        spread = np.where(cnt == k, stack[2] - stack[1], 0.0) if k > 2 else np.zeros(stack.shape[1])
    return tmpl, spread


def _template_residual(x: np.ndarray, period: float, cycles=(-2, -1, 1, 2)) -> tuple[np.ndarray, np.ndarray]:
    """x less the median of its neighbouring cycles at the same phase (a cycle-synchronous
    template, robust to an impact in one of them), and the spread of the two middle
    neighbours (large where the template cannot be trusted: a current jump smeared by a
    fractional shift, a changing drive)."""
    n = x.size
    rows = [_shift(x, k * period, np.inf) for k in cycles]   # outside: +inf, sorts last
    if len(rows) != 4:
        tmpl, spread = _median_cols(np.sort(np.vstack(rows), axis=0))
        return x - tmpl, spread
    # A 4-input sorting network (5 compare-exchanges), elementwise: far cheaper than
    # np.sort along the short axis and np.nanmedian's masked path.
    a, b, c, d = rows
    a, b = np.minimum(a, b), np.maximum(a, b)
    c, d = np.minimum(c, d), np.maximum(c, d)
    a, c = np.minimum(a, c), np.maximum(a, c)
    b, d = np.minimum(b, d), np.maximum(b, d)
    b, c = np.minimum(b, c), np.maximum(b, c)
    # Columns where every neighbour exists (all but the ends): median (b + c)/2, spread c - b.
    ranges = [_shift_range(n, k * period) for k in cycles]
    f0, f1 = max(r[0] for r in ranges), min(r[1] for r in ranges)
    f1 = max(f0, f1)
    tmpl = np.add(b, c)
    tmpl *= 0.5
    spread = np.zeros(n)
    np.subtract(c[f0:f1], b[f0:f1], out=spread[f0:f1])
    for s0, s1 in ((0, f0), (f1, n)):            # the ends: fewer neighbours
        if s1 > s0:
            t, sp = _median_cols(np.vstack([a[s0:s1], b[s0:s1], c[s0:s1], d[s0:s1]]))
            tmpl[s0:s1], spread[s0:s1] = t, sp
    tmpl = np.subtract(x, tmpl, out=tmpl)
    return tmpl, spread


def _block_sigma(r: np.ndarray, good: np.ndarray, block: int, fallback: float) -> np.ndarray:
    """Robust σ per block of samples (masked samples ignored), one value per sample."""
    m = r.size
    nb = -(-m // block)
    x = np.full(nb * block, np.inf)
    x[:m] = np.where(good, r, np.inf)
    x = x.reshape(nb, block)
    # Per-row medians of the finite (kept) samples, as np.nanmedian but by one sort per row
    # (masked samples are +inf: they sort last).
    cnt = np.sum(np.isfinite(x), axis=1)
    med = _row_median(np.sort(x, axis=1), cnt)
    dev = np.abs(x - med[:, None])
    dev[~np.isfinite(x)] = np.inf
    sig = 1.4826 * _row_median(np.sort(dev, axis=1), cnt)
    sig = np.where((cnt >= 32) & np.isfinite(sig), sig, fallback)
    # A block's σ is the largest of it and its neighbours: at the edge between a quiet and a
    # busy stretch (drive stopping), the busy one's noise is not judged by the quiet one's.
    padded = np.concatenate(([sig[0]], sig, [sig[-1]]))
    sig = np.maximum.reduce([padded[:-2], padded[1:-1], padded[2:]])
    return np.repeat(sig, block)[:m]


def _row_median(sorted_rows: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    """Median of the first ``cnt[k]`` values of each sorted row (NaN for an empty row)."""
    rows = np.arange(sorted_rows.shape[0])
    lo, hi = np.maximum((cnt - 1) // 2, 0), np.maximum(cnt // 2, 0)
    hi = np.minimum(hi, sorted_rows.shape[1] - 1)
    med = (sorted_rows[rows, lo] + sorted_rows[rows, hi]) / 2
    return np.where(cnt > 0, med, np.nan)


def _slow_width(fs: float) -> int:
    return max(int(0.02 * fs) | 1, 5)


def _slow_reach(fs: float) -> int:
    return _slow_width(fs) // 2 + 2


def _dilate(mask: np.ndarray, reach: int) -> np.ndarray:
    """True within ``reach`` samples of a True (running count by a cumulative sum, by slices)."""
    n = mask.size
    c = np.empty(n + 1, dtype=np.int64)
    c[0] = 0
    np.cumsum(mask, out=c[1:])
    r = max(int(reach), 0)
    hi = np.full(n, c[n])                        # c[min(j + r + 1, n)]
    k = max(n - r - 1, 0)
    hi[:k] = c[r + 1:r + 1 + k]
    lo = np.zeros(n, dtype=np.int64)             # c[max(j - r, 0)]
    if n > r:
        lo[r:] = c[:n - r]
    return (hi - lo) > 0


def _kinks(v: np.ndarray) -> np.ndarray:
    """Kinks of V (corners, steps, drive start/stop): outliers of its second difference."""
    d2 = np.abs(np.diff(v, 2))
    kink = np.zeros(v.size, dtype=bool)
    if d2.size:
        sub = d2[::max(1, d2.size // 4096)]     # the levels from a subsample (see _mad_sigma)
        med = _median(sub)
        kink[1:-1] = d2 > med + 10 * 1.4826 * _median(np.abs(sub - med)) + 1e-12
    return kink


def residual(v: np.ndarray, i: np.ndarray, fs: float, mains_hz=(50.0, 60.0)
             ) -> tuple[np.ndarray, np.ndarray, float | None, np.ndarray]:
    """The current the drive does not explain, the mask of samples not to trust, the period
    used (None: slow branch) and the baseline's uncertainty per sample [A].

    A periodic drive with >= 5 cycles in the window: cycle-synchronous
    template (the measured voltage's derivative is too noisy at high sample
    rates to explain the current sample by sample); drive changes show as a
    template mismatch of V itself and are masked. Otherwise (slow drives, no
    drive): a robust 20 ms cubic Savitzky-Golay baseline of the current,
    kinks of V masked, and the baseline's uncertainty (its disagreement
    with a running median).
    """
    n = v.size
    period = drive_period_samples(v) if float(np.ptp(v)) > 0 else None
    if period is not None and 5 * period <= n and period >= 8:
        # Mains pickup is not cycle-synchronous with the drive: remove it first.
        fit = fit_capacitor(v, i, fs, mains_hz, noise=False)   # only its mains wave is used
        r, spread = _template_residual(i - fit["mains_wave_a"], period)
        rv, _ = _template_residual(v, period)
        ok = np.isfinite(rv) & np.isfinite(r)
        sv = _mad_sigma(rv[ok]) if ok.any() else 0.0
        si = _mad_sigma(r[ok]) if ok.any() else 0.0
        bad = ~ok | (np.abs(np.nan_to_num(rv)) > 6 * sv + 1e-9 * float(np.ptp(v)))
        # A drive change anywhere in the template's reach (two cycles) spoils it.
        mask = _dilate(bad, int(2 * period) + 3)
        mask |= _dilate(spread > 4 * si, 3)
        # Kinks of V (waveform corners): the current jumps there and a fractional
        # cycle shift smears the jump.
        mask |= _dilate(_kinks(v), 3)
        return np.nan_to_num(r), mask, period, np.zeros(r.size)
    # Slow drive (or none): the drive's current changes little within 20 ms, an impact
    # lasts a few ms. Two baselines: a robust (outlier-reweighted) cubic Savitzky-Golay
    # fit, unbiased on smooth currents, and a running median, exact at the jumps of a
    # slow triangle's current. Where they disagree the baseline is uncertain by that much;
    # the detector's threshold is raised by it (``uncertainty``).
    # scipy.signal and scipy.ndimage take ~1 s to import: only when a slow drive needs them.
    width = _slow_width(fs)
    reach = _slow_reach(fs)
    if 2 * reach >= n:
        # The ends' mask covers every sample (a window shorter than the filters, or an absurd
        # sample rate whose 20 ms filters would need GiB): nothing to search, no filtering.
        return np.zeros(n), np.ones(n, dtype=bool), None, np.zeros(n)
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
    return r, mask, None, np.abs(b2 - b0)


def detect(v: np.ndarray, i: np.ndarray, fs: float, state: ImpactState, *, t0_ns: int = 0,
           d_eff_c_per_n: float | None = None, config: dict[str, Any] | None = None
           ) -> tuple[list[dict[str, Any]], ImpactState]:
    """Impact events in one window (module docstring); returns (events, new state)."""
    cfg = {**DEFAULTS, **(config or {})}
    st = copy.copy(state)   # detect rebinds the tails, never mutates them: no deep copy per window
    st.noise_a = None
    v = np.asarray(v, dtype=np.float64)
    i = np.asarray(i, dtype=np.float64)
    n = v.size
    if n < 32 or not (np.isfinite(v).all() and np.isfinite(i).all()):
        st.tail_v, st.tail_i, st.tail_unreported, st.tail_end_ns = [], [], 0, None
        return [], st
    contiguous = (st.tail_end_ns is not None and st.tail_fs == fs and st.tail_v
                  and abs(st.tail_end_ns - t0_ns) <= 0.5e9 / fs)
    nc = len(st.tail_v) if contiguous else 0
    xv = np.concatenate((np.asarray(st.tail_v, dtype=np.float64), v)) if nc else v
    xi = np.concatenate((np.asarray(st.tail_i, dtype=np.float64), i)) if nc else i
    r, mask, period, unc = residual(xv, xi, fs, tuple(cfg["mains_hz"]))
    m = xv.size
    # Samples whose right-hand context is still to come wait for the next window.
    hold = int(math.ceil(2 * period)) + 4 if period is not None else _slow_reach(fs)
    # Without context the template (or the median) has no left-hand side: those samples
    # are not searched (a drive start right at a window edge must not look like an impact).
    lo = nc - st.tail_unreported if nc else min(hold, m)
    hi = max(lo, m - hold)
    keep = min(m, 2 * hold)
    st.tail_v, st.tail_i = (xv[m - keep:].tolist(), xi[m - keep:].tolist()) if keep else ([], [])
    st.tail_unreported, st.tail_end_ns, st.tail_fs = m - hi, t0_ns + int(round(n * 1e9 / fs)), fs

    def t_of(j: int) -> int:
        return t0_ns + int(round((j - nc) * 1e9 / fs))

    good = ~mask
    if good.sum() < 16:
        return [], st
    sigma = max(_mad_sigma(r[good]), float(cfg["min_sigma_a"]), 1e-18)
    st.noise_a = sigma
    # The noise is local: a drive stopping or changing inside the span changes it.
    # At most the whole span (one block): the same medians, no huge padding at absurd rates.
    block = min(max(int(0.025 * fs), 4 * int(period or 0), 64), m)
    local = _block_sigma(r, good, block, sigma)
    local = np.maximum(local, max(float(cfg["min_sigma_a"]), 1e-18))
    over = good & (np.abs(r) > cfg["k_sigma"] * local + unc)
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
    q = np.cumsum(r) / fs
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
        events.append({"kind": "impact", "t_ns": t_on, "peak_t_ns": t_of(k),
                       "peak_a": float(r[k]), "charge_c": charge,
                       "force_n": charge / d_eff_c_per_n if d_eff_c_per_n else None,
                       "duration_s": (b - a + 1) / fs, "snr": float(abs(r[k]) / max(local[k], 1e-18)),
                       "noise_a": float(local[k])})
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
        if config is None and ctx is not None:
            config = ((ctx.config or {}).get("models", {}) or {}).get("impacts", {})
        self.config = dict(config or {})
        self.state = ImpactState()

    def process(self, window: Any, record: dict[str, Any], ctx: Any) -> None:
        if window.after_discontinuity:
            # No template context across a hole in the data.
            self.state.last_end_ns, self.state.tail_end_ns = None, None
            self.state.tail_v, self.state.tail_i, self.state.tail_unreported = [], [], 0
        ev, self.state = detect(window.voltage_v, window.current_a, window.sample_rate_hz, self.state,
                                t0_ns=window.t0_ns, d_eff_c_per_n=ctx.descriptor.d_eff_c_per_n,
                                config=self.config)
        ctx.events.extend(ev)
        record["impacts"] = float(len(ev))
        record["impact_noise_a"] = self.state.noise_a
        record["impacts_total"] = float(self.state.count)

    def to_dict(self) -> dict[str, Any]:
        return self.state.to_dict()

    def load(self, state: dict[str, Any]) -> None:
        self.state = ImpactState.from_dict(state)
