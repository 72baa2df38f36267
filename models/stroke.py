"""The stroke stage: stroke per charge and per volt, with a displacement channel.

Displacement is nearly proportional to charge (thesis 1.3, ch. 4: d = a·Q), so the
stroke per charge ``a = ptp(d) / ptp(Q)`` is the actuator's piezoelectric gain. A
depolarised actuator keeps an almost normal V-I relation but does not move (thesis 7.1
item 3): ``a`` collapses while the current stays what the capacitance says. Wear lowers
it slowly. The charge is the integrated current (mains pickup and offset removed: the
fit's, or the current with the drive off where the window is one ramp of a slow drive),
so no fit of C is needed and a C(V) nonlinearity is no error; both swings are read over
the same samples (percentiles ``percentile`` and 100 − ``percentile``, so an impact's
spike or a noisy sample does not set them), whatever the window holds of a cycle.

Self-heating raises the stroke amplitude by ``κ_d`` per °C at constant voltage
(descriptor ``disp_temp_coeff_per_c``; thesis 6.2: +8 % for +25 °C) while C rises by
``α`` per °C (the state's coefficient), so the stroke per charge moves by
``(1 + κ_d·rise) / (1 + α·rise)``: the ratio to the baseline is read at the state's
rise, so heat is no depolarisation and no wear. The baseline is the median of the first
``learn_windows`` windows read (driven, steady, no drop-out, a C the state took).

Record keys (None without a displacement channel, so every actuator has the same keys):
``stroke_per_charge_m_per_c``, ``stroke_per_charge_ratio`` (to the baseline, at the
baseline's temperature), ``stroke_per_volt_m_per_v``.

Config: ``[models.stroke]``, the parameters of :class:`StrokeStage`.

>>> gain = StrokeGain(kappa_per_c=0.0032, alpha_per_c=0.0049)
>>> v = np.linspace(0.0, 200.0, 101); q = 2.5e-6 * v                # C = 2.5 µF
>>> for k in range(6):
...     _ = gain.update(0.038 * q, q, v, rise_c=0.0)                  # a = 0.038 m/C
>>> spc, ratio, spv = gain.update(0.05 * 0.038 * q, q, v, rise_c=0.0)
>>> round(spc, 4), round(ratio, 2)                                  # depolarised: 5 % of the stroke
(0.0019, 0.05)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models.features import WindowFeatures
from piezowatch.models.insulation import Insulation
from piezowatch.models.robust import thin
from piezowatch.models.state import PhysicalState
from piezowatch.monitor.stages import Product

DEFAULTS: dict[str, Any] = {"learn_windows": 6, "percentile": 0.5}


@dataclass(frozen=True)
class Stroke(Product):
    stroke_per_charge_m_per_c: float | None
    stroke_per_charge_ratio: float | None
    stroke_per_volt_m_per_v: float | None


NO_STROKE = Stroke(None, None, None)


@dataclass
class StrokeGain:
    """Stroke per charge and its baseline (JSON-serialisable fields).

    Parameters
    ----------
    kappa_per_c
        Temperature coefficient of the stroke amplitude at constant voltage [1/°C].
    alpha_per_c
        Temperature coefficient of the capacitance [1/°C].
    learn
        Windows whose median is the baseline.
    percentile
        The swings are read between this percentile and 100 minus it.
    """

    kappa_per_c: float = 0.0
    alpha_per_c: float = 0.0049
    learn: int = 6
    percentile: float = 0.5
    learning: list[float] = field(default_factory=list)
    base: float | None = None

    def _swing(self, x: np.ndarray) -> float:
        """The swing between the percentiles, over a regular subsample of at most 4096
        samples (the same distribution of a waveform's values, a third of the work)."""
        lo, hi = np.percentile(thin(x, 4096), (self.percentile, 100.0 - self.percentile))
        return float(hi - lo)

    def update(self, d: np.ndarray, q: np.ndarray, v: np.ndarray, rise_c: float,
               learn: bool = True) -> tuple[float | None, float | None, float | None]:
        """(stroke per charge [m/C], ratio to the baseline, stroke per volt [m/V]) of one
        window of displacement ``d`` [m], charge ``q`` [C] and voltage ``v`` [V]."""
        v_pp, d_pp, q_pp = self._swing(v), self._swing(d), self._swing(q)
        if not v_pp > 0 or not q_pp > 0:
            return None, None, None
        spc = d_pp / q_pp
        at_ref = spc * (1.0 + self.alpha_per_c * rise_c) / (1.0 + self.kappa_per_c * rise_c)
        if self.base is None and learn:
            self.learning.append(at_ref)
            if len(self.learning) >= self.learn:
                self.base, self.learning = float(np.median(self.learning)), []
        ratio = at_ref / self.base if self.base else None
        return spc, ratio, d_pp / v_pp


def charge(v: np.ndarray, i: np.ndarray, fs: float, feat: WindowFeatures, offset_a: float | None) -> np.ndarray:
    """The charge the current moved through the window [C] (interior samples, from 0): the
    current less the fit's mains pickup and offset, or less ``offset_a`` (the drive-off
    current, 0 unknown) where the window is one ramp or has no fit (module docstring)."""
    fit = feat.fit
    cur = i[1:-1].astype(np.float64)
    dv = v[2:] - v[:-2]
    one_ramp = abs(float(np.mean(dv))) >= 0.5 * float(np.sqrt(np.mean(dv * dv)))
    if fit is not None and fit.mains.size == cur.size:
        cur = cur - fit.mains
    cur = cur - (float(offset_a or 0.0) if one_ramp or fit is None else float(fit.i0_a or 0.0))
    return np.cumsum(cur) / fs


class StrokeStage:
    """Pipeline stage ``stroke``: the :class:`Stroke` product of each window.

    The keys of ``[models.stroke]`` (each default in parentheses).

    Parameters
    ----------
    learn_windows
        Windows whose median is the baseline stroke per charge (6).
    percentile
        The swings are read between this percentile and 100 minus it (0.5).

    References
    ----------
    Thesis ch. 7.1 item 3, a depolarised actuator; ch. 4, d = a·Q; ch. 6.2, the
    stroke's temperature coefficient.
    """

    name = "stroke"
    requires = (WindowFeatures, PhysicalState, Insulation)
    provides = Stroke

    def __init__(self, ctx: Any = None):
        self.cfg = {**DEFAULTS, **(ctx.section("stroke") if ctx is not None else {})}
        self.gain: StrokeGain | None = None
        self._for: Any = None
        self._saved: dict[str, Any] = {}

    def _new(self, ctx: Any) -> StrokeGain:
        """The gain for the context's descriptor, the baseline carried on (a meta message
        replaces the descriptor, not the actuator)."""
        d = ctx.descriptor
        alpha = ctx.section("state").get("cap_temp_coeff_per_c", d.ipp_temp_coeff_per_c)
        saved = self.to_dict() if self.gain is not None else self._saved
        gain = StrokeGain(float(d.disp_temp_coeff_per_c or 0.0), float(alpha or 0.0),
                          int(self.cfg["learn_windows"]), float(self.cfg["percentile"]))
        gain.learning, gain.base = list(saved.get("learning", [])), saved.get("base")
        self._for = d
        return gain

    def process(self, window: Any, inputs: Any, ctx: Any) -> Stroke:
        d = window.channels.get("displacement")
        feat, state = inputs[WindowFeatures], inputs[PhysicalState]
        v, i = window.channels["voltage"], window.channels["current"]
        if d is None or not feat.drive_present or d.size != v.size or v.size < 8:
            return NO_STROKE
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(v)) and np.all(np.isfinite(i))):
            return NO_STROKE
        if self.gain is None or self._for is not ctx.descriptor:
            self.gain = self._new(ctx)
        q = charge(v, i, window.sample_rate_hz, feat, inputs[Insulation].current_offset_a)
        learn = feat.dropout_count == 0 and feat.drive_steady != 0.0 and not state.temp_implausible
        return Stroke(*self.gain.update(d[1:-1], q, v[1:-1], float(state.temp_rise_c), learn=learn))

    def to_dict(self) -> dict[str, Any]:
        if self.gain is None:
            return dict(self._saved)
        return {"learning": list(self.gain.learning), "base": self.gain.base}

    def load(self, state: dict[str, Any]) -> None:
        self._saved, self.gain = dict(state or {}), None
