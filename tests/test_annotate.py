"""--mcap-out: the recording annotated with states, events and alerts, read back with the mcap library."""

import json
from collections import Counter, defaultdict

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from piezowatch.ingest.frame import decode
from piezowatch.monitor.forensics import run_forensics


@pytest.fixture(scope="module")
def annotated(faulty_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("annotated")
    status, rep = run_forensics([str(faulty_recording[0])], out / "one", jobs=1, mcap_out=out / "one.mcap")
    assert status == 0
    status2, rep2 = run_forensics([str(faulty_recording[0])], out / "two", jobs=2, mcap_out=out / "two.mcap")
    assert status2 == 0
    return out, rep


def read_all(path):
    """Every message with its channel and schema, each JSON one validated against its schema."""
    validators, out = {}, []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            body = None
            if channel.message_encoding == "json":
                body = json.loads(msg.data)
            if schema is not None and schema.encoding == "jsonschema":
                v = validators.get(schema.id)
                if v is None:
                    v = validators[schema.id] = jsonschema.Draft7Validator(json.loads(schema.data))
                v.validate(body)
            out.append((channel.topic, channel.message_encoding, schema.name if schema else None, msg, body))
    return out


def test_every_message_validates_and_every_estimate_is_there(annotated, faulty_recording):
    out, rep = annotated
    msgs = read_all(out / "one.mcap")
    by_topic = Counter(t for t, *_ in msgs)
    with open(faulty_recording[0], "rb") as f:
        inputs = Counter(c.topic for _, c, _ in make_reader(f).iter_messages())
    for topic, n in inputs.items():          # the inputs' channels, every message, encodings kept
        assert by_topic[topic] == n
    assert {e for t, e, *_ in msgs if t.endswith("/iv")} == {"pziv1"}
    for aid, a in rep["actuators"].items():
        states = [b for t, _, s, _, b in msgs if t == f"/piezowatch/{aid}/state"]
        assert [s["t_ns"] for s in states] == a["series"]["t_ns"]
        assert [s["record"]["temp_rise_c"] for s in states] == a["series"]["temp_rise_c"]
        assert set(states[0]["record"]) == set(a["series"])
        events = [b for t, _, s, _, b in msgs if t == f"/piezowatch/{aid}/events"]
        assert len(events) == len(a["events"])
    alerts = [b for t, _, s, _, b in msgs if t == "/piezowatch/sim/alerts"]
    firing = {(b["labels"]["actuator"], b["rule"]) for b in alerts if b["status"] == "firing"}
    assert ("act-000", "broken_wire") in firing and ("act-001", "dielectric_breakdown") in firing
    assert {b["status"] for b in alerts} >= {"pending", "firing"}
    # log times are event times: a state at its window's middle, a transition at its t_ns
    for t, _, s, m, b in msgs:
        if s in ("piezowatch.state", "piezowatch.alerts"):
            assert m.log_time == b["t_ns"]


def test_decimated_iv_is_the_envelope_of_the_raw_frames(annotated):
    out, _ = annotated
    msgs = read_all(out / "one.mcap")
    raw = defaultdict(list)
    for t, e, _, m, _ in msgs:
        if t == "/piezo/sim/act-002/iv":
            f = decode(m.data)
            raw["t"].append(f.t_ns())
            raw["i"].append(f.current_a)
    t_ns, i = np.concatenate(raw["t"]), np.concatenate(raw["i"])
    env = [b for t, *_, b in msgs if t == "/piezowatch/sim/act-002/iv_decimated"]
    assert sum(b["samples"] for b in env) == len(t_ns)
    assert len(env) == pytest.approx((t_ns[-1] - t_ns[0]) / 1e7, abs=2)    # 100 per second
    for b in env[::97]:
        sel = (t_ns >= b["t_ns"]) & (t_ns < b["t_ns"] + 10_000_000)
        assert b["current_max_a"] == pytest.approx(float(i[sel].max())) and b["current_min_a"] == pytest.approx(float(i[sel].min()))


def test_the_annotated_recording_does_not_depend_on_jobs(annotated):
    out, _ = annotated
    assert (out / "one.mcap").read_bytes() == (out / "two.mcap").read_bytes()
    assert (out / "one" / "report.json").read_bytes() == (out / "two" / "report.json").read_bytes()


def test_forensics_reads_the_annotated_recording_back_to_the_same_report(annotated, tmp_path):
    """Its input channels are the inputs': analysing it again gives the same series."""
    out, rep = annotated
    status, again = run_forensics([str(out / "one.mcap")], tmp_path / "again", jobs=1)
    assert status == 0
    assert again["actuators"]["sim/act-001"]["series"] == rep["actuators"]["sim/act-001"]["series"]
    assert again["other_messages"] > 0    # the annotations are topics of no actuator: counted, not analysed
