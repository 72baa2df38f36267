"""report.html: the forensics report for a person, one table per actuator."""

from __future__ import annotations

import html
import math
from typing import Any

SUMMARY_KEYS = (("temp_rise_c", "temperature rise [°C]", 1), ("temp_c", "temperature [°C]", 1),
                ("ipp_a", "Ipp [A]", 4), ("capacitance_f", "capacitance [F]", 4), ("vpp_v", "Vpp [V]", 1),
                ("drive_hz", "drive frequency [Hz]", 1))

STYLE = """
body{font-family:system-ui,sans-serif;margin:2em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}
.critical{color:#b00;font-weight:bold}.warning{color:#a60}
"""


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.{digits}g}" if abs(v) < 1e-2 or abs(v) >= 1e5 else f"{v:.{digits}f}"
    return html.escape(str(v))


def _ns(t: int | None) -> str:
    if t is None:
        return "–"
    import datetime as dt
    return dt.datetime.fromtimestamp(t / 1e9, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def _table(head: list[str], rows: list[list[str]]) -> str:
    # head is text (event keys come from the stages); rows are cells already escaped
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    out += ["<tr>" + "".join(r) + "</tr>" for r in rows]
    return "".join(out) + "</table>"


def render(report: dict[str, Any]) -> str:
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>piezowatch forensics</title>",
             f"<style>{STYLE}</style></head><body><h1>piezowatch forensics</h1>"]
    parts.append("<h2>Inputs</h2>")
    parts.append(_table(["file", "messages", "corrupt records", "cut short", "error"], [
        [f"<td class=l>{html.escape(i['path'])}</td>", f"<td>{i.get('messages', 0)}</td>",
         f"<td>{i.get('corrupt_records', 0)}</td>", f"<td>{'yes' if i.get('cut_short') else 'no'}</td>",
         f"<td class=l>{html.escape(i.get('error') or '')}</td>"] for i in report["inputs"]]))
    parts.append("<h2>Actuators</h2>")
    parts.append(_table(["actuator", "frames", "bad frames", "first", "last", "alerts", "events"], [
        [f"<td class=l><a href='#{html.escape(aid)}'>{html.escape(aid)}</a></td>", f"<td>{a['frames']}</td>",
         f"<td>{a['bad_frames']}</td>", f"<td>{_ns(a['series']['t_ns'][0] if a['series']['t_ns'] else None)}</td>",
         f"<td>{_ns(a['series']['t_ns'][-1] if a['series']['t_ns'] else None)}</td>",
         f"<td>{len(a['alerts'])}</td>", f"<td>{len(a['events'])}</td>"] for aid, a in report["actuators"].items()]))
    for aid, a in report["actuators"].items():
        parts.append(f"<h3 id='{html.escape(aid)}'>{html.escape(aid)}</h3>")
        bad = ", ".join(f"{html.escape(k)}: {v}" for k, v in sorted(a["bad_by_reason"].items())) or "none"
        stream = a.get("stream", {})
        parts.append(f"<p>{a['frames']} frames accepted, bad frames by reason: {bad}. Stream: "
                     + ", ".join(f"{html.escape(k)} {v}" for k, v in stream.items() if isinstance(v, int) and v) + "</p>")
        rows = []
        for key, label, digits in SUMMARY_KEYS:
            col = [v for v in a["series"].get(key, []) if v is not None]
            if col:
                rows.append([f"<td class=l>{label}</td>", f"<td>{_fmt(min(col), digits)}</td>",
                             f"<td>{_fmt(max(col), digits)}</td>", f"<td>{_fmt(col[-1], digits)}</td>"])
        if rows:
            parts.append(_table(["estimate", "min", "max", "last"], rows))
        if a["alerts"]:
            parts.append(_table(["rule", "severity", "starts", "ends", "summary"], [
                [f"<td class=l>{html.escape(x['rule'])}</td>",
                 f"<td class='l {html.escape(x['severity'])}'>{html.escape(x['severity'])}</td>",
                 f"<td>{_ns(x['starts_at_ns'])}</td>", f"<td>{_ns(x['ends_at_ns'])}</td>",
                 f"<td class=l>{html.escape(x['annotations'].get('summary', ''))}</td>"] for x in a["alerts"]]))
        if a["events"]:
            shown = a["events"][:200]
            keys = sorted({k for e in shown for k in e} - {"kind", "t_ns"})
            parts.append(_table(["kind", "time", *keys], [
                [f"<td class=l>{html.escape(str(e.get('kind')))}</td>", f"<td>{_ns(e.get('t_ns'))}</td>",
                 *[f"<td>{_ns(e.get(k)) if k.endswith('_ns') else _fmt(e.get(k))}</td>" for k in keys]] for e in shown]))
            if len(a["events"]) > len(shown):
                parts.append(f"<p>… and {len(a['events']) - len(shown)} more events in report.json</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
