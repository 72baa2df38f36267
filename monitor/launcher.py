"""``piezowatch run --workers N``: N monitor processes on this host sharing the fleet as shards.

The launcher process is this host's zenoh router as configured (drivers connect
to it as to a single monitor), and runs what the host needs once: the HTTP API
for the whole fleet (:class:`~piezowatch.monitor.fleet_view.ClusterView`) and the
delivery of the alerts every shard records in the state folder's database. Each worker is a
:class:`~piezowatch.monitor.service.Monitor` with a
:class:`~piezowatch.monitor.shards.Shard`, a zenoh client of the launcher
(``[zenoh] mode = "client"`` on the plant's router: of that one), member id
``<node>.<k>``: a worker that dies is started again with the same id after a
back-off and takes its own share back. On SIGTERM the workers drain
(hand over, checkpoint) and the launcher flushes the outbox, then exits 0.

Several hosts: the same ``[cluster] name``, each launcher connected to the
others' routers (or all to the plant's), ``[cluster] node`` distinct; the
workers of every host deal the fleet among themselves.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from piezowatch.ingest import zenoh_io
from piezowatch.monitor import membership
from piezowatch.monitor.config import Config, load_config

log = logging.getLogger("piezowatch.monitor")

BACKOFF_S = (1.0, 2.0, 5.0, 10.0, 30.0)   # restart delays of a worker that died, by how often it did
STABLE_S = 60.0                            # a worker up this long starts again from the first delay
STOP_MARGIN_S = 20.0                       # past drain_s, for the queue and the checkpoints


def worker_endpoints(config: Config) -> tuple[str, list[str]]:
    """How the workers connect: as clients (peers connected to one router do not see each
    other's tokens), to the launcher's own listen endpoint, or to the plant's router.

    >>> from piezowatch.monitor.config import load_config
    >>> worker_endpoints(load_config(None, listen=["tcp/0.0.0.0:7447"]))
    ('client', ['tcp/127.0.0.1:7447'])
    """
    z = config.zenoh
    if z.mode == "client" or not z.listen:
        return "client", list(z.connect)
    ep = z.listen[0].replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")
    return "client", [ep]


class Worker:
    """One worker process and its restarts."""

    def __init__(self, index: int, member_id: str, spec: dict[str, Any]):
        self.index, self.member_id, self.spec = index, member_id, spec
        self.proc: subprocess.Popen | None = None
        self.started = 0.0
        self.deaths = 0
        self.restart_at: float | None = 0.0

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.launcher", json.dumps(self.spec)])
        self.started = time.monotonic()
        self.restart_at = None
        log.info("worker %s started (pid %d)", self.member_id, self.proc.pid)

    def poll(self, now: float, stopping: bool) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            code = self.proc.returncode
            self.proc = None
            if stopping:
                return
            self.deaths = 1 if now - self.started > STABLE_S else self.deaths + 1
            delay = BACKOFF_S[min(self.deaths, len(BACKOFF_S)) - 1]
            self.restart_at = now + delay
            log.warning("worker %s exited with %s; starting it again in %.0f s", self.member_id, code, delay)
        if self.proc is None and self.restart_at is not None and now >= self.restart_at and not stopping:
            self.start()


class Launcher:
    """The launcher (see the module docstring)."""

    def __init__(self, config: Config, config_path: str | None, workers: int, log_level: str = "INFO"):
        self.config = config
        self.node = config.cluster.node or membership.default_node()
        self.keys = membership.Keys(config.cluster.name)
        mode, connect = worker_endpoints(config)
        over = {"zenoh": {"mode": mode, "listen": [], "connect": connect}, "http": {"listen": ""},
                "cluster": {"enabled": True, "workers": 1}}
        self.workers = [Worker(k, f"{self.node}.{k}", {"config": config_path, "overrides": over,
                                                        "member": f"{self.node}.{k}", "log_level": log_level})
                        for k in range(workers)]
        self.session = None
        self.alerts = None
        self.http = None
        self.view = None
        self._subs: list[Any] = []
        self.stop_event = threading.Event()

    def start(self) -> None:
        from piezowatch.monitor.service import default_alert_sink

        z = self.config.zenoh
        os.makedirs(self.config.state.dir, exist_ok=True)
        self.session = zenoh_io.open_session(**z.session_kwargs(), lease_s=self.config.cluster.lease_s)
        self.alerts = default_alert_sink(self.config)
        self.alerts.start(exclusive=False)
        self._subs.append(self.session.declare_subscriber("piezowatch/*/alerts", lambda _s: self.alerts.wake()))
        if self.config.http.listen:
            from piezowatch.monitor.fleet_view import ClusterView
            from piezowatch.monitor.http_api import HttpServer
            self.view = ClusterView(self.session, self.keys, self.alerts, self.config)
            self.http = HttpServer(self.view, self.config.http.listen)   # its dashboard feed joins view.listeners
            self.view.watch()
            self.http.start()
        for w in self.workers:
            w.start()
        log.info("piezowatch launcher started: zenoh %s listen=%s, %d workers %s.0-%d, http=%s", z.mode,
                 list(z.listen), len(self.workers), self.node, len(self.workers) - 1,
                 self.http.url if self.http else "off")

    def run(self) -> int:
        """Keep the workers running until ``stop_event``; then drain them; returns the exit status."""
        while not self.stop_event.wait(0.2):
            now = time.monotonic()
            for w in self.workers:
                w.poll(now, stopping=False)
            if not self.alerts.delivering:
                self.alerts.start(exclusive=False)   # the launcher that delivered is gone: this one does
        return self.shutdown()

    def shutdown(self) -> int:
        # the drain, then the frames still queued and every checkpoint: a worker far behind
        # has up to its queue (zenoh.queue_frames) to process first
        deadline = time.monotonic() + self.config.state.drain_s + STOP_MARGIN_S
        for w in self.workers:
            if w.proc is not None:
                w.proc.send_signal(signal.SIGTERM)
        status = 0
        for w in self.workers:
            if w.proc is None:
                continue
            try:
                code = w.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("worker %s did not stop in time; killed", w.member_id)
                w.proc.kill()
                code = w.proc.wait()
            status = status or (0 if code == 0 else 1)
        if self.http is not None:
            self.http.stop()
            self.view.close()
        if self.alerts.delivering and not self.alerts.drain(timeout_s=max(0.0, deadline - time.monotonic())):
            log.warning("outbox not empty at shutdown; the rest is delivered at the next start")
        self.alerts.close()
        for s in self._subs:
            s.undeclare()
        self.session.close()
        log.info("piezowatch launcher stopped")
        return status


def run_launcher(config: Config, config_path: str | None, workers: int, log_level: str) -> int:
    launcher = Launcher(config, config_path, workers, log_level)

    def on_signal(signum, _frame):
        log.info("signal %s: stopping the workers", signal.Signals(signum).name)
        launcher.stop_event.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    launcher.start()
    return launcher.run()


# -- a worker process -------------------------------------------------------------------------------

def _die_with_parent() -> None:
    """Linux: SIGTERM when the launcher dies (a shard without its router has nothing to do)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def worker_main(spec: dict[str, Any]) -> int:
    from piezowatch.monitor.service import Monitor
    from piezowatch.monitor.shards import Shard

    _die_with_parent()
    logging.basicConfig(level=spec["log_level"].upper(),
                        format=f"%(asctime)s %(levelname)s %(name)s [{spec['member']}]: %(message)s")
    config = load_config(spec["config"], overrides=spec["overrides"])
    c = config.cluster
    monitor = Monitor(config, shard=Shard(c.name, spec["member"], c.handoff_s, c.lease_s), deliver=False)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    monitor.start()
    while not stop.wait(0.5):
        pass
    monitor.stop()
    return 0


if __name__ == "__main__":
    sys.exit(worker_main(json.loads(sys.argv[1])))
