"""Helpers for the alert tests: a real HTTP webhook receiver on loopback that
checks every request with the independent ``standardwebhooks`` package, and
event builders. (Its own tests at the bottom check the receiver itself.)"""

from __future__ import annotations

import base64
import json
import os
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

from standardwebhooks import Webhook, WebhookVerificationError

from piezowatch.rules.alert import AlertEvent

SECRET = "whsec_" + base64.b64encode(b"piezowatch-test-secret-32-bytes!").decode()
S = 1_000_000_000  # ns per s
T0 = 1_765_000_000 * S  # event time base: 2025-12-06, far from the wall clock on purpose


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Receiver:
    """Real HTTP server; ``behaviour(n, headers, payload) -> (code, headers)``
    decides each answer (n counts requests from 0). Records every request."""

    def __init__(self, behaviour: Callable[[int, dict, Any], tuple[int, dict]] | None = None,
                 secret: str = SECRET, port: int | None = None):
        self.behaviour = behaviour or (lambda n, h, p: (200, {}))
        self.wh = Webhook(secret)
        self.requests: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        recv = self

        class H(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            # one buffered write per answer (flushed by the handler), and no
            # Nagle: else headers and body go out as two segments and the
            # client's delayed ACK adds ~40 ms to every request on loopback
            wbufsize = -1
            disable_nagle_algorithm = True

            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                headers = {k.lower(): v for k, v in self.headers.items()}
                try:
                    recv.wh.verify(body, headers)
                    ok = True
                except WebhookVerificationError:
                    ok = False
                payload = json.loads(body)
                with recv.lock:
                    n = len(recv.requests)
                    recv.requests.append({"id": headers.get("webhook-id"), "ts": headers.get("webhook-timestamp"),
                                          "verified": ok, "payload": payload, "path": self.path})
                code, extra = recv.behaviour(n, headers, payload) if ok else (401, {})
                with recv.lock:
                    recv.requests[n]["code"] = code
                out = b"ok" if code < 300 else b"no"
                self.send_response(code)
                for k, v in extra.items():
                    self.send_header(k, v)
                self.send_header("content-length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", port or 0), H)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def accepted(self) -> list[dict[str, Any]]:
        """Requests answered 2xx (per the behaviour), in arrival order."""
        with self.lock:
            return [r for r in self.requests if r["verified"] and 200 <= r.get("code", 0) < 300]

    def wait(self, pred: Callable[[list[dict[str, Any]]], bool], timeout_s: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if pred(list(self.requests)):
                    return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def labels(alertname: str, actuator: str = "a1", site: str = "lab") -> dict[str, str]:
    return {"alertname": alertname, "site": site, "actuator": actuator}


def event(alertname: str, status: str, t_s: float, starts_s: float | None = None, actuator: str = "a1",
          severity: str = "critical", **kw) -> AlertEvent:
    t = T0 + int(t_s * S)
    st = T0 + int((t_s if starts_s is None else starts_s) * S)
    ends = t if status == "resolved" else None
    return AlertEvent(rule=alertname, severity=severity, status=status, t_ns=t, starts_at_ns=st, ends_at_ns=ends,
                      labels=labels(alertname, actuator), **kw)


def hook(url: str, **kw) -> dict[str, Any]:
    return {"url": url, "secret": SECRET, "initial_backoff_s": 0.05, "max_backoff_s": 0.2, **kw}


def test_receiver_rejects_a_forged_signature():
    import httpx
    r = Receiver()
    try:
        body = b'{"version":"4"}'
        h = {"webhook-id": "msg_x", "webhook-timestamp": str(int(time.time())), "webhook-signature": "v1,AAAA"}
        assert httpx.post(r.url, content=body, headers=h).status_code == 401
        assert r.requests[0]["verified"] is False
    finally:
        r.close()


def test_receiver_accepts_our_signature():
    import httpx
    from piezowatch.monitor.alerts.payload import sign
    r = Receiver()
    try:
        body, ts = b'{"version":"4"}', int(time.time())
        h = {"webhook-id": "msg_y", "webhook-timestamp": str(ts), "webhook-signature": sign(SECRET, "msg_y", ts, body)}
        assert httpx.post(r.url, content=body, headers=h).status_code == 200
        assert r.requests[0]["verified"] is True
    finally:
        r.close()


