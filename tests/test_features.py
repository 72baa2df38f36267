"""Window features and the current fit on synthetic capacitor signals built here with numpy.

The actuator is a capacitor C plus an in-phase loss conductance G; the current
is the charge moved per sample interval (as a real integrating ADC sees it),
then noise, 16-bit quantisation, 50 Hz mains pickup and isolated spikes.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezowatch.models.current_fit import fit_current
from piezowatch.models.cycles import find_cycles, median3
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.features import FeatureStage, WindowFeatures, window_features
from piezowatch.models.window import Window
from piezowatch.monitor.stages import ActuatorContext, Products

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
    assert f.drive_on == 1.0 and f.drive_steady == 1.0 and f.drive_present == 1.0
    assert f.drive_hz == pytest.approx(hz, rel=1e-4)
    assert f.n_cycles == pytest.approx(0.5 * hz, abs=1.5)
    # At 700 Hz a cycle is 28.6 samples: the sampled peaks of a triangle fall up to 2 % short.
    assert f.vpp_v == pytest.approx(200.0, rel=0.005 if hz < 400 else 0.025)
    # The charge per sample interval, as an integrating ADC sees it, against the central
    # difference of V: a sine reads (ω·dt)²/24 low (0.2 % at 700 Hz), a piecewise-linear drive exactly.
    assert f.capacitance_f == pytest.approx(c_f, rel=0.003)
    assert f.capacitance_sigma_f < 1e-3 * c_f
    assert f.tan_delta == pytest.approx(0.02, rel=0.03)
    assert f.shape_factor == pytest.approx(shape, abs=0.015)
    if kind == "triangle":   # thesis ch. 6: Ipp = 4·C·Vpp·f, plus the loss current G·Vpp at the corners
        assert f.ipp_a == pytest.approx(4 * c_f * 200.0 * hz * (1 + np.pi / 2 * 0.02), rel=0.005)
    if kind == "sine":       # P = (π/4)·tan δ·f·C·Vpp² (thesis 1.5)
        assert f.loss_power_w == pytest.approx(np.pi / 4 * 0.02 * hz * c_f * 200.0 ** 2, rel=0.03)
        assert f.v_amp_v == pytest.approx(200.0, rel=1e-3)   # 2√2·rms of a sine is its Vpp


def test_robust_to_noise_quantisation_mains_and_spikes():
    clean = window_features(*actuator("triangle", 120.0, 200.0), FS)
    v, i = actuator("triangle", 120.0, 200.0, noise_v=0.05, noise_a=2e-4, mains_a=5e-3, spikes=6, bits=16, seed=3)
    dirty = window_features(v, i, FS)
    # A naive peak-to-peak is thrown by a single spike: the robust one is not.
    assert np.ptp(i) > 1.0
    assert dirty.ipp_a == pytest.approx(clean.ipp_a, rel=0.005)
    # 0.5 % of Ipp is 1 °C at 0.49 %/°C: C stays far inside that.
    assert dirty.capacitance_f == pytest.approx(clean.capacitance_f, rel=0.001)
    assert dirty.drive_hz == pytest.approx(120.0, rel=1e-4)
    assert dirty.mains_a == pytest.approx(5e-3, rel=0.05)
    assert dirty.drive_steady == 1.0
    assert dirty.current_noise_a == pytest.approx(2e-4, rel=0.15)


def test_mains_at_a_drive_harmonic_is_not_fitted_but_ipp_holds():
    # 50 Hz drive: mains is inseparable from the drive; the fit must not blow up.
    v, i = actuator("sine", 50.0, 200.0, mains_a=1e-3)
    f = window_features(v, i, FS)
    assert f.mains_a < 1e-12
    assert f.drive_hz == pytest.approx(50.0, rel=1e-4)
    assert f.capacitance_f == pytest.approx(2.5e-6, rel=0.02)


def test_bipolar_and_unipolar_drive_give_the_same_features():
    uni = window_features(*actuator("sine", 150.0, 100.0), FS)
    bi = window_features(*actuator("sine", 150.0, 100.0, offset=0.0), FS)
    assert uni.capacitance_f == pytest.approx(bi.capacitance_f, rel=1e-3)
    assert uni.vpp_v == pytest.approx(bi.vpp_v, rel=1e-3)
    assert uni.v_mean_v == pytest.approx(50.0, abs=0.5) and bi.v_mean_v == pytest.approx(0.0, abs=0.5)


def test_no_drive_gives_none_features():
    for v in (np.zeros(10_000), np.full(10_000, 120.0)):
        f = window_features(v, np.zeros_like(v), FS)
        assert set(f.record()) == set(WindowFeatures.record_keys())
        assert f.drive_on == 0.0 and f.drive_present == 0.0 and f.ipp_a is None and f.capacitance_f is None
        assert f.v_mean_v == pytest.approx(v.mean())


def test_amplitude_step_inside_a_window_is_flagged_unsteady():
    v1, i1 = actuator("triangle", 100.0, 200.0, n=5000)
    v2, i2 = actuator("triangle", 100.0, 150.0, n=5000)
    f = window_features(np.concatenate([v1, v2]), np.concatenate([i1, i2]), FS)
    assert f.drive_on == 1.0 and f.drive_steady == 0.0


def test_cycles_survive_noise_and_spikes_in_the_voltage():
    rng = np.random.default_rng(5)
    v, _ = actuator("sine", 100.0, 200.0)
    v = v + 2.0 * rng.standard_normal(v.size)      # 1 % noise
    v[rng.choice(v.size, 20, replace=False)] += 150.0
    c = find_cycles(v, FS)
    assert c.n_cycles == 49                         # 50 crossings in 0.5 s, the first at t = 0 unseen
    assert c.drive_hz == pytest.approx(100.0, rel=2e-4)
    assert np.all(np.abs(np.diff(c.crossing_t) / FS - 0.01) < 2e-4)
    assert median3(np.array([1.0, 50.0, 2.0, 3.0])).tolist() == [1.0, 2.0, 3.0, 3.0]


def test_feature_stage_on_a_window():
    v, i = actuator("sine", 250.0, 200.0, c_f=0.5e-6, mains_a=2e-3)
    w = Window(t0_ns=0, sample_rate_hz=FS, channels={"voltage": v, "current": i}, grid_start_ns=0,
               window_s=0.5, complete=True, after_discontinuity=False)
    ctx = ActuatorContext("s", "a", Descriptor(), config={"models": {"features": {"mains_hz": [60.0]}}})
    stage = FeatureStage(ctx)
    f = stage.process(w, Products({}), ctx)
    assert f.drive_hz == pytest.approx(250.0, rel=1e-4)
    assert f.capacitance_f == pytest.approx(0.5e-6, rel=0.003)
    assert f.mains_a < 1e-4                         # 50 Hz pickup, only 60 Hz fitted: configured
    stage.load(stage.to_dict())


def test_slow_bender_capacitance_is_not_diluted_by_the_voltage_noise():
    """A bender at 1 Hz sampled at 2 kS/s: half a cycle per 0.5 s window, 120 nF. The slope's
    noise (V noise through the derivative) would read C low by var(noise)/var(slope), 8 % here
    (the intercept takes the mean slope of the half cycle); corrected, C is unbiased."""
    fs, rng, cs = 2000.0, np.random.default_rng(3), []
    t = np.arange(1000) / fs
    for k in range(16):
        ph = k * 0.5
        v_true = 50 - 50 * np.cos(2 * np.pi * (t + ph))
        edges = 50 - 50 * np.cos(2 * np.pi * ((np.arange(1001) - 0.5) / fs + ph))
        i = 120e-9 * np.diff(edges) * fs + 5e-8 * rng.standard_normal(t.size)
        f = window_features(v_true + 0.02 * rng.standard_normal(t.size), i, fs)
        cs.append(f.capacitance_f)
    assert np.mean(cs) == pytest.approx(120e-9, rel=0.01)
    assert np.std(cs) / np.mean(cs) < 0.03


def test_drop_outs_are_left_out_of_the_fit_and_counted():
    v, i = actuator("triangle", 150.0, 200.0, noise_a=2e-4, noise_v=0.05, seed=4)
    spans = [(1000, 1300), (4000, 4150), (7000, 7500)]      # 15, 7.5, 25 ms: 9.5 % of the window
    for a, b in spans:
        i[a:b] = 2e-4 * np.random.default_rng(a).standard_normal(b - a)
    f = window_features(v, i, FS)
    assert f.dropout_count == 3 and f.dropout_s == pytest.approx(0.0475, abs=0.001)
    assert f.capacitance_f == pytest.approx(2.5e-6, rel=0.001)     # a fit over them read 10 % low
    m = f.fit
    found = [(int(a), int(b)) for a, b in zip(m.dropout_starts, m.dropout_ends)]
    assert len(found) == 3 and all(abs(a - a0) <= 2 and abs(b - b0) <= 2 for (a, b), (a0, b0) in zip(found, spans))


def test_a_dc_drive_or_a_flat_window_has_no_capacitance():
    v = np.full(10_000, 100.0) + 0.05 * np.random.default_rng(1).standard_normal(10_000)
    f = window_features(v, np.zeros(10_000), FS)
    assert f.capacitance_f is None and f.drive_on == 0.0


def test_short_and_degenerate_windows_are_answered():
    for n in (0, 1, 5, 17):
        v, i = actuator("sine", 100.0, 200.0, n=max(n, 1))
        f = window_features(v[:n], i[:n], FS)
        assert f.capacitance_f is None or np.isfinite(f.capacitance_f)
    m = fit_current(np.zeros(100), np.zeros(100), FS)
    assert m.c_f is None or abs(m.c_f) < 1e-12
