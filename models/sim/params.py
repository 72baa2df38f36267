"""The actuator's parameters: a preset, its randomised spread and the laws' forms (docs/physics.md).

:class:`ActuatorParams` holds what the simulator (:mod:`.physics`) integrates: the
small-signal capacitance and its amplitude and temperature dependence, the loss, the
leakage, the thermal model, the stroke, the ADC; ``cv_law``, ``loss_law``,
``thermal_law`` and ``wear_law`` pick each law's form (:mod:`.laws`). The descriptor
(:meth:`ActuatorParams.meta`) announces what a lab measures on the unit (:mod:`.datasheet`).

>>> p = ActuatorParams.preset("piezo1")
>>> bool(p.capacitance_at(25.0, 0.0) == p.capacitance_small_f), bool(p.capacitance_at(75.0, 0.0) > p.capacitance_small_f)
(True, True)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezowatch.models.sim import laws

# descriptor fields a driver may not know (every other one it announces)
OPTIONAL_META_FIELDS = ("capacitance_f", "rated_voltage_v", "curie_c", "max_temp_c", "ipp_temp_coeff_per_c",
                        "disp_temp_coeff_per_c", "thermal_tau_s", "d_eff_m_per_v", "d_eff_c_per_n")
T_REF_C = 25.0


# --------------------------------------------------------------------------- params

@dataclass
class ActuatorParams:
    """Physical parameters of one actuator plus its driver's ADC.

    Capacitances are the large-signal effective value ``C_small (1 + beta Vpp/V_rated)``
    at 25 degC; :attr:`capacitance_f` is the value at rated amplitude (what the meta
    message announces). Presets (thesis ch. 2 and 6, Table 1):

    - ``piezo1``: stack, Ipp 205 mA at 200 V / 100 Hz triangle, 25 degC (C ~2.48 uF
      effective), heats +16/+19/+29 degC at 100/120/180 Hz, stroke 19 um at 200 V;
    - ``piezo3``: stack, C 0.5 uF, +27/+43 degC at 500/700 Hz;
    - ``bender``: C 120 nF (thesis ch. 4), slow drive, uA currents, 2 kHz sampling.

    >>> p = ActuatorParams.preset("piezo1")
    >>> round(p.capacitance_f * 1e6, 3), p.kind, round(p.ipp_temp_coeff_per_c, 4)
    (2.485, 'stack', 0.0049)
    """

    kind: str = "stack"
    capacitance_small_f: float = 1.988e-6   # small-signal C at 25 degC
    beta_amp: float = 0.25                  # relative C rise at rated Vpp (domain-wall motion)
    rated_voltage_v: float = 200.0
    alpha_c_per_c: float = 0.0049           # relative C rise per degC (-> Ipp 0.49 %/degC)
    tan_delta: float = 0.02
    r_leak_25_ohm: float = 1e9
    leak_halving_c: float = 10.0
    r_th_k_per_w: float = 139.3
    thermal_tau_s: float = 900.0
    ambient_c: float = 25.0
    curie_c: float = 320.0
    max_temp_c: float = 80.0
    stroke_per_charge_m_per_c: float = 0.03823   # a at 25 degC: 19.0 um / (2.485 uF * 200 V)
    disp_temp_coeff_per_c: float = 0.0032        # stroke amplitude +8 % for +25 degC
    length_m: float = 0.018
    thermal_expansion_per_c: float = 1.2e-5      # 0.03 % of length for +25 degC
    stiffness_n_per_m: float = 7.9e7             # 1500 N blocking / 19 um
    d_eff_c_per_n: float = 9.5e-8                # direct effect, = stroke per volt (reciprocity)
    breakdown_r_ohm: float = 195.0               # ~10x the nominal peak current at rated V
    noise_v: float = 0.05
    noise_a: float = 2e-4
    noise_m: float = 2e-9
    adc_bits: int = 16
    v_full_scale_v: float = 250.0
    i_full_scale_a: float = 2.0
    mains_a: float = 5e-4
    mains_hz: float = 50.0
    default_sample_rate_hz: float = 20_000.0
    default_drive_hz: float = 100.0
    ageing_per_decade: float = 0.015             # permittivity -1..-2 % per decade of time (docs/physics.md)
    age0_s: float = 3.15e7                       # age since poling at the start of the run (1 year)
    # structural forms of the laws (models/sim/laws.py); the first form of each is the original
    cv_law: str = "amplitude"                    # "amplitude" | "v_abs_v"
    loss_law: str = "conductance"                # "conductance" | "relaxation"
    thermal_law: str = "one_pole"                # "one_pole" | "two_pole"
    wear_law: str = "capacitance"                # "capacitance" | "dielectric"
    relax_peak_hz: float = 134.0                 # relaxation: loss peak at 25 degC (Table 1's 100-180 Hz centre)
    relax_tau_temp_coeff_per_c: float = -0.01    # d ln(tau_r)/dT: thermally activated, faster when hot
    core_r_frac: float = 0.3                     # two-pole: core-case share of R_th
    core_c_frac: float = 0.25                    # two-pole: the core's share of the heat capacity
    wear_tan_delta_gain: float = 3.0             # dielectric wear: tan delta +3 x the C loss
    wear_spc_gain: float = 1.0                   # dielectric wear: stroke per charge -1 x the C loss
    # what charge self-sensing must compensate, and a mechanical resonance (models/sim/paths.py); off at 0
    i_bias_a: float = 0.0                        # current monitor's bias/offset current [A]
    absorption_frac: float = 0.0                 # dielectric absorption: charge frac * C_small * V, lagging
    absorption_tau_s: float = 57.0               # its first-order time constant (Ivan et al. 2009: 57 s)
    resonance_hz: float = 0.0                    # mechanical resonance f0 (0: quasi-static)
    resonance_zeta: float = 0.3                  # its damping ratio (> 1: over-damped)
    coupling_k2: float = 0.35                    # motional share of C (BVD branch) at the resonance

    def __post_init__(self):
        laws.check_laws(self)

    def ageing_factor(self, t_s: float) -> float:
        """C (and stroke) factor after ``t_s`` more seconds of logarithmic ageing."""
        return 1.0 - self.ageing_per_decade * math.log10((self.age0_s + max(t_s, 0.0)) / self.age0_s)

    @property
    def original_laws(self) -> bool:
        """Every law in its original form (the simulator's first model of the world)."""
        return laws.default_laws(self)

    @property
    def capacitance_f(self) -> float:
        """Large-signal C at rated unipolar amplitude, default drive frequency, 25 degC."""
        if laws.original_electrics(self):
            return self.capacitance_small_f * (1.0 + self.beta_amp)
        return lab_figures(self)["capacitance_f"]

    @property
    def ipp_temp_coeff_per_c(self) -> float:
        """Relative Ipp rise per degC at constant drive (an oven calibration of this unit)."""
        if laws.original_electrics(self):
            return self.alpha_c_per_c
        return lab_figures(self)["ipp_temp_coeff_per_c"]

    @property
    def d_eff_m_per_v(self) -> float:
        if laws.original_electrics(self):
            return self.stroke_per_charge_m_per_c * self.capacitance_f
        return lab_figures(self)["d_eff_m_per_v"]

    @property
    def disp_temp_coeff_measured_per_c(self) -> float:
        """Relative stroke rise per degC at constant drive, as measured on this unit."""
        if laws.original_electrics(self):
            return self.disp_temp_coeff_per_c
        return lab_figures(self)["disp_temp_coeff_per_c"]

    @classmethod
    def preset(cls, name: str, noiseless: bool = False, **overrides: Any) -> "ActuatorParams":
        """A named preset (``piezo1``, ``piezo3``, ``bender``); ``noiseless`` zeroes the ADC
        noise, mains and quantisation (for exact physics checks)."""
        if name == "piezo1":
            p = cls()
        elif name == "piezo3":
            p = cls(capacitance_small_f=0.4e-6, alpha_c_per_c=0.0047, r_th_k_per_w=240.6,
                    thermal_tau_s=600.0, stroke_per_charge_m_per_c=0.15, stiffness_n_per_m=3e7,
                    d_eff_c_per_n=7.5e-8, breakdown_r_ohm=70.0, default_drive_hz=500.0, relax_peak_hz=592.0)
        elif name == "bender":
            p = cls(kind="bender", capacitance_small_f=109e-9, beta_amp=0.1, rated_voltage_v=100.0,
                    r_leak_25_ohm=21e9, r_th_k_per_w=200.0, thermal_tau_s=60.0,
                    stroke_per_charge_m_per_c=16.0, disp_temp_coeff_per_c=0.0032, length_m=0.023,
                    thermal_expansion_per_c=0.0, stiffness_n_per_m=2600.0, d_eff_c_per_n=1.9e-6,
                    breakdown_r_ohm=2e5, noise_v=0.02, noise_a=5e-8, noise_m=5e-8,
                    v_full_scale_v=125.0, i_full_scale_a=1e-3, mains_a=2e-8,
                    default_sample_rate_hz=2_000.0, default_drive_hz=1.0, relax_peak_hz=1.0)
        else:
            raise ValueError(f"unknown preset {name!r}; presets: piezo1, piezo3, bender")
        if noiseless:
            p = dataclasses.replace(p, noise_v=0.0, noise_a=0.0, noise_m=0.0, mains_a=0.0, adc_bits=0)
        return dataclasses.replace(p, **overrides)

    @classmethod
    def randomised(cls, rng: np.random.Generator, preset: str = "piezo1", **overrides: Any) -> "ActuatorParams":
        """Per-actuator scatter around a preset: C +-5 %, alpha_c std 0.03 %/degC (thesis
        6.1), tan delta +-10 %, R_th and tau +-8 %, stroke +-5 %."""
        p = cls.preset(preset, **overrides)
        g = lambda rel: float(1.0 + rel * rng.standard_normal())  # noqa: E731
        return dataclasses.replace(
            p, capacitance_small_f=p.capacitance_small_f * g(0.05),
            alpha_c_per_c=p.alpha_c_per_c + 0.0003 * float(rng.standard_normal()),
            tan_delta=p.tan_delta * g(0.10), r_th_k_per_w=p.r_th_k_per_w * g(0.08),
            thermal_tau_s=p.thermal_tau_s * g(0.08),
            stroke_per_charge_m_per_c=p.stroke_per_charge_m_per_c * g(0.05),
            r_leak_25_ohm=p.r_leak_25_ohm * float(np.exp(0.5 * rng.standard_normal())))

    def meta(self, site: str, actuator: str, omit: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
        """The descriptor this actuator's driver publishes: what a lab
        measures on the unit (:func:`.datasheet.lab_figures` for the law variants), not the
        simulator's internal parameters. ``omit``: optional fields left out, as drivers that
        do not know them do (:data:`OPTIONAL_META_FIELDS`)."""
        bad = set(omit) - set(OPTIONAL_META_FIELDS)
        if bad:
            raise ValueError(f"cannot omit {sorted(bad)}: optional fields are {OPTIONAL_META_FIELDS}")
        d = {"site": site, "actuator": actuator, "kind": self.kind,
             "capacitance_f": self.capacitance_f, "rated_voltage_v": self.rated_voltage_v,
             "curie_c": self.curie_c, "max_temp_c": self.max_temp_c, "ambient_c": self.ambient_c,
             "ipp_temp_coeff_per_c": self.ipp_temp_coeff_per_c,
             "disp_temp_coeff_per_c": self.disp_temp_coeff_measured_per_c,
             "thermal_tau_s": self.thermal_tau_s, "d_eff_m_per_v": self.d_eff_m_per_v,
             "d_eff_c_per_n": self.d_eff_c_per_n}
        for k in omit:
            d.pop(k)
        return d

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ActuatorParams":
        return cls(**d)

    def capacitance_at(self, temp_c, vpp_v, factor=1.0):
        """Large-signal capacitance [F] at temperature and drive amplitude (arrays welcome)."""
        return (self.capacitance_small_f * (1.0 + self.beta_amp * np.asarray(vpp_v) / self.rated_voltage_v)
                * (1.0 + self.alpha_c_per_c * (np.asarray(temp_c) - T_REF_C)) * factor)

    def stroke_per_charge_at(self, temp_c):
        """a(T) [m/C] such that stroke at constant Vpp rises by disp_temp_coeff_per_c."""
        dt = np.asarray(temp_c) - T_REF_C
        return self.stroke_per_charge_m_per_c * (1.0 + self.disp_temp_coeff_per_c * dt) / (1.0 + self.alpha_c_per_c * dt)

    def g_leak_at(self, temp_c):
        return (1.0 / self.r_leak_25_ohm) * np.exp2((np.asarray(temp_c) - T_REF_C) / self.leak_halving_c)



def lab_figures(p: ActuatorParams) -> dict[str, float]:
    """What a lab measures on the unit (:func:`piezowatch.models.sim.datasheet.lab_figures`)."""
    from piezowatch.models.sim.datasheet import lab_figures as measure

    return measure(p)
