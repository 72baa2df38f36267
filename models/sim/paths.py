"""What a charge-sensing estimator must compensate, and the actuator's mechanical resonance.

Three effects of a real actuator and its current monitor that a charge integrated from
the current sees and the displacement does not (Ivan et al. 2009, Rev. Sci. Instrum. 80,
065102, eq. 7; docs/physics.md [I09]), and one that the quasi-static laws of :mod:`.physics` leave out:

- the current monitor's **bias current** ``i_bias_a``: a constant offset of the measured
  current (an op-amp's input bias, a shunt amplifier's offset); integrated, a ramp;
- the **leakage** through the insulation resistance (already in :mod:`.physics`,
  ``r_leak_25_ohm``): a current ``V/R`` that moves no domain;
- **dielectric absorption**: a charge ``absorption_frac·C_small·V`` that follows the
  voltage through a first-order lag ``absorption_tau_s`` (the paper's ``Q_DA``, eq. 9:
  τ = 57 s, a few per cent of the charge) and moves nothing;
- a **mechanical resonance** ``resonance_hz``, damping ``resonance_zeta``: the
  displacement is the quasi-static stroke through ``H(s) = ω0²/(s² + 2ζω0 s + ω0²)``,
  and the motional part ``coupling_k2`` of the charge (the Butterworth-Van Dyke
  motional branch; the rest is the clamped capacitance) follows it, so the current is
  ``(1 - k²)·C dV/dt + k²·d/dt[H·(C V)]``: a resonance and an anti-resonance in V -> I.

Each is off by default (the simulator's earlier figures are unchanged, bit for bit).
The filters are ``scipy.signal.lfilter`` with their state carried between frames.

>>> from piezowatch.models.sim.physics import ActuatorParams
>>> p = ActuatorParams.preset("bender", absorption_frac=0.02, absorption_tau_s=50.0)
>>> v = np.full(100_001, 100.0)                  # a 100 V step held for 50 s at 2 kHz
>>> i, q_end = absorption_current(p, v, 0.0, 1 / 2000.0)
>>> round(q_end / (0.02 * p.capacitance_small_f * 100.0), 3)   # 1 - 1/e after one tau
0.632
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.signal import cont2discrete, lfilter, lfilter_zi


def absorption_current(p: Any, v_edges: np.ndarray, q_prev: float, dt: float) -> tuple[np.ndarray, float]:
    """The absorption current at the samples between ``v_edges`` (n + 1 edges, the first
    the last frame's end, whose absorbed charge is ``q_prev``), and the charge at the last
    edge. Exact for a voltage held over each sample interval."""
    if not p.absorption_frac:
        return np.zeros(v_edges.size - 1), 0.0
    a = math.exp(-dt / p.absorption_tau_s)
    target = p.absorption_frac * p.capacitance_small_f * np.asarray(v_edges[1:], np.float64)
    q, _ = lfilter([1.0 - a], [1.0, -a], target, zi=[a * q_prev])
    return np.diff(np.concatenate([[q_prev], q])) / dt, float(q[-1])


def absorption_relaxed(p: Any, v: float) -> float:
    """The absorbed charge at a voltage held for many ``absorption_tau_s``."""
    return p.absorption_frac * p.capacitance_small_f * float(v)


def _resonance_filter(p: Any, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """H(s) = w0^2/(s^2 + 2 zeta w0 s + w0^2) discretised with a first-order hold: exact for
    an input linear between samples (a bilinear transform would warp the frequencies far
    from f0: x2.4 at 0.4 fs)."""
    w0 = 2.0 * math.pi * p.resonance_hz
    b, a, _ = cont2discrete(([w0 * w0], [1.0, 2.0 * p.resonance_zeta * w0, w0 * w0]), 1.0 / fs, method="foh")
    return np.ravel(b), np.ravel(a)


def resonance(p: Any, stroke: np.ndarray, charge_edges: np.ndarray, state: list[float], fs: float
              ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(displacement through H, the motional branch's extra current, the new state) of one
    frame's quasi-static ``stroke`` at the samples and charge at the cells' right edges (the
    current of a cell is the charge its edges differ by, as everywhere in :mod:`.physics`).
    ``state``: [] at the start (the filters begin in their steady state), else what it returned."""
    if not p.resonance_hz:
        return stroke, np.zeros(stroke.size), state
    b, a = _resonance_filter(p, fs)
    if not state:
        zi = lfilter_zi(b, a)
        q0 = float(charge_edges[0])
        state = [*(zi * stroke[0]), *(zi * q0), q0, q0]
    zs, zq, (q_prev, y_prev) = np.array(state[0:2]), np.array(state[2:4]), state[4:6]
    disp, zs = lfilter(b, a, stroke, zi=zs)
    y, zq = lfilter(b, a, charge_edges, zi=zq)
    # the motional share of the charge follows H: its current beyond the quasi-static one
    dq = np.diff(np.concatenate([[y_prev], y])) - np.diff(np.concatenate([[q_prev], charge_edges]))
    extra = p.coupling_k2 * dq * fs
    return disp, extra, [*zs, *zq, float(charge_edges[-1]), float(y[-1])]
