"""Charge self-sensing: the displacement from the integrated current, compensated (Ivan et al. 2009).

Source: I. A. Ivan, M. Rakotondrabe, P. Lutz, N. Chaillet, "Quasistatic displacement
self-sensing method for cantilevered piezoelectric actuators", Rev. Sci. Instrum. 80,
065102 (2009), doi:10.1063/1.3142486 (docs/physics.md, [I09]). A free actuator's charge is proportional to its displacement
(their eq. 3, ``Q = α·δ``; thesis 1.3 says the same of stacks), so integrating the
current gives the displacement, hysteresis and creep included, once what the charge holds
besides ``α·δ`` is taken off (their eqs. 7-9)::

    δ_est = (1/α)·∫(i − i_bias − V/R) dt − k*·V/(τ s + 1)

- ``i_bias``: the current monitor's bias (offset) current, a ramp once integrated;
- ``V/R``: the leakage through the insulation resistance, which moves nothing;
- ``k*/(τ s + 1)``: dielectric absorption, a charge following V through a first-order
  lag (their eq. 9: ``k_s``, τ = 57 s) that moves nothing.

**Identification** (:func:`fit`) is step by step as in their section III, from a
recording with a displacement channel, quasi-static steps (holds at several voltages)
being what separates the terms:

A. bias and B. leakage: the mean current over the settled part of each hold is
   ``i_bias + V/R``; a line through the holds' (V, i) gives both (one level only: their
   sum as one offset, which is all that level needs);
C. α from the short-time increments of the compensated charge against those of the
   displacement (over 50 ms the absorption has not moved: their "immediately after the
   step");
D. absorption: the residual ``Q/α − δ`` against ``V`` through ``1/(τ s + 1)``, k* by least
   squares at each τ, τ by a bounded search;
then A-D once more with the absorption current known (the holds' means no longer need to
wait for it to settle).

**Drift control.** A bias mismatch ε integrates without bound (1 nA is 16 µm an hour on a
16 m/C bender); over a monitor's months no calibration is that good. Below
``1/drift_tau_s`` the estimate is therefore pulled to the static one, ``g·V`` (g the
calibrated displacement per volt): a complementary filter, ``δ = δ_est +
LP(g(V) − δ_est)`` (g(V) the calibration's static curve, quadratic in V), which bounds the error of a mismatch ε at ``ε·drift_tau_s/α`` while
the charge still carries everything faster (hysteresis, creep, the drive).

>>> p = {"alpha_c_per_m": 1.0 / 16.0, "i_bias_a": 2e-9, "r_leak_ohm": 2e10, "da_gain_m_per_v": 0.0,
...      "da_tau_s": 50.0, "static_poly": np.array([0.0, 1.6e-6, 0.0])}
>>> ss = SelfSensing(p, drift_tau_s=float("inf"))
>>> fs = 100.0; v = np.concatenate([np.zeros(100), np.linspace(0, 50, 100), np.full(800, 50.0)])
>>> i = 0.1e-6 * np.gradient(v, 1 / fs) + 2e-9 + v / 2e10       # C = 100 nF, a = 16 m/C
>>> d = ss.update(v, i, fs)
>>> round(float(d[-1] * 1e6), 2)                                 # 16 m/C x 100 nF x 50 V
80.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.signal import lfilter

from piezowatch.models.calibrated import FitError
from piezowatch.models.calibration_data import Fit, Segment

DEFAULTS: dict[str, Any] = {"drift_tau_s": 300.0, "valid_margin_frac": 0.1}
HOLD_BLOCK_S = 1.0          # holds are found in blocks of this length
INCREMENT_S = 0.05          # step C: increments short against any absorption time
REPORT_HZ = 10.0            # the held-out error is read at 10 Hz (the paper's sampling)


def charge(i: np.ndarray, fs: float, q0: float = 0.0) -> np.ndarray:
    """The charge [C] at each sample of the current ``i`` [A], from ``q0`` at the edge before
    the first: the trapezoid rule, centred on the samples (a plain running sum is half a
    sample late: on a 5 Hz triangle at 2 kHz, 0.25 % of its swing)."""
    return q0 + (np.cumsum(i) - 0.5 * i) / fs


def _lag(x: np.ndarray, fs: float, tau_s: float, y0: float) -> tuple[np.ndarray, float]:
    """``x`` through ``1/(τ s + 1)`` (exact for x held over each sample), starting at ``y0``."""
    a = math.exp(-1.0 / (fs * tau_s))
    y, zf = lfilter([1.0 - a], [1.0, -a], x, zi=[a * y0])
    return y, float(y[-1])


@dataclass
class SelfSensing:
    """The compensated charge integrator; state JSON-serialisable (:meth:`to_dict`).

    Parameters
    ----------
    params
        The calibration (:func:`fit`): ``alpha_c_per_m`` (charge per displacement α [C/m]),
        ``i_bias_a`` [A], ``r_leak_ohm`` [Ω] (inf: none), ``da_gain_m_per_v`` (k* [m/V]),
        ``da_tau_s`` (τ [s]), ``static_poly`` (the static displacement [m] as a polynomial
        in V, highest power first, ``np.polyval``; the drift control's anchor).
    drift_tau_s
        Time constant of the drift control [s]; inf turns it off.
    """

    params: dict[str, Any]
    drift_tau_s: float = 300.0
    q_c: float | None = None        # compensated charge at the last sample [C] (None: not started)
    da_m: float = 0.0               # the absorption lag's output at the last sample [m]
    drift_m: float = 0.0            # the drift control's low-passed correction [m]

    def start(self, v0: float) -> None:
        """Begin at rest at ``v0``: the static displacement, the absorption settled."""
        p = self.params
        self.q_c = p["alpha_c_per_m"] * (float(np.polyval(p["static_poly"], v0)) + p["da_gain_m_per_v"] * v0)
        self.da_m, self.drift_m = p["da_gain_m_per_v"] * v0, 0.0

    def update(self, v: np.ndarray, i: np.ndarray, fs: float, i_loss: np.ndarray | float = 0.0) -> np.ndarray:
        """The displacement estimate [m] at each of the samples ``v`` [V], ``i`` [A];
        ``i_loss``: the in-phase (dielectric loss) current the features measured, of which
        the share ``loss_share`` moves nothing."""
        p = self.params
        v, i = np.asarray(v, np.float64), np.asarray(i, np.float64)
        if self.q_c is None:
            self.start(float(v[0]))
        i_c = i - p["i_bias_a"] - v / p["r_leak_ohm"] - p.get("loss_share", 0.0) * i_loss
        q = charge(i_c, fs, self.q_c)
        self.q_c = float(q[-1] + 0.5 * i_c[-1] / fs)     # at the edge after the last sample
        da, da_end = _lag(p["da_gain_m_per_v"] * v, fs, p["da_tau_s"], self.da_m / 1.0)
        self.da_m = da_end
        d = q / p["alpha_c_per_m"] - da
        if math.isfinite(self.drift_tau_s):
            corr, self.drift_m = _lag(np.polyval(p["static_poly"], v) - d, fs, self.drift_tau_s, self.drift_m)
            d = d + corr
        return d

    def to_dict(self) -> dict[str, Any]:
        return {"q_c": self.q_c, "da_m": self.da_m, "drift_m": self.drift_m}

    def load(self, state: dict[str, Any]) -> None:
        self.q_c, self.da_m, self.drift_m = state.get("q_c"), state.get("da_m", 0.0), state.get("drift_m", 0.0)


# --------------------------------------------------------------------------- identification

def _blocks(x: np.ndarray, m: int) -> np.ndarray:
    k = x.size // m
    return x[:k * m].reshape(k, m)


def _holds(seg: Segment, i_extra: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(mean V, mean i) of the settled hold blocks: V still within 1 % of the range over a
    block; the first half of each hold is left out unless the absorption current is known
    (``i_extra``, taken off the current)."""
    m = max(int(HOLD_BLOCK_S * seg.sample_rate_hz), 1)
    vb = _blocks(seg.v_v, m)
    ib = _blocks(seg.i_a - (0.0 if i_extra is None else i_extra), m)
    span = max(float(np.ptp(seg.v_v)), 1e-9)
    held = np.ptp(vb, axis=1) < 0.01 * span
    keep = np.zeros_like(held)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], held.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        keep[(a + (b - a) // 2 if i_extra is None else a + 1):b] = True   # a block after the ramp
    return vb[keep].mean(axis=1), ib[keep].mean(axis=1)


def _bias_leak(segs: list[Segment], extra: list[np.ndarray] | None) -> tuple[float, float, str]:
    """Steps A and B: (i_bias, R, what was identified) from the holds of every segment."""
    parts = [_holds(s, None if extra is None else e) for s, e in zip(segs, extra or [None] * len(segs))]
    v = np.concatenate([p[0] for p in parts])
    i = np.concatenate([p[1] for p in parts])
    span = max(float(np.ptp(np.concatenate([s.v_v for s in segs]))), 1e-9)
    if v.size >= 4 and np.ptp(v) > 0.2 * span:
        slope, bias = np.polyfit(v, i, 1)
        if slope > 0:
            return float(bias), float(1.0 / slope), "bias+leak"
        return float(np.mean(i - 0.0)), math.inf, "bias"
    # one level (or none): the offset at it is bias and leakage together
    offset = float(np.mean(i)) if v.size else float(np.mean(np.concatenate([s.i_a for s in segs])))
    return offset, math.inf, "offset"


def _charge(seg: Segment, bias: float, r: float) -> np.ndarray:
    return charge(seg.i_a - bias - seg.v_v / r, seg.sample_rate_hz)


def _alpha(segs: list[Segment], qs: list[np.ndarray], losses: list[np.ndarray]) -> tuple[float, float]:
    """Step C: α [C/m] and its relative standard error, from 50 ms increments outside a
    periodic drive (``losses``: its in-phase current, 0 elsewhere)."""
    dq, dd = [], []
    for s, q, loss in zip(segs, qs, losses):
        m = max(int(INCREMENT_S * s.sample_rate_hz), 1)
        quiet = ~np.any(_blocks(loss, m) != 0.0, axis=1)
        quiet = quiet[1:] & quiet[:-1]
        dq.append(np.diff(_blocks(q, m).mean(axis=1))[quiet])
        dd.append(np.diff(_blocks(s.disp_m, m).mean(axis=1))[quiet])
    x, y = np.concatenate(dd), np.concatenate(dq)
    ax = np.abs(x)
    moving = ax >= 0.5 * float(np.percentile(ax, 99.5)) if x.size else ax > 0
    if not np.any(moving) or not float(np.max(ax)) > 0:
        raise FitError("the displacement never moves: no stroke to calibrate against")
    # a first alpha robust to an increment the current clipped in (a rail, a jump), then least
    # squares over the increments it explains
    alpha = float(np.median(y[moving] / x[moving]))
    resid = y - alpha * x
    keep = np.abs(resid) <= 6.0 * 1.4826 * float(np.median(np.abs(resid[moving]))) + 6.0 * float(np.std(resid))
    # increments of the holds are the displacement's noise alone: in the regressor they would
    # bias alpha low (errors in variables), so only those that move beyond 5 sigma of it count
    keep &= ax > 5.0 * 1.4826 * float(np.median(ax))
    sxx = float(x[keep] @ x[keep])
    alpha = float(x[keep] @ y[keep]) / sxx
    resid = y - alpha * x
    resid = resid[keep]
    rel = math.sqrt(float(resid @ resid) / max(int(keep.sum()) - 1, 1) / sxx) / abs(alpha)
    return alpha, rel


def _absorption(segs: list[Segment], qs: list[np.ndarray], alpha: float,
                qls: list[np.ndarray]) -> tuple[float, float, float, float]:
    """Step D: (k* [m/V], τ [s], and the corrections of the bias [A] and of the leakage
    conductance [S]) from the residual ``Q/α − δ`` against V through 1/(τ s + 1), with the
    ramps a bias or leakage error leaves (``t``, ``∫V dt``) fitted beside it: k* and the
    corrections by least squares at each τ, τ by a bounded search."""
    dec = [(max(int(s.sample_rate_hz / REPORT_HZ), 1)) for s in segs]
    res = [_blocks(q / alpha - s.disp_m, m).mean(axis=1) for s, q, m in zip(segs, qs, dec)]
    vs = [_blocks(s.v_v, m).mean(axis=1) for s, m in zip(segs, dec)]
    fs = [s.sample_rate_hz / m for s, m in zip(segs, dec)]
    longest = max(s.n_samples / s.sample_rate_hz for s in segs)
    fixed = [np.concatenate([np.arange(v.size) / f for v, f in zip(vs, fs)]),
             np.concatenate([np.cumsum(v) / f for v, f in zip(vs, fs)])]
    fixed += [np.concatenate([np.full(x.size, float(j == k)) for j, x in enumerate(res)])  # an offset each
              for k in range(len(res))]
    loss = np.concatenate([_blocks(ql, m).mean(axis=1) for ql, m in zip(qls, dec)])
    if np.any(loss):
        fixed.append(loss / alpha)
    y = np.concatenate(res)

    def solve(log_tau: float) -> tuple[np.ndarray, float]:
        lagged = np.concatenate([_lag(v, f, math.exp(log_tau), float(v[0]))[0] for v, f in zip(vs, fs)])
        a = np.column_stack([lagged] + fixed)
        coef, *_ = np.linalg.lstsq(a, y, rcond=None)
        e = y - a @ coef
        return coef, float(e @ e)

    lo, hi = math.log(0.5), math.log(max(0.5 * longest, 1.0))
    best = minimize_scalar(lambda lt: solve(lt)[1], bounds=(lo, hi), method="bounded", options={"xatol": 0.01})
    coef, sse = solve(best.x)
    base = np.linalg.lstsq(np.column_stack(fixed), y, rcond=None)
    sse0 = float(np.sum((y - np.column_stack(fixed) @ base[0]) ** 2))
    if not sse < 0.98 * sse0:     # no absorption the data can tell from noise
        coef = np.concatenate([[0.0], base[0]])
    return float(coef[0]), math.exp(best.x), alpha * float(coef[1]), alpha * float(coef[2])


def _loss_current(v: np.ndarray, i: np.ndarray, fs: float) -> tuple[np.ndarray | None, Any]:
    """The in-phase current ``G·(V − V̄)`` of the features' capacitor fit of one window
    (None when the window has no steady drive to fit)."""
    from piezowatch.models.features import window_features
    f = window_features(v, i, fs)
    if not f.drive_steady or not f.conductance_s or f.v_mean_v is None or f.n_cycles < 2:
        return None, f
    return f.conductance_s * (v - f.v_mean_v), f


def _loss_series(s: Segment) -> np.ndarray:
    """The in-phase current of each 0.5 s window's fit, as the pipeline's windows have it."""
    m = int(0.5 * s.sample_rate_hz)
    out = np.zeros(s.n_samples)
    for k in range(s.n_samples // m):
        sl = slice(k * m, (k + 1) * m)
        i_loss, _ = _loss_current(s.v_v[sl], s.i_a[sl], s.sample_rate_hz)
        if i_loss is not None:
            out[sl] = i_loss
    return out


def _loss_share(segs: list[Segment], losses: list[np.ndarray], p: dict[str, float]) -> float:
    """Step C' (the paper's sinusoidal alternative of C): within the windows of a periodic
    drive, at full rate, the share of the in-phase (loss) charge that moves nothing, by least
    squares of ``Q − α·δ`` on it, each window's mean taken off. A dielectric loss by
    domain-wall motion moves the actuator (0), a conduction loss does not (1)."""
    num = den = 0.0
    for s, loss in zip(segs, losses):
        m = int(0.5 * s.sample_rate_hz)
        for k in np.flatnonzero(np.any(_blocks(loss, m) != 0.0, axis=1)):
            sl = slice(k * m, (k + 1) * m)
            v, i = s.v_v[sl], s.i_a[sl]
            y = charge(i - p["i_bias_a"] - v / p["r_leak_ohm"], s.sample_rate_hz) - p["alpha_c_per_m"] * s.disp_m[sl]
            x = charge(loss[sl], s.sample_rate_hz)
            y, x = y - y.mean(), x - x.mean()
            num, den = num + float(x @ y), den + float(x @ x)
    return float(np.clip(num / den, 0.0, 1.0)) if den > 0 else 0.0


def _refine(segs: list[Segment], tau0: float, qls: list[np.ndarray]) -> tuple[dict[str, float], float]:
    """Step E: every term at once, by least squares on the raw charge ``∫i dt`` (10 Hz)::

        ∫i dt = α·δ + i_bias·t + (1/R)·∫V dt + α·k*·V/(τ s + 1) + s·∫i_loss dt + an offset per segment

    (``i_loss`` the in-phase current of a periodic drive's windows, ``s`` the share of it
    that moves nothing: 0 for a loss by domain-wall motion, 1 for a conduction loss)

    linear at each τ, τ searched within a decade of step D's. A-D give the start and the
    check; this is where bias and leakage, which both ramp the charge, are told apart by
    the voltage levels, and where the absorption's current in the holds is no bias."""
    dec = [(max(int(s.sample_rate_hz / REPORT_HZ), 1)) for s in segs]
    fs = [s.sample_rate_hz / m for s, m in zip(segs, dec)]
    qraw = [_blocks(charge(s.i_a, s.sample_rate_hz), m).mean(axis=1) for s, m in zip(segs, dec)]
    vs = [_blocks(s.v_v, m).mean(axis=1) for s, m in zip(segs, dec)]
    ds = [_blocks(s.disp_m, m).mean(axis=1) for s, m in zip(segs, dec)]
    cols = [np.concatenate(ds), np.concatenate([np.arange(v.size) / f for v, f in zip(vs, fs)]),
            np.concatenate([np.cumsum(v) / f for v, f in zip(vs, fs)])]
    cols += [np.concatenate([np.full(x.size, float(j == k)) for j, x in enumerate(vs)]) for k in range(len(vs))]
    loss = np.concatenate([_blocks(ql, m).mean(axis=1) for ql, m in zip(qls, dec)])
    if np.any(loss):
        cols.append(loss)
    y = np.concatenate(qraw)

    def solve(log_tau: float) -> tuple[np.ndarray, float]:
        lagged = np.concatenate([_lag(v, f, math.exp(log_tau), float(v[0]))[0] for v, f in zip(vs, fs)])
        a = np.column_stack(cols[:3] + [lagged] + cols[3:])
        coef, *_ = np.linalg.lstsq(a, y, rcond=None)
        e = y - a @ coef
        return coef, float(e @ e)

    centre = math.log(tau0)
    best = minimize_scalar(lambda lt: solve(lt)[1], bounds=(centre - 2.3, centre + 2.3), method="bounded",
                           options={"xatol": 0.005})
    coef, _ = solve(best.x)
    alpha = float(coef[0])
    share = float(np.clip(coef[-1], 0.0, 1.0)) if np.any(loss) else 0.0
    return {"alpha_c_per_m": alpha, "i_bias_a": float(coef[1]), "loss_share": share,
            "r_leak_ohm": 1.0 / float(coef[2]) if coef[2] > 0 else math.inf,
            "da_gain_m_per_v": float(coef[3]) / alpha, "da_tau_s": math.exp(best.x)}, alpha


def identify(segs: list[Segment]) -> dict[str, Any]:
    """Steps A-D (module docstring), then E (:func:`_refine`); the calibration's parameters."""
    losses = [_loss_series(s) for s in segs]
    qls = [charge(loss, s.sample_rate_hz) for loss, s in zip(losses, segs)]
    bias, r, steps = _bias_leak(segs, None)
    qs = [_charge(s, bias, r) for s in segs]
    alpha, alpha_rel = _alpha(segs, qs, losses)
    k, tau, _, _ = _absorption(segs, qs, alpha, qls)
    params = {"alpha_c_per_m": alpha, "i_bias_a": bias, "r_leak_ohm": r, "da_gain_m_per_v": k, "da_tau_s": tau,
              "loss_share": 0.0}
    if steps == "bias+leak":    # levels enough to tell bias from leakage: all terms at once
        params, _ = _refine(segs, tau, qls)
        steps += "+refined"
    if any(np.any(loss) for loss in losses):
        params["loss_share"] = _loss_share(segs, losses, params)
        steps += "+loss"
    v = np.concatenate([s.v_v for s in segs])
    d = np.concatenate([s.disp_m for s in segs])
    g = float(np.polyfit(v, d, 1)[0]) if np.ptp(v) > 0 else 0.0
    # the static curve the drift control holds to: quadratic, so a C(V) that rises with |V|
    # (a ferroelectric's) is no drift; its offset is the sensor's zero, not the actuator's: 0
    static = np.polyfit(v, d, 2) if np.ptp(v) > 0 else np.zeros(3)
    static[-1] = 0.0
    return {**params, "disp_per_volt_m_per_v": g, "static_poly": static, "alpha_rel_sigma": alpha_rel, "v_min_v": float(v.min()),
            "v_max_v": float(v.max()),
            "steps": steps + "+alpha" + ("+absorption" if params["da_gain_m_per_v"] else "")}


def held_out_error(params: dict[str, Any], segs: list[Segment], drift_tau_s: float,
                   starts: list[int] | None = None) -> dict[str, float]:
    """The estimate against the measured displacement on ``segs``, read at 10 Hz: the error's
    peak-to-peak over the displacement's range (the paper's 0.55 %) and its rms [m].
    ``starts``: the error is read from this sample of each segment on (the held-out tail),
    the integration running from the segment's start, as it does in operation."""
    errs, spans = [], []
    for s, k in zip(segs, starts or [0] * len(segs)):
        i_loss = _loss_series(s) if params.get("loss_share") else 0.0
        est = SelfSensing(dict(params), drift_tau_s).update(s.v_v, s.i_a, s.sample_rate_hz, i_loss)
        m = max(int(s.sample_rate_hz / REPORT_HZ), 1)
        e, d = _blocks(est[k:] - s.disp_m[k:], m).mean(axis=1), _blocks(s.disp_m[k:], m).mean(axis=1)
        if e.size < 2:
            continue
        errs.append(e - np.mean(e))
        spans.append(float(np.ptp(d)))
    if not errs:
        return {}
    e = np.concatenate(errs)
    span = max(spans)
    return {"disp_err_pp_frac": float(max(np.ptp(x) for x in errs) / span) if span > 0 else math.inf,
            "disp_err_rms_m": float(np.sqrt(np.mean(e * e))), "disp_range_m": span}


def fit(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """The self-sensing calibration of one actuator (registry entry ``self_sensing``):
    identified on each segment's first part, its error read on the held-out tail."""
    segs = [s for s in segments if s.disp_m is not None]
    parts = [s.split(held_out_frac) for s in segs]
    train = [a for a, _ in parts if a.n_samples >= 10 * HOLD_BLOCK_S * a.sample_rate_hz]
    if not train:
        raise FitError("needs 10 s of voltage, current and displacement at least")
    params = identify(train)
    report = held_out_error(params, segs, DEFAULTS["drift_tau_s"], [a.n_samples for a, _ in parts])
    return Fit("self_sensing", params, report)


# --------------------------------------------------------------------------- the pipeline's estimator

def _mains_free(i: np.ndarray, inputs: Any) -> np.ndarray:
    """The current less the features' fitted mains pickup (on the interior samples; the two
    end samples take their neighbours'): 0.5 mA of 50 Hz pickup is 60 nm on a stack."""
    from piezowatch.models.features import WindowFeatures
    try:
        fit = inputs[WindowFeatures].fit
    except KeyError:
        return i
    if fit is None or fit.mains.size != i.size - 2:
        return i
    mains = np.concatenate([fit.mains[:1], fit.mains, fit.mains[-1:]])
    return i - mains


class SelfSensingEstimator:
    """The ``displacement`` stage's estimator for a ``self_sensing`` calibration
    (:mod:`piezowatch.models.displacement`): one :class:`SelfSensing` integrator, restarted
    at rest after a discontinuity (a gap's charge is unknown)."""

    def __init__(self, params: dict[str, Any], config: dict[str, Any]):
        self.params = params
        self.margin = float(config.get("valid_margin_frac", DEFAULTS["valid_margin_frac"]))
        self.ss = SelfSensing(params, float(config.get("drift_tau_s", DEFAULTS["drift_tau_s"])))

    def estimate(self, window: Any, inputs: Any) -> tuple[np.ndarray, float | None, bool]:
        """(displacement at the samples [m], sigma of its peak-to-peak [m], inputs within the
        calibration's voltage range)."""
        v = window.channels["voltage"]
        i = _mains_free(window.channels["current"], inputs)
        if window.after_discontinuity:
            self.ss.q_c = None
        d = self.ss.update(v, i, window.sample_rate_hz, _loss_of(inputs, v))
        p = self.params
        pp = float(np.ptp(d))
        sigma = pp * p["alpha_rel_sigma"]
        noise = _current_noise(inputs)
        if noise is not None:   # the window's integrated noise, a random walk over its samples
            walk = noise * math.sqrt(v.size) / window.sample_rate_hz / abs(p["alpha_c_per_m"])
            sigma = math.hypot(sigma, math.sqrt(2.0) * walk)
        span = p["v_max_v"] - p["v_min_v"]
        lo, hi = p["v_min_v"] - self.margin * span, p["v_max_v"] + self.margin * span
        return d, sigma, bool(float(np.min(v)) >= lo and float(np.max(v)) <= hi)

    def to_dict(self) -> dict[str, Any]:
        return self.ss.to_dict()

    def load(self, state: dict[str, Any]) -> None:
        self.ss.load(state)


def _loss_of(inputs: Any, v: np.ndarray) -> np.ndarray | float:
    """The in-phase current of the features' fit of this window (0 without one)."""
    from piezowatch.models.features import WindowFeatures
    try:
        f = inputs[WindowFeatures]
    except KeyError:
        return 0.0
    if not f.drive_steady or not f.conductance_s or f.v_mean_v is None:
        return 0.0
    return f.conductance_s * (v - f.v_mean_v)


def _current_noise(inputs: Any) -> float | None:
    from piezowatch.models.features import WindowFeatures
    try:
        return inputs[WindowFeatures].current_noise_a
    except KeyError:
        return None
