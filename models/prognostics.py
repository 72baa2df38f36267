"""Wear and remaining life, from the readings where the temperature is known.

Ageing and fatigue lower the capacitance and the stroke slowly, hours to months, and
monotonically (thesis 7.1 item 4; docs/physics.md: permittivity −1..−2 % per decade,
fatigue after 10⁸..10⁹ cycles). Self-heating moves C far more and far faster, so wear is
read only where the temperature is known: at each restart after an idle stretch the
monitor watched, the thermal model's cooling puts the actuator at a temperature known to a
fraction of a degree (the state's ``wear_reading``; at ambient after several τ). There the
state's non-thermal change of C since commissioning (``cap_nonthermal_frac``) is the
wear, one reading per session.

Over the readings a hinge, flat then straight, is fitted by weighted least squares for
every candidate onset; the best dates the onset (``wear_onset_ns``) once its slope is
significant (``onset_t_sigma``), and the straight part is projected to the end of life
(``end_of_life_frac``, 20 % lost) with an interval from the slope's standard error
(``wear_remaining_life_s`` and ``_lo_s``, ``_hi_s``: event time at the sessions' pace so
far, None until an onset is dated). With a displacement channel the stroke per volt at
the same cold starts drifts too (``wear_stroke_drift_frac``, reported beside it). The
``wear`` rule reads ``wear_drift_frac``, the capacitance's drift: the one reading every
actuator has, V and I alone, so one threshold means the same loss on every deployment
(the stroke falls faster than C under some wear, a pace a displacement channel shows but
the threshold does not assume). The first measured window is the commissioning reading.

>>> w = WearTracker()
>>> day = 86_400 * 10**9
>>> for k in range(30):                  # a session a day, wear from session 10: −0.4 %/session
...     loss = -0.004 * max(k - 10, 0)
...     out = w.add(k * day, loss, 0.0005, None)
>>> round(out["wear_drift_frac"], 3), (out["wear_onset_ns"] // day) in (9, 10, 11)
(-0.076, True)
>>> round(out["wear_remaining_life_s"] / 86_400)                    # (20 % − 7.6 %) / 0.4 % a day
31
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models.state import PhysicalState
from piezowatch.models.stroke import Stroke
from piezowatch.monitor.stages import Product

DEFAULTS: dict[str, Any] = {"end_of_life_frac": 0.2, "onset_t_sigma": 4.0, "max_readings": 2000}


@dataclass(frozen=True)
class Wear(Product):
    wear_drift_frac: float | None
    wear_cap_drift_frac: float | None
    wear_stroke_drift_frac: float | None
    wear_readings: float
    wear_onset_ns: int | None
    wear_rate_frac_per_s: float | None
    wear_remaining_life_s: float | None
    wear_remaining_life_lo_s: float | None
    wear_remaining_life_hi_s: float | None


def hinge_fit(t: np.ndarray, y: np.ndarray, sigma: np.ndarray) -> tuple[int, float, float] | None:
    """Best onset index k, slope and its standard error of ``y ≈ slope·max(t − t[k], 0)``
    (weighted least squares, each candidate k tried); None with fewer than 3 readings."""
    if t.size < 3:
        return None
    w = 1.0 / np.maximum(sigma, 1e-6) ** 2
    best = None
    for k in range(t.size - 2):
        x = np.maximum(t - t[k], 0.0)
        sxx = float(np.sum(w * x * x))
        if sxx <= 0:
            continue
        slope = float(np.sum(w * x * y)) / sxx
        sse = float(np.sum(w * (y - slope * x) ** 2))
        if best is None or sse < best[0]:
            dof = max(t.size - 2, 1)
            se = math.sqrt(max(sse / dof, 1.0) / sxx)     # never tighter than the readings' σ says
            best = (sse, k, slope, se)
    return None if best is None else best[1:]


@dataclass
class WearTracker:
    """The cold-start readings of one actuator and what they project (JSON-serialisable)."""

    t_ns: list[int] = field(default_factory=list)
    cap: list[float] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    stroke: list[float | None] = field(default_factory=list)
    stroke_ref: float | None = None
    cfg: dict[str, Any] = field(default_factory=lambda: dict(DEFAULTS))

    def add(self, t_ns: int, cap_frac: float, sigma_frac: float, stroke_per_volt: float | None) -> dict[str, Any]:
        """One cold-start reading; returns the wear keys."""
        if stroke_per_volt is not None and self.stroke_ref is None:
            self.stroke_ref = stroke_per_volt
        keep = int(self.cfg["max_readings"])
        self.t_ns = (self.t_ns + [int(t_ns)])[-keep:]
        self.cap = (self.cap + [float(cap_frac)])[-keep:]
        self.sigma = (self.sigma + [float(sigma_frac)])[-keep:]
        self.stroke = (self.stroke + [stroke_per_volt])[-keep:]
        return self.keys()

    def _stroke_drift(self) -> float | None:
        last = self.stroke[-1] if self.stroke else None
        return last / self.stroke_ref - 1.0 if last is not None and self.stroke_ref else None

    def keys(self) -> dict[str, Any]:
        cap = self.cap[-1] if self.cap else None
        stroke = self._stroke_drift()
        out = {"wear_drift_frac": cap if cap is not None else stroke, "wear_cap_drift_frac": cap,
               "wear_stroke_drift_frac": stroke, "wear_readings": float(len(self.cap)), "wear_onset_ns": None,
               "wear_rate_frac_per_s": None, "wear_remaining_life_s": None, "wear_remaining_life_lo_s": None,
               "wear_remaining_life_hi_s": None}
        out.update(self._projection())
        return out

    def _projection(self) -> dict[str, Any]:
        t = (np.array(self.t_ns, dtype=np.int64) - (self.t_ns[0] if self.t_ns else 0)) / 1e9
        fit = hinge_fit(t, np.array(self.cap), np.array(self.sigma))
        if fit is None:
            return {}
        k, slope, se = fit
        if slope >= 0 or -slope < self.cfg["onset_t_sigma"] * se:
            return {}
        eol, now = -float(self.cfg["end_of_life_frac"]), self.cap[-1]
        left = (eol - now) / slope if now > eol else 0.0
        lo = (eol - now) / (slope - 2 * se) if now > eol else 0.0
        hi = (eol - now) / (slope + 2 * se) if now > eol and slope + 2 * se < 0 else None
        return {"wear_onset_ns": self.t_ns[k], "wear_rate_frac_per_s": slope, "wear_remaining_life_s": max(left, 0.0),
                "wear_remaining_life_lo_s": max(lo, 0.0), "wear_remaining_life_hi_s": hi}


class WearStage:
    """Pipeline stage ``wear``: a :class:`Wear` product each window (the last cold start's)."""

    name = "wear"
    requires = (PhysicalState, Stroke)
    provides = Wear

    def __init__(self, ctx: Any = None):
        cfg = {**DEFAULTS, **(ctx.section("wear") if ctx is not None else {})}
        self.tracker = WearTracker(cfg=cfg)
        self._last: dict[str, Any] | None = None

    def process(self, window: Any, inputs: Any, ctx: Any) -> Wear:
        st = inputs[PhysicalState]
        commissioning = not self.tracker.cap and st.temp_measured > 0 and st.cap_nonthermal_frac is not None
        if st.wear_reading or commissioning:
            spv = inputs[Stroke].stroke_per_volt_m_per_v
            self._last = self.tracker.add(window.end_ns, st.cap_nonthermal_frac, st.cap_nonthermal_sigma_frac, spv)
        if self._last is None:
            self._last = self.tracker.keys()
        return Wear(**self._last)

    def to_dict(self) -> dict[str, Any]:
        return {"tracker": asdict(self.tracker), "last": self._last}

    def load(self, state: dict[str, Any]) -> None:
        cfg = self.tracker.cfg
        self.tracker = WearTracker(**{**state["tracker"], "cfg": cfg})
        self._last = state.get("last")
