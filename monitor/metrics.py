"""Prometheus metrics of the live monitor (issue 6), served on ``/metrics``.

Nothing is counted twice: a custom collector reads, at scrape time, the
counters the monitor and the pipelines keep anyway (:meth:`Monitor.counters`),
each actuator's latest record, and the alert service's SQLite database (read
only, its own connection) for alerts by rule and state and the delivery log.

Families (``site``/``actuator`` labels per actuator; names in Prometheus' conventions,
base units spelled out, counters ending in ``_total``; docs/metrics.md lists them all):

* ``piezowatch_build_info{version,python_version,zenoh_version}`` = 1, and the client
  library's ``process_*``, ``python_info`` and ``python_gc_*`` collectors
* ``piezowatch_messages_total{kind}``: received messages, kind ``iv|meta|cmd|ignored``
* ``piezowatch_frames_total``, ``piezowatch_samples_total``: accepted frames and samples
* ``piezowatch_bad_frames_total{reason}``: rejected frames by reason (docs/contract.md: IV frames)
* ``piezowatch_bad_meta_total``: meta messages that were not a usable descriptor
* ``piezowatch_stream_anomalies_total{kind}``: duplicates, gaps, restarts... (ingest.stream)
* ``piezowatch_actuator_*``: the latest window's estimates, each record key mapped by the
  declared table of :mod:`piezowatch.monitor.metric_names` (``temp_rise_c`` ->
  ``piezowatch_actuator_temperature_rise_celsius``, ``ipp_a`` ->
  ``piezowatch_actuator_current_peak_to_peak_amperes``, ...); bookkeeping keys are not
  exported, a key the table does not know is logged once and not exported
* ``piezowatch_alerts{rule,state}``: alerts known to the alert service by state
* ``piezowatch_delivery_attempts_total{endpoint,outcome}``, ``piezowatch_delivery_failures_total{endpoint}``,
  ``piezowatch_delivery_latency_seconds{endpoint}`` (histogram),
  ``piezowatch_outbox_notifications{endpoint,status}``

>>> fake = type("M", (), {"counters": lambda self: {"iv_messages": 3, "actuators": {"s/a": {
...     "frames": 2, "samples": 200, "bad_frames": 1, "bad_by_reason": {"magic": 1}, "bad_meta": 0,
...     "stream": {"duplicates": 0}}}},
...     "latest_records": lambda self: {"s/a": {"t_ns": 10**9, "temp_rise_c": 4.5, "complete": True}},
...     "alerts": None})()
>>> text = render(registry(fake)).decode()
>>> 'piezowatch_bad_frames_total{actuator="a",reason="magic",site="s"} 1.0' in text
True
>>> 'piezowatch_actuator_temperature_rise_celsius{actuator="a",site="s"} 4.5' in text
True
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import os
import platform
import sqlite3
from typing import Any, Iterator

from prometheus_client import CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric

from piezowatch.monitor import metric_names

log = logging.getLogger("piezowatch.metrics")

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
STREAM_KINDS = ("duplicates", "seq_gaps", "missing_frames", "time_gaps", "backwards", "restarts",
                "rate_changes", "overlaps")


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def build_info() -> GaugeMetricFamily:
    info = GaugeMetricFamily("piezowatch_build_info", "piezowatch build: always 1, the versions as labels",
                             labels=["version", "python_version", "zenoh_version"])
    info.add_metric([_version("piezowatch"), platform.python_version(), _version("eclipse-zenoh")], 1)
    return info


def _numeric(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class MonitorCollector:
    """A prometheus_client collector over a :class:`~piezowatch.monitor.service.Monitor`."""

    def __init__(self, monitor: Any):
        self.monitor = monitor
        self.unmapped: set[str] = set()  # numeric record keys the table does not know, logged once each

    def collect(self) -> Iterator[Metric]:
        yield build_info()
        c = self.monitor.counters()
        acts: dict[str, dict] = c.get("actuators", {})
        msgs = CounterMetricFamily("piezowatch_messages", "Messages received on the prefix, by kind", labels=["kind"])
        for kind, key in (("iv", "iv_messages"), ("meta", "meta_messages"), ("cmd", "cmd_messages"),
                          ("ignored", "ignored_keys")):
            msgs.add_metric([kind], c.get(key, 0))
        yield msgs
        for name, key, doc in (("piezowatch_windows", "windows", "Windows processed"),
                               ("piezowatch_processing_errors", "processing_errors", "Messages a stage failed on"),
                               ("piezowatch_alert_transitions", "alert_transitions", "Alert transitions emitted"),
                               ("piezowatch_publish_errors", "publish_errors", "State/alert publications that failed")):
            m = CounterMetricFamily(name, doc)
            m.add_metric([], c.get(key, 0))
            yield m
        q = GaugeMetricFamily("piezowatch_receive_queue_messages", "Messages received, not yet processed")
        q.add_metric([], c.get("queued", 0))
        yield q

        L = ["site", "actuator"]
        frames = CounterMetricFamily("piezowatch_frames", "Accepted IV frames", labels=L)
        samples = CounterMetricFamily("piezowatch_samples", "Accepted samples per channel", labels=L)
        bad = CounterMetricFamily("piezowatch_bad_frames", "Rejected IV frames by reason", labels=L + ["reason"])
        bad_meta = CounterMetricFamily("piezowatch_bad_meta", "Unusable meta messages", labels=L)
        anomalies = CounterMetricFamily("piezowatch_stream_anomalies", "Stream anomalies by kind", labels=L + ["kind"])
        for aid, a in sorted(acts.items()):
            lv = aid.split("/", 1)
            frames.add_metric(lv, a.get("frames", 0))
            samples.add_metric(lv, a.get("samples", 0))
            bad_meta.add_metric(lv, a.get("bad_meta", 0))
            for reason, n in sorted(a.get("bad_by_reason", {}).items()):
                bad.add_metric(lv + [reason], n)
            stream = a.get("stream", {})
            for kind in STREAM_KINDS:
                if kind in stream:
                    anomalies.add_metric(lv + [kind], stream[kind])
        yield from (frames, samples, bad, bad_meta, anomalies)

        last = GaugeMetricFamily("piezowatch_last_window_timestamp_seconds",
                                 "Event time of the latest window's middle", labels=L)
        families: dict[str, Metric] = {}
        for aid, rec in sorted(self.monitor.latest_records().items()):
            lv = aid.split("/", 1)
            if rec.get("t_ns") is not None:
                last.add_metric(lv, rec["t_ns"] / 1e9)
            for key, value in rec.items():
                if _numeric(value):  # None and NaN: no estimate this window, no sample
                    self._add(families, key, lv, float(value))
        yield last
        yield from families.values()
        yield from self._alert_metrics()

    def _add(self, families: dict[str, Metric], key: str, lv: list[str], value: float) -> None:
        m = metric_names.metric_for(key)
        if m is None:
            if key not in metric_names.BOOKKEEPING and key not in self.unmapped:
                self.unmapped.add(key)
                log.warning("record key %r is not in monitor/metric_names.py: not exported", key)
            return
        fam = families.get(m.name)
        if fam is None:
            cls = CounterMetricFamily if m.kind == "counter" else GaugeMetricFamily
            fam = families[m.name] = cls(m.name, m.help, labels=["site", "actuator"])
        fam.add_metric(lv, value * m.scale)

    def _alert_metrics(self) -> Iterator[Metric]:
        db = getattr(self.monitor.alerts, "db_path", None)
        if not db or not os.path.exists(db):
            return
        # A connection of our own, read-only: scrapes never contend with the writer's transactions.
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
        try:
            alerts = GaugeMetricFamily("piezowatch_alerts", "Alerts by rule and state", labels=["rule", "state"])
            for rule, status, n in conn.execute("SELECT rule, status, COUNT(*) FROM alerts GROUP BY rule, status"):
                alerts.add_metric([rule, status], n)
            yield alerts
            outbox = GaugeMetricFamily("piezowatch_outbox_notifications", "Notifications by endpoint and status",
                                       labels=["endpoint", "status"])
            for ep, status, n in conn.execute("SELECT endpoint, status, COUNT(*) FROM outbox GROUP BY endpoint, status"):
                outbox.add_metric([ep, status], n)
            yield outbox
            attempts = CounterMetricFamily("piezowatch_delivery_attempts", "Delivery attempts by outcome",
                                           labels=["endpoint", "outcome"])
            failures = CounterMetricFamily("piezowatch_delivery_failures", "Delivery attempts without a 2xx",
                                           labels=["endpoint"])
            fails: dict[str, int] = {}
            for ep, outcome, n in conn.execute(
                    "SELECT o.endpoint, a.outcome, COUNT(*) FROM attempts a JOIN outbox o ON o.id = a.outbox_id"
                    " GROUP BY o.endpoint, a.outcome"):
                attempts.add_metric([ep, outcome], n)
                if outcome != "delivered":
                    fails[ep] = fails.get(ep, 0) + n
            for ep in sorted({ep for (ep,) in conn.execute("SELECT DISTINCT endpoint FROM outbox")} | set(fails)):
                failures.add_metric([ep], fails.get(ep, 0))
            yield attempts
            yield failures
            latency = HistogramMetricFamily("piezowatch_delivery_latency_seconds",
                                            "Duration of delivery attempts", labels=["endpoint"])
            cols = ", ".join(f"SUM(a.duration_s <= {b})" for b in LATENCY_BUCKETS_S)
            for row in conn.execute(f"SELECT o.endpoint, COUNT(*), SUM(a.duration_s), {cols} FROM attempts a"
                                    " JOIN outbox o ON o.id = a.outbox_id GROUP BY o.endpoint"):
                ep, n, total = row[0], row[1], row[2] or 0.0
                buckets = [(str(b), int(k or 0)) for b, k in zip(LATENCY_BUCKETS_S, row[3:])] + [("+Inf", n)]
                latency.add_metric([ep], buckets, total)
            yield latency
        except sqlite3.Error as err:
            # the schema is not there yet (a service that never started), or the file is damaged:
            # the scrape still has the pipeline's families; say why the alert ones are missing
            log.warning("alert metrics skipped: %s: %s", db, err)
            return
        finally:
            conn.close()


def registry(monitor: Any) -> CollectorRegistry:
    """A registry of its own per monitor (several monitors in one process, e.g. tests), with
    the client's process, platform and garbage-collector collectors beside the monitor's."""
    reg = CollectorRegistry(auto_describe=False)
    ProcessCollector(registry=reg)
    PlatformCollector(registry=reg)
    GCCollector(registry=reg)
    reg.register(MonitorCollector(monitor))
    return reg


def render(reg: CollectorRegistry) -> bytes:
    return generate_latest(reg)
