"""The compiled kernels of the features stage against the numpy rules they replaced.

Each reference below is the numpy code the kernel replaced, kept here only as the
definition the kernel must reproduce: exactly (segmentation, ranges, order statistics)
or to rounding (sums taken in another order).
"""

from __future__ import annotations

import numpy as np
import pytest

from piezowatch.models.cycles import _segment, per_cycle_range, ranges_padded, select_kth
from test_features import FS, actuator

# --- numpy references -------------------------------------------------------------------

_OFFS = np.arange(4)


def _med3(a, b, c):
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def _majority(x):
    a, b, c = x[:-2], x[1:-1], x[2:]
    return (a & b) | (c & (a | b))


def segment_reference(v, fs, hysteresis_frac=0.1, min_vpp_v=1.0):
    """The vectorised segmentation (bounds, crossings, mid, half) the kernel replaced."""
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
