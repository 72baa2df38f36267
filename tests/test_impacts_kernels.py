"""The impact detector's compiled kernels against the numpy code they replaced.

The references below are that numpy code (models/impacts.py before the kernels), kept
here only as the definition the kernels must reproduce: the same values bit for bit,
on awkward inputs too (constant signals, short spans without four neighbours, a single
cycle, quantised currents, masked blocks)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from piezowatch.models import impacts as im
from piezowatch.models.diagnostics import _abs_dev_median, _kth_of_two, _median_of_scratch, _sorted_mad


# --- references: the replaced numpy code ------------------------------------------------

def ref_shift_range(n, d):
    fl = math.floor(d)
    f = d - fl
    return max(0, -fl), min(n, n - fl - (1 if f > 0 else 0)), fl, f


def ref_shifted(x, dx, s0, s1, fl, f, step=1):
    lo = x[s0 + fl:s1 + fl:step]
    if f > 0:
        out = np.multiply(dx[s0 + fl:s1 + fl:step], f)
        out += lo
        return out
    return lo.copy()


def ref_median_rows(rows, k, spread):
    c = len(rows)
    if c == 0:
        return None, None
    if c == 1:
        return rows[0], None
    if c == 2:
        t = np.add(rows[0], rows[1])
        t *= 0.5
        return t, None
    if c == 3:
        a, b, d = rows
        t = np.minimum(a, b)
        u = np.maximum(a, b)
        np.minimum(u, d, out=u)
        return np.maximum(t, u, out=t), None
    a, b, d, e = rows
    p = np.minimum(a, b)
    np.maximum(a, b, out=a)
    np.minimum(d, e, out=b)
    np.maximum(d, e, out=d)
    np.maximum(p, b, out=p)
    np.minimum(a, d, out=a)
    sp = None
    if spread and c == k:
        sp = np.subtract(a, p, out=b)
        np.abs(sp, out=sp)
    t = np.add(p, a, out=p)
    t *= 0.5
    return t, sp


def ref_template_residual(x, period, cycles=(-2, -1, 1, 2), spread=True, step=1):
    n = x.size
    ranges = [ref_shift_range(n, k * period) for k in cycles]
    dx = np.diff(x)
    cuts = sorted({0, n, *(min(max(r[j], 0), n) for r in ranges for j in (0, 1))})
    ns = -(-n // step)
    res = np.empty(ns, dtype=x.dtype)
    sp = (0, np.zeros(0, dtype=x.dtype)) if spread else None
    full = True
    nbrs = []
    for a, b, fl, f in ranges:
        a0 = -(-a // step) * step
        if a0 < b:
            nbrs.append((a, b, a0 // step, ref_shifted(x, dx, a0, b, fl, f, step)))
    for s0, s1 in zip(cuts[:-1], cuts[1:]):
        s0 = -(-s0 // step) * step
        if s1 <= s0:
            continue
        q0, q1 = s0 // step, (s1 - 1) // step + 1
        rows = [y[q0 - qa:q1 - qa].copy() for a, b, qa, y in nbrs if a <= s0 and s1 <= b]
        tmpl, spr = ref_median_rows(rows, len(cycles), spread)
        if tmpl is None:
            res[q0:q1] = np.nan
            full = False
            continue
        np.subtract(x[s0:s1:step], tmpl, out=res[q0:q1])
        if spr is not None:
            sp = (q0, spr)
    return res, sp, full


def ref_block_sigma(r, mask, block, fallback):
    m = r.size
    nb = -(-m // block)
    dtype = np.float32 if r.dtype == np.float32 or max(-float(r.min()), float(r.max())) < 1e30 else np.float64
    x = np.empty(nb * block, dtype=dtype)
    x[:m] = r
    x[m:] = np.inf
    np.copyto(x[:m], np.inf, where=mask)
    rows = x.reshape(nb, block)
    starts = np.arange(0, nb * block, block)
    cnt = np.minimum(block, m - starts) - np.add.reduceat(mask.view(np.uint8), starts, dtype=np.int32)
    rows.sort(axis=1)
    at_lo = starts + np.maximum((cnt - 1) // 2, 0)
    at_hi = starts + np.minimum(np.maximum(cnt // 2, 0), block - 1)
    med = (x[at_lo].astype(np.float64) + x[at_hi]) / 2
    med[cnt <= 0] = 0.0
    np.subtract(rows, med[:, None].astype(dtype), out=rows)
    np.abs(x, out=x)
    rows.sort(axis=1)
    sig = 1.4826 * ((x[at_lo].astype(np.float64) + x[at_hi]) / 2)
    sig[(cnt < 32) | ~np.isfinite(sig)] = fallback
    out = sig.copy()
    np.maximum(out[1:], sig[:-1], out=out[1:])
    np.maximum(out[:-1], sig[1:], out=out[:-1])
    return out


def ref_dilate(mask, reach):
    out = mask.copy()
    r, n = max(int(reach), 0), mask.size
    done = 0
    while done < r and done < n:
        s = min(2 * done + 1, r - done)
        prev = out.copy()
        out[s:] |= prev[:n - s]
        out[:n - s] |= prev[s:]
        done += s
    return out


def ref_kinks(v):
    d2 = np.diff(np.diff(v))
    np.abs(d2, out=d2)
    kink = np.zeros(v.size, dtype=bool)
    if d2.size:
        sub = d2[::max(1, d2.size // 4096)]
        med = _median_of_scratch(sub.copy())
        np.greater(d2, med + 10 * 1.4826 * _abs_dev_median(sub, med) + 1e-12, out=kink[1:-1])
    return kink


# --- inputs ------------------------------------------------------------------------------

def drive(n, period, kind, rng, dtype=np.float32):
    """A drive current-like signal over n samples: sine, triangle-ish, constant, quantised."""
    t = np.arange(n)
    if kind == "constant":
        x = np.full(n, 0.25)
    elif kind == "sine":
        x = 1e-3 * np.sin(2 * np.pi * t / period) + 2e-5 * rng.standard_normal(n)
    elif kind == "square":
        x = 1e-3 * np.sign(np.sin(2 * np.pi * t / period + 0.1)) + 2e-5 * rng.standard_normal(n)
    elif kind == "quantised":                 # an ADC's steps: many ties
        x = np.round((1e-3 * np.sin(2 * np.pi * t / period) + 3e-5 * rng.standard_normal(n)) / 1e-5) * 1e-5
    else:
        raise ValueError(kind)
    return np.ascontiguousarray(x, dtype=dtype)


KINDS = ("constant", "sine", "square", "quantised")


def assert_same_template(x, period, step, spread):
    res, spr, full = im._template_residual(x, period, step, spread)
    ref_res, ref_sp, ref_full = ref_template_residual(x, period, spread=spread, step=step)
    assert res.dtype == x.dtype and full == ref_full
    np.testing.assert_array_equal(res, ref_res)       # bit for bit, NaN where no neighbour
    if spread:
        q0, vals = ref_sp
        want = np.zeros(res.size, dtype=x.dtype)
        want[q0:q0 + vals.size] = vals
        np.testing.assert_array_equal(spr, want)
    else:
        assert spr.size == 0


# --- the template ------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("period", [200.0, 145.67, 8.0, 33.3333])
def test_template_kernel_is_the_numpy_template(dtype, kind, period):
    rng = np.random.default_rng(int(period * 10))
    for n in (int(5 * period) + 3, 10_413):
        x = drive(n, period, kind, rng, dtype)
        for step, spread in ((1, True), (4, False), (1, False), (4, True)):
            assert_same_template(x, period, step, spread)


@pytest.mark.parametrize("n,period", [(300, 200.0), (100, 60.5), (10, 4.5), (1, 3.0), (2, 0.5), (50, 49.9)])
def test_template_kernel_on_spans_without_all_neighbours(n, period):
    # A single cycle, or less: some samples lack neighbours (NaN there, full False),
    # none has all four (the spread is zero).
    rng = np.random.default_rng(n)
    x = drive(n, period, "sine", rng)
    for step in (1, 4):
        assert_same_template(x, period, step, True)
    res, spr, full = im._template_residual(x, 200.0, 1, True)   # < 2 periods: a gap in the middle
    assert not full and np.isnan(res).any() and not spr.any()


def test_template_kernel_edges_over_many_lengths_and_periods():
    # The edges run by runs of samples with the same neighbours: every arrangement of the
    # neighbours' range ends (spans shorter than a period to many periods, integer and
    # fractional shifts, both steps) against the numpy template.
    rng = np.random.default_rng(21)
    for trial in range(300):
        n = int(rng.integers(1, 1200))
        period = float(rng.choice([rng.uniform(0.3, 400.0), float(rng.integers(1, 300))]))
        x = drive(n, max(period, 2.0), str(rng.choice(KINDS)), rng, rng.choice([np.float32, np.float64]))
        for step in (1, 4):
            assert_same_template(x, period, step, bool(trial % 2))


def test_template_kernel_takes_only_its_two_steps():
    with pytest.raises(ValueError):
        im._template_residual(np.zeros(100, np.float32), 10.0, 3, False)


def test_template_kernel_with_an_impact_in_one_neighbour():
    rng = np.random.default_rng(7)
    x = drive(4000, 160.5, "sine", rng)
    x[1200:1210] += np.float32(5e-3)
    assert_same_template(x, 160.5, 1, True)


# --- the block σ -------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_block_sigma_kernels_are_the_numpy_block_sigma(dtype):
    rng = np.random.default_rng(3)
    for m, block in ((10_400, 500), (10_000, 800), (1_000, 1_000), (37, 64), (999, 100)):
        r = (2e-4 * rng.standard_normal(m)).astype(dtype)
        for mask in (np.zeros(m, bool), rng.random(m) < 0.3, rng.random(m) < 0.97,
                     np.repeat(rng.random(-(-m // 50)) < 0.5, 50)[:m]):
            mask = np.ascontiguousarray(mask)
            np.testing.assert_array_equal(im._block_sigma(r, mask, block, 1.5e-4),
                                          ref_block_sigma(r, mask, block, 1.5e-4))
            np.testing.assert_array_equal(im._block_sigma(r, mask, block, 1.5e-4, 2.1e-4),
                                          np.maximum(ref_block_sigma(r, mask, block, 1.5e-4), 2.1e-4))


@pytest.mark.parametrize("kind", ["constant", "quantised", "two-valued", "big", "huge", "skewed"])
def test_block_sigma_on_awkward_residuals(kind):
    rng = np.random.default_rng(11)
    m, block = 6_000, 500
    if kind == "constant":
        r = np.full(m, 3e-5)
    elif kind == "quantised":                 # many ties at and around the median
        r = np.round(2e-4 * rng.standard_normal(m) / 1e-4) * 1e-4
    elif kind == "two-valued":
        r = np.where(rng.random(m) < 0.5, -1e-4, 2e-4)
    elif kind == "big":                       # beyond float32's precision, within its range
        r = 1e20 * rng.standard_normal(m)
    elif kind == "huge":                      # beyond float32's range: the float64 path
        r = 1e35 * rng.standard_normal(m)
    else:
        r = rng.exponential(1e-4, m) - 2e-5
    for dtype in (np.float64, np.float32) if kind != "huge" else (np.float64,):
        x = r.astype(dtype)
        for mask in (np.zeros(m, bool), rng.random(m) < 0.5):
            np.testing.assert_array_equal(im._block_sigma(x, mask, block, 7e-5),
                                          ref_block_sigma(x, mask, block, 7e-5))


def test_kth_of_two_is_the_sorted_deviations():
    # diagnostics' bisection, which impacts' block σ reads its deviations with (float32 rows)
    rng = np.random.default_rng(5)
    for trial in range(300):
        n = int(rng.integers(1, 400))
        row = np.sort(np.round(rng.standard_normal(n) * rng.choice([1, 3, 100])).astype(np.float32))
        med = np.float32(row[int(rng.integers(0, n))] + np.float32(rng.choice([0.0, 0.25])))
        j0 = int(np.searchsorted(row, med, side="left"))
        want = np.sort(np.abs(row - med))
        for t in {0, n // 2, (n - 1) // 2, n - 1}:
            assert _kth_of_two(row, j0, med, t) == want[t]


# --- masks and kinks ---------------------------------------------------------------------

def test_dilate_kernel_is_the_numpy_dilation():
    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 17, 1000):
        for p in (0.0, 0.001, 0.05, 1.0):
            mask = rng.random(n) < p
            for reach in (-3, 0, 1, 2, 3, 7, 403, n, n + 5):
                out = im._dilate(mask, reach)
                r = max(reach, 0)                # the definition: any True within ±reach
                np.testing.assert_array_equal(out, [mask[max(0, j - r):j + r + 1].any() for j in range(n)])
                if reach < n:                    # (the numpy code's shifts broke on longer reaches)
                    np.testing.assert_array_equal(out, ref_dilate(mask, reach))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", KINDS + ("ramp",))
def test_kinks_are_the_numpy_kinks(dtype, kind):
    rng = np.random.default_rng(4)
    for n in (0, 1, 2, 3, 40, 10_400):
        if kind == "ramp":
            v = np.linspace(0, 150, n)
        else:
            v = 100 * drive(n, 137.3, kind, rng, np.float64) / 1e-3
        v = np.ascontiguousarray(v, dtype=dtype)
        want = np.abs(np.diff(np.diff(v))) if n > 2 else np.zeros(0, dtype)
        np.testing.assert_array_equal(im._abs_diff2(v), want)
        np.testing.assert_array_equal(im._kinks(v), ref_kinks(v))


# --- the candidates ----------------------------------------------------------------------

def ref_over_threshold(r, mask, thr, block):
    m = r.size
    over, below = np.empty(m, dtype=bool), np.empty(m, dtype=bool)
    nf = m // block
    for th, part in ((thr[:nf, None], slice(0, nf * block)), (thr[nf:nf + 1], slice(nf * block, m))):
        rp = r[part].reshape(-1, block) if th.ndim == 2 else r[part]
        np.greater(rp, th, out=over[part].reshape(rp.shape))
        np.less(rp, -th, out=below[part].reshape(rp.shape))
    over |= below
    over &= ~mask
    return np.flatnonzero(over)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_over_threshold_kernel_is_the_numpy_comparison(dtype):
    rng = np.random.default_rng(9)
    for m, block in ((10_400, 500), (10_000, 800), (64, 64), (65, 64), (37, 64)):
        r = (2e-4 * rng.standard_normal(m)).astype(dtype)
        r[rng.integers(0, m, 5)] = dtype(3e-3)   # a few impacts, and samples right at a threshold
        local = 2e-4 * rng.uniform(0.5, 1.5, -(-m // block))   # the blocks' σ (float64)
        thr = (6.0 * local).astype(dtype)                      # detect()'s numpy thresholds
        r[:3] = [thr[0], -thr[0], np.nextafter(thr[0], dtype(1))]
        for mask in (np.zeros(m, bool), rng.random(m) < 0.3):
            np.testing.assert_array_equal(im._over_threshold(r, mask, local, 6.0, block),
                                          ref_over_threshold(r, mask, thr, block))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_finish_mask_is_the_numpy_masks(dtype):
    # The numpy code: core |= spread > 4 si; core |= kinks(v); dilate(core, 3); core V's
    # mismatch at every _V_STEP-th sample beyond its level, dilated.
    rng = np.random.default_rng(12)
    for n in (3, 40, 10_400):
        v = np.ascontiguousarray(100 * drive(n, 137.3, "square", rng, np.float64) / 1e-3, dtype=dtype)
        spread = np.abs(2e-5 * rng.standard_normal(n)).astype(dtype)
        spread[: n // 10] = 0                   # where not all four neighbours exist
        si = 1.1e-5
        rv = (1e-3 * rng.standard_normal((n + im._V_STEP - 1) // im._V_STEP)).astype(dtype)
        d2 = im._abs_diff2(v)
        d2_sorted = np.sort(im._subsample(d2, False))
        reach = 17
        for lev in (dtype(2.5e-3), dtype(1e30)):
            drive_change = np.zeros(n, dtype=bool)
            drive_change[::im._V_STEP] = np.abs(rv) > lev
            want = ref_dilate(drive_change, reach) | (spread > 4 * si) | ref_kinks(v)
            got = im._finish_mask(rv, lev, reach, spread, dtype(4 * si), d2, d2_sorted)
            np.testing.assert_array_equal(got, ref_dilate(want, 3))


# --- detect()'s entry: extremes, finite checks, the float32 spans, the cycles' period -------

def ref_cycles_period(cr, fs):
    per = np.diff(cr) * fs
    med = float(np.median(per))
    if not math.isfinite(med):
        return None
    return med if np.all(np.abs(per - med) < 0.05 * med + 2) else -1.0


def _awkward_signals(rng):
    yield np.full(37, 3.25)                                   # constant
    yield np.array([1.0, -2.0, 0.5])                          # very short
    yield np.sin(np.linspace(0, 2 * np.pi, 200, endpoint=False))   # a single cycle
    yield np.round(rng.standard_normal(10_001) * 20) / 20     # quantised
    yield rng.standard_normal(10_000) * 1e-3 + 5e-4
    yield np.array([-0.0, 0.0, -0.0])


def _enter_checks(tv, v, i, mains, tc=None, dtype=np.float32, fill_v=True, fill_c=True):
    tc = np.zeros(tv.size) if tc is None else tc
    out_v = np.empty(tv.size + v.size if fill_v else 0, dtype)
    out_c = np.empty(tv.size + v.size if fill_c else 0, dtype)
    got = im._enter(tv, v, tc, i, mains, out_v, out_c)
    if fill_v:
        np.testing.assert_array_equal(out_v, np.concatenate((tv, v)).astype(dtype))
    if fill_c:
        want = np.empty(tv.size + v.size, dtype)
        want[:tv.size] = tc
        np.subtract(i, mains, out=want[tv.size:])
        np.testing.assert_array_equal(out_c, want)
    return got


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_enter_is_numpys_extremes_checks_and_spans(dtype):
    rng = np.random.default_rng(7)
    sigs = list(_awkward_signals(rng))
    for v in sigs:
        for i in sigs[::-1]:
            i = np.resize(i, v.size)
            mains = np.sin(np.arange(v.size) * 0.1) * 1e-5
            for tv in (np.zeros(0), v[: max(1, v.size // 3)], i[:5]):
                tc = rng.standard_normal(tv.size).astype(dtype).astype(np.float64)
                for fill_v, fill_c in ((True, True), (True, False), (False, True), (False, False)):
                    got = _enter_checks(tv, v, i, mains, tc, dtype, fill_v, fill_c)
                    assert got[0] is True and got[7] is True
                    assert got[1:5] == (float(v.max()), float(v.min()), float(i.max()), float(i.min()))
                    if tv.size:
                        assert got[5:7] == (float(tv.max()), float(tv.min()))
                    else:
                        assert got[5:7] == (-math.inf, math.inf)
    v = rng.standard_normal(1000)
    for bad in (np.nan, np.inf, -np.inf):
        w = v.copy()
        w[rng.integers(0, w.size)] = bad
        for fill in (True, False):
            assert _enter_checks(v[:3], w, v, v, None, dtype, fill, fill)[0] is False
            assert _enter_checks(v[:3], v, w, v, None, dtype, fill, fill)[0] is False
            got = _enter_checks(v[:3], v, v, w, None, dtype, fill, False)
            assert got[0] is True and got[7] is False
            t_hi, t_lo = _enter_checks(w, v, v, v, None, dtype, fill, fill)[5:7]
            assert math.isnan(t_hi) == math.isnan(t_lo) == math.isnan(float(w.max()))
            if not math.isnan(t_hi):
                assert (t_hi, t_lo) == (float(w.max()), float(w.min()))


def test_crossings_period_is_the_numpy_median_rule():
    rng = np.random.default_rng(9)
    fs = 20_000.0
    cases = [np.arange(3) / 100.0, np.arange(4) / 137.3, np.cumsum(np.full(60, 1 / 700.0)),
             np.cumsum(1 / 100.0 + rng.standard_normal(50) * 1e-5),
             np.cumsum(1 / 100.0 + rng.standard_normal(50) * 1e-3),           # disagree: -1
             np.array([0.0, 0.01, 0.02, 0.5]), np.array([0.0, 0.01, np.nan, 0.03]),
             np.array([0.0, 0.01, 0.02, np.nan, np.nan]), np.full(5, 0.25),
             np.round(np.cumsum(np.full(30, 1 / 137.3)) * fs) / fs]            # on samples
    for cr in cases:
        got = im._cycles_period(SimpleNamespace(crossings_s=cr), fs)
        want = ref_cycles_period(cr, fs)
        assert got == want or (got is None and want is None), (cr, got, want)


def ref_group_events(r, idx, gap, pad, echo_reach, fs):
    """detect()'s numpy grouping: (first, last, peak, echo) per event and the charges."""
    m = r.size
    groups = np.split(idx, np.flatnonzero(np.diff(idx) > gap) + 1)
    peaks = np.array([int(g[np.argmax(np.abs(r[g]))]) for g in groups])
    amp = np.abs(r[peaks])
    q = np.cumsum(r, dtype=np.float64) / fs
    rows, charges = [], []
    for grp, k in zip(groups, peaks):
        a, b = int(grp[0]), int(grp[-1])
        near = (np.abs(peaks - k) <= echo_reach) & (amp >= 1.3 * abs(r[k]))
        s0, s1 = max(0, a - pad), min(m, b + pad + 1)
        seg = q[s0:s1] - (q[s0 - 1] if s0 > 0 else 0.0)
        rows.append([a, b, int(k), int(bool(echo_reach and near.any()))])
        charges.append(float(np.max(np.abs(seg))))
    return np.array(rows, dtype=np.int64), np.array(charges)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_group_events_is_the_numpy_grouping(dtype):
    rng = np.random.default_rng(10)
    fs = 20_000.0
    for m in (1, 5, 300, 10_810):
        r = (rng.standard_normal(m) * 1e-4).astype(dtype)
        r[rng.integers(0, m, 3)] *= 40                       # pulses, some with an echo
        rq = (np.round(r / 1e-4) * 1e-4).astype(dtype)       # quantised: ties in |r|
        for x in (r, rq, np.full(m, dtype(2e-4))):
            for frac in (0.002, 0.05, 1.0):
                idx = np.flatnonzero(rng.random(m) < frac).astype(np.int64)
                if not idx.size:
                    idx = np.array([m // 2], dtype=np.int64)
                for gap, pad, reach in ((80, 40, 0.0), (1, 0, 500.0), (3, 40, 1e9)):
                    got = im._group_events(x, idx, gap, pad, reach, fs)
                    want = ref_group_events(x, idx, gap, pad, reach, fs)
                    np.testing.assert_array_equal(got[0], want[0])
                    np.testing.assert_array_equal(got[1], want[1])


# --- the template branch's scratch subsamples and its drive-change mask --------------------

@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_scratch_subsamples_are_numpys(dtype):
    rng = np.random.default_rng(11)
    for x in _awkward_signals(rng):
        for y in (x, np.tile(x, 9000 // x.size + 2)):         # short and > 8192 (stride 2+)
            y = np.ascontiguousarray(y.astype(dtype) - dtype(0.5))
            st = max(1, y.size // 4096)
            np.testing.assert_array_equal(im._subsample(y, True), np.abs(y[::st]))
            np.testing.assert_array_equal(im._subsample(y, False), y[::st])
            assert im._sigma_of_abs(im._subsample(y, True)) == 1.4826 * _median_of_scratch(np.abs(y[::st]))
    assert im._sigma_of_abs(im._subsample(np.zeros(0, dtype), True)) == 0.0


def ref_kink_level(d2):
    sub = d2[::max(1, d2.size // 4096)]
    med = _median_of_scratch(sub.copy())
    return med + 10 * 1.4826 * _abs_dev_median(sub, med) + 1e-12


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_kink_level_from_the_partitioned_subsample_is_the_numpy_level(dtype):
    rng = np.random.default_rng(12)
    for v in _awkward_signals(rng):
        d2 = im._abs_diff2(np.ascontiguousarray(v, dtype=dtype))
        if d2.size:
            assert im._kink_level(im._subsample(d2, False)) == ref_kink_level(d2)
    for kind in KINDS:                           # ties (quantised, constant), odd and even counts
        for n in (3, 4, 5, 40, 8193, 10_400):
            d2 = im._abs_diff2(np.ascontiguousarray(100 * drive(n, 37.3, kind, rng) / 1e-3, dtype=dtype))
            assert im._kink_level(im._subsample(d2, False)) == ref_kink_level(d2)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_mad_of_a_sorted_array_is_numpys(dtype):
    rng = np.random.default_rng(14)
    for trial in range(400):
        n = int(rng.integers(1, 300))
        x = (np.round(rng.standard_normal(n) * rng.choice([1, 3, 100])) * rng.choice([1.0, 0.1])).astype(dtype)
        if trial % 7 == 0:
            x[:] = x[0]                          # constant
        x.sort()
        med = _median_of_scratch(x.copy())
        mad = _abs_dev_median(x, med)            # numpy's |x - med| in x's type, its median
        # the MAD (diagnostics' kernel, in x's type) and the kink level's median with it
        assert float(_sorted_mad(x)) == mad
        assert im._kink_level_sorted(x) == np.float64(dtype(med)) + 10 * 1.4826 * np.float64(dtype(mad)) + 1e-12
        assert np.median(x) == med and np.median(np.abs(x - dtype(med))) == mad


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_template_pass_is_its_kernels_and_the_numpy_masks(dtype):
    rng = np.random.default_rng(13)
    fs = 20_000.0
    for period in (200.0, 145.67, 28.6):
        t = np.arange(10_810) / fs
        v = (100 + 100 * np.sin(2 * np.pi * t * fs / period)).astype(dtype)
        v[6000:] *= dtype(0.5)                                # a drive change
        i = (np.round(np.diff(v, prepend=v[0]) * 1e3) * 1e-6).astype(dtype)   # quantised
        i[4000] += dtype(1e-3)
        for x in (i, np.full(v.size, dtype(2e-6)), np.zeros(v.size, dtype)):
            r, spread, full, rv, d2, a_rv, a_r, d2_sub = im._template_pass(x, v, period)
            r0, (q0, sp0), f0 = ref_template_residual(x, period)
            rv0, _, f1 = ref_template_residual(v, period, spread=False, step=im._V_STEP)
            np.testing.assert_array_equal(r, r0)
            want_spread = np.zeros(r0.size, dtype=dtype)
            want_spread[q0:q0 + sp0.size] = sp0
            np.testing.assert_array_equal(spread, want_spread)
            np.testing.assert_array_equal(rv, rv0)
            assert full == (f0 and f1)
            np.testing.assert_array_equal(d2, np.abs(np.diff(np.diff(v))))
            np.testing.assert_array_equal(a_rv, np.abs(rv[::max(1, rv.size // 4096)]))
            np.testing.assert_array_equal(a_r, np.abs(r[::max(1, r.size // 4096)]))
            np.testing.assert_array_equal(d2_sub, d2[::max(1, d2.size // 4096)])
            # the drive-change mask as numpy built it
            ptp = float(v.max()) - float(v.min())
            sv = 1.4826 * _median_of_scratch(np.abs(rv[::max(1, rv.size // 4096)]))
            level = 6 * sv + 1e-9 * ptp
            for lev in (level, 0.0, 1e30):
                bad_s = np.abs(rv) > lev
                want = np.zeros(v.size, dtype=bool)
                reach = int(2 * period) + im._V_STEP - 1
                if bad_s.any():
                    want[::im._V_STEP] = bad_s
                    want = ref_dilate(want, reach)
                np.testing.assert_array_equal(im._v_mismatch(rv, dtype(lev), v.size, reach), want)
    short = np.arange(40, dtype=dtype)                        # a very short span, 5 cycles of 8
    r, spread, full, *_ = im._template_pass(short, short, 8.0)
    np.testing.assert_array_equal(r, ref_template_residual(short, 8.0)[0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_kept_abs_is_the_numpy_span_subsample(dtype):
    rng = np.random.default_rng(14)
    for m in (16, 40, 4096, 8191, 8192, 10_810, 25_000, 40_000):
        r = (rng.standard_normal(m) * 1e-4).astype(dtype)
        for mask in (np.zeros(m, bool), np.ones(m, bool), rng.random(m) < 0.3, rng.random(m) < 0.999,
                     np.repeat(rng.random(-(-m // 700)) < 0.4, 700)[:m]):
            mask = np.ascontiguousarray(mask)
            n_good, got = im._kept_abs(r, mask)
            assert n_good == m - int(np.count_nonzero(mask))
            step = max(1, n_good // 4096)
            sub = r[::step][~mask[::step]]                     # detect()'s numpy subsample
            np.testing.assert_array_equal(got, np.abs(sub[::max(1, sub.size // 4096)]))
            if sub.size:
                assert im._sigma_of_abs(got) == 1.4826 * _median_of_scratch(np.abs(sub[::max(1, sub.size // 4096)]))
            if dtype == np.float32:                # detect()'s one call for both
                for block in (64, 800, m):
                    n2, got2, rows, cnt = im._kept_rows(r, mask, block)
                    rows0, cnt0 = im._block_rows(r, mask, block)
                    assert n2 == n_good
                    np.testing.assert_array_equal(got2, im._kept_abs(r, mask)[1])   # (got: partitioned)
                    np.testing.assert_array_equal(rows, rows0)
                    np.testing.assert_array_equal(cnt, cnt0)
                    np.testing.assert_array_equal(im._sigma_of_rows(rows, cnt, 7e-5, 1e-18),
                                                  np.maximum(ref_block_sigma(r, mask, block, 7e-5), 1e-18))


def test_detect_rejects_a_mains_wave_or_a_window_that_is_not_finite():
    # _enter's checks through detect(): a mains wave with a NaN is no mains wave (the
    # detector fits its own, as without one); a window with a NaN or an inf has no events
    # and leaves no context.
    fs = 20_000.0
    t = np.arange(30_000) / fs
    v = 100 + 100 * np.sin(2 * np.pi * 100 * t)
    i = 1e-4 * 2 * np.pi * 100 * np.cos(2 * np.pi * 100 * t) + 2e-6 * np.sin(2 * np.pi * 50 * t)
    i = i + 2e-5 * np.random.default_rng(15).standard_normal(t.size)
    i[[4_000, 17_000, 26_000]] += 1e-3
    mains = np.full(10_000, 1e-7)
    mains[123] = np.nan
    for bad in (None, mains):
        st, out = im.ImpactState(), []
        for w in range(3):
            sl = slice(w * 10_000, (w + 1) * 10_000)
            ev, st = im.detect(v[sl], i[sl], fs, st, t0_ns=int(w * 5e8), mains_a=bad)
            out.append((ev, st.noise_a))
        if bad is None:
            want = out
    assert out == want and sum(len(e) for e, _ in out) == 3
    for x in (np.nan, np.inf):
        st = im.ImpactState()
        ev, st = im.detect(v[:10_000], i[:10_000], fs, st, t0_ns=0)
        vw = v[10_000:20_000].copy()
        vw[77] = x
        ev, st2 = im.detect(vw, i[10_000:20_000], fs, st, t0_ns=int(5e8))
        assert ev == [] and st2.tail_end_ns is None and st2.noise_a is None


def test_order_keys_order_as_the_floats():
    # _enter's extremes as integer keys: their order is the floats' order (-0 below +0), the
    # map is its own inverse, and a NaN of either sign lies beyond ±inf.
    x = np.array([-np.inf, -1e308, -1.5, -5e-324, -0.0, 0.0, 5e-324, 2.0**-1022, 1.0, 1e308, np.inf])
    k = np.array([im._order_key(b) for b in x.view(np.int64)])
    assert np.all(np.diff(k) > 0)
    assert [im._from_key(c) for c in k] == x.tolist()
    nan_keys = [im._order_key(b) for b in np.array([np.nan, -np.nan]).view(np.int64)]
    assert max(nan_keys) > k[-1] and min(nan_keys) < k[0]
    for dtype in (np.float32, np.float64):
        out = np.empty(x.size, dtype)
        hi, lo = im._keys_copy(x, out)
        assert (im._from_key(hi), im._from_key(lo)) == (np.inf, -np.inf)
        with np.errstate(over="ignore"):             # ±1e308 to float32: ±inf, as the kernel
            np.testing.assert_array_equal(out, x.astype(dtype))
    assert im._keys_copy(np.zeros(0), np.zeros(0)) == (np.iinfo(np.int64).min, np.iinfo(np.int64).max)
