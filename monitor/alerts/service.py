"""``AlertService``: the entry point of alert delivery (issue 6, docs/contract.md: Alerts).

``submit(event)`` runs the notify pipeline inside one SQLite write transaction:
dedupe (lifecycle), inhibit, silence, group; it writes the alert's state, its
history and one outbox row per endpoint, and returns only after the commit
(``synchronous=FULL``): on disk before acknowledged. ``start()`` launches one
delivery thread per webhook endpoint and per Alertmanager; a restart, also
after kill -9, resumes every queued delivery (same ``webhook-id``, same body,
original ``startsAt``) and the Alertmanager re-send of every firing alert.

Muted alerts: a firing alert that is inhibited or silenced is recorded but not
notified, and then its resolution is not notified either. When what muted it
goes away (the inhibiting alert resolves, the silence is expired, or its end
has passed in event time when some alert next resolves) a still-firing alert is
notified then, as Alertmanager does at its next group flush. Muting is decided when an
alert starts firing: one already notified stays notified (its resolution is
sent) if an inhibiting alert fires later. Silences are judged at the
transition's event time, so a replay mutes what the live run muted.

Grouping: each notification carries the transitioning alert plus the other
notified firing alerts of its group (``group_by`` per endpoint); there is no
``group_wait`` batching: an alert here means a machine may be about to fail.

>>> import tempfile
>>> from piezowatch.rules.alert import AlertEvent
>>> svc = AlertService(tempfile.mkdtemp(), webhooks=[{"url": "http://127.0.0.1:9/h", "secret": "whsec_cGllem93YXRjaC1kb2MtZXhhbXBsZS1zZWNyZXQhISE="}])
>>> L = {"alertname": "overheating", "site": "s", "actuator": "a"}
>>> svc.submit(AlertEvent("overheating", "warning", "firing", 2_000_000_000, 1_000_000_000, labels=L))
>>> [(a["status"], a["starts_at_ns"]) for a in svc.active_alerts()]
[('firing', 1000000000)]
>>> d = svc.deliveries()[0]; d["status"], d["webhook_id"].startswith("msg_")
('pending', True)
>>> svc.ack(d["fingerprint"], "ana", "cooling fan replaced"), svc.active_alerts()[0]["acked_by"]
(True, 'ana')
>>> svc.close()
"""

from __future__ import annotations

import collections
import fcntl
import json
import logging
import os
import threading
import time
import uuid
from typing import Any, Iterable, Sequence

from piezowatch.rules.alert import AlertEvent

from .alertmanager import AlertmanagerConfig, AlertmanagerSender, postable
from .lifecycle import step
from .matchers import Matcher, coerce_matchers
from .payload import build_payload, encode_body
from .pipeline import DEFAULT_INHIBIT_RULES, GroupStage, InhibitRule, InhibitStage, Silence, SilenceStage
from .store import DB_NAME, AlertStore
from .webhook import DeliveryWorker, WebhookConfig, WebhookSender

log = logging.getLogger("piezowatch.alerts")


class AlertService:
    """Alert lifecycle, persistence and delivery.

    Parameters: ``state_dir`` (database ``<state_dir>/piezowatch.db``);
    ``webhooks``: :class:`WebhookConfig` or dicts of its fields;
    ``alertmanagers``: :class:`AlertmanagerConfig`, dicts or plain urls;
    ``inhibit_rules`` (default :data:`~.pipeline.DEFAULT_INHIBIT_RULES`);
    ``external_url``: the monitor's URL as users reach it (``[http] external_url``),
    the payload's ``externalURL``, and each alert's ``generatorURL`` is its actuator's
    dashboard page under it; ``idle_poll_s``:
    how often an idle worker looks at its outbox besides being woken;
    ``delivery_retention_s``: finished deliveries older than this are pruned at
    ``start()`` (None keeps them; pending ones are always kept)."""

    def __init__(self, state_dir: str, webhooks: Iterable[WebhookConfig | dict] = (),
                 alertmanagers: Iterable[AlertmanagerConfig | dict | str] = (),
                 inhibit_rules: Sequence[InhibitRule] = DEFAULT_INHIBIT_RULES,
                 external_url: str = "", idle_poll_s: float = 1.0,
                 delivery_retention_s: float | None = 30 * 86400):
        self.state_dir = state_dir
        os.makedirs(state_dir, exist_ok=True)
        self.db_path = os.path.join(state_dir, DB_NAME)
        self.webhooks = [w if isinstance(w, WebhookConfig) else WebhookConfig.from_dict(w) for w in webhooks]
        self.alertmanagers = [a if isinstance(a, AlertmanagerConfig)
                              else AlertmanagerConfig(a) if isinstance(a, str) else AlertmanagerConfig.from_dict(a)
                              for a in alertmanagers]
        names = [w.name for w in self.webhooks] + [a.name for a in self.alertmanagers]
        if len(set(names)) != len(names):
            raise ValueError(f"endpoint names must be unique, got {names}")
        self.external_url, self.idle_poll_s = external_url.rstrip("/"), idle_poll_s
        self.delivery_retention_s = delivery_retention_s
        self.inhibit = InhibitStage(inhibit_rules)
        self.silence = SilenceStage()
        self.groups = {w.name: GroupStage(w.group_by) for w in self.webhooks}
        self.store = AlertStore(self.db_path, synchronous="FULL")
        self._lock = threading.RLock()
        self.counters: collections.Counter[str] = collections.Counter()
        with self.store.tx():
            for ep in names:
                url = next((x.url for x in self.webhooks + self.alertmanagers if x.name == ep), "")
                if self.store.endpoint(ep) is None:
                    self.store.set_endpoint(ep, url, False, None)
        self._silences = self._load_silences()
        self._silence_mark: tuple = ()
        self._stop = threading.Event()
        self._workers: list[DeliveryWorker] = []
        self._lockfile = None

    # -- input ----------------------------------------------------------
    def submit(self, event: AlertEvent) -> None:
        """Record one transition and its deliveries; returns once committed."""
        self.submit_many([event])

    def submit_many(self, events: Iterable[AlertEvent]) -> None:
        """Several events in one transaction (one fsync), in order."""
        with self._lock, self.store.tx() as c:
            for ev in events:
                # a savepoint per event: one malformed event is rejected and
                # counted, the others in the batch are still recorded
                c.execute("SAVEPOINT ev")
                try:
                    self._apply(ev)
                except Exception as e:
                    c.execute("ROLLBACK TO ev")
                    self.counters["error"] += 1
                    log.error("alert event rejected (%s: %s): %r", type(e).__name__, e, ev)
                c.execute("RELEASE ev")
        self._wake()

    def _silences_changed(self) -> bool:
        """Whether another process sharing the database added or expired a silence."""
        mark = tuple(self.store.conn.execute(
            "SELECT COUNT(*), MAX(created_wall_ns), MAX(expired_wall_ns) FROM silences").fetchone())
        changed = mark != self._silence_mark
        self._silence_mark = mark
        return changed

    def _apply(self, ev: AlertEvent) -> None:
        st = self.store
        if self._silences_changed():
            self._silences = self._load_silences()
        cur = st.get_alert(ev.fingerprint)
        new, tr, why = step(cur, ev)
        if tr is None:
            self.counters[why] += 1
            if why != "duplicate":  # duplicates are the normal re-assertion; the rest is worth a trace
                st.add_history(ev.fingerprint, "dropped", cur["status"] if cur else "inactive", ev.status, ev.t_ns,
                               {"reason": why})
            return
        detail: dict[str, Any] = {"starts_at_ns": new["starts_at_ns"], "ends_at_ns": new["ends_at_ns"], "value": new["value"]}
        if tr.new_episode:
            detail.update(labels=new["labels"], annotations=new["annotations"], severity=new["severity"])
        st.add_history(ev.fingerprint, "transition", tr.from_status, tr.to_status, ev.t_ns, detail)
        if tr.to_status == "firing":
            reason = self._muted(new, ev.t_ns)
            new["notified"] = reason is None
            st.put_alert(new)
            if reason:
                st.add_history(ev.fingerprint, "suppressed", None, "firing", ev.t_ns, {"reason": reason})
            else:
                self._notify(new)
            self._push_am(new)
        elif tr.to_status == "resolved":
            st.put_alert(new)
            if cur and cur["status"] == "firing":
                if cur["notified"]:
                    self._notify(new)
                self._push_am(new)
            self._release(ev.t_ns)
        else:
            st.put_alert(new)
        # counted last: an event that raises above is rolled back and counted as "error" only
        self.counters["transitions"] += 1

    def _muted(self, alert: dict[str, Any], t_ns: int, firing: list[dict[str, Any]] | None = None) -> str | None:
        if firing is None:
            firing = self.store.firing()
        return self.inhibit(alert, firing) or self.silence(alert, self._silences, t_ns)

    def _release(self, t_ns: int) -> None:
        """Notify firing alerts no longer muted (an inhibitor resolved, a silence ended)."""
        firing = self.store.firing()
        for a in firing:
            t = max(t_ns, a["t_ns"])  # expire_silence passes 0: judge (and record) at the alert's own time
            if a["notified"] or self._muted(a, t, firing):
                continue
            a["notified"] = True
            self.store.put_alert(a)
            self.store.add_history(a["fingerprint"], "released", None, "firing", t, {"reason": "no longer muted"})
            self._notify(a)

    def _notify(self, alert: dict[str, Any]) -> None:
        """Group stage + outbox: one row per webhook endpoint, body and id frozen now."""
        firing = None
        for w in self.webhooks:
            g = self.groups[w.name]
            members = [alert]
            if g.group_by != ("...",):
                if firing is None:
                    firing = [a for a in self.store.firing() if a["notified"]]
                members += [a for a in firing if a["fingerprint"] != alert["fingerprint"] and g.same_group(a["labels"], alert["labels"])]
            payload = build_payload(members, receiver=w.receiver, group_key=g.key(alert["labels"], w.receiver),
                                    group_labels=g.labels(alert["labels"]), external_url=self.external_url)
            self.store.enqueue(w.name, "webhook", alert["fingerprint"], alert["t_ns"], encode_body(payload),
                               webhook_id="msg_" + uuid.uuid4().hex)

    def _push_am(self, alert: dict[str, Any]) -> None:
        for am in self.alertmanagers:
            self.store.enqueue(am.name, "alertmanager", alert["fingerprint"], alert["t_ns"],
                               json.dumps([postable(alert, self.external_url)]).encode(), webhook_id=None)

    # -- operator actions -------------------------------------------------
    def ack(self, fingerprint: str, who: str, comment: str = "") -> bool:
        """Acknowledge the alert's current episode (wall-clock time of the act);
        independent of resolution. False if the fingerprint is unknown."""
        with self._lock, self.store.tx():
            fingerprint = self.store.resolve(fingerprint)
            a = self.store.get_alert(fingerprint)
            if a is None:
                return False
            a.update(acked_by=who, acked_at_ns=time.time_ns(), ack_comment=comment)
            self.store.put_alert(a)
            self.store.add_history(fingerprint, "ack", a["status"], a["status"], a["t_ns"], {"who": who, "comment": comment})
        return True

    def add_silence(self, matchers: Iterable[Matcher | str | dict], starts_at_ns: int, ends_at_ns: int,
                    created_by: str, comment: str = "") -> str:
        """Silence alerts matching all ``matchers`` in ``[starts_at_ns, ends_at_ns)``
        (event time); returns its id."""
        ms = coerce_matchers(matchers)
        if not ms:
            raise ValueError("a silence needs at least one matcher")
        if int(ends_at_ns) <= int(starts_at_ns):
            raise ValueError("silence ends_at_ns must be after starts_at_ns")
        sid = str(uuid.uuid4())
        with self._lock, self.store.tx():
            self.store.put_silence(sid, [m.to_dict() for m in ms], starts_at_ns, ends_at_ns, created_by, comment)
            self.store.add_history("", "silence", None, None, int(starts_at_ns),
                                   {"id": sid, "action": "add", "matchers": [str(m) for m in ms], "by": created_by})
            self._silences = self._load_silences()
        return sid

    def expire_silence(self, silence_id: str) -> bool:
        """Expire a silence now; still-firing alerts it muted are notified."""
        with self._lock, self.store.tx():
            ok = self.store.expire_silence(silence_id)
            if ok:
                self.store.add_history("", "silence", None, None, None, {"id": silence_id, "action": "expire"})
                self._silences = self._load_silences()
                self._release(0)
        self._wake()
        return ok

    def enable_endpoint(self, name: str) -> None:
        """Re-enable an endpoint disabled by a 410; its queue resumes in order."""
        with self._lock, self.store.tx():
            ep = self.store.endpoint(name)
            if ep is None:
                raise KeyError(name)
            self.store.set_endpoint(name, ep["url"], False, None)
        self._wake()

    def _load_silences(self) -> list[Silence]:
        return [Silence(s["id"], tuple(Matcher.from_dict(m) for m in s["matchers"]), s["starts_at_ns"], s["ends_at_ns"],
                        s["created_by"], s["comment"], s["expired"]) for s in self.store.silences()]

    # -- queries (for the HTTP API and metrics) -------------------------
    def active_alerts(self) -> list[dict[str, Any]]:
        with self._lock:
            return self.store.active_alerts()

    def alerts(self, status: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
        """Stored alerts in these states (None: all), oldest first."""
        with self._lock:
            return self.store.alerts(status)

    def alert(self, fingerprint: str) -> dict[str, Any] | None:
        with self._lock:
            return self.store.get_alert(self.store.resolve(fingerprint))

    def history(self, fingerprint: str | None = None, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            return self.store.history(None if fingerprint is None else self.store.resolve(fingerprint), limit)

    def deliveries(self, endpoint: str | None = None, status: str | None = None, limit: int = 100,
                   fingerprint: str | None = None, **kw) -> list[dict[str, Any]]:
        with self._lock:
            if fingerprint is not None:
                fingerprint = self.store.resolve(fingerprint)
            return self.store.deliveries(endpoint, status, limit, fingerprint=fingerprint, **kw)

    def attempts(self, outbox_id: int) -> list[dict[str, Any]]:
        with self._lock:
            return self.store.attempts(outbox_id)

    def silences(self) -> list[dict[str, Any]]:
        with self._lock:
            return self.store.silences()

    def endpoints(self) -> list[dict[str, Any]]:
        with self._lock:
            return self.store.endpoints()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            s = self.store.stats()
        s["dropped"] = {k: v for k, v in self.counters.items() if k != "transitions"}
        s["transitions"] = self.counters["transitions"]
        return s

    # -- workers --------------------------------------------------------
    def start(self, exclusive: bool = True) -> bool:
        """Start one delivery thread per endpoint. One process per state dir delivers:
        a lock file refuses a second one (released by the OS on kill -9). With
        ``exclusive`` that is an error; without, ``start`` returns False and this
        service only records transitions (shards sharing a state folder all submit;
        one delivers, and another takes over when it dies: call ``start`` again)."""
        if self._workers or self._lockfile is not None:
            return True
        self._lockfile = open(os.path.join(self.state_dir, "alerts.lock"), "w")
        try:
            fcntl.flock(self._lockfile, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lockfile.close()
            self._lockfile = None
            if not exclusive:
                return False
            raise RuntimeError(f"another process delivers alerts from {self.state_dir}") from None
        self._stop.clear()
        if self.delivery_retention_s is not None:
            with self._lock:
                n = self.store.prune_deliveries(time.time_ns() - int(self.delivery_retention_s * 1e9))
            if n:
                log.info("pruned %d finished deliveries older than %.0f s", n, self.delivery_retention_s)
        for w in self.webhooks:
            self._workers.append(DeliveryWorker(self.db_path, WebhookSender(w), w.policy(), self._stop,
                                                idle_poll_s=self.idle_poll_s))
        for am in self.alertmanagers:
            s = AlertmanagerSender(am, self.external_url)
            self._workers.append(DeliveryWorker(self.db_path, s, am.policy(), self._stop, idle=s.resend,
                                                idle_poll_s=min(self.idle_poll_s, am.resend_interval_s)))
        for t in self._workers:
            t.start()
        return True

    @property
    def delivering(self) -> bool:
        """True in the process that holds the state folder's delivery lock."""
        return self._lockfile is not None

    def wake(self) -> None:
        """Look at the outbox now (another process sharing the database queued something)."""
        self._wake()

    def _wake(self) -> None:
        for t in self._workers:
            t.wake.set()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self._wake()
        for t in self._workers:
            t.join(timeout_s)
        self._workers = []
        if self._lockfile:
            self._lockfile.close()
            self._lockfile = None

    def drain(self, timeout_s: float = 30.0, poll_s: float = 0.05) -> bool:
        """Wait until no outbox row is pending on an enabled endpoint (tests, shutdown)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                disabled = {e["name"] for e in self.store.endpoints() if e["disabled"]}
                pend = self.store.conn.execute("SELECT endpoint FROM outbox WHERE status='pending' GROUP BY endpoint").fetchall()
            if not [r for r in pend if r[0] not in disabled]:
                return True
            time.sleep(poll_s)
        return False

    def close(self) -> None:
        self.stop()
        self.store.close()

    def __enter__(self) -> "AlertService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
