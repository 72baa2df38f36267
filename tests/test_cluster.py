"""forensics --scheduler: the same report from a Dask cluster (a LocalCluster of 2 worker processes)."""

import subprocess
import sys

import pytest

pytest.importorskip("distributed")
pytestmark = pytest.mark.xdist_group("cpu-heavy")   # not beside the real-time loop tests

from piezowatch.ingest import mcap_io
from piezowatch.monitor import cluster
from piezowatch.monitor.forensics import run_forensics
from piezowatch.monitor.selection import Selection


def split_by_time(src, first, second, at_ns):
    """A recording cut in two files at ``at_ns``, as a recorder's rotation would."""
    with mcap_io.RecordingWriter(first) as a, mcap_io.RecordingWriter(second) as b:
        for m in mcap_io.read_messages(src):
            (a if m.log_time_ns < at_ns else b).write(m.key, m.encoding, m.data, m.log_time_ns, m.publish_time_ns)


@pytest.fixture(scope="module")
def archive(faulty_recording, tmp_path_factory):
    d = tmp_path_factory.mktemp("archive")
    t0 = 1_767_225_600_000_000_000
    split_by_time(faulty_recording[0], d / "a-00.mcap", d / "a-01.mcap", t0 + 9_000_000_000)
    data = (d / "a-01.mcap").read_bytes()
    (d / "b-cut.mcap").write_bytes((d / "a-00.mcap").read_bytes()[:200_000])   # a recorder killed: no footer
    with mcap_io.RecordingWriter(d / "c-other.mcap") as w:
        w.write_json("plant/notes", {"text": "no actuator here"}, t0, t0)
    assert len(data) > 0
    return d


@pytest.fixture(scope="module")
def scheduler():
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1", silence_logs=40) as lc:
        yield lc.scheduler_address


def test_cluster_report_is_byte_identical_to_the_local_one(archive, scheduler, tmp_path):
    local1 = run_forensics([str(archive)], tmp_path / "local1", jobs=1)
    dask = run_forensics([str(archive)], tmp_path / "dask", scheduler=scheduler)
    assert dask[0] == local1[0] == 3                     # the cut file is read in part
    one = (tmp_path / "local1" / "report.json").read_bytes()
    assert (tmp_path / "dask" / "report.json").read_bytes() == one
    rep = dask[1]
    assert len(rep["actuators"]) == 3 and rep["other_messages"] == 1
    assert [i["path"].rsplit("/", 1)[1] for i in rep["inputs"]] == ["a-00.mcap", "a-01.mcap", "b-cut.mcap", "c-other.mcap"]
    # selections too, and the tables and the annotated recording built from the same result
    sel = Selection(("sim/act-00[02]",), None, 1_767_225_600_000_000_000 + 12_000_000_000)
    run_forensics([str(archive)], tmp_path / "ls", jobs=1, selection=sel, mcap_out=tmp_path / "ls.mcap")
    run_forensics([str(archive)], tmp_path / "ds", scheduler=scheduler, selection=sel, mcap_out=tmp_path / "ds.mcap")
    assert (tmp_path / "ds" / "report.json").read_bytes() == (tmp_path / "ls" / "report.json").read_bytes()
    assert (tmp_path / "ds.mcap").read_bytes() == (tmp_path / "ls.mcap").read_bytes()


def test_files_are_scanned_for_their_actuators_with_or_without_a_summary(archive):
    assert cluster.actuators_in(str(archive / "a-00.mcap")) == ["sim/act-000", "sim/act-001", "sim/act-002"]
    assert cluster.actuators_in(str(archive / "b-cut.mcap")) == ["sim/act-000", "sim/act-001", "sim/act-002"]
    assert cluster.actuators_in(str(archive / "c-other.mcap")) == []


def test_an_unreachable_scheduler_is_one_line_and_exit_1(faulty_recording, tmp_path):
    res = subprocess.run([sys.executable, "-m", "piezowatch.monitor.cli", "forensics", str(faulty_recording[0]),
                          "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:9"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "cannot connect" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o" / "report.json").exists()
