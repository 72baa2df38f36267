"""Label matchers, as Alertmanager's silences and inhibition rules use them.

A matcher is ``name op value`` with ``op`` one of ``=``, ``!=``, ``=~``, ``!~``;
regular expressions are fully anchored (Alertmanager does the same), and a
label that is absent matches as the empty string.

>>> m = parse_matcher('alertname=~"overheat.*|wear"')
>>> m.matches({"alertname": "wear"}), m.matches({"alertname": "broken_wire"})
(True, False)
>>> matches_all([Matcher("site", "=", "s1"), parse_matcher("actuator!=a2")], {"site": "s1", "actuator": "a1"})
True
>>> Matcher.from_dict(Matcher("site", "!~", "lab.*").to_dict())
Matcher(name='site', op='!~', value='lab.*')
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Iterable

OPS = ("=", "!=", "=~", "!~")
_MATCHER_RE = re.compile(r'^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(=~|!~|!=|=)\s*(.*?)\s*$')


@dataclass(frozen=True)
class Matcher:
    """One label matcher: ``name op value`` (``op`` in ``=``, ``!=``, ``=~``, ``!~``)."""

    name: str
    op: str
    value: str
    _re: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.op not in OPS:
            raise ValueError(f"matcher {self.name!r}: operator {self.op!r} not in {OPS}")
        if self.op in ("=~", "!~"):
            try:
                object.__setattr__(self, "_re", re.compile(f"(?:{self.value})\\Z"))
            except re.error as e:
                raise ValueError(f"matcher {self.name!r}: bad regular expression {self.value!r}: {e}") from None

    def matches(self, labels: dict[str, str]) -> bool:
        v = labels.get(self.name, "")
        if self.op == "=":
            return v == self.value
        if self.op == "!=":
            return v != self.value
        hit = self._re.match(v) is not None
        return hit if self.op == "=~" else not hit

    def to_dict(self) -> dict[str, Any]:
        # Alertmanager API v2 shape, so silences round-trip with it.
        return {"name": self.name, "value": self.value,
                "isRegex": self.op in ("=~", "!~"), "isEqual": self.op in ("=", "=~")}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Matcher":
        if "op" in d:
            return cls(str(d["name"]), str(d["op"]), str(d["value"]))
        regex, equal = bool(d.get("isRegex", False)), bool(d.get("isEqual", True))
        op = {(False, True): "=", (False, False): "!=", (True, True): "=~", (True, False): "!~"}[(regex, equal)]
        return cls(str(d["name"]), op, str(d["value"]))

    def __str__(self) -> str:
        return f'{self.name}{self.op}"{self.value}"'


def parse_matcher(text: str) -> Matcher:
    """Parse ``name=value``, ``name!="value"``, ``name=~regex``, ``name!~regex``."""
    m = _MATCHER_RE.match(text)
    if not m:
        raise ValueError(f"cannot parse matcher {text!r} (expected name=value, name!=value, name=~re or name!~re)")
    name, op, value = m.groups()
    if len(value) >= 2 and value[0] == value[-1] == '"':
        value = value[1:-1]
    return Matcher(name, op, value)


def coerce_matchers(items: Iterable[Matcher | str | dict[str, Any]]) -> list[Matcher]:
    """Accept matchers as objects, strings or Alertmanager API dicts."""
    out = []
    for it in items:
        if isinstance(it, Matcher):
            out.append(it)
        elif isinstance(it, str):
            out.append(parse_matcher(it))
        elif isinstance(it, dict):
            out.append(Matcher.from_dict(it))
        else:
            raise TypeError(f"matcher must be Matcher, str or dict, not {type(it).__name__}")
    return out


def matches_all(matchers: Iterable[Matcher], labels: dict[str, str]) -> bool:
    return all(m.matches(labels) for m in matchers)
