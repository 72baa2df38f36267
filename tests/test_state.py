"""The physical state (models/state.py) on the simulator: temperature through drives, gaps and faults.

A simulated actuator (:mod:`piezowatch.models.sim.physics`, randomised around the thesis'
presets) runs through the real per-actuator pipeline (stream checks, event-time windows,
the ``features`` and ``state`` stages); the estimates are compared with the simulator's
ground truth per 0.5 s window. Where a test needs a whole heat-up in a few seconds of CPU
it either fast-forwards the simulator between sampled stretches (the estimator then sees a
gap in the data, as after a monitor outage) or gives the actuator a short thermal time
constant (stated in the test). The criteria are issue 16's: through faults the mean error
within 1 °C and the worst within 2.5 °C; under Table 1's conditions the mean within
max(0.5 °C, 2 % of the peak rise) and the worst within 0.5 °C + 4 % of it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezowatch.models.descriptor import Descriptor
from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault, Restart, Segment, Simulator
from piezowatch.models.state import DEFAULTS, Estimator, Params, PhysicalState
from piezowatch.monitor import pipeline as pl

STAGES = ["features", "state"]


def make_pipeline(params: ActuatorParams, models_cfg: dict | None = None, stages=STAGES, **meta) -> pl.ActuatorPipeline:
    desc = Descriptor.merge({"site": "s", "actuator": "a"}, dict(params.meta("s", "a"), **meta))
    return pl.ActuatorPipeline("s", "a", desc, 0.5, list(stages), {"models": models_cfg or {}})


def feed(pipe: pl.ActuatorPipeline, sim: Simulator, seconds: float) -> list[dict]:
    out = []
    for _ in range(int(round(seconds * sim.fs / sim.n))):
        out += [o.record for o in pipe.on_frame(sim.next_frame())]
    return out


def restart_pipeline(pipe: pl.ActuatorPipeline) -> pl.ActuatorPipeline:
    """What a monitor restart does: the checkpoint through JSON, a new pipeline from it."""
    return pl.ActuatorPipeline.from_dict(json.loads(json.dumps(pipe.to_dict())), config=pipe.ctx.config,
                                         stage_names=pipe.stage_names)


def truth_rise(sim: Simulator) -> dict[int, float]:
    w = sim.truth["windows"]
    return dict(zip(w["t_ns"], w["temp_rise_c"]))


def paired(records: list[dict], truth: dict[int, float], key: str = "temp_rise_c", measured_only: bool = True):
    """(true rise, estimate, t_s) arrays over the complete windows that have both."""
    rows = []
    for r in records:
        g = r["t0_ns"] // 500_000_000 * 500_000_000
        if g in truth and r["complete"] and r.get(key) is not None and (r["temp_measured"] or not measured_only):
            rows.append((truth[g], r[key], r["t0_ns"] / 1e9))
    a = np.array(rows, dtype=float).reshape(-1, 3)
    return a[:, 0], a[:, 1], a[:, 2]


def heat_ok(err: np.ndarray, peak: float) -> tuple[bool, str]:
    mean, worst = float(np.mean(np.abs(err))), float(np.max(np.abs(err)))
    ok = mean <= max(0.5, 0.02 * peak) and worst <= 0.5 + 0.04 * peak
    return ok, f"peak {peak:.1f} °C, mean |error| {mean:.2f} °C, worst {worst:.2f} °C"


# --------------------------------------------------------------------------- thesis Table 1

TABLE1 = [("piezo1", 100.0, 16.0), ("piezo1", 120.0, 19.0), ("piezo1", 180.0, 29.0),
          ("piezo3", 500.0, 27.0), ("piezo3", 700.0, 43.0)]


@pytest.mark.parametrize("preset,hz,table_rise_c", TABLE1)
def test_table1_conditions(preset, hz, table_rise_c):
    """200 V triangle at the thesis' frequencies, randomised actuators, real time constants.

    Sampled for 10 s from the cold start, then fast-forwarded to 0.5, 1, 2 and 4 τ with 3 s
    sampled at each: over each gap in the data the state keeps both hypotheses (the drive
    ran on, or stopped) until the first window says which; one actuator of each pair is
    given no thermal_tau_s in its descriptor.
    """
    for seed, tau_known in ((11, True), (12, False)):
        rng = np.random.default_rng(seed + int(hz))
        p = ActuatorParams.randomised(rng, preset)
        sim = Simulator(p, Drive.constant("triangle", 200.0, hz), seed=seed, sample_rate_hz=10_000.0 * (1 + (hz > 300)))
        pipe = make_pipeline(p, **({} if tau_known else {"thermal_tau_s": None}))
        recs = feed(pipe, sim, 10.0)
        for k in (0.5, 1.0, 2.0, 4.0):
            sim.fast_forward(k * p.thermal_tau_s - sim.t_s, drive_off=False, step_s=10.0)
            recs += feed(pipe, sim, 3.0)
        tr, est, _ = paired(recs, truth_rise(sim))
        assert tr.max() > 0.7 * table_rise_c                       # the simulator reproduces Table 1
        ok, msg = heat_ok(est - tr, tr.max())
        print(f"{preset} {hz:g} Hz, tau {'given' if tau_known else 'identified'}: {msg}")
        assert ok, msg
        last = recs[-1]
        assert last["thermal_resistance_c_per_w"] == pytest.approx(p.r_th_k_per_w, rel=0.15)
        if tau_known or last["thermal_tau_s"] is not None:   # four 3 s glimpses may leave τ unidentified
            assert last["thermal_tau_s"] == pytest.approx(p.thermal_tau_s, rel=0.15)
        _, thesis, _ = paired(recs, truth_rise(sim), "temp_rise_thesis_c")
        assert np.max(np.abs(thesis - est)) < 1.0 + 0.05 * tr.max()   # at constant drive the thesis agrees


# --------------------------------------------------------------------------- any drive

def changing_drive(hz_scale: float = 1.0, seg_s: float = 12.0) -> Drive:
    f = hz_scale
    return Drive([Segment("triangle", 200, 120 * f, 2 * seg_s),
                  Segment("triangle", 150, 120 * f, seg_s),       # amplitude −25 %
                  Segment("triangle", 150, 180 * f, seg_s),       # frequency
                  Segment("sine", 150, 180 * f, seg_s),           # waveform
                  Segment("sine", 190, 150 * f, seg_s),           # all three at once
                  Segment("off", duration_s=seg_s),
                  Segment("triangle", 200, 120 * f, seg_s)])      # back to the first drive


@pytest.mark.parametrize("preset,seed,hz_scale,fs", [("piezo1", 3, 1.0, 10_000.0), ("piezo3", 4, 4.0, 20_000.0)])
def test_amplitude_frequency_and_waveform_changes(preset, seed, hz_scale, fs):
    """τ = 40 s so the run spans most of a heat-up. The first amplitude step teaches the
    amplitude dependence of C (b, per volt of 2√2·rms); no drive change is a step of C."""
    p = ActuatorParams.randomised(np.random.default_rng(seed), preset, thermal_tau_s=40.0)
    sim = Simulator(p, changing_drive(hz_scale), seed=seed, sample_rate_hz=fs)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 96.0)
    tr, est, _ = paired(recs, truth_rise(sim))
    assert tr.max() > 15.0
    err = est - tr
    assert np.mean(np.abs(err)) < 0.5 and np.max(np.abs(err)) < 1.0, (np.mean(np.abs(err)), np.max(np.abs(err)))
    assert min(r["cap_step_frac"] for r in recs) > -0.002            # none read as a non-thermal step
    b = recs[-1]["cap_amp_coeff_per_v"] * np.sqrt(2 / 3)   # per volt of Vpp: a triangle's 2√2·rms is √(2/3)·Vpp
    assert b == pytest.approx(p.beta_amp / p.rated_voltage_v, rel=0.1)


def test_slow_amplitude_ramp_is_not_read_as_temperature():
    """A compensation loop's gradual amplitude change: b (learnt from one step) removes it."""
    p = ActuatorParams.randomised(np.random.default_rng(8), "piezo1", thermal_tau_s=60.0)
    drive = Drive([Segment("triangle", 200, 120, 8), Segment("triangle", 170, 120, 8),
                   Segment("triangle", 170, 120, 24, vpp_end_v=200.0)])       # +18 % over 24 s
    sim = Simulator(p, drive, seed=8, sample_rate_hz=10_000.0)
    recs = feed(make_pipeline(p), sim, 40.0)
    tr, est, t = paired(recs, truth_rise(sim))
    ramp = t - t[0] > 16.0
    # Without b the ramp's +2.6 % of C would read as +5 °C.
    assert np.max(np.abs(est[ramp] - tr[ramp])) < 0.5


# --------------------------------------------------------------------------- restarts

def test_monitor_restart_mid_run_keeps_the_state():
    p = ActuatorParams.randomised(np.random.default_rng(21), "piezo1", thermal_tau_s=60.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=21, sample_rate_hz=10_000.0)
    pipe = make_pipeline(p)
    feed(pipe, sim, 10.0)
    sim.fast_forward(40.0)                      # the monitor is down 40 s, the actuator keeps heating
    after = feed(restart_pipeline(pipe), sim, 5.0)
    tr, est, _ = paired(after, truth_rise(sim))
    assert tr.min() > 10.0
    assert np.max(np.abs(est - tr)) < 0.5
    # Contrast: a fresh estimator takes the hot actuator for a cold one.
    fresh = feed(make_pipeline(p), sim, 2.0)
    tr_f, est_f, _ = paired(fresh, truth_rise(sim))
    assert np.mean(tr_f - est_f) > 10.0


def test_checkpoint_without_gap_gives_identical_records():
    """Live and offline give the same estimates: a JSON checkpoint mid-run changes nothing."""
    def run(split: bool):
        p = ActuatorParams.randomised(np.random.default_rng(5), "piezo1", thermal_tau_s=60.0)
        sim = Simulator(p, Drive([Segment("triangle", 200, 150, 5), Segment("sine", 150, 150, 5)]), seed=5,
                        sample_rate_hz=10_000.0)
        pipe = make_pipeline(p)
        recs = feed(pipe, sim, 4.0)
        if split:
            pipe = restart_pipeline(pipe)
        return recs + feed(pipe, sim, 6.0)
    a, b = run(False), run(True)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert set(PhysicalState.record_keys()) <= set(a[-1])


def test_driver_restart_pause_and_new_drive():
    """Driver restart (output off 15 s, same drive), a pause, then a new drive: the residual
    heat is carried over by the thermal model, never taken for a cold start."""
    p = ActuatorParams.randomised(np.random.default_rng(31), "piezo1", thermal_tau_s=40.0)
    drive = Drive([Segment("triangle", 200, 180, 45), Segment("off", duration_s=20), Segment("sine", 160, 130, 10)])
    sim = Simulator(p, drive, seed=31, restarts=[Restart(at_s=25.0, down_s=15.0)], sample_rate_hz=10_000.0)
    recs = feed(make_pipeline(p), sim, 60.0)
    truth = truth_rise(sim)
    tr, est, _ = paired(recs, truth, measured_only=False)
    assert np.mean(np.abs(est - tr)) < 0.5 and np.max(np.abs(est - tr)) < 2.5
    restarts = [r for r in recs if r["warm_restart"] or r["cold_start"]]
    assert [r["cold_start"] for r in restarts] == [1.0, 0.0, 0.0]   # commissioning, then two warm ones
    g = restarts[-1]["t0_ns"] // 500_000_000 * 500_000_000
    assert truth[g] > 5.0 and restarts[-1]["temp_rise_c"] == pytest.approx(truth[g], abs=1.0)
    off = [r for r in recs if not r["drive_on"]]
    assert off and all(r["temp_measured"] == 0.0 for r in off)


# --------------------------------------------------------------------------- overheating

def test_overheating_crossing_and_prediction():
    """piezo1 at 180 Hz heads for ~+29 °C; max_temp_c = 47 °C is crossed at ~+22 °C (τ = 30 s)."""
    p = ActuatorParams.randomised(np.random.default_rng(41), "piezo1", thermal_tau_s=30.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=41, sample_rate_hz=10_000.0)
    recs = feed(make_pipeline(p, {"state": {"overheat_horizon_s": 300}}, max_temp_c=47.0), sim, 75.0)
    w = sim.truth["windows"]
    t_true = next(t for t, temp in zip(w["t_ns"], w["temp_c"]) if temp > 47.0)
    t_est = next(r["t_ns"] for r in recs if r["temp_c"] > 47.0)
    assert abs(t_est - t_true) / 1e9 <= 2.0
    warn = next(r for r in recs if r["overheat_predicted"])
    assert warn["t_ns"] < t_true - 10e9
    # The predicted crossing (warning time + time to max) lands near the true one.
    assert warn["t_ns"] / 1e9 + warn["time_to_max_temp_s"] == pytest.approx(t_true / 1e9, abs=10.0)
    last = recs[-1]
    assert last["time_to_max_temp_s"] == 0.0
    assert last["linear_limit_c"] == p.curie_c - 50.0
    assert last["curie_margin_c"] == pytest.approx(p.curie_c - 50.0 - last["temp_c"])


def test_no_overheating_prediction_when_the_steady_state_stays_below():
    p = ActuatorParams.randomised(np.random.default_rng(42), "piezo1", thermal_tau_s=20.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 100.0), seed=42, sample_rate_hz=10_000.0)  # ~+16 °C
    recs = feed(make_pipeline(p), sim, 45.0)
    assert recs[-1]["predicted_steady_temp_c"] == pytest.approx(25.0 + p.r_th_k_per_w * recs[-1]["loss_power_w"], rel=0.1)
    assert all(r["time_to_max_temp_s"] is None and r["overheat_predicted"] == 0.0 for r in recs)


# --------------------------------------------------------------------------- the estimator alone

FEAT = dict(drive_on=1.0, drive_steady=1.0, drive_hz=100.0, vpp_v=200.0, v_amp_v=163.3, shape_factor=0.577,
            v_mean_v=100.0, ipp_a=0.2, capacitance_f=2.5e-6, capacitance_sigma_f=2.5e-10, loss_power_w=0.2)


def test_thesis_mode_is_selectable_and_validated():
    d = Descriptor(max_temp_c=80.0)
    est = Estimator(Params.from_descriptor(d, {"mode": "thesis"}))
    est.update(500_000_000, FEAT)
    out = est.update(10**9, dict(FEAT, ipp_a=0.2 * 1.049, capacitance_f=2.5e-6 * 1.0049))
    assert out["temp_rise_thesis_c"] == pytest.approx(10.0) and out["temp_rise_c"] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="mode"):
        Params.from_descriptor(d, {"mode": "magic"})


def test_drive_off_from_the_start_reports_ambient():
    est = Estimator(Params())
    out = est.update(500_000_000, {"drive_on": 0.0})
    assert out["temp_rise_c"] == 0.0 and out["temp_c"] == 25.0 and out["temp_measured"] == 0.0
    assert out["time_to_max_temp_s"] is None and out["temp_rise_thesis_c"] is None
    again = Estimator(Params(), type(est.st)(**json.loads(json.dumps(est.to_dict()))))
    assert again.st == est.st


def test_a_capacitor_gone_from_the_wire_is_no_reading():
    """A C a third of the expected (a broken wire's fit, a short) is rejected, not cooling."""
    est = Estimator(Params())
    for k in range(1, 5):
        est.update(k * 500_000_000, FEAT)
    out = est.update(5 * 500_000_000, dict(FEAT, capacitance_f=0.8e-6))
    assert out["temp_measured"] == 0.0 and out["temp_implausible"] == 1.0
    assert out["temp_rise_c"] >= 0.0 and out["cap_step_frac"] == pytest.approx(0.0, abs=1e-4)


def test_config_keys_are_the_defaults():
    from piezowatch.monitor.config import StateModelConfig
    assert set(StateModelConfig.model_fields) == set(DEFAULTS) | {"cap_temp_coeff_per_c"}


# --------------------------------------------------------------------------- through faults

@pytest.mark.parametrize("name,faults,displacement", [
    ("intermittent wire", [Fault("intermittent_wire", 10.0)], False),
    ("insulation decay", [Fault("insulation_decay", 10.0, decade_s=10.0)], False),
    ("depolarisation", [Fault("depolarisation", 20.0)], False),
    ("depolarisation with displacement", [Fault("depolarisation", 20.0)], True),
])
def test_temperature_through_faults(name, faults, displacement):
    """Each fault moves C or the current its own way; none is read as a temperature."""
    p = ActuatorParams.randomised(np.random.default_rng(5), "piezo1", thermal_tau_s=60.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 150.0), faults=faults, seed=5, sample_rate_hz=10_000.0,
                    displacement=displacement)
    recs = feed(make_pipeline(p), sim, 50.0)
    tr, est, _ = paired(recs, truth_rise(sim), measured_only=False)
    err = np.abs(est - tr)
    print(f"{name}: peak {tr.max():.1f} °C, mean |error| {err.mean():.2f} °C, worst {err.max():.2f} °C")
    assert tr.max() > 8.0 and err.mean() <= 1.0 and err.max() <= 2.5
    steps = min(r["cap_step_frac"] for r in recs)
    if name.startswith("depolarisation"):
        assert steps < -0.02               # the simulator's c_drop is 3 %: a non-thermal step of C
    else:
        assert steps > -0.002              # a drop-out or a leak is no step of C


def test_a_broken_wire_is_no_temperature_reading():
    """No current: no capacitor to read. The thermal model goes on with no power flowing,
    its σ growing; never +434 °C, never −200 °C."""
    p = ActuatorParams.randomised(np.random.default_rng(51), "piezo1", thermal_tau_s=40.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), faults=[Fault("broken_wire", onset_s=5.0)],
                    seed=51, sample_rate_hz=10_000.0)
    recs = feed(make_pipeline(p), sim, 40.0)
    tr, est, t = paired(recs, truth_rise(sim), measured_only=False)
    assert np.max(np.abs(est - tr)) < 0.5
    after = [r for r in recs if r["t0_ns"] / 1e9 > t[0] + 6.0]
    assert after and all(r["temp_measured"] == 0.0 for r in after)
    sig = [r["temp_rise_sigma_c"] for r in after]
    assert sig[-1] > sig[0]


@pytest.mark.parametrize("sessions", [8])
def test_wear_across_sessions_is_no_cooling(sessions):
    """Sessions of 40 s with 120 s idle between (τ = 30 s), C −0.4 % per session from the
    third: every restart reads within 1 °C, and the non-thermal change of C is the wear."""
    p = ActuatorParams.randomised(np.random.default_rng(3), "piezo1", thermal_tau_s=30.0)
    on_s, off_s, hz = 40.0, 120.0, 150.0
    wear = Fault("wear", onset_s=2 * (on_s + off_s), wear_cycles=on_s * hz / 0.004 * 0.05, wear_frac=0.05)
    sim = Simulator(p, Drive.sessions(sessions, on_s, off_s, "triangle", 200.0, hz), faults=[wear], seed=3,
                    sample_rate_hz=5_000.0)
    pipe = make_pipeline(p, stages=["features", "state", "insulation", "stroke", "wear"])
    restarts, errs = [], []
    for _ in range(sessions):
        for _ in range(int(round((on_s + off_s) * sim.fs / sim.n))):
            for o in pipe.on_frame(sim.next_frame()):
                r = o.record
                truth = sim.state.temp_c - p.ambient_c
                if r["temp_measured"]:
                    errs.append(r["temp_rise_c"] - truth)
                if r["wear_reading"]:
                    restarts.append((r["temp_rise_c"] - truth, r["cap_nonthermal_frac"], sim._wear_factor() - 1.0))
    # The wear here is fast (0.4 % in 40 s of driving, 36 %/h), and during a session it is
    # read as a cooling until the next restart tells it apart: 0.8 °C by a session's end.
    errs = np.abs(np.array(errs))
    assert errs.mean() < 1.0 and errs.max() < 2.0
    assert len(restarts) == sessions - 1
    for err, u, wear_true in restarts:
        assert abs(err) < 1.0 and u == pytest.approx(wear_true, abs=0.001)
    assert restarts[-1][2] < -0.015
