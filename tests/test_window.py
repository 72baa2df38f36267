"""Event-time windows: every sample in the grid cell of its own event time, whatever the framing."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from piezowatch.ingest.frame import make_frame
from piezowatch.models.window import WindowerState, flush, push


def windows_of(frames, window_s):
    state, out = WindowerState(window_s=window_s), []
    for f in frames:
        state, done = push(state, f, discontinuity=False)
        out += done
    state, done = flush(state)
    return out + done


@settings(max_examples=200, deadline=None)
@given(t0=st.integers(-2**62, 2**62), fs=st.floats(0.5, 2e6), sizes=st.lists(st.integers(1, 2000), min_size=1, max_size=5),
       window_s=st.sampled_from([0.0333, 0.1, 0.5, 1.0]))
def test_each_sample_lands_in_the_cell_of_its_event_time(t0, fs, sizes, window_s):
    frames, t = [], t0
    for k, n in enumerate(sizes):
        frames.append(make_frame(k, t, fs, voltage=np.arange(n, dtype=np.float32) + sum(sizes[:k]),
                                 current=np.zeros(n, np.float32)))
        t = frames[-1].end_ns
    t_ns = np.concatenate([f.t_ns() for f in frames])
    wn = int(round(window_s * 1e9))
    out = windows_of(frames, window_s)
    # The windows hold the samples in order, each window one cell, consecutive windows different cells.
    got = np.concatenate([w.voltage_v for w in out])
    np.testing.assert_array_equal(got, np.arange(sum(sizes), dtype=np.float32))
    cells = t_ns // wn
    pos = 0
    for w in out:
        assert np.all(cells[pos:pos + w.n] == w.grid_start_ns // wn)
        assert w.t0_ns == t_ns[pos]
        pos += w.n
    assert len({w.grid_start_ns for w in out}) == len(out)


def test_slow_rate_frame_spanning_many_cells():
    # 3 samples at 0.1 mHz span 20 000 s, i.e. 40 000 grid cells of 0.5 s: one window per sample.
    f = make_frame(0, 0, 1e-4, voltage=np.array([1.0, 2.0, 3.0]), current=np.zeros(3))
    out = windows_of([f], 0.5)
    assert [(w.t0_ns, w.n) for w in out] == [(0, 1), (10_000 * 10**9, 1), (20_000 * 10**9, 1)]
    assert [w.complete for w in out] == [True, True, True]  # the next sample would be in another cell


# --- the boundary search of push against the sample-wise rule it replaced --------------------

from piezowatch.models import window as windowing  # noqa: E402


def reference_push(state, frame, discontinuity):
    """push as it was before the boundary search: every sample's cell, then the changes."""
    out = []
    fs = frame.sample_rate_hz
    if discontinuity or (state.sample_rate_hz is not None and fs != state.sample_rate_hz):
        state, out = flush(state)
        state.after_discontinuity = True
    wn = state.window_ns
    n = frame.n
    offs_ns = np.round(np.arange(n) * (1e9 / fs)).astype(np.int64)
    t0_rem = frame.t0_ns % wn
    cells = offs_ns // wn + (t0_rem + offs_ns % wn) // wn
    bounds = [0, *(np.flatnonzero(np.diff(cells)) + 1).tolist(), n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        t_a = windowing._sample_ns(frame.t0_ns, a, fs)
        if state.t0_ns is not None and state.t0_ns // wn != t_a // wn:
            out.append(windowing._emit(state, complete=True))
        if state.t0_ns is None:
            state.t0_ns, state.sample_rate_hz = t_a, fs
        state.pieces.append({name: v[a:b] for name, v in frame.channels.items()})
    next_t = windowing._sample_ns(frame.t0_ns, n, fs)
    if state.t0_ns is not None and next_t // wn != state.t0_ns // wn:
        out.append(windowing._emit(state, complete=True))
    return state, out


def _run(push_fn, frames, window_s):
    """The windows each push (and the final flush) returned, and the state's checkpoint after each."""
    state, out, states = WindowerState(window_s=window_s), [], []
    for f, disc in frames:
        state, done = push_fn(state, f, disc)
        out.append([_key(w) for w in done])
        states.append(state.to_dict())
    state, done = flush(state)
    return out + [[_key(w) for w in done]], states


def _key(w):
    assert all(v.dtype == np.float64 for v in w.channels.values())
    return (w.t0_ns, w.n, w.grid_start_ns, w.sample_rate_hz, w.complete, w.after_discontinuity,
            list(w.channels), [v.tolist() for v in w.channels.values()])


# Steps of x.5 ns (4e8 Hz: 2.5 ns, 2e9 Hz: 0.5 ns) put sample times on exact halves, where
# rounding is half to even; 3e8 Hz gives thirds; 20 kHz is the bench's rate.
RATES = st.one_of(st.sampled_from([20_000.0, 4e8, 2e9, 3e8, 1e9 / 1.5, 1e9 / 7.5, 1e4 / 3, 1.0]),
                  st.floats(0.5, 2e9))


@settings(max_examples=400, deadline=None)
@given(data=st.data(), window_s=st.sampled_from([1e-7, 2.5e-7, 1e-6, 1e-5, 0.0333, 0.1, 0.5, 1.0]),
       cell=st.integers(-2**30, 2**30))
def test_push_equals_the_sample_wise_rule(data, window_s, cell):
    wn = int(round(window_s * 1e9))
    frames, t = [], None
    for k in range(data.draw(st.integers(1, 6))):
        fs = data.draw(RATES)
        n = data.draw(st.integers(1, 300))
        span = int(n * 1e9 / fs) + 2
        if t is None or data.draw(st.booleans()):  # a jump: t0 near a cell boundary, before or after it
            t = cell * wn + data.draw(st.integers(-min(span, 10 * wn), min(span, 10 * wn)))
        disc = data.draw(st.booleans()) if k else False
        chans = {"voltage": np.arange(n, dtype=np.float32) + 1000 * k, "current": np.full(n, k, np.float32)}
        if data.draw(st.booleans()):
            chans["temperature"] = np.ones(n, np.float32)
        frames.append((make_frame(k, t, fs, **chans), disc))
        t = frames[-1][0].end_ns + data.draw(st.sampled_from([0, 0, 1, -1, wn // 3]))
    got, st_got = _run(push, frames, window_s)
    want, st_want = _run(reference_push, frames, window_s)
    assert got == want  # the same windows, from the same push
    assert st_got == st_want


@pytest.mark.parametrize("fs,t0", [(4e8, 499_999_999), (4e8, 499_999_998), (2e9, 499_999_999),
                                   (1e9 / 7.5, 499_999_000), (20_000.0, 499_990_000), (20_000.0, 0)])
def test_push_splits_at_half_ns_sample_times_like_the_sample_wise_rule(fs, t0):
    # Sample k at t0 + round(k * step) with step x.5 ns lands on a boundary (0.5 s) or a ns
    # before it depending on half-to-even: the split index must follow it exactly.
    n = 1000
    f = make_frame(0, t0, fs, voltage=np.arange(n, dtype=np.float32), current=np.zeros(n, np.float32))
    for window_s in (0.5, 1e-6):
        assert _run(push, [(f, False)], window_s) == _run(reference_push, [(f, False)], window_s)


@pytest.mark.parametrize("fs,n,window_s,t0", [
    (20_000.0, 1000, 0.5, 0), (20_000.0, 1000, 0.5, 1_700_000_000_000_000_000), (20_000.0, 400, 0.5, -10**12),
    (20_000.0, 10_000, 0.5, 0), (20_000.0, 1000, 0.5, 25_000), (20_000.0, 1000, 0.5, 24_999),
    (4e8, 100, 1e-6, 0), (4e8, 100, 1e-6, 1), (4e8, 100, 1e-6, -1), (4e8, 150, 1e-6, 0),
    (1e9 / 7.5, 40, 1e-5, 7), (3e8, 100, 1e-6, 0)])
def test_push_returns_each_window_from_the_frame_that_completes_it(fs, n, window_s, t0):
    # Gap-free frames tiling the grid (the bench's 20 kHz x 1000 samples into 0.5 s): the
    # frame whose last sample is the last of a cell returns that window, complete, at once.
    frames, t = [], t0
    for k in range(45):
        f = make_frame(k, t, fs, voltage=np.arange(n, dtype=np.float32) + k * n, current=np.zeros(n, np.float32))
        frames.append((f, False))
        t = f.end_ns
    got, st_got = _run(push, frames, window_s)
    assert (got, st_got) == _run(reference_push, frames, window_s)
    if (fs, n, window_s, t0) == (20_000.0, 1000, 0.5, 0):
        assert [len(done) for done in got[:-1]] == [0] * 9 + [1] + [0] * 9 + [1] + [0] * 9 + [1] + [0] * 9 + [1] + [0] * 5
        assert all(w[4] for done in got[:-1] for w in done)  # complete
