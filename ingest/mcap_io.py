"""MCAP recordings: writer and a streaming, damage-tolerant reader (docs/contract.md: Recordings).

One channel per key expression, topic ``"/" + key``; IV frames use message
encoding ``pziv1``, everything else ``json``; no schemas (schema id 0);
``log_time`` is the frame's ``t0_ns``, ``publish_time`` when it was received.

Writer (:class:`RecordingWriter`): chunked, zstd-compressed (lz4 or none on
request), with message indexes and a full summary (channels, statistics, chunk
indexes, summary offsets), so ``mcap`` tools and the ``mcap`` library read it.
Channel records are written in the data section *outside* the chunks, before
the first chunk that uses them: a damaged chunk then never takes the channel
definitions of later chunks with it.

Reader (:func:`read_messages`, :func:`read_many`): streams records from the
start of the file in bounded memory (one chunk at a time, never the summary),
and survives damage instead of raising:

* cut short anywhere: everything up to the last complete record (for chunked
  files, the last complete chunk) is returned, ``cut_short=True``;
* a chunk whose CRC, decompression or size is wrong: skipped whole, counted
  in ``corrupt_records``; a record inside an uncompressed, CRC-less chunk that
  does not parse ends that chunk, counted;
* a message on a channel never defined: skipped, counted;
* a top-level record with an impossible opcode or length: counted, and the
  reader scans forward for the next plausible Chunk record (its header fields
  must agree with each other) and goes on from there;
* not MCAP at all, or unreadable: ``error`` set, no messages.

The ``mcap`` library supplies the format constants; its own ``StreamReader``
raises on truncation, hence the small record parser here.

>>> import os, tempfile
>>> path = os.path.join(tempfile.mkdtemp(), "rec.mcap")
>>> with RecordingWriter(path) as w:
...     w.write_json("piezo/s1/a1/meta", {"actuator": "a1"}, 5, 6)
...     w.write_iv("piezo/s1/a1/iv", b"PZIV...", 10, 11)
>>> rep = ReadReport(path)
>>> [(m.key, m.encoding, m.log_time_ns, m.data) for m in read_messages(path, rep)]
[('piezo/s1/a1/meta', 'json', 5, b'{"actuator":"a1"}'), ('piezo/s1/a1/iv', 'pziv1', 10, b'PZIV...')]
>>> rep.messages, rep.corrupt_records, rep.cut_short, rep.error
(2, 0, False, None)
>>> with open(path, "r+b") as f:
...     _ = f.truncate(os.path.getsize(path) - 40)
>>> rep = ReadReport(path)
>>> len(list(read_messages(path, rep))), rep.cut_short
(2, True)
"""

from __future__ import annotations

import glob
import heapq
import json
import os
import struct
import sys
import zlib
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Iterator, NamedTuple

from mcap.opcode import Opcode
from mcap.writer import MCAP0_MAGIC as MAGIC

try:
    import zstandard
except ImportError:  # the mcap wheel depends on it, but stay usable without
    zstandard = None
try:
    import lz4.frame as lz4frame
except ImportError:
    lz4frame = None

IV_ENCODING = "pziv1"
JSON_ENCODING = "json"
LIBRARY = "piezowatch"

_REC = struct.Struct("<BQ")                # opcode, record length
_MSG = struct.Struct("<BQHIQQ")            # message record header: 31 bytes
_MSG_HEAD = 22                             # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")      # start, end, uncompressed size, crc, compression length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_BYTES = 9 + 20
_KNOWN_OPCODES = frozenset(int(o) for o in Opcode)
_BLOCK = 1 << 18                           # read granularity of the top-level parser
_MAX_CHUNK = 1 << 31                       # refuse to inflate a chunk claiming more than 2 GiB
_NATIVE_LE_Q = sys.byteorder == "little" and array("Q").itemsize == 8


# --------------------------------------------------------------------------- writer


def _str(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def _record(opcode: int, body: bytes) -> bytes:
    return _REC.pack(opcode, len(body)) + body


def _compression(name: str | None) -> str:
    if name is None:
        name = "zstd" if zstandard is not None else ("lz4" if lz4frame is not None else "")
    name = {"none": ""}.get(name, name)
    if name == "zstd" and zstandard is None or name == "lz4" and lz4frame is None:
        raise ValueError(f"compression {name!r} is not available")
    if name not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown compression {name!r} (zstd, lz4 or none)")
    return name


class RecordingWriter:
    """Write an MCAP recording; a context manager (``close()`` writes the summary).

    Parameters: ``path``; ``chunk_size`` (bytes of records per chunk before it
    is compressed and written; a chunk is the unit lost to damage and the unit
    buffered in memory); ``compression`` (``"zstd"``, ``"lz4"``, ``"none"``,
    default the best available). ``flush()`` writes the chunk in progress, so
    a crash loses at most what came after the last flush (the reader reads
    such a file up to there and says ``cut_short``). Times outside MCAP's u64
    range (a clock before 1970) are clamped into it; the frame bytes keep the
    true ``t0_ns``. Not thread-safe: one writer per thread or a lock.
    """

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = 1 << 20,
                 compression: str | None = None):
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.compression = _compression(compression)
        self._zstd = zstandard.ZstdCompressor(level=3) if self.compression == "zstd" else None
        self._f: IO[bytes] | None = open(self.path, "wb")
        self._channels: dict[str, tuple[int, str]] = {}     # key -> (id, encoding)
        self._channel_records: list[bytes] = []
        self._seq: dict[int, int] = {}
        self._counts: dict[int, int] = {}
        self._chunk = bytearray()
        self._index: dict[int, array] = {}                   # channel id -> [t, offset, t, offset...]
        self._chunk_start = self._chunk_end = 0
        self._chunk_indexes: list[bytes] = []
        self._start_ns: int | None = None
        self._end_ns = 0
        self.messages = 0
        self._f.write(MAGIC)
        self._f.write(_record(Opcode.HEADER, _str("") + _str(LIBRARY)))
        self._flushed_at = self._f.tell()   # file length at the last flush: what abandon() keeps
        self._flushed_messages = 0

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _channel(self, key: str, encoding: str) -> int:
        found = self._channels.get(key)
        if found is not None:
            if found[1] != encoding:
                raise ValueError(f"key {key!r} already recorded as {found[1]!r}, not {encoding!r}")
            return found[0]
        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError("more than 65535 channels in one recording")
        rec = _record(Opcode.CHANNEL, _U16.pack(cid) + _U16.pack(0) + _str("/" + key)
                      + _str(encoding) + _U32.pack(0))
        self._channels[key] = (cid, encoding)
        self._channel_records.append(rec)
        self._seq[cid] = 0
        self._counts[cid] = 0
        # Outside the chunks and before the chunk in progress (not yet written).
        self._f.write(rec)
        return cid

    def write(self, key_expr: str, encoding: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Record one message on the channel of ``key_expr`` (created on first use)."""
        if self._f is None:
            raise ValueError("recording is closed")
        cid = self._channel(key_expr, encoding)
        seq = self._seq[cid]
        try:
            head = _MSG.pack(Opcode.MESSAGE, _MSG_HEAD + len(data), cid, seq, log_time_ns, publish_time_ns)
        except struct.error:
            # MCAP times are u64: a driver clock before 1970 must not stop the recording;
            # the frame itself keeps its true t0_ns.
            log_time_ns = min(max(int(log_time_ns), 0), 2**64 - 1)
            publish_time_ns = min(max(int(publish_time_ns), 0), 2**64 - 1)
            head = _MSG.pack(Opcode.MESSAGE, _MSG_HEAD + len(data), cid, seq, log_time_ns, publish_time_ns)
        self._seq[cid] = (seq + 1) & 0xFFFFFFFF
        self._counts[cid] += 1
        chunk = self._chunk
        if not chunk:
            self._chunk_start = self._chunk_end = log_time_ns
        elif log_time_ns < self._chunk_start:
            self._chunk_start = log_time_ns
        if log_time_ns > self._chunk_end:
            self._chunk_end = log_time_ns
        idx = self._index.get(cid)
        if idx is None:
            idx = self._index[cid] = array("Q")
        idx.append(log_time_ns)
        idx.append(len(chunk))
        chunk += head
        chunk += data
        self.messages += 1
        if len(chunk) >= self.chunk_size:
            self._write_chunk()

    def write_iv(self, key_expr: str, frame_bytes: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Record one PZIV frame as received (``log_time_ns`` = its ``t0_ns``)."""
        self.write(key_expr, IV_ENCODING, frame_bytes, log_time_ns, publish_time_ns)

    def write_json(self, key_expr: str, obj: Any, log_time_ns: int, publish_time_ns: int) -> None:
        """Record a JSON message; ``obj`` is serialised compactly, ``bytes``/``str`` are taken as is."""
        if isinstance(obj, (bytes, bytearray, memoryview)):
            data = bytes(obj)
        elif isinstance(obj, str):
            data = obj.encode()
        else:
            data = json.dumps(obj, separators=(",", ":")).encode()
        self.write(key_expr, JSON_ENCODING, data, log_time_ns, publish_time_ns)

    def _write_chunk(self) -> None:
        raw = bytes(self._chunk)
        if not raw:
            return
        if self.compression == "zstd":
            data = self._zstd.compress(raw)
        elif self.compression == "lz4":
            data = lz4frame.compress(raw)
        else:
            data = raw
        f = self._f
        start = f.tell()
        body = (_CHUNK_HEAD.pack(self._chunk_start, self._chunk_end, len(raw), zlib.crc32(raw),
                                 len(self.compression)) + self.compression.encode()
                + _U64.pack(len(data)))
        f.write(_REC.pack(Opcode.CHUNK, len(body) + len(data)))
        f.write(body)
        f.write(data)
        chunk_length = f.tell() - start
        index_start = f.tell()
        offsets = []
        for cid, idx in self._index.items():
            offsets.append(_U16.pack(cid) + _U64.pack(f.tell()))
            entries = idx.tobytes() if _NATIVE_LE_Q else struct.pack(f"<{len(idx)}Q", *idx)
            f.write(_record(Opcode.MESSAGE_INDEX, _U16.pack(cid) + _U32.pack(len(entries)) + entries))
        index_length = f.tell() - index_start
        offs = b"".join(offsets)
        self._chunk_indexes.append(_record(Opcode.CHUNK_INDEX, struct.pack(
            "<QQQQ", self._chunk_start, self._chunk_end, start, chunk_length)
            + _U32.pack(len(offs)) + offs + _U64.pack(index_length) + _str(self.compression)
            + _U64.pack(len(data)) + _U64.pack(len(raw))))
        if self._start_ns is None or self._chunk_start < self._start_ns:
            self._start_ns = self._chunk_start
        self._end_ns = max(self._end_ns, self._chunk_end)
        self._chunk = bytearray()
        self._index = {}

    def flush(self, fsync: bool = False) -> None:
        """Write the chunk in progress and flush the file (and fsync it when asked)."""
        if self._f is not None:
            self._write_chunk()
            self._f.flush()
            if fsync:
                os.fsync(self._f.fileno())
            self._flushed_at = self._f.tell()
            self._flushed_messages = self.messages

    @property
    def unflushed_messages(self) -> int:
        """Messages written since the last :meth:`flush`: what a crash now would lose."""
        return self.messages - self._flushed_messages

    def abandon(self) -> int:
        """Give the file up after a write failed (a full disk): cut it back to its last flush,
        so it ends in a complete chunk (readable, without a summary, as after a crash), and
        close it. Returns the messages lost (those since the last flush). Never raises."""
        f, self._f = self._f, None
        if f is None:
            return 0
        try:
            f.close()        # may fail again flushing its buffer; what it wrote is cut below
        except OSError:
            pass
        try:
            fd = os.open(self.path, os.O_WRONLY)
            try:
                os.ftruncate(fd, self._flushed_at)
            finally:
                os.close(fd)
        except OSError:
            pass             # the reader still resynchronises past a torn record
        return self.messages - self._flushed_messages

    def close(self) -> None:
        """Write the last chunk, DataEnd, the summary, the footer; close the file."""
        f = self._f
        if f is None:
            return
        try:
            self._write_chunk()
            f.write(_record(Opcode.DATA_END, _U32.pack(0)))
            summary_start = f.tell()
            groups: list[tuple[int, bytes]] = []
            if self._channel_records:
                groups.append((Opcode.CHANNEL, b"".join(self._channel_records)))
            counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in self._counts.items())
            stats = (_U64.pack(self.messages) + _U16.pack(0) + _U32.pack(len(self._channels))
                     + struct.pack("<III", 0, 0, len(self._chunk_indexes))
                     + _U64.pack(self._start_ns or 0) + _U64.pack(self._end_ns)
                     + _U32.pack(len(counts)) + counts)
            groups.append((Opcode.STATISTICS, _record(Opcode.STATISTICS, stats)))
            if self._chunk_indexes:
                groups.append((Opcode.CHUNK_INDEX, b"".join(self._chunk_indexes)))
            summary = bytearray()
            offsets = bytearray()
            for opcode, blob in groups:
                offsets += _record(Opcode.SUMMARY_OFFSET, struct.pack(
                    "<BQQ", opcode, summary_start + len(summary), len(blob)))
                summary += blob
            summary_offset_start = summary_start + len(summary)
            summary += offsets
            footer_head = _REC.pack(Opcode.FOOTER, 20) + _U64.pack(summary_start) + _U64.pack(summary_offset_start)
            crc = zlib.crc32(footer_head, zlib.crc32(summary))
            f.write(summary)
            f.write(footer_head + _U32.pack(crc))
            f.write(MAGIC)
        finally:
            self._f = None
            f.close()


# --------------------------------------------------------------------------- inputs


def expand_inputs(paths: Iterable[str | os.PathLike]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Resolve files, globs and folders (recursively ``*.mcap``) to MCAP files.

    Returns ``(files, problems)``: ``files`` sorted and de-duplicated (by
    resolved path), ``problems`` a list of ``(input, reason)`` for every input
    that matched nothing, so the caller reports it instead of losing it.

    >>> files, problems = expand_inputs(["/nonexistent/*.mcap"])
    >>> files, problems
    ([], [('/nonexistent/*.mcap', 'no file matches this pattern')])
    """
    found: dict[Path, Path] = {}
    problems: list[tuple[str, str]] = []

    def add(p: Path) -> None:
        found.setdefault(p.resolve(), p)

    for raw in paths:
        text = os.fspath(raw)
        p = Path(text)
        if p.is_dir():
            hits = [q for q in p.rglob("*") if q.is_file() and q.suffix.lower() == ".mcap"]
            if not hits:
                problems.append((text, "folder holds no .mcap file"))
            for q in hits:
                add(q)
        elif p.is_file():
            add(p)  # named explicitly: read it whatever its suffix
        elif glob.has_magic(text):
            hits = [Path(h) for h in glob.glob(text, recursive=True)]
            files = [h for h in hits if h.is_file()]
            for d in (h for h in hits if h.is_dir()):
                files += [q for q in d.rglob("*") if q.is_file() and q.suffix.lower() == ".mcap"]
            if not files:
                problems.append((text, "no file matches this pattern"))
            for q in files:
                add(q)
        elif p.exists():
            problems.append((text, "not a regular file or folder"))
        else:
            problems.append((text, "no such file or folder"))
    return sorted(found.values(), key=lambda q: str(q)), problems


# --------------------------------------------------------------------------- reader


class Message(NamedTuple):
    """One recorded message; ``key`` is the topic without its leading ``/``."""

    topic: str
    key: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class ReadReport:
    """What reading one file found. Filled in while :func:`read_messages` runs."""

    path: str = ""
    messages: int = 0
    corrupt_records: int = 0
    cut_short: bool = False
    error: str | None = None
    bytes_read: int = 0
    chunks: int = 0

    @property
    def ok(self) -> bool:
        """Read completely: not cut short, nothing corrupt, no error."""
        return not self.cut_short and self.corrupt_records == 0 and self.error is None

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "messages": self.messages, "corrupt_records": self.corrupt_records,
                "cut_short": self.cut_short, "error": self.error, "bytes_read": self.bytes_read,
                "chunks": self.chunks}


_new_message = tuple.__new__  # skips NamedTuple's Python-level __new__: this is the per-message hot path


def _parse_channel(buf: bytes, body: int, end: int) -> tuple[int, str, str]:
    """(id, topic, encoding) of a Channel record body; raises on a malformed one."""
    cid, _schema = struct.unpack_from("<HH", buf, body)
    p = body + 4
    (n,) = _U32.unpack_from(buf, p)
    topic = str(buf[p + 4:p + 4 + n], "utf-8")   # str(): buf may be a memoryview
    p += 4 + n
    (n,) = _U32.unpack_from(buf, p)
    encoding = str(buf[p + 4:p + 4 + n], "utf-8")
    p += 4 + n
    (n,) = _U32.unpack_from(buf, p)
    if p + 4 + n > end:
        raise ValueError("channel record longer than its length")
    return cid, topic, encoding


# A channel whose messages the caller does not want (``want``): counted, never copied out.
_UNWANTED = ("", "", "")


class _Channels(dict):
    """channel id -> (topic, key, encoding) (or :data:`_UNWANTED`), with the summary as a last resort.

    Writers that put Channel records inside chunks (the ``mcap`` library does)
    lose them with a damaged chunk; the summary repeats them. It is consulted
    once, only when a message names an unknown channel, with ``pread`` so the
    streaming read is not disturbed.
    """

    def __init__(self, fd: int | None = None, size: int = 0, want: Callable[[str], bool] | None = None):
        super().__init__()
        self._fd, self._size, self._want = fd, size, want

    def define(self, buf: bytes, body: int, end: int, replace: bool = True) -> None:
        cid, topic, encoding = _parse_channel(buf, body, end)
        if replace or cid not in self:
            key = topic[1:] if topic.startswith("/") else topic
            self[cid] = (topic, key, encoding) if self._want is None or self._want(key) else _UNWANTED

    def missing(self, cid: int) -> tuple[str, str, str] | None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                self._from_summary(fd)
            except (OSError, struct.error, ValueError, UnicodeDecodeError):
                pass  # no usable summary: the message stays unknown and counted
        return self.get(cid)

    def _from_summary(self, fd: int) -> None:
        footer_at = self._size - 8 - _FOOTER_BYTES
        tail = os.pread(fd, _FOOTER_BYTES + 8, footer_at)
        if len(tail) != _FOOTER_BYTES + 8 or tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
            return
        (pos,) = _U64.unpack_from(tail, 9)
        if not 8 < pos < footer_at:
            return
        while pos + 9 <= footer_at:
            op, length = _REC.unpack_from(os.pread(fd, 9, pos), 0)
            if pos + 9 + length > footer_at:
                return
            if op == Opcode.CHANNEL and length < 1 << 20:
                body = os.pread(fd, length, pos + 9)
                self.define(body, 0, length, replace=False)
            pos += 9 + length


def _records(buf: bytes, pos: int, end: int, channels: _Channels, report: ReadReport) -> Iterator[Message]:
    """Messages of the records in ``buf[pos:end]`` (a chunk's content or a top-level run); a
    message's bytes are its own copy (``buf`` may be a view of a buffer that is reused)."""
    msg_unpack = _MSG.unpack_from
    own = bytes if isinstance(buf, memoryview) else None
    get = channels.get
    n_msg = 0
    try:
        while pos < end:
            if buf[pos] == 5 and pos + 31 <= end:
                _op, length, cid, _seq, log_t, pub_t = msg_unpack(buf, pos)
                nxt = pos + 9 + length
                if length < _MSG_HEAD or nxt > end:
                    report.corrupt_records += 1
                    return
                ch = get(cid)
                if ch is None:
                    ch = channels.missing(cid)
                if ch is None:
                    report.corrupt_records += 1
                elif ch is _UNWANTED:
                    n_msg += 1                   # read and counted; its bytes are not copied out
                else:
                    n_msg += 1
                    data = buf[pos + 31:nxt]
                    yield _new_message(Message, (ch[0], ch[1], ch[2], log_t, pub_t, data if own is None else own(data)))
                pos = nxt
                continue
            if pos + 9 > end:
                report.corrupt_records += 1
                return
            op, length = _REC.unpack_from(buf, pos)
            nxt = pos + 9 + length
            if nxt > end or (op not in _KNOWN_OPCODES and op < 0x80):
                report.corrupt_records += 1
                return
            if op == Opcode.CHANNEL:
                try:
                    channels.define(buf, pos + 9, nxt)
                except (struct.error, ValueError, UnicodeDecodeError):
                    report.corrupt_records += 1
            pos = nxt
    finally:
        report.messages += n_msg


def _plausible_chunk(head: bytes, i: int, abs_pos: int, size: int) -> bool:
    """Does ``head[i:]`` look like the start of a Chunk record at file offset ``abs_pos``?"""
    if i + 9 + 32 > len(head):
        return False
    op, length = _REC.unpack_from(head, i)
    if op != Opcode.CHUNK or abs_pos + 9 + length > size or length < 40:
        return False
    start, stop, usize, _crc, clen = _CHUNK_HEAD.unpack_from(head, i + 9)
    if clen not in (0, 3, 4) or start > stop or usize > _MAX_CHUNK or i + 41 + clen + 8 > len(head):
        return False
    comp = head[i + 41:i + 41 + clen]
    if comp not in (b"", b"lz4", b"zstd"):
        return False
    (dlen,) = _U64.unpack_from(head, i + 41 + clen)
    return dlen == length - 40 - clen and (clen or dlen == usize)


class _FileReader:
    """Top-level record walk over one open file with a bounded read buffer."""

    def __init__(self, f: IO[bytes], size: int, report: ReadReport, want: Callable[[str], bool] | None = None,
                 share: Any = None):
        self.f, self.size, self.report, self.want = f, size, report, want
        self.buf = b""
        self.base = 0          # file offset of buf[0]
        self.pos = 0           # index into buf
        self._zstd = None
        self.share = share     # a mcap_share.FileShare: chunks inflated once among workers
        self._ahead: dict[int, bytes] = {}   # shared chunks this worker inflated ahead of the walk
        self._record = bytearray()          # a chunk record read ahead (preadv into it, reused)

    def need(self, n: int) -> bool:
        """Make ``n`` bytes from the current position available; False at EOF."""
        avail = len(self.buf) - self.pos
        if avail >= n:
            return True
        left = self.size - (self.base + len(self.buf))  # bytes not yet read
        if avail + left < n:
            return False
        # One buffer of the size needed, filled in place: a chunk is never held twice.
        want = max(n, min(_BLOCK, avail + left))
        new = bytearray(want)
        with memoryview(new) as mv:
            mv[:avail] = memoryview(self.buf)[self.pos:]
            got = avail + (self.f.readinto(mv[avail:]) or 0)
        if got < want:
            del new[got:]
        self.base += self.pos
        self.buf, self.pos = new, 0
        return got >= n

    def seek(self, offset: int) -> None:
        self.f.seek(offset)
        self.buf, self.base, self.pos = b"", offset, 0

    def resync(self, start: int) -> int | None:
        """File offset of the next plausible Chunk record at or after ``start``."""
        p = start
        while p < self.size:
            self.f.seek(p)
            block = self.f.read(_BLOCK + 64)
            i = block.find(b"\x06")
            while 0 <= i < _BLOCK:
                if _plausible_chunk(block, i, p + i, self.size):
                    return p + i
                i = block.find(b"\x06", i + 1)
            p += _BLOCK
        return None

    def inflate(self, comp: bytes, data: bytes, usize: int) -> bytes:
        if comp == b"":
            return data
        if comp == b"zstd":
            if zstandard is None:
                raise ValueError("zstd not available")
            if self._zstd is None:
                self._zstd = zstandard.ZstdDecompressor()
            return self._zstd.decompress(data, max_output_size=usize)
        if comp == b"lz4":
            if lz4frame is None:
                raise ValueError("lz4 not available")
            return lz4frame.decompress(data)
        raise ValueError(f"unknown compression {comp!r}")

    def chunk(self, body: memoryview) -> bytes | None:
        """The verified, inflated records of a Chunk record body; None (counted) when damaged."""
        raw = self._inflated(body)
        if raw is None:
            self.report.corrupt_records += 1
        else:
            self.report.chunks += 1
        return raw

    def _inflated(self, body: memoryview) -> bytes | None:
        """:meth:`chunk`'s answer, not counted."""
        try:
            _start, _stop, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
            comp = bytes(body[32:32 + clen])
            (dlen,) = _U64.unpack_from(body, 32 + clen)
            data = body[40 + clen:40 + clen + dlen]
            if len(data) != dlen or usize > _MAX_CHUNK:
                raise ValueError("chunk lengths disagree")
            # bytes(): a copy for uncompressed chunks, so nothing points into the read buffer
            raw = bytes(self.inflate(comp, data, usize))
            data.release()
            if len(raw) != usize:
                raise ValueError("uncompressed size differs")
        except Exception:  # zstd/lz4 raise their own error types on garbage
            return None
        if crc and zlib.crc32(raw) != crc:
            return None
        return raw

    def shared_chunk(self, ordinal: int) -> bytes | None:
        """Shared chunk ``ordinal`` (its record at the read position, its fixed fields in the
        buffer) without inflating it here when another worker did, or this one did ahead;
        None when it must be read and inflated as any chunk. First the chunks due (this one
        and a few past it) that no other worker has claimed are claimed, inflated and
        published (read with ``preadv``: the walk is not moved)."""
        sh = self.share
        for k, offset, length in sh.due(ordinal):
            if not sh.claim(k):       # another worker inflates it, or did already
                continue
            # Read into one buffer reused for every chunk: a fresh one per chunk cost its page faults.
            if len(self._record) < length:
                self._record = bytearray(length)
            with memoryview(self._record)[:length] as body:
                got = os.preadv(self.f.fileno(), [body], offset + 9)
                raw = self._inflated(body) if got == length else None
            sh.finish(k, raw)         # a damaged one is not published: each reader counts it
            if raw is not None:
                self._ahead[k] = raw
        raw = self._ahead.pop(ordinal, None)
        if raw is None:
            usize = _CHUNK_HEAD.unpack_from(self.buf, self.pos + 9)[2]
            raw = sh.reached(ordinal, usize)
        return raw

    def run(self) -> Iterator[Message]:
        rep = self.report
        channels = _Channels(self.f.fileno(), self.size, self.want)
        if not self.need(8) or self.buf[:8] != MAGIC:
            head = self.buf[:8]
            if len(head) < 8 and MAGIC.startswith(head):
                rep.cut_short = True
                rep.error = f"cut short before the end of the MCAP magic ({self.size} bytes)"
            else:
                rep.error = "not an MCAP file (bad magic)"
            return
        self.pos = 8
        rep.bytes_read = 8
        while True:
            if not self.need(9):
                break  # EOF at a record boundary or inside a record header
            op, length = _REC.unpack_from(self.buf, self.pos)
            at = self.base + self.pos
            if (op not in _KNOWN_OPCODES and op < 0x80) or at + 9 + length > self.size:
                nxt = self.resync(at + 1)
                if nxt is None:
                    if op in _KNOWN_OPCODES and at + 9 + length > self.size:
                        break  # a record running past the end: the file was cut
                    rep.corrupt_records += 1
                    rep.error = f"corrupt record at offset {at}, no later chunk found"
                    break
                rep.corrupt_records += 1
                self.seek(nxt)
                continue
            if op == Opcode.MESSAGE:
                if not self.need(9 + length):
                    break
                yield from _records(bytes(self.buf[self.pos:self.pos + 9 + length]), 0, 9 + length, channels, rep)
            elif op == Opcode.CHUNK:
                self.need(53)
                if not _plausible_chunk(self.buf, self.pos, at, self.size):
                    # Its own fields disagree: the length cannot be trusted either.
                    nxt = self.resync(at + 1)
                    rep.corrupt_records += 1
                    if nxt is None:
                        rep.error = f"corrupt chunk at offset {at}, no later chunk found"
                        break
                    self.seek(nxt)
                    continue
                ordinal = self.share.ordinal(at) if self.share is not None else None
                raw = self.shared_chunk(ordinal) if ordinal is not None else None
                if raw is not None:   # its body is not read: the walk goes on past it
                    rep.chunks += 1
                    yield from _records(raw, 0, len(raw), channels, rep)
                    del raw
                    self.seek(at + 9 + length)
                    rep.bytes_read = at + 9 + length
                    continue
                if not self.need(9 + length):
                    if ordinal is not None:
                        self.share.release(ordinal)
                    break
                with memoryview(self.buf) as mv, mv[self.pos + 9:self.pos + 9 + length] as body:
                    raw = self.chunk(body)
                if ordinal is not None:
                    self.share.finish(ordinal, raw)    # published for a worker behind this one
                if raw is not None:
                    yield from _records(raw, 0, len(raw), channels, rep)
                    del raw
            elif op == Opcode.CHANNEL:
                if not self.need(9 + length):
                    break
                try:
                    channels.define(self.buf, self.pos + 9, self.pos + 9 + length)
                except (struct.error, ValueError, UnicodeDecodeError):
                    rep.corrupt_records += 1
            elif op in (Opcode.DATA_END, Opcode.FOOTER):
                rep.bytes_read = at + 9 + length
                break  # the summary repeats what we have seen; the tail check below decides
            elif length > _BLOCK:
                # A big record we skip anyway (attachment): seek, do not read it.
                self.seek(at + 9 + length)
                rep.bytes_read = at + 9 + length
                continue
            elif not self.need(9 + length):
                break  # any other record (index, attachment...) is skipped, but must be whole
            self.pos += 9 + length
            rep.bytes_read = self.base + self.pos
        rep.cut_short = not self.tail_ok()

    def tail_ok(self) -> bool:
        """Does the file end in a Footer record and the closing magic?"""
        if self.size < 8 + 8 + _FOOTER_BYTES:
            return False
        self.f.seek(self.size - 8 - _FOOTER_BYTES)
        tail = self.f.read(8 + _FOOTER_BYTES)
        op, length = _REC.unpack_from(tail, 0)
        return op == Opcode.FOOTER and length == 20 and tail[-8:] == MAGIC


def read_messages(path: str | os.PathLike, report: ReadReport | None = None,
                  want: Callable[[str], bool] | None = None, share: Any = None) -> Iterator[Message]:
    """Stream the messages of one MCAP file in file order; never raises for bad input.

    ``report`` (a :class:`ReadReport`, optional) is filled in as reading goes
    and is final once the iterator is exhausted. Memory stays bounded by the
    largest chunk, whatever the file length. ``want`` (optional) is asked once
    per channel, with its key: the messages of a channel it refuses are
    counted in the report but not yielded (nor copied out of their chunk).
    ``share`` (optional, a :class:`piezowatch.ingest.mcap_share.FileShare` of this
    file): chunks another worker inflated are taken from it, not inflated again.
    """
    rep = report if report is not None else ReadReport()
    rep.path = rep.path or os.fspath(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        rep.error = f"cannot open: {e.strerror or e}"
        return
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
            yield from _FileReader(f, size, rep, want, share).run()
        except OSError as e:
            rep.error = f"read error: {e.strerror or e}"
            rep.cut_short = True
        except Exception as e:  # noqa: BLE001 - a reader bug must not take the pipeline down; say it
            rep.error = f"unreadable: {type(e).__name__}: {e}"


def read_many(paths: Iterable[str | os.PathLike], reports: list[ReadReport] | None = None,
              want: Callable[[str], bool] | None = None, shares: list[Any] | None = None) -> Iterator[Message]:
    """Stream the messages of several files merged by ``log_time_ns``.

    A k-way heap merge: each file is read in its own order, so the relative
    order of one file's messages (one actuator's frames) is kept, and files of
    one recording following each other in time come out one after the other.
    One :class:`ReadReport` per path is appended to ``reports`` (in the order
    of ``paths``) before the first message is yielded. ``want`` as in
    :func:`read_messages`; ``shares`` (optional) one ``share`` per path, or None.
    """
    paths = list(paths)
    reps = [ReadReport(os.fspath(p)) for p in paths]
    if reports is not None:
        reports.extend(reps)
    shares = shares or [None] * len(paths)
    its = [read_messages(p, r, want, sh) for p, r, sh in zip(paths, reps, shares)]
    if len(its) == 1:
        yield from its[0]
        return
    yield from heapq.merge(*its, key=_log_time)


def _log_time(m: Message) -> int:
    return m[3]
