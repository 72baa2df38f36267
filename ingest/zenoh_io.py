"""Zenoh sessions as the contract wants them (CONTRACT sections 3 and 8).

zenoh's defaults listen on every interface and join multicast scouting; a
monitor on a plant network must not, so every session here names its
endpoints and has scouting off. Data is published with BLOCK congestion
control: the default DROP loses frames silently under load.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
MODES = ("router", "peer", "client")


def session_config(mode: str = "router", listen: Sequence[str] = DEFAULT_LISTEN,
                   connect: Sequence[str] = ()) -> zenoh.Config:
    """A zenoh config with explicit endpoints and scouting off.

    >>> c = session_config("peer", listen=[], connect=["tcp/127.0.0.1:7447"])
    >>> json.loads(c.get_json("scouting/multicast/enabled")), json.loads(c.get_json("mode"))
    (False, 'peer')
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {MODES}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def open_session(mode: str = "router", listen: Sequence[str] = DEFAULT_LISTEN,
                 connect: Sequence[str] = ()) -> zenoh.Session:
    """Open a session; a bad endpoint raises ``ValueError`` naming it."""
    try:
        return zenoh.open(session_config(mode, listen, connect))
    except zenoh.ZError as err:
        raise ValueError(f"zenoh could not open a {mode} session (listen={list(listen)}, "
                         f"connect={list(connect)}): {err}") from None


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for data that must not be dropped (IV frames, commands, alerts)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)
