"""The dashboard in a real browser: Playwright drives Debian's Chromium against a monitor fed
by simulated actuators over real zenoh on loopback.

It checks that the fleet page shows every simulated actuator, coloured by its worst active
alert, that a chart gains a point within 2 s of the monitor making a window, and that an
ack made in the page shows in GET /api/v1/alerts; no page logs a console error.
Screenshots go to $PIEZOWATCH_SCREENSHOTS (docs/img for the README) or the test's folder."""

from __future__ import annotations

import os
import pathlib
import queue
import shutil
import time

import httpx
import pytest

from piezowatch.models.sim.fleet import Fleet as SimFleet, LiveFleet
from piezowatch.monitor.config import load_config
from piezowatch.monitor.service import Monitor
from test_http_api import free_port

playwright = pytest.importorskip("playwright.sync_api")
CHROMIUM = "/usr/bin/chromium"
pytestmark = [pytest.mark.zenoh,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium absent (make test installs it)")]
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]
TOKEN = "dashboard-test-token"
N = 6


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A monitor and 6 simulated actuators publishing in real time; act-000's wire breaks at 2 s,
    act-001's connection turns intermittent at 3 s."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, overrides={"zenoh": {"listen": [endpoint]},
                                       "state": {"dir": str(tmp_path_factory.mktemp("state"))},
                                       "http": {"listen": "127.0.0.1:0", "token": TOKEN}})
    sim = SimFleet(n=N, seed=7, preset="piezo1", faults=["broken_wire@2", "intermittent_wire@3"], duration_s=300, site="plant",
                   t0_ns=time.time_ns(), impact_rate_hz=0.2)
    m = Monitor(cfg)
    m.start()
    drivers = LiveFleet(sim, connect=[endpoint], speed=1.0)
    drivers.start(300)
    try:
        yield m, [mem.id for mem in sim.members]
    finally:
        drivers.stop()
        drivers.join(30)
        m.stop()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    errors: list[str] = []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page(viewport={"width": 1280, "height": 900})
        pg.on("console", lambda msg: errors.append(f"{msg.type}: {msg.text}") if msg.type == "error" else None)
        pg.on("pageerror", lambda err: errors.append(f"pageerror: {err}"))
        pg.console_errors = errors
        yield pg
        browser.close()


def shots(tmp_path_factory) -> pathlib.Path:
    folder = os.environ.get("PIEZOWATCH_SCREENSHOTS")
    out = pathlib.Path(folder) if folder else tmp_path_factory.getbasetemp() / "screenshots"
    out.mkdir(parents=True, exist_ok=True)
    return out


def wait_until(pred, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if v := pred():
            return v
        time.sleep(0.1)
    return pred()


def test_dashboard_in_a_real_browser(live, page, tmp_path_factory):
    """One test, three pages in order: one monitor, one simulated fleet, one browser (the
    suite runs on 2 workers; split tests could each start their own)."""
    out = shots(tmp_path_factory)
    fleet_page(live, page, out)
    actuator_page(live, page, out)
    alerts_page(live, page, out)
    assert page.console_errors == []


def fleet_page(live, page, out):
    monitor, ids = live
    api = httpx.Client(base_url=monitor.http.url, timeout=10)
    assert wait_until(lambda: any(a["rule"] == "broken_wire" and a["status"] == "firing"
                                  for a in api.get("/api/v1/alerts").json())), "the broken wire never fired"
    page.goto(monitor.http.url + "/")
    page.wait_for_function(f"document.querySelectorAll('.tile').length === {N}", timeout=15_000)
    assert sorted(page.eval_on_selector_all(".tile", "ts => ts.map(t => t.dataset.actuator)")) == ids
    page.wait_for_function("document.querySelector('[data-actuator=\"plant/act-000\"]').dataset.state === 'critical'",
                           timeout=15_000)
    states = dict(page.eval_on_selector_all(".tile", "ts => ts.map(t => [t.dataset.actuator, t.dataset.state])"))
    critical = {f"{a['labels']['site']}/{a['labels']['actuator']}" for a in api.get("/api/v1/alerts").json()
                if a["status"] == "firing" and a["severity"] == "critical"}
    assert {aid for aid, s in states.items() if s == "critical"} == critical == {"plant/act-000"}, states
    shard = page.text_content("[data-actuator='plant/act-001'] .shard")
    assert shard == "shard " + api.get("/api/v1/actuators/plant/act-001").json()["shard"]
    page.wait_for_function("[...document.querySelectorAll('.tile')].every(t => Number(t.dataset.points) >= 4)",
                           timeout=15_000)   # sparklines drawn from history and stream
    page.select_option("#state", "critical")
    assert page.eval_on_selector_all(".tile:not([hidden])", "ts => ts.map(t => t.dataset.actuator)") == ["plant/act-000"]
    page.select_option("#state", "")
    page.select_option("#site", "plant")
    assert len(page.query_selector_all(".tile:not([hidden])")) == N
    page.screenshot(path=str(out / "fleet.png"), full_page=True)
    assert page.console_errors == []


def actuator_page(live, page, out):
    monitor, _ = live
    made: queue.Queue = queue.Queue()
    listener = lambda out: made.put((out.record["t_ns"], time.monotonic())) if (
        out.record is not None and out.actuator_id == "plant/act-001") else None
    page.goto(monitor.http.url + "/actuator/plant/act-001")
    page.wait_for_function("Number(document.querySelector('[data-chart=temp_c]').dataset.points) > 0", timeout=15_000)
    monitor.listeners.append(listener)
    try:
        lags = []
        for _ in range(4):
            t_ns, at = made.get(timeout=10)
            left_ms = max(1, int(2000 - (time.monotonic() - at) * 1000))
            page.wait_for_function(
                f"[...document.querySelectorAll('.chart')].every(c => Number(c.dataset.lastTNs) >= {t_ns})",
                timeout=left_ms)   # raises TimeoutError past 2 s after the window was made
            lags.append(time.monotonic() - at)
    finally:
        monitor.listeners.remove(listener)
    assert max(lags) < 2.0, lags
    print(f"window -> every chart drawn: {[f'{x * 1000:.0f} ms' for x in lags]}")
    assert page.text_content("#facts").count("°C") >= 2
    page.wait_for_timeout(500)
    page.screenshot(path=str(out / "actuator.png"), full_page=True)
    assert page.console_errors == []


def alerts_page(live, page, out):
    monitor, _ = live
    api = httpx.Client(base_url=monitor.http.url, timeout=10)
    page.goto(monitor.http.url + "/alerts")
    fp = next(a["fingerprint"] for a in api.get("/api/v1/alerts").json() if a["rule"] == "broken_wire")
    page.wait_for_selector(f"tr[data-fingerprint='{fp}']")
    page.fill("#token", TOKEN)
    page.click("#token-form button")
    form = f"form[data-ack='{fp}']"
    page.fill(f"{form} input[name=who]", "ana")
    page.fill(f"{form} input[name=comment]", "wire re-soldered, watching")
    page.click(f"{form} button")
    page.wait_for_function(f"document.querySelector(\"tr[data-fingerprint='{fp}'] .acked\").textContent.startsWith('ana')",
                           timeout=10_000)
    acked = next(a for a in api.get("/api/v1/alerts").json() if a["fingerprint"] == fp)
    assert (acked["acked_by"], acked["ack_comment"]) == ("ana", "wire re-soldered, watching")
    # a silence made in the page, with matchers and an expiry
    page.fill("#sil-matchers", 'actuator="act-003", alertname=~"wear|overheating"')
    page.fill("#sil-hours", "1.5")
    page.fill("#sil-by", "ana")
    page.click("#silence-form button")
    page.wait_for_selector("tr[data-silence]")
    sil = api.get("/api/v1/silences").json()[-1]
    assert [(m["name"], m["value"], m["isRegex"]) for m in sil["matchers"]] == [
        ("actuator", "act-003", False), ("alertname", "wear|overheating", True)]
    assert sil["ends_at_ns"] - sil["starts_at_ns"] == 5400 * 10**9 and sil["created_by"] == "ana"
    page.screenshot(path=str(out / "alerts.png"), full_page=True)
    assert page.console_errors == []
