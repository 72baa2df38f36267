"""The live monitor over real zenoh sessions on loopback (docs/contract.md: Key expressions, Configuration)."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from piezowatch.ingest import zenoh_io
from piezowatch.ingest.frame import encode, make_frame
from piezowatch.monitor.config import load_config
from piezowatch.monitor.checkpoints import CheckpointStore
from piezowatch.monitor.service import CHECKPOINT_FILE, MemoryAlertSink, Monitor
from piezowatch.rules.alert import AlertEvent

pytestmark = pytest.mark.zenoh

FS_HZ = 10_000.0
N = 1000                      # 0.1 s frames
T0_NS = 1_700_000_000_000_000_000  # on the 0.5 s window grid
C_F = 1.0e-6                  # capacitor: i = C dv/dt


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frame_bytes(seq: int, n: int = N, t0_ns: int = T0_NS) -> bytes:
    """A 100 V, 50 Hz sine on a 1 µF capacitor: Ipp = 2·C·ω·V = 62.8 mA."""
    t = (seq * n + np.arange(n)) / FS_HZ
    v = 100.0 * np.sin(2 * np.pi * 50.0 * t)
    i = C_F * 100.0 * 2 * np.pi * 50.0 * np.cos(2 * np.pi * 50.0 * t)
    return encode(make_frame(seq, t0_ns + int(round(seq * n * 1e9 / FS_HZ)), FS_HZ, voltage=v, current=i))


def wait_for(predicate, timeout_s: float = 30.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def make_monitor(tmp_path, port, stage_names=None, real_alerts=False, **zenoh_over) -> Monitor:
    cfg = load_config(None, listen=[f"tcp/127.0.0.1:{port}"], overrides={
        "zenoh": zenoh_over, "state": {"dir": str(tmp_path / "state")}, "http": {"listen": ""},
        "actuators": {"s1/a1": {"max_temp_c": 70.0, "capacitance_f": C_F}}})
    return Monitor(cfg, alert_sink=None if real_alerts else MemoryAlertSink(), stage_names=stage_names)


@pytest.fixture
def port():
    return free_port()


def client_session(port):
    return zenoh_io.open_session("peer", listen=[], connect=[f"tcp/127.0.0.1:{port}"])


def test_good_and_bad_input_counted_state_published(tmp_path, port):
    monitor = make_monitor(tmp_path, port)
    monitor.start()
    states: queue.Queue = queue.Queue()
    pub_session = client_session(port)
    try:
        watcher = pub_session.declare_subscriber("piezowatch/**",
                                                 lambda s: states.put((str(s.key_expr), s.payload.to_bytes())))
        iv = zenoh_io.data_publisher(pub_session, "piezo/s1/a1/iv")
        meta = zenoh_io.data_publisher(pub_session, "piezo/s1/a1/meta")
        wait_for(lambda: monitor.session.info.peers_zid(), what="the publisher to connect")
        time.sleep(0.3)  # let the subscriber declarations propagate both ways
        meta.put(json.dumps({"actuator": "a1", "curie_c": 320, "max_temp_c": 80}).encode())
        meta.put(b"{not json")
        meta.put(b"[1, 2]")                       # JSON, but not an object
        meta.put(b'{"actuator": "a1", "max_temp_c": "hot"}')
        good = frame_bytes(0)
        iv.put(good[:-4])                          # cut short
        iv.put(b"XXXX" + good[4:])                 # bad magic
        nan = bytearray(good)
        nan[40:44] = np.float32(np.nan).tobytes()  # one NaN voltage sample
        iv.put(bytes(nan))
        for seq in range(21):                      # 2.1 s of good data
            iv.put(frame_bytes(seq))
        iv.put(frame_bytes(5))                     # a duplicate: counted by the stream checks
        pub_session.put("piezo/s1/a1/status", b"not ours")  # unknown kind: ignored, counted
        c = wait_for(lambda: (lambda c: c if c["actuators"].get("s1/a1", {}).get("frames", 0) >= 21
                              and c.get("iv_messages", 0) >= 25 else None)(monitor.counters()), what="all frames")
        a = c["actuators"]["s1/a1"]
        assert a["frames"] == 21
        assert a["bad_by_reason"] == {"length": 1, "magic": 1, "non_finite": 1}
        assert a["bad_frames"] == 3
        assert a["samples"] == 21 * N
        assert a["stream"]["duplicates"] == 1
        assert c["bad_meta"] == 3 and a["bad_meta"] == 3
        assert c["ignored_keys"] == 1
        assert c.get("processing_errors", 0) == 0
        with monitor.lock:
            d = monitor.fleet.actuators["s1/a1"].descriptor
        assert (d.max_temp_c, d.curie_c, d.capacitance_f) == (80.0, 320.0, C_F)  # meta over config

        # the state topic: 2.1 s of data close 4 windows of 0.5 s; the newest one arrives
        def newest_state():
            # states are rate-limited (2 Hz per actuator): the newest may come 0.5 s after the data
            last, deadline = None, time.monotonic() + 30
            while time.monotonic() < deadline:
                try:
                    key, body = states.get(timeout=0.5)
                except queue.Empty:
                    continue
                if key == "piezowatch/s1/a1/state":
                    last = json.loads(body)
                    if last["record"]["t_ns"] == T0_NS + 1_750_000_000:
                        return last
            return last
        state = newest_state()
        assert state is not None, "no state message received"
        assert state["site"] == "s1" and state["actuator"] == "a1"
        assert state["record"]["t_ns"] == T0_NS + 1_750_000_000  # mid of [1.5 s, 2.0 s)
        assert state["record"]["n_samples"] == 5000
        assert state["counters"]["bad_by_reason"] == {"length": 1, "magic": 1, "non_finite": 1}
        assert state["descriptor"]["max_temp_c"] == 80.0
        watcher.undeclare()
    finally:
        pub_session.close()
        monitor.stop()


def test_nothing_is_lost_under_backpressure(tmp_path, port):
    """5,000 frames as fast as BLOCK lets them through a 32-deep queue: every one is counted."""
    monitor = make_monitor(tmp_path, port, stage_names=[], queue_frames=32)
    monitor.start()
    pub_session = client_session(port)
    try:
        iv = zenoh_io.data_publisher(pub_session, "piezo/s1/fast/iv")
        wait_for(lambda: monitor.session.info.peers_zid(), what="the publisher to connect")
        time.sleep(0.3)
        total = 5000
        for seq in range(total):
            iv.put(frame_bytes(seq, n=50))
        c = wait_for(lambda: (lambda c: c if c["actuators"].get("s1/fast", {}).get("frames", 0) >= total
                              else None)(monitor.counters()), timeout_s=120, what=f"{total} frames")
        a = c["actuators"]["s1/fast"]
        assert a["frames"] == total and a["bad_frames"] == 0
        assert a["samples"] == total * 50
        assert a["stream"]["missing_frames"] == 0
    finally:
        pub_session.close()
        monitor.stop()


class CmdStage:
    """A stage that asks the driver for a new amplitude every window (as compensation does)."""

    name = "test_cmd"
    requires: tuple = ()
    provides = None

    def __init__(self, ctx):
        self.seq = 0

    def process(self, window, inputs, ctx):
        self.seq += 1
        ctx.commands.append({"type": "amplitude_scale", "scale": 0.962, "seq": self.seq,
                             "t_ns": inputs.record["t_ns"], "reason": "test"})

    def on_silence(self, now_ns, silent_since_ns):
        """As compensation does: fall back once when no frame came for 3 s of wall clock."""
        if now_ns - silent_since_ns <= 3_000_000_000 or self.seq < 0:
            return [], []
        self.seq = -1
        alert = AlertEvent("compensation_fallback", "warning", "firing", now_ns, now_ns,
                           labels={"alertname": "compensation_fallback", "site": "s1", "actuator": "a1"})
        return [{"type": "amplitude_scale", "scale": 1.0, "seq": 99, "t_ns": now_ns, "reason": "fallback:no_data"}], [alert]

    def to_dict(self):
        return {"seq": self.seq}

    def load(self, state):
        self.seq = state["seq"]


def test_commands_reach_the_driver_and_do_not_loop_back(tmp_path, port, monkeypatch):
    from piezowatch.monitor import pipeline
    monkeypatch.setitem(pipeline.STAGE_REGISTRY, "test_cmd", f"{__name__}:CmdStage")
    # a 2-deep queue: were the monitor's own commands delivered back to it, the worker would block on itself
    monitor = make_monitor(tmp_path, port, stage_names=["test_cmd"], queue_frames=2)
    monitor.start()
    sess = client_session(port)
    try:
        got: queue.Queue = queue.Queue()
        sess.declare_subscriber("piezo/s1/a1/cmd", lambda s: got.put(json.loads(s.payload.to_bytes())))
        iv = zenoh_io.data_publisher(sess, "piezo/s1/a1/iv")
        wait_for(lambda: monitor.session.info.peers_zid(), what="the driver to connect")
        time.sleep(0.3)
        for seq in range(21):
            iv.put(frame_bytes(seq))
        cmds = [got.get(timeout=30) for _ in range(4)]
        assert [c["seq"] for c in cmds] == [1, 2, 3, 4]
        assert [c["t_ns"] - T0_NS for c in cmds] == [250_000_000, 750_000_000, 1_250_000_000, 1_750_000_000]
        assert cmds[0]["scale"] == 0.962
        c = monitor.counters()
        assert c["commands"] == 4 and c.get("cmd_messages", 0) == 0

        # the wall-clock watchdog: 2 s of silence is nothing, 4 s makes the stage fall back once
        last_rx = monitor.last_iv_wall_ns["s1/a1"]
        monitor.watchdog(last_rx + 2_000_000_000)
        monitor.watchdog(last_rx + 4_000_000_000)
        monitor.watchdog(last_rx + 5_000_000_000)
        fallback = got.get(timeout=30)
        assert (fallback["seq"], fallback["scale"], fallback["reason"]) == (99, 1.0, "fallback:no_data")
        assert [e.rule for e in monitor.alerts.history] == ["compensation_fallback"]
        assert monitor.counters()["commands"] == 5
    finally:
        sess.close()
        monitor.stop()


def test_checkpoint_on_stop_and_resume(tmp_path, port):
    monitor = make_monitor(tmp_path, port, stage_names=[])
    monitor.start()
    for seq in range(7):
        monitor.handle("piezo/s1/a1/iv", frame_bytes(seq), time.time_ns())
    monitor.stop()
    saved = CheckpointStore(tmp_path / "state").load("s1/a1")
    assert saved["pipeline"]["frames"] == 7
    assert json.loads((tmp_path / "state" / CHECKPOINT_FILE).read_text())["window_s"] == 0.5
    assert not list((tmp_path / "state").rglob("*.tmp"))

    again = make_monitor(tmp_path, free_port(), stage_names=[])
    again.start()
    try:
        assert again.counters()["actuators"]["s1/a1"]["frames"] == 7
        for seq in range(7, 12):   # the driver goes on where it was: no restart, no gap
            again.handle("piezo/s1/a1/iv", frame_bytes(seq), time.time_ns())
        a = again.counters()["actuators"]["s1/a1"]
        assert a["frames"] == 12 and a["samples"] == 12 * N
        assert a["stream"]["missing_frames"] == 0
        assert a["stream"].get("restarts", 0) == 0
    finally:
        again.stop()


def test_unreadable_checkpoint_is_moved_aside(tmp_path, port):
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / CHECKPOINT_FILE).write_text("{truncated")
    monitor = make_monitor(tmp_path, port, stage_names=[])
    monitor.start()
    try:
        assert monitor.counters()["actuators"] == {}
        assert len(list((tmp_path / "state").glob(CHECKPOINT_FILE + ".unreadable-*"))) == 1
    finally:
        monitor.stop()


def run_cli(*args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "run", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_run_with_bad_config_exits_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1"]\n')
    proc = run_cli("--config", str(bad), cwd=tmp_path)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 78   # EX_CONFIG (docs/contract.md, Exit statuses)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"{bad}: zenoh.listen[0]: 'tcp/127.0.0.1' is not an endpoint" in lines[0]
    assert not (tmp_path / "piezowatch-state").exists()  # nothing started half-configured


def test_run_defaults_router_on_listen_stops_on_sigterm(tmp_path):
    port = free_port()
    # defaults but the HTTP port, which other tests and the demo may hold
    (tmp_path / "c.toml").write_text(f'[http]\nlisten = "127.0.0.1:{free_port()}"\n')
    proc = run_cli("--config", "c.toml", "--listen", f"tcp/127.0.0.1:{port}", cwd=tmp_path)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True).start()
    try:
        started = wait_for(lambda: next((x for x in iter_queue(lines) if "monitor started" in x), None),
                           timeout_s=60, what="the start line")
        assert f"zenoh router listen=['tcp/127.0.0.1:{port}']" in started
        sess = client_session(port)
        got: queue.Queue = queue.Queue()
        sess.declare_subscriber("piezowatch/s9/a9/state", lambda s: got.put(json.loads(s.payload.to_bytes())))
        iv = zenoh_io.data_publisher(sess, "piezo/s9/a9/iv")
        time.sleep(0.5)
        for seq in range(6):
            iv.put(frame_bytes(seq))
        state = got.get(timeout=30)
        assert state["actuator"] == "a9" and state["record"]["n_samples"] == 5000
        sess.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        saved = CheckpointStore(tmp_path / "piezowatch-state").load("s9/a9")
        assert saved["pipeline"]["frames"] == 6
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def iter_queue(q: queue.Queue):
    while True:
        try:
            yield q.get_nowait()
        except queue.Empty:
            return


def test_busy_port_or_state_dir_refuses_to_start(tmp_path, port):
    first = make_monitor(tmp_path / "one", port, stage_names=[], real_alerts=True)
    first.start()
    try:
        first.handle("piezo/s1/a1/iv", frame_bytes(0), time.time_ns())
        same_port = make_monitor(tmp_path / "two", port, stage_names=[])
        with pytest.raises(ValueError, match=f"tcp/127.0.0.1:{port}"):
            same_port.start()
        assert same_port.session is None
        same_dir = make_monitor(tmp_path / "one", free_port(), stage_names=[], real_alerts=True)
        with pytest.raises(RuntimeError, match="another process delivers alerts"):
            same_dir.start()
        assert same_dir.session is None
    finally:
        first.stop()
    # the refused monitor wrote nothing over the running one's checkpoint
    assert CheckpointStore(tmp_path / "one" / "state").load("s1/a1")["pipeline"]["frames"] == 1


def test_live_equals_offline_on_a_simulated_faulty_fleet(tmp_path, port):
    """docs/contract.md: Event time: the live monitor, fed over zenoh, gives the same records and the
    same alerts (rule, status, starts_at_ns) as the pipeline run offline on the same frames."""
    from piezowatch.ingest.keys import iv_key, meta_key
    from piezowatch.models.sim.fleet import Fleet as SimFleet
    from piezowatch.monitor.pipeline import Fleet

    sim = SimFleet(2, seed=3, duration_s=8.0, faults=["broken_wire@3"])
    messages = [(meta_key("piezo", m.site, m.actuator), json.dumps(sim.meta(m)).encode()) for m in sim.members]
    for _ in range(int(round(8.0 / sim.frame_s()))):
        for m in sim.members:
            messages.append((iv_key("piezo", m.site, m.actuator), encode(m.sim.next_frame())))

    offline = Fleet()
    offline_alerts = []
    for key, payload in messages:
        _, site, actuator, kind = key.split("/")
        if kind == "meta":
            offline.on_meta(site, actuator, json.loads(payload))
        else:
            offline_alerts += [a for o in offline.on_iv(site, actuator, payload) for a in o.alerts]

    monitor = make_monitor(tmp_path, port)
    monitor.start()
    sess = client_session(port)
    try:
        alerts_topic: queue.Queue = queue.Queue()
        sess.declare_subscriber("piezowatch/sim/alerts", lambda s: alerts_topic.put(json.loads(s.payload.to_bytes())))
        pubs = {}
        wait_for(lambda: monitor.session.info.peers_zid(), what="the driver to connect")
        time.sleep(0.3)
        for key, payload in messages:
            pub = pubs.get(key) or pubs.setdefault(key, zenoh_io.data_publisher(sess, key))
            pub.put(payload)
        n_iv = sum(1 for k, _ in messages if k.endswith("/iv"))
        wait_for(lambda: monitor.counters().get("iv_messages", 0) >= n_iv and monitor.counters()["queued"] == 0,
                 what="all frames processed")
        live = monitor.latest_records()
        assert set(live) == set(offline.actuators) == {"sim/act-000", "sim/act-001"}
        for aid, p in offline.actuators.items():   # identical estimates, key by key
            assert json.dumps(live[aid], sort_keys=True) == json.dumps(p.latest, sort_keys=True), aid
        assert live["sim/act-001"]["ipp_a"] > 0.1 and live["sim/act-000"]["ipp_a"] < 0.01  # the wire is broken
        key = lambda a: (a.rule, a.status, a.starts_at_ns, a.labels["actuator"])
        assert [key(a) for a in monitor.alerts.history] == [key(a) for a in offline_alerts]
        firing = {(a.rule, a.labels["actuator"]) for a in offline_alerts if a.status == "firing"}
        assert ("broken_wire", "act-000") in firing
        assert not any(actuator == "act-001" for _, actuator in firing)   # the healthy one raises nothing
        published = []
        while len(published) < len(offline_alerts):
            published.append(alerts_topic.get(timeout=30))
        assert [(a["rule"], a["status"], a["starts_at_ns"]) for a in published] == \
            [(a.rule, a.status, a.starts_at_ns) for a in offline_alerts]
    finally:
        sess.close()
        monitor.stop()


def test_restart_mid_stream_resumes_every_estimator(tmp_path):
    """Stop (checkpoint) half-way and start again on the same state dir: the records and the
    alerts are those of an uninterrupted run."""
    from piezowatch.ingest.keys import iv_key, meta_key
    from piezowatch.models.sim.fleet import Fleet as SimFleet
    from piezowatch.monitor.pipeline import Fleet

    sim = SimFleet(2, seed=5, duration_s=8.0, faults=["broken_wire@5.2"])
    messages = [(meta_key("piezo", m.site, m.actuator), json.dumps(sim.meta(m)).encode()) for m in sim.members]
    for _ in range(int(round(8.0 / sim.frame_s()))):
        for m in sim.members:
            messages.append((iv_key("piezo", m.site, m.actuator), encode(m.sim.next_frame())))
    whole = make_monitor(tmp_path / "whole", free_port())
    whole.start()
    for key, payload in messages:
        whole.handle(key, payload, 0)
    whole.stop()

    half = len(messages) // 2 + 1   # mid-window: the windower holds samples across the restart
    first = make_monitor(tmp_path / "split", free_port())
    first.start()
    for key, payload in messages[:half]:
        first.handle(key, payload, 0)
    first.stop()
    second = make_monitor(tmp_path / "split", free_port())
    second.start()
    for key, payload in messages[half:]:
        second.handle(key, payload, 0)
    second.stop()

    assert json.dumps(second.latest_records(), sort_keys=True) == json.dumps(whole.latest_records(), sort_keys=True)
    key = lambda a: (a.rule, a.status, a.starts_at_ns, a.labels["actuator"])
    split_alerts = [key(a) for a in first.alerts.history + second.alerts.history]
    assert split_alerts == [key(a) for a in whole.alerts.history]
    assert ("broken_wire", "firing") in {(r, s) for r, s, _, _ in split_alerts}
    assert second.counters()["actuators"]["sim/act-000"]["frames"] == whole.counters()["actuators"]["sim/act-000"]["frames"]


@pytest.mark.soak
def test_soak_live_fleet_for_two_minutes(tmp_path, port):
    """8 simulated actuators published in real time for 120 s through a real router: every frame
    counted, no processing error, a checkpoint at least every 30 s, and the state topic alive."""
    from piezowatch.models.sim.fleet import Fleet as SimFleet, LiveFleet

    monitor = make_monitor(tmp_path, port, real_alerts=True)
    monitor.start()
    try:
        live = LiveFleet(SimFleet(8, seed=11, duration_s=120.0, faults=["wear", "intermittent_wire"]),
                         connect=[f"tcp/127.0.0.1:{port}"], speed=1.0)
        live.run(120.0)
        assert live.error is None
        wait_for(lambda: sum(a["frames"] for a in monitor.counters()["actuators"].values()) >= live.frames_sent,
                 timeout_s=120, what="every frame")
        c = monitor.counters()
        assert sum(a["frames"] for a in c["actuators"].values()) == live.frames_sent
        assert sum(a["bad_frames"] for a in c["actuators"].values()) == 0
        assert c.get("processing_errors", 0) == 0 and c["checkpoints"] >= 3
        assert c["published"] >= 8 * 60  # about 2 Hz per actuator
    finally:
        monitor.stop()
