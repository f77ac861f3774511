"""MAVLink 2 signing configuration, key files and the persisted local timestamp.

Invariants
----------
* A key is exactly 32 bytes and never appears in ``repr``, ``str``, log records or exception
  messages: ``SigningConfig`` hides it from ``repr`` and every error names the file and the
  expected format only.
* The local signing timestamp (10 µs units since 2015-01-01 00:00:00 UTC) never goes backwards
  within a process, and after a restart it starts from ``max(clock, saved + 1)``.
* The timestamp file is replaced atomically (temporary file, ``fsync``, ``os.replace``): a crash
  leaves either the old value or the new one, never a torn file.

No I/O happens here except reading key files and the timestamp file. Time is passed in as unix
microseconds so that tests drive it with a fake clock.
"""

from __future__ import annotations

import contextlib
import logging
import os
import string
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

from ftc_common.cpus import BackgroundWorker
from ftc_common.errors import ConfigError, SigningError

__all__ = [
    "KEY_LEN",
    "SIGNING_EPOCH_UNIX_US",
    "SAVE_INTERVAL_US",
    "SigningConfig",
    "SigningState",
    "load_key_file",
    "unix_us_to_signing_ts",
]

logger = logging.getLogger(__name__)

KEY_LEN = 32
"""Length of a MAVLink 2 secret key in bytes."""

SIGNING_EPOCH_UNIX_US = 1_420_070_400 * 1_000_000
"""2015-01-01 00:00:00 UTC as unix microseconds: the zero of the signing timestamp."""

SAVE_INTERVAL_US = 60 * 1_000_000
"""The spec asks for the local timestamp to be saved at least once a minute."""

_MAX_TS = (1 << 48) - 1  # the wire field is 48 bits wide
_HEX = frozenset(string.hexdigits)


def unix_us_to_signing_ts(unix_us: int) -> int:
    """Convert unix time to a signing timestamp.

    Parameters
    ----------
    unix_us : int
        Microseconds since 1970-01-01 00:00:00 UTC.

    Returns
    -------
    int
        ``(unix_us - SIGNING_EPOCH_UNIX_US) // 10``, clamped to ``[0, 2**48 - 1]`` so that a board
        without a real-time clock (which boots in 1970) still produces a valid field.
    """
    return min(max((unix_us - SIGNING_EPOCH_UNIX_US) // 10, 0), _MAX_TS)


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """MAVLink 2 signing settings for one link.

    Attributes
    ----------
    key : bytes
        32-byte secret key. Hidden from ``repr``.
    link_id : int
        Link id written into outgoing signatures, 0..255.
    sign_outgoing : bool
        Sign every frame this side sends.
    require_signed : bool
        Drop incoming frames that are not signed with ``key``; only HEARTBEAT and RADIO_STATUS
        may then arrive unsigned (trap P3).
    timestamp_file : Path or None
        Where the local signing timestamp is persisted; ``None`` keeps it in memory only (then a
        restart with a clock that runs behind may reuse timestamps, so set it in deployments).
    save_in_background : bool
        Write the once-a-minute saves on a thread of their own instead of in the call that
        falls due (a live link's encode or decode): the write's ``fsync`` (1.4 ms median on
        the 2-core VM of docs/performance.md, ``bench/bench_signing_save.py``; far more on a
        busy disk) then never holds a sample. The first save (at start) and the last (:meth:`SigningState.close`) stay in
        the caller, so that a start that cannot write, or a final save that fails, is seen.
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    sign_outgoing: bool = True
    require_signed: bool = True
    timestamp_file: Path | None = None
    save_in_background: bool = False

    def __post_init__(self) -> None:
        # Messages name lengths and types only: the key must never reach a log or a traceback.
        if not isinstance(self.key, bytes) or len(self.key) != KEY_LEN:
            got = f"{len(self.key)} bytes" if isinstance(self.key, bytes) else type(self.key).__name__
            raise ConfigError(f"signing key: expected exactly {KEY_LEN} bytes, got {got}")
        if not isinstance(self.link_id, int) or not 0 <= self.link_id <= 255:
            raise ConfigError(f"signing link_id: expected an integer in 0..255, got {self.link_id!r}")
        if self.timestamp_file is not None and not isinstance(self.timestamp_file, Path):
            object.__setattr__(self, "timestamp_file", Path(self.timestamp_file))


def signing_for_key_file(key_file: str | os.PathLike[str], *, link_id: int, timestamp_suffix: str,
                         timestamp_file: Path | None = None,
                         require_signed: bool = True) -> SigningConfig:
    """The signing configuration of a process that was given ``--key-file``.

    The key is read with :func:`load_key_file`; the signing timestamp persists beside it in
    ``<key file>.<timestamp_suffix>`` (the vehicle's ``.ts``, the ground station's
    ``.gcs.ts``, so that two processes sharing a key never share a timestamp file), unless
    ``timestamp_file`` names another. A live process's periodic saves are written in the
    background (:attr:`SigningConfig.save_in_background`).
    """
    path = Path(key_file)
    ts = timestamp_file or path.with_name(f"{path.name}.{timestamp_suffix}")
    return SigningConfig(key=load_key_file(path), link_id=link_id, sign_outgoing=True,
                         require_signed=require_signed, timestamp_file=ts,
                         save_in_background=True)


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte signing key from a file.

    Parameters
    ----------
    path : path-like
        A file holding either 64 hexadecimal characters (whitespace anywhere is ignored) or
        exactly 32 raw bytes.

    Returns
    -------
    bytes
        The 32-byte key.

    Raises
    ------
    ConfigError
        One line naming the file and what was expected; the content is never echoed.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read signing key file ({exc.strerror or type(exc).__name__})") from None
    key = _parse_key(p, data)
    if mode & 0o077:
        # A readable key is a weak key; warn but do not refuse (containers often lack chmod).
        # Only a usable key is warned about: a file that is also malformed gets one line, its
        # error.
        logger.warning("%s: signing key file is accessible by group or others (mode %o)", p, mode & 0o777)
    return key


def _parse_key(p: Path, data: bytes) -> bytes:
    """The key in a key file's bytes; ConfigError naming the file otherwise."""
    if len(data) == KEY_LEN:
        return data
    text = "".join(chr(b) for b in data if chr(b) not in string.whitespace)
    if len(text) == 2 * KEY_LEN and all(c in _HEX for c in text):
        return bytes.fromhex(text)
    expected = f"expected {2 * KEY_LEN} hex characters (whitespace allowed) or exactly {KEY_LEN} raw bytes"
    if len(text) == 2 * KEY_LEN:
        raise ConfigError(f"{p}: signing key file has non-hex characters; {expected}")
    raise ConfigError(f"{p}: signing key file has {len(data)} bytes; {expected}")


class SigningState:
    """The monotonic local signing timestamp and its persistence.

    Parameters
    ----------
    config : SigningConfig
        Provides ``timestamp_file``.
    now_us : int
        Current unix time in microseconds.

    Raises
    ------
    ConfigError
        If the timestamp file exists but does not hold one integer in ``[0, 2**48)``.

    Notes
    -----
    The codec calls :meth:`local_timestamp` before packing or verifying, :meth:`observe` with the
    value pymavlink leaves behind, and :meth:`maybe_save` afterwards. A failed save is logged and
    counted in ``save_failures``; it does not stop the link.
    """

    def __init__(self, config: SigningConfig, now_us: int) -> None:
        self._path = config.timestamp_file
        saved = self._load()
        start = unix_us_to_signing_ts(now_us)
        if saved is not None:
            start = max(start, saved + 1)
        self._timestamp = min(start, _MAX_TS)
        self._last_save_us: int | None = None
        self.save_failures = 0
        self._io = threading.Lock()      # one write at a time, the caller's or the writer's
        # The periodic saves' thread (save_in_background); it writes the latest timestamp.
        self._writer = (BackgroundWorker(self._write, "signing-timestamp")
                        if config.save_in_background and self._path else None)
        # Persist at once so that a crash in the first minute still restarts later than now.
        self.save(now_us)

    def _load(self) -> int | None:
        if self._path is None:
            return None
        try:
            text = self._path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{self._path}: cannot read signing timestamp file ({type(exc).__name__})") from None
        try:
            value = int(text)
        except ValueError:
            value = -1
        if not 0 <= value <= _MAX_TS:
            raise ConfigError(f"{self._path}: expected one integer in 0..{_MAX_TS} (10 µs units since 2015-01-01)")
        return value

    @property
    def timestamp(self) -> int:
        """The latest local timestamp handed out or observed, in 10 µs units since 2015."""
        return self._timestamp

    def local_timestamp(self, now_us: int) -> int:
        """Advance to the clock if it is ahead and return the local timestamp.

        Parameters
        ----------
        now_us : int
            Current unix time in microseconds.
        """
        self._timestamp = max(self._timestamp, unix_us_to_signing_ts(now_us))
        return self._timestamp

    def observe(self, timestamp: int) -> None:
        """Record a timestamp pymavlink used or accepted; the state never moves backwards."""
        self._timestamp = min(max(self._timestamp, timestamp), _MAX_TS)

    def maybe_save(self, now_us: int) -> bool:
        """Save if never saved or if a minute has passed since the last save.

        Returns
        -------
        bool
            True if the file was written.
        """
        if self._path is None:
            return False
        if self._last_save_us is not None and 0 <= now_us - self._last_save_us < SAVE_INTERVAL_US:
            return False
        if self._writer is not None:
            # Handed to the writer thread: the next is due a minute from now, whether this
            # write succeeds or not (a failure is logged and counted there).
            self._last_save_us = now_us
            self._writer.wake()
            return True
        return self.save(now_us)

    def save(self, now_us: int) -> bool:
        """Write the timestamp atomically, now, in the caller; log and count a failure
        instead of raising."""
        if self._path is None:
            return False
        if not self._write():
            return False
        self._last_save_us = now_us
        return True

    def _write(self) -> bool:
        """Write the latest timestamp; True on success. It is read under the lock, and it
        never decreases: of two writes, the caller's and the writer's, the later never holds
        an older value."""
        assert self._path is not None
        with self._io:
            value = self._timestamp
            try:
                _atomic_write_text(self._path, f"{value}\n")
            except OSError as exc:
                self.save_failures += 1
                logger.warning("%s: cannot save signing timestamp (%s)", self._path,
                               exc.strerror or type(exc).__name__)
                return False
            return True

    def close(self, now_us: int) -> None:
        """Save one last time; a failure here is an error the operator must see.

        Raises
        ------
        SigningError
            If the final save fails, because the next start may then reuse timestamps.
        """
        if self._writer is not None:
            self._writer.stop()              # a write under way ends before the last one
        if self._path is not None and not self.save(now_us):
            raise SigningError(f"{self._path}: final save of the signing timestamp failed")


def _atomic_write_text(path: Path, text: str) -> None:
    # Temporary file in the same directory so that os.replace is a rename on one file system.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
