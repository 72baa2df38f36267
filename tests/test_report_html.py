"""report.html: one self-contained file a person reads first, opened in real headless Chromium."""

import json
import os
import time

import numpy as np
import pytest

from piezowatch.monitor import html_plots, summary
from piezowatch.monitor.forensics import run_forensics
from piezowatch.monitor.html_report import render

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run"]


def test_summaries_skip_implausible_windows_and_non_physical_values():
    s = {"t_ns": [1, 2, 3, 4], "temp_c": [30.0, 95.0, 31.0, 20.0], "temp_implausible": [0.0, 1.0, 0.0, 0.0],
         "temp_measured": [1.0, 1.0, 1.0, 0.0], "capacitance_f": [2.5e-6, 2.6e-6, -4.7e-11, 2.8e-12],
         "tan_delta": [0.02, -3.4, 0.03, None]}
    assert summary.summarise(s, "temp_c") == (30.0, 31.0, 31.0)       # 95 (held) and 20 (unmeasured) left out
    lo, hi, last = summary.summarise(s, "capacitance_f")
    assert lo > 0 and (lo, hi, last) == (2.8e-12, 2.6e-6, 2.8e-12)   # never the -4.7e-11 F of a broken wire
    assert summary.summarise(s, "tan_delta") == (0.02, 0.03, 0.03)
    page = render({"inputs": [], "actuators": {"s/a": {"frames": 4, "bad_frames": 0, "bad_by_reason": {},
                                                     "series": s, "events": [], "alerts": []}}})
    assert "-4.7e-11" not in page and "95.000" not in page


def test_decimation_keeps_spikes_and_bounds_points():
    t = np.arange(7200) * 500.0            # an hour of 0.5 s windows, ms
    x = np.zeros(7200)
    x[3333] = 7.0
    td, cols = html_plots.decimate(t, {"x": x})
    assert len(td) <= html_plots.MAX_POINTS and cols["x"].max() == 7.0 and td[0] == 0 and td[-1] == t[-1]


@pytest.fixture(scope="module")
def report_dir(faulty_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("html")
    status, report = run_forensics([str(faulty_recording[0])], out, jobs=1)
    assert status == 0
    from conftest import validate_reports
    assert validate_reports(out) == 1
    return out, report


def test_page_is_self_contained_and_holds_every_actuator(report_dir):
    out, report = report_dir
    page = (out / "report.html").read_text()
    assert "<script src" not in page and "<link" not in page and "@import" not in page
    figs = json.loads(page.split("<script type='application/json' id='piezowatch-figures'>")[1].split("</script>")[0])
    assert set(report["actuators"]) == {f"sim/act-00{k}" for k in range(3)}
    for k, aid in enumerate(report["actuators"]):
        assert f"data-actuator='{aid}'" in page
        titles = [a["text"] for a in figs[f"plot-{k}"]["layout"]["annotations"]]
        assert "<b>Temperature</b>" in titles and "<b>Drive</b>" in titles and "<b>Capacitance and loss</b>" in titles
    assert "<b>Alerts</b>" in [a["text"] for a in figs["plot-0"]["layout"]["annotations"]]   # the broken wire
    assert any(t["mode"] == "markers" and "size" in t.get("marker", {}) for t in figs["plot-2"]["data"])   # impacts


@pytest.mark.xdist_group("cpu-heavy")   # not beside the real-time loop tests (tests/test_compensation_e2e.py)
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed (make test installs it)")
def test_report_renders_in_headless_chromium_without_errors_or_network(report_dir, tmp_path):
    from playwright.sync_api import sync_playwright

    out, report = report_dir
    errors, requests = [], []
    with sync_playwright() as pw:
        browser = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                        args=LAUNCH_ARGS, viewport={"width": 1300, "height": 900})
        try:
            page = browser.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            start = time.perf_counter()
            page.goto((out / "report.html").as_uri(), wait_until="commit")
            page.wait_for_function("document.body && document.body.dataset.rendered !== undefined", timeout=240_000)
            opened_s = time.perf_counter() - start
            drawn = page.evaluate("""() => [...document.querySelectorAll('.piezowatch-plot')].map(d => [
                d.dataset.actuator, d.dataset.rendered || '', d.querySelectorAll('.subplot').length,
                d.querySelectorAll('.scatterlayer .trace path.js-line, .scatterlayer .trace path.point').length])""")
            shot = tmp_path / "report.png"
            page.screenshot(path=str(shot), full_page=False)
        finally:
            browser.close()
    assert errors == [], errors
    assert [u for u in requests if not u.startswith("file://")] == []
    by_actuator = {aid: (rendered, rows, marks) for aid, rendered, rows, marks in drawn if aid}
    assert set(by_actuator) == set(report["actuators"])
    for aid, (rendered, rows, marks) in by_actuator.items():
        assert rendered == "1" and rows >= 5 and marks > 0, (aid, rows, marks)
    assert shot.stat().st_size > 20_000
    print(f"report.html {(out / 'report.html').stat().st_size / 1e6:.1f} MB rendered in {opened_s:.1f} s")
