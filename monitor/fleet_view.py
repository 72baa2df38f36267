"""The whole fleet's view for the HTTP API, from shards that each know their own actuators.

Each shard answers a zenoh queryable on ``piezowatch/cluster/<name>/api/<member>``
(:func:`serve`) with its own actuators' views and counters; :class:`ClusterView`
asks all of them at once and merges the answers. It offers what
:mod:`~piezowatch.monitor.http_api` and :mod:`~piezowatch.monitor.metrics` read
of a :class:`~piezowatch.monitor.service.Monitor` (``counters``,
``latest_records``, ``actuator_view``, ``actuator_views``, ``alerts``,
``config``), so the API of any process answers for the fleet, wherever each
actuator is monitored. Alerts come from the state folder's alert database,
which the shards of a host share.

Selector parameters: ``q=views`` (every actuator's view), ``q=view;id=<site>/<actuator>``,
``q=counters``, ``q=records``.

The dashboard's charts and stream (``listeners``, as a monitor's) are fed from the state
and alerts topics, which carry every shard's windows and transitions: :meth:`ClusterView.watch`.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import orjson
import zenoh

from piezowatch.ingest import keys
from piezowatch.rules.alert import AlertEvent

log = logging.getLogger("piezowatch.monitor")


def serve(monitor, key: str):
    """Declare ``monitor``'s queryable on ``key``; returns it (undeclare it to stop)."""

    def answer(query: zenoh.Query) -> None:
        params = query.parameters
        what = params.get("q") or "views"
        try:
            if what == "view":
                aid = params.get("id") or ""
                body: Any = monitor.actuator_view(aid)
                if body is None:
                    return   # not ours: another shard answers
            elif what == "counters":
                body = monitor.counters()
            elif what == "records":
                body = monitor.latest_records()
            else:
                body = monitor.actuator_views()
            query.reply(key, _dumps(body))
        except Exception:  # noqa: BLE001 - a failed answer is the asker's timeout, never our crash
            log.exception("answering %s failed", query.selector)

    return monitor.session.declare_queryable(key, answer)


def _dumps(obj: Any) -> bytes:
    from piezowatch.monitor.service import dumps
    return dumps(obj)


def merge_counters(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Monitor-wide counters summed over the shards, their actuators side by side.

    >>> merge_counters([{"windows": 2, "queued": 1, "actuators": {"s/a": {}}},
    ...                 {"windows": 3, "actuators": {"s/b": {}}}])
    {'windows': 5, 'queued': 1, 'actuators': {'s/a': {}, 's/b': {}}, 'members': 2}
    """
    out: dict[str, Any] = {}
    acts: dict[str, Any] = {}
    for part in parts:
        for k, v in part.items():
            if k == "actuators":
                acts.update(v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                out[k] = out.get(k, 0) + v
    out["actuators"] = acts
    out["members"] = len(parts)
    return out


class TopicOutput:
    """A pipeline output as a monitor's listeners get it, rebuilt from the state and alerts topics."""

    def __init__(self, actuator_id: str, record: dict | None = None, events: list | None = None,
                 alerts: list[AlertEvent] | None = None):
        self.actuator_id, self.record = actuator_id, record
        self.events, self.alerts = list(events or []), list(alerts or [])


class ClusterView:
    """The fleet as the shards of cluster ``keys`` see it (see the module docstring).

    ``alerts``: the alert service (the shared database); ``config``: for the API's token."""

    def __init__(self, session: zenoh.Session, cluster_keys, alerts: Any, config: Any, timeout_s: float = 3.0):
        self.session = session
        self.keys = cluster_keys
        self.alerts = alerts
        self.config = config
        self.timeout_s = timeout_s
        self.lock = threading.RLock()   # the API takes it around a read; nothing here needs it
        self.listeners: list = []
        self._subs: list[Any] = []

    def watch(self) -> "ClusterView":
        """Hand ``listeners`` each record and alert transition the shards publish (in zenoh's
        receive thread: a decode and the dashboard feed's ring, nothing slower)."""
        self._subs.append(self.session.declare_subscriber("piezowatch/*/*/state", self._on_state))
        self._subs.append(self.session.declare_subscriber("piezowatch/*/alerts", self._on_alert))
        return self

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            msg = orjson.loads(sample.payload.to_bytes())
            out = TopicOutput(f"{msg['site']}/{msg['actuator']}", msg.get("record"), msg.get("events") or [])
        except (orjson.JSONDecodeError, KeyError, TypeError):
            return
        self._hand(out)

    def _on_alert(self, sample: zenoh.Sample) -> None:
        try:
            event = AlertEvent.from_dict(orjson.loads(sample.payload.to_bytes()))
            out = TopicOutput(f"{event.labels['site']}/{event.labels['actuator']}", alerts=[event])
        except (orjson.JSONDecodeError, KeyError, TypeError):
            return
        self._hand(out)

    def _hand(self, out: "TopicOutput") -> None:
        for listener in self.listeners:
            try:
                listener(out)
            except Exception:  # noqa: BLE001 - a dashboard bug must not stop the receive thread
                log.exception("output listener %r failed", listener)

    def _ask(self, params: str) -> list[Any]:
        out = []
        replies = self.session.get(f"{self.keys.api('*')}?{params}", target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=self.timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    out.append(orjson.loads(reply.ok.payload.to_bytes()))
                except orjson.JSONDecodeError:
                    log.warning("unreadable answer from %s", reply.ok.key_expr)
        return out

    def counters(self) -> dict[str, Any]:
        return merge_counters([c for c in self._ask("q=counters") if isinstance(c, dict)])

    def latest_records(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for part in self._ask("q=records"):
            out.update(part)
        return out

    def actuator_view(self, aid: str) -> dict[str, Any] | None:
        site, _, actuator = aid.partition("/")
        if not (keys.valid_name(site) and keys.valid_name(actuator)):
            return None
        views = self._ask(f"q=view;id={aid}")
        return views[0] if views else None

    def actuator_views(self) -> list[dict[str, Any]]:
        views = [v for part in self._ask("q=views") for v in part]
        return sorted(views, key=lambda v: (v["site"], v["actuator"]))
