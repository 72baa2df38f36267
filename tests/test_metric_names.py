"""/metrics in Prometheus' conventions, driven by the declared table of
monitor/metric_names.py; the pipeline's numeric record keys are all declared there."""

from __future__ import annotations

import math
import pathlib
import re

import pytest
from prometheus_client.parser import text_string_to_metric_families

from piezowatch.ingest.frame import encode
from piezowatch.models.sim.fleet import Fleet as SimFleet
from piezowatch.monitor import metric_names as mn
from piezowatch.monitor.metrics import registry, render
from piezowatch.monitor.pipeline import Fleet

REPO = pathlib.Path(__file__).resolve().parent.parent
NAME = re.compile(r"^[a-zA-Z_:][a-zA-Z0-9_:]*$")
FAULTS = ["broken_wire@2", "breakdown@2", "intermittent_wire@1.5", "insulation_decay@1", "depolarisation@2", "wear@0"]


def _run(comp: dict, seconds: float = 5.0) -> tuple[dict[str, set[str]], dict[str, dict]]:
    sim = SimFleet(n=7, seed=3, faults=FAULTS, duration_s=seconds, impact_rate_hz=1.0, site="k")
    fleet = Fleet(models_config={"compensation": comp})
    for m in sim.members:
        fleet.on_meta(m.site, m.actuator, sim.meta(m))
    kinds: dict[str, set[str]] = {}
    latest: dict[str, dict] = {}
    for _ in range(int(seconds / sim.frame_s())):
        for m in sim.members:
            for out in fleet.on_iv(m.site, m.actuator, encode(m.sim.next_frame(1.0))):
                if out.record:
                    latest[out.actuator_id] = out.record
                    for key, value in out.record.items():
                        kinds.setdefault(key, set()).add(type(value).__name__)
    return kinds, latest


@pytest.fixture(scope="module")
def pipeline_records():
    """Record keys and latest records of a faulted fleet (every fault kind, impacts, a
    displacement channel), compensation in both modes."""
    kinds, latest = _run({"enabled": True, "mode": "ipp"})
    more, latest_model = _run({"enabled": True, "mode": "model"})
    for key, types in more.items():
        kinds.setdefault(key, set()).update(types)
    return kinds, {**latest, **{k.replace("k/", "m/"): v for k, v in latest_model.items()}}


def test_every_numeric_record_key_is_in_the_table_or_bookkeeping(pipeline_records):
    """Fails naming each numeric key (a number, or None: an estimate not known yet) the
    table does not declare: map it in monitor/metric_names.py (ESTIMATES, LIMITS or
    BOOKKEEPING), or name its uncertainty <stem>_sigma_<unit> after a mapped key."""
    kinds, _ = pipeline_records
    numeric = [k for k, t in kinds.items() if not t & {"str", "bool", "dict", "list"}]
    assert len(numeric) > 60
    unmapped = sorted(k for k in numeric if not mn.is_declared(k))
    assert unmapped == [], f"record keys with no metric name: {unmapped}"


def test_the_table_follows_the_conventions():
    metrics = list(mn.ESTIMATES.values()) + list(mn.LIMITS.values())
    names = [m.name for m in metrics]
    assert len(set(names)) == len(names), "two keys share a metric name"
    for m in metrics:
        assert NAME.match(m.name) and m.name.startswith(mn.PREFIX), m.name
        assert m.unit in mn.UNITS + ("",), m
        stem = m.name[:-len("_total")] if m.kind == "counter" else m.name
        assert m.name.endswith("_total") == (m.kind == "counter"), m
        assert not m.unit or stem.endswith("_" + m.unit), m
        assert not stem.endswith(mn.LEGACY_SUFFIXES) or stem.endswith(tuple("_" + u for u in mn.UNITS)), m
    # "_s" is siemens in a conductance and seconds elsewhere: mapped by hand, never by suffix
    assert mn.metric_for("conductance_s").unit == "siemens" and mn.metric_for("dc_conductance_s").unit == "siemens"
    assert mn.metric_for("thermal_tau_s").unit == "seconds" and mn.metric_for("impact_masked_s").unit == "seconds"


def test_sigma_companions_take_the_estimates_name():
    m = mn.metric_for("temp_rise_sigma_c")
    assert m.name == "piezowatch_actuator_temperature_rise_sigma_celsius" and m.kind == "gauge"
    assert mn.metric_for("capacitance_f_sigma").name == "piezowatch_actuator_capacitance_sigma_farads"
    assert mn.metric_for("drive_present_sigma").name == "piezowatch_actuator_drive_present_sigma"
    assert mn.metric_for("no_such_sigma_c") is None


class RecordsMonitor:
    def __init__(self, records):
        self.records, self.alerts = records, None

    def counters(self):
        return {"iv_messages": 3, "actuators": {aid: {"frames": 2, "samples": 2000, "bad_by_reason": {"magic": 1},
                                                      "bad_meta": 0, "stream": {"duplicates": 1}}
                                                for aid in self.records}}

    def latest_records(self):
        return self.records


def test_metrics_parse_and_every_name_follows_the_rules(pipeline_records):
    _, latest = pipeline_records
    aid = sorted(latest)[0]
    latest[aid] = dict(latest[aid], temp_rise_sigma_c=0.4)  # the estimator redesign's uncertainty
    text = render(registry(RecordsMonitor(latest))).decode()
    fams = {f.name: f for f in text_string_to_metric_families(text)}
    seen = set()
    for fam in fams.values():
        for s in fam.samples:
            seen.add(s.name)
            assert NAME.match(s.name), s.name
            if fam.type == "counter":
                assert s.name.endswith(("_total", "_created")), s.name
            else:
                assert not s.name.endswith("_total"), f"{s.name} is a {fam.type}, not a counter"
            if s.name.startswith("piezowatch_"):
                bare = re.sub(r"_(total|bucket|sum|count|created)$", "", s.name)
                legacy = bare.endswith(mn.LEGACY_SUFFIXES) and not bare.endswith(tuple("_" + u for u in mn.UNITS))
                assert not legacy, f"{s.name} ends in a short unit suffix"
            if s.name.startswith(mn.PREFIX):
                assert {"site", "actuator"} <= set(s.labels), s
                assert math.isfinite(s.value)
    assert fams["piezowatch_actuator_impacts"].type == "counter"
    assert "piezowatch_actuator_impacts_total" in seen
    assert fams["piezowatch_build_info"].samples[0].value == 1
    assert {"process_cpu_seconds_total", "python_info", "process_resident_memory_bytes"} <= seen
    exported = {m.name for k in {k for r in latest.values() for k in r} if (m := mn.metric_for(k))}
    assert "piezowatch_actuator_temperature_rise_sigma_celsius" in seen
    assert "piezowatch_actuator_temperature_celsius" in seen and "piezowatch_actuator_max_temperature_celsius" in seen
    for bookkeeping in ("t_ns", "comp_seq", "sample_rate_hz", "complete"):
        assert mn.legacy_name(bookkeeping) not in seen
    assert len(exported & seen) > 50


def test_docs_carry_the_table():
    doc = (REPO / "docs" / "metrics.md").read_text(encoding="utf-8")
    assert mn.migration_markdown() in doc, "docs/metrics.md: regenerate with python -m piezowatch.monitor.metric_names"
