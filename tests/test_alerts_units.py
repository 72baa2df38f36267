"""The notify pipeline's stages alone: matchers, lifecycle, inhibit, retry, payload."""

from __future__ import annotations

import datetime as dt
import email.utils
import json
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from standardwebhooks import Webhook

from piezowatch.monitor.alerts.alertmanager import AlertmanagerConfig
from piezowatch.monitor.alerts.lifecycle import step
from piezowatch.monitor.alerts.matchers import Matcher, parse_matcher
from piezowatch.monitor.alerts.payload import build_payload, encode_body, rfc3339_ns, secret_key, sign
from piezowatch.monitor.alerts.pipeline import DEFAULT_INHIBIT_RULES, InhibitStage, RetryPolicy, classify
from piezowatch.monitor.alerts.webhook import WebhookConfig
from piezowatch.rules.alert import AlertEvent
from test_alerts_support import SECRET, S, T0


def test_regex_matchers_are_anchored_like_alertmanager():
    m = parse_matcher('alertname=~"wear"')
    assert m.matches({"alertname": "wear"}) and not m.matches({"alertname": "wear_x"}) and not m.matches({"alertname": "x_wear"})
    assert parse_matcher("site!~lab.*").matches({"site": "plant"})
    assert parse_matcher('missing=""').matches({})  # absent label = empty string
    with pytest.raises(ValueError, match="bad regular expression"):
        Matcher("a", "=~", "(")
    with pytest.raises(ValueError, match="cannot parse"):
        parse_matcher("no operator")
    for op in ("=", "!=", "=~", "!~"):
        assert Matcher.from_dict(Matcher("a", op, "b").to_dict()).op == op


def test_inhibition_needs_same_actuator_and_firing_source():
    stage = InhibitStage(DEFAULT_INHIBIT_RULES)
    L = lambda n, a="a1": {"alertname": n, "site": "lab", "actuator": a}
    src = {"fingerprint": "s", "status": "firing", "labels": L("broken_wire")}
    # no current: nothing to read a temperature or a wear from
    for target in ("overheating", "overheating_predicted", "curie_margin", "wear"):
        assert stage({"fingerprint": "t", "labels": L(target)}, [src])
    for other in ("depolarisation", "overheating_x", "insulation_degradation"):
        assert stage({"fingerprint": "t", "labels": L(other)}, [src]) is None
    assert stage({"fingerprint": "t", "labels": L("wear", "a2")}, [src]) is None
    assert stage({"fingerprint": "t", "labels": L("wear")}, [dict(src, status="pending")]) is None
    assert stage({"fingerprint": "t", "labels": L("wear")}, [dict(src, labels=dict(src["labels"], site="other"))]) is None


def test_retry_policy_jitter_bounds_and_retry_after_forms():
    p = RetryPolicy(initial_s=0.5, max_s=30.0, jitter=0.5, rng=random.Random(1))
    for n in range(1, 20):
        base = min(30.0, 0.5 * 2 ** (n - 1))
        d = p.delay_s(n)
        assert 0.5 * base <= d <= base
    assert p.retry_after_s("120") == 120.0
    date = email.utils.formatdate(1_000_000_060, usegmt=True)
    assert p.retry_after_s(date, now_s=1_000_000_000) == pytest.approx(60.0)
    assert p.retry_after_s("99999999") == 3600.0  # capped
    assert p.retry_after_s("soon") is None and p.retry_after_s(None) is None
    # retrying for ever: attempt 2000 (days of a receiver down) waits the cap, no OverflowError
    assert RetryPolicy(initial_s=1.0, max_s=300.0, jitter=0.0).delay_s(2000) == 300.0
    for bad in ({"jitter": 1.5}, {"initial_s": 0.0}, {"max_s": float("nan")}, {"max_attempts": 0}):
        with pytest.raises(ValueError):
            RetryPolicy(**bad)
    assert [classify(c) for c in (201, 204, 408, 429, 500, 502, 301, 401, 422)] == \
        ["delivered", "delivered", "retry", "retry", "retry", "retry", "retry", "rejected", "rejected"]


def test_retry_after_http_date_is_utc_whatever_the_local_zone(monkeypatch):
    import time
    monkeypatch.setenv("TZ", "America/New_York")
    time.tzset()
    try:
        p = RetryPolicy()
        # "-0000" makes email.utils return a naive datetime: it was read as local time (+4 h here)
        assert p.retry_after_s("Sun, 09 Sep 2001 01:47:40 -0000", now_s=1_000_000_000) == pytest.approx(60.0)
        assert p.retry_after_s("Sun, 09 Sep 2001 01:47:40 GMT", now_s=1_000_000_000) == pytest.approx(60.0)
    finally:
        monkeypatch.undo()
        time.tzset()


def test_signature_verifies_with_standardwebhooks_and_fails_on_tamper():
    payload = build_payload([{"fingerprint": "f", "status": "firing", "labels": {"alertname": "wear"}, "annotations": {},
                              "starts_at_ns": T0, "ends_at_ns": None}], receiver="r", group_key="k", group_labels={})
    body = encode_body(payload)
    sig = sign(SECRET, "msg_1", 1_700_000_000, body)
    wh = Webhook(SECRET)
    # verify() also checks the timestamp against its clock (tolerance 5 min), so for
    # a fixed old timestamp compare with its own signer; live verify() runs in the receiver
    assert wh.sign("msg_1", dt.datetime.fromtimestamp(1_700_000_000, dt.timezone.utc), body.decode()) == sig
    assert sign(SECRET, "msg_2", 1_700_000_000, body) != sig
    assert json.loads(body)["alerts"][0]["startsAt"] == rfc3339_ns(T0)
    with pytest.raises(ValueError, match="whsec_"):
        secret_key("not-a-secret")
    with pytest.raises(ValueError, match="secret"):
        WebhookConfig(url="http://127.0.0.1:1/h")
    with pytest.raises(ValueError, match="unknown key"):
        WebhookConfig.from_dict({"url": "http://127.0.0.1:1/h", "secret": SECRET, "retries": 3})
    with pytest.raises(ValueError, match="jitter"):
        WebhookConfig(url="http://127.0.0.1:1/h", secret=SECRET, jitter=2.0)
    with pytest.raises(ValueError, match="resend_interval_s"):
        AlertmanagerConfig("http://127.0.0.1:9093", resend_interval_s=0.0)


def test_rfc3339_matches_go_rfc3339nano():
    assert rfc3339_ns(T0 + 1) == "2025-12-06T05:46:40.000000001Z"
    assert rfc3339_ns(T0 + 500_000_000) == "2025-12-06T05:46:40.5Z"


statuses = st.sampled_from(["pending", "firing", "resolved"])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(statuses, st.integers(0, 5)), max_size=30))
def test_lifecycle_invariants_under_any_event_sequence(seq):
    """Whatever the rule engine sends: starts_at never moves inside an episode,
    time never goes back, firing never returns to pending, resolved has endsAt."""
    state, t = None, 0
    L = {"alertname": "wear", "site": "s", "actuator": "a"}
    for status, dt in seq:
        t += dt
        ev = AlertEvent("wear", "warning", status, T0 + t * S, starts_at_ns=T0 + t * S,
                        ends_at_ns=T0 + t * S if status == "resolved" else None, labels=L)
        new, tr, why = step(state, ev)
        if tr is None:
            assert new is state and why in ("duplicate", "stale", "invalid")
            continue
        assert (state["status"] if state else "inactive", new["status"]) != ("firing", "pending")
        if state is not None and not tr.new_episode:
            assert new["starts_at_ns"] == state["starts_at_ns"]
        if new["status"] == "resolved":
            assert new["ends_at_ns"] >= new["starts_at_ns"]
        assert state is None or new["t_ns"] >= state["t_ns"]
        state = new


def test_store_recovers_from_a_failed_commit(tmp_path):
    """A COMMIT that fails (here a deferred foreign key; in the field disk full or
    an I/O error) is rolled back and raised, and the next transaction works."""
    import sqlite3

    from piezowatch.monitor.alerts.store import AlertStore
    st = AlertStore(str(tmp_path / "piezowatch.db"))
    c = st.conn
    c.execute("PRAGMA foreign_keys=ON")
    c.execute("CREATE TABLE p(id INTEGER PRIMARY KEY)")
    c.execute("CREATE TABLE ch(pid INTEGER REFERENCES p(id) DEFERRABLE INITIALLY DEFERRED)")
    with pytest.raises(sqlite3.IntegrityError):
        with st.tx():
            c.execute("INSERT INTO ch VALUES(7)")  # fails only at COMMIT
    assert not c.in_transaction
    with st.tx():
        oid = st.enqueue("hook", "webhook", "f", T0, b"{}", webhook_id="msg_after")
    assert st.next_pending("hook")["id"] == oid and c.execute("SELECT COUNT(*) FROM ch").fetchone()[0] == 0
    st.close()
