"""Calibrating the displacement-from-current models (:mod:`.current_model`) from a recording
with a displacement channel, and the figures the thesis judges them by.

The identification follows the thesis' order (seed 000, sec. 4.1.2 and 4.3.2):

1. the **static part** from the holds (the voltage still, its mean and its swing, for ``HOLD_MIN_S`` or longer, its
   first ``HOLD_GUARD_S`` left out while the dielectric relaxes): there the actuator does
   not move, so the current is the DC conductance and the meter's offset, ``i = G V + I0``
   (eq. 4.8), a linear fit; without a hold, ``G = 0`` and ``I0`` the mean current (a
   periodic drive returns its charge);
2. the **stroke per charge** ``a`` (eq. 4.9), by least squares of the displacement on the
   static part's charge, over chunks of ``CHUNK_S`` with their own offsets (so an error of
   the offset does not pile up over the recording);
3. the **motion part**: a tanh network of ``(i, V)`` fitted to what the measured velocity
   departs from the static part's, both smoothed by the same ``SMOOTH_S`` boxcar (the
   displacement differentiated is noisy; one linear filter on both keeps their relation).
   Its size and L2 penalty are chosen on the held-out tail of the recording: a network that
   does not lower the held-out error by a tenth (``NET_GAIN``) is left out, and the model
   is the charge model.

The Power Loss Model takes ``R`` and ``I0`` from the same holds and fits ``c1`` and ``a``
(eq. 4.6) by a bounded scalar search with ``a`` by least squares inside.

Figures (:func:`hysteresis_frac`, :func:`drift_frac`, :func:`pp_error_frac`): the thesis'
hysteresis is the width of the loop of the reached against the wanted displacement over
the full scale (< 2 %, sec. 4.5), its drift the creep of a held position over the full
scale (about 1 %); here the estimate plays the wanted displacement's part.

>>> t = np.arange(2000) / 100.0
>>> d_true = np.sin(2 * np.pi * 0.1 * t)
>>> d_est = np.sin(2 * np.pi * 0.1 * t - 0.01)       # lags by 0.01 rad: a loop 1 % wide
>>> round(hysteresis_frac(d_true, d_est), 3)
0.01
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d, uniform_filter1d

from piezowatch.models import mlp
from piezowatch.models.calibrated import FitError
from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.models.current_model import K_SHAPE, ActuatorCurrentModel, PowerLossModel, plm_charging_current

HOLD_MIN_S, HOLD_GUARD_S = 5.0, 2.0      # a hold: the voltage still this long; its start left out
HOLD_SLEW = 1e-3                          # still: slower than this fraction of the voltage's range a second,
HOLD_SWING = 0.01                         # and within this fraction of it over 0.1 s
HOLD_LEVELS = 0.05                        # G needs holds at levels this fraction of the range apart (std)
CHUNK_S = 2.0                             # the stroke-per-charge fit's chunks
SMOOTH_S = 0.02                           # the motion fit's boxcar
MAX_TRAIN = 10_000                        # samples the network is fitted on (evenly spread)
CANDIDATES = ((3, 1e-2), (3, 1.0))        # (units, L2 penalty) of the motion network
NET_GAIN = 0.9                            # a network is kept if it cuts the held-out error by a tenth
WINDOW_S = 0.5                            # the monitor's window, for the peak-to-peak figure


class CalibrationError(FitError):
    """The segments cannot calibrate the model; the message says what they lack."""


def _usable(segments: list[Segment]) -> list[Segment]:
    if not segments:
        raise CalibrationError("no segments to calibrate from")
    segs = [s for s in segments if s.disp_m is not None and s.n_samples >= 2]
    if not segs:
        raise CalibrationError("the recording has no displacement channel: displacement cannot be calibrated")
    for s in segs:
        for name, x in (("voltage", s.v_v), ("current", s.i_a), ("displacement", s.disp_m)):
            if np.shape(x) != (s.n_samples,) or not np.all(np.isfinite(x)):
                raise CalibrationError(f"{s.actuator}: the {name} channel holds a value that is not finite"
                                       " or has another length than the voltage")
    return segs


def hold_mask(v: np.ndarray, fs: float) -> np.ndarray:
    """Samples of holds: runs of ``HOLD_MIN_S`` or more where the voltage is still, less each
    run's first ``HOLD_GUARD_S``."""
    v = np.asarray(v, float)
    h = max(int(round(0.25 * fs)), 1)
    m = uniform_filter1d(v, 2 * h)
    k = np.arange(m.size)
    slew = np.abs(m[np.minimum(k + h, m.size - 1)] - m[np.maximum(k - h, 0)]) * fs / (2 * h)
    span = max(float(np.ptp(v)), 1e-9)
    w = max(int(round(0.1 * fs)), 1)         # a fast drive's mean is still too: its swing is not
    swing = maximum_filter1d(v, w) - minimum_filter1d(v, w)
    still = np.concatenate([[False], (slew < HOLD_SLEW * span) & (swing < HOLD_SWING * span), [False]])
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    out = np.zeros(len(v), bool)
    for start, end in zip(edges[::2], edges[1::2]):
        if end - start >= HOLD_MIN_S * fs:
            out[start + int(round(HOLD_GUARD_S * fs)):end] = True
    return out


def static_part(segs: list[Segment]) -> tuple[float, float, int]:
    """(G [S], I0 [A], samples of holds) from the holds, or (0, mean current, 0) without one."""
    vs, cs = [], []
    for s in segs:
        m = hold_mask(s.v_v, s.sample_rate_hz)
        vs.append(np.asarray(s.v_v, float)[m])
        cs.append(np.asarray(s.i_a, float)[m])
    v, i = np.concatenate(vs), np.concatenate(cs)
    if v.size < 100:
        return 0.0, float(np.mean(np.concatenate([s.i_a for s in segs]))), 0
    span = float(np.ptp(np.concatenate([s.v_v for s in segs])))
    if np.std(v) < HOLD_LEVELS * span:          # one hold level: the offset, not the conductance
        return 0.0, float(np.mean(i)), int(v.size)
    g, i0 = np.linalg.lstsq(np.column_stack([v, np.ones_like(v)]), i, rcond=None)[0]
    return float(g), float(i0), int(v.size)


def _chunked(x: np.ndarray, fs: float) -> np.ndarray:
    """``x`` less its mean over each chunk of ``CHUNK_S``."""
    n = max(int(round(CHUNK_S * fs)), 1)
    k = np.arange(x.size) // n
    means = np.bincount(k, weights=x) / np.bincount(k)
    return x - means[k]


def stroke_per_charge(segs: list[Segment], velocity_per_a) -> float:
    """``a`` [m/C]: the displacement over ``∫ velocity_per_a(segment) dt``, chunk by chunk."""
    num = den = 0.0
    for s in segs:
        q = _chunked(np.cumsum(velocity_per_a(s)) / s.sample_rate_hz, s.sample_rate_hz)
        d = _chunked(np.asarray(s.disp_m, float), s.sample_rate_hz)
        num, den = num + float(q @ d), den + float(q @ q)
    if not den > 0:
        raise CalibrationError("the actuator did not move in the recording: no stroke per charge to fit")
    return num / den


def displacement_error(segs: list[Segment], model) -> float:
    """RMS over chunks of the chunk-centred displacement error, over the displacement's range."""
    err, scale = [], []
    for s in segs:
        d_est = model.displacement(s.v_v, s.i_a, s.sample_rate_hz)
        err.append(_chunked(np.asarray(s.disp_m, float) - d_est, s.sample_rate_hz))
        scale.append(np.ptp(s.disp_m))
    return float(np.sqrt(np.mean(np.concatenate(err) ** 2)) / max(max(scale), 1e-30))


def hysteresis_frac(d_true: np.ndarray, d_est: np.ndarray, n_bins: int = 20) -> float:
    """The loop's widest vertical gap between rising and falling estimates over the true
    range, the error's linear trend in time (drift) taken away first, holds left out."""
    d_true, d_est = np.asarray(d_true, float), np.asarray(d_est, float)
    e = d_true - d_est
    t = np.arange(e.size, dtype=float)
    e = e - np.polyval(np.polyfit(t, e, 1), t)
    slope = np.gradient(uniform_filter1d(d_est, max(e.size // 500, 1)))
    rising = slope > 0
    lo, hi = np.percentile(d_est, [5, 95])
    k = np.clip(((d_est - lo) / max(hi - lo, 1e-30) * n_bins).astype(int), -1, n_bins)
    k[np.abs(slope) < 0.05 * np.max(np.abs(slope))] = -1        # holds: neither branch
    gaps = [0.0]
    for b in range(n_bins):
        up, down = (k == b) & rising, (k == b) & ~rising
        if up.sum() >= 5 and down.sum() >= 5:
            gaps.append(abs(float(e[up].mean() - e[down].mean())))
    return max(gaps) / max(float(np.ptp(d_true)), 1e-30)


def drift_frac(d_true: np.ndarray, d_est: np.ndarray, full_scale_m: float) -> float:
    """How far the estimate's error moved over the span (a hold), over the full scale."""
    e = np.asarray(d_true, float) - np.asarray(d_est, float)
    n = max(e.size // 20, 1)
    return float(abs(e[-n:].mean() - e[:n].mean()) / full_scale_m)


def pp_error_frac(d_true: np.ndarray, d_est: np.ndarray, fs: float, window_s: float = WINDOW_S) -> float:
    """Median over windows of |peak-to-peak estimated / true - 1| (what ``disp_pp_*`` carry)."""
    n = max(int(round(window_s * fs)), 2)
    m = (min(len(d_true), len(d_est)) // n) * n
    t, e = np.reshape(d_true[:m], (-1, n)), np.reshape(d_est[:m], (-1, n))
    ok = np.ptp(t, axis=1) > 0.05 * np.ptp(d_true)
    if not ok.any():
        return math.nan
    return float(np.median(np.abs(np.ptp(e, axis=1)[ok] / np.ptp(t, axis=1)[ok] - 1.0)))


def _split(segs: list[Segment], held_out_frac: float) -> tuple[list[Segment], list[Segment]]:
    if not 0.0 <= held_out_frac < 1.0:
        raise ValueError(f"held_out_frac must be in [0, 1), got {held_out_frac!r}")
    if held_out_frac == 0.0:
        return segs, segs
    parts = [s.split(held_out_frac) for s in segs]
    fit = [p[0] for p in parts if p[0].n_samples >= 2]
    held = [p[1] for p in parts if p[1].n_samples >= 2 and np.ptp(p[1].disp_m) > 0]
    return fit, held or fit


def _smooth(x: np.ndarray, fs: float) -> np.ndarray:
    return uniform_filter1d(np.asarray(x, float), max(int(round(SMOOTH_S * fs)), 1))


def motion_data(segs: list[Segment], base: ActuatorCurrentModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs (i, V), measured velocity, the static part's velocity), smoothed alike and
    thinned to ``MAX_TRAIN`` samples evenly spread."""
    xs, vel, v_s = [], [], []
    for s in segs:
        fs = s.sample_rate_hz
        i_sm, v_sm = _smooth(s.i_a, fs), _smooth(s.v_v, fs)
        xs.append(np.column_stack([i_sm, v_sm]))
        vel.append(_smooth(np.gradient(np.asarray(s.disp_m, float)) * fs, fs))
        v_s.append(base.static_velocity(v_sm, i_sm))
    x, y, b = np.concatenate(xs), np.concatenate(vel), np.concatenate(v_s)
    step = max(x.shape[0] // MAX_TRAIN, 1)
    return x[::step], y[::step], b[::step]


def _base_model(segs: list[Segment]) -> tuple[ActuatorCurrentModel, int]:
    g, i0, n_hold = static_part(segs)
    a = stroke_per_charge(segs, lambda s: np.asarray(s.i_a, float) - g * np.asarray(s.v_v, float) - i0)
    v_all = np.concatenate([s.v_v for s in segs])
    i_all = np.concatenate([s.i_a for s in segs])
    v_s = np.concatenate([a * (_smooth(s.i_a, s.sample_rate_hz) - g * s.v_v - i0) for s in segs])
    v_ref = float(np.percentile(np.abs(v_s), 99))
    if not v_ref > 0:
        raise CalibrationError("the actuator did not move in the recording: no velocity range to fit")
    base = ActuatorCurrentModel(a, g, i0, v_ref, None, True, K_SHAPE, (float(v_all.min()), float(v_all.max())),
                                (float(i_all.min()), float(i_all.max())))
    return base, n_hold


def acm_candidates(fit_segs: list[Segment], base: ActuatorCurrentModel) -> dict[str, ActuatorCurrentModel]:
    """The charge model, residual motion networks of :data:`CANDIDATES`, and the thesis' form."""
    x, vel, v_s = motion_data(fit_segs, base)
    out = {"static": base}
    for units, alpha in CANDIDATES:
        net = mlp.fit_mlp(x, vel - v_s, hidden=units, alpha=alpha)
        out[f"net{units}_alpha{alpha:g}"] = _replace(base, net, True)
    out["thesis_2x1"] = _replace(base, mlp.fit_mlp(x, vel, hidden=1, alpha=1e-4), False)
    return out


def _replace(base: ActuatorCurrentModel, net: mlp.TanhNet, residual: bool) -> ActuatorCurrentModel:
    return ActuatorCurrentModel(base.a_m_per_c, base.g_s, base.i0_a, base.v_ref_m_per_s, net, residual,
                                base.k_shape, base.v_range_v, base.i_range_a)


def _figures(segs: list[Segment], model) -> dict[str, float]:
    d = [np.asarray(s.disp_m, float) for s in segs]
    est = [model.displacement(s.v_v, s.i_a, s.sample_rate_hz) for s in segs]
    pp = [pp_error_frac(a, b, s.sample_rate_hz) for a, b, s in zip(d, est, segs)]
    return {"held_out_disp_err_frac": displacement_error(segs, model),
            "held_out_pp_err_frac": float(np.nanmedian(pp)) if np.isfinite(pp).any() else math.nan,
            "held_out_hysteresis_frac": max(hysteresis_frac(a, b) for a, b in zip(d, est))}


def fit_acm(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """The Actuator Current Model of one actuator (``Fit.model == "acm"``): its static part
    from the holds, ``a`` by chunks, the motion network chosen on the held-out tail."""
    fit_segs, held = _split(_usable(segments), held_out_frac)
    base, n_hold = _base_model(fit_segs)
    cands = acm_candidates(fit_segs, base)
    errs = {name: displacement_error(held, m) for name, m in cands.items()}
    best = min(errs, key=errs.get)
    if errs[best] > NET_GAIN * errs["static"]:     # a network must earn its place
        best = "static"
    model = cands[best]
    report = {**_figures(held, model), "hold_samples": float(n_hold),
              "net_units": float(model.net.n_units if model.net is not None else 0),
              "thesis_form": float(best == "thesis_2x1")}
    report.update({f"{name}_disp_err_frac": e for name, e in errs.items()})
    return Fit("acm", model.params(), report)


def fit_plm(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """The Power Loss Model (``Fit.model == "plm"``): ``R`` and ``I0`` from the holds, ``c1``
    by a bounded search over 10^3..10^10 1/A with ``a`` by chunks inside."""
    fit_segs, held = _split(_usable(segments), held_out_frac)
    g, i0, n_hold = static_part(fit_segs)
    r = 1.0 / g if g > 0 else 1e18          # no measurable leakage: an open circuit

    def model_of(log_c1: float) -> PowerLossModel:
        c1 = 10.0 ** log_c1
        a = stroke_per_charge(fit_segs, lambda s: plm_charging_current(np.asarray(s.v_v, float),
                                                                       np.asarray(s.i_a, float), r, c1, i0))
        return PowerLossModel(a, r, c1, i0)

    from scipy.optimize import minimize_scalar     # here: a monitor process never needs it

    res = minimize_scalar(lambda x: displacement_error(fit_segs, model_of(x)), bounds=(3.0, 10.0),
                          method="bounded", options={"xatol": 0.05})
    model = model_of(float(res.x))
    report = {**_figures(held, model), "hold_samples": float(n_hold),
              "no_c1_disp_err_frac": displacement_error(held, model_of(-30.0))}
    return Fit("plm", model.params(), report)
