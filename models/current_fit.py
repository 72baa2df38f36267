"""The one fit of a window's current to the lossy-capacitor model, and what it leaves out.

The actuator is a capacitor with losses (thesis eq. 3.10, ch. 3; docs/physics.md)::

    i = C·dV/dt + G·(V − V̄) + I0 + mains pickup

fitted by least squares over the window's samples: ``C`` the effective (large-signal)
capacitance, ``G`` the in-phase conductance (dielectric loss and leakage), ``I0`` the
current's offset (DC leakage under a bias, and the sensor's offset), and a sine and
cosine per mains frequency for the pickup. Every other estimator reads these numbers, so
the fit leaves out what is not the capacitor:

- **drop-outs** (an intermittent wire): spans of at least ``dropout_min_s`` where the
  model expects a large current and the measured one is under ``silent_frac`` of it
  (the current is exactly zero there, docs/physics.md). Fitted over, they read as a
  lower C, a cooling;
- **spikes** (impacts, the direct piezoelectric effect's charge pulses): residuals
  beyond ``spike_sigma`` robust sigmas, and a few samples around them;
- **waveform corners**, where the sampled derivative is not the current's (a triangle's
  tips): samples whose second difference of V is over half of the largest first one.

The current is smoothed by the 3-tap kernel (1/6, 2/3, 1/6), whose response matches the
central difference's on V to second order, so the sampled derivative does not bias C. A
mains column that a drive harmonic makes collinear with dV/dt or V (a 50 Hz drive) is
dropped. The voltage's own noise, measured from its higher differences, makes dV/dt noisy;
uncorrected, that dilutes C (errors in the regressor: 8 % low for a bender driven at
1 Hz, half a cycle per window), so the normal matrix is corrected for it. The standard
error of C comes from the residual and the normal matrix.

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 100 * t)
>>> i = 1e-6 * 2e4 * np.pi * np.cos(2 * np.pi * 100 * t) + 3e-3 * np.sin(2 * np.pi * 50 * t)  # 1 µF, mains
>>> i[3000:3400] = 0.0                                            # a 20 ms drop-out
>>> m = fit_current(v, i, fs)
>>> round(m.c_f * 1e6, 4), round(m.mains_a * 1e3, 2), m.dropout_starts.tolist(), m.dropout_ends.tolist()
(1.0, 3.0, [3000], [3400])
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from piezowatch.models.robust import diff_sigma, dilate, mad_sigma, runs, thin

DEFAULTS = {"mains_hz": [50.0, 60.0], "silent_frac": 0.2, "dropout_min_s": 0.005, "spike_sigma": 6.0}


@dataclass(frozen=True)
class CurrentModel:
    """The fit of one window (arrays cover the samples ``[1, n-1)``: interior samples)."""

    c_f: float | None             # effective capacitance
    c_sigma_f: float | None       # its standard error
    g_s: float | None             # in-phase conductance
    i0_a: float | None            # current offset
    mains_a: float                # amplitude of the pickup removed
    noise_a: float                # robust noise of the residual
    v_noise_v: float              # noise of the voltage (from its second differences)
    residual: np.ndarray          # measured − fitted, smoothed current (interior samples)
    used: np.ndarray              # samples the final fit used
    dropout_starts: np.ndarray    # sample indices (of the window) of the drop-outs
    dropout_ends: np.ndarray
    mains: np.ndarray             # the fitted pickup (interior samples)


@functools.lru_cache(maxsize=64)
def _mains_table(n: int, fs: float, hz: float) -> np.ndarray:
    """cos and sin of ``hz`` over ``n`` samples from phase 0; a window's own phase is a
    rotation of the pair, which a least-squares fit of both absorbs."""
    w = 2 * np.pi * hz / fs * np.arange(n)
    table = np.vstack([np.cos(w), np.sin(w)])
    table.setflags(write=False)
    return table


def _columns(v: np.ndarray, fs: float, mains_hz: tuple[float, ...]) -> tuple[np.ndarray, list[float]]:
    """Design matrix rows: dV/dt, V − V̄, 1, and per mains frequency cos and sin (interior samples)."""
    n = v.size - 2
    dv = (v[2:] - v[:-2]) * (0.5 * fs)
    vc = v[1:-1] - float(np.mean(v))
    rows = [dv, vc, np.ones(n)]
    kept = []
    for hz in mains_hz:
        if 0 < hz < fs / 2:
            table = _mains_table(n, fs, float(hz))
            if _independent(table, dv, vc):
                rows += [table[0], table[1]]
                kept.append(hz)
    return np.vstack(rows), kept


def _independent(table: np.ndarray, dv: np.ndarray, vc: np.ndarray) -> bool:
    """A mains pair nearly collinear with the drive (a harmonic at the mains frequency) would
    take the capacitive current for pickup: keep it only when it correlates little."""
    for x in (dv, vc):
        nx = float(x @ x)
        if nx == 0:
            continue
        for row in table:
            if (float(row @ x)) ** 2 > 0.1 * nx * float(row @ row):
                return False
    return True


def _solve(x: np.ndarray, y: np.ndarray, used: np.ndarray | None, noise_var: np.ndarray):
    """Least squares of ``y`` on the rows of ``x`` over ``used``: coefficients and the inverse
    normal matrix. ``noise_var`` (per row) is the variance of the noise in the regressors
    themselves: taken off the normal matrix's diagonal, it undoes their dilution of the
    coefficients (errors in variables, method of moments). It matters for a slow drive,
    where dV/dt is noisy and, over part of a cycle, nearly constant."""
    if used is not None:
        x, y = x[:, used], y[used]
    gram = x @ x.T
    gram[np.diag_indices_from(gram)] -= noise_var * x.shape[1]
    scale = np.sqrt(np.abs(np.diag(gram)))
    scale[scale == 0] = 1.0
    try:
        inv = np.linalg.inv(gram / np.outer(scale, scale)) / np.outer(scale, scale)
    except np.linalg.LinAlgError:
        return None, None
    if not np.all(np.isfinite(inv)) or inv[0, 0] <= 0:
        return None, None
    return inv @ (x @ y), inv


def _noise_of(v: np.ndarray) -> float:
    """White noise σ of ``v``: the k-th differences of white noise have variance C(2k, k)·σ²,
    and a waveform's share of them falls with each order (by ω·dt); the least of the
    estimates from orders 2 to 4 is the noise's (a sine's curvature is no noise)."""
    d, best = v, np.inf
    for k, norm in ((1, 2.0), (2, 6.0), (3, 20.0), (4, 70.0)):
        d = np.diff(d)
        if k >= 2:
            best = min(best, mad_sigma(thin(d, 4096), 0.0) / np.sqrt(norm))
    return float(best)


def _smooth3(i: np.ndarray) -> np.ndarray:
    return (i[:-2] + 4.0 * i[1:-1] + i[2:]) * (1.0 / 6.0)


def _silent(i_meas: np.ndarray, expected: np.ndarray, noise: float, frac: float, min_len: int):
    """Drop-out spans: the model expects current (beyond 5 noise sigmas and a fifth of its
    mean) and almost none comes. Samples where little is expected (a sine's slope turning, a
    triangle's corner) say nothing: they take the state of the one before."""
    mag = np.abs(expected)
    big = mag > max(5.0 * noise, 0.2 * float(np.mean(mag)), 1e-30)
    quiet = np.abs(i_meas) < frac * mag
    state = np.where(big, np.where(quiet, 1, -1), 0)
    idx = np.where(state != 0, np.arange(state.size), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = state[idx] == 1
    starts, ends = runs(filled)
    keep = (ends - starts) >= min_len
    return starts[keep], ends[keep]


def _corners(v: np.ndarray, dv: np.ndarray, fs: float) -> np.ndarray | None:
    """Waveform corners: the central difference straddles two slopes there. Above the noise
    only: leaving samples out for their noise would bias the fit (they are the noisy ones)."""
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    corner = np.abs(d2) > max(0.5 * float(np.max(np.abs(dv))) / fs, 8.0 * mad_sigma(thin(d2, 4096), 0.0))
    return dilate(corner, 1) if corner.any() else None


def _screening_c(y: np.ndarray, dv: np.ndarray) -> float:
    """A first C that drop-outs cannot bias: the median of i/(dV/dt) where the slope is steep
    (a least-squares fit over drop-outs reads C low, and its residual everywhere)."""
    steep = np.abs(dv) > 0.3 * float(np.max(np.abs(dv)))
    return float(np.median(y[steep] / dv[steep])) if steep.any() else 0.0


def _empty_model() -> CurrentModel:
    empty = np.zeros(0, np.int64)
    return CurrentModel(None, None, None, None, 0.0, 0.0, 0.0, np.zeros(0), np.zeros(0, bool), empty, empty, np.zeros(0))


def fit_current(v: np.ndarray, i: np.ndarray, fs: float, mains_hz=(50.0, 60.0), silent_frac: float = 0.2,
                dropout_min_s: float = 0.005, spike_sigma: float = 6.0) -> CurrentModel:
    """Fit the window's current (module docstring); C is None when dV/dt carries no signal."""
    if v.size < 8:
        return _empty_model()
    x, kept = _columns(v, fs, tuple(mains_hz))
    y, dv = _smooth3(i), x[0]
    v_noise = _noise_of(v)
    noise_var = np.zeros(x.shape[0])
    noise_var[0], noise_var[1] = v_noise ** 2 * fs * fs / 2.0, v_noise ** 2
    screen = _screening_c(y, dv) * dv
    # The offset is the median of what the screening model leaves: neither the median nor
    # the mean current is the offset over a partial cycle (a 5 Hz drive's 2.5 cycles per
    # window: the mean holds C·ΔV over the window, 12 % of the peak current there).
    starts, ends = _silent(y - float(np.median(y - screen)), screen, diff_sigma(i[:8192]),
                           silent_frac, max(int(dropout_min_s * fs), 2))
    used = np.ones(y.size, bool)
    corner = _corners(v, dv, fs)
    if corner is not None:
        used &= ~corner
    for a, b in zip(starts, ends):
        used[max(a - 1, 0):b + 1] = False
    coef, cov = _solve(x, y, used, noise_var)
    if coef is None:
        return _empty_model()
    resid = y - coef @ x
    # A noise-free current (a synthetic one) has no noise to count spikes against: then its
    # rms sets the scale of what is no spike.
    noise = max(mad_sigma(thin(resid[used], 4096), 0.0), 1e-4 * float(np.sqrt(np.mean(y * y))), 1e-30)
    spikes = used & (np.abs(resid) > spike_sigma * noise)
    if spikes.any():
        used &= ~dilate(spikes, 3)
        better = _solve(x, y, used, noise_var)
        if better[0] is not None:
            coef, cov = better
            resid = y - coef @ x
    return _model(coef, cov, x, kept, resid, used, v_noise, starts, ends)


def _model(coef, cov, x, kept, resid, used, v_noise, starts, ends) -> CurrentModel:
    """The fit's numbers: C with its standard error from the residual, the pickup's amplitude."""
    m = int(used.sum())
    s2 = float(resid[used] @ resid[used]) / max(m - x.shape[0], 1)
    dv = x[0][used]
    c_f = float(coef[0]) if float(dv @ dv) > 0 else None
    c_sigma = float(np.sqrt(max(cov[0, 0] * s2, 0.0))) if c_f is not None else None
    amp = [float(np.hypot(coef[3 + 2 * k], coef[4 + 2 * k])) for k in range(len(kept))]
    mains = coef[3:] @ x[3:] if kept else np.zeros(x.shape[1])
    return CurrentModel(c_f, c_sigma, float(coef[1]), float(coef[2]), float(sum(amp)),
                        mad_sigma(thin(resid[used], 4096), 0.0), v_noise, resid, used, starts + 1, ends + 1, mains)


@functools.lru_cache(maxsize=16)
def _mains_design(n: int, fs: float, mains_hz: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A sine and cosine per frequency below Nyquist and an offset over ``n`` samples, and
    the inverse of their normal matrix."""
    x = np.vstack([_mains_table(n, fs, float(hz)) for hz in mains_hz if 0 < hz < fs / 2] + [np.ones((1, n))])
    return x, np.linalg.pinv(x @ x.T)


def fit_mains(i: np.ndarray, fs: float, mains_hz) -> np.ndarray:
    """The mains pickup in ``i`` by least squares (where no capacitor fit gave one)."""
    x, inv = _mains_design(i.size, fs, tuple(mains_hz))
    return (inv @ (x @ i))[:-1] @ x[:-1]
