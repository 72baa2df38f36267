"""The compiled kernels of the features stage against the numpy rules they replaced.

Each reference below is the numpy code the kernel replaced, kept here only as the
definition the kernel must reproduce: exactly (segmentation, ranges, order statistics)
or to rounding (sums taken in another order).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezowatch.models.cycles import _segment, per_cycle_range, ranges_padded, select_extreme, select_kth
from test_features import FS, actuator

# --- numpy references -------------------------------------------------------------------

_OFFS = np.arange(4)


def _med3(a, b, c):
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def _majority(x):
    a, b, c = x[:-2], x[1:-1], x[2:]
    return (a & b) | (c & (a | b))


def segment_reference(v, fs, hysteresis_frac=0.1, min_vpp_v=1.0):
    """The segmentation (bounds, crossings, mid, half) in numpy, from an intermediate rewrite
    before the kernel: the reference the kernel is pinned to."""
    n = v.size
    vp = np.empty(n + 2)
    vp[1:-1] = v
    vp[0], vp[-1] = v[0], v[-1]
    st = max(1, n // 4096)
    sub = _med3(vp[0:n:st], vp[1:n + 1:st], vp[2:n + 2:st])
    k_lo, k_hi = int(0.005 * (sub.size - 1)), int(0.995 * (sub.size - 1))
    part = np.partition(sub, [k_lo, k_hi])
    lo, hi = float(part[k_lo]), float(part[k_hi])
    empty = np.zeros(0, dtype=np.int64), np.zeros(0)
    if hi - lo < min_vpp_v:
        return (*empty, (hi + lo) / 2, (hi - lo) / 2)
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    h = hysteresis_frac * half
    high = _majority(vp > mid + h)
    low = _majority(vp < mid - h)
    ev = np.empty(n, dtype=bool)
    np.greater(high[1:], high[:-1], out=ev[1:])
    ev[0] = False
    ev[:-1] |= low[:-1] > low[1:]
    at = np.flatnonzero(ev)
    up = high[at]
    edges = at[1:][up[1:] > up[:-1]]
    if edges.size < 2:
        return (*empty, mid, half)
    neg = _majority(vp <= mid)
    r = np.flatnonzero(neg[:-1] > neg[1:])
    j = r[np.searchsorted(r, edges) - 1]
    w = vp[j[:, None] + _OFFS]
    x01 = _med3(w[:, :2], w[:, 1:3], w[:, 2:]) - mid
    x0, x1 = x01[:, 0], x01[:, 1]
    frac = np.minimum(np.maximum(-x0 / (x1 - x0), 0.0), 1.0)
    cross = (j + frac) / fs
    bounds = j + 1
    keep = np.empty(bounds.size, dtype=bool)
    keep[0] = True
    np.greater(bounds[1:] - bounds[:-1], 1, out=keep[1:])
    return bounds[keep].astype(np.int64), cross[keep], mid, half


def ranges_reference(y, pad, bounds):
    """Per-cycle peak-to-peak of y padded by pad end copies, by numpy's reduceat."""
    if bounds.size < 2:
        return np.zeros(0)
    lo = min(max(int(bounds[0]) - pad, 0), y.size - 1)
    hi = min(max(int(bounds[-1]) - 1 - pad, 0), y.size - 1) + 1
    seg = y[lo:hi]
    starts = np.clip(bounds[:-1] - pad, 0, y.size - 1) - lo
    return np.maximum.reduceat(seg, starts) - np.minimum.reduceat(seg, starts)


# --- inputs -----------------------------------------------------------------------------

def _voltages():
    rng = np.random.default_rng(11)
    out = []
    for kind in ("sine", "triangle", "trapezoid"):
        for hz in (1.0, 17.0, 100.0, 333.0, 700.0, 3000.0):
            v, _ = actuator(kind, hz, 200.0, noise_v=0.3, seed=int(hz))
            out.append(v)
            q, _ = actuator(kind, hz, 200.0, bits=8, seed=1)                 # coarsely quantised
            out.append(q)
            s = v + 3.0 * rng.standard_normal(v.size)
            s[rng.choice(v.size, 30, replace=False)] += rng.choice([-150.0, 150.0], 30)
            out.append(s)
    one, _ = actuator("sine", 100.0, 200.0, n=260)                          # a single cycle or so
    out += [one, np.full(100, 3.0), np.arange(8.0), np.array([0, 10, 0, 10, 0, 10, 0, 10.0]),
            np.sin(np.arange(9.0)), 50 * rng.standard_normal(10_000), np.round(3 * np.sin(0.05 * np.arange(5000))),
            np.tile([0.0, 0.0, 5.0, 5.0], 50), 1e6 + np.sin(0.1 * np.arange(3000))]
    return out


@pytest.mark.parametrize("k", range(len(_voltages())))
def test_segmentation_kernel_is_the_numpy_rule(k):
    v = _voltages()[k]
    for hyst in (0.0, 0.1, 0.4):
        b, c, mid, half = segment_reference(v, FS, hyst)
        got = _segment(v, FS, hyst, 1.0)
        assert got.bounds.dtype == np.int64 and got.bounds.tolist() == b.tolist()
        assert np.array_equal(got.crossings_s, c)               # the same arithmetic: exact
        assert (got.mid_v, got.half_amp_v) == (mid, half)


def test_ranges_kernel_is_the_reduceat_rule():
    rng = np.random.default_rng(3)
    for size in (1, 2, 5, 40, 1000):
        y = rng.standard_normal(size)
        for pad in (0, 1, 3, 7):
            for _ in range(20):
                nb = int(rng.integers(0, 8))
                bounds = np.sort(rng.choice(np.arange(size + pad * 2 + 1), min(nb, size + 1), replace=False))
                bounds = bounds.astype(np.int64)
                assert np.array_equal(ranges_padded(y, bounds, pad), ranges_reference(y, pad, bounds))
    y = np.full(50, 2.0)                                          # constant: zero ranges
    assert not ranges_padded(y, np.array([0, 10, 50]), 2).any()
    assert per_cycle_range(np.arange(10.0), np.array([3, 5, 10])).tolist() == [1.0, 4.0]


def test_select_kth_is_the_partition_value():
    rng = np.random.default_rng(5)
    for n in range(1, 70):
        for trial in range(6):
            x = rng.integers(0, 3, n).astype(float) if trial % 2 else rng.standard_normal(n)
            if trial == 4:
                x = np.sort(x)
            for k in range(n):
                assert select_kth(x.copy(), k) == np.partition(x, k)[k]
    # Larger arrays as the kernels select from: ordered, periodic, quantised, constant, one
    # outlier; the ranks they ask for.
    t = np.arange(5000)
    for x in (np.sort(rng.standard_normal(3000)), np.sin(0.0314 * t), np.round(3 * np.sin(0.05 * t)),
              np.full(1000, 2.0), np.r_[np.zeros(999), 1.0], rng.standard_normal(513), np.abs(np.diff(np.round(np.sin(0.01 * t) * 50)))):
        for k in sorted({0, 1, 24, x.size // 2, int(0.99 * (x.size - 1)), x.size - 25, x.size - 1}):
            assert select_kth(x.copy(), k) == np.partition(x, k)[k]
        for k in (0, 1, 2, 24, 41):                 # the heap of the few extreme values
            assert select_extreme(x, k, False) == np.partition(x, k)[k]
            assert select_extreme(x, k, True) == np.partition(x, x.size - 1 - k)[x.size - 1 - k]
    for n in range(1, 12):
        x = rng.integers(0, 3, n).astype(float)
        for k in range(n):
            assert select_extreme(x, k, False) == np.sort(x)[k]
            assert select_extreme(x, k, True) == np.sort(x)[::-1][k]


# --- the capacitor fit --------------------------------------------------------------------

from piezowatch.models import features as fe  # noqa: E402


def _smooth3_reference(x):
    if x.size < 3:                                        # ends only (convolve pads to 3)
        return x.copy()
    y = np.convolve(x, np.array([1 / 6, 2 / 3, 1 / 6]), mode="same")
    y[0], y[-1] = x[0], x[-1]
    return y


def fit_reference(v, i, fs, drive_hz, mains_hz=(50.0, 60.0), offset=True):
    """The fit's rule in numpy: rows over samples 2..n-3, spikes (far from the 3-sample median
    of i) and corners (large |d²V|) left out with 2 neighbours either side when more than 4
    rows per unknown remain, least squares over the kept rows (normal equations, Jacobi
    scaled)."""
    n = v.size
    m = n - 4
    mains = tuple(fe._mains_terms(drive_hz, mains_hz, n / fs, fs))
    vs, is3 = _smooth3_reference(v), _smooth3_reference(i)
    v_mean = vs.sum() / n
    t = np.arange(n) / fs
    cols = [(v[3:-1] - v[1:-3]) * (0.5 * fs), vs[2:-2] - v_mean, np.full(m, 1.0 if offset else 0.0)]
    for f in mains:
        cols += [np.sin(2 * np.pi * f * t)[2:-2], np.cos(2 * np.pi * f * t)[2:-2]]
    x, y = np.stack(cols, 1), is3[2:-2]
    ic = i[2:-2]
    dev = np.abs(ic - np.median(np.stack([i[1:-3], ic, i[3:-1]]), axis=0))
    sub = dev[::4]
    thr = max(8 * 1.4826 * np.partition(sub, sub.size // 2)[sub.size // 2], 0.05 * ic.std()) + 1e-18
    d2 = np.abs(v[3:-1] - 2 * v[2:-2] + v[1:-3])
    step = np.abs(cols[0][::4]) * (1.0 / fs)
    step99 = np.partition(step, int(0.99 * (step.size - 1)))[int(0.99 * (step.size - 1))]
    s2 = d2[::4]
    noise2 = 1.4826 * np.partition(s2, s2.size // 2)[s2.size // 2]
    bad = (dev > thr) | (d2 > max(0.5 * step99, 8 * noise2, 1e-12))
    grown = np.convolve(bad, np.ones(5), mode="same") > 0
    k = x.shape[1]
    keep = ~grown if grown.any() and m - grown.sum() > 4 * k else np.ones(m, bool)
    xk, yk = x[keep], y[keep]
    g, r = xk.T @ xk, xk.T @ yk
    if not offset:
        g[2, 2] = 1.0
    s = np.sqrt(g.diagonal())
    s[s == 0] = 1.0
    coef = np.linalg.solve(g / np.outer(s, s), r / s) / s
    res = yk - xk @ coef
    wave = np.stack([np.sin(2 * np.pi * f * t) if j % 2 == 0 else np.cos(2 * np.pi * f * t)
                     for f in mains for j in (0, 1)], 0).T @ coef[3:] if mains else np.zeros(n)
    return {"coef": coef, "v_mean_v": v_mean, "var_v": float(np.mean((vs - v_mean) ** 2)), "step99_v": step99,
            "residual_rms_a": float(np.sqrt(np.mean(res ** 2))), "mains_wave_a": wave,
            "model_rms_a": float(np.sqrt(np.mean((xk[:, :2] @ coef[:2]) ** 2))), "n_keep": int(keep.sum()),
            "col_rms": np.sqrt(np.mean(xk ** 2, axis=0)), "y_rms": float(np.sqrt(np.mean(yk ** 2)))}


def _fit_inputs():
    out = []
    for kind, hz, kw in (("triangle", 100.0, {}), ("sine", 137.3, dict(noise_v=0.05, noise_a=2e-4, mains_a=5e-3)),
                         ("triangle", 120.0, dict(spikes=6, bits=16, mains_a=5e-3, seed=3)),
                         ("sine", 50.0, dict(mains_a=1e-3)), ("trapezoid", 100.0, dict(noise_a=1e-4)),
                         ("sine", 700.0, dict(c_f=0.5e-6, bits=12)), ("triangle", 250.0, dict(bits=8))):
        v, i = actuator(kind, hz, 200.0, **kw)
        out.append((v, i, hz))
    v, i = actuator("sine", 100.0, 200.0, n=200)                 # a single cycle
    out.append((v, i, 100.0))
    v, i = actuator("sine", 1000.0, 200.0, n=24, c_f=0.5e-6)     # a very short window
    out.append((v, i, 1000.0))
    v, i = actuator("triangle", 100.0, 200.0)
    out.append((v, np.full(v.size, 0.01), 100.0))                 # constant current
    out.append((v, np.round(i / 0.02) * 0.02, 100.0))             # coarsely quantised current
    return out


@pytest.mark.parametrize("k", range(len(_fit_inputs())))
def test_fit_kernels_are_the_least_squares_rule(k):
    v, i, hz = _fit_inputs()[k]
    for offset in (True, False):
        got = fe.fit_current_model(v, i, FS, hz, offset=offset)
        want = fit_reference(v, i, FS, hz, offset=offset)
        # Each coefficient to 1e-9 of itself, or of the current when its column explains
        # nothing (the mains terms of a clean signal are rounding noise).
        err = np.abs(got["coef"] - want["coef"])
        ok = (err <= 1e-9 * np.abs(want["coef"])) | (err * want["col_rms"] <= 1e-9 * want["y_rms"] + 1e-30)
        assert ok.all(), (got["coef"], want["coef"])
        assert got["step99_v"] == want["step99_v"]              # an order statistic: exact
        assert got["v_mean_v"] == pytest.approx(want["v_mean_v"], rel=1e-12, abs=1e-12)
        assert got["var_v"] == pytest.approx(want["var_v"], rel=1e-9, abs=1e-18)
        assert got["model_rms_a"] == pytest.approx(want["model_rms_a"], rel=1e-7, abs=1e-15)
        # From y'y - 2c'r + c'Gc (as before the kernels): good to ~sqrt(eps) of the current.
        tol = 1e-6 * want["y_rms"]
        assert got["residual_rms_a"] == pytest.approx(want["residual_rms_a"], abs=tol)
        np.testing.assert_allclose(got["mains_wave_a"], want["mains_wave_a"], rtol=0, atol=1e-9 * want["y_rms"])


def _fit_by_steps(v, i, fs, hz, offset):
    """fit_current_model's arithmetic one kernel at a time (as Python called them before
    _fit_kernel): (coef, v_mean, ss_v, step99, n_out, rss, model_ss, wave)."""
    n = v.size
    rows, bb = fe._mains_block(n, fs, tuple(fe._mains_terms(hz, (50.0, 60.0), n / fs, fs)))
    a = np.empty((4, n))
    v_mean, ss_v, step99, out = fe._fit_rows(v, i, fs, 1.0 if offset else 0.0, a)
    gram, rhs, yy, n_out = fe._normal_equations(a, rows, bb, out, offset)
    coef = fe.solve_normal(gram, rhs)
    return (coef, v_mean, ss_v, step99, n_out) + fe._fit_summary(coef, gram, rhs, yy, rows)


@pytest.mark.parametrize("k", range(len(_fit_inputs()) + 2))
def test_fit_kernel_is_the_kernels_one_by_one(k):
    # Exactly, bit for bit: the one call runs the same kernels in the same order. The last two
    # inputs leave the solver without an answer (a constant V: singular, status 1; samples so
    # large the sums overflow: status 2), where fit_current_model finishes as solve_normal does.
    if k < len(_fit_inputs()):
        v, i, hz = _fit_inputs()[k]
    else:
        v, hz = actuator("triangle", 100.0, 200.0)[0], 100.0
        v, i = (np.full(400, 5.0), np.zeros(400)) if k == len(_fit_inputs()) else (v * 1e305, v * 1e300)
    for offset in (True, False):
        coef, v_mean, ss_v, step99, n_out, rss, model_ss, wave = _fit_by_steps(v, i, FS, hz, offset)
        got = fe.fit_current_model(v, i, FS, hz, offset=offset)
        n_keep = max(v.size - 4 - n_out, 1)
        np.testing.assert_array_equal(got["coef"], coef)
        np.testing.assert_array_equal(got["mains_wave_a"], wave)
        want = {"v_mean_v": v_mean, "var_v": ss_v / v.size, "step99_v": step99,
                "residual_rms_a": math.sqrt(rss / n_keep), "model_rms_a": math.sqrt(model_ss / n_keep)}
        assert {key: got[key] for key in want} == pytest.approx(want, rel=0, abs=0, nan_ok=True)


def test_fit_of_a_constant_voltage_does_not_crash():
    v = np.full(400, 5.0)
    r = fe.fit_current_model(v, np.zeros(400), FS, 100.0)
    assert set(r) >= {"capacitance_f", "mains_wave_a"} and r["mains_wave_a"].shape == (400,)


def test_small_kernels_are_their_numpy_rules():
    rng = np.random.default_rng(2)
    for n in (3, 4, 10, 1001):                    # (numpy's "same" convolution of fewer than 3
        x = rng.standard_normal(n)                 # samples is longer than them)
        np.testing.assert_allclose(fe._smooth3(x), _smooth3_reference(x), rtol=1e-15, atol=1e-15)
        if n >= 2:
            np.testing.assert_allclose(fe.dvdt(x, 7.0), np.gradient(x) * 7.0, rtol=1e-14, atol=1e-14)
        for w in (1, 2, 3, 8, 9, 40):
            if w <= n:
                want = np.convolve(x, np.full(w, 1.0 / w), mode="valid")
                np.testing.assert_allclose(fe._moving_mean(x, w), want, rtol=1e-12, atol=1e-13)
    g = rng.standard_normal((7, 7))
    g = g @ g.T * np.outer(np.logspace(-6, 6, 7), np.logspace(-6, 6, 7))
    r = rng.standard_normal(7)
    s = np.sqrt(g.diagonal())
    np.testing.assert_allclose(fe.solve_normal(g, r), np.linalg.solve(g / np.outer(s, s), r / s) / s, rtol=1e-9)


# --- the per-cycle summary ----------------------------------------------------------------

def cycle_summary_reference(v, i, mains_wave, bounds, crossings_s, b0, fs, nav):
    """The numpy the cycle kernel replaced: the mains-free current, its moving average (its
    ends padded by the first and last mean), per-cycle ranges by reduceat, the crossings
    shifted to sample b0, nearest-rank-below percentiles of the sorted per-cycle values."""
    ic = i - mains_wave
    y = np.convolve(ic, np.full(nav, 1.0 / nav), mode="valid") if nav > 1 else ic
    rel = bounds - b0
    cr = crossings_s - b0 / fs
    per, vpp = cr[1:] - cr[:-1], ranges_reference(v, 0, rel)
    ipp = ranges_reference(y, (nav - 1) // 2, rel)
    q = lambda x, p: float(np.sort(x)[int(p * (x.size - 1))])   # noqa: E731
    stats = [q(vpp, 0.9), q(vpp, 0.02), q(vpp, 0.98), float(np.median(ipp)),
             q(per, 0.02), q(per, 0.98), q(per, 0.5), float(ic.std()), float(np.mean(mains_wave ** 2))]
    return cr[:-1], per, vpp, ipp, np.array(stats)


def _cycle_inputs():
    out = []
    for kind, hz, kw in (("triangle", 100.0, {}), ("sine", 137.3, dict(noise_a=2e-4, mains_a=5e-3)),
                         ("trapezoid", 700.0, dict(bits=12)), ("triangle", 120.0, dict(spikes=6, seed=3)),
                         ("sine", 3000.0, {})):                   # nav = 1 at 3 kHz: no average
        v, i = actuator(kind, hz, 200.0, **kw)
        out.append((v, i))
    v, i = actuator("sine", 100.0, 200.0, n=260)                 # a single cycle
    out.append((v, i))
    v, i = actuator("sine", 1000.0, 200.0, n=64)                 # a very short window
    out.append((v, i))
    v, i = actuator("triangle", 100.0, 200.0)
    out.append((v, np.full(v.size, 0.01)))                       # constant current
    out.append((v, np.round(i / 0.02) * 0.02))                   # coarsely quantised current
    return out


@pytest.mark.parametrize("k", range(len(_cycle_inputs())))
def test_cycle_kernel_is_the_numpy_rule(k):
    v, i = _cycle_inputs()[k]
    seg = _segment(v, FS, 0.1, 1.0)
    assert seg.n_cycles >= 1
    b0, b1 = int(seg.bounds[0]), int(seg.bounds[-1])
    rng = np.random.default_rng(k)
    for wave in (np.zeros(b1 - b0), 1e-3 * rng.standard_normal(b1 - b0)):
        for nav in sorted({1, 2, fe._average_len(FS, seg.drive_hz, b1 - b0), 9}):
            args = (v[b0:b1], i[b0:b1], wave, seg.bounds, seg.crossings_s, b0, FS, nav)
            got, want = fe._cycle_kernel(*args), cycle_summary_reference(*args)
            # Starts, periods, Vpp and their percentiles: the same arithmetic, exact. Ipp: the
            # running sum's differences (the long average) round otherwise than a convolution.
            for g, w in zip(got[:3], want[:3]):
                assert np.array_equal(g, w)
            assert got[4][[0, 1, 2, 4, 5, 6]].tolist() == want[4][[0, 1, 2, 4, 5, 6]].tolist()
            tol = 1e-12 * np.abs(i[b0:b1] - wave).max()
            np.testing.assert_allclose(got[3], want[3], rtol=1e-12, atol=tol)
            assert abs(got[4][3] - want[4][3]) <= 1e-12 * abs(want[4][3]) + tol
            np.testing.assert_allclose(got[4][7:], want[4][7:], rtol=1e-9, atol=1e-18)
            assert np.array_equal(fe._cycle_summary(*args), got[4])   # the stage's call: the same, bit for bit
    c = fe.cycle_features(v, i, FS, seg)                           # the public wrapper: the numpy rule's Vpp
    assert np.array_equal(c["vpp_v"], cycle_summary_reference(v, i, np.zeros(v.size), seg.bounds, seg.crossings_s, 0,
                                                              FS, fe._average_len(FS, seg.drive_hz, v.size))[2])


def test_short_moving_mean_sums_in_sample_order():
    """The short average (8 terms, those past n weighted 0) is the sum of x[t + j]/n in the
    order of j, exactly; on random, constant and quantised input and windows of 1..9."""
    rng = np.random.default_rng(5)
    for x in (rng.standard_normal(1001), np.full(50, 0.3), np.round(rng.standard_normal(300) * 4) / 4,
              rng.standard_normal(9), rng.standard_normal(3)):
        for n in range(1, 9):
            if n > x.size:
                continue
            want = np.zeros(x.size - n + 1)
            for j in range(n):
                want += x[j:j + want.size] * (1.0 / n)
            assert np.array_equal(fe._moving_mean(x, n), want)
