"""Push to a real Prometheus Alertmanager (Debian prometheus-alertmanager),
started on loopback by the test with a temp config and storage path."""

from __future__ import annotations

import shutil
import subprocess
import time

import httpx
import pytest

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.payload import rfc3339_ns
from test_alerts_support import S, T0, event, free_port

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
    def __init__(self, tmp_path, port):
        tmp_path.mkdir(parents=True, exist_ok=True)
        (tmp_path / "am.yml").write_text(CONFIG)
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
