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
    assert "<script>x</script>" not in page and "&lt;script&gt;x&lt;/script&gt;" in page
    assert "<td>1.500</td>" in page
    # A rule name is text in the tables and data in the figures' JSON: neither can end a script.
    rep["actuators"]["s/a"]["alerts"] = [{"rule": "</script><b>x", "severity": "critical", "starts_at_ns": 10**18,
                                          "ends_at_ns": None, "labels": {}, "annotations": {"summary": "</script>"}}]
    page = render(rep)
    assert "</script><b>x" not in page and "&lt;/script&gt;&lt;b&gt;x" in page and "<\\/script><b>x" in page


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


# --- the report's series against the column-per-key collector they replaced ------------------

import math  # noqa: E402

from hypothesis import given, settings, strategies as st  # noqa: E402

from piezowatch.monitor.report import SERIES_FIRST, jsonable  # noqa: E402


class ReferenceSeries:
    """ActuatorReport's series as it was before the runs of value tuples: a column per key."""

    def __init__(self):
        self._columns = {k: [] for k in SERIES_FIRST}
        self._points = 0

    def add_record(self, record):
        appended = 0
        for key, value in record.items():
            t = type(value)
            if t is float:
                value = value if math.isfinite(value) else None
            elif t in (dict, list, tuple) or isinstance(value, (dict, list, tuple)):
                continue
            elif value is not None:
                value = jsonable(value)
            col = self._columns.get(key)
            if col is None:
                col = self._columns[key] = [None] * self._points
            col.append(value)
            appended += 1
        self._points += 1
        if appended < len(self._columns):
            for col in self._columns.values():
                if len(col) < self._points:
                    col.append(None)

    def series(self):
        return dict(self._columns)  # a key whose every point is null stays (docs/contract.md: same keys everywhere)


VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 0.0, -0.0]),
    st.integers(-2**70, 2**70), st.booleans(), st.none(), st.text(max_size=3),
    st.floats(allow_nan=True).map(np.float64), st.floats(width=32, allow_nan=True).map(np.float32),
    st.integers(-5, 5).map(np.int64), st.just(np.bool_(True)),
    st.lists(st.floats(allow_nan=True), max_size=2).map(np.array),
    st.just({"a": 1.0}), st.just([1.0, float("nan")]), st.just((2, 3)))
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 0.0, -0.0]))
# Per key a family of values, as a pipeline's keys each keep one kind, and keys of any kind.
KEY_VALUES = {"t_ns": st.integers(0, 2**63), "ipp_a": FLOATS, "x": st.one_of(FLOATS, st.none()),
              "y": st.one_of(st.integers(-2**70, 2**70), st.booleans()), "comp_mode": st.one_of(st.text(max_size=3), st.none()),
              "w": st.one_of(FLOATS, st.just({"a": 1.0})), "z": VALUES, "v": VALUES}
RECORD = st.lists(st.sampled_from(sorted(KEY_VALUES)), max_size=8, unique=True).flatmap(
    lambda keys: st.tuples(*[st.tuples(st.just(k), KEY_VALUES[k]) for k in keys]).map(list))


def _typed(v):
    """A series point with its type, so 1, 1.0 and True are told apart."""
    return [_typed(x) for x in v] if isinstance(v, list) else (type(v).__name__, v)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(RECORD, st.integers(0, 3)), max_size=12))
def test_series_equal_the_column_per_key_collector(spec):
    # Records repeat (runs of the same keys, as a pipeline's do), change keys and key order,
    # mix NaN/Inf, numpy scalars and arrays, and structured values that are no point.
    new, ref = ActuatorReport(), ReferenceSeries()
    for items, repeat in spec:
        for _ in range(1 + repeat):
            new.add_record(dict(items))
            ref.add_record(dict(items))
    got, want = new.series(), ref.series()
    assert list(got) == list(want)
    assert {k: _typed(v) for k, v in got.items()} == {k: _typed(v) for k, v in want.items()}
    json.dumps(got, allow_nan=False)
    assert new.series() == got  # series() leaves the report as it was


def test_series_points_nan_inf_and_structured_as_none():
    r = ActuatorReport()
    for rec in [{"x": float("nan"), "y": 1.0, "s": {"a": 1}}, {"x": 1.0, "y": float("-inf"), "s": 2.0},
                {"x": 1e308, "y": 1e308, "s": [1]}, {"x": 1e308, "y": -1e308}]:
        r.add_record(rec)
    got = r.series()
    assert (got["x"], got["y"], got["s"]) == ([None, 1.0, 1e308, 1e308], [1.0, None, 1e308, -1e308], [None, 2.0, None, None])
