"""The notify pipeline's stages, in the order of Alertmanager's (notify/notify.go):
dedupe (``lifecycle.step``), inhibit, silence, group, then per endpoint retry
and log (``webhook.py``, ``store.py``). Each stage is a small pure object that
can be tested alone; ``service.AlertService`` chains them inside the SQLite
transaction that records the transition.

Inhibition (defaults from thesis section 7.1, seed 000): with no current at all
(broken wire) the temperature estimate from Ipp and the capacitance drift behind
``wear`` are meaningless, so a firing ``broken_wire`` mutes ``overheating`` and
``wear`` of the same actuator; a ``dielectric_breakdown`` (current orders of
magnitude above normal) supersedes ``insulation_degradation``.

>>> inhibit = InhibitStage(DEFAULT_INHIBIT_RULES)
>>> bw = {"fingerprint": "f1", "status": "firing", "labels": {"alertname": "broken_wire", "site": "s", "actuator": "a"}}
>>> oh = {"fingerprint": "f2", "status": "firing", "labels": {"alertname": "overheating", "site": "s", "actuator": "a"}}
>>> other = dict(oh, labels=dict(oh["labels"], actuator="b"))
>>> inhibit(oh, [bw]), inhibit(other, [bw])
('inhibited by broken_wire (f1)', None)
>>> g = GroupStage(["site", "actuator"])
>>> g.key(oh["labels"], receiver="ops")
'{}/ops:{actuator="a",site="s"}'
>>> p = RetryPolicy(initial_s=1.0, max_s=8.0, jitter=0.0)
>>> [p.delay_s(n) for n in (1, 2, 3, 4, 5)]
[1.0, 2.0, 4.0, 8.0, 8.0]
>>> classify(200), classify(410), classify(404), classify(503), classify(None)
('delivered', 'gone', 'rejected', 'retry', 'retry')
"""

from __future__ import annotations

import datetime
import email.utils
import math
import random
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

from .matchers import Matcher, coerce_matchers, matches_all


@dataclass(frozen=True)
class InhibitRule:
    """Mute alerts matching ``target`` while an alert matching ``source`` fires
    with the same values of the ``equal`` labels (Alertmanager inhibit_rules)."""

    source: tuple[Matcher, ...]
    target: tuple[Matcher, ...]
    equal: tuple[str, ...] = ("site", "actuator")

    @classmethod
    def make(cls, source: Iterable, target: Iterable, equal: Iterable[str] = ("site", "actuator")) -> "InhibitRule":
        return cls(tuple(coerce_matchers(source)), tuple(coerce_matchers(target)), tuple(equal))

    def inhibits(self, source_labels: dict[str, str], target_labels: dict[str, str]) -> bool:
        return (matches_all(self.target, target_labels) and matches_all(self.source, source_labels)
                # an alert never inhibits itself (Alertmanager: source and target both match)
                and source_labels != target_labels
                and all(source_labels.get(k, "") == target_labels.get(k, "") for k in self.equal))


# A broken wire carries no current: the temperature (read from the current) and the wear
# (read from C) say nothing then. A breakdown is where insulation degradation ends; its
# path's power is no heating the temperature model knows, and its current may drive the
# current sensor onto its rail.
DEFAULT_INHIBIT_RULES = (
    InhibitRule.make(['alertname="broken_wire"'], ['alertname=~"overheating|overheating_predicted|curie_margin|wear"']),
    InhibitRule.make(['alertname="dielectric_breakdown"'],
                     ['alertname=~"insulation_degradation|overheating|overheating_predicted|curie_margin|sensor_fault"']),
)


class InhibitStage:
    """``stage(alert, firing_alerts) -> reason | None``: why ``alert`` is muted."""

    def __init__(self, rules: Sequence[InhibitRule] = DEFAULT_INHIBIT_RULES):
        self.rules = tuple(rules)

    def __call__(self, alert: dict[str, Any], firing: Iterable[dict[str, Any]]) -> str | None:
        for src in firing:
            if src.get("status") != "firing" or src.get("fingerprint") == alert.get("fingerprint"):
                continue
            for r in self.rules:
                if r.inhibits(src["labels"], alert["labels"]):
                    return f"inhibited by {src['labels'].get('alertname', '?')} ({src['fingerprint']})"
        return None


@dataclass(frozen=True)
class Silence:
    """A silence: mutes matching alerts whose transition's event time lies in
    ``[starts_at_ns, ends_at_ns)``, unless expired (Alertmanager silences).
    Event time, not wall clock, so a replay mutes exactly what the live run did."""

    id: str
    matchers: tuple[Matcher, ...]
    starts_at_ns: int
    ends_at_ns: int
    created_by: str = ""
    comment: str = ""
    expired: bool = False

    def active_at(self, t_ns: int) -> bool:
        return not self.expired and self.starts_at_ns <= t_ns < self.ends_at_ns

    def mutes(self, labels: dict[str, str], t_ns: int) -> bool:
        return self.active_at(t_ns) and matches_all(self.matchers, labels)


class SilenceStage:
    """``stage(alert, silences, t_ns) -> reason | None``."""

    def __call__(self, alert: dict[str, Any], silences: Iterable[Silence], t_ns: int) -> str | None:
        for s in silences:
            if s.mutes(alert["labels"], t_ns):
                return f"silenced by {s.id}"
        return None


class GroupStage:
    """Groups alerts by ``group_by`` labels (``["..."]``: all labels, one alert per
    group). Alertmanager's group key shape: ``{}/<receiver>:{k="v",...}``."""

    def __init__(self, group_by: Sequence[str] = ("alertname", "site", "actuator")):
        self.group_by = tuple(group_by)

    def labels(self, labels: dict[str, str]) -> dict[str, str]:
        if self.group_by == ("...",):
            return dict(sorted(labels.items()))
        return {k: labels[k] for k in sorted(self.group_by) if k in labels}

    def key(self, labels: dict[str, str], receiver: str) -> str:
        inner = ",".join(f'{k}="{v}"' for k, v in self.labels(labels).items())
        return f"{{}}/{receiver}:{{{inner}}}"

    def same_group(self, a: dict[str, str], b: dict[str, str]) -> bool:
        return self.labels(a) == self.labels(b)


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential back-off with jitter: attempt n waits
    ``min(max_s, initial_s * 2**(n-1))`` scaled by a uniform factor in
    ``[1 - jitter, 1]``; ``Retry-After`` on 429/503 is honoured up to
    ``retry_after_max_s``; ``max_attempts`` None retries for ever (the default:
    an alert must get through)."""

    initial_s: float = 1.0
    max_s: float = 300.0
    jitter: float = 0.5
    max_attempts: int | None = None
    retry_after_max_s: float = 3600.0
    rng: random.Random = field(default_factory=random.Random, compare=False, repr=False)

    def __post_init__(self) -> None:
        # checked here so a bad [[webhook]]/[[alertmanager]] fails at start-up, not
        # with negative or busy-looping delays at the first failed delivery
        if not (0 < self.initial_s < math.inf and 0 < self.max_s < math.inf):
            raise ValueError(f"back-off must be finite and > 0, got initial {self.initial_s!r} s, max {self.max_s!r} s")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError(f"jitter must be in [0, 1], got {self.jitter!r}")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1 or None, got {self.max_attempts!r}")

    def delay_s(self, attempt: int) -> float:
        # exponent capped: 2.0 ** 1024 overflows, and with max_attempts None a
        # receiver down for days reaches attempt 1025 (the cap is hit long before)
        base = min(self.max_s, self.initial_s * 2.0 ** min(max(0, attempt - 1), 512))
        return base * (1.0 - self.jitter * self.rng.random()) if self.jitter else base

    def retry_after_s(self, header: str | None, now_s: float | None = None) -> float | None:
        """Seconds from a ``Retry-After`` header (delta-seconds or HTTP-date)."""
        if not header:
            return None
        header = header.strip()
        try:
            s = float(header)
        except ValueError:
            try:
                dt = email.utils.parsedate_to_datetime(header)
            except (TypeError, ValueError):
                return None
            if dt.tzinfo is None:  # "-0000" parses naive; an HTTP-date is UTC, not local time
                dt = dt.replace(tzinfo=datetime.timezone.utc)
            s = dt.timestamp() - (time.time() if now_s is None else now_s)
        return min(max(0.0, s), self.retry_after_max_s)


def classify(code: int | None) -> str:
    """Outcome of one delivery attempt from its HTTP status (None: no answer)."""
    if code is None:
        return "retry"
    if 200 <= code < 300:
        return "delivered"
    if code == 410:
        return "gone"
    if code in (408, 425, 429) or code >= 500:
        return "retry"
    if 400 <= code < 500:
        return "rejected"
    return "retry"  # 1xx/3xx: not an acceptance (redirects are not followed)
