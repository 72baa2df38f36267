"""piezowatch record: zenoh traffic into rotating MCAP files that survive kill -9 and a full disk."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piezowatch.ingest import mcap_io
from piezowatch.ingest.frame import decode, encode
from piezowatch.ingest.recorder import Recorder, RotatingWriter
from piezowatch.models.sim.fleet import Fleet
from piezowatch.monitor.forensics import run_forensics


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frames(n_actuators=2, seconds=2.0, fs=10_000.0, n=1000):
    """Simulated frames in time order: [(key, bytes, frame)]."""
    fleet = Fleet(n_actuators, seed=3, duration_s=seconds, sample_rate_hz=fs, frame_samples=n)
    out = []
    for _ in range(int(seconds * fs / n)):
        for m in fleet.members:
            f = m.sim.next_frame()
            out.append((f"piezo/{m.site}/{m.actuator}/iv", encode(f), f))
    return fleet, out


def recorded(folder):
    """{(key, seq)} of every frame in the folder's files, and their read reports."""
    got, reports = set(), []
    for path in sorted(Path(folder).glob("*.mcap")):
        rep = mcap_io.ReadReport()
        for m in mcap_io.read_messages(path, rep):
            if m.encoding == "pziv1":
                got.add((m.key, decode(m.data).seq))
        reports.append(rep)
    return got, reports


def test_files_rotate_on_wall_time_and_frames_keep_their_event_time(tmp_path):
    _, items = frames(seconds=1.0)
    w = RotatingWriter(tmp_path, "piezo", rotate_s=2.0)
    base = 1_800_000_000_000_000_000            # on a 2 s boundary
    for k, (key, data, _) in enumerate(items):
        w.write(key, data, base + k * 200_000_000)   # 5 samples a second of receive time
    w.write("piezo/sim/act-000/meta", b'{"actuator": "act-000"}', base + 5_000_000_000)
    w.close()
    names = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert names == ["piezo-20270115T080000Z.mcap", "piezo-20270115T080002Z.mcap", "piezo-20270115T080004Z.mcap"]
    msgs = [m for p in sorted(tmp_path.glob("*.mcap")) for m in mcap_io.read_messages(p)]
    ivs = [m for m in msgs if m.encoding == "pziv1"]
    assert [m.log_time_ns for m in ivs] == [f.t0_ns for _, _, f in items]      # log time = the frame's t0_ns
    assert ivs[3].publish_time_ns == base + 3 * 200_000_000                     # publish time = received
    assert msgs[-1].encoding == "json" and msgs[-1].log_time_ns == base + 5_000_000_000


def test_a_file_flushed_is_readable_up_to_its_last_flush_without_a_footer(tmp_path):
    _, items = frames(seconds=1.0)
    w = RotatingWriter(tmp_path, "piezo", rotate_s=3600.0, flush_s=0.0)
    now = time.time_ns()
    for key, data, _ in items[:10]:
        w.write(key, data, now)
    w.tick()
    for key, data, _ in items[10:]:
        w.write(key, data, now)    # not flushed: what a kill -9 now would lose
    got, reports = recorded(tmp_path)
    assert len(got) == 10 and reports[0].cut_short and reports[0].corrupt_records == 0
    w.close()
    got, reports = recorded(tmp_path)
    assert len(got) == len(items) and reports[0].ok


@pytest.fixture
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs (root only, as make test runs)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)]).returncode:
        pytest.skip("mounting a tmpfs needs root")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)])


def test_a_full_disk_drops_the_oldest_counts_it_and_recovers(tiny_disk, caplog):
    _, items = frames(n_actuators=1, seconds=20.0)            # 200 frames of 8 kB: more than the disk
    rec = Recorder(tiny_disk / "rec", rotate_s=3600.0, queue_bytes=200_000, flush_s=0.01)
    rec.start()
    for key, data, _ in items:
        rec.queue.put((key, data, time.time_ns()))
        time.sleep(0.002)
    deadline = time.monotonic() + 30
    while rec.disk_error is None and time.monotonic() < deadline:
        time.sleep(0.05)
    c = rec.counters()
    assert c["disk_error"] and c["write_errors"] >= 1 and c["dropped"] > 0
    assert c["queued_bytes"] <= 200_000                        # bounded: the oldest went
    assert "disk full" in caplog.text and "recording paused" in caplog.text
    got, reports = recorded(tiny_disk / "rec")                 # what is on the disk is readable
    assert got and all(r.error is None and r.corrupt_records == 0 for r in reports)
    assert len(got) == c["recorded"]
    for p in (tiny_disk / "rec").glob("*.mcap"):               # space again: recording resumes in a new file
        p.unlink()
    for key, data, _ in items[:5]:
        rec.queue.put((key, data, time.time_ns()))
    deadline = time.monotonic() + 30
    while rec.disk_error is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    rec.stop()
    assert rec.disk_error is None and "recording resumed" in caplog.text
    got, reports = recorded(tiny_disk / "rec")
    assert len(got) >= 5 and reports[-1].ok


@pytest.mark.zenoh
def test_kill_9_in_the_middle_loses_at_most_the_last_second(tmp_path):
    """Publish over real zenoh; kill -9 the recorder while frames flow; forensics reads its folder:
    every frame published more than a second before the kill is there, exit 0 or 3."""
    import zenoh
    from piezowatch.ingest import zenoh_io

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "record", "--listen", ep, "--out", str(out),
                             "--rotate-s", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    fleet, items = frames(n_actuators=2, seconds=8.0)
    session = None
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and proc.poll() is None, "recorder did not start"
                time.sleep(0.2)
        session = zenoh_io.open_session("peer", [], [ep])
        pubs = {}
        sent = []            # (wall time sent, key, seq)
        time.sleep(1.0)      # the subscription reaches the peer
        start = time.monotonic()
        killed_at = None
        for k, (key, data, f) in enumerate(items):
            pub = pubs.get(key) or pubs.setdefault(key, zenoh_io.data_publisher(session, key))
            pub.put(data)
            sent.append((time.monotonic(), key, f.seq))
            if killed_at is None and time.monotonic() - start > 5.0:
                proc.send_signal(signal.SIGKILL)
                killed_at = time.monotonic()
            delay = start + (k + 1) * 0.05 - time.monotonic()      # 2 actuators x 10 frames/s
            if delay > 0:
                time.sleep(delay)
        assert killed_at is not None
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        if session is not None:
            session.close()
    got, reports = recorded(out)
    assert len(reports) >= 2                                        # rotated every 2 s
    must = {(key, seq) for t, key, seq in sent if t < killed_at - 1.0}
    assert must and must <= got, sorted(must - got)[:5]
    assert len(got) <= sum(1 for t, *_ in sent if t <= killed_at + 0.1)
    status, report = run_forensics([str(out)], tmp_path / "report", jobs=1)
    assert status in (0, 3)
    frames_read = sum(a["frames"] for a in report["actuators"].values())
    assert frames_read == len(got) and set(report["actuators"]) == {m.id for m in fleet.members}


def test_record_section_is_checked_like_the_others(tmp_path):
    from piezowatch.monitor.config import ConfigError, load_config
    assert load_config(None).record.dir is None
    for over, text in (({"dri": "x"}, "record.dri: unknown key"), ({"dir": "x", "rotate_s": 0.5}, "record.rotate_s"),
                       ({"dir": "x", "flush_s": 2.0}, "record.flush_s"), ({"dir": 5}, "record.dir")):
        with pytest.raises(ConfigError, match=text.replace(".", r"\.")):
            load_config(None, overrides={"record": over})


@pytest.mark.zenoh
def test_the_monitor_records_what_it_receives(tmp_path):
    from piezowatch.ingest import zenoh_io
    from piezowatch.monitor.config import load_config
    from piezowatch.monitor.service import MemoryAlertSink, Monitor

    port = free_port()
    cfg = load_config(None, listen=[f"tcp/127.0.0.1:{port}"], overrides={
        "state": {"dir": str(tmp_path / "state")}, "http": {"listen": ""}, "record": {"dir": str(tmp_path / "rec")}})
    monitor = Monitor(cfg, alert_sink=MemoryAlertSink())
    monitor.start()
    _, items = frames(n_actuators=1, seconds=2.0)
    session = zenoh_io.open_session("peer", [], [f"tcp/127.0.0.1:{port}"])
    try:
        pub = zenoh_io.data_publisher(session, items[0][0])
        deadline = time.monotonic() + 30
        while not monitor.session.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        for _, data, _ in items:
            pub.put(data)
        deadline = time.monotonic() + 30
        while (monitor.counters().get("record", {}).get("recorded", 0) < len(items)
               or monitor.counters()["actuators"].get("sim/act-000", {}).get("frames", 0) < len(items)) \
                and time.monotonic() < deadline:
            time.sleep(0.05)    # the recorder and the pipeline each at their own pace
        c = monitor.counters()
        assert c["record"]["recorded"] == len(items) and c["record"]["dropped"] == 0
        assert c["actuators"]["sim/act-000"]["frames"] == len(items)     # the monitor saw them all too
    finally:
        session.close()
        monitor.stop()
    got, reports = recorded(tmp_path / "rec")
    assert got == {(key, f.seq) for key, _, f in items} and all(r.ok for r in reports)   # closed with its summary
