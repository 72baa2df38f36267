"""Drivers for the live tests: simulated actuators publishing over real zenoh at real-time pace.

The frames are the simulator's (piezo1, 20 kS/s V+I, 0.1 s frames), 2 s of
them per actuator looped seamlessly (whole drive and mains periods), with each
actuator's seq and t0 written into the header. A broken wire is the same
voltage with no current. Frame boundaries lie on the wall clock's 0.1 s grid.
"""

from __future__ import annotations

import json
import queue
import socket
import struct
import threading
import time

from piezowatch.ingest import zenoh_io
from piezowatch.ingest.keys import alive_key, iv_key, meta_key
from piezowatch.models.sim.fleet import healthy_and_broken_frames

FS_HZ = 20_000.0
FRAME_N = 2000
FRAME_NS = 100_000_000
LOOP = 20
_TEMPLATES: dict[int, tuple[list[bytes], list[bytes]]] = {}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def template(k: int) -> tuple[list[bytes], list[bytes]]:
    """(healthy frames, broken-wire frames) of simulated actuator k, cached."""
    if k not in _TEMPLATES:
        _TEMPLATES[k] = healthy_and_broken_frames(k, LOOP, FS_HZ, FRAME_N, 1000 + k)
    return _TEMPLATES[k]


class Drivers:
    """``n`` actuators ``<site>/act-NN`` publishing in a thread until :meth:`stop`.

    ``broken``: actuator names whose wire is broken now (change it any time);
    ``paused``: names that send nothing now; ``tokens``: each driver declares its
    liveliness token (``<prefix>/<site>/<actuator>/alive``). ``sent[name]`` counts frames.
    """

    def __init__(self, endpoint: str, n: int, site: str = "plant", tokens: bool = False, mode: str = "client"):
        self.names = [f"act-{k:02d}" for k in range(n)]
        self.site = site
        self.session = zenoh_io.open_session(mode, [], [endpoint])
        self.pubs = {a: zenoh_io.data_publisher(self.session, iv_key("piezo", site, a)) for a in self.names}
        self.tokens = {a: self.session.liveliness().declare_token(alive_key("piezo", site, a))
                       for a in self.names} if tokens else {}
        self.broken: set[str] = set()
        self.paused: set[str] = set()
        self.sent = {a: 0 for a in self.names}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._announced = False
        for k in range(n):
            template(k)

    def announce(self) -> "Drivers":
        """Each actuator's meta (a monitor learns of the fleet from it)."""
        for a in self.names:
            self.session.put(meta_key("piezo", self.site, a), json.dumps({"actuator": a, "max_temp_c": 80}).encode())
        self._announced = True
        return self

    def start(self) -> "Drivers":
        if not self._announced:
            self.announce()
        self._thread.start()
        return self

    def drop_token(self, name: str) -> None:
        self.tokens.pop(name).undeclare()

    def restore_token(self, name: str) -> None:
        self.tokens[name] = self.session.liveliness().declare_token(alive_key("piezo", self.site, name))

    def _run(self) -> None:
        now = time.time_ns()
        start = now - now % FRAME_NS + FRAME_NS
        j, buf = 0, bytearray(len(template(0)[0][0]))
        seq = {a: 0 for a in self.names}
        while not self._stop.is_set():
            due = start + (j + 1) * FRAME_NS
            wait = (due - time.time_ns()) / 1e9
            if wait > 0 and self._stop.wait(wait):
                break
            for k, a in enumerate(self.names):
                if a in self.paused:
                    continue
                healthy, broken = template(k)
                buf[:] = (broken if a in self.broken else healthy)[j % LOOP]
                struct.pack_into("<Qq", buf, 8, seq[a], start + j * FRAME_NS)
                seq[a] += 1
                try:
                    self.pubs[a].put(bytes(buf))
                    self.sent[a] += 1
                except Exception:  # noqa: BLE001 - router gone: the frame is lost, as a driver's would be
                    pass
            j += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)
        self.session.close()


class Topics:
    """Every message on ``piezowatch/**`` (state, alerts), parsed, in arrival order."""

    def __init__(self, endpoint: str):
        self.session = zenoh_io.open_session("client", [], [endpoint])
        self.q: queue.Queue = queue.Queue()
        self.sub = self.session.declare_subscriber(
            "piezowatch/*/alerts", lambda s: self.q.put((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        self.alerts: list[dict] = []

    def pump(self) -> list[dict]:
        while True:
            try:
                _, msg = self.q.get_nowait()
            except queue.Empty:
                return self.alerts
            self.alerts.append(msg)

    def close(self) -> None:
        self.session.close()


def wait_for(predicate, timeout_s: float = 30.0, what: str = "condition", every_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
