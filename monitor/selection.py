"""What forensics analyses of its inputs: ``--actuator GLOB``, ``--since``, ``--until``.

An actuator is taken when its id ``<site>/<actuator>`` matches one of the globs
(:func:`fnmatch.fnmatchcase`: ``*``, ``?``, ``[...]``; ``plant-1/*`` is a site). An IV
frame is taken when its recorded log time (the frame's ``t0_ns``, docs/contract.md:
Recordings) is at or after ``since`` and before ``until``. Meta messages are taken at any
time: a descriptor sent before ``since`` still describes the actuator.

>>> s = Selection(actuators=("plant-1/*",), since_ns=parse_time("2026-01-01T00:00:10Z"), until_ns=None)
>>> s.actuator("plant-1/pump-3"), s.actuator("plant-2/pump-3")
(True, False)
>>> s.frame_time(1767225609_000000000), s.frame_time(1767225610_000000000)
(False, True)
"""

from __future__ import annotations

import datetime as dt
import fnmatch
import re
from dataclasses import dataclass
from typing import Any

_NS = re.compile(r"-?\d+\Z")


def parse_time(text: str) -> int:
    """ISO 8601 (a time without a zone is UTC) or integer nanoseconds since the epoch, as ns.

    >>> parse_time("2026-01-01T00:00:00Z"), parse_time("2026-01-01 01:00:00+01:00"), parse_time("1767225600000000000")
    (1767225600000000000, 1767225600000000000, 1767225600000000000)
    >>> parse_time("yesterday")
    Traceback (most recent call last):
    ValueError: 'yesterday' is neither ISO 8601 (e.g. 2026-01-01T00:00:00Z) nor nanoseconds since 1970
    """
    text = text.strip()
    if _NS.match(text):
        return int(text)
    try:
        t = dt.datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"{text!r} is neither ISO 8601 (e.g. 2026-01-01T00:00:00Z) nor nanoseconds since 1970") from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.timezone.utc)
    delta = t - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1_000


@dataclass(frozen=True)
class Selection:
    """Actuator globs (None: every actuator) and a half-open event-time span [since, until)."""

    actuators: tuple[str, ...] | None = None
    since_ns: int | None = None
    until_ns: int | None = None

    def __post_init__(self) -> None:
        if self.since_ns is not None and self.until_ns is not None and self.until_ns <= self.since_ns:
            raise ValueError("--until must be later than --since")

    @property
    def everything(self) -> bool:
        return self.actuators is None and self.since_ns is None and self.until_ns is None

    def actuator(self, actuator_id: str) -> bool:
        return self.actuators is None or any(fnmatch.fnmatchcase(actuator_id, g) for g in self.actuators)

    def frame_time(self, log_time_ns: int) -> bool:
        return ((self.since_ns is None or log_time_ns >= self.since_ns)
                and (self.until_ns is None or log_time_ns < self.until_ns))

    def to_dict(self) -> dict[str, Any]:
        """As report.json's ``filters``."""
        return {"actuators": list(self.actuators) if self.actuators is not None else None,
                "since_ns": self.since_ns, "until_ns": self.until_ns}
