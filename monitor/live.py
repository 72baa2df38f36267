"""What the dashboard watches: each actuator's recent windows, and a feed of new ones.

:class:`LiveFeed` listens to the monitor's outputs (``Monitor.listeners``, called in
the worker thread after each window). It keeps, per actuator, the last
``span_s`` (10 min) of event time of the chart keys (:data:`CHART_KEYS`) in a numpy
ring (one row per window, NaN where a key was absent), plus the latest impacts, and
pushes each window, impact and alert transition to the subscribers of the
server-sent-event stream (``GET /api/v1/stream``) at once, through their asyncio
loops: a chart gains its point when the window is made, with no polling.

A subscriber that does not keep up loses its oldest queued items, never blocks the
worker (``maxsize``). Memory: 1201 windows x 17 keys x 8 bytes = 163 kB an actuator.

>>> feed = LiveFeed(span_s=2.0, window_s=0.5)
>>> for k in range(6):
...     feed.window("s/a", {"t_ns": k * 500_000_000, "temp_c": 25.0 + k, "ipp_a": None}, [])
>>> h = feed.history("s/a", keys=("temp_c", "ipp_a"))
>>> h["t_ns"], h["series"]["temp_c"], h["series"]["ipp_a"]
([500000000, 1000000000, 1500000000, 2000000000, 2500000000], [26.0, 27.0, 28.0, 29.0, 30.0], [None, None, None, None, None])
"""

from __future__ import annotations

import asyncio
import collections
import math
import threading
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

# What the dashboard's charts draw: temperature with its uncertainty and time to the limit,
# Ipp and Vpp, capacitance and loss, insulation, wear with remaining life, the compensation
# scale, and what a tile or a status line shows.
CHART_KEYS = ("temp_c", "temp_rise_c", "temp_rise_sigma_c", "max_temp_c", "time_to_max_temp_s",
              "ipp_a", "vpp_v", "drive_hz", "capacitance_f", "tan_delta", "loss_power_w",
              "insulation_decades", "wear_drift_frac", "wear_remaining_life_s", "amplitude_scale",
              "current_ratio", "impacts")
EVENT_KEYS = ("kind", "t_ns", "peak_a", "charge_c", "force_n")


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _event(e: dict[str, Any]) -> dict[str, Any]:
    """An event's plottable fields as JSON types (stages may hand numpy scalars)."""
    out: dict[str, Any] = {"kind": str(e.get("kind", "event")), "t_ns": int(e.get("t_ns", 0))}
    for k in EVENT_KEYS[2:]:
        v = _num(e.get(k))
        out[k] = v if math.isfinite(v) else None
    return out


def jsonable_values(values: Iterable[float]) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in values]


@dataclass
class _Ring:
    """One actuator's recent windows: event times and a row of chart values each."""

    capacity: int
    t_ns: np.ndarray = field(init=False)
    values: np.ndarray = field(init=False)
    n: int = 0          # rows written ever; row k lives at k % capacity
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))

    def __post_init__(self) -> None:
        self.t_ns = np.zeros(self.capacity, dtype=np.int64)
        self.values = np.full((self.capacity, len(CHART_KEYS)), np.nan)

    def add(self, t_ns: int, row: np.ndarray) -> None:
        k = self.n % self.capacity
        self.t_ns[k], self.values[k] = t_ns, row
        self.n += 1

    def ordered(self) -> tuple[np.ndarray, np.ndarray]:
        if self.n <= self.capacity:
            return self.t_ns[: self.n], self.values[: self.n]
        k = self.n % self.capacity
        return np.roll(self.t_ns, -k), np.roll(self.values, -k, axis=0)


class _Subscriber:
    def __init__(self, loop: asyncio.AbstractEventLoop, actuator: str | None, maxsize: int):
        self.loop, self.actuator = loop, actuator
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
        self.dropped = 0

    def offer(self, item: dict[str, Any] | None) -> None:
        """Runs in the subscriber's loop: make room by dropping the oldest item."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)


class LiveFeed:
    """Recent history and live feed of the monitor's windows, for the dashboard.

    Parameters: ``span_s`` (history kept per actuator, event time), ``window_s`` (the
    pipeline's window, to size the ring), ``maxsize`` (queued items per subscriber)."""

    def __init__(self, span_s: float = 600.0, window_s: float = 0.5, maxsize: int = 2048):
        self.span_s, self.maxsize = float(span_s), maxsize
        self.capacity = int(math.ceil(span_s / window_s)) + 1
        self._rings: dict[str, _Ring] = {}
        self._subs: set[_Subscriber] = set()
        self._lock = threading.Lock()
        self.closed = False

    # -- producer side (the monitor's worker thread) ---------------------------------------
    def __call__(self, out: Any) -> None:
        """A ``Monitor.listeners`` entry: one pipeline output."""
        if out.record is not None or out.events:
            self.window(out.actuator_id, out.record, out.events)
        for ev in out.alerts:
            self.alert({**ev.to_dict(), "fingerprint": ev.fingerprint})

    def window(self, aid: str, record: dict[str, Any] | None, events: list[dict[str, Any]]) -> None:
        with self._lock:
            ring = self._rings.get(aid)
            if ring is None:
                ring = self._rings[aid] = _Ring(self.capacity)
            kept = [_event(e) for e in events]
            ring.events.extend(kept)
        if record is not None and record.get("t_ns") is not None:
            row = np.array([_num(record.get(k)) for k in CHART_KEYS])
            with self._lock:
                ring.add(int(record["t_ns"]), row)
            self._publish({"type": "window", "actuator": aid, "t_ns": int(record["t_ns"]),
                           "values": dict(zip(CHART_KEYS, jsonable_values(row)))})
        for e in kept:
            self._publish({"type": "event", "actuator": aid, **e})

    def alert(self, event: dict[str, Any]) -> None:
        labels = event.get("labels") or {}
        aid = f"{labels.get('site')}/{labels.get('actuator')}"
        self._publish({"type": "alert", "actuator": aid, **event})

    def _publish(self, item: dict[str, Any] | None) -> None:
        with self._lock:
            subs = list(self._subs)
        for s in subs:
            if item is None or s.actuator is None or s.actuator == item["actuator"]:
                try:
                    s.loop.call_soon_threadsafe(s.offer, item)
                except RuntimeError:  # the subscriber's loop is closed: it is gone
                    self.unsubscribe(s)

    # -- consumer side ---------------------------------------------------------------------
    def subscribe(self, actuator: str | None = None) -> _Subscriber:
        """From the API's event loop: a queue of items for ``actuator`` (None: all)."""
        s = _Subscriber(asyncio.get_running_loop(), actuator, self.maxsize)
        with self._lock:
            self._subs.add(s)
        if self.closed:
            s.offer(None)
        return s

    def unsubscribe(self, s: _Subscriber) -> None:
        with self._lock:
            self._subs.discard(s)

    def close(self) -> None:
        """End every stream (the server is stopping)."""
        self.closed = True
        self._publish(None)

    def actuators(self) -> list[str]:
        with self._lock:
            return sorted(self._rings)

    def history(self, aid: str, keys: Iterable[str] = CHART_KEYS, span_s: float | None = None) -> dict[str, Any]:
        """The last ``span_s`` (default all kept) of event time before the actuator's newest
        window: ``t_ns``, ``series`` per key (None where unknown), ``events``."""
        keys = [k for k in keys if k in CHART_KEYS]
        with self._lock:
            ring = self._rings.get(aid)
            if ring is None:
                return {"t_ns": [], "series": {k: [] for k in keys}, "events": []}
            t, values = (a.copy() for a in ring.ordered())
            events = list(ring.events)
        if t.size and span_s is not None:
            keep = t >= t[-1] - int(span_s * 1e9)
            t, values = t[keep], values[keep]
        cols = {k: CHART_KEYS.index(k) for k in keys}
        first = int(t[0]) if t.size else None
        return {"t_ns": t.tolist(), "series": {k: jsonable_values(values[:, c]) for k, c in cols.items()},
                "events": [e for e in events if first is not None and e.get("t_ns", 0) >= first]}
