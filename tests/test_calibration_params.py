"""The calibrated models' parameters are plain numbers and arrays: through ``np.savez`` and
``np.load(allow_pickle=False)`` (what a parameter file's .npz sidecar is) they rebuild the
same predictor, network weights and scalers included, and anything else is refused."""

from __future__ import annotations

import numpy as np
import pytest

from piezowatch.models import mlp
from piezowatch.models.calibration_data import Segment as CalSegment
from piezowatch.models.current_calibration import _base_model, acm_candidates, fit_plm
from piezowatch.models.current_model import ACM_SCHEMA, PLM_SCHEMA, ActuatorCurrentModel, PowerLossModel
from piezowatch.models.force_model import FORCE_SCHEMA, ForceModel, calibrated_force
from piezowatch.models.sim.physics import ActuatorParams, Drive, Segment, Simulator


def through_npz(params: dict, tmp_path) -> dict:
    path = tmp_path / "params.npz"
    np.savez(path, **params)
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    assert all(a.dtype.kind in "iuf" for a in out.values())     # numbers only: no object can ride along
    return out


@pytest.fixture(scope="module")
def bender():
    segs = [Segment("triangle", 100, 1.0, 10.0), Segment("dc", 0, 0, 10.0, offset_v=0.0, offset_end_v=80.0),
            Segment("sine", 60, 2.0, 10.0, offset_v=50.0)]
    sim = Simulator(ActuatorParams.preset("bender"), Drive(segs), seed=4)
    frames = [sim.next_frame() for _ in range(60)]
    cat = lambda k: np.concatenate([f.channels[k] for f in frames]).astype(float)  # noqa: E731
    return CalSegment("s/a", sim.fs, 0.0, cat("voltage"), cat("current"), cat("displacement"))


def test_every_model_round_trips_through_an_npz(bender, tmp_path):
    seg = bender
    base, _ = _base_model([seg])
    models = [m for m in acm_candidates([seg], base).values() if m.net is not None]      # residual and thesis form
    models.append(PowerLossModel.from_params(fit_plm([seg]).params))
    models.append(base)                                                                   # no network
    for model in models:
        schema = ACM_SCHEMA if isinstance(model, ActuatorCurrentModel) else PLM_SCHEMA
        assert_fits_schema(model.params(), schema)
        back = type(model).from_params(through_npz(model.params(), tmp_path))
        d0, d1 = (m.displacement(seg.v_v, seg.i_a, seg.sample_rate_hz) for m in (model, back))
        assert np.ptp(d0) > 1e-4 and np.array_equal(d0, d1)
    x = np.column_stack([seg.i_a, seg.v_v, seg.disp_m])[::10]
    force = ForceModel(mlp.fit_mlp(x, 2600.0 * (16 * 1.2e-7 * x[:, 1] - x[:, 2]), hidden=10), 0.5)
    assert_fits_schema(force.params(), FORCE_SCHEMA)
    back = ForceModel.from_params(through_npz(force.params(), tmp_path))
    assert np.array_equal(force.force(seg.v_v, seg.i_a, seg.disp_m), back.force(seg.v_v, seg.i_a, seg.disp_m))
    assert back.net.n_units == 10 and back.net.w0.shape == (3, 10)


def assert_fits_schema(params: dict, schema: dict) -> None:
    """Every parameter declared, each of its declared rank, named dimensions agreeing."""
    assert set(params) == set(schema)
    dims = {}
    for name, shape in schema.items():
        a = np.asarray(params[name])
        assert a.ndim == len(shape) and a.dtype.kind in "iuf" and np.all(np.isfinite(a)), name
        for d, n in zip(shape, a.shape):
            assert dims.setdefault(d, n) == n, (name, d)


class Params:
    """What a loaded parameter file gives a stage: ``params(model)``."""

    def __init__(self, by_model):
        self.by_model = by_model

    def params(self, model):
        return self.by_model.get(model)


def test_parameters_that_are_not_plain_numbers_are_refused(tmp_path):
    net = mlp.fit_mlp(np.random.default_rng(0).normal(size=(300, 3)), np.arange(300.0), hidden=2)
    good = ForceModel(net, 1.0).params()
    with pytest.raises(ValueError, match="net_w0: must be an array of numbers"):
        ForceModel.from_params({**good, "net_w0": np.array(["os.system"], dtype=object)})
    with pytest.raises(ValueError, match="net_b0: a tanh network's b0 has shape"):
        ForceModel.from_params({**good, "net_b0": np.zeros(5)})
    with pytest.raises(ValueError, match="net_w1: holds a value that is not finite"):
        ForceModel.from_params({**good, "net_w1": np.full((2, 1), np.nan)})
    with pytest.raises(ValueError, match="d_eff_c_per_n: must be a positive number"):
        calibrated_force(Params({"d_eff": {"d_eff_c_per_n": "1e-7"}}))
    d_eff, model = calibrated_force(Params({"d_eff": through_npz({"d_eff_c_per_n": 9.5e-8}, tmp_path),
                                            "force_mlp": through_npz(good, tmp_path)}))
    assert d_eff == 9.5e-8 and model.net.n_inputs == 3
    acm = ActuatorCurrentModel(16.0, 1e-11, 0.0, 1e-3).params()
    with pytest.raises(ValueError, match="a_m_per_c: must be positive"):
        ActuatorCurrentModel.from_params({**acm, "a_m_per_c": np.array(-1.0)})
