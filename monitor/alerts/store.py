"""SQLite persistence of alerts: states, full history, silences, the delivery
outbox and the delivery log, in ``<state_dir>/piezowatch.db`` (WAL).

Durability choice: the connection that records transitions (``submit``) runs
``synchronous=FULL``: in WAL mode NORMAL can lose the last commits on power
loss, and an acknowledged alert must not be lost (docs/contract.md: Alerts: on disk
before acknowledged); measured ~1 ms per commit here. Delivery workers run
``synchronous=NORMAL``: losing a "delivered" mark on power loss only re-sends
the notification with the same ``webhook-id``, which the receiver dedupes.
A kill -9 loses nothing in either mode (WAL survives process death).

The query methods (``active_alerts``, ``history``, ``deliveries``,
``attempts``, ``silences``, ``endpoints``, ``stats``) return plain dicts and
can be used from any thread through its own ``AlertStore`` (HTTP API, metrics).

>>> import tempfile, os
>>> d = tempfile.mkdtemp()
>>> st = AlertStore(os.path.join(d, "piezowatch.db"))
>>> with st.tx():
...     st.put_alert({"fingerprint": "f", "rule": "wear", "severity": "warning", "status": "firing",
...                   "starts_at_ns": 5, "ends_at_ns": None, "t_ns": 5, "labels": {"alertname": "wear"},
...                   "annotations": {}, "value": 0.06, "notified": True,
...                   "acked_by": None, "acked_at_ns": None, "ack_comment": None})
...     oid = st.enqueue("hook", "webhook", "f", 5, b"{}", webhook_id="msg_1")
>>> [a["status"] for a in st.active_alerts()], st.next_pending("hook")["webhook_id"]
(['firing'], 'msg_1')
>>> st.close()
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import threading
import time
from typing import Any, Iterator

DB_NAME = "piezowatch.db"

SCHEMA = """
CREATE TABLE IF NOT EXISTS alerts(
  fingerprint TEXT PRIMARY KEY, rule TEXT, severity TEXT, status TEXT,
  starts_at_ns INTEGER, ends_at_ns INTEGER, t_ns INTEGER,
  labels TEXT, annotations TEXT, value REAL, notified INTEGER,
  acked_by TEXT, acked_at_ns INTEGER, ack_comment TEXT, updated_wall_ns INTEGER);
CREATE INDEX IF NOT EXISTS alerts_status ON alerts(status);
CREATE TABLE IF NOT EXISTS history(
  id INTEGER PRIMARY KEY AUTOINCREMENT, fingerprint TEXT, kind TEXT,
  from_status TEXT, to_status TEXT, t_ns INTEGER, detail TEXT, wall_ns INTEGER);
CREATE INDEX IF NOT EXISTS history_fp ON history(fingerprint, id);
CREATE TABLE IF NOT EXISTS outbox(
  id INTEGER PRIMARY KEY AUTOINCREMENT, endpoint TEXT, kind TEXT, fingerprint TEXT,
  t_ns INTEGER, webhook_id TEXT UNIQUE, body BLOB, status TEXT, attempts INTEGER,
  next_attempt_wall_ns INTEGER, last_code INTEGER, last_error TEXT,
  created_wall_ns INTEGER, done_wall_ns INTEGER);
CREATE INDEX IF NOT EXISTS outbox_pending ON outbox(endpoint, status, id);
CREATE INDEX IF NOT EXISTS outbox_status ON outbox(status, endpoint);
CREATE TABLE IF NOT EXISTS attempts(
  id INTEGER PRIMARY KEY AUTOINCREMENT, outbox_id INTEGER, attempt INTEGER,
  wall_ns INTEGER, code INTEGER, outcome TEXT, error TEXT, duration_s REAL, next_attempt_wall_ns INTEGER);
CREATE INDEX IF NOT EXISTS attempts_outbox ON attempts(outbox_id);
CREATE TABLE IF NOT EXISTS silences(
  id TEXT PRIMARY KEY, matchers TEXT, starts_at_ns INTEGER, ends_at_ns INTEGER,
  created_by TEXT, comment TEXT, created_wall_ns INTEGER, expired_wall_ns INTEGER);
CREATE TABLE IF NOT EXISTS endpoints(
  name TEXT PRIMARY KEY, url TEXT, disabled INTEGER, reason TEXT, changed_wall_ns INTEGER);
CREATE TABLE IF NOT EXISTS fingerprint_aliases(old TEXT PRIMARY KEY, new TEXT);
"""
# PRAGMA user_version of the database. 2: fingerprints are Alertmanager's (FNV-1a over the
# final label set); databases of version 0/1 held sha256 prefixes and are migrated on open.
SCHEMA_VERSION = 2

ALERT_COLS = ("fingerprint", "rule", "severity", "status", "starts_at_ns", "ends_at_ns", "t_ns",
              "labels", "annotations", "value", "notified", "acked_by", "acked_at_ns", "ack_comment")
OUTBOX_STATUSES = ("pending", "delivered", "rejected", "failed")


def _wall_ns() -> int:
    return time.time_ns()


class AlertStore:
    """One SQLite connection on the alert database (use one per thread)."""

    def __init__(self, path: str, synchronous: str = "FULL", timeout_s: float = 30.0):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.path = path
        # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a
        # transition and its outbox rows are one write transaction.
        self.conn = sqlite3.connect(path, timeout=timeout_s, isolation_level=None, check_same_thread=False)
        self.conn.row_factory = sqlite3.Row
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute(f"PRAGMA synchronous={synchronous}")
        self.conn.execute(f"PRAGMA busy_timeout={int(timeout_s * 1000)}")
        self._lock = threading.RLock()
        self._depth = 0
        with self.tx():
            # statement by statement: executescript would commit on its own
            for stmt in SCHEMA.split(";"):
                if stmt.strip():
                    self.conn.execute(stmt)
            self._migrate()

    def _migrate(self) -> None:
        """Bring an older database to :data:`SCHEMA_VERSION` inside the open transaction.

        Version 2 re-keys every alert by the fingerprint Alertmanager computes; the
        alert's history and delivery rows follow it, and the old id stays an alias
        (``fingerprint_aliases``) that the API still answers to. Notification bodies
        already queued keep the id they were frozen with (their ``webhook-id`` and
        bytes do not change on a retry). Where two old alerts share a new fingerprint
        (an alert without a ``severity`` label and the same one with it) the newer wins."""
        if self.conn.execute("PRAGMA user_version").fetchone()[0] >= SCHEMA_VERSION:
            return
        from piezowatch.rules.alert import fingerprint, final_labels

        rows = self.conn.execute("SELECT fingerprint, labels, severity FROM alerts ORDER BY t_ns, fingerprint").fetchall()
        for old, labels, severity in rows:
            new = fingerprint(final_labels(json.loads(labels), severity))
            if new == old:
                continue
            self.conn.execute("INSERT OR REPLACE INTO fingerprint_aliases(old, new) VALUES(?, ?)", (old, new))
            self.conn.execute("UPDATE OR REPLACE alerts SET fingerprint=? WHERE fingerprint=?", (new, old))
            for table in ("history", "outbox"):
                self.conn.execute(f"UPDATE {table} SET fingerprint=? WHERE fingerprint=?", (new, old))
        self.conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def resolve(self, fp: str) -> str:
        """The current fingerprint of ``fp``: itself, or what a migrated old id became."""
        row = self.conn.execute("SELECT new FROM fingerprint_aliases WHERE old=?", (fp,)).fetchone()
        return row[0] if row else fp

    def close(self) -> None:
        self.conn.close()

    @contextlib.contextmanager
    def tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (re-entrant); committed, hence on disk, on exit."""
        with self._lock:
            if self._depth:
                self._depth += 1
                try:
                    yield self.conn
                finally:
                    self._depth -= 1
                return
            self.conn.execute("BEGIN IMMEDIATE")
            self._depth = 1
            try:
                yield self.conn
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
            else:
                try:
                    self.conn.execute("COMMIT")
                except BaseException:
                    # a failed COMMIT (disk full, I/O error, busy) can leave the
                    # transaction open: every later BEGIN would then fail for good
                    if self.conn.in_transaction:
                        self.conn.execute("ROLLBACK")
                    raise
            finally:
                self._depth = 0

    # -- alerts ---------------------------------------------------------
    @staticmethod
    def _alert(row: sqlite3.Row) -> dict[str, Any]:
        d = dict(row)
        d["labels"] = json.loads(d["labels"])
        d["annotations"] = json.loads(d["annotations"])
        d["notified"] = bool(d["notified"])
        d.pop("updated_wall_ns", None)
        return d

    def get_alert(self, fp: str) -> dict[str, Any] | None:
        row = self.conn.execute("SELECT * FROM alerts WHERE fingerprint=?", (fp,)).fetchone()
        return self._alert(row) if row else None

    def put_alert(self, a: dict[str, Any]) -> None:
        vals = [a[c] for c in ALERT_COLS]
        vals[7], vals[8], vals[10] = json.dumps(a["labels"], sort_keys=True), json.dumps(a["annotations"], sort_keys=True), int(bool(a["notified"]))
        self.conn.execute(
            f"INSERT OR REPLACE INTO alerts({','.join(ALERT_COLS)},updated_wall_ns) VALUES({','.join('?' * len(ALERT_COLS))},?)",
            (*vals, _wall_ns()))

    def alerts(self, status: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
        if status:
            q = f"SELECT * FROM alerts WHERE status IN ({','.join('?' * len(status))}) ORDER BY starts_at_ns, fingerprint"
            return [self._alert(r) for r in self.conn.execute(q, status)]
        return [self._alert(r) for r in self.conn.execute("SELECT * FROM alerts ORDER BY starts_at_ns, fingerprint")]

    def active_alerts(self) -> list[dict[str, Any]]:
        """Alerts pending or firing, oldest first; each dict has the stored state
        plus ``suppressed`` (firing but not notified: inhibited or silenced)."""
        out = self.alerts(("pending", "firing"))
        for a in out:
            a["suppressed"] = a["status"] == "firing" and not a["notified"]
        return out

    def firing(self) -> list[dict[str, Any]]:
        return self.alerts(("firing",))

    # -- history --------------------------------------------------------
    def add_history(self, fp: str, kind: str, from_status: str | None, to_status: str | None,
                    t_ns: int | None, detail: dict[str, Any] | None = None) -> None:
        self.conn.execute(
            "INSERT INTO history(fingerprint,kind,from_status,to_status,t_ns,detail,wall_ns) VALUES(?,?,?,?,?,?,?)",
            (fp, kind, from_status, to_status, t_ns, json.dumps(detail or {}, sort_keys=True), _wall_ns()))

    def history(self, fingerprint: str | None = None, limit: int = 100, before_id: int | None = None) -> list[dict[str, Any]]:
        """History rows, newest first: kinds ``transition``, ``suppressed``,
        ``released``, ``ack``, ``silence``, ``dropped``."""
        q, args = "SELECT * FROM history WHERE 1=1", []
        if fingerprint is not None:
            q += " AND fingerprint=?"; args.append(fingerprint)
        if before_id is not None:
            q += " AND id<?"; args.append(before_id)
        q += " ORDER BY id DESC LIMIT ?"; args.append(int(limit))
        out = []
        for r in self.conn.execute(q, args):
            d = dict(r); d["detail"] = json.loads(d["detail"]); out.append(d)
        return out

    # -- outbox ---------------------------------------------------------
    def enqueue(self, endpoint: str, kind: str, fp: str, t_ns: int, body: bytes, webhook_id: str | None) -> int:
        cur = self.conn.execute(
            "INSERT INTO outbox(endpoint,kind,fingerprint,t_ns,webhook_id,body,status,attempts,next_attempt_wall_ns,created_wall_ns)"
            " VALUES(?,?,?,?,?,?,'pending',0,0,?)", (endpoint, kind, fp, t_ns, webhook_id, body, _wall_ns()))
        return int(cur.lastrowid)

    def next_pending(self, endpoint: str) -> dict[str, Any] | None:
        """The oldest undelivered row of ``endpoint``: per-endpoint order is outbox id order."""
        row = self.conn.execute(
            "SELECT * FROM outbox WHERE endpoint=? AND status='pending' ORDER BY id LIMIT 1", (endpoint,)).fetchone()
        return dict(row) if row else None

    def record_attempt(self, outbox_id: int, attempt: int, code: int | None, outcome: str, error: str | None,
                       duration_s: float, status: str, next_attempt_wall_ns: int = 0,
                       wall_ns: int | None = None) -> None:
        """Log one attempt and move the row on, in one transaction (the log stage). ``wall_ns``:
        when the attempt ended (default: now)."""
        now = _wall_ns() if wall_ns is None else int(wall_ns)
        with self.tx() as c:
            c.execute("INSERT INTO attempts(outbox_id,attempt,wall_ns,code,outcome,error,duration_s,next_attempt_wall_ns)"
                      " VALUES(?,?,?,?,?,?,?,?)", (outbox_id, attempt, now, code, outcome, error, duration_s,
                                                   next_attempt_wall_ns or None))
            c.execute("UPDATE outbox SET attempts=?, status=?, next_attempt_wall_ns=?, last_code=?, last_error=?,"
                      " done_wall_ns=? WHERE id=?",
                      (attempt, status, next_attempt_wall_ns, code, error, now if status != "pending" else None, outbox_id))

    @staticmethod
    def _delivery(row: sqlite3.Row, body: bool) -> dict[str, Any]:
        d = dict(row)
        if body:
            d["body"] = json.loads(d["body"])
        else:
            d.pop("body", None)
        return d

    def deliveries(self, endpoint: str | None = None, status: str | None = None, limit: int = 100,
                   fingerprint: str | None = None, with_body: bool = False, oldest_first: bool = False) -> list[dict[str, Any]]:
        """The delivery log: outbox rows (newest first unless ``oldest_first``)
        with status ``pending|delivered|rejected|failed``, attempts, last code."""
        q, args = "SELECT * FROM outbox WHERE 1=1", []
        for col, v in (("endpoint", endpoint), ("status", status), ("fingerprint", fingerprint)):
            if v is not None:
                q += f" AND {col}=?"; args.append(v)
        q += f" ORDER BY id {'ASC' if oldest_first else 'DESC'} LIMIT ?"; args.append(int(limit))
        return [self._delivery(r, with_body) for r in self.conn.execute(q, args)]

    def attempts(self, outbox_id: int) -> list[dict[str, Any]]:
        return [dict(r) for r in self.conn.execute("SELECT * FROM attempts WHERE outbox_id=? ORDER BY id", (outbox_id,))]

    def stats(self) -> dict[str, Any]:
        """Counts for metrics: outbox rows by (endpoint, status), alerts by status."""
        out: dict[str, Any] = {"outbox": {}, "alerts": {}}
        for r in self.conn.execute("SELECT endpoint, status, COUNT(*) n FROM outbox GROUP BY endpoint, status"):
            out["outbox"].setdefault(r["endpoint"], {})[r["status"]] = r["n"]
        for r in self.conn.execute("SELECT status, COUNT(*) n FROM alerts GROUP BY status"):
            out["alerts"][r["status"]] = r["n"]
        return out

    def prune_deliveries(self, before_wall_ns: int) -> int:
        """Delete finished (delivered, rejected, failed) outbox rows and their
        attempts finished before ``before_wall_ns``; pending rows are never
        touched, and the alert history is kept whole. Returns rows deleted."""
        with self.tx() as c:
            c.execute("DELETE FROM attempts WHERE outbox_id IN (SELECT id FROM outbox WHERE status!='pending'"
                      " AND done_wall_ns < ?)", (before_wall_ns,))
            return c.execute("DELETE FROM outbox WHERE status!='pending' AND done_wall_ns < ?", (before_wall_ns,)).rowcount

    # -- silences -------------------------------------------------------
    def put_silence(self, sid: str, matchers: list[dict[str, Any]], starts_at_ns: int, ends_at_ns: int,
                    created_by: str, comment: str) -> None:
        self.conn.execute("INSERT INTO silences VALUES(?,?,?,?,?,?,?,NULL)",
                          (sid, json.dumps(matchers), int(starts_at_ns), int(ends_at_ns), created_by, comment, _wall_ns()))

    def expire_silence(self, sid: str) -> bool:
        cur = self.conn.execute("UPDATE silences SET expired_wall_ns=? WHERE id=? AND expired_wall_ns IS NULL",
                                (_wall_ns(), sid))
        return cur.rowcount == 1

    def silences(self) -> list[dict[str, Any]]:
        out = []
        for r in self.conn.execute("SELECT * FROM silences ORDER BY created_wall_ns, id"):
            d = dict(r); d["matchers"] = json.loads(d["matchers"]); d["expired"] = d["expired_wall_ns"] is not None
            out.append(d)
        return out

    # -- endpoints ------------------------------------------------------
    def set_endpoint(self, name: str, url: str, disabled: bool, reason: str | None) -> None:
        self.conn.execute("INSERT INTO endpoints VALUES(?,?,?,?,?) ON CONFLICT(name) DO UPDATE SET"
                          " url=excluded.url, disabled=excluded.disabled, reason=excluded.reason,"
                          " changed_wall_ns=excluded.changed_wall_ns", (name, url, int(disabled), reason, _wall_ns()))

    def endpoint(self, name: str) -> dict[str, Any] | None:
        r = self.conn.execute("SELECT * FROM endpoints WHERE name=?", (name,)).fetchone()
        return dict(r) if r else None

    def endpoints(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self.conn.execute("SELECT * FROM endpoints ORDER BY name")]
