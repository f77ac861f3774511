"""A hardened MAVLink 2 codec shared by the vehicle and the ground station.

Bytes in, accepted frames out; no sockets, no clock of its own (``now_us`` is injected).

Invariants
----------
* ``decode`` never raises on any input. Every rejected frame is counted by reason in
  :class:`DropCounters`; only accepted frames are returned. The single exception is
  :class:`~ftc_common.errors.SigningError` when signing was configured and has since been switched
  off on the codec: that is a programming error and the codec fails closed (trap P1).
* With ``require_signed``, a frame is accepted only if its HMAC verified with the configured key,
  except HEARTBEAT and RADIO_STATUS which may arrive *unsigned* (trap P3). A frame that carries a
  bad signature, a replayed timestamp or a stale new-stream timestamp is never accepted, whatever
  its type. MAVLink 1 frames cannot be signed and are dropped.
* The replay window keyed by ``(sysid, compid, link_id)`` is updated only after the HMAC verified,
  so a forged frame cannot poison it (trap P2).
* A new stream refused for being more than a minute behind (``stale_stream``) is refused with
  its cause said: a log line (at most one a second) naming the stream, how far behind it is
  and which side's timestamp is off, and :attr:`MavCodec.stale_streams` for the adapter, which
  may tell the sender (its HMAC verified, so it holds the key).
* ``UNKNOWN_<id>`` messages are counted and never returned (trap P4).
* With ``max_frames``, the work per datagram is bounded: at most that many frames (or, in
  garbage, that many parse steps) are looked at; the rest of the datagram is not parsed and
  counted once as ``oversized``.
* ``Frame.signed`` is true only when the signature verified.
* Non-finite float fields are *not* dropped here: the application decides, using
  :func:`all_finite`, and counts them in its own terms.

pymavlink's ``mavutil`` is never imported: it picks the protocol version from the environment and
can swap in a fresh codec without the key (trap P1).

Fast path
---------
By default (``fast=True``) a datagram made only of well-formed MAVLink 2 frames of known ids with
good CRCs is framed by :mod:`ftc_common.mavlink.fast` instead of pymavlink's byte parser; the
signature, replay-window and whitelist decisions below are the same code and update the same
counters and pymavlink signing state. Any other datagram (MAVLink 1, garbage, truncated, unknown
id, bad CRC...) is parsed by pymavlink as a whole. ``encode`` packs messages with pymavlink's
``msg.pack``; ``encode_payload(s)`` frames payloads the caller packed (the per-sample path).
``fast=False`` forces pymavlink's parser everywhere (the reference the tests compare against).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.mavlink import fast as mavlink_fast
from ftc_common.errors import ConfigError, LinkError, SigningError
from ftc_common.mavlink.signing import SigningConfig, SigningState, unix_us_to_signing_ts

__all__ = ["DropCounters", "Frame", "MavCodec", "RawFrame", "StaleStream", "UNSIGNED_WHITELIST", "all_finite"]

logger = logging.getLogger(__name__)

UNSIGNED_WHITELIST = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})
"""Message ids that may be accepted unsigned when signing is required (never if badly signed)."""

_STALE_STREAM_TS = 6_000_000  # 60 s in 10 µs units: the spec's "one minute behind local time"
_STALE_LOG_INTERVAL_US = 1_000_000  # a refused stream is logged at most once a second
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_SIG_TRAILER = struct.Struct("<BIH6s")  # link_id, 48-bit timestamp (low 32, high 16), signature
_PAYLOAD_SPECS: dict[int, tuple[int, bytes]] = {}  # msg id -> full payload length, CRC_EXTRA byte
_V1_START, _V2_START = bytes((mavlink2.PROTOCOL_MARKER_V1,)), bytes((mavlink2.PROTOCOL_MARKER_V2,))
_FRAME_STARTS = (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2)


@dataclass(frozen=True, slots=True)
class Frame:
    """One accepted MAVLink frame.

    Attributes
    ----------
    msg : MAVLink_message
        The decoded pymavlink message. Convert it to a value object before it leaves the adapter.
    msg_id, name : int, str
        Message id and pymavlink type name (``"HEARTBEAT"``).
    sys_id, comp_id : int
        Source system and component from the header (authenticated only if ``signed``).
    signed : bool
        True only if the signature verified with the configured key.
    link_id : int or None
        Link id from a verified signature, else None.
    raw : bytes
        The exact frame bytes, e.g. for a ``.tlog``.
    """

    msg: Any
    msg_id: int
    name: str
    sys_id: int
    comp_id: int
    signed: bool
    link_id: int | None
    raw: bytes


@dataclass(frozen=True, slots=True)
class StaleStream:
    """A frame whose HMAC verified, refused because it opens a new stream more than a minute
    behind the local signing timestamp (``stale_stream``).

    Attributes
    ----------
    sys_id, comp_id, link_id : int
        The stream (authenticated: the signature verified).
    behind_s : float
        How far its timestamp is behind the local one, in s.
    local_ahead_s : float
        How far the local timestamp is ahead of the local clock, in s (0 if it is not): more
        than a minute means the cause is this side (a saved timestamp restored ahead of the
        clock, or one taken from a peer whose clock was ahead), not the sender's clock.
    """

    sys_id: int
    comp_id: int
    link_id: int
    behind_s: float
    local_ahead_s: float

    @property
    def cause(self) -> str:
        """One line: which side's timestamp is off."""
        if self.local_ahead_s * 1e5 > _STALE_STREAM_TS:
            return (f"this side's signing timestamp is {self.local_ahead_s:.0f} s ahead of its "
                    "clock (a saved timestamp ahead of the clock, or one followed from a peer "
                    "whose clock was ahead)")
        return "the sender's signing clock is behind"


# Frame(...) by position, about four times faster than the frozen dataclass's __init__.
_new_frame = mavlink_fast.slots_constructor(Frame)

RawFrame = tuple[mavlink_fast.ScannedFrame, bool, bytes]
"""An accepted frame of :meth:`MavCodec.decode_raw`: the fast framing's scan of it (its
``[7]``, ``[8]``, ``[9]`` are sysid, compid and message id), whether its signature verified,
and its bytes (the payload is ``raw[10:10 + raw[1]]``, MAVLink 2 trailing zeros cut)."""


@dataclass(slots=True)
class DropCounters:
    """Frames seen by :meth:`MavCodec.decode`, by outcome. All counts start at 0."""

    accepted: int = 0
    crc: int = 0  #: CRC mismatch
    bad_data: int = 0  #: bad prefix, bad length, bad incompat flags, undecodable payload
    truncated: int = 0  #: bytes left at the end of a datagram that do not form a whole frame
    mavlink1: int = 0  #: MAVLink 1 frame while signing is required
    unsigned: int = 0  #: unsigned frame outside the whitelist while signing is required
    bad_signature: int = 0  #: HMAC does not verify with the configured key
    replay: int = 0  #: timestamp not newer than the last one on its stream
    stale_stream: int = 0  #: new stream more than 60 s behind local time
    unknown_id: int = 0  #: message id not in the common dialect (P4)
    own_frame: int = 0  #: carries this codec's own system and component id: a reflection (P5)
    oversized: int = 0  #: datagram with more than ``max_frames`` frames: the rest not parsed (once per datagram)
    internal_error: int = 0  #: unexpected exception inside pymavlink; logged

    def as_dict(self) -> dict[str, int]:
        """Return the counters as a plain dict (for metrics and logs)."""
        return asdict(self)

    @property
    def dropped(self) -> int:
        """Total of every reason except ``accepted``."""
        return sum(int(getattr(self, f.name)) for f in fields(self)) - self.accepted


def all_finite(msg: Any) -> bool:
    """Tell whether every float field of a message is finite.

    Parameters
    ----------
    msg : MAVLink_message
        A decoded pymavlink message.

    Returns
    -------
    bool
        False if any float field, or any element of a float array field (``controls``, ``q``,
        ...), is NaN or infinite. Messages without float fields are finite.
    """
    for name in msg.get_fieldnames():
        value = getattr(msg, name, None)
        items = value if isinstance(value, list | tuple) else (value,)
        for item in items:
            if isinstance(item, float) and not math.isfinite(item):
                return False
    return True


class _DiscardFile:
    """File object for the pymavlink codec: ``MAVLink.send`` is a misuse, ``encode`` is the way."""

    def write(self, _buf: bytes) -> None:
        raise LinkError("MavCodec: use encode() and send the bytes yourself, not mav.send()")


class _VerifyingMAVLink(mavlink2.MAVLink):  # type: ignore[misc]
    """pymavlink codec whose signature check verifies the HMAC *before* touching the window.

    ``verdict`` records why the last checked signature failed (``None`` if no signature was
    checked, ``"ok"`` if it verified) so that the codec can count the reason; pymavlink itself
    only reports "Invalid signature".
    """

    verdict: str | None = None
    stale: tuple[int, int, int, int] | None = None
    """(sysid, compid, link_id, timestamp) of the last stream refused as ``stale_stream``."""

    def check_signature(self, msgbuf: bytes | bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        signing = self.signing
        key = signing.secret_key
        if key is None or len(msgbuf) < _SIG_LEN + 1:
            self.verdict = "bad_signature"
            return False
        # Trap P2: pymavlink stores the stream timestamp first, so one forged frame with a
        # far-future timestamp blocks the real sender. Authenticate first, then judge freshness.
        link_id, ts_low, ts_high, signature = _SIG_TRAILER.unpack_from(msgbuf, len(msgbuf) - _SIG_LEN)
        if not hmac.compare_digest(hashlib.sha256(key + msgbuf[:-6]).digest()[:6], signature):
            self.verdict = "bad_signature"
            return False
        timestamp = ts_low | (ts_high << 32)
        stream = (srcSystem, srcComponent, link_id)
        stamps = signing.stream_timestamps
        last = stamps.get(stream)
        if last is not None:
            if timestamp <= last:
                self.verdict = "replay"
                return False
        elif timestamp + _STALE_STREAM_TS < signing.timestamp:
            self.verdict = "stale_stream"
            self.stale = (srcSystem, srcComponent, link_id, timestamp)
            return False
        stamps[stream] = timestamp
        # As in the spec (and pymavlink): a clock-less side follows the newest verified time.
        signing.timestamp = max(signing.timestamp, timestamp)
        self.verdict = "ok"
        return True


def _default_now_us() -> int:
    return time.time_ns() // 1000


class MavCodec:
    """MAVLink 2 encoder/decoder with signing, replay protection and drop counters.

    Parameters
    ----------
    system_id, component_id : int
        Source ids written into outgoing frames, 0..255.
    signing : SigningConfig or None
        Signing settings; ``None`` disables signing (all well-formed frames are accepted).
    now_us : callable or None
        Returns unix time in microseconds; defaults to the system clock. Tests pass a fake.
    fast : bool
        Use the fast framing of :mod:`ftc_common.mavlink.fast` where it applies (the default);
        False parses every frame with pymavlink. Results and counters are identical.
    max_frames : int or None
        Look at no more than this many frames of one datagram (None: no bound). A process
        facing the network sets it, so that one 64 KB datagram packed with thousands of frames
        costs what a few frames cost.

    Raises
    ------
    ConfigError
        If an id is out of range, or pymavlink was imported with ``MAV_IGNORE_CRC`` set.
    """

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int,
        signing: SigningConfig | None = None,
        now_us: Callable[[], int] | None = None,
        fast: bool = True,
        max_frames: int | None = None,
    ) -> None:
        for label, value in (("system_id", system_id), ("component_id", component_id)):
            if not isinstance(value, int) or not 0 <= value <= 255:
                raise ConfigError(f"MavCodec {label}: expected an integer in 0..255, got {value!r}")
        if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
            raise ConfigError(f"MavCodec max_frames: expected an integer >= 1 or None, got {max_frames!r}")
        self._max_frames = max_frames
        if mavlink2.MAVLINK_IGNORE_CRC:
            # pymavlink reads MAV_IGNORE_CRC once at import; any non-empty value (even "0")
            # turns CRC checks off for the whole process.
            raise ConfigError("environment MAV_IGNORE_CRC is set: pymavlink would skip CRC checks; unset it")
        self._now_us = now_us or _default_now_us
        self._sys_id, self._comp_id = system_id, component_id
        self._fast = bool(fast)
        self._signing = signing
        self._required = signing is not None and signing.require_signed
        self._mav = _VerifyingMAVLink(_DiscardFile(), srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True  # bad bytes become BAD_DATA messages, not MAVError
        self._state: SigningState | None = None
        self._unsigned_cb = self._allow_unsigned  # one bound method, so that it can be compared by identity
        self.counters = DropCounters()
        self.stale_streams: list[StaleStream] = []
        """The frames of the last :meth:`decode` refused as ``stale_stream``, in order."""
        self._stale_logged_us: int | None = None
        self._stale_unlogged = 0
        self._decode_now_us = 0
        if signing is not None:
            self._state = SigningState(signing, self._now_us())
            self._mav.signing.secret_key = signing.key
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.sign_outgoing = signing.sign_outgoing
            self._mav.signing.timestamp = self._state.timestamp
            self._mav.signing.allow_unsigned_callback = self._unsigned_cb

    # -- properties ------------------------------------------------------------------------

    @property
    def mav(self) -> Any:
        """The pymavlink codec, for ``codec.mav.xxx_encode(...)``. Do not call ``send``."""
        return self._mav

    @property
    def signing_active(self) -> bool:
        """True if the configured key and policy are still installed on the pymavlink codec."""
        cfg = self._signing
        s = self._mav.signing
        if cfg is None or s.secret_key is None:
            return False
        return (
            (s.secret_key is cfg.key or hmac.compare_digest(bytes(s.secret_key), cfg.key))
            and s.sign_outgoing == cfg.sign_outgoing
            and (s.allow_unsigned_callback is self._unsigned_cb or s.allow_unsigned_callback == self._allow_unsigned)
        )

    @property
    def signing_timestamp(self) -> int | None:
        """The local signing timestamp (10 µs units since 2015), or None without signing."""
        return None if self._state is None else self._state.timestamp

    # -- encode ----------------------------------------------------------------------------

    def encode(self, msg: Any) -> bytes:
        """Pack a message with the next sequence number, signed if configured.

        Parameters
        ----------
        msg : MAVLink_message
            Built with ``codec.mav.xxx_encode(...)``.

        Returns
        -------
        bytes
            One MAVLink 2 frame.

        Raises
        ------
        LinkError
            If a field does not fit its wire type.
        SigningError
            If signing was configured and has been switched off (fail closed, P1).
        """
        return self._framed(self._pack, msg)

    def encode_payload(self, msg_id: int, payload: bytes) -> bytes:
        """The frame :meth:`encode` gives for the message of id ``msg_id`` whose fields,
        packed in wire order at full length (``cls.unpacker.pack``), are ``payload``: same
        bytes, sequence number, signature and signing state. For a sender on a hot path that
        packs its payloads itself, without building pymavlink messages.

        Raises
        ------
        LinkError
            If ``msg_id`` is not in the common dialect or ``payload`` has the wrong length.
        SigningError
            As :meth:`encode`.
        """
        return self.encode_payloads(((msg_id, payload),))[0]

    def encode_payloads(self, items: Sequence[tuple[int, bytes]]) -> list[bytes]:
        """:meth:`encode_payload` for each ``(msg_id, payload)``, in order: the frames of one
        datagram. Every item is checked before any is framed; the frames then take
        consecutive sequence numbers and signing timestamps, as one by one."""
        specs = []
        for msg_id, payload in items:
            spec = _PAYLOAD_SPECS.get(msg_id)
            if spec is None:
                cls = mavlink2.mavlink_map.get(msg_id)
                if cls is None:
                    raise LinkError(f"cannot pack message id {msg_id}: not in the common dialect")
                spec = _PAYLOAD_SPECS[msg_id] = (cls.unpacker.size, bytes((cls.crc_extra,)))
            if len(payload) != spec[0]:
                raise LinkError(f"cannot pack message id {msg_id}: payload of {len(payload)} "
                                f"bytes, expected {spec[0]}")
            specs.append((msg_id, spec[1], payload))
        return self._framed(self._pack_payloads, specs)

    def _pack_payloads(self, specs: list[tuple[int, bytes, bytes]]) -> list[bytes]:
        mav, pack = self._mav, mavlink_fast.pack_payload
        frames = []
        for i, (msg_id, extra, payload) in enumerate(specs):
            if i:
                mav.seq = (mav.seq + 1) % 256      # the last one is counted by _framed
            frames.append(pack(mav, msg_id, extra, payload))
        return frames

    def _framed(self, pack: Callable[[Any], Any], what: Any) -> Any:
        """Sequence number and signing state around one ``pack(what)``."""
        self._assert_signing()
        now = self._now_us()
        if self._state is not None:
            self._mav.signing.timestamp = self._state.local_timestamp(now)
        try:
            buf = pack(what)
        except Exception as exc:  # struct.error, TypeError... from out-of-range fields
            raise LinkError(f"cannot pack {type(what).__name__}: {exc}") from None
        self._mav.seq = (self._mav.seq + 1) % 256
        if self._state is not None:
            self._state.observe(self._mav.signing.timestamp)  # pymavlink added 1 after signing
            self._state.maybe_save(now)
        return buf

    def _pack(self, msg: Any) -> bytes:
        return bytes(msg.pack(self._mav))

    # -- decode ----------------------------------------------------------------------------

    def decode(self, datagram: bytes) -> list[Frame]:
        """Parse every frame in one datagram and return the accepted ones.

        Parameters
        ----------
        datagram : bytes
            One UDP payload; it may hold several frames. Bytes left over do not carry into the
            next call (a datagram is a unit, so an attacker cannot prefix the next one).

        Returns
        -------
        list of Frame
            Accepted frames in order; drops are counted in ``self.counters``.

        Raises
        ------
        SigningError
            Only if signing was configured and is no longer active after parsing: a programming
            error that must stop the process rather than accept unsigned commands (P1).
        """
        accepted: list[Frame] = []
        fast_path = False
        now = self._now_us()
        self._decode_now_us = now
        if self.stale_streams:
            self.stale_streams = []
        if self._state is not None:
            self._mav.signing.timestamp = self._state.local_timestamp(now)
        try:
            data = bytes(datagram)  # inside the try: a wrong type is counted too
            mav = self._mav  # the fast path mirrors pymavlink's robust parser, with CRCs, no callback
            fast = self._fast and mav.robust_parsing and mav.callback is None and not mavlink2.MAVLINK_IGNORE_CRC
            limit = self._max_frames
            frames = mavlink_fast.scan(data, limit) if fast else None
            if frames is None:
                self._parse(data, accepted)
            else:
                fast_path = True  # pymavlink's parser state was not touched
                self._parse_fast(data, frames, accepted)
                if limit is not None and frames and frames[-1][2] < len(data):
                    self.counters.oversized += 1
        except Exception:  # never let hostile input raise through
            self.counters.internal_error += 1
            logger.warning("pymavlink raised while parsing a datagram", exc_info=True)
        finally:
            if not fast_path:
                self._reset_parser()
        if self._state is not None:
            self._state.observe(self._mav.signing.timestamp)
            self._state.maybe_save(now)
        self._assert_signing()
        return accepted

    def decode_raw(self, datagram: bytes) -> list[RawFrame] | None:
        """:meth:`decode` without building messages, for a hot path that unpacks payloads
        itself: the accepted frames as :data:`RawFrame` ``(scanned, signed, raw)``.

        The same decisions, counters and signing state as :meth:`decode`, for a datagram the
        fast framing vets whole. For any other (and with ``fast=False``) it returns None and
        changes nothing: the caller then calls :meth:`decode`. :meth:`frames_of` turns raw
        frames into :class:`Frame` objects when the caller needs them after all.

        Raises
        ------
        SigningError
            As :meth:`decode`.
        """
        mav = self._mav
        if not (self._fast and mav.robust_parsing and mav.callback is None
                and not mavlink2.MAVLINK_IGNORE_CRC and type(datagram) is bytes):
            return None
        limit = self._max_frames
        scanned = mavlink_fast.scan(datagram, limit)
        if scanned is None:
            return None
        accepted: list[Any] = []
        now = self._now_us()
        self._decode_now_us = now
        if self.stale_streams:
            self.stale_streams = []
        if self._state is not None:
            mav.signing.timestamp = self._state.local_timestamp(now)
        try:
            self._parse_fast(datagram, scanned, accepted, build=False)
            if limit is not None and scanned and scanned[-1][2] < len(datagram):
                self.counters.oversized += 1
        except Exception:  # never let hostile input raise through
            self.counters.internal_error += 1
            logger.warning("internal error while admitting a datagram", exc_info=True)
        if self._state is not None:
            self._state.observe(mav.signing.timestamp)
            self._state.maybe_save(now)
        self._assert_signing()
        return accepted

    def frames_of(self, datagram: bytes, raw: Sequence[RawFrame]) -> list[Frame]:
        """The :class:`Frame` objects of frames :meth:`decode_raw` accepted from ``datagram``
        (no decision is taken again); a frame whose message cannot be built is counted as
        ``bad_data`` and left out, as :meth:`decode` would."""
        out = []
        for scanned, signed, frame_raw in raw:
            plan = scanned[0]
            try:
                m = plan.build(scanned, datagram, signed, bytearray(frame_raw))
            except Exception:  # noqa: BLE001 - pymavlink: "Unable to instantiate ..." -> BAD_DATA
                self.counters.bad_data += 1
                self.counters.accepted -= 1
                continue
            out.append(_new_frame(m, scanned[9], plan.cls.msgname, scanned[7], scanned[8], signed,
                                  frame_raw[-_SIG_LEN] if signed else None, frame_raw))
        return out

    def _parse(self, data: bytes, out: list[Frame]) -> None:
        mav = self._mav
        mav.buf.extend(data)                     # what parse_char(data) does first
        mav.total_bytes_received += len(data)
        # Each step consumes at least one byte; the bound is a belt and braces without
        # max_frames, and the bound on the work per datagram with it.
        limit = self._max_frames
        steps = len(data) + 1 if limit is None else min(len(data) + 1, limit)
        for _ in range(steps):
            mav.verdict = None
            if self._skip_garbage(mav):
                continue
            m = mav.parse_char(b"")
            if m is None:
                break
            frame = self._classify(m)
            if frame is not None:
                out.append(frame)
        else:
            if mav.buf_len() > 0:
                self.counters.oversized += 1     # the bound was reached with bytes left
                return
        if mav.buf_len() > 0:
            self.counters.truncated += 1

    def _skip_garbage(self, mav: Any) -> bool:
        """pymavlink's robust parser on a run of bytes that are no frame start ("Bad prefix":
        one BAD_DATA for the run), with the run found by ``bytearray.find`` instead of a Python
        loop over its bytes; the same parser state and counters. False if the next byte
        starts a frame (or nothing is left)."""
        buf, i = mav.buf, mav.buf_index
        n = len(buf)
        if i >= n or buf[i] in _FRAME_STARTS:
            return False
        ends = [j for j in (buf.find(_V1_START, i), buf.find(_V2_START, i)) if j >= 0]
        mav.buf_index = min(ends) if ends else n
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.total_receive_errors += 1
        mav.total_packets_received += 1          # a BAD_DATA message is a packet to pymavlink
        if mav.buf_len() == 0:
            mav.buf = bytearray()
            mav.buf_index = 0
        self.counters.bad_data += 1
        return True

    def _parse_fast(self, data: bytes, frames: list[mavlink_fast.ScannedFrame], out: list[Any],
                    build: bool = True) -> None:
        """Decode frames that :func:`mavlink_fast.scan` vetted, as ``MAVLink.decode`` would;
        without ``build``, append :data:`RawFrame` tuples instead of :class:`Frame` objects."""
        mav = self._mav
        signing = mav.signing
        admit = self._admit
        mav.total_bytes_received += len(data)
        for frame in frames:
            plan, start, end, iflags, _, _, _, sys_id, comp_id, msg_id = frame
            mav.verdict = None
            mav.total_packets_received += 1
            raw = data[start:end]
            if signing.secret_key is None:  # pymavlink only counts signatures then
                sig_ok = False
                if iflags:
                    signing.sig_count += 1
            else:
                # raw holds the same bytes as msgbuf; as bytes, hashing them needs no copy.
                accept, sig_ok = mavlink_fast.signing_block(mav, raw, iflags, msg_id, sys_id, comp_id)
                if not accept:  # pymavlink: MAVError("Invalid signature") -> BAD_DATA
                    mav.total_receive_errors += 1
                    self._count_signature_drop(mav.verdict, False)
                    continue
            if not build:
                signed = self._policy(msg_id, sig_ok, False, sys_id, comp_id)
                if signed is not None:
                    out.append((frame, signed, raw))
                continue
            try:
                m = plan.build(frame, data, sig_ok, bytearray(raw))  # mavlink_fast.build_message
            except Exception:  # pymavlink: "Unable to instantiate ..." -> BAD_DATA
                mav.total_receive_errors += 1
                self.counters.bad_data += 1
                continue
            accepted = admit(m, msg_id, plan.cls.msgname, sig_ok, raw, False, sys_id, comp_id)
            if accepted is not None:
                out.append(accepted)

    def _classify(self, m: Any) -> Frame | None:
        c = self.counters
        msg_id = m.get_msgId()
        if msg_id == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            c.unknown_id += 1  # P4: returned before any CRC or signature check
            return None
        raw = bytes(m.get_msgbuf())
        is_v1 = bool(raw) and raw[0] == mavlink2.PROTOCOL_MARKER_V1
        if msg_id == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
            reason = str(getattr(m, "reason", ""))
            if reason == "Invalid signature":
                self._count_signature_drop(self._mav.verdict, is_v1)
            elif "CRC" in reason:
                c.crc += 1
            else:
                c.bad_data += 1
            return None
        hdr = m.get_header()
        return self._admit(m, msg_id, m.get_type(), m.get_signed(), raw, is_v1, hdr.srcSystem, hdr.srcComponent)

    def _admit(self, m: Any, msg_id: int, name: str, msg_signed: bool, raw: bytes, is_v1: bool, sys_id: int,
               comp_id: int) -> Frame | None:
        """Policy for a message that pymavlink (or its mirror) decoded; both paths end here."""
        signed = self._policy(msg_id, msg_signed, is_v1, sys_id, comp_id)
        if signed is None:
            return None
        return _new_frame(m, msg_id, name, sys_id, comp_id, signed, raw[-_SIG_LEN] if signed else None, raw)

    def _policy(self, msg_id: int, msg_signed: bool, is_v1: bool, sys_id: int, comp_id: int
                ) -> bool | None:
        """Whether a decoded frame is accepted (counted either way): None if dropped, else
        whether it is signed (its signature verified)."""
        c = self.counters
        if sys_id == self._sys_id and comp_id == self._comp_id:
            # P5: a frame with our own ids is one we sent, reflected back by someone. Its
            # signature verifies (it is ours), so it would otherwise authenticate the reflector.
            c.own_frame += 1
            return None
        verdict = self._mav.verdict
        required = self._required
        # The pymavlink callback already refused these; the checks are repeated here so that
        # acceptance never rests on a single layer.
        if verdict not in (None, "ok"):
            self._count_signature_drop(verdict, is_v1)
            return None
        signed = bool(msg_signed) and verdict == "ok"
        if required and is_v1:
            c.mavlink1 += 1
            return None
        if required and not signed and msg_id not in UNSIGNED_WHITELIST:
            c.unsigned += 1
            return None
        c.accepted += 1
        return signed

    def _count_signature_drop(self, verdict: str | None, is_v1: bool) -> None:
        c = self.counters
        if verdict == "replay":
            c.replay += 1
        elif verdict == "stale_stream":
            c.stale_stream += 1
            self._note_stale_stream()
        elif verdict == "bad_signature":
            c.bad_signature += 1
        elif is_v1:
            c.mavlink1 += 1
        else:
            c.unsigned += 1

    def _note_stale_stream(self) -> None:
        """Record and log (at most once a second) the stream ``check_signature`` just refused."""
        mav, now = self._mav, self._decode_now_us
        if mav.stale is None:
            return
        sys_id, comp_id, link_id, timestamp = mav.stale
        mav.stale = None
        local = int(mav.signing.timestamp)
        ahead = max(0, local - unix_us_to_signing_ts(now))
        info = StaleStream(sys_id, comp_id, link_id, (local - timestamp) * 1e-5, ahead * 1e-5)
        if len(self.stale_streams) < 16:
            self.stale_streams.append(info)
        last = self._stale_logged_us
        if last is not None and 0 <= now - last < _STALE_LOG_INTERVAL_US:
            self._stale_unlogged += 1
            return
        more = f" ({self._stale_unlogged} more since the last line)" if self._stale_unlogged else ""
        self._stale_logged_us, self._stale_unlogged = now, 0
        logger.warning("signing: refused a new stream sysid %d compid %d link %d, its timestamp "
                       "%.0f s behind this side's: %s; counted as stale_stream%s",
                       sys_id, comp_id, link_id, info.behind_s, info.cause, more)

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        # pymavlink also asks this for frames whose signature failed (P3): those are refused.
        if self._mav.verdict is not None:
            return False
        cfg = self._signing
        return cfg is None or not cfg.require_signed or msg_id in UNSIGNED_WHITELIST

    def _reset_parser(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _assert_signing(self) -> None:
        if self._signing is not None and not self.signing_active:
            raise SigningError("signing was configured but is no longer active on the codec; refusing to continue")

    # -- lifecycle -------------------------------------------------------------------------

    def close(self) -> None:
        """Persist the signing timestamp (see :meth:`SigningState.close`)."""
        if self._state is not None:
            self._state.close(self._now_us())

    def __enter__(self) -> MavCodec:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
