"""A monitor process as one shard of a fleet shared through zenoh (``[cluster]``, ``run --workers N``).

The keys and the assignment are in :mod:`~piezowatch.monitor.cluster`. Every
event a shard reacts to (a member's token, an owner token, a claim, a frame)
comes through the monitor's one :class:`~piezowatch.ingest.zenoh_io.Feed`, so
the worker thread sees them in the order zenoh delivered them. That order is
what makes a hand-over lose nothing:

1. The member that should hold actuator X (rendezvous over the live members)
   subscribes to X's frames and buffers them, then sends a claim on
   ``.../claim/<X>``. zenoh delivers the claim to the holder behind every frame
   the claimer does not get (the claimer's subscription reached the router
   before its claim did).
2. The holder handles the claim after those frames: it writes X's checkpoint,
   unsubscribes and drops its owner token.
3. The claimer sees the token go, loads the checkpoint and replays the frames
   it buffered that start after the checkpoint's last frame. From then on it
   holds X, with an owner token of its own.

A holder that died (``kill -9``: its tokens go with its session) never answers;
its token going is the same signal, and its last checkpoint stands (the frames
in between are lost and counted as a gap by the stream checks). Alerts it had
raised are in the state folder's alert database; the taker puts the rule states
of the ones still pending or firing back into the pipeline it loaded, so a
condition that cleared meanwhile resolves them (nothing is left firing for
ever), and one that still holds is no new alert (the lifecycle drops it as a
duplicate: same fingerprint, same ``webhook-id``).

While the process is cut off from zenoh (a client without its router) nothing
is taken over or handed over: every other member looks gone then.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from piezowatch.ingest import keys
from piezowatch.monitor import cluster
from piezowatch.monitor.liveness import OFFLINE_RULE

log = logging.getLogger("piezowatch.monitor")

DEBOUNCE_S = 0.2       # membership changes settle this long before the fleet is re-dealt
CLAIM_RESEND_S = 1.0
BUFFER_FRAMES = 200    # frames kept per actuator while its holder hands it over (20 s at 10 frames/s)
RESYNC_S = 5.0


@dataclass
class Claim:
    sub: Any
    since: float
    sent: float = 0.0
    buffer: list = field(default_factory=list)


def frame_t0_ns(payload: bytes) -> int | None:
    """``t0_ns`` of an encoded IV frame without decoding it (None if too short)."""
    return struct.unpack_from("<q", payload, 16)[0] if len(payload) >= 24 else None


class Shard:
    """This process's share of the fleet (see the module docstring).

    Parameters: ``name`` of the cluster, ``member_id`` (stable across restarts, so a
    returning process takes its own share back), ``handoff_s``, ``lease_s``.
    """

    def __init__(self, name: str, member_id: str, handoff_s: float = 5.0, lease_s: float = 3.0):
        self.keys = cluster.Keys(name)
        self.member_id = member_id
        self.handoff_s = handoff_s
        self.lease_s = lease_s
        self.monitor = None
        self.members: set[str] = set()
        self.alive: set[str] = set()
        self.holders: dict[str, set[str]] = {}
        self.known: set[str] = set()
        self.held: set[str] = set()
        self.claims: dict[str, Claim] = {}
        self.asked: dict[str, str] = {}          # claims of actuators we hold, not yet agreed
        self.subs: dict[str, Any] = {}
        self.tokens: dict[str, Any] = {}
        self.draining = False
        self._rebalance_at: float | None = None
        self._last_full = 0.0
        self._own: list[Any] = []
        self._member_token = None

    # -- life cycle (main thread) ------------------------------------------------------------------

    def start(self, monitor) -> None:
        """Join: what the others know first (before any subscription can fill the queue), then
        this member's tokens and subscriptions, all through the monitor's feed."""
        self.monitor = monitor
        s, feed, k = monitor.session, monitor.feed, self.keys
        live = s.liveliness()
        if list(live.get(k.alive(self.member_id), timeout=1.0)):
            raise RuntimeError(f"cluster member id {self.member_id!r} is in use by another process "
                               "(set [cluster] node, or stop the other one)")
        self._prime(live)
        self.known.update(monitor.store.known())
        self.known.update(self._query_known())
        self._own.append(live.declare_token(k.alive(self.member_id)))
        self._member_token = live.declare_token(k.member(self.member_id))
        for expr in (k.member(), k.alive(), k.owner()):
            feed.subscribe_liveliness(expr)
        feed.subscribe(k.claim(), remote_only=True)
        feed.subscribe(k.seen())
        feed.subscribe(keys.meta_key(monitor.prefix, "*", "*"), remote_only=True)
        self._own.append(s.declare_queryable(k.known(self.member_id), self._answer_known))
        from piezowatch.monitor.fleet_view import serve
        self._own.append(serve(monitor, k.api(self.member_id)))
        self.members.add(self.member_id)
        self._rebalance_at = time.monotonic() + DEBOUNCE_S

    def _prime(self, live) -> None:
        """The members and holders alive now (their tokens come through the feed too, later)."""
        for reply in live.get(self.keys.base + "/**", timeout=2.0):
            if reply.ok is not None:
                self.handle(str(reply.ok.key_expr), b"", 0)

    def _query_known(self) -> set[str]:
        out: set[str] = set()
        for reply in self.monitor.session.get(self.keys.known("*"), timeout=2.0):
            if reply.ok is not None:
                try:
                    out.update(a for a in json.loads(reply.ok.payload.to_bytes()) if isinstance(a, str))
                except ValueError:
                    pass
        return out

    def _answer_known(self, query) -> None:
        query.reply(self.keys.known(self.member_id), json.dumps(sorted(self.known)).encode())

    def drain(self, deadline: float) -> None:
        """SIGTERM: leave the membership and hand every actuator over (until ``deadline``)."""
        self.draining = True
        if self._member_token is not None:
            self._member_token.undeclare()   # the alive token stays until exit
            self._member_token = None
        log.info("draining: handing %d actuators over", len(self.held))
        while time.monotonic() < deadline:
            with self.monitor.lock:
                if not self.held or not (self.members - {self.member_id}):
                    return
            time.sleep(0.05)
        log.warning("drain deadline: %d actuators not handed over (their checkpoints stand)", len(self.held))

    def close(self) -> None:
        for t in list(self.tokens.values()) + self._own + [self._member_token]:
            if t is None:
                continue
            try:
                t.undeclare()
            except Exception:  # noqa: BLE001 - session already gone
                pass
        self.tokens.clear()
        self._own.clear()

    # -- events (worker thread) --------------------------------------------------------------------

    def holds(self, aid: str) -> bool:
        return aid in self.held

    def learn(self, aid: str) -> None:
        if aid not in self.known:
            self.known.add(aid)
            self._soon()

    def _soon(self) -> None:
        if self._rebalance_at is None:
            self._rebalance_at = time.monotonic() + DEBOUNCE_S

    def handle(self, key: str, payload: bytes | None, recv_wall_ns: int) -> bool:
        """A cluster message or token; False when the key is not the cluster's."""
        parsed = self.keys.parse(key)
        if parsed is None:
            return False
        kind, rest = parsed
        present = payload is not None
        if kind in ("member", "alive") and len(rest) == 1:
            group = self.members if kind == "member" else self.alive
            if rest[0] != self.member_id:
                group.add(rest[0]) if present else group.discard(rest[0])
                self._soon()
        elif kind == "owner" and len(rest) == 3:
            self._on_owner(f"{rest[0]}/{rest[1]}", rest[2], present)
        elif kind == "claim" and len(rest) == 2 and present:
            self._on_claim(f"{rest[0]}/{rest[1]}", payload.decode(errors="replace"))
        elif kind == "seen" and len(rest) == 2:
            self.learn(f"{rest[0]}/{rest[1]}")
        return True

    def _on_owner(self, aid: str, mid: str, present: bool) -> None:
        if mid == self.member_id:
            return
        holders = self.holders.setdefault(aid, set())
        holders.add(mid) if present else holders.discard(mid)
        self.learn(aid)
        if present and aid in self.held and cluster.owner(aid, self.members) != self.member_id:
            log.warning("%s is held by %s too; handing it over", aid, mid)
            self._release(aid, save=False)   # after a partition: the rightful owner's state stands

    def _on_claim(self, aid: str, claimer: str) -> None:
        if aid not in self.held or claimer == self.member_id:
            return
        if self.draining or cluster.owner(aid, self.members) == claimer:
            self._release(aid)
        else:
            self.asked[aid] = claimer   # our view of the members is behind; re-checked when it moves

    def accept_iv(self, aid: str, key: str, payload: bytes, recv_wall_ns: int) -> bool:
        """True: process this frame now; False: buffered for a hand-over, or not ours."""
        if aid in self.held:
            return True
        claim = self.claims.get(aid)
        if claim is None:
            self.monitor.stats["frames_not_ours"] += 1
            return False
        claim.buffer.append((key, payload, recv_wall_ns))
        if len(claim.buffer) > BUFFER_FRAMES:
            del claim.buffer[0]
            self.monitor.stats["handoff_frames_dropped"] += 1
        return False

    # -- dealing the fleet (worker thread) ---------------------------------------------------------

    def tick(self, now: float) -> None:
        if not self.monitor.connected():
            return
        if (self._rebalance_at is not None and now >= self._rebalance_at) or now - self._last_full > RESYNC_S:
            self._rebalance_at = None
            self._last_full = now
            self.rebalance()
        for aid, claim in list(self.claims.items()):
            if not (self.holders.get(aid, set()) - {self.member_id}):
                self._take(aid)
            elif now - claim.sent >= CLAIM_RESEND_S:
                self._send_claim(aid, claim, now)
                if now - claim.since > self.handoff_s:
                    log.warning("%s: its holder %s has not handed it over for %.0f s",
                                aid, sorted(self.holders[aid]), now - claim.since)

    def rebalance(self) -> None:
        members = self.members - ({self.member_id} if self.draining else set())
        for aid in sorted(self.known):
            mine = cluster.owner(aid, members) == self.member_id
            if mine and aid not in self.held and aid not in self.claims:
                self._claim(aid)
            elif not mine and aid in self.claims:
                self._abort(aid)
            elif not mine and aid in self.held and self.asked.get(aid) in members \
                    and cluster.owner(aid, members) == self.asked[aid]:
                self._release(aid)

    def _claim(self, aid: str) -> None:
        site, actuator = aid.split("/", 1)
        sub = self.monitor.feed.subscribe(keys.iv_key(self.monitor.prefix, site, actuator), remote_only=True)
        claim = self.claims[aid] = Claim(sub, since=time.monotonic())
        if self.holders.get(aid, set()) - {self.member_id}:
            self._send_claim(aid, claim, time.monotonic())
        else:
            self._take(aid)

    def _send_claim(self, aid: str, claim: Claim, now: float) -> None:
        claim.sent = now
        self.monitor.session.put(self.keys.claim(aid), self.member_id.encode())

    def _abort(self, aid: str) -> None:
        claim = self.claims.pop(aid)
        self.monitor.feed.unsubscribe(claim.sub)

    def _take(self, aid: str) -> None:
        """Hold ``aid``: its checkpoint, the alerts it left, then the frames buffered meanwhile."""
        m = self.monitor
        claim = self.claims.pop(aid)
        restored = m.adopt(aid)
        p = m.fleet.actuators.get(aid)
        if p is not None:
            reconcile(p, m.offline, self._open_alerts(aid))
        self.subs[aid] = claim.sub
        self.tokens[aid] = m.session.liveliness().declare_token(self.keys.owner(aid, self.member_id))
        self.held.add(aid)
        m.stats["takeovers" if restored else "taken_fresh"] += 1
        last_t0 = p.stream.last_t0_ns if p is not None else None
        for key, payload, recv in claim.buffer:
            t0 = frame_t0_ns(payload)
            if last_t0 is not None and t0 is not None and t0 <= last_t0:
                m.stats["handoff_frames_overlap"] += 1   # the previous holder processed it
                continue
            m.stats["handoff_frames_replayed"] += 1
            site, actuator = aid.split("/", 1)
            m.on_iv(site, actuator, payload, recv)
        log.info("took %s over (%s, %d frames buffered)", aid, "checkpoint" if restored else "fresh",
                 len(claim.buffer))

    def _release(self, aid: str, save: bool = True) -> None:
        """Hand ``aid`` over: checkpoint first, then unsubscribe and drop the owner token."""
        m = self.monitor
        m._emit()
        pending = m.coalescer.forget(aid)
        if pending is not None:
            m._publish_state(aid, pending)
        if save and aid in m.fleet.actuators:
            m.save_actuator(aid)
        m.feed.unsubscribe(self.subs.pop(aid))
        m.fleet.release(aid)
        m.offline.untrack(aid)
        self.held.discard(aid)
        self.asked.pop(aid, None)
        token = self.tokens.pop(aid, None)
        if token is not None:
            token.undeclare()
        m.stats["released"] += 1

    def _open_alerts(self, aid: str) -> list[dict[str, Any]]:
        site, actuator = aid.split("/", 1)
        get = getattr(self.monitor.alerts, "active_alerts", None)
        if get is None:
            return []
        return [a for a in get() if a["labels"].get("site") == site and a["labels"].get("actuator") == actuator]

    def view(self) -> dict[str, Any]:
        return {"member": self.member_id, "members": sorted(self.members), "held": len(self.held),
                "claims": len(self.claims), "known": len(self.known)}


def reconcile(pipeline, offline, open_alerts: list[dict[str, Any]]) -> int:
    """Put the rule states of alerts still pending or firing in the alert database back into
    ``pipeline``'s rule engine (and the offline watch): the checkpoint may predate them.
    Returns how many were put back."""
    rules = next((s for s in pipeline.stages if s.name == "rules"), None)
    names = {r.name for r in rules.rules} if rules is not None else set()
    aid = pipeline.actuator_id
    n = 0
    for a in open_alerts:
        rule = a["rule"]
        states = offline.states.setdefault(aid, {}) if rule == OFFLINE_RULE else (
            rules.states if rule in names else None)
        if states is None or (states.get(rule) or {}).get("state") == a["status"]:
            continue
        states[rule] = {"state": a["status"], "active_since_ns": a["starts_at_ns"],
                        "fired_at_ns": a["t_ns"] if a["status"] == "firing" else None,
                        "clear_since_ns": None, "value": a.get("value"), "last_t_ns": a["t_ns"]}
        n += 1
    return n
