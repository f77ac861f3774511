"""Record MAVLink sessions as standard ``.tlog`` files and read them back.

A ``.tlog`` is a sequence of records, each an 8-byte big-endian unix timestamp in microseconds
followed by one raw MAVLink frame. Readers (pymavlink ``mavlogfile``, QGroundControl, MAVExplorer)
find the frame length from the frame's own header.

Invariants
----------
* Records are only appended, and each is flushed as soon as it is written, so a crash loses at
  most the record being written; :func:`read_tlog` tolerates such a truncated tail.
* Only whole, length-consistent MAVLink frames are written, so every file this module writes can
  be parsed record by record.
* Time is passed in by the caller: there is no clock here.
* A record's stamp is unix µs. A lockstep run is recorded in simulated time (``TLOG_CLOCKS``,
  ``SampleClock``): the wall time at its start plus the simulated time, so that a tlog
  player (MAVExplorer, QGroundControl) replays it at the speed of the simulated flight, not
  at the speed the run happened to go.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from ftc_common.cpus import BackgroundWorker
from ftc_common.errors import LinkError

__all__ = ["TLOG_CLOCKS", "SampleClock", "TlogWriter", "frame_length", "read_tlog", "stamps_us"]

logger = logging.getLogger(__name__)

_TS = struct.Struct(">Q")
_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13


TLOG_CLOCKS = ("sim", "wall")
"""How records are stamped (``--tlog-clock``): ``sim``, the wall time at the start of the run
plus the simulated time; ``wall``, the wall clock when the record is written."""


class SampleClock:
    """Tlog stamps in simulated time, read off the samples a ground station receives.

    Before the first sample a stamp is the wall time passed in. The first sample anchors the
    clock (``anchor = wall - t_sample``, so the stamps go on without a jump); from then on a
    stamp is ``anchor + the newest sample time seen``. Stamps never go backwards: a sample
    older than the newest (another vehicle behind, a restarted one) leaves the clock where it
    is until the samples pass it again. Meant for one vehicle in lockstep.
    """

    def __init__(self) -> None:
        self._anchor_us: int | None = None
        self._newest_us = 0

    def observe(self, t_sample_us: int, wall_us: int) -> None:
        """A sample of simulated time ``t_sample_us`` arrived at unix time ``wall_us``."""
        if self._anchor_us is None:
            self._anchor_us = wall_us - t_sample_us
            self._newest_us = t_sample_us
        elif t_sample_us > self._newest_us:
            self._newest_us = t_sample_us

    def stamp(self, wall_us: int) -> int:
        """The stamp of a record written now (unix µs; ``wall_us`` is the wall clock)."""
        if self._anchor_us is None:
            return wall_us
        return max(0, self._anchor_us + self._newest_us)


def frame_ids(frame: bytes) -> tuple[int, int] | None:
    """(system id, message id) from a MAVLink 2 frame's header, or None for anything else
    (MAVLink 1, too short). Nothing is checked beyond the header: no CRC, no signature."""
    if len(frame) < 12 or frame[0] != _MAGIC_V2:
        return None
    return frame[5], frame[7] | (frame[8] << 8) | (frame[9] << 16)


def frame_length(header: bytes) -> int:
    """Total length of a MAVLink frame from its first bytes.

    Parameters
    ----------
    header : bytes
        At least 3 bytes for MAVLink 2 (magic, payload length, incompat flags) or 2 for MAVLink 1.

    Returns
    -------
    int
        MAVLink 2: ``12 + payload_len + (13 if incompat_flags & 1 else 0)``;
        MAVLink 1: ``8 + payload_len``.

    Raises
    ------
    LinkError
        If the magic byte is neither 0xFD nor 0xFE, or the header is too short.
    """
    if len(header) >= 2 and header[0] == _MAGIC_V1:
        return 8 + header[1]
    if len(header) >= 3 and header[0] == _MAGIC_V2:
        return 12 + header[1] + (_SIGNATURE_LEN if header[2] & _IFLAG_SIGNED else 0)
    if header and header[0] not in (_MAGIC_V1, _MAGIC_V2):
        raise LinkError(f"not a MAVLink frame: magic byte 0x{header[0]:02X}")
    raise LinkError(f"MAVLink header too short: {len(header)} bytes")


MAX_BEHIND_BYTES = 16 << 20
"""How far a background :class:`TlogWriter`'s thread may fall behind before records are
dropped (16 MB: over four minutes of one vehicle's recording at 250 Hz)."""


class TlogWriter:
    """Append raw MAVLink frames to a ``.tlog`` file.

    Parameters
    ----------
    path : path-like
        The file; created if missing, appended to otherwise.
    fsync : bool
        Also ``os.fsync`` at each flush (durable against power loss, slower).
    flush_interval_us : int
        Records are flushed to the file when their timestamps have advanced by this much since
        the last flush (default 0.1 s), and on close. A process killed outright loses at most
        that much of its recording; 0 flushes every record. The timestamps are the caller's,
        so the writer reads no clock.
    background : bool
        Write on a thread of its own: records are kept in memory between flushes, and each
        flush hands them to the writer thread, so that the caller (a live link's event loop)
        never waits for the file system (a ``write`` into the page cache can take
        milliseconds while the file is under writeback). A write that fails there is raised
        as :class:`LinkError` by the next :meth:`write_many` or by :meth:`close`; if the
        thread falls :data:`MAX_BEHIND_BYTES` behind, records are dropped, and counted in
        ``dropped``, with the same error.

    Raises
    ------
    LinkError
        If the file cannot be opened.
    """

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = False,
                 flush_interval_us: int = 100_000, background: bool = False) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._flush_interval_us = flush_interval_us
        self._flushed_us: int | None = None
        self._f: BinaryIO | None = None
        self.records = 0
        self.dropped = 0
        """Records lost because the writer thread was too far behind (background only)."""
        self._background = background
        self._pending: list[bytes] = []         # records since the last hand-over
        self._cond = threading.Condition()
        self._queue: list[bytes] = []           # handed over, not yet written
        self._behind = 0                        # bytes in _queue and being written
        self._error: str | None = None          # the writer thread's first unreported failure
        self._worker: BackgroundWorker | None = None

    def open(self) -> None:
        """Open the file for appending (done by ``with``)."""
        if self._f is not None:
            return
        try:
            self._f = open(self.path, "ab")  # noqa: SIM115 - lifetime managed by close()
        except OSError as exc:
            raise LinkError(f"{self.path}: cannot open tlog for appending ({exc.strerror or exc})") from None
        if self._background:
            self._worker = BackgroundWorker(self._write_queued, "tlog-writer")

    def write(self, frame: bytes, *, t_us: int) -> None:
        """Append one record.

        Parameters
        ----------
        frame : bytes
            Exactly one raw MAVLink frame, incoming or outgoing.
        t_us : int
            Unix time in microseconds, from the caller's clock.

        Raises
        ------
        LinkError
            If ``frame`` is not one whole MAVLink frame, ``t_us`` does not fit 64 bits, the
            writer is closed, or the write fails.
        """
        self.write_many((frame,), t_us=t_us)

    def write_many(self, frames: Sequence[bytes], *, t_us: int) -> None:
        """Append one record per frame, all with ``t_us``, as :meth:`write` would one by one
        (same checks, nothing written if any frame is not one whole MAVLink frame)."""
        if self._f is None:
            raise LinkError(f"{self.path}: tlog writer is not open")
        if not 0 <= t_us < 1 << 64:
            raise LinkError(f"tlog timestamp out of range: {t_us}")
        ts = _TS.pack(t_us)
        parts = []
        for frame in frames:
            if type(frame) is not bytes:
                frame = bytes(frame)
            n = len(frame)
            if frame_length(frame) != n:          # it reads the header only
                raise LinkError(f"tlog: frame length {n} does not match its header")
            parts.append(ts + frame)
        if not parts:
            return
        due = self._flushed_us is None or abs(t_us - self._flushed_us) >= self._flush_interval_us
        if self._background:
            self._pending.extend(parts)
            self.records += len(parts)
            if due:
                self._flushed_us = t_us
                self._hand_over()
            return
        try:
            self._f.write(b"".join(parts))
            if due:
                self._flush()
                self._flushed_us = t_us
        except OSError as exc:
            raise LinkError(f"{self.path}: tlog write failed ({exc.strerror or exc})") from None
        self.records += len(parts)

    def _flush(self) -> None:
        assert self._f is not None
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())

    # -- the writer thread (background) ----------------------------------------------------

    def _hand_over(self) -> None:
        """Give the records since the last hand-over to the writer thread; raise what it
        failed with since the last call, or if it is too far behind (those records dropped)."""
        chunk = b"".join(self._pending)
        n = len(self._pending)
        self._pending.clear()
        with self._cond:
            error, self._error = self._error, None
            if self._behind + len(chunk) > MAX_BEHIND_BYTES:
                self.dropped += n
                error = error or (f"the writer is {self._behind >> 20} MB behind; "
                                  f"{n} records dropped")
            elif chunk:
                self._queue.append(chunk)
                self._behind += len(chunk)
        if chunk and self._worker is not None:
            self._worker.wake()
        if error is not None:
            raise LinkError(f"{self.path}: tlog write failed ({error})")

    def _write_queued(self) -> None:
        """On the writer thread: write and flush what was handed over."""
        with self._cond:
            chunks, self._queue = self._queue, []
        if not chunks:
            return
        size = sum(len(c) for c in chunks)
        error = None
        try:
            f = self._f                          # close() stops this thread before it clears it
            assert f is not None
            f.write(b"".join(chunks))
            self._flush()
        except OSError as exc:
            error = str(exc.strerror or exc)
        with self._cond:
            self._error = self._error or error
            self._behind -= size
            self._cond.notify_all()              # for whoever waits for the queue to drain

    def close(self) -> None:
        """Flush and close the file (the writer thread's records first); further writes
        raise. A failure of the writer thread not yet reported is raised here."""
        f = self._f
        if f is None:
            return
        error: str | None = None
        try:
            if self._worker is not None:
                try:
                    self._hand_over()
                except LinkError as exc:
                    error = str(exc)
                self._worker.stop()
                self._worker = None
                error = error or (f"{self.path}: tlog write failed ({self._error})"
                                  if self._error else None)
                self._error = None
            else:
                self._flush()
        finally:
            self._f = None
            f.close()
        if error is not None:
            raise LinkError(error)

    def __enter__(self) -> TlogWriter:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def read_tlog(path: str | os.PathLike[str]) -> Iterator[tuple[int, bytes]]:
    """Yield ``(t_us, frame)`` for every record of a ``.tlog`` file.

    Parameters
    ----------
    path : path-like
        The file to read.

    Yields
    ------
    (int, bytes)
        Unix time in microseconds and the raw frame.

    Raises
    ------
    LinkError
        If a record does not start with a MAVLink magic byte (the file is not a tlog or is
        corrupt). A truncated last record, as left by a crash, ends the iteration with a warning.
    """
    p = Path(path)
    with open(p, "rb") as f:
        offset = 0
        while True:
            head = f.read(_TS.size + 3)
            if not head:
                return
            if len(head) < _TS.size + 2:
                logger.warning("%s: truncated tlog record at offset %d ignored", p, offset)
                return
            (t_us,) = _TS.unpack_from(head)
            start = head[_TS.size :]
            try:
                n = frame_length(start)
            except LinkError as exc:
                if len(start) < 3 and start[0] == _MAGIC_V2:
                    logger.warning("%s: truncated tlog record at offset %d ignored", p, offset)
                    return
                raise LinkError(f"{p}: offset {offset}: {exc}") from None
            # Every frame is at least 8 bytes, so the 3 bytes read ahead never overshoot.
            frame = start + f.read(n - len(start))
            if len(frame) < n:
                logger.warning("%s: truncated tlog record at offset %d ignored", p, offset)
                return
            yield t_us, frame
            offset += _TS.size + n


def stamps_us(path: str | os.PathLike[str], sys_id: int, msg_id: int) -> list[int]:
    """The stamps (unix µs) of the records of ``path`` whose frame is MAVLink 2 message
    ``msg_id`` from system ``sys_id``, in file order: e.g. when a vehicle sent each sample
    (its ATTITUDE), in a tlog stamped with the wall clock."""
    want = (sys_id, msg_id)
    return [t for t, frame in read_tlog(path) if frame_ids(frame) == want]
