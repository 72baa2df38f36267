"""Amplitude compensation (models/compensation.py): PI core, stage logic, offline closed loop.

The closed-loop tests run the real simulator (models/sim) and the real
feature and temperature stages in one process, feeding the monitor's
commands back to the simulated driver with a latency, under thesis Table 2
conditions (200 V triangle; Piezo 1 at 100/120/180 Hz, Piezo 3 at 500/700 Hz,
heating of 16..43 °C). The thermal time constant is shortened so a run
reaches its steady state in a test's time; the physics is otherwise the
preset's.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from piezowatch.models.compensation import (CoeffFit, CompensationStage, PIParams, PIState, disp_pp_m,
                                            pi_step)
from piezowatch.ingest.frame import encode
from piezowatch.models.descriptor import Descriptor
from piezowatch.monitor.stages import ActuatorContext, Products

W = 500_000_000  # one pipeline window, ns


# --------------------------------------------------------------------------- PI core

def run_pi(params, errors, enabled=True, st=None, t0=0):
    st = st or PIState()
    out = []
    for k, e in enumerate(errors):
        st, u = pi_step(st, params, t0 + k * W, e, enabled)
        out.append(u)
    return st, np.array(out)


def test_pi_step_response_closed_loop_settles_on_a_static_plant():
    # Plant: measured/setpoint = scale * 1.10 (10 % too much stroke at nominal).
    p = PIParams(kp=0.2, ki=0.4, rate_per_s=1.0)
    st, scale, trace = PIState(), 1.0, []
    for k in range(120):
        e = 1.0 / (scale * 1.10) - 1.0
        st, scale = pi_step(st, p, k * W, e, True)
        trace.append(scale)
    trace = np.array(trace)
    assert abs(trace[-1] - 1 / 1.10) < 1e-4
    # No overshoot below the target (a monotone approach) and settled within 20 s.
    assert trace.min() > 1 / 1.10 - 1e-3
    assert np.all(np.abs(trace[40:] - 1 / 1.10) < 2e-3)


def test_pi_rate_limit_per_second_of_event_time():
    p = PIParams(kp=1.0, ki=5.0, rate_per_s=0.02)
    _, u = run_pi(p, [-0.3] * 11)
    steps = np.diff(u)
    assert np.allclose(steps, -0.01, atol=1e-12)      # 2 %/s over 0.5 s windows
    # A 4 s gap counts as max_dt_s (2 s): at most 4 % at once.
    st = PIState(integ=1.0, scale=1.0, t_ns=0, enabled=True)
    st, u1 = pi_step(st, p, 4_000_000_000, -0.3, True)
    assert abs(u1 - 0.96) < 1e-12


def test_pi_bounds_and_anti_windup_recovery():
    p = PIParams(kp=0.2, ki=0.4, min_scale=0.8, max_scale=1.1, rate_per_s=0.5)
    st, u = run_pi(p, [-0.5] * 200)                   # 100 s of a large error: saturates low
    assert u.min() == pytest.approx(0.8) and u[-1] == pytest.approx(0.8)
    assert st.integ == pytest.approx(0.8 + 0.2 * 0.5)  # back-calculated, not wound up
    # The error turns: the output leaves the bound in the first window.
    st2, u2 = run_pi(p, [0.05] * 4, st=st, t0=200 * W)
    assert u2[0] > 0.8 + 0.005
    # Without anti-windup the integrator would have run to 1 - 0.4*0.5*100 = -19: seconds to recover.
    assert np.all(np.diff(u2) > 0)


def test_pi_bumpless_enable_and_disable():
    p = PIParams(kp=0.5, ki=0.4, rate_per_s=1.0)
    st = PIState(integ=0.5, scale=0.93, t_ns=0, enabled=False)
    st, u = pi_step(st, p, W, 0.2, True)               # enable with a 20 % error: kp alone would jump 10 %
    assert abs(u - (0.93 + 0.4 * 0.2 * 0.5)) < 1e-12   # only the integral moved it, from the current scale
    p = PIParams(kp=0.5, ki=0.4, rate_per_s=0.02)
    # Disable: ramps to nominal at the rate limit, the integrator tracks the output.
    st, u = run_pi(p, [0.0] * 10, enabled=False, st=st, t0=2 * W)
    assert np.allclose(np.diff(u), 0.0) and st.integ == st.scale  # target None holds
    trace = []
    for k in range(12):
        st, v = pi_step(st, p, (20 + k) * W, 0.0, False, target=1.0)
        trace.append(v)
    assert trace[-1] == pytest.approx(1.0) and max(np.diff(trace)) <= 0.01 + 1e-12


def test_pi_state_json_round_trip_and_bad_params():
    st = PIState(integ=0.96, scale=0.96, t_ns=123, enabled=True)
    assert PIState.from_dict(json.loads(json.dumps(st.to_dict()))) == st
    with pytest.raises(ValueError):
        PIParams(min_scale=1.2)
    # A NaN error is treated as no error, never propagated into the output.
    st2, u = pi_step(st, PIParams(), 123 + W, float("nan"), True)
    assert math.isfinite(u) and abs(u - 0.96) < 1e-12


def test_coeff_fit_identifies_stroke_coefficient_under_noise():
    rng = np.random.default_rng(1)
    f = CoeffFit()
    for dt in np.linspace(0, 40, 400):
        f = f.update(float(dt), 0.038 * (1 + 0.0032 * dt) * (1 + 2e-3 * rng.standard_normal()))
    assert abs(f.coeff_per_c() - 0.0032) < 0.0002
    assert CoeffFit().update(1.0, 1.0).coeff_per_c() is None        # no span, no estimate
    d = 1e-5 * np.sin(np.linspace(0, 20 * np.pi, 4000))
    d[100] = 1e-3                                                 # an impact spike
    assert abs(disp_pp_m(d) - 2e-5) < 1e-6


# --------------------------------------------------------------------------- the stage, on records

def step(stage, rec, ctx):
    """One window through the stage: the record as the stages before wrote it, its keys added."""
    rec.update(stage.process(None, Products(rec), ctx).record())
    return rec


def make(cfg=None, desc=None, **comp):
    ctx = ActuatorContext("s", "a", Descriptor.merge(desc or {}),
                          config={"compensation": {"enabled": True, **comp}, **(cfg or {})})
    return CompensationStage(ctx), ctx


def feat(t_k, scale, hot=1.0, **kw):
    """Records as the features write them; the driver applied ``scale``; ``hot`` is the C rise."""
    r = dict(t_ns=t_k * W, drive_on=1.0, drive_hz=100.0, vpp_v=200.0 * scale, ipp_a=0.205 * hot * scale,
             shape_factor=0.577, capacitance_f=2.5e-6 * hot, temp_rise_c=(hot - 1) / 0.0049)
    r.update(kw)
    return r


def test_stage_ipp_mode_holds_ipp_and_commands_have_increasing_seq():
    stage, ctx = make()
    for k in range(80):           # Ipp (C) rises 4 % over 20 s, then stays
        step(stage, rec := feat(k, stage.pi.scale, hot=1.0 + 0.001 * min(max(k - 4, 0), 40)), ctx)
    seqs = [c["seq"] for c in ctx.commands]
    assert seqs == list(range(1, len(seqs) + 1))
    assert all(c["type"] == "amplitude_scale" and c["t_ns"] == c["t_ns"] // 1 for c in ctx.commands)
    assert [c["t_ns"] for c in ctx.commands] == sorted(c["t_ns"] for c in ctx.commands)
    assert rec["comp_status"] == "active" and rec["comp_mode"] == "ipp"
    assert abs(rec["amplitude_scale"] - 1 / 1.04) < 5e-4            # Ipp held: scale = 1/(1 + 4 %)
    assert rec["comp_setpoint"] == pytest.approx(0.205 / (200 * 100))
    assert rec["comp_fallback"] == 0.0


def test_stage_ipp_mode_setpoint_survives_operator_drive_changes():
    stage, ctx = make(rate_per_s=1.0)
    for k in range(10):
        step(stage, rec := feat(k, stage.pi.scale), ctx)
    # The operator halves the amplitude and doubles the frequency: Ipp per nominal V·Hz is unchanged.
    for k in range(10, 20):
        s = stage.pi.scale
        step(stage, rec := feat(k, s, vpp_v=100.0 * s, drive_hz=200.0, ipp_a=0.205 * s), ctx)
    assert rec["comp_status"] == "active" and abs(rec["amplitude_scale"] - 1.0) < 1e-6


def test_stage_model_mode_targets_the_stroke_coefficient_not_the_current_one():
    stage, ctx = make(desc={"disp_temp_coeff_per_c": 0.0032}, mode="model", rate_per_s=1.0)
    for k in range(80):
        hot = 1.0 + 0.0049 * 30 * min(max(k - 4, 0) / 20, 1.0)     # +30 °C over 10 s
        s = stage.pi.scale
        step(stage, rec := feat(k, s, hot=hot, capacitance_f=2.5e-6 * hot), ctx)
    # Stroke ∝ s·(1 + 0.0032·ΔT): the scale that holds it is 1/1.096, not Ipp's 1/1.147.
    assert abs(rec["amplitude_scale"] - 1 / (1 + 0.0032 * 30)) < 1e-3
    assert rec["comp_disp_coeff_per_c"] == 0.0032 and rec["comp_disp_coeff_source"] == "descriptor"


@pytest.mark.parametrize("bad", [dict(drive_on=0.0), dict(ipp_a=float("nan")), dict(ipp_a=None),
                                 dict(fault_active=1.0)])
def test_stage_fallback_hold_on_bad_data_and_faults(bad):
    stage, ctx = make()
    for k in range(30):
        step(stage, feat(k, stage.pi.scale, hot=1.05 if k > 4 else 1.0), ctx)
    held = stage.pi.scale
    assert held < 0.97
    n_cmd = len(ctx.commands)
    for k in range(30, 40):
        step(stage, rec := feat(k, held, hot=1.10, **bad), ctx)
    assert rec["comp_status"] == "fallback_hold" and rec["comp_fallback"] == 1.0
    assert rec["amplitude_scale"] == held and rec["comp_fallback_reason"]
    assert all(c["scale"] == round(held, 6) for c in ctx.commands[n_cmd:])
    firing = [a for a in ctx.alerts if a.rule == "compensation_fallback"]
    assert [a.status for a in firing] == ["firing"]
    # Good data again: resumes bumplessly from the held scale and resolves the alert.
    step(stage, rec := feat(40, held, hot=1.05), ctx)
    assert rec["comp_status"] == "active" and abs(rec["amplitude_scale"] - held) <= 0.01
    assert [a.status for a in ctx.alerts if a.rule == "compensation_fallback"] == ["firing", "resolved"]


def test_stage_fallback_nominal_ramps_back_and_fault_rule_mirror_fires():
    # broken_wire fires on current_ratio (a diagnostics key) while the drive is present.
    stage, ctx = make(fallback="nominal", rate_per_s=0.02)
    for k in range(40):
        step(stage, feat(k, stage.pi.scale, hot=1.06 if k > 4 else 1.0, current_ratio=1.0, drive_present=1.0), ctx)
    low = stage.pi.scale
    assert low < 0.96
    n = len(ctx.commands)
    for k in range(40, 60):
        step(stage, rec := feat(k, stage.pi.scale, hot=1.06, current_ratio=0.01, drive_present=1.0), ctx)
    assert rec["comp_status"] == "fallback_nominal"
    assert rec["comp_fallback_reason"] == "fault:broken_wire"
    steps = np.diff([low] + [c["scale"] for c in ctx.commands[n:]])
    assert np.all(steps >= 0) and steps.max() <= 0.01 + 1e-6       # ramped at the rate limit
    assert rec["amplitude_scale"] > low


def test_stage_data_stop_live_watchdog_and_replay_agree():
    live, lctx = make(fallback="nominal", timeout_s=3.0)
    replay, rctx = make(fallback="nominal", timeout_s=3.0)
    recorded = []

    def feed_live(ks):
        for k in ks:
            r = feat(k, live.pi.scale, hot=1.04 if k > 4 else 1.0)
            recorded.append(dict(r))
            step(live, r, lctx)

    feed_live(range(30))
    # Frames stop after window 29 (t = 14.5 s). The live service's watchdog calls on_silence.
    assert live.on_silence(now_ns=10**18 + 2 * 10**9, silent_since_ns=10**18) == ([], [])
    cmds, alerts = live.on_silence(now_ns=10**18 + 4 * 10**9, silent_since_ns=10**18)
    assert [c["scale"] for c in cmds] == [1.0] and cmds[0]["reason"] == "fallback:no_data"
    assert cmds[0]["seq"] == lctx.commands[-1]["seq"] + 1
    assert [(a.rule, a.status, a.t_ns) for a in alerts] == [("compensation_fallback", "firing", 29 * W + 3 * 10**9)]
    assert live.on_silence(now_ns=10**18 + 9 * 10**9, silent_since_ns=10**18) == ([], [])   # once
    lctx.commands += cmds
    lctx.alerts += alerts
    feed_live(range(50, 70))     # data resumes at window 50
    # The replay of the recording sees only the event-time gap, and agrees.
    out = []
    for r in recorded:
        step(replay, r := dict(r), rctx)
        out.append(r)
    assert lctx.commands == rctx.commands
    assert [(a.status, a.t_ns) for a in lctx.alerts] == [(a.status, a.t_ns) for a in rctx.alerts]
    assert [a.status for a in rctx.alerts] == ["firing", "resolved"]
    assert out[30]["comp_status"] == "active" and out[30]["amplitude_scale"] > 0.96


def test_stage_disabled_per_actuator_and_bumpless_disable():
    off, octx = make(desc={"compensation": False})
    for k in range(20):
        step(off, rec := feat(k, 1.0, hot=1.05), octx)
    assert rec["comp_status"] == "disabled" and rec["amplitude_scale"] == 1.0 and octx.commands == []
    stage, ctx = make(rate_per_s=0.02)
    for k in range(40):
        step(stage, feat(k, stage.pi.scale, hot=1.05 if k > 4 else 1.0), ctx)
    assert stage.pi.scale < 0.96
    ctx.config["compensation"]["enabled"] = False
    stage.cfg["enabled"] = False
    for k in range(40, 60):
        step(stage, rec := feat(k, stage.pi.scale, hot=1.05), ctx)
    assert rec["comp_status"] == "disabled" and rec["amplitude_scale"] == pytest.approx(1.0)
    last = ctx.commands[-1]
    assert last["scale"] == 1.0 and last["reason"] == "disabled"
    n = len(ctx.commands)
    for k in range(60, 80):                              # at nominal: no more commands
        step(stage, feat(k, 1.0, hot=1.05), ctx)
    assert len(ctx.commands) == n


def test_stage_state_round_trip_resumes_identically():
    a, actx = make(mode="model", desc={"disp_temp_coeff_per_c": 0.0032})
    for k in range(30):
        step(a, feat(k, a.pi.scale, hot=1.0 + 0.002 * k), actx)
    b, bctx = make(mode="model", desc={"disp_temp_coeff_per_c": 0.0032})
    b.load(json.loads(json.dumps(a.to_dict())))
    ra, rb = [], []
    for k in range(30, 50):
        step(a, r1 := feat(k, a.pi.scale, hot=1.0 + 0.002 * k), actx)
        step(b, r2 := feat(k, b.pi.scale, hot=1.0 + 0.002 * k), bctx)
        ra.append(r1)
        rb.append(r2)
    assert ra == rb and actx.commands[-1] == bctx.commands[-1]


def test_stage_rejects_bad_config():
    with pytest.raises(ValueError, match="mode"):
        make(mode="magic")
    with pytest.raises(ValueError, match="fallback"):
        make(fallback="panic")


# --------------------------------------------------------------------------- offline closed loop

def closed_loop(preset, drive_hz, mode, tau_s, duration_s, latency_s, fs, seed=3, displacement=False,
                desc_over=None, writer=None):
    from piezowatch.models.sim.physics import ActuatorParams, Drive, Simulator
    from piezowatch.monitor.pipeline import ActuatorPipeline

    frame_s = 0.05
    p = ActuatorParams.preset(preset, thermal_tau_s=tau_s)
    sim = Simulator(p, Drive.constant("triangle", 200.0, drive_hz), seed=seed, sample_rate_hz=fs,
                    frame_samples=int(round(fs * frame_s)), displacement=displacement)
    meta = p.meta("s", "a")
    meta.update(desc_over or {})
    cfg = {"compensation": {"enabled": mode is not None, "mode": mode or "ipp"}}
    pipe = ActuatorPipeline("s", "a", Descriptor.merge(meta), stage_names=["features", "state", "compensation"],
                            config=cfg)
    lag = int(round(latency_s / frame_s))
    pending, records, commands = [], [], []
    if writer is not None:
        writer.write_json("piezo/s/a/meta", meta, sim.frame_t0_ns(0), sim.frame_t0_ns(0))
    for k in range(int(round(duration_s / frame_s))):
        scale = None
        while pending and pending[0][0] <= k:
            scale = pending.pop(0)[1]
        frame = sim.next_frame(scale)
        if writer is not None:
            writer.write("piezo/s/a/iv", "pziv1", encode(frame), frame.t0_ns, frame.t0_ns)
        for out in pipe.on_frame(frame):
            records.append(out.record)
            for c in out.commands:
                commands.append(c)
                pending.append((k + 1 + lag, c["scale"]))
                if writer is not None:
                    writer.write_json("piezo/s/a/cmd", c, c["t_ns"], c["t_ns"])
    sim.flush()
    tw = sim.truth_dict()["windows"]
    disp = np.asarray(tw["disp_amplitude_m"])
    scale = np.asarray(tw["amplitude_scale"])
    temp = np.asarray(tw["temp_c"])
    n30 = int(30 / 0.5)
    # Table 2: relative difference between the original and the final displacement amplitude.
    return {"error": float(np.mean(disp[-10:]) / disp[0] - 1.0),
            "heating_c": float(temp[-1] - temp[0]),
            "scale_std_rel": float(np.std(scale[-n30:]) / np.mean(scale[-n30:])),
            "scale": float(scale[-1]), "records": records, "commands": commands}


def test_closed_loop_piezo1_180hz_ipp_halves_and_model_beats_the_thesis():
    """Table 2, Piezo 1 at 180 Hz (+29 °C), 1 s command latency."""
    res = {m: closed_loop("piezo1", 180.0, m, tau_s=25.0, duration_s=110.0, latency_s=1.0, fs=10_000.0)
           for m in (None, "ipp", "model")}
    unc, ipp, model = res[None], res["ipp"], res["model"]
    print({k or "none": (round(100 * v["error"], 2), round(v["heating_c"], 1), round(100 * v["scale_std_rel"], 3))
           for k, v in res.items()})
    assert unc["heating_c"] > 20 and unc["error"] > 0.06            # ~ +9 %: self-heating raises the stroke
    assert abs(ipp["error"]) <= 0.5 * abs(unc["error"])              # the thesis method, automatic
    assert ipp["error"] < 0                                         # ... and it over-compensates, as in Table 2
    assert abs(model["error"]) <= 0.008                             # beats the thesis' 1.7 % / 3 %
    for r in (ipp, model):
        assert r["scale_std_rel"] < 0.005                           # settled, no oscillation
        assert 0.85 < r["scale"] < 0.97
        seqs = [c["seq"] for c in r["commands"]]
        assert seqs == sorted(set(seqs)) and seqs[0] == 1
        assert r["records"][-1]["comp_status"] == "active"


@pytest.mark.soak
@pytest.mark.parametrize("preset,hz", [("piezo1", 100.0), ("piezo1", 120.0), ("piezo1", 180.0),
                                       ("piezo3", 500.0), ("piezo3", 700.0)])
def test_closed_loop_table2_all_conditions(preset, hz):
    res = {m: closed_loop(preset, hz, m, tau_s=60.0, duration_s=300.0, latency_s=1.0, fs=20_000.0)
           for m in (None, "ipp", "model")}
    print(preset, hz, {k or "none": (round(100 * v["error"], 2), round(v["heating_c"], 1),
                                     round(100 * v["scale_std_rel"], 3)) for k, v in res.items()})
    assert abs(res["ipp"]["error"]) <= 0.5 * abs(res[None]["error"])
    assert abs(res["model"]["error"]) <= 0.008
    assert res["ipp"]["scale_std_rel"] < 0.005 and res["model"]["scale_std_rel"] < 0.005


def test_closed_loop_model_mode_identifies_the_stroke_coefficient_from_displacement():
    """No disp_temp_coeff_per_c in the meta: the displacement channel supplies it."""
    r = closed_loop("piezo1", 180.0, "model", tau_s=25.0, duration_s=110.0, latency_s=0.5, fs=10_000.0,
                    displacement=True, desc_over={"disp_temp_coeff_per_c": None})
    last = r["records"][-1]
    print(round(100 * r["error"], 2), last["comp_disp_coeff_per_c"], last["comp_disp_coeff_source"])
    assert last["comp_disp_coeff_source"] == "identified"
    assert abs(last["comp_disp_coeff_per_c"] - 0.0032) < 0.0006
    assert abs(r["error"]) <= 0.008


def test_recording_of_a_compensated_run_replays_to_the_same_estimates(tmp_path, monkeypatch):
    """Record a closed-loop run (MCAP: meta, IV frames, commands), replay it with forensics:
    the scale, setpoint, status and temperature series are the live ones, exactly."""
    from piezowatch.ingest.mcap_io import RecordingWriter
    from piezowatch.monitor import pipeline as pl
    from piezowatch.monitor.forensics import run_forensics

    stages = ["features", "state", "compensation"]
    path = tmp_path / "run.mcap"
    with RecordingWriter(path) as w:
        live = closed_loop("piezo1", 180.0, "model", tau_s=25.0, duration_s=40.0, latency_s=1.0,
                           fs=10_000.0, writer=w)
    fleet = pl.Fleet(models_config={"compensation": {"enabled": True, "mode": "model"}},
                     stage_names=list(stages))
    status, report = run_forensics([str(path)], tmp_path / "out", fleet=fleet)
    assert status == 0
    series = report["actuators"]["s/a"]["series"]
    n = len(live["records"])
    assert len(series["t_ns"]) >= n and series["t_ns"][:n] == [r["t_ns"] for r in live["records"]]
    for key in ("amplitude_scale", "comp_setpoint", "comp_status", "comp_seq", "temp_rise_c", "comp_measured"):
        assert series[key][:n] == [r[key] for r in live["records"]], key
    assert min(series["amplitude_scale"]) < 0.97 and series["comp_mode"][-1] == "model"
