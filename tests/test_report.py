"""The forensics report's collector: whatever a stage puts in an event, report.json can hold it."""

import json

import numpy as np

from piezowatch.monitor.report import ActuatorReport


def test_event_with_arrays_and_nan_is_kept_as_json():
    r = ActuatorReport()
    r.add_event({"kind": "impact", "t_ns": np.int64(5), "peak_a": np.float32(0.25),
                 "trace_a": np.array([0.1, np.nan, 0.3]), "window": (1.5, float("inf"))})
    text = json.dumps(r.events, allow_nan=False)
    assert json.loads(text) == [{"kind": "impact", "t_ns": 5, "peak_a": 0.25,
                                 "trace_a": [0.1, None, 0.3], "window": [1.5, None]}]
