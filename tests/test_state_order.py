"""What goes out on the state and alerts topics, and in which order, over real zenoh.

- An alert transition goes out before any record of its actuator from the window that
  raised it or a later one: alerts are never held behind state (one subscriber on both
  topics sees them in this order).
- The state topic is rate-limited by coalescing: a backlog (here 10 s of frames sent at
  once) is published at no more than ``zenoh.state_max_hz`` per actuator (plus the two-deep
  burst), each record newer than the one before, every record not sent replaced by a newer
  one, and the newest window's record goes out (that it goes out as soon as the monitor has
  caught up, not a token later, is monitor/state_topic.py's doctest).

How fast is measured by bench/live.py, not asserted here.
"""

from __future__ import annotations

import json
import queue
import struct
import time

import pytest

from piezowatch.ingest import zenoh_io
from piezowatch.ingest.keys import iv_key
from piezowatch.monitor.config import load_config
from piezowatch.monitor.service import MemoryAlertSink, Monitor

from live_support import FRAME_NS, LOOP, Drivers, free_port, template, wait_for

pytestmark = pytest.mark.zenoh


class Watcher:
    """Every message on ``piezowatch/**``, in arrival order, through one subscriber."""

    def __init__(self, endpoint: str):
        self.session = zenoh_io.open_session("client", [], [endpoint])
        self.q: queue.Queue = queue.Queue()
        self.sub = self.session.declare_subscriber(
            "piezowatch/**", lambda s: self.q.put((str(s.key_expr), json.loads(s.payload.to_bytes()), time.monotonic())))
        self.got: list[tuple[str, dict, float]] = []

    def pump(self) -> list[tuple[str, dict, float]]:
        while True:
            try:
                self.got.append(self.q.get_nowait())
            except queue.Empty:
                return self.got

    def states(self, actuator: str) -> list[tuple[int, dict, float]]:
        return [(k, m, t) for k, (key, m, t) in enumerate(self.pump()) if key == f"piezowatch/plant/{actuator}/state"]

    def close(self) -> None:
        self.session.close()


def monitor_on(tmp_path, endpoint: str) -> Monitor:
    cfg = load_config(None, listen=[endpoint], overrides={"state": {"dir": str(tmp_path / "state")},
                                                          "http": {"listen": ""}})
    return Monitor(cfg, alert_sink=MemoryAlertSink())


def test_alert_transitions_go_out_before_the_records_of_their_window(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    monitor = monitor_on(tmp_path, ep)
    monitor.start()
    watcher = Watcher(ep)
    drivers = Drivers(ep, 4)
    try:
        time.sleep(0.3)       # the watcher's subscription reaches the monitor
        drivers.start()
        wait_for(lambda: len(watcher.states("act-01")) >= 12, timeout_s=60, what="6 s of act-01's records")
        drivers.broken.add("act-01")

        def transitions(status):
            out = [(k, m) for k, (key, m, _) in enumerate(watcher.pump())
                   if key == "piezowatch/plant/alerts" and m["rule"] == "broken_wire"]
            return out if any(m["status"] == status for _, m in out) else None
        wait_for(lambda: transitions("firing"), timeout_s=30, what="broken_wire firing on the alerts topic")
        drivers.broken.discard("act-01")        # the wire repaired
        alerts = wait_for(lambda: transitions("resolved"), timeout_s=30, what="broken_wire resolved")
        time.sleep(1.5)       # the records of the windows that raised them, and later ones
        states = watcher.states("act-01")
        checked = 0
        for k_alert, a in alerts:
            assert a["labels"]["actuator"] == "act-01"
            later = [k for k, m, _ in states if m["record"]["t_ns"] >= a["t_ns"]]
            assert later, f"no record of act-01 at or after the {a['status']} transition"
            assert k_alert < later[0], f"{a['status']} at {a['t_ns']} came after a record of its window"
            checked += 1
        assert checked >= 2 and {a["status"] for _, a in alerts} >= {"firing", "resolved"}
        t = [m["record"]["t_ns"] for _, m, _ in states]
        assert t == sorted(set(t))               # each record newer than the one before
    finally:
        drivers.stop()
        watcher.close()
        monitor.stop()


def test_a_backlog_is_coalesced_and_its_newest_record_goes_out(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    monitor = monitor_on(tmp_path, ep)
    max_hz = monitor.config.zenoh.state_max_hz
    monitor.start()
    watcher = Watcher(ep)
    session = zenoh_io.open_session("client", [], [ep])
    try:
        pub = zenoh_io.data_publisher(session, iv_key("piezo", "plant", "act-00"))
        time.sleep(0.3)
        healthy, _ = template(0)
        now = time.time_ns()
        t0 = now - now % 1_000_000_000 - 20_000_000_000    # on the window grid; 10 s of a buffer, sent at once
        buf = bytearray(len(healthy[0]))
        for j in range(101):
            buf[:] = healthy[j % LOOP]
            struct.pack_into("<Qq", buf, 8, j, t0 + j * FRAME_NS)
            pub.put(bytes(buf))
        newest = t0 + 9_750_000_000                           # mid of the last window closed, [9.5 s, 10 s)
        states = wait_for(lambda: (lambda s: s if s and s[-1][1]["record"]["t_ns"] == newest else None)(
            watcher.states("act-00")), timeout_s=60, what="the newest window's record")
        time.sleep(1.0)
        states = watcher.states("act-00")
        assert states[-1][1]["record"]["t_ns"] == newest      # nothing after the newest
        t = [m["record"]["t_ns"] for _, m, _ in states]
        assert t == sorted(set(t))
        windows = monitor.stats["windows"]
        assert windows == 20 and len(states) < windows
        span_s = states[-1][2] - states[0][2]
        assert len(states) <= 2 + max_hz * span_s + 1          # the bucket: burst 2, max_hz a second
        assert monitor.coalescer.coalesced == windows - len(states)   # each record not sent was replaced
    finally:
        session.close()
        watcher.close()
        monitor.stop()
