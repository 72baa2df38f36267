"""``piezowatch forensics PATH... --out DIR [options]`` (docs/contract.md, "Command line").

Every option is checked before any input is read: a bad ``--since``, an ``--out`` or
``--mcap-out`` that cannot be written, a configuration error, each stops the command
with one line and its exit status (:mod:`piezowatch.monitor.exit_codes`). At the end a
line of totals and a table of one row per actuator (frames, bad frames, alerts, peak
temperature, impacts; the 20 most eventful when there are more) go to stderr.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import click

from piezowatch.monitor import exit_codes, summary
from piezowatch.monitor.forensics import run_forensics
from piezowatch.monitor.report import ensure_writable_dir
from piezowatch.monitor.selection import Selection, parse_time

SUMMARY_ROWS = 20   # a screen's worth; report.html has every actuator


def _time(ctx: click.Context, param: click.Parameter, value: str | None) -> int | None:
    if value is None:
        return None
    try:
        return parse_time(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None


def _fail(status: int, message: str) -> None:
    click.echo(f"piezowatch forensics: {message}", err=True)
    sys.exit(status)


def _fleet(config_path: str | None, params_path: str | None = None):
    """The fleet of ``--config`` and ``--params`` (None: defaults); exits 78 on a bad file."""
    if config_path is None and params_path is None:
        return None
    from piezowatch.monitor.config import ConfigError, load_config
    from piezowatch.monitor.params_file import ParamsError, load_params
    from piezowatch.monitor.pipeline import Fleet
    try:
        cfg = load_config(config_path) if config_path is not None else None
        params = load_params(params_path) if params_path is not None else None
    except (ConfigError, ParamsError) as err:
        _fail(exit_codes.CONFIG, str(err))
    if cfg is None:
        return Fleet(params=params)
    return Fleet(cfg.actuator_defaults(), cfg.models_config(), cfg.rules, params=params)


def _check_params_cover(fleet, report: dict, params_path: str | None) -> None:
    """A parameter file that calibrates none of the recorded actuators is a configuration error."""
    if params_path is None or fleet is None or fleet.params is None or not report["actuators"]:
        return
    calibrated = sorted(fleet.params.params)
    if not set(calibrated) & set(report["actuators"]):
        _fail(exit_codes.CONFIG, f"{params_path}: calibrates {', '.join(calibrated)}; the recordings hold none "
                                 f"of them (their estimates are null)")


def _check_mcap_out(mcap_out: str, paths: tuple[str, ...]) -> None:
    """The annotated recording's folder must take a file, and it must not be one of the inputs."""
    target = Path(mcap_out)
    if target.is_dir():
        _fail(exit_codes.USAGE, f"--mcap-out {mcap_out}: is a folder, not a file")
    if target.exists() and any(Path(p).exists() and Path(p).resolve() == target.resolve() for p in paths):
        _fail(exit_codes.USAGE, f"--mcap-out {mcap_out}: is one of the inputs")
    try:
        ensure_writable_dir(target.parent if str(target.parent) else ".")
    except OSError as err:
        _fail(exit_codes.CANT_CREATE, f"--mcap-out {err}")


def print_summary(report: dict[str, Any], out_dir: str) -> None:
    """Totals, the inputs read in part, and the per-actuator table, on stderr."""
    from rich.console import Console
    from rich.table import Table

    acts = report["actuators"]
    frames = sum(a["frames"] for a in acts.values())
    bad = sum(a["bad_frames"] for a in acts.values())
    alerts = sum(len(a["alerts"]) for a in acts.values())
    click.echo(f"{len(report['inputs'])} inputs, {len(acts)} actuators, {frames} frames, {bad} bad frames, "
               f"{alerts} alerts -> {Path(out_dir) / 'report.json'}", err=True)
    for i in report["inputs"]:
        if i["error"] or i["cut_short"] or i["corrupt_records"]:
            click.echo(f"  {i['path']}: " + "; ".join(filter(None, [
                i["error"], "cut short" if i["cut_short"] else "",
                f"{i['corrupt_records']} corrupt records" if i["corrupt_records"] else ""])), err=True)
    if not acts:
        return
    # Most eventful first when they do not all fit: alerts, then bad frames, then impacts.
    ranked = sorted(acts, key=lambda k: (-len(acts[k]["alerts"]), -acts[k]["bad_frames"], -summary.impacts(acts[k]), k))
    shown = sorted(ranked[:SUMMARY_ROWS])
    table = Table(title=None, box=None, pad_edge=False, header_style="bold")
    for name, justify in (("actuator", "left"), ("frames", "right"), ("bad frames", "right"),
                          ("alerts", "left"), ("peak °C", "right"), ("impacts", "right")):
        table.add_column(name, justify=justify)
    for aid in shown:
        a = acts[aid]
        peak = summary.peak_temperature_c(a)
        sev, text = summary.worst_state(a)
        table.add_row(aid, str(a["frames"]), str(a["bad_frames"]),
                      f"{len(a['alerts'])} {sev}: {text}" if a["alerts"] else "0",
                      "–" if peak is None else f"{peak:.1f}", str(summary.impacts(a)))
    console = Console(stderr=True, width=max(100, min(160, _columns())))
    console.print(table)
    if len(acts) > len(shown):
        console.print(f"… and {len(acts) - len(shown)} more actuators (every one in report.html)")


def _columns() -> int:
    try:
        return os.get_terminal_size(sys.stderr.fileno()).columns
    except OSError:
        return 120


@click.command("forensics")
@click.argument("paths", nargs=-1, required=True)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for report.json and report.html.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Monitor configuration (actuator defaults, models and rules sections).")
@click.option("--actuator", "actuators", multiple=True, metavar="GLOB",
              help="Only actuators whose <site>/<actuator> matches (e.g. 'plant-1/*'); repeatable.")
@click.option("--since", callback=_time, metavar="TIME", help="Only frames from this event time on (ISO 8601, e.g. 2026-01-01T08:00:00Z, or ns).")
@click.option("--until", callback=_time, metavar="TIME", help="Only frames before this event time (ISO 8601 or ns).")
@click.option("--export", type=click.Choice(["parquet", "csv"]), default=None,
              help="Also write series, events and alerts tables (DIR/series.parquet, ...).")
@click.option("--mcap-out", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Also write an annotated MCAP: the inputs plus states, events and alerts as JSON channels.")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: when stderr is a terminal).")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=None,
              help="Worker processes sharing the actuators (default: one per available core, at most 8, "
                   "no more than the recordings have actuators, and one for a short recording).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on an existing Dask cluster (e.g. tcp://10.0.0.5:8786) instead of local workers.")
@click.option("--params", "params_path", type=click.Path(dir_okay=False), default=None,
              help="Calibrated model parameters written by `piezowatch calibrate`.")
def forensics_cmd(paths: tuple[str, ...], out_dir: str, config_path: str | None, actuators: tuple[str, ...],
                  since: int | None, until: int | None, export: str | None, mcap_out: str | None,
                  progress: bool | None, jobs: int | None, scheduler: str | None, params_path: str | None) -> None:
    """Analyse MCAP recordings (files, globs, folders) offline."""
    if scheduler is not None and jobs is not None:
        _fail(exit_codes.USAGE, "give --jobs (local workers) or --scheduler (a Dask cluster), not both")
    try:
        selection = Selection(tuple(actuators) or None, since, until)
    except ValueError as err:
        _fail(exit_codes.USAGE, str(err))
    fleet = _fleet(config_path, params_path)
    try:
        ensure_writable_dir(out_dir)
    except OSError as err:
        _fail(exit_codes.CANT_CREATE, f"--out {err}")
    if mcap_out is not None:
        _check_mcap_out(mcap_out, paths)
    if scheduler is not None:
        from piezowatch.monitor import cluster
        try:
            cluster.check(scheduler)
        except cluster.ClusterError as err:
            _fail(exit_codes.FAILED, f"--scheduler {scheduler}: {err}")
    status, report = run_forensics(list(paths), out_dir, sys.stderr.isatty() if progress is None else progress, fleet,
                                   jobs, selection=selection, export=export,
                                   mcap_out=mcap_out, scheduler=scheduler)
    print_summary(report, out_dir)
    _check_params_cover(fleet, report, params_path)
    sys.exit(status)
