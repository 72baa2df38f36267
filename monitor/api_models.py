"""Typed responses of the HTTP API: every GET declares one, so ``/openapi.json``
describes what a client gets (and FastAPI checks each answer against it).

Models allow extra fields: the API only adds fields within a version, and a client
generated from the schema keeps working. A window record is open-ended (its keys are
the estimators', listed in the README and docs/metrics.md): a map of key to number,
text, flag or null. Times are event time in int ns unless named ``*_wall_ns``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class Health(Out):
    status: Literal["ok"]
    actuators: int
    queued: int


class Counters(Out):
    frames: int = Field(0, description="accepted IV frames")
    samples: int = Field(0, description="accepted samples per channel")
    bad_frames: int = Field(0, description="rejected frames")
    bad_by_reason: dict[str, int] = Field(default_factory=dict, description="rejected frames by reason")
    bad_meta: int = Field(0, description="unusable meta messages")
    stream: dict[str, Any] = Field(default_factory=dict, description="duplicates, gaps, restarts, ...")


class Alert(Out):
    fingerprint: str = Field(description="Alertmanager's fingerprint of the final label set, 16 hex digits")
    rule: str
    severity: str
    status: Literal["pending", "firing", "resolved"]
    starts_at_ns: int
    ends_at_ns: int | None = None
    t_ns: int = Field(description="event time of the latest transition")
    labels: dict[str, str]
    annotations: dict[str, str]
    value: float | None = None
    notified: bool
    acked_by: str | None = None
    acked_at_ns: int | None = Field(None, description="wall-clock time of the acknowledgement")
    ack_comment: str | None = None
    suppressed: bool | None = Field(None, description="active alerts: firing but inhibited or silenced")


class Event(Out):
    kind: str
    t_ns: int
    peak_a: float | None = None
    charge_c: float | None = None
    force_n: float | None = None


class ActuatorView(Out):
    version: int
    site: str
    actuator: str
    shard: str = Field(description="the monitor process (shard) that runs this actuator's pipeline")
    t_ns: int | None = Field(None, description="event time of the latest window")
    record: dict[str, float | int | str | bool | list[Any] | dict[str, Any] | None] | None = Field(
        None, description="the latest window's record (README: What the monitor estimates)")
    counters: Counters
    descriptor: dict[str, Any]
    events: list[dict[str, Any]] = Field(default_factory=list, description="events not yet published")
    last_rx_wall_ns: int | None = None
    alerts: list[Alert] = Field(default_factory=list, description="its active alerts (one actuator's view only)")


class Series(Out):
    """Recent windows of one actuator (at most the dashboard's span, 10 min)."""

    t_ns: list[int]
    series: dict[str, list[float | None]] = Field(description="one value per window per key, null if unknown")
    events: list[Event]


class HistoryRow(Out):
    id: int
    fingerprint: str
    kind: str = Field(description="transition | suppressed | released | ack | silence | dropped")
    from_status: str | None = None
    to_status: str | None = None
    t_ns: int | None = None
    detail: dict[str, Any]
    wall_ns: int


class SilenceOut(Out):
    id: str
    matchers: list[dict[str, Any]]
    starts_at_ns: int
    ends_at_ns: int
    created_by: str
    comment: str
    created_wall_ns: int
    expired_wall_ns: int | None = None
    expired: bool


class Delivery(Out):
    id: int
    endpoint: str
    kind: str
    fingerprint: str
    t_ns: int
    webhook_id: str | None = None
    status: Literal["pending", "delivered", "rejected", "failed"]
    attempts: int
    next_attempt_wall_ns: int | None = None
    last_code: int | None = None
    last_error: str | None = None
    created_wall_ns: int
    done_wall_ns: int | None = None


class Attempt(Out):
    id: int
    outbox_id: int
    attempt: int
    wall_ns: int
    code: int | None = None
    outcome: str
    error: str | None = None
    duration_s: float | None = None
    next_attempt_wall_ns: int | None = None


class EndpointOut(Out):
    name: str
    url: str
    disabled: bool
    reason: str | None = None
    changed_wall_ns: int | None = None
