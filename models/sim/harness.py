"""One simulated actuator through the real per-actuator pipeline, and its figures against the truth.

:class:`Bench` drives a :class:`~.physics.Simulator` into a
:class:`~piezowatch.monitor.pipeline.ActuatorPipeline` (default stages) with frames
encoded as the monitor receives them, optionally closing the compensation loop in
process (:class:`CommandLink`: the pipeline's commands reach the simulated driver after
a latency in event time, newest ``seq`` wins). It keeps every record, alert and event.

The readings go only through record keys (``temp_c``, ``wear_loss_frac``...) and the
outputs' alerts and events, so the harness outlives any estimator's internals; a key
an estimator does not write reads as None. The pure functions below turn records,
truth windows and alerts into figures (:class:`Figure`); each pairs a record with the
truth window of the same grid cell of event time.

>>> from piezowatch.models.sim.physics import ActuatorParams
>>> b = Bench(ActuatorParams.preset("piezo1"), sample_rate_hz=4000.0)
>>> b.sample(3.0); b.finish()
>>> err = temp_errors(b.records, b.truth())
>>> len(err), bool(np.all(np.abs(err) < 0.2))
(6, True)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from piezowatch.ingest.frame import encode
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.sim.physics import ActuatorParams, Drive, Simulator
from piezowatch.monitor.pipeline import ActuatorPipeline, Output

SITE, ACTUATOR = "sim", "act-000"
T0_NS = 1_767_225_600_000_000_000       # 2026-01-01T00:00:00Z, on every window grid
WINDOW_S = 0.5


@dataclass(frozen=True)
class Figure:
    """One measured figure of a scenario, with its acceptance target ``lo <= value <= hi``
    (``target`` says it in words); no bound: reported only."""

    name: str
    value: float | None
    target: str = ""
    lo: float | None = None
    hi: float | None = None

    @property
    def passed(self) -> bool | None:
        """None when there is no target, False when the value is missing (not measured)."""
        if self.lo is None and self.hi is None:
            return None
        if self.value is None or not math.isfinite(self.value):
            return False
        return (self.lo is None or self.value >= self.lo) and (self.hi is None or self.value <= self.hi)


class CommandLink:
    """The cmd topic between the pipeline and the driver, in event time: a command sent at
    ``t`` takes effect at the first frame starting at or after ``t + latency_s``; the
    newest ``seq`` wins, an older one arriving late is ignored.

    >>> link = CommandLink(1.0)
    >>> link.send([{"type": "amplitude_scale", "scale": 0.9, "seq": 2}], 10.0)
    >>> link.send([{"type": "amplitude_scale", "scale": 0.95, "seq": 1}], 10.2)
    >>> link.due(10.9), link.due(11.0), link.due(11.3), link.applied
    (None, 0.9, None, [(11.0, 2, 0.9)])
    """

    def __init__(self, latency_s: float):
        self.latency_s = float(latency_s)
        self.pending: list[tuple[float, int, float]] = []
        self.last_seq = -1
        self.applied: list[tuple[float, int, float]] = []

    def send(self, commands: Iterable[dict[str, Any]], now_s: float) -> None:
        for c in commands:
            if c.get("type") == "amplitude_scale":
                self.pending.append((now_s + self.latency_s, int(c.get("seq", 0)), float(c["scale"])))

    def due(self, now_s: float) -> float | None:
        """The scale to apply at ``now_s`` (None: no change)."""
        scale = None
        keep = []
        for at, seq, s in sorted(self.pending):
            if at <= now_s + 1e-9:
                if seq > self.last_seq:
                    self.last_seq, scale = seq, s
                    self.applied.append((now_s, seq, s))
            else:
                keep.append((at, seq, s))
        self.pending = keep
        return scale


class Bench:
    """A simulated actuator and the monitor's pipeline for it.

    Parameters: ``params``, ``drive``, ``faults`` and Simulator keywords (``seed``,
    ``displacement``, ``impact_rate_hz``, ``restarts``, ...); ``sample_rate_hz``;
    ``frame_s`` (frame length); ``omit`` (descriptor fields the driver leaves out);
    ``config`` (the fleet configuration: ``models``, ``rules``, ``compensation``);
    ``stages`` (default: the pipeline's default stages); ``cmd_latency_s`` (close the
    compensation loop with this command latency; None: commands are kept, not applied).
    """

    def __init__(self, params: ActuatorParams, drive: Drive | None = None, faults=(), *, seed: int = 0,
                 sample_rate_hz: float | None = None, frame_s: float = 0.1, omit: tuple[str, ...] = (),
                 config: dict[str, Any] | None = None, stages: list[str] | None = None,
                 cmd_latency_s: float | None = None, **sim_kw: Any):
        fs = float(params.default_sample_rate_hz if sample_rate_hz is None else sample_rate_hz)
        self.sim = Simulator(params, drive, faults, seed=seed, t0_ns=T0_NS, sample_rate_hz=fs,
                             frame_samples=max(1, int(round(fs * frame_s))), truth_window_s=WINDOW_S, **sim_kw)
        self.meta = params.meta(SITE, ACTUATOR, omit=omit)
        desc = Descriptor.merge({"site": SITE, "actuator": ACTUATOR}, self.meta)
        cfg = {"models": {}, "rules": {}, "compensation": {}, **(config or {})}
        self.pipe = ActuatorPipeline(SITE, ACTUATOR, desc, WINDOW_S, stages, cfg)
        self.link = CommandLink(cmd_latency_s) if cmd_latency_s is not None else None
        self.records: list[dict[str, Any]] = []
        self.alerts: list[Any] = []
        self.events: list[dict[str, Any]] = []
        self.commands: list[dict[str, Any]] = []
        self.sampled_s = 0.0
        self.cpu_s = 0.0

    def _take(self, outs: list[Output]) -> None:
        for o in outs:
            self.records.append(o.record)
            self.alerts += o.alerts
            self.events += o.events
            self.commands += o.commands
            if self.link is not None and o.commands:
                self.link.send(o.commands, self.sim.t_s)

    def sample(self, seconds: float) -> None:
        """Simulate ``seconds`` frame by frame through the pipeline."""
        t = time.process_time()
        for _ in range(int(round(seconds / self.sim.frame_s))):
            scale = self.link.due(self.sim.t_s) if self.link is not None else None
            self._take(self.pipe.on_bytes(encode(self.sim.next_frame(scale))))
            self.sampled_s += self.sim.frame_s
        self.cpu_s += time.process_time() - t

    def skip(self, seconds: float, step_s: float | None = None, drive_off: bool = False) -> None:
        """Let ``seconds`` of event time pass with no frames (the driver idle or the monitor
        away): the simulator's fast path."""
        t = time.process_time()
        self.sim.fast_forward(seconds, drive_off=drive_off, step_s=step_s)
        self.cpu_s += time.process_time() - t

    def until(self, t_s: float, step_s: float | None = None) -> None:
        """:meth:`skip` to event time ``t_s`` since the start."""
        if t_s > self.sim.t_s:
            self.skip(t_s - self.sim.t_s, step_s)

    def finish(self) -> None:
        """Close the last window and the last truth window."""
        self._take(self.pipe.finish())
        self.sim.flush()

    def truth(self) -> dict[int, dict[str, float]]:
        return truth_by_window(self.sim.truth["windows"])

    def t_ns(self, t_s: float) -> int:
        return T0_NS + int(round(t_s * 1e9))


# --------------------------------------------------------------------------- readings

def truth_by_window(windows: dict[str, list]) -> dict[int, dict[str, float]]:
    """Truth windows (column lists) as grid start -> {key: value}."""
    keys = [k for k in windows if k != "t_ns"]
    return {t: {k: windows[k][j] for k in keys} for j, t in enumerate(windows["t_ns"])}


def grid_ns(record: dict[str, Any]) -> int:
    """The grid cell a record's window lies in (its first sample's cell)."""
    w = int(WINDOW_S * 1e9)
    return int(record["t0_ns"]) // w * w


def value(record: dict[str, Any], key: str) -> float | None:
    """A record's numeric value, None when absent, None or not finite."""
    x = record.get(key)
    if x is None or isinstance(x, (str, bool)):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def pairs(records: list[dict], truth: dict[int, dict], key: str = "temp_c", truth_key: str | None = None,
          where=None) -> np.ndarray:
    """Rows (t_ns, true, estimate) over the complete windows having both (``where``: a
    further record filter)."""
    rows = []
    for r in records:
        est = value(r, key)
        tw = truth.get(grid_ns(r))
        if est is None or tw is None or not r.get("complete", True) or (where is not None and not where(r)):
            continue
        rows.append((float(r["t_ns"]), tw[truth_key or key], est))
    return np.array(rows, dtype=float).reshape(-1, 3)


def temp_errors(records: list[dict], truth: dict[int, dict], where=None) -> np.ndarray:
    """Estimated minus true temperature [degC] per complete window."""
    p = pairs(records, truth, "temp_c", where=where)
    return p[:, 2] - p[:, 1]


def abs_stats(err: np.ndarray) -> tuple[float | None, float | None]:
    """(mean |e|, max |e|), None for no windows."""
    if err.size == 0:
        return None, None
    a = np.abs(err)
    return float(a.mean()), float(a.max())


def firing(alerts: list[Any], rules: Iterable[str] | None = None, after_ns: int | None = None) -> list[Any]:
    """Firing transitions (of ``rules``, at or after ``after_ns``), in event time."""
    names = None if rules is None else set(rules)
    out = [a for a in alerts if a.status == "firing" and (names is None or a.rule in names)
           and (after_ns is None or a.t_ns >= after_ns)]
    return sorted(out, key=lambda a: a.t_ns)


def alert_delay_s(alert: Any, records: list[dict], instant_ns: int) -> float | None:
    """Seconds from ``instant_ns`` to the end of the window whose record fired ``alert``
    (when all of that window's data was there)."""
    if alert is None:
        return None
    end = next((r["end_ns"] for r in records if r["t_ns"] == alert.t_ns), alert.t_ns)
    return (int(end) - int(instant_ns)) / 1e9


def first_record(records: list[dict], pred) -> dict[str, Any] | None:
    return next((r for r in records if pred(r)), None)
