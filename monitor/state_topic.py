"""When each actuator's record goes out on its state topic: at once, coalesced only in a burst.

A token bucket per actuator, ``max_hz`` tokens a second, ``burst`` deep. A record
that finds a token is published at once: live, one record per 0.5 s window
against 2 tokens a second, that is every record, as soon as its window closes,
jitter included (the bucket is two deep). A record that finds none (the monitor
catching up a backlog, a replay) waits as the actuator's *pending* record and
is replaced by a newer one, so a consumer gets the newest state at no more than
``max_hz``, never a queue of stale ones. A pending record goes out when a token
comes back, and at once whenever the monitor has caught up with its input: the
newest record is never held back then.

>>> c = StateCoalescer(max_hz=2.0)
>>> c.offer("s/a", {"n": 1}, now_s=0.0), c.offer("s/a", {"n": 2}, now_s=0.01)  # two tokens
({'n': 1}, {'n': 2})
>>> c.offer("s/a", {"n": 3}, now_s=0.02), c.offer("s/a", {"n": 4}, now_s=0.03)  # burst: coalesced
(None, None)
>>> c.ready(now_s=0.1, caught_up=False), c.ready(now_s=0.6, caught_up=False)
([], [('s/a', {'n': 4})])
>>> c.offer("s/a", {"n": 5}, now_s=0.61), c.ready(now_s=0.62, caught_up=True)
(None, [('s/a', {'n': 5})])
"""

from __future__ import annotations

from typing import Any


class StateCoalescer:
    """Token buckets and pending records of every actuator (see the module docstring)."""

    def __init__(self, max_hz: float, burst: float = 2.0):
        if not max_hz > 0:
            raise ValueError(f"max_hz must be > 0, got {max_hz!r}")
        self.rate = float(max_hz)
        self.burst = max(1.0, float(burst))
        self._tokens: dict[str, tuple[float, float]] = {}   # aid -> (tokens, at time)
        self.pending: dict[str, dict[str, Any]] = {}
        self.coalesced = 0    # records replaced by a newer one before they went out

    def _take(self, aid: str, now_s: float, force: bool = False) -> bool:
        level, at = self._tokens.get(aid, (self.burst, now_s))
        level = min(self.burst, level + (now_s - at) * self.rate)
        if level >= 1.0 or force:
            self._tokens[aid] = (max(0.0, level - 1.0), now_s)
            return True
        self._tokens[aid] = (level, now_s)
        return False

    def offer(self, aid: str, record: dict[str, Any], now_s: float) -> dict[str, Any] | None:
        """A new record: returned when it goes out now, else kept pending (None)."""
        if aid not in self.pending and self._take(aid, now_s):
            return record
        if aid in self.pending:
            self.coalesced += 1
        self.pending[aid] = record
        return None

    def ready(self, now_s: float, caught_up: bool) -> list[tuple[str, dict[str, Any]]]:
        """Pending records to publish now: those with a token, all of them once caught up."""
        out = []
        for aid in list(self.pending):
            if self._take(aid, now_s, force=caught_up):
                out.append((aid, self.pending.pop(aid)))
        return out

    def forget(self, aid: str) -> dict[str, Any] | None:
        """Drop an actuator (handed over); returns its pending record, if any."""
        self._tokens.pop(aid, None)
        return self.pending.pop(aid, None)
