"""``piezowatch forensics ... --mcap-out FILE``: the recording annotated with what forensics found.

FILE holds the inputs' channels (the messages forensics analysed, as recorded: IV frames
stay ``pziv1``) and, beside them, ``json`` channels each with a ``jsonschema`` schema, so a
generic MCAP viewer (Foxglove, ``mcap`` tools) plots the estimates over the raw data:

* ``/piezowatch/<site>/<actuator>/state``: one message per window, as the live state
  topic: ``{"version", "site", "actuator", "t_ns", "record": {...}}``, the record holding
  report.json's series keys (the same for every actuator, null where they do not apply);
* ``/piezowatch/<site>/<actuator>/events``: one message per event (impacts, ...);
* ``/piezowatch/<site>/alerts``: every alert transition (pending, firing, resolved), as
  the live alerts topic;
* ``/piezowatch/<site>/<actuator>/iv_decimated``: the current and voltage of the IV frames,
  their minimum and maximum per ``IV_PLOT_HZ`` bucket of event time (100 per second), numbers
  a plot panel draws where ``pziv1`` frames are opaque to it.

Every message's log time is its event time (a window's middle, an event's or a
transition's ``t_ns``, a bucket's start), so the viewer lines them up with the frames.
Written with the ``mcap`` library's own :class:`mcap.writer.Writer` (zstd chunks, summary
and indexes), to a temporary file renamed into place: FILE is whole or absent.
"""

from __future__ import annotations

import heapq
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import orjson

from piezowatch.ingest import mcap_io
from piezowatch.ingest.frame import FrameError, decode
from piezowatch.monitor.forensics import split_topic
from piezowatch.monitor.report import jsonable
from piezowatch.monitor.selection import Selection

IV_PLOT_HZ = 100
_U64_MAX = 2**64 - 1

# An item to write: (log_time_ns, order, topic, encoding, schema name or None, data, publish_time_ns).
# ``order`` keeps equal times in a fixed order: the inputs first, then the annotations.
Item = tuple[int, int, str, str, "str | None", bytes, int]


def _json_types(values: Any) -> set[str]:
    kinds = set()
    for v in values:
        if v is None:
            continue
        kinds.add("boolean" if isinstance(v, bool) else "integer" if isinstance(v, int) else "number"
                  if isinstance(v, float) else "string" if isinstance(v, str) else "array"
                  if isinstance(v, list) else "object")
    if {"integer", "number"} <= kinds:
        kinds.discard("integer")
    return kinds


def _property(kinds: set[str]) -> dict[str, Any]:
    return {"type": sorted(kinds | {"null"})}


def state_schema(report: dict[str, Any]) -> dict[str, Any]:
    """The state channel's schema: report.json's series keys with the types their values have."""
    props: dict[str, set[str]] = {}
    for a in report["actuators"].values():
        for k, col in a["series"].items():
            props.setdefault(k, set()).update(_json_types(col))
    record = {"type": "object", "properties": {k: _property(v) for k, v in props.items()}}
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": "piezowatch state (one window)",
            "type": "object", "required": ["version", "site", "actuator", "t_ns", "record"],
            "properties": {"version": {"type": "integer"}, "site": {"type": "string"},
                           "actuator": {"type": "string"}, "t_ns": {"type": "integer"}, "record": record}}


def events_schema(report: dict[str, Any]) -> dict[str, Any]:
    props: dict[str, set[str]] = {}
    for a in report["actuators"].values():
        for e in a["events"]:
            for k, v in e.items():
                props.setdefault(k, set()).update(_json_types([v]))
    properties = {k: _property(v) for k, v in props.items()}
    properties.update(site={"type": "string"}, actuator={"type": "string"}, kind={"type": "string"},
                      t_ns={"type": "integer"})
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": "piezowatch event",
            "type": "object", "required": ["site", "actuator", "kind", "t_ns"], "properties": properties}


ALERTS_SCHEMA = {
    "$schema": "http://json-schema.org/draft-07/schema#", "title": "piezowatch alert transition", "type": "object",
    "required": ["rule", "severity", "status", "t_ns", "starts_at_ns", "labels", "annotations", "fingerprint"],
    "properties": {"rule": {"type": "string"}, "severity": {"type": "string"},
                   "status": {"enum": ["pending", "firing", "resolved"]}, "t_ns": {"type": "integer"},
                   "starts_at_ns": {"type": "integer"}, "ends_at_ns": {"type": ["integer", "null"]},
                   "labels": {"type": "object", "additionalProperties": {"type": "string"}},
                   "annotations": {"type": "object", "additionalProperties": {"type": "string"}},
                   "value": {"type": ["number", "boolean", "null"]}, "fingerprint": {"type": "string"}}}

IV_SCHEMA = {
    "$schema": "http://json-schema.org/draft-07/schema#", "title": "piezowatch decimated IV (min/max per bucket)",
    "type": "object", "required": ["t_ns", "samples", "voltage_min_v", "voltage_max_v", "current_min_a", "current_max_a"],
    "properties": {"t_ns": {"type": "integer"}, "samples": {"type": "integer", "minimum": 1},
                   "voltage_min_v": {"type": "number"}, "voltage_max_v": {"type": "number"},
                   "current_min_a": {"type": "number"}, "current_max_a": {"type": "number"}}}


# --------------------------------------------------------------------------- decimated IV


class IvEnvelope:
    """Min and max of voltage and current per bucket of event time, over consecutive frames.

    >>> from piezowatch.ingest.frame import make_frame
    >>> env = IvEnvelope(bucket_ns=1_000_000)    # 1 ms
    >>> f = make_frame(0, 0, 10_000.0, voltage=np.arange(15.0), current=-np.arange(15.0))
    >>> [(m["t_ns"], m["samples"], m["voltage_max_v"]) for m in env.push(f) + env.flush()]
    [(0, 10, 9.0), (1000000, 5, 14.0)]
    """

    def __init__(self, bucket_ns: int = 1_000_000_000 // IV_PLOT_HZ):
        self.bucket_ns = int(bucket_ns)
        self.pending: list[Any] | None = None    # [bucket, n, vmin, vmax, imin, imax]

    def push(self, frame: Any) -> list[dict[str, Any]]:
        b = frame.t_ns() // self.bucket_ns
        starts = np.concatenate(([0], np.flatnonzero(np.diff(b)) + 1))
        counts = np.diff(np.append(starts, len(b)))
        v, i = frame.voltage_v, frame.current_a
        rows = zip(b[starts].tolist(), counts.tolist(), np.minimum.reduceat(v, starts).tolist(),
                   np.maximum.reduceat(v, starts).tolist(), np.minimum.reduceat(i, starts).tolist(),
                   np.maximum.reduceat(i, starts).tolist())
        out = []
        for row in rows:
            p = self.pending
            if p is not None and p[0] == row[0]:     # the bucket a frame boundary split
                self.pending = [p[0], p[1] + row[1], min(p[2], row[2]), max(p[3], row[3]), min(p[4], row[4]),
                                max(p[5], row[5])]
                continue
            out += self.flush()
            self.pending = list(row)
        return out

    def flush(self) -> list[dict[str, Any]]:
        p, self.pending = self.pending, None
        if p is None:
            return []
        return [{"t_ns": p[0] * self.bucket_ns, "samples": p[1], "voltage_min_v": p[2], "voltage_max_v": p[3],
                 "current_min_a": p[4], "current_max_a": p[5]}]


# --------------------------------------------------------------------------- message streams


def _input_items(files: list[Path], selection: Selection, advance: Callable) -> Iterator[Item]:
    """The inputs' messages forensics analysed, each IV frame followed by its actuator's finished buckets."""
    reports: list[mcap_io.ReadReport] = []
    envelopes: dict[str, IvEnvelope] = {}
    for m in mcap_io.read_many(files, reports):
        advance(reports)
        where = split_topic(m.key)
        if where is not None:
            site, actuator, kind = where
            if not selection.actuator(f"{site}/{actuator}") or (kind == "iv" and not selection.frame_time(m.log_time_ns)):
                continue
        yield m.log_time_ns, 0, m.topic, m.encoding, None, m.data, m.publish_time_ns
        if where is not None and where[2] == "iv":
            try:
                frame = decode(m.data)
            except FrameError:
                continue   # a bad frame is recorded as it is; it has no samples to plot
            env = envelopes.setdefault(f"{where[0]}/{where[1]}", IvEnvelope())
            yield from _iv_items(where[0], where[1], env.push(frame))
    for aid, env in envelopes.items():
        site, actuator = aid.split("/", 1)
        yield from _iv_items(site, actuator, env.flush())


def _iv_items(site: str, actuator: str, rows: list[dict[str, Any]]) -> Iterator[Item]:
    topic = f"/piezowatch/{site}/{actuator}/iv_decimated"
    for r in rows:
        yield r["t_ns"], 1, topic, "json", "iv", orjson.dumps(r), r["t_ns"]


def _state_items(aid: str, series: dict[str, list[Any]]) -> Iterator[Item]:
    site, actuator = aid.split("/", 1)
    topic = f"/piezowatch/{aid}/state"
    keys = list(series)
    for row in zip(*series.values()):
        record = dict(zip(keys, row))
        t = record["t_ns"]
        msg = {"version": 1, "site": site, "actuator": actuator, "t_ns": t, "record": record}
        yield t, 1, topic, "json", "state", orjson.dumps(msg), t


def _event_items(aid: str, events: list[dict[str, Any]]) -> Iterator[Item]:
    site, actuator = aid.split("/", 1)
    topic = f"/piezowatch/{aid}/events"
    for e in sorted(events, key=lambda e: e["t_ns"]):
        yield e["t_ns"], 1, topic, "json", "events", orjson.dumps({"site": site, "actuator": actuator, **e}), e["t_ns"]


def _alert_items(transitions: dict[str, list[dict[str, Any]]]) -> Iterator[Item]:
    rows = sorted(((t["t_ns"], aid, k, t) for aid, ts in transitions.items() for k, t in enumerate(ts)),
                  key=lambda r: (r[0], r[1], r[2]))
    for t_ns, aid, _, t in rows:
        topic = f"/piezowatch/{aid.split('/', 1)[0]}/alerts"
        yield t_ns, 1, topic, "json", "alerts", orjson.dumps(jsonable(t)), t_ns


def _annotation_items(report: dict[str, Any], transitions: dict[str, list[dict[str, Any]]]) -> Iterator[Item]:
    streams = []
    for aid, a in report["actuators"].items():
        streams += [_state_items(aid, a["series"]), _event_items(aid, a["events"])]
    streams.append(_alert_items(transitions))
    return heapq.merge(*streams, key=lambda it: it[0])


# --------------------------------------------------------------------------- writing


def _library() -> str:
    try:
        return f"piezowatch {version('piezowatch')}"
    except PackageNotFoundError:
        return "piezowatch"


def _clamp(t: int) -> int:
    return min(max(int(t), 0), _U64_MAX)


def write(path: str | os.PathLike, files: list[Path], report: dict[str, Any],
          transitions: dict[str, list[dict[str, Any]]], selection: Selection | None = None,
          advance: Callable = lambda reports: None) -> dict[str, int]:
    """Write the annotated recording to ``path``; returns the messages written per schema
    (``"input"`` for the inputs' own)."""
    from mcap.writer import CompressionType, Writer

    schemas = {"state": state_schema(report), "events": events_schema(report), "alerts": ALERTS_SCHEMA, "iv": IV_SCHEMA}
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    counts = {"input": 0, **{k: 0 for k in schemas}}
    try:
        with open(tmp, "wb") as fh:
            w = Writer(fh, compression=CompressionType.ZSTD)
            w.start(profile="", library=_library())
            schema_ids = {name: w.register_schema(name=f"piezowatch.{name}", encoding="jsonschema",
                                                  data=orjson.dumps(s)) for name, s in schemas.items()}
            channels: dict[tuple[str, str], int] = {}
            items = heapq.merge(_input_items(files, selection or Selection(), advance),
                                _annotation_items(report, transitions), key=lambda it: (it[0], it[1]))
            for log_t, _, topic, encoding, schema, data, pub_t in items:
                cid = channels.get((topic, encoding))
                if cid is None:
                    cid = channels[topic, encoding] = w.register_channel(
                        topic=topic, message_encoding=encoding, schema_id=schema_ids[schema] if schema else 0)
                w.add_message(channel_id=cid, log_time=_clamp(log_t), data=data, publish_time=_clamp(pub_t))
                counts[schema or "input"] += 1
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return counts
