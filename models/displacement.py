"""The ``displacement`` stage: the displacement estimated from V and I alone, when calibrated.

With ``--params`` (``piezowatch calibrate``), an actuator that has a displacement model
calibrated (:mod:`piezowatch.models.calibrated`, the entries of kind ``displacement``:
``self_sensing``, and any other registered) gets its displacement estimated in every
window by that model's estimator; the first calibrated one in ``prefer`` is used. Without
a calibration the keys are None, so every actuator's record has the same keys.

An estimator is ``Class(params, config)`` with ``estimate(window, inputs) -> (disp_m at the
window's samples, sigma of their peak-to-peak [m] or None, valid)``, ``to_dict()`` and
``load(state)``; ``valid`` is False when the window's inputs are outside what the
calibration saw, and the record says so (``disp_est_valid`` 0) rather than extrapolating
in silence.

Record keys: ``disp_pp_est_m`` (peak-to-peak over the window) and ``disp_pp_est_sigma_m``,
``disp_est_m`` (the window's mean), ``disp_est_valid`` (1, 0; None uncalibrated). The
samples' estimate is the product's internal ``disp_est`` for later stages.

Config: ``[models.displacement]``: ``prefer`` (model names, in order), ``drift_tau_s``,
``valid_margin_frac`` (the self-sensing estimator's, :mod:`piezowatch.models.self_sensing`).

>>> from piezowatch.models.descriptor import Descriptor
>>> from piezowatch.monitor.stages import ActuatorContext
>>> stage = DisplacementStage(ActuatorContext("s", "a", Descriptor.merge({})))
>>> stage.model, stage.process(None, None, None).record()
(None, {'disp_pp_est_m': None, 'disp_pp_est_sigma_m': None, 'disp_est_m': None, 'disp_est_valid': None})
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.calibrated import MODELS
from piezowatch.models.features import WindowFeatures
from piezowatch.monitor.stages import Product, internal

DEFAULTS: dict[str, Any] = {"prefer": ["self_sensing", "acm", "plm"], "drift_tau_s": 300.0,
                            "valid_margin_frac": 0.1}


@dataclass(frozen=True)
class DisplacementEstimate(Product):
    disp_pp_est_m: float | None
    disp_pp_est_sigma_m: float | None
    disp_est_m: float | None
    disp_est_valid: float | None
    disp_est: np.ndarray | None = internal()


NO_ESTIMATE = DisplacementEstimate(None, None, None, None)


def _fingerprint(params: dict[str, Any]) -> str:
    plain = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in sorted(params.items())}
    return hashlib.sha256(json.dumps(plain).encode()).hexdigest()[:16]


class DisplacementStage:
    """Pipeline stage ``displacement`` (module docstring)."""

    name = "displacement"
    requires = (WindowFeatures,)
    provides = DisplacementEstimate

    def __init__(self, ctx: Any):
        cfg = {**DEFAULTS, **ctx.section("displacement")}
        names = [m for m in cfg["prefer"] if m in ctx.calibration] + sorted(
            m for m in ctx.calibration if m not in cfg["prefer"] and MODELS.get(m) and MODELS[m].kind == "displacement")
        usable = [m for m in names if MODELS.get(m) and MODELS[m].estimator]
        self.model = usable[0] if usable else None
        self.estimator = None
        self.fingerprint = None
        if self.model is not None:
            params = ctx.calibration[self.model]
            self.estimator = MODELS[self.model].estimator_class()(params, cfg)
            self.fingerprint = _fingerprint(params)

    def process(self, window: Any, inputs: Any, ctx: Any) -> DisplacementEstimate:
        if self.estimator is None or window is None or window.n < 2:
            return NO_ESTIMATE
        d, sigma, valid = self.estimator.estimate(window, inputs)
        return DisplacementEstimate(float(np.ptp(d)), sigma, float(np.mean(d)), float(valid), disp_est=d)

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model, "fingerprint": self.fingerprint,
                "estimator": None if self.estimator is None else self.estimator.to_dict()}

    def load(self, state: dict[str, Any]) -> None:
        """Resume, unless the calibration changed since (then the estimate starts afresh)."""
        if (self.estimator is not None and state.get("model") == self.model
                and state.get("fingerprint") == self.fingerprint and state.get("estimator")):
            self.estimator.load(state["estimator"])
