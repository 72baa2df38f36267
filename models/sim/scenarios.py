"""Acceptance scenarios on every law variant: what the monitor must get right, measured.

Each scenario builds a simulated actuator for a variant of the physics (a code of four
letters, one per law: cv, loss, thermal, wear; ``a`` the original form, ``b`` the other,
:func:`.laws.forms_of`) and a parameter draw (``seed`` None: the preset's nominal unit;
an integer: a unit randomised within physical ranges, :func:`draw_params`), runs it
through the real per-actuator pipeline (:class:`.harness.Bench`) and returns a
:class:`ScenarioResult` of figures against the ground truth, each with its target.

Scenarios (:data:`SCENARIOS`): wear across 30 sessions with idle gaps; the temperature
through an intermittent wire, an insulation decay and a depolarisation with and without
a displacement channel (with the detection figures those runs give); partial breakdowns
of 50 % and 20 % of the capacitive current after an insulation decay; a broken wire 5 s
after the start; the thesis' Table 1 heat-ups; the compensation loop in model mode; a
healthy actuator through drive changes. ``soak=True`` runs the long forms (sessions of a
minute, an hour of healthy drive, closed loops over four of the unit's own time
constants).

>>> r = run_scenario("broken_wire", "aaaa")
>>> r.scenario, r.variant, [f.name for f in r.figures][:2]
('broken_wire', 'aaaa', ['temp_measured_while_broken', 'temp_err_max_c'])
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from dataclasses import dataclass
from itertools import product
from typing import Any, Callable

import numpy as np

from piezowatch.models.sim import laws, shapes
from piezowatch.models.sim.harness import (Bench, Figure, abs_stats, alert_delay_s, firing, first_record, grid_ns,
                                           pairs, temp_errors, value)
from piezowatch.models.sim.physics import OPTIONAL_META_FIELDS, ActuatorParams, Drive, Fault, Restart, Segment

ALL_VARIANTS = tuple("".join(c) for c in product("ab", repeat=len(laws.LAW_FIELDS)))
CORNERS = ("aaaa", "bbbb", "abab", "baba")     # every form of every law twice, mixed both ways
INSULATION_RULES = ("insulation_degradation", "dielectric_breakdown")


@dataclass(frozen=True)
class ScenarioResult:
    """The figures of one scenario on one variant and draw, and what it cost."""

    scenario: str
    variant: str
    seed: int | None
    preset: str
    figures: tuple[Figure, ...]
    cpu_s: float            # process time of the simulation and the pipeline
    event_s: float          # event time simulated
    sampled_s: float        # of which sampled through the pipeline
    notes: str = ""

    def figure(self, name: str) -> Figure:
        return next(f for f in self.figures if f.name == name)

    def value(self, name: str) -> float | None:
        return self.figure(name).value

    @property
    def passed(self) -> bool | None:
        """All targets met (None: no figure has a target)."""
        verdicts = [f.passed for f in self.figures if f.passed is not None]
        return all(verdicts) if verdicts else None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["figures"] = [dict(dataclasses.asdict(f), passed=f.passed) for f in self.figures]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ScenarioResult":
        figs = tuple(Figure(**{k: v for k, v in f.items() if k != "passed"}) for f in d["figures"])
        return cls(**dict(d, figures=figs))


@dataclass(frozen=True)
class Unit:
    """An actuator drawn for a scenario, and how its driver samples and announces it."""

    params: ActuatorParams
    drive_hz: float
    sample_rate_hz: float
    frame_s: float
    omit: tuple[str, ...]
    cmd_latency_s: float
    seed: int | None
    rng_seed: int

    def bench(self, drive: Drive | None, faults=(), **kw: Any) -> Bench:
        return Bench(self.params, drive, faults, seed=self.rng_seed, sample_rate_hz=self.sample_rate_hz,
                     frame_s=self.frame_s, omit=self.omit, **kw)

    def rng(self, salt: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.rng_seed, salt])


@dataclass(frozen=True)
class Scenario:
    name: str
    preset: str
    drive_hz: float           # nominal drive frequency (randomised around it unless fixed)
    run: Callable[[Unit, bool], tuple[list[Figure], list[Bench], str]]
    fixed_hz: bool = False    # the frequency is part of the condition (Table 1)
    overrides: tuple[tuple[str, Any], ...] = ()


# --------------------------------------------------------------------------- units

def draw_params(rng: np.random.Generator, preset: str, **overrides: Any) -> ActuatorParams:
    """A unit randomised around a preset within physical ranges: C +-15 %, beta x0.6-1.4,
    alpha std 0.03 %/degC (thesis 6.1), tan delta x0.6-1.5, R_th +-20 %, tau 2-15 min
    (stacks), leakage a decade either way, noise x0.5-2, mains 50/60 Hz and x0.3-3, the
    relaxation peak x0.6-1.6 and its activation, the two-pole split, wear's gains, ambient
    18-32 degC."""
    p = ActuatorParams.preset(preset)

    def u(lo, hi):
        return float(rng.uniform(lo, hi))

    def lg(lo, hi):
        return float(np.exp(rng.uniform(math.log(lo), math.log(hi))))

    tau = lg(120.0, 900.0) if p.kind == "stack" else p.thermal_tau_s * u(0.7, 1.4)
    d = dict(capacitance_small_f=p.capacitance_small_f * u(0.85, 1.15), beta_amp=p.beta_amp * u(0.6, 1.4),
             alpha_c_per_c=p.alpha_c_per_c + 0.0003 * float(rng.standard_normal()),
             tan_delta=p.tan_delta * u(0.6, 1.5), r_th_k_per_w=p.r_th_k_per_w * u(0.8, 1.2), thermal_tau_s=tau,
             r_leak_25_ohm=p.r_leak_25_ohm * lg(0.1, 10.0), noise_v=p.noise_v * lg(0.5, 2.0),
             noise_a=p.noise_a * lg(0.5, 2.0), mains_a=p.mains_a * lg(0.3, 3.0),
             mains_hz=float(rng.choice([50.0, 60.0])),
             stroke_per_charge_m_per_c=p.stroke_per_charge_m_per_c * u(0.9, 1.1),
             disp_temp_coeff_per_c=p.disp_temp_coeff_per_c * u(0.8, 1.2),
             relax_peak_hz=p.relax_peak_hz * lg(0.6, 1.6), relax_tau_temp_coeff_per_c=u(-0.02, 0.0),
             core_r_frac=u(0.2, 0.4), core_c_frac=u(0.15, 0.35), wear_tan_delta_gain=u(2.0, 4.0),
             wear_spc_gain=u(0.5, 1.5), ambient_c=u(18.0, 32.0))
    d.update(overrides)
    return dataclasses.replace(p, **d)


def nominal_rate_hz(drive_hz: float) -> float:
    """A cheap rate the estimators are at ease with: 26 samples a cycle, 4-14 kHz (20 a cycle
    at 700 Hz); an even number a cycle, so a triangle's peaks fall on samples."""
    return float(min(max(26.0 * drive_hz, 4000.0), 14000.0))


def make_unit(scn: Scenario, variant: str, seed: int | None) -> Unit:
    forms = laws.forms_of(variant)
    over = dict(scn.overrides)
    rng_seed = zlib.crc32(f"{scn.name}/{variant}/{seed}".encode())
    if seed is None:
        params = ActuatorParams.preset(scn.preset, **forms, **over)
        return Unit(params, scn.drive_hz, nominal_rate_hz(scn.drive_hz), 0.5, (), 1.0, None, rng_seed)
    rng = np.random.default_rng(zlib.crc32(f"{scn.name}/{seed}".encode()))   # same unit for every variant
    params = draw_params(rng, scn.preset, **forms, **over)
    hz = scn.drive_hz if scn.fixed_hz else scn.drive_hz * float(rng.uniform(0.8, 1.25))
    fs = float(np.clip(round(float(rng.uniform(20.0, 80.0)) * hz, -2), 1000.0, 40000.0))
    omit = tuple(k for k in OPTIONAL_META_FIELDS if rng.uniform() < 0.25)
    return Unit(params, hz, fs, float(rng.choice([0.1, 0.25, 0.5])), omit, float(rng.uniform(0.2, 1.5)),
                seed, rng_seed)


# --------------------------------------------------------------------------- figures

def fig_le(name: str, x: float | None, limit: float, unit: str = "", text: str | None = None) -> Figure:
    return Figure(name, x, text or f"<= {limit:.3g}{unit}", None, limit)


def fig_abs_le(name: str, x: float | None, limit: float, unit: str = "") -> Figure:
    return Figure(name, x, f"|x| <= {limit:g}{unit}", -limit, limit)


def fig_info(name: str, x: float | None) -> Figure:
    return Figure(name, x)


def temp_figures(b: Bench, mean_c: float = 1.0, worst_c: float = 2.5) -> list[Figure]:
    mean, worst = abs_stats(temp_errors(b.records, b.truth()))
    return [fig_le("temp_err_mean_c", mean, mean_c, " C"), fig_le("temp_err_max_c", worst, worst_c, " C")]


def count_firing(b: Bench, rules=None, after_s: float | None = None) -> float:
    return float(len(firing(b.alerts, rules, None if after_s is None else b.t_ns(after_s))))


def rules_fired(b: Bench) -> str:
    names = sorted({a.rule for a in firing(b.alerts)})
    return "fired: " + (", ".join(names) if names else "none")


# --------------------------------------------------------------------------- wear across sessions

def run_wear_sessions(u: Unit, soak: bool):
    on_s = 60.0 if soak else 8.0
    plan = shapes.wear_sessions(30, on_s, 600.0, 4, 0.004, "triangle", u.params.rated_voltage_v, u.drive_hz)
    b = u.bench(plan.drive, plan.faults)
    for start in plan.starts_s:
        b.until(start, step_s=10.0)
        b.sample(on_s)
    b.finish()
    truth = b.truth()
    figs = [fig_le("cold_start_temp_err_max_c", cold_start_error(b, plan), 1.0, " C"),
            fig_le("temp_err_mean_c", abs_stats(temp_errors(b.records, truth))[0], 1.0, " C")]
    alert = next(iter(firing(b.alerts, ["wear"])), None)
    rec = None if alert is None else first_record(b.records, lambda r: r["t_ns"] == alert.t_ns)
    loss_at_alert = None if rec is None or grid_ns(rec) not in truth else truth[grid_ns(rec)]["wear_loss_frac"]
    figs.append(Figure("wear_alert_true_loss_frac", loss_at_alert, "0.05 +- 0.01", 0.04, 0.06))
    # the stroke per volt falls faster than C under dielectric wear (stroke per charge falls too)
    spv = None if loss_at_alert is None else 1.0 - (1.0 - loss_at_alert) * laws.wear_effects(u.params, loss_at_alert)[1]
    figs.append(fig_info("wear_alert_true_stroke_loss_frac", spv))
    figs.append(fig_abs_le("wear_onset_error_sessions", onset_error_sessions(b, plan), 2.0))
    figs.append(fig_abs_le("remaining_life_err_rel", remaining_life_error(b, plan, 0.08, 0.2), 0.2))
    return figs, [b], rules_fired(b)


def cold_start_error(b: Bench, plan: shapes.SessionPlan) -> float | None:
    """Worst |error| of the temperature at each session's first complete window."""
    truth, worst = b.truth(), None
    for start in plan.starts_s:
        lo, hi = b.t_ns(start), b.t_ns(start + plan.on_s)
        r = first_record(b.records, lambda r: lo <= r["t0_ns"] < hi and r["complete"] and value(r, "temp_c") is not None)
        if r is None or grid_ns(r) not in truth:
            return None
        e = abs(value(r, "temp_c") - truth[grid_ns(r)]["temp_c"])
        worst = e if worst is None else max(worst, e)
    return worst


def onset_error_sessions(b: Bench, plan: shapes.SessionPlan) -> float | None:
    """Session of the last estimated wear onset minus the true onset session."""
    onsets = [value(r, "wear_onset_ns") for r in b.records if value(r, "wear_onset_ns") is not None]
    if not onsets:
        return None
    return float(plan.session_of((onsets[-1] - b.t_ns(0.0)) / 1e9) - plan.onset_session)


def remaining_life_error(b: Bench, plan: shapes.SessionPlan, at_loss: float, eol: float) -> float | None:
    """Estimated / true remaining life - 1 at the first window where the true loss reaches
    ``at_loss`` (the life ends at a loss of ``eol``, the schedule going on)."""
    truth = b.truth()
    r = first_record(b.records, lambda r: grid_ns(r) in truth and truth[grid_ns(r)]["wear_loss_frac"] >= at_loss - 1e-9)
    if r is None or value(r, "wear_remaining_life_s") is None:
        return None
    t_s = (r["t_ns"] - b.t_ns(0.0)) / 1e9
    true_s = plan.time_to_loss_s(t_s, truth[grid_ns(r)]["wear_loss_frac"], eol)
    return value(r, "wear_remaining_life_s") / true_s - 1.0


# --------------------------------------------------------------------------- temperature through faults

def heated_fault_run(u: Unit, faults_at: Callable[[float], list[Fault]], run_s: float, displacement: bool = True):
    """Cold start (4 s sampled), heat-up to one time constant unseen, then ``run_s`` sampled
    with the faults ``faults_at(t)`` starting 5 s into it. Returns the bench and ``t``."""
    t_fault = max(u.params.thermal_tau_s, 10.0) + 5.0
    b = u.bench(Drive.constant("triangle", u.params.rated_voltage_v, u.drive_hz), faults_at(t_fault),
                displacement=displacement)
    b.sample(4.0)
    b.until(t_fault - 5.0, step_s=10.0)
    b.sample(run_s)
    b.finish()
    return b, t_fault


def run_intermittent(u: Unit, soak: bool):
    b, t_f = heated_fault_run(u, lambda t: [Fault("intermittent_wire", t, rate_hz=2.0)], 120.0 if soak else 30.0)
    figs = temp_figures(b) + [fig_le("insulation_alerts", count_firing(b, INSULATION_RULES), 0.0),
                              fig_le("impact_events", float(sum(e.get("kind") == "impact" for e in b.events)), 0.0)]
    return figs, [b], rules_fired(b)


def run_insulation_decay(u: Unit, soak: bool):
    decade = 60.0 if soak else 25.0
    # 1 GOhm to 100 kOhm: 4 decades, its leakage heating the bulk (0.1 W at 200 V unipolar)
    b, _ = heated_fault_run(u, lambda t: [Fault("insulation_decay", t, g_start_s=1e-9, decade_s=decade, g_max_s=1e-5)],
                            4 * decade + 10.0)
    return temp_figures(b), [b], rules_fired(b)


def run_depolarisation(displacement: bool):
    def run(u: Unit, soak: bool):
        tau_d = 3.0
        b, t_f = heated_fault_run(u, lambda t: [Fault("depolarisation", t, tau_s=tau_d)], 30.0, displacement)
        first = next(iter(firing(b.alerts, after_ns=b.t_ns(t_f))), None)
        delay = alert_delay_s(first, b.records, b.t_ns(t_f + 3 * tau_d))     # from 95 % of the way down
        figs = temp_figures(b)
        figs.append(fig_le("alert_delay_s", delay, 5.0, " s") if not displacement else fig_info("alert_delay_s", delay))
        return figs, [b], rules_fired(b)
    return run


# --------------------------------------------------------------------------- fault detection

def run_partial_breakdown(frac: float):
    def run(u: Unit, soak: bool):
        decay_s = 300.0 if soak else 120.0
        t_start = max(0.5 * u.params.thermal_tau_s, 4.0)
        t_step = t_start + 5.0 + decay_s
        faults = shapes.partial_breakdown(u.params, t_step, frac, decay_s, 4.0, 1e-9, "triangle",
                                          u.params.rated_voltage_v, u.drive_hz)
        b = u.bench(Drive.constant("triangle", u.params.rated_voltage_v, u.drive_hz), faults)
        b.sample(4.0)
        b.until(t_start, step_s=10.0)
        b.sample(5.0 + decay_s + 10.0)
        b.finish()
        brk = next(iter(firing(b.alerts, ["dielectric_breakdown"], b.t_ns(t_step))), None)
        ins = next(iter(firing(b.alerts, ["insulation_degradation"])), None)
        lead = None if ins is None else (b.t_ns(t_step) - ins.t_ns) / 1e9
        return ([fig_le("breakdown_delay_s", alert_delay_s(brk, b.records, b.t_ns(t_step)), 1.0, " s"),
                 fig_info("insulation_alert_lead_s", lead),
                 fig_info("temp_err_max_c", abs_stats(temp_errors(b.records, b.truth()))[1])], [b], rules_fired(b))
    return run


def run_broken_wire(u: Unit, soak: bool):
    onset = 5.0
    b = u.bench(Drive.constant("triangle", u.params.rated_voltage_v, u.drive_hz), [Fault("broken_wire", onset)])
    b.sample(120.0 if soak else 20.0)
    b.finish()
    after = [value(r, "temp_measured") for r in b.records if r["t0_ns"] >= b.t_ns(onset)]
    measured = None if not after or any(x is None for x in after) else max(after)
    wire = next(iter(firing(b.alerts, ["broken_wire"])), None)
    return ([fig_le("temp_measured_while_broken", measured, 0.0),
             fig_le("temp_err_max_c", abs_stats(temp_errors(b.records, b.truth()))[1], 2.5, " C"),
             fig_info("broken_wire_delay_s", alert_delay_s(wire, b.records, b.t_ns(onset)))], [b], rules_fired(b))


# --------------------------------------------------------------------------- heat: Table 1 conditions

def run_heat(u: Unit, soak: bool):
    """200 V triangle: 6 s sampled from cold, then 2 s at 0.5, 1, 2 and 4 tau (soak: 4 s every
    quarter tau up to 5 tau), the gaps unseen."""
    tau = u.params.thermal_tau_s
    b = u.bench(Drive.constant("triangle", 200.0, u.drive_hz))
    b.sample(6.0)
    marks = np.arange(0.25, 5.01, 0.25) if soak else (0.5, 1.0, 2.0, 4.0)
    for k in marks:
        b.until(k * tau, step_s=10.0)
        b.sample(4.0 if soak else 2.0)
    b.finish()
    truth = b.truth()
    peak = max(tw["temp_rise_c"] for tw in truth.values())
    mean, worst = abs_stats(temp_errors(b.records, truth))
    return ([fig_le("temp_err_mean_c", mean, max(0.5, 0.02 * peak), text="<= max(0.5 C, 2 % of peak)"),
             fig_le("temp_err_max_c", worst, 0.5 + 0.04 * peak, text="<= 0.5 C + 4 % of peak"),
             fig_info("peak_rise_c", peak)], [b],
            rules_fired(b))


# --------------------------------------------------------------------------- closed loop, model mode

LOOP_CONFIG = {"compensation": {"enabled": True, "mode": "model"}}


def amplitude_error(truth_windows: dict[str, list]) -> float:
    """End-of-run stroke amplitude (mean of the last 10 windows) over the cold start's, - 1."""
    disp = np.asarray(truth_windows["disp_amplitude_m"], float)
    return float(np.mean(disp[-10:]) / disp[0] - 1.0)


def uncompensated(u: Unit, duration_s: float) -> tuple[float, float]:
    """(peak rise, end-of-run amplitude error) of the same unit with no loop, all on the fast
    path (its amplitudes are a cycle's, not a sampled one's)."""
    b = u.bench(Drive.constant("triangle", u.params.rated_voltage_v, u.drive_hz))
    b.skip(duration_s, step_s=0.5)
    b.finish()
    w = b.sim.truth["windows"]
    return max(w["temp_rise_c"]), amplitude_error(w)


def run_loop(min_heating_c: float | None):
    def run(u: Unit, soak: bool):
        # commands take effect at frame starts: frames of at most 0.2 s
        u = dataclasses.replace(u, frame_s=min(u.frame_s, 0.2))
        if not soak:
            u = dataclasses.replace(u, params=dataclasses.replace(u.params, thermal_tau_s=20.0))
        duration = 4.0 * u.params.thermal_tau_s
        rise0, err0 = uncompensated(u, duration)
        if min_heating_c is not None and rise0 < min_heating_c + 1.0:
            # a hotter unit of the same kind: R_th scaled to heat past the condition
            u = dataclasses.replace(u, params=dataclasses.replace(
                u.params, r_th_k_per_w=u.params.r_th_k_per_w * (min_heating_c + 1.5) / rise0))
            rise0, err0 = uncompensated(u, duration)
        b = u.bench(Drive.constant("triangle", u.params.rated_voltage_v, u.drive_hz), config=LOOP_CONFIG,
                    cmd_latency_s=u.cmd_latency_s)
        b.sample(duration)
        b.finish()
        heat = (Figure("uncompensated_rise_c", rise0, f">= {min_heating_c:g} C", min_heating_c, None)
                if min_heating_c is not None else fig_info("uncompensated_rise_c", rise0))
        return ([fig_abs_le("amplitude_err_end_frac", amplitude_error(b.sim.truth["windows"]), 0.008), heat,
                 fig_info("uncompensated_err_end_frac", err0), fig_info("commands", float(len(b.commands)))],
                [b], rules_fired(b))
    return run


# --------------------------------------------------------------------------- healthy

def healthy_drive(rng: np.random.Generator | None = None) -> Drive:
    """Every drive change a plant makes: amplitude, frequency, waveform, pauses, ramps, a
    bipolar sine and a sweep (randomised x0.8-1.2 in amplitude and frequency with ``rng``)."""
    a = (lambda: 1.0) if rng is None else (lambda: float(rng.uniform(0.8, 1.2)))
    v = lambda x: min(x * a(), 200.0)  # noqa: E731
    seg = [Segment("triangle", v(200.0), 100.0 * a(), 20.0), Segment("off", duration_s=5.0),
           Segment("sine", v(120.0), 100.0 * a(), 15.0), Segment("sine", v(160.0), 180.0 * a(), 15.0),
           Segment("trapezoid", v(150.0), 60.0 * a(), 15.0), Segment("off", duration_s=2.0),
           Segment("triangle", v(100.0), 100.0 * a(), 10.0, vpp_end_v=200.0),
           Segment("sine", v(100.0), 40.0 * a(), 15.0, offset_v=0.0),
           Segment("triangle", v(200.0), 150.0 * a(), 20.0, drive_hz_end=80.0)]
    return Drive(seg, repeat=True)


def run_healthy(u: Unit, soak: bool):
    duration = 3600.0 if soak else 135.0
    restarts = [Restart(900.0, 2.0), Restart(2000.0, 30.0)] if soak else [Restart(100.0, 1.5)]
    drive = healthy_drive(None if u.seed is None else u.rng(1))
    b = u.bench(drive, restarts=restarts, impact_rate_hz=0.0)
    b.sample(duration)
    b.finish()
    return ([fig_le("alerts_firing", count_firing(b), 0.0),
             fig_le("impact_events", float(sum(e.get("kind") == "impact" for e in b.events)), 0.0)], [b],
            rules_fired(b))


# --------------------------------------------------------------------------- registry and runner

def _scenarios() -> dict[str, Scenario]:
    s = [Scenario("wear_sessions", "piezo1", 100.0, run_wear_sessions),
         Scenario("intermittent_wire", "piezo1", 180.0, run_intermittent),
         Scenario("insulation_decay", "piezo1", 180.0, run_insulation_decay),
         Scenario("depolarisation_disp", "piezo1", 180.0, run_depolarisation(True)),
         Scenario("depolarisation_vi", "piezo1", 180.0, run_depolarisation(False)),
         Scenario("partial_breakdown_50", "piezo1", 100.0, run_partial_breakdown(0.5)),
         Scenario("partial_breakdown_20", "piezo1", 100.0, run_partial_breakdown(0.2)),
         Scenario("broken_wire", "piezo1", 180.0, run_broken_wire)]
    s += [Scenario(f"heat_{pre[0]}{pre[-1]}_{hz:g}", pre, hz, run_heat, fixed_hz=True)
          for pre, hz in (("piezo1", 100.0), ("piezo1", 120.0), ("piezo1", 180.0), ("piezo3", 500.0),
                          ("piezo3", 700.0))]
    s += [Scenario("loop_p1_180", "piezo1", 180.0, run_loop(None), fixed_hz=True),
          Scenario("loop_p3_700", "piezo3", 700.0, run_loop(45.0), fixed_hz=True),
          Scenario("healthy_p1", "piezo1", 180.0, run_healthy), Scenario("healthy_p3", "piezo3", 180.0, run_healthy)]
    return {x.name: x for x in s}


SCENARIOS: dict[str, Scenario] = _scenarios()


def warm_up() -> None:
    """Import the pipeline's stages (their compiled kernels load from the cache once per
    process, seconds), so a scenario's cost is its own."""
    from piezowatch.monitor.pipeline import DEFAULT_STAGES, STAGE_REGISTRY

    for name in DEFAULT_STAGES:
        __import__(STAGE_REGISTRY[name].partition(":")[0])


def run_scenario(name: str, variant: str = "aaaa", seed: int | None = None, soak: bool = False) -> ScenarioResult:
    """One scenario on one variant (``"abab"``...) and draw (None: the nominal unit)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; scenarios: {', '.join(SCENARIOS)}")
    scn = SCENARIOS[name]
    warm_up()
    unit = make_unit(scn, variant, seed)
    t0 = time.process_time()
    figures, benches, notes = scn.run(unit, soak)
    cpu = time.process_time() - t0
    return ScenarioResult(name, variant, seed, scn.preset, tuple(figures), cpu,
                          sum(b.sim.t_s for b in benches), sum(b.sampled_s for b in benches), notes)


def run_matrix(names=None, variants=CORNERS, seeds=(None,), soak: bool = False, progress=None) -> list[ScenarioResult]:
    """Every scenario x variant x draw, in that order."""
    out = []
    for name in names or SCENARIOS:
        for v in variants:
            for seed in seeds:
                out.append(run_scenario(name, v, seed, soak))
                if progress:
                    progress(out[-1])
    return out


__all__ = ["ALL_VARIANTS", "CORNERS", "SCENARIOS", "ScenarioResult", "Unit", "draw_params", "make_unit",
           "run_matrix", "run_scenario", "pairs"]
