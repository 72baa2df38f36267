"""Where a forensics window's time goes: each stage's cost per window, beside the decode floor.

Runs the forensics pipeline in this process on the bench fleet's recording
(``models.sim.bench_fleet``), times every stage of every window, and prints
milliseconds per 0.5 s window and each as a multiple of the floor (reading
the MCAP and decoding the same frames, measured in the same run). The budget
of the whole pipeline is 3x the floor; this says which stage spends it.

    python bench/stages.py [--actuators 4] [--seconds 20]
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

from run import make_recording


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--actuators", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    from piezowatch.ingest import mcap_io
    from piezowatch.ingest.frame import decode
    from piezowatch.monitor import pipeline as pl
    from piezowatch.monitor.forensics import run_forensics

    cost: collections.Counter[str] = collections.Counter()
    windows = 0
    run_stages = pl.ActuatorPipeline._run_stages

    def timed_stages(self, w):
        nonlocal windows
        windows += 1
        for st in self.stages:   # wrap each stage's process once, timing every call
            if not getattr(st, "_timed", False):
                inner = st.process

                def process(window, record, ctx, inner=inner, name=st.name):
                    t = time.perf_counter()
                    inner(window, record, ctx)
                    cost[name] += time.perf_counter() - t
                st.process, st._timed = process, True
        return run_stages(self, w)

    pl.ActuatorPipeline._run_stages = timed_stages
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec.mcap"
        make_recording(rec, args.actuators, args.seconds)
        run_forensics([str(rec)], Path(tmp) / "warm")   # imports and caches, not counted
        cost.clear()
        windows = 0
        t = time.perf_counter()
        for m in mcap_io.read_messages(rec):
            if m.encoding == "pziv1":
                decode(m.data)
        floor_s = time.perf_counter() - t
        t = time.perf_counter()
        run_forensics([str(rec)], Path(tmp) / "out", jobs=1)
        total_s = time.perf_counter() - t
    floor = floor_s / windows
    print(f"{args.actuators} actuators x {args.seconds:g} s, {windows} windows, one process")
    print(f"{'floor (read + decode)':24s} {floor * 1e3:6.2f} ms/window   1.00 x")
    rest = total_s - sum(cost.values())
    for name, s in [*cost.most_common(), ("ingest+windows+report+floor", rest)]:
        print(f"{name:24s} {s / windows * 1e3:6.2f} ms/window {s / windows / floor:6.2f} x")
    print(f"{'whole pipeline':24s} {total_s / windows * 1e3:6.2f} ms/window {total_s / floor_s:6.2f} x   (budget 3x)")


if __name__ == "__main__":
    main()
