"""Forensics on recordings shaped like a plant's: a matrix of frame lengths, fleet sizes, lengths.

Rows: frames of 0.05, 0.1 and 0.5 s; 1, 2, 6 and 50 actuators; one-actuator
files; a one-hour recording (``--hour``; its generation takes minutes, so every
recording is cached under ``$TMPDIR/piezowatch-bench``, keyed by its shape and
the simulator's source, and reruns are cheap). Each recording is the
simulator's bench fleet (``models.sim.bench_fleet``) at 20 kHz.

For each row, each in a fresh process, fastest of ``--repeat``:

- floor: read the MCAP and decode every frame (CPU seconds);
- ``--jobs 1`` and the CLI's default ``--jobs`` (``forensics.default_jobs`` of
  the file): CPU seconds of every process of the run, and wall seconds;
- throughput per core: seconds of recorded data (summed over actuators) per CPU
  second, and the pipeline's CPU time as a multiple of the floor's (the budget:
  3x on every row);
- default vs 1 job: the default's wall time over ``--jobs 1``'s (the budget:
  never above 1; a row whose default is 1 job runs the same thing twice and is
  not run twice);
- start-up, apart: ``exec`` to the first frame of the CLI on the file
  (``bench/startup.py``; the goal is 1 s).

The stage modules are imported before the clock of a run starts (start-up is
its own column). On a shared host run it under an exclusive lock.

    python bench/matrix.py [--rows NAME ...] [--hour] [--repeat 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

FS_HZ = 20_000.0
BUDGET_X_FLOOR = 3.0


@dataclass(frozen=True)
class Row:
    name: str
    actuators: int
    seconds: float
    frame_s: float

    @property
    def frame_n(self) -> int:
        return int(round(self.frame_s * FS_HZ))


ROWS = [
    Row("1 act, 0.05 s frames", 1, 60.0, 0.05),
    Row("1 act, 0.1 s frames", 1, 60.0, 0.1),
    Row("1 act, 0.5 s frames", 1, 60.0, 0.5),
    Row("1 act, 5 s file", 1, 5.0, 0.1),
    Row("2 act, 5 s file", 2, 5.0, 0.1),
    Row("2 act, 0.05 s frames", 2, 30.0, 0.05),
    Row("2 act, 0.1 s frames", 2, 30.0, 0.1),
    Row("2 act, 0.5 s frames", 2, 30.0, 0.5),
    Row("6 act, 0.05 s frames", 6, 20.0, 0.05),
    Row("6 act, 0.1 s frames", 6, 20.0, 0.1),
    Row("6 act, 0.5 s frames", 6, 20.0, 0.5),
    Row("50 act, 0.1 s frames", 50, 4.0, 0.1),
    Row("50 act, 0.5 s frames", 50, 4.0, 0.5),
]
HOUR = Row("1 act, one hour", 1, 3600.0, 0.1)


def cache_dir() -> Path:
    d = Path(tempfile.gettempdir()) / "piezowatch-bench"
    d.mkdir(exist_ok=True)
    return d


def _simulator_hash() -> str:
    """The simulator's source: a change to it makes new recordings."""
    sim = Path(__file__).resolve().parent.parent / "models" / "sim"
    h = hashlib.sha256()
    for p in sorted(sim.glob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def recording(row: Row) -> Path:
    """The row's recording, made once and cached (written to a temporary name, then renamed)."""
    path = cache_dir() / f"fleet-{row.actuators}x{row.seconds:g}s-{row.frame_n}-{_simulator_hash()}.mcap"
    if not path.exists():
        from run import make_recording

        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        make_recording(tmp, row.actuators, row.seconds, FS_HZ, row.frame_n)
        os.replace(tmp, path)
    return path


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (forensics' forked workers)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def measure(kind: str, path: str) -> dict:
    """One run in this (fresh) process: ``floor``, ``jobs1`` or ``default``."""
    from piezowatch.ingest import mcap_io
    from piezowatch.ingest.frame import decode
    from piezowatch.monitor.forensics import default_jobs, run_forensics
    from piezowatch.monitor.pipeline import import_stages

    import_stages()
    jobs = default_jobs([Path(path)]) if kind == "default" else int(kind[4:]) if kind.startswith("jobs") else 1
    cpu, wall = _cpu_s(), time.perf_counter()
    if kind == "floor":
        samples = sum(decode(m.data).n for m in mcap_io.read_messages(path) if m.encoding == "pziv1")
        jobs = 1
    else:
        with tempfile.TemporaryDirectory() as out:
            _, report = run_forensics([path], out, jobs=jobs)
        samples = sum(a["samples"] for a in report["actuators"].values())
    return {"cpu_s": _cpu_s() - cpu, "wall_s": time.perf_counter() - wall, "samples": samples, "jobs": jobs}


def run_child(kind: str, path: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, str(path)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout)


def bench_row(row: Row, repeat: int, default_jobs: int | None = None) -> dict:
    import startup

    path = recording(row)
    runs: dict[str, list[dict]] = {"floor": [], "jobs1": [], "default": []}
    for _ in range(max(1, repeat)):   # interleaved rounds: a slow spell of the host hits all kinds
        for kind, got in runs.items():
            if kind == "default" and got and got[0]["jobs"] == 1:
                continue   # the default is one job: the same run as --jobs 1
            got.append(run_child(f"jobs{default_jobs}" if kind == "default" and default_jobs else kind, path))
    best = {kind: min(got, key=lambda r: r["cpu_s"]) for kind, got in runs.items()}
    best_wall = {kind: min(r["wall_s"] for r in got) for kind, got in runs.items()}
    if best["default"]["jobs"] == 1:
        best["default"], best_wall["default"] = best["jobs1"], best_wall["jobs1"]
    data_s = best["floor"]["samples"] / FS_HZ   # seconds of data, summed over actuators
    first = startup.fastest(path, 2)
    return {"row": asdict(row), "data_s": data_s, "bytes": path.stat().st_size,
            "floor_cpu_s": best["floor"]["cpu_s"],
            "jobs1_cpu_s": best["jobs1"]["cpu_s"], "jobs1_wall_s": best_wall["jobs1"],
            "default_jobs": best["default"]["jobs"], "default_cpu_s": best["default"]["cpu_s"],
            "default_wall_s": best_wall["default"], "first_frame_s": first["first_frame_s"],
            "samples_ok": best["jobs1"]["samples"] == best["floor"]["samples"] == best["default"]["samples"]}


def table(results: list[dict]):
    from rich.table import Table

    t = Table(title=f"forensics per row: CPU time as a multiple of the read-and-decode floor (budget "
                    f"{BUDGET_X_FLOOR:g}x), the default --jobs against --jobs 1 (budget <= 1), start-up apart")
    for col in ("recording", "data s", "floor data s/cpu s", "jobs 1 data s/cpu s", "jobs 1 x floor",
                "default jobs", "default x floor", "default/jobs 1 wall", "first frame s", "budgets"):
        t.add_column(col, justify="left" if col == "recording" else "right", no_wrap=col == "recording")
    for r in results:
        x1 = r["jobs1_cpu_s"] / r["floor_cpu_s"]
        xd = r["default_cpu_s"] / r["floor_cpu_s"]
        wall = r["default_wall_s"] / r["jobs1_wall_s"]
        ok = x1 <= BUDGET_X_FLOOR and xd <= BUDGET_X_FLOOR and (r["default_jobs"] == 1 or wall <= 1.0)
        t.add_row(r["row"]["name"], f"{r['data_s']:.0f}", f"{r['data_s'] / r['floor_cpu_s']:.0f}",
                  f"{r['data_s'] / r['jobs1_cpu_s']:.0f}", f"{x1:.2f}", str(r["default_jobs"]),
                  "=" if r["default_jobs"] == 1 else f"{xd:.2f}",
                  "=" if r["default_jobs"] == 1 else f"{wall:.2f}", f"{r['first_frame_s']:.2f}",
                  ("ok" if ok else "MISSED") + ("" if r["samples_ok"] else " samples differ!"))
    return t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", nargs="*", help="names (or parts of names) of the rows to run")
    ap.add_argument("--hour", action="store_true", help="add the one-hour recording")
    ap.add_argument("--only-hour", action="store_true", help="the one-hour recording alone")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--default-jobs", type=int, help="run this many jobs in the default's column instead of "
                                                     "the CLI's pick (where do workers start to pay?)")
    ap.add_argument("--from-json", nargs="*", help="print the table of saved runs (concatenated)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(*args.child)))
        return
    from rich.console import Console

    if args.from_json:
        results = [r for p in args.from_json for r in json.loads(Path(p).read_text())]
    else:
        rows = [HOUR] if args.only_hour else ROWS + ([HOUR] if args.hour else [])
        if args.rows:
            rows = [r for r in rows if any(s in r.name for s in args.rows)]
        for r in rows:   # recordings first: their making is not a measurement
            recording(r)
        results = [bench_row(r, args.repeat if r is not HOUR else 1, args.default_jobs) for r in rows]
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1))
    Console(width=200).print(table(results))


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    main()
