"""What the live monitor needs of the alert service, and an in-memory stand-in for tests.

The real one is :class:`piezowatch.monitor.alerts.AlertService` (SQLite, outbox,
deliveries), built from the configuration by :func:`default_alert_sink`.
"""

from __future__ import annotations

import threading
from typing import Protocol

from piezowatch.monitor.config import Config
from piezowatch.rules.alert import AlertEvent


class AlertSink(Protocol):
    """What the monitor needs of the alert service (``piezowatch.monitor.alerts``)."""

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def submit(self, event: AlertEvent) -> None: ...


class MemoryAlertSink:
    """Keeps transitions in memory: the seam used until an alert service is wired.

    ``active`` maps fingerprint to the newest non-resolved transition,
    ``history`` holds every transition submitted, oldest first.

    >>> s = MemoryAlertSink()
    >>> e = AlertEvent(rule="overheating", severity="warning", status="firing", t_ns=2, starts_at_ns=2,
    ...                labels={"alertname": "overheating", "site": "s", "actuator": "a"})
    >>> s.submit(e); len(s.active), len(s.history)
    (1, 1)
    >>> from dataclasses import replace
    >>> s.submit(replace(e, status="resolved", t_ns=9, ends_at_ns=9)); len(s.active), len(s.history)
    (0, 2)
    """

    def __init__(self, max_history: int = 10_000):
        self.active: dict[str, AlertEvent] = {}
        self.history: list[AlertEvent] = []
        self.max_history = max_history
        self._lock = threading.Lock()

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def submit(self, event: AlertEvent) -> None:
        with self._lock:
            if event.status == "resolved":
                self.active.pop(event.fingerprint, None)
            else:
                self.active[event.fingerprint] = event
            self.history.append(event)
            del self.history[:-self.max_history]


def default_alert_sink(config: Config) -> AlertSink:
    """The alert service (``piezowatch.monitor.alerts``): SQLite in ``state.dir``, outbox, deliveries."""
    from piezowatch.monitor.alerts import AlertService
    from piezowatch.monitor.config import delivery_kwargs

    return AlertService(config.state.dir, **delivery_kwargs(config))


