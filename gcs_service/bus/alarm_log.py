"""Durable, append-only log of alarm documents (JSON Lines).

Invariants
----------
- One alarm per line: compact UTF-8 JSON followed by ``\\n``. ``json.dumps`` escapes newlines
  inside strings, so a line boundary is always a record boundary.
- :meth:`AlarmLog.append` returns only after the line is written with one ``os.write`` on an
  ``O_APPEND`` descriptor and ``os.fsync``'d: an alarm that was acknowledged survives a crash
  or power loss. The directory is fsync'd when the file is created.
- A line without its ``\\n`` is a write that was interrupted and never acknowledged. Opening the
  log truncates it; :func:`replay_file` skips it.
- One writer per file, enforced with an exclusive ``flock`` where the platform has one.
- ``seq`` is per vehicle; :meth:`AlarmLog.last_seq` lets the publisher continue the numbering
  after a restart.
- Besides alarms (``ftc.alarm/1``) the log holds the operator's actions (``ftc.operator/1``,
  without ``seq``); :func:`alarms_only` and :func:`open_alarms` read the alarms alone.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: single-writer is then only a convention
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)


def replay_file(path: str | os.PathLike[str], since_seq: int | None = None,
                vehicle: str | None = None) -> Iterator[dict[str, Any]]:
    """Yield the alarm documents of a log file, oldest first.

    Parameters
    ----------
    path : path-like
        The JSONL file; a missing file yields nothing.
    since_seq : int, optional
        Yield only documents whose ``seq`` is strictly greater.
    vehicle : str, optional
        Yield only documents of this vehicle.

    Notes
    -----
    A torn last line (no trailing newline) is ignored silently. A corrupt complete line cannot
    come from this writer; it is skipped with a warning rather than stopping a reader.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return
    lines = data.split(b"\n")
    # The element after the last newline is b"" for a clean file, or a torn write.
    for number, line in enumerate(lines[:-1], start=1):
        try:
            doc = json.loads(line)
        except ValueError:
            log.warning("%s:%d: corrupt alarm record skipped", path, number)
            continue
        if not isinstance(doc, dict):
            log.warning("%s:%d: alarm record is not an object, skipped", path, number)
            continue
        if vehicle is not None and doc.get("vehicle") != vehicle:
            continue
        if since_seq is not None and not _seq(doc) > since_seq:
            continue
        yield doc


ALARM_SCHEMA = "ftc.alarm/1"


def alarms_only(docs: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The alarm documents among logged documents (a document without ``schema`` counts as
    an alarm: early logs held nothing else)."""
    return [dict(d) for d in docs if d.get("schema", ALARM_SCHEMA) == ALARM_SCHEMA]


def open_alarms(docs: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The alarms still raised at the end of a log, by (vehicle, kind): the last raise of each
    not followed by a clear, in the order they were raised."""
    state: dict[tuple[str, str], dict[str, Any]] = {}
    for doc in alarms_only(docs):
        key = (str(doc.get("vehicle")), str(doc.get("kind")))
        if doc.get("event") == "raise":
            state.pop(key, None)
            state[key] = doc
        elif doc.get("event") == "clear":
            state.pop(key, None)
    return list(state.values())


def _seq(doc: Mapping[str, Any]) -> int:
    seq = doc.get("seq")
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else 0


class AlarmLog:
    """Append-only alarm log; safe to use from several threads of one process.

    Parameters
    ----------
    path : path-like
        File to append to; created, with its parent directory, if missing.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = Path(path)
        self._lock = threading.Lock()
        self._path.parent.mkdir(parents=True, exist_ok=True)
        created = not self._path.exists()
        self._fd = os.open(self._path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise OSError(f"alarm log {self._path} is open in another writer") from None
            self._drop_torn_tail()
            if created:
                _fsync_dir(self._path.parent)
            self._last_seq: dict[str, int] = {}
            for doc in replay_file(self._path):
                name = doc.get("vehicle")
                if isinstance(name, str):
                    self._last_seq[name] = max(self._last_seq.get(name, 0), _seq(doc))
        except BaseException:
            os.close(self._fd)
            raise

    def _drop_torn_tail(self) -> None:
        size = os.fstat(self._fd).st_size
        if size == 0:
            return
        data = os.pread(self._fd, size, 0)
        if data.endswith(b"\n"):
            return
        keep = data.rfind(b"\n") + 1  # 0 when the only line is torn
        log.warning("%s: dropping %d bytes of an interrupted write", self._path, size - keep)
        os.ftruncate(self._fd, keep)
        os.fsync(self._fd)

    @property
    def path(self) -> Path:
        """The log file."""
        return self._path

    def last_seq(self, vehicle: str) -> int:
        """Highest ``seq`` logged for ``vehicle``, 0 if none."""
        with self._lock:
            return self._last_seq.get(vehicle, 0)

    def append(self, doc: Mapping[str, Any]) -> None:
        """Write one alarm document durably; returns after ``fsync``.

        Raises
        ------
        ValueError
            ``doc`` is not JSON-serialisable (non-finite numbers included); nothing is written.
        OSError
            The write or the fsync failed.
        """
        line = json.dumps(doc, separators=(",", ":"), ensure_ascii=False,
                          allow_nan=False).encode("utf-8") + b"\n"
        with self._lock:
            if self._fd < 0:
                raise OSError(f"alarm log {self._path} is closed")
            written = os.write(self._fd, line)
            if written != len(line):
                # A short write on a regular file means the disk is full; cut the fragment so
                # the next record starts on a line boundary, and report the failure.
                os.ftruncate(self._fd, os.fstat(self._fd).st_size - written)
                raise OSError(f"alarm log {self._path}: short write ({written}/{len(line)} B)")
            os.fsync(self._fd)
            name = doc.get("vehicle")
            if isinstance(name, str):
                self._last_seq[name] = max(self._last_seq.get(name, 0), _seq(doc))

    def replay(self, since_seq: int | None = None,
               vehicle: str | None = None) -> Iterator[dict[str, Any]]:
        """Yield logged alarms, oldest first (see :func:`replay_file`)."""
        with self._lock:  # read a consistent snapshot, not a line being appended
            docs = list(replay_file(self._path, since_seq, vehicle))
        return iter(docs)

    def vehicles(self) -> list[str]:
        """Every vehicle with an alarm in the log, sorted."""
        with self._lock:
            return sorted(self._last_seq)

    def open_alarms(self) -> list[dict[str, Any]]:
        """Alarms raised and not cleared in the log (see :func:`open_alarms`)."""
        return open_alarms(self.replay())

    def close(self) -> None:
        """Release the file; further appends raise OSError."""
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)  # also releases the flock
                self._fd = -1

    def __enter__(self) -> AlarmLog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _fsync_dir(directory: Path) -> None:
    """Make a new file's directory entry durable (POSIX); a no-op where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
