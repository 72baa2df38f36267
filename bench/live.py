"""The live monitor at fleet size: N actuators over real zenoh against ``piezowatch run --workers W``.

For each N: first the floor, then the monitor with each W. Separate publisher
processes (bench/live_roles.py) send N actuators of 20 kS/s V+I in 0.1 s
frames at real-time pace; a probe process takes the delays from each window's
last sample to its record on the state topic, and to each alert transition on
the alerts topic (one actuator in 25 loses its current for 4 s every 15 s).

- floor: a process that receives and decodes every frame, nothing else (zenoh
  receive path + ``ingest.frame.decode``), on the same publishers: its CPU per
  actuator is what any Python monitor pays; ``x floor`` is the monitor's CPU
  per actuator over it.
- lost: frames sent minus frames the monitor accepted (its API, after the
  publishers stopped and the queue emptied); ``lag`` is how far the publishers
  fell behind real time (BLOCK congestion control holds a publisher back rather
  than drop: a monitor that cannot keep up shows as lag).
- CPU per actuator: the monitor's processes (launcher and workers), user +
  system, over the measured span, in milli-cores per actuator.
- memory per actuator: the monitor processes' RSS at the end minus before the
  first frame, over N (queues and allocator arenas included).
- cores: the monitor's processes; launc: the launcher alone (router, discovery,
  API, delivery); pubs: the publisher processes, which share the host.

A run passes with 0 frames lost, publishers less than 1 s behind, and p99
<= 250 ms on the state topic and on the alerts topic; ``--find`` then bisects between the largest N that passed and the
smallest that failed. ``--soak-s S`` runs one (N, W) for S seconds and prints
the memory every ``--soak-every`` seconds and its slope (flat = no leak).

    python bench/live.py [--actuators 100,200,400] [--workers 1,2] [--seconds 30] [--find]
    python bench/live.py --actuators 200 --workers 2 --soak-s 3600
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

HERE = Path(__file__).resolve().parent
TICK = os.sysconf("SC_CLK_TCK")
P99_MAX_MS = 250.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SPAWNED: list[subprocess.Popen] = []


def spawn_role(role: str, **args) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, str(HERE / "live_roles.py"), role, json.dumps(args)],
                         stdout=subprocess.PIPE, text=True)
    SPAWNED.append(p)
    assert p.stdout.readline().strip() == "ready", f"{role} did not start"
    return p


def reap() -> None:
    """Kill what a run left behind (an error, a Ctrl-C): no publisher outlives the bench."""
    while SPAWNED:
        p = SPAWNED.pop()
        if p.poll() is None:
            p.kill()
            p.wait()


def result(p: subprocess.Popen, timeout: float = 120) -> dict:
    out, _ = p.communicate(timeout=timeout)
    return json.loads(out.strip().splitlines()[-1])


def tree(pid: int) -> list[int]:
    """``pid`` and its descendants."""
    out = [pid]
    for t in Path(f"/proc/{pid}/task").glob("*/children"):
        for child in t.read_text().split():
            out += tree(int(child))
    return out


def cpu_s(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / TICK
    return total


def rss_mb(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
        except OSError:
            continue
    return total


def start_ns(lead_s: float = 3.0) -> int:
    """The first frame's t0: a 0.5 s boundary of the wall clock, lead_s from now."""
    now = time.time_ns() + int(lead_s * 1e9)
    return now - now % 500_000_000 + 500_000_000


def publishers(endpoint: str, n: int, count: int, t0_ns: int, seconds: float) -> list[subprocess.Popen]:
    per = -(-n // count)
    return [spawn_role("publisher", endpoint=endpoint, first=k, count=min(per, n - k), start_ns=t0_ns,
                       seconds=seconds) for k in range(0, n, per)]


def sleep_until(t_ns: int) -> None:
    time.sleep(max(0.0, (t_ns - time.time_ns()) / 1e9))


def measure_floor(n: int, args) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    fl = spawn_role("floor", listen=ep, seconds=args.floor_s + 10)
    t0 = start_ns()
    pubs = publishers(ep, n, args.publishers, t0, args.floor_s)
    sleep_until(t0 + int(2e9))
    c0, w0 = cpu_s([fl.pid]), time.monotonic()
    sleep_until(t0 + int((args.floor_s - 0.5) * 1e9))
    c1, w1 = cpu_s([fl.pid]), time.monotonic()
    sent = sum(result(p)["sent"] for p in pubs)
    fl.send_signal(signal.SIGTERM)
    got = result(fl)
    reap()
    return {"cores": (c1 - c0) / (w1 - w0), "sent": sent, "frames": got["frames"]}


def monitor_config(tmp: Path, port: int, http_port: int) -> Path:
    cfg = tmp / "c.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n[state]\ndir = "{tmp / "state"}"\n'
                   f'[http]\nlisten = "127.0.0.1:{http_port}"\n')
    return cfg


def api(http_port: int, path: str, timeout: float = 10.0):
    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}{path}", timeout=timeout) as r:
        return json.loads(r.read())


def wait_ready(http_port: int, workers: int, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            h = api(http_port, "/healthz", timeout=2.0)
            if h.get("members", workers) >= workers:
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the monitor did not come up")


def accepted(http_port: int) -> tuple[int, int]:
    views = api(http_port, "/api/v1/actuators", timeout=30.0)
    frames = sum(v["counters"]["frames"] for v in views)
    missing = sum(v["counters"]["stream"].get("missing_frames", 0) for v in views)
    return frames, missing


def run_monitor(n: int, workers: int, args, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        port, http_port = free_port(), free_port()
        cfg = monitor_config(tmp, port, http_port)
        cmd = [sys.executable, "-m", "piezowatch.monitor.cli", "run", "--config", str(cfg), "--log-level", args.log_level]
        if workers > 1:
            cmd += ["--workers", str(workers)]
        mon = subprocess.Popen(cmd, cwd=tmp)
        try:
            wait_ready(http_port, workers)
            time.sleep(1.0)
            pids = tree(mon.pid)
            rss0 = rss_mb(pids)
            ep = f"tcp/127.0.0.1:{port}"
            t0 = start_ns()
            probe = spawn_role("probe", endpoint=ep, start_ns=t0, warmup_s=args.warmup, seconds=seconds + 60,
                               until_ns=t0 + int(seconds * 1e9))
            pubs = publishers(ep, n, args.publishers, t0, seconds)
            out = watch(mon.pid, t0, seconds, args, [p.pid for p in pubs])
            pub = [result(p, timeout=seconds + 120) for p in pubs]
            sent = sum(p["sent"] for p in pub)
            frames, missing = settle(http_port, sent)
            probe.send_signal(signal.SIGTERM)
            delays = result(probe)
            out.update(sent=sent, lost=sent - frames, missing=missing, rss0_mb=rss0,
                       lag_s=max(p["max_lag_s"] for p in pub), **delays)
        finally:
            mon.send_signal(signal.SIGTERM)
            try:
                out_code = mon.wait(timeout=120)
            finally:
                reap()
        out["exit"] = out_code
        return out


def watch(pid: int, t0: int, seconds: float, args, pub_pids: list[int]) -> dict:
    """CPU over the span after the warm-up (the monitor's processes, the launcher alone, the
    publishers); RSS samples (``--soak-every``) until the end."""
    sleep_until(t0 + int(args.warmup * 1e9))
    pids = tree(pid)
    c0, l0, p0, w0 = cpu_s(pids), cpu_s([pid]), cpu_s(pub_pids), time.monotonic()
    rss = [(0.0, rss_mb(pids))]
    end = t0 + int((seconds - 0.5) * 1e9)
    while time.time_ns() < end:
        sleep_until(min(end, time.time_ns() + int(args.soak_every * 1e9)))
        rss.append((time.monotonic() - w0, rss_mb(tree(pid))))
    pids = tree(pid)
    c1, l1, p1, w1 = cpu_s(pids), cpu_s([pid]), cpu_s(pub_pids), time.monotonic()
    span = w1 - w0
    return {"cores": (c1 - c0) / span, "launcher_cores": (l1 - l0) / span, "pub_cores": (p1 - p0) / span,
            "rss_mb": rss[-1][1], "rss_series": rss}


def settle(http_port: int, sent: int, timeout: float = 60.0) -> tuple[int, int]:
    """Frames accepted once the monitor has caught up (all of them, or no progress for 5 s)."""
    deadline, last, still = time.monotonic() + timeout, -1, time.monotonic()
    while True:
        frames, missing = accepted(http_port)
        if frames >= sent or time.monotonic() > deadline or time.monotonic() - still > 5.0:
            return frames, missing
        if frames != last:
            last, still = frames, time.monotonic()
        time.sleep(0.5)


def row(n: int, w: int, r: dict, floor: dict) -> str:
    mc = 1000 * r["cores"] / n
    fmc = 1000 * floor["cores"] / n
    mem = (r["rss_mb"] - r["rss0_mb"]) * 1024 / n
    s, a = r["state_ms"], r["alert_ms"]
    ok = passed(r)
    al = f"{a['p50']:6.0f} {a['p99']:6.0f}" if a.get("n") else f"{'-':>6s} {'-':>6s}"
    return (f"{n:5d} {w:3d} {r['lost']:6d} {r['lag_s']:6.2f} {s.get('p50', float('nan')):6.0f} "
            f"{s.get('p99', float('nan')):6.0f} {s.get('max', float('nan')):6.0f} {al} {a.get('n', 0):4d} "
            f"{mc:7.2f} {fmc:6.2f} {mc / fmc if fmc else float('nan'):6.1f} {mem:7.0f} "
            f"{r['cores']:5.2f} {r['launcher_cores'] if w > 1 else 0.0:5.2f} {r['pub_cores']:5.2f} {r['exit']:4d}  "
            f"{'pass' if ok else 'FAIL'}")


HEADER = (f"{'N':>5s} {'W':>3s} {'lost':>6s} {'lag_s':>6s} {'st_p50':>6s} {'st_p99':>6s} {'st_max':>6s} "
          f"{'al_p50':>6s} {'al_p99':>6s} {'al_n':>4s} {'mc/act':>7s} {'floor':>6s} {'xfloor':>6s} "
          f"{'KB/act':>7s} {'cores':>5s} {'launc':>5s} {'pubs':>5s} {'exit':>4s}")


def keeps_up(r: dict) -> bool:
    return r["lost"] == 0 and r["lag_s"] < 1.0 and r["state_ms"].get("p99", 1e9) < 2000.0


def passed(r: dict) -> bool:
    """Keeps up, and p99 within 250 ms on the state topic and (if any came) the alerts topic."""
    a = r["alert_ms"]
    return keeps_up(r) and r["state_ms"].get("p99", 1e9) <= P99_MAX_MS and \
        (not a.get("n") or a["p99"] <= P99_MAX_MS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--actuators", default="100,200,400")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--warmup", type=float, default=8.0)
    ap.add_argument("--floor-s", type=float, default=12.0)
    ap.add_argument("--publishers", type=int, default=2)
    ap.add_argument("--find", action="store_true", help="bisect the largest N that passes, per W")
    ap.add_argument("--soak-s", type=float, default=0.0, help="one long run of the first N and W")
    ap.add_argument("--soak-every", type=float, default=60.0)
    ap.add_argument("--json", help="also write every result to this file")
    ap.add_argument("--log-level", default="WARNING", help="the monitor's")
    args = ap.parse_args()
    ns = [int(x) for x in args.actuators.split(",")]
    ws = [int(x) for x in args.workers.split(",")]
    if args.soak_s:
        return soak(ns[0], ws[0], args)
    print(f"live bench: {os.cpu_count()} cores, 20 kS/s V+I, 0.1 s frames, {args.publishers} publisher processes, "
          f"{args.seconds:g} s per run ({args.warmup:g} s warm-up); delays in ms, CPU in milli-cores per actuator",
          flush=True)
    print(HEADER, flush=True)
    print("  (alert transitions expected: broken_wire firing and resolved; any other rule is printed below its row)")
    results = {}
    for n in ns:
        floor = measure_floor(n, args)
        for w in ws:
            results[(n, w)] = r = run_monitor(n, w, args, args.seconds)
            r["floor"] = floor
            print(row(n, w, r, floor), flush=True)
            others = {k: v for k, v in r["alerts"].items() if not k.startswith("broken_wire:")}
            if others:
                print(f"        other alerts: {others}", flush=True)
    if args.find:
        for w in ws:
            find(w, results, args)
    best = {w: max([n for (n, w2), r in results.items() if w2 == w and passed(r)], default=0) for w in ws}
    up = {w: max([n for (n, w2), r in results.items() if w2 == w and keeps_up(r)], default=0) for w in ws}
    print("largest N passing (0 lost, lag < 1 s, state and alert p99 <= 250 ms): "
          + ", ".join(f"W={w}: {best[w] or 'none'}" for w in ws), flush=True)
    print("largest N keeping up (0 lost, lag < 1 s, any delay): "
          + ", ".join(f"W={w}: {up[w] or 'none'}" for w in ws), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({f"{n},{w}": r for (n, w), r in results.items()}, default=str))


def find(w: int, results: dict, args) -> None:
    good = max([n for (n, w2), r in results.items() if w2 == w and passed(r)], default=0)
    bad = min([n for (n, w2), r in results.items() if w2 == w and not passed(r)], default=0)
    while bad and bad - good > max(20, good // 10):
        n = (good + bad) // 2
        floor = measure_floor(n, args)
        results[(n, w)] = r = run_monitor(n, w, args, args.seconds)
        r["floor"] = floor
        print(row(n, w, r, floor), flush=True)
        good, bad = (n, bad) if passed(r) else (good, n)


def soak(n: int, w: int, args) -> None:
    floor = measure_floor(n, args)
    r = run_monitor(n, w, args, args.soak_s)
    r["floor"] = floor
    print(HEADER)
    print(row(n, w, r, floor))
    series = r["rss_series"]
    for t, mb in series:
        print(f"  t={t:7.0f} s  RSS {mb:8.1f} MB  {(mb - r['rss0_mb']) * 1024 / n:7.0f} KB/actuator")
    if len(series) > 2:
        (ta, a), (tb, b) = series[1], series[-1]
        print(f"memory slope after the first sample: {(b - a) / max(tb - ta, 1) * 3600:+.1f} MB/h")


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # the finally blocks reap the children
    try:
        main()
    finally:
        reap()
