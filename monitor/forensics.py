"""``piezowatch forensics PATH... --out DIR`` (docs/contract.md, "Forensics and report.json").

Reads MCAP recordings (files, globs, folders) as a stream, runs every IV
frame through the same :class:`~piezowatch.monitor.pipeline.Fleet` as the
live monitor, and writes ``report.json`` and ``report.html``.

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
import sys
import traceback
from multiprocessing.connection import wait as wait_for
from pathlib import Path
from typing import Any, Iterable

import click
import orjson

from piezowatch.ingest import mcap_io
from piezowatch.ingest.keys import valid_name
from piezowatch.ingest.mcap_share import ChunkShare
from piezowatch.monitor import html_report
from piezowatch.monitor.pipeline import Fleet, Output, import_stages, parse_meta
from piezowatch.monitor import exit_codes
from piezowatch.monitor.report import ActuatorReport, ensure_writable_dir, write_atomic_many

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
    """Feeds recorded messages to a fleet and collects the report."""

    def __init__(self, fleet: Fleet | None = None, worker: int = 0, workers: int = 1):
        self.fleet = fleet or Fleet()
        self.reports: dict[str, ActuatorReport] = {}
        self.other_topics = 0
        self.processing_errors = 0  # messages a stage raised on (the live monitor counts them the same)
        # This worker's share: actuators dealt round-robin in order of first appearance;
        # messages of no actuator are counted by worker 0 only.
        self.worker, self.workers = worker, workers
        self._dealt: dict[tuple[str, str], bool] = {}
        self._topics: dict[str, Any] = {}

    def _mine(self, site: str, actuator: str) -> bool:
        key = (site, actuator)
        mine = self._dealt.get(key)
        if mine is None:
            mine = self._dealt[key] = len(self._dealt) % self.workers == self.worker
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

    def collect(self, outputs: Iterable[Output]) -> None:
        for out in outputs:
            rep = self.reports.setdefault(out.actuator_id, ActuatorReport())
            rep.add_record(out.record)
            for e in out.events:
                rep.add_event(e)
            for a in out.alerts:
                rep.add_alert(a)

    def on_message(self, key: str, data: bytes) -> None:
        """One recorded message; the topic decides what it is (the channel encoding is not needed)."""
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


def run_forensics(paths: list[str], out_dir: str | os.PathLike, progress: bool = False,
                  fleet: Fleet | None = None, jobs: int = 1) -> tuple[int, dict[str, Any]]:
    """Analyse the recordings; write the reports; return (exit status, report).

    ``jobs`` > 1 shares the actuators among that many worker processes (module
    docstring); the report is the same as with one.
    """
    out = ensure_writable_dir(out_dir)   # before any input is read: a bad --out fails at once
    files, missing = mcap_io.expand_inputs(paths)
    inputs: list[dict[str, Any]] = [{"path": str(p), "messages": 0, "corrupt_records": 0,
                                     "cut_short": False, "error": err} for p, err in missing]
    bar = _progress(progress, sum(f.stat().st_size for f in files))
    # Forked workers are reaped once the report is written: a forked process takes 10-15 ms to
    # exit (its copy of this process's memory map is torn down), time the writing can overlap.
    forked: list[Any] = []
    try:
        if jobs > 1 and files and "fork" in multiprocessing.get_all_start_methods():
            read, report = _run_workers(files, fleet, jobs, bar, forked)
        else:
            read, report = _analyse(files, fleet, 0, 1, bar.advance)
        bar.close()
        inputs += read
        report["inputs"] = inputs
        # orjson: the report's series are the serial tail of a parallel run, and json.dumps takes 10x
        # longer (18 vs 1.6 ms for 6 actuators x 60 s). Same values (shortest round-trip floats).
        write_atomic_many([(out / "report.json", orjson.dumps(report, option=orjson.OPT_SERIALIZE_NUMPY)),
                           (out / "report.html", html_report.render(report).encode())])
    finally:
        for p in forked:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
    return exit_status(inputs), report


def _analyse(files: list[Path], fleet: Fleet | None, worker: int, workers: int,
             advance: Any, chunks: ChunkShare | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One worker's share of the recordings: (what reading each file found, partial report).
    ``chunks``: the workers' shared inflated chunks (:mod:`piezowatch.ingest.mcap_share`)."""
    job = Forensics(fleet, worker, workers)
    reports: list[mcap_io.ReadReport] = []
    # Merged by log time across files, so one actuator split over several files stays in order.
    # A worker of several asks the reader for its share only: the others' messages are counted
    # unread (actuators are then dealt in the order their channels appear, the same in every worker).
    shares = [chunks.reader(k, worker) for k in range(len(files))] if chunks is not None else None
    for msg in mcap_io.read_many(files, reports, job.wants if workers > 1 else None, shares):
        job.on_message(msg.key, msg.data)
        advance(reports)
    read = [{"path": r.path, "messages": r.messages, "corrupt_records": r.corrupt_records,
             "cut_short": r.cut_short, "error": r.error} for r in reports]
    return read, job.finish()


def _worker(conn: Any, files: list[Path], fleet: Fleet | None, worker: int, workers: int,
            chunks: ChunkShare) -> None:
    """A forked worker: its share's result (or the error) back through ``conn``."""
    try:
        conn.send(("ok", _analyse(files, fleet, worker, workers, lambda reports: None, chunks)))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def _run_workers(files: list[Path], fleet: Fleet | None, jobs: int, bar: "_progress",
                 procs: list[Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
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
            p = ctx.Process(target=_worker, args=(child_end, files, fleet, k, jobs, chunks), daemon=True)
            p.start()
            child_end.close()
            procs.append(p)
            conns.append(parent_end)
        read, report = _analyse(files, fleet, 0, jobs, bar.advance, chunks)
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
    for k in range(len(conns)):
        part = results[k][1][1]
        report["actuators"].update(part["actuators"])
        report["bad_meta"] += part["bad_meta"]
        report["processing_errors"] += part["processing_errors"]
    report["actuators"] = dict(sorted(report["actuators"].items()))
    return read, report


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


class _progress:
    """A rich progress bar over the bytes of all inputs, only on a terminal."""

    def __init__(self, enabled: bool, total: int):
        self.bar = None
        if enabled and total:
            from rich.progress import BarColumn, DownloadColumn, Progress, TimeRemainingColumn
            self.bar = Progress("[progress.description]{task.description}", BarColumn(), DownloadColumn(),
                                TimeRemainingColumn(), transient=True)
            self.task = self.bar.add_task("forensics", total=total)
            self.bar.start()
            self._calls = 0

    def advance(self, reports: list[mcap_io.ReadReport]) -> None:
        if self.bar is not None:
            self._calls += 1
            if self._calls % 256 == 0:  # a refresh per message would cost more than the decode
                self.bar.update(self.task, completed=sum(r.bytes_read for r in reports))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


@click.command("forensics")
@click.argument("paths", nargs=-1, required=True)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for report.json and report.html.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Monitor configuration (actuator defaults, models and rules sections).")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: when stderr is a terminal).")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=None,
              help="Worker processes sharing the actuators (default: one per available core, at most 8).")
@click.option("--params", "params_path", type=click.Path(dir_okay=False), default=None,
              help="Calibrated model parameters written by `piezowatch calibrate`.")
def forensics_cmd(paths: tuple[str, ...], out_dir: str, config_path: str | None, progress: bool | None,
                  jobs: int | None, params_path: str | None) -> None:
    """Analyse MCAP recordings (files, globs, folders) offline."""
    fleet = _fleet(config_path, params_path)
    try:
        ensure_writable_dir(out_dir)
    except OSError as err:
        click.echo(f"piezowatch forensics: --out {err}", err=True)
        sys.exit(exit_codes.CANT_CREATE)
    status, report = run_forensics(list(paths), out_dir, sys.stderr.isatty() if progress is None else progress, fleet,
                                   default_jobs() if jobs is None else jobs)
    n_act = len(report["actuators"])
    frames = sum(a["frames"] for a in report["actuators"].values())
    bad = sum(a["bad_frames"] for a in report["actuators"].values())
    alerts = sum(len(a["alerts"]) for a in report["actuators"].values())
    click.echo(f"{len(report['inputs'])} inputs, {n_act} actuators, {frames} frames, {bad} bad frames, "
               f"{alerts} alerts -> {Path(out_dir) / 'report.json'}", err=True)
    for i in report["inputs"]:
        if i["error"] or i["cut_short"] or i["corrupt_records"]:
            click.echo(f"  {i['path']}: " + "; ".join(filter(None, [
                i["error"], "cut short" if i["cut_short"] else "",
                f"{i['corrupt_records']} corrupt records" if i["corrupt_records"] else ""])), err=True)
    if fleet is not None and fleet.params is not None and report["actuators"]:
        calibrated = sorted(fleet.params.params)
        if not set(calibrated) & set(report["actuators"]):
            click.echo(f"piezowatch forensics: {params_path}: calibrates {', '.join(calibrated)}; the recordings "
                       f"hold none of them (their estimates are null)", err=True)
            sys.exit(exit_codes.CONFIG)
    sys.exit(status)


def _fleet(config_path: str | None, params_path: str | None) -> Fleet | None:
    """The fleet of ``--config`` and ``--params`` (None: defaults); exits 78 on a bad file."""
    if config_path is None and params_path is None:
        return None
    from piezowatch.monitor.config import ConfigError, load_config
    from piezowatch.monitor.params_file import ParamsError, load_params
    try:
        cfg = load_config(config_path) if config_path is not None else None
        params = load_params(params_path) if params_path is not None else None
    except (ConfigError, ParamsError) as err:
        click.echo(f"piezowatch forensics: {err}", err=True)
        sys.exit(exit_codes.CONFIG)
    if cfg is None:
        return Fleet(params=params)
    return Fleet(cfg.actuator_defaults(), cfg.models_config(), cfg.rules, params=params)
