"""The per-actuator pipeline: event-time windows independent of framing, checkpoints that resume exactly."""

import json

import numpy as np
import pytest

from piezowatch.ingest.frame import encode, make_frame
from piezowatch.monitor.pipeline import DEFAULT_STAGES, Fleet

FS = 20_000.0
T0 = 1_760_000_000_000_000_000


def capacitor_run(seconds, c_f=1e-6, vpp=100.0, f_hz=200.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * FS)) / FS
    v = vpp / 2 * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * f_hz * t)) + vpp / 2  # triangle, 0..vpp
    i = c_f * np.gradient(v, 1 / FS) + rng.normal(0, 1e-3, t.size)
    return v, i


def frames_of(v, i, sizes):
    out, pos, seq = [], 0, 0
    while pos < v.size:
        n = min(sizes[seq % len(sizes)], v.size - pos)
        t0 = T0 + int(round(pos * 1e9 / FS))
        out.append(encode(make_frame(seq, t0, FS, voltage=v[pos:pos + n], current=i[pos:pos + n])))
        pos, seq = pos + n, seq + 1
    return out


def run(frames, fleet=None, stop_after=None):
    fleet = fleet or Fleet()
    records = []
    for k, f in enumerate(frames):
        if stop_after is not None and k == stop_after:
            return fleet, records
        records += [o.record for o in fleet.on_iv("site", "a1", f)]
    records += [o.record for o in fleet.finish()]
    return fleet, records


def comparable(records):
    return json.loads(json.dumps(records, default=float))


def test_windows_do_not_depend_on_how_samples_are_framed():
    v, i = capacitor_run(3.0)
    _, a = run(frames_of(v, i, [1000]))
    _, b = run(frames_of(v, i, [137, 2000, 999, 1]))
    assert len(a) == 6  # 3 s in 0.5 s windows on the event-time grid
    assert [r["t0_ns"] for r in a] == [r["t0_ns"] for r in b]
    assert [r["n_samples"] for r in a] == [r["n_samples"] for r in b] == [10_000] * 6
    assert comparable(a) == comparable(b)


def test_checkpoint_resume_gives_the_same_records():
    v, i = capacitor_run(4.0)
    frames = frames_of(v, i, [1000])
    _, whole = run(frames)
    fleet, first = run(frames, stop_after=37)  # mid-window
    saved = json.loads(json.dumps(fleet.checkpoint()))
    resumed = Fleet.restore(saved)
    _, rest = run(frames[37:], fleet=resumed)
    assert comparable(first + rest) == comparable(whole)
    assert resumed.actuators["site/a1"].frames == len(frames)


def test_bad_frames_counted_and_stream_goes_on():
    v, i = capacitor_run(1.0)
    frames = frames_of(v, i, [1000])
    bad_nan = bytearray(frames[3]); bad_nan[44:48] = np.float32(np.nan).tobytes()
    mixed = frames[:3] + [bytes(bad_nan), b"XXXX" + frames[4][4:], frames[4][:-4], frames[5], frames[5]] + frames[6:]
    fleet, records = run(mixed)
    c = fleet.actuators["site/a1"].counters()
    assert c["bad_by_reason"] == {"non_finite": 1, "magic": 1, "length": 1}
    assert c["frames"] == len(frames) - 2  # frames 3 and 4 lost to corruption, the duplicate of 5 dropped
    assert c["stream"]["duplicates"] == 1
    assert c["stream"]["missing_frames"] == 2
    assert sum(r["n_samples"] for r in records) == (len(frames) - 2) * 1000


def test_meta_updates_descriptor_and_bad_meta_is_counted():
    fleet = Fleet(actuator_defaults={"site/a1": {"max_temp_c": 70, "curie_c": 300}})
    assert fleet.on_meta("site", "a1", {"actuator": "a1", "max_temp_c": 85})
    assert not fleet.on_meta("site", "a1", {"max_temp_c": "hot"})
    assert not fleet.on_meta("site", "a1", ["not", "an", "object"])
    d = fleet.pipeline("site", "a1").descriptor
    assert (d.max_temp_c, d.curie_c, d.site) == (85.0, 300.0, "site")
    assert fleet.bad_meta == 2


def test_frame_with_an_unrepresentable_span_is_counted_not_a_crash():
    # 1e-300 Hz is finite and > 0, but 1000 samples would span ~1e312 ns: end_ns overflowed.
    v, i = capacitor_run(0.2)
    good = frames_of(v, i, [1000])
    slow = encode(make_frame(len(good), T0 + 10**9, 1e-300, voltage=v[:1000], current=i[:1000]))
    fleet, records = run(good + [slow])
    c = fleet.actuators["site/a1"].counters()
    assert c["bad_by_reason"] == {"sample_rate": 1}
    assert sum(r["n_samples"] for r in records) == 4000


@pytest.mark.parametrize("bad", [{"max_temp_c": True}, {"curie_c": float("nan")}, {"capacitance_f": float("inf")},
                                 {"kind": 3}])
def test_meta_with_a_non_number_or_non_finite_field_is_bad_meta(bad):
    fleet = Fleet(actuator_defaults={"site/a1": {"max_temp_c": 70}})
    assert not fleet.on_meta("site", "a1", {"actuator": "a1", **bad})
    d = fleet.pipeline("site", "a1").descriptor
    assert d.max_temp_c == 70.0 and d.curie_c is None and d.capacitance_f is None and d.kind == "stack"
    assert fleet.bad_meta == 1


def test_restore_drops_a_saved_meta_that_no_longer_validates():
    # A checkpoint written before descriptors refused NaN: that meta goes, the estimator state stays.
    v, i = capacitor_run(1.0)
    fleet, _ = run(frames_of(v, i, [1000]))
    assert fleet.on_meta("site", "a1", {"actuator": "a1", "max_temp_c": 85})
    saved = json.loads(json.dumps(fleet.checkpoint()))
    saved["meta"]["site/a1"]["curie_c"] = float("nan")
    resumed = Fleet.restore(saved)
    p = resumed.actuators["site/a1"]
    assert p.frames == 20 and p.descriptor.max_temp_c is None and p.descriptor.curie_c is None
    assert resumed.bad_meta == 1


def test_every_blas_the_stages_load_runs_one_thread():
    """numpy's and scipy's own OpenBLAS (loaded later, by the stages) both run one thread:
    the stages' thin products gain nothing from threads and lose much on a busy host."""
    import subprocess
    import sys
    code = ("import json, numpy as np; import piezowatch.monitor.pipeline as pl;"
            "import piezowatch.models.current_fit as f; f.fit_current(np.arange(64.0), np.ones(64), 1e3);"
            "import scipy.signal, scipy.ndimage;"
            "from threadpoolctl import threadpool_info;"
            "print(json.dumps([(i['filepath'], i['num_threads']) for i in threadpool_info() if i['user_api'] == 'blas']))")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    libs = __import__("json").loads(out.stdout)
    assert len(libs) >= 2, libs            # numpy's and scipy's
    assert all(n == 1 for _, n in libs), libs
