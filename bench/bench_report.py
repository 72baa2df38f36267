"""The forensics outputs' cost, against report.json's on the same report.

Given a report.json (``--report``, e.g. of a one-hour 8-actuator recording) or, by
default, the bench recording's, times in interleaved rounds (fastest of ``--repeat``):

floor   = report.json: orjson dumps and write (what forensics always does);
parquet = ``--export parquet``: the three tables built (pandas) and written (pyarrow);
csv     = ``--export csv``;
html    = report.html rendered (plots included) and written.

Printed: seconds, ratio to the floor, and the size of each file.

    python bench/bench_report.py [--report DIR/report.json] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--report", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import orjson

    from piezowatch.monitor import html_report, tables

    with tempfile.TemporaryDirectory() as tmp:
        if args.report is None:
            from piezowatch.ingest.mcap_io import RecordingWriter
            from piezowatch.models.sim import bench_fleet
            from piezowatch.monitor.forensics import run_forensics
            rec = Path(tmp) / "bench.mcap"
            with RecordingWriter(rec) as w:
                bench_fleet(w, 6, 60.0)
            report = run_forensics([str(rec)], Path(tmp) / "r", jobs=1)[1]
        else:
            report = json.loads(Path(args.report).read_bytes())
        out = Path(tmp) / "out"
        out.mkdir()

        def floor():
            (out / "report.json").write_bytes(orjson.dumps(report, option=orjson.OPT_SERIALIZE_NUMPY))

        kinds = {"report.json (floor)": (floor, ["report.json"]),
                 "--export parquet": (lambda: tables.export(report, out, "parquet"),
                                      ["series.parquet", "events.parquet", "alerts.parquet"]),
                 "--export csv": (lambda: tables.export(report, out, "csv"), ["series.csv", "events.csv", "alerts.csv"]),
                 "report.html": (lambda: (out / "report.html").write_text(html_report.render(report)), ["report.html"])}
        best = {k: float("inf") for k in kinds}
        for _ in range(args.repeat):
            for name, (fn, _) in kinds.items():
                t = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
        windows = sum(len(a["series"]["t_ns"]) for a in report["actuators"].values())
        keys = len(next(iter(report["actuators"].values()))["series"])
        print(f"{len(report['actuators'])} actuators, {windows} windows x {keys} keys, fastest of {args.repeat}:")
        for name, (_, files) in kinds.items():
            size = sum((out / f).stat().st_size for f in files) / 1e6
            print(f"  {name:22s} {best[name]:7.3f} s  x{best[name] / best['report.json (floor)']:6.2f}  {size:7.2f} MB")


if __name__ == "__main__":
    sys.exit(main())
