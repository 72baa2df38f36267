"""Charge self-sensing (Ivan et al. 2009) on the simulator: identification, the 1000 s
peak-to-peak error (the paper: 0.55 %), drift control, and the pipeline round trip
calibrate -> forensics --params."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from calibration_support import CAL_LEVELS, TEST_LEVELS, bender, frames, segment, write_mcap
from piezowatch.models import self_sensing as ss
from piezowatch.monitor.params_file import load_params
from piezowatch.models.sim.physics import Drive, Segment

PY = [sys.executable, "-m", "piezowatch.monitor.cli"]
PAPER_PP_ERR = 0.0055       # 0.38 um over 69 um, 1020 s (their Fig. 15)


def _truth(p) -> dict[str, float]:
    return {"alpha_c_per_m": 1.0 / p.stroke_per_charge_m_per_c, "i_bias_a": p.i_bias_a, "r_leak_ohm": p.r_leak_25_ohm,
            "da_gain_m_per_v": p.absorption_frac * p.capacitance_small_f * p.stroke_per_charge_m_per_c,
            "da_tau_s": p.absorption_tau_s}


@pytest.fixture(scope="module")
def calibrated():
    p = bender()
    cal = segment(p, Drive.steps(CAL_LEVELS, 110.0), 1000.0)
    test = segment(p, Drive.steps(TEST_LEVELS, 105.0), 1000.0, seed=7)   # other levels, other noise
    return p, ss.identify([cal]), test


def test_identification_step_by_step_recovers_the_actuator(calibrated):
    p, prm, _ = calibrated
    want = _truth(p)
    assert prm["steps"] == "bias+leak+refined+alpha+absorption"
    assert prm["alpha_c_per_m"] == pytest.approx(want["alpha_c_per_m"], rel=0.002)
    assert prm["i_bias_a"] == pytest.approx(want["i_bias_a"], rel=0.03)
    assert prm["r_leak_ohm"] == pytest.approx(want["r_leak_ohm"], rel=0.03)
    assert prm["da_gain_m_per_v"] == pytest.approx(want["da_gain_m_per_v"], rel=0.05)
    assert prm["da_tau_s"] == pytest.approx(want["da_tau_s"], rel=0.05)


def test_1000_s_peak_to_peak_error_within_the_papers(calibrated):
    """Over 1000 s of other steps (-10..100 V) the error is within 0.55 % of the range, and
    each compensation matters, as the paper's 2.75 -> 1.05 -> 0.38 um."""
    _, prm, test = calibrated
    full = ss.held_out_error(prm, [test], math.inf)
    with_drift_control = ss.held_out_error(prm, [test], 300.0)
    no_absorption = ss.held_out_error({**prm, "da_gain_m_per_v": 0.0}, [test], math.inf)
    none = ss.held_out_error({**prm, "da_gain_m_per_v": 0.0, "i_bias_a": 0.0, "r_leak_ohm": math.inf},
                             [test], math.inf)
    assert full["disp_range_m"] == pytest.approx(1.92e-4, rel=0.02)
    assert full["disp_err_pp_frac"] <= PAPER_PP_ERR
    assert with_drift_control["disp_err_pp_frac"] <= PAPER_PP_ERR
    assert no_absorption["disp_err_pp_frac"] > 3 * full["disp_err_pp_frac"]
    assert none["disp_err_pp_frac"] > 10 * full["disp_err_pp_frac"]


@pytest.mark.parametrize("law", [{"cv_law": "v_abs_v"}, {"loss_law": "relaxation"}])
def test_other_charge_laws_and_other_parameters(law):
    """A charge growing with |V| and a lagging (creeping) polarisation: the charge still
    carries the displacement; bias of the other sign, a 50 GOhm leakage, 3 % absorption, 70 s."""
    p = bender(i_bias_a=-1.5e-9, r_leak_25_ohm=5e10, absorption_frac=0.03, absorption_tau_s=70.0, **law)
    prm = ss.identify([segment(p, Drive.steps(CAL_LEVELS, 110.0), 1000.0)])
    err = ss.held_out_error(prm, [segment(p, Drive.steps(TEST_LEVELS, 105.0), 1000.0, seed=7)], 300.0)
    assert err["disp_err_pp_frac"] <= PAPER_PP_ERR


def test_drift_control_bounds_a_bias_mismatch():
    """A bias 0.2 nA off integrates to 0.2 nA x 3000 s / alpha = 9.6 um without drift control;
    with it, what the mismatch adds stays under eps * drift_tau / alpha (0.96 um at 300 s)."""
    p = bender()
    seg = segment(p, Drive.steps([0, 50, 20, 80, 40, 0], 500.0, ramp_v_per_s=20.0), 3000.0, fs=50.0)
    prm = {**_truth(p), "static_poly": np.array([0.0, p.stroke_per_charge_m_per_c * p.capacitance_small_f, 0.0])}
    off = {**prm, "i_bias_a": prm["i_bias_a"] + 0.2e-9}
    run = lambda q, tau: ss.SelfSensing(q, tau).update(seg.v_v, seg.i_a, seg.sample_rate_hz)  # noqa: E731
    bound = 0.2e-9 * 300.0 / prm["alpha_c_per_m"]
    assert np.ptp(run(off, math.inf) - run(prm, math.inf)) == pytest.approx(0.2e-9 * 3000.0 / prm["alpha_c_per_m"], rel=0.01)
    added = run(off, 300.0) - run(prm, 300.0)
    assert np.max(np.abs(added)) <= bound and np.abs(added[-1]) > 0.9 * bound


def test_state_round_trip_continues_the_integration(calibrated):
    _, prm, test = calibrated
    whole = ss.SelfSensing(prm, 300.0).update(test.v_v, test.i_a, 200.0)
    a = ss.SelfSensing(prm, 300.0)
    first = a.update(test.v_v[:5000], test.i_a[:5000], 200.0)
    b = ss.SelfSensing(prm, 300.0)
    b.load(json.loads(json.dumps(a.to_dict())))
    rest = b.update(test.v_v[5000:], test.i_a[5000:], 200.0)
    np.testing.assert_allclose(np.concatenate([first, rest]), whole, rtol=0, atol=1e-12)


def test_calibrate_then_forensics_with_params_gives_the_estimates(tmp_path):
    """The round trip through the CLI: the calibration recording (steps, then a 5 Hz
    triangle, 2 kHz), then another triangle drive (4 Hz, 0..80 V): disp_pp_est_m per window against the simulator's stroke;
    a drive beyond the calibrated range says so (disp_est_valid 0); an uncalibrated actuator
    of the same recording has no estimate."""
    p = bender(noise_a=6e-9)                  # the same noise density at 2 kHz
    steps = [Drive.steps(levels, 60.0, ramp_v_per_s=30.0).segments for levels in ([0, 60, 20, 0], [90, 40, 0])]
    cal_drive = Drive(steps[0] + [Segment("triangle", 60.0, 5.0, 60.0)] + steps[1])   # with 60 s of a periodic drive
    _, cal = frames(p, cal_drive, 500.0, fs=2000.0)
    write_mcap(tmp_path / "cal.mcap", {"a": cal})
    res = subprocess.run(PY + ["calibrate", str(tmp_path / "cal.mcap"), "--out", str(tmp_path / "p.toml")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    row = [ln for ln in res.stdout.splitlines() if ln.startswith("s/a")][0]
    assert "self_sensing" in row and "disp_err_pp_frac" in row
    fitted = load_params(tmp_path / "p.toml").for_actuator("s/a")["self_sensing"]
    assert "+loss" in fitted["steps"] and fitted["loss_share"] == pytest.approx(1.0, abs=0.05)
    drive = Drive.parse("triangle:80:4:40,triangle:100:4:10")     # 0..80 V at 4 Hz, then 0..100 V (beyond 90)
    sim, run = frames(p, drive, 50.0, fs=2000.0, seed=3)
    _, other = frames(bender(), drive, 50.0, fs=2000.0, seed=4)
    write_mcap(tmp_path / "run.mcap", {"a": run, "b": other})
    res = subprocess.run(PY + ["forensics", str(tmp_path / "run.mcap"), "--out", str(tmp_path / "out"),
                               "--params", str(tmp_path / "p.toml"), "-j", "1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    acts = json.loads((tmp_path / "out" / "report.json").read_text())["actuators"]
    series = acts["s/a"]["series"]
    truth = {t: a for t, a in zip(sim.truth_dict()["windows"]["t_ns"], sim.truth_dict()["windows"]["disp_amplitude_m"])}
    rel = [est / truth[t] - 1.0 for t, est, ok in zip(series["t0_ns"], series["disp_pp_est_m"], series["disp_est_valid"])
           if ok == 1.0 and t in truth and truth[t] > 1e-5]
    assert len(rel) > 70
    assert float(np.median(np.abs(rel))) < 0.01
    valid = np.array(series["disp_est_valid"], float)
    t = (np.array(series["t_ns"]) - series["t_ns"][0]) / 1e9
    assert np.all(valid[t < 39.0] == 1.0) and np.any(valid[t > 41.0] == 0.0)
    assert set(acts["s/b"]["series"].get("disp_pp_est_m") or [None]) == {None}
