"""``piezowatch record [--connect EP]... [--listen EP]... --out DIR [--prefix piezo] [--rotate-s S]``.

Records ``<prefix>/**`` into rotating MCAP files in DIR (:mod:`piezowatch.ingest.recorder`)
until SIGTERM or SIGINT, then closes the current file with its summary. With ``--listen``
it is a zenoh router drivers connect to; with ``--connect`` only, a peer of the router it
connects to (a monitor, a zenoh router). Scouting is off, as everywhere in piezowatch.
Exit statuses: 0 stopped by a signal, 1 could not start (an endpoint in use), 64 usage,
73 DIR cannot be written.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading

import click

from piezowatch.monitor import exit_codes


def _endpoints(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple[str, ...]:
    from piezowatch.monitor.config import check_endpoint
    try:
        return tuple(check_endpoint(ep) for ep in value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None


def _prefix(ctx: click.Context, param: click.Parameter, value: str) -> str:
    from piezowatch.monitor.config import check_prefix
    try:
        return check_prefix(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None


@click.command("record")
@click.option("--connect", multiple=True, metavar="EP", callback=_endpoints, help="zenoh endpoint to connect to (repeatable).")
@click.option("--listen", multiple=True, metavar="EP", callback=_endpoints, help="zenoh endpoint to listen on (repeatable).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for the MCAP files.")
@click.option("--prefix", default="piezo", show_default=True, callback=_prefix, help="Records <prefix>/**.")
@click.option("--rotate-s", default=3600.0, show_default=True, type=click.FloatRange(min=1.0),
              help="A new file every this many seconds (aligned: hourly files start on the hour).")
@click.option("--queue-mb", default=256.0, show_default=True, type=click.FloatRange(min=1.0),
              help="Memory for data waiting to be written; past it the oldest is dropped and counted.")
@click.option("--log-level", default="INFO", show_default=True,
              type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"], case_sensitive=False))
def record_cmd(connect: tuple[str, ...], listen: tuple[str, ...], out_dir: str, prefix: str, rotate_s: float,
               queue_mb: float, log_level: str) -> None:
    """Record zenoh traffic into rotating MCAP files until SIGTERM or SIGINT."""
    from piezowatch.ingest import zenoh_io
    from piezowatch.ingest.recorder import Recorder
    from piezowatch.monitor.report import ensure_writable_dir

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not connect and not listen:
        raise click.UsageError("give --connect EP (a router to join) or --listen EP (drivers connect here), or both")
    try:
        ensure_writable_dir(out_dir)
    except OSError as err:
        click.echo(f"piezowatch record: --out {err}", err=True)
        sys.exit(exit_codes.CANT_CREATE)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    try:
        session = zenoh_io.open_session("router" if listen else "peer", listen, connect)
    except ValueError as err:
        click.echo(f"piezowatch record: cannot start: {err}", err=True)
        sys.exit(exit_codes.FAILED)
    recorder = Recorder(out_dir, prefix, rotate_s, int(queue_mb * (1 << 20)))
    try:
        recorder.start(session)
        while not stop.wait(0.5):
            pass
    finally:
        recorder.stop()
        session.close()
    c = recorder.counters()
    click.echo(f"recorded {c['recorded']} messages ({c['recorded_bytes']} bytes) into {c['files']} files in {out_dir}; "
               f"{c['dropped']} dropped", err=True)
