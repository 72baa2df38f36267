"""actuator_offline and a zenoh router restart, over real zenoh sessions and a real router process."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from piezowatch.monitor.config import load_config
from piezowatch.monitor.liveness import OfflineWatch
from piezowatch.monitor.service import MemoryAlertSink, Monitor

from live_support import Drivers, Topics, free_port, wait_for

pytestmark = pytest.mark.zenoh
S = 1_000_000_000


def offline_events(monitor):
    return [(e.labels["actuator"], e.status) for e in monitor.alerts.history if e.rule == "actuator_offline"]


def make_monitor(tmp_path, mode, endpoint, offline_s):
    over = {"zenoh": {"mode": mode}, "state": {"dir": str(tmp_path / "state")}, "http": {"listen": ""},
            "rules": {"actuator_offline": {"params": {"offline_s": offline_s}}}}
    if mode == "client":
        cfg = load_config(None, connect=[endpoint], overrides={**over, "zenoh": {"mode": "client", "listen": []}})
    else:
        cfg = load_config(None, listen=[endpoint], overrides=over)
    return Monitor(cfg, alert_sink=MemoryAlertSink())


def test_offline_watch_semantics():
    """Silence past offline_s fires, a frame resolves; a token gone counts after the grace, and a
    token lost while the monitor itself was cut off counts for nothing."""
    w = OfflineWatch({"actuator_offline": {"params": {"offline_s": 5}}})
    w.track("s/a", 0, {"site": "s", "actuator": "a"})
    assert w.tick(4 * S, 0) == []
    fired = w.tick(6 * S, 0)
    assert [(e.status, e.value) for e in fired] == [("firing", 6.0)]
    assert [e.status for e in w.frame("s/a", 7 * S)] == ["resolved"]
    w.token("s/a", False, 8 * S)
    assert w.tick(int(8.5 * S), 0) == []          # within the grace (a reconnecting driver)
    assert [e.status for e in w.tick(10 * S, 0)] == ["firing"]
    w.token("s/a", True, 11 * S)
    assert [e.status for e in w.frame("s/a", 11 * S)] == ["resolved"]
    w.token("s/a", False, 12 * S)                 # the monitor's router went away at 12 s ...
    assert w.tick(13 * S, None) == []             # ... nothing judged while cut off
    assert w.tick(15 * S, connected_since_ns=14 * S) == []   # lost before the reconnection: no alert
    assert w.tick(17 * S, connected_since_ns=14 * S) == []   # frames stopped at 11 s, counted from 14 s
    assert [e.status for e in w.tick(20 * S, connected_since_ns=14 * S)] == ["firing"]


def test_a_backlog_is_no_silence(tmp_path):
    """A monitor 30 s behind its input judges silence as of the frames it has read, not the wall
    clock: nothing is offline while it catches up; once caught up, a silence is one."""
    monitor = make_monitor(tmp_path, "router", f"tcp/127.0.0.1:{free_port()}", offline_s=10)
    monitor.start()
    try:
        from live_support import template
        import struct
        behind = time.time_ns() - 30 * S
        with monitor.lock:                        # the worker's own watchdog waits meanwhile
            monitor.started_wall_ns = monitor.connected_since_ns = behind - S   # as if up for 31 s
            for j in range(20):                   # frames received 30 s ago, handled only now
                buf = bytearray(template(0)[0][j])
                struct.pack_into("<Qq", buf, 8, j, behind + j * 100_000_000)
                monitor.handle("piezo/plant/act-00/iv", bytes(buf), behind + (j + 1) * 100_000_000)
            monitor._last_watchdog = 0.0
            monitor._housekeeping(caught_up=False)     # still behind: its clock is the last frame's
            assert offline_events(monitor) == []
            monitor._last_watchdog = 0.0
            monitor._housekeeping(caught_up=True)      # caught up: 28 s without a frame
            assert offline_events(monitor) == [("act-00", "firing")]
    finally:
        monitor.stop()


def test_actuator_offline_raised_and_resolved(tmp_path):
    """A driver whose token goes raises actuator_offline at once (its frames still fresh); one that
    just stops sending raises it after offline_s; both resolve when the driver is back."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    monitor = make_monitor(tmp_path, "router", ep, offline_s=3)
    monitor.start()
    drivers = Drivers(ep, 2, tokens=True).start()
    topics = Topics(ep)
    try:
        wait_for(lambda: len(monitor.counters()["actuators"]) == 2 and monitor.stats["windows"] >= 4,
                 timeout_s=60, what="both actuators' first windows")
        drivers.paused.add("act-00")
        drivers.drop_token("act-00")            # the driver stopped: its session's token went
        t = time.monotonic()
        wait_for(lambda: ("act-00", "firing") in offline_events(monitor), timeout_s=10, what="offline by token")
        assert time.monotonic() - t < 3.0       # before the silence alone would have told
        drivers.paused.add("act-01")            # a driver with its token still up, sending nothing
        t = time.monotonic()
        wait_for(lambda: ("act-01", "firing") in offline_events(monitor), timeout_s=15, what="offline by silence")
        assert time.monotonic() - t > 2.5       # offline_s = 3
        drivers.restore_token("act-00")
        drivers.paused.clear()
        wait_for(lambda: offline_events(monitor).count(("act-00", "resolved")) == 1
                 and offline_events(monitor).count(("act-01", "resolved")) == 1, timeout_s=15, what="both back")
        assert offline_events(monitor) == [("act-00", "firing"), ("act-01", "firing"),
                                           ("act-00", "resolved"), ("act-01", "resolved")]
        # ... and the transitions went out on the alerts topic like any other
        got = wait_for(lambda: [(a["labels"]["actuator"], a["status"]) for a in topics.pump()
                                if a["rule"] == "actuator_offline"] if len(topics.pump()) >= 4 else None,
                       timeout_s=10, what="the alerts topic")
        assert sorted(got) == sorted(offline_events(monitor))
    finally:
        topics.close()
        drivers.stop()
        monitor.stop()


ROUTER = """
import sys, time
from piezowatch.ingest.zenoh_io import open_session
s = open_session("router", [sys.argv[1]], [])
print("up", flush=True)
time.sleep(3600)
"""


def start_router(endpoint):
    p = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


def test_router_restart_costs_no_false_alert_and_the_gap_is_counted(tmp_path):
    """Monitor and drivers are clients of a zenoh router that is killed and started again 3 s later:
    every driver token and every frame vanish meanwhile, yet nothing is raised (offline_s is 2 s);
    the monitor counts its disconnection and each stream its missing frames."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(ep)
    monitor = make_monitor(tmp_path, "client", ep, offline_s=2)
    drivers = None
    try:
        monitor.start()
        drivers = Drivers(ep, 2, tokens=True).start()
        wait_for(lambda: monitor.stats["windows"] >= 6, timeout_s=60, what="windows before the restart")
        router.kill()
        router.wait()
        wait_for(lambda: monitor.stats["disconnects"] == 1, timeout_s=5, what="the disconnection noticed")
        time.sleep(3.0)
        router = start_router(ep)
        wait_for(lambda: monitor.stats["reconnects"] >= 1, timeout_s=30, what="the reconnection")
        before = monitor.stats["windows"]
        wait_for(lambda: monitor.stats["windows"] >= before + 12, timeout_s=30, what="windows after it")
        time.sleep(1.5)
        c = monitor.counters()
        assert [e for e in monitor.alerts.history] == []           # no actuator_offline, nothing else
        assert c["disconnects"] == 1 and c["disconnected_ms"] >= 2500
        for a in c["actuators"].values():
            assert a["stream"]["missing_frames"] >= 25               # ~3 s of frames at 10 a second
        assert c.get("processing_errors", 0) == 0
    finally:
        if drivers is not None:
            drivers.stop()
        monitor.stop()
        router.kill()
        router.wait()
