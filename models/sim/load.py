"""An external load on the simulated actuator: static weights and a spring (thesis ch. 5).

The actuator of :mod:`.physics` moves freely but for impacts. Here it pushes against a load:
``weights`` (a schedule of static forces, as the thesis' 0..90 mN weights on its bender,
sec. 5.1.1, each change ramped over ``ramp_s``) and a spring of ``stiffness_n_per_m`` with
a ``preload_n`` (a preloaded mount, a stiff workpiece). With the stack's own stiffness
``k`` and its free stroke ``s`` (the simulator's displacement):

- the force on the stack is ``F = F_w + F_p + k_L d`` and it shortens it by ``F / k``, so
  ``d = (s - (F_w + F_p) / k) k / (k + k_L)``: against an infinitely stiff load the stack
  stands still and pushes its blocked force ``k s``;
- by the direct effect the force moves a charge ``d_eff F`` through the voltage driver
  (as the simulator's impacts do): the current gains ``d_eff dF/dt``;
- the ``force`` channel carries ``F`` plus the impacts' force (a load cell in the stack).

The displacement sensor's noise is added after the load (the free stroke is simulated
noise-free). The wrapper keeps no state of its own but the noise generator: it is for
tests and calibration recordings, not for checkpointed runs.

>>> from piezowatch.models.sim.physics import ActuatorParams, Drive
>>> p = ActuatorParams.preset("piezo1", noiseless=True)
>>> drive = Drive.constant("dc", 0.0, 0.0, offset_v=200.0)
>>> sim = LoadedSimulator(p, drive, Load(stiffness_n_per_m=p.stiffness_n_per_m))
>>> f = [sim.next_frame() for _ in range(3)][-1]
>>> free = p.stroke_per_charge_m_per_c * p.capacitance_small_f * 200.0     # 200 V held, no amplitude
>>> blocked = p.stiffness_n_per_m * free
>>> round(float(f.channels["displacement"][-1] / free), 3), round(float(f.channels["force"][-1] / blocked), 3)
(0.5, 0.5)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from piezowatch.ingest.frame import Frame
from piezowatch.models.sim.physics import ActuatorParams, Drive, Simulator


@dataclass(frozen=True)
class Load:
    """``weights``: ``(t_s, force_n)`` steps of the static force from ``t_s`` on (0 before the
    first), each ramped over ``ramp_s``; a spring of ``stiffness_n_per_m`` preloaded by ``preload_n``."""

    weights: tuple[tuple[float, float], ...] = ()
    ramp_s: float = 0.05
    stiffness_n_per_m: float = 0.0
    preload_n: float = 0.0

    def __post_init__(self):
        if not (self.ramp_s > 0 and self.stiffness_n_per_m >= 0 and np.isfinite(self.preload_n)):
            raise ValueError("a load needs ramp_s > 0, stiffness_n_per_m >= 0 and a finite preload_n")
        times = [t for t, _ in self.weights]
        if times != sorted(times) or not all(np.isfinite(f) for _, f in self.weights):
            raise ValueError("weights: (t_s, force_n) steps in time order with finite forces")

    def static_n(self, t_s: np.ndarray) -> np.ndarray:
        """The weights' force at times ``t_s`` [N] (without the spring)."""
        out = np.full(np.shape(t_s), float(self.preload_n))
        last = 0.0
        for t0, f in self.weights:
            out += (f - last) * np.clip((np.asarray(t_s) - t0) / self.ramp_s, 0.0, 1.0)
            last = f
        return out


class LoadedSimulator:
    """A :class:`~.physics.Simulator` whose actuator pushes against a :class:`Load`;
    ``**kw`` go to the simulator (``seed``, ``impacts``, ``t0_ns`` ...)."""

    def __init__(self, params: ActuatorParams, drive: Drive, load: Load, **kw):
        self.params, self.drive, self.load, self.kw = params, drive, load, kw
        free = dataclasses.replace(params, noise_m=0.0)
        self.sim = Simulator(free, drive, displacement=True, force_channel=True, **kw)
        self._noise = np.random.default_rng(kw.get("seed", 0) + 7919)
        self._f_last: float | None = None

    @property
    def truth(self) -> dict:
        return self.sim.truth

    def next_frame(self, amplitude_scale: float | None = None) -> Frame:
        p, sim = self.params, self.sim
        t_s = sim.t_s + np.arange(sim.n) / sim.fs
        fr = sim.next_frame(amplitude_scale)
        free = fr.channels["displacement"].astype(float)
        k, k_l = p.stiffness_n_per_m, self.load.stiffness_n_per_m
        f_static = self.load.static_n(t_s)
        d = (free - f_static / k) * k / (k + k_l)
        f_load = f_static + k_l * d
        prev = f_load[0] if self._f_last is None else self._f_last
        i = fr.channels["current"].astype(float) + p.d_eff_c_per_n * np.diff(f_load, prepend=prev) * sim.fs
        self._f_last = float(f_load[-1])
        if p.noise_m:
            d = d + self._noise.standard_normal(d.size) * p.noise_m
        chans = dict(fr.channels)
        chans.update(current=i.astype(np.float32), displacement=d.astype(np.float32),
                     force=(fr.channels["force"].astype(float) + f_load).astype(np.float32))
        return Frame(seq=fr.seq, t0_ns=fr.t0_ns, sample_rate_hz=fr.sample_rate_hz, channels=chans)
