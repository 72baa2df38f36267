"""Automatic amplitude compensation of self-heating (thesis 6.3-6.4, Table 2; docs/physics.md).

Self-heating raises an actuator's stroke at constant drive (+8 % for +25 °C,
thesis 6.2). The thesis held the peak-to-peak current at its t = 0 value by
lowering the drive amplitude by hand (Figure 6.5, Table 2: end-of-run error
5.2 % -> 1.7 %, over-compensating to -3 % at the highest heating because the
current's temperature coefficient, 0.49 %/°C, is not the stroke's). This
module closes that loop automatically and safely:

- :func:`pi_step`: a discrete PI controller on event time with output bounds,
  a rate limit per second of event time, anti-windup by back-calculation (the
  integrator always equals what the limited output needs, so it never winds
  up) and bumpless enable/disable. Pure: state in, state out.
- :class:`CompensationStage`: the pipeline stage. It computes the measured
  variable of the configured mode, runs the PI, and emits docs/contract.md: Key expressions
  ``amplitude_scale`` commands with an increasing ``seq``.

Measured variables (both are normalised by the *nominal* drive, i.e. the
measured Vpp divided by the scale the loop commanded, so the loop's own
amplitude changes do not read as a process change, and the feedback is
immediate rather than delayed by the command latency):

- mode ``ipp`` (the thesis, automatic): ``y = Ipp·s/(Vpp·f)``, Ipp per
  nominal volt and hertz, held at its value captured at the (cold) start,
  one setpoint per waveform (``shape_factor``), so frequency and amplitude
  changes by the operator do not move it.
- mode ``model``: the displacement per nominal volt predicted from the
  temperature estimate (``temp_rise_c``, :mod:`piezowatch.models.state`)
  and the stroke's own temperature coefficient ``k_d``:
  ``y = Q·(1 + k_d·ΔT)/(1 + α·ΔT)``: stroke ∝ charge (thesis 1.3), ``Q`` the charge
  swing the window measured (``qpp_c``, the current integrated: it carries the
  ceramic's amplitude dependence and whatever its loss mechanism does), ``α`` the charge's
  and ``k_d`` the stroke's rise per °C at constant drive, as a lab measures them, so
  ``(1 + k_d·ΔT)/(1 + α·ΔT)`` is the stroke per charge's. Both are the descriptor's, at
  the drive a lab measured them with: a ceramic whose dielectric relaxes near the drive
  frequency has other ones at other frequencies (the simulator's relaxation variant ends
  its loop 1.5-2 % off), which a displacement channel identifies. ``k_d`` comes from the
  descriptor (``disp_temp_coeff_per_c``) or,
  when the driver sends a displacement channel, is identified online: the
  stroke per charge ``r = d_pp/(C·Vpp)`` obeys ``r·(1 + α·ΔT) = a0·(1 + k_d·ΔT)``,
  a straight line in ΔT (exponentially weighted least squares), and it does
  not depend on the amplitude, so the loop cannot fool it. The setpoint is
  referred to ambient and nominal scale, so a warm start still targets the
  cold stroke.
- the temperature estimate itself must not read the loop's slow amplitude
  changes as cooling (the large-signal C falls with the amplitude). The
  state estimator learns that dependence only from amplitude *steps*, which
  a rate-limited loop never makes; so model mode runs one identification step
  after capturing its setpoint, while the actuator is still nearly cold:
  ``probe_depth`` (5 %) down for ``probe_s`` (3 s), back, then ``probe_settle_s``
  (2 s, longer than the command latency) before the PI starts. It is skipped
  when the state estimator already knows ``cap_amp_coeff_per_v`` (its σ under a fifth of
  its prior's).
  Without it the estimate reads ~2.5 °C low at a 7 % scale cut and the
  stroke error triples (offline test: −0.4 % -> −1.0 %).

Safety: the loop falls back (``fallback = "hold"``: keep the last scale;
``"nominal"``: ramp back to 1.0) when the drive is off or a window's
estimates are missing or not finite (``bad_data``), when a fault rule fires
(``fault:<rule>``, the rules of ``fault_rules`` evaluated on the record, or a
``fault_active`` record key > 0 set by an earlier stage), and when no window
arrives for ``timeout_s`` (``no_data``: the live service calls
:meth:`CompensationStage.on_silence` from its wall-clock watchdog; offline, the
same fallback is applied on the first window after such an event-time gap, so
live and replay agree). Fallback shows in the record (``comp_status``,
``comp_fallback`` = 1.0, ``comp_fallback_reason``) and as a
``compensation_fallback`` alert (warning) that resolves when the loop resumes.

Record keys: ``amplitude_scale`` (the scale in effect), ``comp_setpoint``,
``comp_measured`` (the measured variable, same units as the setpoint),
``comp_error`` (relative), ``comp_mode``, ``comp_status`` (disabled | capturing |
probing | active | saturated | fallback_hold | fallback_nominal), ``comp_fallback``,
``comp_fallback_reason``, ``comp_disp_coeff_per_c`` (model mode), ``comp_seq``.

Config (``[compensation]``, in ``ctx.config["compensation"]`` or
``ctx.config["models"]["compensation"]``): ``enabled`` (false), ``mode``
("ipp" | "model"), ``min_scale`` (0.5), ``max_scale`` (1.1), ``rate_per_s``
(0.02), ``kp`` (0.2), ``ki`` (0.4 1/s), ``fallback`` ("hold" | "nominal"),
``timeout_s`` (3.0), ``capture_windows`` (4: windows averaged for a setpoint),
``fault_rules`` (list of rule names), ``keepalive_s`` (5: a command is
re-sent this often even when the scale does not move), ``probe_depth``
(0.05; 0 turns the identification step off), ``probe_s`` (3),
``probe_settle_s`` (2). Per actuator:
``compensation = true | false`` in ``[actuators."<site>/<actuator>"]`` (it
reaches the descriptor's extra fields) or ``[compensation.actuators."<id>"]``
with ``enabled``.

>>> from piezowatch.models.descriptor import Descriptor
>>> from piezowatch.monitor.stages import ActuatorContext
>>> ctx = ActuatorContext("s", "a", Descriptor.merge({}), config={"compensation": {"enabled": True}})
>>> stage = CompensationStage(ctx)
>>> base = dict(drive_on=1.0, drive_hz=100.0, vpp_v=200.0, ipp_a=0.205, shape_factor=0.577, capacitance_f=2.5e-6)
>>> from piezowatch.monitor.stages import Products
>>> for k in range(40):  # four windows capture the setpoint, then Ipp is 4 % high (warmer)
...     hot = 1.04 if k >= 4 else 1.0
...     s = stage.pi.scale                                  # the driver applies commands at once
...     rec = dict(base, t_ns=k * 500_000_000, vpp_v=200.0 * s, ipp_a=0.205 * hot * s)
...     out = stage.process(None, Products(rec), ctx)
>>> out.comp_status, round(out.amplitude_scale, 3), ctx.commands[-1]["seq"], ctx.commands[-1]["type"]
('active', 0.962, 37, 'amplitude_scale')
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from piezowatch.models.features import WindowFeatures
from piezowatch.models.state import PhysicalState
from piezowatch.monitor.stages import Product
from piezowatch.rules.alert import AlertEvent

MODES = ("ipp", "model")
FALLBACKS = ("hold", "nominal")
DEFAULT_FAULT_RULES = ("broken_wire", "intermittent_connection", "dielectric_breakdown", "depolarisation",
                       "insulation_degradation", "sensor_fault", "driver_saturation")
DEFAULT_DISP_COEFF_PER_C = 0.0032   # docs/physics.md: +8 % stroke for about +25 °C
# The state estimator's amplitude dependence counts as known (no identification step) once
# its σ is this fraction of its prior's.
B_KNOWN_FRAC = 0.2


@dataclass(frozen=True)
class Compensation(Product):
    amplitude_scale: float
    comp_setpoint: float | None
    comp_measured: float | None
    comp_error: float | None
    comp_mode: str
    comp_status: str
    comp_fallback: float
    comp_fallback_reason: str | None
    comp_disp_coeff_per_c: float | None
    comp_disp_coeff_source: str | None
    comp_seq: float


# --------------------------------------------------------------------------- PI core

@dataclass(frozen=True)
class PIParams:
    """PI parameters: ``kp`` (scale per unit relative error), ``ki`` (scale per unit
    relative error per second of event time), output bounds ``min_scale``..``max_scale``,
    ``rate_per_s`` (largest output change per second of event time), ``max_dt_s`` (a
    longer gap between steps counts as this long: no integrator jump after a pause)."""

    kp: float = 0.2
    ki: float = 0.4
    min_scale: float = 0.5
    max_scale: float = 1.1
    rate_per_s: float = 0.02
    max_dt_s: float = 2.0

    def __post_init__(self):
        if not (0 < self.min_scale <= 1.0 <= self.max_scale):
            raise ValueError(f"compensation bounds must satisfy 0 < min_scale <= 1 <= max_scale, "
                             f"got {self.min_scale}..{self.max_scale}")
        if self.rate_per_s <= 0 or self.kp < 0 or self.ki < 0:
            raise ValueError("compensation rate_per_s must be > 0, kp and ki >= 0")


@dataclass
class PIState:
    """PI controller state: ``integ`` (integrator, in scale units), ``scale`` (last output),
    ``t_ns`` (event time of the last step, None before the first), ``enabled``."""

    integ: float = 1.0
    scale: float = 1.0
    t_ns: int | None = None
    enabled: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PIState":
        return cls(integ=float(d["integ"]), scale=float(d["scale"]),
                   t_ns=None if d.get("t_ns") is None else int(d["t_ns"]), enabled=bool(d["enabled"]))


def _limit(prev: float, want: float, params: PIParams, dt_s: float) -> float:
    step = params.rate_per_s * dt_s
    return float(min(max(min(max(want, prev - step), prev + step), params.min_scale), params.max_scale))


def pi_step(state: PIState, params: PIParams, t_ns: int, error: float, enabled: bool,
            target: float | None = None) -> tuple[PIState, float]:
    """One PI step at event time ``t_ns`` on the relative ``error`` (positive: raise the scale).

    Enabled: ``u = I + kp·e`` with ``I += ki·e·dt``, then bounded and rate limited; the
    integrator is back-calculated to ``u_limited - kp·e`` so it never winds up (recovery
    from saturation is immediate once the error turns). Disabled: the output ramps to
    ``target`` (default: hold the current scale) at the rate limit and the integrator
    tracks it, so enabling again is bumpless (the output starts where it is). Implements
    the automatic form of thesis 6.3 (Figure 6.5: controller adjusting the amplitude).

    >>> p = PIParams(kp=0.0, ki=1.0, rate_per_s=0.02)
    >>> st = PIState(); out = []
    >>> for k in range(5):                     # constant -10 % error, 0.5 s steps
    ...     st, u = pi_step(st, p, k * 500_000_000, -0.10, True); out.append(round(u, 3))
    >>> out                                    # first step sets the time base; then 1 %/0.5 s
    [1.0, 0.99, 0.98, 0.97, 0.96]
    >>> st, u = pi_step(st, p, 2_500_000_000, 0.0, False, target=1.0); round(u, 3), round(st.integ, 3)
    (0.97, 0.97)
    """
    dt = 0.0 if state.t_ns is None else min(max((int(t_ns) - state.t_ns) / 1e9, 0.0), params.max_dt_s)
    prev = state.scale
    e = float(error) if (error is not None and math.isfinite(error)) else 0.0
    if not enabled:
        want = prev if target is None else float(target)
        u = _limit(prev, want, params, dt)
        return PIState(integ=u, scale=u, t_ns=int(t_ns), enabled=False), u
    integ = state.integ if state.enabled else prev - params.kp * e   # bumpless: output stays at prev
    integ = integ + params.ki * e * dt
    u = _limit(prev, integ + params.kp * e, params, dt)
    return PIState(integ=u - params.kp * e, scale=u, t_ns=int(t_ns), enabled=True), u


# --------------------------------------------------------------------------- k_d identification

@dataclass
class CoeffFit:
    """Exponentially weighted least squares of ``w = r·(1 + α·ΔT)`` on ΔT (see module doc).

    >>> f = CoeffFit()
    >>> for dt in np.linspace(0, 30, 61):
    ...     f = f.update(float(dt), 0.038 * (1 + 0.0032 * dt))
    >>> round(f.coeff_per_c(), 5)
    0.0032
    """

    n: float = 0.0
    sx: float = 0.0
    sy: float = 0.0
    sxx: float = 0.0
    sxy: float = 0.0
    forget: float = 0.9995        # per window: a memory of ~1000 s at 0.5 s windows
    min_span_c: float = 5.0

    def update(self, x: float, y: float) -> "CoeffFit":
        g = self.forget
        return CoeffFit(g * self.n + 1.0, g * self.sx + x, g * self.sy + y, g * self.sxx + x * x,
                        g * self.sxy + x * y, self.forget, self.min_span_c)

    def coeff_per_c(self) -> float | None:
        if self.n < 10:
            return None
        mx, my = self.sx / self.n, self.sy / self.n
        vxx = self.sxx / self.n - mx * mx
        if vxx < (self.min_span_c / 3.5) ** 2:   # ΔT must have spanned several degrees
            return None
        slope = (self.sxy / self.n - mx * my) / vxx
        a0 = my - slope * mx
        return float(slope / a0) if a0 > 0 else None


def disp_pp_m(d: np.ndarray) -> float | None:
    """Robust peak-to-peak of a displacement window (spikes and impacts ignored)."""
    d = np.asarray(d, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size < 16:
        return None
    # Thermal expansion drifts the offset within a window (5 µm over a heat-up): detrend first.
    # Medians of the two halves: a robust slope (an impact spike does not tilt it).
    h = d.size // 2
    slope = (np.median(d[h:]) - np.median(d[:h])) / h
    d = d - slope * np.arange(d.size, dtype=np.float64)
    lo, hi = np.percentile(d, [0.5, 99.5])
    return float(hi - lo)


# --------------------------------------------------------------------------- the stage

def _num(v: Any) -> float | None:
    if type(v) is float:                 # the common case first
        return v if math.isfinite(v) else None
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _engine():
    global _ENGINE
    if _ENGINE is None:
        from piezowatch.rules import engine   # late: rules import nothing from models
        _ENGINE = engine
    return _ENGINE


_ENGINE = None


def _section(ctx: Any) -> dict[str, Any]:
    cfg = getattr(ctx, "config", None) or {}
    # The fleet passes [compensation] as models.compensation; a top-level section overrides it.
    return {**((cfg.get("models") or {}).get("compensation") or {}), **(cfg.get("compensation") or {})}


def _shape_key(shape: float | None) -> str:
    return "any" if shape is None else f"{round(shape / 0.05) * 0.05:.2f}"


class CompensationStage:
    """Pipeline stage ``compensation`` (module docstring: modes, fallback, keys, config).

    Runs after the state estimator and the fault signals, before the rule
    engine (its ``comp_fallback`` key is rule-able). State (PI, setpoints, seq,
    fallback, k_d fit) round-trips through :meth:`to_dict`/:meth:`load`.
    """

    name = "compensation"
    requires = (WindowFeatures, PhysicalState)
    provides = Compensation

    def __init__(self, ctx: Any = None):
        self._ctx = ctx
        cfg = _section(ctx)
        self.cfg = cfg
        self.mode = str(cfg.get("mode", "ipp"))
        if self.mode not in MODES:
            raise ValueError(f"compensation.mode must be one of {MODES}, got {self.mode!r}")
        self.fallback = str(cfg.get("fallback", "hold"))
        if self.fallback not in FALLBACKS:
            raise ValueError(f"compensation.fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        self.params = PIParams(kp=float(cfg.get("kp", 0.2)), ki=float(cfg.get("ki", 0.4)),
                               min_scale=float(cfg.get("min_scale", 0.5)), max_scale=float(cfg.get("max_scale", 1.1)),
                               rate_per_s=float(cfg.get("rate_per_s", 0.02)))
        self.timeout_ns = int(float(cfg.get("timeout_s", 3.0)) * 1e9)
        self.capture_windows = max(1, int(cfg.get("capture_windows", 4)))
        self.keepalive_ns = int(float(cfg.get("keepalive_s", 5.0)) * 1e9)
        self.fault_rule_names = tuple(cfg.get("fault_rules", DEFAULT_FAULT_RULES))
        self._fault_rules = None
        self.fault_states: dict[str, dict[str, Any]] = {}
        self.pi = PIState()
        self.seq = 0
        self.last_cmd_t_ns: int | None = None
        self.last_cmd_scale: float | None = None
        self.setpoints: dict[str, float] = {}
        self.capture: dict[str, Any] = {"key": None, "values": []}
        self.last_good_t_ns: int | None = None
        self.last_t_ns: int | None = None
        self.fallback_reason: str | None = None
        self.alert_since_ns: int | None = None
        self.coeff_fit = CoeffFit()
        self.probe_depth = float(cfg.get("probe_depth", 0.05))
        self.probe_ns = int(float(cfg.get("probe_s", 3.0)) * 1e9)
        self.probe_settle_ns = int(float(cfg.get("probe_settle_s", 2.0)) * 1e9)
        self.probe: dict[str, Any] = {}

    # -- configuration -------------------------------------------------------
    def enabled_for(self, ctx: Any) -> bool:
        on = bool(self.cfg.get("enabled", False))
        per = (self.cfg.get("actuators") or {}).get(getattr(ctx, "actuator_id", None)) or {}
        if "enabled" in per:
            on = on and bool(per["enabled"])
        extra = getattr(getattr(ctx, "descriptor", None), "extra", None) or {}
        if "compensation" in extra:
            on = on and bool(extra["compensation"])
        return on

    def _faults(self, record: dict[str, Any], ctx: Any) -> list[str]:
        firing = []
        if (_num(record.get("fault_active")) or 0.0) > 0:
            firing.append("fault_active")
        if not self.fault_rule_names:
            return firing
        engine = _engine()
        if self._fault_rules is None:
            tables = engine.rule_tables((getattr(ctx, "config", None) or {}).get("rules"),
                                        getattr(ctx, "actuator_id", None))
            self._fault_rules = engine.compile_rules({n: t for n, t in tables.items() if n in self.fault_rule_names})
        # The rule engine runs after this stage; a mirror of the fault rules sees the same record.
        self.fault_states, _ = engine.evaluate(self._fault_rules, self.fault_states, record, ctx.rule_env(), True)
        return firing + sorted(n for n, s in self.fault_states.items() if s.get("state") == "firing")

    # -- measured variable ------------------------------------------------------
    def _alpha(self, ctx: Any) -> float:
        """The capacitance's temperature coefficient exactly as the state stage takes it
        (its config section ``models.state``, else the descriptor's, 0 meaning default)."""
        k = float(ctx.descriptor.ipp_temp_coeff_per_c or 0.0049)
        return float(ctx.section("state").get("cap_temp_coeff_per_c", k))

    def disp_coeff(self, ctx: Any) -> tuple[float, str]:
        fit = self.coeff_fit.coeff_per_c()
        if fit is not None:
            return fit, "identified"
        if ctx.descriptor.disp_temp_coeff_per_c is not None:
            return float(ctx.descriptor.disp_temp_coeff_per_c), "descriptor"
        return DEFAULT_DISP_COEFF_PER_C, "default"

    def measure(self, window: Any, record: dict[str, Any], ctx: Any) -> tuple[str | None, float | None, str | None]:
        """(setpoint key, measured variable, why not) for the configured mode."""
        if (_num(record.get("drive_on")) or 0.0) < 1.0:
            return None, None, "drive_off"
        s = self.pi.scale
        if self.mode == "ipp":
            ipp, vpp, hz = _num(record.get("ipp_a")), _num(record.get("vpp_v")), _num(record.get("drive_hz"))
            if not ipp or not vpp or not hz or ipp <= 0 or vpp <= 0 or hz <= 0:
                return None, None, "bad_data"
            return _shape_key(_num(record.get("shape_factor"))), ipp * s / (vpp * hz), None
        c, vpp, rise = _num(record.get("capacitance_f")), _num(record.get("vpp_v")), _num(record.get("temp_rise_c"))
        if not c or c <= 0 or rise is None or not vpp or vpp <= 0:
            return None, None, "bad_data"
        alpha = self._alpha(ctx)
        disp = window.channels.get("displacement") if window is not None and hasattr(window, "channels") else None
        if disp is not None:
            dpp = disp_pp_m(disp)
            if dpp is not None and dpp > 0:
                self.coeff_fit = self.coeff_fit.update(rise, dpp / (c * vpp) * (1.0 + alpha * rise))
        kd, _ = self.disp_coeff(ctx)
        q = _num(record.get("qpp_c")) or c * vpp
        return "model", q * (1.0 + kd * rise) / (1.0 + alpha * rise), None

    # -- commands and alerts ------------------------------------------------------
    def _command(self, t_ns: int, scale: float, reason: str, force: bool = False) -> dict[str, Any] | None:
        moved = self.last_cmd_scale is None or abs(scale - self.last_cmd_scale) > 1e-5
        stale = self.last_cmd_t_ns is None or t_ns - self.last_cmd_t_ns >= self.keepalive_ns
        if not (moved or stale or force):
            return None
        self.seq += 1
        self.last_cmd_t_ns, self.last_cmd_scale = int(t_ns), float(scale)
        return {"type": "amplitude_scale", "scale": round(float(scale), 6), "seq": self.seq, "t_ns": int(t_ns),
                "reason": reason}

    def _labels(self, ctx: Any) -> dict[str, str]:
        return {"alertname": "compensation_fallback", "site": ctx.site, "actuator": ctx.actuator}

    def _enter_fallback(self, ctx: Any, t_ns: int, reason: str) -> list[AlertEvent]:
        changed = self.fallback_reason != reason
        self.fallback_reason = reason
        if self.alert_since_ns is not None or not changed:
            return []
        self.alert_since_ns = int(t_ns)
        return [AlertEvent(rule="compensation_fallback", severity="warning", status="firing", t_ns=int(t_ns),
                           starts_at_ns=int(t_ns), labels=self._labels(ctx),
                           annotations={"summary": f"{ctx.actuator}: amplitude compensation fell back "
                                                   f"({reason}), {self.fallback} at scale {self.pi.scale:.3f}"})]

    def _leave_fallback(self, ctx: Any, t_ns: int) -> list[AlertEvent]:
        self.fallback_reason = None
        if self.alert_since_ns is None:
            return []
        since, self.alert_since_ns = self.alert_since_ns, None
        return [AlertEvent(rule="compensation_fallback", severity="warning", status="resolved", t_ns=int(t_ns),
                           starts_at_ns=since, ends_at_ns=int(t_ns), labels=self._labels(ctx),
                           annotations={"summary": f"{ctx.actuator}: amplitude compensation resumed"})]

    def _amp_gain(self, record: dict[str, Any]) -> float:
        """C(V)/C(V/s): the large-signal capacitance's amplitude factor at the current scale."""
        s = self.pi.scale
        v = _num(record.get("v_amp_v")) or _num(record.get("vpp_v"))
        b = _num(record.get("cap_amp_coeff_per_v"))
        return (1.0 + b * v) / (1.0 + b * v / s) if b is not None and v else 1.0

    def _probing(self, record: dict[str, Any], t: int) -> bool:
        """Run (or continue) the one-off amplitude step of model mode; True while it runs."""
        if self.mode != "model" or self.probe_depth <= 0 or self.probe.get("done"):
            return False
        if "start_ns" not in self.probe:
            sigma, vpp = _num(record.get("cap_amp_coeff_sigma_per_v")), _num(record.get("vpp_v"))
            known = sigma is not None and vpp is not None and sigma * vpp < B_KNOWN_FRAC * 0.3
            if known:
                self.probe = {"done": True}
                return False
            self.probe = {"start_ns": t, "scale0": self.pi.scale}
        el = t - self.probe["start_ns"]
        s0 = self.probe["scale0"]
        if el < self.probe_ns:
            s = s0 * (1.0 - self.probe_depth)
        elif el < self.probe_ns + self.probe_settle_ns:
            s = s0
        else:
            self.probe = {"done": True}
            self.pi = PIState(integ=s0, scale=s0, t_ns=t, enabled=False)   # bumpless start after it
            return False
        self.pi = PIState(integ=s, scale=s, t_ns=t, enabled=False)
        return True

    def _abort_probe(self, t: int) -> None:
        if "start_ns" in self.probe:
            s0 = self.probe["scale0"]
            self.pi = PIState(integ=s0, scale=s0, t_ns=self.pi.t_ns, enabled=False)
            self.probe = {}

    def _fallback_target(self) -> float | None:
        return 1.0 if self.fallback == "nominal" else None

    # -- the stage ----------------------------------------------------------------
    def process(self, window: Any, inputs: Any, ctx: Any) -> Compensation:
        record = inputs.record
        t = int(record["t_ns"]) if "t_ns" in record else int(window.mid_ns)
        enabled = self.enabled_for(ctx)
        status, reason, measured, err = "disabled", None, None, None
        gap = self.last_t_ns is not None and t - self.last_t_ns > self.timeout_ns
        if enabled and gap and self.fallback_reason != "no_data":
            # Data stopped for longer than timeout_s; live, on_silence did this already,
            # with the same alert time and one command, so replay matches live.
            cmds, alerts = self._silence_fallback(ctx, self.last_t_ns + self.timeout_ns)
            ctx.commands.extend(cmds)
            ctx.alerts.extend(alerts)
        if enabled or self.mode == "model" or self.setpoints:
            key, y, why = self.measure(window, record, ctx)
        else:
            # Off, in ipp mode, with no setpoint yet: nothing reads the measurement (model mode
            # always measures, it identifies k_d on the way; a setpoint is shown by its key).
            key = y = why = None
        # Off in the configuration, no actuator table or meta can turn it on (enabled_for): nothing
        # reads the faults, so the mirror of the fault rules is not evaluated (a third of the stage).
        faults = self._faults(record, ctx) if self.cfg.get("enabled", False) else []
        if enabled and faults:
            why = "fault:" + ",".join(faults)
        if not enabled:
            # Bumpless disable: ramp back to nominal at the rate limit.
            self.pi, scale = pi_step(self.pi, self.params, t, 0.0, False, target=1.0)
            status = "disabled"
            ctx.alerts.extend(self._leave_fallback(ctx, t))
        elif why is not None:
            self._abort_probe(t)
            self.pi, scale = pi_step(self.pi, self.params, t, 0.0, False, target=self._fallback_target())
            status, reason = f"fallback_{self.fallback}", why
            self.capture = {"key": None, "values": []}
            ctx.alerts.extend(self._enter_fallback(ctx, t, why))
        else:
            self.last_good_t_ns = t
            ctx.alerts.extend(self._leave_fallback(ctx, t))
            measured = y
            sp = self.setpoints.get(key)
            if sp is None:
                # Setpoint capture at the start: mean over a few windows (noise), loop held.
                if self.capture["key"] != key:
                    self.capture = {"key": key, "values": []}
                self.capture["values"].append(y)
                if len(self.capture["values"]) >= self.capture_windows:
                    sp = float(np.mean(self.capture["values"]))
                    if self.mode == "model":
                        # Refer the target to ambient and nominal scale (a warm start still aims cold).
                        kd, _ = self.disp_coeff(ctx)
                        rise = _num(record.get("temp_rise_c")) or 0.0
                        sp = sp / ((1.0 + kd * rise) * self.pi.scale * self._amp_gain(record))
                    self.setpoints[key] = sp
                    self.capture = {"key": None, "values": []}
                self.pi, scale = pi_step(self.pi, self.params, t, 0.0, False)
                status = "capturing"
            elif self._probing(record, t):
                # Identification step (module doc): held, the PI frozen, y not used.
                scale, status, measured = self.pi.scale, "probing", None
            else:
                err = sp / y - 1.0
                self.pi, scale = pi_step(self.pi, self.params, t, err, True)
                at_bound = scale <= self.params.min_scale + 1e-9 or scale >= self.params.max_scale - 1e-9
                status = "saturated" if at_bound else "active"
        self.last_t_ns = t
        if enabled or (self.last_cmd_scale is not None and self.last_cmd_scale != 1.0):
            cmd = self._command(t, scale, reason or (self.mode if enabled else "disabled"))
            if cmd is not None:
                ctx.commands.append(cmd)
        kd, kd_src = self.disp_coeff(ctx) if self.mode == "model" else (None, None)
        return Compensation(scale, self.setpoints.get(key) if key else None, measured, err, self.mode, status,
                            1.0 if status.startswith("fallback") else 0.0, reason, kd, kd_src, float(self.seq))

    def on_silence(self, now_ns: int, silent_since_ns: int) -> tuple[list[dict[str, Any]], list[AlertEvent]]:
        """Wall-clock watchdog for the live service: no frames since ``silent_since_ns``.

        When the silence exceeds ``timeout_s`` the loop falls back once (``hold``: a
        command confirming the last scale; ``nominal``: a command for 1.0) and raises the
        ``compensation_fallback`` alert. Returns the commands to publish on the cmd key
        and the alert transitions. Times in the messages are event time: the last
        window's time plus the silence.
        """
        ctx = self._ctx
        if ctx is None or not self.enabled_for(ctx) or self.last_t_ns is None:
            return [], []
        silent = int(now_ns) - int(silent_since_ns)
        if silent <= self.timeout_ns or self.fallback_reason == "no_data":
            return [], []
        return self._silence_fallback(ctx, self.last_t_ns + self.timeout_ns)

    def _silence_fallback(self, ctx: Any, t_ns: int) -> tuple[list[dict[str, Any]], list[AlertEvent]]:
        alerts = self._enter_fallback(ctx, t_ns, "no_data")
        scale = 1.0 if self.fallback == "nominal" else self.pi.scale
        self.pi = PIState(integ=scale, scale=scale, t_ns=self.pi.t_ns, enabled=False)
        cmd = self._command(t_ns, scale, "fallback:no_data", force=True)
        return [cmd] if cmd else [], alerts

    def to_dict(self) -> dict[str, Any]:
        return {"version": 1, "pi": self.pi.to_dict(), "seq": self.seq, "last_cmd_t_ns": self.last_cmd_t_ns,
                "last_cmd_scale": self.last_cmd_scale, "setpoints": dict(self.setpoints),
                "capture": {"key": self.capture["key"], "values": list(self.capture["values"])},
                "last_good_t_ns": self.last_good_t_ns, "last_t_ns": self.last_t_ns,
                "fallback_reason": self.fallback_reason, "alert_since_ns": self.alert_since_ns,
                "fault_states": self.fault_states, "coeff_fit": asdict(self.coeff_fit), "probe": dict(self.probe)}

    def load(self, state: dict[str, Any]) -> None:
        if not state:
            return
        self.pi = PIState.from_dict(state["pi"])
        self.seq = int(state["seq"])
        self.last_cmd_t_ns, self.last_cmd_scale = state["last_cmd_t_ns"], state["last_cmd_scale"]
        self.setpoints = {k: float(v) for k, v in state["setpoints"].items()}
        self.capture = {"key": state["capture"]["key"], "values": list(state["capture"]["values"])}
        self.last_good_t_ns, self.last_t_ns = state["last_good_t_ns"], state["last_t_ns"]
        self.fallback_reason, self.alert_since_ns = state["fallback_reason"], state["alert_since_ns"]
        self.fault_states = dict(state.get("fault_states") or {})
        self.coeff_fit = CoeffFit(**state["coeff_fit"])
        self.probe = dict(state.get("probe") or {})
