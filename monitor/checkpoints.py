"""Per-actuator checkpoints in the state folder, where any monitor process can read them.

``state.dir/actuators/<site>@<actuator>.json`` holds one actuator's whole
state: its pipeline (stream checks, windower, every stage), its descriptor
from meta, the monitor's own per-actuator state (``actuator_offline``), who
wrote it and when. ``state.dir/fleet.json`` holds what is fleet-wide (the
window length). One file per actuator, written atomically, so

- a live monitor writes each actuator's checkpoint on its own, at a quiet
  moment, instead of the whole fleet at once (a fleet of 200 took 0.8 s);
- shards sharing a state folder hand an actuator over through its file: the
  one that takes it over reads what the one that had it wrote last; on
  several hosts each shard sends the checkpoints it writes to the others,
  which keep them in their own folders (monitor/shards.py).

A checkpoint of version 1 (the whole fleet in ``fleet.json``) is still read.

>>> import tempfile
>>> st = CheckpointStore(tempfile.mkdtemp())
>>> data = st.save("plant-1/pump.3", {"pipeline": {"frames": 7}})
>>> st.load("plant-1/pump.3")["pipeline"], st.known()
({'frames': 7}, ['plant-1/pump.3'])
>>> st.path("../x").name       # one path component, whatever the names
'..@x.json'
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("piezowatch.monitor")

INDEX_FILE = "fleet.json"
ACTUATORS_DIR = "actuators"
VERSION = 2


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy scalars and arrays a stage may keep
        return obj.tolist()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` so a crash leaves the old file or the new one, never half of one.
    The temporary file is this process's own: shards sharing the folder never write one another's."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def encode(body: dict[str, Any]) -> bytes:
    """JSON that keeps NaN (``json``'s own NaN literal, which ``json.loads`` reads back):
    a stage's state must come back exactly as it was."""
    return json.dumps(body, default=_json_default, separators=(",", ":")).encode()


class CheckpointStore:
    """The checkpoint files under ``state_dir``; ``unreadable`` counts files moved aside."""

    def __init__(self, state_dir: str | os.PathLike):
        self.root = Path(state_dir)
        self.dir = self.root / ACTUATORS_DIR
        self.unreadable = 0

    def path(self, aid: str) -> Path:
        site, _, actuator = aid.partition("/")
        return self.dir / f"{site}@{actuator}.json"  # '@' is in no name: one component, no '..' walk

    def save(self, aid: str, body: dict[str, Any]) -> bytes:
        """Write one actuator's checkpoint atomically (the old one or the new one survives a
        crash); returns what was written."""
        data = encode({"version": VERSION, "actuator": aid, "saved_wall_ns": time.time_ns(), **body})
        self.save_bytes(aid, data)
        return data

    def save_bytes(self, aid: str, data: bytes) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path(aid), data)

    def load(self, aid: str) -> dict[str, Any] | None:
        """The checkpoint of ``aid``, or None (none, or unreadable: moved aside and counted)."""
        path = self.path(aid)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            body = json.loads(data)
            if not isinstance(body, dict) or body.get("actuator") != aid:
                raise ValueError("not this actuator's checkpoint")
            return body
        except ValueError as err:
            self._aside(path, err)
            return None

    def known(self) -> list[str]:
        """Every actuator with a checkpoint."""
        if not self.dir.is_dir():
            return []
        out = []
        for p in sorted(self.dir.glob("*@*.json")):
            site, _, actuator = p.name[:-len(".json")].partition("@")
            out.append(f"{site}/{actuator}")
        return out

    def save_index(self, body: dict[str, Any]) -> Path:
        path = self.root / INDEX_FILE
        write_atomic(path, encode({"version": VERSION, **body}))
        return path

    def load_index(self) -> dict[str, Any] | None:
        """``fleet.json``: version 2 (fleet-wide settings) or 1 (the whole fleet, to migrate)."""
        path = self.root / INDEX_FILE
        if not path.exists():
            return None
        try:
            body = json.loads(path.read_bytes())
            if not isinstance(body, dict) or body.get("version") not in (1, VERSION):
                raise ValueError(f"version {body.get('version') if isinstance(body, dict) else '?'} unknown")
            return body
        except ValueError as err:
            self._aside(path, err)
            return None

    def _aside(self, path: Path, err: Exception) -> None:
        aside = path.with_name(f"{path.name}.unreadable-{time.time_ns()}")
        try:
            os.replace(path, aside)
        except OSError:
            return  # another process moved it first
        self.unreadable += 1
        log.warning("checkpoint %s unreadable (%s); moved to %s, starting that part fresh", path, err, aside)
