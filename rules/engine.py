"""The rule engine: TOML-declared rules evaluated on event time, one window at a time.

A rule turns the window record (the keys the stages before it wrote, see
:mod:`piezowatch.monitor.stages`) into an alert lifecycle, with the semantics
of Prometheus alerting rules (thesis ch. 7 names the faults; docs/contract.md: Alerts
names the rules):

- ``expr`` (or ``signal``/``op``/``threshold``): the condition, e.g.
  ``"temp_c > max_temp_c"``. Names resolve to the record first, then the
  actuator descriptor (``max_temp_c``, ``curie_c``, ...), then the rule's
  ``params`` table. A missing or None name makes the condition *unknown*.
- ``when``: a guard (e.g. ``"drive_present"``); while it is false or unknown
  the rule is not evaluated: a pending alert is dropped, a firing one held.
- ``for``: how long (event time) the condition must hold before the alert
  goes from *pending* to *firing*; 0 fires at once.
- ``clear``: a separate resolve condition (hysteresis); without it, the alert
  clears when ``expr`` is false. Between the two it stays as it is.
- ``keep_firing_for``: the clear condition must hold this long before the
  alert resolves; the expression coming back true restarts the wait.
- ``severity`` (info | warning | critical), ``labels``, ``annotations``
  (templates: ``{value}``, ``{threshold}``, ``{actuator}``, ``{site}``, any
  record or descriptor field, with format specs, e.g. ``{value:.1f}``).

Times follow Prometheus: ``starts_at_ns`` is the event time the condition
first held (the pending start, Prometheus' ``activeAt``/``startsAt``), kept
through firing and resolution; ``ends_at_ns`` is the event time the alert
resolved. Event time of a window is its record's ``t_ns`` (window mid time).

Rule tables come from ``rules/defaults.toml`` (built-in), overridden per
fleet by the configuration's ``[rules.<name>]`` tables and per actuator by
``[rules.actuators."<site>/<actuator>".<name>]`` (tables merged key by key;
``enabled = false`` removes a rule).

Durations are seconds (numbers) or strings ``"500ms"``, ``"30s"``, ``"5m"``, ``"2h"``.

>>> rules = compile_rules({"hot": {"expr": "temp_c > max_temp_c", "clear": "temp_c < max_temp_c - 2",
...                                 "for": "1s", "severity": "critical",
...                                 "annotations": {"summary": "{actuator} at {value:.1f} C > {threshold} C"}}})
>>> st, env = {}, {"site": "s", "actuator": "a", "max_temp_c": 80.0}
>>> out = []
>>> for k, temp in enumerate([70, 81, 81.5, 82, 79, 77]):
...     st, ev = evaluate(rules, st, {"t_ns": k * 500_000_000, "temp_c": temp}, env)
...     out += [(e.status, e.t_ns, e.starts_at_ns, e.ends_at_ns) for e in ev]
>>> out
[('pending', 500000000, 500000000, None), ('firing', 1500000000, 500000000, None), ('resolved', 2500000000, 500000000, 2500000000)]
>>> ev_firing = evaluate(rules, {}, {"t_ns": 0, "temp_c": 90}, env)[1]
>>> ev_firing[0].status, ev_firing[0].annotations["summary"]
('pending', 'a at 90.0 C > 80.0 C')
"""

from __future__ import annotations

import copy
import difflib
import math
import operator
import re
import string
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Callable

from piezowatch.monitor.stages import Product
from piezowatch.rules.alert import SEVERITIES, AlertEvent

# ---------------------------------------------------------------------------
# A tiny, safe expression language (no eval): numbers, names, + - * /,
# comparisons, and/or/not, parentheses. Three-valued: None means unknown.

_TOKEN = re.compile(r"\s*(?:(\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?)|([A-Za-z_][A-Za-z_0-9]*)|(==|!=|<=|>=|[-+*/()<>]))")
_CMP: dict[str, Callable[[float, float], bool]] = {
    ">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le, "==": operator.eq, "!=": operator.ne}
Lookup = Callable[[str], Any]


class RuleError(ValueError):
    """A rule declaration that cannot be compiled (names the rule and the key)."""


def _tokenize(src: str) -> list[tuple[str, str]]:
    out, pos = [], 0
    src = src.rstrip()
    while pos < len(src):
        m = _TOKEN.match(src, pos)
        if not m or m.end() == pos:
            raise RuleError(f"cannot parse {src!r} at {src[pos:]!r}")
        num, name, op = m.groups()
        if num is not None:
            out.append(("num", num))
        elif name is not None:
            out.append(("kw" if name in ("and", "or", "not", "true", "false") else "name", name))
        else:
            out.append(("op", op))
        pos = m.end()
    return out


class Expr:
    """A compiled expression; ``evaluate(lookup)`` returns a float, a bool or None (unknown),
    ``lookup`` giving a name's value (None when unknown).

    >>> e = Expr("temp_c > curie_c - 50 and drive_present")
    >>> e.evaluate({"temp_c": 280.0, "curie_c": 320.0, "drive_present": 1.0}.get)
    True
    >>> e.evaluate({"temp_c": 280.0, "curie_c": None}.get) is None
    True
    >>> Expr("(a + 1) * 2 / 4").evaluate({"a": 3}.get), Expr("x").names
    (2.0, {'x'})
    """

    def __init__(self, src: str):
        self.src = str(src)
        self._toks = _tokenize(self.src)
        self._i = 0
        self.names: set[str] = set()
        self._tree = self._or()
        if self._i != len(self._toks):
            raise RuleError(f"unexpected {self._toks[self._i][1]!r} in {self.src!r}")
        del self._toks
        # The tree compiled once to nested closures: a window's evaluation is then a few
        # calls, not a walk dispatching on node kinds (the rules run on every window). The
        # closure is the instance's ``evaluate`` itself: no method call in between.
        self.evaluate: Callable[[Lookup], Any] = _compile(self._tree)
        node = self._tree
        while node[0] in ("and", "or"):
            node = node[1]
        self._left = _compile(node[2] if node[0] == "cmp" else node)
        self._right = _compile(node[3]) if node[0] == "cmp" else None

    # recursive descent; the tree is nested tuples
    def _peek(self) -> tuple[str, str] | None:
        return self._toks[self._i] if self._i < len(self._toks) else None

    def _take(self) -> tuple[str, str]:
        tok = self._peek()
        if tok is None:
            raise RuleError(f"unexpected end of {self.src!r}")
        self._i += 1
        return tok

    def _or(self):
        node = self._and()
        while self._peek() == ("kw", "or"):
            self._take()
            node = ("or", node, self._and())
        return node

    def _and(self):
        node = self._not()
        while self._peek() == ("kw", "and"):
            self._take()
            node = ("and", node, self._not())
        return node

    def _not(self):
        if self._peek() == ("kw", "not"):
            self._take()
            return ("not", self._not())
        return self._cmp()

    def _cmp(self):
        node = self._sum()
        tok = self._peek()
        if tok and tok[0] == "op" and tok[1] in _CMP:
            self._take()
            node = ("cmp", tok[1], node, self._sum())
        return node

    def _sum(self):
        node = self._prod()
        while (tok := self._peek()) and tok[0] == "op" and tok[1] in "+-":
            self._take()
            node = ("arith", tok[1], node, self._prod())
        return node

    def _prod(self):
        node = self._unary()
        while (tok := self._peek()) and tok[0] == "op" and tok[1] in "*/":
            self._take()
            node = ("arith", tok[1], node, self._unary())
        return node

    def _unary(self):
        tok = self._take()
        if tok == ("op", "-"):
            return ("neg", self._unary())
        if tok == ("op", "("):
            node = self._or()
            if self._take() != ("op", ")"):
                raise RuleError(f"missing ')' in {self.src!r}")
            return node
        if tok[0] == "num":
            return ("num", float(tok[1]))
        if tok[0] == "kw" and tok[1] in ("true", "false"):
            return ("num", 1.0 if tok[1] == "true" else 0.0)
        if tok[0] == "name":
            self.names.add(tok[1])
            return ("name", tok[1])
        raise RuleError(f"unexpected {tok[1]!r} in {self.src!r}")

    def left_value(self, lookup: Lookup) -> float | None:
        """The left operand of a top-level comparison (the alert's ``value``)."""
        v = self._left(lookup)
        return None if v is None else float(v)

    def right_value(self, lookup: Lookup) -> float | None:
        """The right operand of a top-level comparison (the alert's ``threshold``)."""
        if self._right is None:
            return None
        v = self._right(lookup)
        return None if v is None else float(v)


def _num(v: Any) -> float | None:
    if type(v) is float:                 # the common case first
        return None if v != v else v
    if v is None or isinstance(v, str):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f


def _truth(v: Any) -> bool | None:
    return None if v is None else bool(v)


_ARITH: dict[str, Callable[[float, float], float]] = {"+": operator.add, "-": operator.sub, "*": operator.mul}


def _compile(node) -> Callable[[Lookup], Any]:
    """The tree as a closure of ``lookup``, three-valued: None (unknown) for a missing or
    non-numeric name, and for arithmetic on an unknown or a division by zero; ``and``/``or``
    as Kleene's (tests/test_rules_engine.py pins it against a plain walk of the tree)."""
    kind = node[0]
    if kind == "num":
        c = node[1]
        return lambda lookup: c
    if kind == "name":
        name = node[1]

        def fname(lookup):
            v = lookup(name)
            if type(v) is float:
                return None if v != v else v
            return _num(v)
        return fname
    if kind == "cmp" and node[2][0] == "name" and node[3][0] in ("name", "num"):
        return _compile_cmp_name(_CMP[node[1]], node[2][1], node[3])
    if kind == "neg":
        fa = _compile(node[1])

        def fneg(lookup):
            v = fa(lookup)
            return None if v is None else -v
        return fneg
    if kind in ("arith", "cmp"):
        fa, fb = _compile(node[2]), _compile(node[3])
        if node[1] == "/":
            def fdiv(lookup):
                a, b = fa(lookup), fb(lookup)
                return None if a is None or b is None or b == 0 else a / b
            return fdiv
        op = _ARITH[node[1]] if kind == "arith" else _CMP[node[1]]

        def fbin(lookup):
            a, b = fa(lookup), fb(lookup)
            return None if a is None or b is None else op(a, b)
        return fbin
    if kind == "not":
        fa = _compile(node[1])

        def fnot(lookup):
            v = fa(lookup)
            return None if v is None else not v
        return fnot
    fa, fb = _compile(node[1]), _compile(node[2])
    # Three-valued and/or: the dominant value (False for "and", True for "or") decides
    # alone, even beside an unknown; otherwise an unknown side leaves the result unknown.
    dominant = kind != "and"

    def fandor(lookup):
        a = fa(lookup)
        a = None if a is None else bool(a)
        if a is dominant:
            return dominant
        b = fb(lookup)
        b = None if b is None else bool(b)
        return dominant if b is dominant else (None if a is None or b is None else not dominant)
    return fandor


def _compile_cmp_name(op: Callable[[float, float], bool], name: str, right) -> Callable[[Lookup], Any]:
    """``name op number`` or ``name op name``, the rules' usual comparisons, as one closure:
    :func:`_compile`'s semantics without a call per operand."""
    if right[0] == "num":
        c = right[1]

        def fcmp_num(lookup):
            a = lookup(name)
            if type(a) is not float:
                a = _num(a)
                if a is None:
                    return None
            elif a != a:
                return None
            return op(a, c)
        return fcmp_num
    other = right[1]

    def fcmp_name(lookup):
        a, b = lookup(name), lookup(other)
        if type(a) is not float or type(b) is not float:     # None, int, bool, str...
            a, b = _num(a), _num(b)
            if a is None or b is None:
                return None
        elif a != a or b != b:
            return None
        return op(a, b)
    return fcmp_name


# ---------------------------------------------------------------------------
# Rule declarations

_DUR = re.compile(r"^\s*(\d+\.?\d*|\.\d+)\s*(ms|s|m|h|d)?\s*$")
_DUR_UNIT = {"ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0, None: 1.0}
ENGINE_KEYS = {"emit_pending"}  # engine settings in [rules], not rule tables
RULE_KEYS = {"expr", "signal", "op", "threshold", "when", "for", "for_s", "keep_firing_for",
             "keep_firing_for_s", "clear", "severity", "labels", "annotations", "params", "enabled",
             "value", "description"}


def parse_duration_ns(v: Any, what: str = "duration") -> int:
    """Seconds (number) or ``"500ms"``/``"30s"``/``"5m"``/``"2h"`` -> int ns.

    >>> parse_duration_ns("1.5s"), parse_duration_ns(2), parse_duration_ns("5m")
    (1500000000, 2000000000, 300000000000)
    """
    if isinstance(v, bool):
        raise RuleError(f"{what}: not a duration: {v!r}")
    if isinstance(v, (int, float)):
        s = float(v)
    else:
        m = _DUR.match(str(v))
        if not m:
            raise RuleError(f"{what}: not a duration: {v!r}")
        s = float(m.group(1)) * _DUR_UNIT[m.group(2)]
    if not math.isfinite(s) or s < 0:
        raise RuleError(f"{what}: must be >= 0, got {v!r}")
    return int(round(s * 1e9))


@dataclass(frozen=True)
class Rule:
    """One compiled alerting rule (see the module docstring for the fields)."""

    name: str
    expr: Expr
    severity: str = "warning"
    when: Expr | None = None
    clear: Expr | None = None
    value: Expr | None = None
    for_ns: int = 0
    keep_firing_for_ns: int = 0
    labels: dict[str, str] = field(default_factory=dict)
    annotations: dict[str, str] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)


_EXPRS: dict[str, Expr] = {}


def _expr(src: Any) -> Expr:
    """:class:`Expr` of ``src``, compiled once per process: an Expr is not changed after it is
    built, so every actuator's rule stage and fault mirror share the same one."""
    key = str(src)
    e = _EXPRS.get(key)
    if e is None:
        e = Expr(key)
        if len(_EXPRS) > 4096:          # per-actuator overrides are few; bound it anyway
            _EXPRS.clear()
        _EXPRS[key] = e
    return e


def compile_rule(name: str, d: dict[str, Any]) -> Rule:
    """Compile one TOML rule table; raises :class:`RuleError` naming the rule and key."""
    unknown = set(d) - RULE_KEYS
    if unknown:
        raise RuleError(f"rule {name!r}: unknown key(s) {sorted(unknown)}")
    try:
        if "expr" in d:
            expr = _expr(d["expr"])
        elif "signal" in d:
            op = d.get("op", ">")
            if op not in _CMP:
                raise RuleError(f"op must be one of {sorted(_CMP)}, got {op!r}")
            if "threshold" not in d:
                raise RuleError("signal without threshold")
            expr = _expr(f"{d['signal']} {op} ({d['threshold']})")
        else:
            raise RuleError("needs 'expr' or 'signal'/'op'/'threshold'")
        severity = d.get("severity", "warning")
        if severity not in SEVERITIES:
            raise RuleError(f"severity must be one of {SEVERITIES}, got {severity!r}")
        labels = d.get("labels", {})
        annotations = d.get("annotations", {})
        params = d.get("params", {})
        for key, val in (("labels", labels), ("annotations", annotations), ("params", params)):
            if not isinstance(val, dict):
                raise RuleError(f"{key} must be a table")
        return Rule(
            name=name, expr=expr, severity=severity,
            when=_expr(d["when"]) if d.get("when") else None,
            clear=_expr(d["clear"]) if d.get("clear") else None,
            value=_expr(d["value"]) if d.get("value") else None,
            for_ns=parse_duration_ns(d.get("for", d.get("for_s", 0)), "for"),
            keep_firing_for_ns=parse_duration_ns(d.get("keep_firing_for", d.get("keep_firing_for_s", 0)),
                                                 "keep_firing_for"),
            labels={str(k): str(v) for k, v in labels.items()},
            annotations={str(k): str(v) for k, v in annotations.items()},
            params=dict(params))
    except RuleError as err:
        msg = str(err)
        raise RuleError(msg if msg.startswith("rule ") else f"rule {name!r}: {msg}") from None


def compile_rules(tables: dict[str, dict[str, Any]]) -> list[Rule]:
    """Compile every enabled rule table, in name order (deterministic event order)."""
    out = []
    for name in sorted(tables):
        d = tables[name]
        if not isinstance(d, dict):
            raise RuleError(f"rule {name!r}: must be a table")
        if d.get("enabled", True) is False:
            continue
        out.append(compile_rule(name, d))
    return out


_DEFAULTS: dict[str, dict[str, Any]] | None = None


def load_defaults() -> dict[str, dict[str, Any]]:
    """The built-in rule tables of ``rules/defaults.toml`` (a fresh copy each call)."""
    global _DEFAULTS
    if _DEFAULTS is None:
        # Parsed once per process (~10 ms of TOML per actuator's rule stage and fault mirror).
        text = resources.files("piezowatch.rules").joinpath("defaults.toml").read_text()
        _DEFAULTS = tomllib.loads(text).get("rules", {})
    return copy.deepcopy(_DEFAULTS)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def rule_tables(rules_config: dict[str, Any] | None = None, actuator_id: str | None = None,
                defaults: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """Built-in defaults <- fleet ``[rules.<name>]`` <- ``[rules.actuators."<id>".<name>]``.

    >>> t = rule_tables({"overheating": {"for": "10s"}, "mine": {"expr": "x > 1"},
    ...                  "actuators": {"s/a": {"overheating": {"severity": "warning"}, "wear": {"enabled": False}}}},
    ...                 "s/a")
    >>> t["overheating"]["for"], t["overheating"]["severity"], t["overheating"]["expr"], t["wear"]["enabled"], "mine" in t
    ('10s', 'warning', 'temp_c > max_temp_c', False, True)
    """
    tables = load_defaults() if defaults is None else copy.deepcopy(defaults)
    cfg = {k: v for k, v in (rules_config or {}).items() if k not in ENGINE_KEYS}
    per_actuator = cfg.pop("actuators", {}) or {}
    for layer in (cfg, per_actuator.get(actuator_id, {}) if actuator_id else {}):
        for name, d in layer.items():
            if not isinstance(d, dict):
                raise RuleError(f"rule {name!r}: override must be a table")
            if name not in tables and "expr" not in d:
                raise RuleError(_unknown_rule(name, tables))
            tables[name] = _merge(tables.get(name, {}), d)
    return tables


def _unknown_rule(name: str, tables: dict[str, Any]) -> str:
    """What to say of a table that overrides no rule and defines none (no ``expr``): a typo.

    >>> _unknown_rule("overheatng", {"overheating": {}, "wear": {}})
    "rule 'overheatng' is no built-in rule and has no expr of its own; did you mean 'overheating'?"
    """
    close = difflib.get_close_matches(name, sorted(tables), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else f"; the rules are {', '.join(sorted(tables))}"
    return f"rule {name!r} is no built-in rule and has no expr of its own{hint}"


# ---------------------------------------------------------------------------
# Evaluation: one pure function, state in and state out.

class _Fmt(string.Formatter):
    """Template formatting that never raises: unknown or None fields print as ``-``."""

    def get_value(self, key, args, kwargs):
        return kwargs.get(key) if isinstance(key, str) else None

    def format_field(self, value, format_spec):
        if value is None:
            return "-"
        try:
            return format(value, format_spec)
        except (ValueError, TypeError):
            return str(value)


_FMT = _Fmt()


def render(template: str, values: dict[str, Any]) -> str:
    """``str.format`` of an annotation template that never raises.

    >>> render("{actuator}: {value:.2f} over {nope}", {"actuator": "a", "value": 1.234})
    'a: 1.23 over -'
    """
    try:
        return _FMT.vformat(template, (), values)
    except (ValueError, IndexError, KeyError, AttributeError):
        return template


def _new_state() -> dict[str, Any]:
    return {"state": "inactive", "active_since_ns": None, "fired_at_ns": None, "clear_since_ns": None,
            "value": None, "last_t_ns": None}


def evaluate(rules: list[Rule], states: dict[str, dict[str, Any]], record: dict[str, Any],
             env: dict[str, Any], emit_pending: bool = True) -> tuple[dict[str, dict[str, Any]], list[AlertEvent]]:
    """Evaluate ``rules`` on one window ``record`` at event time ``record["t_ns"]``.

    ``states`` (JSON-serialisable, ``{rule name: {...}}``) is not modified; the
    new states and the alert transitions are returned. ``env`` supplies
    ``site``, ``actuator`` and the descriptor fields.
    """
    t = int(record["t_ns"])
    new_states: dict[str, dict[str, Any]] = {}
    events: list[AlertEvent] = []
    params: dict[str, Any] = {}

    # One lookup for all rules (the rule's params are swapped in below): record, then
    # descriptor, then params.
    def lookup(name: str) -> Any:
        if name in record:
            return record[name]
        if name in env:
            return env[name]
        return params.get(name)

    for rule in rules:
        prev = states.get(rule.name)
        st = dict(prev) if prev else _new_state()
        params = rule.params
        # The guard first: while it is not true the condition is not needed; the alert's
        # value only when an event is emitted or the alert is not inactive (evaluation is pure,
        # so the order and the skipping change nothing).
        if rule.when is None:                    # (_truth written out: two calls a rule fewer)
            guard = True
        else:
            g = rule.when.evaluate(lookup)
            guard = None if g is None else bool(g)
        if guard is True:
            a = rule.expr.evaluate(lookup)
            active = None if a is None else bool(a)
        else:
            active = None
        state = st["state"]
        if state == "inactive" and not active:
            # The common case: nothing held, nothing starts (guard false or unknown included).
            st["last_t_ns"] = t
            new_states[rule.name] = st
            continue
        value = _num(rule.value.evaluate(lookup) if rule.value else rule.expr.left_value(lookup))

        def emit(status: str, starts: int, ends: int | None = None) -> None:
            vals = {**env, **record, **params, "value": value,
                    "threshold": rule.expr.right_value(lookup), "rule": rule.name,
                    "severity": rule.severity, "for_s": rule.for_ns / 1e9}
            labels = {"alertname": rule.name, "site": str(env.get("site", "")),
                      "actuator": str(env.get("actuator", "")), "severity": rule.severity, **rule.labels}
            events.append(AlertEvent(rule=rule.name, severity=rule.severity, status=status, t_ns=t,
                                     starts_at_ns=int(starts), ends_at_ns=ends, labels=labels,
                                     annotations={k: render(v, vals) for k, v in rule.annotations.items()},
                                     value=value))

        if guard is True and state == "firing":
            # Unknown counts as not active here: a separate clear condition may
            # still resolve the alert (e.g. no time-to-limit once cooling).
            cleared = (active is False) if rule.clear is None else _truth(rule.clear.evaluate(lookup))
            if active:
                st["clear_since_ns"] = None
            elif cleared:
                if st["clear_since_ns"] is None:
                    st["clear_since_ns"] = t
                if t - st["clear_since_ns"] >= rule.keep_firing_for_ns:
                    emit("resolved", st["active_since_ns"], t)
                    st = _new_state()
            elif cleared is False:
                st["clear_since_ns"] = None  # in the hysteresis band: the clear must hold unbroken
        elif guard is not True or active is None:
            # Not evaluable: a pending alert has not proven itself, drop it;
            # a firing one is held (a drive switched off repairs no wire).
            if state == "pending":
                if emit_pending:
                    emit("resolved", st["active_since_ns"], t)
                st = _new_state()
        elif state == "inactive":
            if active:
                st.update(active_since_ns=t, clear_since_ns=None)
                if rule.for_ns == 0:
                    st.update(state="firing", fired_at_ns=t)
                    emit("firing", t)
                else:
                    st["state"] = "pending"
                    if emit_pending:
                        emit("pending", t)
        elif state == "pending":
            if not active:
                if emit_pending:
                    emit("resolved", st["active_since_ns"], t)
                st = _new_state()
            elif t - st["active_since_ns"] >= rule.for_ns:
                st.update(state="firing", fired_at_ns=t)
                emit("firing", st["active_since_ns"])
        if st["state"] != "inactive":
            st["value"] = value
        st["last_t_ns"] = t
        new_states[rule.name] = st
    return new_states, events


# ---------------------------------------------------------------------------
# The pipeline stage

@dataclass(frozen=True)
class RuleSummary(Product):
    alerts_firing: float
    alerts_pending: float


class RuleEngineStage:
    """The last pipeline stage: evaluates the rules on each window's record.

    Rules: :func:`rule_tables` of ``ctx.config["rules"]`` for this actuator,
    compiled when the stage is built. Adds ``alerts_firing`` and
    ``alerts_pending`` (counts) to the record; appends transitions to
    ``ctx.alerts``. Config ``emit_pending = false`` (in ``[rules]``) keeps
    pending transitions internal (Alertmanager never sees them anyway).
    State (``to_dict``/``load``) carries each rule's pending timer and
    firing alert, so a restart resumes them without re-announcing.

    >>> from piezowatch.models.descriptor import Descriptor
    >>> from piezowatch.monitor.stages import ActuatorContext
    >>> ctx = ActuatorContext("s", "a", Descriptor.merge({"max_temp_c": 80}), config={"rules": {}})
    >>> from piezowatch.monitor.stages import Products
    >>> stage = RuleEngineStage(ctx)
    >>> for k in range(6):
    ...     _ = stage.process(None, Products({"t_ns": k * 500_000_000, "temp_c": 85.0, "drive_present": 1.0}), ctx)
    >>> [(a.rule, a.status, a.starts_at_ns) for a in ctx.alerts]
    [('overheating', 'pending', 0), ('overheating', 'firing', 0)]
    >>> again = RuleEngineStage(ctx); again.load(stage.to_dict()); again.states["overheating"]["state"]
    'firing'
    """

    name = "rules"
    requires: tuple = ()      # it reads the whole record: every product's keys
    provides = RuleSummary

    def __init__(self, ctx: Any = None, rules_config: dict[str, Any] | None = None,
                 defaults: dict[str, dict[str, Any]] | None = None):
        cfg = rules_config
        if cfg is None and ctx is not None:
            cfg = (ctx.config or {}).get("rules", {})
        cfg = dict(cfg or {})
        self.emit_pending = bool(cfg.pop("emit_pending", True))
        aid = ctx.actuator_id if ctx is not None else None
        self.rules = compile_rules(rule_tables(cfg, aid, defaults))
        self.states: dict[str, dict[str, Any]] = {}

    def process(self, window: Any, inputs: Any, ctx: Any) -> RuleSummary:
        record = inputs.record
        if "t_ns" not in record:
            record["t_ns"] = window.mid_ns
        self.states, events = evaluate(self.rules, self.states, record, ctx.rule_env(), self.emit_pending)
        ctx.alerts.extend(events)
        firing = pending = 0
        for s in self.states.values():
            state = s["state"]
            firing += state == "firing"
            pending += state == "pending"
        return RuleSummary(float(firing), float(pending))

    def firing(self) -> list[str]:
        return sorted(n for n, s in self.states.items() if s["state"] == "firing")

    def to_dict(self) -> dict[str, Any]:
        return {"version": 1, "states": copy.deepcopy(self.states)}

    def load(self, state: dict[str, Any]) -> None:
        names = {r.name for r in self.rules}
        # A rule removed from the configuration since the checkpoint is forgotten.
        self.states = {k: dict(v) for k, v in (state or {}).get("states", {}).items() if k in names}
