"""A database written before fingerprints were Alertmanager's (sha256 prefixes) is
migrated on open: alerts re-keyed, their history and deliveries following, the old ids
still answered."""

from __future__ import annotations

import hashlib
import json
import sqlite3

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.store import DB_NAME, SCHEMA_VERSION, AlertStore
from piezowatch.rules.alert import fingerprint
from test_alerts_support import T0, event


def old_fingerprint(labels: dict[str, str]) -> str:
    """The formula of the databases before schema version 2."""
    return hashlib.sha256(json.dumps(sorted(labels.items()), separators=(",", ":")).encode()).hexdigest()[:16]


def old_database(state_dir) -> tuple[str, str]:
    """An old-style database with one firing alert (labels without ``severity``, as the
    compensation stage makes them) and its history and a queued delivery."""
    path = str(state_dir / DB_NAME)
    st = AlertStore(path)
    labels = {"alertname": "compensation_fallback", "site": "lab", "actuator": "a1"}
    old = old_fingerprint(labels)
    with st.tx() as c:
        st.put_alert({"fingerprint": old, "rule": "compensation_fallback", "severity": "warning", "status": "firing",
                      "starts_at_ns": T0, "ends_at_ns": None, "t_ns": T0, "labels": labels, "annotations": {},
                      "value": None, "notified": True, "acked_by": None, "acked_at_ns": None, "ack_comment": None})
        st.add_history(old, "transition", "inactive", "firing", T0, {})
        st.enqueue("ops", "webhook", old, T0, b'{"frozen": true}', webhook_id="msg_old")
        c.execute("PRAGMA user_version=0")
    st.close()
    return old, fingerprint({**labels, "severity": "warning"})


def test_old_fingerprints_are_migrated_and_still_answered(tmp_path):
    old, new = old_database(tmp_path)
    assert old != new
    with AlertService(str(tmp_path)) as svc:
        assert [a["fingerprint"] for a in svc.active_alerts()] == [new]
        assert [h["fingerprint"] for h in svc.history()] == [new]
        assert [d["fingerprint"] for d in svc.deliveries()] == [new]
        assert svc.deliveries()[0]["webhook_id"] == "msg_old"        # a queued body is not rewritten
        assert svc.ack(old, "ana", "by the old id")                  # bookmarks and old links keep working
        assert svc.alert(old)["acked_by"] == "ana" and svc.alert(new)["acked_by"] == "ana"
        assert [h["kind"] for h in svc.history(old)] == ["ack", "transition"]
        # the next transition of the same alert lands on the migrated row, not a new one
        ev = event("compensation_fallback", "resolved", 5, starts_s=0, severity="warning")
        assert ev.fingerprint == new
        svc.submit(ev)
        assert [(a["fingerprint"], a["status"]) for a in svc.alerts()] == [(new, "resolved")]
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("SELECT old, new FROM fingerprint_aliases").fetchall() == [(old, new)]


def test_a_current_database_is_left_alone(tmp_path):
    with AlertService(str(tmp_path)) as svc:
        svc.submit(event("wear", "firing", 1))
        fp = svc.active_alerts()[0]["fingerprint"]
    with AlertService(str(tmp_path)) as svc:  # re-opened: no migration runs again
        assert [a["fingerprint"] for a in svc.active_alerts()] == [fp]
    with sqlite3.connect(tmp_path / DB_NAME) as conn:
        assert conn.execute("SELECT COUNT(*) FROM fingerprint_aliases").fetchone()[0] == 0
