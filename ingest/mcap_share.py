"""Each chunk of a recording inflated once among forensics' worker processes.

``piezowatch forensics --jobs N`` deals the actuators among N forked workers,
and every worker walks every chunk: an MCAP chunk holds all actuators'
messages. Inflating a chunk (zstd) is half of what reading a recording costs
(0.155 of 0.294 s for the bench recording, its CRC another 0.032), and N
workers did it N times. With a :class:`ChunkShare` the workers leave each
chunk they inflate (and verify against its CRC) in a ring of slots in memory
they share (an anonymous shared mapping made before they fork), with an
XXH3-64 hash of it, and a worker reaching a chunk already there copies it out
of its slot and checks the copy against that hash instead of inflating it.
(XXH3 is the check of a copy: 26 us per MB here, where the chunk's CRC32 again
took 309; it tells a copy torn by a writer as surely, and the chunk was
checked against the file's CRC when it was inflated.)

* a worker claims the chunks a few past where it reads (``ahead``) that no
  other worker has claimed (a flag per chunk and worker in a second shared
  mapping, each written by its worker only), inflates and publishes them: no
  chunk is the work of a given worker, so the one ahead inflates what it
  reaches first, and one that falls behind (its actuators cost more, or the
  host gave its core less time) reads at the cost of copies and catches up;
  workers in step share the inflating as they reach the chunks;
* a worker reaching a chunk another is still inflating waits for it (at most
  ``wait_s``), which takes less than inflating it again.

Each chunk k used to be worker ``k mod N``'s, inflated by it ahead and by any
worker that found it missing: the worker ahead re-inflated chunks the other
was still inflating. The bench recording's 83 chunks, two workers: 83
inflations in 4 of 6 fresh runs and 93 in the other 2 (the slowest two), 85
to 124 over 4 runs in one warm process; with the claims 83 in 5 of 6 fresh
runs and 85 in one (two claims at the same instant).

A chunk not yet (or no longer) in its slot and claimed by no one, or whose
copy fails its hash, is inflated by the worker that wants it, exactly as
without sharing. Two workers claiming a chunk at the same instant may both
inflate it (the claims are plain stores, not atomic: the lower worker number
wins when each sees the other's flag, and at worst both go on): it costs
time, never data. A slow or dead worker costs the others time (a wait of at
most ``wait_s`` per chunk it left claimed), never data, and every worker
reads exactly what the file holds (its own walk of the file still decides
what is a chunk, damaged or cut short; the counts are its own).

Shared: compressed chunks that carry a CRC (an uncompressed chunk's inflation
is a copy; without a CRC a copy could not be checked). The chunk map comes
from a skim of the top-level record headers before the fork (one ``pread``
per record); the skim stops at the first record that does not parse (a
damaged file's later chunks are read as without sharing) or at the first
top-level message (an unchunked file has nothing to share).

>>> import os, tempfile
>>> from piezowatch.ingest.mcap_io import RecordingWriter, read_messages
>>> path = os.path.join(tempfile.mkdtemp(), "rec.mcap")
>>> with RecordingWriter(path, chunk_size=4096) as w:
...     for k in range(40):
...         w.write_iv("piezo/s/a/iv", os.urandom(900), k, k)
>>> share = ChunkShare([path], workers=2)
>>> share.chunks(0) > 4
True
>>> one = share.reader(0, worker=1)       # worker 1 reads first: it inflates and publishes every chunk
>>> _ = list(read_messages(path, share=one))
>>> zero = share.reader(0, worker=0)      # worker 0, behind it, finds each in its slot
>>> [m.data for m in read_messages(path, share=zero)] == [m.data for m in read_messages(path)]
True
>>> zero.taken == share.chunks(0), zero.missed
(True, 0)
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from typing import Iterator

from mcap.opcode import Opcode
from xxhash import xxh3_64_intdigest

from piezowatch.ingest.mcap_io import _CHUNK_HEAD, _KNOWN_OPCODES, _REC, MAGIC, _plausible_chunk

# Key of the chunk held ((file << 32 | ordinal) + 1; 0 while written), its size, its XXH3-64.
_SLOT_HEAD = struct.Struct("<QQQ")
_SKIM_MAX_RECORDS = 1 << 20         # bound on the skim of a file of tiny top-level records
# A worker's claim of a chunk: none, inflating it, done (published, or found damaged: then each
# reader inflates and counts it itself).
_FREE, _INFLATING, _DONE = 0, 1, 2


def skim_chunks(path: str | os.PathLike) -> list[tuple[int, int, int]]:
    """(file offset, record length, uncompressed size) of the shareable chunks of ``path``
    (compressed, with a CRC), in file order, up to the first record that does not parse,
    the first top-level message or the end of the data section; [] when unreadable."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return []
    found: list[tuple[int, int, int]] = []
    try:
        size = os.fstat(fd).st_size
        if os.pread(fd, 8, 0) != MAGIC:
            return []
        pos = 8
        for _ in range(_SKIM_MAX_RECORDS):
            head = os.pread(fd, 9 + 53, pos)   # the record header and, for a chunk, its fixed fields
            if len(head) < 9:
                break
            op, length = _REC.unpack_from(head, 0)
            if (op not in _KNOWN_OPCODES and op < 0x80) or pos + 9 + length > size:
                break
            if op == Opcode.CHUNK:
                if not _plausible_chunk(head, 0, pos, size):
                    break
                _start, _end, usize, crc, clen = _CHUNK_HEAD.unpack_from(head, 9)
                if clen and crc:
                    found.append((pos, length, usize))
            elif op in (Opcode.MESSAGE, Opcode.DATA_END, Opcode.FOOTER):
                break
            pos += 9 + length
    except OSError:
        pass
    finally:
        os.close(fd)
    return found


class ChunkShare:
    """The chunk maps of ``paths``, the shared slots and claims, for ``workers`` processes; made
    before they fork (the mappings are inherited, shared). ``slots`` per worker, at most
    ``max_bytes`` in all (fewer slots for big chunks; none, so no sharing, when not even 3
    fit); each worker claims and inflates the chunks up to ``ahead`` past where it reads that
    no other has claimed, and waits at most ``wait_s`` for one another is inflating."""

    def __init__(self, paths: list[str | os.PathLike], workers: int, *, slots: int = 8, ahead: int = 3,
                 max_bytes: int = 64 << 20, wait_s: float = 0.02):
        self.workers, self.ahead, self.wait_s = workers, ahead, wait_s
        self._maps = [skim_chunks(p) for p in paths]
        biggest = max((c[2] for m in self._maps for c in m), default=0)
        self.slot_bytes = _SLOT_HEAD.size + biggest
        self.slots = min(slots, max_bytes // (max(workers, 1) * self.slot_bytes)) if biggest else 0
        # Claims: one byte per chunk and worker, the files' rows one after the other.
        self._claim0 = [0]
        for m in self._maps:
            self._claim0.append(self._claim0[-1] + len(m) * workers)
        self._mm = self._claims = None
        if workers > 1 and self.slots >= 3:
            try:   # MAP_SHARED | MAP_ANONYMOUS, both
                self._mm = mmap.mmap(-1, workers * self.slots * self.slot_bytes)
                self._claims = mmap.mmap(-1, max(self._claim0[-1], 1))
            except OSError:   # no memory for it: each worker inflates every chunk, as without sharing
                self.close()

    @property
    def enabled(self) -> bool:
        return self._mm is not None

    def chunks(self, file_index: int) -> int:
        """How many chunks of file ``file_index`` are shared."""
        return len(self._maps[file_index])

    def reader(self, file_index: int, worker: int) -> "FileShare | None":
        """Worker ``worker``'s view of file ``file_index`` (state of one walk of it), or None."""
        if self._mm is None or not self._maps[file_index]:
            return None
        return FileShare(self, file_index, worker)

    def close(self) -> None:
        for mm in (self._mm, self._claims):
            if mm is not None:
                mm.close()
        self._mm = self._claims = None


class FileShare:
    """One worker's walk of one file: the chunks to inflate ahead, the claims and the slots.
    Counts: ``taken`` (chunks reached found in their slot, ``waited`` of them once another
    worker had inflated them), ``missed`` (reached, not to be had: inflated here) and
    ``inflated`` (here, ahead or missed)."""

    def __init__(self, share: ChunkShare, file_index: int, worker: int):
        self._share = share
        self._chunks = share._maps[file_index]
        self._ordinal = {c[0]: k for k, c in enumerate(self._chunks)}
        self._key0 = (file_index << 32) + 1
        self._worker = worker
        self._claim0 = share._claim0[file_index]
        self._next = 0                            # the first chunk due() has not yet offered
        self.taken = self.missed = self.waited = self.inflated = 0
        self._copy = bytearray(share.slot_bytes)  # one buffer for every copy out of a slot, reused

    def ordinal(self, offset: int) -> int | None:
        """The shared chunk whose record starts at ``offset``, or None."""
        return self._ordinal.get(offset)

    def due(self, ordinal: int) -> Iterator[tuple[int, int, int]]:
        """(ordinal, file offset, record length) of the chunks to claim (:meth:`claim`) and
        inflate now, the walk being at chunk ``ordinal``: it and those up to ``ahead`` past it,
        each once."""
        last = min(ordinal + self._share.ahead, len(self._chunks) - 1)
        while self._next <= last:
            k = self._next
            self._next += 1
            yield k, self._chunks[k][0], self._chunks[k][1]

    def _others(self, ordinal: int) -> tuple[bytes, bytes]:
        """The other workers' claims of chunk ``ordinal``: (those of lower numbers, higher)."""
        n, w = self._share.workers, self._worker
        at = self._claim0 + ordinal * n
        row = self._share._claims[at:at + n]
        return row[:w], row[w + 1:]

    def _mark(self, ordinal: int, state: int) -> None:
        """This worker's claim of chunk ``ordinal`` (only this worker writes it)."""
        self._share._claims[self._claim0 + ordinal * self._share.workers + self._worker] = state

    def claim(self, ordinal: int) -> bool:
        """Claim chunk ``ordinal`` to inflate it ahead: False (nothing claimed) when another
        worker is inflating it or has done so, or claimed it at the same instant with a lower
        worker number."""
        lower, higher = self._others(ordinal)
        if any(lower) or any(higher):
            return False
        self._mark(ordinal, _INFLATING)
        if _INFLATING in self._others(ordinal)[0]:   # one claiming it at the same instant: the lower wins
            self._mark(ordinal, _FREE)
            return False
        return True

    def finish(self, ordinal: int, raw: bytes | None) -> None:
        """Chunk ``ordinal``, inflated here: published for the others (None: damaged, not
        published), and this worker's claim of it done."""
        self.inflated += 1
        if raw is not None:
            self.publish(ordinal, raw)
        self.release(ordinal)

    def release(self, ordinal: int) -> None:
        """This worker's claim of chunk ``ordinal`` done (inflated, or not to be: the file ends
        in its record): no one waits for it here."""
        self._mark(ordinal, _DONE)

    def wait(self, ordinal: int) -> bool:
        """Wait while another worker inflates chunk ``ordinal``, at most ``wait_s``; whether
        it is in its slot now."""
        deadline = time.monotonic() + self._share.wait_s
        while not self.has(ordinal):
            if _INFLATING not in b"".join(self._others(ordinal)) or time.monotonic() > deadline:
                return False
            time.sleep(50e-6)
        return True

    def _slot(self, ordinal: int) -> int:
        sh = self._share
        return (ordinal % (sh.workers * sh.slots)) * sh.slot_bytes

    def has(self, ordinal: int) -> bool:
        """Whether chunk ``ordinal`` is in its slot (published by a worker that got there first)."""
        mm = self._share._mm
        return mm is not None and _SLOT_HEAD.unpack_from(mm, self._slot(ordinal))[0] == self._key0 + ordinal

    def publish(self, ordinal: int, raw: bytes) -> None:
        """Leave chunk ``ordinal``, inflated and verified here, in its slot for the others;
        not over a later chunk of this file (a worker ahead put it there)."""
        mm, at = self._share._mm, self._slot(ordinal)
        key = self._key0 + ordinal
        if mm is None or _SLOT_HEAD.size + len(raw) > self._share.slot_bytes:
            return
        held = _SLOT_HEAD.unpack_from(mm, at)[0]
        if held >> 32 == key >> 32 and held >= key:
            return
        _SLOT_HEAD.pack_into(mm, at, 0, 0, 0)     # being written: no reader takes it meanwhile
        mm[at + _SLOT_HEAD.size:at + _SLOT_HEAD.size + len(raw)] = raw
        _SLOT_HEAD.pack_into(mm, at, key, len(raw), xxh3_64_intdigest(raw))

    def take(self, ordinal: int, usize: int) -> memoryview | None:
        """Chunk ``ordinal`` (``usize`` bytes inflated, as this walk read its record) copied out
        of its slot, or None (not there, overwritten, or the copy does not match the hash
        published with it): then the caller inflates it. The copy is a view of one buffer of
        this walk's, overwritten by the next take: a fresh megabyte per chunk cost its page
        faults, more than the copy itself. Not counted (:meth:`reached` counts)."""
        mm, at = self._share._mm, self._slot(ordinal)
        key = self._key0 + ordinal
        got = None
        held_key, held_size, digest = _SLOT_HEAD.unpack_from(mm, at) if mm is not None else (0, 0, 0)
        if held_key == key and held_size == usize:
            raw = memoryview(self._copy)[:usize]
            with memoryview(mm) as whole, whole[at + _SLOT_HEAD.size:at + _SLOT_HEAD.size + usize] as held:
                raw[:] = held
            # Still the same chunk after the copy (not being overwritten), and the copy is what
            # its writer published: a writer starting over the slot meanwhile zeroed its key
            # first, and one that finished wrote another hash.
            if _SLOT_HEAD.unpack_from(mm, at)[0] == key and xxh3_64_intdigest(raw) == digest:
                got = raw
            else:
                raw.release()
        return got

    def reached(self, ordinal: int, usize: int) -> memoryview | None:
        """Chunk ``ordinal`` (not inflated here ahead), reached by the walk: taken from its slot,
        waited for when another worker is inflating it, or None (counted in ``missed``): the
        caller inflates it, claimed for it here, and hands it to :meth:`finish`."""
        raw = self.take(ordinal, usize)
        if raw is None and self.wait(ordinal):
            self.waited += 1
            raw = self.take(ordinal, usize)
        if raw is None:
            self.missed += 1
            self._mark(ordinal, _INFLATING)
        else:
            self.taken += 1
        return raw
