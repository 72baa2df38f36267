"""Pipeline stage ``current_model``: displacement from V and I by the thesis' ch. 4 models.

With an actuator's calibration loaded (``--params``: the ``acm`` and ``plm`` models of
:mod:`.current_calibration`), each window's voltage and current are turned into a
displacement (:mod:`.current_model`), continued from the last window's end (the stage's
state), and its peak-to-peak over the window is a record key. Without a calibration the
keys are None. After a gap the displacement restarts from zero: the charge moved during a
gap is unknown, so only the peak-to-peak, not the absolute position, carries over.

Record keys: ``disp_pp_acm_m`` (Actuator Current Model), ``disp_pp_plm_m`` (Power Loss
Model), ``disp_acm_valid`` (1 while the window's voltage and current are within the
calibration's ranges, 0 when the model would extrapolate). The samples' displacement is
the internal ``disp_acm_m`` for later stages of the window.

>>> import types
>>> from piezowatch.models.current_model import ActuatorCurrentModel
>>> acm = ActuatorCurrentModel(a_m_per_c=16.0, g_s=0.0, i0_a=0.0, v_ref_m_per_s=1e-3)
>>> stage = CurrentDisplacementStage(acm=acm)
>>> fs = 2000.0; t = np.arange(1000) / fs
>>> v = 50 - 50 * np.cos(2 * np.pi * 2 * t)                  # 0..100 V at 2 Hz
>>> win = types.SimpleNamespace(channels={"voltage": v, "current": 120e-9 * np.gradient(v, 1 / fs)},
...                             sample_rate_hz=fs, after_discontinuity=True)
>>> out = stage.process(win, None, None)
>>> round(out.disp_pp_acm_m * 1e6, 1), out.disp_pp_plm_m, out.disp_acm_valid     # 16 m/C * 12 uC
(192.0, None, 1.0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.current_model import ActuatorCurrentModel, PowerLossModel
from piezowatch.monitor.stages import Product, internal


@dataclass(frozen=True)
class CurrentDisplacement(Product):
    disp_pp_acm_m: float | None
    disp_pp_plm_m: float | None
    disp_acm_valid: float | None
    disp_acm_m: Any = internal(None)


class AcmEstimator:
    """The Actuator Current Model as a displacement estimator: ``Estimator(params, config)``,
    ``estimate(window, inputs) -> (displacement at the samples [m], sigma of its peak-to-peak
    or None, valid)``, its state the displacement where the last window ended."""

    model_class: Any = ActuatorCurrentModel

    def __init__(self, params: Any, config: dict[str, Any] | None = None):
        self.model = params if isinstance(params, self.model_class) else self.model_class.from_params(params)
        self.margin = float((config or {}).get("valid_margin_frac", 0.1))
        self.d_end_m = 0.0

    def estimate(self, window: Any, inputs: Any = None) -> tuple[np.ndarray, float | None, bool]:
        if window.after_discontinuity:
            self.d_end_m = 0.0
        v, i = window.channels["voltage"], window.channels["current"]
        d = self.model.displacement(v, i, window.sample_rate_hz, self.d_end_m)
        if d.size:
            self.d_end_m = float(d[-1])
        return d, None, self.valid(v, i)

    def valid(self, v: np.ndarray, i: np.ndarray) -> bool:
        return self.model.in_range(v, i, self.margin)

    def to_dict(self) -> dict[str, Any]:
        return {"d_end_m": self.d_end_m}

    def load(self, state: dict[str, Any]) -> None:
        self.d_end_m = float(state.get("d_end_m", 0.0))


class PlmEstimator(AcmEstimator):
    """The Power Loss Model as a displacement estimator (as :class:`AcmEstimator`; the model
    keeps no calibration ranges: always valid)."""

    model_class = PowerLossModel

    def valid(self, v: np.ndarray, i: np.ndarray) -> bool:
        return True


def _calibrated(ctx: Any, name: str, cls):
    """An estimator of the model ``name`` from the context's parameters (``ctx.params(name)``), or None."""
    get = getattr(ctx, "params", None)
    params = get(name) if callable(get) else None
    return None if params is None else cls(params)


class CurrentDisplacementStage:
    """Displacement from current per window (module docstring); state: where the estimates ended."""

    name = "current_model"
    requires: tuple = ()
    provides = CurrentDisplacement

    def __init__(self, ctx: Any = None, acm: ActuatorCurrentModel | None = None,
                 plm: PowerLossModel | None = None):
        self.acm = None if acm is None else AcmEstimator(acm)
        self.plm = None if plm is None else PlmEstimator(plm)
        self._looked = acm is not None or plm is not None

    def process(self, window: Any, inputs: Any, ctx: Any) -> CurrentDisplacement:
        if not self._looked:
            self.acm = self.acm or _calibrated(ctx, "acm", AcmEstimator)
            self.plm = self.plm or _calibrated(ctx, "plm", PlmEstimator)
            self._looked = True
        v, i = window.channels.get("voltage"), window.channels.get("current")
        if v is None or i is None or v.size == 0 or (self.acm is None and self.plm is None):
            return CurrentDisplacement(None, None, None)
        pp_acm = pp_plm = valid = d_acm = None
        if self.acm is not None:
            d_acm, _, ok = self.acm.estimate(window)
            pp_acm, valid = float(np.ptp(d_acm)), float(ok)
        if self.plm is not None:
            pp_plm = float(np.ptp(self.plm.estimate(window)[0]))
        return CurrentDisplacement(pp_acm, pp_plm, valid, disp_acm_m=d_acm)

    def to_dict(self) -> dict[str, Any]:
        return {name: est.to_dict() for name, est in (("acm", self.acm), ("plm", self.plm)) if est is not None}

    def load(self, state: dict[str, Any]) -> None:
        for name, est in (("acm", self.acm), ("plm", self.plm)):
            if est is not None and name in state:
                est.load(state[name])
