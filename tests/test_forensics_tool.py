"""forensics as a tool: --actuator, --since/--until, the progress bar, the closing summary, usage errors."""

import json
import os
import pty
import subprocess
import sys

import pytest

from piezowatch.monitor.forensics import run_forensics
from piezowatch.monitor.selection import Selection, parse_time

T0 = 1_767_225_600_000_000_000   # the simulator's start: 2026-01-01T00:00:00Z


def cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "piezowatch.monitor.cli", "forensics", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_actuator_glob_and_time_span_select_what_is_analysed(faulty_recording, tmp_path):
    rec = str(faulty_recording[0])
    _, full = run_forensics([rec], tmp_path / "full", jobs=1)
    sel = Selection(("sim/act-00[12]",), parse_time("2026-01-01T00:00:05Z"), T0 + 15_000_000_000)
    status, part = run_forensics([rec], tmp_path / "part", jobs=2, selection=sel)
    assert status == 0 and set(part["actuators"]) == {"sim/act-001", "sim/act-002"}
    for aid, a in part["actuators"].items():
        t = a["series"]["t_ns"]
        assert T0 + 5e9 <= a["series"]["t0_ns"][0] and a["series"]["end_ns"][-1] <= T0 + 15e9
        assert a["frames"] == 10 * 20 and len(t) == 20          # 10 s of 50 ms frames, 0.5 s windows
        assert a["descriptor"] == full["actuators"][aid]["descriptor"]   # the meta before --since still applies
    assert part["filters"] == {"actuators": ["sim/act-00[12]"], "since_ns": T0 + 5_000_000_000, "until_ns": T0 + 15_000_000_000}
    assert part["inputs"] == full["inputs"]                 # the file was read whole, messages counted
    assert "filters" not in full


def test_cli_filters_summary_table_and_usage_errors(faulty_recording, tmp_path):
    rec = str(faulty_recording[0])
    res = cli(rec, "--out", str(tmp_path / "o"), "--actuator", "sim/act-000", "--since", str(T0), "--jobs", "1")
    assert res.returncode == 0, res.stderr
    lines = res.stderr.splitlines()
    assert lines[0].startswith("1 inputs, 1 actuators, 400 frames, 0 bad frames, 1 alerts")
    row = next(line for line in lines if line.startswith("sim/act-000"))
    assert row.split()[:3] == ["sim/act-000", "400", "0"] and "broken_wire" in row
    peak = json.loads((tmp_path / "o" / "report.json").read_text())["actuators"]["sim/act-000"]["series"]["temp_c"]
    assert f"{max(v for v in peak if v is not None):.1f}" in row
    for args, text in ((["--since", "yesterday"], "neither ISO 8601"),
                       (["--since", "2026-01-02T00:00:00Z", "--until", "2026-01-01T00:00:00Z"], "--until must be later"),
                       (["--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], "not both"),
                       (["--export", "xlsx"], "xlsx")):
        res = cli(rec, "--out", str(tmp_path / "u"), *args)
        assert res.returncode == 64 and text in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
        assert len([line for line in res.stderr.splitlines() if text in line]) == 1   # one line says it
    res = cli(rec, "--out", str(tmp_path / "o2"), "--mcap-out", "/proc/nope/x.mcap")
    assert res.returncode == 73 and "Traceback" not in res.stderr and not (tmp_path / "o2" / "report.json").exists()


def test_progress_bar_with_eta_on_a_terminal(faulty_recording, tmp_path):
    """On a terminal (a pty here) forensics draws a rich progress bar with the time left."""
    leader, follower = pty.openpty()
    env = {**os.environ, "COLUMNS": "140", "TERM": "xterm"}
    p = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "forensics", str(faulty_recording[0]),
                          "--out", str(tmp_path / "o"), "--jobs", "1"], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=follower, env=env)
    os.close(follower)
    seen = b""
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:
            break
        if not chunk:
            break
        seen += chunk
    assert p.wait(timeout=180) == 0
    text = seen.decode(errors="replace")
    assert "reading the recordings" in text and "ETA" in text and "MB" in text
    assert "sim/act-002" in text     # the closing table
