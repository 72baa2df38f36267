"""The impacts stage on the simulator: recall, timing and force per preset; silence under drive
changes, on a noise-free current and through an intermittent wire; restarts; odd inputs.

The simulator's truth (``truth["impacts"]``) holds each impact's onset, peak force and the
peak of its current pulse; an impact counts as *strong* when that peak is at least 8 times
the current's noise (the detector's threshold is 6 of its residual's σ, itself about 1.2
times the current's noise). A detection is a hit within 1 ms of the onset; an event farther
than 10 ms from every simulated impact is a false impact.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezowatch.models import window as windowing
from piezowatch.models.descriptor import Descriptor
from piezowatch.models.features import FeatureStage
from piezowatch.models.impacts import DEFAULTS, ImpactDetector, Impacts, ImpactStage, cycle_template
from piezowatch.models.sim.physics import ActuatorParams, Drive, Fault, Impact, Segment, Simulator
from piezowatch.models.window import Window
from piezowatch.monitor.stages import ActuatorContext, Products

T0 = 1_700_000_000_000_000_000
EVENT_KEYS = {"kind", "t_ns", "peak_t_ns", "peak_a", "charge_c", "force_n", "duration_s", "snr"}


def windows(sim, duration_s):
    """The simulator's 0.5 s windows over ``duration_s`` (the first after a discontinuity)."""
    ws = windowing.WindowerState(0.5)
    for n in range(int(round(duration_s / sim.frame_s))):
        ws, done = windowing.push(ws, sim.next_frame(), discontinuity=n == 0)
        yield from done


def process(ws, ctx, restore_every=None):
    """features -> impacts over windows ``ws``; ``restore_every``: the impacts stage restarted
    from its JSON state every so many windows (a monitor restart). Returns the records."""
    feat, stage = FeatureStage(ctx), ImpactStage(ctx)
    records = []
    for k, w in enumerate(ws, 1):
        products = Products({})
        products.add(feat.process(w, products, ctx))
        product = stage.process(w, products, ctx)
        assert isinstance(product, Impacts)
        products.add(product)
        records.append(products.record)
        if restore_every and k % restore_every == 0:
            fresh = ImpactStage(ctx)
            fresh.load(json.loads(json.dumps(stage.to_dict())))
            stage = fresh
    return records


def simulate(preset, duration_s, seed, drive=None, faults=(), restore_every=None, params=None, **kw):
    """(events, truth, params, records) of a randomised actuator of ``preset`` (``params``:
    overrides of its parameters)."""
    p = ActuatorParams.randomised(np.random.default_rng(seed), preset, **(params or {}))
    sim = Simulator(p, drive, list(faults), seed=seed, t0_ns=T0, **kw)
    ctx = ActuatorContext("s", "a", Descriptor.merge(p.meta("s", "a")))
    records = process(windows(sim, duration_s), ctx, restore_every)
    return ctx.events, sim.truth, p, records


def score(events, truth, p):
    """(strong impacts, hits, false events, onset errors [s], relative force errors)."""
    det = np.array([e["t_ns"] for e in events], dtype=np.int64)
    strong = [t for t in truth if t["peak_a"] >= 8 * p.noise_a]
    hits, dts, ferr = 0, [], []
    for t in strong:
        if det.size and np.min(np.abs(det - t["t_ns"])) <= 1_000_000:
            j = int(np.argmin(np.abs(det - t["t_ns"])))
            hits += 1
            dts.append((det[j] - t["t_ns"]) / 1e9)
            ferr.append(events[j]["force_n"] / t["force_n"] - 1)
    true_t = np.array([t["t_ns"] for t in truth], dtype=np.int64)
    false = [e for e in events if not (true_t.size and np.min(np.abs(true_t - e["t_ns"])) <= 10_000_000)]
    return len(strong), hits, false, np.array(dts), np.array(ferr)


@pytest.mark.parametrize("preset,force_n,seed", [("piezo1", (1.0, 100.0), 1), ("piezo3", (1.0, 100.0), 2),
                                                 ("bender", (5e-4, 0.05), 3)])
def test_recall_timing_and_force(preset, force_n, seed):
    # piezo1/3: stacks driven at 100/500 Hz (triangle, ~0.2 A, 20 kS/s); bender: 1 Hz, ~20 µA,
    # 2 kS/s, under the slow baseline. Restarted from JSON every 7 windows.
    events, truth, p, records = simulate(preset, 40.0, seed, impact_rate_hz=1.5, impact_force_n=force_n,
                                         restore_every=7)
    n_strong, hits, false, dts, ferr = score(events, truth["impacts"], p)
    fs = p.default_sample_rate_hz
    assert n_strong >= 40
    assert hits >= 0.95 * n_strong
    assert false == []
    # The onset within a sample, but where it falls on a masked corner (a 500 Hz triangle's
    # are a third of its samples): then within 1 ms.
    assert np.median(np.abs(dts)) <= 1.0 / fs and np.max(np.abs(dts)) <= 1e-3
    assert np.median(np.abs(ferr)) <= 0.05                     # force = charge / d_eff
    # At 2 kS/s a pulse of 0.5-1 ms falls between a sample or two: its peak is not sampled.
    assert np.percentile(np.abs(ferr), 90) <= (0.05 if fs >= 20_000 else 0.3)
    assert all(set(e) == EVENT_KEYS and e["kind"] == "impact" and e["charge_c"] > 0 and e["snr"] >= 6
               and e["peak_t_ns"] >= e["t_ns"] and e["duration_s"] > 0 for e in events)
    assert records[-1]["impacts_total"] == len(events) == sum(r["impacts"] for r in records)
    noise = np.median([r["impact_noise_a"] for r in records])
    assert 1.0 * p.noise_a <= noise <= 1.5 * p.noise_a        # the residual's σ: the current's noise and the template's
    assert sum(r["impact_masked_s"] for r in records) <= 0.02 * 40.0   # a steady drive: all but the start searched


def every_drive_change(seg_s, off_s, off2_s):
    """Waveform, amplitude, frequency and offset steps, ramps and two stops (``off_s``,
    ``off2_s``), ``seg_s`` per driven segment."""
    return Drive([Segment("triangle", 200.0, 100.0, seg_s), Segment("off", duration_s=off_s),
                  Segment("sine", 120.0, 100.0, seg_s), Segment("sine", 160.0, 180.0, seg_s),
                  Segment("trapezoid", 150.0, 60.0, seg_s), Segment("off", duration_s=off2_s),
                  Segment("triangle", 100.0, 100.0, seg_s, vpp_end_v=200.0),
                  Segment("sine", 100.0, 40.0, seg_s, offset_v=0.0),
                  Segment("triangle", 200.0, 150.0, seg_s, drive_hz_end=80.0)], repeat=True)


@pytest.mark.parametrize("seg_s,off_s,off2_s,seed", [(6.0, 2.0, 1.3, 4), (3.0, 1.0, 0.7, 5)])
def test_no_impacts_under_every_kind_of_drive_change(seg_s, off_s, off2_s, seed):
    # Every change and stop, at and between window edges, over 50 s: no event at all. The
    # changes are masked (the frequency ramp whole), the rest searched.
    events, truth, _, records = simulate("piezo1", 50.0, seed, drive=every_drive_change(seg_s, off_s, off2_s))
    assert truth["impacts"] == [] and events == []
    masked = sum(r["impact_masked_s"] for r in records)
    assert 0.5 <= masked <= 0.35 * 50.0


def test_impacts_are_found_between_drive_steps():
    # Steps of waveform, amplitude, frequency and offset, a stop and a start every 2 s, with
    # impacts: none false; each step masks the periods around it only, and the strong impacts
    # are found but for those there. (A fast ramp is masked whole: the template lags it by two
    # periods, 2-4 σ of current at 33 V/s; see the test above.)
    drive = Drive([Segment("triangle", 200.0, 100.0, 2.0), Segment("triangle", 120.0, 100.0, 2.0),
                   Segment("sine", 120.0, 100.0, 2.0), Segment("sine", 120.0, 173.0, 2.0),
                   Segment("sine", 120.0, 173.0, 2.0, offset_v=20.0), Segment("off", duration_s=2.0),
                   Segment("trapezoid", 150.0, 60.0, 2.0)], repeat=True)
    events, truth, p, records = simulate("piezo1", 42.0, 6, drive=drive, impact_rate_hz=1.5,
                                         impact_force_n=(10.0, 100.0))
    n_strong, hits, false, _, ferr = score(events, truth["impacts"], p)
    masked = sum(r["impact_masked_s"] for r in records)
    assert n_strong >= 40 and false == []
    assert masked <= 0.03 * 42.0
    assert hits >= 0.9 * n_strong
    assert np.median(np.abs(ferr)) <= 0.05


def test_no_impacts_on_a_slow_bender_with_drive_changes():
    # Triangle corners (current steps of 1000 σ), a stop, slow and 5 Hz sines, an offset step.
    drive = Drive([Segment("triangle", 100.0, 1.0, 10.0), Segment("off", duration_s=3.0),
                   Segment("sine", 60.0, 0.5, 10.0), Segment("sine", 80.0, 5.0, 10.0, offset_v=0.0)], repeat=True)
    events, truth, _, records = simulate("bender", 66.0, 5, drive=drive)
    assert truth["impacts"] == [] and events == []
    assert sum(r["impact_masked_s"] for r in records) <= 0.02 * 66.0


@pytest.mark.parametrize("preset,drive", [("piezo3", Drive.constant("sine", 200.0, 700.0)),
                                          ("piezo1", Drive.constant("sine", 200.0, 137.3)),
                                          ("piezo3", Drive.constant("trapezoid", 200.0, 333.0))])
def test_fast_and_fractional_period_drives(preset, drive):
    # 28.6 and 145.6 samples a period (the template interpolates between samples; linearly it
    # would leak 6 σ of a 700 Hz sine's curvature), and a trapezoid's four corners a period.
    events, truth, p, _ = simulate(preset, 20.0, 7, drive=drive, impact_rate_hz=2.0, impact_force_n=(1.0, 100.0))
    n_strong, hits, false, _, _ = score(events, truth["impacts"], p)
    assert n_strong >= 20 and false == [] and hits >= 0.9 * n_strong


@pytest.mark.parametrize("bits", [12, 10])
def test_a_coarse_adc_gives_no_false_impacts(bits):
    # A 12-bit ADC steps the current by 1 mA, five times its noise; 10 bits by 4 mA. The
    # residual is lumpy at the step, its median-based σ too small without the floor (two
    # false impacts in 30 s at 12 bits): σ is at least half the step.
    events, truth, p, records = simulate("piezo1", 30.0, 31, impact_rate_hz=1.5, impact_force_n=(1.0, 100.0),
                                         params={"adc_bits": bits})
    n_strong, hits, false, _, _ = score(events, truth["impacts"], p)
    step = 2 * p.i_full_scale_a / 2 ** bits
    assert false == []
    assert all(r["impact_noise_a"] >= 0.5 * step for r in records)
    assert sum(r["impact_masked_s"] for r in records) <= 0.01 * 30.0
    if bits == 12:
        assert hits >= 0.9 * n_strong


def run_arrays(v, i, fs, n_window, d_eff_c_per_n=None):
    """features -> impacts over ``v``, ``i`` cut into contiguous windows of ``n_window`` (a
    shorter last one is incomplete: the end of the data)."""
    ctx = ActuatorContext("s", "a", Descriptor.merge({"d_eff_c_per_n": d_eff_c_per_n}))
    ws = []
    for k in range(-(-v.size // n_window)):
        sl = slice(k * n_window, (k + 1) * n_window)
        t0 = T0 + int(round(k * n_window * 1e9 / fs))
        ws.append(Window(t0_ns=t0, sample_rate_hz=fs, channels={"voltage": v[sl], "current": i[sl]}, grid_start_ns=t0,
                         window_s=n_window / fs, complete=v[sl].size == n_window, after_discontinuity=k == 0))
    return ctx.events, process(ws, ctx)


def waveform(shape, hz, t):
    ph = (hz * t) % 1.0
    return {"sine": 100 + 100 * np.sin(2 * np.pi * hz * t), "triangle": 200 * np.abs(2 * ph - 1),
            "trapezoid": np.clip(300 * np.abs(2 * ph - 1) - 50, 0, 200)}[shape]


@pytest.mark.parametrize("shape", ["sine", "triangle", "trapezoid"])
@pytest.mark.parametrize("drive_hz", [100.0, 137.3, 700.0])
def test_a_noise_free_current_gives_no_impacts(shape, drive_hz):
    # Without noise the residual's σ collapses to the float32 samples' rounding: any flaw of
    # the template (a corner between samples, a sine's curvature) would be far beyond it.
    fs = 20_000.0
    t = np.arange(60_000) / fs
    v = waveform(shape, drive_hz, t)
    i = 1e-6 * np.gradient(v, 1 / fs)
    events, _ = run_arrays(v.astype(np.float32).astype(float), i.astype(np.float32).astype(float), fs, 10_000)
    assert events == []


def test_a_pulse_on_a_noise_free_current_is_found_once_with_its_force():
    # The same detector sees a 50 N pulse on the noise-free 100 Hz sine, once, though it
    # straddles a window edge (the samples near the edge wait for the next window).
    fs, d_eff = 20_000.0, 9.5e-8
    t = np.arange(60_000) / fs
    v = waveform("sine", 100.0, t)
    f = np.where((t >= 1.4995) & (t < 1.5015), 50 * np.sin(np.pi * (t - 1.4995) / 0.002), 0.0)
    i = 1e-6 * np.gradient(v, 1 / fs) + d_eff * np.gradient(f, 1 / fs)
    events, _ = run_arrays(v.astype(np.float32).astype(float), i.astype(np.float32).astype(float), fs, 10_000, d_eff)
    assert len(events) == 1
    assert abs(events[0]["t_ns"] - (T0 + 1_499_500_000)) <= 100_000
    assert events[0]["force_n"] == pytest.approx(50.0, rel=0.02)


def test_an_impact_in_the_last_milliseconds_of_the_data_is_reported():
    # The last window of a recording (cut short, incomplete) is searched to its end: nothing
    # follows that its last samples could wait for.
    fs, d_eff = 20_000.0, 9.5e-8
    t = np.arange(25_000) / fs                          # 1.25 s: the last window 0.25 s
    v = waveform("triangle", 100.0, t)
    f = np.where((t >= 1.2465) & (t < 1.2475), 40 * np.sin(np.pi * (t - 1.2465) / 0.001), 0.0)
    i = 2.5e-6 * np.gradient(v, 1 / fs) + d_eff * np.gradient(f, 1 / fs)
    i += 2e-4 * np.random.default_rng(3).standard_normal(t.size)
    events, records = run_arrays(v, i, fs, 10_000, d_eff)
    assert len(records) == 3 and len(events) == 1
    assert abs(events[0]["t_ns"] - (T0 + 1_246_500_000)) <= 100_000
    assert events[0]["force_n"] == pytest.approx(40.0, rel=0.05)


def wire(seed, duration_s, rate_hz):
    """A stack whose wire is intermittent from 2 s (drop-outs of 10-50 ms, 2 a second)."""
    return simulate("piezo1", duration_s, seed, faults=[Fault("intermittent_wire", 2.0)], restore_every=7,
                    impact_rate_hz=rate_hz, impact_force_n=(1.0, 100.0))


def dropouts(truth):
    return [(d["t_ns"], d["t_ns"] + int(d["duration_s"] * 1e9)) for d in truth["dropouts"]]


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_an_intermittent_wire_gives_no_impacts(seed):
    # The current vanishes for 10-50 ms, the driver recharges the actuator in one sample at
    # the reconnection (a 2 A spike), and the window's capacitor fit, bent by the silence,
    # reads ten times the pickup: none of it is an impact. The masked time is each drop-out
    # and its guards, about what the truth gives.
    events, truth, p, records = wire(seed, 60.0, 0.0)
    drops = dropouts(truth)
    assert len(drops) >= 90
    assert events == []
    expect_s = sum(b - a for a, b in drops) / 1e9 + len(drops) * 2 * DEFAULTS["dropout_guard_s"]
    assert 0.9 * expect_s <= sum(r["impact_masked_s"] for r in records) <= 1.3 * expect_s


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_impacts_away_from_drop_outs_are_found(seed):
    # 2 impacts a second through the same wire: none false, the strong ones farther than the
    # guard from a drop-out all but found, and 85 % of all the strong ones (old detector:
    # 83-86 %, masking two periods either side of each drop-out).
    events, truth, p, _ = wire(seed, 60.0, 2.0)
    n_strong, hits, false, _, ferr = score(events, truth["impacts"], p)
    assert false == []
    assert hits >= 0.85 * n_strong
    assert np.median(np.abs(ferr)) <= 0.05
    near_ns = 2 * DEFAULTS["dropout_guard_s"] * 1e9
    away = [t for t in truth["impacts"] if t["peak_a"] >= 8 * p.noise_a
            and not any(a - near_ns <= t["t_ns"] <= b + near_ns for a, b in dropouts(truth))]
    det = np.array([e["t_ns"] for e in events], dtype=np.int64)
    found = sum(bool(np.any(np.abs(det - t["t_ns"]) <= 1_000_000)) for t in away)
    assert len(away) >= 70 and found >= 0.95 * len(away)


def test_a_restart_from_the_checkpoint_gives_the_same_events():
    # Restored from JSON after every window, through drop-outs and impacts: the very same events.
    def events(restore_every):
        p = ActuatorParams.randomised(np.random.default_rng(8), "piezo1")
        sim = Simulator(p, None, [Fault("intermittent_wire", 1.0)], seed=8, t0_ns=T0, impact_rate_hz=3.0,
                        impact_force_n=(5.0, 100.0))
        ctx = ActuatorContext("s", "a", Descriptor.merge(p.meta("s", "a")))
        process(windows(sim, 12.0), ctx, restore_every)
        return ctx.events

    straight, restored = events(None), events(1)
    assert len(straight) >= 20
    assert restored == straight


def test_events_straddling_window_edges_are_reported_once():
    p = ActuatorParams.preset("piezo1")
    hits = [Impact(t_s=0.5 * k - 0.0007, force_n=60.0, duration_s=0.002) for k in range(2, 12)]
    sim = Simulator(p, None, [], seed=9, t0_ns=T0, impacts=hits)
    ctx = ActuatorContext("s", "a", Descriptor.merge(p.meta("s", "a")))
    process(windows(sim, 6.5), ctx)
    onsets = np.array([e["t_ns"] for e in ctx.events])
    want = np.array([T0 + int(round(h.t_s * 1e9)) for h in hits])
    assert onsets.size == want.size and np.max(np.abs(onsets - want)) <= 100_000
    assert all(e["force_n"] == pytest.approx(60.0, rel=0.05) for e in ctx.events)


def test_force_is_none_without_the_descriptors_d_eff():
    p = ActuatorParams.preset("piezo1")
    sim = Simulator(p, None, [], seed=10, t0_ns=T0, impacts=[Impact(1.2, 50.0)])
    ctx = ActuatorContext("s", "a", Descriptor.merge({}))
    process(windows(sim, 2.0), ctx)
    assert len(ctx.events) == 1 and ctx.events[0]["force_n"] is None and ctx.events[0]["charge_c"] > 0


@pytest.mark.parametrize("fs", [1e12, 1e6, 50.0, 1e-3])
def test_absurd_sample_rates_and_short_windows_are_answered(fs):
    # A frame may carry any finite rate > 0 (docs/contract.md): 25 ms blocks at 1 THz would be
    # tens of GiB. Windows of every length down to one sample: no event from noise, the
    # context never longer than a window, the time not searched at most the window's.
    rng = np.random.default_rng(0)
    for n in (1, 5, 31, 32, 100, 10_000):
        t = np.arange(3 * n) / 20_000.0
        v = 100 + 100 * np.sin(2 * np.pi * 100.0 * t)
        i = 1e-6 * np.gradient(v, t[1] - t[0] if n > 1 else 1.0) + 2e-4 * rng.standard_normal(t.size)
        events, records = run_arrays(v, i, fs, n)
        assert events == []
        assert all(0.0 <= r["impact_masked_s"] <= n / fs * (1 + 1e-9) for r in records)
    det = ImpactDetector()
    det.detect(v[:10_000], i[:10_000], fs, period_samples=200.0)
    assert det.tail_v.size <= 10_000


def test_the_template_is_the_median_of_three_cycles():
    # An outlier in one of the three cycles before does not move it; a fractional period is
    # interpolated (linear: at 145.6 samples, the sampled sine within 1e-3 of its amplitude).
    x = np.sin(2 * np.pi * np.arange(2000) / 145.6)
    x[1000 - 146] += 5.0
    tmpl, spread = cycle_template(x, 145.6, 1000)
    assert np.max(np.abs(tmpl - x[1000:])) < 1e-3
    assert spread[0] > 2.5 and np.max(np.abs(spread[5:140])) < 2e-3          # 0.6 of the outlier: its weight
