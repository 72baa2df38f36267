"""Where a forensics window's time goes: each stage's cost per window, beside the decode floor.

Runs the forensics pipeline in this process on the bench fleet's recording
(``models.sim.bench_fleet``), times every stage of every window, and prints
milliseconds per 0.5 s window and each as a multiple of the floor (reading
the MCAP and decoding the same frames, measured in the same run). The budget
of the whole pipeline is 3x the floor; this says which stage spends it.

Times are this process's CPU time (everything here runs in it), so a busy
neighbour on a shared machine moves them less than wall time; the floor and
the pipeline run ``--repeat`` times and the fastest of each counts, per stage.

    python bench/stages.py [--actuators 4] [--seconds 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

from run import make_recording

clock = time.process_time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--actuators", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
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
                    t = clock()
                    inner(window, record, ctx)
                    cost[name] += clock() - t
                st.process, st._timed = process, True
        return run_stages(self, w)

    pl.ActuatorPipeline._run_stages = timed_stages
    best: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec.mcap"
        make_recording(rec, args.actuators, args.seconds)
        run_forensics([str(rec)], Path(tmp) / "warm")   # imports and caches, not counted
        for _ in range(max(1, args.repeat)):
            cost.clear()
            windows = 0
            t = clock()
            for m in mcap_io.read_messages(rec):
                if m.encoding == "pziv1":
                    decode(m.data)
            floor_s = clock() - t
            t = clock()
            run_forensics([str(rec)], Path(tmp) / "out", jobs=1)
            total_s = clock() - t
            run = {"floor": floor_s, "total": total_s, **cost,
                   "ingest+windows+report+floor": total_s - sum(cost.values())}
            best = {k: min(v, best.get(k, v)) for k, v in run.items()}
    floor = best.pop("floor") / windows
    total = best.pop("total") / windows
    rest = best.pop("ingest+windows+report+floor") / windows
    print(f"{args.actuators} actuators x {args.seconds:g} s, {windows} windows, one process, "
          f"CPU time, fastest of {max(1, args.repeat)}")
    print(f"{'floor (read + decode)':28s} {floor * 1e3:6.3f} ms/window   1.00 x")
    for name, s in sorted(best.items(), key=lambda kv: -kv[1]):
        print(f"{name:28s} {s / windows * 1e3:6.3f} ms/window {s / windows / floor:6.2f} x")
    print(f"{'ingest+windows+report+floor':28s} {rest * 1e3:6.3f} ms/window {rest / floor:6.2f} x")
    print(f"{'whole pipeline':28s} {total * 1e3:6.3f} ms/window {total / floor:6.2f} x   (budget 3x)")


if __name__ == "__main__":
    main()
