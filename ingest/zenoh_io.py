"""Zenoh sessions as the contract wants them (docs/contract.md: key expressions, configuration).

zenoh's defaults listen on every interface and join multicast scouting; a
monitor on a plant network must not, so every session here names its
endpoints and has scouting off. Data is published with BLOCK congestion
control: the default DROP loses frames silently under load.
"""

from __future__ import annotations

import collections
import json
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
MODES = ("router", "peer", "client")


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of zenoh's ``tls/`` links (``[zenoh] tls_cert``, ``tls_key``, ``tls_ca``).

    ``cert``/``key`` serve the session's ``tls/`` listen endpoints and are the client
    certificate it presents when connecting; ``ca`` verifies the other side. With ``ca``
    and ``cert`` both given and ``client_auth`` (default), TLS is mutual: a peer without
    a certificate signed by ``ca`` is refused.

    >>> sorted(TlsFiles("m.pem", "m.key", "ca.pem").settings())
    ['connect_certificate', 'connect_private_key', 'enable_mtls', 'listen_certificate', 'listen_private_key', 'root_ca_certificate']
    """

    cert: str | None = None
    key: str | None = None
    ca: str | None = None
    client_auth: bool = True

    def settings(self) -> dict[str, Any]:
        """The ``transport/link/tls/*`` keys of zenoh 1.x."""
        out: dict[str, Any] = {}
        if self.cert is not None:
            out.update(listen_certificate=self.cert, listen_private_key=self.key,
                       connect_certificate=self.cert, connect_private_key=self.key)
        if self.ca is not None:
            out["root_ca_certificate"] = self.ca
        if self.ca is not None and self.cert is not None:
            out["enable_mtls"] = bool(self.client_auth)
        return out


def session_config(mode: str = "router", listen: Sequence[str] = DEFAULT_LISTEN,
                   connect: Sequence[str] = (), config_file: str | None = None,
                   tls: TlsFiles | None = None, lease_s: float | None = None) -> zenoh.Config:
    """A zenoh config with explicit endpoints and scouting off.

    ``config_file``: a zenoh JSON5 configuration to start from (TLS, access control,
    anything zenoh reads); mode, endpoints, scouting and ``tls`` are set over it.
    ``lease_s``: how long a silent link lives before the peer is declared gone (zenoh's
    default is 10 s; shards use a shorter one so a host that died is noticed quickly).

    >>> c = session_config("peer", listen=[], connect=["tcp/127.0.0.1:7447"], lease_s=3)
    >>> json.loads(c.get_json("scouting/multicast/enabled")), json.loads(c.get_json("mode"))
    (False, 'peer')
    >>> json.loads(c.get_json("transport/link/tx/lease"))
    3000
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {MODES}")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    for key, value in (tls.settings() if tls else {}).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if lease_s is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_s * 1000)))
    return conf


class EndpointInUse(ValueError):
    """A listen endpoint another process holds already; ``endpoint`` names it."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        super().__init__(f"{endpoint} is already in use (another piezowatch or zenoh router on this host?)")


def open_session(mode: str = "router", listen: Sequence[str] = DEFAULT_LISTEN,
                 connect: Sequence[str] = (), config_file: str | None = None,
                 tls: TlsFiles | None = None, lease_s: float | None = None) -> zenoh.Session:
    """Open a session; a bad endpoint raises ``ValueError`` naming it (:class:`EndpointInUse`
    when another process listens there already)."""
    try:
        return zenoh.open(session_config(mode, listen, connect, config_file, tls, lease_s))
    except zenoh.ZError as err:
        text = str(err)
        if "Address already in use" in text:
            held = [ep for ep in listen if ep.split("?")[0].split("#")[0] in text]
            raise EndpointInUse(held[0] if held else ", ".join(listen)) from None
        raise ValueError(f"zenoh could not open a {mode} session (listen={list(listen)}, "
                         f"connect={list(connect)}): {text}") from None


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for data that must not be dropped (IV frames, commands, alerts)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


def urgent_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for alert transitions: never dropped, sent at once (``express``: not
    batched with what else is queued) and ahead of data on a congested link."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE,
                                     priority=zenoh.Priority.DATA_HIGH, express=True)


class Feed:
    """One bounded queue fed by any number of zenoh subscriptions; the callbacks only enqueue.

    Each sample becomes ``(key_expr: str, payload: bytes | None, recv_wall_ns: int)`` in a
    bounded :class:`queue.Queue`. For a liveliness subscription the payload is ``b""`` when
    a token appears and ``None`` when it goes (undeclared, or its session lost). The put
    blocks when the queue is full, which stalls zenoh's receive path and, through BLOCK
    congestion control at the publisher, pushes back on the sender instead of losing
    frames. ``recv_wall_ns`` is only for MCAP ``publish_time``, latency and liveness;
    estimates use the event time inside the frame (docs/contract.md: Event time).

    A processing thread drains the queue with :meth:`get` (or :meth:`drain`); what
    several subscriptions deliver reaches it in one order. A thread that drains the
    queue and also publishes on a key it subscribes to, on the same session, must
    subscribe with ``remote_only=True``. :meth:`close` undeclares every subscription
    first, so no callback is left blocked on a queue nobody reads.

    >>> s = open_session("peer", listen=[], connect=[])
    >>> feed = Feed(s, maxsize=8)
    >>> sub = feed.subscribe("piezo/**")
    >>> tok = s.liveliness().declare_token("piezo/s/a/alive")
    >>> live = feed.subscribe_liveliness("piezo/*/*/alive")
    >>> feed.get(timeout=5.0)[:2]
    ('piezo/s/a/alive', b'')
    >>> s.put("piezo/s/a/meta", b'{"actuator": "a"}')
    >>> feed.get(timeout=5.0)[:2]
    ('piezo/s/a/meta', b'{"actuator": "a"}')
    >>> tok.undeclare(); feed.get(timeout=5.0)[:2]
    ('piezo/s/a/alive', None)
    >>> feed.unsubscribe(sub); feed.close(); s.close()
    """

    def __init__(self, session: zenoh.Session, maxsize: int = 4096):
        self.session = session
        self.queue: queue.Queue[tuple[str, bytes | None, int]] = queue.Queue(maxsize=maxsize)
        self._closed = threading.Event()
        self._subs: set = set()
        self._own: collections.deque = collections.deque()   # what the consumer's own declarations caused
        self.consumer: threading.Thread | None = None         # the thread that drains (set by it)

    def subscribe(self, key_expr: str, remote_only: bool = False, keep=None):
        """Samples on ``key_expr``; returns the handle :meth:`unsubscribe` takes. ``keep(key)``,
        if given, decides before the payload is copied (a shard drops other shards' frames).

        One subscription, one buffer in zenoh-python between zenoh's receive path and this
        callback: when the queue is full that buffer fills and zenoh pushes back on the
        publisher. (A subscription per actuator buffered each: a peer with 100 of them and a
        consumer at 500 frames/s let the publisher send 28,893 frames in 8 s and grew to
        453 MB, against 5,313 frames and 66 MB with one.)"""
        # remote_only: a put from this very session is delivered synchronously in the putting
        # thread; if that thread is the one draining the queue, a full queue would deadlock it.
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        if keep is None:
            cb = self._on_sample
        else:
            def cb(sample: zenoh.Sample) -> None:
                key = str(sample.key_expr)
                if keep(key):
                    self.put((key, sample.payload.to_bytes(), time.time_ns()))
        sub = self.session.declare_subscriber(key_expr, cb, allowed_origin=origin)
        self._subs.add(sub)
        return sub

    def subscribe_liveliness(self, key_expr: str, history: bool = True):
        """Liveliness tokens on ``key_expr`` appearing (``b""``) and going (``None``);
        ``history``: the tokens alive now are reported first."""
        sub = self.session.liveliness().declare_subscriber(key_expr, self._on_token, history=history)
        self._subs.add(sub)
        return sub

    def unsubscribe(self, sub) -> None:
        self._subs.discard(sub)
        try:
            sub.undeclare()
        except zenoh.ZError:
            pass  # session already closed

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Only copy out and enqueue; decoding and the pipeline run elsewhere.
        self.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _on_token(self, sample: zenoh.Sample) -> None:
        gone = sample.kind == zenoh.SampleKind.DELETE
        self.put((str(sample.key_expr), None if gone else b"", time.time_ns()))

    def put(self, item: tuple[str, bytes | None, int]) -> None:
        """Enqueue; blocks while the queue is full (backpressure), gives up once closed. The
        consumer's own declarations (a token, a subscription's history) are delivered in its
        own thread: those never block it (it is the one that would empty the queue)."""
        if self.consumer is not None and threading.current_thread() is self.consumer:
            try:
                self.queue.put_nowait(item)
            except queue.Full:
                self._own.append(item)
            return
        while not self._closed.is_set():
            try:
                self.queue.put(item, timeout=0.2)  # block = backpressure; wake up to notice close()
                return
            except queue.Full:
                continue

    def get(self, timeout: float | None = None) -> tuple[str, bytes | None, int]:
        """Next item; raises :class:`queue.Empty` after ``timeout`` seconds."""
        if self._own:
            return self._own.popleft()
        return self.queue.get(timeout=timeout)

    def get_nowait(self) -> tuple[str, bytes | None, int]:
        return self.get(timeout=None) if self._own else self.queue.get_nowait()

    def empty(self) -> bool:
        return not self._own and self.queue.empty()

    def qsize(self) -> int:
        return self.queue.qsize() + len(self._own)

    def drain(self, max_items: int = 1 << 30) -> list[tuple[str, bytes | None, int]]:
        """Everything queued now (without waiting), at most ``max_items``."""
        out = []
        while len(out) < max_items:
            try:
                out.append(self.get_nowait())
            except queue.Empty:
                break
        return out

    def close(self) -> None:
        self._closed.set()
        for sub in list(self._subs):
            self.unsubscribe(sub)


class Subscriber(Feed):
    """A :class:`Feed` of one subscription, ``<prefix>/**``.

    >>> s = open_session("peer", listen=[], connect=[])
    >>> sub = Subscriber(s, "piezo", maxsize=8)
    >>> s.put("piezo/s/a/meta", b'{"actuator": "a"}')
    >>> key, payload, _ = sub.get(timeout=5.0)
    >>> key, payload
    ('piezo/s/a/meta', b'{"actuator": "a"}')
    >>> sub.close(); s.close()
    """

    def __init__(self, session: zenoh.Session, prefix: str = "piezo", maxsize: int = 4096,
                 remote_only: bool = False):
        super().__init__(session, maxsize)
        self.key_expr = prefix.rstrip("/") + "/**"
        self._sub = self.subscribe(self.key_expr, remote_only)
