"""Physical simulator of one piezoelectric actuator and its driver (docs/physics.md; seed 000).

The actuator is a lossy capacitor (thesis 3.1-3.3, eq. 3.10: i = f(V, T, F, d)):

- capacitive current ``i_c = C(T, Vpp) * dV/dt``, computed per sample as the charge
  moved during the sample interval (so summing current times dt gives the charge
  back), with ``C = C_small * (1 + beta * Vpp / V_rated) * (1 + alpha_c * (T - 25))``
  (large-signal amplitude dependence, thesis 1.3; permittivity rise with temperature,
  thesis 6.1: Ipp rises ~0.49 %/degC at constant drive);
- dielectric loss as a conductance in phase with the AC part of the voltage,
  ``G_loss = tan_delta * 2*pi*f_drive * C``, which dissipates
  ``P = (pi/4) tan_delta f C Vpp^2`` for a sine and ``(pi/6) tan_delta f C Vpp^2`` for a
  triangle (thesis 1.5 and the self-heating paper at the end of seed 000);
- leakage ``V / R_leak(T)``, R_leak halving every ``leak_halving_c`` degC;
- first-order thermal model ``dT/dt = (P R_th - (T - T_amb)) / tau`` integrated exactly
  (exponential) per frame, the heat being the mean loss power of the frame;
  presets reproduce the thesis' Table 1 heating (section 6.1);
- displacement ``d = a(T) * Q + L * k_exp * (T - T_amb) - F / k`` with a stroke per
  charge whose temperature coefficient makes the stroke amplitude rise
  ``disp_temp_coeff_per_c`` (+8 % for +25 degC, section 6.2) and thermal expansion
  of 0.03 % of the length for the heat-up;
- impacts: a half-sine force pulse whose direct-effect charge ``q = d_eff * F`` flows
  through the voltage driver as a current pulse (thesis 7.2);
- ADC: Gaussian noise, quantisation, clipping, 50 Hz mains pickup on the current.

These are the original forms of the laws. Each law has a structurally different second
form, selected per actuator (``cv_law``, ``loss_law``, ``thermal_law``, ``wear_law`` of
:class:`ActuatorParams`; :mod:`.laws`): a charge ``C_lin V + c2 V|V|``, a Debye
relaxation instead of the conductance (its heat the branch's own dissipation), a core and
case thermal model, wear that raises tan delta and lowers the stroke per charge. The
descriptor (:meth:`ActuatorParams.meta`) announces what a lab measures on the unit
(:mod:`.datasheet`), and may leave optional fields out.

Faults (thesis ch. 7): ``broken_wire``, ``intermittent_wire``, ``insulation_decay``,
``breakdown``, ``depolarisation``, ``wear``. The driver measures the voltage at its
output, so a broken wire leaves the voltage channel unchanged and the current at noise.

Everything is vectorised within a frame; the state between frames is a JSON-serialisable
:class:`SimState` (RNG streams included), so a restored simulator continues bit for bit.

>>> sim = Simulator(ActuatorParams.preset("piezo1", noiseless=True),
...                 Drive.constant("triangle", 200.0, 100.0), seed=1)
>>> f = sim.next_frame()
>>> f.n, round(float(f.voltage_v.max() - f.voltage_v.min())), round(float(np.ptp(f.current_a)), 3)
(1000, 200, 0.205)
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezowatch.ingest.frame import Frame
from piezowatch.models.sim import laws, paths

WAVEFORMS = {"off": 0, "triangle": 1, "sine": 2, "trapezoid": 3, "dc": 4}
# descriptor fields a driver may not know (every other one it announces)
OPTIONAL_META_FIELDS = ("capacitance_f", "rated_voltage_v", "curie_c", "max_temp_c", "ipp_temp_coeff_per_c",
                        "disp_temp_coeff_per_c", "thermal_tau_s", "d_eff_m_per_v", "d_eff_c_per_n")
# mean square of the unit-pp shape (AC part), for the fast thermal path
_SHAPE_MS = {0: 0.0, 1: 1.0 / 12.0, 2: 1.0 / 8.0, 4: 0.0}
FAULT_KINDS = ("broken_wire", "intermittent_wire", "insulation_decay", "breakdown",
               "depolarisation", "wear")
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


# --------------------------------------------------------------------------- drive

@dataclass
class Segment:
    """One drive segment. ``waveform`` is off | triangle | sine | trapezoid | dc.

    ``vpp_v``/``drive_hz``/``offset_v`` may ramp linearly to the ``*_end`` values over
    ``duration_s``. ``offset_v=None`` means a unipolar drive 0..Vpp (offset Vpp/2, scaled
    with the amplitude). Waveforms start at their minimum (phase 0 at segment start), so
    a unipolar segment starts at 0 V. ``off`` is a pause: V = 0, the actuator cools.
    """

    waveform: str = "triangle"
    vpp_v: float = 200.0
    drive_hz: float = 100.0
    duration_s: float = math.inf
    offset_v: float | None = None
    vpp_end_v: float | None = None
    drive_hz_end: float | None = None
    offset_end_v: float | None = None
    rise_frac: float = 0.1   # trapezoid: edge time as a fraction of the period

    def __post_init__(self):
        if self.waveform not in WAVEFORMS:
            raise ValueError(f"waveform {self.waveform!r} is not one of {sorted(WAVEFORMS)}")
        if not self.duration_s > 0:
            raise ValueError("segment duration_s must be > 0")


@dataclass
class Drive:
    """A schedule of segments; after the last finite segment the drive is off unless
    ``repeat`` (then the schedule loops).

    >>> d = Drive([Segment("sine", 100, 10, 1.0), Segment("off", duration_s=1.0)], repeat=True)
    >>> v, *_ = d.evaluate(np.array([0.0, 0.025, 0.05, 1.5, 2.05]))
    >>> np.round(v, 6).tolist()
    [0.0, 50.0, 100.0, 0.0, 100.0]
    """

    segments: list[Segment] = field(default_factory=list)
    repeat: bool = False

    @classmethod
    def sessions(cls, n: int, on_s: float, off_s: float, waveform: str = "triangle", vpp_v: float = 200.0,
                 drive_hz: float = 100.0) -> "Drive":
        """``n`` drive sessions of ``on_s`` separated by pauses of ``off_s``."""
        segs: list[Segment] = []
        for _ in range(n):
            segs += [Segment(waveform, vpp_v, drive_hz, on_s), Segment("off", duration_s=off_s)]
        return cls(segs)

    @classmethod
    def steps(cls, levels_v: list[float], hold_s: float, ramp_v_per_s: float = 20.0) -> "Drive":
        """Quasi-static steps from 0 V: a ramp at ``ramp_v_per_s`` to each level, held for
        ``hold_s`` (the self-sensing identification's drive, Ivan et al. 2009 sec. III).

        >>> d = Drive.steps([20.0, -10.0], 5.0)
        >>> v, *_ = d.evaluate(np.array([0.5, 3.0, 7.0, 8.0]))
        >>> np.round(v, 6).tolist()
        [10.0, 20.0, 0.0, -10.0]
        """
        segs: list[Segment] = []
        v = 0.0
        for level in levels_v:
            ramp = max(abs(level - v) / ramp_v_per_s, 1e-3)
            segs += [Segment("dc", 0.0, 0.0, ramp, offset_v=v, offset_end_v=float(level)),
                     Segment("dc", 0.0, 0.0, hold_s, offset_v=float(level))]
            v = float(level)
        return cls(segs)

    @classmethod
    def parse(cls, spec: str) -> "Drive":
        """``"triangle:200:100:10,off:5,sine:150:120:10"`` (waveform:vpp:hz:duration_s,
        ``off:duration_s``; a last segment without duration runs forever; a trailing
        ``,repeat`` loops the schedule).

        >>> d = Drive.parse("triangle:200:100:10,off:5,sine:150:120")
        >>> [(s.waveform, s.vpp_v, s.drive_hz, s.duration_s) for s in d.segments]
        [('triangle', 200.0, 100.0, 10.0), ('off', 0.0, 0.0, 5.0), ('sine', 150.0, 120.0, inf)]
        """
        parts = [p.strip() for p in spec.split(",") if p.strip()]
        repeat = bool(parts) and parts[-1] == "repeat"
        if repeat:
            parts = parts[:-1]
        segs = []
        try:
            for p in parts:
                f = p.split(":")
                if f[0] == "off":
                    segs.append(Segment("off", 0.0, 0.0, float(f[1]) if len(f) > 1 else math.inf))
                else:
                    segs.append(Segment(f[0], float(f[1]), float(f[2]), float(f[3]) if len(f) > 3 else math.inf))
        except (IndexError, ValueError) as err:
            raise ValueError(f"bad drive schedule {spec!r}: {err}") from None
        return cls(segs, repeat)

    @classmethod
    def constant(cls, waveform: str = "triangle", vpp_v: float = 200.0, drive_hz: float = 100.0,
                 offset_v: float | None = None) -> "Drive":
        return cls([Segment(waveform, vpp_v, drive_hz, math.inf, offset_v)])

    def __post_init__(self):
        if not self.segments:
            self.segments = [Segment("off")]
        durs = np.array([s.duration_s for s in self.segments], float)
        if self.repeat and not np.isfinite(durs).all():
            raise ValueError("a repeating drive needs finite segment durations")
        self._ends = np.cumsum(durs)
        self._starts = np.concatenate([[0.0], self._ends[:-1]])
        self._period = float(self._ends[-1]) if self.repeat else math.inf
        seg = self.segments
        self._code = np.array([WAVEFORMS[s.waveform] for s in seg] + [0])
        self._vpp0 = np.array([s.vpp_v for s in seg] + [0.0])
        self._vpp1 = np.array([s.vpp_v if s.vpp_end_v is None else s.vpp_end_v for s in seg] + [0.0])
        self._f0 = np.array([s.drive_hz for s in seg] + [0.0])
        self._f1 = np.array([s.drive_hz if s.drive_hz_end is None else s.drive_hz_end for s in seg] + [0.0])
        self._tied = np.array([s.offset_v is None for s in seg] + [False])
        self._off0 = np.array([0.0 if s.offset_v is None else s.offset_v for s in seg] + [0.0])
        self._off1 = np.array([(0.0 if s.offset_v is None else s.offset_v) if s.offset_end_v is None
                               else s.offset_end_v for s in seg] + [0.0])
        self._rise = np.array([s.rise_frac for s in seg] + [0.1])
        self._dur = np.append(durs, math.inf)
        self._ends_list = [float(e) for e in self._ends]
        self._starts_ext = np.append(self._starts, self._ends[-1])

    def to_dict(self) -> dict[str, Any]:
        return {"segments": [dataclasses.asdict(s) for s in self.segments], "repeat": self.repeat}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Drive":
        return cls([Segment(**s) for s in d["segments"]], d.get("repeat", False))

    def params_at(self, t_s: float, scale: float = 1.0) -> tuple[int, float, float, float]:
        """Scalar ``(code, vpp_v, v_dc, drive_hz)`` at one time (the fast thermal path)."""
        t = t_s % self._period if self.repeat else t_s
        i = bisect.bisect_right(self._ends_list, t)
        code = int(self._code[i])
        if code == 0:
            return 0, 0.0, 0.0, 0.0
        dur = float(self._dur[i])
        frac = (t - float(self._starts_ext[i])) / dur if math.isfinite(dur) else 0.0
        vpp = (float(self._vpp0[i]) + (float(self._vpp1[i]) - float(self._vpp0[i])) * frac) * scale
        off = 0.5 * vpp if self._tied[i] else float(self._off0[i]) + (float(self._off1[i]) - float(self._off0[i])) * frac
        if code == 4:
            return 4, 0.0, off, 0.0
        return code, vpp, off, float(self._f0[i]) + (float(self._f1[i]) - float(self._f0[i])) * frac

    def locate(self, t_s: np.ndarray):
        """Segment index (len(segments) = past the end: off) and local time of each t."""
        t = np.asarray(t_s, float)
        if self.repeat:
            t = np.mod(t, self._period)
        idx = np.searchsorted(self._ends, t, side="right")
        local = t - self._starts_ext[idx]
        return idx, local

    def evaluate(self, t_s: np.ndarray, scale=1.0):
        """Drive voltage at times ``t_s`` (s since start) with amplitude ``scale``.

        Returns ``(v, v_dc, vpp, drive_hz, phase_cycles_local, code)``; v_dc is the
        offset (the part that does not cause dielectric loss).
        """
        idx, tau = self.locate(t_s)
        if idx.size and idx[0] == idx[-1] and (idx == idx[0]).all():
            idx = int(idx[0])   # one segment (the usual case): scalar parameters, cheaper
        code = self._code[idx]
        dur = self._dur[idx]
        fin = np.isfinite(dur)
        frac = np.where(fin, tau / np.where(fin, dur, 1.0), 0.0)
        vpp = (self._vpp0[idx] + (self._vpp1[idx] - self._vpp0[idx]) * frac) * scale
        f0, f1 = self._f0[idx], self._f1[idx]
        f = f0 + (f1 - f0) * frac
        # phase = integral of a linearly ramping frequency, restarted at each segment
        phase = f0 * tau + 0.5 * (f1 - f0) * frac * tau
        p = phase - np.floor(phase)
        if np.ndim(code) == 0:
            if code == 1:
                shape = 0.5 - np.abs(2.0 * p - 1.0)
            elif code == 2:
                shape = -0.5 * np.cos(2.0 * np.pi * p)
            elif code == 3:
                shape = np.clip((0.5 - np.abs(2.0 * p - 1.0)) / (2.0 * self._rise[idx]), -0.5, 0.5)
            else:
                shape = np.zeros_like(p)
        else:
            tri = 0.5 - np.abs(2.0 * p - 1.0)
            shape = np.where(code == 1, tri,
                    np.where(code == 2, -0.5 * np.cos(2.0 * np.pi * p),
                    np.where(code == 3, np.clip(tri / (2.0 * self._rise[idx]), -0.5, 0.5), 0.0)))
        off = np.where(self._tied[idx], 0.5 * vpp, self._off0[idx] + (self._off1[idx] - self._off0[idx]) * frac)
        ac = (code >= 1) & (code <= 3)
        vpp = np.where(ac, vpp, 0.0) * np.ones_like(p)
        f = np.where(ac, f, 0.0) * np.ones_like(p)
        v_dc = np.where(code == 0, 0.0, off) * np.ones_like(p)
        v = v_dc + vpp * shape
        code = np.broadcast_to(code, p.shape)
        return v, v_dc, vpp, f, phase, code


# --------------------------------------------------------------------------- faults, impacts

@dataclass
class Fault:
    """A fault with an onset [s since simulation start].

    kinds and options: ``broken_wire`` (no current from onset, voltage unchanged);
    ``intermittent_wire`` (dropouts of ``min_ms..max_ms`` at ``rate_hz``); ``insulation_decay``
    (extra leakage conductance ``g_start_s * 10**((t-onset)/decade_s)``, capped at ``g_max_s``);
    ``breakdown`` (resistive path ``r_ohm``, default the preset's); ``depolarisation`` (stroke
    per charge falls to ``floor`` with time constant ``tau_s``, C falls by ``c_drop``);
    ``wear`` (C and stroke per volt fall ``wear_frac`` per ``wear_cycles`` drive cycles).
    ``duration_s`` ends a fault (e.g. an intermittent episode); None = permanent.
    """

    kind: str
    onset_s: float
    duration_s: float | None = None
    rate_hz: float = 2.0
    min_ms: float = 10.0
    max_ms: float = 50.0
    g_start_s: float = 1e-8
    decade_s: float = 10.0
    g_max_s: float = 1e-4
    r_ohm: float | None = None
    tau_s: float = 3.0
    floor: float = 0.05
    c_drop: float = 0.03
    wear_cycles: float = 20_000.0
    wear_frac: float = 0.05

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r} is not one of {FAULT_KINDS}")

    def active(self, t_s):
        t = np.asarray(t_s, float)
        end = math.inf if self.duration_s is None else self.onset_s + self.duration_s
        return (t >= self.onset_s) & (t < end)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Impact:
    """A half-sine force pulse at ``t_s`` [s since start], peak ``force_n``, ``duration_s``."""

    t_s: float
    force_n: float
    duration_s: float = 1e-3


@dataclass
class Restart:
    """Driver restart at ``at_s``: output off for ``down_s``, then seq restarts at 0."""

    at_s: float
    down_s: float = 1.0


def force_at(impacts: list[tuple[float, float, float]], t_s: np.ndarray) -> np.ndarray:
    """Sum of half-sine pulses (t_start_s, force_n, duration_s) at times t_s."""
    out = np.zeros_like(t_s)
    for t0, f, d in impacts:
        x = (t_s - t0) / d
        m = (x > 0) & (x < 1)
        if m.any():
            out[m] += f * np.sin(np.pi * x[m])
    return out


# --------------------------------------------------------------------------- one frame's signals

@dataclass
class _FrameSignals:
    """What a frame's electrical laws read: edges (``_h``, n + 1) and samples (``_s``, n)."""

    n: int
    dt: float
    k: np.ndarray
    v_act_h: np.ndarray
    v_act_s: np.ndarray
    v_ac_s: np.ndarray
    vpp_h: np.ndarray
    vpp_s: np.ndarray
    vdc_s: np.ndarray
    f_s: np.ndarray
    conn_s: np.ndarray
    c_fac_s: np.ndarray
    g_heat_s: np.ndarray
    g_bd_s: np.ndarray


@dataclass
class _Electrics:
    """A frame's electrical and thermal result."""

    temp_end: float
    temp_s: np.ndarray
    case_end: float | None        # two-pole: the case temperature
    case_s: np.ndarray | None
    c_s: np.ndarray               # true capacitance at the samples (truth windows)
    i_drive: np.ndarray
    p_w: float                    # the frame's loss power (its heat)
    charge_s: np.ndarray | None   # polarisation charge at the samples; None: c_s * v
    spc_factor: float = 1.0       # wear's factor on the stroke per charge


# --------------------------------------------------------------------------- state

@dataclass
class SimState:
    """Everything that evolves: JSON-serialisable (``to_dict``/``from_dict``)."""

    frame: int = 0                 # frames advanced since start (drives event time)
    seq: int = 0
    temp_c: float = 25.0
    scale: float = 1.0             # applied amplitude scale (slews towards scale_target)
    scale_target: float = 1.0
    v_act_end_v: float = 0.0       # actuator voltage at the last frame edge (held when disconnected)
    case_c: float | None = None    # two-pole thermal law: case temperature
    relax_z: float = 0.0           # relaxation law: the lagging charge at the last edge [C]
    relax_q0: float = 0.0          # relaxation law: the instantaneous charge at the last edge [C]
    absorbed_c: float = 0.0        # dielectric absorption: the absorbed charge at the last edge [C]
    resonance: list = field(default_factory=list)   # resonance filters' state (paths.resonance)
    cycles: float = 0.0            # drive cycles seen by the actuator
    wear_cycles: float = 0.0       # cycles while a wear fault is active
    impacts: list = field(default_factory=list)     # active/pending [t_s, force_n, duration_s]
    dropouts: list = field(default_factory=list)    # pending [start_s, end_s]
    restarts_done: int = 0
    faults_reported: list = field(default_factory=list)
    window: dict = field(default_factory=dict)      # partial truth window accumulator
    rng: dict = field(default_factory=dict)         # name -> bit generator state

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # asdict already deep-copies lists and dicts

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SimState":
        return cls(**copy.deepcopy(d))


def lab_figures(p: ActuatorParams) -> dict[str, float]:
    """What a lab measures on the unit (:func:`piezowatch.models.sim.datasheet.lab_figures`)."""
    from piezowatch.models.sim.datasheet import lab_figures as measure

    return measure(p)


def _json_rng_state(state: dict) -> dict:
    return {k: (_json_rng_state(v) if isinstance(v, dict) else int(v) if isinstance(v, (int, np.integer)) else v)
            for k, v in state.items()}


# --------------------------------------------------------------------------- simulator

class Simulator:
    """Streaming simulation of one actuator; :meth:`next_frame` returns one
    :class:`~piezowatch.ingest.frame.Frame` (voltage, current, optionally displacement).

    Parameters: ``params`` (:class:`ActuatorParams`), ``drive`` (:class:`Drive`),
    ``faults`` (list of :class:`Fault`), ``seed`` (RNG for noise, impacts and dropouts),
    ``t0_ns`` (event time of sample 0), ``sample_rate_hz`` (default the preset's),
    ``frame_samples``, ``impacts`` (explicit :class:`Impact` list), ``impact_rate_hz``
    (random impacts, Poisson), ``impact_force_n`` (range of random peak forces),
    ``restarts`` (list of :class:`Restart`), ``displacement`` (emit the channel),
    ``scale_slew_per_s`` (how fast the driver moves to a new amplitude scale),
    ``truth_window_s`` (ground-truth window), ``cycles0`` (wear history of earlier sessions),
    ``temp0_c`` (initial temperature, default ambient), ``temperature_channel`` (add a
    reference thermistor channel, noise ``noise_temp_c``), ``force_channel`` (add the
    external force channel). ``cycles0`` counts towards an active ``wear`` fault whose
    onset is <= 0 (wear carried over from earlier drive sessions).

    Ground truth accumulates in :attr:`truth` (see :meth:`truth_dict`).
    """

    def __init__(self, params: ActuatorParams, drive: Drive | None = None, faults=(), seed: int = 0,
                 t0_ns: int = 1_700_000_000_000_000_000, sample_rate_hz: float | None = None,
                 frame_samples: int = 1000, impacts=(), impact_rate_hz: float = 0.0,
                 impact_force_n: tuple[float, float] = (20.0, 200.0), restarts=(),
                 displacement: bool = True, scale_slew_per_s: float = 2.0,
                 truth_window_s: float = 0.5, cycles0: float = 0.0, temp0_c: float | None = None,
                 temperature_channel: bool = False, force_channel: bool = False, noise_temp_c: float = 0.05):
        self.params = params
        self.drive = drive if drive is not None else Drive.constant("triangle", params.rated_voltage_v,
                                                                   params.default_drive_hz)
        self.faults = list(faults)
        self.t0_ns = int(t0_ns)
        # None (not 0) means the preset's rate: 0 is an error below, not a silent 20 kHz
        self.fs = float(params.default_sample_rate_hz if sample_rate_hz is None else sample_rate_hz)
        self.n = int(frame_samples)
        if not (math.isfinite(self.fs) and self.fs > 0) or self.n < 1:
            raise ValueError(f"need sample_rate_hz > 0 and frame_samples >= 1, got {self.fs!r}, {self.n!r}")
        self.dt = 1.0 / self.fs
        self.explicit_impacts = sorted(impacts, key=lambda i: i.t_s)
        self.impact_rate_hz = float(impact_rate_hz)
        self.impact_force_n = tuple(impact_force_n)
        self.restarts = sorted(restarts, key=lambda r: r.at_s)
        self.displacement = displacement
        self.temperature_channel = temperature_channel
        self.force_channel = force_channel
        self.noise_temp_c = float(noise_temp_c)
        self.scale_slew_per_s = float(scale_slew_per_s)
        if not (math.isfinite(truth_window_s) and truth_window_s * 1e9 >= 1):
            # 0 divided by zero at the first frame's truth accumulation
            raise ValueError(f"need a finite truth_window_s >= 1 ns, got {truth_window_s!r}")
        self.window_ns = int(round(truth_window_s * 1e9))
        ss = np.random.SeedSequence(seed)
        gens = {name: np.random.Generator(np.random.PCG64(s))
                for name, s in zip(("noise", "impacts", "dropouts"), ss.spawn(3))}
        self._rng = gens
        self.truth: dict[str, Any] = {"windows": {k: [] for k in _WINDOW_KEYS}, "faults": [],
                                      "impacts": [], "dropouts": [], "restarts": []}
        self._state = SimState(temp_c=params.ambient_c if temp0_c is None else float(temp0_c),
                               cycles=float(cycles0),
                               wear_cycles=float(cycles0) if any(f.kind == "wear" and f.onset_s <= 0
                                                                 for f in self.faults) else 0.0)
        self._state.impacts = [[i.t_s, i.force_n, i.duration_s] for i in self.explicit_impacts]
        self._original = params.original_laws
        self._two_pole = None
        if params.thermal_law == "two_pole":
            self._two_pole = laws.TwoPole.of(params.r_th_k_per_w, params.thermal_tau_s, params.core_r_frac,
                                             params.core_c_frac)
            self._state.case_c = self._state.temp_c

    # -- state ---------------------------------------------------------------
    @property
    def state(self) -> SimState:
        st = self._state
        st.rng = {k: _json_rng_state(g.bit_generator.state) for k, g in self._rng.items()}
        return st

    @state.setter
    def state(self, st: SimState | dict) -> None:
        st = SimState.from_dict(st) if isinstance(st, dict) else SimState.from_dict(st.to_dict())
        for k, s in st.rng.items():
            self._rng[k].bit_generator.state = s
        self._state = st

    @property
    def frame_s(self) -> float:
        return self.n / self.fs

    @property
    def t_s(self) -> float:
        """Simulation time [s since start] of the next frame's first sample."""
        return self._state.frame * self.n / self.fs

    def frame_t0_ns(self, frame: int) -> int:
        return self.t0_ns + int(round(frame * self.n * 1e9 / self.fs))

    # -- helpers -------------------------------------------------------------
    def _fault_factors(self, t: np.ndarray):
        """Per-time connection mask, extra conductance (heating, non-heating), C and a factors."""
        conn = np.ones(t.shape, bool)
        g_heat = np.zeros(t.shape)
        g_bd = np.zeros(t.shape)
        c_fac = np.ones(t.shape)
        a_fac = np.ones(t.shape)
        for f in self.faults:
            act = f.active(t)
            if not act.any():
                continue
            if f.kind == "broken_wire":
                conn &= ~act
            elif f.kind == "insulation_decay":
                g = np.minimum(f.g_start_s * np.power(10.0, (t - f.onset_s) / f.decade_s), f.g_max_s)
                g_heat += np.where(act, g, 0.0)
            elif f.kind == "breakdown":
                # a local puncture path; its heat is local to the defect, not in the bulk model
                g_bd += np.where(act, 1.0 / (f.r_ohm or self.params.breakdown_r_ohm), 0.0)
            elif f.kind == "depolarisation":
                x = np.where(act, 1.0 - np.exp(-(t - f.onset_s) / f.tau_s), 0.0)
                a_fac *= 1.0 - (1.0 - f.floor) * x
                c_fac *= 1.0 - f.c_drop * x
        return conn, g_heat, g_bd, c_fac, a_fac

    def _wear_factor(self) -> float:
        """C and stroke-per-volt factor after the cycles driven since the wear onset
        (``state.wear_cycles``)."""
        w = 1.0
        for f in self.faults:
            if f.kind == "wear":
                w *= max(1.0 - f.wear_frac * self._state.wear_cycles / f.wear_cycles, 0.2)
        return w

    def _wear_active(self, t_s: float) -> bool:
        return any(f.kind == "wear" and bool(f.active(t_s)) for f in self.faults)

    def _dropouts_for(self, t_start: float, t_end: float) -> None:
        """Draw intermittent-wire dropouts starting in [t_start, t_end) (Poisson)."""
        st = self._state
        rng = self._rng["dropouts"]
        for f in self.faults:
            if f.kind != "intermittent_wire":
                continue
            k = int(rng.poisson(f.rate_hz * (t_end - t_start)))
            starts = np.sort(rng.uniform(t_start, t_end, k))
            lens = rng.uniform(f.min_ms, f.max_ms, k) * 1e-3
            for s, d in zip(starts, lens):
                if f.active(s):
                    st.dropouts.append([float(s), float(s + d)])
                    self.truth["dropouts"].append({"t_ns": self._ns(s), "duration_s": float(d)})

    def _impacts_for(self, t_start: float, t_end: float) -> None:
        if self.impact_rate_hz <= 0:
            return
        rng = self._rng["impacts"]
        k = int(rng.poisson(self.impact_rate_hz * (t_end - t_start)))
        ts = np.sort(rng.uniform(t_start, t_end, k))
        fs = rng.uniform(*self.impact_force_n, k)
        ds = rng.uniform(0.5e-3, 3e-3, k)
        for t, fn, d in zip(ts, fs, ds):
            self._state.impacts.append([float(t), float(fn), float(d)])

    def _ns(self, t_s: float) -> int:
        return self.t0_ns + int(round(t_s * 1e9))

    def _report_faults(self, t_end: float) -> None:
        st = self._state
        for k, f in enumerate(self.faults):
            if k not in st.faults_reported and f.onset_s < t_end:
                st.faults_reported.append(k)
                self.truth["faults"].append({"kind": f.kind, "onset_ns": self._ns(f.onset_s), **f.to_dict()})

    def _scale_profile(self, t_rel: np.ndarray) -> np.ndarray:
        st = self._state
        d = st.scale_target - st.scale
        if d == 0.0:
            return st.scale     # a scalar broadcasts: cheaper than a constant array
        step = np.minimum(t_rel * self.scale_slew_per_s, abs(d))
        return st.scale + math.copysign(1.0, d) * step

    # -- one frame -----------------------------------------------------------
    def next_frame(self, amplitude_scale: float | None = None) -> Frame:
        """Advance the physics by one frame; ``amplitude_scale`` sets the driver's scale
        (the driver slews to it at ``scale_slew_per_s``); None keeps the last one."""
        st = self._state
        if amplitude_scale is not None:
            if not (math.isfinite(amplitude_scale) and amplitude_scale >= 0):
                raise ValueError(f"amplitude_scale must be a finite number >= 0, got {amplitude_scale!r}")
            st.scale_target = float(amplitude_scale)
        while st.restarts_done < len(self.restarts) and self.t_s >= self.restarts[st.restarts_done].at_s:
            r = self.restarts[st.restarts_done]
            st.restarts_done += 1
            self.truth["restarts"].append({"t_ns": self.frame_t0_ns(st.frame), "down_s": r.down_s})
            self.fast_forward(r.down_s, drive_off=True)
            st.seq = 0
            st.scale = 0.0   # soft start: the driver ramps its amplitude up from 0 V
        p, n, dt = self.params, self.n, self.dt
        ts = self.t_s
        te = ts + n * dt
        self._report_faults(te)
        self._dropouts_for(ts, te)
        self._impacts_for(ts, te)

        k = np.arange(n + 1, dtype=float)
        t_h = ts + (k - 0.5) * dt           # half-sample edges: cell k is [t_h[k], t_h[k+1])
        t_s = ts + k[:-1] * dt
        scale_h = self._scale_profile(t_h - ts)
        scale_s = self._scale_profile(t_s - ts)
        scale_all = scale_h if np.ndim(scale_h) == 0 else np.concatenate([scale_h, scale_s])
        v_all, vdc_all, vpp_all, f_all, _, _ = self.drive.evaluate(np.concatenate([t_h, t_s]), scale_all)
        v_h = v_all[:n + 1]
        v_s, vdc_s, vpp_s, f_s = v_all[n + 1:], vdc_all[n + 1:], vpp_all[n + 1:], f_all[n + 1:]
        conn_h, g_heat, g_bd, c_fac, a_fac = self._fault_factors(t_h)
        if st.dropouts:
            for a, b in st.dropouts:
                conn_h &= ~((t_h >= a) & (t_h < b))
            st.dropouts = [d for d in st.dropouts if d[1] > te]
        # actuator voltage: follows the driver while connected, holds its charge otherwise
        src = conn_h.copy()
        src[0] = True                       # edge 0 is the last frame's end value
        v_src = v_h.copy()
        v_src[0] = st.v_act_end_v
        idx = np.maximum.accumulate(np.where(src, np.arange(n + 1), 0))
        v_act_h = v_src[idx]
        conn_s = conn_h[1:]
        # at the sample instant: the driver's voltage when connected, the held one otherwise
        v_act_s = np.where(conn_s, v_s, 0.5 * (v_act_h[:-1] + v_act_h[1:]))
        g_heat_s, g_bd_s = g_heat[1:], g_bd[1:]
        c_fac_s = 0.5 * (c_fac[:-1] + c_fac[1:]) * (self._wear_factor() * p.ageing_factor(ts))
        a_fac_s = 0.5 * (a_fac[:-1] + a_fac[1:])
        v_ac_s = np.where(conn_s, v_act_s - vdc_s, 0.0)

        sig = _FrameSignals(n, dt, k, v_act_h, v_act_s, v_ac_s, vpp_all[:n + 1], vpp_s, vdc_s, f_s, conn_s, c_fac_s,
                            g_heat_s, g_bd_s)
        el = self._electrics_original(sig) if self._original else self._electrics_variant(sig)
        temp_s, c_s, i_drive = el.temp_s, el.c_s, el.i_drive
        i_imp, f_s_n = self._impact_current(t_h, t_s, ts, te, conn_s, a_fac_s)
        i_da, st.absorbed_c = paths.absorption_current(p, v_act_h, st.absorbed_c, dt)
        i_true = i_drive + i_imp + np.where(conn_s, i_da, 0.0)

        chans, stroke = self._channels(sig, el, t_s, ts, v_s, i_true, a_fac_s, f_s_n)
        # bookkeeping
        cyc = float(np.sum(f_s * conn_s)) * dt
        st.cycles += cyc
        if self._wear_active(ts):
            st.wear_cycles += cyc
        self._accumulate(t_s, temp_s, c_s, v_s, stroke, i_drive, f_s, scale_s,
                         means={"loss_power_w": el.p_w, "wear_loss_frac": 1.0 - self._wear_factor()})
        frame = Frame(seq=st.seq, t0_ns=self.frame_t0_ns(st.frame), sample_rate_hz=self.fs, channels=chans)
        st.temp_c = float(el.temp_end)
        if el.case_end is not None:
            st.case_c = float(el.case_end)
        st.scale = float(scale_h if np.ndim(scale_h) == 0 else scale_h[-1])
        st.v_act_end_v = float(v_act_h[-1])
        st.frame += 1
        st.seq += 1
        return frame

    def _impact_current(self, t_h, t_s, ts, te, conn_s, a_fac_s):
        """Impacts: the direct-effect charge d_eff * F as current through the voltage driver,
        and the force at the samples (None without an impact)."""
        st, p, dt = self._state, self.params, self.dt
        if not st.impacts:
            return 0.0, None
        f_h = force_at(st.impacts, t_h)
        i_imp = np.where(conn_s, p.d_eff_c_per_n * a_fac_s * np.diff(f_h) / dt, 0.0)
        f_s_n = 0.5 * (f_h[:-1] + f_h[1:])
        for t0, fn, d in st.impacts:
            if ts <= t0 < te:
                self.truth["impacts"].append({
                    "t_ns": self._ns(t0), "force_n": fn, "duration_s": d,
                    "charge_c": p.d_eff_c_per_n * fn * float(np.interp(t0, t_s, a_fac_s)),
                    "peak_a": p.d_eff_c_per_n * fn * math.pi / d * float(np.interp(t0, t_s, a_fac_s))})
        st.impacts = [i for i in st.impacts if i[0] + i[2] > te]
        return i_imp, f_s_n

    def _channels(self, sig, el, t_s, ts, v_s, i_true, a_fac_s, f_s_n):
        """The ADC's channels of one frame and the (resonance-filtered) stroke."""
        st, p, n = self._state, self.params, sig.n
        temp_s, c_s, v_act_s = el.temp_s, el.c_s, sig.v_act_s
        chans = {}
        # ADC: voltage is the driver's output (measured even with a broken wire)
        chans["voltage"] = self._adc(v_s, p.noise_v, p.v_full_scale_v)
        mains = 0.0
        if p.mains_a:
            frame_ns = self.frame_t0_ns(st.frame)
            per_ns = int(round(1e9 / p.mains_hz))
            ph0 = (frame_ns % per_ns) / per_ns          # integer maths: no float loss at 1e18 ns
            mains = p.mains_a * np.sin(2 * np.pi * (ph0 + (t_s - ts) * p.mains_hz))
        if el.charge_s is None:
            stroke = p.stroke_per_charge_at(temp_s) * a_fac_s * c_s * v_act_s
        else:
            stroke = p.stroke_per_charge_at(temp_s) * a_fac_s * el.spc_factor * el.charge_s
        q_edges = c_s * sig.v_act_h[1:]       # the motional branch: the charge at the cells' edges
        stroke, i_motional, st.resonance = paths.resonance(p, stroke, q_edges, st.resonance, self.fs)
        i_meas = i_true + np.where(sig.conn_s, i_motional, 0.0) + mains + p.i_bias_a
        chans["current"] = self._adc(i_meas, p.noise_a, p.i_full_scale_a)
        disp = stroke + p.length_m * p.thermal_expansion_per_c * (temp_s - p.ambient_c)
        if f_s_n is not None:
            disp = disp - f_s_n / p.stiffness_n_per_m
        if self.temperature_channel:
            noise = self._rng["noise"].standard_normal(n) * self.noise_temp_c if self.noise_temp_c else 0.0
            surface = temp_s if el.case_s is None else el.case_s      # a sensor on the case (two-pole)
            chans["temperature"] = (surface + noise).astype(np.float32)
        if self.force_channel:
            chans["force"] = (np.zeros(n) if f_s_n is None else f_s_n).astype(np.float32)
        if self.displacement:
            noise = self._rng["noise"].standard_normal(n) * p.noise_m if p.noise_m else 0.0
            chans["displacement"] = (disp + noise).astype(np.float32)
        return chans, stroke

    def _electrics_original(self, sig: "_FrameSignals") -> "_Electrics":
        """The original laws: effective C(T, Vpp), in-phase loss conductance, one pole."""
        p, st = self.params, self._state
        # heat: mean loss power of the frame, C at the frame's starting temperature
        c0 = p.capacitance_at(st.temp_c, sig.vpp_s, sig.c_fac_s)
        g_loss0 = p.tan_delta * 2.0 * np.pi * sig.f_s * c0
        p_w = float(np.mean(sig.conn_s * (g_loss0 * sig.v_ac_s ** 2
                                          + (p.g_leak_at(st.temp_c) + sig.g_heat_s) * sig.v_act_s ** 2)))
        temp_end, temp_s, case_end, case_s = self._thermal_frame(p_w, sig)
        c_s = p.capacitance_at(temp_s, sig.vpp_s, sig.c_fac_s)
        g_loss = p.tan_delta * 2.0 * np.pi * sig.f_s * c_s
        i_cap = c_s * np.diff(sig.v_act_h) / sig.dt
        i_res = np.where(sig.conn_s, g_loss * sig.v_ac_s + (p.g_leak_at(0.5 * (st.temp_c + temp_end)) + sig.g_heat_s
                                                             + sig.g_bd_s) * sig.v_act_s, 0.0)
        return _Electrics(temp_end, temp_s, case_end, case_s, c_s, i_cap + i_res, p_w, None)

    def _electrics_variant(self, sig: "_FrameSignals") -> "_Electrics":
        """Any law combination (laws.py): charge law, loss law, thermal law, wear law."""
        p, st = self.params, self._state
        tan_f, spc_f = laws.wear_effects(p, 1.0 - self._wear_factor())
        t_d = p.tan_delta * tan_f
        perm0 = (1.0 + p.alpha_c_per_c * (st.temp_c - T_REF_C)) * sig.c_fac_s
        dq0 = laws.charge_steps(p, sig.v_act_h, sig.vpp_s)
        c_chord = laws.chord_capacitance(p, sig.vpp_s, sig.vdc_s)
        relax = p.loss_law == "relaxation"
        if relax:
            tau = laws.relax_tau_s(p, st.temp_c)
            q0_h = laws.charge(p, sig.v_act_h, sig.vpp_h)
            z_h = np.concatenate([[st.relax_z], laws.relax_filter(q0_h[1:], st.relax_z, st.relax_q0, tau, sig.dt)])
            dz, z_s = np.diff(z_h), 0.5 * (z_h[:-1] + z_h[1:])
            w_i, w_r = laws.relax_weights(t_d)
            # the series R-C branch's own dissipation: (V - V_branch) times its current
            v_branch = laws.voltage_of_charge(p, z_s, sig.vpp_s)
            p_diel = float(np.mean(sig.conn_s * w_r * perm0 * (sig.v_act_s - v_branch) * dz / sig.dt))
        else:
            p_diel = float(np.mean(sig.conn_s * (t_d * 2.0 * np.pi * sig.f_s * perm0 * c_chord) * sig.v_ac_s ** 2))
        p_w = p_diel + float(np.mean(sig.conn_s * (p.g_leak_at(st.temp_c) + sig.g_heat_s) * sig.v_act_s ** 2))
        temp_end, temp_s, case_end, case_s = self._thermal_frame(p_w, sig)
        perm_s = (1.0 + p.alpha_c_per_c * (temp_s - T_REF_C)) * sig.c_fac_s
        q0_s = laws.charge(p, sig.v_act_s, sig.vpp_s)
        if relax:
            i_cap = perm_s * (w_i * dq0 + w_r * dz) / sig.dt
            i_loss = 0.0
            charge_s = perm_s * (w_i * q0_s + w_r * z_s)
            c_s = perm_s * c_chord * laws.storage_factor(t_d, 2.0 * np.pi * sig.f_s * tau)
            st.relax_z, st.relax_q0 = float(z_h[-1]), float(q0_h[-1])
        else:
            i_cap = perm_s * dq0 / sig.dt
            i_loss = t_d * 2.0 * np.pi * sig.f_s * perm_s * c_chord * sig.v_ac_s
            charge_s = perm_s * q0_s
            c_s = perm_s * c_chord
        g_res = p.g_leak_at(0.5 * (st.temp_c + temp_end)) + sig.g_heat_s + sig.g_bd_s
        i_drive = np.where(sig.conn_s, i_cap + i_loss + g_res * sig.v_act_s, 0.0)
        return _Electrics(temp_end, temp_s, case_end, case_s, c_s, i_drive, p_w, charge_s, spc_f)

    def _thermal_frame(self, p_w: float, sig: "_FrameSignals"):
        """(core at the frame's end, core at the samples, case at the end, case at the samples)."""
        p, st = self.params, self._state
        if p.thermal_law == "one_pole":
            t_ss = p.ambient_c + p_w * p.r_th_k_per_w
            temp_end = t_ss + (st.temp_c - t_ss) * math.exp(-sig.n * sig.dt / p.thermal_tau_s)
            # a frame is far shorter than tau: the exponential is linear within it
            temp_s = st.temp_c + (temp_end - st.temp_c) * (sig.k[:-1] / sig.n)
            return temp_end, temp_s, None, None
        core, case = self._two_pole.step((st.temp_c - p.ambient_c, st.case_c - p.ambient_c), p_w, sig.n * sig.dt)
        temp_end, case_end = p.ambient_c + core, p.ambient_c + case
        frac = sig.k[:-1] / sig.n
        return (temp_end, st.temp_c + (temp_end - st.temp_c) * frac, case_end,
                st.case_c + (case_end - st.case_c) * frac)

    def _adc(self, x: np.ndarray, noise: float, full_scale: float) -> np.ndarray:
        if noise:
            x = x + self._rng["noise"].standard_normal(x.shape) * noise
        if self.params.adc_bits:
            q = 2.0 * full_scale / 2 ** self.params.adc_bits
            x = np.clip(np.round(x / q) * q, -full_scale, full_scale - q)
        return x.astype(np.float32)

    # -- ground truth windows ------------------------------------------------
    def _accumulate(self, t_s, temp, cap, v, stroke, i, f, scale, weight=None, means=None):
        """Fold samples (or fast-path chunks, with ``weight``) into grid-aligned truth windows;
        ``means``: values constant over the call (the frame's loss power, wear) averaged too."""
        st = self._state
        t_ns = self.t0_ns + np.round(np.asarray(t_s) * 1e9).astype(np.int64)
        wid = (t_ns - self.t0_ns) // self.window_ns
        w = np.ones(len(t_ns)) if weight is None else np.asarray(weight, float)
        scale = np.broadcast_to(scale, t_ns.shape)
        vmin, vmax = (v, v) if not isinstance(v, tuple) else v
        smin, smax = (stroke, stroke) if not isinstance(stroke, tuple) else stroke
        imin, imax = (i, i) if not isinstance(i, tuple) else i
        cuts = np.flatnonzero(np.diff(wid)) + 1
        bounds = np.concatenate([[0], cuts, [len(wid)]])
        for a, b in zip(bounds[:-1], bounds[1:]):
            ww = w[a:b]
            self._acc_add(int(wid[a]), float(ww.sum()), float(np.dot(ww, temp[a:b])), float(np.dot(ww, cap[a:b])),
                          float(np.dot(ww, f[a:b])), float(np.dot(ww, scale[a:b])),
                          float(np.min(vmin[a:b])), float(np.max(vmax[a:b])), float(np.min(smin[a:b])),
                          float(np.max(smax[a:b])), float(np.min(imin[a:b])), float(np.max(imax[a:b])),
                          means)

    def _acc_add(self, win, w, temp, cap, f, scale, vmin, vmax, smin, smax, imin, imax, means=None) -> None:
        """Add weighted sums and extremes to truth window ``win`` (emitting the previous one)."""
        st = self._state
        acc = st.window
        if acc and acc["id"] != win:
            self._emit_window()
            acc = st.window
        if not acc:
            acc.update(id=win, w=0.0, temp=0.0, cap=0.0, f=0.0, scale=0.0, vmin=math.inf, vmax=-math.inf,
                       smin=math.inf, smax=-math.inf, imin=math.inf, imax=-math.inf)
        acc["w"] += w
        acc["temp"] += temp
        acc["cap"] += cap
        acc["f"] += f
        acc["scale"] += scale
        acc["vmin"] = min(acc["vmin"], vmin)
        acc["vmax"] = max(acc["vmax"], vmax)
        acc["smin"] = min(acc["smin"], smin)
        acc["smax"] = max(acc["smax"], smax)
        acc["imin"] = min(acc["imin"], imin)
        acc["imax"] = max(acc["imax"], imax)
        for key, x in (means or {}).items():
            acc[key] = acc.get(key, 0.0) + w * x

    def _emit_window(self) -> None:
        acc = self._state.window
        if not acc or acc["w"] <= 0:
            self._state.window = {}
            return
        w = acc["w"]
        tw = self.truth["windows"]
        temp = acc["temp"] / w
        tw["t_ns"].append(self.t0_ns + acc["id"] * self.window_ns)
        tw["temp_c"].append(temp)
        tw["temp_rise_c"].append(temp - self.params.ambient_c)
        tw["disp_amplitude_m"].append(acc["smax"] - acc["smin"])
        tw["capacitance_f"].append(acc["cap"] / w)
        tw["vpp_v"].append(acc["vmax"] - acc["vmin"])
        tw["ipp_a"].append(acc["imax"] - acc["imin"])
        tw["drive_hz"].append(acc["f"] / w)
        tw["amplitude_scale"].append(acc["scale"] / w)
        for key in _MEAN_KEYS:
            tw[key].append(acc.get(key, 0.0) / w)
        self._state.window = {}

    def flush(self) -> None:
        """Close the partial truth window (call at the end of a run)."""
        self._emit_window()

    def truth_dict(self) -> dict[str, Any]:
        """Ground truth so far (windows as column lists), JSON-serialisable."""
        d = copy.deepcopy(self.truth)
        d["params"] = self.params.to_dict()
        d["drive"] = self.drive.to_dict()
        d["cycles"] = self._state.cycles
        return d

    # -- fast path -----------------------------------------------------------
    def _fault_scalar(self, t: float):
        """Scalar twin of :meth:`_fault_factors` for the fast path."""
        conn, g_heat, c_fac, a_fac = True, 0.0, 1.0, 1.0
        for f in self.faults:
            end = math.inf if f.duration_s is None else f.onset_s + f.duration_s
            if not (f.onset_s <= t < end):
                continue
            if f.kind == "broken_wire":
                conn = False
            elif f.kind == "insulation_decay":
                g_heat += min(f.g_start_s * 10.0 ** ((t - f.onset_s) / f.decade_s), f.g_max_s)
            elif f.kind == "depolarisation":
                x = 1.0 - math.exp(-(t - f.onset_s) / f.tau_s)
                a_fac *= 1.0 - (1.0 - f.floor) * x
                c_fac *= 1.0 - f.c_drop * x
        return conn, g_heat, c_fac, a_fac

    def fast_forward(self, duration_s: float, drive_off: bool = False, step_s: float | None = None) -> None:
        """Advance whole frames without generating samples: thermal model, wear cycles,
        faults and truth windows only (no noise, no impacts, no dropouts). Used to reach
        thermal steady state (tens of minutes) quickly; seq advances by the frames skipped.
        With the original laws the loss power uses the waveform's analytic mean square
        (triangle Vpp^2/12, sine Vpp^2/8, trapezoid Vpp^2 (1/4 - rise_frac/3)), so it
        matches the sample-level path to well under 1 %; with any other law one drive
        period's periodic steady state (:func:`.laws.periodic_cycle`). Scalar maths per
        step of ``step_s`` (default max(truth window, min(2 s, tau/100))).
        """
        st, p = self._state, self.params
        frames = int(round(duration_s / self.frame_s))
        if frames <= 0:
            return
        step = step_s or max(self.window_ns / 1e9, min(2.0, p.thermal_tau_s / 100.0))
        per = max(1, int(round(step / self.frame_s)))
        done = 0
        conn = True
        while done < frames:
            k = min(per, frames - done)
            ts = self.t_s
            h = k * self.frame_s
            tm = ts + 0.5 * h
            self._report_faults(ts + h)
            scale = st.scale_target
            if drive_off:
                code, vpp, vdc, f = 0, 0.0, 0.0, 0.0
            else:
                code, vpp, vdc, f = self.drive.params_at(tm, scale)
            conn, g_heat, c_fac, a_fac = self._fault_scalar(tm)
            conn = conn and not drive_off
            c_fac *= self._wear_factor() * p.ageing_factor(ts)
            # trapezoid with edge fraction r of the period: mean square (1/4 - r/3) Vpp^2 and
            # edges r/f long (was a flat 1/10 and the triangle's Ipp: under half the heating
            # and a fifth of the Ipp of the sample path for r = 0.1); a triangle is r = 1/2
            rise = float(self.drive._rise[int(self.drive.locate(np.array([tm]))[0][0])]) if code == 3 else 0.5
            ms_ac = (0.25 - rise / 3.0) * vpp ** 2 if code == 3 else _SHAPE_MS[code] * vpp ** 2
            if self._original:
                temp0 = st.temp_c
                c = float(p.capacitance_at(temp0, vpp, c_fac))
                g_loss = p.tan_delta * 2 * math.pi * f * c
                p_w = (g_loss * ms_ac + (float(p.g_leak_at(temp0)) + g_heat) * (ms_ac + vdc ** 2)) if conn else 0.0
                t_ss = p.ambient_c + p_w * p.r_th_k_per_w
                temp1 = t_ss + (temp0 - t_ss) * math.exp(-h / p.thermal_tau_s)
                tmid = t_ss + (temp0 - t_ss) * math.exp(-0.5 * h / p.thermal_tau_s)
                c_mid = float(p.capacitance_at(tmid, vpp, c_fac))
                stroke_pp = float(p.stroke_per_charge_at(tmid)) * a_fac * c_mid * vpp * conn
                w = 2 * math.pi * f * c_mid * vpp
                ipp = (math.hypot(w, p.tan_delta * w) if code == 2 else
                       2 * c_mid * vpp * f * (1 / rise + math.pi * p.tan_delta)) * conn
            else:
                p_w, temp1, tmid, c_mid, stroke_pp, ipp = self._fast_step_variant(
                    code, rise, vpp, vdc, f, conn, c_fac, a_fac, g_heat, h)
            win = (int(round(tm * 1e9))) // self.window_ns
            n_w = float(k * self.n)
            self._acc_add(win, n_w, n_w * tmid, n_w * c_mid, n_w * f, n_w * scale, vdc - 0.5 * vpp,
                          vdc + 0.5 * vpp, 0.0, stroke_pp, -0.5 * ipp, 0.5 * ipp,
                          {"loss_power_w": p_w, "wear_loss_frac": 1.0 - self._wear_factor()})
            cyc = f * conn * h
            st.cycles += cyc
            if self._wear_active(ts):
                st.wear_cycles += cyc
            st.temp_c = float(temp1)
            st.scale = st.scale_target
            st.frame += k
            st.seq += k
            done += k
        if drive_off:
            st.v_act_end_v = 0.0  # the driver's output stage discharges the actuator when off
        elif conn:
            v_end, *_ = self.drive.evaluate(np.array([self.t_s - 0.5 * self.dt]), st.scale)
            st.v_act_end_v = float(v_end[0])
        # disconnected: the actuator holds its charge (leakage neglected)
        if p.loss_law == "relaxation":
            self._settle_relaxation(drive_off or not conn)
        # absorption and resonance settle far faster than a fast-forward: relaxed at the end voltage
        st.absorbed_c, st.resonance = paths.absorption_relaxed(p, st.v_act_end_v), []

    def _fast_step_variant(self, code, rise, vpp, vdc, f, conn, c_fac, a_fac, g_heat, h):
        """One fast-path step under any law combination: (loss power, core temperature at
        the end and the middle, C, stroke and Ipp at the middle); advances the case."""
        p, st = self.params, self._state
        tan_f, spc_f = laws.wear_effects(p, 1.0 - self._wear_factor())
        g_res = float(p.g_leak_at(st.temp_c)) + g_heat

        def cycle(temp):
            c_factor = (1.0 + p.alpha_c_per_c * (temp - T_REF_C)) * c_fac
            if 1 <= code <= 3 and vpp > 0.0 and f > 0.0:
                return laws.periodic_cycle(p, code, rise, vpp, vdc, f, temp, c_factor, tan_f, g_res)
            c_dc = c_factor * float(laws.chord_capacitance(p, 0.0, vdc))
            if p.loss_law == "relaxation":
                c_dc *= float(laws.storage_factor(p.tan_delta * tan_f, 0.0))
            return laws.Cycle(g_res * vdc ** 2, 0.0, 0.0, c_dc)

        start = cycle(st.temp_c)
        p_w = start.loss_power_w if conn else 0.0
        if self._two_pole is None:
            t_ss = p.ambient_c + p_w * p.r_th_k_per_w
            temp1 = t_ss + (st.temp_c - t_ss) * math.exp(-h / p.thermal_tau_s)
            tmid = t_ss + (st.temp_c - t_ss) * math.exp(-0.5 * h / p.thermal_tau_s)
        else:
            rise0 = (st.temp_c - p.ambient_c, st.case_c - p.ambient_c)
            core, case = self._two_pole.step(rise0, p_w, h)
            tmid = p.ambient_c + self._two_pole.step(rise0, p_w, 0.5 * h)[0]
            temp1 = p.ambient_c + core
            st.case_c = p.ambient_c + case
        # the middle of the step: the start's cycle scaled by the permittivity (all but the
        # leakage and the relaxation time are linear in it; a step is far shorter than tau)
        k = (1.0 + p.alpha_c_per_c * (tmid - T_REF_C)) / (1.0 + p.alpha_c_per_c * (st.temp_c - T_REF_C))
        stroke_pp = float(p.stroke_per_charge_at(tmid)) * a_fac * spc_f * start.charge_pp_c * k * conn
        return p_w, temp1, tmid, start.capacitance_f * k, stroke_pp, start.ipp_a * k * conn

    def _settle_relaxation(self, at_rest: bool) -> None:
        """After a fast-forward: the relaxation state the drive's last periods leave (a few
        relaxation times of it, sampled), or the relaxed state at a held or zero voltage."""
        p, st = self.params, self._state
        tau = laws.relax_tau_s(p, st.temp_c)
        te = self.t_s - 0.5 * self.dt                                 # the last edge
        _, _, vpp_end, f_end, _, _ = self.drive.evaluate(np.array([te]), st.scale)
        if at_rest or f_end[0] <= 0.0:
            st.relax_z = st.relax_q0 = float(laws.charge(p, st.v_act_end_v, vpp_end[0]))
            return
        m = int(min(math.ceil(max(10.0 * tau, 2.0 / f_end[0]) / self.dt), 400_000))
        t = te - np.arange(m, -1, -1) * self.dt
        v, _, vpp, *_ = self.drive.evaluate(t, st.scale)
        q0 = laws.charge(p, v, vpp)
        z = laws.relax_filter(q0[1:], float(q0[0]), float(q0[0]), tau, self.dt)
        st.relax_z, st.relax_q0 = float(z[-1]), float(q0[-1])


_MEAN_KEYS = ("loss_power_w", "wear_loss_frac")   # the true heat and the true C loss by wear
_WINDOW_KEYS = ("t_ns", "temp_c", "temp_rise_c", "disp_amplitude_m", "capacitance_f", "vpp_v",
                "ipp_a", "drive_hz", "amplitude_scale") + _MEAN_KEYS
