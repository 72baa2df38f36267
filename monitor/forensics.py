"""``piezowatch forensics PATH... --out DIR`` (CONTRACT section 6).

Reads MCAP recordings (files, globs, folders) as a stream, runs every IV
frame through the same :class:`~piezowatch.monitor.pipeline.Fleet` as the
live monitor, and writes ``report.json`` and ``report.html``.

Exit status: 0 when every input was read (bad frames are reported, not
fatal), 3 when some input was cut short or unreadable in part, 2 when no
input could be read at all. A message a stage raises on is skipped, counted
in ``processing_errors`` and logged, as in the live monitor.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Iterable

import click

from piezowatch.ingest import mcap_io
from piezowatch.ingest.keys import valid_name
from piezowatch.monitor import html_report
from piezowatch.monitor.pipeline import Fleet, Output, parse_meta
from piezowatch.monitor.report import ActuatorReport, write_atomic

EXIT_OK, EXIT_NOTHING_READ, EXIT_PARTIAL = 0, 2, 3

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


class Forensics:
    """Feeds recorded messages to a fleet and collects the report."""

    def __init__(self, fleet: Fleet | None = None):
        self.fleet = fleet or Fleet()
        self.reports: dict[str, ActuatorReport] = {}
        self.other_topics = 0
        self.processing_errors = 0  # messages a stage raised on (the live monitor counts them the same)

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
        where = split_topic(key)
        if where is None:
            self.other_topics += 1
            return
        site, actuator, kind = where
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

    def finish(self, inputs: list[dict[str, Any]]) -> dict[str, Any]:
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
        return {"version": 1, "inputs": inputs, "actuators": actuators,
                "other_messages": self.other_topics, "bad_meta": self.fleet.bad_meta,
                "processing_errors": self.processing_errors}


def run_forensics(paths: list[str], out_dir: str | os.PathLike, progress: bool = False,
                  fleet: Fleet | None = None) -> tuple[int, dict[str, Any]]:
    """Analyse the recordings; write the reports; return (exit status, report)."""
    files, missing = mcap_io.expand_inputs(paths)
    inputs: list[dict[str, Any]] = [{"path": str(p), "messages": 0, "corrupt_records": 0,
                                     "cut_short": False, "error": err} for p, err in missing]
    job = Forensics(fleet)
    total_bytes = sum(f.stat().st_size for f in files)
    bar = _progress(progress, total_bytes)
    reports: list[mcap_io.ReadReport] = []
    # Merged by log time across files, so one actuator split over several files stays in order.
    for msg in mcap_io.read_many(files, reports):
        job.on_message(msg.key, msg.data)
        bar.advance(reports)
    for r in reports:
        inputs.append({"path": r.path, "messages": r.messages, "corrupt_records": r.corrupt_records,
                       "cut_short": r.cut_short, "error": r.error})
    bar.close()
    report = job.finish(inputs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "report.json", json.dumps(report, allow_nan=False, separators=(",", ":")).encode())
    write_atomic(out / "report.html", html_report.render(report).encode())
    return exit_status(inputs), report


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
def forensics_cmd(paths: tuple[str, ...], out_dir: str, config_path: str | None, progress: bool | None) -> None:
    """Analyse MCAP recordings (files, globs, folders) offline."""
    fleet = None
    if config_path is not None:
        from piezowatch.monitor.config import ConfigError, load_config
        try:
            cfg = load_config(config_path)
        except ConfigError as err:
            click.echo(f"piezowatch: {err}", err=True)
            sys.exit(EXIT_NOTHING_READ)
        fleet = Fleet(cfg.actuator_defaults(), cfg.models_config(), cfg.rules)
    status, report = run_forensics(list(paths), out_dir, sys.stderr.isatty() if progress is None else progress, fleet)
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
    sys.exit(status)
