"""The insulation stage: the actuator's leakage conductance, DC and in phase, per window.

Humidity with a DC bias drives electromigration: the insulation resistance falls by
decades over minutes to days, then the dielectric breaks down (docs/physics.md; thesis
ch. 7.1 item 2: a breakdown shows as a current far above the capacitive one). The
current fit (:mod:`piezowatch.models.current_fit`) gives ``G``, the conductance in
phase with the voltage (dielectric loss and leakage), and the mean current carries the
DC leakage ``G_dc·V̄``. Two readings of the same leakage, each against its own
commissioning baseline:

- **in phase (AC)**: the loss tangent ``tan δ = G/(2π f C)``. Dielectric loss keeps it
  near its baseline (0.02 for soft PZT) whatever the drive; a leakage adds
  ``G_leak/(2π f C)``. ``insulation_ac_decades`` is log10 of its level (the median of
  the last ``median_windows``) over the baseline (the median of the first
  ``learn_windows``).
- **DC**, with a bias (|V̄| > ``dc_bias_frac``·Vpp): the mean current over the window's
  complete cycles, where any capacitor returns its charge whatever its C(V), hysteresis
  or loss (the charge between the span's end samples taken off), less the current's
  offset learned with the drive off (|V| < ``offset_max_v``), over V̄. A leakage halves
  its resistance every ``leak_halving_c`` °C of the state's rise, so the level is
  compared at the reference temperature. Healthy leakage (GΩ) is far below the noise:
  the baseline is the level or ``significance_sigma`` standard errors of one window,
  whichever is larger, and a level that is not significant counts 0 decades.

``insulation_decades`` is the larger of the two. A gradual rise of decades over minutes
is insulation decay. A *step* of the resistive current is a breakdown path, a full short
or a partial one: ``resistive_step`` is 1.0 in a window whose conductance rose, over the
last second (from the window ~1 s before), by enough that the new path carries at least
``step_frac`` of the capacitive current at the present drive (``ΔG·rms(V)`` against
``C·rms(dV/dt)``, the DC bias included: a path through the ceramic conducts it), by more
than ``step_trend_ratio`` times its rise over the second before (a gradual decay rises as
fast then), and beyond 5 times the scatter of the conductance between windows, the drive
the same at both ends of the second.

Record keys: ``loss_tangent`` (its level) and ``loss_tangent_sigma``,
``dc_conductance_s`` (level at the present temperature) and ``dc_conductance_sigma_s``
(one window's standard error), ``insulation_ac_decades``, ``insulation_dc_decades``,
``insulation_decades``, ``resistive_ratio`` (the in-phase current ``G·rms(V − V̄)`` over
the capacitive ``C·rms(dV/dt)``, this window), ``resistive_step``, ``current_offset_a``
(the current with the drive off: the sensor's offset, None until seen).

Config: ``[models.insulation]``, the parameters of :class:`InsulationStage`.

>>> track = LeakageTrack()
>>> for tan in [0.02] * 6 + [0.021, 0.3, 0.31, 0.29, 0.3]:     # commissioning, then a leak
...     level, decades = track.update(tan, learn=6, keep=5)
>>> round(level, 2), round(decades, 2)
(0.3, 1.18)
"""

from __future__ import annotations

import math
import statistics
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models.features import WindowFeatures
from piezowatch.models.robust import white_sigma
from piezowatch.models.state import PhysicalState
from piezowatch.monitor.stages import Product

DEFAULTS: dict[str, Any] = {"learn_windows": 6, "median_windows": 5, "dc_bias_frac": 0.2,
                            "significance_sigma": 3.0, "leak_halving_c": 10.0, "offset_max_v": 1.0,
                            "step_frac": 0.1, "step_trend_ratio": 3.0}
TAN_FLOOR = 1e-4           # a loss tangent baseline below this is no dielectric (a fit artefact)
STEP_AGES_S = ((0.9, 2.0), (1.9, 3.0))   # where the reference and the one before it lie


@dataclass(frozen=True)
class Insulation(Product):
    loss_tangent: float | None
    loss_tangent_sigma: float | None
    dc_conductance_s: float | None
    dc_conductance_sigma_s: float | None
    insulation_ac_decades: float | None
    insulation_dc_decades: float | None
    insulation_decades: float | None
    resistive_ratio: float | None
    resistive_step: float
    current_offset_a: float | None


@dataclass
class LeakageTrack:
    """A leakage reading's commissioning baseline and its recent level (JSON-serialisable).

    ``update(value)`` adds one window's reading: the first ``learn`` readings make the
    baseline (their median, at least ``floor``), the last ``keep`` the level (their
    median: one odd window does not move it). Decades are log10(level / baseline), None
    until the baseline is learned.
    """

    learning: list[float] = field(default_factory=list)
    base: float | None = None
    recent: list[float] = field(default_factory=list)

    def update(self, value: float, learn: int, keep: int, floor: float = TAN_FLOOR) -> tuple[float, float | None]:
        self.recent = (self.recent + [float(value)])[-keep:]
        level = statistics.median(self.recent)      # a few numbers: no array needed
        if self.base is None:
            self.learning.append(float(value))
            if len(self.learning) >= learn:
                self.base, self.learning = max(statistics.median(self.learning), floor), []
        if self.base is None:
            return level, None
        return level, math.log10(max(level, 1e-12 * self.base) / self.base)

    def spread(self) -> float:
        """Standard error of the level (a median's: 1.25 σ/√n), σ the readings' MAD."""
        x = self.recent
        if len(x) < 2:
            return 0.0
        mid = statistics.median(x)
        return 1.4826 * statistics.median([abs(e - mid) for e in x]) * 1.25 / math.sqrt(len(x))


@dataclass
class InsulationState:
    """Everything the stage carries between windows (JSON-serialisable)."""

    ac: LeakageTrack = field(default_factory=LeakageTrack)
    dc: LeakageTrack = field(default_factory=LeakageTrack)
    dc_raw: list[float] = field(default_factory=list)   # recent DC readings at the present temperature
    i_offset_a: float | None = None                     # the current with the drive off
    hist: list[list[float]] = field(default_factory=list)   # good windows: StepTest rows

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "InsulationState":
        d = dict(d)
        return cls(ac=LeakageTrack(**d.pop("ac")), dc=LeakageTrack(**d.pop("dc")), **d)


def dc_current(v: np.ndarray, i: np.ndarray, fs: float, feat: WindowFeatures) -> tuple[float, float, float] | None:
    """(mean DC current [A], its standard error [A], mean V [V]) over the complete cycles.

    Over whole cycles a capacitor's charge returns to where it was, whatever C(V), its
    hysteresis or its loss: what the current moved beyond that is the leakage (and the
    sensor's offset). The span's end samples are not exactly at the same voltage; the
    charge between them (C times their difference, at the samples' half-way edges) is
    taken off. None without a complete cycle or with the window's mains fit missing.
    """
    cyc, fit = feat.cycles, feat.fit
    if cyc is None or fit is None or cyc.n_cycles < 1 or feat.capacitance_f is None:
        return None
    a, b = max(int(cyc.starts[0]), 2), min(int(cyc.starts[-1]), v.size - 1)
    if b - a < 16 or fit.mains.size != v.size - 2:
        return None
    moved = float(np.sum(i[a:b]) - np.sum(fit.mains[a - 1:b - 1])) / fs
    edge = 0.5 * float((v[b] + v[b - 1]) - (v[a] + v[a - 1]))
    i_dc = (moved - feat.capacitance_f * edge) * fs / (b - a)
    return i_dc, white_sigma(i[a:b]) / math.sqrt(b - a), float(np.mean(v[a:b]))


def _rms_ratios(v: np.ndarray, fs: float) -> tuple[float, float] | None:
    """rms(V − V̄) and rms(V), each over rms(dV/dt) [s], over the window's interior samples.

    G times the first over C is the in-phase current over the capacitive one (1/ω for a
    sine); times the second, the current a resistive path of conductance G carries at
    this drive, DC bias included, over the capacitive one.
    """
    vi = v[1:-1]
    dv = (v[2:] - v[:-2]) * (0.5 * fs)
    ss_dv = float(dv @ dv)
    if vi.size < 8 or not ss_dv > 0:
        return None
    ss_v, mean = float(vi @ vi), float(np.mean(vi))
    return math.sqrt(max(ss_v - vi.size * mean * mean, 0.0) / ss_dv), math.sqrt(ss_v / ss_dv)


def _capacitor(feat: WindowFeatures, state: PhysicalState, nominal_f: float | None) -> bool:
    """The window's fit is of the capacitor: its C within a factor 1.5 of what the state has
    (its commissioning C and non-thermal change; the descriptor's before it has one), and
    not rejected by the state as no capacitor at all (a broken wire, a short; a step of C it
    took, a depolarisation, is a capacitor still). A slow drive's single ramp, where the
    fit's offset takes the capacitive current, is none. A commissioning C far from the
    descriptor's (a factor 3) is no reference."""
    c = float(feat.capacitance_f or 0.0)
    base = state.baseline_capacitance_f
    if not base or (nominal_f and not nominal_f / 3.0 < base < 3.0 * nominal_f):
        ref = nominal_f
    else:
        ref = base * (1.0 + state.cap_nonthermal_frac)
    if c <= 0 or (ref and not ref / 1.5 <= c <= 1.5 * ref):
        return False
    return not (state.temp_implausible and state.cap_innovation_z is None)


def _good(feat: WindowFeatures) -> bool:
    """A window whose fit reads the capacitor's losses: driven, steady, no drop-out, a fit
    that explains the current."""
    return (bool(feat.drive_on) and feat.dropout_count == 0 and feat.drive_steady != 0.0
            and feat.fit_residual_rel is not None and feat.fit_residual_rel < 0.5)


class StepTest:
    """The one-step test of the conductance (module docstring), on a short history of good
    windows: rows [t_ns, G, C, C·rms(dV/dt)/rms(V), amplitude, frequency, shape]."""

    def __init__(self, cfg: dict[str, Any]):
        self.frac, self.trend_ratio = float(cfg["step_frac"]), float(cfg["step_trend_ratio"])

    @staticmethod
    def _at(hist: list[list[float]], t_ns: int, ages: tuple[float, float]) -> list[float] | None:
        """The youngest row whose age lies within ``ages`` [s]."""
        for row in reversed(hist):
            age = (t_ns - row[0]) / 1e9
            if ages[0] <= age <= ages[1]:
                return row
        return None

    @staticmethod
    def _same_drive(a: list[float], b: list[float]) -> bool:
        return (abs(a[4] / b[4] - 1.0) < 0.05 and abs(a[5] / b[5] - 1.0) < 0.05 if a[5] and b[5] else a[5] == b[5]) \
            and abs(a[6] - b[6]) < 0.03

    def __call__(self, hist: list[list[float]], now: list[float]) -> bool:
        ref = self._at(hist, int(now[0]), STEP_AGES_S[0])
        if ref is None or not self._same_drive(ref, now):
            return False
        before = self._at(hist, int(now[0]), STEP_AGES_S[1])
        trend = max(ref[1] - before[1], 0.0) if before is not None else 0.0
        g = np.array([r[1] for r in hist[-9:]])
        scatter = 1.4826 * float(np.median(np.abs(np.diff(g)))) / math.sqrt(2) if g.size >= 5 else 0.0
        jump = now[1] - ref[1]
        per_conductance = ref[2] * now[3] / now[2]   # the reference's C, the present drive
        return jump >= self.frac * per_conductance and jump > self.trend_ratio * trend and jump > 5.0 * scatter


class InsulationStage:
    """Pipeline stage ``insulation``: the :class:`Insulation` product of each window.

    The keys of ``[models.insulation]`` (each default in parentheses).

    Parameters
    ----------
    learn_windows
        Good windows whose median is a reading's commissioning baseline (6).
    median_windows
        Good windows whose median is a reading's level (5).
    dc_bias_frac
        The DC path needs |V̄| above this fraction of Vpp (0.2).
    significance_sigma
        A DC level counts beyond this many standard errors of one window (3).
    leak_halving_c
        °C of rise that halve a leakage's resistance (10; 0: no temperature correction).
    offset_max_v
        The drive-off offset is learned while |median V| is under this (1.0 V).
    step_frac
        A resistive step carries at least this fraction of the capacitive current (0.1).
    step_trend_ratio
        ... and rose this many times faster than over the second before (3).

    References
    ----------
    Thesis ch. 7.1 item 2, dielectric breakdown; docs/physics.md, insulation decay.
    """

    name = "insulation"
    requires = (WindowFeatures, PhysicalState)
    provides = Insulation

    def __init__(self, ctx: Any = None):
        self.cfg = {**DEFAULTS, **(ctx.section("insulation") if ctx is not None else {})}
        self.st = InsulationState()
        self.step = StepTest(self.cfg)

    def _offset(self, v: np.ndarray, i: np.ndarray, feat: WindowFeatures) -> None:
        """The current sensor's offset, learned while the drive is off (V near 0)."""
        if feat.drive_present or v.size < 16 or not np.all(np.isfinite(i)):
            return
        if abs(float(np.median(v))) >= self.cfg["offset_max_v"]:
            return     # a DC hold drives a leakage current: no offset
        med = float(np.median(i))
        self.st.i_offset_a = med if self.st.i_offset_a is None else 0.9 * self.st.i_offset_a + 0.1 * med

    def _dc(self, v, i, fs, feat: WindowFeatures, state: PhysicalState) -> tuple:
        """(g_dc level, its σ, decades) with a DC bias, else Nones."""
        got = dc_current(v, i, fs, feat)
        if got is None or abs(got[2]) <= self.cfg["dc_bias_frac"] * float(feat.vpp_v or 0.0):
            return None, None, None
        i_dc, i_sigma, vbar = got
        g, sigma = (i_dc - (self.st.i_offset_a or 0.0)) / vbar, i_sigma / abs(vbar)
        halving = float(self.cfg["leak_halving_c"])
        to_ref = 2.0 ** (-state.temp_rise_c / halving) if halving > 0 else 1.0
        floor = self.cfg["significance_sigma"] * sigma
        level, decades = self.st.dc.update(g * to_ref, self.cfg["learn_windows"], self.cfg["median_windows"],
                                           floor=floor * to_ref)
        self.st.dc_raw = (self.st.dc_raw + [g])[-int(self.cfg["median_windows"]):]
        if decades is not None and level <= floor * to_ref:
            decades = 0.0                  # not significant: a smaller bias widens the noise, not the leak
        return statistics.median(self.st.dc_raw), sigma, max(decades, 0.0) if decades is not None else None

    def process(self, window: Any, inputs: Any, ctx: Any) -> Insulation:
        feat, state = inputs[WindowFeatures], inputs[PhysicalState]
        v, i, fs = window.channels["voltage"], window.channels["current"], window.sample_rate_hz
        finite = bool(np.all(np.isfinite(v)) and np.all(np.isfinite(i)))
        if finite:
            self._offset(v, i, feat)
        offset = self.st.i_offset_a
        if not finite or feat.fit is None or not _capacitor(feat, state, ctx.descriptor.capacitance_f if ctx else None):
            return Insulation(None, None, None, None, None, None, None, None, 0.0, offset)
        ratios = _rms_ratios(v, fs)
        resistive = feat.conductance_s * ratios[0] / feat.capacitance_f if ratios else None
        if not _good(feat):
            return Insulation(None, None, None, None, None, None, None, resistive, 0.0, offset)
        ac_level = ac_dec = ac_sigma = None
        if feat.tan_delta is not None and feat.n_cycles >= 1:
            ac_level, ac_dec = self.st.ac.update(feat.tan_delta, self.cfg["learn_windows"], self.cfg["median_windows"])
            ac_sigma = self.st.ac.spread()
        g_dc, g_sigma, dc_dec = self._dc(v, i, fs, feat, state)
        stepped = self._step(window.end_ns, feat, ratios[1] if ratios else None)
        decs = [d for d in (ac_dec, dc_dec) if d is not None]
        return Insulation(ac_level, ac_sigma, g_dc, g_sigma, ac_dec, dc_dec, max(decs) if decs else None,
                          resistive, 1.0 if stepped else 0.0, offset)

    def _step(self, t_ns: int, feat: WindowFeatures, ratio: float | None) -> bool:
        """The step test on this window, then the window into the history."""
        if not ratio:
            return False
        now = [float(t_ns), float(feat.conductance_s), float(feat.capacitance_f),
               float(feat.capacitance_f) / ratio, float(feat.v_amp_v or feat.vpp_v or 0.0),
               float(feat.drive_hz or 0.0), float(feat.shape_factor or 0.0)]
        if not now[4]:
            return False
        stepped = self.step(self.st.hist, now)
        self.st.hist = [r for r in self.st.hist if (t_ns - r[0]) / 1e9 <= 6.0][-11:] + [now]
        return stepped

    def to_dict(self) -> dict[str, Any]:
        return asdict(self.st)

    def load(self, state: dict[str, Any]) -> None:
        self.st = InsulationState.from_dict(state)
