"""Window and cycle features on synthetic capacitor signals built here with numpy.

The actuator is a capacitor C plus an in-phase loss conductance G; the current
is the charge moved per sample interval (as a real integrating ADC sees it),
then noise, 16-bit quantisation, 50 Hz mains pickup and isolated spikes.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezowatch.models.cycles import per_cycle_range, segment_cycles
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.features import FEATURE_KEYS, FeatureStage, _moving_mean, cycle_features, window_features
from piezowatch.models.window import Window
from piezowatch.monitor.stages import ActuatorContext

FS = 20_000.0


def wave(kind: str, t: np.ndarray, hz: float, vpp: float, offset: float | None = None) -> np.ndarray:
    ph = (hz * t) % 1.0
    if kind == "triangle":
        u = 0.5 - np.abs(2 * ph - 1)                    # -0.5..0.5, starts at the minimum
    elif kind == "sine":
        u = -0.5 * np.cos(2 * np.pi * ph)
    elif kind == "trapezoid":
        u = np.clip((0.5 - np.abs(2 * ph - 1)) / 0.2, -0.5, 0.5)
    else:
        raise ValueError(kind)
    return (vpp / 2 if offset is None else offset) + vpp * u


def actuator(kind="triangle", hz=100.0, vpp=200.0, c_f=2.5e-6, tan_delta=0.02, n=10_000, noise_v=0.0,
             noise_a=0.0, mains_a=0.0, spikes=0, bits=0, seed=0, offset=None):
    """Voltage and current of a lossy capacitor sampled at FS."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    v = wave(kind, t, hz, vpp, offset)
    edges = wave(kind, (np.arange(n + 1) - 0.5) / FS, hz, vpp, offset)
    g = tan_delta * 2 * np.pi * hz * c_f
    i = c_f * np.diff(edges) * FS + g * (v - v.mean())
    i = i + mains_a * np.sin(2 * np.pi * 50.0 * t + 0.3)
    v = v + noise_v * rng.standard_normal(n)
    i = i + noise_a * rng.standard_normal(n)
    if spikes:
        at = rng.choice(n, spikes, replace=False)
        i[at] += rng.choice([-1, 1], spikes) * 0.5      # 0.5 A spikes: several times Ipp
    if bits:
        qv, qi = 500.0 / 2 ** bits, 4.0 / 2 ** bits
        v, i = np.round(v / qv) * qv, np.round(i / qi) * qi
    return v, i


@pytest.mark.parametrize("kind,shape", [("triangle", 0.577), ("sine", 0.707), ("trapezoid", 0.94)])
@pytest.mark.parametrize("hz", [1.0 * 17, 100.0, 333.0, 700.0])
def test_clean_capacitor_features(kind, shape, hz):
    if kind == "trapezoid" and hz > 400:
        pytest.skip("edges of 10 % of a 700 Hz period are under 3 samples: not resolved at 20 kHz")
    c_f = 2.5e-6 if hz < 400 else 0.5e-6
    v, i = actuator(kind, hz, 200.0, c_f)
    f = window_features(v, i, FS)
    assert f["drive_on"] == 1.0 and f["drive_steady"] == 1.0
    assert f["drive_hz"] == pytest.approx(hz, rel=1e-4)
    assert f["n_cycles"] == pytest.approx(0.5 * hz, abs=1.5)
    # At 700 Hz a cycle is 28.6 samples: the sampled peaks of a triangle fall up to 2 % short.
    assert f["vpp_v"] == pytest.approx(200.0, rel=0.005 if hz < 400 else 0.025)
    assert f["capacitance_f"] == pytest.approx(c_f, rel=0.003)
    assert f["tan_delta"] == pytest.approx(0.02, rel=0.03)
    assert f["shape_factor"] == pytest.approx(shape, abs=0.015)
    if kind == "triangle":   # thesis ch. 6: Ipp = 4·C·Vpp·f, plus the loss current G·Vpp at the corners
        assert f["ipp_a"] == pytest.approx(4 * c_f * 200.0 * hz * (1 + np.pi / 2 * 0.02), rel=0.005)
    if kind == "sine":       # P = (π/4)·tan δ·f·C·Vpp² (thesis 1.5)
        assert f["loss_power_w"] == pytest.approx(np.pi / 4 * 0.02 * hz * c_f * 200.0 ** 2, rel=0.03)


def test_robust_to_noise_quantisation_mains_and_spikes():
    clean = window_features(*actuator("triangle", 120.0, 200.0), FS)
    v, i = actuator("triangle", 120.0, 200.0, noise_v=0.05, noise_a=2e-4, mains_a=5e-3, spikes=6, bits=16, seed=3)
    dirty = window_features(v, i, FS)
    # A naive peak-to-peak is thrown by a single spike: the robust one is not.
    assert np.ptp(i) > 1.0
    assert dirty["ipp_a"] == pytest.approx(clean["ipp_a"], rel=0.005)
    # 0.5 % of Ipp is 1 °C at 0.49 %/°C: C stays far inside that.
    assert dirty["capacitance_f"] == pytest.approx(clean["capacitance_f"], rel=0.001)
    assert dirty["drive_hz"] == pytest.approx(120.0, rel=1e-4)
    assert dirty["mains_a"] == pytest.approx(5e-3, rel=0.05)
    assert dirty["drive_steady"] == 1.0


def test_mains_at_a_drive_harmonic_is_not_fitted_but_ipp_holds():
    # 50 Hz drive: mains is inseparable from the drive; the fit must not blow up.
    v, i = actuator("sine", 50.0, 200.0, mains_a=1e-3)
    f = window_features(v, i, FS)
    assert f["mains_a"] < 1e-12
    assert f["drive_hz"] == pytest.approx(50.0, rel=1e-4)
    assert f["capacitance_f"] == pytest.approx(2.5e-6, rel=0.02)


def test_bipolar_and_unipolar_drive_give_the_same_features():
    uni = window_features(*actuator("sine", 150.0, 100.0), FS)
    bi = window_features(*actuator("sine", 150.0, 100.0, offset=0.0), FS)
    assert uni["capacitance_f"] == pytest.approx(bi["capacitance_f"], rel=1e-3)
    assert uni["vpp_v"] == pytest.approx(bi["vpp_v"], rel=1e-3)
    assert uni["v_mean_v"] == pytest.approx(50.0, abs=0.5) and bi["v_mean_v"] == pytest.approx(0.0, abs=0.5)


def test_no_drive_gives_none_features():
    for v in (np.zeros(10_000), np.full(10_000, 120.0)):
        f = window_features(v, np.zeros_like(v), FS)
        assert set(f) == set(FEATURE_KEYS)
        assert f["drive_on"] == 0.0 and f["ipp_a"] is None and f["capacitance_f"] is None
        assert f["v_mean_v"] == pytest.approx(v.mean())


def test_amplitude_step_inside_a_window_is_flagged_unsteady():
    v1, i1 = actuator("triangle", 100.0, 200.0, n=5000)
    v2, i2 = actuator("triangle", 100.0, 150.0, n=5000)
    f = window_features(np.concatenate([v1, v2]), np.concatenate([i1, i2]), FS)
    assert f["drive_on"] == 1.0 and f["drive_steady"] == 0.0


def test_segmentation_survives_noise_and_spikes_in_the_voltage():
    rng = np.random.default_rng(5)
    v, _ = actuator("sine", 100.0, 200.0)
    v = v + 2.0 * rng.standard_normal(v.size)      # 1 % noise
    v[rng.choice(v.size, 20, replace=False)] += 150.0
    seg = segment_cycles(v, FS)
    assert seg.n_cycles == 49                       # 50 crossings in 0.5 s, the first at t = 0 unseen
    assert seg.drive_hz == pytest.approx(100.0, rel=2e-4)
    assert np.all(np.abs(seg.periods_s - 0.01) < 2e-4)


def test_cycle_features_per_cycle():
    v, i = actuator("triangle", 200.0, 180.0, c_f=1e-6)
    c = cycle_features(v, i, FS)
    assert c["vpp_v"].size == 99
    assert np.allclose(c["period_s"], 0.005, atol=1e-4)
    assert np.allclose(c["ipp_a"], 4 * 1e-6 * 180 * 200 * (1 + np.pi / 2 * 0.02), rtol=0.005)
    assert per_cycle_range(np.arange(10.0), np.array([0, 5, 10])).tolist() == [4.0, 4.0]


def test_feature_stage_on_a_window():
    v, i = actuator("sine", 250.0, 200.0, c_f=0.5e-6)
    w = Window(t0_ns=0, sample_rate_hz=FS, channels={"voltage": v, "current": i}, grid_start_ns=0,
               window_s=0.5, complete=True, after_discontinuity=False)
    ctx = ActuatorContext("s", "a", Descriptor(), config={"models": {"features": {"mains_hz": [60.0]}}})
    stage = FeatureStage(ctx)
    assert stage.mains_hz == (60.0,)
    record: dict = {}
    stage.process(w, record, ctx)
    assert record["drive_hz"] == pytest.approx(250.0, rel=1e-4)
    assert record["capacitance_f"] == pytest.approx(0.5e-6, rel=0.003)
    stage.load(stage.to_dict())


def test_slow_drive_still_gets_the_capacitance_fit():
    # A bender at 1 Hz: half a cycle per 0.5 s window, 120 nF.
    v, i = actuator("sine", 1.0, 100.0, c_f=120e-9, noise_a=1e-8, noise_v=0.01, seed=2)
    f = window_features(v, i, FS)
    assert f["drive_on"] == 1.0 and f["drive_hz"] is None and f["ipp_a"] is None and f["drive_steady"] == 0.0
    assert f["capacitance_f"] == pytest.approx(120e-9, rel=0.01)
    assert f["vpp_v"] == pytest.approx(100.0, rel=0.02)
    # A triangle's half cycle is one straight ramp: C·dV/dt is then a constant current.
    v, i = actuator("triangle", 1.0, 100.0, c_f=120e-9, noise_a=1e-8, noise_v=0.01, seed=2)
    f = window_features(v, i, FS)
    assert f["capacitance_f"] == pytest.approx(120e-9, rel=0.01) and f["fit_residual_rel"] < 0.01


def _median3_reference(v):
    out = v.copy()
    out[1:-1] = np.median(np.stack([v[:-2], v[1:-1], v[2:]]), axis=0)
    return out


def test_segmentation_matches_the_filtered_signal_reference():
    # segment_cycles never stores the 3-sample median (it takes it sample by sample as it codes
    # each sample's level): its cycles must be those of the filtered signal, crossing by crossing.
    rng = np.random.default_rng(7)
    for kind, hz in (("sine", 100.0), ("triangle", 333.0), ("trapezoid", 17.0)):
        v, _ = actuator(kind, hz, 200.0)
        v = v + 3.0 * rng.standard_normal(v.size)
        v[rng.choice(v.size, 30, replace=False)] += rng.choice([-150.0, 150.0], 30)
        seg = segment_cycles(v, FS)
        vf = _median3_reference(v)
        sub = vf[::2]
        lo, hi = np.sort(sub)[int(0.005 * (sub.size - 1))], np.sort(sub)[int(0.995 * (sub.size - 1))]
        mid, h = (hi + lo) / 2, 0.1 * (hi - lo) / 2
        x = vf - mid
        state, edges = None, []
        for k in range(x.size):                     # the hysteresis as a plain state machine
            if x[k] > h:
                if state is False:
                    edges.append(k)
                state = True
            elif x[k] < -h:
                state = False
        j = [max(np.flatnonzero(x[:e] <= 0)) for e in edges]
        bounds = [b + 1 for b in j]
        keep = [0] + [n for n in range(1, len(bounds)) if bounds[n] - bounds[n - 1] > 1]
        assert seg.bounds.tolist() == [bounds[n] for n in keep]
        cross = [(jj + min(max(-x[jj] / (x[jj + 1] - x[jj]), 0.0), 1.0)) / FS for jj in j]
        assert np.allclose(seg.crossings_s, [cross[n] for n in keep], rtol=0, atol=1e-12)


def _moving_average(x, n):
    """Mean of each n samples, as long as x, the ends padded by the first and last mean."""
    if n <= 1:
        return x
    y = _moving_mean(np.ascontiguousarray(x, dtype=np.float64), n)
    pad = n - 1
    return np.concatenate((np.full(pad // 2, y[0]), y, np.full(pad - pad // 2, y[-1])))


def test_cycle_ipp_is_the_range_of_the_padded_moving_average():
    assert _moving_average(np.array([0.0, 3.0, 6.0, 9.0, 12.0]), 3).tolist() == [3.0, 3.0, 6.0, 9.0, 9.0]
    v, i = actuator("triangle", 150.0, 180.0, c_f=1e-6, noise_a=1e-3, seed=4)
    seg = segment_cycles(v, FS)
    c = cycle_features(v, i, FS, seg)
    n = max(1, int(round(FS / seg.drive_hz / 40)))
    assert n > 1
    assert np.array_equal(c["ipp_a"], per_cycle_range(_moving_average(i, n), seg.bounds))
    # A cycle boundary at the very start and end of the array (the padded samples).
    span = i[seg.bounds[0]:seg.bounds[-1]]
    sub = type(seg)(seg.bounds - seg.bounds[0], seg.crossings_s, seg.mid_v, seg.half_amp_v)
    c2 = cycle_features(v[seg.bounds[0]:seg.bounds[-1]], span, FS, sub)
    assert np.array_equal(c2["ipp_a"], per_cycle_range(_moving_average(span, n), sub.bounds))


def test_solve_normal_matches_numpy_and_falls_back():
    from piezowatch.models.features import solve_normal
    rng = np.random.default_rng(1)
    x = rng.standard_normal((500, 6)) * np.array([1e6, 1.0, 1e-3, 1.0, 1.0, 1.0])
    g, r = x.T @ x, x.T @ rng.standard_normal(500)
    s = np.sqrt(g.diagonal())
    want = np.linalg.solve(g / np.outer(s, s), r / s) / s
    assert np.allclose(solve_normal(g, r), want, rtol=1e-9)
    sing = np.ones((3, 3))                           # exactly singular: least squares
    assert np.allclose(solve_normal(sing, np.array([3.0, 3.0, 3.0])), [1.0, 1.0, 1.0])
    assert np.isnan(solve_normal(np.eye(2), np.array([np.nan, 1.0]))).all()   # no LAPACK on NaN


def test_fit_step99_is_the_half_two_sample_step_percentile():
    from piezowatch.models.features import fit_current_model
    v, i = actuator("sine", 120.0, 200.0, noise_v=0.05, seed=2)
    fit = fit_current_model(v, i, FS, 120.0)
    step = np.abs(v[3:-1] - v[1:-3])[::4] / 2
    assert fit["step99_v"] == pytest.approx(np.sort(step)[int(0.99 * (step.size - 1))], rel=1e-12)
