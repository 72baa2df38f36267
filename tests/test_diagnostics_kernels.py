"""The diagnostics' compiled kernels (models/diagnostics.py) against the numpy rules they replace.

Each reference below is the numpy code the kernel took over (or a plain restatement of
its rule); inputs include the awkward ones: a constant signal, windows of a few samples,
a single cycle, a quantised current (ties), runs at the window's ends.
"""

import math

import numpy as np
import pytest

from piezowatch.models import diagnostics as dg

FS = 20_000.0


def _inputs(n, kind, rng):
    """A current-like signal of n samples: noise, a constant, one cycle, or quantised."""
    t = np.arange(n) / FS
    if kind == "constant":
        return np.full(n, 0.0123)
    if kind == "cycle":                                   # a single cycle over the window
        return 0.01 * np.sin(2 * np.pi * t * FS / max(n, 1)) + 1e-5 * rng.standard_normal(n)
    if kind == "quantised":                               # a 12-bit ADC: many ties
        return np.round((0.01 * np.sin(2 * np.pi * 130 * t) + 2e-4 * rng.standard_normal(n)) / 6.1e-5) * 6.1e-5
    return 1e-3 * rng.standard_normal(n)


KINDS = ["noise", "constant", "cycle", "quantised"]
SIZES = [0, 1, 2, 3, 5, 6, 7, 16, 100, 2053, 10_000, 10_001]


def _noise_diffs_numpy(i, y, mains_wave, dv, vac, c, g, model):
    """The differences as diagnostics._noise formed them with numpy (before the kernel)."""
    n = i.size
    st = max(1, (n - 5) // 2048)                 # the subsample's stride
    a0, a1 = slice(2, n - 3, st), slice(3, n - 2, st)
    d = y[a1] - y[a0]
    if model:
        if mains_wave.size:
            d -= mains_wave[a1] - mains_wave[a0]
        d -= c * (dv[a1] - dv[a0])
        d -= g * (vac[a1] - vac[a0])
    k = max(1, (n - 2) // 2048)
    d2 = i[2::k] - 2 * i[1:-1:k] + i[:-2:k]
    return d, d2


def _noise_numpy(i, y, mains_wave, dv, vac, c, g, model=True):
    """diagnostics._noise as it was in numpy: medians of the differences, the skip rule."""
    d, d2 = _noise_diffs_numpy(i, y, mains_wave, dv, vac, c, g, model)
    if i.size <= 2 or not d.size:
        return 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2) if d.size else 0.0
    noise_2 = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6)
    t = noise_2 * math.sqrt(2) / 1.4826 * (1 + 1e-9)
    a = np.abs(d - np.median(d))
    if np.count_nonzero(a < t) <= (a.size - 1) // 2:
        return noise_2
    return min(1.4826 * float(np.median(a)) / math.sqrt(2), noise_2)


@pytest.mark.parametrize("kind", KINDS)
def test_noise_differences_and_noise_match_numpy(kind):
    rng = np.random.default_rng(1)
    for n in SIZES:
        for trial in range(4):
            i = _inputs(n, kind, rng)
            y = i + 1e-4 * rng.standard_normal(n) * (trial % 2)
            dv, vac = 1e3 * rng.standard_normal(n), 10 * rng.standard_normal(n)
            mw = 1e-4 * np.sin(np.arange(n) * 0.0157) if trial >= 2 else np.zeros(0)
            c, g = float(rng.uniform(-1, 1)) * 1e-6, float(rng.uniform(-1, 1)) * 1e-5
            for model in (True, False):
                d, scratch, d2 = dg._noise_diffs(i, y, mw, dv, vac, c, g, model)
                rd, rd2 = _noise_diffs_numpy(i, y, mw, dv, vac, c, g, model)
                np.testing.assert_array_equal(d, rd)          # the same operations: bit for bit
                np.testing.assert_array_equal(scratch, rd)
                np.testing.assert_array_equal(d2, rd2)
                if d.size:
                    med, t = float(np.median(rd)), float(rng.uniform(0, 2)) * float(np.std(rd))
                    assert dg._count_near(d, med, t) == np.count_nonzero(np.abs(rd - med) < t)
                assert dg._noise(i, y, mw, dv, vac, c, g, model) == _noise_numpy(i, y, mw, dv, vac, c, g, model)


def test_noise_is_the_smaller_of_its_two_bounds():
    # The residual differences' bound skips its second partition when a count shows it above
    # the raw second differences' bound: the same value as computing both.
    rng = np.random.default_rng(5)
    wins = set()
    for trial in range(200):
        n = int(rng.choice([17, 100, 5001, 10_000]))
        i = rng.standard_normal(n) * 10 ** rng.uniform(-3, 0)
        if trial % 3 == 0:
            i = np.round(i * 100) / 100                  # quantised: ties
        y = i + rng.standard_normal(n) * 10 ** rng.uniform(-4, 0)
        dv, vs = rng.standard_normal(n), rng.standard_normal(n)
        c, g = float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)) * 0.1
        d, d2 = _noise_diffs_numpy(i, y, np.zeros(0), dv, vs, c, g, True)
        r = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2)
        b = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / np.sqrt(6)
        got = dg._noise(i, y, np.zeros(0), dv, vs, c, g, True)
        assert got == pytest.approx(min(r, b), rel=1e-12, abs=0)
        assert got == _noise_numpy(i, y, np.zeros(0), dv, vs, c, g, True)
        wins.add(r < b)
    assert wins == {True, False}


def _expectation_numpy(dv, c_ref, k0):
    i_exp = c_ref * dv + k0
    rms = math.sqrt(float(i_exp @ i_exp) / i_exp.size) if i_exp.size else 0.0
    k = max(1, (i_exp.size - 2) // 2048)
    return rms, i_exp[2::k] - 2 * i_exp[1:-1:k] + i_exp[:-2:k]   # the old _diff2_sub(i_exp)


@pytest.mark.parametrize("kind", KINDS + ["ramp"])
def test_expectation_matches_numpy(kind):
    rng = np.random.default_rng(2)
    for n in SIZES:
        dv = np.full(n, 2e3) if kind == "ramp" else 1e4 * _inputs(n, kind, rng)   # ramp: constant dV/dt
        for c_ref, k0 in ((1e-6, 0.0), (2.2e-6, 3e-6), (1.0, -1e-3)):
            rms, d2 = dg._expectation(dv, c_ref, k0)
            r_rms, r_d2 = _expectation_numpy(dv, c_ref, k0)
            assert rms == pytest.approx(r_rms, rel=1e-13, abs=0)   # four partial sums: rounding only
            np.testing.assert_array_equal(d2, r_d2)


_NO_SPANS = np.empty((0, 2), dtype=np.int64)


def _dropouts_numpy(i, off, i_exp, noise, fs, cfg, ended, exp_rms=None):
    """The drop-out count as the numpy code of diagnostics had it (masks, ranks, runs), and
    the spans the impacts stage is given (first and last sample of every run that lasts
    dropout_min_s and 5 samples, continues the last window's, or reaches the end);
    ``exp_rms``: the expectation's rms when given (else its dot product's)."""
    if exp_rms is None:
        exp_rms = math.sqrt(float(i_exp @ i_exp) / i_exp.size) if i_exp.size else 0.0
    if exp_rms < cfg["snr_min"] * max(noise, 1e-18):
        return 0, False, _NO_SPANS
    k = max(1, (i_exp.size - 2) // 2048)
    d2 = i_exp[2::k] - 2 * i_exp[1:-1:k] + i_exp[:-2:k]
    floor = max(exp_rms, 5 * noise)
    e_noise = 0.0
    if d2.size:
        t = floor * math.sqrt(6) / (5 * 1.4826) * (1 - 1e-9)
        if not np.count_nonzero(np.abs(d2) <= t / 2) > d2.size // 2:
            e_noise = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6)
    a_exp = np.abs(i_exp)
    big = a_exp > max(floor, 5 * e_noise)
    n_big = int(np.count_nonzero(big))
    if n_big < 3:
        return 0, ended, _NO_SPANS
    quiet = (np.abs(i - off) < np.maximum(a_exp * cfg["silent_frac"], 3 * noise)) & big
    p = np.flatnonzero(quiet)
    if p.size == 0:
        return 0, False, _NO_SPANS
    rank = np.searchsorted(np.flatnonzero(big), p)
    cut = np.flatnonzero(rank[1:] != rank[:-1] + 1) + 1
    first, last = np.concatenate(([0], cut)), np.concatenate((cut, [p.size])) - 1
    s, e = rank[first], rank[last] + 1
    span_s = (p[last] - p[first]) / fs
    long_ = (span_s >= cfg["dropout_min_s"]) & ((e - s) >= 5)
    real = long_ & ~(span_s >= 0.8 * i.size / fs)
    kept = long_.copy()
    if ended and s[0] == 0:
        real[0] = False
        kept[0] = True
    if e[-1] == n_big:
        kept[-1] = True
    spans = np.stack((p[first], p[last]), axis=1)[kept].astype(np.int64)
    return int(real.sum()), bool(e[-1] == n_big), spans


def test_dropouts_match_numpy_on_awkward_windows():
    rng = np.random.default_rng(3)
    cfg = dict(dg.DEFAULTS)
    cases = []
    for n in (0, 1, 2, 3, 4, 8, 40, 400, 10_000):
        t = np.arange(n) / FS
        sine = 0.01 * np.sin(2 * np.pi * 100 * t)
        tri = 0.01 * np.sign(np.sin(2 * np.pi * 50 * t))          # a triangle's flat |dV/dt|
        one = 0.01 * np.sin(2 * np.pi * t * FS / max(n, 1))      # a single cycle
        for i_exp in (sine, tri, one, np.full(n, 0.01), np.zeros(n)):
            for meas in ("healthy", "gaps", "silent", "quantised", "start_end"):
                i = i_exp + 1e-5 * rng.standard_normal(n)
                if meas == "gaps":
                    for _ in range(3):
                        a = int(rng.integers(0, max(n, 1)))
                        i[a:a + int(rng.integers(1, 600))] = 0.0
                elif meas == "silent":
                    i = 1e-5 * rng.standard_normal(n)
                elif meas == "quantised":
                    i = np.round(i / 6.1e-5) * 6.1e-5
                    i[n // 3:n // 3 + n // 10] = 0.0
                elif meas == "start_end":                         # drop-outs at both ends
                    i[:n // 8] = 0.0
                    i[n - n // 8:] = 0.0
                cases.append((i, i_exp))
    for i, i_exp in cases:
        # Given the same rms: a sample "large" when above the rms is decided by the sum's last
        # bit where |i_exp| equals it (a constant expectation; a single cycle whose samples
        # fall on 1/8 of it), in numpy as here. The rms itself is pinned to rounding by
        # test_expectation_matches_numpy (four partial sums against BLAS's dot product).
        exp_rms = dg._expectation(i_exp, 1.0, 0.0)[0]
        for ended in (False, True):
            for off in (0.0, 3e-6):
                got = dg._dropouts(i, i_exp, 1.0, off, off, 1e-5, FS, cfg, ended)  # expectation 1·i_exp + 0
                ref = _dropouts_numpy(i, off, i_exp, 1e-5, FS, cfg, ended, exp_rms)
                assert got[:2] == ref[:2]
                assert np.array_equal(got[2], ref[2]) and got[2].dtype == np.int64
    # Drop-outs of every length at random places (the window's start and end included), gaps
    # in the expectation (near its zero crossings) inside and between them, a continued one.
    rng = np.random.default_rng(11)
    fs, n = 20_000.0, 10_000
    t = np.arange(n) / fs
    for trial in range(300):
        i_exp = 0.01 * np.sin(2 * np.pi * rng.uniform(20, 400) * t + rng.uniform(0, 6))
        i = i_exp + 1e-5 * rng.standard_normal(n)
        for _ in range(rng.integers(0, 6)):
            a = int(rng.integers(-200, n))
            i[max(a, 0):max(a + int(rng.integers(1, 2000)), 0)] = 1e-5 * rng.standard_normal()
        if trial % 7 == 0:
            i[:] = 1e-5 * rng.standard_normal(n)            # all silent: a broken wire
        for ended in (False, True):
            off = float(rng.choice([0.0, 3e-6]))
            # the kernel's expectation is c_ref·dv + i0_a - off: here i_exp·1 + 0, exactly
            count, ended_after, spans = dg._dropouts(i, i_exp, 1.0, off, off, 1e-5, fs, cfg, ended)
            ref_count, ref_ended, ref_spans = _dropouts_numpy(i, off, i_exp, 1e-5, fs, cfg, ended)
            assert count == ref_count
            assert ended_after == ref_ended
            assert np.array_equal(spans, ref_spans)


def _run_total_numpy(mask):
    """Samples of mask in runs of True >= 3 (the numpy run search diagnostics had)."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    ln = np.flatnonzero(d == -1) - np.flatnonzero(d == 1)
    return int(ln[ln >= 3].sum())


def _rails_numpy(x):
    if x.size < 8:
        return 0
    hi, lo = float(x.max()), float(x.min())
    if hi - lo == 0.0:
        return 0
    return _run_total_numpy(x == hi) + _run_total_numpy(x == lo)


def test_rail_samples_match_numpy():
    rng = np.random.default_rng(4)
    for n in (0, 3, 7, 8, 9, 50, 10_000):
        for kind in KINDS + ["clipped", "rails_at_ends", "pairs"]:
            x = _inputs(n, kind if kind in KINDS else "noise", rng)
            if kind == "clipped":
                x = np.clip(x, -1e-3, 1.2e-3)
            elif kind == "rails_at_ends" and n:
                x[:3], x[-4:] = x.max() + 1, x.min() - 1
            elif kind == "pairs" and n >= 8:                      # at the extremes, but in runs of 2
                x[1:3], x[5:7] = x.max() + 1, x.min() - 1
            hi, lo = (float(x.max()), float(x.min())) if n else (0.0, 0.0)
            assert dg._rail_samples(x, hi, lo) == _rails_numpy(x)


def test_flat_at_limit_matches_numpy():
    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 3, 10, 10_000):
        for kind in KINDS + ["limited"]:
            i = _inputs(n, kind if kind in KINDS else "cycle", rng)
            if kind == "limited":
                i = np.clip(i, -0.006, 0.006)                     # a driver at its current limit
            for lim in (0.006, 0.0123, 1e-3):
                ref = _run_total_numpy(np.abs(np.abs(i) / lim - 1.0) <= 0.03)
                assert dg._flat_at_limit(i, lim) == ref


def test_order_statistics_match_numpy():
    # The medians, MADs and percentiles against numpy's: short to long, continuous and
    # quantised (many ties), and the far tails of long arrays.
    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 4, 5, 10, 199, 1000, 10_000, 10_001):
        for step in (None, 0.5):           # continuous, and quantised (many ties)
            x = rng.standard_normal(n)
            if step:
                x = np.round(x / step) * step
            assert dg._median(x) == float(np.median(x))
            assert dg._mad(x) == float(np.median(np.abs(x - np.median(x))))
            for qs in ((0.5, 99.5), (0.0, 100.0), (50.0,), (1.0, 25.0, 99.99)):
                assert dg._percentiles(x, qs) == [float(p) for p in np.percentile(x, qs)]
    rng = np.random.default_rng(6)
    for n in (4096, 10_000):
        for kind in KINDS + ["two_levels"]:
            x = _inputs(n, kind if kind in KINDS else "noise", rng)
            if kind == "two_levels":
                x = np.where(x > 0, 1e-6, -1e-6)
            qs = (0.5, 99.5, 0.01, 99.99)
            assert dg._percentiles(x, qs) == [float(p) for p in np.percentile(x, qs)]
            assert dg._percentiles(x, qs, (float(x.max()), float(x.min()))) == [float(p) for p in np.percentile(x, qs)]
    # Strokes (sine, triangle, flat tops), quantised samples, a few outliers far beyond the rest.
    rng = np.random.default_rng(8)
    for trial in range(400):
        n = int(rng.choice([4096, 5000, 10_000, 10_001]))
        ph = np.arange(n) * rng.uniform(0.001, 0.1)
        x = [np.sin(ph), 2 * np.abs((ph / 6) % 1 - 0.5), np.clip(3 * np.sin(ph), -1, 1),
             np.round(rng.standard_normal(n) * 4) / 4, rng.standard_normal(n)][trial % 5]
        x = x * 1e-6 + 1e-9 * rng.standard_normal(n) * (trial % 2)
        if trial % 3 == 0:
            x[rng.integers(0, n, 5)] = rng.choice([-1.0, 1.0], 5) * 1e-3
        qs = (0.5, 99.5, 0.01, 99.99, 2.9, 97.1)
        assert dg._percentiles(x, qs) == [float(p) for p in np.percentile(x, qs)]
        assert dg._percentiles(x, qs, (float(x.max()), float(x.min()))) == [float(p) for p in np.percentile(x, qs)]
        for pair in ((0.5, 99.5), (2.9, 97.1), (0.01, 99.99)):   # both ends in one kernel call
            assert dg._percentiles(x, pair, (float(x.max()), float(x.min()))) == [float(p) for p in np.percentile(x, pair)]


def test_both_tails_at_once_fall_back_when_no_margin_holds_them():
    """Ten samples far out at either end, the rest near 0: no margin of either extreme holds
    the 0.5 % ranks, so _tail_pairs says so and the percentiles come one by one, as numpy's."""
    rng = np.random.default_rng(9)
    x = rng.standard_normal(10_000)
    x[:10], x[10:20] = 1e6, -1e6
    ext = (float(x.max()), float(x.min()))
    assert dg._tail_pairs(x, 49, 49, *ext)[4] == 0.0
    assert dg._percentiles(x, (0.5, 99.5), ext) == [float(p) for p in np.percentile(x, (0.5, 99.5))]
    y = rng.standard_normal(10_000)
    got = dg._tail_pairs(y, 49, 49, float(y.max()), float(y.min()))
    s = np.sort(y)
    assert got[4] == 1.0 and list(got[:4]) == [s[49], s[50], s[9949], s[9950]]


@pytest.mark.parametrize("kind", KINDS + ["two_levels", "offset", "ties_at_median"])
def test_mad_of_sorted_samples_matches_numpy(kind):
    # _mad_of_scratch (one sort, then _sorted_mad's bisection over the deviations on either
    # side of the median) against np.median(|x - np.median(x)|): bit for bit, odd and even
    # counts, ties everywhere (quantised, two levels, a run at the median), a large offset.
    rng = np.random.default_rng(9)
    for n in list(range(1, 24)) + [99, 100, 2047, 2048, 2499, 2500, 10_000]:
        for trial in range(12 if n < 24 else 3):
            x = _inputs(n, kind if kind in KINDS else "noise", rng)
            if kind == "two_levels":
                x = np.where(x > 0, 1e-6, -1e-6)
            elif kind == "offset":
                x = 1.0 + 1e-9 * x / 1e-3
            elif kind == "ties_at_median":
                x = np.round(x / 1e-3) * 1e-3
                x[: n // 3] = float(np.median(x))
            ref = float(np.median(np.abs(x - np.median(x))))
            assert dg._mad(x) == ref
            scratch = x.copy()
            assert dg._mad_of_scratch(scratch) == ref
            np.testing.assert_array_equal(scratch, np.sort(x))   # sorted in place
    assert dg._mad(np.zeros(0)) == 0.0


def _window_mains_numpy(isf, span_wave, b0, b1, r, idx, rows, i0):
    """fit_from_features' mains wave, clean current and measured sum of squares as numpy made
    them (before the kernel)."""
    n = isf.size
    if r.size:
        rw = rows[idx]
        wave = np.empty(n)
        wave[b0:b1] = span_wave
        wave[:b0] = r @ rw[:, :b0]
        wave[b1:] = r @ rw[:, b1:]
    else:
        wave = np.zeros(n)
    ic = isf - wave
    i_meas = ic[2:-2] - i0
    return wave, ic, float(i_meas @ i_meas)


@pytest.mark.parametrize("kind", KINDS)
def test_window_mains_matches_numpy(kind):
    rng = np.random.default_rng(21)
    for n in (16, 17, 100, 2053, 10_000):
        isf = _inputs(n, kind, rng)
        mains = dg._mains_block(n, FS, (50.0, 60.0))
        for b0, b1 in ((0, 0), (0, n), (3, n - 5), (n // 3, n // 3 + 7), (n - 1, n)):
            for used in ([], [0, 1], [2, 3], [0, 1, 2, 3]):
                idx = np.array(used, dtype=np.intp)
                r = rng.standard_normal(idx.size) * 1e-3
                # Local names: every (span, used) case runs (no rows: no span, as the caller has it).
                s0, s1 = (b0, b1) if used else (0, 0)
                span = rng.standard_normal(s1 - s0) * 1e-3 if used else dg._EMPTY
                i0 = 1e-4 if kind != "constant" else 0.0123
                w, ic, ss = dg._window_mains(isf, span, s0, s1, r, idx, mains.rows, i0)
                wr, icr, ssr = _window_mains_numpy(isf, span, s0, s1, r, idx, mains.rows, i0)
                np.testing.assert_allclose(w, wr, rtol=1e-13, atol=1e-18)
                np.testing.assert_allclose(ic, icr, rtol=1e-13, atol=1e-15)
                assert ss == pytest.approx(ssr, rel=1e-12, abs=1e-30)
