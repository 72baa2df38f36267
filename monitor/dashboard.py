"""The dashboard's routes: its three pages, their assets, recent history and the live stream.

Pages (HTML, their scripts in ``monitor/static``, nothing from the internet):

* ``GET /``: the fleet, one tile per actuator coloured by its worst active alert, with
  10-minute sparklines of temperature and Ipp and its shard; filter by site and state;
* ``GET /actuator/{site}/{actuator}``: live charts of one actuator (the page
  ``generatorURL`` of its alerts links to);
* ``GET /alerts``: active alerts and history; acknowledge and silence with the API token.

Data: ``GET /api/v1/history`` (every actuator's recent windows of a few keys, for the
sparklines), ``GET /api/v1/actuators/{site}/{actuator}/history`` (one actuator's chart
keys), and ``GET /api/v1/stream`` (server-sent events: ``window``, ``event`` and
``alert`` items as they happen; ``?actuator=site/name`` for one actuator, each window as
it is made; without it each actuator's newest window once a second; ``?types=alert`` for
some kinds only). Charts are
drawn with uPlot (monitor/static/vendor, MIT): 50 kB, made for streaming time series.
"""

from __future__ import annotations

import asyncio
import json
import pathlib
from typing import Any, AsyncIterator

from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import HTMLResponse, StreamingResponse

from piezowatch.ingest.keys import actuator_id
from piezowatch.monitor.api_models import Series
from piezowatch.monitor.live import CHART_KEYS, LiveFeed

STATIC = pathlib.Path(__file__).with_name("static")
NAME = r"^[A-Za-z0-9_.-]{1,64}$"
PAGES = {"fleet": "fleet.html", "actuator": "actuator.html", "alerts": "alerts.html"}
HEARTBEAT_S = 15.0
STREAM_TYPES = {"window", "event", "alert"}
FLEET_FLUSH_S = 1.0   # a fleet stream sends each actuator's newest window at most this often


def page(name: str) -> HTMLResponse:
    return HTMLResponse((STATIC / PAGES[name]).read_text(encoding="utf-8"),
                        headers={"cache-control": "no-cache"})


def sse(item: dict[str, Any]) -> bytes:
    """One server-sent event; NaN cannot occur (the feed sends null)."""
    return f"event: {item['type']}\ndata: {json.dumps(item, separators=(',', ':'))}\n\n".encode()


async def _stream(feed: LiveFeed, actuator: str | None, types: set[str], request: Request) -> AsyncIterator[bytes]:
    sub = feed.subscribe(actuator)
    try:
        yield b"retry: 2000\n\n"
        pending: dict[str, dict[str, Any]] = {}   # fleet stream: newest window per actuator
        loop = asyncio.get_running_loop()
        flush_at = loop.time() + FLEET_FLUSH_S
        while True:
            timeout = min(HEARTBEAT_S, max(0.0, flush_at - loop.time())) if pending else HEARTBEAT_S
            try:
                item = await asyncio.wait_for(sub.queue.get(), timeout)
            except asyncio.TimeoutError:
                item = {}
            if item is None or await request.is_disconnected():
                return
            if item and item["type"] not in types:
                continue
            if item.get("type") == "window" and actuator is None:
                pending[item["actuator"]] = item
            elif item:
                yield sse(item)
            if pending and loop.time() >= flush_at:
                for w in pending.values():
                    yield sse(w)
                pending.clear()
                flush_at = loop.time() + FLEET_FLUSH_S
            elif not item:
                yield b": keep-alive\n\n"
    finally:
        feed.unsubscribe(sub)


def router(monitor: Any, feed: LiveFeed) -> APIRouter:
    r = APIRouter()

    @r.get("/", include_in_schema=False)
    def fleet_page() -> HTMLResponse:
        return page("fleet")

    @r.get("/actuator/{site}/{actuator}", include_in_schema=False)
    def actuator_page(site: str = Path(pattern=NAME), actuator: str = Path(pattern=NAME)) -> HTMLResponse:
        return page("actuator")

    @r.get("/alerts", include_in_schema=False)
    def alerts_page() -> HTMLResponse:
        return page("alerts")

    @r.get("/api/v1/history", response_model=dict[str, Series])
    def fleet_history(keys: str = Query("temp_c,ipp_a", max_length=500, description="comma-separated chart keys"),
                      span_s: float = Query(600.0, gt=0, le=86_400)) -> dict[str, Any]:
        """Every actuator's recent windows of a few keys (the fleet page's sparklines)."""
        wanted = [k for k in keys.split(",") if k in CHART_KEYS]
        return {aid: feed.history(aid, wanted, span_s) for aid in feed.actuators()}

    @r.get("/api/v1/actuators/{site}/{actuator}/history", response_model=Series, responses={404: {}})
    def actuator_history(site: str = Path(pattern=NAME), actuator: str = Path(pattern=NAME),
                         span_s: float = Query(600.0, gt=0, le=86_400)) -> dict[str, Any]:
        """One actuator's recent windows of every chart key, and its impacts."""
        aid = actuator_id(site, actuator)
        if monitor.actuator_view(aid) is None:   # a monitor's own, or (shards) the fleet's
            raise HTTPException(404, f"no actuator {aid}")
        return feed.history(aid, CHART_KEYS, span_s)

    # Not in the OpenAPI schema: an event stream has no JSON response to describe, and never ends.
    @r.get("/api/v1/stream", include_in_schema=False)
    async def stream(request: Request, actuator: str | None = Query(None, max_length=129,
                                                                    pattern=r"^[A-Za-z0-9_.-]{1,64}/[A-Za-z0-9_.-]{1,64}$"),
                     types: str = Query("window,event,alert", max_length=100)):
        wanted = set(types.split(",")) & STREAM_TYPES
        if not wanted:
            raise HTTPException(422, f"types: some of {sorted(STREAM_TYPES)}")
        return StreamingResponse(_stream(feed, actuator, wanted, request), media_type="text/event-stream",
                                 headers={"cache-control": "no-cache", "x-accel-buffering": "no"})

    return r
