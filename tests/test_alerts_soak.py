"""Long alert-delivery runs (``make soak``): 10,000 transitions in order per
endpoint with a flapping receiver, and a receiver down for minutes."""

from __future__ import annotations

import time

import pytest

from piezowatch.monitor.alerts import AlertService
from piezowatch.monitor.alerts.payload import rfc3339_ns
from test_alerts_support import S, T0, Receiver, event, free_port, hook

pytestmark = [pytest.mark.soak, pytest.mark.timeout(1800)]  # beyond the suite's 300 s default


def test_10000_transitions_in_order_per_endpoint_with_a_flapping_receiver(tmp_path):
    steady = Receiver()
    flappy = Receiver(lambda n, h, p: (503, {}) if n % 7 == 3 else (200, {}))  # 1 answer in 7 fails
    try:
        hooks = [hook(steady.url, name="steady"), hook(flappy.url, name="flappy", initial_backoff_s=0.01, max_backoff_s=0.05)]
        with AlertService(str(tmp_path), webhooks=hooks, idle_poll_s=0.1) as svc:
            svc.start()
            evs = []
            for i in range(5000):
                a = f"a{i % 20}"
                evs += [event("wear", "firing", 2 * i, actuator=a), event("wear", "resolved", 2 * i + 1, starts_s=2 * i, actuator=a)]
            t = time.perf_counter()
            for k in range(0, len(evs), 50):
                svc.submit_many(evs[k:k + 50])
            assert svc.drain(900)
            dt = time.perf_counter() - t
            print(f"10000 transitions to 2 endpoints delivered in {dt:.1f} s ({10000 / dt:.0f}/s per endpoint)")
            assert svc.stats()["outbox"] == {"steady": {"delivered": 10000}, "flappy": {"delivered": 10000}}
        exp = []
        for i in range(5000):
            exp += [("firing", rfc3339_ns(T0 + 2 * i * S), "0001-01-01T00:00:00Z"),
                    ("resolved", rfc3339_ns(T0 + 2 * i * S), rfc3339_ns(T0 + (2 * i + 1) * S))]
        for r in (steady, flappy):
            got = r.accepted()
            seq = [(g["payload"]["alerts"][0]["status"], g["payload"]["alerts"][0]["startsAt"],
                    g["payload"]["alerts"][0]["endsAt"]) for g in got]
            assert seq == exp and len({g["id"] for g in got}) == 10000
        assert len(flappy.requests) > 10000 + 1000  # the failures were retried (~1 in 7)
        assert all(r["verified"] for r in steady.requests + flappy.requests)
    finally:
        steady.close(); flappy.close()


def test_receiver_down_for_three_minutes_then_up(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}/hook"
    with AlertService(str(tmp_path), webhooks=[hook(url, initial_backoff_s=1.0, max_backoff_s=30.0)], idle_poll_s=0.5) as svc:
        svc.start()
        for i in range(50):
            svc.submit(event("overheating", "firing", i, actuator=f"a{i}"))
        time.sleep(180)
        first = svc.deliveries(limit=1, oldest_first=True)[0]
        att = svc.attempts(first["id"])
        # back-off 1, 2, 4, 8, 16 s, then capped at 30 s (jitter lowers each by up to half)
        assert len(att) >= 6 and first["status"] == "pending"
        delays = [(a["next_attempt_wall_ns"] - a["wall_ns"]) / 1e9 for a in att]
        assert all(0 < d <= 30.0 for d in delays) and max(delays) > 15.0
        rx = Receiver(port=port)
        try:
            assert svc.drain(120)
            got = rx.accepted()
            assert [g["payload"]["alerts"][0]["labels"]["actuator"] for g in got] == [f"a{i}" for i in range(50)]
            assert got[0]["id"] == first["webhook_id"]
        finally:
            rx.close()
