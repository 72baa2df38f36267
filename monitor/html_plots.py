"""The plots of report.html as Plotly figure dicts, written straight from the report.

One figure per actuator, its rows stacked on one time axis (``matches``): an alert strip
(one bar per alert, a row per rule), temperature with its ±1σ band (``<key>_sigma_<unit>``,
the contract's suffix) and the thermal model's steady-state prediction, drive (Ipp, Vpp,
frequency), capacitance and loss, insulation and leakage, wear drift with the remaining
life, the compensation scale, impacts sized by force. Alert spans are shaded across every
row. A row whose keys hold nothing worth showing is left out; a new key is a line in
:data:`PANELS`.

Only what :mod:`piezowatch.monitor.summary` trusts is drawn (temperatures of windows
marked implausible or unmeasured are grey markers, "held"; values outside their physical
domain are gaps). More than ``MAX_POINTS`` windows are drawn by :func:`decimate`. Numbers
travel as base64 typed arrays (times float64 ms, values float32), as plotly.js reads them.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from piezowatch.monitor import summary

MAX_POINTS = 2000        # per row: more windows than this are drawn as min/max envelopes
MAX_IMPACTS = 5000       # impact markers per actuator (the strongest kept)
ROW_PX, STRIP_ROW_PX, GAP_PX, MARGIN_PX = 170, 22, 46, 40
SEVERITY_COLOUR = {"critical": "#d62728", "error": "#d62728", "warning": "#ff7f0e", "info": "#1f77b4"}


@dataclass(frozen=True)
class Trace:
    """One line of a row: a series key, its label, its axis (0 left, 1 and 2 right), a scale."""

    key: str
    label: str
    axis: int = 0
    scale: float = 1.0
    dash: str = "solid"
    colour: str = "#1f77b4"


# Per row: title, the axes' titles (left first), traces.
PANELS: tuple[tuple[str, tuple[str, ...], tuple[Trace, ...]], ...] = (
    ("Drive", ("Ipp [A]", "Vpp [V]", "drive [Hz]"), (
        Trace("ipp_a", "Ipp [A]"), Trace("vpp_v", "Vpp [V]", 1, colour="#2ca02c"),
        Trace("drive_hz", "drive frequency [Hz]", 2, colour="#9467bd"))),
    ("Capacitance and loss", ("capacitance [F]", "loss tangent"), (
        Trace("capacitance_f", "capacitance [F]"),
        Trace("tan_delta", "loss tangent (tan δ)", 1, colour="#d62728"))),
    ("Insulation and leakage", ("insulation loss [decades]", "DC leakage [S]"), (
        Trace("insulation_decades", "insulation loss [decades]"),
        Trace("dc_conductance_s", "DC leakage conductance [S]", 1, colour="#8c564b"))),
    ("Wear", ("drift [%]", "remaining life [h]"), (
        Trace("wear_drift_frac", "wear drift [%]", scale=100.0),
        Trace("wear_remaining_life_s", "remaining life [h]", 1, scale=1 / 3600, dash="dash", colour="#e377c2"))),
    ("Compensation", ("amplitude scale",), (
        Trace("amplitude_scale", "amplitude scale"), Trace("comp_setpoint", "setpoint", dash="dash", colour="#7f7f7f"))),
)


# --------------------------------------------------------------------------- data


def typed(values: np.ndarray, dtype: str = "f4") -> dict[str, str]:
    """An array as plotly.js reads it: ``{"dtype", "bdata"}`` (little-endian, base64).

    >>> typed(np.array([1.0, np.nan]))
    {'dtype': 'f4', 'bdata': 'AACAPwAAwH8='}
    """
    arr = np.ascontiguousarray(values, dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "bdata": base64.b64encode(arr.tobytes()).decode("ascii")}


def floats(series: dict[str, Sequence[Any]], key: str, scale: float = 1.0) -> np.ndarray:
    """The key's points worth showing as float64, NaN elsewhere (gaps in the line)."""
    v = summary.as_floats(series.get(key) or [])
    return np.where(summary.valid_mask(series, key, v), v * scale, np.nan)


def decimate(t_ms: np.ndarray, columns: dict[str, np.ndarray], max_points: int = MAX_POINTS):
    """At most ``max_points`` rows: runs of ``b`` windows become two rows, the run's minimum
    at its first time and its maximum at its last, so a spike of one window still shows.

    >>> t = np.arange(10.0); x = np.array([0, 0, 9, 0, 0, 0, 0, 0, 0, 1.0])
    >>> td, cols = decimate(t, {"x": x}, max_points=4)
    >>> td.tolist(), cols["x"].tolist()
    ([0.0, 4.0, 5.0, 9.0], [0.0, 9.0, 0.0, 1.0])
    """
    n = len(t_ms)
    if n <= max_points:
        return t_ms, columns
    b = math.ceil(n / (max_points // 2))
    starts = np.arange(0, n, b)
    ends = np.minimum(starts + b, n) - 1
    t_out = np.empty(2 * len(starts))
    t_out[0::2], t_out[1::2] = t_ms[starts], t_ms[ends]
    out = {}
    for k, v in columns.items():
        col = np.empty(2 * len(starts))
        col[0::2], col[1::2] = np.fmin.reduceat(v, starts), np.fmax.reduceat(v, starts)
        out[k] = col
    return t_out, out


def t_ms(t_ns: Sequence[Any]) -> np.ndarray:
    return summary.as_floats(t_ns) / 1e6


# --------------------------------------------------------------------------- rows


@dataclass
class Row:
    """One row of an actuator's figure: its traces and axes before they are laid out."""

    title: str
    axes: list[dict[str, Any]]          # one per y axis of the row, left first
    traces: list[dict[str, Any]]        # each with "_axis": its index in axes
    px: int = ROW_PX


def _line(t: np.ndarray, y: np.ndarray, name: str, axis: int, **kw: Any) -> dict[str, Any]:
    return {"type": "scatter", "mode": "lines", "x": typed(t, "f8"), "y": typed(y), "name": name,
            "_axis": axis, "connectgaps": False, "line": {"width": 1.5, **kw.pop("line", {})}, **kw}


def _axis(title: str, **kw: Any) -> dict[str, Any]:
    # SI prefixes on the ticks: 2.5µ (F), 200m (A), as a physicist reads them
    return {"title": {"text": title, "font": {"size": 11}}, "zeroline": False, "exponentformat": "SI", **kw}


def panel_row(series: dict[str, Any], times: np.ndarray, spec: tuple) -> Row | None:
    """A row of :data:`PANELS`, or None when none of its keys has a value to show."""
    title, axis_titles, traces = spec
    cols = {tr.key: floats(series, tr.key, tr.scale) for tr in traces}
    cols = {k: v for k, v in cols.items() if np.isfinite(v).any()}
    if not cols:
        return None
    t, dec = decimate(times, cols)
    used = sorted({tr.axis for tr in traces if tr.key in dec})
    row = Row(title, [_axis(axis_titles[i]) for i in used], [])
    for tr in traces:
        if tr.key in dec:
            row.traces.append(_line(t, dec[tr.key], tr.label, used.index(tr.axis),
                                    line={"color": tr.colour, "dash": tr.dash}))
    return row


def sigma_key(series: dict[str, Any], key: str) -> str | None:
    """``temp_rise_c`` -> ``temp_rise_sigma_c`` (the contract's suffix); ``temp_c`` shares the rise's.

    >>> sigma_key({"temp_rise_sigma_c": []}, "temp_c"), sigma_key({}, "temp_c")
    ('temp_rise_sigma_c', None)
    """
    stem, _, unit = key.rpartition("_")
    for cand in (f"{stem}_sigma_{unit}", "temp_rise_sigma_c" if key == "temp_c" else None):
        if cand and cand in series:
            return cand
    return None


def _held(series: dict[str, Any], key: str, n: int) -> np.ndarray:
    """Temperatures the monitor did not read (implausible or unmeasured windows): drawn grey."""
    held = np.zeros(n, dtype=bool)
    for flag, bad in (("temp_implausible", 1.0), ("temp_measured", 0.0)):
        if series.get(flag) and len(series[flag]) == n:
            held |= summary.as_floats(series[flag]) == bad
    v = summary.as_floats(series.get(key) or [None] * n)
    return np.where(held, v, np.nan)


def temperature_row(actuator: dict[str, Any], times: np.ndarray) -> Row | None:
    s = actuator["series"]
    key = "temp_c" if "temp_c" in s else "temp_rise_c"
    cols = {"temp": floats(s, key), "held": _held(s, key, len(times))}
    sig = sigma_key(s, key)
    if sig is not None:
        sigma = floats(s, sig)
        cols["lo"], cols["hi"] = cols["temp"] - sigma, cols["temp"] + sigma
    if key == "temp_c" and "predicted_steady_temp_c" in s:
        cols["pred"] = floats(s, "predicted_steady_temp_c")
    if not any(np.isfinite(v).any() for v in cols.values()):
        return None
    t, dec = decimate(times, cols)
    limit = (actuator.get("descriptor") or {}).get("max_temp_c")
    # The axis spans the estimate, its band and the held points; the prediction is drawn where it falls
    # within (a steady state of thousands of degrees, a failing actuator's, would flatten the rest).
    shown = np.concatenate([v[np.isfinite(v)] for k, v in dec.items() if k != "pred"] + [np.zeros(0)])
    if not shown.size:
        shown = dec["pred"][np.isfinite(dec["pred"])]
    lo, hi = float(shown.min()), float(shown.max())
    if key == "temp_c" and isinstance(limit, (int, float)) and hi >= limit - 20.0:
        hi = max(hi, float(limit))   # the limit is drawn when the temperature came within 20 °C of it
    else:
        limit = None
    pad = max((hi - lo) * 0.08, 0.5)
    row = Row("Temperature", [_axis("temperature [°C]" if key == "temp_c" else "rise [°C]", range=[lo - pad, hi + pad])], [])
    if "lo" in dec and np.isfinite(dec["lo"]).any():
        band = {"color": "rgba(31,119,180,0)"}
        row.traces.append(_line(t, dec["lo"], "−1σ", 0, line=band, showlegend=False, hoverinfo="skip"))
        row.traces.append(_line(t, dec["hi"], "±1σ", 0, line=band, fill="tonexty", fillcolor="rgba(31,119,180,0.25)"))
    row.traces.append(_line(t, dec["temp"], "estimate", 0, line={"color": "#1f77b4", "width": 1.8}))
    if "pred" in dec and np.isfinite(dec["pred"]).any():
        row.traces.append(_line(t, dec["pred"], "thermal model: steady state", 0, line={"color": "#ff7f0e", "dash": "dash"}))
    if np.isfinite(dec["held"]).any():
        row.traces.append({**_line(t, dec["held"], "held / not measured", 0), "mode": "markers",
                           "marker": {"size": 3, "color": "#999999"}})
    if limit is not None and len(times):
        lim_t = np.array([np.nanmin(times), np.nanmax(times)])
        row.traces.append(_line(lim_t, np.array([limit, limit], dtype=float), "limit (max_temp_c)", 0,
                                line={"color": "#d62728", "dash": "dot", "width": 1}))
    return row


def impacts_row(actuator: dict[str, Any]) -> Row | None:
    ev = [e for e in actuator["events"] if e.get("kind") == "impact" and isinstance(e.get("t_ns"), int)]
    if not ev:
        return None
    by = "force_n" if any(isinstance(e.get("force_n"), (int, float)) for e in ev) else "peak_a"
    mag = np.array([abs(e[by]) if isinstance(e.get(by), (int, float)) else 0.0 for e in ev])
    keep = np.sort(np.argsort(-mag, kind="stable")[:MAX_IMPACTS])
    mag, top = mag[keep], float(mag.max()) or 1.0
    t = np.array([ev[i]["t_ns"] / 1e6 for i in keep])
    title = f"Impacts ({len(ev)}" + (f", the {MAX_IMPACTS} strongest drawn)" if len(ev) > MAX_IMPACTS else ")")
    label = "force [N]" if by == "force_n" else "|peak current| [A]"
    marker = {"size": typed(4 + 16 * np.sqrt(mag / top)), "color": "#8c564b", "opacity": 0.55}
    return Row(title, [_axis(label)], [{**_line(t, mag, label, 0), "mode": "markers", "marker": marker}])


def alert_strip(alerts: list[dict[str, Any]], by: str = "rule", title: str = "Alerts") -> Row:
    """Alert spans as horizontal bars, one row per ``by`` (rule names, or actuators for the fleet)."""
    end_ms = max([a["starts_at_ns"] / 1e6 for a in alerts] + [a["_end_ms"] for a in alerts])
    traces = []
    for sev in sorted({a["severity"] for a in alerts}, key=lambda s: -summary.SEVERITY_RANK.get(s, 0)):
        mine = [a for a in alerts if a["severity"] == sev]
        start = np.array([a["starts_at_ns"] / 1e6 for a in mine])
        end = np.array([a["ends_at_ns"] / 1e6 if a["ends_at_ns"] is not None else max(a["_end_ms"], end_ms) for a in mine])
        traces.append({"type": "bar", "orientation": "h", "y": [a[by] for a in mine], "base": typed(start, "f8"),
                       "x": typed(np.maximum(end - start, 1.0), "f8"), "name": sev, "_axis": 0,
                       "marker": {"color": SEVERITY_COLOUR.get(sev, "#999999")},
                       "text": [f"{a['rule']} ({a.get('actuator', '')})" if by != "rule" else a["rule"] for a in mine],
                       "hovertext": [a["annotations"].get("summary", a["rule"]) for a in mine],
                       "hoverinfo": "text", "textposition": "none"})
    rows = len({a[by] for a in alerts})
    return Row(title, [{"type": "category", "automargin": True, "categoryorder": "category descending"}],
               traces, px=max(60, STRIP_ROW_PX * rows + 20))


# --------------------------------------------------------------------------- figures


def _shapes(alerts: list[dict[str, Any]], end_ms: float) -> list[dict[str, Any]]:
    return [{"type": "rect", "xref": "x", "yref": "paper", "y0": 0, "y1": 1, "layer": "below",
             "x0": a["starts_at_ns"] / 1e6, "x1": a["ends_at_ns"] / 1e6 if a["ends_at_ns"] is not None else end_ms,
             "fillcolor": SEVERITY_COLOUR.get(a["severity"], "#999999"), "opacity": 0.12, "line": {"width": 0}}
            for a in alerts]


def _row_axes(layout: dict[str, Any], row: Row, r: int, first_y: int, domain: list[float]) -> list[str]:
    """Put row ``r``'s x axis and y axes (numbered from ``first_y``) into ``layout``; their names."""
    xname = "x" if r == 0 else f"x{r + 1}"
    names = []
    for k, ax in enumerate(row.axes):
        n = first_y + k
        yname = "y" if n == 1 else f"y{n}"
        spec = {**ax, "domain": domain, "anchor": xname}
        if k:
            spec.update(overlaying=names[0], side="right", showgrid=False)
            if k > 1:
                spec.update(anchor="free", autoshift=True)
        layout["yaxis" if n == 1 else f"yaxis{n}"] = spec
        names.append(yname)
    layout["xaxis" if r == 0 else f"xaxis{r + 1}"] = {
        "type": "date", "anchor": names[0], **({"matches": "x"} if r else {}), "showgrid": True}
    return names


def figure(rows: list[Row], alerts: list[dict[str, Any]], x_range: tuple[float, float]) -> dict[str, Any]:
    """A Plotly figure (``data``, ``layout``) of ``rows`` stacked on one time axis."""
    plot_px = sum(r.px for r in rows) + GAP_PX * (len(rows) - 1)
    layout: dict[str, Any] = {"height": plot_px + 2 * MARGIN_PX, "margin": {"l": 80, "r": 110, "t": MARGIN_PX, "b": MARGIN_PX},
                              "hovermode": "closest", "annotations": [], "bargap": 0.25,
                              "shapes": _shapes(alerts, x_range[1]), "font": {"size": 11}}
    data: list[dict[str, Any]] = []
    top, first_y = 1.0, 1
    for r, row in enumerate(rows):
        bottom = max(top - row.px / plot_px, 0.0)
        names = _row_axes(layout, row, r, first_y, [bottom, top])
        first_y += len(row.axes)
        legend = "legend" if r == 0 else f"legend{r + 1}"
        layout[legend] = {"x": 0.005, "y": top, "xanchor": "left", "yanchor": "top", "orientation": "h",
                          "bgcolor": "rgba(255,255,255,0.7)", "font": {"size": 10}}
        layout["annotations"].append({"text": f"<b>{row.title}</b>", "xref": "paper", "yref": "paper", "x": 0,
                                      "y": top, "yanchor": "bottom", "xanchor": "left", "showarrow": False})
        for tr in row.traces:
            tr = dict(tr)
            axis = tr.pop("_axis")
            data.append({**tr, "xaxis": "x" if r == 0 else f"x{r + 1}", "yaxis": names[axis], "legend": legend})
        top = bottom - GAP_PX / plot_px
    layout["xaxis"]["range"] = list(x_range)
    return {"data": data, "layout": layout}


def actuator_figure(actuator: dict[str, Any], x_range: tuple[float, float]) -> dict[str, Any] | None:
    """The figure of one actuator, or None when it has nothing to draw."""
    s = actuator["series"]
    times = t_ms(s.get("t_ns") or [])
    alerts = [{**a, "_end_ms": x_range[1]} for a in actuator["alerts"]]
    rows = [alert_strip(alerts)] if alerts else []
    rows += [temperature_row(actuator, times), *(panel_row(s, times, spec) for spec in PANELS), impacts_row(actuator)]
    rows = [r for r in rows if r is not None]
    return figure(rows, actuator["alerts"], x_range) if rows else None


def fleet_figure(report: dict[str, Any], x_range: tuple[float, float]) -> dict[str, Any] | None:
    """The alert timeline of the whole fleet (a row per actuator), or None without alerts."""
    alerts = [{**x, "actuator": aid, "_end_ms": x_range[1]} for aid, a in report["actuators"].items() for x in a["alerts"]]
    if not alerts:
        return None
    return figure([alert_strip(alerts, by="actuator", title="Alert timeline of the fleet")], [], x_range)


def span_ms(report: dict[str, Any]) -> tuple[float, float]:
    """The time span of the whole report (windows and events), in ms since the epoch."""
    lo, hi = math.inf, -math.inf
    for a in report["actuators"].values():
        t = [x for x in a["series"].get("t_ns") or [] if x is not None]
        t += [e["t_ns"] for e in a["events"] if isinstance(e.get("t_ns"), int)]
        if t:
            lo, hi = min(lo, min(t) / 1e6), max(hi, max(t) / 1e6)
    if not math.isfinite(lo):
        return 0.0, 1000.0
    return lo, hi if hi > lo else lo + 1000.0
