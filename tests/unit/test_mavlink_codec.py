"""Tests of ftc_common.mavlink.codec: round trips, drop reasons, traps P1-P4, fuzzing."""

from __future__ import annotations

import hashlib
import logging
import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from ftc_common.errors import ConfigError, LinkError, SigningError
from ftc_common.mavlink.codec import DropCounters, Frame, MavCodec, all_finite
from ftc_common.mavlink.signing import SigningConfig

KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
T0_US = 1_700_000_000_000_000  # 2023-11-14, a fixed "now" for every fake clock
YEAR_US = 365 * 24 * 3600 * 1_000_000


class FakeClock:
    """Unix microseconds, advanced by hand."""

    def __init__(self, t_us: int = T0_US) -> None:
        self.t_us = t_us

    def __call__(self) -> int:
        return self.t_us


def signed_codec(sys_id: int, comp_id: int, *, key: bytes = KEY, link_id: int = 0, clock: FakeClock | None = None,
                 require_signed: bool = True) -> MavCodec:
    cfg = SigningConfig(key=key, link_id=link_id, require_signed=require_signed)
    return MavCodec(system_id=sys_id, component_id=comp_id, signing=cfg, now_us=clock or FakeClock())


def plain_codec(sys_id: int, comp_id: int) -> MavCodec:
    return MavCodec(system_id=sys_id, component_id=comp_id, now_us=FakeClock())


def build(mav: Any, name: str) -> Any:
    """One message of each type the project uses, with float32-exact values."""
    if name == "HEARTBEAT":
        return mav.heartbeat_encode(2, 12, 0, 0, 4)
    if name == "ATTITUDE":
        return mav.attitude_encode(1234, 0.5, -0.25, 1.5, 0.125, -2.0, 4.0)
    if name == "SET_ACTUATOR_CONTROL_TARGET":
        return mav.set_actuator_control_target_encode(987654321, 0, 1, 1, [0.5, -0.5, 0.25, 0, 0, 0, 0, 1.0])
    if name == "COMMAND_LONG":
        return mav.command_long_encode(1, 1, 400, 0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.5)
    if name == "PARAM_SET":
        return mav.param_set_encode(1, 1, b"FTC_GAIN", 0.75, 9)
    raise AssertionError(name)


MESSAGES = ["HEARTBEAT", "ATTITUDE", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "PARAM_SET"]


def fields_of(msg: Any) -> dict[str, object]:
    return {n: getattr(msg, n) for n in msg.get_fieldnames()}


def unknown_id_frame(msg_id: int = 0xABCD, signed: bool = False) -> bytes:
    assert msg_id not in mavlink2.mavlink_map
    payload = b"\x01\x02\x03"
    header = bytes([0xFD, len(payload), 0x01 if signed else 0, 0, 0, 1, 1]) + msg_id.to_bytes(3, "little")
    return header + payload + b"\x00\x00" + (bytes(13) if signed else b"")


# -- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", MESSAGES)
def test_signed_round_trip(name: str) -> None:
    tx, rx = signed_codec(1, 1, link_id=7), signed_codec(255, 190)
    sent = build(tx.mav, name)
    frames = rx.decode(tx.encode(sent))
    assert len(frames) == 1
    f = frames[0]
    assert isinstance(f, Frame)
    assert (f.name, f.msg_id, f.sys_id, f.comp_id, f.signed, f.link_id) == (name, sent.get_msgId(), 1, 1, True, 7)
    assert fields_of(f.msg) == fields_of(sent)
    assert rx.counters == DropCounters(accepted=1)


@pytest.mark.parametrize("name", MESSAGES)
def test_unsigned_round_trip(name: str) -> None:
    tx, rx = plain_codec(1, 1), plain_codec(255, 190)
    sent = build(tx.mav, name)
    (f,) = rx.decode(tx.encode(sent))
    assert (f.name, f.signed, f.link_id) == (name, False, None)
    assert fields_of(f.msg) == fields_of(sent)


def test_sequence_numbers_increment_and_wrap() -> None:
    tx = plain_codec(1, 1)
    seqs = [tx.encode(build(tx.mav, "HEARTBEAT"))[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]


def test_several_frames_in_one_datagram_and_truncated_tail() -> None:
    tx, rx = signed_codec(1, 1), signed_codec(255, 190)
    a, b = tx.encode(build(tx.mav, "ATTITUDE")), tx.encode(build(tx.mav, "COMMAND_LONG"))
    c = tx.encode(build(tx.mav, "PARAM_SET"))
    frames = rx.decode(a + b + c[:7])
    assert [f.name for f in frames] == ["ATTITUDE", "COMMAND_LONG"]
    assert rx.counters.truncated == 1
    # The leftover bytes do not join the next datagram.
    assert [f.name for f in rx.decode(c)] == ["PARAM_SET"]


def test_signed_frames_to_a_codec_without_signing_are_not_marked_signed() -> None:
    tx, rx = signed_codec(1, 1), plain_codec(255, 190)
    (f,) = rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG")))
    assert f.signed is False and f.link_id is None


# -- drop reasons --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["COMMAND_LONG", "PARAM_SET", "SET_ACTUATOR_CONTROL_TARGET", "ATTITUDE"])
def test_unsigned_frame_dropped_when_signing_required(name: str) -> None:
    tx, rx = plain_codec(1, 1), signed_codec(255, 190)
    assert rx.decode(tx.encode(build(tx.mav, name))) == []
    assert rx.counters == DropCounters(unsigned=1)


@pytest.mark.parametrize("name", ["HEARTBEAT", "RADIO_STATUS"])
def test_whitelisted_unsigned_frames_accepted_but_not_signed(name: str) -> None:
    tx, rx = plain_codec(1, 1), signed_codec(255, 190)
    msg = build(tx.mav, "HEARTBEAT") if name == "HEARTBEAT" else tx.mav.radio_status_encode(1, 2, 3, 4, 5, 6, 7)
    (f,) = rx.decode(tx.encode(msg))
    assert f.name == name and f.signed is False


def test_unsigned_accepted_when_signing_configured_but_not_required() -> None:
    tx, rx = plain_codec(1, 1), signed_codec(255, 190, require_signed=False)
    (f,) = rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG")))
    assert f.signed is False


@pytest.mark.parametrize("name", ["COMMAND_LONG", "HEARTBEAT"])
def test_wrong_key_dropped_as_bad_signature(name: str) -> None:
    # P3: a badly signed HEARTBEAT is not let through by the unsigned whitelist.
    tx, rx = signed_codec(1, 1, key=OTHER_KEY), signed_codec(255, 190)
    assert rx.decode(tx.encode(build(tx.mav, name))) == []
    assert rx.counters == DropCounters(bad_signature=1)


def test_bad_signature_dropped_even_when_unsigned_allowed() -> None:
    tx, rx = signed_codec(1, 1, key=OTHER_KEY), signed_codec(255, 190, require_signed=False)
    assert rx.decode(tx.encode(build(tx.mav, "HEARTBEAT"))) == []
    assert rx.counters.bad_signature == 1


@pytest.mark.parametrize("name", ["COMMAND_LONG", "HEARTBEAT"])
def test_replayed_frame_dropped(name: str) -> None:
    tx, rx = signed_codec(1, 1), signed_codec(255, 190)
    raw = tx.encode(build(tx.mav, name))
    assert len(rx.decode(raw)) == 1
    assert rx.decode(raw) == []
    assert rx.counters == DropCounters(accepted=1, replay=1)
    # The stream keeps working with fresh timestamps.
    assert len(rx.decode(tx.encode(build(tx.mav, name)))) == 1


def test_streams_are_keyed_by_link_id() -> None:
    rx = signed_codec(255, 190)
    a, b = signed_codec(1, 1, link_id=1), signed_codec(1, 1, link_id=2)
    a.encode(build(a.mav, "HEARTBEAT"))  # a is one timestamp ahead of b
    assert len(rx.decode(a.encode(build(a.mav, "COMMAND_LONG")))) == 1
    assert len(rx.decode(b.encode(build(b.mav, "COMMAND_LONG")))) == 1  # older, but another stream


def test_new_stream_more_than_a_minute_behind_dropped() -> None:
    tx = signed_codec(1, 1, clock=FakeClock(T0_US))
    rx = signed_codec(255, 190, clock=FakeClock(T0_US + 61_000_000))
    assert rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG"))) == []
    assert rx.counters == DropCounters(stale_stream=1)
    ok = signed_codec(2, 1, clock=FakeClock(T0_US + 2_000_000))
    assert len(rx.decode(ok.encode(build(ok.mav, "COMMAND_LONG")))) == 1


def test_a_refused_stale_stream_says_why(caplog: pytest.LogCaptureFixture) -> None:
    """A receiver restarted with a saved timestamp an hour ahead of its clock refuses a sender
    with a correct clock as stale_stream, and says so: the counter, the stream in
    ``stale_streams`` (for the adapter to answer), and a log line naming the cause, at most
    one a second."""
    from ftc_common.mavlink.codec import StaleStream

    clock = FakeClock(T0_US)
    tx = signed_codec(255, 190, link_id=1, clock=clock)
    rx = signed_codec(1, 1, clock=clock)
    rx._state.observe(rx._state.timestamp + 3600 * 100_000)   # as if restored an hour ahead
    with caplog.at_level("WARNING", logger="ftc_common.mavlink.codec"):
        for _ in range(3):
            assert rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG"))) == []
            (stale,) = rx.stale_streams
        clock.t_us += 1_000_000
        assert rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG"))) == []
    assert rx.counters == DropCounters(stale_stream=4)
    assert isinstance(stale, StaleStream) and (stale.sys_id, stale.comp_id, stale.link_id) == (
        255, 190, 1)
    assert 3599 < stale.behind_s < 3601 and 3599 < stale.local_ahead_s < 3601
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2                                       # one a second
    assert "sysid 255 compid 190 link 1" in lines[0] and "3600 s behind" in lines[0]
    assert "this side's signing timestamp is 3600 s ahead of its clock" in lines[0]
    assert "stale_stream" in lines[0] and "(2 more since the last line)" in lines[1]
    # A signed HEARTBEAT is judged by its signature too, though HEARTBEAT may come unsigned.
    assert rx.decode(tx.encode(build(tx.mav, "HEARTBEAT"))) == []
    assert len(rx.stale_streams) == 1 and rx.counters.stale_stream == 5
    forged = signed_codec(255, 190, key=OTHER_KEY, link_id=1, clock=clock)
    assert rx.decode(forged.encode(build(forged.mav, "COMMAND_LONG"))) == []
    assert rx.stale_streams == []                                # a bad HMAC is not "stale"


def test_a_sender_behind_is_named_as_the_cause(caplog: pytest.LogCaptureFixture) -> None:
    tx = signed_codec(1, 1, clock=FakeClock(T0_US))
    rx = signed_codec(255, 190, clock=FakeClock(T0_US + 120_000_000))
    with caplog.at_level("WARNING", logger="ftc_common.mavlink.codec"):
        assert rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG"))) == []
    (stale,) = rx.stale_streams
    assert stale.local_ahead_s == 0 and "sender's signing clock is behind" in caplog.text


def test_mavlink1_frame_dropped_when_signing_required() -> None:
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = signed_codec(255, 190)
    for name in ("HEARTBEAT", "COMMAND_LONG"):
        raw = build(sender, name).pack(sender, force_mavlink1=True)
        assert raw[0] == 0xFE
        assert rx.decode(raw) == []
    assert rx.counters == DropCounters(mavlink1=2)
    # Without signing, MAVLink 1 is still understood.
    (f,) = plain_codec(255, 190).decode(build(sender, "COMMAND_LONG").pack(sender, force_mavlink1=True))
    assert f.name == "COMMAND_LONG"


@pytest.mark.parametrize("signed", [False, True])
def test_unknown_message_id_counted_never_returned(signed: bool) -> None:
    for rx in (plain_codec(255, 190), signed_codec(255, 190)):
        assert rx.decode(unknown_id_frame(signed=signed)) == []
        assert rx.counters == DropCounters(unknown_id=1)


def test_crc_and_garbage_counted() -> None:
    tx, rx = plain_codec(1, 1), plain_codec(255, 190)
    raw = bytearray(tx.encode(build(tx.mav, "ATTITUDE")))
    raw[12] ^= 0xFF
    assert rx.decode(bytes(raw)) == []
    assert rx.counters.crc == 1
    assert rx.decode(b"hello world") == []
    assert rx.counters.bad_data == 1


# -- P2: the replay window cannot be poisoned ----------------------------------------------


def test_forged_far_future_frame_does_not_block_legitimate_sender() -> None:
    rx = signed_codec(255, 190)
    legit = signed_codec(1, 1, link_id=0)
    forger = signed_codec(1, 1, key=OTHER_KEY, link_id=0, clock=FakeClock(T0_US + 50 * YEAR_US))
    assert rx.decode(forger.encode(build(forger.mav, "COMMAND_LONG"))) == []
    assert rx.counters.bad_signature == 1
    frames = rx.decode(legit.encode(build(legit.mav, "COMMAND_LONG")))
    assert [f.signed for f in frames] == [True]
    # Nor did the forged timestamp drag the local clock forward.
    rx_ts, legit_ts = rx.signing_timestamp, legit.signing_timestamp
    assert rx_ts is not None and legit_ts is not None and rx_ts < legit_ts + 1_000_000


def test_stock_pymavlink_is_poisoned_which_is_why_we_override() -> None:
    stock = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    stock.robust_parsing = True
    stock.signing.secret_key = KEY
    stock.signing.timestamp = MavCodec(system_id=9, component_id=9, signing=SigningConfig(key=KEY),
                                       now_us=FakeClock()).signing_timestamp
    forger = signed_codec(1, 1, key=OTHER_KEY, clock=FakeClock(T0_US + 50 * YEAR_US))
    legit = signed_codec(1, 1)
    stock.parse_buffer(forger.encode(build(forger.mav, "COMMAND_LONG")))
    (m,) = stock.parse_buffer(legit.encode(build(legit.mav, "COMMAND_LONG")))
    if m.get_type() != "BAD_DATA":
        pytest.skip("this pymavlink no longer has trap P2")
    assert m.reason == "Invalid signature"


# -- P1: fail closed -----------------------------------------------------------------------


def test_decode_raises_if_signing_switched_off() -> None:
    tx, rx = plain_codec(1, 1), signed_codec(255, 190)
    assert rx.signing_active
    rx.mav.signing.secret_key = None  # what mavutil's auto_mavlink_version effectively does
    assert not rx.signing_active
    with pytest.raises(SigningError):
        rx.decode(tx.encode(build(tx.mav, "COMMAND_LONG")))
    with pytest.raises(SigningError):
        rx.encode(build(rx.mav, "HEARTBEAT"))


def test_signing_active_false_without_signing_and_on_policy_change() -> None:
    assert not plain_codec(1, 1).signing_active
    rx = signed_codec(255, 190)
    rx.mav.signing.allow_unsigned_callback = lambda mav, msg_id: True
    assert not rx.signing_active


def test_ignore_crc_environment_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mavlink2, "MAVLINK_IGNORE_CRC", "0")  # any non-empty string disables CRCs
    with pytest.raises(ConfigError, match="MAV_IGNORE_CRC"):
        plain_codec(1, 1)


def test_mav_send_is_refused_and_bad_fields_raise_link_error() -> None:
    codec = plain_codec(1, 1)
    with pytest.raises(LinkError):
        codec.mav.send(build(codec.mav, "HEARTBEAT"))
    with pytest.raises(LinkError):
        codec.encode(codec.mav.heartbeat_encode(300, 0, 0, 0, 0))
    with pytest.raises(ConfigError):
        MavCodec(system_id=256, component_id=1)


def test_key_never_logged(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    rx, forger = signed_codec(255, 190), signed_codec(1, 1, key=OTHER_KEY)
    rx.decode(forger.encode(build(forger.mav, "COMMAND_LONG")))
    rx.decode(b"\xfd" + bytes(40))
    for key in (KEY, OTHER_KEY):
        assert key.hex() not in caplog.text and repr(key) not in caplog.text


# -- non-finite fields ---------------------------------------------------------------------


def test_non_finite_fields_are_returned_and_detected() -> None:
    tx, rx = signed_codec(1, 1), signed_codec(255, 190)
    (att,) = rx.decode(tx.encode(tx.mav.attitude_encode(1, math.nan, 0, 0, 0, 0, 0)))
    controls = [0.0, 0.0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0]
    (act,) = rx.decode(tx.encode(tx.mav.set_actuator_control_target_encode(1, 0, 1, 1, controls)))
    (cmd,) = rx.decode(tx.encode(tx.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, -math.inf)))
    assert not all_finite(att.msg) and not all_finite(act.msg) and not all_finite(cmd.msg)
    for name in MESSAGES:
        (f,) = rx.decode(tx.encode(build(tx.mav, name)))
        assert all_finite(f.msg)


# -- fuzzing: decode never raises ----------------------------------------------------------


def _valid_frames() -> list[bytes]:
    signer, plain = signed_codec(1, 1), plain_codec(1, 1)
    return [c.encode(build(c.mav, n)) for c in (signer, plain) for n in MESSAGES]


VALID = _valid_frames()


def _fix_crc(frame: bytearray) -> None:
    """Recompute the CRC of a MAVLink 2 frame in place (when its length byte still fits)."""
    plen = frame[1]
    end = 10 + plen
    if frame[0] != 0xFD or end + 2 > len(frame):
        return
    msg_id = int.from_bytes(frame[7:10], "little")
    cls = mavlink2.mavlink_map.get(msg_id)
    crc = x25crc(bytes(frame[1:end]) + bytes([cls.crc_extra if cls else 0]))
    frame[end : end + 2] = struct.pack("<H", crc.crc)


def _check(codec: MavCodec, data: bytes) -> None:
    before = codec.counters.accepted
    frames = codec.decode(data)
    assert all(isinstance(f, Frame) for f in frames)
    assert codec.counters.accepted - before == len(frames)
    assert codec.counters.internal_error == 0


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_decode_never_raises_on_arbitrary_bytes(data: bytes) -> None:
    for codec in (plain_codec(2, 1), signed_codec(2, 1)):
        _check(codec, data)
        _check(codec, b"\xfd" + data)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    index=st.sampled_from(range(len(VALID))),
    mutations=st.lists(st.tuples(st.integers(0, 80), st.integers(0, 255)), min_size=1, max_size=4),
    resign=st.booleans(),
    tail=st.binary(max_size=20),
)
def test_decode_never_raises_on_mutated_frames_with_valid_crc(
    index: int, mutations: list[tuple[int, int]], resign: bool, tail: bytes
) -> None:
    frame = bytearray(VALID[index])
    for pos, value in mutations:
        frame[pos % len(frame)] = value
    _fix_crc(frame)
    if resign and frame[0] == 0xFD and frame[2] & 1 and len(frame) > 13:
        # Re-sign as a key holder would, so that mutated payloads reach the accepted path.
        frame[-6:] = hashlib.sha256(KEY + bytes(frame[:-6])).digest()[:6]
    for codec in (plain_codec(2, 1), signed_codec(2, 1), signed_codec(2, 1, require_signed=False)):
        _check(codec, bytes(frame) + tail)
        _check(codec, bytes(frame))


@pytest.mark.parametrize("fast", [True, False])
def test_own_frame_reflected_back_is_dropped_and_counted(fast: bool) -> None:
    """P5: a frame carrying the receiver's own ids verifies (it was signed with our key) but
    was sent by us; accepting it would let whoever reflected it pass for a peer."""
    clock = FakeClock()
    me = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=KEY), now_us=clock, fast=fast)
    ours = me.encode(build(me.mav, "HEARTBEAT"))
    assert me.decode(ours) == []
    assert me.counters == DropCounters(own_frame=1)
    other = signed_codec(255, 190, clock=clock)
    assert [f.name for f in other.decode(ours)] == ["HEARTBEAT"]  # the same bytes are fine elsewhere


# -- bounded work per datagram -------------------------------------------------------------


def packed_requests(tx: MavCodec, size: int = 65507) -> bytes:
    """One UDP datagram packed with PARAM_REQUEST_LIST frames, each encoded on its own (4679
    unsigned, or 2426 signed, in 64 KB)."""
    frames: list[bytes] = []
    total = 0
    while True:
        frame = tx.encode(tx.mav.param_request_list_encode(1, 1))
        if total + len(frame) > size:
            return b"".join(frames)
        frames.append(frame)
        total += len(frame)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("signed", [True, False])
def test_max_frames_bounds_the_frames_looked_at_per_datagram(fast: bool, signed: bool) -> None:
    tx = signed_codec(254, 190) if signed else plain_codec(254, 190)
    data = packed_requests(tx)
    assert len(data) > 65_000 and len(data) // (27 if signed else 14) in (2426, 4679)

    def rx() -> MavCodec:
        return MavCodec(system_id=1, component_id=1, now_us=FakeClock(), fast=fast, max_frames=16,
                        signing=SigningConfig(key=KEY) if signed else None)

    bounded = rx()
    frames = bounded.decode(data)
    assert [f.name for f in frames] == ["PARAM_REQUEST_LIST"] * 16
    assert all(f.signed is signed for f in frames)
    assert bounded.counters == DropCounters(accepted=16, oversized=1)
    # Up to the bound nothing differs from no bound.
    n = len(data) // (27 if signed else 14)
    exact = rx()
    assert len(exact.decode(data[:16 * len(data) // n])) == 16
    assert exact.counters == DropCounters(accepted=16)
    unbounded = signed_codec(1, 1) if signed else plain_codec(1, 1)
    assert len(unbounded.decode(data)) == n and unbounded.counters.oversized == 0


def test_max_frames_bounds_the_parse_steps_in_garbage() -> None:
    """Garbage goes through pymavlink's parser one step per frame-like run: with the bound,
    a 64 KB datagram of random bytes costs at most 16 steps."""
    import random

    data = random.Random(3).randbytes(65000)
    rx = MavCodec(system_id=1, component_id=1, now_us=FakeClock(), max_frames=16)
    assert rx.decode(data) == []
    c = rx.counters
    assert c.oversized == 1 and c.bad_data + c.crc + c.unknown_id <= 16


@pytest.mark.parametrize("bad", ["max", "zero"])
def test_max_frames_must_be_positive(bad: str) -> None:
    with pytest.raises(ConfigError):
        MavCodec(system_id=1, component_id=1, max_frames=0 if bad == "zero" else 2.5)  # type: ignore[arg-type]


def _pymavlink_counts(data: bytes) -> dict[str, int]:
    """What stock pymavlink's robust parser reports for a datagram, in the codec's terms."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    counts = {"accepted": 0, "crc": 0, "bad_data": 0, "truncated": 0, "unknown_id": 0}
    m = mav.parse_char(data)
    while m is not None:
        if m.get_msgId() == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            counts["unknown_id"] += 1
        elif m.get_type() == "BAD_DATA":
            counts["crc" if "CRC" in str(m.reason) else "bad_data"] += 1
        else:
            counts["accepted"] += 1
        m = mav.parse_char(b"")
    counts["truncated"] = int(mav.buf_len() > 0)
    return counts


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=200), st.sampled_from(VALID)), max_size=6))
def test_garbage_is_skipped_as_pymavlink_skips_it(parts: list[bytes]) -> None:
    """The codec finds runs of bytes that start no frame with bytes.find instead of
    pymavlink's loop over them; the counts are those of stock pymavlink."""
    data = b"".join(parts)
    rx = MavCodec(system_id=2, component_id=1, now_us=FakeClock(), fast=False)
    rx.decode(data)
    got = {k: getattr(rx.counters, k) for k in ("accepted", "crc", "bad_data", "truncated",
                                                 "unknown_id")}
    assert got == _pymavlink_counts(data)
