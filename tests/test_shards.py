"""Shards sharing a fleet: ``piezowatch run --workers 2`` as real processes over real zenoh.

Each actuator is monitored by exactly one worker (their owner tokens say which); a
worker killed with SIGKILL has its actuators taken over by the other within 5 s,
from its last checkpoint, with no alert lost and none delivered under a second
webhook-id; the launcher starts it again and it takes its own share back
without a frame lost; SIGTERM drains the lot and exits 0.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh

from piezowatch.ingest import zenoh_io

from piezowatch.monitor.checkpoints import CheckpointStore

from live_support import Drivers, free_port, wait_for
from test_alerts_support import SECRET, Receiver

pytestmark = pytest.mark.zenoh
OWNERS = "piezowatch/cluster/piezowatch/owner/**"


class Launcher:
    """``piezowatch run --workers N`` in a process of its own, on free ports."""

    def __init__(self, tmp_path: Path, workers: int = 2, hook_url: str | None = None, checkpoint_s: float = 2.0,
                 node: str = "t", connect: str | None = None):
        tmp_path.mkdir(parents=True, exist_ok=True)
        self.port, self.http_port = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.state = tmp_path / "state"
        links = f'connect = ["{connect}"]\n' if connect else ""
        text = (f'[zenoh]\nlisten = ["{self.endpoint}"]\n{links}[state]\ndir = "{self.state}"\n'
                f'checkpoint_s = {checkpoint_s}\n[http]\nlisten = "127.0.0.1:{self.http_port}"\n'
                f'[cluster]\nenabled = true\nnode = "{node}"\n')
        if hook_url:
            text += f'[[webhook]]\nurl = "{hook_url}"\nsecret = "{SECRET}"\ninitial_backoff_s = 0.2\nmax_backoff_s = 1.0\n'
        (tmp_path / "c.toml").write_text(text)
        self.log = open(tmp_path / "launcher.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "piezowatch.monitor.cli", "run", "--config",
                                      str(tmp_path / "c.toml"), "--workers", str(workers)],
                                     cwd=tmp_path, stdout=self.log, stderr=subprocess.STDOUT)
        self.session = zenoh_io.open_session("client", [], [self.endpoint]) if self._up() else None
        wait_for(lambda: self.api("/healthz").get("members", 0) >= workers, timeout_s=120, what=f"{workers} workers",
                 every_s=0.5)

    def _up(self) -> bool:
        wait_for(lambda: self._get("/healthz") is not None, timeout_s=60, what="the launcher's API", every_s=0.2)
        return True

    def _get(self, path):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}{path}", timeout=10) as r:
                return json.loads(r.read())
        except OSError:
            return None

    def api(self, path):
        out = self._get(path)
        return {} if out is None else out

    def owners(self) -> dict[str, list[str]]:
        """actuator id -> members holding it, from their liveliness tokens."""
        out: dict[str, list[str]] = collections.defaultdict(list)
        for reply in self.session.liveliness().get(OWNERS, timeout=3.0):
            if reply.ok is not None:
                *_, site, actuator, member = str(reply.ok.key_expr).split("/")
                out[f"{site}/{actuator}"].append(member)
        return dict(out)

    def worker_pids(self) -> dict[str, int]:
        out = {}
        for t in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            for pid in t.read_text().split():
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                    out[json.loads(cmd[-2])["member"]] = int(pid)
                except (OSError, ValueError, IndexError, KeyError):
                    continue
        return out

    def frames(self) -> dict[str, dict]:
        return {f"{v['site']}/{v['actuator']}": v["counters"] for v in self.api("/api/v1/actuators") or []}

    def stop(self) -> int:
        if self.session is not None:
            self.session.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=90)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.log.close()


def settled(launcher: Launcher, n: int, members: int):
    owners = launcher.owners()
    if len(owners) == n and all(len(m) == 1 for m in owners.values()) and \
            len({m[0] for m in owners.values()}) == members:
        return owners
    return None


def test_two_shards_split_a_fleet_each_actuator_owned_once(tmp_path):
    launcher = Launcher(tmp_path)
    drivers = Drivers(launcher.endpoint, 12).announce()
    try:
        owners = wait_for(lambda: settled(launcher, 12, 2), timeout_s=30, what="12 actuators dealt to 2 workers")
        per = collections.Counter(m[0] for m in owners.values())
        assert set(per) == {"t.0", "t.1"} and min(per.values()) >= 2     # rendezvous: both get a share
        drivers.start()
        time.sleep(4.0)
        drivers.stop()
        sent = sum(drivers.sent.values())
        c = wait_for(lambda: (lambda f: f if sum(x["frames"] for x in f.values()) >= sent else None)(launcher.frames()),
                     timeout_s=30, what="every frame processed")
        # the API of the launcher answers for both workers' actuators: all 12, each frame once
        assert sorted(c) == sorted(f"plant/{a}" for a in drivers.names)
        assert {a: x["frames"] for a, x in c.items()} == {f"plant/{a}": n for a, n in drivers.sent.items()}
        assert all(x["stream"]["duplicates"] == 0 and x["stream"]["missing_frames"] == 0 for x in c.values())
        assert launcher.owners() == owners                               # nothing moved meanwhile
        view = launcher.api("/api/v1/actuators/plant/act-03")
        assert view["actuator"] == "act-03" and view["record"]["n_samples"] == 10_000
        assert view["shard"] == owners["plant/act-03"][0]                 # the worker that monitors it
        # the launcher's dashboard charts come from the state topic: act-03's windows of the 4 s
        hist = launcher.api("/api/v1/actuators/plant/act-03/history")
        assert len(hist["t_ns"]) >= 6 and all(v is not None for v in hist["series"]["ipp_a"])
        with urllib.request.urlopen(f"http://127.0.0.1:{launcher.http_port}/metrics", timeout=10) as r:
            metrics = r.read().decode()
        for a, n in drivers.sent.items():                                # both workers' actuators
            assert f'piezowatch_frames_total{{actuator="{a}",site="plant"}} {float(n)}' in metrics
    finally:
        drivers.stop()
        assert launcher.stop() == 0


def delivered(requests: list[dict], actuator: str) -> dict[str, set[str]]:
    """status -> webhook-ids of the broken_wire notifications of ``actuator`` answered 2xx."""
    out: dict[str, set[str]] = collections.defaultdict(set)
    for r in requests:
        if not (r["verified"] and 200 <= r.get("code", 0) < 300):
            continue
        for a in r["payload"]["alerts"]:
            if a["labels"]["alertname"] == "broken_wire" and a["labels"]["actuator"] == actuator:
                if a["fingerprint"] and r["payload"]["alerts"][0] is a:    # the transitioning alert
                    out["resolved" if a["status"] == "resolved" else "firing"].add(r["id"])
    return out


def test_kill_9_of_a_shard_is_taken_over_within_5_s_and_loses_no_alert(tmp_path):
    receiver = Receiver()
    launcher = Launcher(tmp_path, hook_url=receiver.url)
    drivers = Drivers(launcher.endpoint, 8).announce()
    try:
        owners = wait_for(lambda: settled(launcher, 8, 2), timeout_s=30, what="8 actuators dealt")
        drivers.start()
        # 6 s: the diagnostics learn each actuator's current for its first 4 s
        wait_for(lambda: all(x["frames"] >= 60 for x in launcher.frames().values()) and len(launcher.frames()) == 8,
                 timeout_s=60, what="6 s of frames everywhere", every_s=0.5)
        victim = owners["plant/act-05"][0]
        drivers.broken.add("act-05")
        assert receiver.wait(lambda rs: delivered(rs, "act-05").get("firing"), timeout_s=30)
        time.sleep(2.5)                        # its checkpoint (checkpoint_s 2) holds the firing alert, or not
        pid = launcher.worker_pids()[victim]
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        mine = {a for a, m in owners.items() if m == [victim]}
        taken = wait_for(lambda: (lambda o: o if all(len(o.get(a, [])) == 1 and o[a] != [victim] for a in mine) else None)(
            launcher.owners()), timeout_s=10, what="the other worker holding the killed one's actuators", every_s=0.1)
        assert time.monotonic() - killed < 5.0
        assert set(taken) == set(owners)
        drivers.broken.discard("act-05")       # the wire repaired: the taker must resolve the alert
        assert receiver.wait(lambda rs: delivered(rs, "act-05").get("resolved"), timeout_s=30)
        time.sleep(1.0)
        missing_after_takeover = sum(x["stream"]["missing_frames"] for x in launcher.frames().values())
        # the launcher starts the victim again (same member id): it takes its share back ...
        wait_for(lambda: launcher.owners() == owners, timeout_s=120, what="the victim's share back", every_s=0.5)
        time.sleep(2.0)
        drivers.stop()
        sent = sum(drivers.sent.values())
        c = wait_for(lambda: (lambda f: f if sum(x["frames"] + x["stream"]["missing_frames"] for x in f.values())
                              >= sent else None)(launcher.frames()), timeout_s=60, what="every frame processed",
                     every_s=0.5)
        # ... without a gap: every frame missing was lost at the kill, none at the hand-back
        assert sum(x["stream"]["missing_frames"] for x in c.values()) == missing_after_takeover
        assert sum(drivers.sent.values()) == sum(x["frames"] + x["stream"]["missing_frames"] for x in c.values())
        assert all(x["stream"]["duplicates"] == 0 for x in c.values())
        ids = delivered(receiver.accepted(), "act-05")
        assert set(ids) == {"firing", "resolved"}
        assert all(len(v) == 1 for v in ids.values()), ids           # each transition under one webhook-id
        alerts = {(a["rule"], a["labels"]["actuator"]): a["status"] for a in launcher.api("/api/v1/alerts?state=all")}
        assert alerts[("broken_wire", "act-05")] == "resolved"
        assert {actuator for _, actuator in alerts} == {"act-05"}       # no offline, no false alert elsewhere
    finally:
        drivers.stop()
        code = launcher.stop()
        receiver.close()
    assert code == 0


def test_two_hosts_share_a_fleet_and_one_dying_is_taken_over_from_its_checkpoints(tmp_path):
    """Two launchers with state folders of their own (two hosts), the second's router linked to the
    first's: their workers deal one fleet between them, each host's API answers for all of it, each
    keeps the other's checkpoints; when the second host dies (kill -9 of its launcher) the first takes
    its actuators over within 5 s from those checkpoints, not from nothing; when it comes back it
    takes its share back from the first's hand-over checkpoints, without a gap."""
    a = Launcher(tmp_path / "a", workers=1, node="a")
    b = Launcher(tmp_path / "b", workers=1, node="b", connect=a.endpoint)
    drivers = Drivers(a.endpoint, 8).announce()
    try:
        owners = wait_for(lambda: settled(a, 8, 2), timeout_s=30, what="8 actuators dealt to a.0 and b.0")
        on_b = sorted(x for x, m in owners.items() if m == ["b.0"])
        assert on_b and len(on_b) < 8
        drivers.start()
        wait_for(lambda: len(b.frames()) == 8 and all(x["frames"] >= 40 for x in b.frames().values()),
                 timeout_s=60, what="4 s of frames, seen through the second host's API", every_s=0.5)
        replica = CheckpointStore(a.state)
        wait_for(lambda: all((replica.load(x) or {}).get("pipeline", {}).get("frames", 0) >= 40 for x in on_b),
                 timeout_s=30, what="b's checkpoints kept by a", every_s=0.5)
        assert all(replica.load(x)["owner"] == "b.0" for x in on_b)
        before = {x: a.frames()[x]["frames"] for x in on_b}
        os.kill(b.proc.pid, signal.SIGKILL)       # the whole second host: its worker loses its router
        killed = time.monotonic()
        wait_for(lambda: all(a.owners().get(x) == ["a.0"] for x in owners), timeout_s=10,
                 what="a.0 holding every actuator", every_s=0.1)
        assert time.monotonic() - killed < 5.0
        time.sleep(2.0)
        after = a.frames()
        for x in on_b:   # resumed from b's last checkpoint: its count goes on, the gap is counted
            assert after[x]["frames"] >= before[x] - 25 and after[x]["frames"] > 40
            assert after[x]["stream"]["missing_frames"] > 0
        b.proc.wait(timeout=60)
        b.stop()
        gaps = {x: c["stream"]["missing_frames"] for x, c in after.items()}
        # the second host back (same node, same folder): a.0 hands b.0's share over through zenoh
        b = Launcher(tmp_path / "b", workers=1, node="b", connect=a.endpoint)
        wait_for(lambda: a.owners() == owners, timeout_s=60, what="b.0's share back", every_s=0.2)
        time.sleep(2.0)
        drivers.stop()
        sent = sum(drivers.sent.values())
        c = wait_for(lambda: (lambda f: f if sum(v["frames"] + v["stream"]["missing_frames"] for v in f.values())
                              >= sent else None)(b.frames()), timeout_s=60, what="every frame processed", every_s=0.5)
        # no new gap: b.0 resumed from a.0's hand-over checkpoints, not from its own stale files
        assert {x: v["stream"]["missing_frames"] for x, v in c.items()} == gaps
        assert sum(drivers.sent.values()) == sum(v["frames"] + v["stream"]["missing_frames"] for v in c.values())
        assert all(v["stream"]["duplicates"] == 0 for v in c.values())
    finally:
        drivers.stop()
        b.proc.kill()
        b.stop()
        code = a.stop()
    assert code == 0
