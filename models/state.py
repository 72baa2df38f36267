"""One physical state per actuator: temperature, capacitance and thermal model, estimated together.

Many causes move the measured capacitance C (docs/physics.md, "Telling causes apart"):
temperature, the drive amplitude, wear, a depolarisation, a drop-out. They differ in
their dynamics, and the temperature has its own: the thermal model driven by the
measured loss power (:mod:`piezowatch.models.thermal`). So the state is estimated by one
extended Kalman filter over

=========  ==============================================================  ========
``rise``   temperature above ambient [°C]                                  thermal model
``u``      non-thermal log change of C since commissioning (wear, steps)   slow random walk
``b``      amplitude dependence of C, ``C ∝ 1 + b·Vpp`` [1/V]               constant
``ρ, λ``   ln R_th [°C/W], ln τ [s]                                        constant
=========  ==============================================================  ========

with one measurement per steady window, ``ln C = c_sig + ln(1 + α·rise) + u +
ln(1 + b·Vpp) − ln(1 + b·V_sig)``: ``α`` the capacitance's temperature coefficient
(descriptor ``ipp_temp_coeff_per_c``, thesis 6.1: 0.49 %/°C), ``c_sig`` and ``V_sig`` the
reference of the drive signature (frequency, waveform, offset) met first. A new signature
takes its reference from the state then, so the estimate is continuous across a drive
change; a known one reads the temperature directly again.

The filter tells the causes apart by what each can do:

- the temperature follows the model: it cannot jump, cannot fall below ambient (the
  estimate is projected onto rise ≥ 0), and after an idle gap of several τ it is at
  ambient whatever R_th was; its uncertainty grows with what is unknown (R_th, τ, the
  transient's shape), so the measurement leads where the model is weak;
- an innovation beyond ``gate_sigma`` that the model cannot explain is no temperature:
  with the drive amplitude unchanged it is a step of ``u`` (a depolarisation lowers C a
  few % in seconds while P is steady), with the amplitude changed a step of ``b``; the
  step goes on while the innovations keep its sign beyond ``tail_sigma`` (its tail);
- wear moves ``u`` slowly while driven (``wear_sigma_per_sqrt_h``), and between
  sessions (``restart_sigma``): the first window after an idle gap, when the model knows
  the temperature, reads it (``cold_start`` = 1);
- a C off by more than a factor ``reject_ratio`` (a broken wire, a short) is no
  reading at all: the state follows the model (``temp_measured`` 0, its σ growing).

Record keys: ``temp_c``, ``temp_rise_c``, ``temp_rise_sigma_c``, ``temp_measured``,
``temp_implausible`` (1: the window's C was not temperature: rejected, or a step),
``temp_rise_thesis_c`` (thesis ch. 6: (Ipp/Ipp0 − 1)/k, Ipp0 per drive signature),
``cap_nonthermal_frac`` (e^u − 1) and ``cap_nonthermal_sigma_frac``, ``cap_step_frac``
(non-thermal change of C over the last ``step_window_s``), ``cap_innovation_z``,
``cap_amp_coeff_per_v`` and its ``_sigma``, ``cold_start`` (a restart with the model at
ambient), ``warm_restart``, ``wear_reading`` (a restart after an idle stretch with the
temperature known to ``known_sigma_c``: the wear stage reads u there),
``baseline_capacitance_f`` (commissioning C), ``baseline_t_ns``, ``thermal_tau_s``,
``thermal_tau_sigma_s``, ``thermal_resistance_c_per_w`` and its ``_sigma`` (None until
identified to ``identified_sigma`` in log), ``predicted_steady_temp_c``,
``time_to_max_temp_s``, ``overheat_predicted``, ``linear_limit_c`` (curie_c − 50),
``curie_margin_c``, ``max_temp_c``.

Config (``[models.state]``): ``mode`` (capacitance | thesis: which one is ``temp_c``),
``cap_temp_coeff_per_c`` (default the descriptor's ``ipp_temp_coeff_per_c``),
``gate_sigma`` (4), ``tail_sigma`` (0.75: a step goes on while the surprise keeps its
sign beyond this), ``reject_ratio`` (1.5), ``model_error`` (0.3), ``wear_sigma_per_sqrt_h``
(0.005), ``restart_sigma`` (0.003), ``meas_floor`` (2e-4), ``cold_rise_c`` (0.5), ``known_sigma_c`` (0.5),
``step_window_s`` (30), ``overheat_horizon_s`` (600).

>>> from piezowatch.models.descriptor import Descriptor
>>> est = Estimator(Params.from_descriptor(Descriptor(ambient_c=25.0, thermal_tau_s=300.0)))
>>> c0, t = 2.5e-6, 0
>>> for k in range(600):                              # 5 min of heating towards +40 °C
...     t += 500_000_000
...     rise = 40 * (1 - math.exp(-t / 3e11))
...     out = est.update(t, dict(capacitance_f=c0 * (1 + 0.0049 * rise), capacitance_sigma_f=1e-10,
...                              loss_power_w=0.5, vpp_v=200.0, drive_hz=100.0, shape_factor=0.577,
...                              v_mean_v=100.0, drive_on=1.0, drive_steady=1.0, ipp_a=0.2))
>>> round(out["temp_rise_c"], 1), round(rise, 1), out["temp_measured"]
(25.2, 25.3, 1.0)
>>> for k in range(4):                                # C falls 3 % in 2 s at steady power
...     t += 500_000_000
...     out = est.update(t, dict(capacitance_f=c0 * (1 + 0.0049 * rise) * (1 - 0.0075 * (k + 1)),
...                              capacitance_sigma_f=1e-10, loss_power_w=0.5, vpp_v=200.0, drive_hz=100.0,
...                              shape_factor=0.577, v_mean_v=100.0, drive_on=1.0, drive_steady=1.0, ipp_a=0.2))
>>> round(out["temp_rise_c"], 1), round(out["cap_step_frac"], 3)   # no cooling: a step of C
(25.3, -0.03)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models import thermal
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.features import WindowFeatures
from piezowatch.monitor.stages import Product

RISE, U, B, RHO, LAM = range(5)
DEFAULTS: dict[str, Any] = {"mode": "capacitance", "gate_sigma": 4.0, "tail_sigma": 0.75, "reject_ratio": 1.5, "model_error": 0.3,
                            "wear_sigma_per_sqrt_h": 0.005, "restart_sigma": 0.003, "meas_floor": 2e-4,
                            "cold_rise_c": 0.5, "known_sigma_c": 0.5, "step_window_s": 30.0, "overheat_horizon_s": 600.0,
                            "identified_sigma": 0.35}
MODES = ("capacitance", "thesis")


@dataclass(frozen=True)
class Params:
    """What the filter knows of the actuator before it sees it (descriptor and config)."""

    alpha: float = 0.0049
    ipp_coeff: float = 0.0049
    ambient_c: float = 25.0
    max_temp_c: float | None = None
    curie_c: float | None = None
    tau_prior_s: float = 300.0
    tau_prior_sigma: float = 1.0          # in ln τ: the descriptor's value is known to 0.3
    rth_prior: float = 50.0
    rth_prior_sigma: float = 1.5
    b_prior_sigma: float = 0.3 / 200.0    # large-signal C within ±30 % at 200 V
    hz_tol: float = 0.02
    shape_tol: float = 0.03
    amp_tol: float = 0.003                # |Δ ln Vpp| that counts as an amplitude change
    cfg: tuple = ()

    def get(self, key: str) -> Any:
        return dict(self.cfg).get(key, DEFAULTS[key])

    @classmethod
    def from_descriptor(cls, d: Descriptor, cfg: dict[str, Any] | None = None) -> "Params":
        cfg = {**DEFAULTS, **(cfg or {})}
        if cfg["mode"] not in MODES:
            raise ValueError(f"[models.state] mode must be one of {MODES}, got {cfg['mode']!r}")
        k = float(d.ipp_temp_coeff_per_c or 0.0049)
        tau = d.thermal_tau_s
        return cls(alpha=float(cfg.get("cap_temp_coeff_per_c", k)), ipp_coeff=k, ambient_c=float(d.ambient_c),
                   max_temp_c=d.max_temp_c, curie_c=d.curie_c, tau_prior_s=float(tau or 300.0),
                   tau_prior_sigma=0.3 if tau else 1.0,
                   b_prior_sigma=0.3 / float(d.rated_voltage_v or 200.0), cfg=tuple(sorted(cfg.items())))


@dataclass(frozen=True)
class PhysicalState(Product):
    temp_c: float
    temp_rise_c: float
    temp_rise_sigma_c: float
    temp_measured: float
    temp_implausible: float
    temp_rise_thesis_c: float | None
    cap_nonthermal_frac: float
    cap_nonthermal_sigma_frac: float
    cap_step_frac: float
    cap_innovation_z: float | None
    cap_amp_coeff_per_v: float
    cap_amp_coeff_sigma_per_v: float
    cold_start: float
    warm_restart: float
    wear_reading: float
    baseline_capacitance_f: float | None
    baseline_t_ns: int | None
    thermal_tau_s: float | None
    thermal_tau_sigma_s: float | None
    thermal_resistance_c_per_w: float | None
    thermal_resistance_sigma_c_per_w: float | None
    predicted_steady_temp_c: float | None
    time_to_max_temp_s: float | None
    overheat_predicted: float
    linear_limit_c: float | None
    curie_margin_c: float | None
    max_temp_c: float | None


@dataclass
class FilterState:
    """Everything the estimator carries between windows (JSON-serialisable)."""

    x: list[float] | None = None
    p: list[list[float]] | None = None
    alt: list | None = None             # [x, p] of the other branch after a data gap (drive ran on)
    t_ns: int | None = None             # event time the estimate is at
    power_w: float = 0.0                # loss power since then (the drive's, 0 when off)
    driven: bool = False
    last_vpp: float | None = None
    sigs: list[dict[str, float]] = field(default_factory=list)
    baseline: dict[str, float] | None = None
    u_hist: list[list[float]] = field(default_factory=list)   # [t_ns, u] over step_window_s
    stepping: float = 0.0               # sign of a step of u in progress, 0 when none
    restart: str | None = None          # "idle" or "gap": a restart not measured yet


def _amplitude(feat: dict[str, Any]) -> float:
    """The drive amplitude C's dependence is fitted against: the rms-based one when there
    are cycles (it does not jitter with the sampling of the peaks), else the swing."""
    return float(feat.get("v_amp_v") or feat["vpp_v"])


def _mixture(branches: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of an equal mixture of Gaussians (what is known before a branch wins)."""
    xs = np.array([b[0] for b in branches])
    mean = xs.mean(axis=0)
    cov = sum(b[1] + np.outer(b[0] - mean, b[0] - mean) for b in branches) / len(branches)
    return mean, cov


class Estimator:
    """The extended Kalman filter of the module docstring, one window at a time."""

    def __init__(self, params: Params, state: FilterState | None = None):
        self.p = params
        self.st = state or FilterState()

    # -- the filter's pieces -----------------------------------------------------------
    def _init(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        x = np.array([0.0, 0.0, 0.0, math.log(p.rth_prior), math.log(p.tau_prior_s)])
        cov = np.diag([0.5 ** 2, 1e-10, p.b_prior_sigma ** 2, p.rth_prior_sigma ** 2, p.tau_prior_sigma ** 2])
        return x, cov

    def _predict(self, x: np.ndarray, cov: np.ndarray, dt_s: float, power_w: float, restart: bool):
        s = thermal.step(x[RISE], x[RHO], x[LAM], power_w, dt_s)
        f = np.eye(5)
        f[RISE, RISE], f[RISE, RHO], f[RISE, LAM] = s.phi, s.d_ln_rth, s.d_ln_tau
        x = x.copy()
        x[RISE] = s.rise_c
        q = np.zeros(5)
        q[RISE] = (self.p.get("model_error") * s.shape_sigma_c) ** 2 + 1e-6 * dt_s
        q[U] = self.p.get("wear_sigma_per_sqrt_h") ** 2 * dt_s / 3600.0 * (power_w > 0)
        if restart:
            q[U] += self.p.get("restart_sigma") ** 2
        q[B] = (1e-3 * self.p.b_prior_sigma) ** 2 * dt_s
        q[RHO] = q[LAM] = 1e-4 * dt_s / 3600.0
        return x, f @ cov @ f.T + np.diag(q)

    def _branches(self, dt: float, gap: bool, restart: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """The state predicted to now. Over a gap in the data nobody knows whether the drive
        ran on (a monitor outage) or stopped (a driver restart), so the two stay apart, as
        two hypotheses, until a measurement says which one holds (:meth:`_pick`)."""
        st = self.st
        x, cov = np.array(st.x), np.array(st.p)
        # The drive stopped over a gap: a session ended, and wear since shows as over an idle.
        out = [self._predict(x, cov, dt, 0.0 if gap else st.power_w, restart or gap)]
        if gap and st.power_w > 0:
            out.append(self._predict(x, cov, dt, st.power_w, False))
        elif st.alt is not None:
            out.append(self._predict(np.array(st.alt[0]), np.array(st.alt[1]), dt, 0.0, restart))
        return out

    def _pick(self, branches, y: float, sig: dict[str, float], vpp: float, r: float):
        """The branch under which the measurement ``y`` is likeliest. When it is the first (the
        drive stopped over the gap), the restart is one after an idle stretch."""
        def loglik(b):
            h, jac = self._h(b[0], sig, vpp)
            s = float(jac @ b[1] @ jac) + r
            return -0.5 * ((y - h) ** 2 / s + math.log(s))
        best = max(range(len(branches)), key=lambda k: loglik(branches[k]))
        if best == 0 and self.st.restart == "gap":
            self.st.restart = "idle"
        return branches[best]

    def _signature(self, feat: dict[str, Any], x: np.ndarray, y: float, create: bool = True):
        """The drive signature's reference, and whether it is new (a new one starts from the
        state: continuity); None when unknown and not to be created."""
        hz, shape = float(feat.get("drive_hz") or 0.0), float(feat.get("shape_factor") or 0.0)
        vpp = _amplitude(feat)
        offset = float(feat.get("v_mean_v") or 0.0) / float(feat["vpp_v"])
        for sig in self.st.sigs:
            if (abs(hz / sig["hz"] - 1.0) <= self.p.hz_tol if sig["hz"] and hz else sig["hz"] == hz) \
                    and abs(shape - sig["shape"]) <= self.p.shape_tol and abs(offset - sig["offset"]) <= 0.05:
                return sig, False
        if not create:
            return None, False
        c0 = y - math.log1p(self.p.alpha * x[RISE]) - x[U]
        sig = {"hz": hz, "shape": shape, "offset": offset, "vpp": vpp, "c0": c0,
               "ipp0": float(feat["ipp_a"]) / (1.0 + self.p.ipp_coeff * x[RISE]) if feat.get("ipp_a") else 0.0}
        self.st.sigs = (self.st.sigs + [sig])[-16:]
        return sig, True

    def _h(self, x: np.ndarray, sig: dict[str, float], vpp: float) -> tuple[float, np.ndarray]:
        a, b, v0 = self.p.alpha, x[B], sig["vpp"]
        h = sig["c0"] + math.log1p(a * x[RISE]) + x[U] + math.log1p(b * vpp) - math.log1p(b * v0)
        jac = np.zeros(5)
        jac[RISE], jac[U], jac[B] = a / (1.0 + a * x[RISE]), 1.0, vpp / (1.0 + b * vpp) - v0 / (1.0 + b * v0)
        return h, jac

    def _correct(self, x, cov, y, r, sig, vpp, amp_changed) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Measurement update; a surprise beyond the gate is a step of u (or of b)."""
        h, jac = self._h(x, sig, vpp)
        nu = y - h
        s = float(jac @ cov @ jac) + r
        z = nu / math.sqrt(s)
        # A step's tail (a depolarisation settles over seconds) keeps its sign: it stays a
        # step while the surprise, smaller now, points the same way.
        going = self.st.stepping * z > self.p.get("tail_sigma")
        stepped = abs(z) > self.p.get("gate_sigma") or (going and not amp_changed)
        self.st.stepping = math.copysign(1.0, z) if stepped and not amp_changed else 0.0
        if stepped:
            k = B if amp_changed and abs(jac[B]) > 1e-12 else U
            cov = cov.copy()
            cov[k, k] += (nu / jac[k]) ** 2
            s = float(jac @ cov @ jac) + r
        x1, gain = self._iterate(x, cov, y, r, sig, vpp)
        cov = cov - np.outer(gain, self._h(x1, sig, vpp)[1] @ cov)
        return x1, 0.5 * (cov + cov.T), z, stepped and not amp_changed

    def _iterate(self, x, cov, y, r, sig, vpp, rounds: int = 3):
        """The iterated EKF update: relinearised where it lands, so a large correction (b
        learnt at the first amplitude step) leaves no residual for the next window."""
        xi = x
        for _ in range(rounds):
            h, jac = self._h(xi, sig, vpp)
            gain = cov @ jac / (float(jac @ cov @ jac) + r)
            xi = x + gain * (y - h - jac @ (x - xi))
            xi[B] = max(xi[B], -0.5 / max(vpp, sig["vpp"]))    # C(V) stays positive over the drives seen
        return xi, gain

    @staticmethod
    def _floor(x: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project onto rise ≥ 0: the temperature cannot be below ambient; the correlated
        states (u above all) take what the rise cannot."""
        if x[RISE] >= 0 or cov[RISE, RISE] <= 0:
            return x, cov
        g = cov[:, RISE] / cov[RISE, RISE]
        x = x - g * x[RISE]
        cov = cov - np.outer(g, cov[RISE, :])
        cov[RISE, RISE] = max(cov[RISE, RISE], 1e-6)
        return x, cov

    # -- one window ----------------------------------------------------------------------
    def update(self, end_ns: int, feat: dict[str, Any], gap: bool = False) -> dict[str, Any]:
        """The state after the window ending at ``end_ns`` with features ``feat``."""
        st = self.st
        on = bool(feat.get("drive_on")) and (feat.get("capacitance_f") or 0.0) > 0 and bool(feat.get("vpp_v"))
        if st.x is None:
            branches = [self._init()]
        else:
            # After an idle stretch the monitor watched, wear since the last session shows now;
            # across a gap in the data the temperature itself is what is not known.
            watched_idle = on and not st.driven and not gap
            branches = self._branches(max((end_ns - st.t_ns) / 1e9, 0.0), gap, watched_idle)
            if on and (gap or watched_idle):
                # until a window is measured; a gap that began with the drive off was idle
                st.restart = "gap" if gap and st.power_w > 0 else "idle"
        out = {"temp_measured": 0.0, "temp_implausible": 0.0, "cold_start": 0.0, "warm_restart": 0.0,
               "wear_reading": 0.0, "cap_innovation_z": None, "temp_rise_thesis_c": None}
        st.alt = None
        if on and feat.get("drive_steady") != 0.0:
            x, cov = self._measure(branches, feat, end_ns, out)
            self._restart_flags(out)
        elif on and len(branches) > 1:
            x, cov = self._choose(branches, feat)          # a start transient still tells which
        else:
            (x, cov), st.alt = branches[0], [b.tolist() for b in branches[1]] if len(branches) > 1 else None
        for k in ("_cold", "_known"):
            out.pop(k, None)
        st.x, st.p, st.t_ns = x.tolist(), cov.tolist(), int(end_ns)
        st.driven = on
        st.power_w = max(float(feat.get("loss_power_w") or 0.0), 0.0) if on else 0.0
        if out["temp_measured"] or out["cap_innovation_z"] is not None:
            st.last_vpp = _amplitude(feat)       # the last amplitude C was read at
        shown = (x, cov) if st.alt is None else _mixture([(x, cov), (np.array(st.alt[0]), np.array(st.alt[1]))])
        return self._report(*shown, end_ns, out)

    def _restart_flags(self, out: dict[str, Any]) -> None:
        """The first measured window after a restart: cold or warm, and whether u reads the wear."""
        kind, self.st.restart = self.st.restart, None
        if kind is None:
            return
        out["cold_start" if out.get("_cold") else "warm_restart"] = 1.0
        # After an idle stretch the model knows the temperature: u is the wear now.
        out["wear_reading"] = float(kind == "idle" and bool(out.get("_known")) and out["temp_measured"] > 0)

    def _choose(self, branches, feat: dict[str, Any]):
        """The branch an unsteady window's C points to (a soft start's ramp: C read to a few
        per cent, enough to tell a drive that ran on from one that stopped)."""
        c = float(feat["capacitance_f"])
        sig, _ = self._signature(feat, branches[0][0], math.log(c), create=False)
        if sig is None:
            return branches[0]
        return self._pick(branches, math.log(c), sig, _amplitude(feat), 0.02 ** 2)

    def _measure(self, branches, feat, end_ns, out):
        """One measurement of ln C: the state's update, or why there is none."""
        c = float(feat["capacitance_f"])
        y, vpp = math.log(c), _amplitude(feat)
        rel = float(feat.get("capacitance_sigma_f") or 0.0) / c
        r = rel * rel + self.p.get("meas_floor") ** 2
        sig, new = self._signature(feat, branches[0][0], y)
        x, cov = self._pick(branches, y, sig, vpp, r) if len(branches) > 1 else branches[0]
        cold = self.p.get("cold_rise_c")
        out["_cold"] = x[RISE] < cold and math.sqrt(cov[RISE, RISE]) < cold
        out["_known"] = math.sqrt(cov[RISE, RISE]) < self.p.get("known_sigma_c")
        if self.st.baseline is None:
            self.st.baseline = {"c_f": c, "t_ns": int(end_ns)}
            out["cold_start"] = 1.0
        h, _ = self._h(x, sig, vpp)
        if abs(y - h) > math.log(self.p.get("reject_ratio")):
            out["temp_implausible"] = 1.0          # no capacitor on the wire as it was: a fault
            return x, cov
        if new:
            return x, cov
        amp_changed = self.st.last_vpp is not None and abs(math.log(vpp / self.st.last_vpp)) > self.p.amp_tol
        x, cov, z, stepped = self._correct(x, cov, y, r, sig, vpp, amp_changed)
        x, cov = self._floor(x, cov)
        out.update(temp_measured=0.0 if stepped else 1.0, temp_implausible=1.0 if stepped else 0.0,
                   cap_innovation_z=z)
        if feat.get("ipp_a") and sig.get("ipp0"):
            out["temp_rise_thesis_c"] = (float(feat["ipp_a"]) / sig["ipp0"] - 1.0) / self.p.ipp_coeff
        return x, cov

    def _step_frac(self, end_ns: int, u: float) -> float:
        """Non-thermal change of C over the last ``step_window_s`` of event time."""
        hist = [e for e in self.st.u_hist if end_ns - e[0] <= self.p.get("step_window_s") * 1e9]
        self.st.u_hist = hist + [[int(end_ns), float(u)]]
        return math.expm1(u - hist[0][1]) if hist else 0.0

    def _identified(self, cov: np.ndarray, k: int) -> bool:
        return math.sqrt(cov[k, k]) < self.p.get("identified_sigma")

    def _report(self, x: np.ndarray, cov: np.ndarray, end_ns: int, out: dict[str, Any]) -> dict[str, Any]:
        p = self.p
        rise, sigma = float(x[RISE]), math.sqrt(cov[RISE, RISE])
        thesis = out["temp_rise_thesis_c"]
        chosen = thesis if p.get("mode") == "thesis" and thesis is not None else rise
        temp = p.ambient_c + chosen
        tau, rth = math.exp(x[LAM]), math.exp(x[RHO])
        tau_ok, rth_ok = self._identified(cov, LAM), self._identified(cov, RHO)
        steady = rth * self.st.power_w if rth_ok else None
        ttm = None
        if p.max_temp_c is not None and steady is not None and tau_ok:
            ttm = thermal.time_to_rise(chosen, steady, tau, p.max_temp_c - p.ambient_c)
        limit = p.curie_c - 50.0 if p.curie_c is not None else None
        base = self.st.baseline or {}
        out.update(temp_c=temp, temp_rise_c=chosen, temp_rise_sigma_c=sigma,
                   cap_nonthermal_frac=math.expm1(x[U]), cap_nonthermal_sigma_frac=math.sqrt(cov[U, U]),
                   cap_step_frac=self._step_frac(end_ns, x[U]),
                   cap_amp_coeff_per_v=float(x[B]), cap_amp_coeff_sigma_per_v=math.sqrt(cov[B, B]),
                   baseline_capacitance_f=base.get("c_f"), baseline_t_ns=base.get("t_ns"),
                   thermal_tau_s=tau if tau_ok else None, thermal_tau_sigma_s=tau * math.sqrt(cov[LAM, LAM]) if tau_ok else None,
                   thermal_resistance_c_per_w=rth if rth_ok else None,
                   thermal_resistance_sigma_c_per_w=rth * math.sqrt(cov[RHO, RHO]) if rth_ok else None,
                   predicted_steady_temp_c=p.ambient_c + steady if steady is not None else None,
                   time_to_max_temp_s=ttm,
                   overheat_predicted=1.0 if ttm is not None and ttm <= p.get("overheat_horizon_s") else 0.0,
                   linear_limit_c=limit, curie_margin_c=limit - temp if limit is not None else None,
                   max_temp_c=p.max_temp_c)
        return out

    def to_dict(self) -> dict[str, Any]:
        return asdict(self.st)


class StateStage:
    """Pipeline stage ``state``: the :class:`PhysicalState` of each window."""

    name = "state"
    requires = (WindowFeatures,)
    provides = PhysicalState

    def __init__(self, ctx: Any = None):
        self.cfg = ctx.section("state") if ctx is not None else {}
        self.est: Estimator | None = None
        self._for: Any = None
        self._saved: FilterState | None = None

    def process(self, window: Any, inputs: Any, ctx: Any) -> PhysicalState:
        d = ctx.descriptor
        if self.est is None or self._for is not d:   # the descriptor is replaced on a meta message
            st = self.est.st if self.est is not None else self._saved
            self.est, self._for = Estimator(Params.from_descriptor(d, self.cfg), st), d
        feat = inputs[WindowFeatures].record()
        out = self.est.update(window.end_ns, feat, gap=window.after_discontinuity)
        return PhysicalState(**out)

    def to_dict(self) -> dict[str, Any]:
        st = self.est.st if self.est is not None else (self._saved or FilterState())
        return asdict(st)

    def load(self, state: dict[str, Any]) -> None:
        self._saved, self.est = FilterState(**state), None
