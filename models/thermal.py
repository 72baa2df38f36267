"""The first-order thermal model of a self-heating actuator: prediction and its sensitivities.

Self-heating (thesis 1.5 and ch. 6; docs/physics.md): the loss power ``P`` heats the
actuator with a first-order response to a steady state in ~10 to 20 minutes::

    τ·dΔT/dt = R_th·P − ΔT          (ΔT: rise above ambient)

Over an interval ``dt`` at constant power the exact step is
``ΔT' = φ·ΔT + (1 − φ)·R_th·P`` with ``φ = exp(−dt/τ)``. The state estimator
(:mod:`piezowatch.models.state`) carries ``ln R_th`` and ``ln τ`` as uncertain states
beside ΔT, so :func:`step` returns the derivatives it needs, and a model error for the
transient's shape: a real actuator has more than one pole (core and case), so between
two known states the path is uncertain: in proportion to the change over a short
interval (``1 − φ``), most halfway through a long one (``4·φ·(1 − φ)``), and not at all
once the interval is long against τ.

>>> s = step(rise_c=0.0, ln_rth=math.log(50.0), ln_tau=math.log(300.0), power_w=0.8, dt_s=300.0)
>>> round(s.rise_c, 2), round(s.d_ln_rth, 2), round(s.d_ln_tau, 2)   # one τ: 63 % of 40 °C
(25.28, 25.28, -14.72)
>>> round(time_to_rise(rise_c=20.0, steady_c=40.0, tau_s=300.0, limit_c=30.0))   # 300·ln(20/10)
208
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Step:
    rise_c: float        # predicted rise after the interval
    phi: float           # d rise' / d rise
    d_ln_rth: float      # d rise' / d ln R_th
    d_ln_tau: float      # d rise' / d ln τ
    shape_sigma_c: float  # the transient's path uncertainty (1 σ, per unit of model error)


def step(rise_c: float, ln_rth: float, ln_tau: float, power_w: float, dt_s: float) -> Step:
    """The rise after ``dt_s`` at constant ``power_w``, with its sensitivities."""
    tau = math.exp(ln_tau)
    phi = math.exp(-max(dt_s, 0.0) / tau)
    target = math.exp(ln_rth) * max(power_w, 0.0)
    rise = phi * rise_c + (1.0 - phi) * target
    return Step(rise, phi, (1.0 - phi) * target, phi * (dt_s / tau) * (rise_c - target),
                min(4.0 * phi, 1.0) * (1.0 - phi) * abs(target - rise_c))


def time_to_rise(rise_c: float, steady_c: float, tau_s: float, limit_c: float) -> float | None:
    """Seconds until a first-order rise heading for ``steady_c`` reaches ``limit_c`` (0 when
    there already), None when the steady state stays below it."""
    if rise_c >= limit_c:
        return 0.0
    if steady_c <= limit_c:
        return None
    return tau_s * math.log((steady_c - rise_c) / (steady_c - limit_c))
