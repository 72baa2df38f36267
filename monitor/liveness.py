"""``actuator_offline``: a driver that stopped, judged on the wall clock (docs/contract.md: Alerts).

Frames stop, so no window carries the news: the live monitor evaluates this one
rule itself, every half second, on a record of its own:

- ``silent_s``: seconds since the actuator's last frame reached the monitor (or
  since the monitor began watching it: a start, a takeover, a reconnection);
- ``driver_token_lost``: 1 when the driver's liveliness token
  (``<prefix>/<site>/<actuator>/alive``, optional for a driver) is gone and has
  been gone for ``grace_s`` while this monitor was connected, else 0.

The rule's table is ``[rules.actuator_offline]`` in ``rules/defaults.toml``
(``params.offline_s``, severity, annotations), overridden like any rule, per
fleet or per actuator, with the usual lifecycle (pending, firing, resolved).

While this monitor itself is cut off from the zenoh network (a client whose
router went away) nothing is judged: every driver looks gone then, and none
is. After it reconnects the silence is counted from the reconnection, so a
router restart shorter than ``offline_s`` raises nothing.

>>> w = OfflineWatch({})
>>> S = 1_000_000_000
>>> w.track("s/a", now_ns=0, env={"site": "s", "actuator": "a"})
>>> w.frame("s/a", 1 * S)
[]
>>> [(e.status, e.t_ns // S) for e in w.tick(5 * S, connected_since_ns=0)]
[]
>>> [(e.rule, e.status, e.t_ns // S) for e in w.tick(12 * S, connected_since_ns=0)]
[('actuator_offline', 'firing', 12)]
>>> [(e.status, e.t_ns // S) for e in w.frame("s/a", 13 * S)]
[('resolved', 13)]
"""

from __future__ import annotations

from typing import Any

from piezowatch.rules import engine
from piezowatch.rules.alert import AlertEvent

OFFLINE_RULE = "actuator_offline"


class OfflineWatch:
    """Per-actuator ``actuator_offline`` state: last frame, driver token, the rule's state.

    ``rules_config``: the configuration's ``[rules]``; ``grace_s``: how long a token must
    be gone, the monitor connected throughout, before it counts (a token also goes when
    the driver's session reconnects)."""

    def __init__(self, rules_config: dict[str, Any] | None, grace_s: float = 1.0):
        self.rules_config = rules_config or {}
        self.grace_ns = int(grace_s * 1e9)
        self._rules: dict[str, list] = {}
        self.env: dict[str, dict[str, Any]] = {}
        self.states: dict[str, dict[str, Any]] = {}
        self.since_ns: dict[str, int] = {}          # last frame, or when watching began
        self.token_lost_ns: dict[str, int] = {}     # driver token gone since (absent: present or never had one)

    def rules(self, aid: str) -> list:
        rules = self._rules.get(aid)
        if rules is None:
            tables = engine.rule_tables(self.rules_config, aid)
            mine = {OFFLINE_RULE: tables[OFFLINE_RULE]} if OFFLINE_RULE in tables else {}
            rules = self._rules[aid] = engine.compile_rules(mine)
        return rules

    def track(self, aid: str, now_ns: int, env: dict[str, Any], state: dict[str, Any] | None = None) -> None:
        """Watch ``aid`` from now on (``state``: what :meth:`untrack` returned elsewhere)."""
        self.env[aid] = env
        self.since_ns[aid] = now_ns
        self.states[aid] = dict((state or {}).get("rules", {}))

    def untrack(self, aid: str) -> dict[str, Any]:
        """Stop watching ``aid``; returns its state for the checkpoint."""
        self.env.pop(aid, None)
        self.since_ns.pop(aid, None)
        return {"rules": self.states.pop(aid, {})}

    def state(self, aid: str) -> dict[str, Any]:
        return {"rules": dict(self.states.get(aid, {}))}

    def frame(self, aid: str, now_ns: int) -> list[AlertEvent]:
        """A frame arrived; an alert firing for ``aid`` resolves at once."""
        if aid not in self.env:
            return []
        self.since_ns[aid] = max(self.since_ns.get(aid, now_ns), now_ns)
        if any(s.get("state") != "inactive" for s in self.states.get(aid, {}).values()):
            return self._evaluate(aid, now_ns, None)
        return []

    def token(self, aid: str, present: bool, now_ns: int) -> None:
        if present:
            self.token_lost_ns.pop(aid, None)
        else:
            self.token_lost_ns.setdefault(aid, now_ns)

    def tick(self, now_ns: int, connected_since_ns: int | None) -> list[AlertEvent]:
        """Evaluate every watched actuator; nothing while disconnected (``None``)."""
        if connected_since_ns is None:
            return []
        out: list[AlertEvent] = []
        for aid in list(self.env):
            out += self._evaluate(aid, now_ns, connected_since_ns)
        return out

    def _evaluate(self, aid: str, now_ns: int, connected_since_ns: int | None) -> list[AlertEvent]:
        rules = self.rules(aid)
        if not rules:
            return []
        since = self.since_ns[aid]
        lost = self.token_lost_ns.get(aid)
        if connected_since_ns is not None:
            since = max(since, connected_since_ns)
            if lost is not None and lost < connected_since_ns:
                lost = None  # lost while this monitor was cut off: not the driver's doing
        token_lost = lost is not None and now_ns - lost >= self.grace_ns
        record = {"t_ns": now_ns, "silent_s": max(0.0, (now_ns - since) / 1e9),
                  "driver_token_lost": 1.0 if token_lost else 0.0}
        self.states[aid], events = engine.evaluate(rules, self.states.get(aid, {}), record, self.env[aid])
        return events
