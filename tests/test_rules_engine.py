"""Rule engine: lifecycle on event time, hysteresis, overrides, persistence."""

import json
import sqlite3

import pytest

from piezowatch.models.descriptor import Descriptor
from piezowatch.monitor.stages import ActuatorContext, Products
from piezowatch.rules import engine
from piezowatch.rules.engine import (Expr, RuleEngineStage, RuleError, compile_rules, evaluate, load_defaults,
                                     rule_tables)

W = 500_000_000  # window, ns
ENV = {"site": "s", "actuator": "a", "max_temp_c": 80.0, "curie_c": 320.0}


def run(rules, records, env=ENV, states=None, emit_pending=True):
    states = states or {}
    out = []
    for r in records:
        states, ev = evaluate(rules, states, r, env, emit_pending)
        out += ev
    return states, out


def temps(values, t0=0):
    return [{"t_ns": t0 + k * W, "temp_c": v} for k, v in enumerate(values)]


def test_for_keeps_pending_until_duration_then_fires_with_pending_start():
    rules = compile_rules({"hot": {"expr": "temp_c > max_temp_c", "for": "2s", "severity": "critical"}})
    _, ev = run(rules, temps([70, 81, 82, 83, 84, 85, 86]))
    assert [(e.status, e.t_ns) for e in ev] == [("pending", 1 * W), ("firing", 5 * W)]
    assert ev[1].starts_at_ns == 1 * W  # Prometheus: startsAt = when it became active
    assert ev[1].labels == {"alertname": "hot", "site": "s", "actuator": "a", "severity": "critical"}
    assert ev[1].value == 85.0


def test_pending_interrupted_restarts_the_timer():
    rules = compile_rules({"hot": {"expr": "temp_c > max_temp_c", "for": "1s"}})
    _, ev = run(rules, temps([81, 81, 79, 81, 81, 81]))
    assert [(e.status, e.t_ns, e.starts_at_ns) for e in ev] == [
        ("pending", 0, 0), ("resolved", 2 * W, 0), ("pending", 3 * W, 3 * W), ("firing", 5 * W, 3 * W)]
    _, quiet = run(rules, temps([81, 81, 79, 81, 81, 81]), emit_pending=False)
    assert [e.status for e in quiet] == ["firing"]


def test_hysteresis_band_holds_and_keep_firing_for_delays_resolution():
    rules = compile_rules({"hot": {"expr": "temp_c > 80", "clear": "temp_c < 78", "keep_firing_for": "1s"}})
    # 81 fires at once (for = 0); 79 is in the band: still firing; 77 starts the
    # clear wait; 81 again cancels it; then 77 for 1 s resolves.
    seq = [81, 79, 79, 77, 81, 77, 77, 77]
    states, ev = run(rules, temps(seq))
    assert [(e.status, e.t_ns) for e in ev] == [("firing", 0), ("resolved", 7 * W)]
    assert ev[1].ends_at_ns == 7 * W and ev[1].starts_at_ns == 0
    assert states["hot"]["state"] == "inactive"


def test_guard_false_drops_pending_and_holds_firing():
    rules = compile_rules({"bw": {"expr": "current_ratio < 0.1", "when": "drive_present", "for": "1s",
                                  "clear": "current_ratio > 0.5"}})
    recs = [{"t_ns": 0, "drive_present": 1, "current_ratio": 0.01},
            {"t_ns": W, "drive_present": 0, "current_ratio": None}]   # drive off: pending dropped
    _, ev = run(rules, recs)
    assert [e.status for e in ev] == ["pending", "resolved"]
    recs = [{"t_ns": k * W, "drive_present": 1, "current_ratio": 0.01} for k in range(3)]
    recs += [{"t_ns": (3 + k) * W, "drive_present": 0, "current_ratio": None} for k in range(10)]
    recs += [{"t_ns": 13 * W, "drive_present": 1, "current_ratio": 1.0}]
    st, ev = run(rules, recs)
    assert [(e.status, e.t_ns) for e in ev] == [("pending", 0), ("firing", 2 * W), ("resolved", 13 * W)]


def test_unknown_signal_does_not_fire_and_separate_clear_can_resolve():
    rules = compile_rules({"pred": {"expr": "time_to_max_temp_s < 600",
                                    "clear": "time_to_max_temp_s > 720 or predicted_steady_temp_c < max_temp_c - 1"}})
    recs = [{"t_ns": 0, "time_to_max_temp_s": None}, {"t_ns": W, "time_to_max_temp_s": 300.0},
            {"t_ns": 2 * W, "time_to_max_temp_s": None, "predicted_steady_temp_c": 85.0},  # unknown: hold
            {"t_ns": 3 * W, "time_to_max_temp_s": None, "predicted_steady_temp_c": 70.0}]  # cooling: clear
    _, ev = run(rules, recs)
    assert [(e.status, e.t_ns) for e in ev] == [("firing", W), ("resolved", 3 * W)]


def test_expression_language():
    look = {"a": 2.0, "b": None, "curie_c": 320.0}.get
    assert Expr("a * 3 - 1 >= 5").evaluate(look) is True
    assert Expr("-a + 1").evaluate(look) == -1.0
    assert Expr("b > 1 or a > 1").evaluate(look) is True      # Kleene: unknown or true = true
    assert Expr("b > 1 and a > 1").evaluate(look) is None
    assert Expr("b > 1 and a > 5").evaluate(look) is False
    assert Expr("not a > 5").evaluate(look) is True
    assert Expr("a / 0").evaluate(look) is None
    for bad in ("a >", "a $ b", "(a > 1", "a > 1 b", "import os"):
        with pytest.raises(RuleError):
            Expr(bad)


def test_bad_rule_tables_name_rule_and_key():
    with pytest.raises(RuleError, match="'r'.*unknown key"):
        compile_rules({"r": {"expr": "x > 1", "thresold": 2}})
    with pytest.raises(RuleError, match="'r'.*severity"):
        compile_rules({"r": {"expr": "x > 1", "severity": "fatal"}})
    with pytest.raises(RuleError, match="'r'.*for"):
        compile_rules({"r": {"expr": "x > 1", "for": "soon"}})
    with pytest.raises(RuleError, match="'r'.*op"):
        compile_rules({"r": {"signal": "x", "op": "=>", "threshold": 1}})


def test_signal_op_threshold_with_descriptor_reference_and_annotations():
    rules = compile_rules({"curie": {"signal": "temp_c", "op": ">", "threshold": "curie_c - 50",
                                     "labels": {"team": "piezo"},
                                     "annotations": {"summary": "{actuator}: {value:.0f} > {threshold:.0f} (Curie {curie_c:.0f}) {missing}"}}})
    _, ev = run(rules, temps([260, 275]))
    assert len(ev) == 1 and ev[0].t_ns == W
    assert ev[0].annotations["summary"] == "a: 275 > 270 (Curie 320) -"
    assert ev[0].labels["team"] == "piezo"
    # No Curie point known: the threshold is unknown, nothing fires.
    _, ev = run(rules, temps([400, 400]), env={"site": "s", "actuator": "a"})
    assert ev == []


def test_defaults_compile_and_contract_names_present():
    tables = load_defaults()
    rules = {r.name for r in compile_rules(tables)}
    for name in ("broken_wire", "intermittent_connection", "dielectric_breakdown", "insulation_degradation",
                 "depolarisation", "wear", "overheating", "overheating_predicted", "curie_margin"):
        assert name in rules
    assert tables["overheating"]["severity"] == "critical"


def test_fleet_and_actuator_overrides_merge():
    cfg = {"overheating": {"for": "0s"}, "wear": {"params": {"threshold_frac": 0.03}},
           "actuators": {"s/a": {"overheating": {"severity": "warning"}, "broken_wire": {"enabled": False}}}}
    for_a = {r.name: r for r in compile_rules(rule_tables(cfg, "s/a"))}
    for_b = {r.name: r for r in compile_rules(rule_tables(cfg, "s/b"))}
    assert for_a["overheating"].severity == "warning" and for_b["overheating"].severity == "critical"
    assert for_a["overheating"].for_ns == 0 and for_b["overheating"].for_ns == 0
    assert "broken_wire" not in for_a and "broken_wire" in for_b
    assert for_a["wear"].params["threshold_frac"] == 0.03
    assert for_a["wear"].expr.src == load_defaults()["wear"]["expr"]   # untouched keys kept


def _ctx(config=None):
    return ActuatorContext("s", "a", Descriptor.merge({"max_temp_c": 80, "curie_c": 320}),
                           config={"rules": config or {}})


def test_stage_restart_resumes_pending_timer_and_firing_alert(tmp_path):
    """Checkpoint into real SQLite mid-pending, restart, and the alert fires on schedule, once."""
    ctx = _ctx()
    stage = RuleEngineStage(ctx)
    recs = [{"t_ns": k * W, "temp_c": 85.0} for k in range(12)]
    for r in recs[:3]:                      # pending since 0, for = 2 s
        stage.process(None, Products(dict(r)), ctx)
    db = sqlite3.connect(tmp_path / "state.db")
    db.execute("create table ck (stage text primary key, state text)")
    db.execute("insert into ck values (?, ?)", ("rules", json.dumps(stage.to_dict())))
    db.commit()
    db.close()
    ctx2 = _ctx()
    resumed = RuleEngineStage(ctx2)
    (blob,) = sqlite3.connect(tmp_path / "state.db").execute("select state from ck").fetchone()
    resumed.load(json.loads(blob))
    for r in recs[3:]:
        summary = resumed.process(None, Products(dict(r)), ctx2)
    assert [(a.rule, a.status, a.t_ns, a.starts_at_ns) for a in ctx.alerts + ctx2.alerts] == [
        ("overheating", "pending", 0, 0), ("overheating", "firing", 4 * W, 0)]
    assert summary.alerts_firing == 1.0
    # Restart while firing: no second "firing", and the resolution keeps starts_at.
    ctx3 = _ctx()
    again = RuleEngineStage(ctx3)
    again.load(json.loads(json.dumps(resumed.to_dict())))
    for k in range(12, 20):
        again.process(None, Products({"t_ns": k * W, "temp_c": 70.0}), ctx3)
    assert [(a.status, a.starts_at_ns, a.ends_at_ns) for a in ctx3.alerts] == [("resolved", 0, 12 * W)]


def test_stage_healthy_record_stream_raises_nothing():
    ctx = _ctx()
    stage = RuleEngineStage(ctx)
    for k in range(200):
        on = (k // 40) % 2 == 0  # drive on/off every 20 s
        rec = {"t_ns": k * W, "temp_c": 40.0 if on else 30.0, "drive_present": float(on),
               "current_ratio": 1.02 if on else None, "resistive_ratio": 0.02 if on else None,
               "dropouts_10s": 0.0, "insulation_decades": 0.05 if on else None, "sensor_fault": 0.0,
               "driver_saturated": 0.0, "wear_drift_frac": 0.004, "time_to_max_temp_s": None,
               "predicted_steady_temp_c": 45.0, "reverse_field_ratio": 0.0}
        stage.process(None, Products(rec), ctx)
    assert ctx.alerts == []


def _eval(node, lookup):
    """The reference semantics: a plain walk of the tree (the engine compiles it to closures)."""
    kind = node[0]
    if kind == "num":
        return node[1]
    if kind == "name":
        return engine._num(lookup(node[1]))
    if kind == "neg":
        v = _eval(node[1], lookup)
        return None if v is None else -v
    if kind == "arith":
        a, b = _eval(node[2], lookup), _eval(node[3], lookup)
        if a is None or b is None:
            return None
        if node[1] == "+":
            return a + b
        if node[1] == "-":
            return a - b
        if node[1] == "*":
            return a * b
        return None if b == 0 else a / b
    if kind == "cmp":
        a, b = _eval(node[2], lookup), _eval(node[3], lookup)
        return None if a is None or b is None else engine._CMP[node[1]](a, b)
    if kind == "not":
        v = engine._truth(_eval(node[1], lookup))
        return None if v is None else not v
    a = engine._truth(_eval(node[1], lookup))
    if kind == "and":
        if a is False:
            return False
        b = engine._truth(_eval(node[2], lookup))
        return False if b is False else (None if a is None or b is None else True)
    if a is True:  # "or"
        return True
    b = engine._truth(_eval(node[2], lookup))
    return True if b is True else (None if a is None or b is None else False)


def test_compiled_expressions_match_the_tree_walk():
    # Expr compiles its tree to closures; the values (three-valued, None for unknown) must be
    # exactly the tree walk's, the reference semantics, for every operator and unknown input.
    import itertools
    srcs = ["a > b", "a >= 1 and b < 2", "not a or b == 0", "a / b > 1", "-a + b * 2 - 1", "a != b",
            "(a > 0 or b > 0) and not (a <= b)", "a - b / 0", "true and a", "false or b", "a",
            "(a < b) < 3", "a + 1 > b and b > 0 or a == 2",
            "a < 0.5", "b >= a", "not b <= 0", "1 < a"]   # name op number / name: one closure each
    vals = [None, float("nan"), 0.0, 1.0, -2.5, 3, True, "x"]
    for src in srcs:
        e = Expr(src)
        for a, b in itertools.product(vals, vals):
            look = {"a": a, "b": b}.get
            assert e.evaluate(look) == _eval(e._tree, look) or (e.evaluate(look) is None and _eval(e._tree, look) is None)
            assert type(e.evaluate(look)) is type(_eval(e._tree, look))


def test_load_defaults_is_a_fresh_copy():
    t = load_defaults()
    t["overheating"]["expr"] = "changed"
    t.pop("wear")
    again = load_defaults()
    assert again["overheating"]["expr"] == "temp_c > max_temp_c" and "wear" in again
