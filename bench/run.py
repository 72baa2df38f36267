"""Forensics throughput and memory, as ratios against a floor measured in the same run.

floor    = read the MCAP and decode every frame, nothing else (one process);
pipeline = `piezowatch forensics` on the same recording (every stage), in one
           process (``--jobs 1``) and as the CLI runs it by default
           (``forensics.default_jobs`` of the file: worker processes sharing the actuators).
bench/matrix.py runs the same on recordings of many shapes; this one also compares memory.

Each measurement runs in its own process so peak RSS is its own; the floor
and the pipelines run in rounds, interleaved, and the fastest run of each
counts (as ``timeit`` does: on a shared machine the slower runs measure
the neighbours, not the code; the ratios of the median runs are printed
beside, to show how much the host moved them). Past ``--repeat`` rounds (5)
the rounds go on, up to ``--max-repeat`` (15), while the last one still
lowered a fastest run by more than 2 %: this host's vCPUs slow down by up to
half for minutes at a time, and the workers need both fast at once, which a
handful of rounds can miss (the floor needs one). The stage
modules (numpy, scipy) are imported before the clock starts and their import
time is printed apart: a fixed start-up cost, not throughput. Memory is
compared between a recording and one 4x as long: streaming means the peak
does not grow with the length (the report's series grow by a few bytes per
window and are the only thing that may). With workers, the peak is that of
the parent or of the largest worker, whichever is larger.

    python bench/run.py [--actuators 6] [--seconds 60] [--repeat 5] [--max-repeat 15]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_recording(path: Path, actuators: int, seconds: float, fs: float = 20_000.0, frame_n: int = 1000) -> int:
    """The simulator's bench fleet recording (``models.sim.bench_fleet``); returns samples written."""
    from piezowatch.ingest.mcap_io import RecordingWriter
    from piezowatch.models.sim import bench_fleet

    with RecordingWriter(path) as w:
        return bench_fleet(w, actuators, seconds, fs, frame_n)


def measure(kind: str, path: str) -> dict:
    from piezowatch.ingest import mcap_io
    from piezowatch.ingest.frame import FrameError, decode
    from piezowatch.monitor.forensics import default_jobs, run_forensics
    from piezowatch.monitor.pipeline import import_stages
    start = time.perf_counter()
    if kind != "floor":
        import_stages()
    import_s = time.perf_counter() - start
    start = time.perf_counter()
    samples = rejected = 0
    if kind == "floor":
        for m in mcap_io.read_messages(path):
            if m.encoding == "pziv1":
                try:
                    samples += decode(m.data).n
                except FrameError:
                    rejected += 1  # the simulator writes none; counted so a codec change shows
    else:
        jobs = 1 if kind == "pipeline" else default_jobs([Path(path)])
        with tempfile.TemporaryDirectory() as out:
            _, report = run_forensics([path], out, jobs=jobs)
        samples = sum(a["samples"] for a in report["actuators"].values())
    seconds = time.perf_counter() - start
    return {"samples": samples, "rejected_frames": rejected, "seconds": seconds, "import_s": import_s,
            "peak_rss_mb": max(resource.getrusage(who).ru_maxrss
                               for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024,
            "jobs": 1 if kind == "floor" else jobs}


def run_child(kind: str, path: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, str(path)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--actuators", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5, help="rounds at least")
    ap.add_argument("--max-repeat", type=int, default=15, help="rounds at most")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(*args.child)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        short, long_ = Path(tmp) / "short.mcap", Path(tmp) / "long.mcap"
        make_recording(short, args.actuators, args.seconds)
        make_recording(long_, args.actuators, 4 * args.seconds)
        runs: dict[str, list[dict]] = {"floor": [], "pipeline": [], "parallel": []}
        rounds = 0
        while True:
            lowered = False   # did this round lower a kind's fastest run by more than 2 %?
            for kind, got in runs.items():
                r = run_child(kind, short)
                lowered |= bool(got) and r["seconds"] < 0.98 * min(x["seconds"] for x in got)
                got.append(r)
            rounds += 1
            if rounds >= max(1, args.repeat) and (not lowered or rounds >= max(args.repeat, args.max_repeat)):
                break
        floor, pipe, par = (min(got, key=lambda r: r["seconds"]) for got in runs.values())
        pipe_long = run_child("pipeline", long_)
        par_long = run_child("parallel", long_)
    rate_floor = floor["samples"] / floor["seconds"]
    rate_pipe = pipe["samples"] / pipe["seconds"]
    rate_par = par["samples"] / par["seconds"]
    print(f"recording: {args.actuators} actuators x {args.seconds:g} s at 20 kHz, {floor['samples']:,} samples per channel")
    print(f"floor (read MCAP + decode):  {rate_floor / 1e6:8.2f} M samples/s"
          + (f"  ({floor['rejected_frames']} frames rejected!)" if floor["rejected_frames"] else ""))
    print(f"forensics, one process:      {rate_pipe / 1e6:8.2f} M samples/s   "
          f"{rate_floor / rate_pipe:6.2f} x the floor")
    print(f"forensics, {par['jobs']} worker(s):      {rate_par / 1e6:8.2f} M samples/s   "
          f"{rate_floor / rate_par:6.2f} x the floor   (budget 3x; the CLI's default)")
    print(f"(fastest of {rounds} runs each; stage modules imported first, in {pipe['import_s']:.2f} s, not counted)")
    if rounds > 1:   # how far a noisy host moves it: the same ratios from the median runs
        med = {kind: statistics.median(r["seconds"] for r in got) for kind, got in runs.items()}
        print(f"ratios of the median runs: one process {med['pipeline'] / med['floor']:.2f} x, "
              f"{par['jobs']} worker(s) {med['parallel'] / med['floor']:.2f} x")
    for name, a, b in (("one process", pipe, pipe_long), (f"{par['jobs']} worker(s)", par, par_long)):
        print(f"peak RSS, {name}, {args.seconds:g} s / {4 * args.seconds:g} s recording: {a['peak_rss_mb']:.0f} / "
              f"{b['peak_rss_mb']:.0f} MB, ratio {b['peak_rss_mb'] / a['peak_rss_mb']:.2f} (4x the data)")


if __name__ == "__main__":
    main()
