"""Cut an actuator's accepted sample stream into event-time windows.

Windows lie on a fixed grid of event time, ``[k·W, (k+1)·W)`` with
``W = window_s``, so a replay at any speed, cut into frames any way, yields
the same windows (CONTRACT section 1). A discontinuity (gap, driver restart,
sample-rate change, reported by :mod:`piezowatch.ingest.stream`) closes the
open window early: no window ever spans a hole in the data.

Parameters: ``window_s`` (default 0.5 s; the contract wants <= 1 s per
series point, the fault rules want <= 1 s detection delay).

>>> import numpy as np
>>> from piezowatch.ingest.frame import make_frame
>>> st = WindowerState(window_s=0.5)
>>> out = []
>>> for k in range(3):  # three 0.4 s frames at 1 kHz, from t = 0
...     f = make_frame(k, k * 400_000_000, 1000.0, voltage=np.ones(400), current=np.zeros(400))
...     st, done = push(st, f, discontinuity=False)
...     out += done
>>> [(w.t0_ns, w.n, w.complete) for w in out]
[(0, 500, True), (500000000, 500, True)]
>>> st, rest = flush(st)
>>> [(w.t0_ns, w.n, w.complete) for w in rest]
[(1000000000, 200, False)]
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np

from piezowatch.ingest.frame import Frame


@dataclass(frozen=True)
class Window:
    """Samples of one actuator in one grid cell of event time."""

    t0_ns: int                      # event time of the first sample
    sample_rate_hz: float
    channels: dict[str, np.ndarray]  # float64 arrays: voltage [V], current [A], ...
    grid_start_ns: int              # start of the grid cell
    window_s: float
    complete: bool                  # False when cut short by a discontinuity or end of data
    after_discontinuity: bool       # the data before this window is not continuous with it

    @property
    def n(self) -> int:
        return int(self.channels["voltage"].size)

    @property
    def voltage_v(self) -> np.ndarray:
        return self.channels["voltage"]

    @property
    def current_a(self) -> np.ndarray:
        return self.channels["current"]

    @property
    def duration_s(self) -> float:
        return self.n / self.sample_rate_hz

    @property
    def end_ns(self) -> int:
        return self.t0_ns + int(round(self.n * 1e9 / self.sample_rate_hz))

    @property
    def mid_ns(self) -> int:
        return (self.t0_ns + self.end_ns) // 2


@dataclass
class WindowerState:
    window_s: float = 0.5
    t0_ns: int | None = None            # event time of the first pending sample
    sample_rate_hz: float | None = None
    pending: dict[str, np.ndarray] = field(default_factory=dict)
    after_discontinuity: bool = True

    @property
    def window_ns(self) -> int:
        return int(round(self.window_s * 1e9))

    def to_dict(self) -> dict:
        return {"window_s": self.window_s, "t0_ns": self.t0_ns, "sample_rate_hz": self.sample_rate_hz,
                "after_discontinuity": self.after_discontinuity,
                "pending": {k: base64.b64encode(v.astype("<f8").tobytes()).decode() for k, v in self.pending.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "WindowerState":
        pending = {k: np.frombuffer(base64.b64decode(v), "<f8").copy() for k, v in d["pending"].items()}
        return cls(window_s=d["window_s"], t0_ns=d["t0_ns"], sample_rate_hz=d["sample_rate_hz"],
                   pending=pending, after_discontinuity=d["after_discontinuity"])


def _emit(state: WindowerState, complete: bool) -> Window | None:
    if not state.pending or state.pending["voltage"].size == 0:
        return None
    grid = (state.t0_ns // state.window_ns) * state.window_ns
    w = Window(t0_ns=state.t0_ns, sample_rate_hz=state.sample_rate_hz, channels=state.pending,
               grid_start_ns=grid, window_s=state.window_s, complete=complete,
               after_discontinuity=state.after_discontinuity)
    state.pending = {}
    state.t0_ns = None
    state.after_discontinuity = False
    return w


def flush(state: WindowerState) -> tuple[WindowerState, list[Window]]:
    """Close the open window (end of data, or before a discontinuity)."""
    w = _emit(state, complete=False)
    return state, [w] if w is not None else []


def push(state: WindowerState, frame: Frame, discontinuity: bool) -> tuple[WindowerState, list[Window]]:
    """Append an accepted frame; return the windows it completes.

    Channels present in only some frames are dropped from a window that
    mixes them (a window carries the channels all its frames had).
    """
    out: list[Window] = []
    if discontinuity or (state.sample_rate_hz is not None and frame.sample_rate_hz != state.sample_rate_hz):
        state, out = flush(state)
        state.after_discontinuity = True
    fs = frame.sample_rate_hz
    wn = state.window_ns
    t = frame.t0_ns + np.round(np.arange(frame.n) * (1e9 / fs)).astype(np.int64)
    cell = t // wn
    # Split points where the grid cell changes inside the frame.
    cuts = np.flatnonzero(np.diff(cell)) + 1
    starts = np.concatenate(([0], cuts))
    ends = np.concatenate((cuts, [frame.n]))
    data = {k: v.astype(np.float64) for k, v in frame.channels.items()}
    for a, b in zip(starts, ends):
        if state.t0_ns is not None and state.t0_ns // wn != cell[a]:
            w = _emit(state, complete=True)
            if w is not None:
                out.append(w)
        piece = {k: v[a:b] for k, v in data.items()}
        if state.t0_ns is None:
            state.t0_ns = int(t[a])
            state.sample_rate_hz = fs
            state.pending = piece
        else:
            common = state.pending.keys() & piece.keys()
            state.pending = {k: np.concatenate((state.pending[k], piece[k])) for k in common}
    # A window whose last sample is the last of its grid cell is complete now.
    if state.t0_ns is not None:
        next_t = frame.t0_ns + int(round(frame.n * 1e9 / fs))
        if next_t // wn != state.t0_ns // wn and (next_t % wn) < int(1e9 / fs) + 1:
            w = _emit(state, complete=True)
            if w is not None:
                out.append(w)
    return state, out
