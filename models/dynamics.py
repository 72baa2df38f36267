"""The actuator's dynamics: a second-order transfer function identified from the drive, tracked.

Source: the transfer-function thesis ("Modelling and vibration control of piezoelectric
actuator", docs/physics.md [TF], ch. 1-3): the actuator is a "voltage spring system", a mass,
spring and damper driven by the voltage, whose displacement is identified from
measurements as one second-order transfer function, over-damped for their stack:

    V -> d:   G_d(s) = g·ω0² / (s² + 2ζω0·s + ω0²)                              (thesis)

The monitor has the current, not the displacement, so the same mechanical branch is read
through the electrical admittance (the Butterworth-Van Dyke equivalent circuit: the clamped
capacitance C0 in parallel with the motional branch, whose charge follows G_d):

    V -> I:   Y(s) = G0 + G1·ω + s·C0 + s·Cm·ω0² / (s² + 2ζω0·s + ω0²)

a second-order transfer function from V to the charge (``C0 + Cm`` its static gain), with
the losses as a conductance (``G0``, ``G1·ω``: constant and constant-tan δ). Both are
fitted to the drive's harmonics (the features' drive frequency and its multiples up to
0.4 fs, Hann-weighted projections of each window): ω0 and ζ by
``scipy.optimize.least_squares``, the rest by linear least squares at each (ω0, ζ); the
transfer function is a ``scipy.signal`` one (:func:`transfer_function`). A drive rich in
harmonics (a triangle, a trapezoid) or several drive frequencies are needed: a pure sine
gives one point of Y, which no resonance fits; then nothing is identified (None).

**Tracking.** Each ``block_s`` of steady drive gives one identification of f0 and ζ with
its standard error (from the Jacobian); the first ``learn`` identifications (or the
calibrated ``dynamics`` parameters, ``--params``) are the baseline, its spread their
scatter. ``resonance_shift_z``, the larger of the f0 and ζ drifts in units of the spread
(with a floor of ``floor_f0_frac`` and ``floor_zeta_frac``), is what the rule
``resonance_shift`` reads: a mounting or preload change, or a crack, moves the resonance.

>>> fs, f0, zeta = 20_000.0, 1500.0, 0.3
>>> w = 2 * np.pi * harmonic_freqs(100.0, fs)
>>> y = admittance(w, {"g0": 1e-6, "g1": 0.0, "c0": 1.6e-6, "cm": 0.9e-6}, 2 * np.pi * f0, zeta)
>>> fit = fit_admittance(w, y, np.ones_like(w))
>>> round(fit["f0_hz"], 1), round(fit["zeta"], 3), round(fit["gain"] * 1e6, 2)
(1500.0, 0.3, 2.5)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.calibrated import FitError
from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.models.features import window_features

DEFAULTS: dict[str, Any] = {"block_s": 10.0, "learn": 5, "floor_f0_frac": 0.005, "floor_zeta_frac": 0.05,
                            "max_harmonics": 60, "min_harmonics": 4}


def harmonic_freqs(drive_hz: float, fs: float, max_harmonics: int = 60) -> np.ndarray:
    """The drive's multiples below 0.4 fs (at most ``max_harmonics``)."""
    k = np.arange(1, max_harmonics + 1)
    f = k * drive_hz
    return f[f < 0.4 * fs]


def project(x: np.ndarray, freqs: np.ndarray, fs: float) -> np.ndarray:
    """Complex amplitudes of ``x`` at ``freqs`` (Hann-weighted least squares of one window)."""
    n = x.size
    hann = np.hanning(n)
    xw = (x - np.mean(x)) * hann
    if np.allclose(freqs / freqs[0], np.round(freqs / freqs[0])):
        # harmonics of one frequency: the k-th phasor is the first one's k-th power, by
        # repeated products (an exp per sample once, not per harmonic)
        z1 = np.exp(-2j * np.pi * freqs[0] / fs * np.arange(n))
        ks = np.round(freqs / freqs[0]).astype(int)
        out, zk, k = np.empty(freqs.size, complex), z1.copy(), 1
        for j, kk in enumerate(ks):
            while k < kk:
                zk *= z1
                k += 1
            out[j] = zk @ xw
        return 2.0 * out / np.sum(hann)
    basis = np.exp(-2j * np.pi * np.outer(freqs, np.arange(n) / fs))
    return 2.0 * (basis @ xw) / np.sum(hann)


def _h(w: np.ndarray, w0: float, zeta: float) -> np.ndarray:
    s = 1j * w
    return w0 * w0 / (s * s + 2.0 * zeta * w0 * s + w0 * w0)


def admittance(w: np.ndarray, lin: dict[str, float], w0: float, zeta: float) -> np.ndarray:
    """Y(jω) of the module docstring."""
    s = 1j * w
    return lin["g0"] + lin["g1"] * w + s * lin["c0"] + s * lin["cm"] * _h(w, w0, zeta)


def _columns(w: np.ndarray, w0: float, zeta: float, kind: str) -> np.ndarray:
    s = 1j * w
    if kind == "vi":
        return np.column_stack([np.ones_like(w), w, s, s * _h(w, w0, zeta)]).astype(complex)
    return _h(w, w0, zeta)[:, None]


def _linear(w, y, weight, w0, zeta, kind):
    a = _columns(w, w0, zeta, kind) * weight[:, None]
    b = y * weight
    ar, br = np.vstack([a.real, a.imag]), np.concatenate([b.real, b.imag])
    coef, *_ = np.linalg.lstsq(ar, br, rcond=None)
    return coef, br - ar @ coef


def _start(w: np.ndarray, y: np.ndarray, weight: np.ndarray, kind: str) -> tuple[float, float]:
    """A grid over f0 (within the harmonics' span and beyond) and ζ: the best start."""
    grid_w0 = np.geomspace(w.min() * 0.5, w.max() * 2.0, 40)
    best = (math.inf, w.mean(), 0.5)
    for w0 in grid_w0:
        for zeta in (0.05, 0.15, 0.4, 1.0, 2.5):
            _, r = _linear(w, y, weight, w0, zeta, kind)
            sse = float(r @ r)
            if sse < best[0]:
                best = (sse, w0, zeta)
    return best[1], best[2]


def fit_admittance(w: np.ndarray, y: np.ndarray, weight: np.ndarray, kind: str = "vi") -> dict[str, Any] | None:
    """The second-order fit of ``y`` (Y(jω) for ``kind="vi"``, D/V for ``"vd"``) at ``w``
    [rad/s]: f0, ζ, the static gain, their standard errors and the linear terms."""
    if w.size < DEFAULTS["min_harmonics"]:
        return None
    w0, zeta = _start(w, y, weight, kind)

    def resid(p):
        return _linear(w, y, weight, math.exp(p[0]), math.exp(p[1]), kind)[1]

    from scipy.optimize import least_squares   # here: the stage's per-window work never needs scipy

    sol = least_squares(resid, [math.log(w0), math.log(zeta)], method="lm", x_scale=[0.1, 0.1])
    w0, zeta = math.exp(sol.x[0]), math.exp(sol.x[1])
    coef, r = _linear(w, y, weight, w0, zeta, kind)
    dof = max(r.size - 2 - coef.size, 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * float(r @ r) / dof
        rel = np.sqrt(np.clip(np.diag(cov), 0.0, None))       # of ln w0, ln zeta
    except np.linalg.LinAlgError:
        rel = np.array([math.inf, math.inf])
    gain = float(coef[2] + coef[3]) if kind == "vi" else float(coef[0])
    return {"f0_hz": w0 / (2 * math.pi), "zeta": zeta, "gain": gain, "f0_sigma_hz": w0 / (2 * math.pi) * rel[0],
            "zeta_sigma": zeta * rel[1], "lin": [float(c) for c in coef], "kind": kind}


def within_reach(fit: dict[str, Any] | None, w: np.ndarray) -> bool:
    """A resonance the harmonics can see: f0 within 0.7x the lowest and 1.3x the highest of
    them, known to 20 %. Beyond them a second-order fit is an extrapolation (an actuator
    whose resonance is far above its drive), and no identification."""
    if fit is None or not w.size:
        return False
    f_lo, f_hi = w.min() / (2 * math.pi), w.max() / (2 * math.pi)
    return (0.7 * f_lo <= fit["f0_hz"] <= 1.3 * f_hi and math.isfinite(fit["f0_sigma_hz"])
            and fit["f0_sigma_hz"] < 0.2 * fit["f0_hz"])


def transfer_function(fit: dict[str, Any]) -> "TransferFunction":  # noqa: F821
    """The identified model as a ``scipy.signal`` transfer function: V -> charge for ``vi``
    (``C0 + Cm·H``, the conductances left out), V -> displacement for ``vd``."""
    from scipy.signal import TransferFunction

    w0, zeta = 2 * math.pi * fit["f0_hz"], fit["zeta"]
    den = [1.0, 2.0 * zeta * w0, w0 * w0]
    if fit["kind"] == "vi":
        c0, cm = fit["lin"][2], fit["lin"][3]
        return TransferFunction([c0, c0 * 2.0 * zeta * w0, (c0 + cm) * w0 * w0], den)
    return TransferFunction([fit["gain"] * w0 * w0], den)


# --------------------------------------------------------------------------- harmonics of windows

@dataclass
class Harmonics:
    """Cross-spectra of the drive's harmonics pooled over windows: per frequency [Hz], the
    sums of ``R·conj(V)`` (R the current, or the displacement) and ``|V|²``; JSON-serialisable."""

    bins: dict[str, list[float]]          # "f_hz" -> [re IV*, im IV*, VV*, re DV*, im DV*]
    seconds: float = 0.0
    sample_rate_hz: float = 0.0

    @classmethod
    def empty(cls) -> "Harmonics":
        return cls({}, 0.0)

    def add(self, v: np.ndarray, i: np.ndarray, d: np.ndarray | None, fs: float, drive_hz: float,
            max_harmonics: int = 60) -> None:
        freqs = harmonic_freqs(drive_hz, fs, max_harmonics)
        if freqs.size == 0:
            return
        if fs != self.sample_rate_hz:      # bins of another rate are not comparable: start again
            self.bins, self.seconds, self.sample_rate_hz = {}, 0.0, fs
        vk, ik = project(v, freqs, fs), project(i, freqs, fs)
        dk = project(d, freqs, fs) if d is not None else np.zeros_like(vk)
        keep = np.abs(vk) >= 2e-3 * np.abs(vk[0])     # harmonics the drive has (a triangle: odd ones)
        for f, a, b, c in zip(freqs[keep], vk[keep], ik[keep], dk[keep]):
            acc = self.bins.setdefault(f"{f:.3f}", [0.0] * 5)
            iv, dv = b * np.conj(a), c * np.conj(a)
            acc[0] += float(iv.real); acc[1] += float(iv.imag); acc[2] += float(abs(a) ** 2)  # noqa: E702
            acc[3] += float(dv.real); acc[4] += float(dv.imag)  # noqa: E702
        self.seconds += v.size / fs

    def points(self, kind: str = "vi") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ω [rad/s], the response over V at each, its weight √Σ|V|²). A current sample is
        the charge moved over its sample interval (summed it gives the charge back): its
        response is the instantaneous one times sinc(f/fs), taken off here (6.5 % at 0.2 fs)."""
        if not self.bins:
            return np.zeros(0), np.zeros(0, complex), np.zeros(0)
        f = np.array([float(k) for k in self.bins])
        a = np.array(list(self.bins.values()))
        col = (0, 1) if kind == "vi" else (3, 4)
        y = (a[:, col[0]] + 1j * a[:, col[1]]) / a[:, 2]
        if kind == "vi" and self.sample_rate_hz > 0:
            y = y / np.sinc(f / self.sample_rate_hz)
        order = np.argsort(f)
        return 2 * np.pi * f[order], y[order], np.sqrt(a[order, 2])


def window_harmonics(h: Harmonics, v: np.ndarray, i: np.ndarray, d: np.ndarray | None, fs: float,
                     feat: Any, max_harmonics: int = 60) -> bool:
    """Add one window to ``h`` if its drive is steady with 5 cycles at least; whether it was."""
    if not feat.drive_steady or not feat.drive_hz or feat.n_cycles < 5:
        return False
    h.add(v, i, d, fs, feat.drive_hz, max_harmonics)
    return True


def _segment_blocks(segs: list[Segment], kind: str, block_s: float) -> list[Harmonics]:
    """The segments' 0.5 s windows pooled into blocks of ``block_s`` of steady drive."""
    blocks, h = [], Harmonics.empty()
    for s in segs:
        m = int(0.5 * s.sample_rate_hz)
        for k in range(s.n_samples // m):
            sl = slice(k * m, (k + 1) * m)
            v, i = s.v_v[sl], s.i_a[sl]
            d = s.disp_m[sl] if kind == "vd" and s.disp_m is not None else None
            window_harmonics(h, v, i, d, s.sample_rate_hz, window_features(v, i, s.sample_rate_hz))
            if h.seconds >= block_s:
                blocks.append(h)
                h = Harmonics.empty()
    return blocks + ([h] if h.seconds >= min(0.5 * block_s, 2.0) else [])


def _pooled(blocks: list[Harmonics]) -> Harmonics:
    out = Harmonics.empty()
    for b in blocks:
        for k, acc in b.bins.items():
            tot = out.bins.setdefault(k, [0.0] * 5)
            for j in range(5):
                tot[j] += acc[j]
        out.seconds += b.seconds
    return out


def _fit(segments: list[Segment], held_out_frac: float, kind: str) -> Fit:
    parts = [s.split(held_out_frac) for s in segments]
    blocks = _segment_blocks([a for a, _ in parts], kind, DEFAULTS["block_s"])
    pts = _pooled(blocks).points(kind)
    fit = fit_admittance(*pts, kind=kind) if blocks else None
    if fit is None:
        raise FitError("needs a steady drive rich in harmonics (a triangle, a trapezoid; 5 cycles a window): "
                       "a sine gives one point")
    if not within_reach(fit, pts[0]):
        raise FitError(f"no resonance within the drive's harmonics ({pts[0].min() / 6.283:.0f}.."
                       f"{pts[0].max() / 6.283:.0f} Hz)")
    each = [f for f in (fit_admittance(*b.points(kind), kind=kind) for b in blocks) if f is not None]
    spread_f0 = float(np.std([f["f0_hz"] for f in each])) if len(each) >= 3 else fit["f0_sigma_hz"]
    spread_zeta = float(np.std([f["zeta"] for f in each])) if len(each) >= 3 else fit["zeta_sigma"]
    tf = transfer_function(fit)
    params = {"f0_hz": fit["f0_hz"], "zeta": fit["zeta"], "gain": fit["gain"],
              "f0_sigma_hz": max(spread_f0, fit["f0_sigma_hz"]), "zeta_sigma": max(spread_zeta, fit["zeta_sigma"]),
              "num": np.asarray(tf.num, float), "den": np.asarray(tf.den, float)}
    report: dict[str, float] = {}
    test = _segment_blocks([b for _, b in parts], kind, DEFAULTS["block_s"])
    held = fit_admittance(*_pooled(test).points(kind), kind=kind) if test else None
    if held is not None:
        report = {"f0_change_frac": held["f0_hz"] / fit["f0_hz"] - 1.0, "zeta_change_frac": held["zeta"] / fit["zeta"] - 1.0}
    return Fit("dynamics" if kind == "vi" else "dynamics_disp", params, report)


def fit_vi(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """Registry entry ``dynamics``: V -> I of the recording, f0 and ζ and their spread."""
    return _fit(segments, held_out_frac, "vi")


def fit_vd(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """Registry entry ``dynamics_disp``: V -> displacement (the thesis' model)."""
    return _fit(segments, held_out_frac, "vd")
