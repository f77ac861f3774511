"""Fast MAVLink 2 framing for :class:`~ftc_common.mavlink.codec.MavCodec`: CRC, scan, build, payload framing.

pymavlink's parser spends most of its time on per-byte bookkeeping and on constructing objects it
then overwrites. This module does the same work with ``struct``, ``binascii.crc_hqx`` and one
compiled plan per message class. It holds no policy: signatures, the unsigned whitelist and the
drop counters stay in the codec.

Invariants
----------
* :func:`scan` has no side effects and is all-or-nothing: it returns the frames of a datagram only
  if *every* byte belongs to a well-formed MAVLink 2 frame (magic 0xFD, incompat flags 0 or 1,
  whole frame present) of a known message id with a good CRC; otherwise ``None``, and the codec
  parses that datagram with pymavlink instead, so the rare paths keep their reference behaviour.
* :func:`build_message` returns an object indistinguishable from the one pymavlink's
  ``MAVLink.decode`` returns: same class, same attributes in the same order with the same values
  (field order, ``controls[8]``-style lists, NUL-stripped and decoded char arrays, zero-padding of
  truncated payloads, ``_header``, ``_crc``, ``_msgbuf``, ``_payload``, ``_signed``, ``_link_id``).
* :func:`pack_payload` returns the bytes ``msg.pack(mav)`` would for a message whose payload the
  caller packed, and leaves the same state behind on ``mav.signing`` (the timestamp is
  incremented after signing). Messages themselves are packed by pymavlink: a compiled packer
  per class saved nothing on the per-sample path, which frames payloads (docs/performance.md).
* Plans are compiled from the class metadata by the rules of pymavlink's generator
  (``mavgen_python``) and decoder, then checked against pymavlink itself on probe frames before
  first use, attribute by attribute and in order. A
  class whose generated constructor does anything else is built by calling that constructor; a
  class that still differs gets no plan and always takes the pymavlink path.
"""

from __future__ import annotations

import binascii
import dataclasses
import hashlib
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

__all__ = ["MessagePlan", "ScannedFrame", "build_message", "message_state", "pack_payload",
           "plan_for", "scan", "signing_block", "slots_constructor", "x25_crc"]

# -- CRC-16/MCRF4XX (the "X.25" checksum of MAVLink) ------------------------------------------
#
# MCRF4XX is the bit-reflected form of CRC-CCITT (poly 0x1021, init 0xFFFF, no final xor), and
# binascii.crc_hqx computes the non-reflected form. For any reflected CRC,
#     crc_refl(data, init) == rev16(crc_norm(rev8(data), rev16(init))),
# and rev16(0xFFFF) == 0xFFFF, so one bytes.translate plus one C call replace pymavlink's CRC.
# rev16(c) written little-endian is c written big-endian with each byte bit-reversed, so a CRC is
# checked against the translated wire bytes read big-endian, never reversed as a number.

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_HDR = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, id lo16, id hi8
_SIGN_TAIL = struct.Struct("<BQ")  # link_id, timestamp (only the first 7 bytes go on the wire)
_MAGIC = mavlink2.PROTOCOL_MARKER_V2
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_MIN_FRAME = mavlink2.HEADER_LEN_V2 + 2
_MAX_FRAME = mavlink2.HEADER_LEN_V2 + 255 + 2 + _SIG_LEN  # 280 bytes: the largest MAVLink 2 frame
_new = object.__new__


def x25_crc(data: bytes, crc_extra: int | None = None) -> int:
    """CRC-16/MCRF4XX of ``data`` (then of ``crc_extra``, if given), as MAVLink computes it.

    Parameters
    ----------
    data : bytes-like
        The frame without its magic byte and CRC: header, then payload.
    crc_extra : int or None
        The message class's CRC_EXTRA seed byte.
    """
    tail = b"" if crc_extra is None else bytes((crc_extra,))
    crc = binascii.crc_hqx((bytes(data) + tail).translate(_REV8), 0xFFFF)
    return int.from_bytes(crc.to_bytes(2, "big").translate(_REV8), "little")


def message_state(msg: Any) -> list[tuple[str, Any]]:
    """Everything pymavlink stores on a message, in order, the header expanded (for checks)."""
    return [(k, list(vars(v).items()) if k == "_header" else v) for k, v in vars(msg).items()]


# -- per-class plans ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MessagePlan:
    """What the fast path needs to know about one message class.

    Attributes
    ----------
    cls : type
        The pymavlink message class.
    size : int
        Full (untruncated) payload length.
    crc_extra : int
        The class's CRC_EXTRA seed.
    rextra : bytes
        The CRC_EXTRA byte bit-reversed, ready to feed ``crc_hqx``.
    build : callable
        ``build(frame, data, signed, msgbuf)``: see :func:`build_message`.
    """

    cls: Any
    size: int
    crc_extra: int
    rextra: bytes
    build: Any


_PLANS: dict[type, MessagePlan | None] = {}
_BY_ID: dict[int, MessagePlan | None] = {}
_UNSEEN: Any = object()
_DECODE_KEYS = {"_header": "h", "_payload": "payload", "_msgbuf": "msgbuf", "_crc": "crc", "_signed": "signed",
                "_link_id": "link_id"}  # what MAVLink.decode overwrites after the constructor
_C_STRING = '.split(b"\\x00", 1)[0].decode("ascii", errors="replace")'  # as the generated __init__


def _header_source() -> str:
    """Source that sets ``h`` to ``MAVLink_header(msg_id, iflags, cflags, mlen, seq, sysid, compid)``."""
    attrs = ["mlen", "seq", "srcSystem", "srcComponent", "msgId", "incompat_flags", "compat_flags"]
    names = ["mlen", "seq", "sysid", "compid", "msg_id", "iflags", "cflags"]
    if list(vars(mavlink2.MAVLink_header(5, 6, 7, 1, 2, 3, 4)).items()) == list(zip(attrs, range(1, 8), strict=True)):
        # The known layout: store the attributes in the constructor's order, without the call.
        return "    h = new(Header)\n" + "".join(f"    h.{a} = {n}\n" for a, n in zip(attrs, names, strict=True))
    return "    h = Header(msg_id, iflags, cflags, mlen, seq, sysid, compid)\n"


# The start of every plan's build(): MAVLink.decode's work up to the constructor call.
_PROLOGUE = (
    "def f(frame, data, signed, msgbuf):\n"
    "    _, start, end, iflags, cflags, mlen, seq, sysid, compid, msg_id = frame\n"
    "    at = start + 10\n"
    "    if mlen >= size:\n"  # a longer payload is cut to the class size, as pymavlink does
    "        t = unpack_from(data, at)\n"
    "    else:\n"  # MAVLink 2 strips trailing zeros: put them back
    "        t = unpack(data[at : at + mlen] + zeros[mlen:])\n"
    "    payload = msgbuf[6 : 10 + mlen]\n"  # sic: pymavlink's _payload starts at 6 in MAVLink 2 too
    "    crc = msgbuf[10 + mlen] | (msgbuf[11 + mlen] << 8)\n"
    "    link_id = msgbuf[-13] if signed else None\n"
) + _header_source()


def _frame_body(mav: Any, msg_id: int, extra: bytes, body: bytes) -> bytes:
    """MAVLink_message._pack and sign_packet for a truncated payload ``body``: header with
    ``mav``'s sequence number and ids, CRC (``extra`` is CRC_EXTRA as one byte), and, when
    ``mav`` signs, the signature; then the signing timestamp is incremented, as pymavlink
    does. Any exception comes before that, so nothing has changed then (a missing key raises
    TypeError, as in pymavlink under -O)."""
    signing = mav.signing
    iflags = 1 if signing.sign_outgoing else 0
    head = _HDR.pack(_MAGIC, len(body), iflags, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                     msg_id & 0xFFFF, msg_id >> 16) + body
    frame = head + binascii.crc_hqx((head[1:] + extra).translate(_REV8), 0xFFFF).to_bytes(2, "big").translate(_REV8)
    if not iflags:
        return frame
    frame += _SIGN_TAIL.pack(signing.link_id, signing.timestamp)[:7]
    frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
    signing.timestamp += 1
    return frame


def pack_payload(mav: Any, msg_id: int, extra: bytes, payload: bytes) -> bytes:
    """The frame ``msg.pack(mav)`` returns for a message whose full payload (every field, wire
    order) is ``payload``, with the same state left on ``mav.signing``; ``extra`` is the
    class's CRC_EXTRA as one byte; for callers that pack the payload themselves."""
    return _frame_body(mav, msg_id, extra, payload.rstrip(b"\x00") or payload[:1])


def _compile(source: str, namespace: dict[str, Any]) -> Any:
    # Only identifiers from the dialect's metadata, integer literals and fixed text reach here.
    env = {"__builtins__": {}, "bytearray": bytearray, "bytes": bytes, "len": len, "list": list, "new": _new,
           "Header": mavlink2.MAVLink_header, **namespace}
    exec(source, env)  # noqa: S102
    return env["f"]


def _arg_exprs(cls: Any, probe: tuple[Any, ...]) -> list[str]:
    """The constructor arguments as expressions of the unpacked tuple ``t``, as ``MAVLink.decode``."""
    orders, lens = cls.orders, cls.lengths
    if sum(lens) == len(lens):  # no arrays: a permutation
        exprs = [f"t[{orders[i]}]" for i in range(len(probe))]
        kinds = [probe[orders[i]] for i in range(len(probe))]
    else:
        exprs, kinds = [], []
        for order in orders:
            n, tip = lens[order], sum(lens[:order])
            if n == 1 or isinstance(probe[tip], bytes):
                exprs.append(f"t[{tip}]")
            else:
                exprs.append(f"list(t[{tip}:{tip + n}])")
            kinds.append(probe[tip])
    # pymavlink terminates strings: every top-level bytes value loses its trailing NULs.
    return [e + '.rstrip(b"\\x00")' if isinstance(k, bytes) else e for e, k in zip(exprs, kinds, strict=True)]


def _ctor_body(cls: Any, args: list[str]) -> tuple[str, dict[str, Any]]:
    """The rest of ``MAVLink.decode``: call the constructor, then overwrite six attributes."""
    return (
        f"    m = cls({', '.join(args)})\n"
        "    m._signed = signed\n"
        "    if signed:\n"
        "        m._link_id = link_id\n"
        "    m._msgbuf = msgbuf\n"
        "    m._payload = payload\n"
        "    m._crc = crc\n"
        "    m._header = h\n"
        "    return m\n",
        {},
    )


def _direct_body(cls: Any, args: list[str], probes: list[tuple[Any, ...]]) -> tuple[str, dict[str, Any]] | None:
    """The same result, each attribute stored once; None if the constructor is unusual.

    The generated ``__init__`` stores class constants (``_fieldnames``, ``_type``...), then each
    field, a char array both raw (``_x_raw``) and decoded; ``MAVLink.decode`` then overwrites six
    of them. Storing the final values once, in the order the constructor first creates them,
    gives the same object at a fraction of the cost. The constants and their order are read from
    two probe instances; a value that differs between them (per-instance state) or a field layout
    other than the generator's makes this return None.
    """
    a, b = (vars(cls(*_eval_args(args, t))) for t in probes)
    field_keys: list[tuple[str, str]] = []
    for i, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
        if ftype == "char":
            field_keys += [(f"_{name}_raw", f"a{i}"), (name, f"a{i}{_C_STRING}")]
        else:
            field_keys.append((name, f"a{i}"))
    keys = list(a)
    base, tail = keys[: len(keys) - len(field_keys)], keys[len(keys) - len(field_keys) :]
    if tail != [k for k, _ in field_keys] or list(b) != keys or not set(_DECODE_KEYS) <= set(base) \
            or not all(k.isidentifier() for k in keys):
        return None
    consts: dict[str, Any] = {}
    stores = []
    for i, key in enumerate(base):
        if key in _DECODE_KEYS:
            stores.append((key, _DECODE_KEYS[key]))
        elif a[key] is b[key]:
            consts[f"k{i}"] = a[key]
            stores.append((key, f"k{i}"))
        else:
            return None
    lines = [f"    a{i} = {e}" for i, e in enumerate(args)] + ["    m = new(cls)"]
    lines += [f"    m.{key} = {expr}" for key, expr in stores + field_keys] + ["    return m", ""]
    return "\n".join(lines), consts


def _eval_args(args: list[str], t: tuple[Any, ...]) -> tuple[Any, ...]:
    return _compile(f"def f(t):\n    return ({', '.join(args)},)\n", {})(t)  # type: ignore[no-any-return]


def _probe_payloads(size: int) -> list[bytes]:
    # Bytes below 64 keep every float and double finite; two patterns tell fields apart.
    return [bytes((i * 37 + 11) % 64 for i in range(size)), bytes((i * 11 + 5) % 61 for i in range(size))]


def _build_plan(cls: Any) -> MessagePlan | None:
    names = [*cls.fieldnames, *cls.ordered_fieldnames]
    if not all(isinstance(n, str) and n.isidentifier() for n in names):
        return None
    unpacker = cls.unpacker
    size = unpacker.size
    args = _arg_exprs(cls, unpacker.unpack(bytes(size)))
    env = {"cls": cls, "size": size, "zeros": bytes(size), "unpack": unpacker.unpack,
           "unpack_from": unpacker.unpack_from}
    try:
        direct = _direct_body(cls, args, [unpacker.unpack(p) for p in _probe_payloads(size)])
    except Exception:  # a constructor that rejects the probe values: call it as it is
        direct = None
    for body in (direct, _ctor_body(cls, args)):
        if body is None:
            continue
        plan = MessagePlan(
            cls=cls,
            size=size,
            crc_extra=cls.crc_extra,
            rextra=bytes((_REV8[cls.crc_extra],)),
            build=_compile(_PROLOGUE + body[0], {**env, **body[1]}),
        )
        if _agrees_with_pymavlink(plan):
            return plan
    return None


def _agrees_with_pymavlink(plan: MessagePlan) -> bool:
    """Decode probe frames both ways; any difference rejects the plan."""
    msg_id = plan.cls.id
    try:
        for payload in [*_probe_payloads(plan.size), b"\x01"]:  # b"\x01": a truncated payload
            header = _HDR.pack(_MAGIC, len(payload), 0, 0, 7, 42, 43, msg_id & 0xFFFF, msg_id >> 16)
            frame = header + payload + x25_crc(header[1:] + payload, plan.crc_extra).to_bytes(2, "little")
            ref = mavlink2.MAVLink(None).decode(bytearray(frame))
            mine = build_message((plan, 0, len(frame), 0, 0, len(payload), 7, 42, 43, msg_id), frame, False)
            if type(mine) is not type(ref) or message_state(mine) != message_state(ref):
                return False
        return True
    except Exception:  # a class this module cannot mirror: leave it to pymavlink
        return False


def plan_for(cls: Any) -> MessagePlan | None:
    """The plan of a message class of the common dialect, built on first use; None if none."""
    try:
        return _PLANS[cls]
    except KeyError:
        pass
    plan = None
    if mavlink2.mavlink_map.get(getattr(cls, "id", None)) is cls:
        try:
            plan = _build_plan(cls)
        except Exception:  # metadata this module cannot compile (never seen in pymavlink 2.4.x)
            plan = None
    _PLANS[cls] = plan
    return plan


def _plan_for_id(msg_id: int) -> MessagePlan | None:
    cls = mavlink2.mavlink_map.get(msg_id)
    plan = None if cls is None else plan_for(cls)
    _BY_ID[msg_id] = plan
    return plan


# -- decode ------------------------------------------------------------------------------------

ScannedFrame = tuple[MessagePlan, int, int, int, int, int, int, int, int, int]
"""plan, start, end, incompat_flags, compat_flags, payload length, seq, sysid, compid, msgid."""


def scan(data: bytes, limit: int | None = None) -> list[ScannedFrame] | None:
    """Split a datagram into well-formed, CRC-checked MAVLink 2 frames of known ids.

    Parameters
    ----------
    data : the datagram.
    limit : stop after this many frames (None: no limit); the bytes after the last frame
        returned (its ``end``) are then neither checked nor part of the result.

    A message id met for the first time costs a plan (compiled and checked, about 2 ms); at
    most one is made per call, so that a datagram of many new ids cannot stall its caller
    (the datagram then takes the pymavlink path).

    Returns
    -------
    list or None
        One tuple per frame, in order; ``None`` if any part of the datagram (up to the limit)
        is something else (MAVLink 1, garbage, a truncated tail, bad incompat flags, an
        unknown id, a bad CRC, or a class without a plan). Nothing is changed either way.
    """
    n = len(data)
    if limit is not None:
        n = min(n, limit * _MAX_FRAME)  # limit frames fit in this many bytes
    rdata = data[:n].translate(_REV8)  # bit-reversed copy for crc_hqx, see x25_crc
    out: list[ScannedFrame] = []
    pos = 0
    crc_hqx, hdr_from, plans = binascii.crc_hqx, _HDR.unpack_from, _BY_ID
    compiled = False
    while pos < n:
        if limit is not None and len(out) >= limit:
            break
        if n - pos < _MIN_FRAME:
            return None
        magic, mlen, iflags, cflags, seq, sysid, compid, lo, hi = hdr_from(data, pos)
        if magic != _MAGIC or iflags > _SIGNED:
            return None
        crc_at = pos + 10 + mlen
        end = crc_at + 2 + (_SIG_LEN if iflags else 0)
        if end > n:
            return None
        msg_id = lo | (hi << 16)
        plan = plans.get(msg_id, _UNSEEN)
        if plan is _UNSEEN:
            if compiled:
                return None  # one new plan per datagram: the rest of it goes to pymavlink
            plan = _plan_for_id(msg_id)
            compiled = True
        if plan is None:
            return None
        if crc_hqx(plan.rextra, crc_hqx(rdata[pos + 1 : crc_at], 0xFFFF)) != (rdata[crc_at] << 8) | rdata[crc_at + 1]:
            return None
        out.append((plan, pos, end, iflags, cflags, mlen, seq, sysid, compid, msg_id))
        pos = end
    return out


def build_message(frame: ScannedFrame, data: bytes, sig_ok: bool, msgbuf: bytearray | None = None) -> Any:
    """Build the message pymavlink would for a frame that :func:`scan` found in ``data``.

    ``sig_ok`` tells whether its signature verified; ``msgbuf`` is ``bytearray`` of the frame's
    bytes if the caller already made it. The work is done by ``frame[0].build`` (same arguments,
    ``msgbuf`` required), which the codec calls directly.

    Raises
    ------
    Exception
        Whatever the class constructor raises, for a class built by calling it (pymavlink then
        reports BAD_DATA).
    """
    if msgbuf is None:
        msgbuf = bytearray(data[frame[1] : frame[2]])
    return frame[0].build(frame, data, sig_ok, msgbuf)


def signing_block(mav: Any, msgbuf: bytes, signed: int, msg_id: int, sys_id: int, comp_id: int) -> tuple[bool, Any]:
    """The signature part of pymavlink's ``MAVLink.decode``, for a codec with a secret key.

    The same calls (``mav.check_signature``, then ``allow_unsigned_callback`` if the signature
    is absent or bad) and the same counters on ``mav.signing``.

    Returns
    -------
    (accept, sig_ok)
        ``accept`` false is pymavlink's ``MAVError("Invalid signature")``; ``sig_ok`` becomes the
        message's ``_signed``.
    """
    s = mav.signing
    sig_ok = False
    accept = False
    if signed:
        s.sig_count += 1
        sig_ok = mav.check_signature(msgbuf, sys_id, comp_id)
        accept = sig_ok
        if sig_ok:
            s.goodsig_count += 1
        else:
            s.badsig_count += 1
    if not accept and s.allow_unsigned_callback is not None:
        accept = s.allow_unsigned_callback(mav, msg_id)
        if accept:
            s.unsigned_count += 1
        else:
            s.reject_count += 1
    return bool(accept), sig_ok


def slots_constructor(cls: type) -> Any:
    """``cls(*args)`` for a frozen, slotted dataclass, setting each slot descriptor directly.

    A frozen dataclass's ``__init__`` goes through ``object.__setattr__`` once per field; calling
    the slot descriptors (what ``object.__setattr__`` ends up doing) is about four times faster.
    The instance compares, hashes and stays frozen as one made by ``cls(*args)``.

    Raises
    ------
    TypeError
        For a class this shortcut would not reproduce (no slots, ``__post_init__``, non-init or
        defaulted fields).
    """
    flds = dataclasses.fields(cls)  # type: ignore[arg-type]
    if not hasattr(cls, "__slots__") or hasattr(cls, "__post_init__") or any(
        not f.init or f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        for f in flds
    ):
        raise TypeError(f"slots_constructor: {cls.__name__} needs its own __init__")
    setters = {f"s{i}": getattr(cls, f.name).__set__ for i, f in enumerate(flds)}
    args = ", ".join(f"a{i}" for i in range(len(flds)))
    body = "".join(f"    s{i}(o, a{i})\n" for i in range(len(flds)))
    return _compile(f"def f({args}):\n    o = new(cls)\n{body}    return o\n", {"cls": cls, **setters})
