"""Rules in the real per-actuator pipeline: encoded frames in, alert transitions out, restart in between."""

import json

from piezowatch.ingest.frame import encode
from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault, Simulator
from piezowatch.monitor.pipeline import DEFAULT_STAGES, Fleet

T0 = 1_700_000_000_000_000_000


def frames(sim, seconds):
    return [encode(sim.next_frame()) for _ in range(int(round(seconds / sim.frame_s)))]


def feed(fleet, payloads):
    outs = []
    for p in payloads:
        outs += fleet.on_iv("s", "a", p)
    return outs


def test_default_stages_hold_the_fault_signals_and_rules_last():
    assert DEFAULT_STAGES[-1] == "rules"
    order = [DEFAULT_STAGES.index(s) for s in ("features", "state", "insulation", "stroke", "faults")]
    assert order == sorted(order)


def test_pending_alert_survives_a_fleet_checkpoint_and_fires_on_schedule():
    """insulation_degradation has for = 5 s: checkpoint while it is pending, restore, it fires once."""
    p = ActuatorParams.preset("piezo1")
    faults = [Fault("insulation_decay", 12.0, g_start_s=1e-6, decade_s=5.0, g_max_s=3e-5)]
    sim = Simulator(p, Drive.constant("triangle", 200.0, 100.0), faults, seed=3, t0_ns=T0)
    payloads = frames(sim, 40.0)
    # Uninterrupted reference run.
    ref = Fleet(rules_config={"emit_pending": True})
    ref.on_meta("s", "a", p.meta("s", "a"))
    ref_alerts = [a for o in feed(ref, payloads) for a in o.alerts]
    pending = [a for a in ref_alerts if a.status == "pending" and a.rule == "insulation_degradation"]
    fired = [a for a in ref_alerts if a.status == "firing"]
    assert [a.rule for a in fired] == ["insulation_degradation"]
    assert pending and pending[0].starts_at_ns == fired[0].starts_at_ns
    # Cut the stream while pending: the checkpoint goes through JSON, a new Fleet resumes.
    cut = next(k for k, _ in enumerate(payloads) if T0 + (k + 1) * sim.frame_s * 1e9 > pending[0].t_ns + 1.0e9)
    a = Fleet(rules_config={"emit_pending": True})
    a.on_meta("s", "a", p.meta("s", "a"))
    first = [x for o in feed(a, payloads[:cut]) for x in o.alerts]
    assert [x.status for x in first if x.rule == "insulation_degradation"] == ["pending"]
    b = Fleet.restore(json.loads(json.dumps(a.checkpoint())), rules_config={"emit_pending": True})
    second = [x for o in feed(b, payloads[cut:]) for x in o.alerts]
    assert [(x.rule, x.status, x.starts_at_ns, x.t_ns) for x in second if x.status == "firing"] == \
        [(f.rule, f.status, f.starts_at_ns, f.t_ns) for f in fired]
    assert [x for x in second if x.status == "pending"] == []   # not announced twice


def test_broken_wire_through_the_pipeline_records_and_annotations():
    p = ActuatorParams.preset("piezo3")
    sim = Simulator(p, None, [Fault("broken_wire", 10.2)], seed=4, t0_ns=T0)
    fleet = Fleet()
    fleet.on_meta("s", "a", p.meta("s", "a"))
    outs = feed(fleet, frames(sim, 14.0))
    fired = [a for o in outs for a in o.alerts if a.status == "firing"]
    assert [a.rule for a in fired] == ["broken_wire"]
    a = fired[0]
    assert a.labels == {"alertname": "broken_wire", "site": "s", "actuator": "a", "severity": "critical"}
    assert a.t_ns - (T0 + 10.2e9) <= 1.0e9
    assert "no current" in a.annotations["summary"] and "Vpp" in a.annotations["summary"]
    last = outs[-1].record
    assert last["current_ratio"] < 0.05 and last["drive_present"] == 1.0 and last["alerts_firing"] == 1.0
    json.dumps(last)   # the record is one point of report.json / the state topic
