"""Force from current, voltage and displacement (thesis ch. 5) and the impacts' force, on the
simulator with a load (models/sim/load.py).

The thesis calibrated a 10-unit network on one trajectory under static loads of 0, 34, 61
and 90 mN and judged it under 22, 47 and 77 mN: < 10 % of full scale (mean 2.8 mN). Here the
bender does the same on a 0.25 Hz trapezoid (ramps and holds), on the original laws and on
the other form of each; the stack (piezo1) under 0..90 N calibrates both the network and the
charge per newton d_eff, and its impacts' force_n is judged against the simulator's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezowatch.ingest.frame import encode
from piezowatch.models.calibration_data import Segment as CalSegment
from piezowatch.models.current_calibration import CalibrationError
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.force_model import ForceModel, fit_d_eff, fit_force_mlp
from piezowatch.models.sim import laws
from piezowatch.models.sim.load import Load, LoadedSimulator
from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment
from piezowatch.monitor.pipeline import ActuatorPipeline

T0 = 1_700_000_000_000_000_000
TRAJ = [Segment("trapezoid", 100, 0.25, 20.0, rise_frac=0.25)]
CAL_LOADS_N, TEST_LOADS_N = (0.0, 0.034, 0.061, 0.090), (0.022, 0.047, 0.077)   # the thesis' (sec. 5.1.1, 5.3)


def loaded(preset: str, code: str, load: Load, seconds: float, seed: int, drive: Drive, **kw):
    sim = LoadedSimulator(ActuatorParams.preset(preset, **laws.forms_of(code)), drive, load, seed=seed,
                          t0_ns=T0, **kw)
    frames = [sim.next_frame() for _ in range(int(round(seconds / sim.sim.frame_s)))]
    cat = lambda k: np.concatenate([f.channels[k] for f in frames]).astype(float)  # noqa: E731
    seg = CalSegment("s/a", sim.sim.fs, 0.0, cat("voltage"), cat("current"), cat("displacement"), cat("force"))
    return sim, frames, seg


def bender_run(code: str, load_n: float, seed: int, traj=TRAJ) -> CalSegment:
    return loaded("bender", code, Load(weights=((-1.0, load_n),)), 20.0, seed, Drive(traj))[2]


@pytest.mark.parametrize("code", ["aaaa", "bbbb"])
def test_the_force_network_is_within_a_tenth_of_full_scale_on_other_loads(code):
    fit = fit_force_mlp([bender_run(code, f, 10 + k) for k, f in enumerate(CAL_LOADS_N)])
    model = ForceModel.from_params(fit.params)
    assert model.full_scale_n == pytest.approx(0.090, rel=1e-3) and model.net.n_units == 10
    for load_n in TEST_LOADS_N:
        seg = bender_run(code, load_n, 99)
        err = np.abs(model.force(seg.v_v, seg.i_a, seg.disp_m) - seg.force_n)
        print(code, load_n, "mean |err| mN %.2f, p99 %.3f FS" % (err.mean() * 1e3, np.percentile(err, 99) / 0.09))
        assert np.percentile(err, 99) < 0.10 * model.full_scale_n        # the thesis: < 10 % of full scale
        assert err.mean() < 0.03 * model.full_scale_n                     # the thesis' mean: 2.8 mN of 90
    assert fit.report["held_out_p99_err_fs_frac"] < 0.10
    # another trajectory amplitude (80 V): the large-signal C moves with the amplitude (thesis 1.3),
    # a change the instantaneous (i, V, d) cannot see; measured 8.9 % (aaaa), 4.4 % (bbbb)
    seg = bender_run(code, 0.047, 98, [Segment("trapezoid", 80, 0.25, 20.0, rise_frac=0.25)])
    err = np.abs(model.force(seg.v_v, seg.i_a, seg.disp_m) - seg.force_n)
    assert np.percentile(err, 99) < 0.15 * model.full_scale_n


@pytest.fixture(scope="module")
def stack_calibration():
    """d_eff from 30 s of 1..100 N impacts under the 100 Hz 200 V triangle; the network from
    4 s at each of 0, 30, 60, 90 N."""
    drive = Drive.constant("triangle", 200.0, 100.0)
    _, _, imp = loaded("piezo1", "aaaa", Load(), 30.0, 1, drive, impact_rate_hz=1.5, impact_force_n=(1.0, 100.0))
    cal = [loaded("piezo1", "aaaa", Load(weights=((-1.0, f),)), 4.0, 10 + k, drive)[2]
           for k, f in enumerate((0.0, 30.0, 60.0, 90.0))]
    return fit_d_eff([imp]), fit_force_mlp(cal)


def impact_errors(frames, truth, noise_a, d_eff, force_model=None, restart_at=None) -> np.ndarray:
    """Relative force errors of the strong impacts (current peak >= 8 noise) found within 1 ms."""
    pipe = ActuatorPipeline("s", "a", Descriptor.merge({}), stage_names=["features", "impacts"])

    def calibrate(p):
        p.stages[1].d_eff_c_per_n, p.stages[1].force_model = d_eff, force_model

    calibrate(pipe)
    events = []
    for k, f in enumerate(frames):
        events += [e for o in pipe.on_bytes(encode(f)) for e in o.events]
        if k == restart_at:
            pipe = ActuatorPipeline.from_dict(json.loads(json.dumps(pipe.to_dict())))
            calibrate(pipe)
    events += [e for o in pipe.finish() for e in o.events]
    det = np.array([e["t_ns"] for e in events], dtype=np.int64)
    errs = []
    for t in truth["impacts"]:
        j = int(np.argmin(np.abs(det - t["t_ns"])))
        if t["peak_a"] >= 8 * noise_a and abs(det[j] - t["t_ns"]) <= 1_000_000:
            errs.append(events[j]["force_n"] / t["force_n"] - 1)
    return np.array(errs)


def test_impacts_force_from_the_calibrated_d_eff_and_from_the_network(stack_calibration):
    d_fit, f_fit = stack_calibration
    p = ActuatorParams.preset("piezo1")
    assert d_fit.params["d_eff_c_per_n"] == pytest.approx(p.d_eff_c_per_n, rel=0.03)
    assert d_fit.report["held_out_median_force_err_frac"] < 0.05
    sim, frames, _ = loaded("piezo1", "aaaa", Load(weights=((-1.0, 40.0),)), 20.0, 77,
                            Drive.constant("triangle", 200.0, 100.0), impact_rate_hz=1.5, impact_force_n=(1.0, 100.0))
    by_d_eff = impact_errors(frames, sim.truth, p.noise_a, d_fit.params["d_eff_c_per_n"])
    by_net = impact_errors(frames, sim.truth, p.noise_a, d_fit.params["d_eff_c_per_n"],
                           ForceModel.from_params(f_fit.params), restart_at=117)
    print("impacts", len(by_d_eff), "median |err| d_eff %.4f, network %.4f" % (np.median(np.abs(by_d_eff)),
                                                                             np.median(np.abs(by_net))))
    assert len(by_d_eff) >= 15 and len(by_net) == len(by_d_eff)
    assert np.median(np.abs(by_d_eff)) <= 0.05 and np.median(np.abs(by_net)) <= 0.05
    assert not np.array_equal(by_d_eff, by_net)              # the network's force, not the charge's


def test_the_load_moves_the_stroke_force_and_charge_as_the_physics_says():
    """A spring as stiff as the stack halves the stroke and carries half the blocked force; a
    weight put on moves a charge d_eff F through the driver."""
    p = ActuatorParams.preset("piezo1", noiseless=True)
    drive = Drive.constant("dc", 0.0, 0.0, offset_v=150.0)
    free = loaded("piezo1", "aaaa", Load(), 0.2, 1, drive)[2]
    _, _, sprung = loaded("piezo1", "aaaa", Load(stiffness_n_per_m=p.stiffness_n_per_m), 0.2, 1, drive)
    assert sprung.disp_m[-1] == pytest.approx(0.5 * free.disp_m[-1], rel=0.02)
    assert sprung.force_n[-1] == pytest.approx(0.5 * p.stiffness_n_per_m * free.disp_m[-1], rel=0.02)
    _, _, weighed = loaded("piezo1", "aaaa", Load(weights=((0.1, 50.0),), ramp_s=0.02), 0.2, 1, drive)
    charge = np.sum(weighed.i_a[1000:] - free.i_a[1000:]) / weighed.sample_rate_hz
    assert charge == pytest.approx(p.d_eff_c_per_n * 50.0, rel=0.02)
    assert free.disp_m[-1] - weighed.disp_m[-1] == pytest.approx(50.0 / p.stiffness_n_per_m, rel=0.02)


def test_bad_recordings_and_parameters_are_refused_clearly():
    t = np.arange(4000) / 1000.0
    bare = CalSegment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t), np.sin(t))
    with pytest.raises(CalibrationError, match="no force and displacement channels"):
        fit_force_mlp([bare])
    with pytest.raises(CalibrationError, match="force channel is constant"):
        fit_force_mlp([CalSegment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t), np.sin(t), np.zeros(4000))])
    with pytest.raises(CalibrationError, match="0 impacts found"):
        fit_d_eff([CalSegment("s/a", 1000.0, 0.0, 100 * np.sin(t), np.cos(t), None, np.zeros(4000))])
    with pytest.raises(CalibrationError, match="no force channel"):
        fit_d_eff([bare])
    with pytest.raises(ValueError, match="full_scale_n: must be a positive number"):
        ForceModel.from_params({"full_scale_n": -1.0})
    with pytest.raises(ValueError, match="net_w0: a network parameter is missing"):
        ForceModel.from_params({"full_scale_n": 1.0})
    with pytest.raises(ValueError, match="weights"):
        Load(weights=((2.0, 1.0), (1.0, 2.0)))
