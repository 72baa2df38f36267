"""Window and drive-cycle features of an actuator's voltage and current.

Per window (<= 1 s, the pipeline's 0.5 s event-time windows) over the
complete drive cycles it holds (:mod:`piezowatch.models.cycles`):

- ``drive_on`` (1.0/0.0: a periodic drive of at least ``min_vpp_v`` and two
  complete cycles), ``drive_hz``, ``n_cycles``, ``vpp_v`` (90th percentile of
  the per-cycle peak-to-peak voltage: sampling cuts peaks short), ``shape_factor`` (ac rms / half Vpp:
  triangle 0.577, sine 0.707, square 1.0), ``drive_steady`` (1.0 when Vpp and
  period agree within ``steady_tol`` over the cycles: no drive step inside).
- ``ipp_a``: thesis ch. 6's peak-to-peak current, per cycle then the median
  over cycles, so one spike moves one cycle only; mains pickup (50/60 Hz,
  fitted jointly with the model below) is removed first and a short moving
  average (1/40 of a cycle) tames sample noise without touching the waveform.
- ``capacitance_f``, ``conductance_s``, ``i_offset_a``: least-squares fit of
  the current ``i = C·dV/dt + G·(V - mean V) + offset (+ mains)`` over the
  cycles (thesis eq. 3.10 with the capacitive and in-phase loss currents of
  ch. 3/6; DOMAIN.md "physics in one page"), without the samples of isolated
  spikes (far from the current's 3-sample running median, which keeps a
  waveform's steps) and of the waveform's corners (large curvature of V,
  where a sampled derivative is not the current's). The current is filtered
  by a 3-tap kernel matching the central difference's response on V to
  second order, so the sampled derivative does not bias C.
- ``tan_delta = G/(2π f C)`` and ``loss_power_w = G·var(V)``, the in-phase
  (dissipated) power; for a sine it equals (π/4)·tan δ·f·C·Vpp² (thesis 1.5).
- ``v_mean_v``, ``i_mean_a`` (all samples), ``v_rms_v``, ``i_rms_a`` (ac, over
  the cycles), ``mains_a`` (amplitude of the removed mains pickup),
  ``fit_residual_rel`` (rms residual / rms current).

Every key is present in every record (None when there is no drive). A drive
slower than two cycles per window (a bender at 1 Hz) still gets the fit keys
(``capacitance_f``, ``conductance_s``, ``vpp_v`` as the window's range...) with
``drive_hz``/``ipp_a`` None and ``drive_steady`` 0.0.

>>> import numpy as np
>>> fs = 20_000.0
>>> t = np.arange(10_000) / fs
>>> tri = lambda t: 200 * np.abs(2 * ((100.0 * t) % 1.0) - 1)   # 0..200 V triangle, 100 Hz
>>> v = tri(t)
>>> q = 1.0e-6 * tri((np.arange(10_001) - 0.5) / fs)          # charge at the sample edges
>>> i = np.diff(q) * fs + 0.004 * np.sin(2 * np.pi * 50 * t)   # 1 µF, plus mains pickup
>>> f = window_features(v, i, fs)
>>> f["drive_hz"], round(f["vpp_v"]), round(f["ipp_a"], 4), round(f["capacitance_f"] * 1e6, 4), f["shape_factor"]
(100.0, 200, 0.08, 1.0, 0.577)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezowatch.models.cycles import Cycles, _segment, per_cycle_range, segment_cycles
from piezowatch.models.window import Window

FEATURE_KEYS = ("drive_on", "drive_steady", "drive_hz", "n_cycles", "vpp_v", "shape_factor", "ipp_a",
                "capacitance_f", "conductance_s", "i_offset_a", "tan_delta", "loss_power_w", "v_mean_v",
                "i_mean_a", "v_rms_v", "i_rms_a", "mains_a", "fit_residual_rel")

_K3 = np.array([1 / 6, 2 / 3, 1 / 6])  # matches the central difference to 2nd order


def _smooth3(x: np.ndarray) -> np.ndarray:
    y = np.convolve(x, _K3, mode="same")
    y[0], y[-1] = x[0], x[-1]
    return y


def _moving_average(x: np.ndarray, n: int, pad: bool = True) -> np.ndarray:
    """Mean of each n samples; ``pad``: as long as x, the ends padded by the first and last
    mean (else the n - 1 shorter "valid" part)."""
    if n <= 1:
        return x
    if n <= 8:                                   # a short kernel: one pass, no cumulative sum
        y = np.convolve(x, np.full(n, 1.0 / n), mode="valid")
    else:
        c = np.cumsum(np.concatenate(([0.0], x)))
        y = (c[n:] - c[:-n]) / n
    if not pad:
        return y
    pad = n - 1
    return np.concatenate((np.full(pad // 2, y[0]), y, np.full(pad - pad // 2, y[-1])))


def _mains_terms(drive_hz: float, mains_hz: tuple[float, ...], span_s: float, fs: float) -> list[float]:
    """Mains frequencies that no drive harmonic comes close to (else they are not separable)."""
    res = max(3.0 / span_s, 3.0)
    out = []
    for m in mains_hz:
        k = max(1, round(m / drive_hz))          # the nearest harmonic k·f of the drive
        if m < fs / 2 and min(abs(k * drive_hz - m), abs((k + 1) * drive_hz - m)) > res:
            out.append(m)
    return out


def _std(x: np.ndarray) -> float:
    m = float(x.sum()) / x.size
    return math.sqrt(max(float(np.dot(x, x)) / x.size - m * m, 0.0))


def _median(x: np.ndarray) -> float:
    """np.median of a small array (same value), without its dispatch overhead."""
    s = np.sort(x)
    h = s.size // 2
    return float(s[h]) if s.size % 2 else float((s[h - 1] + s[h]) / 2)


def _q(sorted_x: np.ndarray, q: float) -> float:
    """Quantile of an already sorted array (nearest rank below): cheaper than np.percentile."""
    return float(sorted_x[int(q * (sorted_x.size - 1))])


_BASIS: dict[tuple, Any] = {}


def _mains_basis(n: int, fs: float, mains: tuple[float, ...]) -> np.ndarray:
    """sin/cos columns of the mains frequencies over n samples (cached: windows repeat sizes)."""
    key = (n, fs, mains)
    b = _BASIS.get(key)
    if b is None:
        t = np.arange(n) / fs
        b = np.empty((n, 2 * len(mains)))
        for k, m in enumerate(mains):
            b[:, 2 * k], b[:, 2 * k + 1] = np.sin(2 * np.pi * m * t), np.cos(2 * np.pi * m * t)
        if len(_BASIS) > 64:
            _BASIS.clear()
        _BASIS[key] = b
    return b


def _mains_rows(n: int, fs: float, mains: tuple[float, ...]) -> np.ndarray:
    """:func:`_mains_basis` transposed, contiguous (a vector-matrix product is then fast)."""
    key = (n, fs, mains, "rows")
    b = _BASIS.get(key)
    if b is None:
        b = _BASIS[key] = np.ascontiguousarray(_mains_basis(n, fs, mains).T)
    return b


def _mains_block(n: int, fs: float, mains: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mains columns as rows (contiguous: fast products) without the 2 samples at either
    end, their Gram block and sums (cached)."""
    key = (n, fs, mains, "block")
    hit = _BASIS.get(key)
    if hit is None:
        bt = _mains_rows(n, fs, mains)[:, 2:-2]
        hit = (bt, bt @ bt.T, bt.sum(axis=1))
        _BASIS[key] = hit
    return hit


def solve_normal(gram: np.ndarray, rhs: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Solve normal equations with the columns divided by ``scale`` (default: Jacobi scaling,
    the root of the diagonal), because the columns differ by ~10 decades (dV/dt vs 1)."""
    if scale is None:
        scale = np.sqrt(gram.diagonal())
        scale[scale == 0] = 1.0
    s = 1.0 / scale
    g = gram * np.multiply.outer(s, s)
    # A finite sum means finite entries (an overflowed sum of finite ones takes the exact test).
    if not (math.isfinite(float(g.sum()) + float(rhs.sum()))
            or (np.isfinite(g).all() and np.isfinite(rhs).all())):
        # Overflowed sums (absurd sample rates or values): no answer, and LAPACK's lstsq can
        # loop for ever on NaN input.
        return np.full(rhs.shape, np.nan)
    b = rhs * s
    # LAPACK's gesv (LU with partial pivoting) as np.linalg.solve calls it, without the ~10 µs
    # of its wrapper; info > 0 is the exactly singular matrix np.linalg.solve raises on.
    _, _, x, info = _dgesv(g, b)
    if info != 0:
        x = np.linalg.lstsq(g, b, rcond=None)[0]
    return x * s


_GESV: Any = None


def _dgesv(g: np.ndarray, b: np.ndarray):
    global _GESV
    if _GESV is None:
        from scipy.linalg.lapack import dgesv   # late: scipy.linalg takes ~0.1 s to import
        _GESV = dgesv
    return _GESV(g, b)


_PERM: dict[int, np.ndarray] = {}


def fit_current_model(v: np.ndarray, i: np.ndarray, fs: float, drive_hz: float,
                      mains_hz: tuple[float, ...] = (50.0, 60.0), offset: bool = True,
                      dvdt_v_per_s: np.ndarray | None = None,
                      smoothed: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Fit ``i = C·dV/dt + G·(V - V̄) + I0 + mains`` by robust least squares (see module doc).

    Returns C, G, I0, the fitted mains waveform (to subtract), the rms residual, and
    ``step99_v``: the 99th percentile of the half two-sample step |v[k+1] - v[k-1]|/2
    (every 4th sample), the largest step of the waveform but for spikes; for reuse, ``coef``
    (C, G, I0, then sin and cos per fitted mains frequency, phase 0 at sample 0),
    ``v_mean_v`` (the V̄ of the model: the smoothed V's mean), ``model_rms_a`` and
    ``residual_rms_a`` (rms of C·dV/dt + G·(V - V̄) and of the residual over the kept samples).
    ``dvdt_v_per_s``, when given, is the central-difference dV/dt of ``v`` (as
    :func:`dvdt` computes it), so a derivative taken once per window is reused;
    ``smoothed``, when given, is ``(_smooth3(v), _smooth3(i))`` already computed.

    >>> fs = 20_000.0; t = np.arange(4000) / fs
    >>> v = 100 * np.sin(2 * np.pi * 200 * t)
    >>> i = 2e-6 * 100 * 2 * np.pi * 200 * np.cos(2 * np.pi * 200 * t) + 1e-4 * v   # C dV/dt + G V
    >>> r = fit_current_model(v, i, fs, 200.0)
    >>> round(r["capacitance_f"] * 1e6, 3), round(r["conductance_s"] * 1e4, 3)
    (2.0, 1.0)
    """
    n = v.size
    m = n - 4
    mains = tuple(_mains_terms(drive_hz, mains_hz, n / fs, fs))
    # The regressors, the constant and the target as the rows of one array, samples 2..n-3
    # (central differences at the window's ends would be one-sided: left out), so the normal
    # equations come from one matrix product (3..7 unknowns, far cheaper than an SVD of the
    # design matrix); the cached mains columns enter by blocks. Without the offset (a single
    # ramp: dV/dt constant, an offset indistinguishable from C·dV/dt) the constant row is 0
    # and its equation pinned.
    a = np.empty((4, m))
    dvi, vci, one, yi = a[0], a[1], a[2], a[3]
    if dvdt_v_per_s is not None:
        dvi[:] = dvdt_v_per_s[2:-2]
    else:
        np.subtract(v[3:-1], v[1:-3], out=dvi)
        dvi *= 0.5 * fs
    vs, is3 = smoothed if smoothed is not None else (_smooth3(v), None)
    v_mean = float(vs.sum()) / n
    np.subtract(vs[2:-2], v_mean, out=vci)
    off = 1.0 if offset else 0.0
    one.fill(off)
    yi[:] = (_smooth3(i) if is3 is None else is3)[2:-2]
    k = 3 + 2 * len(mains)
    # a[:3] @ a.T: a product of two different shapes runs as a general product; a @ a.T
    # would be BLAS's symmetric rank-k update, 5x slower on a thin matrix.
    g3 = a[:3] @ a.T                             # (dV/dt, V, 1) x (dV/dt, V, 1, i)
    vv = float(g3[1, 1])
    yy = float(yi @ yi)
    gram = np.empty((k, k))
    rhs = np.empty(k)
    gram[:3, :3] = g3[:, :3]
    gram[2, 2] = m if offset else 1.0
    rhs[:3] = g3[:, 3]
    if mains:
        bt, bb = _mains_block(n, fs, mains)[:2]
        ab = bt @ a.T                            # (mains columns) x (dV/dt, V, 1, i)
        gram[3:, 3:] = bb
        gram[3:, :3] = ab[:, :3]
        gram[:3, 3:] = ab[:, :3].T
        rhs[3:] = ab[:, 3]
    else:
        bt = None

    # Spikes are isolated samples: far from the 3-sample median of the raw current, which a
    # waveform's corners and steps are not. They (and the 2 neighbours the smoothing spreads them
    # to) leave the normal equations by a low-rank downdate.
    ip, ic, inx = i[1:-3], i[2:-2], i[3:-1]
    med = np.minimum(ip, ic)
    hi_ = np.maximum(ip, ic)
    np.minimum(hi_, inx, out=hi_)
    np.maximum(med, hi_, out=med)
    dev = np.abs(np.subtract(ic, med, out=med), out=med)
    sub = dev[::4]
    mad = float(np.partition(sub, sub.size // 2)[sub.size // 2])
    thr = max(8 * 1.4826 * mad, 0.05 * _std(ic)) + 1e-18
    bad = dev > thr
    # Corners (a triangle's vertices, a trapezoid's knees): the sampled derivative and the
    # smoothed current only agree where V is locally smooth; their curvature gives them away.
    d2 = v[3:-1] - v[2:-2]
    d2 -= v[2:-2]
    d2 += v[1:-3]
    np.abs(d2, out=d2)
    step = np.abs(dvi[::4]) * (1.0 / fs)
    k99 = int(0.99 * (step.size - 1))
    step99 = float(np.partition(step, k99)[k99])
    sub2 = d2[::4]
    noise2 = 1.4826 * float(np.partition(sub2, sub2.size // 2)[sub2.size // 2])
    bad |= d2 > max(0.5 * step99, 8 * noise2, 1e-12)
    grown = bad.copy()                           # widen by 2 samples each side (the 3-tap kernels)
    grown[1:] |= bad[:-1]
    grown[:-1] |= bad[1:]
    grown[2:] |= bad[:-2]
    grown[:-2] |= bad[2:]
    out = np.flatnonzero(grown)
    if out.size and m - out.size > k * 4:
        xo = np.empty((k + 1, out.size))        # the left-out rows: dV/dt, V, 1, mains..., i
        np.take(a[:3], out, axis=1, out=xo[:3])
        if bt is not None:
            # From the basis as rows of samples: one cache line per left-out sample, not four.
            xo[3:k] = np.take(_mains_basis(n, fs, mains)[2:-2], out, axis=0).T
        np.take(yi, out, out=xo[k])
        p = xo[:k] @ xo.T                        # two shapes again: a general product
        gram -= p[:, :k]
        rhs -= p[:, k]
        yy -= float(xo[k] @ xo[k])
    else:
        out = out[:0]
    coef = solve_normal(gram, rhs)
    n_keep = m - out.size
    # The kept samples' residual sum of squares from the normal equations: y'y - 2c'r + c'Gc.
    rss = max(yy - 2.0 * float(coef @ rhs) + float(coef @ gram @ coef), 0.0)
    mains_wave = coef[3:] @ _mains_rows(n, fs, mains) if mains else np.zeros(n)
    rms_i = math.sqrt(yy / max(n_keep, 1)) or 1.0
    # Variance of the smoothed V over all n samples (the ends included).
    e0, e1, e2, e3 = vs[0] - v_mean, vs[1] - v_mean, vs[-2] - v_mean, vs[-1] - v_mean
    var_v = (vv + float(e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3)) / n
    cb = coef[:2]
    model_ms = max(float(cb @ gram[:2, :2] @ cb), 0.0) / max(n_keep, 1)
    return {"capacitance_f": float(coef[0]), "conductance_s": float(coef[1]), "i_offset_a": float(coef[2]),
            "mains_wave_a": mains_wave, "mains_hz": list(mains), "var_v": var_v,
            "fit_residual_rel": math.sqrt(rss / max(n_keep, 1)) / rms_i, "step99_v": step99,
            "coef": coef, "v_mean_v": v_mean, "model_rms_a": math.sqrt(model_ms),
            "residual_rms_a": math.sqrt(rss / max(n_keep, 1))}


def _ranges_padded(y: np.ndarray, pad: int, bounds: np.ndarray) -> np.ndarray:
    """:func:`per_cycle_range` of ``y`` padded by ``pad`` copies of y[0] in front and of
    y[-1] behind, without forming the padded copy: an index t of it is y[clip(t - pad)]."""
    if bounds.size < 2:
        return np.zeros(0)
    lo = min(max(int(bounds[0]) - pad, 0), y.size - 1)
    hi = min(max(int(bounds[-1]) - 1 - pad, 0), y.size - 1) + 1
    seg = y[lo:hi]
    starts = np.clip(bounds[:-1] - pad, 0, y.size - 1) - lo
    return np.maximum.reduceat(seg, starts) - np.minimum.reduceat(seg, starts)


def cycle_features(v: np.ndarray, i: np.ndarray, fs: float, cycles: Cycles | None = None,
                   i_clean: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per drive cycle: start time [s from window start], period, Vpp, Ipp (arrays).

    >>> fs = 10_000.0; t = np.arange(5000) / fs
    >>> v = 50 * np.sin(2 * np.pi * 100 * t); i = 1e-6 * np.gradient(v, 1 / fs)
    >>> c = cycle_features(v, i, fs)
    >>> c["vpp_v"].size, round(float(np.median(c["period_s"])), 4), round(float(np.median(c["ipp_a"])), 4)
    (48, 0.01, 0.0627)
    """
    cyc = cycles if cycles is not None else segment_cycles(v, fs)
    if cyc.n_cycles < 1:
        z = np.zeros(0)
        return {"t_s": z, "period_s": z, "vpp_v": z, "ipp_a": z}
    spc = fs / max(cyc.drive_hz, 1e-9)
    ic = i if i_clean is None else i_clean
    # The moving average's ends are padded with its first and last values (as
    # _moving_average does), read in place.
    nav = min(max(1, int(round(spc / 40))), ic.size)
    y = _moving_average(ic, nav, pad=False)
    cr = cyc.crossings_s
    return {"t_s": cr[:-1], "period_s": cr[1:] - cr[:-1],
            "vpp_v": per_cycle_range(v, cyc.bounds), "ipp_a": _ranges_padded(y, (nav - 1) // 2, cyc.bounds)}


def _none_features(v: np.ndarray, i: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {k: None for k in FEATURE_KEYS}
    out.update(drive_on=0.0, drive_steady=0.0, n_cycles=0.0,
               v_mean_v=float(np.mean(v)) if v.size else None, i_mean_a=float(np.mean(i)) if i.size else None)
    return out


def _slow_features(v: np.ndarray, i: np.ndarray, fs: float, mains_hz: tuple[float, ...], min_vpp_v: float,
                   cyc: Cycles) -> dict[str, Any]:
    """A drive slower than two cycles per window (a bender at 1 Hz): no cycle features, but the
    voltage moves enough for the capacitance fit, which needs no complete cycle."""
    out = _none_features(v, i)
    if 2 * cyc.half_amp_v < min_vpp_v or v.size < 64:
        return out
    # Block averages (charge per block for the current) tame the derivative's noise, which at
    # such slow slopes would otherwise bias C low (errors in the regressor).
    lb = max(1, v.size // 256)
    m = v.size // lb * lb
    vd, id_ = v[:m].reshape(-1, lb).mean(axis=1), i[:m].reshape(-1, lb).mean(axis=1)
    fd = fs / lb
    slope = np.diff(vd)
    ramp = float(np.std(slope)) < 0.2 * abs(float(np.mean(slope)))   # one straight ramp
    fit = fit_current_model(vd, id_, fd, fd / 2, mains_hz, offset=not ramp)   # no harmonic near mains
    c, g = fit["capacitance_f"], fit["conductance_s"]
    out.update(drive_on=1.0, drive_steady=0.0, vpp_v=2 * cyc.half_amp_v, capacitance_f=c, conductance_s=g,
               i_offset_a=fit["i_offset_a"], v_rms_v=math.sqrt(fit["var_v"]),
               i_rms_a=_std(id_ - fit["mains_wave_a"]), loss_power_w=float(max(g, 0.0) * fit["var_v"]),
               mains_a=float(np.sqrt(2 * np.mean(fit["mains_wave_a"] ** 2))),
               fit_residual_rel=fit["fit_residual_rel"])
    return out


def window_features(v: np.ndarray, i: np.ndarray, fs: float, mains_hz: tuple[float, ...] = (50.0, 60.0),
                    min_vpp_v: float = 1.0, steady_tol: float = 0.01,
                    derived: dict[str, Any] | None = None) -> dict[str, Any]:
    """All features of one window (see the module docstring for the keys).

    ``derived``, when given (the stage passes ``Window.derived``), receives arrays later
    stages of the same window may reuse instead of recomputing: ``dvdt_v_per_s``
    (:func:`dvdt` of the whole window), ``cycles`` (the window's
    :class:`~piezowatch.models.cycles.Cycles`, once segmented), and when the cycle fit ran ``fit_span`` (first
    and end sample of the complete cycles it covered), ``mains_wave_a`` (the fitted
    mains pickup over that span) and ``current_fit``: the fit for the diagnostics stage
    (:func:`piezowatch.models.diagnostics.fit_from_features`): its ``coef``, ``mains_hz``
    fitted (of ``mains_considered_hz``), ``span``, ``v_mean_span_v``, ``model_rms_a``,
    ``residual_rms_a``, ``mains_wave_span_a`` (= ``mains_wave_a``), the window's ``n``,
    ``fs``, ``v_sum`` and its V and i smoothed by the fit's 3-tap kernel (``v_smooth``,
    ``i_smooth``). A value that overflowed (absurd
    sample rate or samples) is None, never NaN or inf.
    """
    out = _window_features(v, i, fs, mains_hz, min_vpp_v, steady_tol, derived)
    for k, x in out.items():
        if x is not None and not math.isfinite(x):
            out[k] = None
    return out


def _window_features(v: np.ndarray, i: np.ndarray, fs: float, mains_hz: tuple[float, ...], min_vpp_v: float,
                     steady_tol: float, derived: dict[str, Any] | None) -> dict[str, Any]:
    v = np.asarray(v, dtype=np.float64)
    i = np.asarray(i, dtype=np.float64)
    # The sums give the means and, being finite, tell that every sample is (an overflow of
    # huge finite samples falls back to the exact test).
    sv, si = float(v.sum()), float(i.sum())
    finite = math.isfinite(sv + si) or (bool(np.all(np.isfinite(v))) and bool(np.all(np.isfinite(i))))
    if v.size != i.size or v.size < 16 or not finite:
        return _none_features(v[np.isfinite(v)], i[np.isfinite(i)])
    cyc = _segment(v, fs, 0.1, min_vpp_v)       # v is float64 and finite (above)
    if derived is not None:
        derived["cycles"] = cyc
    if cyc.n_cycles < 2:
        return _slow_features(v, i, fs, mains_hz, min_vpp_v, cyc)
    b0, b1 = int(cyc.bounds[0]), int(cyc.bounds[-1])
    bounds = cyc.bounds - b0
    vs, is_ = v[b0:b1], i[b0:b1]
    hz = cyc.drive_hz
    dv = smoothed = None
    if derived is not None:
        dv = derived["dvdt_v_per_s"] = dvdt(v, fs)
        # V and i smoothed over the whole window, for the diagnostics stage too; the span's
        # smoothing is the same inside it (a 3-tap kernel), its end samples kept unsmoothed.
        sv3, si3 = _smooth3(v), _smooth3(i)
        smoothed = (sv3[b0:b1].copy(), si3[b0:b1].copy())
        for x, raw in zip(smoothed, (vs, is_)):
            x[0], x[-1] = raw[0], raw[-1]
    # The span's central differences at its ends reach into the window: the same numbers.
    fit = fit_current_model(vs, is_, fs, hz, mains_hz, dvdt_v_per_s=None if dv is None else dv[b0:b1],
                            smoothed=smoothed)
    if derived is not None:
        derived["fit_span"], derived["mains_wave_a"] = (b0, b1), fit["mains_wave_a"]
        derived["current_fit"] = {
            "n": v.size, "fs": fs, "span": (b0, b1), "mains_considered_hz": tuple(mains_hz),
            "mains_hz": tuple(fit["mains_hz"]), "coef": fit["coef"], "v_mean_span_v": fit["v_mean_v"],
            "v_sum": sv, "v_smooth": sv3, "i_smooth": si3, "mains_wave_span_a": fit["mains_wave_a"],
            "model_rms_a": fit["model_rms_a"], "residual_rms_a": fit["residual_rms_a"]}
    i_clean = is_ - fit["mains_wave_a"]
    sub = Cycles(bounds, cyc.crossings_s - b0 / fs, cyc.mid_v, cyc.half_amp_v)
    per = cycle_features(vs, is_, fs, sub, i_clean=i_clean)
    vpp_c, per_c = per["vpp_v"], per["period_s"]
    # Sampling cuts a sharp peak short, by a cycle-to-cycle varying amount: the 90th
    # percentile over the cycles is near the true peak, still immune to a few spikes.
    vs_sorted, ps = np.sort(vpp_c), np.sort(per_c)
    vpp = _q(vs_sorted, 0.9)
    ipp = _median(per["ipp_a"])
    lo, hi = _q(vs_sorted, 0.02), _q(vs_sorted, 0.98)
    plo, phi, pmed = _q(ps, 0.02), _q(ps, 0.98), _q(ps, 0.5)
    # Sampling misses a sharp peak by up to half a sample's slope: allow for it. The fit's
    # 99th percentile of the half two-sample step |v[k+1] - v[k-1]|/2, doubled: a two-sample
    # step, twice a one-sample step, the allowance wanted.
    slack_v = 2.0 * fit["step99_v"]
    steady = (hi - lo) <= steady_tol * vpp + slack_v and (phi - plo) <= max(steady_tol * pmed, 1.5 / fs)
    c, g = fit["capacitance_f"], fit["conductance_s"]
    vrms = math.sqrt(fit["var_v"])
    mw = fit["mains_wave_a"]
    return {"drive_on": 1.0, "drive_steady": 1.0 if steady else 0.0, "drive_hz": float(round(hz, 6)),
            "n_cycles": float(cyc.n_cycles), "vpp_v": vpp,
            "shape_factor": float(round(vrms / (vpp / 2), 3)) if vpp > 0 else None,
            "ipp_a": ipp, "capacitance_f": c, "conductance_s": g, "i_offset_a": fit["i_offset_a"],
            "tan_delta": float(g / (2 * np.pi * hz * c)) if c > 0 else None,
            "loss_power_w": float(max(g, 0.0) * fit["var_v"]),
            "v_mean_v": sv / v.size, "i_mean_a": si / i.size,
            "v_rms_v": vrms, "i_rms_a": _std(i_clean),
            "mains_a": math.sqrt(2 * float(mw @ mw) / mw.size), "fit_residual_rel": fit["fit_residual_rel"]}


def dvdt(v: np.ndarray, fs: float) -> np.ndarray:
    """dV/dt [V/s] by central differences, one-sided at the ends (``np.gradient(v) * fs``).

    >>> dvdt(np.array([0.0, 1.0, 4.0, 9.0]), 10.0)
    array([10., 20., 40., 50.])
    """
    d = np.empty(v.size)
    np.subtract(v[2:], v[:-2], out=d[1:-1])
    d[1:-1] *= 0.5 * fs
    d[0], d[-1] = (v[1] - v[0]) * fs, (v[-1] - v[-2]) * fs
    return d


def _section(ctx: Any, name: str) -> dict[str, Any]:
    """``ctx.config["models"][name]`` (the fleet's layout), or ``ctx.config[name]``."""
    conf = (getattr(ctx, "config", None) or {}) if ctx is not None else {}
    models = conf.get("models") if isinstance(conf.get("models"), dict) else conf
    return dict(models.get(name) or {})


class FeatureStage:
    """Pipeline stage ``features``: writes :data:`FEATURE_KEYS` (module docstring) into the record.

    Config (``ctx.config["models"]["features"]``): ``mains_hz`` (list, default [50, 60]),
    ``min_vpp_v`` (1.0), ``steady_tol`` (0.01). Stateless.
    """

    name = "features"

    def __init__(self, ctx: Any = None):
        cfg = _section(ctx, "features")
        self.mains_hz = tuple(float(x) for x in cfg.get("mains_hz", (50.0, 60.0)))
        self.min_vpp_v = float(cfg.get("min_vpp_v", 1.0))
        self.steady_tol = float(cfg.get("steady_tol", 0.01))

    def process(self, window: Window, record: dict[str, Any], ctx: Any) -> None:
        record.update(window_features(window.voltage_v, window.current_a, window.sample_rate_hz,
                                      self.mains_hz, self.min_vpp_v, self.steady_tol,
                                      getattr(window, "derived", None)))

    def to_dict(self) -> dict[str, Any]:
        return {}

    def load(self, state: dict[str, Any]) -> None:
        pass
