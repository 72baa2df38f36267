"""AlertService end to end: real SQLite in a temp state dir, real HTTP receivers
on loopback verifying signatures with the standardwebhooks package."""

from __future__ import annotations

import sqlite3
import time

import pytest

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.payload import rfc3339_ns
from test_alerts_support import S, T0, Receiver, event, free_port, hook


@pytest.fixture
def rx():
    r = Receiver()
    yield r
    r.close()


def until(pred, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_firing_then_resolved_is_delivered_signed_with_event_times(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)], idle_poll_s=0.1) as svc:
        svc.start()
        svc.submit(event("overheating", "pending", 10))
        svc.submit(event("overheating", "firing", 70, starts_s=10, value=81.5))
        svc.submit(event("overheating", "resolved", 700, starts_s=10))
        assert svc.drain(20)
    got = rx.accepted()
    assert [r["payload"]["status"] for r in got] == ["firing", "resolved"]  # pending is not notified
    assert all(r["verified"] for r in rx.requests)
    fire, res = (r["payload"] for r in got)
    assert fire["version"] == "4" and fire["truncatedAlerts"] == 0 and fire["receiver"] == rx.url
    assert fire["groupKey"] == '{}/%s:{actuator="a1",alertname="overheating",site="lab"}' % rx.url
    assert fire["commonLabels"] == {"alertname": "overheating", "site": "lab", "actuator": "a1", "severity": "critical"}
    a = fire["alerts"][0]
    # startsAt is the episode's start (pending at t=10 s), in event time, not the delivery time
    assert a["startsAt"] == rfc3339_ns(T0 + 10 * S) == "2025-12-06T05:46:50Z"
    assert a["endsAt"] == "0001-01-01T00:00:00Z"
    r = res["alerts"][0]
    assert r["status"] == "resolved" and r["startsAt"] == a["startsAt"]
    assert r["endsAt"] == rfc3339_ns(T0 + 700 * S) == "2025-12-06T05:58:20Z"
    assert r["fingerprint"] == a["fingerprint"] and len(a["fingerprint"]) == 16
    # each notification has its own id; the timestamp is delivery (wall) time
    assert got[0]["id"] != got[1]["id"]
    assert abs(int(got[0]["ts"]) - time.time()) < 120


def test_dedupe_history_and_ack_independent_of_resolution(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)]) as svc:
        for t in (0, 1, 2, 3):  # the rule engine re-asserts each window
            svc.submit(event("wear", "firing", t, starts_s=0))
        fp = svc.active_alerts()[0]["fingerprint"]
        assert len(svc.deliveries()) == 1 and svc.stats()["dropped"]["duplicate"] == 3
        assert svc.ack(fp, "ana", "stroke checked with a gauge: -5.4 %")
        svc.submit(event("wear", "resolved", 50, starts_s=0))
        a = svc.alert(fp)
        assert a["status"] == "resolved" and a["acked_by"] == "ana" and a["ends_at_ns"] == T0 + 50 * S
        assert svc.ack(fp, "bo", "ok") and svc.alert(fp)["status"] == "resolved"
        # a new episode clears the acknowledgement and has a new startsAt
        svc.submit(event("wear", "firing", 90))
        a = svc.alert(fp)
        assert a["acked_by"] is None and a["starts_at_ns"] == T0 + 90 * S
        kinds = [(h["kind"], h["to_status"]) for h in reversed(svc.history(fp))]
        assert kinds == [("transition", "firing"), ("ack", "firing"), ("transition", "resolved"),
                         ("ack", "resolved"), ("transition", "firing")]
        assert svc.ack("0000000000000000", "x") is False
        # out-of-order and impossible events are dropped and traced
        svc.submit(event("wear", "pending", 80))
        svc.submit(event("wear", "pending", 95))
        assert svc.alert(fp)["status"] == "firing"
        assert [h["detail"]["reason"] for h in svc.history(fp, 2)] == ["invalid", "stale"]


def test_inhibition_broken_wire_mutes_temperature_and_wear_then_releases(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)], idle_poll_s=0.1) as svc:
        svc.start()
        svc.submit(event("broken_wire", "firing", 0))
        svc.submit(event("overheating", "firing", 5))                # same actuator: inhibited
        svc.submit(event("wear", "firing", 6))                       # same actuator: inhibited
        svc.submit(event("overheating", "firing", 7, actuator="a2"))  # other actuator: not
        svc.submit(event("insulation_degradation", "firing", 8))     # not inhibited by broken_wire
        assert svc.drain(20)
        names = [(r["payload"]["alerts"][0]["labels"]["alertname"], r["payload"]["alerts"][0]["labels"]["actuator"])
                 for r in rx.accepted()]
        assert names == [("broken_wire", "a1"), ("overheating", "a2"), ("insulation_degradation", "a1")]
        act = {(a["labels"]["alertname"], a["labels"]["actuator"]): a["suppressed"] for a in svc.active_alerts()}
        assert act[("overheating", "a1")] and act[("wear", "a1")] and not act[("overheating", "a2")]
        # the inhibited overheating resolves while muted: no resolved notification for it
        svc.submit(event("overheating", "resolved", 20))
        # the wire is repaired: wear (still firing) is notified now, with its own startsAt
        svc.submit(event("broken_wire", "resolved", 30))
        assert svc.drain(20)
        tail = [(r["payload"]["status"], r["payload"]["alerts"][0]["labels"]["alertname"],
                 r["payload"]["alerts"][0]["startsAt"]) for r in rx.accepted()[3:]]
        assert tail == [("resolved", "broken_wire", rfc3339_ns(T0)), ("firing", "wear", rfc3339_ns(T0 + 6 * S))]


def test_breakdown_inhibits_insulation_degradation(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)]) as svc:
        svc.submit(event("dielectric_breakdown", "firing", 0))
        svc.submit(event("insulation_degradation", "firing", 1))
        rows = svc.deliveries(limit=10, with_body=True)
        assert [d["body"]["alerts"][0]["labels"]["alertname"] for d in rows] == ["dielectric_breakdown"]
        h = svc.history(svc.active_alerts()[1]["fingerprint"], 1)[0]
        assert h["kind"] == "suppressed" and h["detail"]["reason"].startswith("inhibited by dielectric_breakdown")


def test_silence_with_matchers_and_expiry(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)]) as svc:
        sid = svc.add_silence(['alertname=~"over.*"', "actuator=a1"], T0, T0 + 100 * S, "ana", "bench test")
        svc.submit(event("overheating", "firing", 10))             # silenced
        svc.submit(event("overheating", "firing", 11, actuator="a2"))  # matcher actuator=a1 fails
        svc.submit(event("wear", "firing", 12))                    # alertname fails
        assert len(svc.deliveries()) == 2
        oh = [a for a in svc.active_alerts() if a["labels"] == {"alertname": "overheating", "site": "lab", "actuator": "a1"}][0]
        assert oh["suppressed"] and svc.history(oh["fingerprint"], 1)[0]["detail"]["reason"] == f"silenced by {sid}"
        assert svc.silences()[0]["created_by"] == "ana" and not svc.silences()[0]["expired"]
        assert svc.expire_silence(sid) and not svc.expire_silence(sid)
        # released at the alert's own event time, not at t = 0
        assert [(h["kind"], h["t_ns"]) for h in svc.history(oh["fingerprint"], 1)] == [("released", T0 + 10 * S)]
        rows = svc.deliveries(limit=10, with_body=True)
        assert len(rows) == 3 and rows[0]["fingerprint"] == oh["fingerprint"]
        assert rows[0]["body"]["alerts"][0]["startsAt"] == rfc3339_ns(T0 + 10 * S)
        # a silence ends in event time: a firing after its end is not muted
        svc.add_silence(["alertname=depolarisation"], T0, T0 + 20 * S, "ana")
        svc.submit(event("depolarisation", "firing", 19))
        svc.submit(event("depolarisation", "firing", 25, actuator="a9"))
        assert len(svc.deliveries()) == 4
    with pytest.raises(ValueError):
        AlertService(str(tmp_path)).add_silence([], T0, T0 + 1, "x")


def test_grouping_by_actuator_carries_the_group(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url, group_by=["site", "actuator"])]) as svc:
        svc.submit(event("overheating", "firing", 0))
        svc.submit(event("intermittent_connection", "firing", 1))
        svc.submit(event("overheating", "resolved", 2, starts_s=0))
        b = [d["body"] for d in svc.deliveries(limit=10, with_body=True, oldest_first=True)]
        assert [len(p["alerts"]) for p in b] == [1, 2, 2]
        assert b[1]["groupLabels"] == {"actuator": "a1", "site": "lab"}
        assert b[1]["commonLabels"] == {"actuator": "a1", "site": "lab", "severity": "critical"}
        # still firing in the group, so the group's status is firing; the alert itself is resolved
        assert b[2]["status"] == "firing" and b[2]["alerts"][0]["status"] == "resolved"


def test_receiver_down_then_up_everything_delivered_same_ids(tmp_path):
    port = free_port()  # nobody listens yet: connection refused
    url = f"http://127.0.0.1:{port}/hook"
    with AlertService(str(tmp_path), webhooks=[hook(url, initial_backoff_s=0.05, max_backoff_s=0.3)], idle_poll_s=0.1) as svc:
        svc.start()
        for i in range(20):
            svc.submit(event("wear", "firing", i, actuator=f"a{i}"))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and svc.deliveries(limit=1, oldest_first=True)[0]["attempts"] < 6:
            time.sleep(0.05)
        first = svc.deliveries(limit=1, oldest_first=True)[0]
        assert first["attempts"] >= 6 and first["status"] == "pending" and "ConnectError" in first["last_error"]
        # each retry was scheduled after the back-off, within its cap (0.3 s)
        delays = [(a["next_attempt_wall_ns"] - a["wall_ns"]) / 1e9 for a in svc.attempts(first["id"])]
        assert all(0 < d <= 0.3 for d in delays) and max(delays) > 0.05  # it grew past the initial 0.05 s
        rx = Receiver(port=port)
        try:
            assert svc.drain(30)
            got = rx.accepted()
            assert [r["payload"]["alerts"][0]["labels"]["actuator"] for r in got] == [f"a{i}" for i in range(20)]
            assert got[0]["id"] == first["webhook_id"]
            assert len({r["id"] for r in got}) == 20
        finally:
            rx.close()


def test_retry_after_rejected_and_gone(tmp_path):
    # 503 with Retry-After: 2, then 200 -> the next attempt is scheduled 2 s on
    r503 = Receiver(lambda n, h, p: (503, {"Retry-After": "2"}) if n == 0 else (200, {}))
    r400 = Receiver(lambda n, h, p: (400, {}) if n == 0 else (200, {}))
    r410 = Receiver(lambda n, h, p: (410, {}) if n == 0 else (200, {}))
    try:
        hooks = [hook(r503.url, name="a", jitter=0.0), hook(r400.url, name="b"), hook(r410.url, name="c")]
        with AlertService(str(tmp_path), webhooks=hooks, idle_poll_s=0.1) as svc:
            svc.start()
            svc.submit(event("wear", "firing", 0))
            svc.submit(event("overheating", "firing", 1))
            done = lambda name: [d["status"] for d in svc.deliveries(name)]
            assert until(lambda: done("a") == ["delivered", "delivered"] and "pending" not in done("b"))
            assert until(lambda: {e["name"]: e for e in svc.endpoints()}["c"]["disabled"] == 1)
            a = svc.deliveries("a", limit=10, oldest_first=True)
            att = svc.attempts(a[0]["id"])
            assert att[0]["code"] == 503 and att[1]["code"] == 200
            # honoured: scheduled 2 s after the 503 (not the 0.05 s back-off)
            assert (att[1]["wall_ns"] - att[0]["wall_ns"]) / 1e9 >= 1.9
            b = svc.deliveries("b", limit=10, oldest_first=True)
            assert [d["status"] for d in b] == ["rejected", "delivered"] and b[0]["last_code"] == 400
            time.sleep(0.3)  # a disabled endpoint sends nothing more
            c = svc.deliveries("c", limit=10, oldest_first=True)
            assert [d["status"] for d in c] == ["pending", "pending"] and len(r410.requests) == 1
            ep = {e["name"]: e for e in svc.endpoints()}
            assert ep["c"]["disabled"] == 1 and "410" in ep["c"]["reason"] and ep["a"]["disabled"] == 0
            svc.enable_endpoint("c")
            assert svc.drain(20)
            got = r410.accepted()
            assert [d["webhook_id"] for d in c] == [g["id"] for g in got]  # same ids after re-enabling
    finally:
        for r in (r503, r400, r410):
            r.close()


def test_stuck_endpoint_does_not_block_others(tmp_path):
    release = __import__("threading").Event()
    slow = Receiver(lambda n, h, p: (release.wait(30), (200, {}))[1])
    fast = Receiver()
    try:
        hooks = [hook(slow.url, name="slow", timeout_s=60), hook(fast.url, name="fast")]
        with AlertService(str(tmp_path), webhooks=hooks, idle_poll_s=0.1) as svc:
            svc.start()
            for i in range(10):
                svc.submit(event("wear", "firing", i, actuator=f"a{i}"))
            assert slow.wait(lambda q: len(q) >= 1, 20)  # the slow one hangs on its first ...
            assert fast.wait(lambda q: len(q) == 10, 20)  # ... while the fast one gets all ten
            assert len(slow.requests) == 1
            release.set()
            assert svc.drain(20)
            assert len(slow.accepted()) == 10
    finally:
        release.set()
        slow.close(); fast.close()


def test_restart_resumes_pending_and_firing_state(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}/hook"
    svc = AlertService(str(tmp_path), webhooks=[hook(url)])
    svc.submit(event("overheating", "firing", 3, starts_s=1))
    svc.submit(event("wear", "firing", 4))
    wid = [d["webhook_id"] for d in svc.deliveries(oldest_first=True)]
    svc.close()  # never started: nothing delivered
    # the database is real SQLite in WAL mode on disk
    con = sqlite3.connect(str(tmp_path / "piezowatch.db"))
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("SELECT COUNT(*) FROM outbox WHERE status='pending'").fetchone()[0] == 2
    con.close()
    rx = Receiver(port=port)
    try:
        with AlertService(str(tmp_path), webhooks=[hook(url)], idle_poll_s=0.1) as svc2:
            assert {a["labels"]["alertname"]: a["starts_at_ns"] for a in svc2.active_alerts()} == \
                {"overheating": T0 + 1 * S, "wear": T0 + 4 * S}
            svc2.start()
            assert svc2.drain(20)
            got = rx.accepted()
            assert [g["id"] for g in got] == wid
            assert got[0]["payload"]["alerts"][0]["startsAt"] == rfc3339_ns(T0 + 1 * S)
            # resolution after the restart keeps the original startsAt
            svc2.submit(event("overheating", "resolved", 9, starts_s=5))
            assert svc2.drain(20)
            last = rx.accepted()[-1]["payload"]["alerts"][0]
            assert last["startsAt"] == rfc3339_ns(T0 + 1 * S) and last["endsAt"] == rfc3339_ns(T0 + 9 * S)
    finally:
        rx.close()


def test_second_process_on_same_state_dir_refused(tmp_path):
    a = AlertService(str(tmp_path))
    b = AlertService(str(tmp_path))
    try:
        a.start()
        with pytest.raises(RuntimeError, match="another process"):
            b.start()
    finally:
        a.close(); b.close()


def test_order_per_endpoint_1000_transitions_two_endpoints(tmp_path):
    r1, r2 = Receiver(), Receiver()
    try:
        with AlertService(str(tmp_path), webhooks=[hook(r1.url, name="one"), hook(r2.url, name="two")],
                          idle_poll_s=0.1) as svc:
            svc.start()
            evs = []
            for i in range(500):  # 500 alerts x (firing, resolved) = 1000 transitions
                evs += [event("wear", "firing", 2 * i, actuator=f"a{i % 7}"),
                        event("wear", "resolved", 2 * i + 1, starts_s=2 * i, actuator=f"a{i % 7}")]
            for k in range(0, len(evs), 100):
                svc.submit_many(evs[k:k + 100])
            assert svc.drain(120)
        for r in (r1, r2):
            got = r.accepted()
            seq = [(g["payload"]["alerts"][0]["status"], g["payload"]["alerts"][0]["startsAt"]) for g in got]
            assert len(got) == 1000 and len({g["id"] for g in got}) == 1000
            exp = []
            for i in range(500):
                exp += [("firing", rfc3339_ns(T0 + 2 * i * S)), ("resolved", rfc3339_ns(T0 + 2 * i * S))]
            assert seq == exp
    finally:
        r1.close(); r2.close()


def test_max_attempts_dead_letters_and_moves_on(tmp_path):
    rx = Receiver(lambda n, h, p: (500, {}) if n < 3 else (200, {}))
    try:
        with AlertService(str(tmp_path), webhooks=[hook(rx.url, max_attempts=3)], idle_poll_s=0.1) as svc:
            svc.start()
            svc.submit(event("wear", "firing", 0))
            svc.submit(event("overheating", "firing", 1))
            assert svc.drain(20)
            rows = svc.deliveries(limit=10, oldest_first=True)
            assert [(d["status"], d["attempts"], d["last_code"]) for d in rows] == [("failed", 3, 500), ("delivered", 1, 200)]
            assert [a["outcome"] for a in svc.attempts(rows[0]["id"])] == ["retry"] * 3
            assert svc.deliveries(status="failed")[0]["fingerprint"] == rows[0]["fingerprint"]
    finally:
        rx.close()


def test_finished_deliveries_pruned_pending_kept_history_whole(tmp_path, rx):
    with AlertService(str(tmp_path), webhooks=[hook(rx.url)], idle_poll_s=0.1) as svc:
        svc.start()
        svc.submit(event("wear", "firing", 0))
        assert svc.drain(20)
        svc.stop()
        svc.submit(event("overheating", "firing", 1))  # stays pending: no worker
        assert svc.store.prune_deliveries(time.time_ns() + 1) == 1
        assert [d["status"] for d in svc.deliveries()] == ["pending"]
        assert len(svc.history()) == 2


def test_malformed_event_rejected_and_counted_batch_kept(tmp_path):
    import numpy as np
    from piezowatch.rules.alert import AlertEvent
    with AlertService(str(tmp_path), webhooks=[hook("http://127.0.0.1:9/h")]) as svc:
        bad = AlertEvent("wear", "warning", "firing", "not a time", 0, labels={"alertname": "wear", "actuator": "b"})
        ok = event("wear", "firing", 1, value=np.float32(0.061))  # numpy value from an estimator
        # starts in the year ~33658: its payload cannot be rendered, after the lifecycle step succeeded
        far = AlertEvent("wear", "warning", "firing", 10**21, 10**21, labels={"alertname": "wear", "actuator": "c"})
        svc.submit_many([bad, ok, far])
        assert svc.stats()["dropped"]["error"] == 2
        assert svc.stats()["transitions"] == 1  # the rolled-back event is not counted as a transition
        [a] = svc.active_alerts()
        assert a["labels"]["actuator"] == "a1" and abs(a["value"] - 0.061) < 1e-6
        assert len(svc.deliveries()) == 1


def test_configured_from_the_contract_toml(tmp_path, rx):
    from piezowatch.monitor.config import delivery_kwargs, load_config
    (tmp_path / "secret").write_text(__import__("test_alerts_support").SECRET + "\n")
    toml = tmp_path / "piezowatch.toml"
    toml.write_text(f'[state]\ndir = "{tmp_path / "state"}"\n\n[[webhook]]\nurl = "{rx.url}"\n'
                    f'secret_file = "{tmp_path / "secret"}"\n')
    cfg = load_config(toml)
    with AlertService(str(cfg.state.dir), **delivery_kwargs(cfg), idle_poll_s=0.1) as svc:
        svc.start()
        svc.submit(event("depolarisation", "firing", 3))
        assert svc.drain(20)
    [got] = rx.accepted()
    assert got["verified"] and got["payload"]["alerts"][0]["labels"]["alertname"] == "depolarisation"
