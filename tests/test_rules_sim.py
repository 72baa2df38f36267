"""Fault rules on the physical simulator (models/sim): detection delays from the true onset.

Randomised actuators (``ActuatorParams.randomised``), the real stage chain
features -> temperature -> diagnostics -> rules, 0.5 s event-time windows.
A delay is measured from the fault's true onset to the *end* of the window
whose record fired the alert (when all its data was there).
"""

import numpy as np
import pytest

from piezowatch.models import window as windowing
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.diagnostics import DiagnosticsStage
from piezowatch.models.features import FeatureStage
from piezowatch.models.impacts import ImpactStage
from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault, Restart, Segment, Simulator
from piezowatch.models.temperature import TemperatureStage
from piezowatch.monitor.stages import ActuatorContext
from piezowatch.rules.engine import RuleEngineStage

T0 = 1_700_000_000_000_000_000


def simulate(params, drive, faults, duration_s, seed=0, per_window=None, impacts=False, events=None, **kw):
    sim = Simulator(params, drive, faults, seed=seed, t0_ns=T0, **kw)
    ctx = ActuatorContext("s", "a", Descriptor.merge(params.meta("s", "a")))
    stages = [FeatureStage(ctx), TemperatureStage(ctx), DiagnosticsStage(ctx)]
    stages += ([ImpactStage(ctx)] if impacts else []) + [RuleEngineStage(ctx)]
    ws = windowing.WindowerState(0.5)
    recs = []
    seq = None
    for _ in range(int(round(duration_s / sim.frame_s))):
        f = sim.next_frame()
        restart = seq is not None and f.seq <= seq
        seq = f.seq
        ws, done = windowing.push(ws, f, discontinuity=not recs or restart)
        for w in done:
            rec = {"t_ns": w.mid_ns, "end_ns": w.end_ns}
            for s in stages:
                s.process(w, rec, ctx)
            if per_window:
                per_window(sim, rec)
            recs.append(rec)
    if events is not None:
        events.extend(ctx.events)
    return ctx.alerts, recs, sim


def firing(alerts):
    return {a.rule: a for a in reversed(alerts) if a.status == "firing"}


def delay_s(alert, recs, onset_s):
    end = next(r["end_ns"] for r in recs if r["t_ns"] == alert.t_ns)
    return (end - T0) / 1e9 - onset_s


@pytest.mark.parametrize("preset,seed", [("piezo1", 1), ("piezo3", 2), ("bender", 3)])
def test_broken_wire_within_1s(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, None, [Fault("broken_wire", onset)], onset + 6, seed=seed)
    fired = firing(alerts)
    assert set(fired) == {"broken_wire"}
    assert 0 < delay_s(fired["broken_wire"], recs, onset) <= 1.0


@pytest.mark.parametrize("preset,seed", [("piezo1", 4), ("piezo3", 5), ("bender", 6)])
def test_breakdown_within_1s(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, None, [Fault("breakdown", onset)], onset + 4, seed=seed)
    fired = firing(alerts)
    assert "dielectric_breakdown" in fired and "broken_wire" not in fired
    assert 0 < delay_s(fired["dielectric_breakdown"], recs, onset) <= 1.0


@pytest.mark.parametrize("preset,seed", [("piezo1", 7), ("bender", 8)])
def test_intermittent_within_5s(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, None, [Fault("intermittent_wire", onset, rate_hz=1.0)], onset + 10, seed=seed)
    fired = firing(alerts)
    assert set(fired) == {"intermittent_connection"}
    assert 0 < delay_s(fired["intermittent_connection"], recs, onset) <= 5.0


def test_insulation_degradation_fires_before_the_breakdown():
    rng = np.random.default_rng(9)
    p = ActuatorParams.randomised(rng, "piezo1")
    faults = [Fault("insulation_decay", 15.0, g_start_s=1e-9, decade_s=15.0), Fault("breakdown", 90.0)]
    alerts, recs, _ = simulate(p, None, faults, 95.0, seed=9)
    fired = firing(alerts)
    ins, brk = fired["insulation_degradation"], fired["dielectric_breakdown"]
    assert ins.t_ns < brk.t_ns - 20e9
    assert delay_s(brk, recs, 90.0) <= 1.0
    assert ins.starts_at_ns > T0 + 15e9   # nothing before the onset


@pytest.mark.parametrize("preset,seed", [("piezo1", 10), ("bender", 11)])
def test_depolarisation_within_5s_of_completion(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    f = Fault("depolarisation", onset, tau_s=2.0)
    alerts, recs, _ = simulate(p, None, [f], onset + 15, seed=seed, displacement=True)
    fired = firing(alerts)
    assert set(fired) == {"depolarisation"}
    complete = onset + 3 * f.tau_s   # 95 % of the way to the floor
    assert delay_s(fired["depolarisation"], recs, complete) <= 5.0
    assert fired["depolarisation"].starts_at_ns > T0 + onset * 1e9


def test_wear_across_sessions_fires_within_5_plus_minus_1_5_percent():
    """Wear while driven (C and stroke per volt -5 % per 20k cycles), sessions of 20 s, idle 25 s."""
    rng = np.random.default_rng(12)
    p = ActuatorParams.randomised(rng, "piezo1")
    drive = Drive.sessions(16, on_s=20.0, off_s=25.0, waveform="triangle", vpp_v=200.0, drive_hz=100.0)
    truth = {}
    alerts, recs, sim = simulate(p, drive, [Fault("wear", 0.0, wear_cycles=20_000.0, wear_frac=0.05)],
                                 16 * 45.0, seed=12, displacement=True,
                                 per_window=lambda sim, rec: truth.__setitem__(rec["t_ns"], 1 - sim._wear_factor()))
    fired = firing(alerts)
    assert set(fired) == {"wear"}
    w = fired["wear"]
    assert 0.035 <= truth[w.t_ns] <= 0.065
    last = recs[-1]
    assert last["wear_onset_ns"] is not None and last["wear_onset_ns"] < w.t_ns
    # Projection to -20 %: the true rate is 5 % per 200 s of driving, 20 s per 45 s.
    true_rate_per_s = 0.05 / 200.0 * 20.0 / 45.0
    expect = (0.20 - truth[recs[-1]["t_ns"]]) / true_rate_per_s
    assert last["wear_remaining_life_s"] == pytest.approx(expect, rel=0.35)


def test_overheating_fires_within_3s_of_the_true_crossing():
    # piezo3 at 700 Hz heats ~+43 °C (thesis Table 1); a short thermal tau and a low
    # limit make it cross 40 °C in half a minute.
    p = ActuatorParams.preset("piezo3", thermal_tau_s=60.0, max_temp_c=40.0)
    alerts, recs, sim = simulate(p, Drive.constant("triangle", 200.0, 700.0), [], 40.0, seed=3)
    tw = sim.truth["windows"]
    cross_ns = next(t for t, temp in zip(tw["t_ns"], tw["temp_c"]) if temp > 40.0)
    fired = firing(alerts)
    assert set(fired) == {"overheating"} and fired["overheating"].severity == "critical"
    oh = fired["overheating"]
    assert abs(oh.starts_at_ns - cross_ns) <= 1.0e9          # the pending start: the crossing
    assert 0 < (oh.t_ns - cross_ns) / 1e9 <= 3.0               # for = 2 s
    assert "above its limit of 40" in oh.annotations["summary"]


def healthy_drive():
    seg = [Segment("triangle", 200.0, 100.0, 20.0), Segment("off", duration_s=5.0),
           Segment("sine", 120.0, 100.0, 15.0), Segment("sine", 160.0, 180.0, 15.0),
           Segment("trapezoid", 150.0, 60.0, 15.0), Segment("off", duration_s=2.0),
           Segment("triangle", 100.0, 100.0, 10.0, vpp_end_v=200.0),       # amplitude ramp
           Segment("sine", 100.0, 40.0, 15.0, offset_v=0.0),               # bipolar
           Segment("triangle", 200.0, 150.0, 20.0, drive_hz_end=80.0)]    # frequency sweep
    return Drive(seg, repeat=True)


@pytest.mark.parametrize("preset,seed", [("piezo1", 13), ("piezo3", 14)])
def test_healthy_fleet_every_drive_change_raises_nothing(preset, seed):
    rng = np.random.default_rng(seed)
    p = ActuatorParams.randomised(rng, preset)
    events = []
    alerts, recs, _ = simulate(p, healthy_drive(), [], 135.0, seed=seed, restarts=[Restart(100.0, 1.5)],
                               impacts=True, events=events)
    assert [(a.rule, a.status) for a in alerts] == []
    assert events == []
    assert sum(r["dropout_count"] for r in recs) == 0


def test_healthy_bender_slow_drive_raises_nothing():
    rng = np.random.default_rng(15)
    p = ActuatorParams.randomised(rng, "bender")
    drive = Drive([Segment("triangle", 100.0, 1.0, 20.0), Segment("off", duration_s=5.0),
                   Segment("sine", 60.0, 0.5, 20.0), Segment("sine", 80.0, 5.0, 20.0, offset_v=0.0)], repeat=True)
    events = []
    alerts, recs, _ = simulate(p, drive, [], 130.0, seed=15, impacts=True, events=events)
    assert [(a.rule, a.status) for a in alerts] == []
    assert events == []


@pytest.mark.soak
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("preset,seed", [("piezo1", 21), ("piezo3", 22), ("bender", 23)])
def test_soak_healthy_fleet_one_hour(preset, seed):
    """An hour per actuator of every drive change, two driver restarts: no alert, no impact."""
    rng = np.random.default_rng(seed)
    p = ActuatorParams.randomised(rng, preset)
    drive = healthy_drive() if preset != "bender" else Drive(
        [Segment("triangle", 100.0, 1.0, 20.0), Segment("off", duration_s=5.0), Segment("sine", 60.0, 0.5, 20.0),
         Segment("sine", 80.0, 5.0, 20.0, offset_v=0.0), Segment("trapezoid", 90.0, 2.0, 20.0)], repeat=True)
    events = []
    alerts, _, _ = simulate(p, drive, [], 3600.0, seed=seed,
                            restarts=[Restart(900.0, 2.0), Restart(2000.0, 30.0)], impacts=True, events=events)
    assert [(a.rule, a.status) for a in alerts] == []
    assert events == []
