"""Online first-order thermal model: identification, predictions, state, and against the simulator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from piezowatch.models import thermal
from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator
from test_temperature import _stages, feed, make_pipeline, paired, truth_rise  # noqa: F401  (fixture)


def trajectory(tau_s, rth, powers, dt_s=0.5, noise_c=0.0, seed=0):
    """Exact first-order response to a piecewise-constant power (one value per window) plus noise."""
    rng = np.random.default_rng(seed)
    rise, out = 0.0, []
    for p in powers:
        rise = rth * p + (rise - rth * p) * math.exp(-dt_s / tau_s)
        out.append(rise + noise_c * rng.standard_normal())
    return np.array(out)


def identify(rises, powers, dt_s=0.5, st=None):
    st = st or thermal.ThermalState()
    for k, (r, p) in enumerate(zip(rises, powers)):
        st = thermal.observe(st, t_s=(k + 1) * dt_s, rise_c=float(r), power_w=float(p), dt_s=dt_s)
    return st


def test_identifies_tau_and_rth_from_a_noisy_heat_up():
    powers = np.full(2400, 0.3)                      # 20 min at 0.3 W
    rises = trajectory(300.0, 100.0, powers, noise_c=0.05, seed=1)
    st = identify(rises, powers)
    assert st.tau_s == pytest.approx(300.0, rel=0.05)
    assert st.rth_c_per_w == pytest.approx(100.0, rel=0.05)
    assert thermal.steady_rise(st, 0.3) == pytest.approx(30.0, rel=0.03)


def test_identifies_through_power_steps_and_predicts_the_new_steady_state():
    powers = np.concatenate([np.full(600, 0.4), np.full(600, 0.2), np.full(600, 0.5)])
    rises = trajectory(120.0, 80.0, powers, noise_c=0.02, seed=2)
    st = identify(rises, powers)
    assert st.tau_s == pytest.approx(120.0, rel=0.05)
    assert thermal.steady_rise(st, 0.5) == pytest.approx(40.0, rel=0.03)


def test_not_identified_without_enough_trajectory():
    st = identify(np.zeros(30), np.full(30, 0.3))   # 15 s: one block
    assert st.tau_s is None and st.rth_c_per_w is None
    assert thermal.steady_rise(st, 0.3) is None
    assert thermal.time_to_temp(st, 10.0, 0.3, 50.0) is None
    # Cooling still works on the fallback time constant.
    assert thermal.predict_rise(st, 20.0, 0.0, 600.0) == pytest.approx(20.0 * math.exp(-1.0))
    assert thermal.predict_rise(st, 20.0, 0.0, 100.0, fallback_tau_s=100.0) == pytest.approx(20.0 * math.exp(-1.0))
    # With power and no R_th the rise is held, not invented.
    assert thermal.predict_rise(st, 20.0, 0.5, 100.0) == 20.0


def test_time_to_temp_first_order():
    st = thermal.ThermalState(tau_s=200.0, rth_c_per_w=100.0)
    # steady 50 °C; from 10 °C to 40 °C: 200·ln(40/10)
    assert thermal.time_to_temp(st, 10.0, 0.5, 40.0) == pytest.approx(200.0 * math.log(4.0))
    assert thermal.time_to_temp(st, 45.0, 0.5, 40.0) == 0.0
    assert thermal.time_to_temp(st, 10.0, 0.3, 40.0) is None          # steady 30 °C stays below
    assert thermal.predict_rise(st, 10.0, 0.5, 200.0) == pytest.approx(50.0 - 40.0 * math.exp(-1.0))


def test_state_round_trips_and_resumes_identically():
    powers = np.full(1200, 0.3)
    rises = trajectory(200.0, 100.0, powers, noise_c=0.03, seed=3)
    whole = identify(rises, powers)
    half = identify(rises[:600], powers[:600])
    half = thermal.ThermalState.from_dict(json.loads(json.dumps(half.to_dict())))
    for k in range(600, 1200):
        half = thermal.observe(half, t_s=(k + 1) * 0.5, rise_c=float(rises[k]), power_w=0.3, dt_s=0.5)
    assert half.to_dict() == whole.to_dict()


def test_on_the_simulator_tau_rth_and_steady_state():
    """Through the pipeline: τ and the steady state identified from the estimated trajectory."""
    p = ActuatorParams.randomised(np.random.default_rng(7), "piezo1", thermal_tau_s=30.0)
    sim = Simulator(p, Drive([Segment("triangle", 200, 180, 60.0), Segment("sine", 200, 150, 60.0)]), seed=7,
                    sample_rate_hz=10_000.0)
    pipe = make_pipeline(p, {"temperature": {"thermal_block_s": 4.0}})
    recs = feed(pipe, sim, 120.0)
    last = recs[-1]
    assert last["thermal_tau_s"] == pytest.approx(p.thermal_tau_s, rel=0.1)
    assert last["thermal_resistance_c_per_w"] == pytest.approx(p.r_th_k_per_w, rel=0.1)
    # After 2 τ on the sine drive the truth is near its steady state: the prediction agrees.
    tr, est, _ = paired(recs, truth_rise(sim))
    ss_true = tr[-1] + (tr[-1] - tr[-20]) / (1 - math.exp(-10.0 / p.thermal_tau_s)) * math.exp(-10.0 / p.thermal_tau_s)
    assert last["predicted_steady_temp_c"] - 25.0 == pytest.approx(ss_true, rel=0.05)
    # Loss power: sine (π/4)·tan δ·f·C·Vpp² at the identified C.
    assert last["loss_power_w"] == pytest.approx(math.pi / 4 * p.tan_delta * 150 * last["capacitance_f"] * 200 ** 2,
                                                 rel=0.03)
