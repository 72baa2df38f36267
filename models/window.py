"""Cut an actuator's accepted sample stream into event-time windows.

Windows lie on a fixed grid of event time, ``[k·W, (k+1)·W)`` with
``W = window_s``, so a replay at any speed, cut into frames any way, yields
the same windows (docs/contract.md: Event time). A discontinuity (gap, driver restart,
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
from typing import Any

import numpy as np

from piezowatch.ingest.frame import Frame, SampleBlock


@dataclass(frozen=True)
class Window(SampleBlock):
    """Samples of one actuator in one grid cell of event time."""

    t0_ns: int                      # event time of the first sample
    sample_rate_hz: float
    channels: dict[str, np.ndarray]  # float64 arrays: voltage [V], current [A], ...
    grid_start_ns: int              # start of the grid cell
    window_s: float
    complete: bool                  # False when cut short by a discontinuity or end of data
    after_discontinuity: bool       # the data before this window is not continuous with it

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
    pieces: list[dict[str, np.ndarray]] = field(default_factory=list)  # pending samples, joined on emit
    after_discontinuity: bool = True

    @property
    def window_ns(self) -> int:
        return int(round(self.window_s * 1e9))

    def pending(self, dtype: Any = None) -> dict[str, np.ndarray]:
        """The pending samples joined, channels common to all pieces only, in the first piece's order."""
        pieces = self.pieces
        if not pieces:
            return {}
        if len(pieces) == 1:
            return {k: v.astype(dtype) if dtype is not None else v for k, v in pieces[0].items()}
        common = set(pieces[0]).intersection(*pieces[1:])
        # Joined straight into dtype (float64 for a window): one pass, no float32 intermediate.
        return {k: np.concatenate([p[k] for p in pieces], dtype=dtype) for k in pieces[0] if k in common}

    def to_dict(self) -> dict:
        return {"window_s": self.window_s, "t0_ns": self.t0_ns, "sample_rate_hz": self.sample_rate_hz,
                "after_discontinuity": self.after_discontinuity,
                "pending": {k: base64.b64encode(v.astype("<f4").tobytes()).decode() for k, v in self.pending().items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "WindowerState":
        pending = {k: np.frombuffer(base64.b64decode(v), "<f4").copy() for k, v in d["pending"].items()}
        return cls(window_s=d["window_s"], t0_ns=d["t0_ns"], sample_rate_hz=d["sample_rate_hz"],
                   pieces=[pending] if pending else [], after_discontinuity=d["after_discontinuity"])


def _emit(state: WindowerState, complete: bool) -> Window | None:
    if not state.pieces:
        return None
    channels = state.pending(np.float64)
    grid = (state.t0_ns // state.window_ns) * state.window_ns
    w = Window(t0_ns=state.t0_ns, sample_rate_hz=state.sample_rate_hz, channels=channels,
               grid_start_ns=grid, window_s=state.window_s, complete=complete,
               after_discontinuity=state.after_discontinuity)
    state.pieces = []
    state.t0_ns = None
    state.after_discontinuity = False
    return w


def flush(state: WindowerState) -> tuple[WindowerState, list[Window]]:
    """Close the open window (end of data, or before a discontinuity)."""
    w = _emit(state, complete=False)
    return state, [w] if w is not None else []


def _sample_ns(t0_ns: int, k: int, fs: float) -> int:
    """Event time of sample k; the same rounding as :meth:`Frame.t_ns` (half to even)."""
    return t0_ns + round(k * (1e9 / fs))


#: A frame spanning at most this many cell boundaries is split by a search per boundary;
#: more (a slow rate) goes over the samples instead (see :func:`_bounds_by_samples`).
_FEW_BOUNDARIES = 8


def _bounds_by_samples(t0_ns: int, n: int, fs: float, wn: int) -> list[int]:
    """Index of the first sample of every grid cell that starts inside the frame, with 0 and n.

    Where the cell of the sample times (rounded as Frame.t_ns) changes. Over samples, not
    cells: a slow rate would make a loop over the cells a frame spans run for millions of
    empty ones.
    """
    offs_ns = np.round(np.arange(n) * (1e9 / fs)).astype(np.int64)
    t0_rem = t0_ns % wn
    cells = offs_ns // wn + (t0_rem + offs_ns % wn) // wn  # split so t0 + offset never overflows int64
    return [0, *(np.flatnonzero(np.diff(cells)) + 1).tolist(), n]


def _first_at_or_after(t0_ns: int, step: float, n: int, boundary_ns: int) -> int:
    """Smallest k in [1, n-1] with ``t0_ns + round(k * step) >= boundary_ns``.

    The caller guarantees sample 0 is before the boundary and sample n-1 at or after it.
    The estimate is exact but for float error; the walks fix that with the rounding of
    :func:`_sample_ns`, so the split is where the sample-wise rule puts it.
    """
    d = boundary_ns - t0_ns  # > 0
    k = min(max(int((d - 0.5) / step), 1), n - 1)
    while k > 1 and round((k - 1) * step) >= d:
        k -= 1
    while round(k * step) < d:
        k += 1
    return k


def _bounds(t0_ns: int, n: int, fs: float, wn: int) -> list[int] | tuple[int, int]:
    """Piece bounds of a frame: ``[0, first sample of each cell starting in it..., n]``."""
    step = 1e9 / fs
    last_off = (n - 1) * step
    if not last_off < 2.0**62:  # absurd spans: the sample-wise rule as is
        return _bounds_by_samples(t0_ns, n, fs, wn)
    c0 = t0_ns // wn
    crossed = (t0_ns + round(last_off)) // wn - c0  # cells are monotone in the sample index
    if crossed == 0:
        return (0, n)  # the common case: the whole frame in one cell
    if crossed > _FEW_BOUNDARIES:
        return _bounds_by_samples(t0_ns, n, fs, wn)
    # Boundaries with no sample between them give the same index twice: an empty piece,
    # skipped by push like the sample-wise rule never producing it.
    return [0, *(_first_at_or_after(t0_ns, step, n, (c0 + j) * wn) for j in range(1, crossed + 1)), n]


def push(state: WindowerState, frame: Frame, discontinuity: bool) -> tuple[WindowerState, list[Window]]:
    """Append an accepted frame; return the windows it completes.

    A window carries the channels all its frames had (a channel present in
    only some of them is dropped from that window).
    """
    out: list[Window] = []
    fs = frame.sample_rate_hz
    if discontinuity or (state.sample_rate_hz is not None and fs != state.sample_rate_hz):
        state, out = flush(state)
        state.after_discontinuity = True
    wn = state.window_ns
    n = frame.n
    t0 = frame.t0_ns
    step = 1e9 / fs
    last_off = (n - 1) * step
    # The common case inline (this runs per frame, the first of a window too): the whole
    # frame in one cell, so one piece, and the loop below on it.
    cell = t0 // wn
    if last_off < 2.0**62 and (t0 + round(last_off)) // wn == cell:
        if state.t0_ns is not None and state.t0_ns // wn != cell:
            out.append(_emit(state, complete=True))
        if state.t0_ns is None:
            state.t0_ns, state.sample_rate_hz = t0, fs
        state.pieces.append(dict(frame.channels))
        if (t0 + round(n * step)) // wn != cell:
            out.append(_emit(state, complete=True))
        return state, out
    bounds = _bounds(t0, n, fs, wn)
    if len(bounds) == 2:
        pieces = [(0, bounds[1], dict(frame.channels))]  # whole frame: no slicing
    else:
        pieces = [(a, b, {name: v[a:b] for name, v in frame.channels.items()})
                  for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    for a, _b, piece in pieces:
        t_a = _sample_ns(t0, a, fs)
        if state.t0_ns is not None and state.t0_ns // wn != t_a // wn:
            out.append(_emit(state, complete=True))
        if state.t0_ns is None:
            state.t0_ns, state.sample_rate_hz = t_a, fs
        state.pieces.append(piece)
    # A window whose last sample is the last of its grid cell is complete now.
    next_t = _sample_ns(t0, n, fs)
    if state.t0_ns is not None and next_t // wn != state.t0_ns // wn:
        out.append(_emit(state, complete=True))
    return state, out
