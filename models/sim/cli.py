"""``piezowatch simulate``: simulated actuators to MCAP or live over zenoh (docs/physics.md).

Offline: ``piezowatch simulate --actuators 4 --duration 60 --faults broken_wire,breakdown
--out run.mcap`` writes ``run.mcap`` (IV frames and a meta message per actuator, docs/contract.md:
Recordings) and ``run.mcap.truth.json`` (temperature, displacement amplitude, fault onsets,
impacts). Live: ``--zenoh-connect tcp/127.0.0.1:7447`` publishes at real-time pace
(``--speed`` for faster) and honours ``amplitude_scale`` commands. ``--variant bbbb`` picks
the other form of each law (models/sim/laws.py), ``--omit-meta`` leaves descriptor fields
out.
"""

from __future__ import annotations

import math
import sys
import time

import click

from piezowatch.models.sim.laws import forms_of
from piezowatch.models.sim.physics import FAULT_KINDS, OPTIONAL_META_FIELDS, Drive, Segment


def _onset_ok(text: str) -> bool:
    if not text:
        return True
    try:
        return float(text) >= 0
    except ValueError:
        return False


def _faults(ctx, param, value):
    kinds = [k.strip() for k in (value or "").split(",") if k.strip()]
    bad = [k for k in kinds if k.partition("@")[0] not in FAULT_KINDS or not _onset_ok(k.partition("@")[2])]
    if bad:
        raise click.BadParameter(f"unknown fault(s) or bad onset {', '.join(bad)}; known: {', '.join(FAULT_KINDS)}"
                                 " (KIND or KIND@ONSET_S, onset >= 0)")
    return kinds


def _variant(ctx, param, value):
    try:
        return forms_of(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None


def _omit(ctx, param, value):
    fields = tuple(k.strip() for k in (value or "").split(",") if k.strip())
    bad = [k for k in fields if k not in OPTIONAL_META_FIELDS]
    if bad:
        raise click.BadParameter(f"not an optional descriptor field: {', '.join(bad)}")
    return fields


def _finite(min_v: float, open_min: bool):
    """Option callback: None or a finite float above ``min_v`` (click's FloatRange lets NaN through)."""
    def check(ctx, param, value):
        if value is None:
            return None
        if not math.isfinite(value) or value < min_v or (open_min and value == min_v):
            raise click.BadParameter(f"{value!r}: must be a finite number {'>' if open_min else '>='} {min_v:g}")
        return value
    return check


@click.command("simulate")
@click.option("--actuators", "-n", default=1, show_default=True, type=click.IntRange(1, 10_000), help="Fleet size.")
@click.option("--duration", default=60.0, show_default=True, type=click.FloatRange(min=0.001), help="Seconds of event time.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--preset", default="piezo1", show_default=True, type=click.Choice(["piezo1", "piezo3", "bender"]))
@click.option("--faults", default="", callback=_faults, help=f"Comma-separated, one per actuator from the first, KIND or KIND@ONSET_S: {', '.join(FAULT_KINDS)}.")
@click.option("--site", default="sim", show_default=True)
@click.option("--waveform", default="triangle", show_default=True, type=click.Choice(["triangle", "sine", "trapezoid"]))
@click.option("--vpp", type=float, default=None, callback=_finite(0.0, False), help="Drive peak-to-peak voltage (default: rated).")
@click.option("--freq", type=float, default=None, callback=_finite(0.0, True), help="Drive frequency, Hz (default: the preset's).")
@click.option("--schedule", default=None, help="Drive schedule, e.g. triangle:200:100:10,off:5,sine:150:120 (overrides --waveform/--vpp/--freq).")
@click.option("--sample-rate", type=float, default=None, callback=_finite(0.0, True), help="Hz (default: the preset's, 20 kHz for stacks).")
@click.option("--frame-samples", default=1000, show_default=True, type=click.IntRange(1, 1_000_000))
@click.option("--impacts-per-s", default=0.0, show_default=True, type=float, callback=_finite(0.0, False), help="Random impact rate.")
@click.option("--restart-at", type=float, default=None, callback=_finite(0.0, False), help="Restart the last actuator's driver at this time (s).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write an MCAP recording (and OUT.truth.json).")
@click.option("--zenoh-connect", multiple=True, help="Publish live, connecting to this zenoh endpoint.")
@click.option("--zenoh-listen", multiple=True, help="Listen endpoint for the live session.")
@click.option("--zenoh-mode", default="peer", show_default=True, type=click.Choice(["peer", "client", "router"]))
@click.option("--prefix", default="piezo", show_default=True)
@click.option("--speed", default=1.0, show_default=True, type=float, help="Live: event time / wall time; 0 = as fast as possible.")
@click.option("--cmd-latency", default=0.0, show_default=True, type=float, callback=_finite(0.0, False), help="Live: seconds before a command takes effect.")
@click.option("--truth", "truth_path", type=click.Path(dir_okay=False), default=None, help="Live: write the ground truth here at the end.")
@click.option("--variant", default="aaaa", show_default=True, callback=_variant,
              help="Forms of the laws, one letter each for C(V), loss, thermal, wear: a the original, b the other "
                   "(V|V| charge, dielectric relaxation, core and case, wear raising tan delta).")
@click.option("--omit-meta", default="", callback=_omit,
              help=f"Comma-separated descriptor fields the drivers leave out: {', '.join(OPTIONAL_META_FIELDS)}.")
def simulate_cmd(actuators, duration, seed, preset, faults, site, waveform, vpp, freq, schedule, sample_rate,
                 frame_samples, impacts_per_s, restart_at, out, zenoh_connect, zenoh_listen, zenoh_mode,
                 prefix, speed, cmd_latency, truth_path, variant, omit_meta):
    """Simulate actuators (physics per docs/physics.md) to MCAP or live over zenoh."""
    from piezowatch.models.sim.fleet import Fleet, LiveFleet, write_json_atomic
    from piezowatch.models.sim.physics import ActuatorParams

    if not out and not zenoh_connect and not zenoh_listen:
        raise click.UsageError("give --out FILE.mcap or --zenoh-connect/--zenoh-listen ENDPOINT")
    base = ActuatorParams.preset(preset)
    try:
        drive = (Drive.parse(schedule) if schedule else
                 Drive([Segment(waveform, base.rated_voltage_v if vpp is None else vpp,
                                base.default_drive_hz if freq is None else freq)]))
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--schedule") from None
    fleet = Fleet(actuators, seed=seed, preset=preset, faults=faults, duration_s=duration, site=site,
                  drive=drive, sample_rate_hz=sample_rate, frame_samples=frame_samples,
                  impact_rate_hz=impacts_per_s, restart_at_s=restart_at, meta_omit=omit_meta,
                  **({} if out else {"t0_ns": time.time_ns() // 1_000_000 * 1_000_000}),  # live: event time ~ now
                  **variant)
    if out:
        truth = fleet.write_mcap(out, duration, prefix=prefix)
        click.echo(f"wrote {out} ({actuators} actuators, {duration:g} s) and {truth}")
        return
    live = LiveFleet(fleet, connect=zenoh_connect, listen=zenoh_listen, mode=zenoh_mode, prefix=prefix,
                     speed=math.inf if speed <= 0 else speed, cmd_latency_s=cmd_latency)
    try:
        live.run(duration)
    except ValueError as err:
        click.echo(f"piezowatch simulate: {err}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        pass
    click.echo(f"published {live.frames_sent} frames, {len(live.commands)} commands received")
    if truth_path:
        write_json_atomic(truth_path, live.truth())
