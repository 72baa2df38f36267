"""``piezowatch demo``: the monitor and a simulated fleet, over real zenoh on loopback.

The monitor is its own router on ``tcp/127.0.0.1:7447`` (or a free port when
that one is taken); a simulated fleet of actuators, some with faults
scheduled, connects to it as a driver would. The live table is built the way
any consumer of the monitor would build it: from its ``state`` and ``alerts``
topics, through a third zenoh session. With ``--duration`` it exits after that
many seconds with a summary per actuator: the faults it saw, when, and against
the simulator's ground truth.
"""

from __future__ import annotations

import json
import queue
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import click

from piezowatch.ingest import zenoh_io

DEMO_FAULTS = ("broken_wire", "breakdown", "intermittent_wire", "insulation_decay", "depolarisation")


def free_port(preferred: int) -> int:
    for port in (preferred, 0):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise OSError("no free loopback port")


@dataclass
class ActuatorView:
    """What the demo has heard about one actuator on the monitor's topics."""

    record: dict[str, Any] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)
    firing: dict[str, dict] = field(default_factory=dict)      # fingerprint -> alert
    alerts_seen: list[dict] = field(default_factory=list)       # every alert that fired
    events: list[dict] = field(default_factory=list)


class Watcher:
    """Subscribes to ``piezowatch/**`` and keeps the latest view per actuator."""

    def __init__(self, session):
        self.views: dict[str, ActuatorView] = {}
        self.skipped = 0  # messages on piezowatch/** that are not a state or alert object
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.sub = session.declare_subscriber(
            "piezowatch/**", lambda s: self.inbox.put((str(s.key_expr), s.payload.to_bytes())))

    def pump(self) -> None:
        while True:
            try:
                key, payload = self.inbox.get_nowait()
            except queue.Empty:
                return
            try:
                msg = json.loads(payload)
                self._take(key, msg)
            except (ValueError, KeyError, TypeError, AttributeError):
                self.skipped += 1  # not ours, or not an object: the table goes on

    def _take(self, key: str, msg: dict[str, Any]) -> None:
        if key.endswith("/state"):
            v = self.views.setdefault(f"{msg['site']}/{msg['actuator']}", ActuatorView())
            v.record = msg.get("record") or v.record
            v.counters = msg.get("counters") or v.counters
            v.events += msg.get("events") or []
        elif key.endswith("/alerts"):
            fp, labels = msg["fingerprint"], msg["labels"]  # checked before a view is made for it
            v = self.views.setdefault(f"{labels['site']}/{labels['actuator']}", ActuatorView())
            if msg.get("status") == "firing":
                v.firing[fp] = msg
                v.alerts_seen.append(msg)
            elif msg.get("status") == "resolved":
                v.firing.pop(fp, None)


def _num(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, (int, float)) else "–"


def table(views: dict[str, ActuatorView], elapsed_s: float):
    from rich.table import Table
    t = Table(title=f"piezowatch demo — {elapsed_s:5.1f} s", expand=False)
    t.add_column("actuator", no_wrap=True, min_width=12)
    for col in ("frames", "bad", "Hz", "Vpp V", "Ipp mA", "C nF", "T °C", "ΔT °C"):
        t.add_column(col, justify="right", no_wrap=True)
    t.add_column("state", min_width=10)
    for aid in sorted(views):
        v = views[aid]
        r = v.record
        firing = sorted({a["rule"] for a in v.firing.values()})
        state = ", ".join(firing) if firing else "ok"
        style = "bold red" if any(a.get("severity") == "critical" for a in v.firing.values()) else (
            "yellow" if firing else "green")
        t.add_row(aid, str(v.counters.get("frames", 0)), str(v.counters.get("bad_frames", 0)),
                  _num(r.get("drive_hz"), ".0f"), _num(r.get("vpp_v"), ".0f"),
                  _num((r.get("ipp_a") or 0) * 1e3 if r.get("ipp_a") is not None else None, ".1f"),
                  _num((r.get("capacitance_f") or 0) * 1e9 if r.get("capacitance_f") is not None else None, ".0f"),
                  _num(r.get("temp_c"), ".1f"), _num(r.get("temp_rise_c"), ".1f"),
                  f"[{style}]{state}[/{style}]" + (f" ({len(v.events)} impacts)" if v.events else ""))
    return t


def summary(views: dict[str, ActuatorView], truth: dict[str, Any], t0_ns: int) -> str:
    lines = ["", "summary per actuator (times in s from the start of the run):"]
    acts = truth.get("actuators", {})
    faults = {aid: t.get("faults", []) for aid, t in acts.items()}
    for aid in sorted(set(views) | set(faults)):
        v = views.get(aid, ActuatorView())
        r = v.record
        head = (f"  {aid}: {v.counters.get('frames', 0)} frames, {v.counters.get('bad_frames', 0)} bad; "
                f"T {_num(r.get('temp_c'), '.1f')} °C (rise {_num(r.get('temp_rise_c'), '.1f')} °C)")
        lines.append(head)
        for f in faults.get(aid, []):
            lines.append(f"      injected {f.get('kind')} at {f.get('onset_s', 0):.1f} s")
        for a in v.alerts_seen:
            lines.append(f"      alert {a['rule']} ({a['severity']}) from {(a['starts_at_ns'] - t0_ns) / 1e9:.1f} s: "
                         f"{a.get('annotations', {}).get('summary', '')}")
        simulated = len(acts.get(aid, {}).get("impacts", []))
        if v.events or simulated:
            lines.append(f"      impacts: {len(v.events)} detected, {simulated} simulated")
        if not faults.get(aid) and not v.alerts_seen:
            lines.append("      healthy, no alerts")
    return "\n".join(lines)


@click.command("demo")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds (default: until Ctrl-C).")
@click.option("--actuators", "n", type=int, default=8, show_default=True)
@click.option("--seed", type=int, default=1, show_default=True)
@click.option("--port", type=int, default=7447, show_default=True, help="Router port on 127.0.0.1 (a free one if taken).")
@click.option("--http-port", type=int, default=8321, show_default=True, help="HTTP API port (a free one if taken).")
@click.option("--state-dir", type=click.Path(file_okay=False), default=None, help="Default: a temporary folder.")
def demo_cmd(duration: float | None, n: int, seed: int, port: int, http_port: int, state_dir: str | None) -> None:
    """Monitor plus a simulated fleet of N actuators (some faulty) on loopback, with a live table."""
    from rich.console import Console
    from rich.live import Live

    from piezowatch.models.sim.fleet import Fleet as SimFleet, LiveFleet
    from piezowatch.monitor.config import load_config
    from piezowatch.monitor.service import Monitor

    if n < 1:
        raise click.BadParameter("at least one actuator", param_hint="--actuators")
    console = Console(stderr=False)
    endpoint = f"tcp/127.0.0.1:{free_port(port)}"
    state_dir = state_dir or tempfile.mkdtemp(prefix="piezowatch-demo-")
    config = load_config(None, overrides={"zenoh": {"listen": [endpoint]}, "state": {"dir": state_dir},
                                          "http": {"listen": f"127.0.0.1:{free_port(http_port)}"}})
    run_s = duration if duration is not None else 3600.0
    faults = [f"{kind}@{run_s * (0.25 + 0.5 * k / len(DEMO_FAULTS)):.1f}"
              for k, kind in enumerate(DEMO_FAULTS[: max(0, n - 3)])]
    sim = SimFleet(n=n, seed=seed, preset="piezo1", faults=faults, duration_s=run_s, site="demo",
                   t0_ns=time.time_ns(), impact_rate_hz=0.05)
    monitor = Monitor(config)
    monitor.start()
    console.print(f"monitor: zenoh router on {endpoint}, dashboard and API on http://{config.http.listen}/, "
                  f"state in {state_dir}")
    watch_session = zenoh_io.open_session("peer", [], [endpoint])
    watcher = Watcher(watch_session)
    drivers = LiveFleet(sim, connect=[endpoint], speed=1.0)
    drivers.start(run_s)
    start = time.monotonic()
    try:
        with Live(table(watcher.views, 0.0), console=console, refresh_per_second=2, transient=False) as live:
            while time.monotonic() - start < run_s and drivers._thread is not None and drivers._thread.is_alive():
                time.sleep(0.5)
                watcher.pump()
                live.update(table(watcher.views, time.monotonic() - start))
    except KeyboardInterrupt:
        pass
    finally:
        drivers.stop()
        drivers.join()
        time.sleep(1.0)  # the last windows and alerts reach the watcher
        watcher.pump()
        monitor.stop()
        watch_session.close()
    if drivers.error is not None:
        console.print(f"[red]simulated drivers failed: {drivers.error}[/red]")
    console.print(summary(watcher.views, drivers.truth(), sim.t0_ns))
    sys.exit(1 if drivers.error is not None else 0)
