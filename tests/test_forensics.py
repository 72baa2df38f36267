"""`piezowatch forensics` on recordings made by an independent MCAP writer (the mcap library's own),
frames packed by hand with struct, and the contract's malformed vectors mixed in."""

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from piezowatch.monitor.forensics import run_forensics

VECTORS = Path(__file__).resolve().parent / "data" / "frames.jsonl"  # the contract's frame vectors, as published
FS = 10_000.0
T0 = 1_760_000_000_000_000_000


def pack_frame(seq, t0_ns, v, i):
    """PZIV v1 by hand, straight from docs/contract.md: IV frames (not piezowatch's encoder)."""
    n = len(v)
    return struct.pack("<4sBBHQqdII", b"PZIV", 1, 0, 3, seq, t0_ns, FS, n, 0) + \
        struct.pack(f"<{n}f", *v) + struct.pack(f"<{n}f", *i)


def independent_recording(path, actuators=("a1", "a2"), frames=40, n=500, bad=()):
    t = np.arange(frames * n) / FS
    v = 50 + 50 * np.sin(2 * np.pi * 100 * t)
    i = 1e-6 * np.gradient(v, 1 / FS)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="independent")
        chans = {}
        for a in actuators:
            chans[a] = w.register_channel(topic=f"/piezo/plant/{a}/iv", message_encoding="pziv1", schema_id=0)
            meta = w.register_channel(topic=f"/piezo/plant/{a}/meta", message_encoding="json", schema_id=0)
            w.add_message(meta, log_time=T0, publish_time=T0, data=json.dumps({"actuator": a, "max_temp_c": 90}).encode())
        for k in range(frames):
            t0 = T0 + k * n * 100_000
            for a in actuators:
                w.add_message(chans[a], log_time=t0, publish_time=t0 + 1000,
                              data=pack_frame(k, t0, v[k * n:(k + 1) * n], i[k * n:(k + 1) * n]))
        for buf in bad:
            w.add_message(chans[actuators[0]], log_time=T0 + frames * n * 100_000, publish_time=0, data=buf)
        w.finish()


def bad_vectors():
    rows = [json.loads(line) for line in VECTORS.read_text().splitlines() if line.strip()]
    return [(bytes.fromhex(r["hex"]), r["expect"]["reason"]) for r in rows if not r["expect"]["valid"]]


def test_every_frame_reported_and_every_bad_one_counted_by_reason(tmp_path):
    bad = bad_vectors()
    independent_recording(tmp_path / "rec.mcap", bad=[b for b, _ in bad])
    status, report = run_forensics([str(tmp_path / "rec.mcap")], tmp_path / "out")
    assert status == 0
    a1, a2 = report["actuators"]["plant/a1"], report["actuators"]["plant/a2"]
    assert a1["frames"] == a2["frames"] == 40
    expected = {}
    for _, reason in bad:
        expected[reason] = expected.get(reason, 0) + 1
    assert a1["bad_by_reason"] == expected and a1["bad_frames"] == len(bad)
    assert a2["bad_frames"] == 0
    assert a1["descriptor"]["max_temp_c"] == 90.0
    assert sum(a1["series"]["n_samples"]) == 40 * 500
    on_disk = json.loads((tmp_path / "out" / "report.json").read_text())
    assert on_disk["actuators"]["plant/a1"]["frames"] == 40
    html = (tmp_path / "out" / "report.html").read_text()
    assert "plant/a1" in html and "non_finite: 2" in html


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "piezowatch.monitor.cli", "forensics", *args],
                          capture_output=True, text=True, timeout=120)


def test_exit_statuses(tmp_path):
    good = tmp_path / "good.mcap"
    independent_recording(good)
    assert run_cli(str(good), "--out", str(tmp_path / "o1")).returncode == 0

    cut = tmp_path / "cut.mcap"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = run_cli(str(good), str(cut), "--out", str(tmp_path / "o2"))
    assert res.returncode == 3, res.stderr
    rep = json.loads((tmp_path / "o2" / "report.json").read_text())
    cut_in = [i for i in rep["inputs"] if i["path"].endswith("cut.mcap")][0]
    assert cut_in["cut_short"] and cut_in["messages"] > 0

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(5000))
    res = run_cli(str(junk), str(tmp_path / "missing-*.mcap"), "--out", str(tmp_path / "o3"))
    assert res.returncode == 2, res.stderr
    assert (tmp_path / "o3" / "report.json").exists()


def test_folders_and_globs_and_several_files_merge_per_actuator(tmp_path):
    (tmp_path / "d").mkdir()
    independent_recording(tmp_path / "d" / "r1.mcap", actuators=("x",), frames=10)
    independent_recording(tmp_path / "d" / "r2.mcap", actuators=("y",), frames=12)
    status, report = run_forensics([str(tmp_path / "d")], tmp_path / "o")
    assert status == 0 and {k: v["frames"] for k, v in report["actuators"].items()} == {"plant/x": 10, "plant/y": 12}
    status, report = run_forensics([str(tmp_path / "d" / "r*.mcap")], tmp_path / "o")
    assert len(report["inputs"]) == 2


def test_meta_with_nan_is_bad_meta_and_the_report_is_still_written(tmp_path):
    # Python's json reads NaN/Infinity; kept in the descriptor they made report.json
    # (allow_nan=False) raise at the very end of the run.
    path = tmp_path / "rec.mcap"
    independent_recording(path, actuators=("a1",), frames=4)
    with open(tmp_path / "nan.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="", library="independent")
        meta = w.register_channel(topic="/piezo/plant/a1/meta", message_encoding="json", schema_id=0)
        for k, text in enumerate([b'{"actuator": "a1", "max_temp_c": NaN}',
                                  b'{"actuator": "a1", "colour": Infinity}',
                                  b'{"actuator": "a1", "curie_c": 1e999}']):
            w.add_message(meta, log_time=T0 + 10**9 + k, publish_time=0, data=text)
        w.finish()
    status, report = run_forensics([str(path), str(tmp_path / "nan.mcap")], tmp_path / "out")
    assert status == 0
    assert report["bad_meta"] == 3
    a1 = report["actuators"]["plant/a1"]
    assert a1["descriptor"]["max_temp_c"] == 90.0 and "colour" not in a1["descriptor"]
    on_disk = json.loads((tmp_path / "out" / "report.json").read_text())
    assert on_disk["actuators"]["plant/a1"]["frames"] == 4


class _Boom:
    """A stage with a bug: raises on the third window it sees."""

    name = "boom"
    requires: tuple = ()
    provides = None

    def __init__(self):
        self.seen = 0

    def process(self, window, inputs, ctx):
        self.seen += 1
        if self.seen == 3:
            raise RuntimeError("stage bug")

    def to_dict(self):
        return {"seen": self.seen}

    def load(self, state):
        self.seen = state["seen"]


def test_a_stage_raising_is_counted_and_the_run_goes_on(tmp_path):
    from piezowatch.monitor.pipeline import Fleet
    independent_recording(tmp_path / "rec.mcap", actuators=("a1",), frames=40)  # 2 s: 4 windows of 0.5 s
    fleet = Fleet(stage_names=["features"])
    fleet.pipeline("plant", "a1").stages.append(_Boom())
    status, report = run_forensics([str(tmp_path / "rec.mcap")], tmp_path / "out", fleet=fleet)
    assert status == 0
    assert report["processing_errors"] == 1
    a1 = report["actuators"]["plant/a1"]
    assert a1["frames"] == 40
    assert len(a1["series"]["t_ns"]) == 3  # the window the stage raised on is lost, the others kept
    assert json.loads((tmp_path / "out" / "report.json").read_text())["processing_errors"] == 1


def test_worker_processes_give_the_single_process_report(tmp_path):
    """--jobs shares the actuators among processes; each still sees all its messages in order,
    so the report (series, events, alerts, counters) is the one a single process writes."""
    from piezowatch.ingest.mcap_io import RecordingWriter
    from piezowatch.models.sim.fleet import Fleet as SimFleet

    sim = SimFleet(5, seed=4, duration_s=6.0, site="plant", sample_rate_hz=20_000.0, frame_samples=1000,
                   faults=["breakdown", "broken_wire"])
    sim.members[-1].sim.impact_rate_hz = 2.0
    with RecordingWriter(tmp_path / "a.mcap") as w:
        sim.write_to(w, 6.0)
        w.write_json("piezo/plant/a9/meta", {"capacitance_f": "junk"}, T0, T0)  # bad meta, own actuator
        w.write_json("elsewhere/x", {"other": 1}, T0, T0)                      # not an actuator's topic
        for buf, _ in bad_vectors():
            w.write_iv("piezo/plant/a0/iv", buf, T0, T0)
    independent_recording(tmp_path / "b.mcap", actuators=("b1", "b2", "b3"))
    data = (tmp_path / "b.mcap").read_bytes()
    (tmp_path / "b.mcap").write_bytes(data[: len(data) * 2 // 3])            # cut short
    paths = [str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap"), str(tmp_path / "missing*.mcap")]
    one = run_forensics(paths, tmp_path / "one", jobs=1)
    two = run_forensics(paths, tmp_path / "two", jobs=2)
    three = run_forensics(paths, tmp_path / "three", jobs=3)
    assert one[0] == 3
    rep = one[1]
    assert len(rep["actuators"]) == 9 and rep["bad_meta"] == 1 and rep["other_messages"] == 1
    assert sum(len(a["events"]) for a in rep["actuators"].values()) > 0
    assert sum(len(a["alerts"]) for a in rep["actuators"].values()) >= 1
    assert sum(a["bad_frames"] for a in rep["actuators"].values()) == len(bad_vectors())
    assert two == one and three == one
    assert (tmp_path / "two" / "report.json").read_bytes() == (tmp_path / "one" / "report.json").read_bytes()
    # Each worker's share: disjoint, together everything; messages of no actuator counted once.
    from pathlib import Path as P
    from piezowatch.monitor.forensics import _analyse
    files = [P(p) for p in paths[:2]]
    from piezowatch.monitor.forensics import Job
    shares = [_analyse(files, Job(), k, 2, lambda reports: None)[1] for k in range(2)]
    a0, a1 = set(shares[0]["actuators"]), set(shares[1]["actuators"])
    assert a0 and a1 and not a0 & a1 and a0 | a1 == set(rep["actuators"])
    assert (shares[0]["other_messages"], shares[1]["other_messages"]) == (1, 0)


def test_a_worker_that_dies_is_an_error_not_a_hang(tmp_path, monkeypatch):
    """A worker process killed mid-run (here: a forked one exits at its first actuator message)
    makes run_forensics raise, naming the exit code; it does not hang or return a partial report."""
    from piezowatch.monitor import forensics

    independent_recording(tmp_path / "rec.mcap", actuators=("a1", "a2", "a3", "a4"), frames=600)
    parent, on_iv = os.getpid(), forensics.Fleet.on_iv
    monkeypatch.setattr(forensics.Fleet, "on_iv", lambda self, site, actuator, data: os._exit(7)
                        if os.getpid() != parent else on_iv(self, site, actuator, data))   # forked workers only
    with pytest.raises(RuntimeError, match=r"died \(exit code 7\)"):
        forensics.run_forensics([str(tmp_path / "rec.mcap")], tmp_path / "out", jobs=2)


@pytest.mark.timeout(4)   # a worker left to run would hold the caller 5 s per worker, then be killed
def test_this_process_failing_stops_the_forked_workers(tmp_path, monkeypatch):
    """Worker 0 is the calling process: when it raises (a bug, a KeyboardInterrupt), the forked
    workers are killed and reaped at once, not waited for (here they would never finish)."""
    import multiprocessing
    import time

    from piezowatch.monitor import forensics

    independent_recording(tmp_path / "rec.mcap", actuators=("a1", "a2", "a3", "a4"), frames=600)
    parent = os.getpid()

    def fail_here(self, key, data, log_time_ns=0):
        if os.getpid() == parent:
            raise KeyboardInterrupt
        time.sleep(3600)                 # a forked worker stuck in its first message

    monkeypatch.setattr(forensics.Forensics, "on_message", fail_here)
    with pytest.raises(KeyboardInterrupt):
        forensics.run_forensics([str(tmp_path / "rec.mcap")], tmp_path / "out", jobs=3)
    assert multiprocessing.active_children() == []
    assert not (tmp_path / "out" / "report.json").exists()
