"""Collect the pipeline's outputs into the forensics report (CONTRACT section 6).

The series are kept columnar (one list per key), one point per window, so a
report of hours of data stays a few MB. Alert transitions are folded into one
entry per alert instance: it starts when it fired and ends when it resolved
(``ends_at_ns`` null while it was still firing at the end of the data).

>>> from piezowatch.rules.alert import AlertEvent
>>> r = ActuatorReport()
>>> r.add_record({"t_ns": 1, "ipp_a": 0.2}); r.add_record({"t_ns": 2, "ipp_a": 0.21, "temp_rise_c": 1.0})
>>> r.series()["ipp_a"], r.series()["temp_rise_c"]
([0.2, 0.21], [None, 1.0])
>>> lab = {"alertname": "overheating", "site": "s", "actuator": "a"}
>>> r.add_alert(AlertEvent("overheating", "critical", "firing", 5, 3, labels=lab))
>>> r.add_alert(AlertEvent("overheating", "critical", "resolved", 9, 3, 9, labels=lab))
>>> [(a["rule"], a["starts_at_ns"], a["ends_at_ns"]) for a in r.alerts]
[('overheating', 3, 9)]
"""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path
from typing import Any

from piezowatch.rules.alert import AlertEvent

SERIES_FIRST = ("t_ns", "temp_rise_c", "ipp_a", "vpp_v", "drive_hz")


def jsonable(v: Any) -> Any:
    """``v`` as report.json can hold it (``allow_nan=False``): NaN/Inf -> None, numpy -> Python.

    >>> import numpy as np
    >>> jsonable(np.float32("nan")), jsonable(np.array([1.5, np.inf])), jsonable({"a": (np.int64(2), float("nan"))})
    (None, [1.5, None], {'a': [2, None]})
    """
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no NaN; a missing estimate is null
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if hasattr(v, "tolist"):  # numpy scalar or array (.item() raised on an array of several values)
        return jsonable(v.tolist())
    return v


class ActuatorReport:
    def __init__(self) -> None:
        self._columns: dict[str, list[Any]] = {k: [] for k in SERIES_FIRST}
        self._points = 0
        self.events: list[dict[str, Any]] = []
        self.alerts: list[dict[str, Any]] = []
        self._open: dict[str, dict[str, Any]] = {}  # fingerprint -> alert entry still firing

    def add_record(self, record: dict[str, Any]) -> None:
        appended = 0
        for key, value in record.items():
            t = type(value)
            if t is float:
                value = value if math.isfinite(value) else None  # the common case, inline
            elif t in (dict, list, tuple) or isinstance(value, (dict, list, tuple)):
                continue  # series hold scalars; structured values go to the state topic only
            elif value is not None:
                value = jsonable(value)
            col = self._columns.get(key)
            if col is None:
                col = self._columns[key] = [None] * self._points
            col.append(value)
            appended += 1
        self._points += 1
        if appended < len(self._columns):  # keys this record lacks (a key repeated is one column)
            for col in self._columns.values():
                if len(col) < self._points:
                    col.append(None)

    def add_event(self, event: dict[str, Any]) -> None:
        self.events.append({k: jsonable(v) for k, v in event.items()})

    def add_alert(self, event: AlertEvent) -> None:
        fp = event.fingerprint
        if event.status == "firing" and fp not in self._open:
            entry = {"rule": event.rule, "severity": event.severity, "starts_at_ns": event.starts_at_ns,
                     "ends_at_ns": None, "fired_at_ns": event.t_ns, "labels": dict(event.labels),
                     "annotations": dict(event.annotations), "value": jsonable(event.value)}
            self.alerts.append(entry)
            self._open[fp] = entry
        elif event.status == "resolved" and fp in self._open:
            self._open.pop(fp)["ends_at_ns"] = event.ends_at_ns if event.ends_at_ns is not None else event.t_ns

    def series(self) -> dict[str, list[Any]]:
        return {k: v for k, v in self._columns.items() if k in SERIES_FIRST or any(x is not None for x in v)}


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` so a crash leaves the old file or the new one, never half of one."""
    write_atomic_many([(path, data)])


def write_atomic_many(files: list[tuple[Path, bytes]]) -> None:
    """:func:`write_atomic` for several files at the cost of about one: each file is
    old or new after a crash, never half of one; none is replaced unless all were written.

    Every fsync here waits for a journal commit (~4 ms on the service hosts' ext4), so the
    files' fsyncs run at once (the kernel commits them together) and each folder is synced
    once after the renames, instead of a file and a folder sync per file in turn.
    """
    files = [(Path(p), d) for p, d in files]
    if len({p.resolve() for p, _ in files}) != len(files):
        raise ValueError("write_atomic_many: the same file twice")
    tmps: list[Path] = []
    try:
        handles = []
        try:
            for path, data in files:
                tmp = path.with_name(path.name + ".tmp")
                fh = open(tmp, "wb")
                tmps.append(tmp)
                handles.append(fh)
                fh.write(data)
                fh.flush()
            _fsync_all([fh.fileno() for fh in handles])
        finally:
            for fh in handles:
                fh.close()
    except BaseException:
        for tmp in tmps:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        raise
    for (path, _), tmp in zip(files, tmps):
        os.replace(tmp, path)
    for folder in dict.fromkeys(path.parent for path, _ in files):
        try:
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass  # directories cannot be fsynced everywhere


def _fsync_all(fds: list[int]) -> None:
    """fsync every descriptor, concurrently when there are several (fsync releases the GIL)."""
    if len(fds) == 1:
        os.fsync(fds[0])
        return
    errors: list[BaseException] = []

    def sync(fd: int) -> None:
        try:
            os.fsync(fd)
        except BaseException as e:  # noqa: BLE001 - raised in the caller's thread below
            errors.append(e)

    threads = [threading.Thread(target=sync, args=(fd,), name="write_atomic_many-fsync") for fd in fds]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
