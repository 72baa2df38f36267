"""The simulator's bias current, dielectric absorption and mechanical resonance (models/sim/paths.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator


def _run(p: ActuatorParams, drive: Drive, seconds: float, fs: float, frame_n: int = 500):
    sim = Simulator(p, drive, seed=2, sample_rate_hz=fs, frame_samples=frame_n)
    fr = [sim.next_frame() for _ in range(int(round(seconds * fs / frame_n)))]
    return {k: np.concatenate([f.channels[k] for f in fr]).astype(np.float64) for k in fr[0].channels}


def test_bias_current_is_an_offset_of_the_measured_current():
    p = ActuatorParams.preset("bender", i_bias_a=3e-9, noise_a=2e-9, i_full_scale_a=1e-4)
    ch = _run(p, Drive([Segment("dc", 0.0, 0.0, math.inf, offset_v=0.0)]), 50.0, 200.0, 100)
    assert np.mean(ch["current"]) == pytest.approx(3e-9, abs=4 * 2e-9 / math.sqrt(ch["current"].size))


def test_absorbed_charge_lags_the_voltage_and_moves_nothing():
    """After a step to 80 V the charge goes on flowing: frac*C*80 V more, with tau, beyond
    the capacitor's C*80 V and the leakage; the displacement stays where the step put it."""
    p = ActuatorParams.preset("bender", noiseless=True, absorption_frac=0.03, absorption_tau_s=20.0)
    ch = _run(p, Drive.steps([80.0], 200.0, ramp_v_per_s=80.0), 101.0, 200.0, 100)
    fs, c = 200.0, p.capacitance_small_f
    t = np.arange(ch["current"].size) / fs
    q = np.cumsum(ch["current"]) / fs - np.cumsum(ch["voltage"] / p.r_leak_25_ohm) / fs
    absorbed = q - c * ch["voltage"]
    for after_tau in (1.0, 4.0):
        k = int((1.0 + after_tau * 20.0) * fs)       # the ramp ends at 1 s
        expect = 0.03 * c * 80.0 * (1.0 - math.exp(-after_tau))
        assert absorbed[k] == pytest.approx(expect, rel=0.03)
    hold = t > 2.0
    assert np.ptp(ch["displacement"][hold]) < 1e-4 * np.max(ch["displacement"])


def test_resonance_peaks_the_displacement_and_shapes_the_current():
    """A sine at f0 moves the actuator 1/(2 zeta) times its quasi-static stroke; at f0/10
    nearly 1; the current at f0 is no longer C dV/dt (the motional branch)."""
    f0, zeta = 400.0, 0.15

    def amplitudes(f_hz: float, res: float) -> tuple[float, float]:
        p = ActuatorParams.preset("piezo1", noiseless=True, resonance_hz=res, resonance_zeta=zeta)
        ch = _run(p, Drive.constant("sine", 100.0, f_hz), 0.5, 20_000.0, 1000)
        tail = slice(ch["current"].size // 2, None)
        return float(np.ptp(ch["displacement"][tail])), float(np.ptp(ch["current"][tail]))

    d0, i0 = amplitudes(f0, 0.0)
    d1, i1 = amplitudes(f0, f0)
    assert d1 / d0 == pytest.approx(1.0 / (2.0 * zeta), rel=0.03)
    assert abs(i1 / i0 - 1.0) > 0.1
    slow0, _ = amplitudes(f0 / 10.0, 0.0)
    slow1, _ = amplitudes(f0 / 10.0, f0)
    assert slow1 / slow0 == pytest.approx(1.0 / (1.0 - 0.01), rel=0.01)   # |H| at f0/10, 1/(1-(f/f0)^2)


def test_state_round_trip_keeps_absorption_and_resonance():
    p = ActuatorParams.preset("piezo1", absorption_frac=0.02, absorption_tau_s=5.0, resonance_hz=800.0)
    a = Simulator(p, seed=5)
    for _ in range(3):
        a.next_frame()
    b = Simulator(p, seed=5)
    b.state = a.state.to_dict()
    fa, fb = a.next_frame(), b.next_frame()
    np.testing.assert_array_equal(fa.channels["current"], fb.channels["current"])
    np.testing.assert_array_equal(fa.channels["displacement"], fb.channels["displacement"])
