"""Collect the pipeline's outputs into the forensics report (docs/contract.md: Forensics and report.json).

The series hold one point per window and only scalars (a tuple of the record's
values per window, columns built once at the end), so a report of hours of
data stays a few MB. Alert transitions are folded into one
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


# Value types a record's value is kept as is (a non-finite float becomes None in series()).
_AS_IS = frozenset({float, int, str, bool, type(None)})
_SKIP = object()  # a structured value: no point in that key's series


def _cell(value: Any) -> Any:
    """A record value as a series point; :data:`_SKIP` for structured values."""
    if type(value) is float:
        return value
    if isinstance(value, (dict, list, tuple)):
        return _SKIP  # series hold scalars; structured values go to the state topic only
    return None if value is None else jsonable(value)


def _finite(column: tuple[Any, ...] | list[Any]) -> list[Any] | None:
    """The points of one key, non-finite floats and skipped values as None; None if every
    point was a skipped (structured) value: such a key is no series. A key whose points
    are all null is kept: every actuator has the same keys (:func:`unify_series`)."""
    try:
        # The numbers but None and zeros: a finite sum proves no NaN or Inf among them (an
        # overflow, a str or a skipped value raises or is not finite and takes the long way).
        total = sum(filter(None, column))
        if total - total == 0:
            return list(column)
    except (TypeError, OverflowError):
        pass
    if all(v is _SKIP for v in column):
        return None
    return [None if v is _SKIP or (type(v) is float and not math.isfinite(v)) else v for v in column]


class ActuatorReport:
    def __init__(self) -> None:
        # Runs of records with the same keys in the same order (a pipeline's records all have
        # the same, bar a stage changing its output): the points are stored as the record's
        # value tuple and turned into columns once, in series(). The same references a
        # column per key would hold, at a few C calls per record instead of a Python step
        # per key.
        self._runs: list[tuple[tuple[str, ...], list[tuple[Any, ...]], list[bool]]] = []
        self._keys: tuple[str, ...] | None = None
        self.events: list[dict[str, Any]] = []
        self.alerts: list[dict[str, Any]] = []
        self._open: dict[str, dict[str, Any]] = {}  # fingerprint -> alert entry still firing

    def add_record(self, record: dict[str, Any]) -> None:
        keys = tuple(record)
        values = tuple(record.values())
        skips = False
        if not _AS_IS.issuperset(map(type, values)):
            values = tuple(map(_cell, values))
            skips = _SKIP in values
        if keys != self._keys:
            self._keys = keys
            self._runs.append((keys, [], [False]))
        run = self._runs[-1]
        run[1].append(values)
        if skips:
            run[2][0] = True

    def series(self) -> dict[str, list[Any]]:
        # Column order: SERIES_FIRST, then every key in the order it first had a point.
        order = dict.fromkeys(SERIES_FIRST)
        for keys, rows, skips in self._runs:
            if skips[0]:
                for row in rows:
                    for k, v in zip(keys, row):
                        if v is not _SKIP:
                            order.setdefault(k)
            else:
                order.update(dict.fromkeys(k for k in keys if k not in order))
        columns: dict[str, list[Any]] = {k: [] for k in order}
        for keys, rows, _ in self._runs:
            for k, points in zip(keys, zip(*rows)):
                col = columns.get(k)
                if col is not None:  # None: a key whose every point was skipped
                    col.extend(points)
            missing = [None] * len(rows)
            for k in columns.keys() - set(keys):
                columns[k].extend(missing)
        out = {}
        for k, col in columns.items():
            points = _finite(col)
            if points is not None:
                out[k] = points
            elif k in SERIES_FIRST:
                out[k] = [None] * len(col)
        return out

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


def unify_series(actuators: dict[str, dict[str, Any]]) -> None:
    """Give every actuator's ``series`` the same keys in the same order, in place: the union
    over the whole report (SERIES_FIRST, then each key where it first appears, actuators in
    the order given), a key an actuator lacks filled with nulls. Works on whatever keys the
    stages write, so a new estimate (``temp_rise_sigma_c``) needs nothing here.

    >>> acts = {"s/a": {"series": {"t_ns": [1], "x_c": [2.0]}}, "s/b": {"series": {"t_ns": [5, 6], "y": [None, None]}}}
    >>> unify_series(acts)
    >>> [list(a["series"]) for a in acts.values()], acts["s/b"]["series"]["x_c"], acts["s/a"]["series"]["y"]
    ([['t_ns', 'temp_rise_c', 'ipp_a', 'vpp_v', 'drive_hz', 'x_c', 'y'], ['t_ns', 'temp_rise_c', 'ipp_a', 'vpp_v', 'drive_hz', 'x_c', 'y']], [None, None], [None])
    """
    order = dict.fromkeys(SERIES_FIRST)
    for a in actuators.values():
        order.update(dict.fromkeys(a["series"]))
    for a in actuators.values():
        series = a["series"]
        n = len(series.get("t_ns") or ())
        a["series"] = {k: series[k] if k in series else [None] * n for k in order}



def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` so a crash leaves the old file or the new one, never half of one."""
    write_atomic_many([(path, data)])


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create the folder ``path`` (and its parents) and prove a file can be written in it,
    before any work whose result goes there; raise ``OSError`` with a one-line reason.

    >>> import tempfile
    >>> ensure_writable_dir(Path(tempfile.mkdtemp()) / "a" / "b").is_dir()
    True
    >>> try:
    ...     ensure_writable_dir("/proc/nope")
    ... except OSError as err:
    ...     print(err)
    /proc/nope: cannot create the folder: No such file or directory
    """
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"{out}: cannot create the folder: {err.strerror or err}") from None
    probe = out / f".piezowatch-write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as fh:
            fh.write(b"0")
        probe.unlink()
    except OSError as err:
        raise OSError(f"{out}: cannot write in the folder: {err.strerror or err}") from None
    return out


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
