"""ingest.stream: every event kind with numbers, JSON resume, monotonic time property."""

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from piezowatch.ingest.frame import make_frame
from piezowatch.ingest.stream import COUNTERS, RECENT, StreamState, Verdict, check_frame

FS = 10_000.0          # Hz
N = 500                # samples per frame: 50 ms
FRAME_NS = 50_000_000
T0 = 1_700_000_000_000_000_000  # a realistic Unix time in ns


def frame(seq, k=None, t0_ns=None, fs=FS, n=N):
    """Frame number ``k`` of a gap-free stream (t0 = T0 + k * 50 ms) unless t0_ns is given."""
    if t0_ns is None:
        t0_ns = T0 + (seq if k is None else k) * FRAME_NS
    z = np.zeros(n, np.float32)
    return make_frame(seq, t0_ns, fs, voltage=z, current=z)


def run(frames, state=None):
    state = state or StreamState()
    verdicts = []
    for f in frames:
        state, v = check_frame(state, f)
        verdicts.append(v)
    return state, verdicts


def test_clean_stream_is_continuous_and_counts_nothing():
    s, vs = run(frame(i) for i in range(100))
    assert s.accepted == 100
    assert all(v.accept for v in vs)
    assert vs[0].discontinuity and not any(v.discontinuity for v in vs[1:])
    assert all(v.events == () for v in vs)
    assert list(s.counters()) == list(COUNTERS)
    assert sum(s.counters().values()) - s.accepted == 0
    assert s.last_seq == 99 and s.last_end_ns == T0 + 100 * FRAME_NS


def test_jitter_within_half_a_sample_is_continuous():
    # 1 sample = 100 us; t0 within 50 us of the previous end is continuous, 61 us late is a gap.
    jit = [0, 40_000, -5_000, 30_000, -10_000]  # steps of < 50 us
    frames = [frame(i, t0_ns=T0 + i * FRAME_NS + jit[i]) for i in range(5)]
    s, vs = run(frames)
    assert s.accepted == 5 and s.time_gaps == 0 and s.overlaps == 0
    assert not any(v.discontinuity for v in vs[1:])
    s, v = check_frame(s, frame(5, t0_ns=T0 + 5 * FRAME_NS + 51_000 + 0))
    # previous frame ended at T0 + 5*FRAME - 10 us, so this one is 61 us late.
    assert v.accept and v.events == ("time_gap",) and v.discontinuity and v.gap_ns == 61_000


def test_duplicate_is_dropped_and_counted():
    frames = [frame(0), frame(1), frame(1), frame(2), frame(1), frame(2)]
    s, vs = run(frames)
    assert [v.accept for v in vs] == [True, True, False, True, False, False]
    assert s.duplicates == 3 and s.accepted == 3 and s.backwards == 0
    assert vs[2].events == ("duplicate",)


def test_three_missing_frames_counted_as_three():
    s, vs = run([frame(0), frame(1), frame(5), frame(6)])
    v = vs[2]
    assert v.accept and v.events == ("seq_gap", "time_gap") and v.discontinuity
    assert v.gap_ns == 3 * FRAME_NS
    assert s.seq_gaps == 1 and s.missing_frames == 3 and s.time_gaps == 1 and s.accepted == 4
    assert not vs[3].discontinuity


def test_seq_gap_with_continuous_time_is_not_a_discontinuity():
    s, vs = run([frame(0, k=0), frame(1, k=1), frame(3, k=2)])
    assert vs[2].events == ("seq_gap",) and not vs[2].discontinuity
    assert s.missing_frames == 1 and s.time_gaps == 0


def test_time_gap_with_consecutive_seq():
    # Drive paused 2.5 s, driver kept its counter.
    s, vs = run([frame(0, k=0), frame(1, k=1), frame(2, k=52)])
    assert vs[2].events == ("time_gap",) and vs[2].gap_ns == 50 * FRAME_NS
    assert s.time_gaps == 1 and s.seq_gaps == 0 and s.missing_frames == 0


def test_backwards_time_dropped_never_passed_on():
    s, vs = run([frame(0, k=0), frame(1, k=10), frame(2, k=3), frame(3, k=11)])
    assert [v.accept for v in vs] == [True, True, False, True]
    assert vs[2].events == ("backwards",) and vs[2].gap_ns == -8 * FRAME_NS
    assert s.backwards == 1 and s.last_seq == 3


def test_overlap_dropped():
    # starts 20 ms into the previous 50 ms frame
    s, vs = run([frame(0, k=0), frame(1, t0_ns=T0 + 20_000_000)])
    assert vs[1] == Verdict(False, ("overlap",), False, -30_000_000)
    assert s.overlaps == 1 and s.accepted == 1


def test_driver_restart_seq_back_to_zero():
    frames = [frame(i, k=i) for i in range(40)] + [frame(i, k=45 + i) for i in range(10)]
    s, vs = run(frames)
    v = vs[40]
    assert v.accept and v.events == ("restart", "time_gap") and v.discontinuity
    assert s.restarts == 1 and s.seq_gaps == 0 and s.missing_frames == 0 and s.accepted == 50


def test_restart_going_back_in_time_is_dropped_as_backwards():
    s, vs = run([frame(7, k=7), frame(8, k=8), frame(0, k=0)])
    assert vs[2].events == ("backwards",) and not vs[2].accept
    assert s.restarts == 0 and s.backwards == 1


def test_sample_rate_change_accepted_and_counted():
    f0, f1 = frame(0), frame(1)
    # 20 kHz from frame 2 on: 500 samples are now 25 ms
    f2 = frame(2, t0_ns=T0 + 2 * FRAME_NS, fs=20_000.0)
    f3 = frame(3, t0_ns=T0 + 2 * FRAME_NS + 25_000_000, fs=20_000.0)
    s, vs = run([f0, f1, f2, f3])
    assert vs[2].events == ("rate_change",) and vs[2].discontinuity and vs[2].accept
    assert vs[3].events == () and not vs[3].discontinuity
    assert s.rate_changes == 1 and s.sample_rate_hz == 20_000.0


def test_check_frame_is_pure():
    s0, _ = run([frame(0), frame(1)])
    before = json.dumps(s0.to_dict())
    check_frame(s0, frame(2))
    check_frame(s0, frame(1))
    assert json.dumps(s0.to_dict()) == before


def _messy_stream():
    # restart, duplicates, gap, backwards, overlap, rate change, all in one
    fs = [frame(i) for i in range(30)]
    fs += [frame(20), frame(29), frame(33), frame(31), frame(3)]
    fs += [frame(0, t0_ns=T0 + 40 * FRAME_NS), frame(1, t0_ns=T0 + 41 * FRAME_NS)]
    fs += [frame(2, t0_ns=T0 + 41 * FRAME_NS + 10_000_000)]
    fs += [frame(2, t0_ns=T0 + 42 * FRAME_NS, fs=5_000.0), frame(3, t0_ns=T0 + 42 * FRAME_NS + 100_000_000, fs=5_000.0)]
    return fs


def test_messy_stream_counts():
    s, vs = run(_messy_stream())
    assert s.duplicates == 2            # seq 20 and seq 29 re-sent
    assert s.seq_gaps == 1 and s.missing_frames == 3   # 29 -> 33
    assert s.backwards == 2             # 31 after 33; 3 is older than the duplicate window
    assert s.restarts == 1 and s.overlaps == 1 and s.rate_changes == 1
    assert s.accepted == 30 + 1 + 2 + 2
    assert s.accepted + s.duplicates + s.backwards + s.overlaps == len(vs)


def test_state_json_round_trip_mid_stream_gives_same_counts():
    frames = _messy_stream()
    whole, v_whole = run(frames)
    for cut in (1, 15, 31, 34, 36, len(frames) - 1):
        s, v1 = run(frames[:cut])
        s = StreamState.from_dict(json.loads(json.dumps(s.to_dict())))
        s, v2 = run(frames[cut:], s)
        assert s == whole
        assert v1 + v2 == v_whole


def test_duplicate_window_is_bounded():
    s, _ = run(frame(i) for i in range(3 * RECENT))
    assert len(s.recent) == RECENT and s.recent[-1] == [3 * RECENT - 1, T0 + (3 * RECENT - 1) * FRAME_NS]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 29), min_size=1, max_size=80),
       st.lists(st.integers(-60_000, 60_000), min_size=30, max_size=30),
       st.integers(0, 29))
def test_any_shuffle_or_duplication_keeps_accepted_time_increasing(order, jitter_ns, restart_at):
    # A base stream with jitter, a driver restart at restart_at (seq back to 0);
    # feed any selection of its frames in any order, with repeats.
    base = []
    for k in range(30):
        seq = k if k < restart_at else k - restart_at
        base.append(frame(seq, t0_ns=T0 + k * FRAME_NS + jitter_ns[k], n=N))
    s, vs = run(base[i] for i in order)
    accepted = [base[i] for i, v in zip(order, vs) if v.accept]
    assert len(accepted) == s.accepted
    for a, b in zip(accepted, accepted[1:]):
        # first sample of b strictly after the last sample of a
        assert b.t0_ns > a.t_ns()[-1]
    total = s.accepted + s.duplicates + s.backwards + s.overlaps
    assert total == len(order)


# --- the in-order shortcut of check_frame against the rule-by-rule version it replaced -------

from piezowatch.ingest import stream as stream_mod  # noqa: E402


def reference_check_frame(state, frame):
    """check_frame as it was before the shortcuts (recent list always scanned, events built)."""
    _replace, _rate_changed = stream_mod._replace, stream_mod._rate_changed
    seq, t0, rate, end = int(frame.seq), int(frame.t0_ns), float(frame.sample_rate_hz), int(frame.end_ns)
    if state.last_seq is None:
        new = _replace(state, accepted=state.accepted + 1, last_seq=seq, last_t0_ns=t0,
                       last_end_ns=end, sample_rate_hz=rate, recent=[[seq, t0]])
        return new, Verdict(True, (), True, 0)
    gap_ns = t0 - state.last_end_ns
    if [seq, t0] in state.recent:
        return _replace(state, duplicates=state.duplicates + 1), Verdict(False, ("duplicate",), False, gap_ns)
    tol_ns = 0.5e9 / state.sample_rate_hz
    if t0 <= state.last_t0_ns:
        return _replace(state, backwards=state.backwards + 1), Verdict(False, ("backwards",), False, gap_ns)
    if gap_ns < -tol_ns:
        return _replace(state, overlaps=state.overlaps + 1), Verdict(False, ("overlap",), False, gap_ns)
    events, changes, discontinuity = [], {}, False
    if seq <= state.last_seq:
        events.append("restart")
        changes["restarts"] = state.restarts + 1
        discontinuity = True
    elif seq > state.last_seq + 1:
        events.append("seq_gap")
        changes["seq_gaps"] = state.seq_gaps + 1
        changes["missing_frames"] = state.missing_frames + (seq - state.last_seq - 1)
    if gap_ns > tol_ns:
        events.append("time_gap")
        changes["time_gaps"] = state.time_gaps + 1
        discontinuity = True
    if _rate_changed(rate, state.sample_rate_hz):
        events.append("rate_change")
        changes["rate_changes"] = state.rate_changes + 1
        discontinuity = True
    recent = state.recent[-(RECENT - 1):] + [[seq, t0]]
    new = _replace(state, accepted=state.accepted + 1, last_seq=seq, last_t0_ns=t0, last_end_ns=end,
                   sample_rate_hz=rate, recent=recent, **changes)
    return new, Verdict(True, tuple(events), discontinuity, gap_ns)


STEPS = st.sampled_from([1, 1, 1, 1, 0, 2, 5, -1, -4])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(STEPS,                                     # seq step
                          STEPS,                                     # time step, in frames
                          st.sampled_from([0, 0, 0, 1, -1, 49_999, 50_001, -50_001, 3_000_000]),  # ns off the slot
                          st.sampled_from([FS, FS, FS, FS * (1 + 1e-12), FS * (1 + 1e-6), 20_000.0]),
                          st.sampled_from([N, N, N, 1, 250]),
                          st.booleans()),                            # a driver restart (seq 0)
                min_size=1, max_size=60))
def test_check_frame_equals_the_rule_by_rule_version(spec):
    # Mostly in order (the shortcut), with duplicates, re-orders, jitter, gaps, rate changes.
    frames, seq, slot = [], 0, 0
    for dseq, dslot, off, fs, n, restart in spec:
        seq, slot = (0 if restart else max(0, seq + dseq)), slot + dslot
        frames.append(frame(seq, t0_ns=T0 + slot * FRAME_NS + off, fs=fs, n=n))
    frames += [frame(seq + 1 + k, slot + 1 + k) for k in range(RECENT + 3)]  # a clean tail fills the recent list
    s, r = StreamState(), StreamState()
    for f in frames:
        s, v = check_frame(s, f)
        r, w = reference_check_frame(r, f)
        assert v == w
        assert s.to_dict() == r.to_dict()
        s = StreamState.from_dict(json.loads(json.dumps(s.to_dict())))  # and the same after a resume
