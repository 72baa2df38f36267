"""Drive-cycle segmentation from the voltage, for any periodic drive.

The self-heating estimators (thesis ch. 6, "Influence of self-heating on the
current", Table 1) compare the current cycle by cycle, so a window is cut
into complete drive cycles first. A cycle starts at each rising crossing of
the voltage's mid level (half-way between its robust low and high levels);
hysteresis of ``hysteresis_frac`` of the half-amplitude keeps noise from
making false crossings, and a 3-sample median filter removes isolated
spikes before the thresholds are applied. Crossing times are interpolated to
a fraction of a sample, so the frequency is exact to ~1e-5 over a 0.5 s
window. Works for triangle, sine, square, trapezoid, unipolar or bipolar
drives: any waveform crossing its mid level once upwards per period.

Parameters: ``hysteresis_frac`` (0.1), ``min_vpp_v`` (below it there is no
drive, 1 V).

>>> import numpy as np
>>> fs = 20_000.0
>>> t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 123.0 * t)     # unipolar 0..200 V sine
>>> seg = segment_cycles(v, fs)
>>> seg.n_cycles, round(seg.drive_hz, 3)
(60, 123.0)
>>> segment_cycles(np.full(1000, 50.0), fs).n_cycles     # DC: no drive cycles
0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezowatch.models.jit import kernel


@dataclass(frozen=True)
class Cycles:
    """Complete drive cycles of one window.

    ``bounds`` are sample indices; cycle k spans ``[bounds[k], bounds[k+1])``.
    ``crossings_s`` are the interpolated rising mid-level crossings (seconds
    from the window's first sample), one more than there are cycles.
    """

    bounds: np.ndarray        # int64, n_cycles + 1 (empty when no cycle)
    crossings_s: np.ndarray   # float64, same length
    mid_v: float
    half_amp_v: float

    @property
    def n_cycles(self) -> int:
        return max(int(self.bounds.size) - 1, 0)

    @property
    def periods_s(self) -> np.ndarray:
        return np.diff(self.crossings_s)

    @property
    def drive_hz(self) -> float | None:
        if self.n_cycles < 1:
            return None
        return float(self.n_cycles / (self.crossings_s[-1] - self.crossings_s[0]))


_EMPTY = np.zeros(0, dtype=np.int64)


@kernel
def select_kth(a, k):
    """The k-th smallest of ``a`` (0-based; ``a`` is overwritten, its order afterwards
    unspecified): the value ``np.partition(a, k)[k]`` gives, exactly. Quickselect with a
    pseudo-random pivot (fixed seed: deterministic; a drive's samples come in order) whose
    passes have no data-dependent branch: a count of the values below and equal to the
    pivot, then a compaction of the side holding rank k to the front. Comparisons that
    branch (Hoare's scheme) mispredict often on a noisy signal (which side a sample falls
    on is random from one sample to the next), and quantised samples (many equal values) end at the first pivot of their value.

    >>> float(select_kth(np.array([5.0, 1.0, 4.0, 2.0, 3.0]), 1))
    2.0
    """
    n = a.size                                   # a[:n] holds the candidates, k their rank
    seed = 12345
    while n > 1:
        seed = (seed * 1103515245 + 12345) & 0x7FFFFFFF
        p = a[seed % n]
        n_lo = n_eq = 0
        for t in range(n):
            x = a[t]
            n_lo += x < p
            n_eq += x == p
        if k < n_lo:                             # below the pivot: keep those
            j = 0
            for t in range(n):
                x = a[t]
                a[j] = x
                j += x < p
            n = n_lo
        elif k < n_lo + n_eq:
            return p
        else:                                    # above it: keep those, k among them
            j = 0
            for t in range(n):
                x = a[t]
                a[j] = x
                j += x > p
            n = n - n_lo - n_eq
            k -= n_lo + n_eq
    return a[0]


@kernel
def select_extreme(x, k, largest):
    """The k-th smallest (``largest``: k-th largest) of ``x``, 0-based, exactly, for a small k
    (a percentile near either end), ``x`` untouched: one pass keeping the k + 1 most extreme
    values in a heap, a value entering it only when it beats the heap's least extreme. A
    kernel, and cheaper than a selection of the whole array: after a drive's first cycle
    few values enter.

    >>> float(select_extreme(np.array([5.0, 1.0, 4.0, 2.0, 3.0]), 1, True))
    4.0
    """
    sign = -1.0 if largest else 1.0
    h = k + 1
    heap = np.empty(h)                           # max-heap of sign * x: the root leaves first
    for q in range(h):
        heap[q] = sign * x[q]
    for q in range(h // 2 - 1, -1, -1):
        _sift_down(heap, q, h)
    q = h
    while q + 8 <= x.size:
        # A block of 8 is looked at value by value only when its least extreme beats the
        # root: most blocks are passed over by one comparison (a branch-free minimum first).
        b = sign * x[q]
        for r in range(q + 1, q + 8):
            b = min(b, sign * x[r])
        if b < heap[0]:
            for r in range(q, q + 8):
                y = sign * x[r]
                if y < heap[0]:
                    heap[0] = y
                    _sift_down(heap, 0, h)
        q += 8
    for r in range(q, x.size):
        y = sign * x[r]
        if y < heap[0]:
            heap[0] = y
            _sift_down(heap, 0, h)
    return sign * heap[0]


@kernel
def _sift_down(heap, q, h):
    y = heap[q]
    while True:
        c = 2 * q + 1
        if c >= h:
            break
        if c + 1 < h and heap[c + 1] > heap[c]:
            c += 1
        if heap[c] <= y:
            break
        heap[q] = heap[c]
        q = c
    heap[q] = y


@kernel
def _med3(a, b, c):
    """The median of a, b and c: max(min(a, b), min(max(a, b), c))."""
    return max(min(a, b), min(max(a, b), c))


@kernel
def _med3_at(v, k):
    """The 3-sample median of ``v`` at k, ``v`` padded by its end values (the median of (a, a, b)
    is a: the ends are kept)."""
    n = v.size
    a = v[k - 1] if k > 0 else v[0]
    b = v[k]
    c = v[k + 1] if k < n - 1 else v[n - 1]
    return _med3(a, b, c)


_HIGH, _LOW, _NEG = 1, 2, 4                      # above mid + h, below mid - h, at or below mid


@kernel
def _level_code(x, up_v, down_v, mid_v):
    return np.uint8((x > up_v) | ((x < down_v) << 1) | ((x <= mid_v) << 2))


@kernel("Tuple((int64[::1], float64[::1], float64, float64))(float64[::1], float64, float64, float64)")
def _segment_kernel(v, sample_rate_hz, hysteresis_frac, min_vpp_v):
    """Rising mid-level crossings of the 3-sample median of ``v`` [V]: (cycle bounds [samples],
    crossings [s], mid [V], half amplitude [V]); bounds empty when there is no drive.

    A kernel because the hysteresis is a state machine: a pass coding each sample's level
    (above, below the thresholds, at or below mid) and a scan of the changes of that code
    carry it, where numpy needed a dozen passes of masks, run starts and searches to emulate
    it. The median is taken sample by sample, never stored (spikes cannot cross both
    thresholds).
    """
    n = v.size
    # The levels from every st-th median sample (all of them below 8192 samples, else 4096 to
    # 6144 of them): the subsample's 0.5 and 99.5 percentiles, an estimate of the whole
    # window's (exact when st is 1) at a fraction of the selection's cost.
    st = max(1, n // 4096)
    sub = np.empty((n + st - 1) // st)
    for s in range(sub.size):
        sub[s] = _med3_at(v, s * st)
    k_lo, k_hi = int(0.005 * (sub.size - 1)), int(0.995 * (sub.size - 1))
    lo = select_extreme(sub, k_lo, False)
    hi = select_extreme(sub, sub.size - 1 - k_hi, True)
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    if hi - lo < min_vpp_v:
        return np.zeros(0, dtype=np.int64), np.zeros(0), mid, half
    h = hysteresis_frac * half
    up_v, down_v = mid + h, mid - h
    code = np.empty(n, dtype=np.uint8)
    code[0] = _level_code(_med3_at(v, 0), up_v, down_v, mid)
    for k in range(1, n - 1):                    # no end clamps inside: no branch, vectorisable
        code[k] = _level_code(_med3(v[k - 1], v[k], v[k + 1]), up_v, down_v, mid)
    code[n - 1] = _level_code(_med3_at(v, n - 1), up_v, down_v, mid)
    # An edge: the first sample above mid + h after the last sample beyond a threshold was
    # below mid - h (the state before the first such sample is unknown). The cycle starts
    # after the last sample at or below mid before the edge (j: one exists, as a low sample
    # precedes every edge), at the interpolated crossing of j and j + 1 (0 <= frac < 1); of
    # bounds one sample apart the first is kept.
    bounds = np.empty(n // 2 + 2, dtype=np.int64)
    cross = np.empty(n // 2 + 2)
    n_edges = n_kept = 0
    last_low = False                             # the last threshold passed was the low one
    j = -1
    prev_bound = -2
    was = code[0]
    for k in range(1, n):
        now = code[k]
        if now == was:
            continue
        if (was & _NEG) and not (now & _NEG):
            j = k - 1
        if (was & _LOW) and not (now & _LOW):    # a low run ended at k - 1
            last_low = True
        if (now & _HIGH) and not (was & _HIGH):  # a high run starts at k
            if last_low:
                x0, x1 = _med3_at(v, j) - mid, _med3_at(v, j + 1) - mid
                frac = min(max(-x0 / (x1 - x0), 0.0), 1.0)
                b = j + 1
                if b - prev_bound > 1:          # prev_bound starts at -2: the first is kept
                    bounds[n_kept] = b
                    cross[n_kept] = (j + frac) / sample_rate_hz
                    n_kept += 1
                prev_bound = b
                n_edges += 1
            last_low = False
        was = now
    if n_edges < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0), mid, half
    return bounds[:n_kept].copy(), cross[:n_kept].copy(), mid, half


HYSTERESIS_FRAC = 0.1                            # of the half-amplitude (module docstring)


def segment_cycles(voltage_v: np.ndarray, sample_rate_hz: float, hysteresis_frac: float = HYSTERESIS_FRAC,
                   min_vpp_v: float = 1.0) -> Cycles:
    """Cut ``voltage_v`` into complete cycles at its rising mid-level crossings."""
    v = np.ascontiguousarray(voltage_v, dtype=np.float64)
    # A finite sum means finite samples (an overflow of huge samples falls back to the exact test).
    if v.size < 8 or not (np.isfinite(v.sum()) or np.all(np.isfinite(v))):
        return Cycles(_EMPTY, np.zeros(0), float("nan"), 0.0)
    return _segment(v, sample_rate_hz, hysteresis_frac, min_vpp_v)


def _segment(v: np.ndarray, sample_rate_hz: float, hysteresis_frac: float, min_vpp_v: float) -> Cycles:
    """:func:`segment_cycles` of a contiguous float64 array known finite, of at least 8 samples."""
    bounds, cross, mid, half = _segment_kernel(v, float(sample_rate_hz), float(hysteresis_frac),
                                               float(min_vpp_v))
    return Cycles(bounds, cross, mid, half)


@kernel("float64[::1](float64[::1], int64[::1], int64)")
def ranges_padded(y, bounds, pad):
    """Peak-to-peak of ``y`` padded by ``pad`` copies of y[0] in front and of y[-1] behind, in
    each cycle ``[bounds[k], bounds[k+1])`` of the padded array (an index t of it is
    y[clip(t - pad)]), as numpy's ``maximum.reduceat - minimum.reduceat`` over the clipped
    starts gives it (a start not below the next one: that sample alone).

    A kernel because it is one pass over the cycles' samples for both extremes, where the
    reductions made two and the padding a copy.
    """
    nc = bounds.size - 1
    out = np.zeros(max(nc, 0))
    if nc < 1:
        return out
    last = y.size - 1
    end = min(max(bounds[nc] - 1 - pad, 0), last) + 1
    s = min(max(bounds[0] - pad, 0), last)
    for k in range(nc):
        e = end if k == nc - 1 else min(max(bounds[k + 1] - pad, 0), last)
        # 4 interleaved extremes of each (4 independent comparisons per step, not one chain;
        # the extremes of a finite set do not depend on the order).
        h0 = h1 = h2 = h3 = l0 = l1 = l2 = l3 = y[s]
        t = s + 1
        while t + 4 <= e:
            x0, x1, x2, x3 = y[t], y[t + 1], y[t + 2], y[t + 3]
            h0, h1, h2, h3 = max(h0, x0), max(h1, x1), max(h2, x2), max(h3, x3)
            l0, l1, l2, l3 = min(l0, x0), min(l1, x1), min(l2, x2), min(l3, x3)
            t += 4
        while t < e:
            h0, l0 = max(h0, y[t]), min(l0, y[t])
            t += 1
        out[k] = max(max(h0, h1), max(h2, h3)) - min(min(l0, l1), min(l2, l3))
        s = e
    return out


def per_cycle_range(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Peak-to-peak of ``x`` in each cycle ``[bounds[k], bounds[k+1])`` (:func:`ranges_padded`
    without padding).

    >>> per_cycle_range(np.array([0., 2., 1., 5., 3., 4.]), np.array([0, 3, 6]))
    array([2., 2.])
    """
    return ranges_padded(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(bounds, dtype=np.int64), 0)
