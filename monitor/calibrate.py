"""``piezowatch calibrate PATH... --out FILE.toml``: fit each actuator's models from a recording.

The recordings (MCAP, read as ``forensics`` reads them) are cut per actuator into
:class:`~piezowatch.models.calibration_data.Segment` s at every discontinuity the stream
checks find (gap, driver restart, rate change) and wherever the channel set changes;
every registered model (:mod:`piezowatch.models.calibrated`) whose channels the segments
carry is fitted on each segment's first part and tested on its last ``--held-out-frac``.
A table of the held-out errors goes to stdout, the parameters to FILE.toml
(:mod:`piezowatch.monitor.params_file`), which ``run`` and ``forensics`` take with
``--params``.

Exit status: 0 when a model was fitted, 1 when none could be, 2 when no input could be
read, 73 when FILE.toml cannot be written.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import click
import numpy as np

from piezowatch.ingest import mcap_io, stream
from piezowatch.ingest.frame import Frame, FrameError, decode
from piezowatch.models.calibrated import fit_all
from piezowatch.models.calibration_data import Fit, Segment
from piezowatch.monitor import exit_codes
from piezowatch.monitor.forensics import split_topic

FIELDS = {"voltage": "v_v", "current": "i_a", "displacement": "disp_m", "force": "force_n"}
MIN_SEGMENT_S = 2.0


class _Open:
    """The segment being collected for one actuator."""

    def __init__(self, aid: str, frame: Frame):
        self.aid, self.fs, self.t0_ns = aid, frame.sample_rate_hz, frame.t0_ns
        self.names = tuple(sorted(set(frame.channels) & set(FIELDS)))
        self.pieces: dict[str, list[np.ndarray]] = {n: [] for n in self.names}

    def fits(self, frame: Frame) -> bool:
        return tuple(sorted(set(frame.channels) & set(FIELDS))) == self.names

    def add(self, frame: Frame) -> None:
        for n in self.names:
            self.pieces[n].append(np.asarray(frame.channels[n], np.float64))

    def close(self) -> Segment | None:
        cols = {FIELDS[n]: np.concatenate(p) for n, p in self.pieces.items() if p}
        if "v_v" not in cols or cols["v_v"].size < MIN_SEGMENT_S * self.fs:
            return None
        return Segment(self.aid, float(self.fs), self.t0_ns / 1e9, cols["v_v"], cols["i_a"],
                       cols.get("disp_m"), cols.get("force_n"))


def read_segments(paths: list[str]) -> tuple[dict[str, list[Segment]], list[dict[str, Any]]]:
    """``{actuator id: segments}`` of the recordings, and what reading each input found."""
    files, missing = mcap_io.expand_inputs(paths)
    reports: list[mcap_io.ReadReport] = []
    streams: dict[str, stream.StreamState] = {}
    open_: dict[str, _Open] = {}
    segments: dict[str, list[Segment]] = defaultdict(list)

    def close(aid: str) -> None:
        seg = open_.pop(aid).close()
        if seg is not None:
            segments[aid].append(seg)

    for msg in mcap_io.read_many(files, reports):
        where = split_topic(msg.key)
        if where is None or where[2] != "iv":
            continue
        aid = f"{where[0]}/{where[1]}"
        try:
            frame = decode(msg.data)
        except FrameError:
            continue
        streams[aid], verdict = stream.check_frame(streams.get(aid, stream.StreamState()), frame)
        if not verdict.accept:
            continue
        if aid in open_ and (verdict.discontinuity or not open_[aid].fits(frame)):
            close(aid)
        if aid not in open_:
            open_[aid] = _Open(aid, frame)
        open_[aid].add(frame)
    for aid in list(open_):
        close(aid)
    inputs = [{"path": p, "error": err} for p, err in missing]
    inputs += [{"path": r.path, "error": r.error, "cut_short": r.cut_short, "messages": r.messages} for r in reports]
    return dict(segments), inputs


def _figures(report: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in report.items()) or "-"


def report_table(fits: dict[str, list[Fit]], failed: dict[str, dict[str, str]],
                 segments: dict[str, list[Segment]]) -> str:
    """The fit report: one line per actuator and model, the held-out error figures."""
    rows = [("actuator", "model", "fit s", "held-out error")]
    for aid in sorted(set(fits) | set(failed)):
        seconds = sum(s.n_samples / s.sample_rate_hz for s in segments.get(aid, []))
        for fit in fits.get(aid, []):
            rows.append((aid, fit.model, f"{seconds:.0f}", _figures(fit.report)))
        for model, why in failed.get(aid, {}).items():
            rows.append((aid, model, f"{seconds:.0f}", f"not fitted: {why}"))
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows)


def calibrate(paths: list[str], out: str, held_out_frac: float = 0.25,
              actuators: tuple[str, ...] = ()) -> tuple[int, str]:
    """Fit, write ``out``; (exit status, the report table or the reason for failing)."""
    segments, inputs = read_segments(paths)
    if not any(i.get("messages") for i in inputs):
        reasons = "; ".join(f"{i['path']}: {i['error']}" for i in inputs if i.get("error")) or "no messages"
        return exit_codes.NOTHING_READ, f"no input could be read ({reasons})"
    if actuators:
        segments = {a: s for a, s in segments.items() if a in actuators}
    if not segments:
        return exit_codes.FAILED, f"no actuator with {MIN_SEGMENT_S:g} s of gap-free samples in the input"
    fits: dict[str, list[Fit]] = {}
    failed: dict[str, dict[str, str]] = {}
    for aid, segs in sorted(segments.items()):
        ok, bad = fit_all(segs, held_out_frac)
        if ok:
            fits[aid] = ok
        if bad:
            failed[aid] = bad
    table = report_table(fits, failed, segments)
    if not fits:
        return exit_codes.FAILED, table + "\nno model could be fitted"
    from piezowatch.monitor.params_file import write_params
    try:
        sidecar = write_params(out, fits)
    except OSError as err:
        return exit_codes.CANT_CREATE, f"--out {out}: {err.strerror or err}"
    return exit_codes.OK, table + f"\n-> {out}" + (f" (arrays in {sidecar})" if sidecar else "")


@click.command("calibrate")
@click.argument("paths", nargs=-1, required=True)
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="Parameter file to write (TOML; long arrays in a .npz beside it).")
@click.option("--held-out-frac", type=click.FloatRange(0.05, 0.5), default=0.25, show_default=True,
              help="Last fraction of each actuator's data kept out of the fit to measure its error.")
@click.option("--actuator", "actuators", multiple=True, metavar="SITE/ACTUATOR",
              help="Calibrate only these actuators (default: every one recorded).")
def calibrate_cmd(paths: tuple[str, ...], out: str, held_out_frac: float, actuators: tuple[str, ...]) -> None:
    """Fit every model the recordings' channels allow, per actuator, and write FILE.toml."""
    if not Path(out).parent.exists():
        click.echo(f"piezowatch calibrate: --out {out}: folder {Path(out).parent} does not exist", err=True)
        sys.exit(exit_codes.CANT_CREATE)
    status, text = calibrate(list(paths), out, held_out_frac, actuators)
    click.echo(text, err=status != exit_codes.OK)
    sys.exit(status)
