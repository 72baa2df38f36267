"""Recorder throughput and loss, against a floor measured in the same run.

Publishers in separate processes (``--publishers``, default 2) send IV frames of
``--actuators`` actuators at ``--fs`` samples/s each (``--frame`` samples a frame, 1000),
paced in real time for ``--seconds``, over real zenoh on loopback with BLOCK congestion
control; each frame is a simulated one re-stamped (seq, t0_ns) in place, so publishing
costs a put and no physics.

floor    = the same traffic into a subscriber that only counts (one process, router);
recorder = the same traffic into ``piezowatch record`` (stopped with SIGTERM afterwards,
           its files read back: every (actuator, seq) counted once).

Printed: frames/s and samples/s offered, received and written, the loss (published minus
recorded, which must be 0), the recorder's CPU use, and the ratio recorder / floor.

    python bench/bench_recorder.py [--actuators 200] [--fs 20000] [--seconds 20] [--publishers 2]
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
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
POOL = 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError("listener did not come up")


# --------------------------------------------------------------------------- children


def publish(connect: str, first: int, count: int, fs: float, frame_n: int, seconds: float, start_at: float) -> dict:
    import struct

    import numpy as np

    from piezowatch.ingest import zenoh_io
    from piezowatch.ingest.frame import encode
    from piezowatch.models.sim.fleet import Fleet

    fleet = Fleet(1, seed=first, duration_s=1.0, sample_rate_hz=fs, frame_samples=frame_n)
    frame = fleet.members[0].sim.next_frame()
    rng = np.random.default_rng(first)
    session = zenoh_io.open_session("peer", [], [connect])
    keys = [f"piezo/bench/act-{first + k:04d}/iv" for k in range(count)]
    pubs = [zenoh_io.data_publisher(session, key) for key in keys]
    # POOL frames per actuator, each the simulated one plus its own ADC-level noise: as hard to
    # compress as real samples (a repeated frame would compress to nothing and flatter the disk).
    v, i = frame.voltage_v, frame.current_a
    pool = [[bytearray(encode(frame.__class__(0, 0, fs, {
        "voltage": (v + rng.normal(0, 0.01, v.size)).astype(np.float32),
        "current": (i + rng.normal(0, 1e-4, i.size)).astype(np.float32)}))) for _ in range(POOL)] for _ in keys]
    frame_s = frame_n / fs
    n_frames = int(seconds / frame_s)
    t0 = 1_767_225_600_000_000_000
    while time.time() < start_at:
        time.sleep(0.001)
    begin = time.monotonic()
    sent = 0
    for k in range(n_frames):
        for frames, pub in zip(pool, pubs):
            buf = frames[k % POOL]
            struct.pack_into("<Qq", buf, 8, k, t0 + int(k * frame_s * 1e9))
            pub.put(bytes(buf))
            sent += 1
        delay = begin + (k + 1) * frame_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    elapsed = time.monotonic() - begin
    time.sleep(0.5)
    session.close()
    return {"sent": sent, "elapsed_s": elapsed, "samples": sent * frame_n}


def count(listen: str, seconds: float) -> dict:
    from piezowatch.ingest import zenoh_io

    session = zenoh_io.open_session("router", [listen], [])
    got = [0, 0]

    def on(sample):
        got[0] += 1
        got[1] += len(sample.payload.to_bytes())

    sub = session.declare_subscriber("piezo/**", on)
    print("ready", flush=True)
    time.sleep(seconds)
    sub.undeclare()
    session.close()
    return {"received": got[0], "bytes": got[1]}


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- the run


def start_publishers(args, endpoint: str) -> tuple[list[subprocess.Popen], float]:
    per = -(-args.actuators // args.publishers)
    start_at = time.time() + 3.0
    procs = []
    for p in range(args.publishers):
        first, n = p * per, min(per, args.actuators - p * per)
        spec = json.dumps([endpoint, first, n, args.fs, args.frame, args.seconds, start_at])
        procs.append(subprocess.Popen([sys.executable, __file__, "--child", "publish", spec], stdout=subprocess.PIPE, text=True))
    return procs, start_at


def gather(procs: list[subprocess.Popen]) -> dict:
    outs = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in procs]
    return {"sent": sum(o["sent"] for o in outs), "elapsed_s": max(o["elapsed_s"] for o in outs)}


def run_floor(args) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub = subprocess.Popen([sys.executable, __file__, "--child", "count", json.dumps([ep, args.seconds + 12])],
                           stdout=subprocess.PIPE, text=True)
    assert sub.stdout.readline().strip() == "ready"
    pubs, _ = start_publishers(args, ep)
    pub = gather(pubs)
    got = json.loads(sub.communicate(timeout=600)[0].strip().splitlines()[-1])
    return {**pub, **got}


def run_recorder(args) -> dict:
    from piezowatch.ingest import mcap_io

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(dir=args.tmp) as out:
        rec = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "record", "--listen", ep, "--out", out,
                                "--log-level", "WARNING"], stderr=subprocess.PIPE, text=True)
        wait_port(port, rec)
        cpu0 = cpu_s(rec.pid)
        pubs, start_at = start_publishers(args, ep)
        pub = gather(pubs)
        time.sleep(2.0)
        cpu = cpu_s(rec.pid) - cpu0
        rec.send_signal(signal.SIGTERM)
        summary = rec.communicate(timeout=120)[1].strip().splitlines()[-1]
        seen, size = set(), 0
        for path in Path(out).glob("*.mcap"):
            size += path.stat().st_size
            for m in mcap_io.read_messages(path):
                seen.add((m.key, int.from_bytes(m.data[8:16], "little")))
        return {**pub, "recorded": len(seen), "file_mb": size / 1e6, "cpu_s": cpu, "summary": summary}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuators", type=int, default=200)
    ap.add_argument("--fs", type=float, default=20_000.0)
    ap.add_argument("--frame", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--publishers", type=int, default=2)
    ap.add_argument("--tmp", default=None, help="folder for the recorder's files (default: the system's)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, spec = args.child
        print(json.dumps(publish(*json.loads(spec)) if kind == "publish" else count(*json.loads(spec))), flush=True)
        return
    offered = args.actuators * args.fs / args.frame
    print(f"{args.actuators} actuators x {args.fs / 1e3:g} kS/s, {args.frame}-sample frames: {offered:.0f} frames/s, "
          f"{args.actuators * args.fs / 1e6:.1f} MS/s offered, {args.seconds:g} s, {args.publishers} publisher processes")
    floor = run_floor(args)
    rec = run_recorder(args)
    for name, r, got in (("floor (count only)", floor, floor["received"]), ("recorder", rec, rec["recorded"])):
        rate = got / r["elapsed_s"]
        print(f"{name:20s} sent {r['sent']} in {r['elapsed_s']:.1f} s, kept {got}: {rate:.0f} frames/s, "
              f"{rate * args.frame / 1e6:.2f} MS/s, loss {r['sent'] - got}")
    print(f"recorder: {rec['file_mb']:.0f} MB of MCAP, {100 * rec['cpu_s'] / rec['elapsed_s']:.0f} % of a core; "
          f"{rec['summary']}")
    print(f"ratio recorder / floor (frames kept): {rec['recorded'] / max(1, floor['received']):.3f}")


if __name__ == "__main__":
    main()
