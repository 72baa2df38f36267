"""Recordings for the calibration tests: a simulated actuator with what charge self-sensing
must compensate (bias current, leakage, dielectric absorption), written as MCAP."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from piezowatch.ingest.frame import encode
from piezowatch.ingest.keys import iv_key, meta_key
from piezowatch.ingest.mcap_io import RecordingWriter
from piezowatch.models.calibration_data import Segment
from piezowatch.models.sim.physics import ActuatorParams, Drive, Simulator

T0_NS = 1_767_225_600_000_000_000
# a bender with a self-sensing grade current channel: 2 nA rms at 200 Hz (0.14 nA/sqrt(Hz)),
# a 100 uA range; bias, leakage and absorption of the paper's order (2 nA, 21 GOhm, a few %)
BENCH = dict(i_bias_a=2e-9, absorption_frac=0.025, absorption_tau_s=40.0, noise_a=2e-9, i_full_scale_a=1e-4)
CAL_LEVELS = [0, 60, 20, 90, 40, 0, 70, 10, 0]
TEST_LEVELS = [0, 30, 80, -10, 50, 100, 25, 60, 0]


def bender(**over) -> ActuatorParams:
    return dataclasses.replace(ActuatorParams.preset("bender", **BENCH), **over)


def frames(p: ActuatorParams, drive: Drive, seconds: float, fs: float = 200.0, seed: int = 1,
           t0_ns: int = T0_NS, frame_s: float = 0.5):
    sim = Simulator(p, drive, seed=seed, sample_rate_hz=fs, frame_samples=int(fs * frame_s), t0_ns=t0_ns)
    out = [sim.next_frame() for _ in range(int(round(seconds / frame_s)))]
    return sim, out


def segment(p: ActuatorParams, drive: Drive, seconds: float, fs: float = 200.0, seed: int = 1) -> Segment:
    _, fr = frames(p, drive, seconds, fs, seed, frame_s=5.0)    # long frames: 10x fewer of them
    col = lambda k: np.concatenate([f.channels[k] for f in fr]).astype(np.float64)  # noqa: E731
    return Segment("s/a", fs, 0.0, col("voltage"), col("current"), col("displacement"))


def write_mcap(path: Path, actuators: dict[str, list], site: str = "s") -> Path:
    """``{actuator: frames}`` into one MCAP recording (meta first, then the frames)."""
    with RecordingWriter(path) as w:
        for act, fr in actuators.items():
            w.write_json(meta_key("piezo", site, act), {"site": site, "actuator": act}, fr[0].t0_ns, fr[0].t0_ns)
        for k in range(max(len(f) for f in actuators.values())):
            for act, fr in actuators.items():
                if k < len(fr):
                    w.write_iv(iv_key("piezo", site, act), encode(fr[k]), fr[k].t0_ns, fr[k].t0_ns)
    return path
