"""Fleets of simulated actuators: to MCAP (offline) or live over zenoh (docs/physics.md; docs/contract.md: Key expressions, Recordings).

:class:`Fleet` builds N actuators with randomised per-actuator parameters
(:meth:`ActuatorParams.randomised`, thesis 6.1 scatter), optionally with faults
scheduled on the first actuators, and writes recordings with a meta message per
actuator and the ground truth next to them. :class:`LiveFleet` publishes the same
frames on zenoh at real-time pace (or ``speed`` times faster) and honours
``amplitude_scale`` commands on ``<prefix>/<site>/<actuator>/cmd`` (newest seq wins,
applied after a configurable command latency in event time).

>>> fl = Fleet(3, seed=4, duration_s=10.0, faults=["breakdown"])
>>> [m.actuator for m in fl.members], [f.kind for f in fl.members[0].sim.faults]
(['act-000', 'act-001', 'act-002'], ['breakdown'])
>>> 3.0 <= fl.members[0].sim.faults[0].onset_s <= 6.0
True
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from piezowatch.ingest.frame import encode
from piezowatch.ingest.keys import iv_key, meta_key, parse_key
from piezowatch.models.sim.physics import FAULT_KINDS, ActuatorParams, Drive, Fault, Restart, Simulator

DEFAULT_T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: fixed, so recordings are reproducible


@dataclass
class Member:
    site: str
    actuator: str
    sim: Simulator

    @property
    def id(self) -> str:
        return f"{self.site}/{self.actuator}"


def fault_for(kind: str, onset_s: float, duration_s: float, drive_hz: float) -> Fault:
    """A fault of ``kind`` tuned to show within a run of ``duration_s``."""
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault {kind!r}; faults: {', '.join(FAULT_KINDS)}")
    if kind == "wear":
        # -5 % reached half-way between onset and end of run
        cycles = max(drive_hz * 0.5 * max(duration_s - onset_s, 1.0), 1.0)
        return Fault("wear", onset_s, wear_cycles=cycles)
    if kind == "insulation_decay":
        return Fault(kind, onset_s, decade_s=max((duration_s - onset_s) / 5.0, 0.5))
    return Fault(kind, onset_s)


class Fleet:
    """N simulated actuators ``<site>/act-NNN`` with randomised parameters.

    Parameters: ``n``, ``seed``, ``preset``, ``faults`` (fault kinds, the k-th one on
    actuator k mod n, onset uniform in ``onset_frac`` of ``duration_s``, or given as
    ``kind@onset_s``), ``duration_s``
    (the intended run length, used to place faults), ``site``, ``t0_ns``, ``drive``
    (default: triangle at rated Vpp and the preset's frequency), ``sample_rate_hz``,
    ``frame_samples``, ``impact_rate_hz``, ``restart_at_s`` (driver restart of the last
    actuator), ``randomise``, ``meta_omit`` (descriptor fields the drivers leave out); other
    keywords set :class:`ActuatorParams` fields, the law forms among them (``loss_law=...``).
    """

    def __init__(self, n: int = 1, seed: int = 0, preset: str = "piezo1", faults: Sequence[str] = (),
                 duration_s: float = 60.0, site: str = "sim", t0_ns: int = DEFAULT_T0_NS,
                 drive: Drive | None = None, sample_rate_hz: float | None = None, frame_samples: int = 1000,
                 impact_rate_hz: float = 0.0, restart_at_s: float | None = None, randomise: bool = True,
                 onset_frac: tuple[float, float] = (0.3, 0.6), meta_omit: Sequence[str] = (),
                 **param_overrides: Any):
        if n < 1:
            raise ValueError("a fleet needs at least one actuator")
        rng = np.random.default_rng(seed)
        self.duration_s = float(duration_s)
        self.t0_ns = int(t0_ns)
        self.members: list[Member] = []
        self.nominal = ActuatorParams.preset(preset, **param_overrides)
        self.meta_omit = tuple(meta_omit)
        self.nominal.meta("", "", omit=self.meta_omit)       # an unknown field is an error now, not at send
        per: list[list[Fault]] = [[] for _ in range(n)]
        for k, spec in enumerate(faults):
            kind, _, at = spec.partition("@")      # "breakdown@30": onset at 30 s
            onset = float(rng.uniform(*onset_frac)) * self.duration_s
            if at:
                onset = float(at)
            base = ActuatorParams.preset(preset)
            per[k % n].append(fault_for(kind, onset, self.duration_s, base.default_drive_hz))
        for k in range(n):
            params = (ActuatorParams.randomised(rng, preset, **param_overrides) if randomise
                      else ActuatorParams.preset(preset, **param_overrides))
            restarts = [Restart(restart_at_s)] if (restart_at_s is not None and k == n - 1) else []
            sim = Simulator(params, drive, per[k], seed=int(rng.integers(2**31)), t0_ns=self.t0_ns,
                            sample_rate_hz=sample_rate_hz, frame_samples=frame_samples,
                            impact_rate_hz=impact_rate_hz, restarts=restarts)
            self.members.append(Member(site, f"act-{k:03d}", sim))

    def frame_s(self) -> float:
        return self.members[0].sim.frame_s

    def meta(self, m: Member) -> dict[str, Any]:
        """What the driver announces: the datasheet (preset) values, as a real driver knows
        them, not the actuator's randomised true ones (those are in the truth file)."""
        nominal = dataclasses.replace(self.nominal, ambient_c=m.sim.params.ambient_c)
        return nominal.meta(m.site, m.actuator, omit=self.meta_omit)

    def truth(self) -> dict[str, Any]:
        """Ground truth of every actuator, JSON-serialisable."""
        for m in self.members:
            m.sim.flush()
        return {"version": 1, "t0_ns": self.t0_ns,
                "actuators": {m.id: {**m.sim.truth_dict(), "meta": self.meta(m),
                                     "true": m.sim.params.meta(m.site, m.actuator)} for m in self.members}}

    def write_to(self, writer, duration_s: float | None = None, prefix: str = "piezo",
                 meta_period_s: float = 10.0, progress: Callable[[float], None] | None = None) -> int:
        """Simulate ``duration_s`` into an open ``ingest.mcap_io.RecordingWriter``: a meta
        message per actuator every ``meta_period_s`` and every IV frame, in event-time
        order. Returns the number of samples per channel written."""
        duration_s = self.duration_s if duration_s is None else duration_s
        frames = int(math.ceil(duration_s / self.frame_s() - 1e-9))
        meta_every = max(1, int(round(meta_period_s / self.frame_s())))
        samples = 0
        for k in range(frames):
            for m in self.members:
                if k % meta_every == 0:
                    t = m.sim.frame_t0_ns(m.sim.state.frame)
                    writer.write_json(meta_key(prefix, m.site, m.actuator), self.meta(m), t, t)
                f = m.sim.next_frame()
                writer.write_iv(iv_key(prefix, m.site, m.actuator), encode(f), f.t0_ns, f.end_ns)
                samples += f.n
            if progress:
                progress((k + 1) / frames)
        return samples

    def write_mcap(self, path: str, duration_s: float | None = None, prefix: str = "piezo",
                   meta_period_s: float = 10.0, progress: Callable[[float], None] | None = None) -> str:
        """Simulate ``duration_s`` into an MCAP file (docs/contract.md: Recordings) and write ``<path>.truth.json``.
        Returns the truth file's path."""
        from piezowatch.ingest.mcap_io import RecordingWriter

        with RecordingWriter(path) as w:
            self.write_to(w, duration_s, prefix, meta_period_s, progress)
        truth_path = path + ".truth.json"
        write_json_atomic(truth_path, self.truth())
        return truth_path


def bench_fleet(writer, actuators: int, seconds: float, fs: float = 20_000.0, frame_n: int = 1000,
                seed: int = 1) -> int:
    """The benchmark's recording (bench/run.py): ``actuators`` piezo1 stacks, one of them
    with a breakdown and one with impacts, into an open writer; returns samples written."""
    fleet = Fleet(actuators, seed=seed, duration_s=seconds, site="bench", sample_rate_hz=fs,
                  frame_samples=frame_n, faults=["breakdown"] if actuators > 1 else [])
    fleet.members[-1].sim.impact_rate_hz = 1.0
    return fleet.write_to(writer, seconds)


def write_json_atomic(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)


class LiveFleet:
    """Publish a :class:`Fleet` live over zenoh; honours ``amplitude_scale`` commands.

    Parameters: ``fleet``; ``connect``/``listen``/``mode`` of the zenoh session (scouting
    off, see ``ingest.zenoh_io``); ``prefix``; ``speed`` (event time runs ``speed`` times
    faster than the wall clock; ``math.inf`` = as fast as possible); ``cmd_latency_s``
    (event-time delay before a received command takes effect, for closed-loop tests);
    ``meta_period_s``; ``session`` (use an open session instead of opening one).

    ``run(duration_s)`` blocks; ``start(duration_s)`` runs it in a thread, ``stop()``
    ends early, ``join()`` waits. ``frames_sent``, ``commands`` (received, applied),
    ``commands_rejected`` (bad JSON, other types, scale outside [0, 2], unknown
    actuator) and ``truth()`` report what happened. The receive callback only enqueues.
    """

    def __init__(self, fleet: Fleet, connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
                 listen: Sequence[str] = (), mode: str = "peer", prefix: str = "piezo",
                 speed: float = 1.0, cmd_latency_s: float = 0.0, meta_period_s: float = 5.0,
                 session=None):
        self.fleet = fleet
        self.connect, self.listen, self.mode = list(connect), list(listen), mode
        self.prefix = prefix
        self.speed = float(speed)
        self.cmd_latency_s = float(cmd_latency_s)
        self.meta_period_s = float(meta_period_s)
        self._session = session
        self._own_session = session is None
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_sent = 0
        self.commands: list[dict[str, Any]] = []
        self.commands_rejected = 0  # malformed, out-of-range or unknown-actuator commands
        self.error: BaseException | None = None
        self._by_id = {m.id: m for m in fleet.members}
        self._pending: dict[str, list[tuple[float, int, float, int]]] = {m.id: [] for m in fleet.members}
        self._last_seq: dict[str, int] = {m.id: -1 for m in fleet.members}
        self._scale: dict[str, float] = {m.id: 1.0 for m in fleet.members}
        self.ready = threading.Event()

    def _on_cmd(self, sample) -> None:
        # receive callback: enqueue only, parsing happens in the simulation loop
        self._inbox.put((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def _drain(self) -> None:
        while True:
            try:
                key, payload = self._inbox.get_nowait()
            except queue.Empty:
                return
            parts = parse_key(self.prefix, key)
            if parts is None or parts[2] != "cmd":
                self.commands_rejected += 1
                continue
            aid = f"{parts[0]}/{parts[1]}"
            m = self._by_id.get(aid)
            try:
                cmd = json.loads(payload)
                # a JSON list or number is not a command (cmd.get would raise AttributeError)
                if not isinstance(cmd, dict) or cmd.get("type") != "amplitude_scale":
                    raise ValueError("not an amplitude_scale command")
                scale, seq = float(cmd["scale"]), int(cmd.get("seq", 0))
                if not (math.isfinite(scale) and 0.0 <= scale <= 2.0):
                    raise ValueError(f"scale {scale!r} outside [0, 2]")
            except (ValueError, TypeError, KeyError, OverflowError):
                self.commands_rejected += 1
                continue
            if m is None:
                self.commands_rejected += 1
                continue
            now_s = m.sim.t_s
            rec = {"actuator": aid, "scale": scale, "seq": seq, "received_ns": m.sim.frame_t0_ns(m.sim.state.frame),
                   "applied_ns": None}
            self.commands.append(rec)
            self._pending[aid].append((now_s + self.cmd_latency_s, seq, scale, len(self.commands) - 1))

    def _apply_due(self, m: Member) -> float:
        aid = m.id
        keep = []
        for due, seq, scale, ix in self._pending[aid]:
            if m.sim.t_s >= due:
                if seq > self._last_seq[aid]:  # the newest seq wins; older ones arriving late are ignored
                    self._last_seq[aid] = seq
                    self._scale[aid] = scale
                    self.commands[ix]["applied_ns"] = m.sim.frame_t0_ns(m.sim.state.frame)
            else:
                keep.append((due, seq, scale, ix))
        self._pending[aid] = keep
        return self._scale[aid]

    def run(self, duration_s: float) -> None:
        from piezowatch.ingest.zenoh_io import data_publisher, open_session

        try:
            session = self._session or open_session(self.mode, self.listen, self.connect)
            self._session = session
            sub = session.declare_subscriber(f"{self.prefix}/*/*/cmd", self._on_cmd)
            pubs = {m.id: data_publisher(session, iv_key(self.prefix, m.site, m.actuator)) for m in self.fleet.members}
            metas = {m.id: data_publisher(session, meta_key(self.prefix, m.site, m.actuator)) for m in self.fleet.members}
            self.ready.set()
            fs = self.fleet.frame_s()
            frames = int(math.ceil(duration_s / fs))
            meta_every = max(1, int(round(self.meta_period_s / fs)))
            wall0 = time.monotonic()
            for k in range(frames):
                if self._stop.is_set():
                    break
                self._drain()
                for m in self.fleet.members:
                    if k % meta_every == 0:
                        metas[m.id].put(json.dumps(self.fleet.meta(m)).encode())
                    f = m.sim.next_frame(self._apply_due(m))
                    pubs[m.id].put(encode(f))
                    self.frames_sent += 1
                if math.isfinite(self.speed):
                    delay = wall0 + (k + 1) * fs / self.speed - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
            sub.undeclare()
            for p in list(pubs.values()) + list(metas.values()):
                p.undeclare()
        except BaseException as err:  # reported to the caller of join()
            self.error = err
            self.ready.set()
            raise
        finally:
            if self._own_session and self._session is not None:
                self._session.close()
                self._session = None

    def start(self, duration_s: float) -> "LiveFleet":
        self._thread = threading.Thread(target=self._run_quiet, args=(duration_s,), daemon=True,
                                        name="piezowatch-sim")
        self._thread.start()
        return self

    def _run_quiet(self, duration_s: float) -> None:
        try:
            self.run(duration_s)
        except BaseException:
            pass

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
        if self.error is not None:
            raise self.error

    def truth(self) -> dict[str, Any]:
        t = self.fleet.truth()
        t["commands"] = list(self.commands)
        return t


def healthy_and_broken_frames(k: int, frames: int, fs_hz: float, frame_n: int, noise_seed: int
                              ) -> tuple[list[bytes], list[bytes]]:
    """Encoded frames of randomised piezo1 unit ``k``: ``frames`` healthy ones and the same
    voltage with a broken wire (ADC noise only, seeded ``noise_seed``), seq and t0 left 0
    for a publisher to patch; the live bench's and live tests' actuators loop over them."""
    from piezowatch.ingest.frame import encode, make_frame
    from piezowatch.models.sim.physics import ActuatorParams, Simulator

    params = ActuatorParams.randomised(np.random.default_rng(k), "piezo1")
    sim = Simulator(params, None, [], seed=k, t0_ns=0, sample_rate_hz=fs_hz, frame_samples=frame_n,
                    displacement=False)
    rng = np.random.default_rng(noise_seed)
    healthy, broken = [], []
    for _ in range(frames):
        f = sim.next_frame()
        v, i = f.channels["voltage"], f.channels["current"]
        healthy.append(encode(make_frame(0, 0, fs_hz, voltage=v, current=i)))
        quiet = rng.normal(0.0, 2e-5, i.size).astype(np.float32)
        broken.append(encode(make_frame(0, 0, fs_hz, voltage=v, current=quiet)))
    return healthy, broken
