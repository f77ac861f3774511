"""The fast path of MavCodec (ftc_common.mavlink.fast) against pymavlink's own parser and packer.

Every test runs the same input through ``MavCodec(fast=True)`` and ``MavCodec(fast=False)`` (the
pymavlink reference path) in identical states and requires identical results: accepted frames,
every attribute of every decoded message (NaN-aware, bit for bit), the drop counters, pymavlink's
signing counters and stream-timestamp table, and the bytes and side effects of ``encode``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]
from pymavlink.generator.mavcrc import x25crc  # type: ignore[import-untyped]

from ftc_common.mavlink import fast as mavlink_fast
from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import Frame, MavCodec, _new_frame
from ftc_common.mavlink.signing import SigningConfig

KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
T0_US = 1_700_000_000_000_000
YEAR_US = 365 * 24 * 3600 * 1_000_000

PROJECT_MESSAGES = [
    "HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET", "SET_ACTUATOR_CONTROL_TARGET",
    "PARAM_SET", "PARAM_VALUE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "COMMAND_LONG", "COMMAND_ACK",
    "STATUSTEXT",
]
CLASSES = {cls.msgname: cls for cls in mavlink2.mavlink_map.values()}
RX_MODES = ["plain", "required", "optional"]  # no signing; signing required; signing, unsigned allowed

fuzz = settings(derandomize=True, max_examples=150, deadline=None)


class FakeClock:
    def __init__(self, t_us: int = T0_US) -> None:
        self.t_us = t_us

    def __call__(self) -> int:
        return self.t_us


def make_codec(mode: str, fast: bool, *, sys_id: int = 255, comp_id: int = 190, key: bytes = KEY,
               link_id: int = 0, clock: FakeClock | None = None) -> MavCodec:
    cfg = None if mode == "plain" else SigningConfig(key=key, link_id=link_id, require_signed=mode == "required")
    return MavCodec(system_id=sys_id, component_id=comp_id, signing=cfg, now_us=clock or FakeClock(), fast=fast)


def pair(mode: str, **kw: Any) -> tuple[MavCodec, MavCodec]:
    """A fast codec and a reference codec in the same state (same clock object)."""
    clock = kw.pop("clock", None) or FakeClock()
    return make_codec(mode, True, clock=clock, **kw), make_codec(mode, False, clock=clock, **kw)


# -- comparison helpers --------------------------------------------------------------------


def exact(value: Any) -> Any:
    """A NaN-aware, bit-exact comparable form: floats become their IEEE-754 bytes."""
    if isinstance(value, float):
        return ("float", struct.pack("<d", value))
    if isinstance(value, list | tuple):
        return (type(value).__name__, [exact(v) for v in value])
    if isinstance(value, bytearray):
        return ("bytearray", bytes(value))
    return value


def message_view(msg: Any) -> Any:
    return (type(msg), exact(mavlink_fast.message_state(msg)))


def frame_view(f: Frame) -> Any:
    assert type(f) is Frame
    return (f.msg_id, f.name, f.sys_id, f.comp_id, f.signed, f.link_id, f.raw, type(f.raw), message_view(f.msg),
            f.msg.get_srcSystem(), f.msg.get_type(), bytes(f.msg.get_msgbuf()), f.msg.get_signed())


def codec_state(c: MavCodec) -> Any:
    m, s = c.mav, c.mav.signing
    return (c.counters.as_dict(), c.signing_timestamp, s.timestamp, dict(s.stream_timestamps), s.sig_count,
            s.goodsig_count, s.badsig_count, s.unsigned_count, s.reject_count, m.seq, m.total_packets_received,
            m.total_bytes_received, m.total_receive_errors, bytes(m.buf), m.buf_index, m.expected_length)


def assert_same_decode(fast: MavCodec, ref: MavCodec, data: bytes) -> list[Frame]:
    got, want = fast.decode(data), ref.decode(data)
    assert [frame_view(f) for f in got] == [frame_view(f) for f in want]
    assert codec_state(fast) == codec_state(ref)
    assert fast.counters.internal_error == 0
    return got


def assert_same_encode(fast: MavCodec, ref: MavCodec, build: Any) -> bytes | None:
    """Encode two equal messages, one per codec; compare bytes or errors, then all state."""
    a, b = build(fast.mav), build(ref.mav)
    out: list[Any] = []
    for codec, msg in ((fast, a), (ref, b)):
        try:
            out.append(codec.encode(msg))
        except LinkError as exc:
            out.append(("LinkError", str(exc)))
    assert out[0] == out[1]
    assert message_view(a) == message_view(b)
    assert codec_state(fast) == codec_state(ref)
    return out[0] if isinstance(out[0], bytes) else None


# -- random messages -----------------------------------------------------------------------

_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}


def _scalar(ftype: str) -> st.SearchStrategy[Any]:
    # Zeros are frequent so that MAVLink 2 truncation of trailing zero bytes is exercised.
    if ftype in _INT_RANGES:
        lo, hi = _INT_RANGES[ftype]
        return st.one_of(st.just(0), st.sampled_from([lo, hi]), st.integers(lo, hi))
    width = 32 if ftype == "float" else 64
    return st.one_of(st.just(0.0), st.floats(width=width, allow_nan=True, allow_infinity=True))


def message_args(cls: Any) -> st.SearchStrategy[list[Any]]:
    """Constructor arguments for ``cls`` (fieldnames order), within every wire type's range."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    parts = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[name]
        if ftype == "char":
            parts.append(st.binary(min_size=1, max_size=1) if n == 0 else
                         st.one_of(st.just(b""), st.binary(max_size=n), st.text("ABC_xyz09", max_size=n).map(str.encode)))
        elif n:
            parts.append(st.lists(_scalar(ftype), min_size=n, max_size=n))
        else:
            parts.append(_scalar(ftype))
    return st.tuples(*parts).map(list)


@st.composite
def project_message(draw: st.DrawFn) -> tuple[str, list[Any]]:
    name = draw(st.sampled_from(PROJECT_MESSAGES))
    return name, draw(message_args(CLASSES[name]))


def builder(name: str, args: list[Any]) -> Any:
    cls = CLASSES[name]
    return lambda _mav: cls(*[list(a) if isinstance(a, list) else a for a in args])


# -- CRC and plans -------------------------------------------------------------------------


@fuzz
@given(st.binary(max_size=300), st.one_of(st.none(), st.integers(0, 255)))
def test_crc_matches_pymavlink(data: bytes, extra: int | None) -> None:
    want = x25crc(data if extra is None else data + bytes([extra])).crc
    assert mavlink_fast.x25_crc(data, extra) == want


def test_every_common_message_has_a_checked_plan() -> None:
    # Each plan was compared with pymavlink on probe frames when it was built.
    missing = [name for name, cls in CLASSES.items() if mavlink_fast.plan_for(cls) is None]
    assert missing == []
    assert mavlink_fast.plan_for(int) is None and mavlink_fast.plan_for(mavlink2.MAVLink_bad_data) is None


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_every_common_message_round_trips_like_pymavlink(name: str) -> None:
    # One zero-filled and one maximal message per class of the dialect, unsigned and signed.
    cls = CLASSES[name]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))

    def value(ftype: str, n: int, big: bool) -> Any:
        if ftype == "char":
            return b"Z" * max(n, 1) if big else b"\x00" * (n == 0)
        scalar = (_INT_RANGES[ftype][1] if big else 0) if ftype in _INT_RANGES else (-1.5 if big else 0.0)
        return [scalar] * n if n else scalar

    for big in (False, True):
        args = [value(t, lengths[f], big) for f, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
        for mode in ("plain", "required"):
            tx_fast, tx_ref = pair(mode, sys_id=3, comp_id=4)
            raw = assert_same_encode(tx_fast, tx_ref, builder(name, args))
            assert raw is not None
            rx_fast, rx_ref = pair(mode)
            (frame,) = assert_same_decode(rx_fast, rx_ref, raw)
            assert frame.name == name


# -- (a) every project message, random values, signed and unsigned ------------------------


@fuzz
@given(msg=project_message(), tx_mode=st.sampled_from(["plain", "required"]), rx_mode=st.sampled_from(RX_MODES))
def test_project_messages_encode_and_decode_like_pymavlink(msg: tuple[str, list[Any]], tx_mode: str,
                                                           rx_mode: str) -> None:
    name, args = msg
    tx_fast, tx_ref = pair(tx_mode, sys_id=1, comp_id=1, link_id=3)
    raw = assert_same_encode(tx_fast, tx_ref, builder(name, args))
    if raw is None:  # a value the wire type cannot carry (e.g. a float32 overflow): same error
        return
    rx_fast, rx_ref = pair(rx_mode)
    frames = assert_same_decode(rx_fast, rx_ref, raw)
    # And the decoded fields are those sent (the reference's behaviour, so the fast one's too).
    if frames:
        sent = CLASSES[name](*args)
        for field in sent.get_fieldnames():
            assert exact(getattr(frames[0].msg, field)) == exact(getattr(sent, field)) or isinstance(
                getattr(sent, field), float | list)  # floats are rounded to float32 on the wire
    # Replaying the same datagram is identical too (a replay when signed, accepted when not).
    assert_same_decode(rx_fast, rx_ref, raw)


def test_zero_truncated_payloads_are_padded_like_pymavlink() -> None:
    tx = make_codec("plain", True, sys_id=1, comp_id=1)
    for name in PROJECT_MESSAGES:
        cls = CLASSES[name]
        zeros = [b"" if t == "char" else ([0] * n if n else 0) for t, n in
                 zip(cls.fieldtypes, [dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))[f]
                                      for f in cls.fieldnames], strict=True)]
        raw = tx.encode(cls(*zeros))
        assert raw[1] == 1  # MAVLink 2 keeps one payload byte
        rx_fast, rx_ref = pair("plain")
        (f,) = assert_same_decode(rx_fast, rx_ref, raw)
        assert len(f.msg.get_payload()) == 4 + 1  # sic: pymavlink's _payload starts at byte 6


def test_longer_payload_than_the_class_is_cut_like_pymavlink() -> None:
    # A newer dialect may send extension fields this one does not know.
    msg_id = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
    payload = bytes(range(1, 9 + 6))  # HEARTBEAT has 9 bytes
    header = bytes([0xFD, len(payload), 0, 0, 7, 1, 1]) + msg_id.to_bytes(3, "little")
    crc = x25crc(header[1:] + payload + bytes([CLASSES["HEARTBEAT"].crc_extra])).crc
    raw = header + payload + struct.pack("<H", crc)
    assert mavlink_fast.scan(raw) is not None
    rx_fast, rx_ref = pair("plain")
    (f,) = assert_same_decode(rx_fast, rx_ref, raw)
    assert f.msg.custom_mode == int.from_bytes(payload[:4], "little")


# -- (b) multi-frame datagrams -------------------------------------------------------------


@fuzz
@given(msgs=st.lists(project_message(), min_size=1, max_size=5), tx_mode=st.sampled_from(["plain", "required"]),
       rx_mode=st.sampled_from(RX_MODES))
def test_multi_frame_datagrams_like_pymavlink(msgs: list[tuple[str, list[Any]]], tx_mode: str, rx_mode: str) -> None:
    tx_fast, tx_ref = pair(tx_mode, sys_id=1, comp_id=1)
    parts = [assert_same_encode(tx_fast, tx_ref, builder(name, args)) for name, args in msgs]
    data = b"".join(p for p in parts if p is not None)
    rx_fast, rx_ref = pair(rx_mode)
    assert_same_decode(rx_fast, rx_ref, data)
    assert_same_decode(rx_fast, rx_ref, data)


def test_telemetry_datagram_takes_the_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    tx = make_codec("required", True, sys_id=1, comp_id=1)
    m = tx.mav
    data = (tx.encode(m.attitude_encode(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
            + tx.encode(m.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0.4, 0.5, 0.6))
            + tx.encode(m.actuator_control_target_encode(1000, 0, [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0])))
    assert mavlink_fast.scan(data) is not None
    for fast in (True, False):
        rx = make_codec("required", fast)
        calls: list[str] = []
        monkeypatch.setattr(rx, "_parse", lambda d, out, _c=calls: _c.append("reference"))
        frames = rx.decode(data)
        assert calls == ([] if fast else ["reference"])
        assert [f.name for f in frames] == (["ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET"] if fast
                                            else [])
        assert all(f.signed for f in frames)


# -- (c) mutated frames with valid CRCs, and garbage ---------------------------------------


def _valid_frames() -> list[bytes]:
    out = []
    for mode, key in (("required", KEY), ("required", OTHER_KEY), ("plain", KEY)):
        tx = make_codec(mode, False, sys_id=1, comp_id=1, key=key, link_id=2)
        m = tx.mav
        out += [
            tx.encode(m.heartbeat_encode(2, 12, 0, 0, 4)),
            tx.encode(m.attitude_encode(1234, 0.5, -0.25, 1.5, 0.125, -2.0, 4.0)),
            tx.encode(m.set_actuator_control_target_encode(987654321, 0, 1, 1, [0.5, -0.5, 0, 0, 0, 0, 0, 1.0])),
            tx.encode(m.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0)),
            tx.encode(m.param_set_encode(1, 1, b"FTC_GAIN", 0.75, 9)),
            tx.encode(m.statustext_encode(4, b"hello", 0, 0)),
        ]
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out.append(bytes(sender.heartbeat_encode(2, 12, 0, 0, 4).pack(sender, force_mavlink1=True)))
    unknown = bytes([0xFD, 3, 0, 0, 0, 1, 1]) + (0xABCD).to_bytes(3, "little") + b"\x01\x02\x03"
    out.append(unknown + struct.pack("<H", x25crc(unknown[1:] + b"\x00").crc))
    return out


VALID = _valid_frames()


def fix_frames(data: bytearray, resign: bool) -> None:
    """Recompute the CRC (and, if asked, the signature with KEY) of every MAVLink 2 frame."""
    pos = 0
    while pos + 12 <= len(data) and data[pos] == 0xFD:
        mlen, signed = data[pos + 1], data[pos + 2] & 1
        crc_at, end = pos + 10 + mlen, pos + 12 + mlen + 13 * signed
        if end > len(data):
            return
        cls = mavlink2.mavlink_map.get(int.from_bytes(data[pos + 7 : pos + 10], "little"))
        crc = x25crc(bytes(data[pos + 1 : crc_at]) + bytes([cls.crc_extra if cls else 0])).crc
        data[crc_at : crc_at + 2] = struct.pack("<H", crc)
        if signed and resign:
            data[end - 6 : end] = hashlib.sha256(KEY + bytes(data[pos : end - 6])).digest()[:6]
        pos = end


@fuzz
@given(
    picks=st.lists(st.sampled_from(range(len(VALID))), min_size=1, max_size=3),
    mutations=st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=4),
    fix=st.booleans(),
    resign=st.booleans(),
    head=st.one_of(st.just(b""), st.binary(max_size=8)),
    tail=st.one_of(st.just(b""), st.binary(max_size=20)),
    rx_mode=st.sampled_from(RX_MODES),
)
def test_mutated_datagrams_like_pymavlink(picks: list[int], mutations: list[tuple[int, int]], fix: bool,
                                          resign: bool, head: bytes, tail: bytes, rx_mode: str) -> None:
    frame = bytearray(b"".join(VALID[i] for i in picks))
    for pos, value in mutations:
        frame[pos % len(frame)] = value
    if fix:
        fix_frames(frame, resign)
    rx_fast, rx_ref = pair(rx_mode)
    for data in (bytes(frame), head + bytes(frame) + tail, bytes(frame)):
        assert_same_decode(rx_fast, rx_ref, data)


@fuzz
@given(data=st.binary(max_size=300), rx_mode=st.sampled_from(RX_MODES))
def test_garbage_like_pymavlink(data: bytes, rx_mode: str) -> None:
    rx_fast, rx_ref = pair(rx_mode)
    for d in (data, b"\xfd" + data, VALID[1] + data):
        assert_same_decode(rx_fast, rx_ref, d)


# -- signing sequences: P2, replay, stale streams, the whitelist ---------------------------


@fuzz
@given(steps=st.lists(st.tuples(st.sampled_from(["legit", "replay", "forged", "future_forged", "future_legit",
                                                  "stale", "unsigned_cmd", "unsigned_hb", "tick"]),
                                st.integers(0, 2)), min_size=1, max_size=12),
       rx_mode=st.sampled_from(["required", "optional"]))
def test_signing_sequences_like_pymavlink(steps: list[tuple[str, int]], rx_mode: str) -> None:
    clock = FakeClock()
    rx_fast, rx_ref = pair(rx_mode, clock=clock)
    senders = {
        "legit": make_codec("required", False, sys_id=1, comp_id=1, link_id=0, clock=clock),
        "forged": make_codec("required", False, sys_id=1, comp_id=1, key=OTHER_KEY, clock=clock),
        "future_forged": make_codec("required", False, sys_id=1, comp_id=1, key=OTHER_KEY,
                                    clock=FakeClock(T0_US + 50 * YEAR_US)),
        "future_legit": make_codec("required", False, sys_id=2, comp_id=1, clock=FakeClock(T0_US + 30_000_000)),
        "stale": make_codec("required", False, sys_id=3, comp_id=1, clock=FakeClock(T0_US - 61_000_000)),
        "unsigned": make_codec("plain", False, sys_id=1, comp_id=1),
    }
    sent: list[bytes] = []
    for kind, n in steps:
        if kind == "tick":
            clock.t_us += 20_000_000 * (n + 1)
            continue
        if kind == "replay":
            if not sent:
                continue
            data = sent[n % len(sent)]
        else:
            tx = senders["unsigned" if kind.startswith("unsigned") else kind]
            m = tx.mav
            msgs = [m.heartbeat_encode(2, 12, 0, 0, 4) if kind == "unsigned_hb" else
                    m.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, float(i)) for i in range(n + 1)]
            data = b"".join(tx.encode(x) for x in msgs)
            sent.append(data)
        assert_same_decode(rx_fast, rx_ref, data)


def test_forged_future_frame_does_not_poison_the_fast_path() -> None:
    rx_fast, rx_ref = pair("required")
    forger = make_codec("required", True, sys_id=1, comp_id=1, key=OTHER_KEY, clock=FakeClock(T0_US + 50 * YEAR_US))
    legit = make_codec("required", True, sys_id=1, comp_id=1)
    assert assert_same_decode(rx_fast, rx_ref, forger.encode(forger.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0,
                                                                                           0, 0, 0, 0))) == []
    assert rx_fast.counters.bad_signature == 1
    frames = assert_same_decode(rx_fast, rx_ref, legit.encode(legit.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0,
                                                                                           0, 0, 0, 0)))
    assert [f.signed for f in frames] == [True]


# -- encode: messages are packed by pymavlink itself; framing a packed payload (the per-sample
# path) is compared with pymavlink in test_payload_encode.py ------------------------------


def test_encode_of_a_foreign_object_is_a_link_error_in_both_paths() -> None:
    for fast in (True, False):
        with pytest.raises(LinkError):
            make_codec("plain", fast).encode(object())


# -- Frame construction --------------------------------------------------------------------


def test_fast_frame_constructor_equals_the_dataclass() -> None:
    args = ("msg", 30, "ATTITUDE", 1, 2, True, 3, b"raw")
    f = _new_frame(*args)
    assert f == Frame(*args) and hash(f) == hash(Frame(*args)) and type(f) is Frame
    assert dataclasses.astuple(f) == args
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.signed = False  # type: ignore[misc]


def test_nan_fields_survive_bit_for_bit() -> None:
    tx = make_codec("plain", True, sys_id=1, comp_id=1)
    nan = struct.unpack("<f", b"\x01\x00\xc0\x7f")[0]  # a NaN with a payload
    raw = tx.encode(tx.mav.attitude_encode(1, nan, math.inf, -math.inf, -0.0, 0, 0))
    rx_fast, rx_ref = pair("plain")
    (f,) = assert_same_decode(rx_fast, rx_ref, raw)
    assert struct.pack("<f", f.msg.roll) == b"\x01\x00\xc0\x7f" and math.copysign(1, f.msg.rollspeed) == -1


# -- what falls back -----------------------------------------------------------------------


def test_empty_payload_frame_like_pymavlink() -> None:
    msg_id = mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST
    header = bytes([0xFD, 0, 0, 0, 9, 1, 1]) + msg_id.to_bytes(3, "little")
    raw = header + struct.pack("<H", x25crc(header[1:] + bytes([CLASSES["PARAM_REQUEST_LIST"].crc_extra])).crc)
    assert mavlink_fast.scan(raw) is not None
    rx_fast, rx_ref = pair("plain")
    (f,) = assert_same_decode(rx_fast, rx_ref, raw)
    assert (f.msg.target_system, f.msg.target_component) == (0, 0)


@pytest.mark.parametrize(
    "datagram",
    [
        VALID[-2],  # MAVLink 1
        VALID[-1],  # unknown id
        VALID[1][:-1],  # truncated
        VALID[1] + b"\x00",  # trailing garbage
        b"\x00" + VALID[1],  # leading garbage
        bytes([VALID[1][0], VALID[1][1], 0x02]) + VALID[1][3:],  # unknown incompat flag
        VALID[13][:-1] + bytes([VALID[13][-1] ^ 1]),  # bad CRC (an unsigned ATTITUDE)
    ],
)
def test_scan_refuses_what_it_does_not_mirror(datagram: bytes) -> None:
    assert mavlink_fast.scan(datagram) is None
    for mode in RX_MODES:
        rx_fast, rx_ref = pair(mode)
        assert_same_decode(rx_fast, rx_ref, datagram)


def test_a_class_without_a_plan_takes_the_pymavlink_path(monkeypatch: pytest.MonkeyPatch) -> None:
    cls = CLASSES["ATTITUDE"]
    monkeypatch.setitem(mavlink_fast._PLANS, cls, None)
    monkeypatch.setitem(mavlink_fast._BY_ID, cls.id, None)
    tx_fast, tx_ref = pair("required", sys_id=1, comp_id=1)
    raw = assert_same_encode(tx_fast, tx_ref, lambda m: m.attitude_encode(1, 0.5, 0, 0, 0, 0, 0))
    assert raw is not None and mavlink_fast.scan(raw) is None
    rx_fast, rx_ref = pair("required")
    assert len(assert_same_decode(rx_fast, rx_ref, raw)) == 1


def test_a_pymavlink_callback_disables_the_fast_path() -> None:
    tx = make_codec("plain", True, sys_id=1, comp_id=1)
    raw = tx.encode(tx.mav.heartbeat_encode(2, 12, 0, 0, 4))
    seen: list[str] = []
    for fast in (True, False):
        rx = make_codec("plain", fast)
        rx.mav.set_callback(lambda m: seen.append(m.get_type()))
        assert [f.name for f in rx.decode(raw)] == ["HEARTBEAT"]
    assert seen == ["HEARTBEAT", "HEARTBEAT"]


def test_one_new_plan_per_datagram(monkeypatch: pytest.MonkeyPatch) -> None:
    """A plan costs about 2 ms the first time an id is met: a datagram of frames of many new
    ids compiles one and goes to pymavlink, instead of stalling its caller for each."""
    codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mavlink2.MAVLink_system_time_message(1, 2), mavlink2.MAVLink_ping_message(1, 2, 3, 4),
            mavlink2.MAVLink_auth_key_message(b"k")]
    data = b"".join(bytes(m.pack(codec)) for m in msgs)
    ids = [m.get_msgId() for m in msgs]
    monkeypatch.setattr(mavlink_fast, "_BY_ID", {k: v for k, v in mavlink_fast._BY_ID.items() if k not in ids})
    assert mavlink_fast.scan(data) is None
    assert [i in mavlink_fast._BY_ID for i in ids] == [True, False, False]
    assert mavlink_fast.scan(data) is None and mavlink_fast.scan(data) is not None   # one more per call
