"""Fault shapes of the acceptance scenarios, built from the simulator's faults (:mod:`.physics`).

- :func:`wear_sessions`: drive sessions each followed by an idle gap, the capacitance
  falling a fixed fraction per session from a given session on (so an onset can be
  dated against healthy sessions before it).
- :func:`partial_breakdown`: the insulation decays (leakage up by decades over minutes),
  then falls in one step to a resistive path carrying a given fraction of the
  capacitive current (a partial puncture, not the dead short of ``breakdown``'s default).

>>> plan = wear_sessions(n_sessions=6, on_s=10.0, off_s=50.0, onset_session=2, loss_per_session=0.004)
>>> plan.starts_s[:3], plan.onset_s, [f.kind for f in plan.faults]
([0.0, 60.0, 120.0], 120.0, ['wear'])
>>> plan.loss_after(4), plan.session_of(130.0)
(0.008, 2)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault


@dataclass(frozen=True)
class SessionPlan:
    """A schedule of drive sessions and the wear fault that goes with it."""

    drive: Drive
    faults: tuple[Fault, ...]
    n_sessions: int
    on_s: float
    off_s: float
    onset_session: int           # the first session that wears (0-based)
    loss_per_session: float

    @property
    def period_s(self) -> float:
        return self.on_s + self.off_s

    @property
    def starts_s(self) -> list[float]:
        return [k * self.period_s for k in range(self.n_sessions)]

    @property
    def onset_s(self) -> float:
        return self.onset_session * self.period_s

    def session_of(self, t_s: float) -> int:
        """The session a time falls in (an idle gap belongs to the session before it)."""
        return int(math.floor(t_s / self.period_s + 1e-9))

    def loss_after(self, sessions_done: int) -> float:
        """True C loss after ``sessions_done`` whole sessions."""
        return self.loss_per_session * max(sessions_done - self.onset_session, 0)

    def time_to_loss_s(self, t_s: float, loss_now: float, loss_target: float) -> float:
        """True time from ``t_s`` (at a loss of ``loss_now``) until the loss reaches
        ``loss_target``, the schedule continuing beyond its last session."""
        if loss_now >= loss_target:
            return 0.0
        t = t_s
        remaining = (loss_target - loss_now) / self.loss_per_session * self.on_s   # driven seconds
        while remaining > 1e-12:
            k = self.session_of(t)
            into = t - k * self.period_s
            if into < self.on_s:
                run = min(self.on_s - into, remaining)
                t += run
                remaining -= run
            else:
                t = (k + 1) * self.period_s
        return t - t_s


def wear_sessions(n_sessions: int = 30, on_s: float = 20.0, off_s: float = 600.0, onset_session: int = 4,
                  loss_per_session: float = 0.004, waveform: str = "triangle", vpp_v: float = 200.0,
                  drive_hz: float = 100.0) -> SessionPlan:
    """``n_sessions`` sessions of ``on_s`` each followed by ``off_s`` idle, C falling
    ``loss_per_session`` per session from session ``onset_session`` (0-based) on."""
    drive = Drive.sessions(n_sessions, on_s, off_s, waveform, vpp_v, drive_hz)
    wear = Fault("wear", onset_session * (on_s + off_s), wear_cycles=drive_hz * on_s, wear_frac=loss_per_session)
    return SessionPlan(drive, (wear,), n_sessions, on_s, off_s, onset_session, loss_per_session)


def capacitive_ipp_a(params: ActuatorParams, waveform: str, vpp_v: float, drive_hz: float) -> float:
    """Peak-to-peak capacitive current of a drive: 4 C Vpp f (triangle), 2 pi f C Vpp (sine)."""
    c = params.capacitance_f
    if waveform == "triangle":
        return 4.0 * c * vpp_v * drive_hz
    if waveform == "sine":
        return 2.0 * math.pi * drive_hz * c * vpp_v
    raise ValueError(f"partial breakdown shapes are defined for triangle and sine drives, not {waveform!r}")


def partial_breakdown(params: ActuatorParams, step_s: float, frac: float = 0.5, decay_s: float = 120.0,
                      decades: float = 3.0, g_start_s: float = 1e-9, waveform: str = "triangle",
                      vpp_v: float = 200.0, drive_hz: float = 100.0) -> list[Fault]:
    """Insulation decaying ``decades`` decades over the ``decay_s`` before ``step_s``, then a
    resistive path whose peak-to-peak current is ``frac`` of the capacitive one.

    >>> p = ActuatorParams.preset("piezo1")
    >>> decay, step = partial_breakdown(p, step_s=150.0, frac=0.5)
    >>> decay.onset_s, round(decay.g_max_s / decay.g_start_s), round(step.r_ohm)
    (30.0, 1000, 2012)
    """
    if not 0.0 < frac:
        raise ValueError(f"frac must be > 0, got {frac!r}")
    onset = step_s - decay_s
    g_max = g_start_s * 10.0 ** decades
    decay = Fault("insulation_decay", onset, g_start_s=g_start_s, decade_s=decay_s / decades, g_max_s=g_max)
    r_ohm = vpp_v / (frac * capacitive_ipp_a(params, waveform, vpp_v, drive_hz))
    return [decay, Fault("breakdown", step_s, r_ohm=r_ohm)]
