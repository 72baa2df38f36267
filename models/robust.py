"""Robust statistics on numpy arrays: what the estimators use against spikes and outliers.

The median absolute deviation gives a noise level that a few impacts or a drop-out do not
move (Hampel's estimator: σ ≈ 1.4826·MAD for Gaussian noise), and :func:`runs` finds the
spans where a condition holds, the shape of a drop-out or of an impact.

>>> rng = np.random.default_rng(0)
>>> x = rng.standard_normal(10_000); x[::100] = 50.0     # 1 % huge outliers
>>> round(mad_sigma(x), 2), round(float(np.std(x)), 1)    # the std is ruined, the MAD is not
(1.02, 5.1)
>>> runs(np.array([0, 1, 1, 0, 1, 1, 1], bool))
(array([1, 4]), array([3, 7]))
"""

from __future__ import annotations

import numpy as np

MAD_TO_SIGMA = 1.4826  # 1/Φ⁻¹(3/4): the MAD of Gaussian noise is 0.6745 σ


def mad_sigma(x: np.ndarray, center: float | None = None) -> float:
    """Robust standard deviation: 1.4826 · median |x − median(x)| (0 for an empty array)."""
    if x.size == 0:
        return 0.0
    c = float(np.median(x)) if center is None else center
    return MAD_TO_SIGMA * float(np.median(np.abs(x - c)))


def diff_sigma(x: np.ndarray) -> float:
    """Noise level of a signal from its first differences (blind to a slow waveform under it):
    the MAD σ of ``diff(x)`` over √2, for white noise exactly its σ."""
    if x.size < 3:
        return 0.0
    return mad_sigma(np.diff(x), 0.0) / np.sqrt(2.0)


def white_sigma(x: np.ndarray, max_n: int = 4096) -> float:
    """White noise σ of a signal with slopes and corners under it (a resistive current's
    ramps, a capacitor whose C grows with V): the k-th differences of white noise have
    variance C(2k, k)·σ², and a smooth waveform's share of them falls with each order;
    the least of the MAD estimates from orders 2 and 3, over a contiguous stretch of at
    most ``max_n`` samples (thinning would bring the waveform back).

    >>> t = np.arange(4000); ramp = np.abs((t % 400) - 200) * 0.05   # steep ramps, sharp corners
    >>> x = ramp + 0.01 * np.random.default_rng(1).standard_normal(t.size)
    >>> round(white_sigma(x), 3), round(float(diff_sigma(x)), 3)   # the first differences hold the slope
    (0.01, 0.052)
    """
    d, best = np.asarray(x[:max_n], dtype=np.float64), np.inf
    for k, norm in ((1, 2.0), (2, 6.0), (3, 20.0)):
        d = np.diff(d)
        if k >= 2 and d.size:
            best = min(best, mad_sigma(d, 0.0) / np.sqrt(norm))
    return float(best) if np.isfinite(best) else 0.0


def thin(x: np.ndarray, max_n: int) -> np.ndarray:
    """Every k-th sample, so that at most about ``max_n`` are left (a view, no copy)."""
    step = max(1, x.size // max_n)
    return x[::step]


def runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of each run of True in ``mask``."""
    if mask.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    edges = np.diff(mask.astype(np.int8), prepend=0, append=0)
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def dilate(mask: np.ndarray, width: int) -> np.ndarray:
    """``mask`` widened by ``width`` samples on both sides of every True run."""
    if width <= 0 or not mask.any():
        return mask
    starts, ends = runs(mask)
    marks = np.zeros(mask.size + 1, np.int32)
    np.add.at(marks, np.maximum(starts - width, 0), 1)
    np.add.at(marks, np.minimum(ends + width, mask.size), -1)
    return np.cumsum(marks[:-1]) > 0
