"""The monitor's HTTP API (issue 6): actuators, alerts, acks, silences, deliveries, /metrics.

FastAPI + uvicorn: both well kept, and FastAPI derives the OpenAPI schema
(``/openapi.json``) from the same type declarations that validate requests,
so the schema cannot drift from the code. The server runs in a thread of the
monitor on ``[http] listen`` (default ``127.0.0.1:8321``: loopback only).

Routes (all JSON but ``/metrics``, the dashboard's pages and its event stream; every
GET has a typed response model, :mod:`piezowatch.monitor.api_models`):

* ``GET /``, ``/actuator/{site}/{actuator}``, ``/alerts``: the dashboard
  (:mod:`piezowatch.monitor.dashboard`), ``GET /api/v1/history``,
  ``GET /api/v1/actuators/{site}/{actuator}/history``, ``GET /api/v1/stream`` (SSE)
* ``GET /healthz``
* ``GET /api/v1/actuators``, ``GET /api/v1/actuators/{site}/{actuator}``: latest state
* ``GET /api/v1/alerts?state=active|pending|firing|resolved|all``, ``GET /api/v1/alerts/history``
* ``POST /api/v1/alerts/{fingerprint}/ack``
* ``GET|POST /api/v1/silences``, ``DELETE /api/v1/silences/{id}``
* ``GET /api/v1/deliveries``, ``GET /api/v1/deliveries/{id}/attempts``
* ``GET /api/v1/endpoints``, ``POST /api/v1/endpoints/{name}/enable`` (after a 410 Gone)
* ``GET /metrics`` (Prometheus text, :mod:`piezowatch.monitor.metrics`)
* ``GET /docs``, ``GET /redoc``: the interactive API documentation (Swagger UI, ReDoc), its
  assets served by the monitor (``fastapi-offline``; FastAPI's own pages load them from a
  CDN): nothing comes from the internet, so an air-gapped plant has them too.

Mutating calls (POST, DELETE) need ``Authorization: Bearer <[http] token>``;
with no token configured they are refused (403), so a default install is
read-only. Bad input is a 4xx with a reason, never a 500.

>>> from fastapi.testclient import TestClient  # doctest: +SKIP
>>> client = TestClient(create_app(monitor))   # doctest: +SKIP
>>> check_listen("127.0.0.1:8321"), check_listen("[::1]:0")
(('127.0.0.1', 8321), ('::1', 0))
"""

from __future__ import annotations

import errno
import hmac
import os
import socket
import ssl
import threading
import time
from typing import Any, Literal

import uvicorn
from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field
from fastapi_offline import FastAPIOffline

from piezowatch.ingest.keys import actuator_id
from piezowatch.monitor import dashboard, metrics
from piezowatch.monitor.api_models import (ActuatorView, Alert, Attempt, Delivery, EndpointOut, Health, HistoryRow,
                                           SilenceOut)
from piezowatch.monitor.live import LiveFeed
from piezowatch.monitor.report import jsonable

NAME = r"^[A-Za-z0-9_.-]{1,64}$"
MAX_NS = 2**63 - 1  # SQLite INTEGER
ALERT_STATES = ("active", "pending", "firing", "resolved", "all")
OUTBOX_STATUSES = ("pending", "delivered", "rejected", "failed")


class AddressInUse(OSError):
    """The HTTP listen address is held by another process; ``address`` names it."""

    def __init__(self, address: str):
        self.address = address
        super().__init__(errno.EADDRINUSE, f"{address} is already in use")


def check_listen(listen: str) -> tuple[str, int]:
    """``host:port`` (IPv6 in brackets) to a bind address."""
    host, _, port = listen.rpartition(":")
    return host.strip("[]"), int(port)


def check_tls_files(cert: str, key: str) -> None:
    """Load the certificate and key now: a wrong pair is one line at start-up, not a
    server thread dying on its first connection."""
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as err:
        raise ValueError(f"http.tls_cert/tls_key: {cert!r} and {key!r} are no certificate and key pair: {err}") from None


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class AckRequest(Strict):
    by: str = Field(min_length=1, max_length=200, description="who acknowledges")
    comment: str = Field("", max_length=2000)


class MatcherIn(Strict):
    name: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    value: str = Field(max_length=2000)
    isRegex: bool = False
    isEqual: bool = True


class SilenceRequest(Strict):
    matchers: list[MatcherIn | str] = Field(min_length=1, max_length=50,
                                            description='label matchers, objects or strings like actuator="a1"')
    starts_at_ns: int | None = Field(None, ge=0, le=MAX_NS, description="event time; default now")
    ends_at_ns: int | None = Field(None, ge=0, le=MAX_NS)
    duration_s: float | None = Field(None, gt=0, le=10 * 365 * 86400, description="instead of ends_at_ns")
    created_by: str = Field(min_length=1, max_length=200)
    comment: str = Field("", max_length=2000)


class Created(BaseModel):
    id: str


class Done(BaseModel):
    ok: bool


def shard_of(monitor: Any, aid: str) -> str:
    """The process that runs ``aid``'s pipeline: the monitor's own answer when it shards
    its fleet (``shard_of``), else this process (host and pid)."""
    if hasattr(monitor, "shard_of"):
        return str(monitor.shard_of(aid))
    return f"{socket.gethostname()}:{os.getpid()}"


def create_app(monitor: Any, token: str | None = None, feed: LiveFeed | None = None) -> FastAPI:
    """The API over a running :class:`~piezowatch.monitor.service.Monitor`; ``feed`` (the
    dashboard's history and stream) is made and registered with the monitor when not given."""
    if feed is None:
        feed = LiveFeed(window_s=getattr(monitor, "window_s", 0.5))
        getattr(monitor, "listeners", []).append(feed)
    app = FastAPIOffline(title="piezowatch", version="1", swagger_ui_parameters={"validatorUrl": None},
                         description="Condition monitoring of piezoelectric actuators: live state, alerts, deliveries.")
    app.state.feed = feed
    bearer = HTTPBearer(auto_error=False)
    reg = metrics.registry(monitor)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC), name="static")
    app.include_router(dashboard.router(monitor, feed))

    def view(aid: str) -> dict[str, Any] | None:
        v = monitor.actuator_view(aid)
        if v is not None:
            v.setdefault("shard", shard_of(monitor, aid))   # a shard's view names its member already
        return v

    def require_token(cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if token is None:
            raise HTTPException(403, "mutating calls are disabled: no [http] token is configured")
        if cred is None or cred.scheme.lower() != "bearer" or not hmac.compare_digest(
                cred.credentials.encode("utf-8", "surrogatepass"), token.encode()):
            raise HTTPException(401, "a valid bearer token is required", headers={"WWW-Authenticate": "Bearer"})

    def service(method: str):
        svc = monitor.alerts
        if not hasattr(svc, method):
            raise HTTPException(501, f"the alert service in use has no {method}")
        return svc

    @app.exception_handler(UnicodeError)
    async def _unicode(_request: Request, err: UnicodeError):  # lone surrogates SQLite cannot store
        return JSONResponse({"detail": f"text cannot be encoded: {err}"}, status_code=400)

    @app.get("/healthz", response_model=Health)
    def healthz() -> dict[str, Any]:
        c = monitor.counters()
        out = {"status": "ok", "actuators": len(c["actuators"]), "queued": c.get("queued", 0)}
        if "members" in c:   # shards: the fleet's, answered by each live member
            out["members"] = c["members"]
        return out

    @app.get("/api/v1/actuators", response_model=list[ActuatorView])
    def actuators() -> list[dict[str, Any]]:
        """Every actuator seen, with its counters, latest window record and shard (shards: the
        whole fleet's)."""
        views = monitor.actuator_views()
        for v in views:
            v.setdefault("shard", shard_of(monitor, actuator_id(v["site"], v["actuator"])))
        return monitor_json(views)

    @app.get("/api/v1/actuators/{site}/{actuator}", response_model=ActuatorView, responses={404: {}})
    def actuator(site: str = Path(pattern=NAME), actuator: str = Path(pattern=NAME)) -> dict[str, Any]:
        view_ = view(actuator_id(site, actuator))
        if view_ is None:
            raise HTTPException(404, f"no actuator {site}/{actuator}")
        if hasattr(monitor.alerts, "active_alerts"):
            view_["alerts"] = [a for a in monitor.alerts.active_alerts()
                               if a["labels"].get("site") == site and a["labels"].get("actuator") == actuator]
        return monitor_json(view_)

    @app.get("/api/v1/alerts", response_model=list[Alert])
    def alerts(state: Literal[ALERT_STATES] = "active") -> list[dict[str, Any]]:  # type: ignore[valid-type]
        """Alerts by state; ``active`` = pending or firing (with ``suppressed``)."""
        svc = service("active_alerts")
        if state == "active":
            return monitor_json(svc.active_alerts())
        if state in ("pending", "firing"):
            return monitor_json([a for a in svc.active_alerts() if a["status"] == state])
        return monitor_json(svc.alerts(None if state == "all" else (state,)))

    @app.get("/api/v1/alerts/history", response_model=list[HistoryRow])
    def history(fingerprint: str | None = Query(None, max_length=64),
                limit: int = Query(100, ge=1, le=10_000)) -> list[dict[str, Any]]:
        """Transitions, notifications, acks and silences, newest first."""
        return monitor_json(service("history").history(fingerprint, limit))

    @app.post("/api/v1/alerts/{fingerprint}/ack", dependencies=[Depends(require_token)],
              responses={401: {}, 403: {}, 404: {}})
    def ack(body: AckRequest, fingerprint: str = Path(max_length=64)) -> Done:
        if not service("ack").ack(fingerprint, body.by, body.comment):
            raise HTTPException(404, f"no alert {fingerprint}")
        return Done(ok=True)

    @app.get("/api/v1/silences", response_model=list[SilenceOut])
    def silences() -> list[dict[str, Any]]:
        return service("silences").silences()

    @app.post("/api/v1/silences", dependencies=[Depends(require_token)], status_code=201,
              responses={400: {}, 401: {}, 403: {}})
    def add_silence(body: SilenceRequest) -> Created:
        now = time.time_ns()  # live, event time follows the wall clock closely enough for a default
        start = body.starts_at_ns if body.starts_at_ns is not None else now
        if body.ends_at_ns is not None:
            end = body.ends_at_ns
        elif body.duration_s is not None:
            end = min(start + int(body.duration_s * 1e9), MAX_NS)
        else:
            raise HTTPException(400, "give ends_at_ns or duration_s")
        matchers = [m if isinstance(m, str) else m.model_dump() for m in body.matchers]
        try:
            sid = service("add_silence").add_silence(matchers, start, end, body.created_by, body.comment)
        except (ValueError, TypeError) as err:
            raise HTTPException(400, str(err)) from None
        return Created(id=sid)

    @app.delete("/api/v1/silences/{silence_id}", dependencies=[Depends(require_token)],
                responses={401: {}, 403: {}, 404: {}})
    def expire_silence(silence_id: str = Path(max_length=64)) -> Done:
        if not service("expire_silence").expire_silence(silence_id):
            raise HTTPException(404, f"no active silence {silence_id}")
        return Done(ok=True)

    @app.get("/api/v1/deliveries", response_model=list[Delivery])
    def deliveries(endpoint: str | None = Query(None, max_length=2000),
                   status: Literal[OUTBOX_STATUSES] | None = None,  # type: ignore[valid-type]
                   fingerprint: str | None = Query(None, max_length=64),
                   limit: int = Query(100, ge=1, le=10_000)) -> list[dict[str, Any]]:
        """The delivery log: one row per notification per endpoint, newest first."""
        return service("deliveries").deliveries(endpoint, status, limit, fingerprint=fingerprint)

    @app.get("/api/v1/deliveries/{outbox_id}/attempts", response_model=list[Attempt])
    def attempts(outbox_id: int = Path(ge=1, le=MAX_NS)) -> list[dict[str, Any]]:
        """Every attempt of one notification: time, HTTP code, outcome, error, duration."""
        return monitor_json(service("attempts").attempts(outbox_id))

    @app.get("/api/v1/endpoints", response_model=list[EndpointOut])
    def endpoints() -> list[dict[str, Any]]:
        """Delivery endpoints; one that answered 410 Gone is disabled until re-enabled."""
        return service("endpoints").endpoints()

    @app.post("/api/v1/endpoints/{name:path}/enable", dependencies=[Depends(require_token)],
              responses={401: {}, 403: {}, 404: {}})
    def enable_endpoint(name: str = Path(max_length=2000)) -> Done:
        try:
            service("enable_endpoint").enable_endpoint(name)
        except KeyError:
            raise HTTPException(404, f"no endpoint {name!r}") from None
        return Done(ok=True)

    @app.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
    def prometheus() -> Response:
        return Response(metrics.render(reg), media_type=metrics.CONTENT_TYPE)

    return app


def monitor_json(obj: Any) -> Any:
    """Records may hold NaN; JSON has no NaN: they go out as null."""
    return jsonable(obj)


class HttpServer:
    """uvicorn in a thread. The socket is bound in :meth:`start`, so a port in use
    fails start-up at once with ``OSError`` instead of inside the thread."""

    def __init__(self, monitor: Any, listen: str, token: str | None = None):
        self.monitor = monitor
        self.host, self.port = check_listen(listen)
        http = monitor.config.http
        self.app = create_app(monitor, token if token is not None else http.token)
        self.tls = {"ssl_certfile": http.tls_cert, "ssl_keyfile": http.tls_key} if http.tls_cert else {}
        if self.tls:
            check_tls_files(http.tls_cert, http.tls_key)
        self.server: uvicorn.Server | None = None
        self.thread: threading.Thread | None = None
        self.sock: socket.socket | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'https' if self.tls else 'http'}://{host}:{self.port}"

    def start(self, timeout_s: float = 30.0) -> None:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError as err:
            sock.close()
            if err.errno == errno.EADDRINUSE:
                raise AddressInUse(f"{self.host}:{self.port}") from None
            raise OSError(err.errno, f"http listen {self.host}:{self.port}: {err.strerror}") from None
        self.sock = sock
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(self.app, log_level="warning", access_log=False, lifespan="off",
                                timeout_graceful_shutdown=5, **self.tls)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]},
                                       name="piezowatch-http", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"HTTP API on {self.url} did not start")
            time.sleep(0.01)

    def stop(self) -> None:
        feed = self.app.state.feed
        feed.close()  # event streams end, so the server's shutdown does not wait on them
        listeners = getattr(self.monitor, "listeners", [])
        if feed in listeners:
            listeners.remove(feed)
        if self.server is not None:
            self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(10.0)
        if self.sock is not None:
            self.sock.close()
        self.server = self.thread = self.sock = None
