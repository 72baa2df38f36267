"""Push to a Prometheus Alertmanager (``[[alertmanager]] url``) through its
``POST /api/v2/alerts``, following the client contract Prometheus itself keeps
(prometheus/notifier): every firing alert is re-sent every
``resend_interval_s`` with ``endsAt`` = send time + 4 x the interval, so that
Alertmanager keeps it active and resolves it by itself only if piezowatch
disappears; a resolution is sent once (through the outbox, so it survives a
restart) with ``endsAt`` = the resolution's event time. Routing, silences and
inhibition then happen in Alertmanager, as users configured them there: the
local silence and inhibit stages apply to webhooks only.

>>> cfg = AlertmanagerConfig("http://127.0.0.1:9093/")
>>> cfg.alerts_url, cfg.name
('http://127.0.0.1:9093/api/v2/alerts', 'alertmanager:http://127.0.0.1:9093')
>>> a = {"fingerprint": "f", "status": "firing", "labels": {"alertname": "wear"}, "annotations": {},
...      "starts_at_ns": 10**18, "ends_at_ns": None}
>>> postable(a, "http://127.0.0.1:8321")
{'labels': {'alertname': 'wear'}, 'annotations': {}, 'startsAt': '2001-09-09T01:46:40Z', 'endsAt': None, 'generatorURL': 'http://127.0.0.1:8321/alerts'}
>>> finish([postable(a)], now_s=10**9, resend_interval_s=60)[0]["endsAt"]
'2001-09-09T01:50:40Z'
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import httpx

from .payload import generator_url, out_labels, rfc3339_ns
from .pipeline import RetryPolicy
from .store import AlertStore
from .webhook import USER_AGENT, SendResult

log = logging.getLogger("piezowatch.alerts")


@dataclass(frozen=True)
class AlertmanagerConfig:
    """One ``[[alertmanager]]``: base ``url``; ``resend_interval_s`` (Prometheus'
    ``resend_delay``, 1 min); ``timeout_s``; back-off as for webhooks."""

    url: str
    name: str | None = None
    timeout_s: float = 10.0
    resend_interval_s: float = 60.0
    initial_backoff_s: float = 1.0
    max_backoff_s: float = 60.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"alertmanager url {self.url!r}: must be http:// or https://")
        object.__setattr__(self, "url", self.url.rstrip("/"))
        if self.name is None:
            object.__setattr__(self, "name", f"alertmanager:{self.url}")
        # 0 or NaN would make the idle worker re-send (and poll) in a busy loop
        if not (0 < self.resend_interval_s < math.inf and self.timeout_s > 0):
            raise ValueError(f"alertmanager {self.url!r}: resend_interval_s and timeout_s must be finite and > 0")
        self.policy()  # back-off values checked at start-up (RetryPolicy raises)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AlertmanagerConfig":
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"[[alertmanager]]: unknown key(s) {sorted(unknown)}")
        return cls(**d)

    @property
    def alerts_url(self) -> str:
        return self.url + "/api/v2/alerts"

    def policy(self) -> RetryPolicy:
        return RetryPolicy(self.initial_backoff_s, self.max_backoff_s, self.jitter, None)


def postable(a: dict[str, Any], external_url: str = "") -> dict[str, Any]:
    """Alertmanager API v2 ``postableAlert``; ``endsAt`` None while firing (set at send time);
    ``generatorURL`` the actuator's dashboard page under ``external_url``."""
    return {"labels": out_labels(a), "annotations": dict(a.get("annotations") or {}),
            "startsAt": rfc3339_ns(a["starts_at_ns"]),
            "endsAt": rfc3339_ns(a["ends_at_ns"]) if a["status"] == "resolved" else None,
            "generatorURL": generator_url(external_url, a["labels"])}


def finish(alerts: list[dict[str, Any]], now_s: float, resend_interval_s: float) -> list[dict[str, Any]]:
    """Fill firing alerts' ``endsAt``: wall clock + 4 resend intervals (Prometheus'
    ValidUntil), because this is a lease on Alertmanager's clock, not event time."""
    until = rfc3339_ns(int((now_s + 4 * resend_interval_s) * 1e9))
    return [dict(a, endsAt=a["endsAt"] or until) for a in alerts]


class AlertmanagerSender:
    def __init__(self, cfg: AlertmanagerConfig, external_url: str = ""):
        self.cfg, self.name, self.url = cfg, cfg.name, cfg.alerts_url
        self.external_url = external_url
        self._last_resend = -math.inf  # re-send at the first idle moment (monotonic may be < interval after boot)
        self.resends = 0

    def _post(self, client: httpx.Client, alerts: list[dict[str, Any]]) -> SendResult:
        body = json.dumps(finish(alerts, time.time(), self.cfg.resend_interval_s)).encode()
        try:
            r = client.post(self.url, content=body, timeout=self.cfg.timeout_s,
                            headers={"content-type": "application/json", "user-agent": USER_AGENT})
        except httpx.HTTPError as e:
            return SendResult(None, None, f"{type(e).__name__}: {e}"[:500])
        return SendResult(r.status_code, r.headers.get("retry-after"), None if r.is_success else r.text[:500])

    def send(self, client: httpx.Client, row: dict[str, Any]) -> SendResult:
        return self._post(client, json.loads(row["body"]))

    def resend(self, client: httpx.Client, st: AlertStore) -> None:
        """Idle hook: re-post every firing alert once per ``resend_interval_s``."""
        now = time.monotonic()
        if now - self._last_resend < self.cfg.resend_interval_s:
            return
        self._last_resend = now
        firing = [postable(a, self.external_url) for a in st.firing()]
        if not firing:
            return
        res = self._post(client, firing)
        self.resends += 1
        if res.code is None or not 200 <= res.code < 300:
            log.warning("re-send of %d firing alerts to %s failed: %s %s", len(firing), self.name, res.code, res.error)
            self._last_resend = now - self.cfg.resend_interval_s + min(5.0, self.cfg.resend_interval_s)
