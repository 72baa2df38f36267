"""Record zenoh traffic into rotating MCAP files (docs/contract.md: Recordings, Recorder).

:class:`Recorder` subscribes to ``<prefix>/**`` and writes every sample into
``DIR/<prefix>-<UTC start>.mcap`` (IV frames as ``pziv1`` with ``log_time`` = the frame's
``t0_ns``, everything else ``json`` with ``log_time`` = receive time; ``publish_time`` is
always the receive time), a new file every ``rotate_s`` seconds of wall time (aligned:
hourly files start on the hour).

How little a crash loses: the writer (:class:`~piezowatch.ingest.mcap_io.RecordingWriter`)
keeps only the chunk in progress in memory and flushes it, fsynced, every ``flush_s``
(0.5 s); channel records go to the file outside the chunks as they appear. After a
``kill -9`` or a power cut every file ends in complete chunks, at most about a second
short: without a summary or footer, which forensics' reader does not need (it reads such a
file to its last complete chunk and says it was cut short). The summary (chunk indexes,
statistics) is written when a file is closed, at rotation or on stop; what the writer holds
for it grows by one chunk index per flush, and rotation bounds it.

A slow or full disk never slows the publishers or the monitor: the zenoh callback only
appends to the recorder's own queue (:class:`RecordQueue`, bounded in bytes), which drops
its oldest data when full and counts what it dropped. When a write fails (``ENOSPC``) the
recorder says so once, cuts the file back to its last complete chunk, stops taking from
the queue (which keeps the newest data, dropping the oldest), and tries a new file every
second until one can be written.
"""

from __future__ import annotations

import collections
import datetime as dt
import errno
import logging
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any

from piezowatch.ingest.frame import MAGIC
from piezowatch.ingest.mcap_io import IV_ENCODING, JSON_ENCODING, RecordingWriter

log = logging.getLogger("piezowatch.record")

_T0 = struct.Struct("<q")
RETRY_S = 1.0


class RecordQueue:
    """A FIFO bounded by the bytes it holds; :meth:`put` never blocks: past ``max_bytes`` the
    oldest items are dropped and counted (``dropped_messages``, ``dropped_bytes``).

    >>> q = RecordQueue(max_bytes=10)
    >>> for k in range(4):
    ...     q.put(("k", bytes(4), k))
    >>> [t for _, _, t in q.take()], q.dropped_messages, q.dropped_bytes
    ([2, 3], 2, 8)
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._bytes = 0
        self._lock = threading.Lock()
        self.dropped_messages = 0
        self.dropped_bytes = 0

    def put(self, item: tuple[str, bytes, int]) -> None:
        with self._lock:
            self._items.append(item)
            self._bytes += len(item[1])
            while self._bytes > self.max_bytes and len(self._items) > 1:
                old = self._items.popleft()
                self._bytes -= len(old[1])
                self.dropped_messages += 1
                self.dropped_bytes += len(old[1])

    def take(self) -> collections.deque[tuple[str, bytes, int]]:
        """Everything queued now, oldest first (the queue is left empty)."""
        with self._lock:
            items, self._items, self._bytes = self._items, collections.deque(), 0
        return items

    @property
    def bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)


def log_time_ns(key: str, payload: bytes, recv_ns: int) -> tuple[str, int]:
    """(encoding, log time) of a sample: an IV frame's own ``t0_ns`` when its header is there,
    else the receive time (a malformed frame is recorded as received; forensics counts it).

    >>> log_time_ns("piezo/s/a/iv", b"PZIV" + bytes(12) + (7).to_bytes(8, "little") + bytes(16), 99)
    ('pziv1', 7)
    >>> log_time_ns("piezo/s/a/iv", b"junk", 99), log_time_ns("piezo/s/a/meta", b"{}", 99)
    (('pziv1', 99), ('json', 99))
    """
    if not key.endswith("/iv"):
        return JSON_ENCODING, recv_ns
    if len(payload) >= 24 and payload[:4] == MAGIC:
        return IV_ENCODING, _T0.unpack_from(payload, 16)[0]
    return IV_ENCODING, recv_ns


class RotatingWriter:
    """MCAP files in ``out_dir``, a new one every ``rotate_s`` of receive (wall) time."""

    def __init__(self, out_dir: str | os.PathLike, name: str = "piezo", rotate_s: float = 3600.0,
                 flush_s: float = 0.5):
        self.out_dir = Path(out_dir)
        self.name = name.replace("/", "_")
        self.rotate_ns = int(rotate_s * 1e9)
        self.flush_s = flush_s
        self.writer: RecordingWriter | None = None
        self._period_end_ns = 0
        self._last_flush = time.monotonic()
        self.files: list[Path] = []
        self.messages = 0              # recorded: in a chunk that was flushed or will be
        self.bytes = 0
        self._failed_in_chunk = False

    def _open(self, recv_ns: int) -> None:
        start = recv_ns - recv_ns % self.rotate_ns
        stamp = dt.datetime.fromtimestamp(start / 1e9, dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        path, k = self.out_dir / f"{self.name}-{stamp}.mcap", 0
        while path.exists():      # a restart within the period, or a file given up: never overwrite
            k += 1
            path = self.out_dir / f"{self.name}-{stamp}-{k}.mcap"
        self.writer = RecordingWriter(path)
        self.files.append(path)
        self._period_end_ns = start + self.rotate_ns
        self._last_flush = time.monotonic()
        log.info("recording into %s", path)

    def write(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Record one sample; raises ``OSError`` when the disk refuses it (see :meth:`abandon`)."""
        if self.writer is not None and recv_ns >= self._period_end_ns:
            self.close()
        if self.writer is None:
            self._open(recv_ns)
        encoding, log_t = log_time_ns(key, payload, recv_ns)
        before = self.writer.messages
        try:
            self.writer.write(key, encoding, payload, log_t, recv_ns)
        except OSError:
            self._failed_in_chunk = self.writer.messages > before   # it went down with the chunk
            raise
        self.messages += 1
        self.bytes += len(payload)

    def tick(self, force: bool = False) -> None:
        """Flush (fsync) the chunk in progress when ``flush_s`` has passed since the last flush."""
        now = time.monotonic()
        if self.writer is not None and (force or now - self._last_flush >= self.flush_s):
            self.writer.flush(fsync=True)
            self._last_flush = now

    def close(self) -> None:
        """Close the current file with its summary and footer."""
        w, self.writer = self.writer, None
        if w is not None:
            w.close()

    def abandon(self) -> tuple[int, bool]:
        """After a failed write: the file cut back to its last flush and closed. Returns the
        messages lost with the chunk in progress, and whether the sample whose write failed
        is one of them (else it was never taken and can be written later)."""
        w, self.writer = self.writer, None
        lost = w.abandon() if w is not None else 0
        if w is not None and w.messages == lost:   # nothing of it is on disk: no empty file left behind
            try:
                w.path.unlink()
                self.files.remove(w.path)
            except (OSError, ValueError):
                pass
        failed_in_chunk, self._failed_in_chunk = self._failed_in_chunk, False
        self.messages -= lost - failed_in_chunk
        return lost, failed_in_chunk


class Recorder:
    """Record ``<prefix>/**`` from a zenoh session into rotating MCAP files (module docstring).

    Parameters: ``out_dir``; ``prefix``; ``rotate_s`` (3600); ``queue_bytes`` (the queue's
    bound, 256 MB); ``flush_s`` (0.5). ``start(session)`` subscribes and starts the writer
    thread, ``stop()`` undeclares, writes what is queued, closes the file (with its summary).
    ``counters()`` says what was recorded and dropped.
    """

    def __init__(self, out_dir: str | os.PathLike, prefix: str = "piezo", rotate_s: float = 3600.0,
                 queue_bytes: int = 256 << 20, flush_s: float = 0.5):
        self.out_dir = Path(out_dir)
        self.prefix = prefix.rstrip("/")
        self.queue = RecordQueue(queue_bytes)
        self.files = RotatingWriter(out_dir, self.prefix, rotate_s, flush_s)
        self.received = 0
        self.lost_in_chunks = 0      # written to a chunk that a failed write took with it
        self.write_errors = 0
        self.disk_error: str | None = None   # set while writing is paused on an error
        self._sub = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _on_sample(self, sample: Any) -> None:
        # The zenoh callback: copy out and enqueue, never block (the queue drops its oldest).
        self.queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        self.received += 1

    def start(self, session: Any = None) -> None:
        """Start the writer thread and subscribe on ``session`` (None: the caller feeds
        :attr:`queue` itself)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="piezowatch-recorder", daemon=True)
        self._thread.start()
        if session is not None:
            self._sub = session.declare_subscriber(f"{self.prefix}/**", self._on_sample)
        log.info("recording %s/** into %s (a new file every %.0f s)", self.prefix, self.out_dir,
                 self.files.rotate_ns / 1e9)

    def stop(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
            self._sub = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        log.info("recorder stopped: %s", self.counters())

    def _run(self) -> None:
        retry_at = 0.0
        while True:
            stopping = self._stop.is_set()
            if self.disk_error is not None:
                if stopping:
                    break
                if time.monotonic() < retry_at:
                    time.sleep(0.05)
                    continue
            items = self.queue.take()
            try:
                while items:
                    self.files.write(*items[0])
                    items.popleft()
                self.files.tick(force=stopping)
                if self.disk_error is not None:
                    log.warning("recording resumed in %s; %d messages dropped so far", self.out_dir, self.dropped())
                    self.disk_error = None
            except OSError as err:
                retry_at = time.monotonic() + RETRY_S
                self._failed(err, items)
                continue
            if stopping:
                break
            if not items:
                time.sleep(0.02)
        try:
            self.files.close()
        except OSError as err:
            self._failed(err, collections.deque())

    def _failed(self, err: OSError, unwritten: collections.deque) -> None:
        """A write failed: the file given up at its last chunk; what was taken but not written
        goes back to the queue's front, which drops the oldest if it is full."""
        self.write_errors += 1
        lost, failed_in_chunk = self.files.abandon()
        self.lost_in_chunks += lost
        if unwritten:
            if failed_in_chunk:
                unwritten.popleft()  # counted in ``lost``
            rest = self.queue.take()
            for item in list(unwritten) + list(rest):
                self.queue.put(item)
        if self.disk_error is None:
            what = "disk full" if err.errno == errno.ENOSPC else "write failed"
            log.error("%s: %s (%s): recording paused, the oldest queued data is dropped while it lasts",
                      self.out_dir, what, err.strerror or err)
        self.disk_error = err.strerror or str(err)

    def dropped(self) -> int:
        return self.queue.dropped_messages + self.lost_in_chunks

    def counters(self) -> dict[str, Any]:
        return {"received": self.received, "recorded": self.files.messages, "recorded_bytes": self.files.bytes,
                "queued": len(self.queue), "queued_bytes": self.queue.bytes, "dropped": self.dropped(),
                "dropped_bytes": self.queue.dropped_bytes, "write_errors": self.write_errors,
                "disk_error": self.disk_error, "files": len(self.files.files)}
