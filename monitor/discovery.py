"""Finding the actuators of a sharded fleet that no shard knows yet.

A shard subscribes only to the frames of the actuators it holds; it learns of
the others from their meta messages, their drivers' liveliness tokens, the
checkpoints in the state folder and the other shards. A driver that sends
frames and nothing else would go unseen; so one process of the cluster (the
launcher of ``run --workers N``; among several hosts, the one whose
discoverer token sorts first, the others standing by) subscribes to every
actuator's frames, only to read their keys, and announces an actuator it
has not seen on ``piezowatch/cluster/<name>/seen/<site>/<actuator>``. Its
owner then subscribes and claims it; the frames of its first few
milliseconds, before that, are not monitored (``discovered`` counts them).

>>> d = Discoverer.__new__(Discoverer); d.known, d.announced = {"s/a"}, []
>>> d._announce = d.announced.append
>>> d.on_key("piezo", "piezo/s/a/iv"); d.on_key("piezo", "piezo/s/b/iv"); d.on_key("piezo", "piezo/s/b/iv")
>>> d.announced, sorted(d.known)
(['s/b'], ['s/a', 's/b'])
"""

from __future__ import annotations

import json
import logging
import threading

import zenoh

from piezowatch.ingest import keys

log = logging.getLogger("piezowatch.monitor")


class Discoverer:
    """Announce unknown actuators while this process leads the cluster's discoverers.

    Parameters: ``session``, ``cluster_keys``, ``prefix``, ``me`` (this process's id among
    the discoverers), ``known`` (actuators known already: checkpoints, other shards)."""

    def __init__(self, session: zenoh.Session, cluster_keys, prefix: str, me: str, known: set[str]):
        self.session, self.keys, self.prefix, self.me = session, cluster_keys, prefix, me
        self.known = set(known)
        self.candidates: set[str] = set()
        self.frames = 0
        self._lock = threading.Lock()
        self._sub = None
        self._token = session.liveliness().declare_token(cluster_keys.discoverer(me))
        self._watch = session.liveliness().declare_subscriber(cluster_keys.discoverer(), self._on_token, history=True)
        self._seen = session.declare_subscriber(cluster_keys.seen(), self._on_seen)
        self._elect()

    def _on_token(self, sample: zenoh.Sample) -> None:
        mid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.candidates.discard(mid)
            else:
                self.candidates.add(mid)
        self._elect()

    def _on_seen(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).rsplit("/", 2)
        with self._lock:
            self.known.add(f"{parts[-2]}/{parts[-1]}")

    def _elect(self) -> None:
        with self._lock:
            lead = min(self.candidates | {self.me}) == self.me
            if lead and self._sub is None:
                log.info("discovering actuators on %s/*/*/iv", self.prefix)
                self._sub = self.session.declare_subscriber(keys.iv_key(self.prefix, "*", "*"), self._on_frame)
            elif not lead and self._sub is not None:
                self._sub.undeclare()
                self._sub = None

    def _on_frame(self, sample: zenoh.Sample) -> None:
        self.on_key(self.prefix, str(sample.key_expr))

    def on_key(self, prefix: str, key: str) -> None:
        parsed = keys.parse_key(prefix, key)
        if parsed is None:
            return
        aid = keys.actuator_id(parsed[0], parsed[1])
        if aid in self.known:
            return
        self.known.add(aid)
        self._announce(aid)

    def _announce(self, aid: str) -> None:
        self.session.put(self.keys.seen(aid), json.dumps({"by": self.me}).encode())
        log.info("discovered %s", aid)

    def close(self) -> None:
        for h in (self._sub, self._seen, self._watch, self._token):
            if h is not None:
                try:
                    h.undeclare()
                except zenoh.ZError:
                    pass
