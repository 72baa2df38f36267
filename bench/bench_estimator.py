"""Throughput of the features + state estimator, against the decode floor of the same run.

floor     = decode every frame (``ingest.frame.decode``) of a simulated recording held in memory;
stream    = decode + per-actuator stream checks + 0.5 s windowing (the pipeline with no stage);
estimator = the same plus the ``features`` and ``state`` stages (the physical state).

Prints samples per second of each and the ratios estimator/floor and
estimator/stream. The whole forensics run against its floor is ``bench/run.py``.

    python bench/bench_estimator.py [--seconds 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def recording(seconds: float) -> tuple[list[bytes], dict, int]:
    from piezowatch.ingest.frame import encode
    from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator

    p = ActuatorParams.randomised(np.random.default_rng(1), "piezo1", thermal_tau_s=60.0)
    seg = seconds / 4
    drive = Drive([Segment("triangle", 200, 120, seg), Segment("triangle", 150, 120, seg),
                   Segment("sine", 150, 180, seg), Segment("sine", 190, 150, seg)])
    sim = Simulator(p, drive, seed=1)
    frames = [encode(sim.next_frame()) for _ in range(int(seconds * sim.fs / sim.n))]
    return frames, p.meta("bench", "a0"), int(seconds * sim.fs)


def run(frames: list[bytes], meta: dict, stages: list[str]) -> float:
    from piezowatch.ingest.frame import decode
    from piezowatch.models.descriptor import Descriptor
    from piezowatch.monitor import pipeline as pl

    t = time.perf_counter()
    if stages == ["decode"]:
        for b in frames:
            decode(b)
    else:
        pipe = pl.ActuatorPipeline("bench", "a0", Descriptor.merge(meta), 0.5, stages, {"models": {}})
        for b in frames:
            pipe.on_bytes(b)
        pipe.finish()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    frames, meta, samples = recording(a.seconds)
    best = {}
    for name, stages in (("floor", ["decode"]), ("stream", []), ("estimator", ["features", "state"])):
        best[name] = min(run(frames, meta, stages) for _ in range(a.repeat))
        print(f"{name:10s} {samples / best[name] / 1e6:8.2f} Msamples/s  ({best[name]:.3f} s for {samples} samples)")
    print(f"estimator / floor  = {best['estimator'] / best['floor']:.1f}x")
    print(f"estimator / stream = {best['estimator'] / best['stream']:.1f}x")
    print(f"estimator real-time factor = {a.seconds / best['estimator']:.0f}x (one actuator, one core)")


if __name__ == "__main__":
    main()
