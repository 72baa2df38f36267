"""The processes of the live benchmark (bench/live.py): publishers, the probe, the floor.

- publisher: actuators of 20 kS/s V+I in 0.1 s frames at real-time pace, over
  real zenoh (BLOCK congestion control, as a driver should). The frames are the
  simulator's (piezo1, 100 Hz triangle at rated voltage), 2 s of them per
  template, looped seamlessly (whole drive and mains periods) with each
  actuator's own seq and t0 written into the header: so the monitor does its
  full work per window while a publisher costs a copy and a put per frame.
  Some actuators lose their current for a while (a broken wire) and get it
  back, so alert transitions happen during the run. Frame boundaries lie on the
  0.1 s grid of the wall clock, window boundaries on its 0.5 s grid: every
  actuator's window closes at the same moment (the worst case for a monitor).
- probe: subscribes to ``piezowatch/**`` and takes, for every record on a state
  topic, the delay from its window's last sample (``end_ns``) to its arrival,
  and for every alert transition from the last sample of the window that raised
  it (``t_ns`` + half a window).
- floor: zenoh receive and decode only (the same Feed the monitor uses, then
  ``ingest.frame.decode`` per frame): what any Python monitor pays per frame.

Each writes one JSON line of results to stdout when it ends (SIGTERM or its time is up).
"""

from __future__ import annotations

import json
import signal
import struct
import sys
import threading
import time

import numpy as np

FS_HZ = 20_000.0
FRAME_N = 2000                 # 0.1 s
LOOP_FRAMES = 20               # 2 s of frames per template
TEMPLATES = 4
WINDOW_NS = 500_000_000
FRAME_NS = 100_000_000
BROKEN_EVERY = 25              # one actuator in 25 loses its current for a while
BROKEN_START_S, BROKEN_FOR_S, BROKEN_PERIOD_S = 6.0, 4.0, 15.0


def templates(n: int = TEMPLATES) -> list[tuple[list[bytes], list[bytes]]]:
    """Per template: (healthy frames, broken-wire frames), encoded, seq and t0 to be patched."""
    from piezowatch.models.sim.fleet import healthy_and_broken_frames

    return [healthy_and_broken_frames(k, LOOP_FRAMES, FS_HZ, FRAME_N, 100 + k) for k in range(n)]


def is_broken(k: int, t_s: float) -> bool:
    """Actuator k's wire is broken at t_s seconds into the run."""
    if k % BROKEN_EVERY or t_s < BROKEN_START_S:
        return False
    return (t_s - BROKEN_START_S - (k // BROKEN_EVERY) % 5) % BROKEN_PERIOD_S < BROKEN_FOR_S


def publisher(endpoint: str, first: int, count: int, start_ns: int, seconds: float, site: str = "bench") -> dict:
    from piezowatch.ingest import zenoh_io
    from piezowatch.ingest.keys import iv_key, meta_key
    from piezowatch.models.sim.physics import ActuatorParams

    tpl = templates()
    session = zenoh_io.open_session("peer", [], [endpoint])
    names = [f"act-{k:04d}" for k in range(first, first + count)]
    ivs = [zenoh_io.data_publisher(session, iv_key("piezo", site, a)) for a in names]
    meta = ActuatorParams.preset("piezo1")
    for a in names:
        session.put(meta_key("piezo", site, a), json.dumps(meta.meta(site, a)).encode())
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    frames = int(round(seconds * 1e9 / FRAME_NS))
    sent, max_lag_s, buf = 0, 0.0, bytearray(len(tpl[0][0][0]))
    for j in range(frames):
        due_ns = start_ns + (j + 1) * FRAME_NS            # a frame goes out once its last sample is past
        wait = (due_ns - time.time_ns()) / 1e9
        if wait > 0 and stop.wait(wait):
            break
        max_lag_s = max(max_lag_s, -wait)
        t_s = j * FRAME_NS / 1e9
        for idx, pub in enumerate(ivs):
            k = first + idx
            healthy, broken = tpl[k % TEMPLATES]
            buf[:] = (broken if is_broken(k, t_s) else healthy)[j % LOOP_FRAMES]
            struct.pack_into("<Qq", buf, 8, j, start_ns + j * FRAME_NS)
            pub.put(bytes(buf))
            sent += 1
    session.close()
    return {"sent": sent, "frames_each": j + 1 if frames else 0, "max_lag_s": round(max_lag_s, 3)}


def probe(endpoint: str, start_ns: int, warmup_s: float, seconds: float, until_ns: int | None = None) -> dict:
    """Delays of state records and alert transitions after the warm-up, of windows that end
    before ``until_ns`` (the publishers' last frame: what comes after is their silence)."""
    from piezowatch.ingest import zenoh_io

    session = zenoh_io.open_session("peer", [], [endpoint])
    feed = zenoh_io.Feed(session, maxsize=1 << 16)
    feed.subscribe("piezowatch/**")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    state_ms, alert_ms, by_rule = [], [], {}
    from_ns = start_ns + int(warmup_s * 1e9)
    until_ns = until_ns or 2**63 - 1
    end = time.monotonic() + seconds
    while not stop.is_set() and time.monotonic() < end:
        for key, payload, recv_ns in feed.drain(4096) or _wait(feed):
            msg = json.loads(payload)
            if key.endswith("/state") and msg.get("record"):
                last_ns = msg["record"]["end_ns"]
                if from_ns <= last_ns <= until_ns:
                    state_ms.append((recv_ns - last_ns) / 1e6)
            elif key.endswith("/alerts"):
                last_ns = msg["t_ns"] + WINDOW_NS // 2
                if from_ns <= last_ns <= until_ns:
                    alert_ms.append((recv_ns - last_ns) / 1e6)
                    by_rule[f"{msg['rule']}:{msg['status']}"] = by_rule.get(f"{msg['rule']}:{msg['status']}", 0) + 1
    session.close()
    return {"state_ms": summary(state_ms), "alert_ms": summary(alert_ms), "alerts": by_rule}


def _wait(feed) -> list:
    try:
        return [feed.get(timeout=0.05)]
    except Exception:  # noqa: BLE001 - queue.Empty
        return []


def summary(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0}
    a = np.asarray(ms)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def floor(listen: str, seconds: float) -> dict:
    """Receive and decode every frame; CPU of this process is the floor."""
    from piezowatch.ingest import zenoh_io
    from piezowatch.ingest.frame import FrameError, decode

    session = zenoh_io.open_session("router", [listen], [])
    feed = zenoh_io.Feed(session)
    feed.subscribe("piezo/**")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    frames = bad = 0
    end = time.monotonic() + seconds
    while not stop.is_set() and time.monotonic() < end:
        for key, payload, _ in feed.drain(4096) or _wait(feed):
            if key.endswith("/iv"):
                try:
                    decode(payload)
                    frames += 1
                except FrameError:
                    bad += 1
    session.close()
    return {"frames": frames, "bad": bad}


def main() -> None:
    role, args = sys.argv[1], json.loads(sys.argv[2])
    print("ready", flush=True)
    out = {"publisher": publisher, "probe": probe, "floor": floor}[role](**args)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
