"""Where a forensics window's time goes: each stage's cost per window, beside the decode floor.

Runs the forensics pipeline in this process on the bench fleet's recording
(``models.sim.bench_fleet``), times every stage of every window, and prints
milliseconds per 0.5 s window, each as a multiple of the floor (reading the
MCAP and decoding the same frames, measured in the same run) and as its share
of the whole pipeline (features, state, insulation, stroke, faults, wear,
impacts, compensation, rules; the rest is ingest, windowing and the report).
The budget of the whole pipeline is 3x the floor; this says which stage spends
it, and a stage over a tenth of it is the only place a compiled kernel may go.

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

from rich.console import Console
from rich.table import Table
from run import make_recording

clock = time.process_time
KERNEL_SHARE = 0.10   # DEVELOPERS.md: a compiled kernel only for a stage over a tenth of the pipeline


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

                def process(window, inputs, ctx, inner=inner, name=st.name):
                    t = clock()
                    product = inner(window, inputs, ctx)
                    cost[name] += clock() - t
                    return product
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
    table = Table(title=f"{args.actuators} actuators x {args.seconds:g} s, {windows} windows of 0.5 s, one "
                        f"process, CPU time, fastest of {max(1, args.repeat)}; a stage over "
                        f"{KERNEL_SHARE:.0%} of the pipeline is where a compiled kernel may pay")
    for col in ("stage", "ms/window", "x floor", "share of pipeline"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    table.add_row("floor (read + decode)", f"{floor * 1e3:.3f}", "1.00", "")
    for name, s in sorted(best.items(), key=lambda kv: -kv[1]):
        share = s / windows / total
        table.add_row(name, f"{s / windows * 1e3:.3f}", f"{s / windows / floor:.2f}",
                      f"{share:.1%}" + (" >" if share > KERNEL_SHARE else ""))
    table.add_row("ingest+windows+report+floor", f"{rest * 1e3:.3f}", f"{rest / floor:.2f}", f"{rest / total:.1%}")
    table.add_row("whole pipeline", f"{total * 1e3:.3f}", f"{total / floor:.2f} (budget 3)", "100%")
    Console(width=160).print(table)

if __name__ == "__main__":
    main()
