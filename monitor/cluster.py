"""Forensics on an existing Dask cluster: ``piezowatch forensics ... --scheduler ADDRESS``.

The work is split by file, then by actuator:

1. one task per file finds the actuators whose channels it holds (from the file's
   summary when it has a footer, else by reading it);
2. the selected actuators are dealt, in id order, into one group per worker thread of
   the cluster; one task per group reads only the files that hold its actuators (merged
   by log time, as a local run does) and runs them through the same pipeline;
3. each file is also *designated* to one task (the first group reading it, or group 0
   when no actuator of it is selected): that task's reading of the file is its entry in
   report.json's ``inputs``, and only it counts the file's messages of no actuator.

Every actuator sees exactly the messages of a local run in the same order, so the report
is byte-identical to ``--jobs`` (and to ``--jobs 1``). The cluster's workers must see the
files at the same paths (a shared file system) and have piezowatch installed.

Each group task inflates every chunk of its files (a chunk holds all actuators'
messages), so on one machine the local workers, which share inflated chunks, are faster
(bench/bench_cluster.py); the cluster is for archives larger than one machine's cores.
"""

from __future__ import annotations

import heapq
import os
from pathlib import Path
from typing import Any

from piezowatch.ingest import mcap_io
from piezowatch.monitor.forensics import Forensics, Job, Part, read_reports, split_topic
from piezowatch.monitor.selection import Selection

CONNECT_TIMEOUT_S = 10


class ClusterError(RuntimeError):
    """The scheduler cannot be used; ``str()`` is one line."""


def _reachable(address: str) -> None:
    """A refused or unroutable TCP address fails here at once (Dask's client retries until its timeout)."""
    import socket
    from urllib.parse import urlsplit

    if "://" not in address:
        address = "tcp://" + address
    u = urlsplit(address)
    if u.scheme not in ("tcp", "tls") or u.port is None:
        return   # another transport: the client says what it thinks of it
    try:
        socket.create_connection((u.hostname, u.port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise ClusterError(f"cannot connect: {err.strerror or err}") from None


def _client(address: str) -> Any:
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError("needs dask.distributed (pip install 'piezowatch[dask]')") from None
    _reachable(address)
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError, ValueError) as err:
        raise ClusterError(f"cannot connect: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    if not client.scheduler_info().get("workers"):
        client.close()
        raise ClusterError("the scheduler has no workers")
    return client


def check(address: str) -> None:
    """Raise :class:`ClusterError` unless ``address`` is a Dask scheduler with workers."""
    _client(address).close()


# --------------------------------------------------------------------------- tasks (run on workers)


def actuators_in(path: str) -> list[str]:
    """The actuator ids whose channels ``path`` holds, in order of appearance."""
    keys = _summary_topics(path)
    if keys is None:   # no usable summary (a file cut short): every channel record is read
        found: list[str] = []
        for _ in mcap_io.read_messages(path, want=lambda key: found.append(key)):   # None: nothing yielded
            pass
        keys = found
    ids = []
    for key in keys:
        where = split_topic(key[1:] if key.startswith("/") else key)
        if where is not None:
            ids.append(f"{where[0]}/{where[1]}")
    return list(dict.fromkeys(ids))


def _summary_topics(path: str) -> list[str] | None:
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f, validate_crcs=False).get_summary()
    except Exception:  # noqa: BLE001 - no footer, a damaged summary: the slow way is always right
        return None
    if summary is None:
        return None
    return [c.topic for c in sorted(summary.channels.values(), key=lambda c: c.id)]


def analyse_group(paths: list[str], designated: list[bool], ids: list[str], job: Job) -> Part:
    """One group's actuators over the files holding them; ``designated[k]``: whether this task
    speaks for ``paths[k]`` (its reading report, its messages of no actuator)."""
    sel = Selection(tuple(ids), job.selection.since_ns, job.selection.until_ns)
    f = Forensics(job.fleet, 0, 1, sel, job.keep_transitions)
    reports = [mcap_io.ReadReport(p) for p in paths]
    its = [mcap_io.read_messages(p, r, f.wants if mine else f.wants_actuator) for p, r, mine in zip(paths, reports, designated)]
    merged = its[0] if len(its) == 1 else heapq.merge(*its, key=lambda m: m.log_time_ns)
    for msg in merged:
        f.on_message(msg.key, msg.data, msg.log_time_ns)
    read = [r for r, mine in zip(read_reports(reports), designated) if mine]
    return read, f.finish(), f.transitions or {}


# --------------------------------------------------------------------------- the client side


def plan(files: list[str], ids_per_file: list[list[str]], selection: Selection, groups: int):
    """[(paths, designated, ids)] per group: the selected actuators dealt round-robin in id
    order, each group with the files holding its actuators, each file designated once.

    >>> plan(["f1", "f2", "f3"], [["s/a", "s/b"], ["s/b"], []], Selection(), 2)
    [(['f1', 'f3'], [True, True], ['s/a']), (['f1', 'f2'], [False, True], ['s/b'])]
    """
    ids = sorted({i for per in ids_per_file for i in per if selection.actuator(i)})
    n = max(1, min(groups, len(ids)))
    members = [ids[g::n] for g in range(n)]
    taken = [False] * len(files)
    out = []
    for g in range(n):
        mine = set(members[g])
        paths, designated = [], []
        for k, per in enumerate(ids_per_file):
            reads = bool(mine & set(per))
            orphan = g == 0 and not any(selection.actuator(i) for i in per)
            if reads or orphan:
                paths.append(files[k])
                designated.append(not taken[k])
                taken[k] = True
        out.append((paths, designated, members[g]))
    return out


def run(files: list[Path], job: Job, address: str, bar: Any) -> Part:
    """Analyse ``files`` on the cluster at ``address``; the result of a local run (:data:`Part`)."""
    from distributed import as_completed

    client = _client(address)
    try:
        paths = [os.fspath(f) for f in files]
        ids_per_file = client.gather(client.map(actuators_in, paths, pure=False))
        threads = sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values())
        groups = plan(paths, ids_per_file, job.selection, threads)
        total = sum(Path(p).stat().st_size for p in paths)
        futures = {client.submit(analyse_group, p, d, ids, job, pure=False): k for k, (p, d, ids) in enumerate(groups)}
        parts: dict[int, Part] = {}
        for fut in as_completed(futures):
            parts[futures[fut]] = fut.result()
            bar.completed(total * len(parts) // len(groups))   # the inputs' bytes, by groups done
    finally:
        client.close()
    return _merge(paths, groups, [parts[k] for k in range(len(groups))])


def _merge(paths: list[str], groups: list, parts: list[Part]) -> Part:
    """The groups' results as one run's: inputs in file order, actuators by id."""
    by_path: dict[str, dict[str, Any]] = {}
    report = {"version": 1, "inputs": [], "actuators": {}, "other_messages": 0, "bad_meta": 0, "processing_errors": 0}
    transitions: dict[str, list[dict[str, Any]]] = {}
    for (group_paths, designated, _), (read, part, trans) in zip(groups, parts):
        for p, entry in zip([p for p, d in zip(group_paths, designated) if d], read):
            by_path[p] = entry
        report["actuators"].update(part["actuators"])
        for key in ("other_messages", "bad_meta", "processing_errors"):
            report[key] += part[key]
        transitions.update(trans)
    report["actuators"] = dict(sorted(report["actuators"].items()))
    read = [by_path[p] if p in by_path else {"path": p, "messages": 0, "corrupt_records": 0, "cut_short": False,
                                             "error": "no actuator and not read"} for p in paths]
    return read, report, dict(sorted(transitions.items()))
