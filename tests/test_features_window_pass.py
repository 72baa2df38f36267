"""The features stage's one read of the window (models/features.py ``_window_pass``) against
the numpy rules it replaces, and the diagnostics stage's use of what it hands on
(``Window.derived``: ``window_extremes``, ``current_fit``'s ``dvdt_ss_fitted`` and
``v_smooth_ss``) against the diagnostics' own computation (the fallback, keys absent).

Inputs include the awkward ones: a constant signal, windows of a few samples, a single
cycle, a quantised current (ties).
"""

import math

import numpy as np
import pytest

from piezowatch.models import diagnostics as dg
from piezowatch.models import features as fe
from piezowatch.models.diagnostics import DiagState, window_signals
from piezowatch.models.features import window_features
from test_features_kernels import _smooth3_reference

FS = 20_000.0
KINDS = ["noise", "constant", "cycle", "quantised"]
SIZES = [1, 2, 3, 4, 5, 6, 7, 16, 100, 2053, 10_000, 10_001]


def _pair(n, kind, rng):
    """A (V, i) pair of n samples: noisy sine, constant, one cycle, or quantised current."""
    t = np.arange(n) / FS
    if kind == "constant":
        return np.full(n, 42.5), np.full(n, -0.0123)
    if kind == "cycle":                                   # a single cycle over the window
        v = 60 * np.sin(2 * np.pi * t * FS / max(n, 1))
        return v, 1e-6 * np.gradient(v) * FS if n > 1 else np.zeros(n)
    v = 50 + 50 * np.sin(2 * np.pi * 130 * t) + 0.01 * rng.standard_normal(n)
    i = 0.01 * np.cos(2 * np.pi * 130 * t) + 2e-4 * rng.standard_normal(n)
    if kind == "quantised":                               # a 12-bit ADC: many ties
        i = np.round(i / 6.1e-5) * 6.1e-5
    return v, i


@pytest.mark.parametrize("kind", KINDS)
def test_window_pass_is_the_numpy_rule(kind):
    rng = np.random.default_rng(11)
    for n in SIZES:
        v, i = _pair(n, kind, rng)
        stats, d, vs, is3 = fe._window_pass(v, i, FS, True)
        sv, si, vhi, vlo, ihi, ilo, ss_dv, ss_vs = stats.tolist()
        # Sums in another order than numpy's pairwise one: rounding only, within the bound of
        # recursive summation (n/4 terms per partial sum, of the terms' magnitudes: a
        # cycle's sum cancels to ~0).
        tol = (n / 4 + 2) * np.finfo(float).eps
        assert abs(sv - float(v.sum())) <= tol * float(np.abs(v).sum())
        assert abs(si - float(i.sum())) <= tol * float(np.abs(i).sum())
        # The extremes exactly.
        assert (vhi, vlo, ihi, ilo) == (v.max(), v.min(), i.max(), i.min())
        if n < 2:
            assert d.size == vs.size == is3.size == 0 and ss_dv == ss_vs == 0.0
            continue
        np.testing.assert_allclose(d, np.gradient(v) * FS, rtol=1e-14, atol=1e-9)
        np.testing.assert_allclose(vs, _smooth3_reference(v), rtol=1e-15, atol=1e-12)
        np.testing.assert_allclose(is3, _smooth3_reference(i), rtol=1e-15, atol=1e-15)
        du = d[2:n - 2]
        assert ss_dv == pytest.approx(float(du @ du), rel=1e-12, abs=0.0)
        assert ss_vs == pytest.approx(float(vs @ vs), rel=1e-12, abs=0.0)
        # Without the arrays: the same sums and extremes, nothing else.
        s2, d2, v2, i2 = fe._window_pass(v, i, FS, False)
        assert s2[:6].tolist() == stats[:6].tolist() and s2[6] == s2[7] == 0.0
        assert d2.size == v2.size == i2.size == 0


def test_window_extremes_are_handed_on_only_for_finite_windows():
    v, i = _pair(10_000, "noise", np.random.default_rng(3))
    d = {}
    window_features(v, i, FS, derived=d)
    assert d["window_extremes"] == ((float(v.max()), float(v.min())), (float(i.max()), float(i.min())))
    assert all(type(x) is float for pair in d["window_extremes"] for x in pair)
    fit = d["current_fit"]
    du = d["dvdt_v_per_s"][2:-2]
    assert fit["dvdt_ss_fitted"] == pytest.approx(float(du @ du), rel=1e-12)
    assert fit["v_smooth_ss"] == pytest.approx(float(fit["v_smooth"] @ fit["v_smooth"]), rel=1e-12)
    for bad in (np.nan, np.inf):
        vb = v.copy()
        vb[17] = bad
        d = {}
        window_features(vb, i, FS, derived=d)
        assert "window_extremes" not in d
    d = {}
    window_features(v[:10], i[:10], FS, derived=d)    # too short for features
    assert d == {}


def _without_shared(derived):
    """``derived`` as an older features stage left it: no extremes, no sums of squares."""
    out = {k: x for k, x in derived.items() if k != "window_extremes"}
    if "current_fit" in out:
        out["current_fit"] = {k: x for k, x in out["current_fit"].items()
                              if k not in ("dvdt_ss_fitted", "v_smooth_ss")}
    return out


def _close(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float) and isinstance(b[k], float):
            assert a[k] == pytest.approx(b[k], rel=1e-10, abs=1e-300), k
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("kind", ["noise", "cycle", "quantised", "constant"])
def test_shared_and_fallback_give_the_same_signals(kind):
    rng = np.random.default_rng(5)
    st_a = st_b = DiagState()
    for k in range(8):
        v, i = _pair(10_000, kind, rng)
        if kind == "cycle":                               # one cycle per window: a slow drive
            i = i + 2e-4 * rng.standard_normal(i.size)
        disp = 1e-7 * v + 1e-10 * rng.standard_normal(v.size) if k % 2 else None
        d = {}
        window_features(v, i, FS, derived=d)
        db = _without_shared(d)
        da = dict(d)
        a, st_a = window_signals(v, i, FS, st_a, c_nominal_f=1e-6, displacement=disp, derived=da,
                                 features_fit=da.get("current_fit"))
        b, st_b = window_signals(v, i, FS, st_b, c_nominal_f=1e-6, displacement=disp, derived=db,
                                 features_fit=db.get("current_fit"))
        _close(a, b)
        if "window_mains_a" in da:
            np.testing.assert_allclose(da["window_mains_a"], db["window_mains_a"], rtol=1e-12, atol=1e-15)
        if "current_fit" in d:
            fa = dg.fit_from_features(v, i, FS, d["current_fit"], (50.0, 60.0), d["dvdt_v_per_s"])
            fb = dg.fit_from_features(v, i, FS, db["current_fit"], (50.0, 60.0), d["dvdt_v_per_s"])
            assert (fa is None) == (fb is None)
            if fa is not None:
                for key in ("rms_dv", "rms_vac", "c_f", "g_s", "i0_a", "noise_a"):
                    assert fa[key] == pytest.approx(fb[key], rel=1e-10, abs=1e-300), key
    # And with no derived at all (diagnostics alone): the same again.
    c, _ = window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6)
    e, _ = window_signals(v, i, FS, DiagState(), c_nominal_f=1e-6, derived={k: x for k, x in d.items()
                                                                               if k == "window_extremes"})
    assert c == e


@pytest.mark.parametrize("nm", [0, 2, 4, 6])
def test_fit_summary_wave_is_the_rows_sum_in_their_order(nm):
    # The fitted mains wave: 0 + c3·row0 + c4·row1 + ... added in the rows' order, sample by
    # sample: exactly what a zeroed wave plus one pass per row gave (numpy below).
    rng = np.random.default_rng(nm)
    k = 3 + nm
    for n in (0, 1, 5, 9_800):
        rows = np.ascontiguousarray(rng.standard_normal((nm, n)))
        if n > 1:
            rows[:, 0] = -0.0                             # signed zeros stay numpy's
        coef = rng.standard_normal(k)
        gram = np.ascontiguousarray(rng.standard_normal((k, k)))
        rhs = rng.standard_normal(k)
        _, _, wave = fe._fit_summary(coef, gram, rhs, 1.0, rows)
        ref = np.zeros(n)
        for j in range(nm):
            ref += coef[3 + j] * rows[j]
        assert wave.tobytes() == ref.tobytes()
