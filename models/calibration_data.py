"""What a calibration fits from: one actuator's contiguous run of samples.

``piezowatch calibrate`` reads a recording, splits each actuator's samples at gaps into
:class:`Segment` s, and hands them to every model whose channels they carry; each model
returns a :class:`Fit`: its parameters as plain numbers and arrays (so a parameter file
holds no code) and the error on the held-out tail of the data. The split is by time, not
at random: a model that only interpolates between neighbouring samples is not rewarded.

>>> import numpy as np
>>> t = np.arange(1000) / 1000.0
>>> seg = Segment("s/a", 1000.0, 0.0, np.sin(t), np.cos(t), None, None)
>>> fit_part, held_out = seg.split(0.25)
>>> fit_part.n_samples, held_out.n_samples, held_out.t0_s
(750, 250, 0.75)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Segment:
    """Samples of one actuator without a gap: voltage [V] and current [A] always,
    displacement [m] and force [N] when the recording has those channels (else None)."""

    actuator: str            # "<site>/<actuator>"
    sample_rate_hz: float
    t0_s: float              # event time of the first sample
    v_v: np.ndarray
    i_a: np.ndarray
    disp_m: np.ndarray | None = None
    force_n: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.v_v.size)

    def part(self, lo: int, hi: int) -> "Segment":
        """Samples [lo, hi) as a segment of their own."""
        cut = (lambda a: None if a is None else a[lo:hi])
        return Segment(self.actuator, self.sample_rate_hz, float(self.t0_s + lo / self.sample_rate_hz),
                       self.v_v[lo:hi], self.i_a[lo:hi], cut(self.disp_m), cut(self.force_n))

    def split(self, held_out_frac: float) -> tuple["Segment", "Segment"]:
        """(the first part to fit, the last ``held_out_frac`` to test on)."""
        k = int(round(self.n_samples * (1.0 - held_out_frac)))
        return self.part(0, k), self.part(k, self.n_samples)


@dataclass(frozen=True)
class Fit:
    """One model's calibration of one actuator.

    ``params``: plain floats, ints, strings and numpy arrays only (weights as arrays);
    ``report``: what ``calibrate`` prints, e.g. ``{"held_out_err_frac": 0.012}``, each
    figure named with its unit."""

    model: str
    params: dict[str, Any]
    report: dict[str, float] = field(default_factory=dict)
