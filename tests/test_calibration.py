"""The calibration workflow: recordings -> segments -> fits -> parameter file -> --params.

Real MCAP files, the real CLI in a subprocess; the figures are the simulated actuator's."""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from calibration_support import CAL_LEVELS, bender, frames, write_mcap
from piezowatch.models.calibrated import MODELS, applicable, check_params
from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.models.sim.physics import Drive
from piezowatch.monitor import exit_codes
from piezowatch.monitor.calibrate import read_segments, report_table
from piezowatch.monitor.params_file import ParamsError, load_params, write_params

PY = [sys.executable, "-m", "piezowatch.monitor.cli"]


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(PY + list(args), capture_output=True, text=True, timeout=300, cwd=cwd)


def _params(**over) -> dict:
    """A valid self_sensing parameter set (the simulated bender's)."""
    p = {"alpha_c_per_m": 0.0625, "i_bias_a": 2e-9, "r_leak_ohm": 2.1e10, "da_gain_m_per_v": 4.4e-8,
         "da_tau_s": 40.0, "disp_per_volt_m_per_v": 1.744e-6, "static_poly": np.array([0.0, 1.744e-6, 0.0]),
         "loss_share": 0.0, "alpha_rel_sigma": 1e-3, "v_min_v": 0.0, "v_max_v": 90.0, "steps": "bias+leak+alpha+absorption"}
    p.update(over)
    return p


def test_segments_are_cut_at_gaps_and_keep_their_channels(tmp_path):
    """A 3 s hole in the frames makes two segments; each carries V, I and displacement."""
    _, fr = frames(bender(), Drive.steps([0, 50, 0], 4.0), 20.0)
    rec = write_mcap(tmp_path / "gap.mcap", {"a": fr[:16] + fr[22:]})
    segs, inputs = read_segments([str(rec)])
    assert [s.n_samples for s in segs["s/a"]] == [16 * 100, 18 * 100]
    second = segs["s/a"][1]
    assert second.t0_s == pytest.approx(fr[22].t0_ns / 1e9)
    assert second.disp_m is not None and second.force_n is None
    assert inputs[0]["messages"] == 1 + 34 and inputs[0]["error"] is None
    assert sorted(m.name for m in applicable(segs["s/a"])) == ["acm", "dynamics", "dynamics_disp", "plm", "self_sensing"]
    no_disp = [Segment(s.actuator, s.sample_rate_hz, s.t0_s, s.v_v, s.i_a) for s in segs["s/a"]]
    assert [m.name for m in applicable(no_disp)] == ["dynamics"]


def test_params_file_round_trip_inline_and_sidecar(tmp_path):
    fit = Fit("self_sensing", _params(), {"disp_err_pp_frac": 0.0015})
    assert write_params(tmp_path / "p.toml", {"s/a": [fit]}) is None          # everything inline
    cal = load_params(tmp_path / "p.toml")
    assert cal.for_actuator("s/a")["self_sensing"]["alpha_c_per_m"] == 0.0625
    assert cal.held_out["s/a"]["self_sensing"]["disp_err_pp_frac"] == 0.0015
    assert cal.for_actuator("s/other") == {}
    sidecar = write_params(tmp_path / "q.toml", {"s/a": [fit]}, inline_max=2)   # arrays beyond 2 numbers: .npz
    assert sidecar == tmp_path / "q.npz" and 'npz = "s/a/self_sensing/static_poly"' in \
        (tmp_path / "q.toml").read_text()
    got = load_params(tmp_path / "q.toml").for_actuator("s/a")["self_sensing"]["static_poly"]
    np.testing.assert_array_equal(got, [0.0, 1.744e-6, 0.0])


def _doc(params: dict | None = None, **top) -> dict:
    plain = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in (params or _params()).items()}
    return {"format": "piezowatch-params", "version": 1, "actuators": {"s/a": {"self_sensing": plain}}, **top}


BAD = {
    "unknown model": ({"actuators": {"s/a": {"neural_net": {"w": 1.0}}}}, "unknown model 'neural_net'"),
    "a string that is code": (_doc(_params(steps="__import__('os').system('x')")), "steps: must be a plain name"),
    "a string for a number": (_doc(_params(da_tau_s="40")), "da_tau_s: must be a number, got '40'"),
    "a boolean": (_doc(_params(r_leak_ohm=True)), "r_leak_ohm: must be a number"),
    "a date": (_doc(_params(i_bias_a=datetime.date(2026, 1, 1))), "i_bias_a: must be a number"),
    "wrong shape": (_doc(_params(static_poly=[[0.0, 1.0], [2.0, 3.0]])), "static_poly: must be a 1-d array"),
    "ragged array": (_doc(_params(static_poly=[[0.0], [1.0, 2.0]])), "static_poly: must be a"),
    "missing parameter": (_doc({k: v for k, v in _params().items() if k != "alpha_c_per_m"}),
                          "alpha_c_per_m: parameter of 'self_sensing' is missing"),
    "extra parameter": (_doc(_params(exec_hook=1.0)), "exec_hook: unknown parameter"),
    "bad actuator id": ({"actuators": {"no-slash": {"self_sensing": {}}}}, "not an actuator id"),
    "no actuator": ({"actuators": {}}, "no actuator is calibrated"),
    "unknown top key": (_doc(plugin="x"), "plugin: unknown key"),
    "sidecar outside": (_doc(sidecar="../../etc/x.npz"), "sidecar: must be a .npz file name"),
    "npz ref missing": (_doc(_params(static_poly={"npz": "nope"})), "static_poly: no array 'nope' in the sidecar"),
    "a table for a number": (_doc(_params(da_tau_s={"code": "x"})), "da_tau_s: must be a number, a name"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_parameter_file_is_refused_in_one_line(tmp_path, case):
    doc, message = BAD[case]
    doc = {"format": "piezowatch-params", "version": 1, **doc}
    path = tmp_path / "p.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(ParamsError) as err:
        load_params(path)
    assert message in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_pickled_sidecar_is_refused(tmp_path):
    """An object array in the .npz would need pickle to load: it is not loaded."""
    np.savez(tmp_path / "p.npz", **{"s/a/self_sensing/static_poly": np.array([{"x": 1}], dtype=object)})
    (tmp_path / "p.toml").write_text(tomli_w.dumps(_doc(_params(static_poly={"npz": "s/a/self_sensing/static_poly"}),
                                                        sidecar="p.npz")))
    with pytest.raises(ParamsError, match="sidecar: cannot read"):
        load_params(tmp_path / "p.toml")


def test_not_toml_and_missing_file(tmp_path):
    (tmp_path / "p.toml").write_text("version = = 1")
    with pytest.raises(ParamsError, match="not TOML"):
        load_params(tmp_path / "p.toml")
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "none.toml")


def test_schema_dimensions_must_agree():
    schema = {"w1": ("h", "k"), "b1": ("h",), "w2": ("h",)}
    ok = check_params("mlp", {"w1": np.ones((10, 3)), "b1": np.ones(10), "w2": [1.0] * 10}, schema)
    assert ok["w2"].shape == (10,)
    with pytest.raises(ValueError, match="w2: dimension 'h' is 9 here but 10"):
        check_params("mlp", {"w1": np.ones((10, 3)), "b1": np.ones(10), "w2": [1.0] * 9}, schema)
    with pytest.raises(ValueError, match="not finite"):
        check_params("mlp", {"w1": np.full((10, 3), np.nan), "b1": np.ones(10), "w2": [1.0] * 10}, schema)


def test_forensics_and_run_refuse_a_bad_params_file_with_status_78(tmp_path):
    _, fr = frames(bender(), Drive.steps([0, 50], 4.0), 6.0)
    rec = write_mcap(tmp_path / "r.mcap", {"a": fr})
    (tmp_path / "p.toml").write_text(tomli_w.dumps(_doc(_params(da_tau_s="soon"))))
    for cmd in (["forensics", str(rec), "--out", str(tmp_path / "out")], ["run"]):
        res = _cli(*cmd, "--params", str(tmp_path / "p.toml"), cwd=tmp_path)
        assert res.returncode == exit_codes.CONFIG, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "da_tau_s: must be a number" in lines[0], res.stderr


def test_forensics_with_params_of_other_actuators_says_so(tmp_path):
    _, fr = frames(bender(), Drive.steps([0, 50], 4.0), 6.0)
    rec = write_mcap(tmp_path / "r.mcap", {"a": fr})
    path = tmp_path / "p.toml"
    write_params(path, {"s/elsewhere": [Fit("self_sensing", _params())]})
    res = _cli("forensics", str(rec), "--out", str(tmp_path / "out"), "--params", str(path), "-j", "1")
    assert res.returncode == exit_codes.CONFIG
    assert "calibrates s/elsewhere; the recordings hold none of them" in res.stderr
    series = json.loads((tmp_path / "out" / "report.json").read_text())["actuators"]["s/a"]["series"]
    assert set(series.get("disp_pp_est_m") or [None]) == {None}   # an all-null column may be left out


def test_calibrate_without_a_displacement_channel_fits_nothing(tmp_path):
    _, fr = frames(bender(), Drive.steps([0, 50, 0], 5.0), 12.0)
    for f in fr:
        del f.channels["displacement"]
    rec = write_mcap(tmp_path / "r.mcap", {"a": fr})
    res = _cli("calibrate", str(rec), "--out", str(tmp_path / "p.toml"))
    assert res.returncode == exit_codes.FAILED and "no model could be fitted" in res.stderr
    assert not (tmp_path / "p.toml").exists()
    res = _cli("calibrate", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "p.toml"))
    assert res.returncode == exit_codes.NOTHING_READ and "no input could be read" in res.stderr


def test_report_table_names_each_actuator_and_model():
    seg = Segment("s/a", 100.0, 0.0, np.zeros(1000), np.zeros(1000))
    text = report_table({"s/a": [Fit("self_sensing", {}, {"disp_err_pp_frac": 0.0012})]},
                        {"s/b": {"self_sensing": "needs 10 s of voltage, current and displacement at least"}},
                        {"s/a": [seg], "s/b": [seg]})
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["actuator", "model"]
    assert "s/a" in lines[1] and "disp_err_pp_frac 0.0012" in lines[1]
    assert "s/b" in lines[2] and "not fitted: needs 10 s" in lines[2]
    assert set(MODELS) >= {"self_sensing"}
