"""Alert delivery throughput, as ratios against floors measured in the same run.

N alert transitions (N/2 alerts, each firing then resolved) go through
``AlertService`` to a real HTTP receiver on loopback.

- submit: ``submit()`` per transition (one FULL-synced SQLite transaction each:
  state + history + outbox) against the floor of raw SQLite inserts, one
  FULL-synced commit each, in the same directory.
- deliver: the N queued notifications (submitted with the worker stopped),
  from ``start()`` to the last 2xx at the receiver (one endpoint, in order,
  one logged attempt each), against the floor of raw signed POSTs of the same
  bodies over one keep-alive connection to the same receiver (no database).
  The receiver checks the order.
- submit_many: the same transitions in batches of 100 (one commit per batch),
  beside the per-transition submit.

    python bench/bench_alerts.py [--n 10000]
"""

from __future__ import annotations

import argparse
import base64
import os
import sqlite3
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.payload import sign
from piezowatch.rules.alert import AlertEvent

SECRET = "whsec_" + base64.b64encode(b"piezowatch-bench-secret-32bytes!").decode()
T0 = 1_765_000_000 * 1_000_000_000


class Receiver:
    def __init__(self):
        self.n, self.out_of_order, self.last = 0, 0, (-1, "")
        self.lock = threading.Lock()
        rx = self

        class H(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            wbufsize = -1
            disable_nagle_algorithm = True

            def do_POST(self):
                body = self.rfile.read(int(self.headers["content-length"]))
                import json
                a = json.loads(body)["alerts"][0]
                key = (int(a["labels"].get("seq", -1)), a["status"])
                with rx.lock:
                    if key[0] < rx.last[0] or (key[0] == rx.last[0] and key[1] <= rx.last[1]):
                        rx.out_of_order += 1
                    rx.last, rx.n = key, rx.n + 1
                self.send_response(200)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def reset(self):
        with self.lock:
            self.n, self.out_of_order, self.last = 0, 0, (-1, "")


def events(n):
    out = []
    for i in range(n // 2):
        lab = {"alertname": "wear", "site": "bench", "actuator": f"a{i % 50}", "seq": f"{i:06d}"}
        t = T0 + i * 2_000_000_000
        out += [AlertEvent("wear", "warning", "firing", t, t, labels=lab),
                AlertEvent("wear", "warning", "resolved", t + 1_000_000_000, t, t + 1_000_000_000, labels=lab)]
    return out


def floor_sqlite(d, n):
    os.makedirs(d, exist_ok=True)
    c = sqlite3.connect(os.path.join(d, "floor.db"), isolation_level=None)
    c.execute("PRAGMA journal_mode=WAL"); c.execute("PRAGMA synchronous=FULL")
    c.execute("CREATE TABLE t(id INTEGER PRIMARY KEY, body BLOB)")
    body = b"x" * 700
    t = time.perf_counter()
    for _ in range(n):
        c.execute("BEGIN IMMEDIATE"); c.execute("INSERT INTO t(body) VALUES(?)", (body,)); c.execute("COMMIT")
    dt = time.perf_counter() - t
    c.close()
    return n / dt


def floor_http(rx, bodies):
    rx.reset()
    t = time.perf_counter()
    with httpx.Client() as cl:
        for i, b in enumerate(bodies):
            ts = int(time.time())
            wid = f"msg_floor{i}"
            cl.post(rx.url, content=b, headers={"content-type": "application/json", "webhook-id": wid,
                                                "webhook-timestamp": str(ts), "webhook-signature": sign(SECRET, wid, ts, b)})
    dt = time.perf_counter() - t
    assert rx.n == len(bodies) and rx.out_of_order == 0
    return len(bodies) / dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10_000)
    a = ap.parse_args()
    evs = events(a.n)
    rx = Receiver()
    with tempfile.TemporaryDirectory() as d:
        sql_floor = floor_sqlite(os.path.join(d, "f1"), a.n // 2)
        svc = AlertService(os.path.join(d, "state"), webhooks=[{"url": rx.url, "secret": SECRET, "name": "bench"}],
                           idle_poll_s=0.05)
        rx.reset()
        t = time.perf_counter()
        for e in evs:
            svc.submit(e)
        t_sub = time.perf_counter() - t
        t = time.perf_counter()
        svc.start()
        ok = svc.drain(timeout_s=600, poll_s=0.01)
        t_del = time.perf_counter() - t
        assert ok and rx.n == a.n, (ok, rx.n)
        order_errors = rx.out_of_order
        bodies = [bytes(r["body"]) for r in svc.store.conn.execute("SELECT body FROM outbox ORDER BY id")]
        svc.close()
        svc2 = AlertService(os.path.join(d, "state2"), webhooks=[{"url": rx.url, "secret": SECRET, "name": "bench"}])
        t = time.perf_counter()
        for k in range(0, len(evs), 100):
            svc2.submit_many(evs[k:k + 100])
        t_many = time.perf_counter() - t
        svc2.close()
        # the floor again after: the machine's load drifts; use the mean of both
        sql_floor = (sql_floor + floor_sqlite(os.path.join(d, "f2"), a.n // 2)) / 2
    http_floor = floor_http(rx, bodies)
    sub_rate, del_rate = a.n / t_sub, a.n / t_del
    print(f"alerts bench: {a.n} transitions, 1 endpoint, order errors {order_errors}")
    print(f"  submit   {sub_rate:9.0f} transitions/s  floor raw SQLite FULL commits {sql_floor:9.0f}/s  ratio {sub_rate / sql_floor:.2f}")
    print(f"  deliver  {del_rate:9.0f} transitions/s  floor raw signed POSTs         {http_floor:9.0f}/s  ratio {del_rate / http_floor:.2f}")
    print(f"  submit_many(100) {a.n / t_many:9.0f} transitions/s")
    return 0 if order_errors == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
