"""The forensics report for analysts: ``piezowatch.report.load(DIR)`` and the report's schema.

>>> import piezowatch.report as report
>>> report.SCHEMA["title"]
'piezowatch forensics report (report.json), version 1'

``load(DIR)`` returns an object whose ``series``, ``events`` and ``alerts`` are pandas
DataFrames (``time`` a timezone-aware UTC column beside ``t_ns``), from the tables
``piezowatch forensics --export parquet|csv`` wrote into DIR, or from DIR/report.json.
``validate(report)`` checks a report (the dict of report.json) against :data:`SCHEMA`
(``report.schema.json`` beside this file; docs/report.schema.json is the same file).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from piezowatch.monitor.tables import Tables, load, tables

SCHEMA_PATH = Path(__file__).with_name("report.schema.json")
SCHEMA: dict[str, Any] = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))

__all__ = ["SCHEMA", "SCHEMA_PATH", "Tables", "load", "tables", "validate"]


def validate(report: dict[str, Any]) -> None:
    """Raise ``jsonschema.ValidationError`` unless ``report`` validates against :data:`SCHEMA`,
    or ``ValueError`` when its actuators' series do not all have the same keys and lengths
    (what a JSON Schema cannot say)."""
    import jsonschema

    jsonschema.Draft202012Validator(SCHEMA, format_checker=jsonschema.FormatChecker()).validate(report)
    keys = None
    for aid, a in report["actuators"].items():
        series = a["series"]
        if keys is None:
            keys = list(series)
        if list(series) != keys:
            raise ValueError(f"{aid}: series keys differ from the first actuator's")
        lengths = {len(v) for v in series.values()}
        if len(lengths) > 1:
            raise ValueError(f"{aid}: series of different lengths {sorted(lengths)}")
