"""``piezowatch run``: the command line of the live monitor (docs/contract.md, "Command line").

One :class:`~piezowatch.monitor.service.Monitor` until SIGTERM or SIGINT, or with
``--workers N`` (or ``[cluster]``) the launcher of N of them as shards
(:mod:`~piezowatch.monitor.launcher`). Errors are one line; exit statuses are those
of :mod:`~piezowatch.monitor.exit_codes`.
"""

from __future__ import annotations

import logging
import signal
import threading

import click

from piezowatch.ingest import zenoh_io
from piezowatch.monitor import exit_codes
from piezowatch.monitor.config import Config, ConfigError, load_config

log = logging.getLogger("piezowatch.monitor")


def _start_error(err: Exception, config: Config, listen_from_cli: bool) -> str:
    """One line saying what could not start, and which setting to change."""
    from piezowatch.monitor.http_api import AddressInUse  # only now: the API may be off

    where = "--listen" if listen_from_cli else (
        f"[zenoh] listen in {config.source}" if config.source != "<defaults>" else "[zenoh] listen in a --config file, or --listen")
    if isinstance(err, zenoh_io.EndpointInUse):
        return f"zenoh.listen: {err}; choose another endpoint with {where}"
    if isinstance(err, AddressInUse):
        hint = f"in {config.source}" if config.source != "<defaults>" else "in a --config file"
        return (f"http.listen: {err.address} is already in use (another piezowatch on this host?); "
                f"choose another address with [http] listen {hint}, or \"\" to turn the API off")
    return f"{config.source}: {err}"


@click.command("run")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML configuration (docs/contract.md, Configuration); defaults: own router on tcp/127.0.0.1:7447.")
@click.option("--listen", multiple=True, metavar="EP", help="zenoh endpoint to listen on (replaces zenoh.listen).")
@click.option("--connect", multiple=True, metavar="EP", help="zenoh endpoint to connect to (replaces zenoh.connect).")
@click.option("--workers", type=click.IntRange(1, 64), default=None, metavar="N",
              help="monitor processes on this host sharing the fleet as shards (replaces cluster.workers; "
                   "default 1: one process, no shards).")
@click.option("--log-level", default="INFO", show_default=True,
              type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"], case_sensitive=False))
@click.option("--params", "params_path", type=click.Path(dir_okay=False), default=None,
              help="Calibrated model parameters written by `piezowatch calibrate` (one process only).")
def run_cmd(config_path: str | None, listen: tuple[str, ...], connect: tuple[str, ...], workers: int | None,
            log_level: str, params_path: str | None) -> None:
    """Run the live monitor until SIGTERM or SIGINT (which drain it: exit 0)."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        over = {"cluster": {"workers": workers}} if workers is not None else None
        config = load_config(config_path, listen=listen or None, connect=connect or None, overrides=over)
        params = None
        if params_path is not None:
            from piezowatch.monitor.params_file import load_params
            params = load_params(params_path)
    except ConfigError as err:
        click.echo(f"piezowatch run: {err}", err=True)
        raise SystemExit(exit_codes.CONFIG)
    except ValueError as err:   # params_file.ParamsError
        click.echo(f"piezowatch run: {err}", err=True)
        raise SystemExit(exit_codes.CONFIG)
    if params is not None and (config.cluster.workers > 1 or config.cluster.enabled):
        click.echo("piezowatch run: --params runs in one process; shards ([cluster], --workers) do not take it yet",
                   err=True)
        raise SystemExit(exit_codes.USAGE)
    if config.cluster.workers > 1 or config.cluster.enabled:
        from piezowatch.monitor.launcher import run_launcher
        try:
            raise SystemExit(run_launcher(config, config_path, config.cluster.workers, log_level))
        except (ValueError, OSError, RuntimeError) as err:
            click.echo(f"piezowatch run: cannot start: {_start_error(err, config, bool(listen))}", err=True)
            raise SystemExit(exit_codes.FAILED)
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        from piezowatch.monitor.service import Monitor
        monitor = Monitor(config, params=params)
        monitor.start()
    except (ValueError, OSError, RuntimeError) as err:
        click.echo(f"piezowatch run: cannot start: {_start_error(err, config, bool(listen))}", err=True)
        raise SystemExit(exit_codes.FAILED)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        monitor.stop()
