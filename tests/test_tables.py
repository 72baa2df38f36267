"""Tables for analysts: --export parquet|csv and piezowatch.report.load (pandas)."""

import json

import pandas as pd
import pytest

import piezowatch.report as report
from piezowatch.monitor.forensics import run_forensics


@pytest.fixture(scope="module")
def exported(faulty_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("tables")
    status, rep = run_forensics([str(faulty_recording[0])], out / "parquet", jobs=1, export="parquet")
    assert status == 0
    run_forensics([str(faulty_recording[0])], out / "csv", jobs=1, export="csv")
    return out, rep


def test_every_actuator_has_the_same_series_keys_and_the_report_validates(exported):
    out, rep = exported
    keys = [list(a["series"]) for a in rep["actuators"].values()]
    assert all(k == keys[0] for k in keys) and "temp_rise_c" in keys[0]
    report.validate(json.loads((out / "parquet" / "report.json").read_bytes()))
    # The published copy in docs/ is the package's schema, byte for byte.
    from pathlib import Path
    docs = Path(__file__).resolve().parents[1] / "docs" / "report.schema.json"
    assert docs.read_bytes() == report.SCHEMA_PATH.read_bytes()


def test_a_key_no_actuator_fills_stays_as_nulls():
    from piezowatch.monitor.report import ActuatorReport, unify_series
    a, b = ActuatorReport(), ActuatorReport()
    a.add_record({"t_ns": 1, "temp_rise_c": 1.0, "temp_rise_sigma_c": None})
    b.add_record({"t_ns": 1, "temp_rise_c": 2.0, "new_key_sigma_v": 0.5})
    acts = {"s/a": {"series": a.series()}, "s/b": {"series": b.series()}}
    unify_series(acts)
    assert list(acts["s/a"]["series"]) == list(acts["s/b"]["series"])
    assert acts["s/a"]["series"]["temp_rise_sigma_c"] == [None] and acts["s/a"]["series"]["new_key_sigma_v"] == [None]


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_load_gives_the_report_as_three_long_tables(exported, fmt):
    out, rep = exported
    t = report.load(out / fmt)
    windows = sum(len(a["series"]["t_ns"]) for a in rep["actuators"].values())
    assert len(t.series) == windows and set(t.series["actuator"]) == set(rep["actuators"])
    assert list(t.series.columns[:3]) == ["actuator", "time", "t_ns"]
    for df in (t.series, t.events, t.alerts):
        assert str(df["time"].dtype) == "datetime64[ns, UTC]"
        assert (df["time"].astype("int64") == df["t_ns"].astype("int64")).all()
    a0 = rep["actuators"]["sim/act-000"]
    got = t.series[t.series["actuator"] == "sim/act-000"]
    assert got["t_ns"].tolist() == a0["series"]["t_ns"]
    assert got["ipp_a"].tolist() == pytest.approx([x if x is not None else float("nan") for x in a0["series"]["ipp_a"]], nan_ok=True)
    assert len(t.events) == sum(len(a["events"]) for a in rep["actuators"].values())
    assert sorted(t.alerts["rule"]) == sorted(x["rule"] for a in rep["actuators"].values() for x in a["alerts"])
    assert t.alerts.loc[t.alerts["rule"] == "broken_wire", "actuator"].tolist() == ["sim/act-000"]


def test_readme_pandas_example(exported):
    """The five lines of the README, on a real report: the hottest actuator, the alerts per rule."""
    out, rep = exported
    t = report.load(out / "parquet")
    hottest = t.series.groupby("actuator")["temp_c"].max().idxmax()
    per_rule = t.alerts.groupby("rule").size()
    peak = {aid: max(v for v in a["series"]["temp_c"] if v is not None) for aid, a in rep["actuators"].items()}
    assert hottest == max(peak, key=peak.get)
    assert per_rule["broken_wire"] == 1 and per_rule["dielectric_breakdown"] == 1


def test_load_without_tables_reads_report_json_and_a_missing_folder_says_so(exported, tmp_path):
    out, rep = exported
    t = report.load(out / "parquet")
    (tmp_path / "report.json").write_bytes((out / "parquet" / "report.json").read_bytes())
    from_json = report.load(tmp_path)
    pd.testing.assert_frame_equal(from_json.series, t.series, check_dtype=False)
    with pytest.raises(FileNotFoundError, match="no series/events/alerts tables and no report.json"):
        report.load(tmp_path / "nothing")
