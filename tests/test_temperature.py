"""Self-heating temperature estimators validated on the simulator (issue 3).

A simulated actuator (:mod:`piezowatch.models.sim.physics`, randomised around
the thesis' presets) runs through the real per-actuator pipeline (stream
checks, event-time windows) with the ``features`` and ``temperature`` stages;
the estimates are compared with the simulator's ground-truth temperature per
0.5 s window. Where a test needs the whole heat-up in a few seconds of CPU it
either fast-forwards the simulator between sampled stretches (the estimator
then sees a gap, as after a monitor outage) or gives the actuator a short
thermal time constant (stated in the test).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezowatch.models.descriptor import Descriptor
from piezowatch.models.sim.physics import ActuatorParams, Drive, Restart, Segment, Simulator
from piezowatch.models.temperature import TEMPERATURE_KEYS, Params, TempState, update
from piezowatch.monitor import pipeline as pl

STAGES = {"features": "piezowatch.models.features:FeatureStage",
          "temperature": "piezowatch.models.temperature:TemperatureStage"}


# --------------------------------------------------------------------------- harness (also used by test_thermal)

@pytest.fixture(autouse=True)
def _stages(monkeypatch):
    for name, where in STAGES.items():
        monkeypatch.setitem(pl.STAGE_REGISTRY, name, where)


def make_pipeline(params: ActuatorParams, models_cfg: dict | None = None, **meta_overrides) -> pl.ActuatorPipeline:
    meta = dict(params.meta("s", "a"), **meta_overrides)
    desc = Descriptor.merge({"site": "s", "actuator": "a"}, meta)
    return pl.ActuatorPipeline("s", "a", desc, 0.5, list(STAGES), {"models": models_cfg or {}})


def feed(pipe: pl.ActuatorPipeline, sim: Simulator, seconds: float) -> list[dict]:
    out = []
    for _ in range(int(round(seconds * sim.fs / sim.n))):
        out += [o.record for o in pipe.on_frame(sim.next_frame())]
    return out


def restart_pipeline(pipe: pl.ActuatorPipeline) -> pl.ActuatorPipeline:
    """What a monitor restart does: the checkpoint through JSON, a new pipeline from it."""
    return pl.ActuatorPipeline.from_dict(json.loads(json.dumps(pipe.to_dict())), config=pipe.ctx.config)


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


# --------------------------------------------------------------------------- thesis Table 1

TABLE1 = [("piezo1", 100.0, 16.0), ("piezo1", 120.0, 19.0), ("piezo1", 180.0, 29.0),
          ("piezo3", 500.0, 27.0), ("piezo3", 700.0, 43.0)]


@pytest.mark.parametrize("preset,hz,table_rise_c", TABLE1)
def test_table1_conditions_both_estimators(preset, hz, table_rise_c):
    """200 V triangle at the thesis' frequencies, two randomised actuators each, real time constants.

    Sampled for 6 s from the cold start, then fast-forwarded to 0.5, 1, 2 and 4 τ with 2 s
    sampled at each: the estimator bridges each gap with its stored cold baseline.
    """
    true_all, cap_all, thesis_all = [], [], []
    for seed in (11, 12):
        rng = np.random.default_rng(seed + int(hz))
        p = ActuatorParams.randomised(rng, preset)
        sim = Simulator(p, Drive.constant("triangle", 200.0, hz), seed=seed)
        pipe = make_pipeline(p)
        recs = feed(pipe, sim, 6.0)
        for k in (0.5, 1.0, 2.0, 4.0):
            sim.fast_forward(k * p.thermal_tau_s - sim.t_s, drive_off=False, step_s=10.0)
            recs += feed(pipe, sim, 2.0)
        truth = truth_rise(sim)
        tr, cap, _ = paired(recs, truth)
        tr2, th, _ = paired(recs, truth, "temp_rise_thesis_c")
        assert sum(r["cold_start_baseline"] for r in recs) == 1.0   # the gaps did not re-baseline
        assert tr.max() > 0.7 * table_rise_c                       # the simulator reproduces Table 1
        true_all.append(tr), cap_all.append(cap), thesis_all.append(th)
    tr, cap, th = (np.concatenate(x) for x in (true_all, cap_all, thesis_all))
    sel = tr >= 1.0
    for name, est in (("capacitance", cap), ("thesis", th)):
        err = est - tr
        print(f"{preset} {hz:g} Hz {name}: true rise up to {tr.max():.1f} °C, mean relative error "
              f"{np.mean(np.abs(err[sel]) / tr[sel]) * 100:.2f} %, max error {np.max(np.abs(err)):.2f} °C")
        assert np.mean(np.abs(err[sel]) / tr[sel]) < 0.05, "mean relative error of the rise over 5 %"
        assert np.all(np.abs(err) <= 1.0 + 0.07 * tr), f"max error {np.max(np.abs(err)):.2f} °C"
    # On this clean constant drive both agree to a fraction of a degree.
    assert np.max(np.abs(cap - th)) < 0.5


# --------------------------------------------------------------------------- any drive

def changing_drive(hz_scale: float = 1.0, seg_s: float = 12.0) -> Drive:
    f = hz_scale
    return Drive([Segment("triangle", 200, 120 * f, 2 * seg_s),
                  Segment("triangle", 150, 120 * f, seg_s),       # amplitude −25 %
                  Segment("triangle", 150, 180 * f, seg_s),       # frequency
                  Segment("sine", 150, 180 * f, seg_s),           # waveform
                  Segment("sine", 190, 150 * f, seg_s)])          # all three at once


@pytest.mark.parametrize("preset,seed,hz_scale,fs", [("piezo1", 3, 1.0, 10_000.0), ("piezo3", 4, 4.0, 20_000.0)])
def test_drive_independent_estimator_under_amplitude_frequency_and_waveform_changes(preset, seed, hz_scale, fs):
    # τ = 40 s so 72 s of drive spans most of a heat-up.
    p = ActuatorParams.randomised(np.random.default_rng(seed), preset, thermal_tau_s=40.0)
    sim = Simulator(p, changing_drive(hz_scale), seed=seed, sample_rate_hz=fs)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 72.0)
    truth = truth_rise(sim)
    tr, cap, _ = paired(recs, truth)
    tr2, th, _ = paired(recs, truth, "temp_rise_thesis_c")
    assert tr.max() > 8.0
    cap_mae, thesis_mae = np.mean(np.abs(cap - tr)), np.mean(np.abs(th - tr2))
    print(f"{preset}: drive-independent MAE {cap_mae:.3f} °C, thesis formula MAE {thesis_mae:.1f} °C")
    assert cap_mae < 2.0 and np.max(np.abs(cap - tr)) < 2.0
    assert thesis_mae > 10.0          # the thesis' formula assumes a fixed drive: tens of degrees off
    # b of C ∝ 1 + b·Vpp identified from the amplitude steps (simulator: beta_amp / V_rated).
    b = recs[-1]["cap_amp_coeff_per_v"]
    assert b == pytest.approx(p.beta_amp / p.rated_voltage_v, rel=0.1)


def test_slow_amplitude_ramp_is_not_read_as_temperature():
    """A compensation loop's gradual amplitude change: b (learnt from one step) removes it."""
    p = ActuatorParams.randomised(np.random.default_rng(8), "piezo1", thermal_tau_s=60.0)
    drive = Drive([Segment("triangle", 200, 120, 8), Segment("triangle", 170, 120, 8),
                   Segment("triangle", 170, 120, 24, vpp_end_v=200.0)])       # +18 % over 24 s
    sim = Simulator(p, drive, seed=8, sample_rate_hz=10_000.0)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 40.0)
    tr, cap, t = paired(recs, truth_rise(sim))
    ramp = t - t[0] > 16.0
    # Without b the ramp's +2.6 % of C would read as +5 °C.
    assert np.max(np.abs(cap[ramp] - tr[ramp])) < 1.0


# --------------------------------------------------------------------------- restarts

def test_monitor_restart_mid_run_keeps_the_baseline():
    p = ActuatorParams.randomised(np.random.default_rng(21), "piezo1", thermal_tau_s=60.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=21, sample_rate_hz=10_000.0)
    pipe = make_pipeline(p)
    feed(pipe, sim, 10.0)
    state = pipe.to_dict()
    sim.fast_forward(40.0)                      # the monitor is down 40 s, the actuator keeps heating
    resumed = restart_pipeline(pipe)
    after = feed(resumed, sim, 5.0)
    truth = truth_rise(sim)
    tr, cap, _ = paired(after, truth)
    assert tr.min() > 10.0
    assert np.max(np.abs(cap - tr)) < 2.0
    assert all(r["cold_start_baseline"] == 0.0 for r in after)
    assert json.loads(json.dumps(state)) == state
    # Contrast: a fresh estimator would take the hot actuator as cold.
    fresh = make_pipeline(p)
    fresh_recs = feed(fresh, sim, 2.0)
    tr_f, est_f, _ = paired(fresh_recs, truth_rise(sim))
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
    assert all(k in a[-1] for k in TEMPERATURE_KEYS)


def test_warm_restart_of_the_drive():
    """Driver restart (output off 20 s, same drive) and a pause then a new drive (thermal prediction)."""
    p = ActuatorParams.randomised(np.random.default_rng(31), "piezo1", thermal_tau_s=40.0)
    drive = Drive([Segment("triangle", 200, 180, 45), Segment("off", duration_s=20),
                   Segment("sine", 160, 130, 10)])
    sim = Simulator(p, drive, seed=31, restarts=[Restart(at_s=25.0, down_s=15.0)], sample_rate_hz=10_000.0)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 60.0)
    truth = truth_rise(sim)
    tr, cap, t = paired(recs, truth, measured_only=False)
    assert np.max(np.abs(cap - tr)) < 2.0
    assert sum(r["cold_start_baseline"] for r in recs) == 1.0
    warm = [r for r in recs if r["warm_restart"]]
    assert len(warm) == 2                          # after the driver restart, and at the new drive
    # The naive thesis re-baseline would call the hot actuator cold; ours carries the residual heat.
    t_new = warm[-1]["t0_ns"]
    g = t_new // 500_000_000 * 500_000_000
    assert truth[g] > 5.0 and warm[-1]["temp_rise_c"] == pytest.approx(truth[g], abs=2.0)
    # While the drive is off the cooling prediction stands in.
    off = [r for r in recs if not r["drive_on"]]
    assert off and all(r["temp_measured"] == 0.0 for r in off)


# --------------------------------------------------------------------------- overheating

def test_overheating_crossing_and_prediction():
    """piezo1 at 180 Hz heads for ~+29 °C; max_temp_c = 47 °C is crossed at ~+22 °C (τ = 30 s)."""
    p = ActuatorParams.randomised(np.random.default_rng(41), "piezo1", thermal_tau_s=30.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=41, sample_rate_hz=10_000.0)
    pipe = make_pipeline(p, {"temperature": {"overheat_horizon_s": 300, "thermal_block_s": 4.0}}, max_temp_c=47.0)
    recs = feed(pipe, sim, 75.0)
    w = sim.truth["windows"]
    t_true = next(t for t, temp in zip(w["t_ns"], w["temp_c"]) if temp > 47.0)
    t_est = next(r["t_ns"] for r in recs if r["temp_c"] > 47.0)
    assert abs(t_est - t_true) / 1e9 <= 15.0
    warn = next(r for r in recs if r["overheat_predicted"])
    assert warn["t_ns"] < t_true
    # The predicted crossing (warning time + time to max) lands near the true one.
    assert warn["t_ns"] / 1e9 + warn["time_to_max_temp_s"] == pytest.approx(t_true / 1e9, abs=20.0)
    last = recs[-1]
    assert last["time_to_max_temp_s"] == 0.0
    assert last["linear_limit_c"] == p.curie_c - 50.0
    assert last["curie_margin_c"] == pytest.approx(p.curie_c - 50.0 - last["temp_c"])


def test_no_overheating_prediction_when_the_steady_state_stays_below():
    p = ActuatorParams.randomised(np.random.default_rng(42), "piezo1", thermal_tau_s=20.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 100.0), seed=42, sample_rate_hz=10_000.0)  # ~+16 °C
    pipe = make_pipeline(p, {"temperature": {"thermal_block_s": 3.0}})
    recs = feed(pipe, sim, 45.0)
    assert recs[-1]["predicted_steady_temp_c"] == pytest.approx(25.0 + 16.0, abs=5.0)
    assert all(r["time_to_max_temp_s"] is None and r["overheat_predicted"] == 0.0 for r in recs)


# --------------------------------------------------------------------------- the pure core

def test_thesis_mode_is_selectable_and_validated():
    d = Descriptor(max_temp_c=80.0)
    st = TempState()
    feat = dict(drive_on=1.0, drive_steady=1.0, drive_hz=100.0, vpp_v=200.0, shape_factor=0.577,
                ipp_a=0.2, capacitance_f=2.5e-6, loss_power_w=0.2)
    p = Params.from_descriptor(d, {"mode": "thesis"})
    st, _ = update(st, feat, 0, 500_000_000, p)
    st, out = update(st, dict(feat, ipp_a=0.2 * 1.049, capacitance_f=2.5e-6 * 1.02), 500_000_000, 10**9, p)
    assert out["temp_rise_c"] == pytest.approx(10.0) and out["temp_rise_cap_c"] == pytest.approx(0.02 / 0.0049)
    with pytest.raises(ValueError, match="mode"):
        Params.from_descriptor(d, {"mode": "magic"})


def test_drive_off_from_the_start_reports_ambient():
    st, out = update(TempState(), {"drive_on": 0.0}, 0, 500_000_000, Params())
    assert out["temp_rise_c"] == 0.0 and out["temp_c"] == 25.0 and out["temp_measured"] == 0.0
    assert out["time_to_max_temp_s"] is None and out["temp_rise_thesis_c"] is None
    assert TempState.from_dict(json.loads(json.dumps(st.to_dict()))) == st


def test_broken_wire_is_no_temperature_reading():
    """No current at all: no capacitor to read; the cooling prediction stands, never −200 °C."""
    from piezowatch.models.sim.physics import Fault
    p = ActuatorParams.randomised(np.random.default_rng(51), "piezo1", thermal_tau_s=40.0)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), faults=[Fault("broken_wire", onset_s=20.0)],
                    seed=51, sample_rate_hz=10_000.0)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 40.0)
    tr, est, t = paired(recs, truth_rise(sim), measured_only=False)
    assert np.max(np.abs(est - tr)) < 2.0
    after = [r for r in recs if r["t0_ns"] / 1e9 > t[0] + 21.0]
    assert after and all(r["temp_measured"] == 0.0 for r in after)


@pytest.mark.soak
def test_soak_continuous_heat_up_with_the_real_time_constant():
    """30 min continuous at 20 kHz, τ = 900 s (piezo1, 180 Hz): every window, and τ identified."""
    p = ActuatorParams.randomised(np.random.default_rng(61), "piezo1")
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=61)
    pipe = make_pipeline(p)
    recs = feed(pipe, sim, 1800.0)
    tr, cap, _ = paired(recs, truth_rise(sim))
    tr2, th, _ = paired(recs, truth_rise(sim), "temp_rise_thesis_c")
    sel = tr >= 1.0
    for est, truth in ((cap, tr), (th, tr2)):
        assert np.mean(np.abs(est - truth)[sel] / truth[sel]) < 0.05
        assert np.all(np.abs(est - truth) <= 1.0 + 0.07 * truth)
    assert recs[-1]["thermal_tau_s"] == pytest.approx(p.thermal_tau_s, rel=0.1)
    assert recs[-1]["predicted_steady_temp_c"] - 25.0 == pytest.approx(p.r_th_k_per_w * recs[-1]["loss_power_w"],
                                                                       rel=0.1)


def test_cold_restart_carries_ageing_over_to_other_drives():
    """C fell 2 % (ageing) while idle: the cold start re-baselines every stored drive."""
    p = Params(max_temp_c=80.0)
    tri = dict(drive_on=1.0, drive_steady=1.0, drive_hz=100.0, vpp_v=200.0, shape_factor=0.577, ipp_a=0.2,
               capacitance_f=2.5e-6, loss_power_w=0.0)
    sine = dict(tri, drive_hz=150.0, shape_factor=0.707, capacitance_f=2.6e-6)
    st = TempState()
    t = 0
    for feat in (tri, tri, sine, sine):             # learn both drives at ambient
        st, out = update(st, feat, t, t + 500_000_000, p)
        t += 500_000_000
    assert out["temp_rise_c"] == pytest.approx(0.0, abs=1e-9)
    st, out = update(st, {"drive_on": 0.0}, t, t + 500_000_000, p)
    t += 10 ** 13                                   # ~3 h idle: cold
    aged = 0.98
    st, out = update(st, dict(tri, capacitance_f=2.5e-6 * aged), t, t + 500_000_000, p)
    assert out["cold_start_baseline"] == 1.0
    t += 500_000_000
    hot = 1 + 0.0049 * 10.0                         # then it ran 10 °C hot (on the triangle)
    st, out = update(st, dict(tri, capacitance_f=2.5e-6 * aged * hot), t, t + 500_000_000, p)
    assert out["temp_rise_c"] == pytest.approx(10.0, abs=0.1)
    st, out = update(st, {"drive_on": 0.0}, t + 500_000_000, t + 10**9, p)
    # A warm restart at the sine drive: read from its baseline, aged by the carry-over.
    t += 10**9
    st, out = update(st, dict(sine, capacitance_f=2.6e-6 * aged * hot), t, t + 500_000_000, p)
    assert out["warm_restart"] == 1.0
    assert out["temp_rise_c"] == pytest.approx(10.0, abs=0.1)   # −4 °C without the carry-over


def test_robust_to_noise_quantisation_mains_and_spikes_on_the_simulator():
    """5x the ADC noise, 12 bits, 10 mA of mains pickup and 20 spikes of ±1 A per second."""
    from piezowatch.ingest.frame import make_frame
    p = ActuatorParams.randomised(np.random.default_rng(71), "piezo1", thermal_tau_s=40.0,
                                  noise_v=0.25, noise_a=1e-3, mains_a=1e-2, adc_bits=12)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 120.0), seed=71, sample_rate_hz=20_000.0)
    pipe = make_pipeline(p)
    rng = np.random.default_rng(72)
    recs = []
    for _ in range(int(30.0 * sim.fs / sim.n)):
        f = sim.next_frame()
        cur = f.channels["current"].astype(np.float64)
        at = rng.choice(cur.size, 1, replace=False)
        cur[at] += rng.choice([-1.0, 1.0], at.size)
        recs += [o.record for o in pipe.on_frame(make_frame(f.seq, f.t0_ns, f.sample_rate_hz,
                                                            voltage=f.channels["voltage"], current=cur))]
    truth = truth_rise(sim)
    tr, cap, _ = paired(recs, truth)
    tr2, th, _ = paired(recs, truth, "temp_rise_thesis_c")
    assert tr.max() > 8.0
    print(f"noisy: max error {np.max(np.abs(cap - tr)):.3f} °C (capacitance), {np.max(np.abs(th - tr2)):.3f} °C (thesis)")
    for est, t in ((cap, tr), (th, tr2)):
        assert np.all(np.abs(est - t) <= 1.0 + 0.07 * t), f"max error {np.max(np.abs(est - t)):.2f} °C"
        assert np.mean(np.abs(est - t)) < 0.5


def test_a_depolarisation_is_no_cooling(monkeypatch):
    """A depolarisation lowers C (the simulator's c_drop, 3 %) as the stroke per charge falls to
    its floor: read as a temperature, a cooling of about 6 °C. With the diagnostics stage's
    stroke per charge ratio (from the window before), the estimate carries the heating on
    through the move and reads on from the moved baseline; without that stage, the cooling."""
    from piezowatch.models.sim.physics import Fault
    monkeypatch.setitem(pl.STAGE_REGISTRY, "diagnostics", "piezowatch.models.diagnostics:DiagnosticsStage")
    p = ActuatorParams.randomised(np.random.default_rng(61), "piezo1", thermal_tau_s=40.0)

    def run(stages, restart_at_s=None):
        sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), faults=[Fault("depolarisation", onset_s=20.0)],
                        seed=61, sample_rate_hz=20_000.0)
        desc = Descriptor.merge({"site": "s", "actuator": "a"}, p.meta("s", "a"))
        pipe = pl.ActuatorPipeline("s", "a", desc, 0.5, stages, {"models": {}})
        recs = []
        if restart_at_s is not None:                             # a monitor restart in the middle of the move
            recs = feed(pipe, sim, restart_at_s)
            pipe = restart_pipeline(pipe)
        recs += feed(pipe, sim, 50.0 - (restart_at_s or 0.0))
        return recs, paired(recs, truth_rise(sim), measured_only=False)

    recs, (tr, est, t) = run(["features", "temperature", "diagnostics"])
    t = t - t[0]
    assert tr[-1] > 1.0                                          # it heats all along
    before, after = (t > 1.0) & (t < 19.5), t > 30.0           # the move is over in ~10 s (tau 3 s)
    assert np.max(np.abs(est[before] - tr[before])) < 0.1
    assert np.max(np.abs(est[after] - tr[after])) < 0.4 and abs(np.mean(est[after] - tr[after])) < 0.25
    held = np.array([r["t0_ns"] for r in recs if r["temp_implausible"]]) / 1e9 - recs[0]["t0_ns"] / 1e9
    assert 3 <= held.size <= 30 and held.min() >= 19.5 and held.max() < 35.0
    _, (_, again, _) = run(["features", "temperature", "diagnostics"], restart_at_s=24.0)
    assert np.array_equal(again, est)                            # the hold resumes where it stopped
    _, (tr0, est0, _) = run(["features", "temperature"])         # no stroke per charge: read as a cooling
    assert est0[-1] - tr0[-1] < -4.0
