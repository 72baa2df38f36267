"""External force from current, voltage and displacement (thesis ch. 5), and the charge per
newton of the impacts.

Two calibrations of one actuator from a recording with a force channel:

- **force network** ``F = g(i, V, d)`` (seed 000, sec. 5.1, eq. 5.1; sec. 5.1.1: a
  feed-forward network of 10 tansig units, trained on one trajectory under static loads
  0..90 mN, < 10 % of full scale on other loads): :func:`fit_force_mlp`, fitted by
  scikit-learn and kept as arrays (:mod:`.mlp`). A stack shortens by ``F / k`` under a
  load, and by the direct effect the load moves a charge, so the three inputs carry the
  force where the displacement alone would read the drive's stroke as force.
- **charge per newton** ``d_eff`` (thesis 7.2): an impact drives ``q = d_eff F`` through
  the voltage driver; :func:`fit_d_eff` runs the monitor's own impact detector
  (features and impacts stages) over the recording and divides each event's charge by the
  force channel's peak, so the detector's way of reading the charge is calibrated with it.

Impact events carry ``force_n``: from the network when it is calibrated and the window has
a displacement channel (:class:`EventForce`: the network's force over the event, less its
level before the onset), else the charge over the calibrated ``d_eff``, else over the
descriptor's.

>>> rng = np.random.default_rng(0)
>>> v = rng.uniform(0, 100, 4000); d = rng.uniform(-1e-5, 2e-4, 4000); i = rng.normal(0, 1e-5, 4000)
>>> f = 2600.0 * (16.0 * 1.2e-7 * v - d)                 # a bender's k (a C V - d)
>>> model = ForceModel(mlp.fit_mlp(np.column_stack([i, v, d]), f, hidden=10), float(np.ptp(f)))
>>> err = model.force(v, i, d) - f
>>> bool(np.percentile(np.abs(err), 99) < 0.02 * model.full_scale_n)
True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from piezowatch.models import mlp
from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.models.current_model import NET_SCHEMA

UNITS = 10                     # the thesis' hidden layer
FORCE_SCHEMA = {"full_scale_n": (), **NET_SCHEMA}         # parameter shapes (models/current_model.py)
D_EFF_SCHEMA = {"d_eff_c_per_n": ()}
MAX_TRAIN = 8_000
PRE_S, GUARD_S, PAD_S = 0.003, 0.0005, 0.002    # an event's baseline, before the onset; its reach after
TAIL_S = 0.02                  # samples kept from the last window for events straddling its end


@dataclass(frozen=True)
class ForceModel:
    """``F = g(i, V, d)`` [N].

    Parameters
    ----------
    net : mlp.TanhNet
        The network of (current [A], voltage [V], displacement [m]).
    full_scale_n : float
        The calibration's force range [N] (the thesis' full scale: 90 mN).

    Source: seed 000, sec. 5.1-5.3, and Paper IV.
    """

    net: mlp.TanhNet
    full_scale_n: float

    def force(self, v: np.ndarray, i: np.ndarray, d: np.ndarray) -> np.ndarray:
        v, i, d = (np.asarray(x, float) for x in (v, i, d))
        if not (v.shape == i.shape == d.shape and v.ndim == 1):
            raise ValueError("voltage, current and displacement must be 1-d of one length:"
                             f" {v.shape}, {i.shape}, {d.shape}")
        return mlp.predict(self.net, np.column_stack([i, v, d]))

    def params(self) -> dict[str, Any]:
        return {"full_scale_n": self.full_scale_n, **mlp.to_params(self.net, "net_")}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "ForceModel":
        fs = params.get("full_scale_n")
        if isinstance(fs, np.ndarray) and fs.ndim == 0 and fs.dtype.kind in "iuf":
            fs = fs.item()
        if isinstance(fs, bool) or not isinstance(fs, (int, float, np.integer, np.floating)) or not fs > 0:
            raise ValueError(f"full_scale_n: must be a positive number, got {fs!r}")
        net = mlp.from_params(params, "net_")
        if net.n_inputs != 3:
            raise ValueError(f"net_w0: the force network has 3 inputs (i, V, d), got {net.n_inputs}")
        return cls(net, float(fs))


def _calibration():
    """The calibration helpers, imported when a calibration runs (scipy's optimisers and
    filters cost a monitor process seconds of start-up it does not need)."""
    from piezowatch.models import current_calibration
    return current_calibration


def _force_segments(segments: list[Segment]) -> list[Segment]:
    CalibrationError = _calibration().CalibrationError
    if not segments:
        raise CalibrationError("no segments to calibrate from")
    segs = [s for s in segments if s.force_n is not None and s.disp_m is not None and s.n_samples >= 2]
    if not segs:
        raise CalibrationError("the recording has no force and displacement channels: force cannot be calibrated")
    for s in segs:
        for name, x in (("voltage", s.v_v), ("current", s.i_a), ("displacement", s.disp_m), ("force", s.force_n)):
            if np.shape(x) != (s.n_samples,) or not np.all(np.isfinite(x)):
                raise CalibrationError(f"{s.actuator}: the {name} channel holds a value that is not finite"
                                       " or has another length than the voltage")
    return segs


def _xy(segs: list[Segment]) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([np.column_stack([s.i_a, s.v_v, s.disp_m]) for s in segs]).astype(float)
    return x, np.concatenate([s.force_n for s in segs]).astype(float)


def fit_force_mlp(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """The force network (``Fit.model == "force_mlp"``), fitted on each segment's first part,
    its error on the held-out tails reported against the full scale."""
    fit_segs, held = _calibration()._split(_force_segments(segments), held_out_frac)
    x, y = _xy(fit_segs)
    full_scale = float(np.ptp(y))
    if not full_scale > 0:
        raise _calibration().CalibrationError("the force channel is constant:"
                                              " record under several loads to calibrate force")
    step = max(y.size // MAX_TRAIN, 1)
    model = ForceModel(mlp.fit_mlp(x[::step], y[::step], hidden=UNITS, alpha=1e-4), full_scale)
    xh, yh = _xy(held)
    err = np.abs(model.force(xh[:, 1], xh[:, 0], xh[:, 2]) - yh)
    return Fit("force_mlp", model.params(), {
        "full_scale_n": full_scale, "held_out_mean_abs_err_n": float(err.mean()),
        "held_out_p99_err_fs_frac": float(np.percentile(err, 99) / full_scale),
        "held_out_max_err_fs_frac": float(err.max() / full_scale)})


def impact_force(f_est: np.ndarray, onset: int, end: int, fs: float) -> float | None:
    """An event's force [N] from a force estimate over samples: its peak over
    ``[onset, end + PAD_S)`` less its median over the ``PRE_S`` before the onset."""
    lo = onset - int(round(PRE_S * fs))
    hi = min(end + int(round(PAD_S * fs)), f_est.size)
    if lo < 0 or hi <= onset:
        return None
    base = float(np.median(f_est[lo:max(onset - int(round(GUARD_S * fs)), lo + 1)]))
    return float(np.max(f_est[onset:hi]) - base)


def detect_impacts(seg: Segment, t0_ns: int = 0) -> list[dict[str, Any]]:
    """The monitor's impact events over one segment (features and impacts stages, no d_eff:
    each event's ``charge_c``), the samples fed as frames of 0.05 s."""
    from piezowatch.ingest.frame import make_frame
    from piezowatch.models.descriptor import Descriptor
    from piezowatch.monitor.pipeline import ActuatorPipeline

    pipe = ActuatorPipeline("s", "a", Descriptor.merge({}), stage_names=["features", "impacts"])
    fs, n = seg.sample_rate_hz, max(int(round(0.05 * seg.sample_rate_hz)), 1)
    events = []
    for k, lo in enumerate(range(0, seg.n_samples, n)):
        frame = make_frame(k, t0_ns + int(round(lo * 1e9 / fs)), fs, voltage=seg.v_v[lo:lo + n],
                           current=seg.i_a[lo:lo + n])
        events += [e for out in pipe.on_frame(frame) for e in out.events]
    events += [e for out in pipe.finish() for e in out.events]
    return events


def _pulse_ratios(seg: Segment) -> tuple[np.ndarray, np.ndarray]:
    """(sample index, charge / force-channel peak) of each detected impact of ``seg``."""
    fs = seg.sample_rate_hz
    idx, ratio = [], []
    f = np.asarray(seg.force_n, float)
    for e in detect_impacts(seg):
        onset = int(round(e["t_ns"] * fs / 1e9))
        end = onset + int(round(e["duration_s"] * fs))
        peak = impact_force(f, onset, end, fs)
        if peak is not None and peak > 0 and e["charge_c"] > 0:
            idx.append(onset)
            ratio.append(e["charge_c"] / peak)
    return np.array(idx, int), np.array(ratio)


def fit_d_eff(segments: list[Segment], held_out_frac: float = 0.25) -> Fit:
    """The charge per newton (``Fit.model == "d_eff"``): the median over the impacts of each
    segment's first part of charge / force peak; the held-out tail's impacts give the
    median relative error of the force it implies."""
    if not 0.0 <= held_out_frac < 1.0:
        raise ValueError(f"held_out_frac must be in [0, 1), got {held_out_frac!r}")
    segs = [s for s in segments if s.force_n is not None]
    CalibrationError = _calibration().CalibrationError
    if not segs:
        raise CalibrationError("the recording has no force channel: d_eff cannot be calibrated")
    fit_r, held_r = [], []
    for s in segs:
        idx, ratio = _pulse_ratios(s)
        cut = int(round(s.n_samples * (1.0 - held_out_frac)))
        fit_r.append(ratio[idx < cut])
        held_r.append(ratio[idx >= cut] if held_out_frac > 0 else ratio)
    fit_r, held_r = np.concatenate(fit_r), np.concatenate(held_r)
    if fit_r.size < 3:
        raise CalibrationError(f"{fit_r.size} impacts found in the force channel's recording: 3 or more needed")
    d_eff = float(np.median(fit_r))
    err = np.abs(held_r / d_eff - 1.0)
    return Fit("d_eff", {"d_eff_c_per_n": d_eff}, {
        "impacts": float(fit_r.size), "held_out_impacts": float(held_r.size),
        "held_out_median_force_err_frac": float(np.median(err)) if err.size else float("nan")})


class EventForce:
    """Impact events' ``force_n`` from the force network over the samples of the event
    (:func:`impact_force`), the last ``TAIL_S`` of the previous window kept for events
    that began there. State: that tail (JSON-serialisable)."""

    def __init__(self):
        self.tail: dict[str, Any] | None = None

    def apply(self, events: list[dict[str, Any]], window: Any, model: ForceModel) -> None:
        ch = window.channels
        if "displacement" not in ch or not ch["voltage"].size:
            self.tail = None
            return
        fs = window.sample_rate_hz
        v, i, d, t0 = ch["voltage"], ch["current"], ch["displacement"], window.t0_ns
        if self.tail is not None and not window.after_discontinuity and self.tail["fs"] == fs:
            v, i, d = (np.concatenate([np.asarray(self.tail[k], float), x]) for k, x in (("v", v), ("i", i), ("d", d)))
            t0 = self.tail["t0_ns"]
        f_est = model.force(v, i, d) if events else None
        for e in events:
            onset = int(round((e["t_ns"] - t0) * fs / 1e9))
            force = impact_force(f_est, onset, onset + int(round(e["duration_s"] * fs)), fs)
            if force is not None:
                e["force_n"] = force
        n = min(int(round(TAIL_S * fs)), v.size)
        self.tail = {"fs": fs, "t0_ns": int(t0 + round((v.size - n) * 1e9 / fs)),
                     "v": v[-n:].tolist(), "i": i[-n:].tolist(), "d": d[-n:].tolist()}

    def to_dict(self) -> dict[str, Any] | None:
        return self.tail

    def load(self, state: dict[str, Any] | None) -> None:
        self.tail = state


def calibrated_force(ctx: Any) -> tuple[float | None, ForceModel | None]:
    """(calibrated d_eff [C/N], force network) from the context's parameters
    (``ctx.params("d_eff")``, ``ctx.params("force_mlp")``), None for what is not calibrated."""
    get = getattr(ctx, "params", None)
    if not callable(get):
        return None, None
    d_eff, net = get("d_eff"), get("force_mlp")
    d = None if d_eff is None else d_eff.get("d_eff_c_per_n")
    if d is not None:
        if np.ndim(d) != 0 or np.asarray(d).dtype.kind not in "iuf" or not (np.isfinite(d) and d > 0):
            raise ValueError(f"d_eff_c_per_n: must be a positive number, got {d!r}")
        d = float(d)
    return d, None if net is None else ForceModel.from_params(net)
