"""The ``dynamics`` stage: the resonance and damping of each block of steady drive, tracked
against a baseline (:mod:`piezowatch.models.dynamics` for the model and its source).

Record keys (the last identification, held until the next; None before the first):
``resonance_hz`` and ``resonance_sigma_hz``, ``damping_ratio`` and ``damping_ratio_sigma``,
``resonance_gain_f`` (the static V -> charge gain, C0 + Cm), from V -> I; with a
displacement channel ``stroke_resonance_hz``, ``stroke_damping_ratio``,
``stroke_gain_m_per_v`` from V -> d; and ``resonance_shift_z``, the drift of f0 or ζ from
the baseline in units of its spread (None until there is a baseline), which the rule
``resonance_shift`` reads.

Config: ``[models.dynamics]``, :data:`piezowatch.models.dynamics.DEFAULTS`.

>>> t = ResonanceTracker(learn=3)
>>> for f0 in (1500.0, 1503.0, 1497.0):
...     _ = t.update(f0, 0.3, 2.0, 0.005)
>>> round(t.update(1500.0, 0.3, 2.0, 0.005), 1), round(t.update(1440.0, 0.3, 2.0, 0.005), 1)
(0.0, 7.2)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models.dynamics import DEFAULTS, Harmonics, fit_admittance, window_harmonics, within_reach
from piezowatch.models.features import WindowFeatures
from piezowatch.monitor.stages import Product


@dataclass(frozen=True)
class Dynamics(Product):
    resonance_hz: float | None
    resonance_sigma_hz: float | None
    damping_ratio: float | None
    damping_ratio_sigma: float | None
    resonance_gain_f: float | None
    stroke_resonance_hz: float | None
    stroke_damping_ratio: float | None
    stroke_gain_m_per_v: float | None
    resonance_shift_z: float | None


@dataclass
class ResonanceTracker:
    """The baseline of f0 and ζ and the drift from it (JSON-serialisable fields).

    Parameters
    ----------
    learn
        Identifications whose mean and scatter are the baseline (when no calibration gave one).
    floor_f0_frac, floor_zeta_frac
        The least spread of f0 and ζ, as fractions of the baseline: scatter of a few
        identifications under-states what a healthy actuator wanders (temperature, drive).
    """

    learn: int = 5
    floor_f0_frac: float = 0.005
    floor_zeta_frac: float = 0.05
    learning: list[list[float]] = field(default_factory=list)
    base: list[float] | None = None       # [f0, spread f0, zeta, spread zeta]

    def set_base(self, f0: float, f0_spread: float, zeta: float, zeta_spread: float) -> None:
        self.base = [f0, f0_spread, zeta, zeta_spread]

    def update(self, f0: float, zeta: float, f0_sigma: float, zeta_sigma: float) -> float | None:
        """Take one identification; its drift from the baseline in spreads (None: learning)."""
        if self.base is None:
            self.learning.append([f0, zeta])
            if len(self.learning) >= self.learn:
                a = np.array(self.learning)
                self.set_base(float(a[:, 0].mean()), float(a[:, 0].std(ddof=1)), float(a[:, 1].mean()),
                              float(a[:, 1].std(ddof=1)))
                self.learning = []
            return None
        b_f0, s_f0, b_z, s_z = self.base
        z_f0 = abs(f0 - b_f0) / math.sqrt(s_f0 ** 2 + f0_sigma ** 2 + (self.floor_f0_frac * b_f0) ** 2)
        z_z = abs(zeta - b_z) / math.sqrt(s_z ** 2 + zeta_sigma ** 2 + (self.floor_zeta_frac * b_z) ** 2)
        return float(max(z_f0, z_z))


class DynamicsStage:
    """Pipeline stage ``dynamics`` (module docstring)."""

    name = "dynamics"
    requires = (WindowFeatures,)
    provides = Dynamics

    def __init__(self, ctx: Any):
        self.cfg = {**DEFAULTS, **ctx.section("dynamics")}
        self.tracker = ResonanceTracker(int(self.cfg["learn"]), float(self.cfg["floor_f0_frac"]),
                                        float(self.cfg["floor_zeta_frac"]))
        cal = ctx.params("dynamics")
        if cal is not None:    # the commissioning calibration is the baseline
            self.tracker.set_base(cal["f0_hz"], cal["f0_sigma_hz"], cal["zeta"], cal["zeta_sigma"])
        self.acc = Harmonics.empty()
        self.last: dict[str, Any] = {k: None for k in Dynamics.record_keys()}

    def _identify(self) -> None:
        pts = self.acc.points("vi")
        vi = fit_admittance(*pts, kind="vi")
        vd = None
        if any(b[3] or b[4] for b in self.acc.bins.values()):
            vd = fit_admittance(*self.acc.points("vd"), kind="vd")
            vd = vd if within_reach(vd, pts[0]) else None
        self.acc = Harmonics.empty()
        if not within_reach(vi, pts[0]):
            return      # no resonance within reach of the harmonics: nothing identified
        z = self.tracker.update(vi["f0_hz"], vi["zeta"], vi["f0_sigma_hz"], vi["zeta_sigma"])
        self.last = {"resonance_hz": vi["f0_hz"], "resonance_sigma_hz": vi["f0_sigma_hz"],
                     "damping_ratio": vi["zeta"], "damping_ratio_sigma": vi["zeta_sigma"],
                     "resonance_gain_f": vi["gain"], "stroke_resonance_hz": vd and vd["f0_hz"],
                     "stroke_damping_ratio": vd and vd["zeta"], "stroke_gain_m_per_v": vd and vd["gain"],
                     "resonance_shift_z": z}

    def process(self, window: Any, inputs: Any, ctx: Any) -> Dynamics:
        if window.after_discontinuity:
            self.acc = Harmonics.empty()     # a block lies within one session
        feat = inputs[WindowFeatures]
        ch = window.channels
        if window.n >= 64:
            window_harmonics(self.acc, ch["voltage"], ch["current"], ch.get("displacement"), window.sample_rate_hz,
                             feat, int(self.cfg["max_harmonics"]))
        if self.acc.seconds >= float(self.cfg["block_s"]):
            self._identify()
        return Dynamics(**self.last)

    def to_dict(self) -> dict[str, Any]:
        return {"tracker": asdict(self.tracker), "acc": asdict(self.acc), "last": self.last}

    def load(self, state: dict[str, Any]) -> None:
        base = self.tracker.base
        self.tracker = ResonanceTracker(**state["tracker"])
        if base is not None:      # a calibration given now wins over a learnt baseline
            self.tracker.base = base
        self.acc = Harmonics(**state["acc"])
        self.last = {**self.last, **state["last"]}
