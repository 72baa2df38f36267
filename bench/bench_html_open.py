"""Time to open report.html in headless Chromium, against a floor measured in the same run.

floor  = a page holding only the inlined plotly.js (what any Plotly page costs to load);
report = the given report.html, until every figure is drawn (body[data-rendered]).

Debian's Chromium through Playwright (executable_path, a fresh profile per run, no network).
Fastest of ``--repeat`` (3), interleaved.

    python bench/bench_html_open.py DIR/report.html [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]


def open_time(path: Path) -> float:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as profile, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=ARGS,
                                                    viewport={"width": 1300, "height": 900})
        try:
            page = ctx.new_page()
            start = time.perf_counter()
            page.goto(path.as_uri(), wait_until="commit")
            page.wait_for_function("document.body && document.body.dataset.rendered !== undefined", timeout=600_000)
            return time.perf_counter() - start
        finally:
            ctx.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("report", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from plotly.offline import get_plotlyjs

    with tempfile.TemporaryDirectory() as tmp:
        floor_page = Path(tmp) / "floor.html"
        floor_page.write_text(f"<!doctype html><html><head><script>{get_plotlyjs()}</script></head>"
                              "<body><script>document.body.dataset.rendered='0'</script></body></html>")
        best = {"floor (plotly.js only)": float("inf"), "report.html": float("inf")}
        for _ in range(args.repeat):
            best["floor (plotly.js only)"] = min(best["floor (plotly.js only)"], open_time(floor_page))
            best["report.html"] = min(best["report.html"], open_time(args.report.resolve()))
    size = args.report.stat().st_size / 1e6
    print(f"{args.report}: {size:.1f} MB; fastest of {args.repeat}:")
    for name, s in best.items():
        print(f"  {name:24s} {s:6.2f} s  x{s / best['floor (plotly.js only)']:.2f}")


if __name__ == "__main__":
    sys.exit(main())
