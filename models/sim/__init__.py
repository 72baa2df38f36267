"""models.sim: the physical actuator simulator that is the project's test bench (docs/physics.md).

:mod:`.physics` (one actuator: :class:`Simulator`), :mod:`.load` (the actuator against
static weights and a spring, with a force channel), :mod:`.fleet` (fleets, MCAP, live
zenoh), :mod:`.cli` (``piezowatch simulate``). ``bench_fleet`` writes the benchmark's
recording (bench/run.py).
"""


def bench_fleet(writer, actuators: int, seconds: float, fs: float = 20_000.0, frame_n: int = 1000) -> int:
    from piezowatch.models.sim.fleet import bench_fleet as _bench_fleet

    return _bench_fleet(writer, actuators, seconds, fs, frame_n)
