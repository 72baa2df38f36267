"""Chunks inflated once among forensics' workers (ingest/mcap_share.py): whatever the other
workers left in the shared slots, or failed to, every worker reads exactly what the file holds,
with the counts a reader without sharing gives."""

import multiprocessing
import struct
import threading

import pytest
import zstandard
from test_mcap_io import T0, chunk_offsets, library_file, our_file, sample_frames

from piezowatch.ingest.mcap_io import RecordingWriter, ReadReport, read_messages
from piezowatch.ingest.mcap_share import ChunkShare, skim_chunks


def read(path, share=None):
    rep = ReadReport(str(path))
    got = [(m.key, m.log_time_ns, m.data) for m in read_messages(path, rep, share=share)]
    return got, rep.to_dict()


def test_skim_finds_every_compressed_chunk_ours_and_the_mcap_librarys(tmp_path):
    ours = tmp_path / "ours.mcap"
    our_file(ours, count=900, chunk_size=5000)
    lib = tmp_path / "lib.mcap"
    library_file(lib, sample_frames(300), chunk_size=2048)      # zstd, channels inside the chunks
    for path in (ours, lib):
        offsets = [o for o, _len in chunk_offsets(path.read_bytes())]
        assert len(offsets) > 10
        assert [c[0] for c in skim_chunks(path)] == offsets
    plain = tmp_path / "plain.mcap"
    our_file(plain, count=300, chunk_size=5000, compression="none")
    assert skim_chunks(plain) == []                              # nothing to share: inflating is a copy
    assert ChunkShare([plain], 2).reader(0, 0) is None
    assert skim_chunks(tmp_path / "missing.mcap") == []


def test_a_worker_behind_takes_what_the_ring_still_holds(tmp_path):
    """Worker 1 reads the whole file first, inflating every chunk; worker 0 then takes from the
    slots every chunk the ring of workers x slots still holds (the last ones) and inflates the
    older ones itself, reading the same messages with the same counts either way."""
    path = tmp_path / "rec.mcap"
    our_file(path, count=3000, chunk_size=4000)
    plain = read(path)
    share = ChunkShare([path], workers=2, slots=4)
    n = share.chunks(0)
    assert n > 3 * 8
    first = share.reader(0, worker=1)
    assert read(path, first) == plain
    assert (first.taken, first.missed, first.inflated) == (0, 0, n)   # each claimed and inflated ahead
    behind = share.reader(0, worker=0)
    assert read(path, behind) == plain
    # The ring's 2 x 4 slots hold the last 8 chunks: taken; the older ones are missed (worker 1
    # had claimed and inflated them, so worker 0 did not inflate them ahead): inflated here.
    assert (behind.taken, behind.missed, behind.inflated) == (8, n - 8, n - 8)
    share.close()


@pytest.mark.parametrize("k", [0, 3])
def test_a_chunk_another_worker_is_inflating_is_waited_for_and_taken(tmp_path, k):
    """Worker 1 has claimed chunk k and publishes it only once worker 0 is waiting for it (a
    thread plays worker 1): worker 0 neither inflates it ahead (chunk 0 is the first, reached
    before any look ahead) nor when it reaches it, but waits and takes it (without the
    claims it inflated it again)."""
    path = tmp_path / "rec.mcap"
    our_file(path, count=900, chunk_size=5000)
    plain = read(path)[0]
    share = ChunkShare([path], workers=2, slots=32, wait_s=30.0)
    n = share.chunks(0)
    ahead = share.reader(0, worker=1)
    read(path, ahead)                                            # every chunk in its slot ...
    share._mm[k * share.slot_bytes:k * share.slot_bytes + 8] = bytes(8)   # ... but chunk k, being written
    zero = share.reader(0, worker=0)
    ahead._mark(k, 1)                                            # worker 1's claim: inflating it
    asked = threading.Event()
    has = zero.has
    zero.has = lambda q: (q == k and asked.set()) or has(q)      # worker 0 waits for chunk k

    def worker_one():
        asked.wait(30)
        ahead.finish(k, inflated_chunk(path, k))
    t = threading.Thread(target=worker_one)
    t.start()
    assert read(path, zero)[0] == plain
    t.join()
    assert (zero.taken, zero.waited, zero.missed, zero.inflated) == (n, 1, 0, 0)
    share.close()


def test_a_claim_never_finished_costs_a_wait_not_data(tmp_path):
    """A worker that claimed a chunk and died before publishing it: the reader waits for it at
    most wait_s, then inflates it itself."""
    path = tmp_path / "rec.mcap"
    our_file(path, count=900, chunk_size=5000)
    plain = read(path)[0]
    share = ChunkShare([path], workers=2, slots=32, wait_s=0.05)
    n = share.chunks(0)
    one = share.reader(0, worker=1)
    read(path, one)
    share._mm[3 * share.slot_bytes:3 * share.slot_bytes + 8] = bytes(8)   # chunk 3 never published
    zero = share.reader(0, worker=0)
    one._mark(3, 1)                                              # worker 1 "inflating" it, forever
    assert read(path, zero)[0] == plain
    assert (zero.taken, zero.waited, zero.missed, zero.inflated) == (n - 1, 0, 1, 1)
    share.close()


def inflated_chunk(path, k):
    """Chunk k of a zstd recording inflated here, as a worker publishes it."""
    offset, length, usize = skim_chunks(path)[k]
    body = path.read_bytes()[offset + 9:offset + 9 + length]
    clen = struct.unpack_from("<I", body, 28)[0]
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    return zstandard.ZstdDecompressor().decompress(body[40 + clen:40 + clen + dlen], max_output_size=usize)


def test_chunks_taken_from_the_slots_give_messages_of_their_own(tmp_path):
    """A chunk taken from a slot is copied into one buffer the reader reuses for the next:
    every message is its own bytes, still intact after later chunks overwrote that buffer,
    and channels defined inside the chunks (the mcap library writes them there) are read
    from it."""
    lib = tmp_path / "lib.mcap"
    library_file(lib, sample_frames(300), chunk_size=2048)
    plain = read(lib)
    share = ChunkShare([lib], workers=2, slots=64)
    n = share.chunks(0)
    assert 10 < n <= 2 * share.slots
    read(lib, share.reader(0, worker=1))
    behind = share.reader(0, worker=0)
    got = read(lib, behind)                     # a list: every message kept past its chunk
    assert (behind.taken, behind.missed) == (n, 0)
    assert got == plain and all(type(d) is bytes for _k, _t, d in got[0])
    share.close()


def test_a_copy_that_does_not_match_its_hash_is_inflated_again(tmp_path):
    """A slot overwritten while being copied (simulated: bytes flipped in one slot) fails the
    hash published with it: the reader inflates that chunk itself, and loses nothing."""
    path = tmp_path / "rec.mcap"
    our_file(path, count=900, chunk_size=5000)
    plain = read(path)
    share = ChunkShare([path], workers=2, slots=32)
    n = share.chunks(0)
    assert 3 < n <= 2 * share.slots                             # every chunk stays in the ring
    read(path, share.reader(0, worker=1))
    mm = share._mm
    mm[3 * share.slot_bytes + 100] ^= 0xFF                      # chunk 3's slot, inside its records
    behind = share.reader(0, worker=0)
    assert read(path, behind) == plain
    assert (behind.taken, behind.missed) == (n - 1, 1)
    share.close()


def damaged(tmp_path):
    """A recording with a corrupt chunk, garbage between two later chunks, and its tail cut."""
    src = tmp_path / "src.mcap"
    our_file(src, count=3000, chunk_size=4000)
    blob = bytearray(src.read_bytes())
    chunks = chunk_offsets(bytes(blob))
    start, length = chunks[5]
    blob[start + length // 2:start + length // 2 + 16] = bytes(16)            # chunk 5: CRC fails
    at = chunks[20][0]
    blob[at:at] = b"\x42" * 100                                                # garbage: a resync
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob[:len(blob) - 3000]))                           # cut short
    return bad


def test_damaged_recording_reads_the_same_with_and_without_sharing(tmp_path):
    bad = damaged(tmp_path)
    plain = read(bad)
    assert plain[1]["corrupt_records"] == 2 and plain[1]["cut_short"]
    share = ChunkShare([bad], workers=2, slots=32)
    assert share.chunks(0) == 20                                 # the skim stopped at the garbage
    first = share.reader(0, worker=1)
    assert read(bad, first) == plain
    behind = share.reader(0, worker=0)
    assert read(bad, behind) == plain
    assert behind.taken == share.chunks(0) - 1                   # all but the corrupt one, which no one publishes
    share.close()


def _worker_read(conn, path, share, worker):
    r = share.reader(0, worker)
    got = read(path, r)
    conn.send((got, r.taken, r.missed))
    conn.close()


def test_forked_workers_reading_at_once_each_read_the_whole_file(tmp_path):
    """Three real forked workers through one ring smaller than the file (slots overwritten as
    they go), on a damaged, cut recording: each reads exactly what a lone reader does."""
    bad = damaged(tmp_path)
    with RecordingWriter(tmp_path / "big.mcap", chunk_size=4000) as w:   # and one past the ring
        for k in range(4000):
            w.write_iv(f"piezo/s/a{k % 3}/iv", bytes([k % 251]) * 300, T0 + k, T0 + k)
    ctx = multiprocessing.get_context("fork")
    for path in (bad, tmp_path / "big.mcap"):
        plain = read(path)
        share = ChunkShare([path], workers=3, slots=3)
        assert share.enabled and share.chunks(0) > 9
        pipes, procs = [], []
        for k in range(3):
            a, b = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker_read, args=(b, path, share, k))
            p.start()
            b.close()
            pipes.append(a)
            procs.append(p)
        results = [a.recv() for a in pipes]
        for p in procs:
            p.join(timeout=30)
            assert p.exitcode == 0
        for got, _taken, _missed in results:
            assert got == plain
        share.close()


@pytest.mark.parametrize("max_bytes", [0, 1 << 14])
def test_chunks_too_big_for_the_memory_bound_are_not_shared(tmp_path, max_bytes):
    path = tmp_path / "rec.mcap"
    our_file(path, count=900, chunk_size=5000)
    share = ChunkShare([path], workers=2, max_bytes=max_bytes)
    assert not share.enabled and share.reader(0, 0) is None
    assert ChunkShare([path], workers=1).reader(0, 0) is None   # one worker: nothing to share with
