"""ingest.mcap_io against independently written MCAP files, truncation, corruption, memory."""

import json
import os
import random
import struct
import tracemalloc

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from piezowatch.ingest.frame import decode
from piezowatch.ingest.mcap_io import (
    Message,
    ReadReport,
    RecordingWriter,
    expand_inputs,
    read_many,
    read_messages,
)

MAGIC = b"\x89MCAP0\r\n"
T0 = 1_765_000_000_000_000_000


# ---------------------------------------------------------------- independent encoders


def pziv(seq, t0_ns, rate_hz, volts, amps):
    """A PZIV v1 frame packed by hand from the contract table (not ingest.frame.encode)."""
    n = len(volts)
    head = struct.pack("<4sBBHQqdII", b"PZIV", 1, 0, 0b11, seq, t0_ns, rate_hz, n, 0)
    return head + struct.pack(f"<{n}f", *volts) + struct.pack(f"<{n}f", *amps)


def rec(opcode, body):
    return struct.pack("<BQ", opcode, len(body)) + body


def s(text):
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def channel_rec(cid, topic, encoding):
    return rec(0x04, struct.pack("<HH", cid, 0) + s(topic) + s(encoding) + struct.pack("<I", 0))


def message_rec(cid, seq, log_ns, pub_ns, data):
    return rec(0x05, struct.pack("<HIQQ", cid, seq, log_ns, pub_ns) + data)


def hand_mcap(messages, channels, extra_records=()):
    """Unchunked MCAP: magic, Header, Channels, Messages, DataEnd, Footer (no summary), magic."""
    out = bytearray(MAGIC)
    out += rec(0x01, s("") + s("hand-made"))
    for cid, (topic, enc) in channels.items():
        out += channel_rec(cid, topic, enc)
    for i, (cid, log_ns, pub_ns, data) in enumerate(messages):
        out += message_rec(cid, i, log_ns, pub_ns, data)
    for r in extra_records:
        out += r
    out += rec(0x0F, struct.pack("<I", 0))
    out += rec(0x02, struct.pack("<QQI", 0, 0, 0))
    out += MAGIC
    return bytes(out)


def sample_frames(count, n=8, seed=1):
    rng = random.Random(seed)
    frames = []
    for i in range(count):
        v = [round(rng.uniform(-100, 100), 3) for _ in range(n)]
        a = [round(rng.uniform(-0.5, 0.5), 5) for _ in range(n)]
        frames.append((i, T0 + i * 400_000, 20_000.0, v, a))  # 8 samples at 20 kHz = 400 us
    return frames


def read_all(path):
    rep = ReadReport()
    msgs = list(read_messages(path, rep))
    return msgs, rep


# ---------------------------------------------------------------- (a) hand-assembled file


def test_hand_assembled_unchunked_file_reads_back_exactly(tmp_path):
    frames = sample_frames(50)
    channels = {1: ("/piezo/lab/a1/iv", "pziv1"), 2: ("/piezo/lab/a1/meta", "json")}
    meta = json.dumps({"actuator": "a1", "capacitance_f": 1.2e-6}).encode()
    msgs = [(2, T0 - 1, T0 + 5, meta)]
    msgs += [(1, f[1], f[1] + 3_000_000, pziv(*f)) for f in frames]
    path = tmp_path / "hand.mcap"
    path.write_bytes(hand_mcap(msgs, channels))

    got, rep = read_all(path)
    assert rep.error is None and not rep.cut_short and rep.corrupt_records == 0
    assert rep.messages == 51 and rep.bytes_read == path.stat().st_size - 8 - 29
    assert got[0] == Message("/piezo/lab/a1/meta", "piezo/lab/a1/meta", "json", T0 - 1, T0 + 5, meta)
    assert json.loads(got[0].data)["capacitance_f"] == 1.2e-6
    for (seq, t0, rate, v, a), m in zip(frames, got[1:]):
        assert (m.topic, m.key, m.encoding) == ("/piezo/lab/a1/iv", "piezo/lab/a1/iv", "pziv1")
        assert m.log_time_ns == t0 and m.publish_time_ns == t0 + 3_000_000
        f = decode(m.data)
        assert (f.seq, f.t0_ns, f.sample_rate_hz, f.n) == (seq, t0, rate, 8)
        np.testing.assert_array_equal(f.voltage_v, np.array(v, np.float32))
        np.testing.assert_array_equal(f.current_a, np.array(a, np.float32))


def test_hand_assembled_cut_at_every_byte(tmp_path):
    frames = sample_frames(7)
    channels = {1: ("/piezo/lab/a1/iv", "pziv1")}
    blob = hand_mcap([(1, f[1], f[1], pziv(*f)) for f in frames], channels)
    # end offset of every message record: header 8+... parse back what we wrote
    ends, pos = [], 8
    while pos < len(blob) - 8:
        op, length = struct.unpack_from("<BQ", blob, pos)
        pos += 9 + length
        if op == 0x05:
            ends.append(pos)
    full = [pziv(*f) for f in frames]
    path = tmp_path / "cut.mcap"
    path.write_bytes(blob)
    # Longest first, cut with truncate(): rewriting a file from 0 makes ext4 flush each time.
    for cut in range(len(blob) - 1, -1, -1):
        os.truncate(path, cut)
        got, rep = read_all(path)
        expected = sum(1 for e in ends if e <= cut)
        assert [m.data for m in got] == full[:expected], cut
        assert rep.cut_short, cut
        assert rep.corrupt_records == 0
        assert (rep.error is None) == (cut >= 8), cut


def test_unknown_channel_and_garbage_record_counted(tmp_path):
    frames = sample_frames(6)
    channels = {1: ("/piezo/lab/a1/iv", "pziv1")}
    msgs = [(1, f[1], f[1], pziv(*f)) for f in frames]
    msgs.insert(3, (9, T0, T0, b"who am I"))  # channel 9 was never defined
    path = tmp_path / "unknown.mcap"
    # a user-opcode record (0x80+) must be skipped silently
    path.write_bytes(hand_mcap(msgs, channels, extra_records=[rec(0x81, b"vendor stuff")]))
    got, rep = read_all(path)
    assert [m.data for m in got] == [pziv(*f) for f in frames]
    assert rep.corrupt_records == 1 and not rep.cut_short and rep.error is None


def test_not_mcap_and_missing_file_give_an_error_never_raise(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a recording\n" * 100)
    got, rep = read_all(text)
    assert got == [] and rep.error.startswith("not an MCAP file") and rep.messages == 0
    got, rep = read_all(tmp_path / "nope.mcap")
    assert got == [] and rep.error.startswith("cannot open")
    folder_as_file = tmp_path
    got, rep = read_all(folder_as_file)
    assert got == [] and rep.error is not None


# ---------------------------------------------------------------- (b) the mcap library's writer


def library_file(path, frames, **kw):
    with open(path, "wb") as f:
        w = Writer(f, **kw)
        w.start(profile="", library="mcap-python test")
        iv = w.register_channel("/piezo/lab/a2/iv", "pziv1", 0)
        meta = w.register_channel("/piezo/lab/a2/meta", "json", 0)
        w.add_message(meta, log_time=T0 - 10, publish_time=T0, data=b'{"actuator":"a2"}')
        for seq, t0, rate, v, a in frames:
            w.add_message(iv, log_time=t0, publish_time=t0 + 1, data=pziv(seq, t0, rate, v, a), sequence=seq)
        w.finish()


@pytest.mark.parametrize("kw", [
    dict(),                                                   # chunked, zstd
    dict(compression=CompressionType.LZ4, chunk_size=2048),
    dict(compression=CompressionType.NONE, chunk_size=1000),
    dict(use_chunking=False),
])
def test_mcap_library_writer_reads_back_exactly(tmp_path, kw):
    frames = sample_frames(300)
    path = tmp_path / "lib.mcap"
    library_file(path, frames, **kw)
    got, rep = read_all(path)
    assert rep.ok and rep.messages == 301
    assert got[0].key == "piezo/lab/a2/meta" and got[0].data == b'{"actuator":"a2"}'
    assert [m.data for m in got[1:]] == [pziv(*f) for f in frames]
    assert [m.log_time_ns for m in got[1:]] == [f[1] for f in frames]
    assert {m.encoding for m in got[1:]} == {"pziv1"}


# ---------------------------------------------------------------- our writer, read by others


def our_file(path, count=2000, actuators=3, **kw):
    rng = np.random.default_rng(7)
    sent = []
    with RecordingWriter(path, **kw) as w:
        for i in range(count):
            key = f"piezo/site/a{i % actuators}/iv"
            t0 = T0 + i * 1000  # log times strictly increasing over the whole file
            v = rng.normal(0, 50, 16).astype(np.float32)
            data = pziv(i // actuators, t0, 10_000.0, v.tolist(), (v / 1e3).tolist())
            w.write_iv(key, data, t0, t0 + 7)
            sent.append((key, t0, data))
            if i % 500 == 0:
                obj = {"actuator": f"a{i % actuators}", "i": i}
                w.write_json(f"piezo/site/a{i % actuators}/meta", obj, t0, t0)
                sent.append((f"piezo/site/a{i % actuators}/meta", t0, json.dumps(obj, separators=(",", ":")).encode()))
    return sent


def test_our_writer_is_read_by_the_mcap_library(tmp_path):
    path = tmp_path / "ours.mcap"
    sent = our_file(path, chunk_size=8192)
    with open(path, "rb") as f:
        reader = make_reader(f)  # seeking: summary, chunk indexes, message indexes
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(sent)
        assert len(summary.chunk_indexes) > 10
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
            **{f"/piezo/site/a{k}/iv": "pziv1" for k in range(3)},
            **{f"/piezo/site/a{k}/meta": "json" for k in range(3) if any(x[0].endswith(f"a{k}/meta") for x in sent)}}
        assert all(c.schema_id == 0 for c in summary.channels.values())
        got = [(ch.topic[1:], m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert got == sent
    with open(path, "rb") as f:  # plain record stream, CRCs validated
        recs = list(StreamReader(f, validate_crcs=True).records)
    assert sum(type(r).__name__ == "Message" for r in recs) == len(sent)
    got, rep = read_all(path)
    assert rep.ok and [(m.key, m.log_time_ns, m.data) for m in got] == sent
    assert got[0].publish_time_ns == got[0].log_time_ns + 7


def test_writer_compression_choices_and_json(tmp_path):
    sizes = {}
    for comp in ("zstd", "lz4", "none"):
        p = tmp_path / f"{comp}.mcap"
        with RecordingWriter(p, compression=comp) as w:
            for i in range(2000):
                w.write_json("piezowatch/s/a/state", {"t_ns": i, "temp_rise_c": 1.5, "ipp_a": 0.25}, i, i)
        got, rep = read_all(p)
        assert rep.ok and len(got) == 2000
        assert json.loads(got[1234].data) == {"t_ns": 1234, "temp_rise_c": 1.5, "ipp_a": 0.25}
        sizes[comp] = p.stat().st_size
    # repetitive JSON: compressed chunks are a fraction of the raw ones
    # (the uncompressed message indexes, 16 bytes a message, bound the ratio)
    assert sizes["zstd"] < sizes["none"] / 3 and sizes["lz4"] < sizes["none"] / 2, sizes
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "x.mcap", compression="bzip2")
    with RecordingWriter(tmp_path / "y.mcap") as w:
        w.write_iv("piezo/s/a/iv", b"x", 1, 1)
        with pytest.raises(ValueError):
            w.write_json("piezo/s/a/iv", {}, 2, 2)


# ---------------------------------------------------------------- (c) truncation


def chunk_layout(path):
    """(end offset, message count) of every chunk, from the summary (log times are unique)."""
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return [(c.chunk_start_offset + c.chunk_length, c.message_start_time, c.message_end_time)
            for c in s.chunk_indexes]


def test_truncation_at_many_offsets_returns_a_prefix_up_to_the_last_whole_chunk(tmp_path):
    src = tmp_path / "full.mcap"
    sent = our_file(src, count=800, chunk_size=3000)
    blob = src.read_bytes()
    layout = chunk_layout(src)
    assert len(layout) > 20
    full, rep = read_all(src)
    assert rep.ok
    times = np.array([t for _, t, _d in sent])
    per_chunk = [int(np.count_nonzero((times >= a) & (times <= b))) for _e, a, b in layout]
    assert sum(per_chunk) == len(sent)
    before = np.concatenate([[0], np.cumsum(per_chunk)])  # messages in the first k chunks
    cut_path = tmp_path / "cut.mcap"
    checked = 0
    cut_path.write_bytes(blob)
    cuts = set(range(0, len(blob) - 1, 397)) | {len(blob) - 1, len(blob) - 8, len(blob) - 30}
    for cut in sorted(cuts, reverse=True):
        os.truncate(cut_path, cut)
        got, rep = read_all(cut_path)
        assert rep.cut_short, cut
        assert got == full[:len(got)], cut
        expected = before[sum(1 for end, _a, _b in layout if end <= cut)]
        assert len(got) == expected, (cut, len(got), expected)
        assert rep.corrupt_records == 0, cut
        checked += 1
    assert checked > 100


# ---------------------------------------------------------------- (d) corruption


def chunk_offsets(blob):
    offs, pos = [], 8
    while pos < len(blob) - 8:
        op, length = struct.unpack_from("<BQ", blob, pos)
        if op == 0x06:
            offs.append((pos, 9 + length))
        if op == 0x0F:
            break
        pos += 9 + length
    return offs


@pytest.mark.parametrize("comp", ["zstd", "lz4", "none"])
def test_corrupt_bytes_inside_a_chunk_lose_that_chunk_only(tmp_path, comp):
    src = tmp_path / "src.mcap"
    sent = our_file(src, count=900, chunk_size=5000, compression=comp)
    blob = bytearray(src.read_bytes())
    chunks = chunk_offsets(bytes(blob))
    layout = chunk_layout(src)
    victim = 4
    start, length = chunks[victim]
    mid = start + length // 2
    blob[mid:mid + 16] = bytes(b ^ 0x5A for b in blob[mid:mid + 16])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    got, rep = read_all(bad)
    lost = {t for _, t, _d in sent if layout[victim][1] <= t <= layout[victim][2]}
    assert 0 < len(lost) < 100
    assert rep.corrupt_records == 1 and not rep.cut_short and rep.error is None
    assert [(m.key, m.log_time_ns, m.data) for m in got] == [x for x in sent if x[1] not in lost]


def test_garbage_record_inside_an_uncompressed_crcless_chunk(tmp_path):
    # mcap library, no compression, no CRC: the reader cannot know until a record breaks.
    frames = sample_frames(200)
    path = tmp_path / "nocrc.mcap"
    library_file(path, frames, compression=CompressionType.NONE, chunk_size=1500, enable_crcs=False)
    blob = bytearray(path.read_bytes())
    start, length = chunk_offsets(bytes(blob))[3]
    body = start + 9 + 40  # records of the chunk
    # walk the chunk's records, break the length of its 3rd message
    pos, k = body, 0
    while True:
        op, ln = struct.unpack_from("<BQ", blob, pos)
        if op == 0x05:
            k += 1
            if k == 3:
                break
        pos += 9 + ln
    struct.pack_into("<Q", blob, pos + 1, 10**12)
    path.write_bytes(bytes(blob))
    got, rep = read_all(path)
    assert rep.corrupt_records == 1 and not rep.cut_short
    full = [pziv(*f) for f in frames]
    datas = [m.data for m in got[1:]]
    # the two messages before the break are kept, the rest of that chunk is gone, later chunks read
    assert datas[-1] == full[-1] and 0 < len(full) - len(datas) < 15
    assert datas == [d for d in full if d in set(datas)]


def test_garbage_between_chunks_resyncs_and_loses_nothing(tmp_path):
    src = tmp_path / "src.mcap"
    sent = our_file(src, count=600, chunk_size=4000)
    blob = src.read_bytes()
    chunks = chunk_offsets(blob)
    # 77 bytes of invalid opcodes between chunk 2 and chunk 3: nothing is lost
    at = chunks[3][0]
    garbage = bytes(random.Random(3).randrange(0x10, 0x80) for _ in range(77))  # invalid opcodes
    p = tmp_path / "garbage.mcap"
    p.write_bytes(blob[:at] + garbage + blob[at:])
    got, rep = read_all(p)
    assert rep.corrupt_records == 1 and not rep.cut_short and rep.error is None
    assert [(m.key, m.log_time_ns, m.data) for m in got] == sent


def test_broken_chunk_length_skips_that_chunk_and_resyncs(tmp_path):
    src = tmp_path / "src.mcap"
    sent = our_file(src, count=600, chunk_size=4000)
    blob = bytearray(src.read_bytes())
    chunks = chunk_offsets(bytes(blob))
    layout = chunk_layout(src)
    start, _ = chunks[2]
    struct.pack_into("<Q", blob, start + 1, 123)  # length now disagrees with the chunk's fields
    p = tmp_path / "len.mcap"
    p.write_bytes(bytes(blob))
    got, rep = read_all(p)
    lost = {t for _, t, _d in sent if layout[2][1] <= t <= layout[2][2]}
    assert rep.corrupt_records == 1 and not rep.cut_short and rep.error is None
    assert [(m.key, m.log_time_ns, m.data) for m in got] == [x for x in sent if x[1] not in lost]


# ---------------------------------------------------------------- (e) memory


def test_memory_does_not_grow_with_file_length(tmp_path):
    path = tmp_path / "big.mcap"
    n_msg = 60_000
    rng = np.random.default_rng(11)
    noise = rng.integers(0, 256, size=n_msg * 288 + 288, dtype=np.uint8).tobytes()
    head = struct.pack("<4sBBHQqdII", b"PZIV", 1, 0, 3, 0, 0, 20_000.0, 36, 0)
    with RecordingWriter(path) as w:
        for i in range(n_msg):
            w.write_iv("piezo/s/big/iv", head + noise[i * 288:i * 288 + 288], T0 + i, T0 + i)
    del noise
    size = path.stat().st_size
    assert size > 18_000_000  # 60k messages of 328 bytes, 288 of them incompressible
    rep = ReadReport()
    tracemalloc.start()
    try:
        count = total = 0
        for m in read_messages(path, rep):
            count += 1
            total += len(m.data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == n_msg and total == n_msg * 328 and rep.ok
    # one 1 MiB chunk read + its inflated records (measured 1.6 MB), not the 20 MB file
    assert peak < size / 5, (peak, size)
    assert peak < 4_000_000, peak
    print(f"peak {peak} B for a {size} B file")


# ---------------------------------------------------------------- (f) inputs, several files


def test_expand_inputs_files_globs_folders_missing(tmp_path):
    (tmp_path / "day1" / "sub").mkdir(parents=True)
    (tmp_path / "empty").mkdir()
    for rel in ("day1/b.mcap", "day1/a.mcap", "day1/sub/c.MCAP", "day1/notes.txt", "x.mcap", "raw.bin"):
        (tmp_path / rel).write_bytes(MAGIC)
    d = str(tmp_path)
    files, problems = expand_inputs([
        f"{d}/day1",                 # folder, recursive
        f"{d}/day1/a.mcap",          # again, explicitly: de-duplicated
        f"{d}/*.mcap",               # glob
        f"{d}/raw.bin",              # a file named explicitly is read whatever its suffix
        f"{d}/missing.mcap",
        f"{d}/nothing*.mcap",
        f"{d}/empty",
    ])
    assert [str(p.relative_to(tmp_path)) for p in files] == [
        "day1/a.mcap", "day1/b.mcap", "day1/sub/c.MCAP", "raw.bin", "x.mcap"]
    assert problems == [
        (f"{d}/missing.mcap", "no such file or folder"),
        (f"{d}/nothing*.mcap", "no file matches this pattern"),
        (f"{d}/empty", "folder holds no .mcap file"),
    ]
    files, _ = expand_inputs([f"{d}/**/*.mcap"])
    assert len(files) == 3


def test_read_many_merges_by_log_time_and_reports_each_file(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with RecordingWriter(a) as w:
        for i in range(0, 100, 2):
            w.write_iv("piezo/s/x/iv", b"x%d" % i, T0 + i, 0)
    with RecordingWriter(b) as w:
        for i in range(1, 100, 2):
            w.write_iv("piezo/s/y/iv", b"y%d" % i, T0 + i, 0)
    blob = b.read_bytes()
    b.write_bytes(blob[:len(blob) - 100])  # b cut short in its summary: all messages still there
    reports = []
    got = list(read_many([a, b, tmp_path / "gone.mcap"], reports))
    assert [m.log_time_ns - T0 for m in got] == list(range(100))
    assert got[1].key == "piezo/s/y/iv" and got[1].data == b"y1"
    assert [(r.messages, r.cut_short, r.error is None) for r in reports] == [
        (50, False, True), (50, True, True), (0, False, False)]


def test_want_skips_refused_channels_but_counts_their_messages(tmp_path):
    """``want`` is asked once per channel; a refused channel's messages are counted in the
    report, never yielded; the wanted ones come out exactly as without ``want``, in order."""
    sent = our_file(tmp_path / "w.mcap", count=600)
    asked = []

    def want(key):
        asked.append(key)
        return key.split("/")[2] in ("a0", "a2")

    rep = ReadReport()
    got = list(read_messages(tmp_path / "w.mcap", rep, want))
    assert sorted(asked) == sorted({k for k, _, _ in sent})             # once per channel
    assert rep.ok and rep.messages == len(sent)                         # the refused ones counted
    wanted = [(k, t, d) for k, t, d in sent if k.split("/")[2] in ("a0", "a2")]
    assert [(m.key, m.log_time_ns, m.data) for m in got] == wanted
    assert [m.key for m in read_many([tmp_path / "w.mcap"], None, want)] == [k for k, _, _ in wanted]


def test_flushed_recording_is_readable_while_still_open(tmp_path):
    path = tmp_path / "live.mcap"
    w = RecordingWriter(path, chunk_size=1 << 20)
    for i in range(100):
        w.write_iv("piezo/s/a/iv", b"f%d" % i, T0 + i, T0 + i)
    w.flush()
    w.write_iv("piezo/s/a/iv", b"unflushed", T0 + 100, T0 + 100)
    got, rep = read_all(path)  # as after a crash: no summary, no footer
    assert [m.data for m in got] == [b"f%d" % i for i in range(100)]
    assert rep.cut_short and rep.corrupt_records == 0 and rep.error is None
    w.write_iv("piezo/s/a/iv", b"before 1970", -5, -5)  # clamped, not a crash
    w.close()
    got, rep = read_all(path)
    assert rep.ok and len(got) == 102 and got[-1].log_time_ns == 0 and got[-1].data == b"before 1970"


def test_library_file_whose_first_chunk_held_the_channels(tmp_path):
    # The mcap library writes Channel records inside the chunk in progress: damage
    # chunk 0 and only the summary still names the channels of the later chunks.
    frames = sample_frames(400)
    path = tmp_path / "lib.mcap"
    library_file(path, frames, chunk_size=3000)
    blob = bytearray(path.read_bytes())
    chunks = chunk_offsets(bytes(blob))
    assert len(chunks) > 10
    start, length = chunks[0]
    mid = start + length // 2
    blob[mid:mid + 8] = b"\xff" * 8
    path.write_bytes(bytes(blob))
    got, rep = read_all(path)
    assert rep.corrupt_records == 1 and not rep.cut_short and rep.error is None
    full = [pziv(*f) for f in frames]
    datas = [m.data for m in got]
    lost = len(full) - len(datas)
    assert 0 < lost < 40 and datas == full[lost:]
    assert {m.key for m in got} == {"piezo/lab/a2/iv"}
    # cut short as well: no summary to fall back on, every later message counted
    os.truncate(path, len(blob) - 200)
    got, rep = read_all(path)
    assert got == [] and rep.cut_short and rep.corrupt_records == 1 + len(full) - lost
