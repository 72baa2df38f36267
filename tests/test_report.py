"""The forensics report's collector: whatever a stage puts in an event, report.json can hold it."""

import json

import numpy as np

from piezowatch.monitor.report import ActuatorReport


def test_event_with_arrays_and_nan_is_kept_as_json():
    r = ActuatorReport()
    r.add_event({"kind": "impact", "t_ns": np.int64(5), "peak_a": np.float32(0.25),
                 "trace_a": np.array([0.1, np.nan, 0.3]), "window": (1.5, float("inf"))})
    text = json.dumps(r.events, allow_nan=False)
    assert json.loads(text) == [{"kind": "impact", "t_ns": 5, "peak_a": 0.25,
                                 "trace_a": [0.1, None, 0.3], "window": [1.5, None]}]


def test_html_report_escapes_event_keys():
    from piezowatch.monitor.html_report import render
    rep = {"inputs": [], "actuators": {"s/a": {
        "frames": 1, "bad_frames": 0, "bad_by_reason": {}, "series": {"t_ns": [10**18]}, "alerts": [],
        "events": [{"kind": "impact", "t_ns": 10**18, "<script>x</script>": 1.5}]}}}
    page = render(rep)
    assert "<script>" not in page and "&lt;script&gt;x&lt;/script&gt;" in page
    assert "<td>1.500</td>" in page


def test_write_atomic_many_replaces_all_files_and_leaves_no_temporaries(tmp_path):
    from piezowatch.monitor.report import write_atomic, write_atomic_many
    (tmp_path / "sub").mkdir()
    write_atomic(tmp_path / "a.json", b"old a")
    files = [(tmp_path / "a.json", b"new a"), (tmp_path / "b.html", b"<p>b</p>"), (tmp_path / "sub" / "c", b"")]
    write_atomic_many(files)
    assert [p.read_bytes() for p, _ in files] == [b"new a", b"<p>b</p>", b""]
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.json", "b.html", "c", "sub"]


def test_write_atomic_many_replaces_none_when_one_cannot_be_written(tmp_path):
    import pytest
    from piezowatch.monitor.report import write_atomic, write_atomic_many
    write_atomic(tmp_path / "a.json", b"old a")
    with pytest.raises(OSError):
        write_atomic_many([(tmp_path / "a.json", b"new a"), (tmp_path / "missing" / "b", b"b")])
    assert (tmp_path / "a.json").read_bytes() == b"old a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    with pytest.raises(ValueError):
        write_atomic_many([(tmp_path / "a.json", b"1"), (tmp_path / "." / "a.json", b"2")])
    assert (tmp_path / "a.json").read_bytes() == b"old a"
