"""The faults stage: the thesis' fault signals (ch. 7.1), read from the physical state.

The thesis names the faults the current reveals and builds none: a broken wire (no
current whatever the voltage), a dielectric breakdown (a current far above the capacitive
one), a depolarised actuator (an almost normal V-I relation but no motion). Each becomes
a per-window signal that a rule in ``rules/defaults.toml`` thresholds, measured against
what the state (:mod:`piezowatch.models.state`) expects of a healthy capacitor:

- ``capacitance_expected_f``: the state's capacitance at this window's drive and
  temperature: its commissioning C times ``(1 + α·rise)``, its non-thermal change
  ``e^u`` and its amplitude dependence (``1 + b·A`` over the same at commissioning);
  the descriptor's ``capacitance_f`` until the state has a plausible baseline.
- ``current_ratio``: rms of the measured current (mains pickup and offset removed, its
  noise power taken off) over rms of ``C_exp·dV/dt`` (dV/dt's own noise power taken
  off): ~1 healthy whatever the amplitude, frequency or waveform; ~0 for a broken wire;
  >> 1 for a breakdown. None when the expectation is below ``snr_min`` noise sigmas.
- ``dropouts_10s``: the current's drop-outs the features found (an intermittent wire),
  counted over the last ``dropout_window_s`` of event time, in windows whose current is
  otherwise a capacitor's (``current_ratio`` and the fitted C within a factor 2 of the
  expectation); one running across a window boundary counts once.
- ``sensor_fault`` (bit code, :mod:`piezowatch.models.sensor_checks`): 1 a channel stuck
  while the voltage swings, 2 a channel on a rail, 4 non-finite samples.
- ``driver_saturated``: the current flat at the driver's limit ``driver_current_limit_a``
  (config or descriptor) over more than ``saturation_frac`` of the window.
- ``reverse_field_ratio``: the most negative voltage over ``coercive_voltage_v`` (config
  or descriptor); None without one.
- ``capacitance_step``: 1.0 while C holds a non-thermal step down (the state's
  ``cap_step_frac`` at or below ``cap_step_threshold_frac``, not taken back by half)
  and the current is otherwise normal: ``current_ratio`` within [``normal_ratio_min``,
  ``normal_ratio_max``], no drop-out and no resistive step within ``dropout_window_s``.
  With V and I only, it is the evidence of a depolarisation (the stroke cannot be seen);
  with a displacement channel the stroke per charge tells, and it is 0. A step that
  straddles a session start (wear shows at a cold start) is read from the start.
- ``fault_active``: 1.0 when this window's current is no healthy capacitor's (no current,
  a breakdown's, a drop-out, a sensor or driver fault): what learns from healthy windows
  should not learn from it.

Config: ``[models.faults]``, the parameters of :class:`FaultsStage`.

>>> fs = 20_000.0; t = np.arange(10_000) / fs
>>> v = 100 + 100 * np.sin(2 * np.pi * 100 * t)
>>> i = 2.5e-6 * np.gradient(v, 1 / fs) + 2e-4 * np.random.default_rng(0).standard_normal(t.size)
>>> cur = clean_current(v, i, fs, window_features(v, i, fs), 2.5e-6)
>>> round(current_ratio(cur, 2.5e-6, fs), 3)                            # healthy
1.0
>>> i_cut = 2e-4 * np.random.default_rng(1).standard_normal(t.size)     # wire cut: noise only
>>> current_ratio(clean_current(v, i_cut, fs, window_features(v, i_cut, fs), 2.5e-6), 2.5e-6, fs) < 0.05
True
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from piezowatch.models.features import WindowFeatures, window_features  # noqa: F401 (doctest)
from piezowatch.models.insulation import Insulation
from piezowatch.models.robust import mad_sigma, runs, white_sigma
from piezowatch.models.sensor_checks import flat_at_limit, sensor_code
from piezowatch.models.state import PhysicalState
from piezowatch.models.stroke import Stroke
from piezowatch.monitor.stages import Product

DEFAULTS: dict[str, Any] = {"snr_min": 5.0, "dropout_window_s": 10.0, "driver_current_limit_a": None,
                            "coercive_voltage_v": None, "saturation_frac": 0.15, "rail_frac": 0.01,
                            "cap_step_threshold_frac": -0.01, "normal_ratio_min": 0.7, "normal_ratio_max": 1.4}
BROKEN_RATIO, BREAKDOWN_RATIO = 0.4, 3.0    # fault_active: a current no capacitor carries
SPIKE_MAX_S, SPIKE_MAX_FRAC = 0.005, 0.05   # bursts: shorter than this, and rare


@dataclass(frozen=True)
class FaultSignals(Product):
    capacitance_expected_f: float | None
    current_ratio: float | None
    dropouts_10s: float
    sensor_fault: float
    driver_saturated: float
    reverse_field_ratio: float | None
    capacitance_step: float
    fault_active: float


@dataclass
class FaultsState:
    """Everything the stage carries between windows (JSON-serialisable)."""

    amp_ref_v: float | None = None           # drive amplitude when the state's baseline was taken
    baseline_t_ns: int | None = None
    dropout_t_ns: list[int] = field(default_factory=list)
    in_dropout: bool = False                 # the last window ended inside a drop-out
    step_base: float | None = None           # e^u before the capacitance step held
    restart_t_ns: int | None = None          # the last session start, and e^u then
    restart_level: float = 1.0
    resistive_t_ns: int | None = None        # the last resistive step


def expected_capacitance(state: PhysicalState, amp_v: float | None, alpha_per_c: float,
                         amp_ref_v: float | None, nominal_f: float | None) -> float | None:
    """C_exp of the module docstring [F], or None when nothing says what C should be."""
    c0 = state.baseline_capacitance_f
    if not c0 or (nominal_f and not 0.3 * nominal_f < c0 < 3.0 * nominal_f):
        return nominal_f * (1.0 + alpha_per_c * state.temp_rise_c) if nominal_f else None
    b = state.cap_amp_coeff_per_v
    amp = (1.0 + b * amp_v) / (1.0 + b * amp_ref_v) if amp_v and amp_ref_v else 1.0
    return c0 * (1.0 + alpha_per_c * state.temp_rise_c) * (1.0 + state.cap_nonthermal_frac) * amp


@dataclass(frozen=True)
class CleanCurrent:
    """A window's current made comparable with ``C·dV/dt`` (interior samples): smoothed by
    the fit's 3-tap kernel (its response on the signal matches the central difference on
    V; it halves white noise's power), less the mains pickup and the offset."""

    meas: np.ndarray      # the current [A]
    dv: np.ndarray        # dV/dt [V/s], central differences
    keep: np.ndarray      # the samples compared (bool)
    noise_a: float        # the raw current's white noise σ [A]
    v_noise_v: float      # the voltage's [V]


def _spikes(meas: np.ndarray, expected: np.ndarray, noise: float, fs: float) -> np.ndarray:
    """Samples of a short burst of current beyond the expectation where no fit says what the
    current should be (a slow drive's ramp): runs shorter than ``SPIKE_MAX_S`` where the
    current exceeds twice the expected one by 6 noise sigmas (an impact's charge pulse,
    the recharge at a loose contact's reconnection). Bursts are rare: when the excess
    covers more than ``SPIKE_MAX_FRAC`` of the window it is the current itself (a
    breakdown's, every half cycle), and nothing is left out."""
    over = np.abs(meas) > 2.0 * np.abs(expected) + 6.0 * noise
    if not over.any() or over.mean() > SPIKE_MAX_FRAC:
        return np.zeros(meas.size, bool)
    starts, ends = runs(over)
    short = (ends - starts) < max(3, int(SPIKE_MAX_S * fs))
    out = np.zeros(meas.size, bool)
    for a, b in zip(starts[short], ends[short]):
        out[max(a - 2, 0):b + 2] = True
    return out


def clean_current(v: np.ndarray, i: np.ndarray, fs: float, feat: WindowFeatures, c_expected_f: float,
                  offset_a: float | None = None, noise_a: float | None = None) -> CleanCurrent:
    """:class:`CleanCurrent` of one window.

    With a fit whose C is within a factor 2 of the expectation, its pickup and ``I0`` are
    taken off and the samples it used are compared (spikes, drop-outs and waveform corners
    left out). Otherwise (no capacitor on the wire as the fit saw it: a broken wire; no fit:
    a slow drive's single ramp) the offset is ``offset_a``, the current with the drive off
    (0 when not known), and only short bursts are left out (:func:`_spikes`). A window of
    one ramp takes ``offset_a`` too: there dV/dt is nearly constant, and the fit's offset
    holds the capacitive current.
    """
    fit = feat.fit
    if fit is not None and not (0.5 * c_expected_f <= float(fit.c_f or 0.0) <= 2.0 * c_expected_f
                                and fit.mains.size == v.size - 2 and fit.used.size == v.size - 2):
        fit = None
    dv = (v[2:] - v[:-2]) * (0.5 * fs)
    # the current's white noise: its slopes (a resistive path's ramps) are none
    noise = white_sigma(i) if noise_a is None else noise_a
    meas = (i[:-2] + 4.0 * i[1:-1] + i[2:]) * (1.0 / 6.0)
    one_ramp = abs(float(np.mean(dv))) >= 0.5 * math.sqrt(float(dv @ dv) / max(dv.size, 1))
    if fit is not None:
        meas = meas - fit.mains
    meas = meas - (float(offset_a or 0.0) if one_ramp or fit is None else float(fit.i0_a or 0.0))
    if fit is not None:
        return CleanCurrent(meas, dv, fit.used, noise, fit.v_noise_v)
    v_noise = mad_sigma(np.diff(v[:8192], 2), 0.0) / math.sqrt(6.0)
    return CleanCurrent(meas, dv, ~_spikes(meas, c_expected_f * dv, noise, fs), noise, v_noise)


def current_ratio(cur: CleanCurrent, c_expected_f: float, fs: float, snr_min: float = 5.0) -> float | None:
    """rms measured current over rms ``C_exp·dV/dt`` over the compared samples, both noise
    powers taken off; None below ``snr_min`` noise sigmas of expectation."""
    dv, meas = cur.dv[cur.keep], cur.meas[cur.keep]
    if dv.size < 8:
        return None
    exp_rms = c_expected_f * math.sqrt(max(float(dv @ dv) / dv.size - 0.5 * (cur.v_noise_v * fs) ** 2, 0.0))
    if not exp_rms > snr_min * cur.noise_a:
        return None
    ms = max(float(meas @ meas) / meas.size - 0.5 * cur.noise_a ** 2, 0.0)
    return math.sqrt(ms) / exp_rms


def _silence(cur: CleanCurrent, expected: np.ndarray, a: int, b: int, big: float) -> bool:
    """Whether samples [a, b) of the window (interior index a − 1 on) are a drop-out: at 5
    or more of them the capacitor should carry a large current (above ``big``), and there
    the measured one is under a fifth of it (the median)."""
    e, m = np.abs(expected[a - 1:b - 1]), np.abs(cur.meas[a - 1:b - 1])
    loud = e > big
    return int(loud.sum()) >= 5 and float(np.median(m[loud])) < 0.2 * float(np.median(e[loud]))


def window_dropouts(feat: WindowFeatures, cur: CleanCurrent, c_expected_f: float, fs: float, t0_ns: int,
                    continued: bool) -> tuple[list[int], bool]:
    """Event times of the drop-outs that start in this window, and whether it ends in one.

    A drop-out of the features is taken where the current is silence as a contact that
    opens leaves it: gone where ``C_exp·dV/dt`` is large (:func:`_silence`); a span over
    a waveform's flat top, where no current flows anyway, or where a resistive path's
    current cancels the capacitive one for a moment, is none. Spans a few ms apart are one
    silence. ``continued``: the window before ended inside a drop-out, so one starting at
    this window's first samples is that one still.
    """
    fit = feat.fit
    if fit is None or fit.dropout_starts.size == 0:
        return [], False
    n = cur.meas.size + 2
    margin = max(2, int(0.005 * fs))
    expected = c_expected_f * cur.dv
    big = max(5.0 * cur.noise_a, 0.25 * math.sqrt(float(expected @ expected) / expected.size))
    spans: list[tuple[int, int]] = []
    for a, b in zip(fit.dropout_starts.tolist(), fit.dropout_ends.tolist()):
        if not _silence(cur, expected, a, b, big):
            continue
        if spans and a - spans[-1][1] <= margin:      # one silence the fit split at a sample
            spans[-1] = (spans[-1][0], b)
        else:
            spans.append((a, b))
    if not spans:
        return [], False
    reaches_end = bool(spans[-1][1] >= n - 1 - margin)
    if continued and spans[0][0] <= 1 + margin:
        spans = spans[1:]
    return [t0_ns + int(round(a * 1e9 / fs)) for a, _ in spans], reaches_end


class FaultsStage:
    """Pipeline stage ``faults``: the :class:`FaultSignals` of each window.

    The keys of ``[models.faults]`` (each default in parentheses).

    Parameters
    ----------
    snr_min
        ``current_ratio`` is None below this many noise sigmas of expected current (5).
    dropout_window_s
        Event time over which drop-outs are counted, and a resistive step remembered (10 s).
    driver_current_limit_a
        The driver's current limit (None: the descriptor's extra field, else no check).
    coercive_voltage_v
        The reverse voltage that depolarises (None: the descriptor's, else no ratio).
    saturation_frac
        ``driver_saturated`` beyond this fraction of the window at the limit (0.15).
    rail_frac
        A channel is on a rail beyond this fraction of its samples there (0.01).
    cap_step_threshold_frac
        The non-thermal step of C that counts as ``capacitance_step`` (−0.01).
    normal_ratio_min, normal_ratio_max
        A normal current's ``current_ratio`` band (0.7, 1.4).

    References
    ----------
    Thesis ch. 7.1: broken wire, dielectric breakdown, depolarisation.
    """

    name = "faults"
    requires = (WindowFeatures, PhysicalState, Insulation, Stroke)
    provides = FaultSignals

    def __init__(self, ctx: Any = None):
        self.cfg = {**DEFAULTS, **(ctx.section("faults") if ctx is not None else {})}
        self.state_cfg = ctx.section("state") if ctx is not None else {}
        self.st = FaultsState()

    def _setting(self, key: str, ctx: Any) -> float | None:
        value = self.cfg.get(key)
        if value is None and ctx is not None:
            value = ctx.descriptor.extra.get(key)
        return float(value) if isinstance(value, (int, float)) and value > 0 else None

    def _expected(self, feat: WindowFeatures, state: PhysicalState, ctx: Any) -> float | None:
        amp = feat.v_amp_v or feat.vpp_v
        if state.baseline_t_ns is not None and state.baseline_t_ns != self.st.baseline_t_ns:
            self.st.baseline_t_ns, self.st.amp_ref_v = state.baseline_t_ns, amp
        d = ctx.descriptor
        alpha = float(self.state_cfg.get("cap_temp_coeff_per_c", d.ipp_temp_coeff_per_c) or 0.0)
        return expected_capacitance(state, amp, alpha, self.st.amp_ref_v, d.capacitance_f)

    def _dropouts(self, window: Any, feat: WindowFeatures, cur: CleanCurrent | None, c_exp: float | None,
                  ratio: float | None) -> int:
        """This window's drop-outs into the count over the last ``dropout_window_s``; how many
        it added. A window's count only when its current is a capacitor's otherwise
        (``current_ratio`` and the fitted C within a factor 2 of the expectation): drop-outs
        of tens of ms barely move it, where a broken wire or a breakdown moves it wholesale
        (and the fit's drop-outs mean nothing there)."""
        new, self.st.in_dropout = [], False
        if (cur is not None and c_exp and ratio is not None and 0.5 <= ratio <= 2.0
                and 0.5 * c_exp <= float(feat.capacitance_f or 0.0) <= 2.0 * c_exp):
            new, self.st.in_dropout = window_dropouts(feat, cur, c_exp, window.sample_rate_hz, window.t0_ns,
                                                      self.st.in_dropout)
        horizon = window.end_ns - int(self.cfg["dropout_window_s"] * 1e9)
        self.st.dropout_t_ns = [t for t in self.st.dropout_t_ns + new if t > horizon]
        return len(new)

    def _step(self, end_ns: int, state: PhysicalState, normal: bool, stroke_seen: bool) -> float:
        """capacitance_step (module docstring): a latch on the state's non-thermal C."""
        level = 1.0 + state.cap_nonthermal_frac
        thr = float(self.cfg["cap_step_threshold_frac"])
        if state.cold_start or state.warm_restart:
            self.st.restart_t_ns, self.st.restart_level = int(end_ns), level
        step = state.cap_step_frac
        if self.st.restart_t_ns is not None and end_ns - self.st.restart_t_ns <= float(
                self.state_cfg.get("step_window_s", 30.0)) * 1e9:
            step = max(step, level / self.st.restart_level - 1.0)
        if self.st.step_base is not None and level / self.st.step_base - 1.0 >= 0.5 * thr:
            self.st.step_base = None                       # C came back: no step holds
        if self.st.step_base is None and step <= thr and normal and not stroke_seen:
            self.st.step_base = level / (1.0 + step)
        return 1.0 if self.st.step_base is not None and normal and not stroke_seen else 0.0

    def _normal(self, end_ns: int, ratio: float | None, ins: Insulation, feat: WindowFeatures) -> bool:
        """The current otherwise a healthy capacitor's: the expectation met, no drop-out and
        no resistive step within ``dropout_window_s``."""
        if ins.resistive_step:
            self.st.resistive_t_ns = int(end_ns)
        recent = self.st.resistive_t_ns is not None and end_ns - self.st.resistive_t_ns <= self.cfg["dropout_window_s"] * 1e9
        return (ratio is not None and self.cfg["normal_ratio_min"] <= ratio <= self.cfg["normal_ratio_max"]
                and not self.st.dropout_t_ns and not recent and bool(feat.drive_on))

    def _driver(self, v: np.ndarray, i: np.ndarray, feat: WindowFeatures, ctx: Any) -> tuple[float, float | None]:
        """(driver_saturated, reverse_field_ratio) of a window of finite samples."""
        lim = self._setting("driver_current_limit_a", ctx)
        saturated = 1.0 if lim and flat_at_limit(i, feat.fit, lim) > self.cfg["saturation_frac"] else 0.0
        coercive = self._setting("coercive_voltage_v", ctx)
        return saturated, max(0.0, -float(np.min(v))) / coercive if coercive and v.size else None

    def process(self, window: Any, inputs: Any, ctx: Any) -> FaultSignals:
        feat, state, ins = inputs[WindowFeatures], inputs[PhysicalState], inputs[Insulation]
        ch, fs = window.channels, window.sample_rate_hz
        v, i = ch["voltage"], ch["current"]
        noise = white_sigma(i[np.isfinite(i)])
        code = sensor_code(ch, bool(feat.drive_present), feat.fit, noise, float(self.cfg["rail_frac"]))
        c_exp = self._expected(feat, state, ctx)
        cur = ratio = None
        if not code & 4 and feat.drive_present and c_exp and v.size >= 16:
            cur = clean_current(v, i, fs, feat, c_exp, ins.current_offset_a, noise)
            ratio = current_ratio(cur, c_exp, fs, float(self.cfg["snr_min"]))
        new = self._dropouts(window, feat, cur, c_exp, ratio)
        normal = self._normal(window.end_ns, ratio, ins, feat)
        step = self._step(window.end_ns, state, normal, inputs[Stroke].stroke_per_charge_m_per_c is not None)
        saturated, reverse = self._driver(v, i, feat, ctx) if not code & 4 else (0.0, None)
        active = (code or saturated or new or ins.resistive_step
                  or (ratio is not None and not BROKEN_RATIO <= ratio <= BREAKDOWN_RATIO))
        return FaultSignals(c_exp, ratio, float(len(self.st.dropout_t_ns)), float(code), saturated, reverse, step,
                            1.0 if active else 0.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self.st)

    def load(self, state: dict[str, Any]) -> None:
        self.st = FaultsState(**state)
