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

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezowatch.ingest.frame import Frame
from piezowatch.models.sim import laws, paths
# re-exported: the simulator's callers import the whole model from here
from piezowatch.models.sim.drive import (FAULT_KINDS, WAVEFORMS, Drive, Fault, Impact, Restart,  # noqa: F401
                                         Segment, force_at)
from piezowatch.models.sim.params import (OPTIONAL_META_FIELDS, T_REF_C, ActuatorParams,  # noqa: F401
                                          lab_figures)

from piezowatch.models.sim.fast_path import FastPath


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
    t_h: np.ndarray | None = None         # the edges' and the samples' times [s]
    t_s: np.ndarray | None = None
    v_s: np.ndarray | None = None         # the driver's output at the samples (what the ADC reads)
    a_fac_s: np.ndarray | None = None     # depolarisation's factor on the stroke and the impact charge
    scale_h: Any = None                   # the driver's amplitude scale (a scalar when steady)
    scale_s: Any = None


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



def _json_rng_state(state: dict) -> dict:
    return {k: (_json_rng_state(v) if isinstance(v, dict) else int(v) if isinstance(v, (int, np.integer)) else v)
            for k, v in state.items()}


# --------------------------------------------------------------------------- simulator

class Simulator(FastPath):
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
        self._restart_if_due()
        ts = self.t_s
        te = ts + self.n * self.dt
        self._report_faults(te)
        self._dropouts_for(ts, te)
        self._impacts_for(ts, te)
        sig = self._frame_signals(ts, te)
        el = self._electrics_original(sig) if self._original else self._electrics_variant(sig)
        i_imp, f_s_n = self._impact_current(sig, ts, te)
        i_da, st.absorbed_c = paths.absorption_current(self.params, sig.v_act_h, st.absorbed_c, sig.dt)
        chans, stroke = self._channels(sig, el, i_imp + np.where(sig.conn_s, i_da, 0.0), f_s_n, ts)
        cyc = float(np.sum(sig.f_s * sig.conn_s)) * sig.dt
        st.cycles += cyc
        if self._wear_active(ts):
            st.wear_cycles += cyc
        self._accumulate(sig.t_s, el.temp_s, el.c_s, sig.v_s, stroke, el.i_drive, sig.f_s, sig.scale_s,
                         means={"loss_power_w": el.p_w, "wear_loss_frac": 1.0 - self._wear_factor()})
        frame = Frame(seq=st.seq, t0_ns=self.frame_t0_ns(st.frame), sample_rate_hz=self.fs, channels=chans)
        st.temp_c = float(el.temp_end)
        if el.case_end is not None:
            st.case_c = float(el.case_end)
        st.scale = float(sig.scale_h if np.ndim(sig.scale_h) == 0 else sig.scale_h[-1])
        st.v_act_end_v = float(sig.v_act_h[-1])
        st.frame += 1
        st.seq += 1
        return frame

    def _restart_if_due(self) -> None:
        """The driver restarts due by now: down for a while (fast-forwarded), then a soft start."""
        st = self._state
        while st.restarts_done < len(self.restarts) and self.t_s >= self.restarts[st.restarts_done].at_s:
            r = self.restarts[st.restarts_done]
            st.restarts_done += 1
            self.truth["restarts"].append({"t_ns": self.frame_t0_ns(st.frame), "down_s": r.down_s})
            self.fast_forward(r.down_s, drive_off=True)
            st.seq = 0
            st.scale = 0.0   # soft start: the driver ramps its amplitude up from 0 V

    def _frame_signals(self, ts: float, te: float) -> "_FrameSignals":
        """The driver's output, the faults' factors and the actuator's voltage over the frame
        starting at ``ts`` (edges and samples)."""
        st, p, n, dt = self._state, self.params, self.n, self.dt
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
        c_fac_s = 0.5 * (c_fac[:-1] + c_fac[1:]) * (self._wear_factor() * p.ageing_factor(ts))
        v_ac_s = np.where(conn_s, v_act_s - vdc_s, 0.0)
        return _FrameSignals(n, dt, k, v_act_h, v_act_s, v_ac_s, vpp_all[:n + 1], vpp_s, vdc_s, f_s, conn_s,
                             c_fac_s, g_heat[1:], g_bd[1:], t_h=t_h, t_s=t_s, v_s=v_s,
                             a_fac_s=0.5 * (a_fac[:-1] + a_fac[1:]), scale_h=scale_h, scale_s=scale_s)

    def _impact_current(self, sig: "_FrameSignals", ts: float, te: float):
        """(current, force at the samples or None) of the impacts: the direct-effect charge
        d_eff * F flows as a current through the voltage driver. Records those starting now."""
        st, p = self._state, self.params
        if not st.impacts:
            return 0.0, None
        f_h = force_at(st.impacts, sig.t_h)
        i_imp = np.where(sig.conn_s, p.d_eff_c_per_n * sig.a_fac_s * np.diff(f_h) / sig.dt, 0.0)
        for t0, fn, d in st.impacts:
            if ts <= t0 < te:
                a_fac = float(np.interp(t0, sig.t_s, sig.a_fac_s))
                self.truth["impacts"].append({
                    "t_ns": self._ns(t0), "force_n": fn, "duration_s": d,
                    "charge_c": p.d_eff_c_per_n * fn * a_fac,
                    "peak_a": p.d_eff_c_per_n * fn * math.pi / d * a_fac})
        st.impacts = [i for i in st.impacts if i[0] + i[2] > te]
        return i_imp, 0.5 * (f_h[:-1] + f_h[1:])

    def _channels(self, sig: "_FrameSignals", el: "_Electrics", i_imp, f_s_n, ts: float):
        """(the frame's channels as the ADC gives them, the true stroke at the samples)."""
        p, n = self.params, self.n
        chans = {}
        # ADC: voltage is the driver's output (measured even with a broken wire)
        chans["voltage"] = self._adc(sig.v_s, p.noise_v, p.v_full_scale_v)
        mains = 0.0
        if p.mains_a:
            frame_ns = self.frame_t0_ns(self._state.frame)
            per_ns = int(round(1e9 / p.mains_hz))
            ph0 = (frame_ns % per_ns) / per_ns          # integer maths: no float loss at 1e18 ns
            mains = p.mains_a * np.sin(2 * np.pi * (ph0 + (sig.t_s - ts) * p.mains_hz))
        spc = p.stroke_per_charge_at(el.temp_s) * sig.a_fac_s
        stroke = spc * el.c_s * sig.v_act_s if el.charge_s is None else spc * el.spc_factor * el.charge_s
        q_edges = el.c_s * sig.v_act_h[1:]       # the motional branch: the charge at the cells' edges
        st = self._state
        stroke, i_motional, st.resonance = paths.resonance(p, stroke, q_edges, st.resonance, self.fs)
        i_meas = el.i_drive + i_imp + np.where(sig.conn_s, i_motional, 0.0) + mains + p.i_bias_a
        chans["current"] = self._adc(i_meas, p.noise_a, p.i_full_scale_a)
        disp = stroke + p.length_m * p.thermal_expansion_per_c * (el.temp_s - p.ambient_c)
        if f_s_n is not None:
            disp = disp - f_s_n / p.stiffness_n_per_m
        if self.temperature_channel:
            noise = self._rng["noise"].standard_normal(n) * self.noise_temp_c if self.noise_temp_c else 0.0
            surface = el.temp_s if el.case_s is None else el.case_s      # a sensor on the case (two-pole)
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


_MEAN_KEYS = ("loss_power_w", "wear_loss_frac")   # the true heat and the true C loss by wear
_WINDOW_KEYS = ("t_ns", "temp_c", "temp_rise_c", "disp_amplitude_m", "capacitance_f", "vpp_v",
                "ipp_a", "drive_hz", "amplitude_scale") + _MEAN_KEYS
