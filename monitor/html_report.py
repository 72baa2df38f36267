"""report.html: the forensics report a person reads first, one self-contained file.

Plotly draws the plots (:mod:`piezowatch.monitor.html_plots`); plotly.js, from the
``plotly`` package, is inlined once, so the file opens offline and loads nothing from
anywhere. The page: the inputs; the fleet, one row per actuator with its worst state,
and an alert timeline of the whole fleet; then per actuator its counters, a summary
(min, max, last of what the monitor trusted, :mod:`piezowatch.monitor.summary`), its
alerts, its plots and its events. Every plot of the page shares one time axis: pan or
zoom one and the others follow (a few lines of script below the figures).
"""

from __future__ import annotations

import datetime as dt
import html
import math
from typing import Any

import numpy as np
import orjson

from piezowatch.monitor import html_plots, summary

MAX_EVENT_ROWS = 50      # rows of the events table per actuator (all are in report.json and the tables)

SUMMARY_KEYS = (("temp_c", "temperature [°C]"), ("temp_rise_c", "temperature rise [°C]"),
                ("ipp_a", "Ipp [A]"), ("vpp_v", "Vpp [V]"), ("drive_hz", "drive frequency [Hz]"),
                ("capacitance_f", "capacitance [F]"), ("tan_delta", "loss tangent"),
                ("insulation_decades", "insulation loss [decades]"), ("wear_drift_frac", "wear drift"),
                ("wear_remaining_life_s", "wear: remaining life [s]"), ("amplitude_scale", "compensation scale"))

STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em 2em;color:#222;max-width:1250px}
table{border-collapse:collapse;margin:0.5em 0 1.2em;font-size:0.92em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}
.critical,.error{color:#b00;font-weight:bold}.warning{color:#a60;font-weight:bold}.ok{color:#080}
section.actuator{border-top:2px solid #ddd;margin-top:2em}
.note{color:#666;font-size:0.9em}
"""

# Draw every figure; then keep their time axes together. Each figure's first x axis is "xaxis"
# and its other rows match it, so one relayout per other figure moves them all.
SCRIPT = r"""
(function () {
  const figs = JSON.parse(document.getElementById("piezowatch-figures").textContent);
  const config = {responsive: true, displaylogo: false, scrollZoom: true};
  const divs = [];
  const drawn = Object.entries(figs).map(([id, fig]) => {
    const div = document.getElementById(id);
    divs.push(div);
    return Plotly.newPlot(div, fig.data, fig.layout, config).then(() => { div.dataset.rendered = "1"; });
  });
  let busy = false;
  function follow(src, ev) {
    if (busy) return;
    const key = Object.keys(ev).find(k => /^xaxis\d*\.(range|autorange)/.test(k));
    if (key === undefined) return;
    const axis = key.split(".")[0];
    const update = ev[axis + ".autorange"] ? {"xaxis.autorange": true}
      : {"xaxis.range": [ev[axis + ".range[0]"], ev[axis + ".range[1]"]]};
    if (!ev[axis + ".autorange"] && update["xaxis.range"][0] === undefined) return;
    busy = true;
    Promise.all(divs.filter(d => d !== src).map(d => Plotly.relayout(d, update))).finally(() => { busy = false; });
  }
  window.piezowatchRendered = Promise.all(drawn).then(() => {
    divs.forEach(d => d.on("plotly_relayout", ev => follow(d, ev)));
    document.body.dataset.rendered = String(divs.length);
  });
})();
"""


def _plotly_js() -> str:
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


# --------------------------------------------------------------------------- page


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e-2 or abs(v) >= 1e5 else f"{v:.{min(digits, 3)}f}"
    return html.escape(str(v))


def _ns(t: int | None) -> str:
    if t is None:
        return "–"
    return dt.datetime.fromtimestamp(t / 1e9, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def _table(head: list[str], rows: list[list[str]]) -> str:
    # head is text; rows are cells already escaped
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    out += ["<tr>" + "".join(r) + "</tr>" for r in rows]
    return "".join(out) + "</table>"


def _inputs_table(report: dict[str, Any]) -> str:
    return _table(["file", "messages", "corrupt records", "cut short", "error"], [
        [f"<td class=l>{html.escape(i['path'])}</td>", f"<td>{i.get('messages', 0)}</td>",
         f"<td>{i.get('corrupt_records', 0)}</td>", f"<td>{'yes' if i.get('cut_short') else 'no'}</td>",
         f"<td class=l>{html.escape(i.get('error') or '')}</td>"] for i in report["inputs"]])


def _overview_table(report: dict[str, Any]) -> str:
    rows = []
    for aid, a in report["actuators"].items():
        sev, text = summary.worst_state(a)
        t = [x for x in a["series"].get("t_ns") or [] if x is not None]
        rows.append([f"<td class=l><a href='#{html.escape(aid)}'>{html.escape(aid)}</a></td>",
                     f"<td class='l {html.escape(sev)}'>{html.escape(sev)}: {html.escape(text)}</td>",
                     f"<td>{a['frames']}</td>", f"<td>{a['bad_frames']}</td>", f"<td>{len(a['alerts'])}</td>",
                     f"<td>{_fmt(summary.peak_temperature_c(a))}</td>", f"<td>{summary.impacts(a)}</td>",
                     f"<td>{_ns(min(t) if t else None)}</td>", f"<td>{_ns(max(t) if t else None)}</td>"])
    return _table(["actuator", "worst state", "frames", "bad frames", "alerts", "peak temperature [°C]",
                   "impacts", "first window", "last window"], rows)


def _summary_table(series: dict[str, Any]) -> str:
    rows = []
    for key, label in SUMMARY_KEYS:
        got = summary.summarise(series, key)
        if got is None:
            continue
        values = summary.as_floats(series.get(key) or [])
        hidden = int((~np.isnan(values) & ~summary.valid_mask(series, key, values)).sum())
        rows.append([f"<td class=l>{html.escape(label)}</td>", *[f"<td>{_fmt(v)}</td>" for v in got],
                     f"<td>{hidden or ''}</td>"])
    head = ["estimate", "min", "max", "last", "windows left out"]
    note = ("<p class=note>Left out: windows whose temperature the monitor marked implausible or "
            "unmeasured, and values outside their physical range (report.json has them all).</p>")
    return (_table(head, rows) + note) if rows else ""


def _alerts_table(alerts: list[dict[str, Any]]) -> str:
    if not alerts:
        return ""
    return _table(["rule", "severity", "starts", "ends", "summary"], [
        [f"<td class=l>{html.escape(x['rule'])}</td>",
         f"<td class='l {html.escape(x['severity'])}'>{html.escape(x['severity'])}</td>",
         f"<td>{_ns(x['starts_at_ns'])}</td>", f"<td>{_ns(x['ends_at_ns'])}</td>",
         f"<td class=l>{html.escape(x['annotations'].get('summary', ''))}</td>"] for x in alerts])


def _events_table(events: list[dict[str, Any]]) -> str:
    if not events:
        return ""
    shown = events[:MAX_EVENT_ROWS]
    keys = sorted({k for e in shown for k in e} - {"kind", "t_ns"})
    head = f"Events: {len(events)}" + (f" (the first {len(shown)} below)" if len(events) > len(shown) else "")
    out = f"<details><summary>{head}</summary>" + _table(["kind", "time", *keys], [
        [f"<td class=l>{html.escape(str(e.get('kind')))}</td>", f"<td>{_ns(e.get('t_ns'))}</td>",
         *[f"<td>{_ns(e.get(k)) if k.endswith('_ns') else _fmt(e.get(k))}</td>" for k in keys]] for e in shown])
    if len(events) > len(shown):
        out += f"<p class=note>… and {len(events) - len(shown)} more events in report.json</p>"
    return out + "</details>"


def _actuator_section(aid: str, a: dict[str, Any], plot_div: str) -> str:
    bad = ", ".join(f"{html.escape(k)}: {v}" for k, v in sorted(a["bad_by_reason"].items())) or "none"
    stream = ", ".join(f"{html.escape(k)} {v}" for k, v in (a.get("stream") or {}).items()
                       if isinstance(v, int) and not isinstance(v, bool) and v)
    return "".join([
        f"<section class=actuator id='{html.escape(aid)}' data-actuator='{html.escape(aid)}'>",
        f"<h2>{html.escape(aid)}</h2>",
        f"<p>{a['frames']} frames accepted, bad frames by reason: {bad}. Stream: {stream or 'no gap, restart or duplicate'}.</p>",
        _summary_table(a["series"]), _alerts_table(a["alerts"]), plot_div, _events_table(a["events"]), "</section>"])


def _figures_json(figs: dict[str, dict[str, Any]]) -> str:
    # Inside <script type=application/json>: only "</" could end the element early.
    return orjson.dumps(figs).decode().replace("</", "<\\/")


def render(report: dict[str, Any]) -> str:
    """The page for a report (the dict of report.json)."""
    x_range = html_plots.span_ms(report)
    figs: dict[str, dict[str, Any]] = {}
    fleet = html_plots.fleet_figure(report, x_range)
    if fleet is not None:
        figs["plot-fleet"] = fleet
    plot_ids = {}
    for k, (aid, a) in enumerate(report["actuators"].items()):
        fig = html_plots.actuator_figure(a, x_range)
        if fig is not None:
            plot_ids[aid] = f"plot-{k}"
            figs[plot_ids[aid]] = fig
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>piezowatch forensics</title>",
             f"<style>{STYLE}</style>"]
    if figs:
        parts.append(f"<script>{_plotly_js()}</script>")
    parts += ["</head><body>", "<h1>piezowatch forensics</h1>", "<h2>Inputs</h2>", _inputs_table(report),
              "<h2>Fleet</h2>", _overview_table(report)]
    if fleet is not None:
        parts.append("<div id='plot-fleet' class='piezowatch-plot' data-actuator=''></div>")
    parts.append("<p class=note>Plots: drag to zoom, double-click to reset; every plot follows the time axis of "
                 "the one you move. Click a legend entry to hide its line. Alert spans are shaded (red critical, "
                 "orange warning). More than 2,000 windows are drawn as the minimum and maximum of each run of "
                 "windows; report.json and the tables hold every window.</p>")
    for aid, a in report["actuators"].items():
        div = (f"<div id='{plot_ids[aid]}' class='piezowatch-plot' data-actuator='{html.escape(aid)}'></div>"
               if aid in plot_ids else "<p class=note>Nothing to plot.</p>")
        parts.append(_actuator_section(aid, a, div))
    if figs:
        parts.append(f"<script type='application/json' id='piezowatch-figures'>{_figures_json(figs)}</script>")
        parts.append(f"<script>{SCRIPT}</script>")
    parts.append("</body></html>")
    return "\n".join(parts)
