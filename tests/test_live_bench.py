"""bench/live.py at 200 actuators against ``run --workers 2``: the latency is printed, not asserted.

A timing here would measure the host's neighbours; the bench prints it (docs/deploy.md,
"Measuring the capacity"). What is asserted is what does not depend on the host: the bench
ran the floor and the monitor, every row is complete, the monitor exited 0 after SIGTERM,
and it raised no alert but the scheduled broken wires.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "bench" / "live.py"


@pytest.mark.soak
def test_live_bench_prints_the_latency_at_200_actuators(tmp_path):
    out_json = tmp_path / "live.json"
    run = subprocess.run([sys.executable, str(BENCH), "--actuators", "200", "--workers", "2", "--seconds", "20",
                          "--warmup", "6", "--floor-s", "8", "--json", str(out_json)],
                         capture_output=True, text=True, timeout=600)
    print(run.stdout)                       # the table, for whoever runs make soak
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [line.split() for line in run.stdout.splitlines() if line.split()[:2] == ["200", "2"]]
    assert len(rows) == 1 and rows[0][-1] in ("pass", "FAIL")
    r = json.loads(out_json.read_text())["200,2"]
    assert r["exit"] == 0
    assert r["state_ms"]["n"] > 200 * 2 * 5          # records of every actuator over the measured span
    assert set(r["alerts"]) <= {"broken_wire:firing", "broken_wire:resolved"}
    assert r["alerts"].get("broken_wire:firing", 0) >= 8    # the 8 actuators (1 in 25) whose wire breaks
