"""Forensics on a Dask cluster against local workers, on the same machine in one run.

The bench recording (``models.sim.bench_fleet``, ``--actuators`` stacks over
``--seconds``) is analysed, in interleaved rounds, by:

floor  = ``--jobs 1`` (one process);
jobs   = ``--jobs N`` (N local worker processes sharing inflated chunks);
dask   = ``--scheduler`` on a LocalCluster of N worker processes (one thread each),
         started once before the rounds (its start-up is printed apart).

The fastest run of each counts (as ``timeit``); printed are the times, the speed-ups
against the floor and dask against jobs, and whether the three reports are byte-identical.

    python bench/bench_cluster.py [--actuators 6] [--seconds 60] [--workers 2] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuators", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from distributed import LocalCluster

    from piezowatch.ingest.mcap_io import RecordingWriter
    from piezowatch.models.jit import compile_all
    from piezowatch.models.sim import bench_fleet
    from piezowatch.monitor.forensics import run_forensics

    compile_all()
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "bench.mcap"
        with RecordingWriter(rec) as w:
            samples = bench_fleet(w, args.actuators, args.seconds)
        start = time.perf_counter()
        cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, host="127.0.0.1", silence_logs=40)
        print(f"LocalCluster of {args.workers} workers started in {time.perf_counter() - start:.1f} s")
        kinds = {"floor (--jobs 1)": {"jobs": 1}, f"--jobs {args.workers}": {"jobs": args.workers},
                 f"dask ({args.workers} workers)": {"scheduler": cluster.scheduler_address}}
        best = {k: float("inf") for k in kinds}
        reports = {}
        try:
            for _ in range(args.repeat):
                for name, kw in kinds.items():
                    out = Path(tmp) / name.split()[0].strip("-")
                    t = time.perf_counter()
                    run_forensics([str(rec)], out, **kw)
                    best[name] = min(best[name], time.perf_counter() - t)
                    reports[name] = (out / "report.json").read_bytes()
        finally:
            cluster.close()
    floor = best["floor (--jobs 1)"]
    print(f"{args.actuators} actuators x {args.seconds:g} s ({samples / 1e6:.0f} MS per channel), fastest of {args.repeat}:")
    for name, s in best.items():
        print(f"  {name:22s} {s:6.2f} s  {samples / s / 1e6:6.1f} MS/s  x{floor / s:.2f} of the floor")
    jobs, dask = best[f"--jobs {args.workers}"], best[f"dask ({args.workers} workers)"]
    print(f"dask / --jobs {args.workers}: {dask / jobs:.2f}x the time; reports identical: "
          f"{len(set(reports.values())) == 1}")


if __name__ == "__main__":
    sys.exit(main())
