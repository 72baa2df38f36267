"""The second-order dynamics (the transfer-function thesis) on the simulator with a mechanical
resonance: identification from V -> I and V -> d, tracking, and the resonance_shift rule."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import freqresp

from calibration_support import T0_NS
from piezowatch.models.calibration_data import Segment as CalSegment
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.dynamics import fit_vd, fit_vi, transfer_function
from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator
from piezowatch.monitor.pipeline import ActuatorPipeline

FS = 20_000.0


def _pipeline(p: ActuatorParams, drive: Drive, seconds: float, stages=("features", "dynamics"), seed: int = 1,
              config: dict | None = None, t0_ns: int = T0_NS, pipe: ActuatorPipeline | None = None):
    sim = Simulator(p, drive, seed=seed, sample_rate_hz=FS, frame_samples=1000, t0_ns=t0_ns)
    pipe = pipe or ActuatorPipeline("s", "a", Descriptor.merge({"capacitance_f": 2.5e-6}),
                                    stage_names=list(stages), config=config or {})
    outs = []
    for _ in range(int(seconds * FS / 1000)):
        outs += pipe.on_frame(sim.next_frame())
    return pipe, outs


@pytest.mark.parametrize("f0, zeta, shape", [(1500.0, 0.3, "triangle"), (1500.0, 1.5, "triangle"),
                                             (2200.0, 0.1, "trapezoid")])
def test_resonance_identified_from_the_current_and_the_displacement(f0, zeta, shape):
    """Under-damped, the thesis' over-damped (zeta 1.5) and a sharp one: f0 from V -> I
    within 1 %, zeta within 7 %; from V -> d (the thesis' model) within 2 % and 4 %."""
    p = ActuatorParams.preset("piezo1", resonance_hz=f0, resonance_zeta=zeta)
    _, outs = _pipeline(p, Drive([Segment(shape, 200.0, 100.0)]), 10.5)
    r = outs[-1].record
    assert r["resonance_hz"] == pytest.approx(f0, rel=0.01)
    assert r["damping_ratio"] == pytest.approx(zeta, rel=0.07)
    assert r["resonance_sigma_hz"] < 0.03 * f0
    assert r["resonance_gain_f"] == pytest.approx(p.capacitance_f, rel=0.02)
    assert r["stroke_resonance_hz"] == pytest.approx(f0, rel=0.02)
    assert r["stroke_damping_ratio"] == pytest.approx(zeta, rel=0.04)
    assert r["stroke_gain_m_per_v"] == pytest.approx(p.d_eff_m_per_v, rel=0.03)


def test_a_sine_drive_identifies_nothing():
    """One frequency is one point of the admittance: no resonance is claimed from it."""
    p = ActuatorParams.preset("piezo1", resonance_hz=1500.0)
    _, outs = _pipeline(p, Drive.constant("sine", 200.0, 100.0), 10.5)
    assert outs[-1].record["resonance_hz"] is None and outs[-1].record["resonance_shift_z"] is None


def test_calibrated_transfer_function_matches_the_simulated_response():
    """calibrate's fit of V -> d as a scipy.signal transfer function: its gain at 1.2 kHz
    against the simulator's own H at that frequency."""
    f0, zeta = 1500.0, 0.3
    p = ActuatorParams.preset("piezo1", resonance_hz=f0, resonance_zeta=zeta)
    sim = Simulator(p, Drive.constant("triangle", 200.0, 100.0), seed=2, sample_rate_hz=FS, frame_samples=1000)
    fr = [sim.next_frame() for _ in range(300)]
    col = lambda k: np.concatenate([f.channels[k] for f in fr]).astype(float)  # noqa: E731
    seg = CalSegment("s/a", FS, 0.0, col("voltage"), col("current"), col("displacement"))
    vd, vi = fit_vd([seg], 0.25), fit_vi([seg], 0.25)
    assert vd.params["f0_hz"] == pytest.approx(f0, rel=0.02) and vi.params["f0_hz"] == pytest.approx(f0, rel=0.01)
    assert abs(vi.report["f0_change_frac"]) < 0.01
    tf = transfer_function({**vd.params, "kind": "vd"})
    w = 2 * np.pi * 1200.0
    _, h = freqresp(tf, [w])
    expect = p.d_eff_m_per_v / abs(1 - (1200.0 / f0) ** 2 + 2j * zeta * 1200.0 / f0)
    assert abs(h[0]) == pytest.approx(expect, rel=0.03)


def test_resonance_shift_fires_on_a_moved_resonance_and_not_on_a_changed_drive():
    """A baseline from the first sessions; a later session at f0 -4 % (a preload change)
    raises resonance_shift; the same actuator driven at another amplitude and frequency,
    resonance unchanged, raises nothing."""
    cfg = {"models": {"dynamics": {"block_s": 2.0, "learn": 4}}, "rules": {"resonance_shift": {"for": "3s"}}}
    stages = ("features", "state", "dynamics", "rules")
    base = ActuatorParams.preset("piezo1", resonance_hz=1500.0, resonance_zeta=0.3)
    pipe, outs = _pipeline(base, Drive.constant("triangle", 200.0, 100.0), 10.5, stages, config=cfg)
    assert outs[-1].record["resonance_shift_z"] is not None and outs[-1].record["resonance_shift_z"] < 2.0
    state = pipe.to_dict()
    healthy = ActuatorPipeline.from_dict(state, config=cfg)
    _, same = _pipeline(base, Drive.constant("triangle", 150.0, 80.0), 10.0, stages, seed=5,
                        t0_ns=T0_NS + 60_000_000_000, pipe=healthy)
    assert not [a for o in same for a in o.alerts if a.labels["alertname"] == "resonance_shift"]
    assert max(o.record["resonance_shift_z"] or 0.0 for o in same) < 4.0
    moved = ActuatorPipeline.from_dict(state, config=cfg)
    shifted = ActuatorParams.preset("piezo1", resonance_hz=1440.0, resonance_zeta=0.3)
    _, after = _pipeline(shifted, Drive.constant("triangle", 200.0, 100.0), 10.0, stages, seed=6,
                         t0_ns=T0_NS + 60_000_000_000, pipe=moved)
    fired = [a for o in after for a in o.alerts if a.labels["alertname"] == "resonance_shift" and a.status == "firing"]
    assert fired, max(o.record["resonance_shift_z"] or 0.0 for o in after)
    assert after[-1].record["resonance_hz"] == pytest.approx(1440.0, rel=0.01)
