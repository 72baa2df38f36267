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
  ch. 3/6; DOMAIN.md "physics in one page"), refitted once without samples
  whose residual is beyond 6 robust sigmas (spikes). The current is filtered
  by a 3-tap kernel matching the central difference's response on V to
  second order, so the sampled derivative does not bias C.
- ``tan_delta = G/(2π f C)`` and ``loss_power_w = G·var(V)``, the in-phase
  (dissipated) power; for a sine it equals (π/4)·tan δ·f·C·Vpp² (thesis 1.5).
- ``v_mean_v``, ``i_mean_a`` (all samples), ``v_rms_v``, ``i_rms_a`` (ac, over
  the cycles), ``mains_a`` (amplitude of the removed mains pickup),
  ``fit_residual_rel`` (rms residual / rms current).

Every key is present in every record (None when there is no drive).

>>> import numpy as np
>>> fs = 20_000.0
>>> t = np.arange(10_000) / fs
>>> ph = (100.0 * t) % 1.0
>>> v = 200 * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)          # 0..200 V triangle, 100 Hz
>>> i = 1.0e-6 * np.gradient(v, 1 / fs) + 0.004 * np.sin(2 * np.pi * 50 * t)
>>> f = window_features(v, i, fs)
>>> f["drive_hz"], round(f["vpp_v"]), round(f["ipp_a"], 4), round(f["capacitance_f"] * 1e6, 4), f["shape_factor"]
(100.0, 200, 0.08, 1.0, 0.577)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from piezowatch.models.cycles import Cycles, per_cycle_range, segment_cycles
from piezowatch.models.window import Window

FEATURE_KEYS = ("drive_on", "drive_steady", "drive_hz", "n_cycles", "vpp_v", "shape_factor", "ipp_a",
                "capacitance_f", "conductance_s", "i_offset_a", "tan_delta", "loss_power_w", "v_mean_v",
                "i_mean_a", "v_rms_v", "i_rms_a", "mains_a", "fit_residual_rel")

_K3 = np.array([1 / 6, 2 / 3, 1 / 6])  # matches the central difference to 2nd order


def _smooth3(x: np.ndarray) -> np.ndarray:
    y = np.convolve(x, _K3, mode="same")
    y[0], y[-1] = x[0], x[-1]
    return y


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    c = np.cumsum(np.concatenate(([0.0], x)))
    y = (c[n:] - c[:-n]) / n
    pad = n - 1
    return np.concatenate((np.full(pad // 2, y[0]), y, np.full(pad - pad // 2, y[-1])))


def _mains_terms(drive_hz: float, mains_hz: tuple[float, ...], span_s: float, fs: float) -> list[float]:
    """Mains frequencies that no drive harmonic comes close to (else they are not separable)."""
    out = []
    res = max(3.0 / span_s, 3.0)
    for m in mains_hz:
        k = np.arange(1, int(fs / 2 / drive_hz) + 1)
        if np.min(np.abs(k * drive_hz - m)) > res and m < fs / 2:
            out.append(m)
    return out


def _solve(a: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    aw = a * w[:, None]
    gram = aw.T @ a
    rhs = aw.T @ y
    try:
        return np.linalg.solve(gram, rhs)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(gram, rhs, rcond=None)[0]


def fit_current_model(v: np.ndarray, i: np.ndarray, fs: float, drive_hz: float,
                      mains_hz: tuple[float, ...] = (50.0, 60.0)) -> dict[str, Any]:
    """Fit ``i = C·dV/dt + G·(V - V̄) + I0 + mains`` by robust least squares (see module doc).

    Returns C, G, I0, the fitted mains waveform (to subtract), the rms residual.

    >>> fs = 20_000.0; t = np.arange(4000) / fs
    >>> v = 100 * np.sin(2 * np.pi * 200 * t)
    >>> i = 2e-6 * 100 * 2 * np.pi * 200 * np.cos(2 * np.pi * 200 * t) + 1e-4 * v   # C dV/dt + G V
    >>> r = fit_current_model(v, i, fs, 200.0)
    >>> round(r["capacitance_f"] * 1e6, 3), round(r["conductance_s"] * 1e4, 3)
    (2.0, 1.0)
    """
    n = v.size
    dv = np.gradient(v) * fs
    vs = _smooth3(v)
    isf = _smooth3(i)
    vac = vs - vs.mean()
    t = np.arange(n) / fs
    cols = [dv, vac, np.ones(n)]
    mains = _mains_terms(drive_hz, mains_hz, n / fs, fs)
    for m in mains:
        cols += [np.sin(2 * np.pi * m * t), np.cos(2 * np.pi * m * t)]
    a = np.column_stack(cols)
    scale = np.sqrt(np.mean(a * a, axis=0))
    scale[scale == 0] = 1.0
    an = a / scale
    # Central differences at the window's ends use one-sided steps: leave them out.
    w = np.ones(n)
    w[:2] = w[-2:] = 0.0
    # Normal equations on scaled columns: 5..7 well-conditioned unknowns, 20x faster than an SVD.
    coef = _solve(an, isf, w)
    res = isf - an @ coef
    use = w > 0
    mad = np.median(np.abs(res[use] - np.median(res[use])))
    # Floor at 1 % of the rms current: only spikes go, never the corners of a waveform.
    sigma = max(1.4826 * mad, 0.01 * float(np.sqrt(np.mean(isf * isf)))) + 1e-18
    keep = use & (np.abs(res) < 6 * sigma)
    if keep.sum() > a.shape[1] * 4:
        coef = _solve(an, isf, keep.astype(np.float64))
        res = isf - an @ coef
    else:
        keep = use
    coef = coef / scale
    mains_wave = a[:, 3:] @ coef[3:] if mains else np.zeros(n)
    rms_i = float(np.sqrt(np.mean((isf[keep] - isf[keep].mean()) ** 2))) or 1.0
    return {"capacitance_f": float(coef[0]), "conductance_s": float(coef[1]), "i_offset_a": float(coef[2]),
            "mains_wave_a": mains_wave, "mains_hz": mains, "var_v": float(np.mean(vac * vac)),
            "fit_residual_rel": float(np.sqrt(np.mean(res[keep] ** 2)) / rms_i)}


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
    ic = _moving_average(ic, max(1, int(round(spc / 40))))
    return {"t_s": cyc.crossings_s[:-1], "period_s": cyc.periods_s,
            "vpp_v": per_cycle_range(v, cyc.bounds), "ipp_a": per_cycle_range(ic, cyc.bounds)}


def _none_features(v: np.ndarray, i: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {k: None for k in FEATURE_KEYS}
    out.update(drive_on=0.0, drive_steady=0.0, n_cycles=0.0,
               v_mean_v=float(np.mean(v)) if v.size else None, i_mean_a=float(np.mean(i)) if i.size else None)
    return out


def window_features(v: np.ndarray, i: np.ndarray, fs: float, mains_hz: tuple[float, ...] = (50.0, 60.0),
                    min_vpp_v: float = 1.0, steady_tol: float = 0.01) -> dict[str, Any]:
    """All features of one window (see the module docstring for the keys)."""
    v = np.asarray(v, dtype=np.float64)
    i = np.asarray(i, dtype=np.float64)
    if v.size != i.size or v.size < 16 or not (np.all(np.isfinite(v)) and np.all(np.isfinite(i))):
        return _none_features(v[np.isfinite(v)], i[np.isfinite(i)])
    cyc = segment_cycles(v, fs, min_vpp_v=min_vpp_v)
    if cyc.n_cycles < 2:
        return _none_features(v, i)
    b0, b1 = int(cyc.bounds[0]), int(cyc.bounds[-1])
    bounds = cyc.bounds - b0
    vs, is_ = v[b0:b1], i[b0:b1]
    hz = cyc.drive_hz
    fit = fit_current_model(vs, is_, fs, hz, mains_hz)
    i_clean = is_ - fit["mains_wave_a"]
    sub = Cycles(bounds, cyc.crossings_s - b0 / fs, cyc.mid_v, cyc.half_amp_v)
    per = cycle_features(vs, is_, fs, sub, i_clean=i_clean)
    vpp_c, per_c = per["vpp_v"], per["period_s"]
    # Sampling cuts a sharp peak short, by a cycle-to-cycle varying amount: the 90th
    # percentile over the cycles is near the true peak, still immune to a few spikes.
    vpp = float(np.percentile(vpp_c, 90))
    ipp = float(np.median(per["ipp_a"]))
    lo, hi = np.percentile(vpp_c, [2, 98])
    plo, phi = np.percentile(per_c, [2, 98])
    # Sampling misses a sharp peak by up to half a sample's slope: allow for it.
    slack_v = 2.0 * float(np.percentile(np.abs(np.diff(vs)), 99))
    steady = (hi - lo) <= steady_tol * vpp + slack_v and (phi - plo) <= max(steady_tol * np.median(per_c), 1.5 / fs)
    c, g = fit["capacitance_f"], fit["conductance_s"]
    vrms = float(np.std(vs))
    mw = fit["mains_wave_a"]
    return {"drive_on": 1.0, "drive_steady": 1.0 if steady else 0.0, "drive_hz": float(round(hz, 6)),
            "n_cycles": float(cyc.n_cycles), "vpp_v": vpp,
            "shape_factor": float(round(vrms / (vpp / 2), 3)) if vpp > 0 else None,
            "ipp_a": ipp, "capacitance_f": c, "conductance_s": g, "i_offset_a": fit["i_offset_a"],
            "tan_delta": float(g / (2 * np.pi * hz * c)) if c > 0 else None,
            "loss_power_w": float(max(g, 0.0) * fit["var_v"]),
            "v_mean_v": float(np.mean(v)), "i_mean_a": float(np.mean(i)),
            "v_rms_v": vrms, "i_rms_a": float(np.std(i_clean)),
            "mains_a": float(np.sqrt(2 * np.mean(mw * mw))), "fit_residual_rel": fit["fit_residual_rel"]}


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
                                      self.mains_hz, self.min_vpp_v, self.steady_tol))

    def to_dict(self) -> dict[str, Any]:
        return {}

    def load(self, state: dict[str, Any]) -> None:
        pass
