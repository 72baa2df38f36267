"""The live monitor: zenoh in, per-actuator pipeline, state and alerts out (docs/contract.md: Key expressions, Configuration).

``piezowatch run`` builds a :class:`Monitor` from the validated configuration
(:mod:`piezowatch.monitor.config`) and runs it until SIGTERM or SIGINT.

Data path: a :class:`~piezowatch.ingest.zenoh_io.Subscriber` on
``<prefix>/**`` only enqueues ``(key, payload, receive time)``; one worker
thread drains the queue and feeds the :class:`~piezowatch.monitor.pipeline.Fleet`
(``iv`` frames, ``meta`` descriptors). Each actuator's latest record goes out
on ``piezowatch/<site>/<actuator>/state`` (JSON, at most ``zenoh.state_max_hz``
per actuator, the newest record always delivered), alert transitions on
``piezowatch/<site>/alerts`` and to the alert service. The fleet state is
checkpointed atomically into ``state.dir/fleet.json`` every
``state.checkpoint_s`` and on stop, and restored at start, so a restart
resumes every estimator where it was.

Nothing a publisher sends can stop the monitor: an unparseable key, a bad
frame, undecodable meta, even a stage raising, is counted and skipped.

>>> from piezowatch.monitor.config import load_config
>>> import tempfile
>>> cfg = load_config(None, overrides={"zenoh": {"mode": "peer", "listen": []},
...                                    "state": {"dir": tempfile.mkdtemp()}, "http": {"listen": ""}})
>>> m = Monitor(cfg, stage_names=[])
>>> m.start()
>>> m.handle("piezo/s/a/meta", b"{not json", 0)   # the worker's entry point, called directly
>>> m.handle("piezo/s/a/iv", b"PZIV short", 0)
>>> c = m.counters()
>>> c["bad_meta"], c["actuators"]["s/a"]["bad_by_reason"]
(1, {'length': 1})
>>> m.stop()
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Protocol

import click

from piezowatch.ingest import keys
from piezowatch.ingest import zenoh_io
from piezowatch.monitor import exit_codes
from piezowatch.monitor.config import Config, ConfigError, load_config
from piezowatch.monitor.report import jsonable, write_atomic
from piezowatch.rules.alert import AlertEvent

log = logging.getLogger("piezowatch.monitor")

CHECKPOINT_FILE = "fleet.json"
STATE_VERSION = 1


class AlertSink(Protocol):
    """What the monitor needs of the alert service (``piezowatch.monitor.alerts``)."""

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def submit(self, event: AlertEvent) -> None: ...


class MemoryAlertSink:
    """Keeps transitions in memory: the seam used until an alert service is wired.

    ``active`` maps fingerprint to the newest non-resolved transition,
    ``history`` holds every transition submitted, oldest first.

    >>> s = MemoryAlertSink()
    >>> e = AlertEvent(rule="overheating", severity="warning", status="firing", t_ns=2, starts_at_ns=2,
    ...                labels={"alertname": "overheating", "site": "s", "actuator": "a"})
    >>> s.submit(e); len(s.active), len(s.history)
    (1, 1)
    >>> from dataclasses import replace
    >>> s.submit(replace(e, status="resolved", t_ns=9, ends_at_ns=9)); len(s.active), len(s.history)
    (0, 2)
    """

    def __init__(self, max_history: int = 10_000):
        self.active: dict[str, AlertEvent] = {}
        self.history: list[AlertEvent] = []
        self.max_history = max_history
        self._lock = threading.Lock()

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def submit(self, event: AlertEvent) -> None:
        with self._lock:
            if event.status == "resolved":
                self.active.pop(event.fingerprint, None)
            else:
                self.active[event.fingerprint] = event
            self.history.append(event)
            del self.history[:-self.max_history]


def default_alert_sink(config: Config) -> AlertSink:
    """The alert service (``piezowatch.monitor.alerts``): SQLite in ``state.dir``, outbox, deliveries."""
    from piezowatch.monitor.alerts import AlertService
    from piezowatch.monitor.config import delivery_kwargs

    return AlertService(config.state.dir, **delivery_kwargs(config))


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays a stage may leave in a record
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def dumps(obj: Any) -> bytes:
    """JSON bytes; NaN/Inf become null so every consumer can parse them."""
    return json.dumps(jsonable(obj), default=_json_default, separators=(",", ":"), allow_nan=False).encode()


WATCHDOG_S = 0.5  # wall-clock period of the silence watchdog


class _Silence:
    """What a watchdog call produced: commands and alerts, no window record."""

    def __init__(self, site: str, actuator: str, commands: list, alerts: list):
        self.site, self.actuator, self.commands, self.alerts = site, actuator, commands, alerts
        self.record, self.events = None, []

    @property
    def actuator_id(self) -> str:
        return keys.actuator_id(self.site, self.actuator)


class Monitor:
    """The live monitor. ``start()`` opens zenoh and the worker, ``stop()`` drains and checkpoints.

    Parameters: ``config`` (validated :class:`~piezowatch.monitor.config.Config`),
    ``alert_sink`` (the alert service; default :func:`default_alert_sink`),
    ``stage_names`` (pipeline stages, default the pipeline's own list),
    ``window_s`` (event-time window, 0.5 s).

    ``listeners``: callables given each pipeline output (window record, events, alert
    transitions) in the worker thread after it was handled, e.g. the dashboard's
    :class:`~piezowatch.monitor.live.LiveFeed`; one that raises is counted
    (``listener_errors``), never stops the worker.
    """

    def __init__(self, config: Config, alert_sink: AlertSink | None = None,
                 stage_names: list[str] | None = None, window_s: float = 0.5, params: Any = None):
        from piezowatch.monitor.pipeline import Fleet, parse_meta  # imported here: the pipeline pulls in every model

        self._fleet_cls = Fleet
        self._parse_meta = parse_meta
        self.config = config
        self.prefix = config.zenoh.prefix
        self.stage_names = stage_names
        self.window_s = window_s
        self.params = params   # monitor.params_file.CalibrationSet from --params, or None
        self._own_alerts = alert_sink is None
        self.alerts: AlertSink = alert_sink if alert_sink is not None else default_alert_sink(config)
        self.state_dir = Path(config.state.dir)
        self.fleet = None
        self.session = None
        self.subscriber: zenoh_io.Subscriber | None = None
        self.http = None
        self.lock = threading.RLock()   # the worker holds it per message; readers (HTTP, metrics) too
        self.stats: Counter[str] = Counter()
        self.bad_meta_by_actuator: Counter[str] = Counter()
        self.last_rx_wall_ns: dict[str, int] = {}
        self.started_wall_ns: int | None = None
        self._pending: dict[str, dict[str, Any]] = {}      # actuator id -> state message not yet sent
        self._pending_events: dict[str, list[dict]] = {}
        self._last_sent: dict[str, float] = {}
        self._publishers: dict[str, Any] = {}
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._last_checkpoint = 0.0
        self._last_watchdog = 0.0
        self.last_iv_wall_ns: dict[str, int] = {}
        self.listeners: list = []

    # -- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        z = self.config.zenoh
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.fleet = self._restore()
        self.session = zenoh_io.open_session(**z.session_kwargs())
        try:
            self.alerts.start()
        except BaseException:
            self.session.close()
            self.session = None
            if self._own_alerts and hasattr(self.alerts, "close"):
                self.alerts.close()
            raise
        # remote_only: the worker publishes commands under the prefix itself (see Subscriber)
        self.subscriber = zenoh_io.Subscriber(self.session, self.prefix, maxsize=z.queue_frames, remote_only=True)
        self._stop.clear()
        self._last_checkpoint = time.monotonic()
        self.started_wall_ns = time.time_ns()
        self._worker = threading.Thread(target=self._run, name="piezowatch-worker", daemon=True)
        self._worker.start()
        if self.config.http.listen:
            from piezowatch.monitor.http_api import HttpServer
            try:
                self.http = HttpServer(self, self.config.http.listen)
                self.http.start()
            except BaseException:
                self.http = None
                self.stop()  # nothing runs half-configured
                raise
        log.info("piezowatch monitor started: zenoh %s listen=%s connect=%s subscribe=%s/** state=%s http=%s",
                 z.mode, list(z.listen), list(z.connect), self.prefix, self.state_dir,
                 self.http.url if self.http else "off")

    def stop(self) -> None:
        """Stop taking data, process what was queued, publish the last states, checkpoint, close."""
        if self._worker is None:
            return
        if self.http is not None:
            self.http.stop()
            self.http = None
        if self.subscriber is not None:
            self.subscriber.close()  # no new samples; what is queued is still processed
        self._stop.set()
        self._worker.join()
        self._worker = None
        with self.lock:
            self._flush_states(force=True)
            self.checkpoint()
        if self._own_alerts and hasattr(self.alerts, "close"):
            self.alerts.close()
        else:
            self.alerts.stop()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - a session already gone
                pass
        self._publishers.clear()
        self.session.close()
        self.session = None
        log.info("piezowatch monitor stopped: %s", json.dumps(self.totals()))

    def __enter__(self) -> "Monitor":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- processing ---------------------------------------------------------------------------------

    def _run(self) -> None:
        assert self.subscriber is not None
        sub = self.subscriber
        while True:
            try:
                item = sub.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set():
                    break
                item = None
            with self.lock:
                if item is not None:
                    self.handle(*item)
                    for more in sub.drain(256):  # a batch per lock round, bounded so readers get in
                        self.handle(*more)
                self._flush_states()
                if time.monotonic() - self._last_watchdog >= WATCHDOG_S:
                    self.watchdog(time.time_ns())
                if time.monotonic() - self._last_checkpoint >= self.config.state.checkpoint_s:
                    self.checkpoint()

    def handle(self, key: str, payload: bytes, recv_wall_ns: int) -> None:
        """Route one received sample; never raises for bad input."""
        with self.lock:
            self._handle(key, payload, recv_wall_ns)

    def _handle(self, key: str, payload: bytes, recv_wall_ns: int) -> None:
        parsed = keys.parse_key(self.prefix, key)
        if parsed is None:
            self.stats["ignored_keys"] += 1
            return
        site, actuator, kind = parsed
        aid = keys.actuator_id(site, actuator)
        self.last_rx_wall_ns[aid] = recv_wall_ns
        try:
            if kind == "iv":
                self.stats["iv_messages"] += 1
                self.last_iv_wall_ns[aid] = recv_wall_ns
                outputs = self.fleet.on_iv(site, actuator, payload)
            elif kind == "meta":
                self.stats["meta_messages"] += 1
                if not self.fleet.on_meta(site, actuator, self._parse_meta(payload)):
                    self.stats["bad_meta"] += 1
                    self.bad_meta_by_actuator[aid] += 1
                    self.fleet.pipeline(site, actuator)  # the actuator shows up, with its bad meta counted
                return
            else:
                self.stats["cmd_messages"] += 1  # another monitor's commands: not ours to process
                return
        except Exception:  # noqa: BLE001 - a stage bug must not stop the fleet
            self.stats["processing_errors"] += 1
            log.exception("processing %s failed; message skipped", key)
            return
        for out in outputs:
            self._on_output(out)

    def _on_output(self, out) -> None:
        aid = out.actuator_id
        if out.record is not None:
            self.stats["windows"] += 1
            self._pending[aid] = out.record
        if out.events:
            self._pending_events.setdefault(aid, []).extend(out.events)
            self.stats["events"] += len(out.events)
        for cmd in getattr(out, "commands", ()):
            self.stats["commands"] += 1
            self._publish(keys.cmd_key(self.prefix, out.site, out.actuator), cmd)
        for event in out.alerts:
            self.stats["alert_transitions"] += 1
            self._publish(keys.alerts_key(out.site), {**event.to_dict(), "fingerprint": event.fingerprint})
            try:
                self.alerts.submit(event)
            except Exception:  # noqa: BLE001 - the alert service logs its own failures
                self.stats["alert_submit_errors"] += 1
                log.exception("alert service refused %s", event)
        for listener in self.listeners:
            try:
                listener(out)
            except Exception:  # noqa: BLE001 - a dashboard bug must not stop the fleet
                self.stats["listener_errors"] += 1
                log.exception("output listener %r failed", listener)

    def watchdog(self, now_wall_ns: int) -> None:
        """Wall-clock watchdog: a stage with ``on_silence(now_ns, silent_since_ns)`` (compensation)
        learns that an actuator has gone quiet; its commands and alerts go out as usual.
        The only wall-clock input of the pipeline, and only live (forensics sees event-time gaps)."""
        self._last_watchdog = time.monotonic()
        with self.lock:
            for aid, p in self.fleet.actuators.items():
                since = self.last_iv_wall_ns.get(aid, self.started_wall_ns or now_wall_ns)
                for stage in p.stages:
                    hook = getattr(stage, "on_silence", None)
                    if hook is None:
                        continue
                    try:
                        commands, alerts = hook(now_wall_ns, since)
                    except Exception:  # noqa: BLE001 - as in handle(): a stage bug must not stop the fleet
                        self.stats["processing_errors"] += 1
                        log.exception("%s.on_silence failed for %s", stage.name, aid)
                        continue
                    if commands or alerts:
                        self._on_output(_Silence(p.site, p.actuator, commands, alerts))

    def _flush_states(self, force: bool = False) -> None:
        if not self._pending:
            return
        now = time.monotonic()
        period = 1.0 / self.config.zenoh.state_max_hz
        for aid in list(self._pending):
            if not force and now - self._last_sent.get(aid, -1e9) < period:
                continue  # rate limit; the newest record waits and replaces older ones
            record = self._pending.pop(aid)
            self._last_sent[aid] = now
            self._publish(keys.state_key(*aid.split("/", 1)), self.state_message(aid, record))

    def state_message(self, aid: str, record: dict | None = None, take_events: bool = True) -> dict[str, Any]:
        """The JSON of the state topic (and of the API's actuator view, which leaves events queued)."""
        p = self.fleet.actuators[aid]
        site, actuator = aid.split("/", 1)
        counters = p.counters()
        counters["bad_meta"] = self.bad_meta_by_actuator.get(aid, 0)
        if isinstance(counters.get("stream"), dict):
            counters["stream"] = {k: v for k, v in counters["stream"].items() if k != "recent"}  # dedupe bookkeeping
        return {"version": STATE_VERSION, "site": site, "actuator": actuator,
                "t_ns": (record or p.latest or {}).get("t_ns"),
                "record": record if record is not None else p.latest,
                "counters": counters, "descriptor": p.descriptor.to_dict(),
                "events": self._pending_events.pop(aid, []) if take_events else list(self._pending_events.get(aid, []))}

    def _publish(self, key: str, message: dict[str, Any]) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = zenoh_io.data_publisher(self.session, key)
        try:
            pub.put(dumps(message))
            self.stats["published"] += 1
        except Exception:  # noqa: BLE001 - a record a consumer cannot take must not stop the monitor
            self.stats["publish_errors"] += 1
            log.exception("publishing %s failed", key)

    # -- state --------------------------------------------------------------------------------------

    def _restore(self):
        cfg = self.config
        args = dict(actuator_defaults=cfg.actuator_defaults(), models_config=cfg.models_config(), rules_config=cfg.rules,
                    params=self.params)
        path = self.state_dir / CHECKPOINT_FILE
        if path.exists():
            try:
                fleet = self._fleet_cls.restore(json.loads(path.read_bytes()), stage_names=self.stage_names, **args)
                log.info("restored %d actuators from %s", len(fleet.actuators), path)
                return fleet
            except Exception as err:  # noqa: BLE001 - a bad checkpoint must not keep the monitor down
                aside = path.with_name(f"{path.name}.unreadable-{time.time_ns()}")
                os.replace(path, aside)
                log.warning("checkpoint %s unreadable (%s); moved to %s, starting fresh", path, err, aside)
        return self._fleet_cls(window_s=self.window_s, stage_names=self.stage_names, **args)

    def checkpoint(self) -> Path:
        """Write the fleet state atomically; returns the file."""
        path = self.state_dir / CHECKPOINT_FILE
        with self.lock:
            data = json.dumps(self.fleet.checkpoint(), default=_json_default).encode()
        write_atomic(path, data)
        self._last_checkpoint = time.monotonic()
        self.stats["checkpoints"] += 1
        return path

    # -- views --------------------------------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        """Monitor-wide counters and every actuator's pipeline counters."""
        with self.lock:
            out: dict[str, Any] = dict(self.stats)
            out.setdefault("bad_meta", 0)
            out["queued"] = self.subscriber.queue.qsize() if self.subscriber else 0
            acts = {}
            for aid, p in self.fleet.actuators.items():
                c = p.counters()
                c["bad_meta"] = self.bad_meta_by_actuator.get(aid, 0)
                acts[aid] = c
            out["actuators"] = acts
            return out

    def latest_records(self) -> dict[str, dict[str, Any]]:
        """Each actuator's latest window record (actuators without one are left out)."""
        with self.lock:
            return {aid: dict(p.latest) for aid, p in self.fleet.actuators.items() if p.latest}

    def actuator_view(self, aid: str) -> dict[str, Any] | None:
        """What the API shows of one actuator: its state message plus receive time; None if unknown."""
        with self.lock:
            if aid not in self.fleet.actuators:
                return None
            view = self.state_message(aid, take_events=False)
            view["last_rx_wall_ns"] = self.last_rx_wall_ns.get(aid)
            return view

    def totals(self) -> dict[str, int]:
        c = self.counters()
        acts = c.pop("actuators")
        return {**{k: v for k, v in c.items() if isinstance(v, int)},
                "actuators": len(acts), "frames": sum(a["frames"] for a in acts.values()),
                "bad_frames": sum(a["bad_frames"] for a in acts.values())}


# -- command line -----------------------------------------------------------------------------------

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
@click.option("--log-level", default="INFO", show_default=True,
              type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"], case_sensitive=False))
@click.option("--params", "params_path", type=click.Path(dir_okay=False), default=None,
              help="Calibrated model parameters written by `piezowatch calibrate`.")
def run_cmd(config_path: str | None, listen: tuple[str, ...], connect: tuple[str, ...], log_level: str,
            params_path: str | None) -> None:
    """Run the live monitor until SIGTERM or SIGINT."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from piezowatch.monitor.params_file import ParamsError, load_params
    try:
        config = load_config(config_path, listen=listen or None, connect=connect or None)
        params = None if params_path is None else load_params(params_path)
    except (ConfigError, ParamsError) as err:
        click.echo(f"piezowatch run: {err}", err=True)
        raise SystemExit(exit_codes.CONFIG)
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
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
