"""Which record key becomes which Prometheus metric: the declared table of ``/metrics``.

Every numeric key of a window record is one of:

* an **estimate** (:data:`ESTIMATES`): exported as ``piezowatch_actuator_<name>``
  with ``site`` and ``actuator`` labels, the name in Prometheus' conventions: base
  units spelled out at the end (``_celsius``, ``_amperes``, ``_farads``, ``_volts``,
  ``_hertz``, ``_watts``, ``_seconds``, ``_siemens``; dimensionless quotients
  ``_ratio``), counters ending in ``_total``. Record keys carry the project's short
  unit suffixes, and ``_s`` is siemens in a conductance and seconds elsewhere, so
  each key is mapped here by hand, never by rewriting its suffix;
* a **limit** (:data:`LIMITS`): a descriptor value the record repeats, exported
  under its own name so dashboards and rules can draw and compare it, never as an
  estimate;
* the **uncertainty of an estimate**: ``<stem>_sigma_<unit>`` or ``<key>_sigma``
  for a key ``<stem>_<unit>`` / ``<key>`` of the table, exported as the estimate's
  name with ``_sigma`` before its unit (``temp_rise_sigma_c`` ->
  ``piezowatch_actuator_temperature_rise_sigma_celsius``), see :func:`sigma_of`;
* **bookkeeping** (:data:`BOOKKEEPING`): times, sequence numbers, flags of the
  record's own, not exported.

A numeric key that is none of these is not exported and is logged once;
``tests/test_metric_names.py`` runs the pipeline over faulted simulated actuators
and fails naming every such key, so a new or renamed estimator key is mapped here
before it ships. docs/metrics.md is generated from this table (``python -m
piezowatch.monitor.metric_names``) and holds the migration from the old names.

>>> metric_for("temp_rise_c").name, metric_for("conductance_s").name, metric_for("thermal_tau_s").name
('piezowatch_actuator_temperature_rise_celsius', 'piezowatch_actuator_conductance_siemens', 'piezowatch_actuator_thermal_time_constant_seconds')
>>> metric_for("temp_rise_sigma_c").name, metric_for("current_ratio_sigma").name
('piezowatch_actuator_temperature_rise_sigma_celsius', 'piezowatch_actuator_current_sigma_ratio')
>>> metric_for("impacts_total").kind, metric_for("t_ns"), metric_for("no_such_key_c")
('counter', None, None)
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

PREFIX = "piezowatch_actuator_"
# Unit suffixes a name may end in: Prometheus' base units, quotients of them, and
# the dimensionless ones; "" marks a flag (0/1), a bit code or a count of things.
UNITS = ("celsius", "amperes", "farads", "volts", "hertz", "watts", "seconds", "siemens", "ratio",
         "decades", "coulombs", "meters", "ratio_per_second", "meters_per_coulomb", "meters_per_volt", "celsius_per_watt", "per_volt", "per_celsius")
# The project's own short suffixes, which no exported name may end in.
LEGACY_SUFFIXES = ("_c", "_a", "_f", "_v", "_hz", "_w", "_s", "_ns", "_frac", "_rel", "_per_c", "_per_v",
                   "_m_per_c", "_m_per_v", "_c_per_w")


@dataclass(frozen=True)
class Metric:
    """One exported family: full ``name``, its ``unit`` suffix ("" for flags and counts),
    ``help`` text, ``kind`` (gauge | counter), ``scale`` applied to the record value
    (1e-9 for a time in ns exported in seconds)."""

    name: str
    unit: str
    help: str
    kind: str = "gauge"
    scale: float = 1.0


def _m(stem: str, unit: str, help: str, kind: str = "gauge", scale: float = 1.0) -> Metric:
    tail = "_total" if kind == "counter" else ""
    return Metric(PREFIX + stem + (f"_{unit}" if unit else "") + tail, unit, help, kind, scale)


ESTIMATES: dict[str, Metric] = {
    # features (models/features.py)
    "drive_on": _m("drive_on", "", "1 while the drive runs (the window holds drive cycles), else 0"),
    "drive_steady": _m("drive_steady", "", "1 while amplitude, frequency and waveform hold steady over the window"),
    "drive_hz": _m("drive_frequency", "hertz", "Drive frequency"),
    "n_cycles": _m("window_drive_cycles", "", "Drive cycles in the window"),
    "n_samples": _m("window_samples", "", "Samples per channel in the window"),
    "vpp_v": _m("voltage_peak_to_peak", "volts", "Drive voltage, peak to peak per cycle"),
    "shape_factor": _m("drive_shape_factor", "ratio", "Waveform: ac rms over half the peak-to-peak voltage"),
    "ipp_a": _m("current_peak_to_peak", "amperes", "Drive current, peak to peak per cycle"),
    "capacitance_f": _m("capacitance", "farads", "Effective capacitance of the fit i = C dV/dt + G V + I0"),
    "conductance_s": _m("conductance", "siemens", "Parallel conductance of the same fit"),
    "i_offset_a": _m("current_offset", "amperes", "Current offset I0 of the fit"),
    "tan_delta": _m("loss_tangent", "ratio", "Loss tangent G/(omega C) at the drive frequency"),
    "loss_power_w": _m("loss_power", "watts", "Power dissipated in the actuator"),
    "v_mean_v": _m("voltage_mean", "volts", "Mean drive voltage (DC bias)"),
    "mains_a": _m("mains_pickup", "amperes", "Amplitude of the mains pickup removed from the current"),
    "v_amp_v": _m("voltage_amplitude", "volts", "Drive amplitude the fit's C is read at (half the swing)"),
    "qpp_c": _m("charge_peak_to_peak", "coulombs", "Charge swing per cycle, the integral of the current"),
    "dropout_s": _m("window_dropout", "seconds", "Time of the window the current dropped out"),
    "fit_residual_rel": _m("fit_residual", "ratio", "RMS residual of the capacitor fit over the RMS current"),
    # the physical state and thermal model (models/state.py, models/thermal.py)
    "temp_c": _m("temperature", "celsius", "Estimated temperature: ambient plus the rise"),
    "temp_rise_c": _m("temperature_rise", "celsius", "Estimated temperature rise above ambient"),
    "temp_rise_thesis_c": _m("temperature_rise_thesis", "celsius", "Rise by the thesis' Ipp formula"),
    "temp_measured": _m("temperature_measured", "", "1 when the window measured the temperature, 0 when it was predicted"),
    "temp_implausible": _m("temperature_implausible", "", "1 when the fitted capacitance meant no plausible temperature"),
    "cold_start": _m("cold_start", "", "1 in the first measured window of a drive that started cold"),
    "warm_restart": _m("warm_restart", "", "1 when the drive restarted warm"),
    "baseline_capacitance_f": _m("baseline_capacitance", "farads", "Capacitance of the last cold-start baseline"),
    "baseline_t_ns": _m("baseline_timestamp", "seconds", "Event time of the last cold-start baseline", scale=1e-9),
    "cap_amp_coeff_per_v": _m("capacitance_amplitude_coefficient", "per_volt",
                              "Identified amplitude dependence b of C = C0 (1 + b Vpp)"),
    "cap_nonthermal_frac": _m("capacitance_nonthermal_change", "ratio",
                              "Change of C since commissioning that temperature and drive do not explain"),
    "cap_step_frac": _m("capacitance_step_size", "ratio", "Size of the last non-thermal step of C (depolarisation)"),
    "cap_innovation_z": _m("capacitance_innovation", "", "The window's C against the state's prediction, in sigmas"),
    "wear_reading": _m("wear_reading", "", "1 in the window that took a cold-start wear reading"),
    "thermal_tau_s": _m("thermal_time_constant", "seconds", "Identified thermal time constant"),
    "thermal_resistance_c_per_w": _m("thermal_resistance", "celsius_per_watt", "Identified thermal resistance"),
    "predicted_steady_temp_c": _m("predicted_steady_temperature", "celsius", "Temperature the thermal model settles at"),
    "time_to_max_temp_s": _m("time_to_max_temperature", "seconds", "Predicted time until max_temp_c is reached"),
    "overheat_predicted": _m("overheat_predicted", "", "1 when max_temp_c is predicted within the horizon"),
    "curie_margin_c": _m("curie_margin", "celsius", "Margin to the linear limit (Curie temperature - 50 C)"),
    # fault signals (models/insulation.py, models/stroke.py, models/faults.py)
    "drive_present": _m("drive_present", "", "1 when the voltage swings at least drive_min_vpp_v"),
    "current_noise_a": _m("current_noise", "amperes", "Robust noise of the current residual"),
    "capacitance_expected_f": _m("capacitance_expected", "farads",
                                 "Capacitance the state expects at this drive and temperature"),
    "current_ratio": _m("current", "ratio", "RMS current over its capacitive expectation (~1 healthy, ~0 broken wire)"),
    "resistive_ratio": _m("resistive_current", "ratio", "In-phase current over the capacitive one"),
    "resistive_step": _m("resistive_step", "", "1 when the resistive current jumped in one step (a breakdown path)"),
    "current_offset_a": _m("drive_off_current", "amperes", "The current with the drive off (the sensor's offset)"),
    "capacitance_step": _m("capacitance_step", "",
                           "1 while a non-thermal step of C holds with a normal current (depolarisation evidence)"),
    "fault_active": _m("fault_active", "", "1 when the window's current is no healthy capacitor's"),
    "loss_tangent": _m("diagnostics_loss_tangent", "ratio", "Loss tangent G/(2 pi f C), its level over the last windows"),
    "insulation_ac_decades": _m("insulation_ac", "decades", "Rise of the loss tangent over its baseline, log10"),
    "dc_conductance_s": _m("dc_conductance", "siemens", "Leakage conductance under a DC bias"),
    "insulation_dc_decades": _m("insulation_dc", "decades", "Rise of the DC leakage over its baseline, log10"),
    "insulation_decades": _m("insulation_degradation", "decades", "Insulation degradation: the larger rise, log10"),
    "dropout_count": _m("window_dropouts", "", "Current drop-outs in the window"),
    "dropouts_10s": _m("recent_dropouts", "", "Current drop-outs over the last 10 s of event time"),
    "sensor_fault": _m("sensor_fault_code", "", "Sensor fault bits: 1 stuck, 2 on a rail, 4 non-finite samples"),
    "driver_saturated": _m("driver_saturated", "", "1 when the current is clipped at the driver's limit"),
    "stroke_per_charge_m_per_c": _m("stroke_per_charge", "meters_per_coulomb", "Stroke per charge"),
    "stroke_per_charge_ratio": _m("stroke_per_charge", "ratio", "Stroke per charge over its baseline (depolarisation)"),
    "stroke_per_volt_m_per_v": _m("stroke_per_volt", "meters_per_volt", "Stroke per volt"),
    # calibrated models (--params; models/displacement.py, models/dynamics.py)
    "disp_pp_est_m": _m("displacement_estimate_peak_to_peak", "meters",
                        "Displacement peak to peak over the window, estimated from V and I (calibrated)"),
    "disp_est_m": _m("displacement_estimate_mean", "meters", "Mean estimated displacement over the window"),
    "disp_est_valid": _m("displacement_estimate_valid", "",
                         "1 when the inputs are within the calibration's range, 0 outside it"),
    "resonance_hz": _m("resonance_frequency", "hertz", "Mechanical resonance f0 identified from V -> I"),
    "damping_ratio": _m("damping", "ratio", "Damping ratio of the identified resonance (> 1 over-damped)"),
    "resonance_gain_f": _m("resonance_static_capacitance", "farads", "Static gain V -> charge of the identified model"),
    "stroke_resonance_hz": _m("stroke_resonance_frequency", "hertz", "Resonance f0 identified from V -> displacement"),
    "stroke_damping_ratio": _m("stroke_damping", "ratio", "Damping ratio identified from V -> displacement"),
    "stroke_gain_m_per_v": _m("stroke_static_gain", "meters_per_volt", "Static gain V -> displacement of the model"),
    "resonance_shift_z": _m("resonance_shift", "", "Drift of f0 or damping from the baseline, in spreads"),
    "reverse_field_ratio": _m("reverse_field", "ratio", "Most negative voltage over the coercive voltage"),
    "wear_cap_drift_frac": _m("wear_capacitance_drift", "ratio", "Cold capacitance drift from commissioning"),
    "wear_stroke_drift_frac": _m("wear_stroke_drift", "ratio", "Cold stroke-per-volt drift from commissioning"),
    "wear_drift_frac": _m("wear_drift", "ratio", "Wear: the capacitance drift from commissioning, what the wear rule reads"),
    "wear_onset_ns": _m("wear_onset_timestamp", "seconds", "Event time the wear drift began (hinge fit)", scale=1e-9),
    "wear_readings": _m("wear_readings", "", "Cold-start wear readings taken"),
    "wear_rate_frac_per_s": _m("wear_rate", "ratio_per_second", "Slope of the capacitance's wear drift"),
    "wear_remaining_life_lo_s": _m("wear_remaining_life_low", "seconds", "Remaining life, lower end of its interval"),
    "wear_remaining_life_hi_s": _m("wear_remaining_life_high", "seconds", "Remaining life, upper end of its interval"),
    "wear_remaining_life_s": _m("wear_remaining_life", "seconds", "Projected time to the end-of-life drift"),
    # impacts (models/impacts.py)
    "impacts": _m("window_impacts", "", "Impacts detected in the window"),
    "impacts_total": _m("impacts", "", "Impacts detected since the actuator was first seen", kind="counter"),
    "impact_noise_a": _m("impact_noise", "amperes", "Noise of the impact detector's residual"),
    "impact_masked_s": _m("impact_masked", "seconds", "Time of the window not searched (drop-outs)"),
    # displacement from the current (models/current_displacement.py; with --params)
    "disp_pp_acm_m": _m("displacement_peak_to_peak_acm", "meters",
                        "Displacement peak to peak over the window, Actuator Current Model (thesis ch. 4)"),
    "disp_pp_plm_m": _m("displacement_peak_to_peak_plm", "meters",
                        "Displacement peak to peak over the window, Power Loss Model (thesis ch. 4)"),
    "disp_acm_valid": _m("displacement_acm_valid", "",
                         "1 while V and I are within the Actuator Current Model's calibration ranges"),
    # compensation (models/compensation.py)
    "amplitude_scale": _m("amplitude_scale", "ratio", "Commanded drive amplitude over nominal"),
    "comp_setpoint": _m("compensation_setpoint", "", "Compensation setpoint, in the units of its mode's variable"),
    "comp_measured": _m("compensation_measured", "", "Compensated variable as measured, units of the setpoint"),
    "comp_error": _m("compensation_error", "ratio", "Relative error of the compensated variable"),
    "comp_fallback": _m("compensation_fallback", "", "1 while compensation is in fallback"),
    "comp_disp_coeff_per_c": _m("compensation_displacement_coefficient", "per_celsius",
                                "Stroke temperature coefficient the model mode uses"),
    # rules (rules/engine.py)
    "alerts_firing": _m("alerts_firing", "", "Rules firing for the actuator"),
    "alerts_pending": _m("alerts_pending", "", "Rules pending for the actuator"),
}

LIMITS: dict[str, Metric] = {
    "max_temp_c": _m("max_temperature", "celsius", "Overheating limit max_temp_c (descriptor), not an estimate"),
    "linear_limit_c": _m("linear_limit_temperature", "celsius", "Curie temperature - 50 C (descriptor), not an estimate"),
}

BOOKKEEPING: dict[str, str] = {
    "t_ns": "the window's event time (piezowatch_last_window_timestamp_seconds)",
    "t0_ns": "the window's start", "end_ns": "the window's end",
    "complete": "whether the window was complete", "after_discontinuity": "first window after a gap",
    "comp_seq": "sequence number of the last command", "sample_rate_hz": "the driver's ADC setting, in every frame",
}

_SIGMA = re.compile(r"^(?P<stem>.+)_sigma(?P<unit>_[a-z_]+)?$")


def sigma_of(key: str) -> str | None:
    """The table key whose uncertainty ``key`` is: ``temp_rise_sigma_c`` -> ``temp_rise_c``,
    ``current_ratio_sigma`` -> ``current_ratio``; None if it is no such companion.

    >>> sigma_of("temp_rise_sigma_c"), sigma_of("temp_rise_c_sigma"), sigma_of("temp_rise_c")
    ('temp_rise_c', 'temp_rise_c', None)
    """
    m = _SIGMA.match(key)
    if not m:
        return None
    base = m.group("stem") + (m.group("unit") or "")
    return base if base in ESTIMATES else None


def _sigma_metric(base: Metric) -> Metric:
    stem = base.name[: len(base.name) - len(base.unit) - 1] if base.unit else base.name
    name = f"{stem}_sigma_{base.unit}" if base.unit else f"{stem}_sigma"
    return replace(base, name=name, help=f"Standard uncertainty (1 sigma) of: {base.help}", kind="gauge")


def metric_for(key: str) -> Metric | None:
    """The family a numeric record key is exported as; None for bookkeeping and unknown keys."""
    if key in ESTIMATES:
        return ESTIMATES[key]
    if key in LIMITS:
        return LIMITS[key]
    base = sigma_of(key)
    return _sigma_metric(ESTIMATES[base]) if base else None


def is_declared(key: str) -> bool:
    """Whether the table says what ``key`` is (exported or bookkeeping)."""
    return key in BOOKKEEPING or metric_for(key) is not None


def legacy_name(key: str) -> str:
    """The name ``key`` was exported as before this table (``piezowatch_actuator_<key>``)."""
    return PREFIX + re.sub(r"[^a-zA-Z0-9_]", "_", key)


def migration_markdown() -> str:
    """The migration table of docs/metrics.md: old name, new name, kind, help."""
    rows = ["| record key | old name | new name | kind | what |", "|---|---|---|---|---|"]
    for key, m in sorted({**ESTIMATES, **LIMITS}.items()):
        old = "(not exported)" if key.endswith("_ns") else f"`{legacy_name(key)}`"
        kind = "limit" if key in LIMITS else m.kind
        rows.append(f"| `{key}` | {old} | `{m.name}` | {kind} | {m.help} |")
    for key, why in sorted(BOOKKEEPING.items()):
        old = f"`{legacy_name(key)}`" if key in ("comp_seq", "sample_rate_hz") else "(not exported)"
        rows.append(f"| `{key}` | {old} | not exported | bookkeeping | {why} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover - prints the table docs/metrics.md carries
    print(migration_markdown(), end="")
