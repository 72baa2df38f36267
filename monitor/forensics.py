"""``piezowatch forensics PATH... --out DIR`` (docs/contract.md, "Forensics and report.json").

Reads MCAP recordings (files, globs, folders) as a stream, runs every IV
frame through the same :class:`~piezowatch.monitor.pipeline.Fleet` as the
live monitor, and writes ``report.json`` and ``report.html`` (and, when asked, the
tables, :mod:`piezowatch.monitor.tables`, and an annotated recording,
:mod:`piezowatch.monitor.annotate`). The command line is
:mod:`piezowatch.monitor.forensics_cli`.

Exit status: 0 when every input was read (bad frames are reported, not
fatal), 3 when some input was cut short or unreadable in part, 2 when no
input could be read at all. A message a stage raises on is skipped, counted
in ``processing_errors`` and logged, as in the live monitor.

Actuators are independent, so ``jobs`` worker processes share them: every
worker streams all inputs in the same merged order and keeps the actuators
dealt to it (the k-th actuator whose channel appears goes to worker k mod
jobs: every worker deals the same way without talking to the others; the
others' messages are counted, not copied out of their chunks). Each actuator
sees exactly the messages, in exactly the order, of a single-process run,
so the report is the same; the CLI uses one worker per available core.
Worker 0 is the calling process itself, so only ``jobs - 1`` are forked.
Every worker walks every chunk (a chunk holds all actuators' messages), but
each chunk is inflated by one of them and copied by the others from memory
they share (:mod:`piezowatch.ingest.mcap_share`).
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import wait as wait_for
from pathlib import Path
from typing import Any, Iterable

import orjson

from piezowatch.ingest import mcap_io
from piezowatch.ingest.keys import valid_name
from piezowatch.ingest.mcap_share import ChunkShare
from piezowatch.monitor import html_report
from piezowatch.monitor.pipeline import Fleet, Output, import_stages, parse_meta
from piezowatch.monitor import exit_codes
from piezowatch.monitor.report import ActuatorReport, ensure_writable_dir, unify_series, write_atomic_many
from piezowatch.monitor.selection import Selection

EXIT_OK, EXIT_NOTHING_READ, EXIT_PARTIAL = exit_codes.OK, exit_codes.NOTHING_READ, exit_codes.PARTIAL

log = logging.getLogger("piezowatch.forensics")


@functools.lru_cache(maxsize=4096)  # a recording has few topics and many messages
def split_topic(key: str) -> tuple[str, str, str] | None:
    """``<prefix>/<site>/<actuator>/<kind>`` with any prefix; None for other topics.

    >>> split_topic("piezo/s1/a.2/iv"), split_topic("plant/piezo/s1/a2/meta"), split_topic("piezowatch/s/a/state")
    (('s1', 'a.2', 'iv'), ('s1', 'a2', 'meta'), None)
    """
    parts = key.split("/")
    if len(parts) < 4 or parts[-1] not in ("iv", "meta") or parts[0] == "piezowatch":
        return None
    site, actuator = parts[-3], parts[-2]
    return (site, actuator, parts[-1]) if valid_name(site) and valid_name(actuator) else None


_OTHER = object()   # a topic of no actuator


class Forensics:
    """Feeds recorded messages to a fleet and collects the report.

    ``selection`` (:class:`~piezowatch.monitor.selection.Selection`): the actuators and the
    event-time span analysed; the other actuators' messages are not read at all.
    ``keep_transitions``: keep every alert transition per actuator (``transitions``), for
    the annotated recording.
    """

    def __init__(self, fleet: Fleet | None = None, worker: int = 0, workers: int = 1,
                 selection: Selection | None = None, keep_transitions: bool = False):
        self.fleet = fleet or Fleet()
        self.reports: dict[str, ActuatorReport] = {}
        self.other_topics = 0
        self.processing_errors = 0  # messages a stage raised on (the live monitor counts them the same)
        self.selection = selection or Selection()
        self.transitions: dict[str, list[dict[str, Any]]] | None = {} if keep_transitions else None
        # This worker's share: actuators dealt round-robin in order of first appearance;
        # messages of no actuator are counted by worker 0 only.
        self.worker, self.workers = worker, workers
        self._dealt: dict[tuple[str, str], bool] = {}
        self._n_dealt = 0
        self._topics: dict[str, Any] = {}

    def _mine(self, site: str, actuator: str) -> bool:
        key = (site, actuator)
        mine = self._dealt.get(key)
        if mine is None:
            if self.selection.actuator(f"{site}/{actuator}"):
                mine = self._n_dealt % self.workers == self.worker
                self._n_dealt += 1
            else:
                mine = False   # not selected: nobody's, and not dealt
            self._dealt[key] = mine
        return mine

    def _route(self, key: str) -> tuple[str, str, str, bool] | object:
        """(site, actuator, kind, whether this worker takes it) of a topic, or _OTHER."""
        where = split_topic(key)
        if where is None:
            return _OTHER
        site, actuator, kind = where
        return site, actuator, kind, self._mine(site, actuator)

    def wants(self, key: str) -> bool:
        """Whether this worker reads a topic's messages at all (the reader skips the others'
        unread): its actuators', and the other topics' in worker 0, which counts them."""
        where = self._route(key)
        return self.worker == 0 if where is _OTHER else where[3]

    def wants_actuator(self, key: str) -> bool:
        """As :meth:`wants`, but never a topic of no actuator (another reader counts those)."""
        where = self._route(key)
        return where is not _OTHER and where[3]

    def collect(self, outputs: Iterable[Output]) -> None:
        for out in outputs:
            rep = self.reports.setdefault(out.actuator_id, ActuatorReport())
            rep.add_record(out.record)
            for e in out.events:
                rep.add_event(e)
            for a in out.alerts:
                rep.add_alert(a)
            if self.transitions is not None and out.alerts:
                self.transitions.setdefault(out.actuator_id, []).extend(
                    {**a.to_dict(), "fingerprint": a.fingerprint} for a in out.alerts)

    def on_message(self, key: str, data: bytes, log_time_ns: int = 0) -> None:
        """One recorded message; the topic decides what it is (the channel encoding is not needed).
        ``log_time_ns``: its recorded log time, which the selection's time span is read on."""
        where = self._topics.get(key)
        if where is None:   # an actuator's topic is parsed and dealt once (others are not kept)
            where = self._route(key)
            if where is not _OTHER:
                self._topics[key] = where
        if where is _OTHER:
            self.other_topics += self.worker == 0
            return
        site, actuator, kind, mine = where
        if not mine:
            return
        if kind == "iv":
            if not self.selection.frame_time(log_time_ns):
                return
            try:
                outputs = self.fleet.on_iv(site, actuator, data)
            except Exception:  # noqa: BLE001 - as the live monitor does: counted, logged, message skipped
                self.processing_errors += 1
                log.exception("processing %s failed; message skipped", key)
                return
            self.collect(outputs)
        else:
            self.fleet.on_meta(site, actuator, parse_meta(data))  # a bad one is counted in fleet.bad_meta

    def finish(self) -> dict[str, Any]:
        """The report of what was fed, its ``inputs`` empty (the caller knows what it read)."""
        for aid, p in self.fleet.actuators.items():  # one by one: a stage raising loses its actuator's tail only
            try:
                self.collect(p.finish())
            except Exception:  # noqa: BLE001 - counted and logged as in on_message
                self.processing_errors += 1
                log.exception("closing the last window of %s failed", aid)
        actuators = {}
        for aid, p in sorted(self.fleet.actuators.items()):
            rep = self.reports.get(aid) or ActuatorReport()
            c = p.counters()
            actuators[aid] = {"frames": c["frames"], "bad_frames": c["bad_frames"],
                              "bad_by_reason": c["bad_by_reason"], "samples": c["samples"],
                              "stream": p.stream.counters(), "descriptor": p.descriptor.to_dict(),
                              "series": rep.series(), "events": rep.events, "alerts": rep.alerts}
        return {"version": 1, "inputs": [], "actuators": actuators,
                "other_messages": self.other_topics, "bad_meta": self.fleet.bad_meta,
                "processing_errors": self.processing_errors}


@dataclass(frozen=True)
class Job:
    """What every worker of a run analyses, and how: the fleet to fill (its configuration),
    the selection, and whether alert transitions are kept (for ``--mcap-out``)."""

    fleet: Fleet | None = None
    selection: Selection = field(default_factory=Selection)
    keep_transitions: bool = False

    def forensics(self, worker: int = 0, workers: int = 1) -> Forensics:
        return Forensics(self.fleet, worker, workers, self.selection, self.keep_transitions)


# One worker's result: what reading each file found, its partial report, its alert transitions.
Part = tuple[list[dict[str, Any]], dict[str, Any], dict[str, list[dict[str, Any]]]]


def run_forensics(paths: list[str], out_dir: str | os.PathLike, progress: bool = False,
                  fleet: Fleet | None = None, jobs: int = 1, *, selection: Selection | None = None,
                  export: str | None = None, mcap_out: str | os.PathLike | None = None,
                  scheduler: str | None = None) -> tuple[int, dict[str, Any]]:
    """Analyse the recordings; write the reports; return (exit status, report).

    ``jobs`` > 1 shares the actuators among that many worker processes (module
    docstring), ``scheduler`` (a Dask scheduler's address) among a Dask cluster's workers
    (:mod:`piezowatch.monitor.cluster`); the report is the same as with one process.
    ``selection``: the actuators and time span analysed. ``export`` (``"parquet"`` or
    ``"csv"``) also writes the tables (:mod:`piezowatch.monitor.tables`); ``mcap_out``
    the annotated recording (:mod:`piezowatch.monitor.annotate`).
    """
    out = ensure_writable_dir(out_dir)   # before any input is read: a bad --out fails at once
    job = Job(fleet, selection or Selection(), keep_transitions=mcap_out is not None)
    files, missing = mcap_io.expand_inputs(paths)
    inputs: list[dict[str, Any]] = [{"path": str(p), "messages": 0, "corrupt_records": 0,
                                     "cut_short": False, "error": err} for p, err in missing]
    bar = Progress(progress, sum(f.stat().st_size for f in files))
    # Forked workers are reaped once the report is written: a forked process takes 10-15 ms to
    # exit (its copy of this process's memory map is torn down), time the writing can overlap.
    forked: list[Any] = []
    try:
        if scheduler is not None and files:
            from piezowatch.monitor import cluster
            read, report, transitions = cluster.run(files, job, scheduler, bar)
        elif jobs > 1 and files and "fork" in multiprocessing.get_all_start_methods():
            read, report, transitions = _run_workers(files, job, jobs, bar, forked)
        else:
            read, report, transitions = _analyse(files, job, 0, 1, bar.advance)
        inputs += read
        report["inputs"] = inputs
        if not job.selection.everything:
            report["filters"] = job.selection.to_dict()
        unify_series(report["actuators"])   # the same keys for every actuator, however the work was split
        _write_outputs(out, report, bar, export)
        if mcap_out is not None:
            from piezowatch.monitor import annotate
            bar.phase("annotated recording", sum(f.stat().st_size for f in files))
            annotate.write(mcap_out, files, report, transitions, job.selection, bar.advance)
    finally:
        bar.close()
        for p in forked:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
    return exit_status(inputs), report


def _write_outputs(out: Path, report: dict[str, Any], bar: "Progress", export: str | None) -> None:
    bar.phase("writing report.json and report.html")
    # orjson: the report's series are the serial tail of a parallel run, and json.dumps takes 10x
    # longer (18 vs 1.6 ms for 6 actuators x 60 s). Same values (shortest round-trip floats).
    write_atomic_many([(out / "report.json", orjson.dumps(report, option=orjson.OPT_SERIALIZE_NUMPY)),
                       (out / "report.html", html_report.render(report).encode())])
    if export is not None:
        from piezowatch.monitor import tables
        bar.phase(f"writing the {export} tables")
        tables.export(report, out, export)


def _analyse(files: list[Path], job: Job, worker: int, workers: int, advance: Any,
             chunks: ChunkShare | None = None) -> Part:
    """One worker's share of the recordings (:data:`Part`). ``chunks``: the workers' shared
    inflated chunks (:mod:`piezowatch.ingest.mcap_share`)."""
    f = job.forensics(worker, workers)
    reports: list[mcap_io.ReadReport] = []
    # Merged by log time across files, so one actuator split over several files stays in order.
    # A worker of several asks the reader for its share only: the others' messages are counted
    # unread (actuators are then dealt in the order their channels appear, the same in every worker).
    shares = [chunks.reader(k, worker) for k in range(len(files))] if chunks is not None else None
    want = f.wants if workers > 1 or job.selection.actuators is not None else None
    for msg in mcap_io.read_many(files, reports, want, shares):
        f.on_message(msg.key, msg.data, msg.log_time_ns)
        advance(reports)
    return read_reports(reports), f.finish(), f.transitions or {}


def read_reports(reports: list[mcap_io.ReadReport]) -> list[dict[str, Any]]:
    """report.json's ``inputs`` entries of what reading found."""
    return [{"path": r.path, "messages": r.messages, "corrupt_records": r.corrupt_records,
             "cut_short": r.cut_short, "error": r.error} for r in reports]


def _worker(conn: Any, files: list[Path], job: Job, worker: int, workers: int, chunks: ChunkShare) -> None:
    """A forked worker: its share's result (or the error) back through ``conn``."""
    try:
        conn.send(("ok", _analyse(files, job, worker, workers, lambda reports: None, chunks)))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def merge_parts(first: Part, others: Iterable[Part]) -> Part:
    """One result of several workers' (each its own actuators), as a single process's."""
    read, report, transitions = first
    for _, part, trans in others:
        report["actuators"].update(part["actuators"])
        report["bad_meta"] += part["bad_meta"]
        report["processing_errors"] += part["processing_errors"]
        report["other_messages"] += part["other_messages"]
        transitions.update(trans)
    report["actuators"] = dict(sorted(report["actuators"].items()))
    return read, report, dict(sorted(transitions.items()))


def _run_workers(files: list[Path], job: Job, jobs: int, bar: "Progress", procs: list[Any]) -> Part:
    """Worker 0 is this process (it drives the progress bar); workers 1.. are forked, appended
    to ``procs`` for the caller to reap."""
    ctx = multiprocessing.get_context("fork")   # the fleet (config, defaults) is inherited, not pickled
    import_stages()   # the stage modules imported once, shared by the forks
    # Each chunk inflated by one worker, taken by the others (every worker walks every chunk).
    chunks = ChunkShare(files, jobs)
    conns = []
    try:
        for k in range(1, jobs):
            parent_end, child_end = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker, args=(child_end, files, job, k, jobs, chunks), daemon=True)
            p.start()
            child_end.close()
            procs.append(p)
            conns.append(parent_end)
        mine = _analyse(files, job, 0, jobs, bar.advance, chunks)
        results: dict[int, Any] = {}
        while len(results) < len(conns):
            # Results are received as they come (a worker blocks until its result is read).
            for c in wait_for([c for k, c in enumerate(conns) if k not in results]):
                k = conns.index(c)
                try:
                    results[k] = c.recv()
                except EOFError:
                    procs[k].join(timeout=5)   # its exit code is known once it is reaped
                    results[k] = ("error", f"forensics worker {k + 1} died (exit code {procs[k].exitcode})")
    except BaseException:
        for p in procs:   # this process failed or was interrupted: the others' work is moot
            p.kill()
        raise
    finally:
        for c in conns:
            c.close()
        chunks.close()
    errors = [r[1] for r in results.values() if r[0] != "ok"]
    if errors:
        raise RuntimeError("forensics worker failed:\n" + errors[0])
    return merge_parts(mine, (results[k][1] for k in range(len(conns))))


def default_jobs() -> int:
    """One worker per core this process may run on, at most 8."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 8))


def exit_status(inputs: list[dict[str, Any]]) -> int:
    read = [i for i in inputs if i["messages"] > 0 or (i["error"] is None and not i["cut_short"])]
    if not read:
        return EXIT_NOTHING_READ
    if any(i["error"] or i["cut_short"] or i["corrupt_records"] for i in inputs):
        return EXIT_PARTIAL
    return EXIT_OK


class Progress:
    """A rich progress bar on stderr, only when ``enabled``: the bytes of the inputs read, the
    rate and the time left; then each phase after the analysis (writing, the annotated
    recording). Every call is a no-op when disabled."""

    def __init__(self, enabled: bool, total: int):
        self.bar = None
        self._calls = 0
        if enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, DownloadColumn, Progress as Bar, TaskProgressColumn,
                                       TextColumn, TimeRemainingColumn, TransferSpeedColumn)
            self.bar = Bar(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(), DownloadColumn(),
                           TransferSpeedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                           console=Console(stderr=True), transient=True)
            self.task = self.bar.add_task("reading the recordings", total=total or None)
            self.bar.start()

    def advance(self, reports: list[mcap_io.ReadReport]) -> None:
        if self.bar is not None:
            self._calls += 1
            if self._calls % 256 == 0:  # a refresh per message would cost more than the decode
                self.bar.update(self.task, completed=sum(r.bytes_read for r in reports))

    def completed(self, done: int) -> None:
        """Bytes done, when they are known otherwise than by reading here (a cluster's tasks)."""
        if self.bar is not None:
            self.bar.update(self.task, completed=done)

    def phase(self, description: str, total: int | None = None) -> None:
        """The current task is done; a new one begins (``total`` bytes, or no bar when None)."""
        if self.bar is not None:
            t = self.bar.tasks[-1]
            self.bar.update(self.task, completed=t.total or t.completed)
            self.task = self.bar.add_task(description, total=total)
            self._calls = 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
