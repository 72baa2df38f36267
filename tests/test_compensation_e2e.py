"""Amplitude compensation end to end over real zenoh (issue 4; docs/contract.md: Key expressions).

Three processes on loopback: the monitor (``Monitor``, zenoh router on a free
port, scouting off), a simulated driver (``models.sim.fleet.LiveFleet``,
peer, applying the newest ``seq`` after a command latency in event time) and
this test, which listens to the cmd and state topics. The driver runs the
preset physics faster than real time (``speed``), with the thermal time
constant shortened so a run reaches its steady heating within the test.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from piezowatch.ingest import zenoh_io

# xdist_group: never beside the CPU-heavy browser and cluster tests (make test: --dist loadgroup),
# which starve a closed loop paced in real time on 2 cores
pytestmark = [pytest.mark.zenoh, pytest.mark.xdist_group("cpu-heavy")]

STAGES = [("features", "piezowatch.models.features:FeatureStage"),
          ("state", "piezowatch.models.state:StateStage"),
          ("insulation", "piezowatch.models.insulation:InsulationStage"),
          ("stroke", "piezowatch.models.stroke:StrokeStage"),
          ("faults", "piezowatch.models.faults:FaultsStage"),
          ("compensation", "piezowatch.models.compensation:CompensationStage"),
          ("rules", "piezowatch.rules.engine:RuleEngineStage")]

MONITOR = r"""
import json, sys
from piezowatch.monitor import pipeline as pl
stages = json.loads(sys.argv[4])
for name, where in stages:
    pl.STAGE_REGISTRY.setdefault(name, where)   # until the pipeline registers them itself
from piezowatch.monitor.config import load_config
from piezowatch.monitor.service import MemoryAlertSink, Monitor
cfg = load_config(None, listen=[f"tcp/127.0.0.1:{sys.argv[1]}"], overrides={
    "state": {"dir": sys.argv[2]}, "http": {"listen": ""}, "compensation": json.loads(sys.argv[3])})
m = Monitor(cfg, alert_sink=MemoryAlertSink(), stage_names=[n for n, _ in stages])
m.start()
print("ready", flush=True)
sys.stdin.read()
m.stop()
print(json.dumps(dict(m.stats)), flush=True)
"""

DRIVER = r"""
import json, sys
from piezowatch.models.sim.fleet import Fleet, LiveFleet
from piezowatch.models.sim.physics import Drive
a = json.loads(sys.argv[2])
fleet = Fleet(1, seed=3, preset=a["preset"], site="lab", drive=Drive.constant("triangle", 200.0, a["hz"]),
              sample_rate_hz=a["fs"], frame_samples=a["frame_n"], randomise=False, thermal_tau_s=a["tau_s"])
live = LiveFleet(fleet, connect=[f"tcp/127.0.0.1:{sys.argv[1]}"], speed=a["speed"],
                 cmd_latency_s=a["latency_s"])
live.run(a["duration_s"])
with open(a["truth"], "w") as fh:
    json.dump(live.truth(), fh)
print("done", live.frames_sent, flush=True)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_e2e(tmp_path, comp: dict, preset="piezo1", hz=180.0, tau_s=25.0, duration_s=100.0, speed=5.0,
            latency_s=1.0, fs=10_000.0, silence_s=0.0):
    """Monitor and driver in their own processes; returns truth, commands and states seen."""
    port = free_port()
    truth_path = tmp_path / "truth.json"
    mon = subprocess.Popen([sys.executable, "-c", MONITOR, str(port), str(tmp_path / "state"), json.dumps(comp),
                            json.dumps(STAGES)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=_env())
    seen: queue.Queue = queue.Queue()
    session = None
    try:
        assert mon.stdout.readline().strip() == "ready", mon.stderr.read()
        session = zenoh_io.open_session("peer", listen=[], connect=[f"tcp/127.0.0.1:{port}"])
        session.declare_subscriber("piezo/*/*/cmd", lambda s: seen.put(("cmd", s.payload.to_bytes())))
        session.declare_subscriber("piezowatch/**", lambda s: seen.put((str(s.key_expr), s.payload.to_bytes())))
        args = {"preset": preset, "hz": hz, "fs": fs, "frame_n": int(fs * 0.05), "tau_s": tau_s, "speed": speed,
                "latency_s": latency_s, "duration_s": duration_s, "truth": str(truth_path)}
        drv = subprocess.run([sys.executable, "-c", DRIVER, str(port), json.dumps(args)], capture_output=True,
                             text=True, env=_env(), timeout=600)
        assert drv.returncode == 0, drv.stderr[-3000:]
        time.sleep(silence_s)       # frames have stopped: the monitor's watchdog may act
    finally:
        if session is not None:
            session.close()
        out, err = mon.communicate(input="", timeout=120)
    assert mon.returncode == 0, err[-3000:]
    stats = json.loads(out.strip().splitlines()[-1])
    cmds, states, alerts = [], [], []
    while not seen.empty():
        kind, payload = seen.get()
        msg = json.loads(payload)
        if kind == "cmd":
            cmds.append(msg)
        elif kind.endswith("/state"):
            states.append(msg)
        elif kind.endswith("/alerts"):
            alerts.append(msg)
    truth = json.loads(truth_path.read_text())
    return truth, cmds, states, alerts, stats


def metrics(truth: dict) -> dict:
    (act,) = truth["actuators"].values()
    tw = act["windows"]
    disp, scale, temp = (np.asarray(tw[k], float) for k in ("disp_amplitude_m", "amplitude_scale", "temp_c"))
    last30 = scale[-60:]
    return {"error": float(np.mean(disp[-10:]) / disp[0] - 1.0), "heating_c": float(temp.max() - temp[0]),
            "scale_std_rel": float(np.std(last30) / np.mean(last30)), "scale": float(scale[-1])}


def uncompensated(preset, hz, tau_s, duration_s, fs):
    """The same actuator with no loop (deterministic physics: no zenoh needed for the reference)."""
    from piezowatch.models.sim.fleet import Fleet
    from piezowatch.models.sim.physics import Drive
    fleet = Fleet(1, seed=3, preset=preset, site="lab", drive=Drive.constant("triangle", 200.0, hz),
                  sample_rate_hz=fs, frame_samples=int(fs * 0.05), randomise=False, thermal_tau_s=tau_s)
    sim = fleet.members[0].sim
    for _ in range(int(round(duration_s / sim.frame_s))):
        sim.next_frame()
    return metrics(fleet.truth())


def _state_of(states, key):
    return [s for s in states if key in json.dumps(s)]


def test_e2e_loop_closes_over_zenoh_and_falls_back_when_frames_stop(tmp_path):
    """Short run: commands flow, the driver applies them after 1 s, the stroke is held; then the
    driver stops and the monitor's watchdog falls back to nominal and says so."""
    truth, cmds, states, alerts, stats = run_e2e(
        tmp_path, {"enabled": True, "mode": "model", "fallback": "nominal", "timeout_s": 2.0},
        duration_s=40.0, speed=6.0, latency_s=1.0, silence_s=4.0)
    m = metrics(truth)
    unc = uncompensated("piezo1", 180.0, 25.0, 40.0, 10_000.0)
    print(m, unc, stats)
    seqs = [c["seq"] for c in cmds]
    assert len(cmds) > 10 and seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    applied = [c for c in truth["commands"] if c["applied_ns"] is not None]
    lag_s = [(c["applied_ns"] - c["received_ns"]) / 1e9 for c in applied]
    assert applied and min(lag_s) >= 1.0 - 0.051                    # the configured latency, event time
    assert unc["error"] > 0.05                                      # +6..7 % after 40 s uncompensated
    assert abs(m["error"]) < 0.4 * unc["error"]
    # Frames stopped: a nominal-scale command marked as fallback, and the alert.
    last = cmds[-1]
    assert last["reason"] == "fallback:no_data" and last["scale"] == 1.0
    fired = [a for a in alerts if a.get("rule") == "compensation_fallback" and a.get("status") == "firing"]
    assert fired, alerts
    # The state topic reports the loop: scale, setpoint, mode.
    st = [s for s in states if "comp_mode" in json.dumps(s)]
    assert st and "model" in json.dumps(st[-1]) and "comp_setpoint" in json.dumps(st[-1])


@pytest.mark.soak
@pytest.mark.parametrize("preset,hz", [("piezo1", 100.0), ("piezo1", 180.0), ("piezo3", 700.0)])
def test_e2e_table2_ipp_halves_the_error_and_model_is_within_0p8_percent(tmp_path, preset, hz):
    tau, dur, fs = 25.0, 110.0, 20_000.0 if preset == "piezo3" else 10_000.0
    unc = uncompensated(preset, hz, tau, dur, fs)
    res = {}
    for mode in ("ipp", "model"):
        d = tmp_path / mode
        d.mkdir()
        truth, cmds, *_ = run_e2e(d, {"enabled": True, "mode": mode}, preset=preset, hz=hz, tau_s=tau,
                                  duration_s=dur, speed=4.0, latency_s=1.0, fs=fs)
        res[mode] = metrics(truth)
    print(preset, hz, "none", unc, res)
    assert unc["heating_c"] > 12
    assert abs(res["ipp"]["error"]) <= 0.5 * abs(unc["error"])
    assert abs(res["model"]["error"]) <= 0.008
    for r in res.values():
        assert r["scale_std_rel"] < 0.005
