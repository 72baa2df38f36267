"""Fault rules on the physical simulator (models/sim): detection delays from the true onset.

Randomised actuators (``ActuatorParams.randomised``) through the real pipeline
(:class:`~piezowatch.monitor.pipeline.ActuatorPipeline`: stream checks, 0.5 s event-time
windows, features -> state -> insulation -> stroke -> faults -> rules). A delay is
measured from the fault's true onset to the *end* of the window whose record fired the
alert (when all its data was there).
"""

import numpy as np
import pytest

from piezowatch.models.descriptor import Descriptor
from piezowatch.models.sim import laws
from piezowatch.models.sim.scenarios import CORNERS
from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault, Restart, Segment, Simulator
from piezowatch.monitor.alerts.pipeline import DEFAULT_INHIBIT_RULES
from piezowatch.monitor.pipeline import ActuatorPipeline

T0 = 1_700_000_000_000_000_000
STAGES = ["features", "state", "insulation", "stroke", "faults", "rules"]


def simulate(params, drive, faults, duration_s, seed=0, per_window=None, stages=STAGES, **kw):
    """Records and alert transitions of the pipeline over a simulated actuator."""
    sim = Simulator(params, drive, faults, seed=seed, t0_ns=T0, **kw)
    pipe = ActuatorPipeline("s", "a", Descriptor.merge(params.meta("s", "a")), stage_names=stages)
    recs, alerts = [], []
    for _ in range(int(round(duration_s / sim.frame_s))):
        for out in pipe.on_frame(sim.next_frame()):
            if per_window:
                per_window(sim, out.record)
            recs.append(out.record)
            alerts += out.alerts
    return alerts, recs, sim


def firing(alerts):
    """The first firing transition of each rule."""
    return {a.rule: a for a in reversed(alerts) if a.status == "firing"}


def delivered(alerts):
    """The rules that fired and that no other firing rule inhibits (the alert pipeline's
    default inhibitions: a breakdown mutes insulation degradation, ...)."""
    fired = firing(alerts)
    labels = {r: {"alertname": r, "site": "s", "actuator": "a"} for r in fired}
    return {r for r in fired if not any(rule.inhibits(labels[o], labels[r]) for o in fired if o != r
                                        for rule in DEFAULT_INHIBIT_RULES)}


def delay_s(alert, recs, onset_s):
    end = next(r["end_ns"] for r in recs if r["t_ns"] == alert.t_ns)
    return (end - T0) / 1e9 - onset_s


def triangle_path_ohm(p, share, vpp=200.0, hz=None):
    """The resistance of a path carrying ``share`` of the capacitive rms current under the
    default unipolar triangle 0..vpp: rms(V) = vpp/√3, rms(C·dV/dt) = 2·C·vpp·f."""
    hz = hz or p.default_drive_hz
    return (vpp / np.sqrt(3.0)) / (share * 2.0 * p.capacitance_f * vpp * hz)


@pytest.mark.parametrize("preset,seed", [("piezo1", 1), ("piezo3", 2), ("bender", 3)])
def test_broken_wire_within_1s(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, None, [Fault("broken_wire", onset)], onset + 6, seed=seed)
    fired = firing(alerts)
    assert set(fired) == {"broken_wire"}
    assert 0 < delay_s(fired["broken_wire"], recs, onset) <= 1.0
    before = [r["current_ratio"] for r in recs if r["end_ns"] <= T0 + onset * 1e9 and r["current_ratio"] is not None]
    assert len(before) >= 20 and np.median(before) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("preset,seed", [("piezo1", 4), ("piezo3", 5), ("bender", 6)])
def test_breakdown_within_1s(preset, seed):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, None, [Fault("breakdown", onset)], onset + 4, seed=seed)
    fired = firing(alerts)
    assert delivered(alerts) == {"dielectric_breakdown"}
    assert 0 < delay_s(fired["dielectric_breakdown"], recs, onset) <= 1.0
    assert fired["dielectric_breakdown"].starts_at_ns > T0 + onset * 1e9


@pytest.mark.parametrize("preset,seed,share", [("piezo1", 16, 0.2), ("piezo3", 17, 0.5)])
def test_partial_breakdown_after_insulation_decay_within_1s(preset, seed, share):
    """Insulation decays for a minute (a decade per 15 s), then falls in one step to a path
    carrying ``share`` of the capacitive current: the warning first, the breakdown within 1 s."""
    rng = np.random.default_rng(seed)
    p = ActuatorParams.randomised(rng, preset)
    onset = float(rng.uniform(75, 80))
    faults = [Fault("insulation_decay", 15.0, g_start_s=1e-9, decade_s=15.0),
              Fault("breakdown", onset, r_ohm=triangle_path_ohm(p, share))]
    alerts, recs, _ = simulate(p, None, faults, onset + 5, seed=seed)
    fired = firing(alerts)
    ins, brk = fired["insulation_degradation"], fired["dielectric_breakdown"]
    assert ins.t_ns < T0 + onset * 1e9 and ins.starts_at_ns > T0 + 15e9
    assert 0 < delay_s(brk, recs, onset) <= 1.0
    assert delivered(alerts) == {"dielectric_breakdown"}
    # The path's share as the record reads it (the in-phase part of its current: half, for
    # a path across a unipolar triangle), on top of the decayed insulation's.
    after = [r["resistive_ratio"] for r in recs if r["t_ns"] > T0 + (onset + 1.5) * 1e9]
    assert np.median(after) == pytest.approx(0.5 * share + 0.5 * share * 1e-4 / (1e-4 + 1 / triangle_path_ohm(p, share))
                                             + 0.02, rel=0.35)


@pytest.mark.parametrize("preset,seed,drive", [
    ("piezo1", 7, None), ("piezo3", 20, None), ("bender", 8, Drive.constant("sine", 100.0, 5.0)),
    pytest.param("bender", 8, None, marks=pytest.mark.xfail(
        strict=True, reason="features: a 1 Hz triangle's windows are one ramp each, and fit_current "
                            "gives no fit there (C and I0 collinear), so no drop-out is found"))])
def test_intermittent_within_5s(preset, seed, drive):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, drive, [Fault("intermittent_wire", onset, rate_hz=1.0)], onset + 10, seed=seed)
    fired = firing(alerts)
    assert set(fired) == {"intermittent_connection"}          # no insulation, no breakdown
    assert 0 < delay_s(fired["intermittent_connection"], recs, onset) <= 5.0
    assert max(r["insulation_decades"] or 0.0 for r in recs) < 0.5
    assert all(r["dropouts_10s"] == 0 for r in recs if r["t_ns"] < T0 + onset * 1e9)


@pytest.mark.parametrize("offset_v,g_max", [(None, 1e-4), (0.0, 1e-3)], ids=["unipolar-dc", "bipolar-ac"])
def test_insulation_degradation_fires_before_the_breakdown(offset_v, g_max):
    """With a DC bias the DC path warns decades early; bipolar, the in-phase one does."""
    rng = np.random.default_rng(9)
    p = ActuatorParams.randomised(rng, "piezo1")
    drive = Drive.constant("triangle", 200.0, 100.0, offset_v=offset_v)
    faults = [Fault("insulation_decay", 15.0, g_start_s=1e-9, decade_s=15.0, g_max_s=g_max), Fault("breakdown", 130.0)]
    alerts, recs, _ = simulate(p, drive, faults, 135.0, seed=9)
    fired = firing(alerts)
    ins, brk = fired["insulation_degradation"], fired["dielectric_breakdown"]
    assert ins.t_ns < brk.t_ns - 20e9
    assert 0 < delay_s(brk, recs, 130.0) <= 1.0
    assert ins.starts_at_ns > T0 + 15e9   # nothing before the onset
    g_at = 1e-9 * 10 ** ((ins.starts_at_ns - T0) / 1e9 / 15.0 - 1.0)
    w_c = 2 * np.pi * 100.0 * p.capacitance_f
    if offset_v is None:                   # the DC path: long before the leak matters to the AC current
        assert g_at < 0.01 * w_c
    else:                                  # in phase: a decade above tan δ
        assert 0.05 < g_at / w_c < 0.4
    assert delivered(alerts) == {"dielectric_breakdown"}


@pytest.mark.parametrize("preset,seed,displacement", [("piezo1", 10, True), ("bender", 11, True),
                                                      ("piezo1", 18, False), ("piezo3", 19, False)])
def test_depolarisation_within_5s_of_completion(preset, seed, displacement):
    rng = np.random.default_rng(seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset)
    f = Fault("depolarisation", onset, tau_s=2.0)
    alerts, recs, _ = simulate(p, None, [f], onset + 15, seed=seed, displacement=displacement)
    fired = firing(alerts)
    rule = "depolarisation" if displacement else "depolarisation_suspected"
    assert set(fired) == {rule}
    complete = onset + 3 * f.tau_s   # 95 % of the way to the floor
    assert delay_s(fired[rule], recs, complete) <= 5.0
    assert fired[rule].starts_at_ns > T0 + onset * 1e9
    assert fired[rule].severity == ("critical" if displacement else "warning")


def test_overheating_fires_within_3s_of_the_true_crossing():
    # piezo3 at 700 Hz heats ~+43 °C (thesis Table 1); a short thermal tau and a low
    # limit make it cross 40 °C in half a minute.
    p = ActuatorParams.preset("piezo3", thermal_tau_s=60.0, max_temp_c=40.0)
    alerts, recs, sim = simulate(p, Drive.constant("triangle", 200.0, 700.0), [], 40.0, seed=3)
    tw = sim.truth["windows"]
    cross_ns = next(t for t, temp in zip(tw["t_ns"], tw["temp_c"]) if temp > 40.0)
    fired = firing(alerts)
    assert "overheating" in fired and fired["overheating"].severity == "critical"
    assert set(fired) <= {"overheating", "overheating_predicted"}
    if "overheating_predicted" in fired:                        # the forecast comes first
        assert fired["overheating_predicted"].t_ns < cross_ns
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


def bender_drive():
    return Drive([Segment("triangle", 100.0, 1.0, 20.0), Segment("off", duration_s=5.0),
                  Segment("sine", 60.0, 0.5, 20.0), Segment("sine", 80.0, 5.0, 20.0, offset_v=0.0)], repeat=True)


@pytest.mark.parametrize("preset,seed", [("piezo1", 13), ("piezo3", 14)])
def test_healthy_fleet_every_drive_change_raises_nothing(preset, seed):
    rng = np.random.default_rng(seed)
    p = ActuatorParams.randomised(rng, preset)
    alerts, recs, _ = simulate(p, healthy_drive(), [], 135.0, seed=seed, restarts=[Restart(100.0, 1.5)])
    assert [(a.rule, a.status) for a in alerts] == []
    assert max(r["dropouts_10s"] for r in recs) == 0
    ratios = np.array([r["current_ratio"] for r in recs if r["current_ratio"] is not None])
    assert len(ratios) > 200 and np.percentile(ratios, 2) > 0.85 and np.percentile(ratios, 98) < 1.15
    assert max(r["insulation_decades"] or 0.0 for r in recs) < 0.5
    assert sum(r["resistive_step"] for r in recs) == 0 and sum(r["capacitance_step"] for r in recs) == 0


def test_healthy_bender_slow_drive_raises_nothing():
    rng = np.random.default_rng(15)
    p = ActuatorParams.randomised(rng, "bender")
    alerts, recs, _ = simulate(p, bender_drive(), [], 130.0, seed=15)
    assert [(a.rule, a.status) for a in alerts] == []
    ratios = [r["current_ratio"] for r in recs if r["current_ratio"] is not None]
    assert len(ratios) > 150 and np.median(ratios) == pytest.approx(1.0, abs=0.05)


@pytest.mark.soak
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("preset,seed", [("piezo1", 21), ("piezo3", 22), ("bender", 23)])
def test_soak_healthy_fleet_one_hour(preset, seed):
    """An hour per actuator of every drive change, two driver restarts: no alert."""
    rng = np.random.default_rng(seed)
    p = ActuatorParams.randomised(rng, preset)
    drive = healthy_drive() if preset != "bender" else Drive(
        bender_drive().segments + [Segment("trapezoid", 90.0, 2.0, 20.0)], repeat=True)
    alerts, _, _ = simulate(p, drive, [], 3600.0, seed=seed, restarts=[Restart(900.0, 2.0), Restart(2000.0, 30.0)])
    assert [(a.rule, a.status) for a in alerts] == []


def matrix_case(kind, preset, seed):
    """One randomised detection case: (delay from the reference time or None, the rules
    delivered). The onset, the actuator's scatter and the noise follow the seed, and so do
    the forms of the simulator's laws (the four corners of C(V), loss, thermal and wear
    in turn: models/sim/laws.py)."""
    rng = np.random.default_rng(1000 + seed)
    onset = float(rng.uniform(15, 20))
    p = ActuatorParams.randomised(rng, preset, **laws.forms_of(CORNERS[seed % len(CORNERS)]))
    drive = Drive.constant("sine", 100.0, 5.0) if preset == "bender" and kind == "intermittent_wire" else None
    disp, ref, dur = kind == "depolarisation_disp", onset, onset + 6
    if kind in ("broken_wire", "breakdown"):
        faults = [Fault(kind, onset)]
    elif kind.startswith("partial"):
        onset = ref = onset + 45
        faults = [Fault("insulation_decay", 15.0, g_start_s=1e-9, decade_s=15.0),
                  Fault("breakdown", onset, r_ohm=triangle_path_ohm(p, float(kind.split("_")[1])))]
        dur = onset + 4
    elif kind == "intermittent_wire":
        faults, dur = [Fault(kind, onset, rate_hz=1.0)], onset + 10
    else:
        faults, ref, dur = [Fault("depolarisation", onset, tau_s=2.0)], onset + 6.0, onset + 15
    alerts, recs, _ = simulate(p, drive, faults, dur, seed=seed, displacement=disp)
    rule = MATRIX_RULES[kind]
    fired = firing(alerts)
    return (delay_s(fired[rule], recs, ref) if rule in fired else None), delivered(alerts)


MATRIX_RULES = {"broken_wire": "broken_wire", "breakdown": "dielectric_breakdown", "partial_0.5": "dielectric_breakdown",
                "partial_0.2": "dielectric_breakdown", "intermittent_wire": "intermittent_connection",
                "depolarisation_disp": "depolarisation", "depolarisation": "depolarisation_suspected"}
MATRIX_LIMIT_S = {"intermittent_wire": 5.0, "depolarisation_disp": 5.0, "depolarisation": 5.0}


@pytest.mark.soak
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("kind,presets", [
    ("broken_wire", ("piezo1", "piezo3", "bender")), ("breakdown", ("piezo1", "piezo3", "bender")),
    ("partial_0.5", ("piezo1", "piezo3")), ("partial_0.2", ("piezo1", "piezo3")),
    ("intermittent_wire", ("piezo1", "piezo3", "bender")), ("depolarisation_disp", ("piezo1", "piezo3", "bender")),
    ("depolarisation", ("piezo1", "piezo3"))])
def test_soak_detection_matrix(kind, presets):
    """Eight randomised actuators per preset, two on each corner of the laws' forms: every
    fault found within its delay (1 s, or 5 s; depolarisations from their completion), and
    no rule but its own delivered."""
    for preset in presets:
        for seed in range(8):
            delay, rules = matrix_case(kind, preset, seed)
            assert delay is not None and delay <= MATRIX_LIMIT_S.get(kind, 1.0), (preset, seed, delay)
            assert rules == {MATRIX_RULES[kind]}, (preset, seed, rules)
