"""Alertmanager webhook payload v4 and Standard Webhooks signatures (docs/contract.md: Alerts).

Times in the payload are the alert's event times rendered as RFC 3339 the way
Go's ``time.RFC3339Nano`` does (trailing zeros dropped); an alert not yet
resolved carries ``endsAt`` = ``0001-01-01T00:00:00Z`` as Alertmanager sends it.
The signature is ``v1,`` + base64(HMAC-SHA256(key, f"{id}.{timestamp}.{body}")),
key = base64-decoded secret after ``whsec_``.

>>> rfc3339_ns(1_700_000_000_123_000_000), rfc3339_ns(0), rfc3339_ns(None)
('2023-11-14T22:13:20.123Z', '1970-01-01T00:00:00Z', '0001-01-01T00:00:00Z')
>>> a = {"fingerprint": "f", "status": "resolved", "labels": {"alertname": "wear", "site": "s"},
...      "annotations": {}, "starts_at_ns": 10**18, "ends_at_ns": 10**18 + 5 * 10**9}
>>> p = build_payload([a], receiver="ops", group_key="{}/ops:{}", group_labels={})
>>> p["version"], p["status"], p["alerts"][0]["endsAt"], p["commonLabels"]
('4', 'resolved', '2001-09-09T01:46:45Z', {'alertname': 'wear', 'site': 's'})
>>> generator_url("https://pw.plant.example/", {"site": "line 3", "actuator": "a1"})
'https://pw.plant.example/actuator/line%203/a1'
>>> sign("whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw", "msg_p5jXN8AQM9LWM0D4loKWxJek", 1614265330,
...      b'{"test": 2432232314}')
'v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE='
"""

from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import hmac
import json
from typing import Any, Sequence
from urllib.parse import quote

from piezowatch.rules.alert import final_labels

ZERO_TIME = "0001-01-01T00:00:00Z"


def rfc3339_ns(t_ns: int | None) -> str:
    """Event time (int ns, Unix) as RFC 3339 in UTC, Go RFC3339Nano style."""
    if t_ns is None:
        return ZERO_TIME
    s, ns = divmod(int(t_ns), 1_000_000_000)
    base = _dt.datetime.fromtimestamp(s, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
    frac = f"{ns:09d}".rstrip("0")
    return f"{base}.{frac}Z" if frac else f"{base}Z"


def out_labels(a: dict[str, Any]) -> dict[str, str]:
    """Labels as sent (:func:`~piezowatch.rules.alert.final_labels`): the set the
    alert's fingerprint is computed over."""
    return final_labels(a["labels"], a.get("severity"))


def generator_url(external_url: str, labels: dict[str, str]) -> str:
    """Where the alert came from: its actuator's page of the monitor's dashboard at
    ``external_url`` (``[http] external_url``), or the alerts page for an alert of no
    actuator; empty when the monitor has no external URL."""
    if not external_url:
        return ""
    base = external_url.rstrip("/")
    site, actuator = labels.get("site"), labels.get("actuator")
    if site and actuator:
        return f"{base}/actuator/{quote(site, safe='')}/{quote(actuator, safe='')}"
    return f"{base}/alerts"


def alert_entry(a: dict[str, Any], external_url: str = "") -> dict[str, Any]:
    """One element of ``alerts[]`` from a stored alert state."""
    resolved = a["status"] == "resolved"
    return {
        "status": "resolved" if resolved else "firing",
        "labels": out_labels(a),
        "annotations": dict(a.get("annotations") or {}),
        "startsAt": rfc3339_ns(a["starts_at_ns"]),
        "endsAt": rfc3339_ns(a["ends_at_ns"]) if resolved else ZERO_TIME,
        "generatorURL": generator_url(external_url, a["labels"]),
        "fingerprint": a["fingerprint"],
    }


def _common(dicts: Sequence[dict[str, str]]) -> dict[str, str]:
    if not dicts:
        return {}
    first = dicts[0]
    return {k: v for k, v in sorted(first.items()) if all(d.get(k) == v for d in dicts[1:])}


def build_payload(alerts: Sequence[dict[str, Any]], *, receiver: str, group_key: str,
                  group_labels: dict[str, str], external_url: str = "") -> dict[str, Any]:
    """Alertmanager webhook_config payload, version 4, for one group."""
    entries = [alert_entry(a, external_url) for a in alerts]
    return {
        "version": "4",
        "groupKey": group_key,
        "truncatedAlerts": 0,
        "status": "firing" if any(e["status"] == "firing" for e in entries) else "resolved",
        "receiver": receiver,
        "groupLabels": dict(group_labels),
        "commonLabels": _common([e["labels"] for e in entries]),
        "commonAnnotations": _common([e["annotations"] for e in entries]),
        "externalURL": external_url,
        "alerts": entries,
    }


def encode_body(payload: dict[str, Any]) -> bytes:
    """The exact bytes sent and signed (frozen in the outbox, identical on every retry)."""
    return json.dumps(payload, separators=(",", ":"), sort_keys=False).encode()


# Secrets published in documentation: anyone can sign with them, so they are refused at
# start-up (the Standard Webhooks specification's example).
EXAMPLE_SECRETS = frozenset({"whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"})


def check_secret(secret: str) -> None:
    """Raise ``ValueError`` unless ``secret`` is a usable signing secret of one's own.

    >>> check_secret("whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw")
    Traceback (most recent call last):
    ...
    ValueError: webhook secret is the public example of the Standard Webhooks documentation: anyone can sign with it; make one with: echo "whsec_$(openssl rand -base64 32)"
    """
    secret_key(secret)
    if secret in EXAMPLE_SECRETS:
        raise ValueError("webhook secret is the public example of the Standard Webhooks documentation: anyone can "
                         'sign with it; make one with: echo "whsec_$(openssl rand -base64 32)"')


def secret_key(secret: str) -> bytes:
    """HMAC key of a Standard Webhooks secret (``whsec_`` + base64)."""
    if not secret.startswith("whsec_"):
        raise ValueError("webhook secret must start with 'whsec_' (Standard Webhooks)")
    try:
        return base64.b64decode(secret[len("whsec_"):], validate=True)
    except ValueError:
        raise ValueError("webhook secret after 'whsec_' is not valid base64") from None


def sign(secret: str, msg_id: str, timestamp_s: int, body: bytes) -> str:
    """``webhook-signature`` header value for one delivery attempt."""
    mac = hmac.new(secret_key(secret), f"{msg_id}.{int(timestamp_s)}.".encode() + body, hashlib.sha256)
    return "v1," + base64.b64encode(mac.digest()).decode()
