"""Event-time windows: every sample in the grid cell of its own event time, whatever the framing."""

import numpy as np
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
