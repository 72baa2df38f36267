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

* chunk k is worker ``k mod N``'s: each worker inflates its own a few chunks
  ahead of where it reads (``ahead``), so that workers reading in step share
  the work evenly;
* a worker that finds a chunk not there inflates it itself and leaves it for
  the workers behind it, so one that falls behind (its actuators cost more,
  or the host gave its core less time) reads at the cost of copies and
  catches up.

Nothing waits: a chunk not yet (or no longer) in its slot, or whose copy fails
its hash, is inflated by the worker that wants it, exactly as without sharing.
A slow or dead worker costs the others time, never data, and every worker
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
from typing import Iterator

from mcap.opcode import Opcode
from xxhash import xxh3_64_intdigest

from piezowatch.ingest.mcap_io import _CHUNK_HEAD, _KNOWN_OPCODES, _REC, MAGIC, _plausible_chunk

# Key of the chunk held ((file << 32 | ordinal) + 1; 0 while written), its size, its XXH3-64.
_SLOT_HEAD = struct.Struct("<QQQ")
_SKIM_MAX_RECORDS = 1 << 20         # bound on the skim of a file of tiny top-level records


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
    """The chunk maps of ``paths`` and the shared slots, for ``workers`` processes; made before
    they fork (the mapping is inherited, shared). ``slots`` per worker, at most ``max_bytes`` in
    all (fewer slots for big chunks; none, so no sharing, when not even 3 fit); each worker
    inflates its own chunks up to ``ahead`` of them past where it reads."""

    def __init__(self, paths: list[str | os.PathLike], workers: int, *, slots: int = 8, ahead: int = 2,
                 max_bytes: int = 64 << 20):
        self.workers, self.ahead = workers, ahead
        self._maps = [skim_chunks(p) for p in paths]
        biggest = max((c[2] for m in self._maps for c in m), default=0)
        self.slot_bytes = _SLOT_HEAD.size + biggest
        self.slots = min(slots, max_bytes // (max(workers, 1) * self.slot_bytes)) if biggest else 0
        self._mm = None
        if workers > 1 and self.slots >= 3:
            try:
                self._mm = mmap.mmap(-1, workers * self.slots * self.slot_bytes)   # MAP_SHARED | MAP_ANONYMOUS
            except OSError:   # no memory for it: each worker inflates every chunk, as without sharing
                self._mm = None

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
        if self._mm is not None:
            self._mm.close()
            self._mm = None


class FileShare:
    """One worker's walk of one file: which chunks are whose, the ones to inflate ahead, and
    the slots. ``taken`` / ``missed``: others' chunks found in their slot / inflated here."""

    def __init__(self, share: ChunkShare, file_index: int, worker: int):
        self._share = share
        self._chunks = share._maps[file_index]
        self._ordinal = {c[0]: k for k, c in enumerate(self._chunks)}
        self._key0 = (file_index << 32) + 1
        self._next = worker                       # this worker's next chunk not yet inflated ahead
        self.taken = self.missed = 0
        self._copy = bytearray(share.slot_bytes)  # one buffer for every copy out of a slot, reused

    def ordinal(self, offset: int) -> int | None:
        """The shared chunk whose record starts at ``offset``, or None."""
        return self._ordinal.get(offset)

    def due(self, ordinal: int) -> Iterator[tuple[int, int, int]]:
        """(ordinal, file offset, record length) of this worker's chunks to inflate now, the
        walk being at chunk ``ordinal``: those up to ``ahead`` of its own past it, once each."""
        n = self._share.workers
        last = min(ordinal + self._share.ahead * n, len(self._chunks) - 1)
        while self._next <= last:
            k = self._next
            self._next += n
            yield k, self._chunks[k][0], self._chunks[k][1]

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
        faults, more than the copy itself."""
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
        if got is None:
            self.missed += 1
        else:
            self.taken += 1
        return got
