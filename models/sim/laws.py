"""Structurally different forms of the simulated actuator's laws (the thesis, ch. 1, 3 and 6).

The monitor is judged on actuators simulated by independently written physics, so the
simulator (:mod:`.physics`) must not be one model of the world. Each law below has two
forms, selected per actuator by fields of :class:`~.physics.ActuatorParams`; the first
form of each is the simulator's original behaviour (bit for bit):

``cv_law`` (the ferroelectric's large-signal charge, thesis 1.3)
    ``"amplitude"``: ``q = C_small (1 + beta Vpp/V_rated) V``, an effective capacitance
    growing with the drive's peak-to-peak voltage. ``"v_abs_v"``: ``q = C_lin V + c2 V|V|``
    with ``c2 = beta C_small / V_rated``, so ``i = (C_lin + 2 c2 |V|) dV/dt``: the same
    charge swing (chord capacitance) at rated unipolar amplitude, but a current that grows
    within each half-cycle with |V| (asymmetric under a unipolar drive), half the
    amplitude dependence under a bipolar one and an offset dependence.
``loss_law`` (dielectric loss)
    ``"conductance"``: ``G = tan_delta 2 pi f C`` in phase with the AC voltage.
    ``"relaxation"``: a Debye relaxation. A fraction of the polarisation follows the
    instantaneous charge through a first-order lag ``tau_r`` (a series R-C branch):
    ``Q = (1 - t) q(V) + 2 t z`` with ``tau_r dz/dt = q(V) - z``; at ``2 pi f tau_r = 1``
    (``relax_peak_hz``) the storage capacitance is exactly C and the loss tangent
    exactly ``t = tan_delta``; elsewhere tan delta falls and C disperses (+t at DC, -t at
    high frequency). ``tau_r`` is thermally activated (``relax_tau_temp_coeff_per_c``).
    The heat is the branch's own dissipation ``2 t (V - q^-1(z)) dz/dt``.
``thermal_law``
    ``"one_pole"``: ``dT/dt = (R_th P - (T - T_amb)) / tau``. ``"two_pole"``: a core
    (where the loss is and C is read) coupled through ``core_r_frac R_th`` to a case
    that couples to ambient through the rest, heat capacities in the ratio
    ``core_c_frac : 1 - core_c_frac``, scaled so the core reaches 1 - 1/e of its rise
    after ``tau`` (what a lab fitting one exponential reports): the same steady state
    and time scale, a faster initial rise and a slower tail.
``wear_law``
    ``"capacitance"``: wear lowers C alone (stroke per charge unchanged).
    ``"dielectric"``: C falls, tan delta rises ``wear_tan_delta_gain`` per unit of C loss
    and the stroke per charge falls ``wear_spc_gain`` per unit (fatigue lowers polarisation and stroke).

Everything is a pure function on numpy arrays; the relaxation's lag across samples is
``scipy.signal.lfilter`` with its state carried between frames.

>>> from piezowatch.models.sim.physics import ActuatorParams
>>> p = ActuatorParams.preset("piezo1", cv_law="v_abs_v")
>>> c_unipolar = chord_capacitance(p, 200.0, 100.0)          # 0..200 V
>>> c_bipolar = chord_capacitance(p, 200.0, 0.0)             # -100..100 V
>>> c_amplitude_law = p.capacitance_small_f * (1 + p.beta_amp)    # the original law at rated Vpp
>>> round(float(c_unipolar / c_amplitude_law), 6), round(float(c_bipolar / p.capacitance_small_f), 3)
(1.0, 1.125)
>>> round(float(loss_tangent(0.02, 1.0)), 6), round(float(storage_factor(0.02, 1.0)), 6)
(0.02, 1.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

CV_LAWS = ("amplitude", "v_abs_v")
LOSS_LAWS = ("conductance", "relaxation")
THERMAL_LAWS = ("one_pole", "two_pole")
WEAR_LAWS = ("capacitance", "dielectric")
LAW_FIELDS = {"cv_law": CV_LAWS, "loss_law": LOSS_LAWS, "thermal_law": THERMAL_LAWS, "wear_law": WEAR_LAWS}
T_REF_C = 25.0


def check_laws(p: Any) -> None:
    """ValueError naming the field when a law is not one of its forms."""
    for name, forms in LAW_FIELDS.items():
        if getattr(p, name) not in forms:
            raise ValueError(f"{name} must be one of {forms}, got {getattr(p, name)!r}")


def default_laws(p: Any) -> bool:
    """True when every law has its first (original) form."""
    return all(getattr(p, name) == forms[0] for name, forms in LAW_FIELDS.items())


def forms_of(code: str) -> dict[str, str]:
    """The law fields of a variant code, one letter per law in the order cv, loss, thermal,
    wear: ``a`` the original form, ``b`` the other (``"abab"``: relaxation, wear of tan delta).

    >>> forms_of("abab")["loss_law"], code_of(forms_of("abab"))
    ('relaxation', 'abab')
    """
    if len(code) != len(LAW_FIELDS) or set(code) - {"a", "b"}:
        raise ValueError(f"a variant code is {len(LAW_FIELDS)} letters a|b (cv, loss, thermal, wear), got {code!r}")
    return {name: forms[letter == "b"] for (name, forms), letter in zip(LAW_FIELDS.items(), code)}


def code_of(p: Any) -> str:
    """The variant code of an ActuatorParams (or a dict of law fields)."""
    get = p.get if isinstance(p, dict) else lambda k: getattr(p, k)
    return "".join("ab"[forms.index(get(name))] for name, forms in LAW_FIELDS.items())


def original_electrics(p: Any) -> bool:
    """True when the charge and loss laws have their original forms (the thermal and wear
    laws change no figure measured on a new unit at a held temperature)."""
    return p.cv_law == CV_LAWS[0] and p.loss_law == LOSS_LAWS[0]


# --------------------------------------------------------------------------- C(V)

def c2_f_per_v(p: Any) -> float:
    """The V|V| law's coefficient: the same chord capacitance at rated unipolar amplitude."""
    return p.beta_amp * p.capacitance_small_f / p.rated_voltage_v


def amplitude_capacitance(p: Any, vpp_v):
    """The amplitude law's effective C [F] at 25 degC."""
    return p.capacitance_small_f * (1.0 + p.beta_amp * np.asarray(vpp_v) / p.rated_voltage_v)


def charge(p: Any, v, vpp_v):
    """Instantaneous polarisation charge q(V) [C] at 25 degC, before temperature and faults."""
    v = np.asarray(v, float)
    if p.cv_law == "amplitude":
        return amplitude_capacitance(p, vpp_v) * v
    return p.capacitance_small_f * v + c2_f_per_v(p) * v * np.abs(v)


def charge_steps(p: Any, v_edges: np.ndarray, vpp_cells) -> np.ndarray:
    """Charge moved in each sample cell between consecutive edge voltages."""
    if p.cv_law == "amplitude":
        return amplitude_capacitance(p, vpp_cells) * np.diff(v_edges)
    return np.diff(charge(p, v_edges, None))


def voltage_of_charge(p: Any, q, vpp_v):
    """The inverse of :func:`charge` (the voltage at which the instantaneous charge is q)."""
    q = np.asarray(q, float)
    if p.cv_law == "amplitude":
        return q / amplitude_capacitance(p, vpp_v)
    c, c2 = p.capacitance_small_f, c2_f_per_v(p)
    if c2 <= 0.0:
        return q / c
    return np.sign(q) * (np.sqrt(c * c + 4.0 * c2 * np.abs(q)) - c) / (2.0 * c2)


def chord_capacitance(p: Any, vpp_v, vdc_v):
    """Large-signal capacitance [F] at 25 degC: charge swing over voltage swing of a drive."""
    if p.cv_law == "amplitude":
        return amplitude_capacitance(p, vpp_v)
    vpp, vdc = np.asarray(vpp_v, float), np.asarray(vdc_v, float)
    hi, lo = vdc + 0.5 * vpp, vdc - 0.5 * vpp
    wide = vpp > 1e-9
    swing = np.where(wide, (hi * np.abs(hi) - lo * np.abs(lo)) / np.where(wide, vpp, 1.0), 2.0 * np.abs(vdc))
    return p.capacitance_small_f + c2_f_per_v(p) * swing


def incremental_capacitance(p: Any, v, vpp_v):
    """dq/dV [F] at 25 degC."""
    if p.cv_law == "amplitude":
        return amplitude_capacitance(p, vpp_v) * np.ones_like(np.asarray(v, float))
    return p.capacitance_small_f + 2.0 * c2_f_per_v(p) * np.abs(np.asarray(v, float))


# --------------------------------------------------------------------------- dielectric relaxation

def relax_tau_s(p: Any, temp_c: float) -> float:
    """Relaxation time [s]: ``1/(2 pi relax_peak_hz)`` at 25 degC, thermally activated."""
    return math.exp(p.relax_tau_temp_coeff_per_c * (temp_c - T_REF_C)) / (2.0 * math.pi * p.relax_peak_hz)


def relax_weights(tan_delta: float) -> tuple[float, float]:
    """(instantaneous, relaxing) weights of q and z in the total charge: (1 - t, 2 t)."""
    return 1.0 - tan_delta, 2.0 * tan_delta


def storage_factor(tan_delta, x):
    """C'/C of the relaxation law at ``x = 2 pi f tau_r``."""
    return (1.0 - tan_delta) + 2.0 * tan_delta / (1.0 + np.asarray(x, float) ** 2)


def loss_tangent(tan_delta, x):
    """C''/C' of the relaxation law at ``x = 2 pi f tau_r`` (``tan_delta`` at x = 1)."""
    x = np.asarray(x, float)
    return 2.0 * tan_delta * x / (1.0 + x * x) / storage_factor(tan_delta, x)


def relax_filter(q_in: np.ndarray, z_prev: float, q_prev: float, tau_s: float, dt_s: float) -> np.ndarray:
    """The lag ``tau dz/dt = q - z`` over samples ``q_in``, exact for an input linear between
    samples (ramp invariant); ``z_prev``, ``q_prev``: output and input at the sample before.

    >>> z = relax_filter(np.full(2000, 1.0), 0.0, 1.0, 1e-3, 1e-5)   # a held input, tau = 100 samples
    >>> round(float(z[99]), 4), round(float(1 - np.exp(-1)), 4)
    (0.6321, 0.6321)
    """
    a = math.exp(-dt_s / tau_s)
    g = tau_s / dt_s * (1.0 - a)
    b0, b1 = 1.0 - g, g - a
    z, _ = lfilter([b0, b1], [1.0, -a], q_in, zi=[b1 * q_prev + a * z_prev])
    return z


# --------------------------------------------------------------------------- thermal

@dataclass(frozen=True)
class TwoPole:
    """Core and case: ``C_core dTc/dt = P - (Tc - Tk)/R_ck``, ``C_case dTk/dt = (Tc - Tk)/R_ck -
    (Tk - T_amb)/R_ka`` (rises over ambient), integrated exactly for a constant P.

    >>> tp = TwoPole.of(139.3, 900.0, 0.3, 0.25)
    >>> [round(x, 3) for x in tp.step((0.0, 0.0), 0.1, 1e6)]       # steady state: P R_th in the core
    [13.93, 9.751]
    >>> round(tp.rise_time_63_s(), 3), [round(-1 / l) for l in tp.eigen()]   # tau; slow and fast poles
    (900.0, [1081, 82])
    """

    r_ck: float
    r_ka: float
    c_core: float
    c_case: float

    @classmethod
    def of(cls, r_th: float, tau_s: float, core_r_frac: float, core_c_frac: float) -> "TwoPole":
        """R_th split ``core_r_frac`` core-case, the rest case-ambient; heat capacities in the
        ratio ``core_c_frac``, scaled so the 63 % rise time is ``tau_s``."""
        unit = cls(core_r_frac, 1.0 - core_r_frac, core_c_frac, 1.0 - core_c_frac)
        c_total = tau_s / (r_th * unit.rise_time_63_s())
        return cls(core_r_frac * r_th, (1.0 - core_r_frac) * r_th, core_c_frac * c_total, (1.0 - core_c_frac) * c_total)

    def _matrix(self) -> tuple[float, float, float, float]:
        a11 = -1.0 / (self.c_core * self.r_ck)
        a12 = 1.0 / (self.c_core * self.r_ck)
        a21 = 1.0 / (self.c_case * self.r_ck)
        a22 = -(1.0 / self.r_ck + 1.0 / self.r_ka) / self.c_case
        return a11, a12, a21, a22

    def eigen(self) -> tuple[float, float]:
        a11, a12, a21, a22 = self._matrix()
        tr, det = a11 + a22, a11 * a22 - a12 * a21
        disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
        return tr / 2.0 + disc, tr / 2.0 - disc          # slow (closer to 0), fast

    def step(self, rise: tuple[float, float], p_w: float, h_s: float) -> tuple[float, float]:
        """(core, case) rises after ``h_s`` seconds at constant ``p_w`` from ``rise``."""
        a11, a12, a21, a22 = self._matrix()
        ss = (p_w * (self.r_ck + self.r_ka), p_w * self.r_ka)
        d0, d1 = rise[0] - ss[0], rise[1] - ss[1]
        l1, l2 = self.eigen()
        e1, e2 = math.exp(l1 * h_s), math.exp(l2 * h_s)
        # expm(A h) = (e1 (A - l2 I) - e2 (A - l1 I)) / (l1 - l2), real distinct eigenvalues
        k = 1.0 / (l1 - l2)
        m11 = k * (e1 * (a11 - l2) - e2 * (a11 - l1))
        m12 = k * (e1 - e2) * a12
        m21 = k * (e1 - e2) * a21
        m22 = k * (e1 * (a22 - l2) - e2 * (a22 - l1))
        return ss[0] + m11 * d0 + m12 * d1, ss[1] + m21 * d0 + m22 * d1

    def rise_time_63_s(self) -> float:
        """Time for the core to reach 1 - 1/e of its steady rise under a power step: what a
        lab fitting one exponential to a heat-up reports as the time constant."""
        target = 1.0 - math.exp(-1.0)
        lo, hi = 0.0, 10.0 / -self.eigen()[0]
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.step((0.0, 0.0), 1.0, mid)[0] / (self.r_ck + self.r_ka) < target else (lo, mid)
        return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- wear

def wear_effects(p: Any, loss_frac: float) -> tuple[float, float]:
    """(tan delta factor, stroke-per-charge factor) at a wear C loss of ``loss_frac``."""
    if p.wear_law == "capacitance" or loss_frac <= 0.0:
        return 1.0, 1.0
    return 1.0 + p.wear_tan_delta_gain * loss_frac, max(1.0 - p.wear_spc_gain * loss_frac, 0.0)


# --------------------------------------------------------------------------- one drive period, steady state

def unit_shape(code: int, phase: np.ndarray, rise_frac: float) -> np.ndarray:
    """Unit peak-to-peak waveform (-0.5..0.5, minimum at phase 0), as :meth:`Drive.evaluate`."""
    if code == 1:
        return 0.5 - np.abs(2.0 * phase - 1.0)
    if code == 2:
        return -0.5 * np.cos(2.0 * np.pi * phase)
    if code == 3:
        return np.clip((0.5 - np.abs(2.0 * phase - 1.0)) / (2.0 * rise_frac), -0.5, 0.5)
    return np.zeros_like(phase)


@dataclass(frozen=True)
class Cycle:
    """Periodic steady state of one drive period (the fast path's electrical summary)."""

    loss_power_w: float      # mean v·i over the period: the heat
    ipp_a: float             # peak-to-peak current
    charge_pp_c: float       # peak-to-peak charge (the stroke is a·charge)
    capacitance_f: float     # storage capacitance at the drive frequency


def _grid(points: int, cache: dict = {}) -> tuple[np.ndarray, np.ndarray]:
    """Phases of one period and the harmonic numbers of their real spectrum."""
    if points not in cache:
        cache[points] = (np.arange(points) / points, np.fft.rfftfreq(points, 1.0 / points))
    return cache[points]


def periodic_cycle(p: Any, code: int, rise_frac: float, vpp: float, vdc: float, f_hz: float, temp_c: float,
                   c_factor: float, tan_factor: float, g_res_s: float, points: int = 512) -> Cycle:
    """One period of the drive in its periodic steady state, on ``points`` phases.

    The relaxation's state comes from the spectrum (``Z_n = Q_n / (1 + j n x)``), the current
    from the charge's differences over the period, the heat from the mean of v·i (the
    stored energies return over a whole period). ``c_factor``: temperature, faults, wear and
    ageing on C; ``tan_factor``: wear on tan delta; ``g_res_s``: leakage and insulation.
    """
    phase, harmonic = _grid(points)
    v = vdc + vpp * unit_shape(code, phase, rise_frac)
    dt = 1.0 / (f_hz * points)
    t = p.tan_delta * tan_factor
    q0 = charge(p, v, vpp)
    c_chord = float(chord_capacitance(p, vpp, vdc))
    v_next = np.append(v[1:], v[0])
    v_cell = 0.5 * (v + v_next)
    if p.loss_law == "relaxation":
        x = 2.0 * math.pi * f_hz * relax_tau_s(p, temp_c)
        z = np.fft.irfft(np.fft.rfft(q0) / (1.0 + 1j * harmonic * x), points)
        w_inst, w_rel = relax_weights(t)
        q = c_factor * (w_inst * q0 + w_rel * z)
        i = np.diff(q, append=q[0]) / dt
        c_store = c_factor * c_chord * float(storage_factor(t, x))
    else:
        q = c_factor * q0
        g_loss = t * 2.0 * math.pi * f_hz * c_factor * c_chord
        i = np.diff(q, append=q[0]) / dt + g_loss * (v_cell - vdc)
        c_store = c_factor * c_chord
    # current on the cells between phases, the voltage averaged onto them
    i = i + g_res_s * v_cell
    return Cycle(float(np.dot(v_cell, i)) / points, float(i.max() - i.min()), float(q.max() - q.min()), c_store)
