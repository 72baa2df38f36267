"""The alert event that flows from the rule engine to the alert pipeline.

An alert is identified by its labels (``alertname``, ``site``, ``actuator``,
``severity``, plus any the rule adds); its fingerprint is the one Alertmanager
computes over the same label set (:func:`fingerprint`), so an alert pushed to an
Alertmanager and the same alert in a webhook carry one id. Times are event time
(docs/contract.md: Event time), int ns.

>>> e = AlertEvent(rule="broken_wire", severity="critical", status="firing", t_ns=5,
...                starts_at_ns=5, labels={"alertname": "broken_wire", "site": "s", "actuator": "a"})
>>> e.fingerprint == fingerprint({"actuator": "a", "site": "s", "alertname": "broken_wire", "severity": "critical"})
True
>>> AlertEvent.from_dict(e.to_dict()) == e
True
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

STATUSES = ("pending", "firing", "resolved")
SEVERITIES = ("info", "warning", "critical")


_FNV64_OFFSET = 14695981039346656037
_FNV64_PRIME = 1099511628211
_SEPARATOR = 0xFF  # Prometheus' model.SeparatorByte: no valid UTF-8 holds it
_MASK64 = (1 << 64) - 1


def fingerprint(labels: dict[str, str]) -> str:
    """The fingerprint Alertmanager shows for an alert with these labels.

    Prometheus' ``model.LabelSet.Fingerprint``: FNV-1a 64 over the label names in
    byte order, each name and each value as UTF-8 followed by the separator byte
    0xFF, printed as 16 lower-case hex digits; the empty set is the FNV offset basis.

    >>> fingerprint({}), fingerprint({"alertname": "wear"})
    ('cbf29ce484222325', 'cc0260223cda21a5')
    >>> fingerprint({"b": "1", "a": "2"}) == fingerprint({"a": "2", "b": "1"})
    True
    """
    h = _FNV64_OFFSET
    for name in sorted(labels, key=lambda n: n.encode()):
        for part in (name, labels[name]):
            for byte in part.encode("utf-8", "surrogatepass") + bytes([_SEPARATOR]):
                h = ((h ^ byte) * _FNV64_PRIME) & _MASK64
    return f"{h:016x}"


def final_labels(labels: dict[str, str], severity: str | None) -> dict[str, str]:
    """The label set sent to receivers and Alertmanager, the one fingerprinted: the
    alert's labels plus ``severity`` unless the rule set one itself (routes are
    conventionally written on it).

    >>> final_labels({"alertname": "wear"}, "warning")
    {'alertname': 'wear', 'severity': 'warning'}
    """
    out = dict(labels)
    if severity:
        out.setdefault("severity", severity)
    return out


@dataclass(frozen=True)
class AlertEvent:
    """One lifecycle transition of one alert: it became ``status`` at event time ``t_ns``."""

    rule: str
    severity: str
    status: str
    t_ns: int
    starts_at_ns: int
    ends_at_ns: int | None = None
    labels: dict[str, str] = field(default_factory=dict)
    annotations: dict[str, str] = field(default_factory=dict)
    value: float | None = None

    @property
    def fingerprint(self) -> str:
        return fingerprint(final_labels(self.labels, self.severity))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AlertEvent":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})
