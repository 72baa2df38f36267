"""A monitor process as one shard of a fleet shared through zenoh (``[cluster]``, ``run --workers N``).

The keys and the assignment are in :mod:`~piezowatch.monitor.membership`. Every
shard subscribes once to every actuator's frames (``<prefix>/*/*/iv``: one
subscription, so zenoh's flow control reaches the publishers when a shard falls
behind) and keeps those of the actuators it holds or is taking on; the others'
are dropped in the callback, before their payload is copied. A key it has never
seen tells it of an actuator it did not know.

Handing actuator X over loses nothing and processes nothing twice:

1. The member that should hold X (rendezvous over the live members) keeps X's
   frames from now on, buffered, and claims X on ``.../claim/<X>`` naming the
   first frame it kept (its ``t0_ns``; none if X sent nothing for a second).
2. The holder processes X's frames up to that one, then writes X's checkpoint,
   and drops its owner token: the frames from that one on are the claimer's.
3. The claimer sees the token go, loads the checkpoint and replays the frames it
   buffered that start after the checkpoint's last frame. From then on it holds
   X, with an owner token of its own.

A holder that died (``kill -9``: its tokens go with its session) never answers;
its token going is the same signal, and its last checkpoint stands (the frames
in between are lost and counted as a gap by the stream checks). Alerts it had
raised are in the state folder's alert database; the taker puts the rule states
of the ones still pending or firing back into the pipeline it loaded, so a
condition that cleared meanwhile resolves them (nothing is left firing for
ever), and one that still holds is no new alert (the lifecycle drops it as a
duplicate: same fingerprint, same ``webhook-id``).

While the process is cut off from zenoh (its router gone) nothing is taken over
or handed over: every other member looks gone then.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from piezowatch.ingest import keys
from piezowatch.monitor import membership
from piezowatch.monitor.liveness import OFFLINE_RULE

log = logging.getLogger("piezowatch.monitor")

DEBOUNCE_S = 0.2       # membership changes settle this long before the fleet is re-dealt
CLAIM_RESEND_S = 1.0
QUIET_CLAIM_S = 1.0    # an actuator that sent nothing this long is claimed without a first frame
BUFFER_FRAMES = 200    # frames kept per actuator while its holder hands it over (20 s at 10 frames/s)
RESYNC_S = 5.0
CHECKPOINT_WAIT_S = 1.0   # a holder on another host that handed over: its checkpoint is on its way


@dataclass
class Claim:
    since: float
    sent: float = 0.0
    buffer: list = field(default_factory=list)
    holder: str | None = None        # who held it when the claim began
    gone_at: float | None = None     # when its owner token went
    checkpoint: bool = False         # the holder's hand-over checkpoint arrived from its host

    @property
    def from_t0_ns(self) -> int | None:
        """``t0_ns`` of the first frame kept: the holder's last one comes before it."""
        return frame_t0_ns(self.buffer[0][1]) if self.buffer else None


def frame_t0_ns(payload: bytes) -> int | None:
    """``t0_ns`` of an encoded IV frame without decoding it (None if too short)."""
    return struct.unpack_from("<q", payload, 16)[0] if len(payload) >= 24 else None


class Shard:
    """This process's share of the fleet (see the module docstring).

    Parameters: ``name`` of the cluster, ``member_id`` (stable across restarts, so a
    returning process takes its own share back), ``handoff_s``, ``lease_s``.
    """

    def __init__(self, name: str, member_id: str, handoff_s: float = 5.0, lease_s: float = 3.0):
        self.keys = membership.Keys(name)
        self.member_id = member_id
        self.node = membership.node_of(member_id)
        self.handoff_s = handoff_s
        self.lease_s = lease_s
        self.monitor = None
        self.members: set[str] = set()
        self.alive: set[str] = set()
        self.holders: dict[str, set[str]] = {}
        self.known: set[str] = set()
        self.held: set[str] = set()
        self.claims: dict[str, Claim] = {}
        self.asked: dict[str, tuple[str, int | None]] = {}   # claims of ours not yet agreed
        self.release_at: dict[str, int] = {}     # agreed claims: release at the first frame from this t0
        self.tokens: dict[str, Any] = {}
        self._wanted: frozenset[str] = frozenset()   # iv keys of held and claimed actuators
        self._seen_keys: set[str] = set()            # iv keys the callback has passed on once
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
        feed.subscribe(k.checkpoint(), remote_only=True)
        feed.subscribe(keys.meta_key(monitor.prefix, "*", "*"), remote_only=True)
        feed.subscribe(keys.iv_key(monitor.prefix, "*", "*"), remote_only=True, keep=self._keep)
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

    def _keep(self, key: str) -> bool:
        """In zenoh's receive thread: the frames of actuators held or being taken on, and the
        first frame of an actuator never seen (so the worker learns of it); no others."""
        if key in self._wanted:
            return True
        if key in self._seen_keys:
            return False
        self._seen_keys.add(key)
        return True

    def _want(self) -> None:
        prefix = self.monitor.prefix
        self._wanted = frozenset(keys.iv_key(prefix, *aid.split("/", 1)) for aid in self.held | set(self.claims))

    def learn(self, aid: str) -> None:
        if aid in self.known:
            return
        self.known.add(aid)
        if self.monitor is not None and not self.draining and membership.owner(aid, self.members) == self.member_id \
                and aid not in self.claims and self.monitor.connected():
            self._claim(aid)        # a new actuator of ours: keep its frames from now on
        else:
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
            self._on_claim(f"{rest[0]}/{rest[1]}", payload)
        elif kind == "checkpoint" and len(rest) == 2 and present:
            self._on_checkpoint(f"{rest[0]}/{rest[1]}", payload)
        return True

    def _on_owner(self, aid: str, mid: str, present: bool) -> None:
        if mid == self.member_id:
            return
        holders = self.holders.setdefault(aid, set())
        holders.add(mid) if present else holders.discard(mid)
        claim = self.claims.get(aid)
        if claim is not None and not present and not holders:
            claim.gone_at = time.monotonic()
        self.learn(aid)
        if present and aid in self.held and membership.owner(aid, self.members) != self.member_id:
            log.warning("%s is held by %s too; handing it over", aid, mid)
            self._release(aid, save=False)   # after a partition: the rightful owner's state stands

    def _on_claim(self, aid: str, payload: bytes) -> None:
        try:
            claim = json.loads(payload)
            claimer, from_t0 = str(claim["by"]), claim.get("from_t0_ns")
            from_t0 = None if from_t0 is None else int(from_t0)
        except (ValueError, KeyError, TypeError):
            self.monitor.stats["bad_claims"] += 1
            return
        if aid not in self.held or claimer == self.member_id:
            return
        if self.draining or membership.owner(aid, self.members) == claimer:
            self._agree(aid, from_t0)
        else:
            self.asked[aid] = (claimer, from_t0)   # our view of the members is behind; re-checked when it moves

    def _agree(self, aid: str, from_t0: int | None) -> None:
        p = self.monitor.fleet.actuators.get(aid)
        done_t0 = p.stream.last_t0_ns if p is not None else None
        if from_t0 is None or (done_t0 is not None and done_t0 >= from_t0 - 1):
            self._release(aid)                 # nothing of ours left before the claimer's first frame
        else:
            self.release_at[aid] = from_t0     # process up to it, then release (accept_iv)

    def accept_iv(self, aid: str, key: str, payload: bytes, recv_wall_ns: int) -> bool:
        """True: process this frame now; False: buffered for a hand-over, handed over, or not ours."""
        if aid in self.held:
            until = self.release_at.get(aid)
            if until is not None:
                t0 = frame_t0_ns(payload)
                if t0 is not None and t0 >= until - 1:
                    self._release(aid)         # this frame and the later ones are the claimer's
                    self.monitor.stats["frames_handed_over"] += 1
                    return False
            return True
        claim = self.claims.get(aid)
        if claim is None:
            self.monitor.stats["frames_not_ours"] += 1
            self.learn(aid)
            return False
        claim.buffer.append((key, payload, recv_wall_ns))
        if len(claim.buffer) > BUFFER_FRAMES:
            del claim.buffer[0]
            self.monitor.stats["handoff_frames_dropped"] += 1
        if claim.sent == 0.0 and self.holders.get(aid, set()) - {self.member_id}:
            self._send_claim(aid, claim, time.monotonic())   # the first frame kept: claim from it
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
                if self._ready_to_take(claim, now):
                    self._take(aid)
            elif claim.sent == 0.0:
                if now - claim.since >= QUIET_CLAIM_S:
                    self._send_claim(aid, claim, now)   # no frame to name: a quiet actuator
            elif now - claim.sent >= CLAIM_RESEND_S:
                self._send_claim(aid, claim, now)
                if now - claim.since > self.handoff_s:
                    log.warning("%s: its holder %s has not handed it over for %.0f s",
                                aid, sorted(self.holders[aid]), now - claim.since)

    def rebalance(self) -> None:
        members = self.members - ({self.member_id} if self.draining else set())
        for aid in sorted(self.known):
            mine = membership.owner(aid, members) == self.member_id
            if mine and aid in self.held:
                self.release_at.pop(aid, None)   # a claimer that is gone again: keep it
                self.asked.pop(aid, None)
            elif mine and aid not in self.claims:
                self._claim(aid)
            elif not mine and aid in self.claims:
                self._abort(aid)
            elif not mine and aid in self.held and aid in self.asked:
                claimer, from_t0 = self.asked[aid]
                if claimer in members and membership.owner(aid, members) == claimer:
                    del self.asked[aid]
                    self._agree(aid, from_t0)

    def _claim(self, aid: str) -> None:
        others = sorted(self.holders.get(aid, set()) - {self.member_id})
        self.claims[aid] = Claim(since=time.monotonic(), holder=others[0] if others else None)
        self._want()
        if not others:
            self._take(aid)

    def _send_claim(self, aid: str, claim: Claim, now: float) -> None:
        claim.sent = now
        body = {"by": self.member_id, "from_t0_ns": claim.from_t0_ns}
        self.monitor.session.put(self.keys.claim(aid), json.dumps(body).encode(),
                                 congestion_control=zenoh.CongestionControl.BLOCK)

    def _abort(self, aid: str) -> None:
        self.claims.pop(aid)
        self._want()

    def _take(self, aid: str) -> None:
        """Hold ``aid``: its checkpoint, the alerts it left, then the frames buffered meanwhile."""
        m = self.monitor
        claim = self.claims.pop(aid)
        restored = m.adopt(aid)
        p = m.fleet.actuators.get(aid)
        if p is not None:
            reconcile(p, m.offline, self._open_alerts(aid))
        self.tokens[aid] = m.session.liveliness().declare_token(self.keys.owner(aid, self.member_id))
        self.held.add(aid)
        self._want()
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
            m.save_actuator(aid, handover=True)
        m.fleet.release(aid)
        m.offline.untrack(aid)
        self.held.discard(aid)
        self.asked.pop(aid, None)
        self.release_at.pop(aid, None)
        self._want()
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

    # -- checkpoints across hosts -----------------------------------------------------------------

    def replicate(self, aid: str, data: bytes) -> None:
        """Send a checkpoint just written to the other hosts' shards (this host's share the file;
        with no other host alive nothing is sent)."""
        if all(membership.node_of(m) == self.node for m in self.alive):
            return
        try:
            self.monitor.session.put(self.keys.checkpoint(aid), data,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        except Exception:  # noqa: BLE001 - the local file stands; the next one goes out again
            self.monitor.stats["checkpoint_send_errors"] += 1

    def _on_checkpoint(self, aid: str, data: bytes) -> None:
        """A checkpoint written on another host, kept in this host's folder so a takeover from here
        resumes where that host was: by this host's keeper of ``aid`` (rendezvous over its live
        members: one file write per host) and by a member claiming ``aid``; never over a file that
        has gone further in the actuator's own time (a late message after a takeover)."""
        try:
            body = json.loads(data)
            writer = str(body["owner"])
            if body.get("actuator") != aid:
                raise ValueError("not this actuator's checkpoint")
        except (ValueError, KeyError, TypeError):
            self.monitor.stats["bad_checkpoints"] += 1
            return
        if membership.node_of(writer) == self.node or aid in self.held:
            return   # this host's own (the shared folder has it), or ours: what we hold is newer
        claim = self.claims.get(aid)
        local = {m for m in self.alive if membership.node_of(m) == self.node} | {self.member_id}
        if (claim is not None or membership.owner(aid, local) == self.member_id) and self._not_behind(aid, body):
            self.monitor.store.save_bytes(aid, data)
            self.monitor.stats["checkpoints_replicated"] += 1
        if claim is not None and body.get("handed_over") and writer == claim.holder:
            claim.checkpoint = True

    def _not_behind(self, aid: str, body: dict[str, Any]) -> bool:
        here = self.monitor.store.load(aid)
        t_here, t_new = last_t0_ns(here), last_t0_ns(body)
        return t_here is None or (t_new is not None and t_new >= t_here)

    def _ready_to_take(self, claim: Claim, now: float) -> bool:
        """The holder's token is gone; a holder on another host that handed over (still alive)
        sent its checkpoint just before: wait for it (a moment at most)."""
        h = claim.holder
        if h is None or claim.checkpoint or membership.node_of(h) == self.node:
            return True
        if h not in self.alive:
            return True   # died: its last checkpoint, replicated here, stands
        return claim.gone_at is not None and now - claim.gone_at >= CHECKPOINT_WAIT_S

    def view(self) -> dict[str, Any]:
        return {"member": self.member_id, "members": sorted(self.members), "held": len(self.held),
                "claims": len(self.claims), "known": len(self.known)}


def last_t0_ns(body: dict[str, Any] | None) -> int | None:
    """``t0_ns`` of the last frame a checkpoint had processed (None: none, or no checkpoint).

    >>> last_t0_ns({"pipeline": {"stream": {"last_t0_ns": 5}}}), last_t0_ns(None)
    (5, None)
    """
    try:
        t = body["pipeline"]["stream"]["last_t0_ns"]
        return None if t is None else int(t)
    except (KeyError, TypeError, ValueError):
        return None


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
