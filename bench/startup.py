"""Start-up of ``piezowatch forensics``: the wall time from ``exec`` to its first frame.

A child process is started the way a shell starts the CLI (a fresh interpreter
running ``piezowatch.monitor.cli:main``), with one probe: the first call of
``ActuatorPipeline.on_bytes`` (the first IV frame handed to decode) writes the
monotonic clock, which is system-wide, so the parent subtracts the moment it
called ``exec``. Also measured: the first window's record (the stages'
first call), and the whole run. The import breakdown (``--imports``) is
``python -X importtime`` of the same command, the slowest top-level modules.

The goal is the first frame within 1 s of ``exec`` (issue: Start-up).

Children run with Python's bytecode cache on, as an installed package does, whatever
``PYTHONDONTWRITEBYTECODE`` this shell sets.

    python bench/startup.py [--actuators 2] [--seconds 5] [--repeat 5] [--jobs N] [--imports]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROBE_ENV = "PIEZOWATCH_BENCH_STARTUP_PROBE"


def _child(probe_path: str, argv: list[str]) -> None:
    """The CLI with the probe: the moments of the first frame and the first record."""
    from piezowatch.monitor import cli, pipeline

    marks: dict[str, float] = {}
    on_bytes, run_stages = pipeline.ActuatorPipeline.on_bytes, pipeline.ActuatorPipeline._run_stages

    def first_frame(self, payload):
        marks.setdefault("first_frame", time.monotonic())
        return on_bytes(self, payload)

    def first_record(self, w):
        out = run_stages(self, w)
        marks.setdefault("first_record", time.monotonic())
        return out

    pipeline.ActuatorPipeline.on_bytes = first_frame
    pipeline.ActuatorPipeline._run_stages = first_record
    try:
        cli.main(argv)
    finally:
        marks["end"] = time.monotonic()
        Path(probe_path).write_text(json.dumps(marks))


def child_env() -> dict[str, str]:
    """The child's environment, with bytecode caching as an installed package runs (pip
    compiles a wheel's modules; an editable install's are cached on first import)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def measure(path: Path, jobs: int | None = None) -> dict[str, float]:
    """Seconds from ``exec`` to the first frame, the first record and the exit, one run."""
    env = child_env()
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "probe.json"
        argv = ["forensics", str(path), "--out", str(Path(tmp) / "out"), "--no-progress"]
        argv += ["--jobs", str(jobs)] if jobs else []
        t0 = time.monotonic()
        subprocess.run([sys.executable, __file__, "--child", str(probe), *argv], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        done = time.monotonic()
        marks = json.loads(probe.read_text())
    return {"first_frame_s": marks["first_frame"] - t0, "first_record_s": marks["first_record"] - t0,
            "exit_s": done - t0}


def fastest(path: Path, repeat: int, jobs: int | None = None) -> dict[str, float]:
    """The fastest of ``repeat`` runs, per mark (a busy neighbour only ever adds time); a
    first run, not counted, leaves the bytecode cache filled."""
    measure(path, jobs)
    runs = [measure(path, jobs) for _ in range(max(1, repeat))]
    best = {k: min(r[k] for r in runs) for k in runs[0]}
    best["median_first_frame_s"] = statistics.median(r["first_frame_s"] for r in runs)
    return best


def imports(path: Path, top: int = 12) -> list[tuple[str, float]]:
    """``python -X importtime`` of the command: the slowest top-level imports (seconds)."""
    with tempfile.TemporaryDirectory() as tmp:
        err = subprocess.run([sys.executable, "-X", "importtime", "-m", "piezowatch.monitor.cli", "forensics",
                              str(path), "--out", str(Path(tmp) / "out"), "--no-progress", "--jobs", "1"],
                             check=True, capture_output=True, text=True, env=child_env()).stderr
    rows = []
    for line in err.splitlines():
        if line.startswith("import time:") and not line.rstrip().endswith("imported package"):
            _, cumulative, name = line.split("|")
            if not name[1:].startswith(" "):   # a top-level import, not one it made
                rows.append((name.strip(), int(cumulative) / 1e6))
    return sorted(rows, key=lambda r: -r[1])[:top]


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        _child(sys.argv[2], sys.argv[3:])
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--actuators", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=None, help="default: the CLI's")
    ap.add_argument("--imports", action="store_true", help="also the slowest top-level imports")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).parent))
    from run import make_recording

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec.mcap"
        make_recording(rec, args.actuators, args.seconds)
        t = time.perf_counter()
        from piezowatch.ingest import mcap_io
        from piezowatch.ingest.frame import decode
        for m in mcap_io.read_messages(rec):
            if m.encoding == "pziv1":
                decode(m.data)
        read_s = time.perf_counter() - t
        best = fastest(rec, args.repeat, args.jobs)
        top = imports(rec) if args.imports else []
    print(f"piezowatch forensics on {args.actuators} actuators x {args.seconds:g} s "
          f"(jobs: {args.jobs or 'default'}), fastest of {args.repeat}:")
    print(f"  exec -> first frame   {best['first_frame_s']:6.3f} s   (goal 1 s; median "
          f"{best['median_first_frame_s']:.3f} s)")
    print(f"  exec -> first record  {best['first_record_s']:6.3f} s")
    print(f"  exec -> exit          {best['exit_s']:6.3f} s   (reading and decoding it in a warm "
          f"process: {read_s:.3f} s)")

    for name, s in top:
        print(f"  import {name:40s} {s * 1e3:7.1f} ms (under -X importtime)")


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    main()
