"""The registry of calibrated models: what ``piezowatch calibrate`` fits, what ``--params`` loads.

A calibrated model is fitted once per actuator from a recording
(:class:`~piezowatch.models.calibration_data.Segment` s: one actuator's gap-free samples)
and used by a pipeline stage afterwards. Each model is one entry of :data:`MODELS`::

    "self_sensing": CalibratedModel(
        "self_sensing", kind="displacement", channels=("disp_m",),
        fit="piezowatch.models.self_sensing:fit", estimator="piezowatch.models.self_sensing:SelfSensing",
        schema={"alpha_c_per_m": (), "r_leak_ohm": (), ...}),

- ``channels``: the :class:`Segment` fields beyond ``v_v`` and ``i_a`` the fit needs
  (``"disp_m"``, ``"force_n"``); ``calibrate`` runs the model for an actuator only when
  its segments carry them all.
- ``fit``: ``"module:function"``, ``fit(segments: list[Segment], held_out_frac: float) -> Fit``;
  it fits on each segment's first part and reports the error on its held-out tail
  (:meth:`Segment.split`), its ``params`` plain numbers, names and numpy arrays, matching
  ``schema``. A fit that cannot be made from these segments raises :class:`FitError`
  (one line: what the recording lacks); ``calibrate`` reports it and goes on.
- ``schema``: every parameter's shape: ``()`` a number, ``("n",)`` a vector, ``("h", "k")``
  a matrix whose named dimensions must agree between parameters (``w1: ("h", "k")``,
  ``b1: ("h",)``), ``"name"`` a string. :func:`check_params` holds a loaded file to it.
- the model is used by either
  * ``estimator`` (``kind="displacement"``): ``"module:Class"``; the ``displacement``
    stage (:mod:`piezowatch.models.displacement`) builds ``Class(params, config)`` for an
    actuator that has the model calibrated and calls its ``estimate(window, inputs)``, so
    every displacement model writes the same record keys (``disp_pp_est_m`` ...); or
  * ``stage``: the name of a stage of ``monitor/pipeline.py`` ``STAGE_REGISTRY`` that reads
    ``ctx.params("<model>")`` itself (None without a calibration: its keys are then None).

Adding a model is one entry here (and its module): e.g. part of the thesis' ch. 4 and 5::

    "acm": CalibratedModel("acm", "displacement", ("disp_m",), "piezowatch.models.acm:fit",
                           schema={...}, estimator="piezowatch.models.acm:ActuatorCurrentModel"),
    "force_mlp": CalibratedModel("force_mlp", "force", ("disp_m", "force_n"),
                                 "piezowatch.models.force:fit", schema={...}, stage="impacts"),

>>> sorted(MODELS)
['acm', 'd_eff', 'dynamics', 'dynamics_disp', 'force_mlp', 'plm', 'self_sensing']
>>> check_params("demo", {"gain": "import os"}, {"gain": ()})
Traceback (most recent call last):
...
ValueError: gain: must be a number, got 'import os'
>>> shapes_ok = check_params("demo", {"w1": np.zeros((3, 2)), "b1": np.zeros(4)},
...                          {"w1": ("h", "k"), "b1": ("h",)})
Traceback (most recent call last):
...
ValueError: b1: dimension 'h' is 4 here but 3 in another parameter
"""

from __future__ import annotations

import importlib
import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.models.current_model import ACM_SCHEMA, PLM_SCHEMA
from piezowatch.models.force_model import D_EFF_SCHEMA, FORCE_SCHEMA

NAME = re.compile(r"[A-Za-z0-9_.:/+-]{1,128}\Z")   # what a string parameter may be: a name, no code
CHANNELS = ("disp_m", "force_n")
Shape = tuple[str, ...] | tuple[()] | str


class FitError(ValueError):
    """A model that cannot be fitted from these segments; one line saying what is missing."""


@dataclass(frozen=True)
class CalibratedModel:
    """One entry of :data:`MODELS` (module docstring)."""

    name: str
    kind: str                           # "displacement" | "force" | "dynamics" | ...
    channels: tuple[str, ...]           # Segment fields beyond v_v, i_a the fit needs
    fit: str                            # "module:function"
    schema: Mapping[str, Shape] = field(default_factory=dict)
    estimator: str | None = None        # "module:Class" for the displacement stage
    stage: str | None = None            # or the STAGE_REGISTRY stage reading ctx.params(name)

    def fit_function(self) -> Callable[[list[Segment], float], Fit]:
        return _attr(self.fit)

    def estimator_class(self) -> Any:
        return None if self.estimator is None else _attr(self.estimator)


def _attr(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


_SELF_SENSING_SCHEMA = {"alpha_c_per_m": (), "i_bias_a": (), "r_leak_ohm": (), "da_gain_m_per_v": (),
                        "da_tau_s": (), "disp_per_volt_m_per_v": (), "static_poly": ("p",), "loss_share": (), "alpha_rel_sigma": (),
                        "v_min_v": (), "v_max_v": (), "steps": "name"}
# a second-order transfer function: resonance, damping, gain, and the spread of each
_TF_SCHEMA = {"f0_hz": (), "zeta": (), "gain": (), "f0_sigma_hz": (), "zeta_sigma": (), "num": ("nb",),
              "den": ("na",)}

MODELS: dict[str, CalibratedModel] = {
    "self_sensing": CalibratedModel("self_sensing", "displacement", ("disp_m",),
                                    "piezowatch.models.self_sensing:fit", _SELF_SENSING_SCHEMA,
                                    estimator="piezowatch.models.self_sensing:SelfSensingEstimator"),
    "dynamics": CalibratedModel("dynamics", "dynamics", (), "piezowatch.models.dynamics:fit_vi",
                                _TF_SCHEMA, stage="dynamics"),
    "dynamics_disp": CalibratedModel("dynamics_disp", "dynamics", ("disp_m",),
                                     "piezowatch.models.dynamics:fit_vd", _TF_SCHEMA, stage="dynamics"),
    # thesis ch. 4 and 5 (models/current_model.py, models/force_model.py)
    "acm": CalibratedModel("acm", "displacement", ("disp_m",), "piezowatch.models.current_calibration:fit_acm",
                           ACM_SCHEMA, estimator="piezowatch.models.current_displacement:AcmEstimator"),
    "plm": CalibratedModel("plm", "displacement", ("disp_m",), "piezowatch.models.current_calibration:fit_plm",
                           PLM_SCHEMA, estimator="piezowatch.models.current_displacement:PlmEstimator"),
    "force_mlp": CalibratedModel("force_mlp", "force", ("disp_m", "force_n"),
                                 "piezowatch.models.force_model:fit_force_mlp", FORCE_SCHEMA, stage="impacts"),
    "d_eff": CalibratedModel("d_eff", "force", ("force_n",), "piezowatch.models.force_model:fit_d_eff",
                             D_EFF_SCHEMA, stage="impacts"),
}


def applicable(segments: list[Segment]) -> list[CalibratedModel]:
    """The registered models whose channels every one of ``segments`` carries."""
    return [m for m in MODELS.values()
            if segments and all(all(getattr(s, ch) is not None for ch in m.channels) for s in segments)]


def fit_all(segments: list[Segment], held_out_frac: float = 0.25) -> tuple[list[Fit], dict[str, str]]:
    """Every applicable model fitted to one actuator's ``segments``: (fits, {model: why not})."""
    fits, failed = [], {}
    for m in applicable(segments):
        try:
            fit = m.fit_function()(segments, held_out_frac)
            check_params(m.name, fit.params)
        except FitError as err:
            failed[m.name] = str(err)
            continue
        fits.append(fit)
    return fits, failed


def _number(name: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: must be a number, got {x!r}")
    if not math.isfinite(float(x)):
        raise ValueError(f"{name}: must be finite, got {x!r}")
    return float(x)


def _array(name: str, x: Any, rank: int) -> np.ndarray:
    try:
        a = np.asarray(x)
    except ValueError:      # ragged nested lists
        raise ValueError(f"{name}: must be a rectangular array of numbers") from None
    if a.dtype.kind not in "iuf" or a.ndim != rank:
        raise ValueError(f"{name}: must be a {rank}-d array of numbers, got {a.dtype.kind!r} of shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: holds a value that is not finite")
    return a.astype(np.float64)


def check_params(model: str, params: Mapping[str, Any], schema: Mapping[str, Shape] | None = None) -> dict[str, Any]:
    """``params`` held to the model's schema: every parameter present, no other, numbers
    finite, names plain, array shapes as declared (named dimensions agreeing). Returns
    the parameters as floats, strings and float arrays; ValueError naming the parameter."""
    if schema is None:
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r} (models: {', '.join(sorted(MODELS))})")
        schema = MODELS[model].schema
    extra, missing = set(params) - set(schema), set(schema) - set(params)
    if extra:
        raise ValueError(f"{sorted(extra)[0]}: unknown parameter of {model!r}")
    if missing:
        raise ValueError(f"{sorted(missing)[0]}: parameter of {model!r} is missing")
    dims: dict[str, int] = {}
    out: dict[str, Any] = {}
    for name, shape in schema.items():
        x = params[name]
        if shape == "name":
            if not isinstance(x, str) or not NAME.match(x):
                raise ValueError(f"{name}: must be a plain name ({NAME.pattern}), got {x!r}")
            out[name] = x
        elif shape == ():
            out[name] = _number(name, x)
        else:
            a = _array(name, x, len(shape))
            for d, n in zip(shape, a.shape):
                if dims.setdefault(d, n) != n:
                    raise ValueError(f"{name}: dimension {d!r} is {n} here but {dims[d]} in another parameter")
            out[name] = a
    return out
