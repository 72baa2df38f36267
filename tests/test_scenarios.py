"""The acceptance scenario harness (models/sim/scenarios.py, harness.py, shapes.py) itself.

These tests check that the harness measures what it says: its errors are zero when the
pipeline is fed the truth, delays run from the right instants, the wear truth and the
in-process command link behave as specified, the draws stay in their ranges. The
acceptance targets themselves are asserted in tests/test_acceptance.py.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from piezowatch.models.sim import harness, laws, scenarios, shapes
from piezowatch.models.sim.harness import Bench, CommandLink, Figure, T0_NS
from piezowatch.models.sim.physics import OPTIONAL_META_FIELDS, ActuatorParams, Drive, Fault
from piezowatch.monitor import pipeline as pl
from piezowatch.monitor.stages import Product

ORACLE: dict = {}


@dataclasses.dataclass(frozen=True)
class Oracle(Product):
    temp_c: float
    temp_measured: float


class OracleStage:
    """Writes the simulator's true temperature (plus ``ORACLE["offset"]``) as the estimate."""

    name = "oracle"
    requires: tuple = ()
    provides = Oracle

    def __init__(self, ctx=None):
        pass

    def process(self, window, inputs, ctx):
        sim = ORACLE["sim"]
        tw = sim.truth["windows"]
        if tw["t_ns"] and tw["t_ns"][-1] == window.grid_start_ns:
            temp = tw["temp_c"][-1]
        else:                                   # the simulator's window still open: its running mean
            acc = sim.state.window
            assert sim.t0_ns + acc["id"] * sim.window_ns == window.grid_start_ns
            temp = acc["temp"] / acc["w"]
        return Oracle(temp + ORACLE.get("offset", 0.0), 1.0)

    def to_dict(self):
        return {}

    def load(self, state):
        pass


@pytest.fixture
def oracle(monkeypatch):
    monkeypatch.setitem(pl.STAGE_REGISTRY, "oracle", f"{__name__}:OracleStage")
    ORACLE.clear()
    yield ORACLE
    ORACLE.clear()


@pytest.mark.parametrize("offset", [0.0, 0.7])
def test_temperature_error_is_zero_when_fed_the_truth(oracle, offset):
    # heating, a monitor gap (fast path) and frames that do not fit the window grid
    p = ActuatorParams.preset("piezo1", thermal_tau_s=60.0, **laws.forms_of("abab"))
    b = Bench(p, Drive.constant("triangle", 200.0, 180.0), sample_rate_hz=8000.0, frame_s=0.15, stages=["oracle"])
    oracle.update(sim=b.sim, offset=offset)
    b.sample(6.0)
    b.skip(40.0)
    b.sample(6.0)
    b.finish()
    err = harness.temp_errors(b.records, b.truth())
    assert err.size >= 20 and b.sim.state.temp_c - 25 > 10
    assert np.all(np.abs(err - offset) < 1e-12)                     # exactly the offset
    incomplete = [r for r in b.records if not r["complete"]]
    assert incomplete                                               # windows cut by the gap are left out
    assert err.size == len(b.records) - len(incomplete)


def test_alert_delay_runs_from_the_instant_to_the_end_of_the_firing_window():
    p = ActuatorParams.preset("piezo1")
    b = Bench(p, Drive.constant("triangle", 200.0, 100.0), [Fault("broken_wire", 5.3)], sample_rate_hz=4000.0,
              frame_s=0.1)
    b.sample(8.0)
    b.finish()
    alert = harness.firing(b.alerts, ["broken_wire"])[0]
    rec = next(r for r in b.records if r["t_ns"] == alert.t_ns)
    delay = harness.alert_delay_s(alert, b.records, b.t_ns(5.3))
    assert delay == pytest.approx((rec["end_ns"] - T0_NS) / 1e9 - 5.3, abs=1e-9)
    assert 0.0 < delay <= 1.0 and rec["t0_ns"] <= b.t_ns(5.3) + 1e9
    assert harness.alert_delay_s(None, b.records, 0) is None
    # an alert whose record is not known (a rule firing between windows): its own time
    fake = dataclasses.replace(alert, t_ns=b.t_ns(6.0) + 1)
    assert harness.alert_delay_s(fake, b.records, b.t_ns(5.0)) == pytest.approx(1.0 + 1e-9)


def test_figure_verdicts():
    assert Figure("x", 0.5, "<= 1", None, 1.0).passed is True
    assert Figure("x", 1.5, "<= 1", None, 1.0).passed is False
    assert Figure("x", None, "<= 1", None, 1.0).passed is False             # not measured is no pass
    assert Figure("x", float("nan"), "<= 1", None, 1.0).passed is False
    assert Figure("x", 3.0).passed is None                                  # reported only
    assert Figure("x", -0.05, "", 0.04, 0.06).passed is False


def test_command_link_latency_and_newest_seq():
    link = CommandLink(0.5)
    link.send([{"type": "amplitude_scale", "scale": 0.97, "seq": 1}], 2.0)
    link.send([{"type": "other"}, {"type": "amplitude_scale", "scale": 0.95, "seq": 3}], 2.1)
    link.send([{"type": "amplitude_scale", "scale": 0.99, "seq": 2}], 2.2)   # stale: seq 3 went first
    assert [link.due(t) for t in (2.45, 2.5, 2.6, 2.7, 3.0)] == [None, 0.97, 0.95, None, None]
    assert link.applied == [(2.5, 1, 0.97), (2.6, 3, 0.95)] and link.pending == []


def test_closed_loop_in_process_applies_commands_after_the_latency():
    p = ActuatorParams.preset("piezo1", thermal_tau_s=25.0)
    b = Bench(p, Drive.constant("triangle", 200.0, 180.0), sample_rate_hz=8000.0, frame_s=0.1,
              config=scenarios.LOOP_CONFIG, cmd_latency_s=1.0)
    b.sample(30.0)
    b.finish()
    assert len(b.commands) > 20 and b.link.applied
    first_sent = min(c["t_ns"] for c in b.commands)
    applied_s = b.link.applied[0][0]
    assert applied_s >= (first_sent - T0_NS) / 1e9 + 1.0 - 1e-9
    scale = np.asarray(b.sim.truth["windows"]["amplitude_scale"])
    assert scale[0] == 1.0 and scale[-1] < 0.99                      # the loop lowered the drive


def test_session_plan_truth():
    plan = shapes.wear_sessions(n_sessions=5, on_s=10.0, off_s=90.0, onset_session=1, loss_per_session=0.004)
    assert plan.session_of(0.0) == 0 and plan.session_of(99.9) == 0 and plan.session_of(100.0) == 1
    assert plan.loss_after(1) == 0.0 and plan.loss_after(3) == pytest.approx(0.008)
    # 12 % more at 0.4 % per 10 s driven: 300 s of driving from 5 s into session 2, i.e. exactly
    # 30 periods (5 s, the gap, 29 sessions and gaps, 5 s)
    assert plan.time_to_loss_s(205.0, 0.08, 0.20) == pytest.approx(3000.0, rel=1e-9)
    assert plan.time_to_loss_s(250.0, 0.08, 0.20) == pytest.approx(50.0 + 29 * 100.0 + 10.0, rel=1e-9)
    t = 205.0
    assert plan.time_to_loss_s(t, 0.25, 0.20) == 0.0
    # the simulator's wear follows the plan: 0.4 % per wearing session
    p = ActuatorParams.preset("piezo1", noiseless=True)
    b = Bench(p, plan.drive, plan.faults, sample_rate_hz=4000.0, frame_s=0.5)
    for s in plan.starts_s:
        b.until(s)
        b.sample(plan.on_s)
    b.finish()
    loss = np.asarray(b.sim.truth["windows"]["wear_loss_frac"])
    assert loss.max() == pytest.approx(plan.loss_after(5), rel=1e-6)
    assert b.sim.state.cycles == pytest.approx(5 * 10.0 * 100.0, rel=1e-6)


def test_wear_figures_are_exact_on_synthetic_records():
    plan = shapes.wear_sessions(n_sessions=40, on_s=10.0, off_s=90.0, onset_session=4)
    w = int(harness.WINDOW_S * 1e9)
    truth, records = {}, []
    rate = plan.loss_per_session / plan.on_s                         # per driven second
    for k in range(40):
        for j in range(20):
            t_s = k * plan.period_s + j * 0.5
            loss = plan.loss_after(k) + (rate * j * 0.5 if k >= plan.onset_session else 0.0)
            g = T0_NS + int(t_s * 1e9)
            truth[g] = {"temp_c": 25.0, "wear_loss_frac": loss}
            true_life = plan.time_to_loss_s(t_s + 0.25, loss, 0.2)
            records.append({"t0_ns": g, "t_ns": g + w // 2, "end_ns": g + w, "complete": True, "temp_c": 25.0,
                            "wear_onset_ns": float(T0_NS + int(plan.onset_s * 1e9)),
                            "wear_remaining_life_s": 1.1 * true_life})

    class FakeBench:
        def t_ns(self, t_s):
            return T0_NS + int(round(t_s * 1e9))

        def truth(self):
            return truth

    fb = FakeBench()
    fb.records = records
    assert scenarios.onset_error_sessions(fb, plan) == 0.0
    assert scenarios.remaining_life_error(fb, plan, 0.08, 0.2) == pytest.approx(0.1, rel=1e-6)
    assert scenarios.cold_start_error(fb, plan) == 0.0


def test_draws_are_physical_and_the_same_unit_for_every_variant():
    scn = scenarios.SCENARIOS["heat_p1_180"]
    units = [scenarios.make_unit(scn, v, 7) for v in scenarios.CORNERS]
    strip = lambda p: {k: x for k, x in dataclasses.asdict(p).items() if not k.endswith("_law")}  # noqa: E731
    assert all(strip(u.params) == strip(units[0].params) for u in units)
    assert [u.params.loss_law for u in units] == ["conductance", "relaxation", "relaxation", "conductance"]
    assert units[0].drive_hz == 180.0                                 # Table 1: the frequency is the condition
    taus, rates, omitted = [], [], []
    for seed in range(60):
        u = scenarios.make_unit(scenarios.SCENARIOS["intermittent_wire"], "aaaa", seed)
        taus.append(u.params.thermal_tau_s)
        rates.append(u.sample_rate_hz / u.drive_hz)
        omitted.append(len(u.omit))
        assert set(u.omit) <= set(OPTIONAL_META_FIELDS) and u.params.mains_hz in (50.0, 60.0)
        assert 0.0 < u.params.tan_delta < 0.04 and 0.1 < u.params.beta_amp < 0.4
        m = u.params.meta("s", "a", omit=u.omit)
        assert all(k not in m for k in u.omit)
    assert 120.0 <= min(taus) and max(taus) <= 900.0 and max(taus) / min(taus) > 4
    assert 19 < min(rates) and max(rates) < 81 and 0 < np.mean(omitted) < 4
    assert scenarios.make_unit(scn, "aaaa", None).params == ActuatorParams.preset("piezo1")


def test_result_is_json_and_names_its_cost():
    r = scenarios.run_scenario("broken_wire", "baba")
    d = json.loads(json.dumps(r.to_dict()))
    assert d["variant"] == "baba" and d["seed"] is None and d["sampled_s"] == pytest.approx(20.0)
    assert r.cpu_s > 0 and r.event_s == pytest.approx(20.0)
    assert r.figure("temp_measured_while_broken").target == "<= 0"
    assert {f["name"] for f in d["figures"]} == {f.name for f in r.figures}
    with pytest.raises(ValueError, match="unknown scenario"):
        scenarios.run_scenario("nope")
    with pytest.raises(ValueError, match="variant code"):
        scenarios.run_scenario("broken_wire", "abc")


# ---------------------------------------------------------------------------- every scenario, corner variants

TRUTH_CHECKS = {
    # what the scenario must be, whatever the estimators say (truth-only figures)
    "heat_p1_100": lambda r: r.value("peak_rise_c") == pytest.approx(16.0, rel=0.15),
    "heat_p1_120": lambda r: r.value("peak_rise_c") == pytest.approx(19.0, rel=0.15),
    "heat_p1_180": lambda r: r.value("peak_rise_c") == pytest.approx(29.0, rel=0.15),
    "heat_p3_500": lambda r: r.value("peak_rise_c") == pytest.approx(27.0, rel=0.15),
    "heat_p3_700": lambda r: r.value("peak_rise_c") == pytest.approx(43.0, rel=0.15),
    "loop_p3_700": lambda r: r.value("uncompensated_rise_c") >= 45.0,
    "loop_p1_180": lambda r: r.value("uncompensated_err_end_frac") > 0.05,
    "wear_sessions": lambda r: r.event_s > 29 * 600.0 + 30 * 8.0 - 1.0,
}


@pytest.mark.parametrize("variant", scenarios.CORNERS)
@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_every_scenario_runs_on_the_corner_variants(name, variant):
    r = scenarios.run_scenario(name, variant)
    assert r.scenario == name and r.variant == variant and r.figures
    assert any(f.passed is not None for f in r.figures)
    for f in r.figures:
        assert f.value is None or math.isfinite(f.value), f
    assert r.sampled_s > 0 and r.event_s >= r.sampled_s - 1e-6
    check = TRUTH_CHECKS.get(name)
    assert check is None or check(r)
    print(f"{name} {variant}: {r.cpu_s:.2f} s CPU, " + ", ".join(f"{f.name}={f.value}" for f in r.figures))


@pytest.mark.soak
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_soak_randomised_matrix(name):
    """Every variant on two randomised units each (the quick forms): the harness holds up on
    any draw (no acceptance target asserted) and a unit is the same across variants."""
    for seed in (0, 1):
        for variant in scenarios.ALL_VARIANTS:
            r = scenarios.run_scenario(name, variant, seed)
            assert all(f.value is None or math.isfinite(f.value) for f in r.figures)
            assert r.sampled_s > 0
            print(f"{name} {variant} seed {seed}: {r.cpu_s:.1f} s CPU, passed={r.passed} {r.notes}")


@pytest.mark.soak
@pytest.mark.timeout(7200)
@pytest.mark.parametrize("variant", scenarios.CORNERS)
@pytest.mark.parametrize("name", list(scenarios.SCENARIOS))
def test_soak_long_forms_on_the_corners(name, variant):
    """The long forms (an hour of healthy drive, sessions of a minute, loops over four of the
    unit's own time constants of 2-15 min) on a randomised unit."""
    r = scenarios.run_scenario(name, variant, 0, soak=True)
    assert all(f.value is None or math.isfinite(f.value) for f in r.figures)
    if name in ("loop_p3_700", "wear_sessions"):    # the others' truth moves with the randomised R_th, tan d
        assert TRUTH_CHECKS[name](r)
    print(f"{name} {variant}: {r.cpu_s:.1f} s CPU, passed={r.passed} {r.notes}")
