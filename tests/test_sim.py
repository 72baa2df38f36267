"""Physics of the simulator (docs/physics.md; thesis ch. 3, 6 and 7) and its outputs."""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest

from piezowatch.ingest.frame import decode, encode
from piezowatch.models.sim.fleet import Fleet, LiveFleet
from piezowatch.models.sim.physics import (ActuatorParams, Drive, Fault, Impact, Restart, Segment,
                                           SimState, Simulator)

FS = 20_000.0


def run(sim: Simulator, frames: int, scale=None):
    fr = [sim.next_frame(scale) for _ in range(frames)]
    return fr, {k: np.concatenate([f.channels[k] for f in fr]).astype(float) for k in fr[0].channels}


def quiet(name="piezo1", **kw):
    return ActuatorParams.preset(name, noiseless=True, **kw)


# ----------------------------------------------------------------- electrical model

def test_triangle_ipp_is_4_c_vpp_f():
    # lossless: Ipp = 4 C Vpp f exactly (i = C dV/dt, dV/dt = +-2 Vpp f)
    p = quiet(tan_delta=0.0)
    for vpp, hz in ((200.0, 100.0), (100.0, 250.0)):
        sim = Simulator(p, Drive.constant("triangle", vpp, hz), seed=1)
        _, ch = run(sim, 4)
        c = p.capacitance_at(25.0, vpp)
        assert np.ptp(ch["current"]) == pytest.approx(4 * c * vpp * hz, rel=0.005)
        assert np.ptp(ch["voltage"]) == pytest.approx(vpp, abs=0.01)
    # large-signal C: half amplitude gives beta/2 less capacitance
    assert p.capacitance_at(25, 100) / p.capacitance_at(25, 200) == pytest.approx((1 + 0.125) / 1.25)
    # with dielectric loss the in-phase current adds pi/2 tan(delta); thesis Piezo 1: 205 mA at 200 V/100 Hz
    p = quiet()
    _, ch = run(Simulator(p, Drive.constant("triangle", 200.0, 100.0), seed=1), 4)
    ipp = np.ptp(ch["current"])
    assert ipp == pytest.approx(4 * p.capacitance_f * 200 * 100 * (1 + math.pi / 2 * p.tan_delta), rel=0.005)
    assert ipp == pytest.approx(0.205, rel=0.01)
    assert ipp == pytest.approx(4 * p.capacitance_f * 200 * 100, rel=0.035)


def test_sine_ipp_and_loss_power():
    p = quiet()
    vpp, hz = 200.0, 100.0
    sim = Simulator(p, Drive.constant("sine", vpp, hz), seed=1)
    _, ch = run(sim, 20)                      # 1 s = 100 whole cycles
    c = p.capacitance_f
    w = 2 * math.pi * hz
    assert np.ptp(ch["current"]) == pytest.approx(w * c * vpp * math.hypot(1, p.tan_delta), rel=0.005)
    # mean electrical power into the actuator over whole cycles: (pi/4) tan(delta) f C Vpp^2
    p_w = float(np.mean(ch["current"] * ch["voltage"]))
    assert p_w == pytest.approx(math.pi / 4 * p.tan_delta * hz * c * vpp ** 2, rel=0.01)
    assert 0.14 < p_w < 0.17                   # ~0.156 W heats Piezo 1 by ~25 degC (thesis 6.2)
    # the loss current is in phase with the AC voltage: G = tan(delta) * 2 pi f C
    v_ac = ch["voltage"] - vpp / 2
    g = float(np.dot(ch["current"], v_ac) / np.dot(v_ac, v_ac))
    assert g == pytest.approx(p.tan_delta * w * c, rel=0.01)


def test_bender_preset_currents_are_microamps():
    p = quiet("bender")
    sim = Simulator(p, seed=1)
    assert sim.fs == 2_000.0
    _, ch = run(sim, 4)                        # 2 s of a 1 Hz, 100 V triangle
    ipp = np.ptp(ch["current"])
    assert ipp == pytest.approx(4 * p.capacitance_f * 100 * 1.0 * (1 + math.pi / 2 * p.tan_delta), rel=0.01)
    assert 40e-6 < ipp < 60e-6
    assert np.ptp(ch["displacement"]) == pytest.approx(16.0 * p.capacitance_f * 100, rel=0.01)


def test_drive_schedule_ramps_pauses_offsets():
    p = quiet()
    d = Drive([Segment("triangle", 200, 100, 0.5), Segment("off", duration_s=0.5),
               Segment("sine", 100, 200, 0.5, offset_v=60.0), Segment("triangle", 50, 100, 0.5, vpp_end_v=150),
               Segment("dc", 0, 0, 0.5, offset_v=0.0, offset_end_v=100.0)])
    sim = Simulator(p, d, seed=1)
    _, ch = run(sim, 50)
    v, i = ch["voltage"], ch["current"]
    seg = lambda a, b: slice(int(a * FS), int(b * FS))  # noqa: E731
    assert np.ptp(v[seg(0.6, 0.95)]) == 0 and np.abs(i[seg(0.6, 0.95)]).max() == 0   # pause: no current
    assert v[seg(1.0, 1.5)].mean() == pytest.approx(60.0, abs=0.5)
    assert np.ptp(v[seg(1.0, 1.5)]) == pytest.approx(100.0, abs=0.1)
    assert np.ptp(v[seg(1.55, 1.65)]) == pytest.approx(50 + 100 * 0.29, rel=0.01)   # ramp; last peak at 1.645 s
    assert np.ptp(v[seg(1.9, 2.0)]) == pytest.approx(150, rel=0.04)
    ramp = seg(2.1, 2.4)                         # DC ramp 200 V/s: i = C dV/dt
    assert np.median(i[ramp]) == pytest.approx(p.capacitance_small_f * 200.0, rel=0.01)


def test_adc_noise_quantisation_and_mains():
    p = ActuatorParams.preset("piezo1", noise_a=0.0, noise_v=0.0)
    sim = Simulator(p, Drive([Segment("off")]), seed=1)
    _, ch = run(sim, 20)
    i = ch["current"]
    q = 2 * p.i_full_scale_a / 2 ** p.adc_bits
    assert np.allclose(i / q, np.round(i / q), atol=1e-3)            # on the ADC grid
    spec = np.abs(np.fft.rfft(i)) * 2 / len(i)
    freqs = np.fft.rfftfreq(len(i), 1 / FS)
    assert freqs[np.argmax(spec)] == pytest.approx(50.0)             # mains pickup
    assert spec.max() == pytest.approx(p.mains_a, rel=0.1)
    p = ActuatorParams.preset("piezo1")
    _, ch = run(Simulator(p, Drive([Segment("off")]), seed=1), 20)
    assert np.std(ch["voltage"]) == pytest.approx(p.noise_v, rel=0.05)


# ----------------------------------------------------------------- thermal model (thesis 6.1, Table 1)

TABLE1 = [("piezo1", 100, 16, 8), ("piezo1", 120, 19, 10), ("piezo1", 180, 29, 15),
          ("piezo3", 500, 27, 13), ("piezo3", 700, 43, 21)]


@pytest.mark.parametrize("preset,hz,rise_c,ipp_pct", TABLE1)
def test_table1_heating(preset, hz, rise_c, ipp_pct):
    p = quiet(preset)
    sim = Simulator(p, Drive.constant("triangle", 200.0, hz), seed=1)
    _, ch0 = run(sim, 2)
    sim.fast_forward(5 * p.thermal_tau_s)      # steady state through the thermal-only fast path
    _, ch1 = run(sim, 2)                       # then sample-level physics again
    rise = sim.state.temp_c - p.ambient_c
    assert rise == pytest.approx(rise_c, rel=0.15)
    ipp_gain_pct = 100 * (np.ptp(ch1["current"]) / np.ptp(ch0["current"]) - 1)
    assert ipp_gain_pct == pytest.approx(ipp_pct, abs=2.0)


def test_fast_path_matches_sample_path():
    p = quiet("piezo3", thermal_tau_s=10.0)
    a = Simulator(p, Drive.constant("triangle", 200.0, 700.0), seed=1)
    b = Simulator(p, Drive.constant("triangle", 200.0, 700.0), seed=1)
    run(a, 400)                                # 20 s sample by sample
    b.fast_forward(20.0)
    assert a.state.temp_c - 25 > 30
    assert b.state.temp_c - 25 == pytest.approx(a.state.temp_c - 25, rel=0.01)
    assert b.state.frame == a.state.frame and b.state.cycles == pytest.approx(a.state.cycles, rel=1e-6)


def test_fast_path_matches_sample_path_for_a_trapezoid():
    # edge fraction 0.1: mean square (1/4 - 0.1/3) Vpp^2 heats ~2.2x a triangle; Ipp = 2 C Vpp f (1/0.1 + pi tan d)
    p = quiet("piezo3", thermal_tau_s=10.0)
    a = Simulator(p, Drive.constant("trapezoid", 200.0, 700.0), seed=1)
    b = Simulator(p, Drive.constant("trapezoid", 200.0, 700.0), seed=1)
    run(a, 400)
    b.fast_forward(20.0)
    assert a.state.temp_c - 25 > 80
    assert b.state.temp_c - 25 == pytest.approx(a.state.temp_c - 25, rel=0.015)
    a.flush(), b.flush()
    ipp_a, ipp_b = a.truth["windows"]["ipp_a"][-1], b.truth["windows"]["ipp_a"][-1]
    assert ipp_a > 1.0 and ipp_b == pytest.approx(ipp_a, rel=0.02)


def test_ipp_rises_0_49_percent_per_degc():
    p = quiet()
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=1)
    temps, ipps = [], []
    for _ in range(12):
        _, ch = run(sim, 2)
        temps.append(sim.state.temp_c)
        ipps.append(np.ptp(ch["current"]))
        sim.fast_forward(300.0)
    temps, ipps = np.array(temps), np.array(ipps)
    assert temps[-1] - temps[0] > 25
    slope = np.polyfit(temps - 25, ipps / ipps[0], 1)[0]
    assert slope == pytest.approx(0.0049, abs=0.0003)
    # per-actuator scatter of the coefficient (thesis: std 0.03 %/degC over 25 tests)
    rng = np.random.default_rng(3)
    alphas = [ActuatorParams.randomised(rng).alpha_c_per_c for _ in range(400)]
    assert np.mean(alphas) == pytest.approx(0.0049, abs=0.00005)
    assert np.std(alphas) == pytest.approx(0.0003, rel=0.15)


def test_pause_cools_and_power_off_has_no_heat():
    p = quiet(thermal_tau_s=5.0)
    d = Drive([Segment("triangle", 200, 180, 10.0), Segment("off", duration_s=20.0)])
    sim = Simulator(p, d, seed=1)
    sim.fast_forward(10.0)
    hot = sim.state.temp_c
    sim.fast_forward(20.0)
    assert hot - 25 > 20
    assert sim.state.temp_c - 25 == pytest.approx((hot - 25) * math.exp(-20 / 5.0), rel=0.05)


# ----------------------------------------------------------------- displacement (thesis 6.2)

def test_displacement_amplitude_rises_8_percent_for_25_degc_and_thermal_expansion():
    p = quiet(thermal_tau_s=1e9)               # hold the temperature
    amp = {}
    for t in (25.0, 50.0):
        sim = Simulator(p, Drive.constant("sine", 200, 100), seed=1, temp0_c=t)
        _, ch = run(sim, 4)
        amp[t] = np.ptp(ch["displacement"])
    assert amp[25.0] == pytest.approx(19.0e-6, rel=0.01)
    assert amp[50.0] / amp[25.0] == pytest.approx(1.08, abs=0.005)
    # the 200 V / 100 Hz sine heat-up of the thesis: ~+25 degC, expansion ~5 um (0.03 % of length)
    p = quiet()
    sim = Simulator(p, Drive.constant("sine", 200, 100), seed=1)
    _, ch0 = run(sim, 2)
    sim.fast_forward(5 * p.thermal_tau_s)
    _, ch1 = run(sim, 2)
    rise = sim.state.temp_c - 25
    assert rise == pytest.approx(25, abs=3)
    shift = ch1["displacement"].mean() - ch0["displacement"].mean()
    amp_gain = np.ptp(ch1["displacement"]) / np.ptp(ch0["displacement"])
    assert shift - (amp_gain - 1) * 9.5e-6 == pytest.approx(p.length_m * p.thermal_expansion_per_c * rise, rel=0.05)
    assert 4e-6 < p.length_m * p.thermal_expansion_per_c * rise < 6.5e-6
    assert amp_gain == pytest.approx(1 + 0.0032 * rise, abs=0.003)


# ----------------------------------------------------------------- faults (thesis ch. 7)

def test_broken_wire_current_at_noise_voltage_unchanged():
    p = ActuatorParams.preset("piezo1")
    sim = Simulator(p, seed=2, faults=[Fault("broken_wire", 0.5)])
    _, ch = run(sim, 20)
    v, i = ch["voltage"], ch["current"]
    before, after = slice(0, int(0.5 * FS)), slice(int(0.5 * FS) + 2, None)
    assert np.ptp(i[before]) > 0.2
    assert np.ptp(v[after]) == pytest.approx(200, abs=1.0)            # the driver still drives
    resid = i[after] - np.mean(i[after])
    assert np.abs(resid).max() < 6 * p.noise_a + 2 * p.mains_a       # only noise and pickup left
    assert sim.truth["faults"][0]["kind"] == "broken_wire"
    assert sim.truth["faults"][0]["onset_ns"] == sim.t0_ns + 500_000_000
    assert np.ptp(ch["displacement"][after]) < 0.01 * np.ptp(ch["displacement"][before])


def test_breakdown_resistive_current_in_phase():
    p = quiet()
    sim = Simulator(p, seed=2, faults=[Fault("breakdown", 0.5)])
    _, ch = run(sim, 20)
    v, i = ch["voltage"], ch["current"]
    after = slice(int(0.5 * FS) + 2, None)
    cap_peak = 2 * p.capacitance_f * 200 * 100
    assert np.abs(i[after]).max() > 5 * cap_peak
    # remove the capacitive and dielectric part (as before the onset) and regress on V
    healthy = Simulator(p, seed=2)
    _, ch_h = run(healthy, 20)
    extra = i[after] - ch_h["current"][after]
    r = np.dot(v[after], v[after]) / np.dot(extra, v[after])
    assert r == pytest.approx(p.breakdown_r_ohm, rel=0.01)
    assert np.corrcoef(extra, v[after])[0, 1] > 0.999


def test_insulation_decay_conductance_rises_by_decades():
    p = quiet()
    d = Drive([Segment("dc", 0, 0, offset_v=100.0)])
    sim = Simulator(p, d, seed=1, faults=[Fault("insulation_decay", 0.2, g_start_s=1e-8, decade_s=0.5)])
    _, ch = run(sim, 30)
    g = ch["current"] / ch["voltage"]
    at = lambda s: g[int(s * FS)]  # noqa: E731
    assert at(0.1) == pytest.approx(1 / p.r_leak_25_ohm, rel=0.01)    # healthy: GOhm leakage
    assert (at(1.2) - at(0.1)) / (at(0.7) - at(0.1)) == pytest.approx(10.0, rel=0.02)
    assert (at(0.7) - at(0.1)) == pytest.approx(1e-7, rel=0.02)


def test_depolarisation_stroke_collapses_current_nearly_normal():
    p = quiet()
    sim = Simulator(p, seed=1, faults=[Fault("depolarisation", 0.5, tau_s=0.3)])
    _, ch = run(sim, 50)
    d, i = ch["displacement"], ch["current"]
    w = lambda a, b: slice(int(a * FS), int(b * FS))  # noqa: E731
    assert np.ptp(d[w(2.2, 2.5)]) < 0.1 * np.ptp(d[w(0.1, 0.4)])
    assert np.ptp(i[w(2.2, 2.5)]) == pytest.approx(np.ptp(i[w(0.1, 0.4)]), rel=0.05)
    assert np.ptp(i[w(2.2, 2.5)]) < np.ptp(i[w(0.1, 0.4)])


def test_intermittent_wire_dropouts():
    p = quiet()
    sim = Simulator(p, seed=5, faults=[Fault("intermittent_wire", 0.5, rate_hz=4.0)])
    _, ch = run(sim, 60)
    drops = sim.truth["dropouts"]
    assert len(drops) >= 4
    assert all(0.010 <= x["duration_s"] <= 0.050 for x in drops)
    i = ch["current"]
    for x in drops:
        a = int(round((x["t_ns"] - sim.t0_ns) * 1e-9 * FS)) + 2
        b = a + int(x["duration_s"] * FS) - 4
        if b < len(i):
            assert np.abs(i[a:b]).max() == 0.0                     # no current while open
            assert np.ptp(ch["voltage"][a:b]) > 0 or b - a < 20        # the driver keeps driving
    assert np.abs(i[: int(0.5 * FS)]).max() < 0.11


def test_wear_lowers_capacitance_and_stroke_per_cycle_count():
    p = quiet()
    sim = Simulator(p, seed=1, faults=[Fault("wear", 0.0, wear_cycles=100.0, wear_frac=0.05)])
    fr, ch = run(sim, 40)                         # 2 s = 200 cycles -> -10 %
    i, d = ch["current"], ch["displacement"]
    first, end = slice(0, 400), slice(len(i) - 400, None)
    assert np.ptp(i[end]) / np.ptp(i[first]) == pytest.approx(1 - 0.05 * 199 / 100, abs=0.003)
    assert np.ptp(d[end]) / np.ptp(d[first]) == pytest.approx(1 - 0.05 * 199 / 100, abs=0.003)
    sim.flush()
    c = sim.truth["windows"]["capacitance_f"]
    assert c[-1] / c[0] == pytest.approx((1 - 0.05 * 175 / 100) / (1 - 0.05 * 25 / 100), abs=0.002)  # window means


# ----------------------------------------------------------------- impacts (thesis 7.2)

def test_impact_is_a_direct_effect_charge_pulse():
    p = quiet()
    imp = Impact(t_s=0.2013, force_n=100.0, duration_s=2e-3)
    a = Simulator(p, seed=1, impacts=[imp])
    b = Simulator(p, seed=1)
    _, cha = run(a, 6)
    _, chb = run(b, 6)
    extra = cha["current"] - chb["current"]
    q = np.cumsum(extra) / FS
    assert q.max() == pytest.approx(p.d_eff_c_per_n * 100.0, rel=0.01)         # q = d_eff F
    assert abs(q[-1]) < 1e-3 * q.max()                                          # F back to 0
    assert extra.max() == pytest.approx(p.d_eff_c_per_n * 100 * math.pi / 2e-3, rel=0.02)
    t = a.truth["impacts"][0]
    assert t["force_n"] == 100.0 and t["charge_c"] == pytest.approx(9.5e-6)
    assert t["t_ns"] == a.t0_ns + 201_300_000
    # the stack yields F/k during the pulse
    assert (chb["displacement"] - cha["displacement"]).max() == pytest.approx(100.0 / p.stiffness_n_per_m, rel=0.01)


# ----------------------------------------------------------------- driver behaviour

def test_amplitude_scale_scales_vpp_smoothly():
    p = quiet()
    sim = Simulator(p, seed=1)
    _, ch0 = run(sim, 2)
    _, ch1 = run(sim, 10, scale=0.9)
    v = ch1["voltage"]
    assert np.ptp(v[-2000:]) == pytest.approx(180.0, abs=0.05)
    # no step: the driver slews, so the current never exceeds its nominal peak
    assert np.abs(ch1["current"]).max() <= np.abs(ch0["current"]).max() * 1.01
    sim.flush()
    assert sim.truth["windows"]["amplitude_scale"][-1] == pytest.approx(0.9)
    assert sim.truth["windows"]["vpp_v"][-1] == pytest.approx(180.0, abs=0.05)


def test_driver_restart_seq_back_to_zero():
    sim = Simulator(quiet(), seed=1, restarts=[Restart(at_s=0.5, down_s=0.2)])
    fr, _ = run(sim, 15)
    seqs = [f.seq for f in fr]
    assert seqs[:10] == list(range(10)) and seqs[10:] == list(range(5))
    assert fr[10].t0_ns - fr[9].t0_ns == 250_000_000                 # 50 ms frame + 200 ms down
    assert sim.truth["restarts"][0]["t_ns"] == sim.t0_ns + 500_000_000
    # soft start: the driver ramps up from 0 V, no current step larger than a normal peak
    i_after = np.concatenate([f.current_a for f in fr[10:]])
    i_before = np.concatenate([f.current_a for f in fr[:10]])
    assert np.abs(i_after).max() <= np.abs(i_before).max() * 1.01
    assert np.ptp(fr[10].voltage_v) < 0.5 * np.ptp(fr[9].voltage_v)


# ----------------------------------------------------------------- state round trip

def test_state_round_trip_is_bitwise():
    def make():
        return Simulator(ActuatorParams.preset("piezo1"), seed=9, impact_rate_hz=20.0,
                         faults=[Fault("intermittent_wire", 0.1, rate_hz=10.0), Fault("wear", 0.0)],
                         t0_ns=1_800_000_000_000_000_000)
    a = make()
    fa, _ = run(a, 40)
    b = make()
    fb, _ = run(b, 20, scale=None)
    saved = json.dumps(b.state.to_dict())
    c = make()
    c.state = SimState.from_dict(json.loads(saved))
    fc, _ = run(c, 20)
    for x, y in zip(fa[20:], fc):
        assert encode(x) == encode(y)
    a.flush(), c.flush()
    wa, wc = a.truth["windows"], c.truth["windows"]
    k = len(wc["t_ns"])
    assert k >= 1 and wa["t_ns"][-k:] == wc["t_ns"] and wa["temp_c"][-k:] == wc["temp_c"]
    assert len(c.truth["impacts"]) > 0 and a.truth["impacts"][-len(c.truth["impacts"]):] == c.truth["impacts"]
    assert a.truth["dropouts"][-len(c.truth["dropouts"]):] == c.truth["dropouts"]


# ----------------------------------------------------------------- outputs

def test_mcap_recording_meta_and_truth(tmp_path):
    from click.testing import CliRunner

    from piezowatch.ingest.mcap_io import ReadReport, read_messages
    from piezowatch.models.sim.cli import simulate_cmd

    out = tmp_path / "run.mcap"
    res = CliRunner().invoke(simulate_cmd, ["-n", "2", "--duration", "2", "--faults", "broken_wire",
                                            "--impacts-per-s", "2", "--seed", "3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rep = ReadReport(str(out))
    msgs = list(read_messages(str(out), rep))
    assert rep.corrupt_records == 0 and not rep.cut_short
    iv = [m for m in msgs if m.key.endswith("/iv")]
    meta = [json.loads(m.data) for m in msgs if m.key.endswith("/meta")]
    assert len(iv) == 2 * 40 and {m["actuator"] for m in meta} == {"act-000", "act-001"}
    for field in ("capacitance_f", "rated_voltage_v", "curie_c", "max_temp_c", "ambient_c",
                  "ipp_temp_coeff_per_c", "disp_temp_coeff_per_c", "thermal_tau_s", "kind"):
        assert field in meta[0]
    # meta carries the datasheet values; the truth file the actuator's randomised true ones
    assert meta[0]["capacitance_f"] == pytest.approx(ActuatorParams.preset("piezo1").capacitance_f)
    frames = [decode(m.data) for m in iv if m.key == "piezo/sim/act-000/iv"]
    assert [f.seq for f in frames] == list(range(40))
    assert all(m.log_time_ns == decode(m.data).t0_ns for m in iv)
    truth = json.loads((tmp_path / "run.mcap.truth.json").read_text())
    a0 = truth["actuators"]["sim/act-000"]
    assert a0["faults"][0]["kind"] == "broken_wire"
    assert len(a0["windows"]["t_ns"]) == 4 and a0["windows"]["temp_c"][0] == pytest.approx(25, abs=0.5)
    onset = a0["faults"][0]["onset_ns"]
    cur = np.concatenate([f.current_a for f in frames if f.t0_ns > onset + 50_000_000])
    assert np.ptp(cur) < 0.01                                        # broken wire in the file
    assert a0["true"]["capacitance_f"] != a0["meta"]["capacitance_f"]
    assert abs(a0["true"]["capacitance_f"] / a0["meta"]["capacitance_f"] - 1) < 0.25
    assert len(a0["impacts"]) == len([x for x in a0["impacts"] if x["t_ns"] < frames[-1].end_ns]) > 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.zenoh
def test_live_fleet_over_zenoh_honours_cmd():
    from piezowatch.ingest.zenoh_io import open_session

    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session("router", [ep], [])
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
    sub = router.declare_subscriber("piezo/**", on)
    try:
        fleet = Fleet(2, seed=1, duration_s=4.0, randomise=False, noise_a=0.0, noise_v=0.0, mains_a=0.0)
        live = LiveFleet(fleet, connect=[ep], speed=2.0, cmd_latency_s=0.25).start(4.0)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with lock:
                n_iv = sum(1 for k, _ in got if k == "piezo/sim/act-001/iv")
            if n_iv >= 5:
                break
            time.sleep(0.02)
        assert n_iv >= 5
        router.put("piezo/sim/act-001/cmd", json.dumps({"type": "amplitude_scale", "scale": 0.8, "seq": 3,
                                                       "t_ns": 0, "reason": "test"}))
        # bad commands are counted, not fatal: a JSON list once crashed the simulation loop
        for key, bad in (("act-001", "[1, 2]"), ("act-001", "not json"),
                         ("act-001", json.dumps({"type": "amplitude_scale", "scale": 5.0, "seq": 9})),
                         ("act-999", json.dumps({"type": "amplitude_scale", "scale": 0.1, "seq": 9}))):
            router.put(f"piezo/sim/{key}/cmd", bad)
        time.sleep(0.3)
        router.put("piezo/sim/act-001/cmd", json.dumps({"type": "amplitude_scale", "scale": 0.5, "seq": 2}))
        live.join(30)
    finally:
        sub.undeclare()
        router.close()
    frames = {k: [decode(b) for kk, b in got if kk == f"piezo/sim/{k}/iv"] for k in ("act-000", "act-001")}
    metas = [json.loads(b) for k, b in got if k.endswith("/meta")]
    assert {m["actuator"] for m in metas} == {"act-000", "act-001"}
    assert len(frames["act-001"]) == 80 and [f.seq for f in frames["act-001"]] == list(range(80))
    last = np.concatenate([f.voltage_v for f in frames["act-001"][-4:]])
    assert np.ptp(last) == pytest.approx(160.0, abs=0.5)             # newest seq 3 (0.8), not the stale seq 2
    other = np.concatenate([f.voltage_v for f in frames["act-000"][-4:]])
    assert np.ptp(other) == pytest.approx(200.0, abs=0.5)
    applied = [c for c in live.commands if c["seq"] == 3][0]
    assert 0.25e9 <= applied["applied_ns"] - applied["received_ns"] < 0.25e9 + 60e6
    assert [c["applied_ns"] for c in live.commands if c["seq"] == 2] == [None]
    assert live.commands_rejected == 4 and len(live.commands) == 2


def test_wear_counts_driven_cycles_across_sessions():
    p = quiet()
    wear = Fault("wear", 0.0, wear_cycles=1000.0, wear_frac=0.05)
    s1 = Simulator(p, Drive.sessions(2, 0.5, 0.5, "triangle", 200, 100), seed=1, faults=[wear])
    _, ch1 = run(s1, 40)                                             # 2 s, of which 1 s driven
    assert s1.state.cycles == pytest.approx(100.0, abs=0.5)          # pauses add no cycles
    end_ipp = np.ptp(ch1["current"][int(1.2 * FS):int(1.5 * FS)])
    # the next session is a new driver run; the actuator remembers its cycles
    s2 = Simulator(p, Drive.constant("triangle", 200, 100), seed=2, faults=[wear], cycles0=s1.state.cycles)
    _, ch2 = run(s2, 4)
    assert np.ptp(ch2["current"][:2000]) < end_ipp                     # no reset to new
    fresh = Simulator(p, Drive.constant("triangle", 200, 100), seed=2)
    _, ch3 = run(fresh, 4)
    assert np.ptp(ch2["current"][:2000]) / np.ptp(ch3["current"][:2000]) == pytest.approx(1 - 0.05 * 100 / 1000, abs=0.002)


def test_reference_temperature_and_force_channels():
    p = quiet(thermal_tau_s=5.0)
    sim = Simulator(p, Drive.constant("triangle", 200, 180), seed=1, temperature_channel=True, force_channel=True,
                    impacts=[Impact(0.1, 50.0, 2e-3)])
    fr, ch = run(sim, 40)
    assert fr[0].mask == 1 | 2 | 4 | 8 | 16
    assert ch["temperature"][-1000:].mean() == pytest.approx(sim.state.temp_c, abs=0.15)  # rising ~2 degC/s
    assert sim.state.temp_c - 25 > 2.0
    assert ch["force"].max() == pytest.approx(50.0, rel=0.01)
    assert np.argmax(ch["force"]) == pytest.approx(0.101 * FS, abs=2)


@pytest.mark.zenoh
def test_cli_live_mode_publishes(tmp_path):
    from click.testing import CliRunner

    from piezowatch.ingest.zenoh_io import open_session
    from piezowatch.models.sim.cli import simulate_cmd

    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session("router", [ep], [])
    got: list[bytes] = []
    sub = router.declare_subscriber("piezo/sim/act-000/iv", lambda s: got.append(s.payload.to_bytes()))
    try:
        res = CliRunner().invoke(simulate_cmd, ["--duration", "1", "--speed", "0", "--zenoh-connect", ep,
                                                "--truth", str(tmp_path / "t.json")])
        assert res.exit_code == 0, res.output
        deadline = time.monotonic() + 10
        while len(got) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sub.undeclare()
        router.close()
    frames = [decode(b) for b in got]
    assert [f.seq for f in frames] == list(range(20))
    assert abs(frames[0].t0_ns - time.time_ns()) < 120e9          # live event time is now
    assert json.loads((tmp_path / "t.json").read_text())["actuators"]["sim/act-000"]["windows"]["t_ns"]


def test_frequency_schedule_chirp():
    p = quiet()
    sim = Simulator(p, Drive([Segment("sine", 100, 100, 1.0, drive_hz_end=200)]), seed=1)
    _, ch = run(sim, 20)
    v = ch["voltage"] - 50.0
    crossings = np.count_nonzero(np.diff(np.signbit(v)))
    assert crossings / 2 == pytest.approx(150, abs=1)              # integral of f over the ramp
    c = p.capacitance_at(25, 100)
    late = slice(int(0.97 * FS), int(1.0 * FS))
    assert np.ptp(ch["current"][late]) == pytest.approx(2 * math.pi * 197 * c * 100, rel=0.03)
    sim.flush()
    assert sim.truth["windows"]["drive_hz"][0] == pytest.approx(125, abs=1)


def test_fleet_is_reproducible_and_randomised():
    a, b = Fleet(3, seed=11, duration_s=5), Fleet(3, seed=11, duration_s=5)
    fa = [encode(m.sim.next_frame()) for m in a.members]
    fb = [encode(m.sim.next_frame()) for m in b.members]
    assert fa == fb
    caps = [m.sim.params.capacitance_f for m in a.members]
    assert len(set(caps)) == 3 and max(caps) / min(caps) < 1.4
    other = Fleet(3, seed=12, duration_s=5)
    assert [encode(m.sim.next_frame()) for m in other.members] != fa


@pytest.mark.soak
def test_soak_fleet_of_ten_for_a_minute(tmp_path):
    """10 actuators x 60 s at 20 kHz with every fault and impacts, to MCAP and back."""
    from piezowatch.ingest.mcap_io import ReadReport, read_messages

    kinds = ["broken_wire", "intermittent_wire", "insulation_decay", "breakdown", "depolarisation", "wear"]
    fleet = Fleet(10, seed=5, duration_s=60.0, faults=kinds, impact_rate_hz=0.5, restart_at_s=30.0)
    path = str(tmp_path / "soak.mcap")
    fleet.write_mcap(path, 60.0)
    rep = ReadReport(path)
    n = 0
    for m in read_messages(path, rep):
        if m.encoding == "pziv1":
            f = decode(m.data)
            assert np.isfinite(f.current_a).all()
            n += 1
    assert n == 10 * 1200 and rep.corrupt_records == 0
    truth = json.loads(open(path + ".truth.json").read())
    assert sorted(f["kind"] for a in truth["actuators"].values() for f in a["faults"]) == sorted(kinds)
    assert all(len(a["windows"]["t_ns"]) >= 115 for a in truth["actuators"].values())


def test_fault_onset_spec_and_ageing():
    fl = Fleet(2, seed=1, duration_s=10, faults=["breakdown@2.5", "wear"])
    assert fl.members[0].sim.faults[0].onset_s == 2.5
    assert 3.0 <= fl.members[1].sim.faults[0].onset_s <= 6.0
    p = ActuatorParams.preset("piezo1")
    # logarithmic ageing: -1.5 % per decade of time since poling, negligible within a run
    assert p.ageing_factor(9 * p.age0_s) == pytest.approx(0.985)
    assert 1 - p.ageing_factor(3600.0) < 1e-5


def test_bad_simulator_arguments_are_clear_errors():
    for kw in ({"truth_window_s": 0.0}, {"truth_window_s": float("nan")}, {"sample_rate_hz": -1.0},
               {"sample_rate_hz": 0.0}, {"frame_samples": 0}):
        with pytest.raises(ValueError):
            Simulator(quiet(), **kw)


def test_cli_rejects_non_physical_numbers(tmp_path):
    from click.testing import CliRunner
    from piezowatch.models.sim.cli import simulate_cmd

    out = str(tmp_path / "x.mcap")
    # --sample-rate 0 used to fall back silently to 20 kHz, -5 to raise a traceback
    for opt, val in (("--sample-rate", "0"), ("--sample-rate", "-5"), ("--vpp", "nan"), ("--freq", "-3"),
                     ("--impacts-per-s", "nan")):
        res = CliRunner().invoke(simulate_cmd, ["--duration", "0.1", "--out", out, opt, val])
        assert res.exit_code == 2 and f"Invalid value for '{opt}'" in res.output, (opt, val, res.output)
    assert not (tmp_path / "x.mcap").exists()


# ----------------------------------------------------------------- structural law variants (models/sim/laws.py)

from piezowatch.models.sim import laws  # noqa: E402

CORNERS = ("aaaa", "bbbb", "abab", "baba")   # every form of every law at least twice, mixed both ways


def variant(name="piezo1", code="aaaa", **kw):
    return ActuatorParams.preset(name, noiseless=True, **laws.forms_of(code), **kw)


def fit_c_g(v, i, fs):
    """Quadrature (C) and in-phase (G) parts of a current, least squares on dV/dt and V - mean."""
    dvdt = np.gradient(v, 1 / fs)
    a = np.column_stack([dvdt, v - v.mean(), np.ones_like(v)])
    c, g, _ = np.linalg.lstsq(a, i, rcond=None)[0]
    return c, g


def test_v_abs_v_law_current_grows_with_the_voltage_within_the_cycle():
    # i = (C_lin + 2 c2 |V|) dV/dt: under a unipolar triangle the current ramps within each half
    # cycle (1.5x from 0 V to 200 V for piezo1's beta 0.25), Ipp = 4 C_inc(Vmax) Vpp f
    p = variant(code="baaa", tan_delta=0.0)
    c2 = laws.c2_f_per_v(p)
    assert c2 == pytest.approx(p.beta_amp * p.capacitance_small_f / p.rated_voltage_v)
    _, ch = run(Simulator(p, Drive.constant("triangle", 200.0, 100.0), seed=1), 4)
    v, i = ch["voltage"], ch["current"]
    rising = np.gradient(v) > 0
    lo, hi = rising & (v < 20), rising & (v > 180)
    slope = 2 * 200 * 100                                          # |dV/dt| of the triangle
    assert np.mean(i[lo]) / slope == pytest.approx(p.capacitance_small_f + 2 * c2 * np.mean(v[lo]), rel=0.01)
    assert np.mean(i[hi]) / slope == pytest.approx(p.capacitance_small_f + 2 * c2 * np.mean(v[hi]), rel=0.01)
    assert np.mean(i[hi]) / np.mean(i[lo]) > 1.4                   # asymmetric within the cycle
    c_inc_peak = p.capacitance_small_f + 2 * c2 * 200.0
    assert np.ptp(i) == pytest.approx(4 * c_inc_peak * 200 * 100, rel=0.015)
    # the charge swing (stroke) is the original law's at rated amplitude: same chord C
    assert np.ptp(ch["displacement"]) == pytest.approx(19.0e-6, rel=0.01)
    # bipolar: symmetric, half the amplitude dependence (C_lin + c2 A), current 1.25x from 0 V to |A|
    _, ch = run(Simulator(p, Drive.constant("triangle", 200.0, 100.0, offset_v=0.0), seed=1), 4)
    v, i = ch["voltage"], ch["current"]
    up = np.gradient(v) > 0
    far, near = up & (v > 80), up & (np.abs(v) < 10)
    c_inc = lambda sel: p.capacitance_small_f + 2 * c2 * np.mean(np.abs(v[sel]))  # noqa: E731
    assert np.mean(i[far]) / np.mean(i[near]) == pytest.approx(c_inc(far) / c_inc(near), rel=0.01)
    assert c_inc(far) / c_inc(near) > 1.2
    assert laws.chord_capacitance(p, 200.0, 0.0) == pytest.approx(p.capacitance_small_f * (1 + p.beta_amp / 2))


def test_relaxation_law_tan_delta_dispersion_and_loss_power():
    # Debye: tan(delta) = 2t x/(1 + x^2) / C'/C with x = 2 pi f tau_r, the quoted t at the loss peak
    p = variant(code="abaa", r_leak_25_ohm=1e15)
    tau = laws.relax_tau_s(p, 25.0)
    assert 2 * math.pi * p.relax_peak_hz * tau == pytest.approx(1.0)
    for hz in (40.0, p.relax_peak_hz, 400.0):
        fs = 400 * hz
        sim = Simulator(p, Drive.constant("sine", 200.0, hz), seed=1, sample_rate_hz=fs, frame_samples=400,
                        truth_window_s=4000 / fs)
        _, ch = run(sim, 30)
        v, i = ch["voltage"][8000:], ch["current"][8000:]            # the last 10 cycles (a truth window)
        x = 2 * math.pi * hz * tau
        c_store = p.capacitance_f * laws.storage_factor(p.tan_delta, x) / laws.storage_factor(p.tan_delta, 100 / 134)
        tan_d = float(laws.loss_tangent(p.tan_delta, x))
        c, g = fit_c_g(v, i, fs)
        assert g / (2 * math.pi * hz * c) == pytest.approx(tan_d, rel=0.03)
        assert c == pytest.approx(c_store, rel=0.005)
        # the heat is the mean of v*i over whole cycles: (pi/4) tan(delta) f C' Vpp^2 for a sine
        p_w = float(np.mean(v * i))
        assert p_w == pytest.approx(math.pi / 4 * tan_d * hz * c * 200.0 ** 2, rel=0.02)
        sim.flush()
        assert sim.truth["windows"]["loss_power_w"][-1] == pytest.approx(p_w, rel=0.003)
    assert float(laws.loss_tangent(p.tan_delta, 1.0)) == pytest.approx(p.tan_delta)


def test_relaxation_triangle_ipp_closed_form():
    # periodic steady state of the lag under a triangle of slope s: dz/dt at the peak = s tanh(h/2tau),
    # h the half period, so Ipp = 2 s C ((1 - t) + 2 t tanh(h / (2 tau)))
    p = variant(code="abaa", r_leak_25_ohm=1e15)
    for hz in (50.0, 100.0, 300.0):
        sim = Simulator(p, Drive.constant("triangle", 200.0, hz), seed=1, sample_rate_hz=1000 * hz,
                        frame_samples=1000)
        _, ch = run(sim, 6)
        tau, t = laws.relax_tau_s(p, 25.0), p.tan_delta
        s = 2 * 200.0 * hz
        c = p.capacitance_small_f * (1 + p.beta_amp)
        expect = 2 * s * c * ((1 - t) + 2 * t * math.tanh(1 / (2 * hz) / (2 * tau)))
        assert np.ptp(ch["current"][3000:]) == pytest.approx(expect, rel=0.003)


def test_two_pole_heating_curve_shape():
    # the same steady state as one pole; the core's 63 % time is tau; a faster start and slower tail
    curves = {}
    for code in ("aaaa", "aaba"):
        # alpha 0: a constant loss power (C, hence P, would rise with T and stretch the curve)
        p = variant("piezo3", code, thermal_tau_s=600.0, alpha_c_per_c=0.0, r_leak_25_ohm=1e15)
        sim = Simulator(p, Drive.constant("triangle", 200.0, 700.0), seed=1)
        rises = []
        for t_s in (30.0, 600.0, 1800.0, 6000.0):
            sim.fast_forward(t_s - sim.t_s, step_s=1.0 if t_s < 100 else 10.0)
            rises.append(sim.state.temp_c - 25.0)
        curves[code] = np.array(rises), sim
    one, two = curves["aaaa"][0], curves["aaba"][0]
    assert two[-1] == pytest.approx(one[-1], rel=0.01) and two[-1] > 30    # R_th shared
    assert one[1] / one[-1] == pytest.approx(1 - math.exp(-1), abs=0.03)
    assert two[1] / two[-1] == pytest.approx(1 - math.exp(-1), abs=0.03)  # tau: its 63 % time
    assert two[0] / one[0] > 2.0                                          # core: fast initial rise
    assert one[2] / one[-1] - two[2] / two[-1] > 0.01                     # slower tail
    sim = curves["aaba"][1]
    p = sim.params
    case_rise = sim.state.case_c - 25.0
    assert case_rise == pytest.approx((1 - p.core_r_frac) * two[-1], rel=0.01)
    tp = laws.TwoPole.of(p.r_th_k_per_w, p.thermal_tau_s, p.core_r_frac, p.core_c_frac)
    assert tp.rise_time_63_s() == pytest.approx(600.0, rel=1e-6)
    assert p.meta("s", "a")["thermal_tau_s"] == 600.0                    # what a lab fits: the 63 % time


@pytest.mark.parametrize("code", ["aaaa", "aaab"])
def test_wear_forms_tan_delta_and_stroke_per_charge(code):
    # capacitance wear: C alone; dielectric wear: tan(delta) +3x and stroke per charge -1x the C loss
    p = variant(code=code)
    sim = Simulator(p, Drive.constant("sine", 200.0, 100.0), seed=1,
                    faults=[Fault("wear", 0.0, wear_cycles=100.0, wear_frac=0.05)])
    _, ch = run(sim, 40)                                              # 200 cycles: -10 % at the end
    v, i, d = ch["voltage"], ch["current"], ch["displacement"]
    first, last = slice(0, 2000), slice(len(v) - 2000, None)           # 10 cycles each
    (c0, g0), (c1, g1) = fit_c_g(v[first], i[first], FS), fit_c_g(v[last], i[last], FS)
    loss = 1 - c1 / c0
    assert loss == pytest.approx(1 - (1 - 0.05 * 195 / 100) / (1 - 0.05 * 5 / 100), abs=0.002)
    tan_gain = (g1 / c1) / (g0 / c0) - 1
    spc = (np.ptp(d[last]) / (c1 * 200)) / (np.ptp(d[first]) / (c0 * 200))
    if code == "aaaa":
        assert tan_gain == pytest.approx(0.0, abs=0.005) and spc == pytest.approx(1.0, abs=0.003)
    else:
        assert tan_gain == pytest.approx(p.wear_tan_delta_gain * loss, rel=0.1)
        assert spc == pytest.approx(1 - p.wear_spc_gain * loss, abs=0.005)
    sim.flush()
    # the last truth window (1.5-2 s) averages the loss at its frames' ends, cycles 155..200
    assert sim.truth["windows"]["wear_loss_frac"][-1] == pytest.approx(0.05 * 177.5 / 100, rel=1e-9)


@pytest.mark.parametrize("code", CORNERS)
@pytest.mark.parametrize("preset,hz,rise_c,ipp_pct", TABLE1)
def test_table1_heating_per_variant(code, preset, hz, rise_c, ipp_pct):
    # The relaxation's loss peak sits at the centre of each stack's Table 1 frequencies and moves
    # with temperature (tau_r -1 %/K): its tan(delta) runs 10 % below the quoted value at the
    # lowest frequency and coolest rise, so 15 % (the original law's own test) still holds,
    # where the thesis' single measurements read to about 1 degC.
    p = variant(preset, code)
    sim = Simulator(p, Drive.constant("triangle", 200.0, hz), seed=1)
    _, ch0 = run(sim, 2)
    sim.fast_forward(6 * p.thermal_tau_s, step_s=10.0)
    _, ch1 = run(sim, 2)
    assert sim.state.temp_c - p.ambient_c == pytest.approx(rise_c, rel=0.15)
    assert 100 * (np.ptp(ch1["current"]) / np.ptp(ch0["current"]) - 1) == pytest.approx(ipp_pct, abs=2.0)


@pytest.mark.parametrize("code,waveform,rel", [(c, w, 0.012) for c in CORNERS for w in ("triangle", "sine")]
                         + [("bbbb", "trapezoid", 0.035)])
def test_fast_path_matches_sample_path_per_variant(code, waveform, rel):
    # 5 samples per relaxation time at 700 Hz / 20 kHz: the sampled relaxation heats 0.7 % below
    # its converged value (1.7 % for a trapezoid's 3-sample edges); the fast path is the converged one
    p = variant("piezo3", code, thermal_tau_s=5.0)
    a = Simulator(p, Drive.constant(waveform, 200.0, 700.0), seed=1)
    b = Simulator(p, Drive.constant(waveform, 200.0, 700.0), seed=1)
    run(a, 200)                                                       # 10 s = 2 tau
    b.fast_forward(10.0)
    assert a.state.temp_c - 25 > 25
    assert b.state.temp_c - 25 == pytest.approx(a.state.temp_c - 25, rel=rel)
    if p.thermal_law == "two_pole":
        assert b.state.case_c - 25 == pytest.approx(a.state.case_c - 25, rel=rel)
    a.flush(), b.flush()
    wa, wb = a.truth["windows"], b.truth["windows"]
    # C, stroke and Ipp follow the temperature (alpha 0.47 %/K): the trapezoid's 3.5 K difference
    trap = waveform == "trapezoid"
    for key, tol in (("ipp_a", 0.07 if trap else 0.02), ("disp_amplitude_m", 0.015 if trap else 0.01),
                     ("capacitance_f", 0.015 if trap else 0.005), ("loss_power_w", 0.05 if trap else rel)):
        assert wb[key][-1] == pytest.approx(wa[key][-1], rel=tol), key
    assert b.state.frame == a.state.frame and b.state.cycles == pytest.approx(a.state.cycles, rel=1e-6)
    # and the sampled stretch after a fast-forward goes on without a transient (relaxation state)
    _, after = run(b, 2)
    _, cont = run(a, 2)
    assert np.abs(after["current"][:100]).max() == pytest.approx(np.abs(cont["current"][:100]).max(), rel=0.03)


@pytest.mark.parametrize("preset", ["piezo1", "piezo3", "bender"])
def test_descriptor_ipp_coefficient_is_what_a_lab_measures_under_every_variant(preset):
    # thesis 6.1: Ipp +0.49 %/degC (std 0.03 %/degC); the relaxation adds its own temperature
    # dependence to the permittivity's, so the figure is measured on the unit, not alpha
    for code in ("".join(c) for c in __import__("itertools").product("ab", repeat=4)):
        m = variant(preset, code).meta("s", "a")
        assert m["ipp_temp_coeff_per_c"] == pytest.approx(0.0049, abs=0.0003), code
        assert m["capacitance_f"] == pytest.approx(variant(preset).capacitance_f, rel=0.01), code


def test_descriptor_coefficient_matches_a_heat_up_and_fields_can_be_left_out():
    # the announced coefficient is the Ipp slope a heat-up at constant drive shows
    p = variant(code="bbbb")
    sim = Simulator(p, Drive.constant("triangle", 200.0, 180.0), seed=1)
    temps, ipps = [], []
    for _ in range(10):
        _, ch = run(sim, 2)
        temps.append(sim.state.temp_c)
        ipps.append(np.ptp(ch["current"]))
        sim.fast_forward(300.0)
    slope = np.polyfit(np.array(temps) - 25, np.array(ipps) / ipps[0], 1)[0]
    assert temps[-1] - temps[0] > 25
    assert slope == pytest.approx(p.meta("s", "a")["ipp_temp_coeff_per_c"], abs=0.0002)
    m = p.meta("s", "a", omit=("thermal_tau_s", "capacitance_f", "d_eff_m_per_v"))
    assert {"thermal_tau_s", "capacitance_f", "d_eff_m_per_v"}.isdisjoint(m) and "ipp_temp_coeff_per_c" in m
    with pytest.raises(ValueError, match="optional"):
        p.meta("s", "a", omit=("site",))
    with pytest.raises(ValueError, match="loss_law"):
        ActuatorParams(loss_law="debye")


@pytest.mark.parametrize("code", CORNERS[1:])
def test_state_round_trip_is_bitwise_per_variant(code):
    def make():
        return Simulator(ActuatorParams.preset("piezo1", **laws.forms_of(code)), seed=9, impact_rate_hz=20.0,
                         faults=[Fault("intermittent_wire", 0.1, rate_hz=10.0), Fault("wear", 0.0)])
    a = make()
    fa, _ = run(a, 30)
    b = make()
    run(b, 10)
    b.fast_forward(5.0)
    a2 = make()
    run(a2, 10)
    a2.fast_forward(5.0)
    fa2, _ = run(a2, 20)
    c = make()
    c.state = SimState.from_dict(json.loads(json.dumps(b.state.to_dict())))
    fc, _ = run(c, 20)
    assert all(encode(x) == encode(y) for x, y in zip(fa2, fc))
    assert c.state.to_dict() == a2.state.to_dict()


def test_cli_variant_and_omitted_descriptor_fields(tmp_path):
    from click.testing import CliRunner

    from piezowatch.ingest.mcap_io import ReadReport, read_messages
    from piezowatch.models.sim.cli import simulate_cmd

    out = tmp_path / "v.mcap"
    res = CliRunner().invoke(simulate_cmd, ["--duration", "0.5", "--variant", "bbab", "--omit-meta",
                                            "thermal_tau_s,capacitance_f", "--out", str(out)])
    assert res.exit_code == 0, res.output
    meta = [json.loads(m.data) for m in read_messages(str(out), ReadReport(str(out))) if m.key.endswith("/meta")]
    assert meta and "thermal_tau_s" not in meta[0] and "capacitance_f" not in meta[0]
    assert meta[0]["ipp_temp_coeff_per_c"] == pytest.approx(0.0049, abs=0.0003)
    params = json.loads((tmp_path / "v.mcap.truth.json").read_text())["actuators"]["sim/act-000"]["params"]
    assert laws.code_of(params) == "bbab"
    for opt, val in (("--variant", "abc"), ("--omit-meta", "site")):
        res = CliRunner().invoke(simulate_cmd, ["--duration", "0.1", "--out", str(out), opt, val])
        assert res.exit_code == 2 and f"Invalid value for '{opt}'" in res.output
