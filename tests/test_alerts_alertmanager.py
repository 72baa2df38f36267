"""Push to a real Prometheus Alertmanager (Debian prometheus-alertmanager),
started on loopback by the test with a temp config and storage path."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.payload import rfc3339_ns
from piezowatch.rules.alert import AlertEvent
from test_alerts_support import S, T0, Receiver, event, free_port, hook

AM_BIN = shutil.which("prometheus-alertmanager") or shutil.which("alertmanager")
pytestmark = pytest.mark.skipif(AM_BIN is None, reason="Alertmanager binary absent: apt-get install prometheus-alertmanager "
                                                        "(deploy/setup-system.sh installs it)")

CONFIG = """\
route:
  receiver: blackhole
  group_wait: 0s
receivers:
  - name: blackhole
"""


class AM:
    def __init__(self, tmp_path, port, config: str = CONFIG):
        tmp_path.mkdir(parents=True, exist_ok=True)
        (tmp_path / "am.yml").write_text(config)
        self.url = f"http://127.0.0.1:{port}"
        self.log = open(tmp_path / "am.log", "ab")
        self.p = subprocess.Popen([AM_BIN, f"--config.file={tmp_path / 'am.yml'}", f"--storage.path={tmp_path / 'am-data'}",
                                   f"--web.listen-address=127.0.0.1:{port}", "--cluster.listen-address="],
                                  stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/-/ready", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            assert self.p.poll() is None, (tmp_path / "am.log").read_text()[-2000:]
            time.sleep(0.1)
        raise AssertionError("alertmanager not ready in 30 s")

    def alerts(self):
        return {a["labels"]["alertname"]: a for a in httpx.get(self.url + "/api/v2/alerts", timeout=5).json()}

    def stop(self):
        self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill(); self.p.wait()
        self.log.close()


def wait_for(pred, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    return pred()


def test_push_resend_silence_and_resolve_against_real_alertmanager(tmp_path):
    port = free_port()
    am = AM(tmp_path / "a", port)
    try:
        cfg = {"url": am.url, "resend_interval_s": 0.5, "initial_backoff_s": 0.05, "max_backoff_s": 0.2}
        with AlertService(str(tmp_path / "state"), alertmanagers=[cfg], idle_poll_s=0.1) as svc:
            svc.start()
            svc.submit(event("overheating", "firing", 5, starts_s=1, annotations={"summary": "74 degC, limit 70"}))
            svc.submit(event("wear", "firing", 6))
            got = wait_for(lambda: (lambda a: a if {"overheating", "wear"} <= set(a) else None)(am.alerts()))
            oh = got["overheating"]
            assert oh["labels"] == {"alertname": "overheating", "site": "lab", "actuator": "a1", "severity": "critical"}
            assert oh["annotations"] == {"summary": "74 degC, limit 70"}
            # Alertmanager renders millisecond precision; startsAt is the episode start in event time
            assert oh["startsAt"].replace(".000Z", "Z") == rfc3339_ns(T0 + 1 * S)
            assert oh["status"]["state"] == "active"

            # users keep their silences in Alertmanager: silence wear there
            sil = {"matchers": [{"name": "alertname", "value": "wear", "isRegex": False, "isEqual": True}],
                   "startsAt": "2020-01-01T00:00:00Z", "endsAt": "2099-01-01T00:00:00Z",
                   "createdBy": "ana", "comment": "replacing actuator a1"}
            assert httpx.post(am.url + "/api/v2/silences", json=sil, timeout=5).status_code == 200
            assert wait_for(lambda: am.alerts()["wear"]["status"]["state"] == "suppressed")

            # Alertmanager keeps alerts in memory only: restart it empty; the re-send repopulates it
            am.stop()
            am = AM(tmp_path / "b", port)  # new storage: whatever it shows came by the re-send
            got = wait_for(lambda: (lambda a: a if {"overheating", "wear"} <= set(a) else None)(am.alerts()))
            assert got["overheating"]["startsAt"].replace(".000Z", "Z") == rfc3339_ns(T0 + 1 * S)

            # resolved with endsAt in event time (in the past): gone from the active list
            svc.submit(event("overheating", "resolved", 30, starts_s=1))
            assert wait_for(lambda: "overheating" not in am.alerts() and "wear" in am.alerts())
            rows = lambda: svc.deliveries(endpoint=f"alertmanager:{am.url}", limit=10, with_body=True, oldest_first=True)
            assert wait_for(lambda: [r["status"] for r in rows()] == ["delivered"] * 3)
            rows = rows()
            assert rows[2]["body"][0]["endsAt"] == rfc3339_ns(T0 + 30 * S)
    finally:
        am.stop()


class PlainReceiver:
    """Alertmanager's own webhook notifications (unsigned), recorded as they come."""

    def __init__(self):
        self.payloads: list[dict] = []
        recv = self

        class H(BaseHTTPRequestHandler):
            def do_POST(self):
                recv.payloads.append(json.loads(self.rfile.read(int(self.headers["content-length"]))))
                self.send_response(200)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/am-hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


# Label values that exercise the byte layout: multi-byte UTF-8, separators a naive join
# would confuse ("a=b,c" against a label "a" = "b,c"), an empty-looking rule label.
TRICKY = [{"alertname": "wear", "site": "lab", "actuator": "a1"},
          {"alertname": "overheating", "site": "Zürich-3", "actuator": "pump.7", "team": "línea 3, ñ=\"ok\""},
          {"alertname": "broken_wire", "site": "s", "actuator": "a", "zone": "a=b,c", "z": "日本"}]


def test_fingerprints_equal_those_a_real_alertmanager_computes(tmp_path):
    """The same alert pushed to Alertmanager and sent in our webhook carries one fingerprint:
    Alertmanager's API, Alertmanager's own webhook, and ours agree; generatorURL is the
    actuator's dashboard page under [http] external_url."""
    am_hook = PlainReceiver()
    ours = Receiver()
    port = free_port()
    config = (f"route:\n  receiver: hook\n  group_wait: 0s\n  group_by: ['...']\n"
              f"receivers:\n  - name: hook\n    webhook_configs:\n      - url: {am_hook.url}\n")
    am = AM(tmp_path / "am", port, config)
    try:
        events = [AlertEvent(rule=L["alertname"], severity="warning" if k else "critical", status="firing",
                             t_ns=T0 + k * S, starts_at_ns=T0 + k * S, labels=L) for k, L in enumerate(TRICKY)]
        cfg = {"url": am.url, "resend_interval_s": 30, "initial_backoff_s": 0.05, "max_backoff_s": 0.2}
        with AlertService(str(tmp_path / "state"), webhooks=[hook(ours.url, group_by=["..."])],
                          alertmanagers=[cfg], external_url="https://pw.plant.example:8321/",
                          idle_poll_s=0.1) as svc:
            svc.start()
            svc.submit_many(events)
            want = {e.fingerprint for e in events}
            shown = wait_for(lambda: (lambda a: a if len(a) == len(TRICKY) else None)(
                httpx.get(am.url + "/api/v2/alerts", timeout=5).json()))
            assert {a["fingerprint"] for a in shown} == want
            assert {a["fingerprint"] for a in svc.active_alerts()} == want
            assert ours.wait(lambda rs: len(rs) >= len(TRICKY))
            sent = {a["fingerprint"] for r in ours.accepted() for a in r["payload"]["alerts"]}
            assert sent == want
            assert {r["payload"]["externalURL"] for r in ours.accepted()} == {"https://pw.plant.example:8321"}
            assert wait_for(lambda: len({a["fingerprint"] for p in am_hook.payloads for a in p["alerts"]}) == len(want))
            assert {a["fingerprint"] for p in am_hook.payloads for a in p["alerts"]} == want
            by_fp = {a["fingerprint"]: a for a in shown}
            zurich = next(e for e in events if e.labels["site"] == "Zürich-3")
            assert by_fp[zurich.fingerprint]["generatorURL"] == "https://pw.plant.example:8321/actuator/Z%C3%BCrich-3/pump.7"
    finally:
        am.stop()
        am_hook.close()
        ours.close()
