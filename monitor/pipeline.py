"""The per-actuator pipeline, the same object live and offline.

frame bytes -> :func:`~piezowatch.ingest.frame.decode` (rejected whole, counted
by reason) -> :func:`~piezowatch.ingest.stream.check_frame` (duplicates,
gaps, restarts counted; out-of-order frames dropped) -> event-time windows
(:mod:`piezowatch.models.window`) -> stages (features, the physical
state, fault signals, rules; :mod:`piezowatch.monitor.stages`) -> one record per
window, events and alert transitions.

Everything is driven by event time, so the live monitor and forensics give the
same records and alerts for the same frames, and the whole fleet state
round-trips through JSON (:meth:`Fleet.checkpoint`, :meth:`Fleet.restore`).

>>> import numpy as np
>>> from piezowatch.ingest.frame import encode, make_frame
>>> fleet = Fleet(stage_names=[])
>>> fs, n = 10_000.0, 1000
>>> t = np.arange(4 * n) / fs
>>> v = 100 * np.sin(2 * np.pi * 50 * t); i = 1e-6 * np.gradient(v, 1 / fs)
>>> outs = []
>>> for k in range(4):
...     frame = make_frame(k, k * 100_000_000, fs, voltage=v[k*n:(k+1)*n], current=i[k*n:(k+1)*n])
...     outs += fleet.on_iv("s", "a", encode(frame))
>>> outs += fleet.on_iv("s", "a", b"PZIV broken")
>>> outs += fleet.finish()
>>> [o.record["n_samples"] for o in outs], fleet.actuators["s/a"].counters()["bad_by_reason"]
([4000], {'length': 1})
"""

from __future__ import annotations

import importlib
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from piezowatch.ingest import stream
from piezowatch.ingest.frame import Frame, FrameError, decode
from piezowatch.ingest.keys import actuator_id
from piezowatch.models import window as windowing
from piezowatch.models.descriptor import Descriptor
from piezowatch.monitor.stages import ActuatorContext, Products, Stage, check_order
from piezowatch.monitor.stages import record_keys as stage_record_keys
from piezowatch.rules.alert import AlertEvent

try:
    # One BLAS thread. The stages' products are thin (a few columns by 10^4 samples): BLAS
    # threads (OpenBLAS threads even a dot product past ~10^4) gain nothing there, and on a
    # busy host their wake-ups cost 10x the work (measured: the impact stage 1.4 s -> 21 s
    # per 80 actuator-seconds). Actuators run in parallel by processes, not by BLAS.
    from threadpoolctl import threadpool_limits as _threadpool_limits
    _threadpool_limits(1, user_api="blas")
except ImportError:  # pragma: no cover - a dependency; without it only speed suffers
    pass
# scipy ships its own OpenBLAS, loaded later (lazily, by the stages): it reads this when it loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Stage order: each needs products of the ones before it (monitor/stages.py, checked when a
# pipeline is built).
STAGE_REGISTRY: dict[str, str] = {
    "features": "piezowatch.models.features:FeatureStage",
    "state": "piezowatch.models.state:StateStage",
    "insulation": "piezowatch.models.insulation:InsulationStage",
    "stroke": "piezowatch.models.stroke:StrokeStage",
    "displacement": "piezowatch.models.displacement:DisplacementStage",
    "dynamics": "piezowatch.models.resonance:DynamicsStage",
    "faults": "piezowatch.models.faults:FaultsStage",
    "wear": "piezowatch.models.prognostics:WearStage",
    "impacts": "piezowatch.models.impacts:ImpactStage",
    "current_model": "piezowatch.models.current_displacement:CurrentDisplacementStage",
    "compensation": "piezowatch.models.compensation:CompensationStage",
    "rules": "piezowatch.rules.engine:RuleEngineStage",
}
DEFAULT_STAGES: list[str] = list(STAGE_REGISTRY)
HEADER_KEYS = ("t_ns", "t0_ns", "end_ns", "n_samples", "sample_rate_hz", "complete", "after_discontinuity")


def build_stage(name: str, ctx: ActuatorContext) -> Stage:
    module, _, attr = STAGE_REGISTRY[name].partition(":")
    return getattr(importlib.import_module(module), attr)(ctx)


def import_stages(names: list[str] | None = None) -> None:
    """Import the stage modules now (before forking workers, say, so they share them)."""
    for name in DEFAULT_STAGES if names is None else names:
        importlib.import_module(STAGE_REGISTRY[name].partition(":")[0])


def build_stages(names: list[str], ctx: ActuatorContext) -> list[Stage]:
    """The stages ``names`` in order, checked to fit together (:func:`check_order`)."""
    stages = [build_stage(name, ctx) for name in names]
    check_order(stages)
    return stages


def record_keys(stage_names: list[str] | None = None) -> tuple[str, ...]:
    """Every key a record of these stages holds: the same for every actuator."""
    from piezowatch.models.descriptor import Descriptor
    ctx = ActuatorContext("s", "a", Descriptor.merge({}))
    return HEADER_KEYS + stage_record_keys(build_stages(list(DEFAULT_STAGES if stage_names is None else stage_names), ctx))


@dataclass
class Output:
    """What one window produced for one actuator."""

    site: str
    actuator: str
    record: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)
    alerts: list[AlertEvent] = field(default_factory=list)
    commands: list[dict[str, Any]] = field(default_factory=list)

    @property
    def actuator_id(self) -> str:
        return actuator_id(self.site, self.actuator)


class ActuatorPipeline:
    """One actuator: stream checks, windows, stages; state is JSON-serialisable."""

    def __init__(self, site: str, actuator: str, descriptor: Descriptor, window_s: float = 0.5,
                 stage_names: list[str] | None = None, config: dict[str, Any] | None = None,
                 calibration: dict[str, dict[str, Any]] | None = None):
        self.site, self.actuator = site, actuator
        self.ctx = ActuatorContext(site=site, actuator=actuator, descriptor=descriptor, config=config or {},
                                   calibration=calibration or {})
        self.stage_names = list(DEFAULT_STAGES if stage_names is None else stage_names)
        self.stages = build_stages(self.stage_names, self.ctx)
        self.stream = stream.StreamState()
        self.windower = windowing.WindowerState(window_s=window_s)
        self.frames = 0
        self.bad_by_reason: Counter[str] = Counter()
        self.samples = 0
        self.latest: dict[str, Any] | None = None

    @property
    def actuator_id(self) -> str:
        return actuator_id(self.site, self.actuator)

    @property
    def descriptor(self) -> Descriptor:
        return self.ctx.descriptor

    @descriptor.setter
    def descriptor(self, value: Descriptor) -> None:
        self.ctx.descriptor = value

    def counters(self) -> dict[str, Any]:
        return {"frames": self.frames, "bad_frames": sum(self.bad_by_reason.values()),
                "bad_by_reason": dict(self.bad_by_reason), "samples": self.samples,
                "stream": self.stream.to_dict()}

    def reject(self, reason: str) -> None:
        self.bad_by_reason[reason] += 1

    def on_bytes(self, payload: bytes) -> list[Output]:
        try:
            frame = decode(payload)
        except FrameError as err:
            self.reject(err.reason)
            return []
        return self.on_frame(frame)

    def on_frame(self, frame: Frame) -> list[Output]:
        self.stream, verdict = stream.check_frame(self.stream, frame)
        if not verdict.accept:
            return []
        self.frames += 1
        self.samples += frame.n
        self.windower, windows = windowing.push(self.windower, frame, verdict.discontinuity)
        # Nine frames in ten complete no window: no comprehension for them.
        return [self._run_stages(w) for w in windows] if windows else []

    def finish(self) -> list[Output]:
        self.windower, windows = windowing.flush(self.windower)
        return [self._run_stages(w) for w in windows]

    def _run_stages(self, w: windowing.Window) -> Output:
        products = Products({"t_ns": w.mid_ns, "t0_ns": w.t0_ns, "end_ns": w.end_ns,
                             "n_samples": w.n, "sample_rate_hz": w.sample_rate_hz,
                             "complete": w.complete, "after_discontinuity": w.after_discontinuity})
        for stage in self.stages:
            product = stage.process(w, products, self.ctx)
            if product is not None:
                products.add(product)
        record = products.record
        out = Output(self.site, self.actuator, record, self.ctx.events, self.ctx.alerts, self.ctx.commands)
        self.ctx.events, self.ctx.alerts, self.ctx.commands = [], [], []
        self.latest = record
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"site": self.site, "actuator": self.actuator, "descriptor": self.descriptor.to_dict(),
                "stage_names": self.stage_names, "config": self.ctx.config,
                "stream": self.stream.to_dict(), "windower": self.windower.to_dict(),
                "frames": self.frames, "samples": self.samples, "bad_by_reason": dict(self.bad_by_reason),
                "latest": self.latest, "stages": {s.name: s.to_dict() for s in self.stages}}

    @classmethod
    def from_dict(cls, d: dict[str, Any], config: dict[str, Any] | None = None,
                  stage_names: list[str] | None = None,
                  calibration: dict[str, dict[str, Any]] | None = None) -> "ActuatorPipeline":
        """Resume; ``config`` and ``stage_names`` given now win over the saved ones (a stage
        added since starts fresh, a stage removed is dropped). ``calibration`` (the
        ``--params`` of this actuator) is never saved: it is given at each start."""
        p = cls(d["site"], d["actuator"], Descriptor.merge(d["descriptor"]), d["windower"]["window_s"],
                d["stage_names"] if stage_names is None else stage_names,
                d["config"] if config is None else config, calibration)
        p.stream = stream.StreamState.from_dict(d["stream"])
        p.windower = windowing.WindowerState.from_dict(d["windower"])
        p.frames, p.samples, p.latest = d["frames"], d["samples"], d["latest"]
        p.bad_by_reason = Counter(d["bad_by_reason"])
        for s in p.stages:
            if s.name in d["stages"]:
                s.load(d["stages"][s.name])
        return p


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def parse_meta(payload: bytes) -> Any:
    """A meta message's JSON, or None when it is not JSON (RFC 8259: no NaN, no Infinity).

    Python's ``json`` would take ``NaN``; a NaN kept in the descriptor's extra fields
    made ``report.json`` (``allow_nan=False``) fail at the end of a forensics run.

    >>> parse_meta(b'{"actuator": "a"}'), parse_meta(b'{"x": NaN}'), parse_meta(b"\\xff")
    ({'actuator': 'a'}, None, None)
    """
    try:
        return json.loads(payload, parse_constant=_no_constant)
    except (ValueError, UnicodeDecodeError):
        return None


class Fleet:
    """Every actuator seen, created on first frame or meta."""

    def __init__(self, actuator_defaults: dict[str, dict] | None = None, models_config: dict | None = None,
                 rules_config: dict | None = None, window_s: float = 0.5, stage_names: list[str] | None = None,
                 compensation_config: dict | None = None, params: Any = None):
        self.actuator_defaults = actuator_defaults or {}
        self.params = params   # a monitor.params_file.CalibrationSet (--params), or None
        # One dict shared by every actuator's context: stages read their own section.
        self.config = {"models": models_config or {}, "rules": rules_config or {},
                       "compensation": compensation_config or {}}
        self.window_s = window_s
        self.stage_names = stage_names
        self.actuators: dict[str, ActuatorPipeline] = {}
        self.meta: dict[str, dict] = {}
        self.bad_meta = 0

    def pipeline(self, site: str, actuator: str) -> ActuatorPipeline:
        aid = actuator_id(site, actuator)
        p = self.actuators.get(aid)
        if p is None:
            p = ActuatorPipeline(site, actuator, self._descriptor(site, actuator), self.window_s,
                                 self.stage_names, self.config, self.calibration(aid))
            self.actuators[aid] = p
        return p

    def calibration(self, aid: str) -> dict[str, dict[str, Any]]:
        """The actuator's calibrated models' parameters ({} without --params or calibration)."""
        return {} if self.params is None else self.params.for_actuator(aid)

    def _descriptor(self, site: str, actuator: str) -> Descriptor:
        aid = actuator_id(site, actuator)
        return Descriptor.merge({"site": site, "actuator": actuator}, self.actuator_defaults.get(aid),
                                self.meta.get(aid), {"site": site, "actuator": actuator})

    def on_meta(self, site: str, actuator: str, meta: Any) -> bool:
        """Update the descriptor from a meta message; False (and counted) when it is unusable."""
        aid = actuator_id(site, actuator)
        try:
            if not isinstance(meta, dict):
                raise ValueError("meta is not a JSON object")
            Descriptor.merge(meta)  # validate before keeping it
        except ValueError:
            self.bad_meta += 1
            return False
        self.meta[aid] = meta
        self.pipeline(site, actuator).descriptor = self._descriptor(site, actuator)
        return True

    def on_iv(self, site: str, actuator: str, payload: bytes) -> list[Output]:
        return self.pipeline(site, actuator).on_bytes(payload)

    def finish(self) -> list[Output]:
        return [o for p in self.actuators.values() for o in p.finish()]

    def set_meta(self, aid: str, meta: Any) -> bool:
        """Keep ``meta`` as ``aid``'s descriptor source without building its pipeline (a shard
        hears every actuator's meta, and monitors only its own); False when unusable."""
        try:
            if not isinstance(meta, dict):
                raise ValueError("meta is not a JSON object")
            Descriptor.merge(meta)
        except ValueError:
            self.bad_meta += 1
            return False
        self.meta[aid] = meta
        p = self.actuators.get(aid)
        if p is not None:
            p.descriptor = self._descriptor(p.site, p.actuator)
        return True

    def adopt(self, state: dict[str, Any], meta: Any = None) -> ActuatorPipeline:
        """Resume one actuator from its :meth:`ActuatorPipeline.to_dict` (a checkpoint, or
        what another process handed over), with the configuration given now."""
        p = ActuatorPipeline.from_dict(state, config=self.config,
                                       stage_names=DEFAULT_STAGES if self.stage_names is None else self.stage_names)
        if meta is not None and p.actuator_id not in self.meta:
            self.set_meta(p.actuator_id, meta)
        p.descriptor = self._descriptor(p.site, p.actuator)
        self.actuators[p.actuator_id] = p
        return p

    def release(self, aid: str) -> ActuatorPipeline | None:
        """Stop monitoring ``aid`` here (its state goes with the returned pipeline)."""
        return self.actuators.pop(aid, None)

    def checkpoint(self) -> dict[str, Any]:
        return {"version": 1, "window_s": self.window_s, "meta": self.meta, "bad_meta": self.bad_meta,
                "actuators": {aid: p.to_dict() for aid, p in self.actuators.items()}}

    @classmethod
    def restore(cls, d: dict[str, Any], actuator_defaults: dict[str, dict] | None = None,
                models_config: dict | None = None, rules_config: dict | None = None,
                stage_names: list[str] | None = None, compensation_config: dict | None = None,
                params: Any = None) -> "Fleet":
        """Resume from :meth:`checkpoint`; the configuration given now wins over the saved one."""
        fleet = cls(actuator_defaults, models_config, rules_config, d["window_s"], stage_names, compensation_config,
                    params)
        fleet.meta, fleet.bad_meta = {}, d["bad_meta"]
        for aid, meta in d["meta"].items():
            try:
                Descriptor.merge(meta)  # saved by a version that took NaN: dropped, not the whole checkpoint
            except ValueError:
                fleet.bad_meta += 1
                continue
            fleet.meta[aid] = meta
        for aid, pd in d["actuators"].items():
            p = ActuatorPipeline.from_dict(pd, config=fleet.config,
                                           stage_names=DEFAULT_STAGES if stage_names is None else stage_names,
                                           calibration=fleet.calibration(aid))
            p.descriptor = fleet._descriptor(p.site, p.actuator)
            fleet.actuators[aid] = p
        return fleet
