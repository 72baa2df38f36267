"""The live monitor: zenoh in, per-actuator pipeline, state and alerts out (docs/contract.md: Key expressions, Configuration).

``piezowatch run`` builds a :class:`Monitor` from the validated configuration
(:mod:`piezowatch.monitor.config`) and runs it until SIGTERM or SIGINT
(``--workers N``: :mod:`piezowatch.monitor.launcher` runs N of them as shards).

Data path: a :class:`~piezowatch.ingest.zenoh_io.Feed` on ``<prefix>/**`` (a
shard: its own actuators' keys) only enqueues ``(key, payload, receive time)``;
one worker thread drains the queue in rounds of at most 10 ms and feeds the
:class:`~piezowatch.monitor.pipeline.Fleet` (``iv`` frames, ``meta``
descriptors). After each round its alert transitions are committed to the alert
service and published on ``piezowatch/<site>/alerts`` (express, ahead of data),
then each actuator's newest record on ``piezowatch/<site>/<actuator>/state``
(JSON; at once, coalesced to ``zenoh.state_max_hz`` only in a burst:
:mod:`~piezowatch.monitor.state_topic`). Each actuator is checkpointed into
``state.dir/actuators/`` every ``state.checkpoint_s``, one at a time while
nothing is queued, soon after an alert transition, and all on stop; they are
restored at start (:mod:`~piezowatch.monitor.checkpoints`), so a restart
resumes every estimator where it was. A watchdog on the wall clock raises
``actuator_offline`` (:mod:`~piezowatch.monitor.liveness`).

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
import queue
import threading
import time
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

import orjson

from piezowatch.ingest import keys
from piezowatch.ingest import zenoh_io
from piezowatch.monitor.alert_sink import AlertSink, MemoryAlertSink, default_alert_sink  # noqa: F401 (their old home)
from piezowatch.monitor.checkpoints import INDEX_FILE, CheckpointStore
from piezowatch.monitor.config import Config
from piezowatch.monitor.liveness import OfflineWatch
from piezowatch.monitor.state_topic import StateCoalescer
from piezowatch.monitor.pipeline import DEFAULT_STAGES, STAGE_REGISTRY, import_stages
from piezowatch.rules.alert import AlertEvent

log = logging.getLogger("piezowatch.monitor")

CHECKPOINT_FILE = INDEX_FILE
STATE_VERSION = 1
ROUND_S = 0.010           # a processing round, then its alerts and records go out
CHECKPOINT_IDLE_S = 0.005  # checkpoint writing per quiet moment


def _json_default(obj: Any) -> Any:
    # what orjson does not serialise itself: sets, and numpy kinds it leaves out
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


_ORJSON_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def dumps(obj: Any) -> bytes:
    """JSON bytes; NaN/Inf become null so every consumer can parse them (orjson: a state
    message in ~20 us, against ~470 us through ``json`` and a NaN-scrubbing copy).

    >>> import numpy as np
    >>> dumps({"a": float("nan"), "b": np.float32(1.5), "c": np.array([1.0, np.inf]), "d": (1, 2)})
    b'{"a":null,"b":1.5,"c":[1.0,null],"d":[1,2]}'
    """
    return orjson.dumps(obj, default=_json_default, option=_ORJSON_OPTS)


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
    ``window_s`` (event-time window, 0.5 s), ``shard`` (a
    :class:`~piezowatch.monitor.shards.Shard`: this process monitors its share of a
    fleet split among several; None: every actuator it hears), ``deliver``
    (this process delivers the alerts it records; shards leave that to their launcher).

    The worker thread works in rounds of at most :data:`ROUND_S`: it handles what
    is queued, then commits the round's alert transitions and publishes them, then
    the round's records (:class:`~piezowatch.monitor.state_topic.StateCoalescer`).
    Checkpoints are written one actuator at a time when nothing is queued.

    ``listeners``: callables given each pipeline output (window record, events, alert
    transitions) in the worker thread after it was handled, e.g. the dashboard's
    :class:`~piezowatch.monitor.live.LiveFeed`; one that raises is counted
    (``listener_errors``), never stops the worker.
    """

    def __init__(self, config: Config, alert_sink: AlertSink | None = None,
                 stage_names: list[str] | None = None, window_s: float = 0.5,
                 shard: Any = None, deliver: bool = True, params: Any = None):
        from piezowatch.monitor.pipeline import Fleet, parse_meta  # imported here: the pipeline pulls in every model

        self._fleet_cls = Fleet
        self._parse_meta = parse_meta
        self.config = config
        self.prefix = config.zenoh.prefix
        self.stage_names = stage_names
        self.window_s = window_s
        self.shard = shard
        self.deliver = deliver
        self.params = params   # monitor.params_file.CalibrationSet from --params, or None
        self._own_alerts = alert_sink is None
        self.alerts: AlertSink = alert_sink if alert_sink is not None else default_alert_sink(config)
        self.state_dir = Path(config.state.dir)
        self.store = CheckpointStore(self.state_dir)
        self.coalescer = StateCoalescer(config.zenoh.state_max_hz)
        self.offline = OfflineWatch(config.rules)
        self.fleet = None
        self.session = None
        self.feed: zenoh_io.Feed | None = None
        self.recorder = None            # [record]: its own subscriber and queue (ingest/recorder.py)
        self.http = None
        self.lock = threading.RLock()   # the worker holds it per round; readers (HTTP, metrics) too
        self.stats: Counter[str] = Counter()
        self.bad_meta_by_actuator: Counter[str] = Counter()
        self.last_rx_wall_ns: dict[str, int] = {}
        self.last_iv_wall_ns: dict[str, int] = {}
        self.started_wall_ns: int | None = None
        self.connected_since_ns: int | None = None
        self._disconnected_at: float | None = None
        self._round_records: dict[str, dict[str, Any]] = {}
        self._pending_events: dict[str, list[dict]] = {}
        self._alerts_out: list[AlertEvent] = []
        self._saved_at: dict[str, float] = {}
        self._urgent: set[str] = set()
        self._publishers: dict[str, Any] = {}
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._last_watchdog = 0.0
        self._position_ns = 0
        self.listeners: list = []

    @property
    def subscriber(self) -> zenoh_io.Feed | None:
        return self.feed

    # -- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        z = self.config.zenoh
        self.state_dir.mkdir(parents=True, exist_ok=True)
        recorder = self._recorder()   # before anything opens: an unwritable [record] dir stops the start
        # The stages' modules now, not at the first window: a first window that waits for them
        # holds every frame behind it (seconds on a busy host), and the loop's commands with them.
        import_stages([n for n in (self.stage_names if self.stage_names is not None else DEFAULT_STAGES)
                       if n in STAGE_REGISTRY])
        self._warm_up()
        self.fleet = self._restore()
        lease = self.shard.lease_s if self.shard is not None else None
        self.session = zenoh_io.open_session(**z.session_kwargs(), lease_s=lease)
        try:
            self._start_alerts()
        except BaseException:
            self.session.close()
            self.session = None
            if self._own_alerts and hasattr(self.alerts, "close"):
                self.alerts.close()
            raise
        self.feed = zenoh_io.Feed(self.session, maxsize=z.queue_frames)
        self.started_wall_ns = self.connected_since_ns = time.time_ns()
        for aid in list(self.fleet.actuators):
            self._watch(aid, self.started_wall_ns)
        if self.shard is not None:
            self.shard.start(self)
        else:
            # remote_only: the worker publishes commands under the prefix itself (see Feed)
            self.feed.subscribe(self.prefix.rstrip("/") + "/**", remote_only=True)
        self.feed.subscribe_liveliness(keys.alive_key(self.prefix, "*", "*"))
        if recorder is not None:
            self.recorder = recorder
            recorder.start(self.session)   # its callback only appends to its own queue: never slows the monitor
        self._stop.clear()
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
        log.info("piezowatch monitor started: zenoh %s listen=%s connect=%s subscribe=%s/** state=%s http=%s%s",
                 z.mode, list(z.listen), list(z.connect), self.prefix, self.state_dir,
                 self.http.url if self.http else "off",
                 f" shard={self.shard.member_id}" if self.shard is not None else "")

    def _warm_up(self) -> None:
        """Run one synthetic window through a throwaway pipeline before zenoh opens: the stage
        modules' imports and their kernels' first calls (seconds on a busy host) are paid now,
        not by the first actuators' frames while the fleet's queue fills up behind them."""
        import numpy as np

        from piezowatch.ingest.frame import encode, make_frame

        fs, n = 20_000.0, 2000
        t = np.arange(6 * n) / fs
        v = 100.0 * np.sin(2 * np.pi * 100.0 * t)
        i = 1e-6 * np.gradient(v, 1 / fs)
        fleet = self._fleet_cls(window_s=self.window_s, stage_names=self.stage_names,
                                models_config=self.config.models_config(), rules_config=self.config.rules)
        try:
            for k in range(6):
                frame = make_frame(k, k * 100_000_000, fs, voltage=v[k * n:(k + 1) * n], current=i[k * n:(k + 1) * n])
                fleet.on_iv("warm-up", "warm-up", encode(frame))
        except Exception:  # noqa: BLE001 - a stage failing here fails (counted) on real data too
            log.exception("warm-up window failed")

    def _start_alerts(self) -> None:
        if not self.deliver:
            return
        start = getattr(self.alerts, "start")
        if self.shard is None:
            start()
        else:
            start(exclusive=False)

    def stop(self) -> None:
        """Stop taking data, process what was queued, publish the last states, checkpoint,
        flush the outbox (at most ``state.drain_s``), close."""
        if self._worker is None:
            return
        deadline = time.monotonic() + self.config.state.drain_s
        if self.http is not None:
            self.http.stop()
            self.http = None
        if self.shard is not None:
            self.shard.drain(deadline)  # hands every actuator over while the worker still runs
        self.feed.close()  # no new samples; what is queued is still processed
        if self.recorder is not None:
            self.recorder.stop()     # writes what it queued, closes its file with the summary
            self.recorder = None
        self._stop.set()
        self._worker.join()
        self._worker = None
        with self.lock:
            self._emit()
            for aid, record in self.coalescer.ready(time.monotonic(), caught_up=True):
                self._publish_state(aid, record)
            self.checkpoint()
        self._close_alerts(deadline)
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - a session already gone
                pass
        self._publishers.clear()
        if self.shard is not None:
            self.shard.close()
        self.session.close()
        self.session = None
        log.info("piezowatch monitor stopped: %s", json.dumps(self.totals()))

    def _close_alerts(self, deadline: float) -> None:
        if getattr(self.alerts, "delivering", False):
            left = max(0.0, deadline - time.monotonic())
            if not self.alerts.drain(timeout_s=left):
                log.warning("outbox not empty after %.1f s; the rest is delivered at the next start",
                            self.config.state.drain_s)
        if self._own_alerts and hasattr(self.alerts, "close"):
            self.alerts.close()
        else:
            self.alerts.stop()

    def __enter__(self) -> "Monitor":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _recorder(self):
        """The ``[record]`` recorder, not started; None when ``record.dir`` is unset."""
        r = self.config.record
        if r.dir is None:
            return None
        from piezowatch.ingest.recorder import Recorder
        from piezowatch.monitor.report import ensure_writable_dir

        ensure_writable_dir(r.dir)   # OSError, one line naming the folder
        return Recorder(r.dir, self.prefix, r.rotate_s, int(r.queue_mb * (1 << 20)), r.flush_s)

    # -- processing ---------------------------------------------------------------------------------

    def _run(self) -> None:
        assert self.feed is not None
        feed = self.feed
        feed.consumer = threading.current_thread()
        while True:
            try:
                item = feed.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set():
                    break
                item = None
            with self.lock:
                if item is not None:
                    self._round(item)
                self._housekeeping(caught_up=feed.empty())

    def _round(self, first: tuple) -> None:
        """Handle queued items for at most ROUND_S, then alerts out, then states out."""
        end = time.monotonic() + ROUND_S
        item = first
        while True:
            self.handle(*item)
            if time.monotonic() >= end:
                break
            try:
                item = self.feed.get_nowait()
            except queue.Empty:
                break
        self.stats["rounds"] += 1
        self._emit()

    def handle(self, key: str, payload: bytes | None, recv_wall_ns: int) -> None:
        """Route one received sample; never raises for bad input."""
        with self.lock:
            if recv_wall_ns > self._position_ns:
                self._position_ns = recv_wall_ns
            try:
                self._handle(key, payload, recv_wall_ns)
            except Exception:  # noqa: BLE001 - a stage bug must not stop the fleet
                self.stats["processing_errors"] += 1
                log.exception("processing %s failed; message skipped", key)

    def _handle(self, key: str, payload: bytes | None, recv_wall_ns: int) -> None:
        if self.shard is not None and self.shard.handle(key, payload, recv_wall_ns):
            return
        token = keys.parse_alive(self.prefix, key)
        if token is not None:
            self._on_token(keys.actuator_id(*token), payload is not None, recv_wall_ns)
            return
        parsed = keys.parse_key(self.prefix, key) if payload is not None else None
        if parsed is None:
            self.stats["ignored_keys"] += 1
            return
        site, actuator, kind = parsed
        aid = keys.actuator_id(site, actuator)
        if kind == "iv":
            self.stats["iv_messages"] += 1
            if self.shard is None or self.shard.accept_iv(aid, key, payload, recv_wall_ns):
                self.on_iv(site, actuator, payload, recv_wall_ns)
        elif kind == "meta":
            self.stats["meta_messages"] += 1
            self._on_meta(site, actuator, payload, recv_wall_ns)
        else:
            self.stats["cmd_messages"] += 1  # another monitor's commands: not ours to process

    def on_iv(self, site: str, actuator: str, payload: bytes, recv_wall_ns: int) -> None:
        """One IV frame of an actuator this process monitors."""
        aid = keys.actuator_id(site, actuator)
        self.last_rx_wall_ns[aid] = self.last_iv_wall_ns[aid] = recv_wall_ns
        new = aid not in self.fleet.actuators
        outputs = self.fleet.on_iv(site, actuator, payload)
        if new:
            self._watch(aid, recv_wall_ns)
        back = self.offline.frame(aid, recv_wall_ns)
        if back:
            self._on_output(_Silence(site, actuator, [], back))
        for out in outputs:
            self._on_output(out)

    def _on_meta(self, site: str, actuator: str, payload: bytes, recv_wall_ns: int) -> None:
        aid = keys.actuator_id(site, actuator)
        self.last_rx_wall_ns[aid] = recv_wall_ns
        meta = self._parse_meta(payload)
        if self.shard is not None and not self.shard.holds(aid):
            ok = self.fleet.set_meta(aid, meta)  # kept for when this actuator comes our way
            self.shard.learn(aid)
        else:
            ok = self.fleet.on_meta(site, actuator, meta)
            if aid not in self.offline.env:
                self._watch(aid, recv_wall_ns)
            if not ok:
                self.fleet.pipeline(site, actuator)  # the actuator shows up, with its bad meta counted
        if not ok:
            self.stats["bad_meta"] += 1
            self.bad_meta_by_actuator[aid] += 1

    def _on_token(self, aid: str, present: bool, recv_wall_ns: int) -> None:
        self.stats["driver_tokens" if present else "driver_tokens_lost"] += 1
        self.offline.token(aid, present, recv_wall_ns)
        if self.shard is not None:
            self.shard.learn(aid)

    def _watch(self, aid: str, now_wall_ns: int, state: dict | None = None) -> None:
        p = self.fleet.actuators.get(aid)
        if p is None:
            return
        self.offline.track(aid, now_wall_ns, p.ctx.rule_env(), state)
        # first checkpoints spread over the period, not all at once
        period = self.config.state.checkpoint_s
        self._saved_at.setdefault(aid, time.monotonic() - period * (zlib.crc32(aid.encode()) % 1000) / 1000)

    def _on_output(self, out) -> None:
        aid = out.actuator_id
        if out.record is not None:
            self.stats["windows"] += 1
            if aid in self._round_records:
                self.coalescer.coalesced += 1
            self._round_records[aid] = out.record
        if out.events:
            self._pending_events.setdefault(aid, []).extend(out.events)
            self.stats["events"] += len(out.events)
        for cmd in getattr(out, "commands", ()):
            self.stats["commands"] += 1
            self._publish(keys.cmd_key(self.prefix, out.site, out.actuator), cmd)
        if out.alerts:
            self._alerts_out.extend(out.alerts)
            self._urgent.add(aid)  # its rule states are checkpointed at the next quiet moment
        for listener in self.listeners:
            try:
                listener(out)
            except Exception:  # noqa: BLE001 - a dashboard bug must not stop the fleet
                self.stats["listener_errors"] += 1
                log.exception("output listener %r failed", listener)

    def _emit(self) -> None:
        """The round's alert transitions (committed, then published), then its records."""
        if self._alerts_out:
            events, self._alerts_out = self._alerts_out, []
            self._submit(events)
            for event in events:
                self.stats["alert_transitions"] += 1
                self._publish(keys.alerts_key(event.labels.get("site", "")),
                              {**event.to_dict(), "fingerprint": event.fingerprint}, urgent=True)
        if self._round_records:
            records, self._round_records = self._round_records, {}
            now = time.monotonic()
            for aid, record in records.items():
                if self.coalescer.offer(aid, record, now) is not None:
                    self._publish_state(aid, record)

    def _submit(self, events: list[AlertEvent]) -> None:
        many = getattr(self.alerts, "submit_many", None)
        try:
            if many is not None:
                many(events)  # one transaction for the round
            else:
                for event in events:
                    self.alerts.submit(event)
        except Exception:  # noqa: BLE001 - the alert service logs its own failures
            self.stats["alert_submit_errors"] += 1
            log.exception("alert service refused %d transitions", len(events))

    def _housekeeping(self, caught_up: bool) -> None:
        now = time.monotonic()
        for aid, record in self.coalescer.ready(now, caught_up):
            self._publish_state(aid, record)
        if now - self._last_watchdog >= WATCHDOG_S:
            self.watchdog(self._now_ns(caught_up))
        if self.shard is not None:
            self.shard.tick(now)
        if caught_up:
            self._checkpoint_some(now)

    def _now_ns(self, caught_up: bool) -> int:
        """The wall clock as far as this monitor has read its input: now when nothing is queued,
        else the receive time of the last message handled. A backlog is no driver's silence."""
        now = time.time_ns()
        return now if caught_up or not self._position_ns else min(now, self._position_ns)

    def connected(self) -> bool:
        """Whether this session reaches the zenoh network: a client needs its router, a peer that
        connects somewhere a router or peer; a router (drivers connect to it) always does."""
        z = self.config.zenoh
        if self.session is None or z.mode == "router" or (z.mode == "peer" and not z.connect):
            return True
        info = self.session.info
        return bool(list(info.routers_zid())) or (z.mode == "peer" and bool(list(info.peers_zid())))

    def _check_connection(self, now_wall_ns: int) -> None:
        up = self.connected()
        if up and self.connected_since_ns is None:
            self.connected_since_ns = now_wall_ns
            self.stats["reconnects"] += 1
            if self._disconnected_at is not None:
                self.stats["disconnected_ms"] += int((time.monotonic() - self._disconnected_at) * 1000)
                self._disconnected_at = None
            log.info("zenoh connection back")
        elif not up and self.connected_since_ns is not None:
            self.connected_since_ns = None
            self._disconnected_at = time.monotonic()
            self.stats["disconnects"] += 1
            log.warning("zenoh connection lost (no router); nothing is judged offline until it is back")

    def watchdog(self, now_wall_ns: int) -> None:
        """Wall-clock watchdog: ``actuator_offline`` (:mod:`~piezowatch.monitor.liveness`), and a
        stage with ``on_silence(now_ns, silent_since_ns)`` (compensation) learns that an actuator
        has gone quiet; their commands and alerts go out as usual. The only wall-clock inputs of
        the pipeline, and only live (forensics sees event-time gaps). Nothing is judged while
        this monitor is cut off from zenoh."""
        self._last_watchdog = time.monotonic()
        with self.lock:
            self._check_connection(now_wall_ns)
            since_up = self.connected_since_ns
            if since_up is None:
                return
            for aid, p in self.fleet.actuators.items():
                since = max(self.last_iv_wall_ns.get(aid, self.started_wall_ns or now_wall_ns), since_up)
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
            for event in self.offline.tick(now_wall_ns, since_up):
                self._on_output(_Silence(event.labels["site"], event.labels["actuator"], [], [event]))
            self._emit()

    def _publish_state(self, aid: str, record: dict) -> None:
        if aid in self.fleet.actuators:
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

    def _publish(self, key: str, message: dict[str, Any], urgent: bool = False) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            make = zenoh_io.urgent_publisher if urgent else zenoh_io.data_publisher
            pub = self._publishers[key] = make(self.session, key)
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
        index = self.store.load_index()
        if index is not None and index.get("version") == 1:   # the whole fleet in one file: migrate
            try:
                fleet = self._fleet_cls.restore(index, stage_names=self.stage_names, **args)
                log.info("restored %d actuators from %s", len(fleet.actuators), self.store.root / CHECKPOINT_FILE)
                return fleet
            except Exception as err:  # noqa: BLE001 - a bad checkpoint must not keep the monitor down
                self.store._aside(self.store.root / CHECKPOINT_FILE, err)
                index = None
        window_s = index["window_s"] if index else self.window_s
        fleet = self._fleet_cls(window_s=window_s, stage_names=self.stage_names, **args)
        if self.shard is None:  # a shard restores an actuator when it takes it on
            for aid in self.store.known():
                self.adopt(aid, fleet=fleet)
            if fleet.actuators:
                log.info("restored %d actuators from %s", len(fleet.actuators), self.store.dir)
        return fleet

    def adopt(self, aid: str, fleet=None, now_wall_ns: int | None = None) -> bool:
        """Take ``aid`` on from its checkpoint (False: none, or unreadable: it starts fresh)."""
        fleet = fleet or self.fleet
        body = self.store.load(aid)
        if body is None:
            return False
        try:
            p = fleet.adopt(body["pipeline"], body.get("meta"))
        except Exception as err:  # noqa: BLE001 - a checkpoint from another version: start this one fresh
            self.store._aside(self.store.path(aid), err)
            return False
        mon = body.get("monitor") or {}
        self.bad_meta_by_actuator[aid] = int(mon.get("bad_meta", 0))
        if fleet is self.fleet:
            self._watch(aid, now_wall_ns or time.time_ns(), mon.get("offline"))
        else:
            self.offline.states[aid] = dict((mon.get("offline") or {}).get("rules", {}))
        return p is not None

    def checkpoint_body(self, aid: str) -> dict[str, Any]:
        p = self.fleet.actuators[aid]
        return {"owner": self.shard.member_id if self.shard is not None else None,
                "pipeline": p.to_dict(), "meta": self.fleet.meta.get(aid),
                "monitor": {"offline": self.offline.state(aid), "bad_meta": self.bad_meta_by_actuator.get(aid, 0)}}

    def save_actuator(self, aid: str, handover: bool = False) -> None:
        """Write ``aid``'s checkpoint now (a shard also sends it to the other hosts' shards;
        ``handover``: the last one before another shard takes ``aid`` on)."""
        body = self.checkpoint_body(aid)
        if handover:
            body["handed_over"] = True
        data = self.store.save(aid, body)
        if self.shard is not None:
            self.shard.replicate(aid, data)
        self._saved_at[aid] = time.monotonic()
        self._urgent.discard(aid)
        self.stats["checkpoints"] += 1

    def _checkpoint_some(self, now: float) -> None:
        """Checkpoints that are due, one actuator at a time, while nothing is queued."""
        period = self.config.state.checkpoint_s
        due = [a for a in self._urgent if a in self.fleet.actuators]
        due += [a for a in self.fleet.actuators if a not in self._urgent and now - self._saved_at.get(a, now) >= period]
        end = now + CHECKPOINT_IDLE_S
        for aid in due:
            if not self.feed.empty() or time.monotonic() > end:
                return
            try:
                self.save_actuator(aid)
            except OSError as err:
                self.stats["checkpoint_errors"] += 1
                self._saved_at[aid] = now   # tried again a period later, not every round
                log.error("checkpoint of %s failed: %s", aid, err)

    def checkpoint(self) -> Path:
        """Write every actuator's checkpoint and the fleet index; returns the index file."""
        with self.lock:
            for aid in list(self.fleet.actuators):
                self.save_actuator(aid)
            index = self.store.root / INDEX_FILE
            if self.shard is None or not index.exists():   # shards share it: it says the same for all
                self.store.save_index({"window_s": self.fleet.window_s})
            return index

    # -- views --------------------------------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        """Monitor-wide counters and every actuator's pipeline counters."""
        with self.lock:
            out: dict[str, Any] = dict(self.stats)
            out.setdefault("bad_meta", 0)
            out["queued"] = self.feed.qsize() if self.feed else 0
            out["states_coalesced"] = self.coalescer.coalesced
            if self.recorder is not None:
                out["record"] = self.recorder.counters()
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
            if self.shard is not None:
                view["shard"] = self.shard.member_id
            return view

    def actuator_views(self) -> list[dict[str, Any]]:
        """Every actuator's view, by id."""
        with self.lock:
            return [self.actuator_view(aid) for aid in sorted(self.fleet.actuators)]

    def totals(self) -> dict[str, int]:
        c = self.counters()
        acts = c.pop("actuators")
        return {**{k: v for k, v in c.items() if isinstance(v, int)},
                "actuators": len(acts), "frames": sum(a["frames"] for a in acts.values()),
                "bad_frames": sum(a["bad_frames"] for a in acts.values())}
