"""The fault signals (models/insulation.py, models/stroke.py, models/faults.py,
models/sensor_checks.py) on synthetic actuators built here with numpy.

The actuator is a charge ``Q(V)`` (a capacitor, linear or not) plus an in-phase loss
conductance and a leakage; the current is the charge moved per sample interval, as an
integrating ADC sees it, then noise and mains pickup. The stages run in the real
pipeline (:class:`~piezowatch.monitor.pipeline.ActuatorPipeline`, 0.1 s frames, 0.5 s
windows) unless a test pins one function.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from piezowatch.ingest.frame import make_frame
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.features import window_features
from piezowatch.models.insulation import StepTest, dc_current
from piezowatch.models.state import PhysicalState
from piezowatch.models.stroke import StrokeGain
from piezowatch.models.faults import FaultsStage
from piezowatch.monitor.pipeline import ActuatorPipeline

FS = 20_000.0
STAGES = ["features", "state", "insulation", "stroke", "faults", "rules"]
KEYS = ("capacitance_expected_f", "current_ratio", "dropouts_10s", "sensor_fault", "driver_saturated",
        "reverse_field_ratio", "capacitance_step", "fault_active", "loss_tangent", "dc_conductance_s",
        "insulation_decades", "resistive_ratio", "resistive_step", "stroke_per_charge_ratio")


def shape(kind, phase):
    p = phase % 1.0
    tri = 0.5 - np.abs(2 * p - 1)
    if kind == "triangle":
        return tri
    if kind == "sine":
        return -0.5 * np.cos(2 * np.pi * p)
    if kind == "trapezoid":
        return np.clip(tri / 0.2, -0.5, 0.5)
    raise ValueError(kind)


def actuator(seconds, kind="triangle", hz=100.0, vpp=200.0, offset=None, c_f=2.5e-6, tan_delta=0.02, g_leak=1e-9,
             nonlinear=0.0, noise_a=2e-4, noise_v=0.02, mains_a=5e-4, seed=0):
    """Voltage and current of a lossy capacitor at FS. ``vpp``, ``hz``, ``g_leak`` may be
    functions of time [s]; ``nonlinear`` adds a charge ``nonlinear·C·V|V|/vpp`` (C grows with
    the field, as a soft PZT's does)."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * FS))

    def at(x, t):
        return x(t) if callable(x) else np.full(t.size, float(x))

    def volts(t):
        ph = np.cumsum(at(hz, t)) / FS if callable(hz) else hz * t
        a = at(vpp, t)
        return (0.5 * a if offset is None else offset) + a * shape(kind, ph)

    t, edges = np.arange(n) / FS, (np.arange(n + 1) - 0.5) / FS
    v, ve = volts(t), volts(edges)
    q = c_f * (ve + nonlinear * ve * np.abs(ve) / 200.0)
    vac = v - (0.5 * at(vpp, t) if offset is None else offset)
    i = np.diff(q) * FS + tan_delta * 2 * np.pi * at(hz, t) * c_f * vac + at(g_leak, t) * v
    i += mains_a * np.sin(2 * np.pi * 50.0 * t + 0.3) + noise_a * rng.standard_normal(n)
    return t, v + noise_v * rng.standard_normal(n), i


def run(t, v, i, descriptor=None, stages=STAGES, extra=None, pipe=None):
    """Records and alerts of the pipeline over the samples (0.1 s frames)."""
    pipe = pipe or ActuatorPipeline("s", "a", descriptor or Descriptor.merge({"capacitance_f": 2.5e-6, "max_temp_c": 80.0}),
                                    stage_names=stages)
    recs, alerts, step = [], [], int(0.1 * FS)
    for k in range(0, t.size - step + 1, step):
        ch = {"voltage": v[k:k + step], "current": i[k:k + step], **{n: x[k:k + step] for n, x in (extra or {}).items()}}
        for out in pipe.on_frame(make_frame(int(round(t[k] / 0.1)), int(round(t[k] * 1e9)), FS, **ch)):
            recs.append(out.record)
            alerts += out.alerts
    return recs, alerts, pipe


def fired(alerts):
    return sorted({a.rule for a in alerts if a.status == "firing"})


def values(recs, key, after_s=3.0):
    return np.array([r[key] for r in recs if r[key] is not None and r["t_ns"] > after_s * 1e9])


# --------------------------------------------------------------------------- current ratio

@pytest.mark.parametrize("kind,hz,vpp", [("triangle", 100.0, 200.0), ("sine", 330.0, 120.0),
                                         ("trapezoid", 60.0, 150.0), ("sine", 12.0, 80.0)])
def test_the_current_ratio_is_one_whatever_the_drive(kind, hz, vpp):
    t, v, i = actuator(8.0, kind, hz, vpp)
    recs, alerts, _ = run(t, v, i)
    ratio = values(recs, "current_ratio")
    assert len(ratio) >= 8 and np.all(np.abs(ratio - 1.0) < 0.02), ratio
    assert alerts == [] and all(r["fault_active"] == 0 for r in recs)


def test_no_current_is_a_ratio_of_zero_and_a_broken_wire_within_a_second():
    t, v, i = actuator(12.0)
    cut = t >= 7.3
    i = np.where(cut, 5e-4 * np.sin(2 * np.pi * 50.0 * t) + 2e-4 * np.random.default_rng(3).standard_normal(t.size), i)
    recs, alerts, _ = run(t, v, i)
    after = [r["current_ratio"] for r in recs if r["t0_ns"] >= 7.5e9]
    assert max(after) < 0.02                                   # pickup and noise are no current
    bw = next(a for a in alerts if a.rule == "broken_wire" and a.status == "firing")
    end = next(r["end_ns"] for r in recs if r["t_ns"] == bw.t_ns)
    assert 0 < end / 1e9 - 7.3 <= 1.0 and fired(alerts) == ["broken_wire"]
    assert "no current" in bw.annotations["summary"] and bw.severity == "critical"


def test_a_current_with_the_drive_off_is_no_broken_wire():
    t, v, i = actuator(10.0)
    off = t >= 4.0
    v = np.where(off, 0.02 * np.random.default_rng(1).standard_normal(t.size), v)
    i = np.where(off, 2e-4 * np.random.default_rng(2).standard_normal(t.size), i)
    recs, alerts, _ = run(t, v, i)
    assert alerts == [] and all(r["current_ratio"] is None for r in recs if r["t0_ns"] >= 4.5e9)


# --------------------------------------------------------------------------- insulation

def test_the_dc_leak_over_whole_cycles_whatever_c_of_v():
    # A soft PZT's charge grows with V|V| (C up 30 % over the drive): over whole cycles the
    # charge still comes back, and what the current moved beyond it is the leak.
    g = 2e-6
    for nonlinear in (0.0, 0.3):
        t, v, i = actuator(0.5, hz=37.3, g_leak=g, nonlinear=nonlinear, noise_a=1e-5, mains_a=0.0)
        f = window_features(v, i, FS)
        i_dc, sigma, vbar = dc_current(v, i, FS, f)
        assert i_dc / vbar == pytest.approx(g, rel=0.03), nonlinear
        # one window's standard error: the noise over √(samples of whole cycles)
        assert sigma == pytest.approx(1e-5 / np.sqrt(0.5 * FS), rel=0.4)


def test_insulation_decay_warns_by_the_dc_path_long_before_the_ac_current_sees_it():
    # The leak rises a decade every 5 s from 1 nS; unipolar drive: the DC path.
    t, v, i = actuator(45.0, g_leak=lambda t: np.minimum(1e-9 * 10 ** (t / 5.0), 1e-4))
    recs, alerts, _ = run(t, v, i)
    ins = next(a for a in alerts if a.rule == "insulation_degradation" and a.status == "firing")
    g_at = 1e-9 * 10 ** (ins.starts_at_ns / 1e9 / 5.0)
    # 1 decade above the floor of one window's DC reading: 3 sigma of 2e-4 A / sqrt(1e4), over V̄ = 100 V
    assert 3e-7 < g_at < 3e-6
    assert g_at / (2 * np.pi * 100.0 * 2.5e-6) < 0.002          # under 0.2 % of the capacitive admittance
    assert fired(alerts) == ["insulation_degradation"]
    late = recs[-1]
    assert late["dc_conductance_s"] == pytest.approx(1e-4, rel=0.05)
    assert late["insulation_dc_decades"] > late["insulation_ac_decades"] > 0.5


def test_bipolar_insulation_decay_warns_by_the_in_phase_path():
    w_c = 2 * np.pi * 100.0 * 2.5e-6
    t, v, i = actuator(40.0, kind="sine", offset=0.0, g_leak=lambda t: np.where(t < 10, 1e-9, 0.2 * w_c * np.minimum((t - 10) / 20, 1)))
    recs, alerts, _ = run(t, v, i)
    assert all(r["insulation_dc_decades"] is None for r in recs)       # no bias: no DC path
    late = [r for r in recs if r["t_ns"] > 33e9]
    # tan δ 0.02 plus 0.2 of leak: a decade up
    assert np.median([r["loss_tangent"] for r in late]) == pytest.approx(0.22, rel=0.03)
    assert np.median([r["insulation_ac_decades"] for r in late]) == pytest.approx(np.log10(0.22 / 0.02), abs=0.03)
    assert fired(alerts) == ["insulation_degradation"]
    assert sum(r["resistive_step"] for r in recs) == 0              # a rise over 20 s is no breakdown


def test_a_step_of_the_resistive_current_is_told_from_a_gradual_rise():
    test = StepTest({"step_frac": 0.1, "step_trend_ratio": 3.0})
    # C·rms(dV/dt)/rms(V) [S]: a path of this conductance carries the capacitive current
    # (a triangle 0..200 V at 100 Hz on 2.5 µF)
    c, per_g = 2.5e-6, 2.5e-6 * 2 * 100 * 200 / (200 / np.sqrt(3))

    def row(k, g):
        return [k * 0.5e9, g, c, per_g, 200.0, 100.0, 0.577]

    def steps(gs):
        hist, out = [], []
        for k, g in enumerate(gs):
            out.append(test(hist, row(k, g)))
            hist.append(row(k, g))
        return out

    base = 2e-5 * (1 + 0.001 * np.random.default_rng(0).standard_normal(40))
    # A path carrying 20 % of the capacitive current, from window 20 on (and half of it in
    # window 19, where it started): a step in windows 19 and 20, none before or after.
    g = base + np.r_[np.zeros(19), [0.1], 0.2 * np.ones(20)] * per_g
    assert [k for k, s in enumerate(steps(g)) if s] == [19, 20]
    # A leak rising a decade every 15 s, to 40 % of the capacitive current: never a step.
    ramp = base + 0.4 * per_g * 10 ** ((np.arange(40) * 0.5 - 20) / 15)
    assert not any(steps(ramp))
    # 8 % of the capacitive current is under the 10 % a step needs.
    assert not any(steps(base + np.r_[np.zeros(20), 0.08 * np.ones(20)] * per_g))
    # Across a drive change (amplitude 200 -> 100 V) nothing is compared.
    hist = [row(k, 2e-5) for k in range(4)]
    assert not test(hist, [4 * 0.5e9, 2e-5 + 0.5 * per_g, c, per_g, 100.0, 100.0, 0.577])
    assert test(hist, [4 * 0.5e9, 2e-5 + 0.5 * per_g, c, per_g, 200.0, 100.0, 0.577])


def test_an_intermittent_contact_counts_drop_outs_and_raises_nothing_else():
    t, v, i = actuator(25.0)
    rng = np.random.default_rng(5)
    starts = np.sort(rng.uniform(8.0, 24.0, 14))
    silent = np.zeros(t.size, bool)
    for s in starts:
        silent |= (t >= s) & (t < s + rng.uniform(0.01, 0.04))
    i = np.where(silent, 2e-4 * rng.standard_normal(t.size), i)
    recs, alerts, _ = run(t, v, i)
    assert fired(alerts) == ["intermittent_connection"]
    assert max(r["dropouts_10s"] for r in recs if r["t_ns"] < 8e9) == 0
    assert max(r["dropouts_10s"] for r in recs) == pytest.approx(np.sum(starts > starts.max() - 10), abs=1)
    assert max(r["insulation_decades"] or 0 for r in recs) < 0.3


# --------------------------------------------------------------------------- stroke

def test_stroke_per_charge_is_read_at_the_baseline_temperature():
    # a(T) = a0 (1 + κ dT)/(1 + α dT): stroke amplitude +κ per °C at constant V, C +α.
    kappa, alpha, a0 = 0.0032, 0.0049, 0.038
    v = np.linspace(0.0, 200.0, 400)
    gains = StrokeGain(kappa, alpha), StrokeGain(0.0, 0.0)
    ratios = {0: [], 1: []}
    for rise in np.r_[np.zeros(6), np.linspace(0, 40, 20)]:
        q = 2.5e-6 * (1 + alpha * rise) * v
        d = a0 * (1 + kappa * rise) / (1 + alpha * rise) * q
        for k, g in enumerate(gains):
            ratios[k].append(g.update(d, q, v, rise_c=float(rise))[1])
    assert np.allclose(ratios[0][6:], 1.0, atol=1e-9)
    assert ratios[1][-1] == pytest.approx((1 + kappa * 40) / (1 + alpha * 40), rel=1e-6)   # uncorrected: -6 %


def test_stroke_keys_are_there_without_displacement_and_a_collapse_is_a_depolarisation():
    t, v, i = actuator(16.0)
    q = np.cumsum(i) / FS
    pol = np.clip(1 - (t - 8.0) / 3.0, 0.1, 1.0)
    d = 0.038 * (q - q.min()) * pol + 2e-9 * np.random.default_rng(4).standard_normal(t.size)
    recs, alerts, _ = run(t, v, i, extra={"displacement": d})
    plain, _, _ = run(t, v, i)
    assert list(recs[0]) == list(plain[0])                       # the same keys for every actuator
    assert all(r["stroke_per_charge_ratio"] is None for r in plain)
    assert values(recs, "stroke_per_charge_m_per_c")[0] == pytest.approx(0.038, rel=0.02)
    dep = next(a for a in alerts if a.rule == "depolarisation" and a.status == "firing")
    assert dep.t_ns / 1e9 - 11.0 <= 5.0 and fired(alerts) == ["depolarisation"]
    assert recs[-1]["stroke_per_charge_ratio"] == pytest.approx(0.1, abs=0.02)


# --------------------------------------------------------------------------- capacitance step

def _state(**kw):
    base = {f.name: 0.0 for f in dataclasses.fields(PhysicalState)}
    base.update({k: None for k in ("temp_rise_thesis_c", "cap_innovation_z", "baseline_capacitance_f", "baseline_t_ns",
                                   "thermal_tau_s", "thermal_tau_sigma_s", "thermal_resistance_c_per_w",
                                   "thermal_resistance_sigma_c_per_w", "predicted_steady_temp_c", "time_to_max_temp_s",
                                   "linear_limit_c", "curie_margin_c", "max_temp_c")})
    return PhysicalState(**{**base, **kw})


def test_a_capacitance_step_holds_while_c_stays_down_and_the_current_is_normal():
    stage = FaultsStage(None)
    t = lambda k: int(40e9 + k * 5e8)  # noqa: E731
    seq = []
    for k, (u, step) in enumerate([(0.0, 0.0), (-0.004, -0.004), (-0.012, -0.012), (-0.03, -0.03), (-0.03, -0.03)]):
        seq.append(stage._step(t(k), _state(cap_nonthermal_frac=u, cap_step_frac=step), True, False))
    assert seq == [0.0, 0.0, 1.0, 1.0, 1.0]
    # 30 s later the state's step window has moved past it: C is still down, the step holds
    assert stage._step(t(70), _state(cap_nonthermal_frac=-0.03, cap_step_frac=0.0), True, False) == 1.0
    # while the current is not normal it says nothing (but is remembered) ...
    assert stage._step(t(71), _state(cap_nonthermal_frac=-0.03), False, False) == 0.0
    assert stage._step(t(72), _state(cap_nonthermal_frac=-0.03), True, False) == 1.0
    # ... until C comes back (re-poled): gone
    assert stage._step(t(73), _state(cap_nonthermal_frac=-0.004, cap_step_frac=0.026), True, False) == 0.0
    # with a displacement channel the stroke tells, never this
    other = FaultsStage(None)
    assert other._step(t(0), _state(cap_nonthermal_frac=-0.03, cap_step_frac=-0.03), True, True) == 0.0
    # a session's start (wear shows at a cold start) is no step: read from the start
    fresh = FaultsStage(None)
    fresh._step(t(0), _state(cap_nonthermal_frac=-0.012, cap_step_frac=-0.012, cold_start=1.0), True, False)
    assert fresh._step(t(1), _state(cap_nonthermal_frac=-0.013, cap_step_frac=-0.013), True, False) == 0.0


# --------------------------------------------------------------------------- sensor and driver

@pytest.mark.parametrize("fault,code", [("stuck", 1), ("rail", 2), ("nan", 4)])
def test_sensor_faults(fault, code):
    t, v, i = actuator(9.0, kind="sine")
    bad = t >= 4.0
    if fault == "stuck":
        i = np.where(bad, 0.0123, i)
    elif fault == "rail":
        i = np.where(bad, np.clip(i, -0.1, 0.1), i)               # 0.157 A peak clipped at 0.1 A
    else:
        i = np.where(bad & (np.arange(t.size) % 997 == 0), np.nan, i)
    recs, alerts, _ = run(t, v, i)
    sf = next(a for a in alerts if a.rule == "sensor_fault" and a.status == "firing")
    assert sf.value == code and sf.starts_at_ns / 1e9 == pytest.approx(4.25, abs=0.3)
    assert all(r["sensor_fault"] == 0 for r in recs if r["end_ns"] <= 4e9)


def test_a_flat_current_plateau_is_no_rail():
    # A triangle drive's current is a square wave: with little noise and a coarse ADC its
    # plateaus sit on one code, at the window's extremes, in long runs. It is no clipping:
    # the capacitor model says the current is there, not beyond.
    t, v, i = actuator(6.0, noise_a=1e-6, mains_a=0.0)
    q = 4.0 / 2 ** 12
    recs, alerts, _ = run(t, v, np.round(i / q) * q)
    assert all(r["sensor_fault"] == 0 for r in recs) and alerts == []


def test_driver_current_limit_and_reverse_field():
    t, v, i = actuator(10.0, kind="sine", vpp=lambda t: np.where(t < 5.0, 80.0, 160.0), offset=0.0)
    lim = 0.1                                     # 160 V at 100 Hz on 2.5 µF needs 0.126 A peak
    i_lim = np.clip(i, -lim, lim) + 1e-5 * np.random.default_rng(5).standard_normal(t.size)
    desc = Descriptor.merge({"capacitance_f": 2.5e-6, "driver_current_limit_a": lim, "coercive_voltage_v": 60.0})
    recs, alerts, _ = run(t, v, i_lim, descriptor=desc)
    sat = next(a for a in alerts if a.rule == "driver_saturation" and a.status == "firing")
    assert sat.starts_at_ns / 1e9 == pytest.approx(5.25, abs=0.3)
    risk = next(a for a in alerts if a.rule == "depolarisation_risk" and a.status == "firing")
    assert risk.value == pytest.approx(80.0 / 60.0, rel=0.02) and risk.starts_at_ns / 1e9 == pytest.approx(5.25, abs=0.3)
    assert all(r["reverse_field_ratio"] == pytest.approx(40 / 60, rel=0.02) for r in recs if r["end_ns"] <= 5e9)


# --------------------------------------------------------------------------- state and bad input

def test_a_restart_resumes_the_fault_signals_exactly():
    t, v, i = actuator(20.0, g_leak=lambda t: np.minimum(1e-9 * 10 ** (t / 4.0), 1e-4))
    rng = np.random.default_rng(7)
    for s in (9.0, 9.7, 10.4, 13.0):
        i = np.where((t >= s) & (t < s + 0.02), 2e-4 * rng.standard_normal(t.size), i)
    whole, _, _ = run(t, v, i)
    half = t < 10.0
    first, _, pipe = run(t[half], v[half], i[half])
    again = ActuatorPipeline.from_dict(json.loads(json.dumps(pipe.to_dict())))
    rest, _, _ = run(t[~half], v[~half], i[~half], pipe=again)
    both = first + rest
    assert len(both) == len(whole)
    for a, b in zip(both, whole):
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
    assert max(r["dropouts_10s"] for r in whole) >= 3 and max(r["insulation_decades"] or 0 for r in whole) > 1


def test_short_and_non_finite_windows_are_answered():
    pipe = ActuatorPipeline("s", "a", Descriptor.merge({"capacitance_f": 2.5e-6}), stage_names=STAGES)
    outs = pipe.on_frame(make_frame(0, 0, FS, voltage=np.linspace(0.0, 90.0, 10), current=np.full(10, 1e-3)))
    outs += pipe.on_frame(make_frame(1, int(0.6e9), FS, voltage=np.full(10, np.nan), current=np.full(10, 1e-3)))
    outs += pipe.finish()
    assert [o.record["sensor_fault"] for o in outs] == [0.0, 4.0]
    assert all(o.record["current_ratio"] is None for o in outs)
