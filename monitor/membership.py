"""Who monitors which actuator: the shards' keys, and rendezvous hashing over the live members.

Monitor processes that share a fleet (``[cluster] name``) find each other
through zenoh itself, no server of their own:

- ``piezowatch/cluster/<name>/member/<id>``: a liveliness token per member that
  takes actuators on. It goes when the process dies (its session closes, or
  its link's lease runs out across hosts) or when it starts draining (SIGTERM).
- ``piezowatch/cluster/<name>/alive/<id>``: a token per process, until it exits
  (a draining member still hands its actuators over).
- ``piezowatch/cluster/<name>/owner/<site>/<actuator>/<id>``: a token per
  actuator a member monitors right now. A member takes an actuator over only
  once the previous holder's token is gone: released (its checkpoint written
  first) or dead (its last checkpoint stands).
- ``piezowatch/cluster/<name>/claim/<site>/<actuator>``: a member that should
  hold an actuator (and keeps its frames already) asks the holder to hand it
  over; ``.../checkpoint/<site>/<actuator>``: each checkpoint a member writes,
  kept by the members of the other hosts (their state folders are their own);
  ``.../api/<id>``: each member's queryable (the fleet-wide HTTP API);
  ``.../known/<id>``: each member's known actuators.

Assignment: rendezvous (highest random weight) hashing of the actuator id over
the live members: every member computes the same owner from the same member
set, and a member joining or leaving moves only its own share (1/N of the
fleet), nothing else.

>>> members = ["host-a.0", "host-a.1", "host-b.0"]
>>> owners = {f"s/a{k}": owner(f"s/a{k}", members) for k in range(300)}
>>> sorted(collections.Counter(owners.values()).items())
[('host-a.0', 95), ('host-a.1', 96), ('host-b.0', 109)]
>>> moved = [a for a, m in owners.items() if owner(a, members[:2]) != m]
>>> {owners[a] for a in moved}          # host-b.0 leaving moves its own share only
{'host-b.0'}
"""

from __future__ import annotations

import collections  # noqa: F401 - the doctest's
import hashlib
import socket
from collections.abc import Iterable

ROOT = "piezowatch/cluster"


def score(member: str, aid: str) -> int:
    """The member's weight for the actuator: a 64-bit hash of both."""
    return int.from_bytes(hashlib.blake2b(f"{member}\n{aid}".encode(), digest_size=8).digest(), "big")


def owner(aid: str, members: Iterable[str]) -> str | None:
    """The live member that should monitor ``aid`` (None without members)."""
    best, best_score = None, -1
    for m in members:
        s = score(m, aid)
        if s > best_score or (s == best_score and m < best):
            best, best_score = m, s
    return best


def node_of(member: str) -> str:
    """The host part of a member id ``<node>.<k>``.

    >>> node_of("mon-a.1"), node_of("x")
    ('mon-a', 'x')
    """
    return member.rsplit(".", 1)[0]


def default_node() -> str:
    """This host's name as a member-id part (characters a key chunk may hold)."""
    name = socket.gethostname().split(".")[0] or "host"
    return "".join(c if c.isalnum() or c in "_-" else "-" for c in name)[:48]


class Keys:
    """The key expressions of one cluster."""

    def __init__(self, name: str):
        self.base = f"{ROOT}/{name}"

    def member(self, mid: str = "*") -> str:
        return f"{self.base}/member/{mid}"

    def alive(self, mid: str = "*") -> str:
        return f"{self.base}/alive/{mid}"

    def owner(self, aid: str = "*/*", mid: str = "*") -> str:
        return f"{self.base}/owner/{aid}/{mid}"

    def claim(self, aid: str = "*/*") -> str:
        return f"{self.base}/claim/{aid}"

    def checkpoint(self, aid: str = "*/*") -> str:
        return f"{self.base}/checkpoint/{aid}"

    def api(self, mid: str = "*") -> str:
        return f"{self.base}/api/{mid}"

    def known(self, mid: str = "*") -> str:
        return f"{self.base}/known/{mid}"

    def parse(self, key: str) -> tuple[str, list[str]] | None:
        """``(kind, rest)`` of one of this cluster's keys, e.g. ``("owner", [site, act, id])``."""
        if not key.startswith(self.base + "/"):
            return None
        kind, *rest = key[len(self.base) + 1:].split("/")
        return kind, rest
