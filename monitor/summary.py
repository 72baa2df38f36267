"""What a person is shown of a report's series: only physical values of windows the monitor trusted.

A summary (min, max, last, peak temperature) skips:

* for a temperature (``temp_c``, ``temp_rise_c``, ``temp_rise_*_c`` and their ``_sigma``):
  the windows the temperature stage marked ``temp_implausible`` = 1 (a rise carried on
  through a depolarisation, not read) or ``temp_measured`` = 0 (no reading at all, e.g. the
  current is gone);
* for every key with a physical domain (:data:`PHYSICAL`): a value outside it (a
  capacitance fitted below zero once a wire broke, a negative loss tangent).

report.json and the tables keep every value as the monitor computed it; only what is
summarised or drawn is filtered, and :func:`valid_mask` says which points are.

>>> s = {"t_ns": [1, 2, 3], "temp_c": [25.0, 60.0, 30.0], "temp_implausible": [0.0, 1.0, 0.0],
...      "capacitance_f": [2e-6, -4.7e-11, None]}
>>> summarise(s, "temp_c"), summarise(s, "capacitance_f")
((25.0, 30.0, 30.0), (2e-06, 2e-06, 2e-06))
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

# Open (>) or closed (>=) lower bounds of a key's physical domain.
PHYSICAL: dict[str, tuple[str, float]] = {
    "capacitance_f": (">", 0.0), "diag_capacitance_f": (">", 0.0), "baseline_capacitance_f": (">", 0.0),
    "tan_delta": (">=", 0.0), "loss_tangent": (">=", 0.0), "loss_power_w": (">=", 0.0),
    "conductance_s": (">=", 0.0), "dc_conductance_s": (">=", 0.0), "diag_conductance_s": (">=", 0.0),
    "ipp_a": (">=", 0.0), "vpp_v": (">=", 0.0), "i_rms_a": (">=", 0.0), "v_rms_v": (">=", 0.0),
    "drive_hz": (">", 0.0), "thermal_tau_s": (">", 0.0), "thermal_resistance_c_per_w": (">", 0.0),
    "wear_remaining_life_s": (">=", 0.0), "time_to_max_temp_s": (">=", 0.0),
    "temp_c": (">=", -273.15), "predicted_steady_temp_c": (">=", -273.15),
    "amplitude_scale": (">=", 0.0),
}
SEVERITY_RANK = {"critical": 3, "error": 3, "warning": 2, "info": 1}


def is_temperature(key: str) -> bool:
    """A key read from the temperature estimate (the ones ``temp_implausible`` speaks for)."""
    return key == "temp_c" or (key.startswith("temp_rise") and key.endswith("_c"))


def as_floats(values: Sequence[Any]) -> np.ndarray:
    """A series as float64, None (and any non-number) as NaN."""
    try:
        return np.array(values, dtype=np.float64)    # None -> NaN
    except (TypeError, ValueError):                  # strings: no number to show
        return np.array([v if isinstance(v, (int, float)) else np.nan for v in values], dtype=np.float64)


def _in_domain(key: str, v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        if "_sigma" in key:
            return v >= 0.0
        bound = PHYSICAL.get(key)
        if bound is None:
            return np.ones(v.shape, dtype=bool)
        op, lo = bound
        return v > lo if op == ">" else v >= lo


def valid_mask(series: dict[str, Sequence[Any]], key: str, values: np.ndarray | None = None) -> np.ndarray:
    """Per window: does ``series[key]`` hold a number worth showing (module docstring)?
    ``values``: the key's points as :func:`as_floats` gives them, when the caller has them."""
    v = as_floats(series.get(key) or []) if values is None else values
    ok = np.isfinite(v) & _in_domain(key, v)
    if is_temperature(key):
        for flag, bad in (("temp_implausible", 1.0), ("temp_measured", 0.0)):
            f = series.get(flag)
            if f and len(f) == len(v):
                ok &= as_floats(f) != bad
    return ok


def valid_values(series: dict[str, Sequence[Any]], key: str) -> np.ndarray:
    v = as_floats(series.get(key) or [])
    return v[valid_mask(series, key, v)]


def summarise(series: dict[str, Sequence[Any]], key: str) -> tuple[float, float, float] | None:
    """(min, max, last) over the windows worth showing, or None when there is none."""
    vals = valid_values(series, key)
    return (float(vals.min()), float(vals.max()), float(vals[-1])) if vals.size else None


def peak_temperature_c(actuator: dict[str, Any]) -> float | None:
    """The highest trusted temperature: ``temp_c``, else ambient plus ``temp_rise_c``."""
    s = actuator["series"]
    got = summarise(s, "temp_c")
    if got is not None:
        return got[1]
    rise = summarise(s, "temp_rise_c")
    ambient = (actuator.get("descriptor") or {}).get("ambient_c", 25.0)
    return None if rise is None else ambient + rise[1]


def impacts(actuator: dict[str, Any]) -> int:
    return sum(1 for e in actuator["events"] if e.get("kind") == "impact")


def worst_state(actuator: dict[str, Any]) -> tuple[str, str]:
    """(severity, text): the most severe alert of the actuator and whether it was still
    firing at the end; ``("ok", "no alert")`` without one."""
    alerts = actuator["alerts"]
    if not alerts:
        return "ok", "no alert"
    worst = max(alerts, key=lambda a: (SEVERITY_RANK.get(a["severity"], 0), a["ends_at_ns"] is None, a["starts_at_ns"]))
    rules = sorted({a["rule"] for a in alerts if a["severity"] == worst["severity"]})
    still = any(a["ends_at_ns"] is None for a in alerts if a["severity"] == worst["severity"])
    return worst["severity"], ", ".join(rules) + (" (firing at the end)" if still else " (resolved)")
