"""What happens to the simulated actuator: its drive schedule, faults, impacts and restarts.

A :class:`Drive` is a list of :class:`Segment` (waveform, peak-to-peak voltage,
frequency, duration), evaluated per sample by :meth:`Drive.evaluate`; a
:class:`Fault` (thesis ch. 7) has a kind, an onset and the kind's parameters;
an :class:`Impact` is a half-sine force pulse (:func:`force_at`); a
:class:`Restart` takes the driver down for a while. :mod:`.physics` reads them.

The drive's (waveform code, Vpp, offset, frequency) at 3 s; unipolar unless told:

>>> Drive.constant("sine", 150.0, 120.0).params_at(3.0)
(2, 150.0, 75.0, 120.0)
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

WAVEFORMS = {"off": 0, "triangle": 1, "sine": 2, "trapezoid": 3, "dc": 4}
FAULT_KINDS = ("broken_wire", "intermittent_wire", "insulation_decay", "breakdown",
               "depolarisation", "wear")

# --------------------------------------------------------------------------- drive

@dataclass
class Segment:
    """One drive segment. ``waveform`` is off | triangle | sine | trapezoid | dc.

    ``vpp_v``/``drive_hz``/``offset_v`` may ramp linearly to the ``*_end`` values over
    ``duration_s``. ``offset_v=None`` means a unipolar drive 0..Vpp (offset Vpp/2, scaled
    with the amplitude). Waveforms start at their minimum (phase 0 at segment start), so
    a unipolar segment starts at 0 V. ``off`` is a pause: V = 0, the actuator cools.
    """

    waveform: str = "triangle"
    vpp_v: float = 200.0
    drive_hz: float = 100.0
    duration_s: float = math.inf
    offset_v: float | None = None
    vpp_end_v: float | None = None
    drive_hz_end: float | None = None
    offset_end_v: float | None = None
    rise_frac: float = 0.1   # trapezoid: edge time as a fraction of the period

    def __post_init__(self):
        if self.waveform not in WAVEFORMS:
            raise ValueError(f"waveform {self.waveform!r} is not one of {sorted(WAVEFORMS)}")
        if not self.duration_s > 0:
            raise ValueError("segment duration_s must be > 0")


@dataclass
class Drive:
    """A schedule of segments; after the last finite segment the drive is off unless
    ``repeat`` (then the schedule loops).

    >>> d = Drive([Segment("sine", 100, 10, 1.0), Segment("off", duration_s=1.0)], repeat=True)
    >>> v, *_ = d.evaluate(np.array([0.0, 0.025, 0.05, 1.5, 2.05]))
    >>> np.round(v, 6).tolist()
    [0.0, 50.0, 100.0, 0.0, 100.0]
    """

    segments: list[Segment] = field(default_factory=list)
    repeat: bool = False

    @classmethod
    def sessions(cls, n: int, on_s: float, off_s: float, waveform: str = "triangle", vpp_v: float = 200.0,
                 drive_hz: float = 100.0) -> "Drive":
        """``n`` drive sessions of ``on_s`` separated by pauses of ``off_s``."""
        segs: list[Segment] = []
        for _ in range(n):
            segs += [Segment(waveform, vpp_v, drive_hz, on_s), Segment("off", duration_s=off_s)]
        return cls(segs)

    @classmethod
    def steps(cls, levels_v: list[float], hold_s: float, ramp_v_per_s: float = 20.0) -> "Drive":
        """Quasi-static steps from 0 V: a ramp at ``ramp_v_per_s`` to each level, held for
        ``hold_s`` (the self-sensing identification's drive, Ivan et al. 2009 sec. III).

        >>> d = Drive.steps([20.0, -10.0], 5.0)
        >>> v, *_ = d.evaluate(np.array([0.5, 3.0, 7.0, 8.0]))
        >>> np.round(v, 6).tolist()
        [10.0, 20.0, 0.0, -10.0]
        """
        segs: list[Segment] = []
        v = 0.0
        for level in levels_v:
            ramp = max(abs(level - v) / ramp_v_per_s, 1e-3)
            segs += [Segment("dc", 0.0, 0.0, ramp, offset_v=v, offset_end_v=float(level)),
                     Segment("dc", 0.0, 0.0, hold_s, offset_v=float(level))]
            v = float(level)
        return cls(segs)

    @classmethod
    def parse(cls, spec: str) -> "Drive":
        """``"triangle:200:100:10,off:5,sine:150:120:10"`` (waveform:vpp:hz:duration_s,
        ``off:duration_s``; a last segment without duration runs forever; a trailing
        ``,repeat`` loops the schedule).

        >>> d = Drive.parse("triangle:200:100:10,off:5,sine:150:120")
        >>> [(s.waveform, s.vpp_v, s.drive_hz, s.duration_s) for s in d.segments]
        [('triangle', 200.0, 100.0, 10.0), ('off', 0.0, 0.0, 5.0), ('sine', 150.0, 120.0, inf)]
        """
        parts = [p.strip() for p in spec.split(",") if p.strip()]
        repeat = bool(parts) and parts[-1] == "repeat"
        if repeat:
            parts = parts[:-1]
        segs = []
        try:
            for p in parts:
                f = p.split(":")
                if f[0] == "off":
                    segs.append(Segment("off", 0.0, 0.0, float(f[1]) if len(f) > 1 else math.inf))
                else:
                    segs.append(Segment(f[0], float(f[1]), float(f[2]), float(f[3]) if len(f) > 3 else math.inf))
        except (IndexError, ValueError) as err:
            raise ValueError(f"bad drive schedule {spec!r}: {err}") from None
        return cls(segs, repeat)

    @classmethod
    def constant(cls, waveform: str = "triangle", vpp_v: float = 200.0, drive_hz: float = 100.0,
                 offset_v: float | None = None) -> "Drive":
        return cls([Segment(waveform, vpp_v, drive_hz, math.inf, offset_v)])

    def __post_init__(self):
        if not self.segments:
            self.segments = [Segment("off")]
        durs = np.array([s.duration_s for s in self.segments], float)
        if self.repeat and not np.isfinite(durs).all():
            raise ValueError("a repeating drive needs finite segment durations")
        self._ends = np.cumsum(durs)
        self._starts = np.concatenate([[0.0], self._ends[:-1]])
        self._period = float(self._ends[-1]) if self.repeat else math.inf
        seg = self.segments
        self._code = np.array([WAVEFORMS[s.waveform] for s in seg] + [0])
        self._vpp0 = np.array([s.vpp_v for s in seg] + [0.0])
        self._vpp1 = np.array([s.vpp_v if s.vpp_end_v is None else s.vpp_end_v for s in seg] + [0.0])
        self._f0 = np.array([s.drive_hz for s in seg] + [0.0])
        self._f1 = np.array([s.drive_hz if s.drive_hz_end is None else s.drive_hz_end for s in seg] + [0.0])
        self._tied = np.array([s.offset_v is None for s in seg] + [False])
        self._off0 = np.array([0.0 if s.offset_v is None else s.offset_v for s in seg] + [0.0])
        self._off1 = np.array([(0.0 if s.offset_v is None else s.offset_v) if s.offset_end_v is None
                               else s.offset_end_v for s in seg] + [0.0])
        self._rise = np.array([s.rise_frac for s in seg] + [0.1])
        self._dur = np.append(durs, math.inf)
        self._ends_list = [float(e) for e in self._ends]
        self._starts_ext = np.append(self._starts, self._ends[-1])

    def to_dict(self) -> dict[str, Any]:
        return {"segments": [dataclasses.asdict(s) for s in self.segments], "repeat": self.repeat}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Drive":
        return cls([Segment(**s) for s in d["segments"]], d.get("repeat", False))

    def params_at(self, t_s: float, scale: float = 1.0) -> tuple[int, float, float, float]:
        """Scalar ``(code, vpp_v, v_dc, drive_hz)`` at one time (the fast thermal path)."""
        t = t_s % self._period if self.repeat else t_s
        i = bisect.bisect_right(self._ends_list, t)
        code = int(self._code[i])
        if code == 0:
            return 0, 0.0, 0.0, 0.0
        dur = float(self._dur[i])
        frac = (t - float(self._starts_ext[i])) / dur if math.isfinite(dur) else 0.0
        vpp = (float(self._vpp0[i]) + (float(self._vpp1[i]) - float(self._vpp0[i])) * frac) * scale
        off = 0.5 * vpp if self._tied[i] else float(self._off0[i]) + (float(self._off1[i]) - float(self._off0[i])) * frac
        if code == 4:
            return 4, 0.0, off, 0.0
        return code, vpp, off, float(self._f0[i]) + (float(self._f1[i]) - float(self._f0[i])) * frac

    def locate(self, t_s: np.ndarray):
        """Segment index (len(segments) = past the end: off) and local time of each t."""
        t = np.asarray(t_s, float)
        if self.repeat:
            t = np.mod(t, self._period)
        idx = np.searchsorted(self._ends, t, side="right")
        local = t - self._starts_ext[idx]
        return idx, local

    def evaluate(self, t_s: np.ndarray, scale=1.0):
        """Drive voltage at times ``t_s`` (s since start) with amplitude ``scale``.

        Returns ``(v, v_dc, vpp, drive_hz, phase_cycles_local, code)``; v_dc is the
        offset (the part that does not cause dielectric loss).
        """
        idx, tau = self.locate(t_s)
        if idx.size and idx[0] == idx[-1] and (idx == idx[0]).all():
            idx = int(idx[0])   # one segment (the usual case): scalar parameters, cheaper
        code = self._code[idx]
        dur = self._dur[idx]
        fin = np.isfinite(dur)
        frac = np.where(fin, tau / np.where(fin, dur, 1.0), 0.0)
        vpp = (self._vpp0[idx] + (self._vpp1[idx] - self._vpp0[idx]) * frac) * scale
        f0, f1 = self._f0[idx], self._f1[idx]
        f = f0 + (f1 - f0) * frac
        # phase = integral of a linearly ramping frequency, restarted at each segment
        phase = f0 * tau + 0.5 * (f1 - f0) * frac * tau
        p = phase - np.floor(phase)
        if np.ndim(code) == 0:
            if code == 1:
                shape = 0.5 - np.abs(2.0 * p - 1.0)
            elif code == 2:
                shape = -0.5 * np.cos(2.0 * np.pi * p)
            elif code == 3:
                shape = np.clip((0.5 - np.abs(2.0 * p - 1.0)) / (2.0 * self._rise[idx]), -0.5, 0.5)
            else:
                shape = np.zeros_like(p)
        else:
            tri = 0.5 - np.abs(2.0 * p - 1.0)
            shape = np.where(code == 1, tri,
                    np.where(code == 2, -0.5 * np.cos(2.0 * np.pi * p),
                    np.where(code == 3, np.clip(tri / (2.0 * self._rise[idx]), -0.5, 0.5), 0.0)))
        off = np.where(self._tied[idx], 0.5 * vpp, self._off0[idx] + (self._off1[idx] - self._off0[idx]) * frac)
        ac = (code >= 1) & (code <= 3)
        vpp = np.where(ac, vpp, 0.0) * np.ones_like(p)
        f = np.where(ac, f, 0.0) * np.ones_like(p)
        v_dc = np.where(code == 0, 0.0, off) * np.ones_like(p)
        v = v_dc + vpp * shape
        code = np.broadcast_to(code, p.shape)
        return v, v_dc, vpp, f, phase, code


# --------------------------------------------------------------------------- faults, impacts

@dataclass
class Fault:
    """A fault with an onset [s since simulation start].

    kinds and options: ``broken_wire`` (no current from onset, voltage unchanged);
    ``intermittent_wire`` (dropouts of ``min_ms..max_ms`` at ``rate_hz``); ``insulation_decay``
    (extra leakage conductance ``g_start_s * 10**((t-onset)/decade_s)``, capped at ``g_max_s``);
    ``breakdown`` (resistive path ``r_ohm``, default the preset's); ``depolarisation`` (stroke
    per charge falls to ``floor`` with time constant ``tau_s``, C falls by ``c_drop``);
    ``wear`` (C and stroke per volt fall ``wear_frac`` per ``wear_cycles`` drive cycles).
    ``duration_s`` ends a fault (e.g. an intermittent episode); None = permanent.
    """

    kind: str
    onset_s: float
    duration_s: float | None = None
    rate_hz: float = 2.0
    min_ms: float = 10.0
    max_ms: float = 50.0
    g_start_s: float = 1e-8
    decade_s: float = 10.0
    g_max_s: float = 1e-4
    r_ohm: float | None = None
    tau_s: float = 3.0
    floor: float = 0.05
    c_drop: float = 0.03
    wear_cycles: float = 20_000.0
    wear_frac: float = 0.05

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r} is not one of {FAULT_KINDS}")

    def active(self, t_s):
        t = np.asarray(t_s, float)
        end = math.inf if self.duration_s is None else self.onset_s + self.duration_s
        return (t >= self.onset_s) & (t < end)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Impact:
    """A half-sine force pulse at ``t_s`` [s since start], peak ``force_n``, ``duration_s``."""

    t_s: float
    force_n: float
    duration_s: float = 1e-3


@dataclass
class Restart:
    """Driver restart at ``at_s``: output off for ``down_s``, then seq restarts at 0."""

    at_s: float
    down_s: float = 1.0


def force_at(impacts: list[tuple[float, float, float]], t_s: np.ndarray) -> np.ndarray:
    """Sum of half-sine pulses (t_start_s, force_n, duration_s) at times t_s."""
    out = np.zeros_like(t_s)
    for t0, f, d in impacts:
        x = (t_s - t0) / d
        m = (x > 0) & (x < 1)
        if m.any():
            out[m] += f * np.sin(np.pi * x[m])
    return out


# --------------------------------------------------------------------------- one frame's signals