"""Displacement from current (thesis ch. 4) on the simulated bender, calibrated on one drive
and judged on another: the thesis' figures are hysteresis < 2 % and drift about 1 %.

The calibration recording (what ``piezowatch calibrate`` would be given): a 1 Hz 100 V
triangle, a ramp into 30 s holds at 100 V and 50 V, a 2 Hz sine and a 0.2 Hz triangle. The
test drive has another frequency and amplitude: a 0.3 Hz 70 V triangle, then the thesis'
drift test (sec. 4.3.3): a 40 s ramp to 80 V and a 100 s hold. Both on the original laws
(``aaaa``) and on the other form of each (``bbbb``: V|V| charge, Debye relaxation, two-pole
thermal, dielectric wear), which differ in whether the in-phase loss current moves the stack.
"""

from __future__ import annotations

import json
import types

import numpy as np
import pytest

from piezowatch.ingest.frame import encode
from piezowatch.models.calibration_data import Segment as CalSegment
from piezowatch.models.current_calibration import (CalibrationError, acm_candidates, drift_frac, fit_acm,
                                                    fit_plm, hysteresis_frac, pp_error_frac)
from piezowatch.models.current_calibration import _base_model
from piezowatch.models.current_displacement import AcmEstimator, CurrentDisplacementStage, PlmEstimator
from piezowatch.models.current_model import ActuatorCurrentModel, PowerLossModel
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.sim import laws
from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator
from piezowatch.monitor.pipeline import ActuatorPipeline

CAL = [Segment("triangle", 100, 1.0, 20.0), Segment("dc", 0, 0, 20.0, offset_v=0.0, offset_end_v=100.0),
       Segment("dc", 0, 0, 30.0, offset_v=100.0), Segment("dc", 0, 0, 10.0, offset_v=100.0, offset_end_v=50.0),
       Segment("dc", 0, 0, 30.0, offset_v=50.0), Segment("sine", 60, 2.0, 10.0, offset_v=80.0),
       Segment("triangle", 50, 0.2, 10.0, offset_v=75.0)]
TEST = [Segment("triangle", 70, 0.3, 20.0 / 3), Segment("triangle", 80, 1 / 80, 40.0),
        Segment("dc", 0, 0, 100.0, offset_v=80.0)]
MOTION_S, RAMP_S = 20.0 / 3, 40.0
VARIANTS = ("aaaa", "bbbb")


def simulate(code: str, segs, seed: int):
    """(frames, calibration segment, the true stroke's peak-to-peak by 0.5 s window start) of
    the bender under ``segs``."""
    sim = Simulator(ActuatorParams.preset("bender", **laws.forms_of(code)), Drive(segs), seed=seed)
    frames = [sim.next_frame() for _ in range(int(round(sum(s.duration_s for s in segs) * sim.fs / sim.n)))]
    sim.flush()
    cat = lambda k: np.concatenate([f.channels[k] for f in frames]).astype(float)  # noqa: E731
    truth = dict(zip(sim.truth["windows"]["t_ns"], sim.truth["windows"]["disp_amplitude_m"]))
    return frames, CalSegment("s/a", sim.fs, 0.0, cat("voltage"), cat("current"), cat("displacement")), truth


@pytest.fixture(scope="module", params=VARIANTS)
def calibrated(request):
    code = request.param
    _, cal, _ = simulate(code, CAL, seed=1)
    frames, test, truth = simulate(code, TEST, seed=2)
    return code, cal, fit_acm([cal]), fit_plm([cal]), (frames, truth), test


def figures(model, seg: CalSegment) -> dict[str, float]:
    """The thesis' figures of ``model`` on the test drive: hysteresis over the triangle, drift
    over the hold (its first second left out), the per-window peak-to-peak error."""
    fs = seg.sample_rate_hz
    n1, n2 = int(MOTION_S * fs), int((MOTION_S + RAMP_S + 1.0) * fs)
    d, est = seg.disp_m, model.displacement(seg.v_v, seg.i_a, fs)
    return {"hysteresis": hysteresis_frac(d[:n1], est[:n1]), "drift": drift_frac(d[n2:], est[n2:], np.ptp(d)),
            "pp": pp_error_frac(d[:n1], est[:n1], fs)}


def test_the_acm_meets_the_thesis_figures_at_another_drive(calibrated):
    code, _, acm_fit, _, _, test = calibrated
    f = figures(ActuatorCurrentModel.from_params(acm_fit.params), test)
    print(code, "acm", {k: round(v, 4) for k, v in f.items()}, acm_fit.report)
    assert f["hysteresis"] < 0.02
    assert f["drift"] <= 0.01
    assert f["pp"] < 0.025                       # disp_pp_acm_m per 0.5 s window
    assert acm_fit.params["a_m_per_c"] == pytest.approx(16.0, rel=0.01)    # the bender's stroke per charge
    # the static part is the leakage: 21 GOhm, read from 30 s holds of 50 nA-noisy current
    assert 1.0 / acm_fit.params["g_s"] == pytest.approx(21e9, rel=0.3)
    assert acm_fit.report["held_out_disp_err_frac"] < 0.01


def test_the_power_loss_model_meets_them_too(calibrated):
    code, _, _, plm_fit, _, test = calibrated
    f = figures(PowerLossModel.from_params(plm_fit.params), test)
    print(code, "plm", {k: round(v, 4) for k, v in f.items()}, plm_fit.params)
    assert f["hysteresis"] < 0.02 and f["drift"] <= 0.01 and f["pp"] < 0.025
    assert plm_fit.params["r_ohm"] == pytest.approx(21e9, rel=0.3)


def test_the_chosen_motion_part_against_the_thesis_2x1_network(calibrated):
    """Each candidate motion part on the test drive. The chosen one (on the calibration's
    held-out tail) is at least as good per window as the thesis' one-unit form there, and
    every candidate keeps the hysteresis under 2 %."""
    code, cal, acm_fit, _, _, test = calibrated
    fit_part = [cal.split(0.25)[0]]
    base, _ = _base_model(fit_part)
    table = {name: figures(m, test) for name, m in acm_candidates(fit_part, base).items()}
    for name, f in table.items():
        print(code, f"{name:16s}", {k: round(v, 4) for k, v in f.items()})
    chosen = figures(ActuatorCurrentModel.from_params(acm_fit.params), test)
    assert chosen["pp"] <= table["thesis_2x1"]["pp"] + 1e-3
    assert all(f["hysteresis"] < 0.02 for f in table.values())


def test_the_stage_in_the_pipeline_gives_each_windows_peak_to_peak(calibrated):
    code, _, acm_fit, plm_fit, (frames, truth), _ = calibrated
    pipe = ActuatorPipeline("s", "a", Descriptor.merge({}), stage_names=["current_model"])
    calibrated = CurrentDisplacementStage(acm=ActuatorCurrentModel.from_params(acm_fit.params),
                                          plm=PowerLossModel.from_params(plm_fit.params))
    pipe.stages = [calibrated]
    outs = []
    for f in frames[:40]:                                   # the 0.3 Hz triangle, the ramp's first 13 s
        outs += pipe.on_bytes(encode(f))
        if len(outs) == 10:                                 # a restart from the checkpoint mid-way
            state = json.loads(json.dumps(pipe.to_dict()))
            pipe = ActuatorPipeline.from_dict(state)
            pipe.stages = [CurrentDisplacementStage(acm=calibrated.acm.model, plm=calibrated.plm.model)]
            pipe.stages[0].load(state["stages"]["current_model"])
    errs = []
    for o in outs:                                          # against the true stroke's (no sensor noise)
        errs.append(o.record["disp_pp_acm_m"] / truth[o.record["t0_ns"]] - 1)
        assert o.record["disp_acm_valid"] == 1.0
        assert o.record["disp_pp_plm_m"] == pytest.approx(o.record["disp_pp_acm_m"], rel=0.05)
    assert len(outs) >= 38 and np.median(np.abs(errs)) < 0.025


def test_no_calibration_gives_none_and_extrapolation_is_flagged():
    frames, _, _ = simulate("aaaa", TEST[:1], seed=3)
    pipe = ActuatorPipeline("s", "a", Descriptor.merge({}), stage_names=["current_model"])
    rec = [o.record for f in frames[:4] for o in pipe.on_bytes(encode(f))]
    assert rec and all(r["disp_pp_acm_m"] is None and r["disp_acm_valid"] is None for r in rec)
    narrow = ActuatorCurrentModel(16.0, 0.0, 0.0, 1e-4, v_range_v=(0.0, 20.0), i_range_a=(-1e-5, 1e-5))
    pipe = ActuatorPipeline("s", "a", Descriptor.merge({}), stage_names=["current_model"])
    pipe.stages = [CurrentDisplacementStage(acm=narrow)]
    rec = [o.record for f in frames[2:5] for o in pipe.on_bytes(encode(f))]    # 35..70 V
    assert len(rec) >= 2 and all(r["disp_acm_valid"] == 0.0 and r["disp_pp_acm_m"] > 0 for r in rec)


def test_bad_input_is_refused_with_a_clear_error():
    t = np.arange(1000) / 1000.0
    with pytest.raises(CalibrationError, match="no displacement channel"):
        fit_acm([CalSegment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t))])
    with pytest.raises(CalibrationError, match="not finite"):
        fit_plm([CalSegment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t), np.full(1000, np.nan))])
    with pytest.raises(CalibrationError, match="did not move"):
        fit_acm([CalSegment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t), np.zeros(1000))])
    with pytest.raises(ValueError, match="a_m_per_c: parameter is missing"):
        ActuatorCurrentModel.from_params({"g_s": 0.0})
    with pytest.raises(ValueError, match="r_ohm: must be a finite number"):
        PowerLossModel.from_params({"a_m_per_c": 16.0, "r_ohm": "21e9", "c1_per_a": 0.0, "i0_a": 0.0})
    with pytest.raises(ValueError, match="one length"):
        PowerLossModel(16.0, 21e9, 3.4e7).displacement(np.zeros(3), np.zeros(4), 1000.0)


@pytest.mark.parametrize("code", VARIANTS)
def test_a_stack_calibrated_at_100_hz_is_read_at_60_hz(code):
    """piezo1 (2.5 uF, 0.2 A): calibrated on a 100 Hz 200 V triangle, one 8 s hold (too
    short to read its 1 GOhm under 0.2 mA of noise: G = 0, only the offset) and a 120 Hz
    sine; read under a 60 Hz 150 V triangle, per 0.5 s window."""
    cal_drive = [Segment("triangle", 200, 100, 3.0), Segment("dc", 0, 0, 2.0, offset_v=0.0, offset_end_v=100.0),
                 Segment("dc", 0, 0, 8.0, offset_v=100.0), Segment("sine", 150, 120, 3.0, offset_v=170.0)]

    def run(segs, seed):
        sim = Simulator(ActuatorParams.preset("piezo1", **laws.forms_of(code)), Drive(segs), seed=seed)
        fr = [sim.next_frame() for _ in range(int(round(sum(s.duration_s for s in segs) / sim.frame_s)))]
        cat = lambda k: np.concatenate([f.channels[k] for f in fr]).astype(float)  # noqa: E731
        return CalSegment("s/a", sim.fs, 0.0, cat("voltage"), cat("current"), cat("displacement"))

    fit = fit_acm([run(cal_drive, 1)])
    assert fit.params["g_s"] == 0.0 and abs(fit.params["i0_a"]) < 2e-6
    assert fit.params["a_m_per_c"] == pytest.approx(0.03823, rel=0.01)
    test = run([Segment("triangle", 150, 60, 3.0)], 2)
    est = ActuatorCurrentModel.from_params(fit.params).displacement(test.v_v, test.i_a, test.sample_rate_hz)
    pp, hyst = pp_error_frac(test.disp_m, est, test.sample_rate_hz), hysteresis_frac(test.disp_m[:4000], est[:4000])
    print(code, "stack 60 Hz: pp %.4f hysteresis %.4f" % (pp, hyst), fit.report)
    assert pp < 0.02 and hyst < 0.02


def test_the_estimators_for_the_displacement_stage_continue_across_windows(calibrated):
    """``AcmEstimator(params, config).estimate(window, inputs)``: one window after another
    gives the same samples as the whole run, also after a restart from its state."""
    _, _, acm_fit, plm_fit, _, test = calibrated
    fs, n = test.sample_rate_hz, 1000
    for cls, fit in ((AcmEstimator, acm_fit), (PlmEstimator, plm_fit)):
        est = cls(fit.params, {"valid_margin_frac": 0.1})
        whole = est.model.displacement(test.v_v, test.i_a, fs)
        parts = []
        for k in range(0, 8 * n, n):
            win = types.SimpleNamespace(channels={"voltage": test.v_v[k:k + n], "current": test.i_a[k:k + n]},
                                        sample_rate_hz=fs, after_discontinuity=k == 0)
            d, sigma, valid = est.estimate(win, None)
            parts.append(d)
            assert sigma is None and valid is True
            if k == 3 * n:
                est2 = cls(fit.params)
                est2.load(json.loads(json.dumps(est.to_dict())))
                est = est2
        assert np.allclose(np.concatenate(parts), whole[:8 * n], rtol=0, atol=1e-12)
