"""SIGTERM drains ``piezowatch run``: queued frames processed, checkpoint written, outbox flushed, exit 0."""

from __future__ import annotations

import json
import signal
import sqlite3
import struct
import subprocess
import sys
import time
import urllib.request

import pytest

from piezowatch.ingest import zenoh_io
from piezowatch.ingest.keys import iv_key
from piezowatch.monitor.checkpoints import CheckpointStore

from live_support import FRAME_NS, Drivers, free_port, template, wait_for
from test_alerts_support import SECRET, Receiver

pytestmark = pytest.mark.zenoh


def api(port, path):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
            return json.loads(r.read())
    except OSError:
        return None


def test_sigterm_processes_the_queue_checkpoints_and_flushes_the_outbox(tmp_path):
    """A broken wire's alert is on its way to a receiver that answers its first attempt, after a
    second, with 503 Retry-After: 1, and 300 frames (30 s of data) are queued, when SIGTERM comes:
    the monitor processes every frame, writes the checkpoint, retries the delivery until the
    receiver's 2xx, and exits 0."""
    held = []

    def slow_first(n, headers, payload):
        if n == 0:
            held.append(time.monotonic())
            time.sleep(1.0)
            return 503, {"Retry-After": "1"}
        return 200, {}

    receiver = Receiver(slow_first)
    port, http_port = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "c.toml").write_text(
        f'[zenoh]\nlisten = ["{ep}"]\n[state]\ndir = "{tmp_path / "state"}"\n[http]\nlisten = "127.0.0.1:{http_port}"\n'
        f'[[webhook]]\nurl = "{receiver.url}"\nsecret = "{SECRET}"\n')
    proc = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "run", "--config", str(tmp_path / "c.toml")],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    drivers = None
    try:
        wait_for(lambda: api(http_port, "/healthz"), timeout_s=60, what="the monitor")
        drivers = Drivers(ep, 1).start()
        wait_for(lambda: (api(http_port, "/api/v1/actuators") or [{"counters": {"frames": 0}}])[0]["counters"]["frames"] >= 60,
                 timeout_s=60, what="6 s of frames (the diagnostics learn the current)")
        drivers.broken.add("act-00")
        wait_for(lambda: held, timeout_s=30, what="the alert's delivery under way")
        drivers.stop()
        sent = drivers.sent["act-00"]
        burst = zenoh_io.open_session("client", [], [ep])
        pub = zenoh_io.data_publisher(burst, iv_key("piezo", "plant", "act-00"))
        base = time.time_ns() - time.time_ns() % FRAME_NS
        for k in range(300):                          # 30 s of frames at once: a queue for the drain
            buf = bytearray(template(0)[1][(sent + k) % 20])
            struct.pack_into("<Qq", buf, 8, sent + k, base + (k + 1) * FRAME_NS + 10 * FRAME_NS)
            pub.put(bytes(buf))
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        burst.close()
    finally:
        if drivers is not None:
            drivers.stop()
        if proc.poll() is None:
            proc.kill()
        receiver.close()
    assert code == 0, proc.stderr.read()[-2000:]
    saved = CheckpointStore(tmp_path / "state").load("plant/act-00")
    assert saved["pipeline"]["frames"] == sent + 300                 # every queued frame processed
    assert saved["pipeline"]["stream"]["missing_frames"] == 0
    db = sqlite3.connect(tmp_path / "state" / "piezowatch.db")
    rows = db.execute("SELECT status, COUNT(*) FROM outbox GROUP BY status").fetchall()
    assert rows == [("delivered", 1)]                       # retried and delivered before the exit
    assert [r["code"] for r in receiver.requests] == [503, 200]
    assert receiver.requests[0]["id"] == receiver.requests[1]["id"]   # the same webhook-id
