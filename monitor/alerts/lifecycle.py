"""Per-alert lifecycle: inactive -> pending -> firing -> resolved, with deduplication.

Pure core: ``step(state, event)`` takes the alert's stored state (a JSON-able
dict, or ``None`` when the fingerprint is unknown, i.e. inactive) and one
:class:`~piezowatch.rules.alert.AlertEvent`, and returns the new state and the
transition, or no transition with the reason the event was dropped:

- ``duplicate``: same status as stored (the rule engine re-asserts a firing
  alert each window; Alertmanager dedupes the same way, by fingerprint);
- ``stale``: event time older than the stored transition (late or replayed);
- ``invalid``: firing -> pending, or resolved of an alert never active.

An episode runs from the first pending/firing event after inactive/resolved to
its resolution. ``starts_at_ns`` is the episode's first one and is kept: a
restart, a duplicate or a pending -> firing step never moves it. Acknowledgement
belongs to the episode: it survives resolution and is cleared when a new
episode starts. The diagnostics that raise these alerts are those of thesis
section 7.1 (seed 000: broken wire, dielectric breakdown, depolarisation,
ageing and wear); the lifecycle itself follows Prometheus/Alertmanager.

>>> from piezowatch.rules.alert import AlertEvent
>>> L = {"alertname": "overheating", "site": "s", "actuator": "a"}
>>> ev = lambda st, t, **k: AlertEvent("overheating", "warning", st, t, starts_at_ns=k.get("s", t), labels=L, **{x: y for x, y in k.items() if x != "s"})
>>> s, tr, why = step(None, ev("pending", 10))
>>> tr, s["starts_at_ns"]
(Transition(from_status='inactive', to_status='pending', new_episode=True), 10)
>>> s, tr, why = step(s, ev("firing", 20, s=20))   # starts_at of the episode stays 10
>>> tr.to_status, s["starts_at_ns"], s["ends_at_ns"]
('firing', 10, None)
>>> step(s, ev("firing", 30))[1:]
(None, 'duplicate')
>>> s, tr, why = step(s, ev("resolved", 40, ends_at_ns=40))
>>> tr.from_status, tr.to_status, s["ends_at_ns"]
('firing', 'resolved', 40)
>>> step(s, ev("pending", 35))[2]
'stale'
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from piezowatch.rules.alert import STATUSES, AlertEvent

# (from, to) pairs that are real transitions; "inactive" is the absence of a row.
ALLOWED = {
    ("inactive", "pending"), ("inactive", "firing"),
    ("pending", "firing"), ("pending", "resolved"),
    ("firing", "resolved"),
    ("resolved", "pending"), ("resolved", "firing"),
}


@dataclass(frozen=True)
class Transition:
    from_status: str
    to_status: str
    new_episode: bool


def _value(v: Any) -> float | None:
    # numpy scalars from the estimators, made JSON/SQLite-safe; NaN stored as None
    if v is None:
        return None
    f = float(v)
    return f if f == f else None


def new_state(event: AlertEvent) -> dict[str, Any]:
    """Stored state of an alert whose episode starts with ``event``."""
    return {
        "fingerprint": event.fingerprint, "rule": str(event.rule), "severity": str(event.severity),
        "status": event.status, "starts_at_ns": int(event.starts_at_ns), "ends_at_ns": None,
        "t_ns": int(event.t_ns), "labels": {str(k): str(v) for k, v in event.labels.items()},
        "annotations": {str(k): str(v) for k, v in event.annotations.items()},
        "value": _value(event.value), "notified": False,
        "acked_by": None, "acked_at_ns": None, "ack_comment": None,
    }


def step(state: dict[str, Any] | None, event: AlertEvent) -> tuple[dict[str, Any] | None, Transition | None, str | None]:
    """Apply one event to an alert's state; see the module docstring."""
    if event.status not in STATUSES:
        return state, None, "invalid"
    prev = state["status"] if state else "inactive"
    if state is not None and int(event.t_ns) < int(state["t_ns"]):
        return state, None, "stale"
    if prev == event.status:
        return state, None, "duplicate"
    if (prev, event.status) not in ALLOWED:
        return state, None, "invalid"
    episode = prev in ("inactive", "resolved")
    if episode:
        s = new_state(event)
    else:
        s = dict(state)
        s.update(status=event.status, t_ns=int(event.t_ns), severity=str(event.severity),
                 annotations={str(k): str(v) for k, v in event.annotations.items()} or s["annotations"],
                 value=_value(event.value))
    if event.status == "resolved":
        # endsAt is event time: the rule's own end, else the transition time.
        s["ends_at_ns"] = int(event.ends_at_ns if event.ends_at_ns is not None else event.t_ns)
    return s, Transition(prev, event.status, episode), None
