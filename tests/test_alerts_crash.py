"""kill -9 of the monitor between an alert and its delivery: after a restart
the alert is delivered with the same webhook-id and its original startsAt."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys



from piezowatch.monitor.alerts.payload import rfc3339_ns
from test_alerts_support import S, SECRET, T0, Receiver, event


def spawn(state_dir, url, events=(), *extra):
    cmd = [sys.executable, "-m", "piezowatch.monitor.alerts.selftest_worker", "--state-dir", str(state_dir),
           "--webhook", url, "--secret", SECRET, "--backoff-s", "0.05", "--max-backoff-s", "0.2", *extra]
    for e in events:
        cmd += ["--event", json.dumps(e.to_dict())]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_line(p, prefix, timeout_s=30):
    import select
    import time
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([p.stdout], [], [], 0.2)
        if r:
            line = p.stdout.readline()
            if line.startswith(prefix):
                return line.strip()
            if not line and p.poll() is not None:
                break
    p.kill()
    raise AssertionError(f"no {prefix!r} from worker; stderr: {p.stderr.read()[-2000:]}")


def kill9(p):
    os.kill(p.pid, signal.SIGKILL)
    assert p.wait(10) == -signal.SIGKILL
    p.stdout.close(); p.stderr.close()


def test_kill9_after_failed_attempts_then_restart_delivers_same_id(tmp_path):
    up = {"ok": False}
    rx = Receiver(lambda n, h, p: (200, {}) if up["ok"] else (503, {}))
    try:
        evs = [event("broken_wire", "pending", 1), event("broken_wire", "firing", 3, starts_s=2),
               event("broken_wire", "resolved", 40, starts_s=2)]
        p = spawn(tmp_path, rx.url, evs)
        assert wait_line(p, "SUBMITTED") == "SUBMITTED 3"
        assert rx.wait(lambda q: len(q) >= 3, 30)  # several 503s on the first notification
        kill9(p)
        attempted = {r["id"] for r in rx.requests}
        assert len(attempted) == 1  # ordering: the second never went before the first got through
        up["ok"] = True
        p2 = spawn(tmp_path, rx.url, (), "--exit-when-drained")
        assert wait_line(p2, "DRAINED") == "DRAINED"
        assert p2.wait(20) == 0
        p2.stdout.close(); p2.stderr.close()
        got = rx.accepted()
        assert len(got) == 2 and got[0]["id"] in attempted
        fire, res = got[0]["payload"]["alerts"][0], got[1]["payload"]["alerts"][0]
        # original startsAt: the episode began pending at t = 1 s (event time)
        assert fire["status"] == "firing" and fire["startsAt"] == rfc3339_ns(T0 + 1 * S)
        assert res["status"] == "resolved" and res["startsAt"] == fire["startsAt"]
        assert res["endsAt"] == rfc3339_ns(T0 + 40 * S)
        assert all(r["verified"] for r in rx.requests)
    finally:
        rx.close()


def test_kill9_right_after_acknowledged_submit(tmp_path):
    rx = Receiver()
    try:
        p = spawn(tmp_path, rx.url, [event("dielectric_breakdown", "firing", 7, starts_s=6)], "--no-deliver")
        assert wait_line(p, "SUBMITTED") == "SUBMITTED 1"
        kill9(p)  # acknowledged, never sent
        assert rx.requests == []
        import sqlite3
        con = sqlite3.connect(str(tmp_path / "piezowatch.db"))
        wid, status = con.execute("SELECT webhook_id, status FROM outbox").fetchone()
        con.close()
        assert status == "pending"
        p2 = spawn(tmp_path, rx.url, (), "--exit-when-drained")
        assert wait_line(p2, "DRAINED") == "DRAINED"
        assert p2.wait(20) == 0
        p2.stdout.close(); p2.stderr.close()
        got = rx.accepted()
        assert [g["id"] for g in got] == [wid]
        assert got[0]["payload"]["alerts"][0]["startsAt"] == rfc3339_ns(T0 + 6 * S)
    finally:
        rx.close()
