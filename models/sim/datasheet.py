"""What a lab measures on a simulated unit: the descriptor a real driver would announce.

A driver's descriptor holds measured figures, not a model's
internal parameters. Under the original laws the two coincide (C_small (1 + beta),
alpha, ...); under the other forms (:mod:`.laws`) they do not: a relaxation adds its
own temperature dependence to Ipp (a faster relaxation when hot raises the storage
capacitance), a V|V| law changes the charge swing with the offset. So the figures
are measured here the way a lab measures them, on a short noiseless simulation of the
unit itself at its rated unipolar triangle and default frequency:

- ``capacitance_f``: the charge swing over the voltage swing at 25 degC (a charge
  amplifier: the current integrated, its leakage drift removed);
- ``ipp_temp_coeff_per_c``, ``disp_temp_coeff_per_c``: Ipp and stroke at 35 degC over
  those at 25 degC, per degC, the unit held at each temperature (an oven);
- ``d_eff_m_per_v``: stroke per volt at 25 degC.

Results are cached per parameter set (the meta message is sent every few seconds).

>>> from piezowatch.models.sim.physics import ActuatorParams
>>> p = ActuatorParams.preset("piezo1", loss_law="relaxation")
>>> f = lab_figures(p)
>>> round(p.alpha_c_per_c, 5), round(f["ipp_temp_coeff_per_c"], 5)   # the relaxation adds its own
(0.0049, 0.00494)
>>> round(f["disp_temp_coeff_per_c"] / p.disp_temp_coeff_per_c, 2), round(f["capacitance_f"] * 1e6, 3)
(1.05, 2.49)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

_CACHE: dict[tuple, dict[str, float]] = {}
_HOT_C = 35.0


def lab_figures(p: Any) -> dict[str, float]:
    key = dataclasses.astuple(p)
    if key not in _CACHE:
        _CACHE[key] = _measure(p)
    return dict(_CACHE[key])


def _bench(p: Any, temp_c: float) -> tuple[float, float, float]:
    """(Ipp, stroke pp, charge swing per volt) over the last two periods of six, the unit
    held at ``temp_c``."""
    from piezowatch.models.sim.physics import Drive, Simulator

    held = dataclasses.replace(p, noise_v=0.0, noise_a=0.0, noise_m=0.0, mains_a=0.0, adc_bits=0,
                               thermal_tau_s=1e15, ageing_per_decade=0.0, ambient_c=temp_c)
    f_hz, vpp = p.default_drive_hz, p.rated_voltage_v
    fs = max(p.default_sample_rate_hz, 200.0 * f_hz)
    per = int(round(fs / f_hz))
    sim = Simulator(held, Drive.constant("triangle", vpp, f_hz), sample_rate_hz=fs, frame_samples=per,
                    temp0_c=temp_c)
    frames = [sim.next_frame() for _ in range(6)]
    v = np.concatenate([f.voltage_v for f in frames[-2:]]).astype(float)
    i = np.concatenate([f.current_a for f in frames[-2:]]).astype(float)
    d = np.concatenate([f.channels["displacement"] for f in frames[-2:]]).astype(float)
    # a charge amplifier (Sawyer-Tower): the integrated current, its leakage drift removed;
    # the current is the charge moved between sample mid-points, so the charge is at those
    q = np.cumsum(i[1:]) / fs
    q -= np.mean(q[per:] - q[:-per]) / per * np.arange(q.size)     # the drift over a whole period
    v_mid = 0.5 * (v[1:] + v[:-1])
    return float(np.ptp(i)), float(np.ptp(d)), float(np.ptp(q) / np.ptp(v_mid))


def _measure(p: Any) -> dict[str, float]:
    ipp0, stroke0, c0 = _bench(p, 25.0)
    ipp1, stroke1, _ = _bench(p, _HOT_C)
    dt = _HOT_C - 25.0
    return {"capacitance_f": c0, "ipp_temp_coeff_per_c": (ipp1 / ipp0 - 1.0) / dt,
            "disp_temp_coeff_per_c": (stroke1 / stroke0 - 1.0) / dt, "d_eff_m_per_v": stroke0 / p.rated_voltage_v}
