"""deploy/grafana and deploy/prometheus, ready to load: the Grafana board's structure and
queries, promtool on the scrape config and rules (with the rules' unit tests), and a real
Prometheus (Debian's) scraping a real monitor, answering every query of the board."""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import subprocess
import time

import httpx
import pytest

from piezowatch.monitor import metric_names as mn
from piezowatch.monitor.config import load_config
from piezowatch.monitor.service import Monitor
from test_http_api import frame, free_port

REPO = pathlib.Path(__file__).resolve().parent.parent
GRAFANA = REPO / "deploy" / "grafana" / "piezowatch.json"
PROM = REPO / "deploy" / "prometheus"
PROMTOOL, PROMETHEUS = shutil.which("promtool"), shutil.which("prometheus")
need_prometheus = pytest.mark.skipif(PROMTOOL is None or PROMETHEUS is None,
                                     reason="Debian's prometheus absent (deploy/setup-system.sh installs it)")
MONITOR_WIDE = {"piezowatch_build_info", "piezowatch_messages_total", "piezowatch_frames_total",
                "piezowatch_samples_total", "piezowatch_bad_frames_total", "piezowatch_bad_meta_total",
                "piezowatch_receive_queue_messages", "piezowatch_last_window_timestamp_seconds", "piezowatch_alerts",
                "piezowatch_outbox_notifications", "piezowatch_delivery_attempts_total",
                "piezowatch_delivery_failures_total", "piezowatch_delivery_latency_seconds_bucket"}


def board() -> dict:
    return json.loads(GRAFANA.read_text(encoding="utf-8"))


def panels(d: dict) -> list[dict]:
    out = []
    for p in d["panels"]:
        out.append(p)
        out += p.get("panels", [])
    return out


def exprs(d: dict) -> list[str]:
    return [t["expr"] for p in panels(d) for t in p.get("targets", [])]


def recorded() -> set[str]:
    return set(re.findall(r"record:\s*(\S+)", (PROM / "piezowatch.rules.yml").read_text()))


def known_names() -> set[str]:
    actuator = {m.name for m in list(mn.ESTIMATES.values()) + list(mn.LIMITS.values())}
    sigmas = {mn.metric_for(k.replace("_c", "_sigma_c", 1)).name for k in ("temp_rise_c",)}
    return actuator | sigmas | MONITOR_WIDE | recorded() | {"up"}


def test_grafana_board_structure():
    d = board()
    assert d["title"] and d["uid"] and isinstance(d["schemaVersion"], int) and d["schemaVersion"] >= 36
    variables = {v["name"]: v for v in d["templating"]["list"]}
    assert {"datasource", "site", "actuator"} <= set(variables)
    assert variables["datasource"]["type"] == "datasource" and variables["datasource"]["query"] == "prometheus"
    all_panels = panels(d)
    ids = [p["id"] for p in all_panels]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for p in all_panels:
        g = p["gridPos"]
        assert all(isinstance(g[k], int) for k in "xywh") and 0 <= g["x"] and g["x"] + g["w"] <= 24, p["title"]
        if p["type"] == "row":
            continue
        assert p["type"] in {"stat", "timeseries", "bargauge", "table", "gauge"}, p["type"]
        assert p["datasource"]["uid"] == "${datasource}" and p["targets"], p["title"]
        refs = [t["refId"] for t in p["targets"]]
        assert len(refs) == len(set(refs)), p["title"]
    rows = [p["title"] for p in all_panels if p["type"] == "row"]
    assert rows[0] == "Fleet overview" and "$actuator" in rows[1]
    drill = [p for p in all_panels if p["gridPos"]["y"] > next(r["gridPos"]["y"] for r in all_panels
                                                             if r["type"] == "row" and "$actuator" in r["title"])]
    for p in drill:   # the drill-down follows the variable
        assert all('actuator="$actuator"' in t["expr"] for t in p["targets"]), p["title"]
    # every series queried is one piezowatch exports (or a recording rule of deploy/prometheus)
    names = known_names()
    for e in exprs(d):
        used = set(re.findall(r"\b(piezowatch[:_][a-z0-9_:]+)", e))
        assert used and used <= names, f"{e}: unknown {used - names}"
    for v in ("site", "actuator"):
        assert any(f"${v}" in e for e in exprs(d))


@need_prometheus
def test_promtool_checks_the_config_and_rules_and_runs_their_tests():
    for args in (["check", "config", "prometheus.yml"], ["check", "rules", "--lint=all", "piezowatch.rules.yml"],
                 ["test", "rules", "piezowatch.rules.test.yml"]):
        r = subprocess.run([PROMTOOL, *args], cwd=PROM, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "SUCCESS" in r.stdout + r.stderr


@need_prometheus
@pytest.mark.zenoh
def test_a_real_prometheus_scrapes_the_monitor_and_answers_the_boards_queries(tmp_path):
    cfg = load_config(None, listen=[f"tcp/127.0.0.1:{free_port()}"],
                      overrides={"state": {"dir": str(tmp_path / "state")}, "http": {"listen": "127.0.0.1:0"}})
    with Monitor(cfg) as m:
        m.handle("piezo/s1/a1/meta", json.dumps({"actuator": "a1", "max_temp_c": 80}).encode(), time.time_ns())
        for seq in range(40):    # 4 s of a 1 µF stack at 100 V, 50 Hz: seven windows
            m.handle("piezo/s1/a1/iv", frame(seq), time.time_ns())
        conf = (PROM / "prometheus.yml").read_text().replace("127.0.0.1:8321", f"127.0.0.1:{m.http.port}")
        conf = conf.replace("scrape_interval: 5s", "scrape_interval: 1s").replace("evaluation_interval: 5s",
                                                                                 "evaluation_interval: 1s")
        (tmp_path / "prometheus.yml").write_text(conf)
        shutil.copy(PROM / "piezowatch.rules.yml", tmp_path)
        port = free_port()
        log = open(tmp_path / "prometheus.log", "wb")
        p = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                              f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address=127.0.0.1:{port}"],
                             stdout=log, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}/api/v1/query"
        try:
            def query(expr: str) -> list:
                r = httpx.get(url, params={"query": expr}, timeout=5).json()
                assert r["status"] == "success", (expr, r)
                return r["data"]["result"]

            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:   # ready (it answers 503 while it starts), then scraped
                assert p.poll() is None, (tmp_path / "prometheus.log").read_text()[-2000:]
                try:
                    ready = httpx.get(f"http://127.0.0.1:{port}/-/ready", timeout=5).status_code == 200
                except httpx.HTTPError:
                    ready = False
                if ready and query('piezowatch_actuator_temperature_celsius{actuator="a1"}') \
                        and query("piezowatch:frames:rate1m"):
                    break
                time.sleep(0.5)
            empty = []
            for e in exprs(board()):
                if not query(e.replace("$site", "s1").replace("$actuator", "a1")):
                    empty.append(e)
            assert query('up{job="piezowatch"}')[0]["value"][1] == "1"
        finally:
            p.terminate()
            p.wait(20)
            log.close()
    # what a healthy actuator without alerts, deliveries or an uncertainty estimate cannot have
    allowed_empty = ("sigma", "time_to_max", "remaining_life", "piezowatch_alerts", "delivery_latency",
                     "bad_frames")
    unexpected = [e for e in empty if not any(a in e for a in allowed_empty)]
    assert unexpected == [], unexpected
    assert len(empty) < len(exprs(board())) / 2
