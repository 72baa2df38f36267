"""The simulator's fast path: whole frames advanced without their samples.

:meth:`FastPath.fast_forward` integrates the thermal model, the wear cycles, the faults
and the truth windows in scalar steps of seconds, to reach a thermal steady state (tens
of minutes) or cross a driver's downtime quickly. It is a mixin of
:class:`~piezowatch.models.sim.physics.Simulator`, reading and advancing its state.

>>> from piezowatch.models.sim.physics import ActuatorParams, Drive, Simulator
>>> sim = Simulator(ActuatorParams.preset("piezo1", noiseless=True), Drive.constant("triangle", 200.0, 100.0))
>>> sim.fast_forward(600.0)
>>> round(sim.t_s), sim.state.temp_c > sim.params.ambient_c + 1.0
(600, True)
"""

from __future__ import annotations

import math

import numpy as np

from piezowatch.models.sim import laws, paths
from piezowatch.models.sim.params import T_REF_C

# mean square of the unit-pp shape (AC part), for the fast thermal path
_SHAPE_MS = {0: 0.0, 1: 1.0 / 12.0, 2: 1.0 / 8.0, 4: 0.0}


class FastPath:
    """The fast path of :class:`~piezowatch.models.sim.physics.Simulator` (module docstring)."""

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
            step_laws = self._fast_step_original if self._original else self._fast_step_variant
            p_w, temp1, tmid, c_mid, stroke_pp, ipp = step_laws(code, rise, vpp, vdc, f, conn, c_fac, a_fac,
                                                                g_heat, h)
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

    def _fast_step_original(self, code, rise, vpp, vdc, f, conn, c_fac, a_fac, g_heat, h):
        """One fast-path step under the original laws, as :meth:`_fast_step_variant`: the
        waveform's analytic mean square, one pole."""
        p, temp0 = self.params, self._state.temp_c
        ms_ac = (0.25 - rise / 3.0) * vpp ** 2 if code == 3 else _SHAPE_MS[code] * vpp ** 2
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
        return p_w, temp1, tmid, c_mid, stroke_pp, ipp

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
