"""Displacement from the drive current alone: the thesis' Power Loss Model and Actuator Current Model.

Both rest on charge control (seed 000, ch. 4, eq. 4.2-4.4): the current splits into a
charging current ``i_c``, which moves the actuator (``d = a ∫ i_c dt``, ``a`` the stroke per
charge), and a loss current ``i_l`` that does not. They differ in how they tell them apart:

- **Power Loss Model** (sec. 4.1.1, eq. 4.5-4.6): ``i_l = V / X`` through an impedance that
  falls with the charging current, ``X = R / ((c1 i_c)^2 + 1)``. Given the measured current
  ``i`` and voltage ``V``, ``i_c`` solves ``i - I0 = i_c + V ((c1 i_c)^2 + 1) / R``, a
  quadratic, per sample in closed form.
- **Actuator Current Model** (sec. 4.1.2, Paper II): a static part, the charge model with
  the DC conductance ``G`` (eq. 4.8-4.9: ``v_s = a (i - G V - I0)``), and a motion part, a
  small tanh network of ``(i, V)`` (Paper II eq. 1: ``v = f(i, V)``), blended by the
  velocity with the thesis' mode selector ``wf_s = 1 / (k (r v)^2 + 1)`` (eq. 4.10-4.11).

The thesis maps velocity to current to drive an actuator; a monitor reads the current, so
both models run the other way, from ``(i, V)`` to the velocity, and integrate it. ``I0`` is
the current meter's offset, which the thesis' current driver had nulled: left in, it
integrates into drift. The motion network here learns what the motion departs from the
static part (``v_m = v_s + net(i, V)``), so a network with nothing to learn is the charge
model itself; the thesis' own form (one tanh unit of ``(i, V)``, eq. 4 of Paper II, the
"2x1 network") is fitted beside it for comparison (:func:`fit_acm`'s report). Calibration
and its figures: :mod:`.current_fit_acm`.

A bender (C = 120 nF, a = 16 m/C) ramped at 20 V/s, then held, with 0.25 nA of leakage:

>>> fs = 1000.0; t = np.arange(4000) / fs
>>> v = np.minimum(20.0 * t, 40.0)
>>> i = 120e-9 * np.gradient(v, 1 / fs) + v / 160e9 + 2e-10
>>> acm = ActuatorCurrentModel(a_m_per_c=16.0, g_s=1 / 160e9, i0_a=2e-10, v_ref_m_per_s=4e-5)
>>> d = acm.displacement(v, i, fs)
>>> round(float(d[1999]) * 1e6, 1), round(float(d[-1] - d[2000]) * 1e9, 2)   # um, then drift in nm
(76.8, 0.0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from piezowatch.models import mlp

K_SHAPE = 1000.0          # the thesis' k of the mode selector (sec. 4.3.2)
# The parameters' shapes, for a parameter file's check: () a number, named dimensions of an
# array (agreeing between parameters); the network's arrays are there also when it is not
# used (``has_net`` 0: a network of one unit with zero weights).
NET_SCHEMA = {"net_w0": ("k", "h"), "net_b0": ("h",), "net_w1": ("h", "o"), "net_b1": ("o",),
              "net_x_mean": ("k",), "net_x_scale": ("k",), "net_y_mean": ("o",), "net_y_scale": ("o",)}
ACM_SCHEMA = {**{k: () for k in ("a_m_per_c", "g_s", "i0_a", "v_ref_m_per_s", "k_shape", "residual", "has_net",
                                 "v_min_v", "v_max_v", "i_min_a", "i_max_a")}, **NET_SCHEMA}
PLM_SCHEMA = {"a_m_per_c": (), "r_ohm": (), "c1_per_a": (), "i0_a": ()}


def _check_iv(v: np.ndarray, i: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    v, i = np.asarray(v, float), np.asarray(i, float)
    if v.shape != i.shape or v.ndim != 1:
        raise ValueError(f"voltage and current must be 1-d arrays of one length, got {v.shape} and {i.shape}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"sample_rate_hz must be a positive number, got {fs!r}")
    return v, i


def _number(params: Mapping[str, Any], name: str, positive: bool = False) -> float:
    if name not in params:
        raise ValueError(f"{name}: parameter is missing")
    x = params[name]
    if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iuf":
        x = x.item()                # a number read back from an .npz
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not np.isfinite(x):
        raise ValueError(f"{name}: must be a finite number, got {x!r}")
    if positive and x <= 0:
        raise ValueError(f"{name}: must be positive, got {x!r}")
    return float(x)


def plm_charging_current(v: np.ndarray, i: np.ndarray, r_ohm: float, c1_per_a: float, i0_a: float = 0.0):
    """The Power Loss Model's charging current [A]: the root of
    ``(V c1^2 / R) i_c^2 + i_c - (i - I0 - V / R) = 0`` that tends to ``i - I0 - V/R`` as
    ``c1 -> 0`` (written ``2b / (1 + sqrt(1 + 4 alpha b))``: no division by ``alpha``)."""
    alpha = v * c1_per_a ** 2 / r_ohm
    b = i - i0_a - v / r_ohm
    return 2.0 * b / (1.0 + np.sqrt(np.maximum(1.0 + 4.0 * alpha * b, 0.0)))


@dataclass(frozen=True)
class PowerLossModel:
    """Displacement ``d = a ∫ i_c dt`` with the thesis' leakage ``V / X(i_c)`` taken away.

    Parameters
    ----------
    a_m_per_c : float
        Stroke per charge ``a`` [m/C] (the thesis' bender: 16 m/C).
    r_ohm : float
        The ceramic's resistance ``R`` [Ω] (21 GΩ).
    c1_per_a : float
        How fast the impedance falls with the charging current, ``c1`` [1/A] (3.4e7).
    i0_a : float
        The current meter's offset [A].

    Source: seed 000, sec. 4.1.1 (eq. 4.2-4.6) and Paper I.
    """

    a_m_per_c: float
    r_ohm: float
    c1_per_a: float
    i0_a: float = 0.0

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "PowerLossModel":
        return cls(_number(params, "a_m_per_c", True), _number(params, "r_ohm", True),
                   _number(params, "c1_per_a"), _number(params, "i0_a"))

    def params(self) -> dict[str, float]:
        return {"a_m_per_c": self.a_m_per_c, "r_ohm": self.r_ohm, "c1_per_a": self.c1_per_a, "i0_a": self.i0_a}

    def velocity(self, v: np.ndarray, i: np.ndarray, fs: float = 1.0) -> np.ndarray:
        v, i = _check_iv(v, i, fs)
        return self.a_m_per_c * plm_charging_current(v, i, self.r_ohm, self.c1_per_a, self.i0_a)

    def displacement(self, v: np.ndarray, i: np.ndarray, fs: float, d0_m: float = 0.0) -> np.ndarray:
        """Displacement [m] at each sample, from ``d0_m`` before the first."""
        return d0_m + np.cumsum(self.velocity(v, i, fs)) / fs


@dataclass(frozen=True)
class ActuatorCurrentModel:
    """Velocity from current and voltage, static and motion parts blended by the velocity.

    Parameters
    ----------
    a_m_per_c : float
        Stroke per charge ``a`` [m/C] (the thesis: 37.6 m/As for its bender).
    g_s : float
        DC conductance ``G`` [S] of the static part (1.25e-11 S).
    i0_a : float
        The current meter's offset [A].
    v_ref_m_per_s : float
        The velocity range the selector normalises by (``r = 1 / v_ref``).
    net : mlp.TanhNet or None
        The motion part's network of ``(i, V)``; None: the motion part is the static one.
    residual : bool
        True: the network is added to the static part (``v_m = v_s + net``); False: it is
        the whole motion part (the thesis' form, ``v_m = net``).
    k_shape : float
        The selector's shape ``k`` (the thesis: 1000).
    v_range_v, i_range_a : tuple of float
        The calibration's voltage and current ranges: outside them the model extrapolates.

    Source: seed 000, sec. 4.1.2 and 4.3.2 (eq. 4.8-4.11), and Paper II (eq. 1-9).
    """

    a_m_per_c: float
    g_s: float
    i0_a: float
    v_ref_m_per_s: float
    net: mlp.TanhNet | None = None
    residual: bool = True
    k_shape: float = K_SHAPE
    v_range_v: tuple[float, float] = (-np.inf, np.inf)
    i_range_a: tuple[float, float] = (-np.inf, np.inf)

    def static_velocity(self, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        return self.a_m_per_c * (i - self.g_s * v - self.i0_a)

    def velocity(self, v: np.ndarray, i: np.ndarray, fs: float = 1.0) -> np.ndarray:
        """Velocity [m/s] at each sample."""
        v, i = _check_iv(v, i, fs)
        v_s = self.static_velocity(v, i)
        if self.net is None:
            return v_s
        v_net = mlp.predict(self.net, np.column_stack([i, v]))
        v_m = v_s + v_net if self.residual else v_net
        wf_s = 1.0 / (self.k_shape * (v_s / self.v_ref_m_per_s) ** 2 + 1.0)
        return wf_s * v_s + (1.0 - wf_s) * v_m

    def displacement(self, v: np.ndarray, i: np.ndarray, fs: float, d0_m: float = 0.0) -> np.ndarray:
        """Displacement [m] at each sample, from ``d0_m`` before the first."""
        return d0_m + np.cumsum(self.velocity(v, i, fs)) / fs

    def in_range(self, v: np.ndarray, i: np.ndarray, margin: float = 0.1) -> bool:
        """The samples inside the calibration's ranges, widened by ``margin`` of each."""
        def inside(x, lo, hi):
            pad = margin * (hi - lo) if np.isfinite(hi - lo) else 0.0
            return bool(x.size == 0 or (np.min(x) >= lo - pad and np.max(x) <= hi + pad))
        return inside(np.asarray(v), *self.v_range_v) and inside(np.asarray(i), *self.i_range_a)

    def params(self) -> dict[str, Any]:
        """Plain numbers and arrays (the network's weights as arrays) for a parameter file."""
        p: dict[str, Any] = {"a_m_per_c": self.a_m_per_c, "g_s": self.g_s, "i0_a": self.i0_a,
                             "v_ref_m_per_s": self.v_ref_m_per_s, "k_shape": self.k_shape,
                             "residual": int(self.residual), "has_net": int(self.net is not None),
                             "v_min_v": self.v_range_v[0], "v_max_v": self.v_range_v[1],
                             "i_min_a": self.i_range_a[0], "i_max_a": self.i_range_a[1]}
        p.update(mlp.to_params(self.net if self.net is not None else mlp.zero_net(2), "net_"))
        return p

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "ActuatorCurrentModel":
        """The model from :meth:`params`' numbers and arrays; ValueError naming a bad one."""
        g = lambda name, positive=False: _number(params, name, positive)  # noqa: E731
        a, g_s, i0, v_ref = g("a_m_per_c", True), g("g_s"), g("i0_a"), g("v_ref_m_per_s", True)
        net = mlp.from_params(params, "net_") if g("has_net") else None
        return cls(a, g_s, i0, v_ref, net, bool(g("residual")), g("k_shape", True),
                   (g("v_min_v"), g("v_max_v")), (g("i_min_a"), g("i_max_a")))
