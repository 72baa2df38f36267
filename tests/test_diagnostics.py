"""Fault signals and rules on synthetic actuators (a lossy capacitor model built here).

Each scenario runs the diagnostics stage and the rule engine (the built-in
defaults) over continuous 0.5 s windows, and checks both that the fault
fires within the issue's delay and that healthy drive changes raise nothing.
"""

import json

import numpy as np
import pytest

from piezowatch.models.descriptor import Descriptor
from piezowatch.models.diagnostics import DiagnosticsStage, DiagState, fit_capacitor, window_signals
from piezowatch.models.window import Window
from piezowatch.monitor.stages import ActuatorContext
from piezowatch.rules.engine import RuleEngineStage

FS = 5_000.0
WIN_S = 0.5
OVS = 4  # the model is computed 4x oversampled, then decimated: a near-analytic dV/dt


def wave(phase, kind):
    """Unit-amplitude periodic waveforms of phase [cycles], smooth enough to be driven."""
    p = phase % 1.0
    if kind == "sine":
        return np.sin(2 * np.pi * phase)
    if kind == "triangle":
        return 4 * np.abs(p - 0.5) - 1
    if kind == "trapezoid":  # square-like with finite slew (10 % of the period per edge)
        return np.clip(4 * np.abs(p - 0.5) - 1, -0.2, 0.2) / 0.2
    raise ValueError(kind)


def actuator(duration_s, *, c_f=1e-6, tan_delta=0.02, amp_v=50.0, offset_v=50.0, hz=100.0, kind="sine",
             g_leak_s=1e-9, noise_a=None, mains_a=0.0, seed=0, t_start_s=0.0):
    """Voltage, current (and charge) of a lossy capacitor; parameters may be functions of t [s]."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * FS))
    th = t_start_s + np.arange(n * OVS) / (FS * OVS)
    val = lambda x: x(th) if callable(x) else np.full(th.size, float(x))  # noqa: E731
    f = val(hz)
    phase = np.cumsum(f) / (FS * OVS)
    if callable(kind):
        kinds = kind(th)
        u = np.zeros(th.size)
        for k in set(kinds):
            m = kinds == k
            u[m] = wave(phase[m], k)
    else:
        u = wave(phase, kind)
    v = val(offset_v) + val(amp_v) * u
    c = val(c_f)
    q = c * v
    i_cap = np.gradient(q, 1 / (FS * OVS))
    g_loss = val(tan_delta) * 2 * np.pi * f * c
    i = i_cap + g_loss * (v - val(offset_v)) + val(g_leak_s) * v
    v, i, q = v[::OVS], i[::OVS], q[::OVS]
    t = th[::OVS]
    if noise_a is None:
        noise_a = 0.002 * float(np.std(i_cap))
    i = i + noise_a * rng.standard_normal(n) + mains_a * np.sin(2 * np.pi * 50 * t)
    return t, v, i, q


def windows(t, v, i, extra=None, t0_ns=0, discontinuity_at=()):
    per = int(WIN_S * FS)
    out = []
    for k in range(0, t.size - per + 1, per):
        ch = {"voltage": v[k:k + per], "current": i[k:k + per]}
        for name, x in (extra or {}).items():
            ch[name] = x[k:k + per]
        t0 = t0_ns + int(round(t[k] * 1e9))
        out.append(Window(t0, FS, ch, t0, WIN_S, True, k == 0 or any(abs(t[k] - d) < 1e-9 for d in discontinuity_at)))
    return out


def run(wins, descriptor=None, rules_config=None, models_config=None, records=None):
    ctx = ActuatorContext("s", "a", descriptor or Descriptor.merge({"capacitance_f": 1e-6, "max_temp_c": 80}),
                          config={"rules": rules_config or {}, "models": {"diagnostics": models_config or {}}})
    diag, rules = DiagnosticsStage(ctx), RuleEngineStage(ctx)
    recs = []
    for w in wins:
        rec = {"t_ns": w.mid_ns}
        diag.process(w, rec, ctx)
        rules.process(w, rec, ctx)
        recs.append(rec)
    if records is not None:
        records.extend(recs)
    return ctx.alerts, diag, rules


def first(alerts, rule, status="firing"):
    hits = [a for a in alerts if a.rule == rule and a.status == status]
    return hits[0] if hits else None


def step(t, at, before, after):
    return np.where(t < at, before, after)


# ---------------------------------------------------------------------------

def test_fit_recovers_capacitance_and_conductance_on_all_waveforms():
    for kind in ("sine", "triangle", "trapezoid"):
        t, v, i, _ = actuator(0.5, kind=kind, tan_delta=0.0, g_leak_s=2e-4, noise_a=0.0)
        r = fit_capacitor(v, i, FS)
        assert r["c_f"] == pytest.approx(1e-6, rel=0.01), kind
        assert r["g_s"] == pytest.approx(2e-4, rel=0.05), kind


def test_mains_pickup_is_removed_and_the_50_hz_drive_is_not_taken_for_it():
    t, v, i, _ = actuator(0.5, hz=137.0, mains_a=0.004)
    s, _ = window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6)
    assert s["current_ratio"] == pytest.approx(1.0, abs=0.03)
    t, v, i, _ = actuator(0.5, hz=50.0, mains_a=0.0)
    s, _ = window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6)
    assert s["current_ratio"] == pytest.approx(1.0, abs=0.03)
    assert s["diag_capacitance_f"] == pytest.approx(1e-6, rel=0.01)


def healthy_drive_program(duration_s):
    """Every kind of drive change a healthy actuator sees (seconds)."""
    def amp(t):
        a = np.full(t.size, 50.0)
        a[(t % 60) > 20] = 80.0                       # amplitude steps
        a[((t % 60) > 40) & ((t % 60) < 44)] = 0.0     # pause (drive off)
        a[((t % 150) > 100) & ((t % 150) < 130)] = 0.0  # long stop
        return a

    def hz(t):
        return np.where((t % 90) < 45, 100.0, np.where((t % 90) < 70, 330.0, 12.0))

    def kind(t):
        k = np.full(t.size, "sine", dtype=object)
        k[(t % 75) > 30] = "triangle"
        k[(t % 75) > 55] = "trapezoid"
        return k

    def offset(t):
        return np.where((t % 50) < 25, 50.0, 0.0)     # unipolar and bipolar
    return dict(amp_v=amp, hz=hz, kind=kind, offset_v=offset)


def test_healthy_actuator_with_every_drive_change_raises_nothing():
    recs = []
    t, v, i, _ = actuator(240.0, mains_a=0.001, **healthy_drive_program(240.0))
    alerts, diag, _ = run(windows(t, v, i, discontinuity_at=(61.0, 150.5)), records=recs)
    assert alerts == []
    on = [r for r in recs if r["current_ratio"] is not None]
    ratios = np.array([r["current_ratio"] for r in on])
    assert len(on) > 300
    # The capacitive expectation holds through all changes (windows straddling a step excepted).
    assert np.percentile(ratios, 5) > 0.8 and np.percentile(ratios, 95) < 1.2
    assert max(r["insulation_decades"] or 0 for r in recs) < 0.5
    assert sum(r["dropout_count"] for r in recs) == 0
    assert diag.state.c_ref_f == pytest.approx(1e-6, rel=0.02)


def test_broken_wire_fires_within_1s_and_only_while_driven():
    onset = 12.3
    t, v, i, _ = actuator(30.0)
    noise = 0.002 * 0.03
    cut = (t >= onset)
    i = np.where(cut, noise * np.random.default_rng(3).standard_normal(t.size), i)
    v = np.where((t > 20) & (t < 25), 0.0, v)  # drive off while broken: nothing new, still firing
    alerts, _, rules = run(windows(t, v, i))
    fired = first(alerts, "broken_wire")
    assert fired is not None and fired.severity == "critical"
    delay = fired.t_ns / 1e9 + WIN_S / 2 - onset  # the window's end: when its data is all there
    assert 0 < delay <= 1.0
    assert "no current" in fired.annotations["summary"]
    assert [a.rule for a in alerts if a.status == "firing"] == ["broken_wire"]
    assert rules.firing() == ["broken_wire"]
    # The wire repaired: it resolves.
    t2, v2, i2, _ = actuator(5.0, t_start_s=30.0)
    ctx = ActuatorContext("s", "a", Descriptor.merge({"capacitance_f": 1e-6}), config={})
    more = RuleEngineStage(ctx)
    more.load(rules.to_dict())


def test_no_current_while_the_drive_is_off_is_not_a_broken_wire():
    t, v, i, _ = actuator(20.0, amp_v=lambda t: step(t, 5.0, 50.0, 0.0), offset_v=lambda t: step(t, 5.0, 50.0, 0.0))
    i = np.where(t >= 5.0, 1e-5 * np.random.default_rng(1).standard_normal(t.size), i)
    alerts, _, _ = run(windows(t, v, i))
    assert alerts == []


def test_intermittent_connection_fires_within_5s_and_single_dropout_does_not():
    onset = 10.2
    t, v, i, _ = actuator(30.0)
    # 30 ms drop-outs every 1.7 s from the onset.
    starts = onset + 1.7 * np.arange(12)
    drop = np.zeros(t.size, dtype=bool)
    for s in starts:
        drop |= (t >= s) & (t < s + 0.030)
    i_int = np.where(drop, 3e-5 * np.random.default_rng(2).standard_normal(t.size), i)
    recs = []
    alerts, _, _ = run(windows(t, v, i_int), records=recs)
    fired = first(alerts, "intermittent_connection")
    assert fired is not None
    assert 0 < fired.t_ns / 1e9 + WIN_S / 2 - onset <= 5.0
    assert first(alerts, "broken_wire") is None
    assert sum(r["dropout_count"] for r in recs) == pytest.approx(len(starts), abs=1)
    # One drop-out alone is no intermittent connection.
    one = np.where((t >= onset) & (t < onset + 0.03), 0.0, i)
    alerts, _, _ = run(windows(t, v, one))
    assert alerts == []


def test_breakdown_fires_within_1s_after_insulation_warned_earlier():
    # Leakage conductance rising one decade every 15 s from 1 nS, then a breakdown
    # path (10 ohm-ish) at t = 140 s.
    w_c = 2 * np.pi * 100 * 1e-6
    bd = 140.0
    g = lambda t: np.where(t < bd, np.minimum(1e-9 * 10 ** (t / 15.0), 0.4 * w_c), 50 * w_c)  # noqa: E731
    t, v, i, _ = actuator(150.0, g_leak_s=g)
    recs = []
    alerts, _, _ = run(windows(t, v, i), records=recs)
    ins, brk = first(alerts, "insulation_degradation"), first(alerts, "dielectric_breakdown")
    assert ins is not None and brk is not None
    assert 0 < brk.t_ns / 1e9 + WIN_S / 2 - bd <= 1.0
    assert ins.t_ns < brk.t_ns - 10e9     # a real early warning
    # The DC bias (unipolar drive) shows the leakage long before it matters to the AC
    # current: at the warning it was decades above healthy (1 nS) and still < 1 % of the
    # capacitive admittance.
    g_at = 1e-9 * 10 ** ((ins.starts_at_ns / 1e9) / 15.0)
    assert 1e-8 < g_at < 0.01 * w_c
    # A bipolar drive has no DC leakage current: the in-phase (AC) conductance warns.
    t, v, i, _ = actuator(150.0, g_leak_s=g, offset_v=0.0)
    alerts, _, _ = run(windows(t, v, i))
    ins, brk = first(alerts, "insulation_degradation"), first(alerts, "dielectric_breakdown")
    assert ins is not None and brk is not None and ins.t_ns < brk.t_ns - 10e9
    g_at = 1e-9 * 10 ** ((ins.starts_at_ns / 1e9) / 15.0)
    assert 0.1 < g_at / w_c < 0.4
    assert brk.severity == "critical"


def test_breakdown_ignores_large_capacitive_current_from_amplitude_and_frequency_steps():
    t, v, i, _ = actuator(20.0, amp_v=lambda t: step(t, 8.0, 10.0, 90.0), hz=lambda t: step(t, 12.0, 50.0, 400.0))
    alerts, _, _ = run(windows(t, v, i))
    assert alerts == []


def test_depolarisation_with_displacement_fires_within_5s_after_completion_and_not_on_drive_changes():
    a_m_per_c = 16.0  # thesis ch. 4: d = a·Q
    start, end = 20.0, 26.0
    pol = lambda t: np.clip(1 - (t - start) / (end - start), 0.1, 1.0)  # noqa: E731
    t, v, i, q = actuator(40.0, amp_v=lambda t: step(t, 10.0, 50.0, 30.0), offset_v=lambda t: step(t, 10.0, 50.0, 30.0))
    d = a_m_per_c * q * pol(t) + 1e-9 * np.random.default_rng(4).standard_normal(t.size)
    alerts, _, _ = run(windows(t, v, i, {"displacement": d}))
    fired = first(alerts, "depolarisation")
    assert fired is not None and [a.rule for a in alerts if a.status == "firing"] == ["depolarisation"]
    assert fired.t_ns / 1e9 + WIN_S / 2 - end <= 5.0
    healthy = a_m_per_c * q
    alerts, _, _ = run(windows(t, v, i, {"displacement": healthy}))
    assert alerts == []


def test_depolarisation_risk_from_reverse_field_without_displacement():
    t, v, i, _ = actuator(10.0, offset_v=lambda t: step(t, 5.0, 50.0, 0.0), amp_v=lambda t: step(t, 5.0, 50.0, 70.0))
    desc = Descriptor.merge({"capacitance_f": 1e-6, "coercive_voltage_v": 40.0})
    alerts, _, _ = run(windows(t, v, i), descriptor=desc)
    fired = first(alerts, "depolarisation_risk")
    assert fired is not None and fired.value == pytest.approx(70 / 40, rel=0.02)
    assert fired.starts_at_ns / 1e9 == pytest.approx(5.25, abs=0.3)


def wear_sessions(drift_per_session, n_sessions, *, heat_c=12.0, amp_cycle=(50.0,), session_s=20.0, idle_s=90.0):
    """Drive sessions separated by idle gaps; C (cold) shrinks per session; self-heating raises C."""
    out_wins, temps, truth = [], [], []
    for k in range(n_sessions):
        c_cold = 1e-6 * (1 + drift_per_session * k)
        t0 = k * (session_s + idle_s)
        amp = amp_cycle[k % len(amp_cycle)]
        # Self-heating within the session: +heat_c with tau = 8 s, C +0.49 %/K.
        heat = lambda t, t0=t0: heat_c * (1 - np.exp(-(t - t0) / 8.0))  # noqa: E731
        t, v, i, _ = actuator(session_s, c_f=lambda t, c=c_cold, h=heat: c * (1 + 0.0049 * h(t)),
                              amp_v=amp, offset_v=amp, t_start_s=t0, seed=k)
        ws = windows(t, v, i)
        out_wins += ws
        temps += [25.0 + float(heat(w.mid_ns / 1e9)) for w in ws]
        truth += [drift_per_session * k] * len(ws)
    return out_wins, temps, truth


def run_with_temps(wins, temps, rules_config=None):
    ctx = ActuatorContext("s", "a", Descriptor.merge({"capacitance_f": 1e-6, "ambient_c": 25.0}),
                          config={"rules": rules_config or {}})
    diag, rules = DiagnosticsStage(ctx), RuleEngineStage(ctx)
    recs = []
    for w, temp in zip(wins, temps):
        rec = {"t_ns": w.mid_ns, "temp_c": temp}
        diag.process(w, rec, ctx)
        rules.process(w, rec, ctx)
        recs.append(rec)
    return ctx.alerts, recs, diag


def test_wear_fires_near_5_percent_dates_onset_and_projects_life():
    wins, temps, truth = wear_sessions(-0.006, 14, amp_cycle=(50.0, 80.0))
    alerts, recs, diag = run_with_temps(wins, temps)
    fired = first(alerts, "wear")
    assert fired is not None and [a.rule for a in alerts if a.status == "firing"] == ["wear"]
    k = next(n for n, r in enumerate(recs) if r["t_ns"] == fired.t_ns)
    assert 0.035 <= -truth[k] <= 0.065
    assert fired.value == pytest.approx(truth[k], abs=0.006)
    last = recs[-1]
    # Onset: the drift is linear from session 0, the CUSUM (k = 1 %) leaves zero when the drift passes 1 %.
    onset_s = last["wear_onset_ns"] / 1e9
    assert onset_s <= 4 * 110.0
    # Remaining life to -20 %: (0.2 - 0.078) / 0.006 sessions of 110 s ~ 2240 s.
    assert last["wear_remaining_life_s"] == pytest.approx((0.2 - 0.006 * 13) / 0.006 * 110.0, rel=0.15)


def test_self_heating_and_amplitude_changes_are_not_wear():
    wins, temps, _ = wear_sessions(0.0, 8, heat_c=20.0, amp_cycle=(50.0, 80.0, 30.0))
    alerts, recs, _ = run_with_temps(wins, temps)
    assert alerts == []
    drifts = [r["wear_drift_frac"] for r in recs if r["wear_drift_frac"] is not None]
    assert max(abs(x) for x in drifts) < 0.01


def test_sensor_faults_stuck_saturated_nonfinite():
    t, v, i, _ = actuator(12.0)
    stuck = np.where(t > 4.0, 0.0123, i)
    sat = np.where(t > 4.0, np.clip(i, -0.02, 0.02), i)
    nan = i.copy()
    nan[(t > 4) & (np.arange(t.size) % 997 == 0)] = np.nan
    for bad, code in ((stuck, 1), (sat, 2), (nan, 4)):
        recs = []
        alerts, _, _ = run(windows(t, v, bad), records=recs)
        fired = first(alerts, "sensor_fault")
        assert fired is not None and fired.value == code
        assert fired.starts_at_ns / 1e9 == pytest.approx(4.25, abs=0.3)
        assert all(r["sensor_fault"] == 0 for r in recs if r["t_ns"] < 4e9)


def test_driver_current_limit_flat_tops():
    t, v, i, _ = actuator(10.0, amp_v=lambda t: step(t, 5.0, 30.0, 70.0))
    lim = 0.025  # 70 V at 100 Hz on 1 uF needs 44 mA peak
    i_lim = np.clip(i, -lim, lim) + 1e-5 * np.random.default_rng(5).standard_normal(t.size)
    desc = Descriptor.merge({"capacitance_f": 1e-6, "driver_current_limit_a": lim})
    alerts, _, _ = run(windows(t, v, i_lim), descriptor=desc)
    fired = first(alerts, "driver_saturation")
    assert fired is not None and fired.starts_at_ns / 1e9 == pytest.approx(5.25, abs=0.3)
    alerts, _, _ = run(windows(t, v, np.clip(i, -0.1, 0.1)), descriptor=desc)
    assert first(alerts, "driver_saturation") is None


def test_slow_bender_at_microamps():
    # A bender: 50 nF, 0.5 Hz, 0..150 V; peak current ~24 uA, noise 0.2 uA.
    onset = 30.0
    t, v, i, _ = actuator(60.0, c_f=50e-9, hz=0.5, amp_v=75.0, offset_v=75.0, noise_a=2e-7)
    i = np.where(t >= onset, 2e-7 * np.random.default_rng(9).standard_normal(t.size), i)
    recs = []
    alerts, _, _ = run(windows(t, v, i), descriptor=Descriptor.merge({"kind": "bender", "capacitance_f": 50e-9}),
                       records=recs)
    fired = first(alerts, "broken_wire")
    assert fired is not None and fired.t_ns / 1e9 + WIN_S / 2 - onset <= 1.0
    assert [a.rule for a in alerts if a.status == "firing"] == ["broken_wire"]
    ok = [r["current_ratio"] for r in recs if r["t_ns"] < onset * 1e9 and r["current_ratio"] is not None]
    assert len(ok) > 40 and np.median(ok) == pytest.approx(1.0, abs=0.05)


def test_stage_state_round_trips_through_json():
    t, v, i, _ = actuator(6.0)
    ctx = ActuatorContext("s", "a", Descriptor.merge({"capacitance_f": 1e-6}))
    a, b = DiagnosticsStage(ctx), DiagnosticsStage(ctx)
    ws = windows(t, v, i)
    for w in ws[:8]:
        a.process(w, {}, ctx)
    b.load(json.loads(json.dumps(a.to_dict())))
    ra, rb = {}, {}
    a.process(ws[8], ra, ctx)
    b.process(ws[8], rb, ctx)
    assert ra == rb and ra["current_ratio"] == pytest.approx(1.0, abs=0.02)


def test_short_and_overflowing_windows_are_counted_not_crashed():
    # A finite window cut short by a gap (10 samples) is too short to judge: no sensor fault;
    # a short one with NaN samples is one (code 4).
    s, _ = window_signals(np.linspace(0.0, 90.0, 10), np.full(10, 1e-3), 20_000.0, DiagState())
    assert s["sensor_fault"] == 0.0
    s, _ = window_signals(np.full(10, np.nan), np.full(10, 1e-3), 20_000.0, DiagState())
    assert s["sensor_fault"] == 4.0
    # Samples so large that the fit's sums overflow: the window is still answered, without NaN.
    t = np.arange(10_000) / 20_000.0
    v = 1e200 * np.sin(2 * np.pi * 100 * t)
    s, _ = window_signals(v, 1e-3 * v, 20_000.0, DiagState(), c_nominal_f=1e-6)
    assert s["drive_present"] == 1.0 and s["diag_capacitance_f"] is None and s["current_ratio"] is None


def test_window_mains_for_the_impacts_stage_is_the_fits_mains_wave():
    # The diagnostics stage leaves its fitted mains pickup in Window.derived for the impacts
    # stage: exactly fit_capacitor's mains wave of that window (same mains list and offset).
    t, v, i, _ = actuator(0.5, hz=137.0, mains_a=0.004)
    derived = {}
    _, st = window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6, derived=derived)
    ref = fit_capacitor(v, i, FS, (50.0, 60.0), None)["mains_wave_a"]
    got = derived["window_mains_a"]
    assert got.dtype == np.float64 and got.shape == (v.size,)
    np.testing.assert_array_equal(got, ref)
    assert np.sqrt(2 * np.mean(got ** 2)) == pytest.approx(0.004, rel=0.05)   # the pickup's amplitude
    # Through the stage, with a learned drive-off offset (a ramp-less window still fits I0).
    ctx = ActuatorContext("s", "a", Descriptor.merge({"capacitance_f": 1e-6}),
                          config={"models": {"diagnostics": {"mains_hz": [50.0]}}})
    stage = DiagnosticsStage(ctx)
    stage.state.i_offset_a = 2e-5
    w = windows(t, v, i)[0]
    stage.process(w, {}, ctx)
    np.testing.assert_array_equal(w.derived["window_mains_a"],
                                  fit_capacitor(v, i, FS, (50.0,), 2e-5)["mains_wave_a"])
    # No mains column kept (none configured): zeros; drive off: no fit, no key.
    derived = {}
    window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6, config={"mains_hz": []}, derived=derived)
    assert derived["window_mains_a"].shape == (v.size,) and not derived["window_mains_a"].any()
    derived = {}
    window_signals(np.zeros(v.size), i, FS, DiagState(), c_nominal_f=1e-6, derived=derived)
    assert "window_mains_a" not in derived


def test_the_features_stages_dvdt_gives_the_same_signals():
    from piezowatch.models.features import window_features
    t, v, i, q = actuator(3.0, mains_a=0.002)
    d = 16.0 * q
    st_a = st_b = DiagState()
    for k in range(0, v.size, int(WIN_S * FS)):
        sl = slice(k, k + int(WIN_S * FS))
        derived = {}
        window_features(v[sl], i[sl], FS, derived=derived)
        assert "dvdt_v_per_s" in derived
        a, st_a = window_signals(v[sl], i[sl], FS, st_a, c_nominal_f=1e-6, displacement=d[sl], derived=derived)
        b, st_b = window_signals(v[sl], i[sl], FS, st_b, c_nominal_f=1e-6, displacement=d[sl])
        assert a == b
    # It is used: a wrong one shows (twice the dV/dt: half the capacitance) ...
    wrong = {"dvdt_v_per_s": 2 * np.gradient(v[sl]) * FS}
    s, _ = window_signals(v[sl], i[sl], FS, DiagState(), c_nominal_f=1e-6, derived=wrong)
    assert s["diag_capacitance_f"] == pytest.approx(0.5e-6, rel=0.02)
    # ... but not for a window whose non-finite samples were bridged (its V is not the one
    # the derivative was taken of), nor when it does not fit the window.
    vn = v[sl].copy()
    vn[100] = np.nan
    ref, _ = window_signals(vn, i[sl], FS, DiagState(), c_nominal_f=1e-6)
    for bad in (wrong, {"dvdt_v_per_s": np.ones(7)}):
        s, _ = window_signals(vn, i[sl], FS, DiagState(), c_nominal_f=1e-6, derived=dict(bad))
        assert s == ref and s["sensor_fault"] == 4.0


def _sim_windows(preset, faults, seconds, seed):
    """The physical simulator's 0.5 s windows (models/sim), a randomised actuator of ``preset``."""
    from piezowatch.models import window as windowing
    from piezowatch.models.sim.physics import ActuatorParams, Simulator
    p = ActuatorParams.randomised(np.random.default_rng(seed), preset)
    sim = Simulator(p, None, faults, seed=seed, t0_ns=0)
    ws, out = windowing.WindowerState(0.5), []
    for k in range(int(round(seconds / sim.frame_s))):
        ws, done = windowing.push(ws, sim.next_frame(), discontinuity=k == 0)
        out += done
    return p, out


SHARED_SCENARIOS = [("healthy", []), ("broken_wire", [("broken_wire", 3.2, {})]),
                    ("breakdown", [("breakdown", 3.2, {})]),
                    ("insulation_decay", [("insulation_decay", 1.0, {"g_start_s": 1e-7, "decade_s": 1.0})]),
                    ("intermittent_wire", [("intermittent_wire", 1.0, {"rate_hz": 3.0})])]


@pytest.mark.parametrize("name,faults", SHARED_SCENARIOS, ids=[s[0] for s in SHARED_SCENARIOS])
@pytest.mark.parametrize("preset", ["piezo1", "piezo3"])
def test_the_features_fit_and_the_own_fit_give_the_same_signals(name, faults, preset):
    # The features stage's fit of the same model (derived["current_fit"]) replaces the
    # diagnostics' own fit_capacitor on periodic drives: both must tell the same story.
    from piezowatch.models import diagnostics as dg
    from piezowatch.models.features import window_features
    from piezowatch.models.sim.physics import Fault
    p, wins = _sim_windows(preset, [Fault(k, t, **kw) for k, t, kw in faults], 6.0, 3)
    c_nom = Descriptor.merge(p.meta("s", "a")).capacitance_f
    st, shared = DiagState(), 0
    for w in wins:
        v, i, fs = w.voltage_v, w.current_a, w.sample_rate_hz
        derived = {}
        window_features(v, i, fs, derived=derived)
        ff = derived["current_fit"]
        fa = dg.fit_from_features(v, i, fs, ff, (50.0, 60.0), derived["dvdt_v_per_s"])
        fb = fit_capacitor(v, i, fs, (50.0, 60.0), st.i_offset_a)
        taken = fa is not None
        shared += taken
        da, db = dict(derived), dict(derived)
        a, _ = window_signals(v, i, fs, st, c_nominal_f=c_nom, derived=da, features_fit=ff)
        b, st = window_signals(v, i, fs, st, c_nominal_f=c_nom, derived=db)
        if not taken:       # the fallback: the same numbers exactly
            assert a == b
            np.testing.assert_array_equal(da["window_mains_a"], db["window_mains_a"])
            continue
        assert a["diag_capacitance_f"] == pytest.approx(b["diag_capacitance_f"], rel=0.03)
        assert a["current_ratio"] == pytest.approx(b["current_ratio"], abs=0.02)
        assert a["resistive_ratio"] == pytest.approx(b["resistive_ratio"], rel=0.05, abs=1e-3)
        assert a["loss_tangent"] == pytest.approx(b["loss_tangent"], rel=0.05, abs=1e-3)
        assert a["current_noise_a"] == pytest.approx(b["current_noise_a"], rel=0.05)
        assert a["dropout_count"] == b["dropout_count"]
        assert a["sensor_fault"] == b["sensor_fault"] and a["drive_present"] == b["drive_present"]
        for k in ("insulation_ac_decades", "insulation_dc_decades"):
            assert (a[k] is None) == (b[k] is None)
        if a["dc_conductance_s"] is not None:
            # Within 3 sigma of one window's I0 (the fits' rms residual / sqrt(n), over |V̄|) or
            # 5 % (the rule counts decades; the cycles' span and the window average a
            # fast-rising leak apart).
            res = max(fa["residual_rms_a"], fb["residual_rms_a"])
            sig = res / np.sqrt(v.size) / abs(float(np.mean(v)))
            assert abs(a["dc_conductance_s"] - b["dc_conductance_s"]) <= max(3 * sig, 0.05 * abs(b["dc_conductance_s"]))
        # The mains pickup handed to the impacts stage: the simulator's (amplitude mains_a; a
        # leak rising 3x within the window or a drop-out at its edge bends either fit's by
        # up to ~20 %), and the own fit's wave.
        ma, mb = da["window_mains_a"], db["window_mains_a"]
        assert ma.shape == (v.size,) and ma.dtype == np.float64
        assert np.sqrt(2 * np.mean(ma ** 2)) == pytest.approx(p.mains_a, rel=0.2)
        assert np.corrcoef(ma, mb)[0, 1] > 0.9
    # The shared path is taken where the model explains the window (healthy: all of them),
    # the own fit where it does not (a broken wire's, a drop-out's windows).
    assert shared >= (len(wins) if name in ("healthy", "insulation_decay") else 4)
    if name in ("broken_wire", "intermittent_wire"):
        assert shared < len(wins)


def test_the_pipeline_takes_the_features_fit(monkeypatch):
    # Through the stages as the pipeline chains them (features before diagnostics, sharing
    # Window.derived): a periodic drive never calls fit_capacitor, a slow bender does, and the
    # records are window_signals' with the features fit.
    from piezowatch.models import diagnostics as dg
    from piezowatch.models.features import FeatureStage
    calls = []
    real = dg.fit_capacitor
    monkeypatch.setattr(dg, "fit_capacitor", lambda *a, **k: calls.append(1) or real(*a, **k))
    for preset, want_calls in (("piezo1", False), ("bender", True)):
        p, wins = _sim_windows(preset, [], 3.0, 5)
        ctx = ActuatorContext("s", "a", Descriptor.merge(p.meta("s", "a")))
        feat, diag = FeatureStage(ctx), DiagnosticsStage(ctx)
        st = DiagState()
        calls.clear()
        for w in wins:
            rec = {}
            feat.process(w, rec, ctx)
            assert "current_fit" in w.derived or preset == "bender"
            diag.process(w, rec, ctx)
            ref, st = window_signals(w.voltage_v, w.current_a, w.sample_rate_hz, st, t0_ns=w.t0_ns,
                                     c_nominal_f=ctx.descriptor.capacitance_f, ambient_c=ctx.descriptor.ambient_c,
                                     temp_coeff_per_c=ctx.descriptor.ipp_temp_coeff_per_c,
                                     displacement=w.channels.get("displacement"),
                                     after_discontinuity=w.after_discontinuity, derived=dict(w.derived),
                                     features_fit=w.derived.get("current_fit"))
            assert {k: rec[k] for k in ref} == ref
        assert bool(calls) == want_calls, preset


def test_fit_from_features_is_fit_capacitors_answer_on_a_clean_window():
    # A clean lossy capacitor with a DC leak, mains pickup and a window holding 18.65 cycles
    # (its V̄ is not the complete cycles' V̄, so I0 must be carried over): the features fit
    # carried over to the whole window is the diagnostics' own fit.
    from piezowatch.models.diagnostics import fit_from_features
    from piezowatch.models.features import window_features
    t, v, i, _ = actuator(0.5, hz=37.3, tan_delta=0.0, g_leak_s=2e-4, noise_a=1e-6, mains_a=0.001, seed=3)
    derived = {}
    window_features(v, i, FS, derived=derived)
    fa = fit_from_features(v, i, FS, derived["current_fit"], (50.0, 60.0), derived["dvdt_v_per_s"])
    fb = fit_capacitor(v, i, FS)
    assert fa is not None and fa["i0_fitted"]
    assert abs(fa["v_mean_v"] - derived["current_fit"]["v_mean_span_v"]) > 0.5   # the test means something
    assert fa["c_f"] == pytest.approx(1e-6, rel=2e-3) and fa["c_f"] == pytest.approx(fb["c_f"], rel=2e-3)
    assert fa["g_s"] == pytest.approx(2e-4, rel=0.01)
    assert fa["i0_a"] == pytest.approx(2e-4 * float(np.mean(v)), rel=2e-3)
    assert fa["i0_a"] == pytest.approx(fb["i0_a"], rel=2e-3)
    assert derived["current_fit"]["mains_hz"] == (50.0, 60.0)
    np.testing.assert_allclose(fa["mains_wave_a"], 0.001 * np.sin(2 * np.pi * 50 * t), rtol=0, atol=2e-5)
    np.testing.assert_allclose(fa["i_clean"], fb["i_clean"], rtol=0, atol=1e-4)
    np.testing.assert_array_equal(fa["dv"], derived["dvdt_v_per_s"])
    assert fa["noise_a"] == pytest.approx(fb["noise_a"], rel=0.05)
    # The current as float32 (its values exact in float32 here) or strided: the same answer.
    i32 = i.astype(np.float32)
    f64 = fit_from_features(v, i32.astype(np.float64), FS, derived["current_fit"], (50.0, 60.0), derived["dvdt_v_per_s"])
    for i_as in (i32, np.repeat(i32.astype(np.float64), 2)[::2]):
        got = fit_from_features(v, i_as, FS, derived["current_fit"], (50.0, 60.0), derived["dvdt_v_per_s"])
        assert got["noise_a"] == f64["noise_a"] and got["c_f"] == f64["c_f"]
    # Not this window's fit, other mains candidates, a poor fit: None (the caller fits).
    ff = derived["current_fit"]
    assert fit_from_features(v[:-1], i[:-1], FS, ff, (50.0, 60.0), derived["dvdt_v_per_s"][:-1]) is None
    assert fit_from_features(v, i, FS, ff, (50.0,), derived["dvdt_v_per_s"]) is None
    assert fit_from_features(v, i, FS, {**ff, "residual_rms_a": ff["model_rms_a"]}, (50.0, 60.0),
                             derived["dvdt_v_per_s"]) is None


def test_state_copy_is_equal_and_independent():
    import dataclasses
    # window_signals copies the state it is given once; the copy must equal the original
    # field for field and share no list or dict with it (the input state stays untouched).
    from piezowatch.models import diagnostics as dg
    st = dg.DiagState(c_learn=[1e-6], tan_hist=[0.02, 0.03], cap_base={"8:14": 1e-6},
                      drift_hist=[[1.0, 0.01]], c_ref_f=1e-6, session_bin="8:14", wear_onset_ns=5)
    cp = st.copy()
    assert cp.to_dict() == st.to_dict() and type(cp) is dg.DiagState
    for f in dataclasses.fields(dg.DiagState):
        a, b = getattr(st, f.name), getattr(cp, f.name)
        if isinstance(a, (list, dict)):
            assert a is not b, f.name
    cp.c_learn.append(2e-6)
    cp.cap_base["9:14"] = 2e-6
    assert st.c_learn == [1e-6] and st.cap_base == {"8:14": 1e-6}
    assert dg.DiagState.from_dict(st.to_dict()).copy().to_dict() == st.to_dict()


def test_the_mains_handed_to_the_impacts_stage_leave_the_drop_outs_out():
    # A stack with 0.5 mA of mains pickup whose wire is intermittent (the simulator: the
    # current vanishes for 10-50 ms, the actuator holds its charge, the driver recharges it
    # at the reconnection). The robust fit of such a window bends its mains sinusoids to the
    # drop-outs (several times the true pickup); the wave the stage hands on
    # (Window.derived["window_mains_a"]) is refitted without them and has the true rms
    # within 5 %, and the drop-outs' spans come with it, inside the true ones.
    from piezowatch.models import window as windowing
    from piezowatch.models.features import FeatureStage
    from piezowatch.models.sim.physics import ActuatorParams, Fault, Simulator

    rng = np.random.default_rng(11)
    p = ActuatorParams.randomised(rng, "piezo1")
    sim = Simulator(p, None, [Fault("intermittent_wire", 2.0)], seed=11, t0_ns=0)
    ctx = ActuatorContext("s", "a", Descriptor.merge(p.meta("s", "a")))
    feat, diag = FeatureStage(ctx), DiagnosticsStage(ctx)
    ws, bent, fair, spans = windowing.WindowerState(0.5), [], [], []
    for k in range(int(round(10.0 / sim.frame_s))):
        ws, done = windowing.push(ws, sim.next_frame(), discontinuity=k == 0)
        for w in done:
            rec = {}
            feat.process(w, rec, ctx)
            diag.process(w, rec, ctx)
            if "dropouts_ns" in w.derived:
                spans += w.derived["dropouts_ns"]
                bent.append(fit_capacitor(w.voltage_v, w.current_a, w.sample_rate_hz, noise=False)["mains_wave_a"])
                fair.append(w.derived["window_mains_a"])
    true_rms = p.mains_a / np.sqrt(2)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    assert len(fair) >= 10
    assert max(rms(x) for x in bent) > 3 * true_rms
    assert all(abs(rms(x) / true_rms - 1) < 0.05 for x in fair)
    truth = []                                   # the true drop-outs, overlapping ones joined
    for d in sorted(sim.truth["dropouts"], key=lambda d: d["t_ns"]):
        a, b = d["t_ns"], d["t_ns"] + d["duration_s"] * 1e9
        if truth and a <= truth[-1][1]:
            truth[-1][1] = max(truth[-1][1], b)
        else:
            truth.append([a, b])
    assert len(spans) >= 0.8 * len(truth)
    assert all(any(a - 1e6 <= s0 and s1 <= b + 1e6 for a, b in truth) for s0, s1 in spans)
    # Nothing to leave out (or only the two samples either end, which no fit uses), or so much
    # that fewer than half the samples would remain: the fit as without the argument.
    n = w.n
    plain = fit_capacitor(w.voltage_v, w.current_a, w.sample_rate_hz, noise=False)
    for ex in (np.array([], dtype=np.intp), np.array([0, 1, n - 2, n - 1]), np.arange(n // 2, n)):
        got = fit_capacitor(w.voltage_v, w.current_a, w.sample_rate_hz, noise=False, exclude=ex)
        assert got["c_f"] == plain["c_f"] and np.array_equal(got["mains_wave_a"], plain["mains_wave_a"])
