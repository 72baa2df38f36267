"""The parameter file ``piezowatch calibrate`` writes and ``--params`` reads (docs/contract.md).

TOML, numbers and names only, so a parameter file can carry no code::

    format = "piezowatch-params"
    version = 1
    sidecar = "params.npz"                  # only when an array was too long to inline

    [actuators."sim/act-000".self_sensing]  # one table per actuator and model
    alpha_c_per_m = 6.54e-8
    steps = "bias+leak+alpha+absorption"
    w1 = {npz = "sim/act-000/acm/w1"}       # an array in the sidecar (np.savez, no pickles)

    [held_out."sim/act-000".self_sensing]   # the fit report: error on the held-out data
    disp_err_pp_frac = 0.0031

Arrays of up to :data:`INLINE_MAX` numbers are written inline as (nested) lists, longer
ones to the sidecar ``.npz`` beside the file (loaded with ``allow_pickle=False``). Loading
checks everything before anything starts (:func:`load_params`): an unknown top-level key,
an unknown model, a parameter missing or of the wrong shape, a value that is not a
number or a plain name, a malformed actuator id: :class:`ParamsError`, one line naming
the file and the key.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> (d / "p.toml").write_text('format = "piezowatch-params"\\nversion = 1\\n[actuators."s/a".nope]\\nx = 1\\n')
70
>>> try:
...     load_params(d / "p.toml")
... except ParamsError as err:
...     print(str(err).replace(str(d), "DIR"))
DIR/p.toml: actuators."s/a".nope: unknown model 'nope' (models: acm, d_eff, dynamics, dynamics_disp, force_mlp, plm, self_sensing)
"""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from piezowatch.ingest.keys import valid_name
from piezowatch.models.calibrated import MODELS, check_params
from piezowatch.models.calibration_data import Fit

FORMAT, VERSION = "piezowatch-params", 1
INLINE_MAX = 256
TOP_KEYS = {"format", "version", "sidecar", "actuators", "held_out"}
_SIDECAR = re.compile(r"[A-Za-z0-9_.-]{1,128}\.npz\Z")   # a file beside the TOML, no path


class ParamsError(ValueError):
    """A parameter file that cannot be used; ``str()`` is one line: ``FILE: KEY: what``."""

    def __init__(self, source: str, key: str, message: str):
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


@dataclass
class CalibrationSet:
    """Loaded parameters: ``{actuator id: {model: params}}`` and the fit reports."""

    params: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    held_out: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    source: str = ""

    def for_actuator(self, aid: str) -> dict[str, dict[str, Any]]:
        """The actuator's models and their parameters ({} when it was not calibrated)."""
        return self.params.get(aid, {})


def _key(aid: str, model: str | None = None, name: str | None = None) -> str:
    return f'actuators."{aid}"' + (f".{model}" if model else "") + (f".{name}" if name else "")


def _plain(x: Any) -> Any:
    return x.tolist() if isinstance(x, np.ndarray) else float(x) if isinstance(x, (np.floating, np.integer)) else x


def write_params(path: str | os.PathLike, fits: dict[str, list[Fit]], inline_max: int = INLINE_MAX) -> Path | None:
    """Write ``{actuator id: fits}`` to ``path``; arrays of more than ``inline_max`` numbers go
    to the sidecar .npz beside it (returned; None when there is none)."""
    path = Path(path)
    sidecar = path.with_suffix(".npz")
    arrays: dict[str, np.ndarray] = {}
    actuators: dict[str, Any] = {}
    held_out: dict[str, Any] = {}
    for aid, model_fits in sorted(fits.items()):
        for fit in model_fits:
            table = actuators.setdefault(aid, {}).setdefault(fit.model, {})
            for name, x in fit.params.items():
                if isinstance(x, np.ndarray) and x.size > inline_max:
                    ref = f"{aid}/{fit.model}/{name}"
                    arrays[ref] = np.asarray(x, np.float64)
                    table[name] = {"npz": ref}
                else:
                    table[name] = _plain(x)
            held_out.setdefault(aid, {})[fit.model] = {k: float(v) for k, v in fit.report.items()}
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    if arrays:
        doc["sidecar"] = sidecar.name
        np.savez(sidecar, **arrays)
    doc["actuators"], doc["held_out"] = actuators, held_out
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(tomli_w.dumps(doc))
    os.replace(tmp, path)
    return sidecar if arrays else None


def _sidecar(doc: dict[str, Any], path: Path) -> dict[str, np.ndarray]:
    name = doc.get("sidecar")
    if name is None:
        return {}
    src = str(path)
    if not isinstance(name, str) or not _SIDECAR.match(name):
        raise ParamsError(src, "sidecar", f"must be a .npz file name beside the file, got {name!r}")
    try:
        with np.load(path.parent / name, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ParamsError(src, "sidecar", f"cannot read {path.parent / name}: {err}") from None


def _resolve(x: Any, arrays: dict[str, np.ndarray]) -> Any:
    """An inline ``{npz = "ref"}`` replaced by its sidecar array; anything else as it is."""
    if isinstance(x, dict):
        if set(x) != {"npz"} or not isinstance(x["npz"], str):
            raise ValueError(f"must be a number, a name, an array or {{npz = \"<key>\"}}, got {x!r}")
        if x["npz"] not in arrays:
            raise ValueError(f"no array {x['npz']!r} in the sidecar")
        return arrays[x["npz"]]
    return x


def _check_actuator(aid: Any, models: Any, arrays: dict[str, np.ndarray], src: str) -> dict[str, dict[str, Any]]:
    site, _, act = str(aid).partition("/")
    if not (valid_name(site) and valid_name(act)):
        raise ParamsError(src, _key(aid), "not an actuator id <site>/<actuator>")
    if not isinstance(models, dict) or not models:
        raise ParamsError(src, _key(aid), "must be a table of models, one at least")
    out = {}
    for model, params in models.items():
        if model not in MODELS:
            raise ParamsError(src, _key(aid, model), f"unknown model {model!r} (models: {', '.join(sorted(MODELS))})")
        if not isinstance(params, dict):
            raise ParamsError(src, _key(aid, model), "must be a table of parameters")
        try:
            resolved = {}
            for k, v in params.items():
                try:
                    resolved[k] = _resolve(v, arrays)
                except ValueError as err:
                    raise ValueError(f"{k}: {err}") from None
            out[model] = check_params(model, resolved)
        except ValueError as err:
            raise ParamsError(src, _key(aid, model), str(err)) from None
    return out


def _check_held_out(doc: dict[str, Any], src: str) -> dict[str, dict[str, dict[str, float]]]:
    held = doc.get("held_out", {})
    ok = isinstance(held, dict) and all(
        isinstance(m, dict) and all(isinstance(r, dict) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in r.values()) for r in m.values())
        for m in held.values())
    if not ok:
        raise ParamsError(src, "held_out", "must hold tables of numbers only")
    return held


def load_params(path: str | os.PathLike) -> CalibrationSet:
    """Read and check a parameter file (module docstring); :class:`ParamsError` when unusable."""
    path, src = Path(path), str(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as err:
        raise ParamsError(src, "", f"cannot read: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ParamsError(src, "", f"not TOML: {err}") from None
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        raise ParamsError(src, unknown[0], "unknown key")
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise ParamsError(src, "format", f"not a parameter file of this version (want format = {FORMAT!r}, "
                                         f"version = {VERSION})")
    actuators = doc.get("actuators")
    if not isinstance(actuators, dict) or not actuators:
        raise ParamsError(src, "actuators", "no actuator is calibrated in this file")
    arrays = _sidecar(doc, path)
    params = {str(aid): _check_actuator(aid, models, arrays, src) for aid, models in actuators.items()}
    return CalibrationSet(params, _check_held_out(doc, src), src)
