"""The HTTP API and /metrics of a real monitor: real uvicorn, real SQLite, a real webhook receiver."""

from __future__ import annotations

import http.server
import json
import re
import socket
import threading
import time

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from piezowatch.ingest.frame import encode, make_frame
from piezowatch.monitor.config import load_config
from piezowatch.monitor.http_api import AddressInUse
from piezowatch.monitor.service import Monitor
from piezowatch.rules.alert import AlertEvent

pytestmark = pytest.mark.zenoh

TOKEN = "t0ken-for-tests"
SECRET = "whsec_cGllem93YXRjaC10ZXN0LXNlY3JldC0zMi1ieXRlcyEh"
FS_HZ, N, T0_NS = 10_000.0, 1000, 1_700_000_000_000_000_000
LABELS = {"alertname": "overheating", "site": "s1", "actuator": "a1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frame(seq: int) -> bytes:
    t = (seq * N + np.arange(N)) / FS_HZ
    v = 100.0 * np.sin(2 * np.pi * 50.0 * t)
    i = 1e-6 * 100.0 * 2 * np.pi * 50.0 * np.cos(2 * np.pi * 50.0 * t)  # 1 µF: Ipp = 62.8 mA
    return encode(make_frame(seq, T0_NS + seq * 100_000_000, FS_HZ, voltage=v, current=i))


class Receiver(http.server.BaseHTTPRequestHandler):
    bodies: list[dict] = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["content-length"]))
        Receiver.bodies.append({"headers": dict(self.headers), "body": json.loads(body)})
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def receiver():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Receiver)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/hook"
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def monitor(tmp_path_factory, receiver):
    state = tmp_path_factory.mktemp("state")
    cfg = load_config(None, listen=[f"tcp/127.0.0.1:{free_port()}"], overrides={
        "state": {"dir": str(state)}, "http": {"listen": "127.0.0.1:0", "token": TOKEN},
        "webhook": [{"url": receiver, "secret": SECRET, "name": "ops", "initial_backoff_s": 0.05}]})
    m = Monitor(cfg)
    m.start()
    for seq in range(6):          # 0.6 s: one complete 0.5 s window
        m.handle("piezo/s1/a1/iv", frame(seq), time.time_ns())
    m.handle("piezo/s1/a1/iv", b"PZIV" + bytes(10), time.time_ns())
    m.handle("piezo/s1/a1/meta", json.dumps({"actuator": "a1", "max_temp_c": 80}).encode(), time.time_ns())
    yield m
    m.stop()


@pytest.fixture
def api(monitor):
    with httpx.Client(base_url=monitor.http.url, timeout=30) as client:
        yield client


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_health_and_actuators(api):
    assert api.get("/healthz").json()["status"] == "ok"
    acts = api.get("/api/v1/actuators").json()
    assert [(a["site"], a["actuator"]) for a in acts] == [("s1", "a1")]
    one = api.get("/api/v1/actuators/s1/a1").json()
    assert one["counters"]["frames"] == 6
    assert one["counters"]["bad_by_reason"] == {"length": 1}
    assert one["record"]["n_samples"] == 5000
    assert one["record"]["t_ns"] == T0_NS + 250_000_000
    assert one["descriptor"]["max_temp_c"] == 80.0
    assert api.get("/api/v1/actuators/s1/nope").status_code == 404
    assert api.get("/api/v1/actuators/s1/bad name").status_code == 422


def test_mutating_calls_need_the_token(api, monitor):
    ev = AlertEvent("overheating", "warning", "firing", T0_NS + 10**9, T0_NS + 10**9, labels=LABELS,
                    annotations={"summary": "actuator 8 °C over its limit"}, value=88.0)
    monitor.alerts.submit(ev)
    fp = ev.fingerprint
    body = {"by": "ana", "comment": "fan replaced"}
    assert api.post(f"/api/v1/alerts/{fp}/ack", json=body).status_code == 401
    assert api.post(f"/api/v1/alerts/{fp}/ack", json=body, headers={"Authorization": "Bearer nope"}).status_code == 401
    assert api.post("/api/v1/alerts/0000000000000000/ack", json=body, headers=AUTH).status_code == 404
    r = api.post(f"/api/v1/alerts/{fp}/ack", json=body, headers=AUTH)
    assert r.status_code == 200 and r.json() == {"ok": True}
    active = api.get("/api/v1/alerts").json()
    assert [(a["fingerprint"], a["status"], a["acked_by"]) for a in active] == [(fp, "firing", "ana")]
    assert api.get("/api/v1/alerts", params={"state": "resolved"}).json() == []
    assert api.get("/api/v1/alerts", params={"state": "bogus"}).status_code == 422
    kinds = [h["kind"] for h in api.get("/api/v1/alerts/history", params={"fingerprint": fp}).json()]
    assert "ack" in kinds and "transition" in kinds
    assert api.get("/api/v1/actuators/s1/a1").json()["alerts"][0]["fingerprint"] == fp
    monitor.alerts.submit(AlertEvent("overheating", "warning", "resolved", T0_NS + 5 * 10**9, T0_NS + 10**9,
                                     T0_NS + 5 * 10**9, labels=LABELS))
    resolved = api.get("/api/v1/alerts", params={"state": "resolved"}).json()
    assert [(a["fingerprint"], a["status"], a["ends_at_ns"]) for a in resolved] == [(fp, "resolved", T0_NS + 5 * 10**9)]
    assert [a["fingerprint"] for a in api.get("/api/v1/alerts", params={"state": "all"}).json()] == [fp]
    assert api.get("/api/v1/alerts").json() == []


def test_silences_round_trip(api):
    bad = {"matchers": ['actuator=~"("'], "duration_s": 60, "created_by": "ana"}
    assert api.post("/api/v1/silences", json=bad, headers=AUTH).status_code == 400
    req = {"matchers": ['actuator="a2"', {"name": "site", "value": "s1"}], "duration_s": 3600,
           "created_by": "ana", "comment": "maintenance"}
    assert api.post("/api/v1/silences", json=req).status_code == 401
    r = api.post("/api/v1/silences", json=req, headers=AUTH)
    assert r.status_code == 201
    sid = r.json()["id"]
    listed = {s["id"]: s for s in api.get("/api/v1/silences").json()}
    assert listed[sid]["ends_at_ns"] - listed[sid]["starts_at_ns"] == 3600 * 10**9
    assert listed[sid]["expired"] is False
    assert api.delete(f"/api/v1/silences/{sid}", headers=AUTH).json() == {"ok": True}
    assert api.delete(f"/api/v1/silences/{sid}", headers=AUTH).status_code == 404
    assert {s["id"]: s for s in api.get("/api/v1/silences").json()}[sid]["expired"] is True


def test_deliveries_and_metrics(api, monitor):
    ev = AlertEvent("broken_wire", "critical", "firing", T0_NS + 2 * 10**9, T0_NS + 2 * 10**9,
                    labels={"alertname": "broken_wire", "site": "s1", "actuator": "a9"})
    monitor.alerts.submit(ev)
    assert monitor.alerts.drain(timeout_s=30)
    rows = api.get("/api/v1/deliveries", params={"fingerprint": ev.fingerprint}).json()
    assert [(r["endpoint"], r["status"]) for r in rows] == [("ops", "delivered")]
    assert any(b["body"]["alerts"][0]["labels"].get("alertname") == "broken_wire" for b in Receiver.bodies)
    tries = api.get(f"/api/v1/deliveries/{rows[0]['id']}/attempts").json()
    assert [(t["code"], t["outcome"]) for t in tries] == [(200, "delivered")]
    eps = api.get("/api/v1/endpoints").json()
    assert [(e["name"], bool(e["disabled"])) for e in eps] == [("ops", False)]
    assert api.post("/api/v1/endpoints/ops/enable", headers=AUTH).json() == {"ok": True}
    assert api.post("/api/v1/endpoints/nope/enable", headers=AUTH).status_code == 404

    text = api.get("/metrics").text
    def value(pattern: str) -> float:
        m = re.search(r"^" + pattern + r" ([0-9.e+-]+)$", text, re.M)
        assert m, pattern
        return float(m.group(1))
    assert value(r'piezowatch_frames_total\{actuator="a1",site="s1"\}') == 6
    assert value(r'piezowatch_samples_total\{actuator="a1",site="s1"\}') == 6000
    assert value(r'piezowatch_bad_frames_total\{actuator="a1",reason="length",site="s1"\}') == 1
    assert value(r'piezowatch_actuator_window_samples\{actuator="a1",site="s1"\}') == 5000
    assert value(r'piezowatch_alerts\{rule="broken_wire",state="firing"\}') == 1
    assert value(r'piezowatch_delivery_attempts_total\{endpoint="ops",outcome="delivered"\}') >= 1
    assert value(r'piezowatch_delivery_failures_total\{endpoint="ops"\}') == 0
    n = value(r'piezowatch_delivery_latency_seconds_count\{endpoint="ops"\}')
    assert n >= 1 and value(r'piezowatch_delivery_latency_seconds_bucket\{endpoint="ops",le="\+Inf"\}') == n
    assert value(r'piezowatch_messages_total\{kind="iv"\}') == 7


def test_no_token_configured_means_read_only(tmp_path):
    cfg = load_config(None, listen=[f"tcp/127.0.0.1:{free_port()}"], overrides={
        "state": {"dir": str(tmp_path)}, "http": {"listen": "127.0.0.1:0"}})
    with Monitor(cfg) as m:
        with httpx.Client(base_url=m.http.url, timeout=30) as c:
            assert c.get("/api/v1/silences").json() == []
            r = c.post("/api/v1/silences", json={"matchers": ["a=b"], "duration_s": 1, "created_by": "x"},
                       headers={"Authorization": "Bearer anything"})
            assert r.status_code == 403


def test_http_port_in_use_stops_start_up(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = load_config(None, listen=[f"tcp/127.0.0.1:{free_port()}"], overrides={
            "state": {"dir": str(tmp_path)}, "http": {"listen": f"127.0.0.1:{port}"}})
        m = Monitor(cfg)
        with pytest.raises(AddressInUse, match=f"127.0.0.1:{port} is already in use"):
            m.start()
        assert m.session is None  # nothing left running half-started


def test_api_fuzz_finds_no_server_errors(monitor):
    """schemathesis-generated requests against every operation of /openapi.json (with the
    token, so the mutating handlers run too) never get a 5xx. Driven through hypothesis
    directly: schemathesis' pytest plugin does not run under this pytest."""
    schema = schemathesis.openapi.from_url(f"{monitor.http.url}/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 10
    for op in operations:
        @given(case=op.as_strategy())
        @settings(max_examples=20, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        def fuzz(case):
            case.call_and_validate(headers=AUTH, checks=[not_a_server_error])
        fuzz()


@pytest.mark.parametrize("path,script", [("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")])
def test_docs_pages_load_nothing_from_the_internet(api, path, script):
    """/docs and /redoc are served with their assets: every src/href is on this server, and loads."""
    page = api.get(path)
    assert page.status_code == 200
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url\(["']?([^)"']+)""", page.text)
    urls = [a or b for a, b in refs]
    assert any(u.endswith(script) for u in urls)
    external = [u for u in urls + re.findall(r"https?://[^\s\"'<>]+", page.text) if re.match(r"(https?:)?//", u)]
    assert external == []
    for u in urls:
        asset = api.get(u)
        assert asset.status_code == 200 and len(asset.content) > 100, u
    assert path not in api.get("/openapi.json").json()["paths"]


CHROMIUM = "/usr/bin/chromium"


@pytest.mark.parametrize("path", ["/", "/actuator/s1/a1", "/alerts"])
def test_dashboard_pages_load_nothing_from_the_internet(api, path):
    """The pages and every script and stylesheet they load come from this server."""
    page = api.get(path)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", page.text)
    assert any(u.endswith("common.js") for u in refs)
    assert [u for u in refs if re.match(r"(https?:)?//", u)] == []
    for u in refs:
        if not u.startswith("data:"):
            asset = api.get(u)
            assert asset.status_code == 200 and len(asset.content) > 100, u
    assert path not in api.get("/openapi.json").json()["paths"]


def test_every_get_has_a_typed_response_model(api):
    """Every GET operation of the schema declares a JSON schema for its 200 (but /metrics,
    plain text), with named fields, not an untyped object."""
    schema = api.get("/openapi.json").json()
    gets = {p: ops["get"] for p, ops in schema["paths"].items() if "get" in ops}
    assert len(gets) >= 12
    for path, op in gets.items():
        content = op["responses"]["200"]["content"]
        if path == "/metrics":
            assert "text/plain" in content
            continue
        body = content["application/json"]["schema"]
        target = body.get("items", body.get("additionalProperties", body))
        assert "$ref" in target, f"GET {path}: untyped response {body}"
    alert = schema["components"]["schemas"]["Alert"]["properties"]
    assert {"fingerprint", "status", "starts_at_ns", "acked_by"} <= set(alert)


def test_history_and_stream(api, monitor):
    hist = api.get("/api/v1/actuators/s1/a1/history").json()
    assert hist["t_ns"] == [T0_NS + 250_000_000] and len(hist["series"]["ipp_a"]) == 1
    assert abs(hist["series"]["ipp_a"][0] - 0.0628) < 0.002
    assert api.get("/api/v1/actuators/s1/zz/history").status_code == 404
    assert set(api.get("/api/v1/history", params={"keys": "temp_c,ipp_a"}).json()["s1/a1"]["series"]) == {"temp_c", "ipp_a"}
    assert api.get("/api/v1/stream", params={"types": "nope"}).status_code == 422
    with api.stream("GET", "/api/v1/stream", params={"actuator": "s1/a1"}) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        lines = r.iter_lines()
        assert next(lines) == "retry: 2000"
        for seq in range(6, 12):   # frames 0.6..1.2 s: the window 0.5-1.0 s completes
            monitor.handle("piezo/s1/a1/iv", frame(seq), time.time_ns())
        got = [next(lines)]
        while "event: window" not in got and len(got) < 30:   # actuator_offline may resolve first
            got.append(next(lines))
        got.append(next(lines))
    assert got[-2] == "event: window" and f'"t_ns":{T0_NS + 750_000_000}' in got[-1]
    assert all(kind in ("event: alert", "event: window") for kind in got if kind.startswith("event:"))


@pytest.mark.skipif(not __import__("os").path.exists(CHROMIUM), reason="Debian chromium not installed (make test installs it)")
def test_docs_page_renders_offline_in_a_real_browser(monitor, tmp_path):
    """Swagger UI renders the API's operations from its local assets (this machine has no internet)."""
    import subprocess
    out = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path}", "--virtual-time-budget=8000", "--dump-dom",
                          monitor.http.url + "/docs"], capture_output=True, text=True, timeout=120)
    assert "opblock" in out.stdout and "/api/v1/actuators" in out.stdout, out.stdout[-2000:]
