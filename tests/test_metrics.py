"""/metrics rendering against a real SQLite file the alert service has not set up."""

import logging
import sqlite3

from piezowatch.monitor.metrics import registry, render


class FakeMonitor:
    def __init__(self, db_path):
        self.alerts = type("A", (), {"db_path": str(db_path)})()

    def counters(self):
        return {"iv_messages": 5, "actuators": {"s/a": {"frames": 4, "samples": 4000, "bad_by_reason": {},
                                                        "bad_meta": 0, "stream": {"duplicates": 1}}}}

    def latest_records(self):
        return {"s/a": {"t_ns": 2 * 10**9, "ipp_a": 0.125, "temp_rise_c": float("nan")}}


def test_alert_tables_missing_is_logged_and_the_pipeline_families_still_served(tmp_path, caplog):
    db = tmp_path / "alerts.sqlite"
    sqlite3.connect(db).close()  # a database without the alert service's schema
    with caplog.at_level(logging.WARNING, logger="piezowatch.metrics"):
        text = render(registry(FakeMonitor(db))).decode()
    assert 'piezowatch_actuator_current_peak_to_peak_amperes{actuator="a",site="s"} 0.125' in text
    assert 'piezowatch_stream_anomalies_total{actuator="a",kind="duplicates",site="s"} 1.0' in text
    assert "piezowatch_actuator_temperature_rise_celsius" not in text  # NaN: no estimate, no sample
    assert "piezowatch_alerts" not in text
    assert any("no such table" in r.getMessage() for r in caplog.records)
