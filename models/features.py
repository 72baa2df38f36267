"""The features stage: what one window's voltage and current say, from one fit.

Per window (the pipeline's 0.5 s event-time windows): the drive's cycles
(:mod:`piezowatch.models.cycles`) and the lossy-capacitor fit of the current
(:mod:`piezowatch.models.current_fit`), which leaves drop-outs, spikes and waveform
corners out. Every later stage reads these numbers instead of the samples, so one cause
is measured once.

Record keys (None where they cannot be known):

- ``drive_present`` (1/0: the voltage swings at least ``min_vpp_v``, at any frequency),
  ``drive_on`` (1/0: present and its slope carries enough signal to fit C),
  ``drive_steady`` (1/0: the cycles agree in period and swing within ``steady_tol``: no
  drive step inside; None with fewer than two cycles), ``drive_hz``, ``n_cycles``,
  ``vpp_v`` (median swing per cycle; the window's range without complete cycles),
  ``v_amp_v`` (2√2 times the ac rms over the cycles: Vpp for a sine; unlike a sampled
  peak it does not jitter with where the samples fall), ``v_mean_v``, ``shape_factor``
  (ac rms / half Vpp: triangle 0.577, sine 0.707);
- ``ipp_a``: thesis ch. 6's peak-to-peak current, per cycle then the median over cycles,
  mains pickup removed, averaged over a fortieth of a cycle against sample noise;
  ``qpp_c``: the charge's peak-to-peak per cycle (the current integrated), what the stroke
  follows (thesis 1.3: displacement is nearly proportional to charge);
- ``capacitance_f`` and its standard error ``capacitance_sigma_f``, ``conductance_s``,
  ``i_offset_a``: the fit; ``tan_delta = G/(2π f C)``; ``loss_power_w``: the mean of v·i
  (pickup removed), the power the actuator dissipates, whatever the waveform or the loss's
  form (thesis 1.5: (π/4)·tan δ·f·C·Vpp² for a sine);
- ``mains_a``, ``current_noise_a`` (the current's own noise, from its first differences;
  the fit's residual holds the noise of V's derivative too), ``fit_residual_rel`` (rms
  residual / rms current);
- ``dropout_count`` and ``dropout_s``: the drop-outs the fit left out (an intermittent
  wire), their number and total length in this window.


Config (``[models.features]``): ``mains_hz`` ([50, 60]), ``min_vpp_v`` (1.0),
``steady_tol`` (0.01), ``silent_frac`` (0.2), ``dropout_min_s`` (0.005),
``spike_sigma`` (6).

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> tri = lambda t: 200 * np.abs(2 * ((100.0 * t) % 1.0) - 1)   # 0..200 V triangle, 100 Hz
>>> q = 1.0e-6 * tri((np.arange(10_001) - 0.5) / fs)          # charge at the sample edges
>>> f = window_features(tri(t), np.diff(q) * fs + 0.004 * np.sin(2 * np.pi * 50 * t), fs)
>>> f.drive_hz, round(f.vpp_v), round(f.ipp_a, 4), round(f.capacitance_f * 1e6, 4), f.shape_factor
(100.0, 200, 0.08, 1.0, 0.577)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.current_fit import CurrentModel, fit_current
from piezowatch.models.cycles import Cycles, find_cycles
from piezowatch.models.robust import diff_sigma
from piezowatch.monitor.stages import Product, internal

DEFAULTS: dict[str, Any] = {"mains_hz": [50.0, 60.0], "min_vpp_v": 1.0, "steady_tol": 0.01,
                            "silent_frac": 0.2, "dropout_min_s": 0.005, "spike_sigma": 6.0}
MIN_SLOPE_SNR = 5.0   # rms slope over its noise below which C is not fitted


@dataclass(frozen=True)
class WindowFeatures(Product):
    drive_present: float
    drive_on: float
    drive_steady: float | None
    drive_hz: float | None
    n_cycles: float
    vpp_v: float | None
    v_amp_v: float | None
    v_mean_v: float | None
    shape_factor: float | None
    ipp_a: float | None
    qpp_c: float | None
    capacitance_f: float | None
    capacitance_sigma_f: float | None
    conductance_s: float | None
    i_offset_a: float | None
    tan_delta: float | None
    loss_power_w: float | None
    mains_a: float | None
    current_noise_a: float | None
    fit_residual_rel: float | None
    dropout_count: float
    dropout_s: float
    fit: CurrentModel | None = internal()
    cycles: Cycles | None = internal()


def _per_cycle_ptp(x: np.ndarray, cyc: Cycles) -> float | None:
    """Median over the cycles of ``x``'s peak-to-peak (``x`` on the interior samples)."""
    bounds = np.clip(cyc.starts - 1, 0, x.size - 1)
    seg, idx = x[bounds[0]:bounds[-1]], bounds[:-1] - bounds[0]
    if seg.size == 0:
        return None
    return float(np.median(np.maximum.reduceat(seg, idx) - np.minimum.reduceat(seg, idx)))


def _ipp_qpp(i: np.ndarray, fs: float, fit: CurrentModel, cyc: Cycles) -> tuple[float | None, float | None]:
    """Peak-to-peak current (averaged over a fortieth of a cycle against sample noise) and
    charge (the current integrated, its mean removed so its offset does not ramp), both
    mains-free, medians over the cycles."""
    if cyc.n_cycles < 1 or fit.mains.size != i.size - 2:
        return None, None
    clean = i[1:-1] - fit.mains
    q = np.cumsum(clean - float(np.mean(clean[max(cyc.starts[0] - 1, 0):cyc.starts[-1] - 1]))) / fs
    n = int(round(cyc.period_samples / 40.0))
    if n > 1:
        clean = np.convolve(clean, np.full(n, 1.0 / n), mode="same")
    return _per_cycle_ptp(clean, cyc), _per_cycle_ptp(q, cyc)


def _empty(v: np.ndarray, present: bool, cyc: Cycles) -> WindowFeatures:
    """No drive to fit: what the voltage alone says, None for the rest."""
    keys = dict.fromkeys(WindowFeatures.record_keys())
    keys.update(drive_present=float(present), drive_on=0.0, n_cycles=0.0, dropout_count=0.0, dropout_s=0.0,
                vpp_v=(cyc.v_max - cyc.v_min) if v.size else None, v_mean_v=float(np.mean(v)) if v.size else None)
    return WindowFeatures(**keys, cycles=cyc)


def window_features(v: np.ndarray, i: np.ndarray, fs: float, cfg: dict[str, Any] | None = None) -> WindowFeatures:
    """The features of one window of voltage ``v`` [V] and current ``i`` [A] (module docstring)."""
    c = {**DEFAULTS, **(cfg or {})}
    cyc = find_cycles(v, fs, c["min_vpp_v"], c["steady_tol"])
    present = v.size > 0 and cyc.v_max - cyc.v_min >= c["min_vpp_v"]
    if not present or v.size < 16:
        return _empty(v, present, cyc)
    fit = fit_current(v, i, fs, tuple(c["mains_hz"]), c["silent_frac"], c["dropout_min_s"], c["spike_sigma"])
    slope_rms = math.sqrt(float(np.mean(((v[2:] - v[:-2]) * 0.5 * fs) ** 2)))
    slope_noise = fit.v_noise_v * fs / math.sqrt(2.0)
    if fit.c_f is None or slope_rms < MIN_SLOPE_SNR * slope_noise:
        return _empty(v, present, cyc)
    c_f, g = fit.c_f, fit.g_s
    hz = cyc.drive_hz
    sp = cyc.span if cyc.n_cycles else slice(1, v.size - 1)
    vi, ii = v[1:-1], i[1:-1] - fit.mains
    lo, hi = max(sp.start - 1, 0), max(sp.stop - 1, 1)
    vpp = cyc.vpp_v
    ac = vi[lo:hi] - float(np.mean(vi[lo:hi]))
    v_rms = math.sqrt(float(ac @ ac) / ac.size)
    shape = round(v_rms / (0.5 * vpp), 3) if cyc.n_cycles and vpp > 0 else None
    rms_i = math.sqrt(float(ii @ ii) / ii.size) if ii.size else 0.0
    rms_r = math.sqrt(float(fit.residual @ fit.residual) / fit.residual.size) if fit.residual.size else 0.0
    spans = fit.dropout_ends - fit.dropout_starts
    ipp, qpp = _ipp_qpp(i, fs, fit, cyc)
    return WindowFeatures(
        drive_present=1.0, drive_on=1.0,
        drive_steady=(1.0 if cyc.steady else 0.0) if cyc.n_cycles >= 2 else None,
        drive_hz=hz, n_cycles=float(cyc.n_cycles), vpp_v=vpp, v_amp_v=2.0 * math.sqrt(2.0) * v_rms,
        v_mean_v=float(np.mean(v)), shape_factor=shape,
        ipp_a=ipp, qpp_c=qpp, capacitance_f=c_f, capacitance_sigma_f=fit.c_sigma_f,
        conductance_s=g, i_offset_a=fit.i0_a,
        tan_delta=g / (2 * math.pi * hz * c_f) if hz and c_f > 0 else None,
        loss_power_w=float(vi[lo:hi] @ ii[lo:hi]) / max(hi - lo, 1),
        mains_a=fit.mains_a, current_noise_a=diff_sigma(i[:8192]), fit_residual_rel=rms_r / rms_i if rms_i > 0 else None,
        dropout_count=float(spans.size), dropout_s=float(spans.sum()) / fs, fit=fit, cycles=cyc)


class FeatureStage:
    """Pipeline stage ``features``: :class:`WindowFeatures` of each window (stateless)."""

    name = "features"
    requires: tuple = ()
    provides = WindowFeatures

    def __init__(self, ctx: Any = None):
        self.cfg = {**DEFAULTS, **(ctx.section("features") if ctx is not None else {})}

    def process(self, window: Any, inputs: Any, ctx: Any) -> WindowFeatures:
        ch = window.channels
        return window_features(ch["voltage"], ch["current"], window.sample_rate_hz, self.cfg)

    def to_dict(self) -> dict[str, Any]:
        return {}

    def load(self, state: dict[str, Any]) -> None:
        pass
