"""Zenoh key expressions of the contract (docs/contract.md: Key expressions).

>>> parse_key("piezo", "piezo/plant-1/pump.3/iv")
('plant-1', 'pump.3', 'iv')
>>> parse_key("piezo", "piezo/plant 1/x/iv") is None
True
>>> iv_key("piezo", "s", "a"), state_key("s", "a"), alerts_key("s")
('piezo/s/a/iv', 'piezowatch/s/a/state', 'piezowatch/s/alerts')
>>> alive_key("piezo", "s", "a"), parse_alive("piezo", "piezo/s/a/alive"), parse_alive("piezo", "piezo/s/a/iv")
('piezo/s/a/alive', ('s', 'a'), None)
"""

from __future__ import annotations

import re

NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")
KINDS = ("iv", "meta", "cmd")
ALIVE = "alive"  # the driver's liveliness token, not a data key


def valid_name(name: str) -> bool:
    return bool(NAME_RE.match(name))


def parse_key(prefix: str, key: str) -> tuple[str, str, str] | None:
    """Split ``<prefix>/<site>/<actuator>/<kind>``; None when it is not one of ours."""
    head = prefix.rstrip("/") + "/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) != 3 or not (valid_name(parts[0]) and valid_name(parts[1])) or parts[2] not in KINDS:
        return None
    return parts[0], parts[1], parts[2]


def actuator_id(site: str, actuator: str) -> str:
    """The ``<site>/<actuator>`` name used in reports, config tables and the API."""
    return f"{site}/{actuator}"


def iv_key(prefix: str, site: str, actuator: str) -> str:
    return f"{prefix}/{site}/{actuator}/iv"


def meta_key(prefix: str, site: str, actuator: str) -> str:
    return f"{prefix}/{site}/{actuator}/meta"


def cmd_key(prefix: str, site: str, actuator: str) -> str:
    return f"{prefix}/{site}/{actuator}/cmd"


def alive_key(prefix: str, site: str, actuator: str) -> str:
    """A driver's liveliness token (optional for a driver): gone when the driver is."""
    return f"{prefix}/{site}/{actuator}/{ALIVE}"


def parse_alive(prefix: str, key: str) -> tuple[str, str] | None:
    """``(site, actuator)`` of a driver's liveliness token key, else None."""
    head = prefix.rstrip("/") + "/"
    if not (key.startswith(head) and key.endswith("/" + ALIVE)):
        return None
    parts = key[len(head):].split("/")
    if len(parts) != 3 or not (valid_name(parts[0]) and valid_name(parts[1])):
        return None
    return parts[0], parts[1]


def state_key(site: str, actuator: str) -> str:
    return f"piezowatch/{site}/{actuator}/state"


def alerts_key(site: str) -> str:
    return f"piezowatch/{site}/alerts"


def topic_of(key: str) -> str:
    """MCAP topic of a key expression (docs/contract.md: Recordings)."""
    return "/" + key


def key_of_topic(topic: str) -> str:
    return topic[1:] if topic.startswith("/") else topic
