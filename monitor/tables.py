"""The forensics report as three long tables for analysts (docs/contract.md, "Tables for analysts").

``series``: one row per actuator and window, columns ``actuator``, ``time`` (UTC,
timezone-aware), ``t_ns``, then every series key of report.json (the same for
every actuator). ``events``: one row per event (``kind``, ``t_ns`` and the event's
fields; a list becomes its JSON text). ``alerts``: one row per alert instance, its
``time`` when it started; ``labels`` and ``annotations`` as JSON text, the summary
also in its own column.

:func:`export` writes them as ``series.<ext>``, ``events.<ext>``, ``alerts.<ext>``
(Parquet through pyarrow, or CSV); :func:`load` reads them back (or builds them from
``report.json`` when no table was exported), as :class:`Tables`.

>>> rep = {"actuators": {"s/a": {"series": {"t_ns": [1767225600250000000], "temp_c": [25.5]},
...        "events": [{"kind": "impact", "t_ns": 1767225600300000000, "force_n": 12.0}],
...        "alerts": []}}}
>>> t = tables(rep)
>>> t.series[["actuator", "time", "temp_c"]].to_dict("records")
[{'actuator': 's/a', 'time': Timestamp('2026-01-01 00:00:00.250000+0000', tz='UTC'), 'temp_c': 25.5}]
>>> list(t.events.columns), list(t.alerts.columns)[:4]
(['actuator', 'time', 't_ns', 'kind', 'force_n'], ['actuator', 'time', 't_ns', 'rule'])
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from piezowatch.monitor.report import write_atomic_many

FORMATS = ("parquet", "csv")
TABLES = ("series", "events", "alerts")
ALERT_COLUMNS = ("rule", "severity", "starts_at_ns", "ends_at_ns", "fired_at_ns", "starts_at", "ends_at",
                 "value", "summary", "labels", "annotations")
_TIME_COLUMNS = ("time", "starts_at", "ends_at")


@dataclass
class Tables:
    """``series``, ``events`` and ``alerts`` as pandas DataFrames (``time`` timezone-aware UTC)."""

    series: pd.DataFrame
    events: pd.DataFrame
    alerts: pd.DataFrame


def _column(values: list[Any]) -> pd.Series:
    """A column of report values with a type of its own: nullable integers and booleans stay
    what they are (a null in an integer column would otherwise make it float)."""
    kinds = set(map(type, values))
    kinds.discard(type(None))
    if not kinds or kinds <= {int, float} and float in kinds:
        return pd.Series(np.array(values, dtype=np.float64))   # None -> NaN
    if kinds == {bool}:
        return pd.Series(values, dtype="boolean")
    if kinds == {int}:
        return pd.Series(values, dtype="Int64")
    if kinds == {str}:
        return pd.Series(values, dtype="string")
    return pd.Series([v if v is None or isinstance(v, str) else json.dumps(v) for v in values], dtype="string")


def _utc(t_ns: Iterable[Any]) -> pd.Series:
    return pd.to_datetime(pd.Series(list(t_ns), dtype="Int64"), unit="ns", utc=True)


def _frame(columns: dict[str, list[Any]], n: int) -> pd.DataFrame:
    out = {k: _column(v) for k, v in columns.items()}
    return pd.DataFrame(out, index=pd.RangeIndex(n))


def series_table(report: dict[str, Any]) -> pd.DataFrame:
    acts = report["actuators"]
    keys: dict[str, None] = {"t_ns": None}
    for a in acts.values():
        keys.update(dict.fromkeys(a["series"]))
    cols: dict[str, list[Any]] = {"actuator": []}
    cols.update({k: [] for k in keys})
    for aid, a in acts.items():
        s = a["series"]
        n = len(s.get("t_ns") or ())
        cols["actuator"] += [aid] * n
        for k in keys:
            cols[k] += s.get(k) or [None] * n
    df = _frame(cols, len(cols["actuator"]))
    df.insert(1, "time", _utc(cols["t_ns"]))
    return df


def events_table(report: dict[str, Any]) -> pd.DataFrame:
    rows = [(aid, e) for aid, a in report["actuators"].items() for e in a["events"]]
    keys: dict[str, None] = {"t_ns": None, "kind": None}
    for _, e in rows:
        keys.update(dict.fromkeys(e))
    cols: dict[str, list[Any]] = {"actuator": [aid for aid, _ in rows]}
    cols.update({k: [e.get(k) for _, e in rows] for k in keys})
    df = _frame(cols, len(rows))
    df.insert(1, "time", _utc(cols["t_ns"]))
    return df


def alerts_table(report: dict[str, Any]) -> pd.DataFrame:
    rows = [(aid, x) for aid, a in report["actuators"].items() for x in a["alerts"]]
    cols: dict[str, list[Any]] = {
        "actuator": [aid for aid, _ in rows], "t_ns": [x["starts_at_ns"] for _, x in rows],
        "rule": [x["rule"] for _, x in rows], "severity": [x["severity"] for _, x in rows],
        "starts_at_ns": [x["starts_at_ns"] for _, x in rows], "ends_at_ns": [x["ends_at_ns"] for _, x in rows],
        "fired_at_ns": [x.get("fired_at_ns") for _, x in rows],
        "value": [x.get("value") if isinstance(x.get("value"), (int, float)) else None for _, x in rows],
        "summary": [x["annotations"].get("summary") for _, x in rows],
        "labels": [json.dumps(x["labels"], sort_keys=True) for _, x in rows],
        "annotations": [json.dumps(x["annotations"], sort_keys=True) for _, x in rows]}
    df = _frame(cols, len(rows))
    if df["value"].dtype != "float64":
        df["value"] = df["value"].astype("float64")
    df.insert(1, "time", _utc(cols["t_ns"]))
    df.insert(df.columns.get_loc("fired_at_ns") + 1, "starts_at", _utc(cols["starts_at_ns"]))
    df.insert(df.columns.get_loc("starts_at") + 1, "ends_at", _utc(cols["ends_at_ns"]))
    return df


def tables(report: dict[str, Any]) -> Tables:
    """The three tables of a report (the dict of report.json)."""
    return Tables(series_table(report), events_table(report), alerts_table(report))


def _encode(df: pd.DataFrame, fmt: str) -> bytes:
    buf = io.BytesIO()
    if fmt == "parquet":
        df.to_parquet(buf, engine="pyarrow", index=False)
    else:
        df.to_csv(buf, index=False, date_format="%Y-%m-%dT%H:%M:%S.%fZ")
    return buf.getvalue()


def export(report: dict[str, Any], out_dir: str | os.PathLike, fmt: str) -> list[Path]:
    """Write ``series.<fmt>``, ``events.<fmt>``, ``alerts.<fmt>`` into ``out_dir`` (each old or
    new after a crash, never half of one); returns the paths."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown table format {fmt!r} (one of {', '.join(FORMATS)})")
    t = tables(report)
    files = [(Path(out_dir) / f"{name}.{fmt}", _encode(getattr(t, name), fmt)) for name in TABLES]
    write_atomic_many(files)
    return [p for p, _ in files]


def _read(path: Path) -> pd.DataFrame:
    if path.suffix == ".parquet":
        return pd.read_parquet(path, engine="pyarrow")
    df = pd.read_csv(path, keep_default_na=True)
    for col in df.columns:
        if col in _TIME_COLUMNS:
            df[col] = pd.to_datetime(df[col], utc=True, format="ISO8601").astype("datetime64[ns, UTC]")
        elif col.endswith("_ns") and df[col].dtype == "float64":
            df[col] = df[col].astype("Int64")   # a null made the column float in CSV; times are integers
    return df


def load(out_dir: str | os.PathLike) -> Tables:
    """The tables of a forensics output folder: the exported Parquet files, else the CSV
    files, else built from its ``report.json``. Raises ``FileNotFoundError`` when the folder
    holds none of them."""
    d = Path(out_dir)
    for fmt in FORMATS:
        paths = [d / f"{name}.{fmt}" for name in TABLES]
        if all(p.is_file() for p in paths):
            return Tables(*(_read(p) for p in paths))
    report = d / "report.json"
    if report.is_file():
        return tables(json.loads(report.read_bytes()))
    raise FileNotFoundError(f"{d}: no series/events/alerts tables and no report.json (run piezowatch forensics --out {d})")
