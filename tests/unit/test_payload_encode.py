"""Frames from packed payloads (``MavCodec.encode_payload``): the same bytes, sequence numbers
and signing state as encoding the pymavlink messages, for the telemetry the vehicle sends and
the correction the service sends."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig
from ftc_common.mavlink.telemetry import telemetry_messages, telemetry_payloads
from gcs_service.core.channel import Correction
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID, encode_correction

KEY = bytes(range(32))
T0_US = 1_700_000_000_000_000


def pair(signed: bool) -> tuple[MavCodec, MavCodec]:
    """Two codecs in the same state, on a fixed clock."""
    def make() -> MavCodec:
        signing = SigningConfig(key=KEY, link_id=3) if signed else None
        return MavCodec(system_id=1, component_id=1, signing=signing, now_us=lambda: T0_US)
    return make(), make()


f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
anyf = st.one_of(f32, st.just(0.0), st.just(-0.0), st.just(math.inf), st.just(math.nan))


@settings(max_examples=200, deadline=None)
@given(t_us=st.integers(0, 2**32 * 1000 - 1), y=st.tuples(anyf, anyf, anyf), u=st.tuples(anyf, anyf),
       a=st.tuples(anyf, anyf), q=anyf, signed=st.booleans())
def test_telemetry_payloads_frame_as_the_messages(t_us, y, u, a, q, signed) -> None:
    """Any values the wire can carry (zeros, which MAVLink 2 truncates, signed zeros, inf,
    NaN): three frames of the same bytes, twice in a row (sequence numbers and signing
    timestamps advance alike)."""
    by_msg, by_payload = pair(signed)
    for one_by_one in (True, False):
        want = [by_msg.encode(m) for m in telemetry_messages(t_us, y, u, a, q)]
        payloads = telemetry_payloads(t_us, y, u, a, q)
        got = ([by_payload.encode_payload(i, p) for i, p in payloads] if one_by_one
               else by_payload.encode_payloads(payloads))
        assert got == want
    assert by_payload.mav.seq == by_msg.mav.seq == 6
    assert by_payload.signing_timestamp == by_msg.signing_timestamp


def test_the_ids_are_those_of_the_messages() -> None:
    msgs = telemetry_messages(4000, (1.0, 2.0, 3.0), (4.0, 5.0), (6.0, 7.0), 8.0)
    ids = [i for i, _ in telemetry_payloads(4000, (1.0, 2.0, 3.0), (4.0, 5.0), (6.0, 7.0), 8.0)]
    assert ids == [m.get_msgId() for m in msgs]


def test_a_value_beyond_float32_is_refused_as_by_encoding() -> None:
    by_msg, by_payload = pair(False)
    with pytest.raises(LinkError, match="cannot pack"):
        by_msg.encode(telemetry_messages(0, (1e39, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))[1])
    with pytest.raises(LinkError, match="cannot pack telemetry at t = 0 us"):
        telemetry_payloads(0, (1e39, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    assert by_payload.mav.seq == 0


def test_a_time_beyond_time_boot_ms_is_refused_as_by_encoding() -> None:
    """time_boot_ms is uint32: 2^32 ms (49.7 days) does not fit."""
    t_us = 2**32 * 1000
    by_msg, _ = pair(False)
    with pytest.raises(LinkError, match="cannot pack"):
        by_msg.encode(telemetry_messages(t_us, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))[0])
    with pytest.raises(LinkError, match=f"cannot pack telemetry at t = {t_us} us"):
        telemetry_payloads(t_us, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))


def test_unknown_ids_and_wrong_lengths_are_refused_and_change_nothing() -> None:
    codec, _ = pair(True)
    ts = codec.signing_timestamp
    with pytest.raises(LinkError, match="message id 77777: not in the common dialect"):
        codec.encode_payload(77777, b"\x00")
    with pytest.raises(LinkError, match="payload of 27 bytes, expected 28"):
        codec.encode_payload(mavlink2.MAVLINK_MSG_ID_ATTITUDE, bytes(27))
    with pytest.raises(LinkError, match="payload of 27 bytes"):  # checked before any is framed
        codec.encode_payloads([(mavlink2.MAVLINK_MSG_ID_ATTITUDE, bytes(28)),
                               (mavlink2.MAVLINK_MSG_ID_ATTITUDE, bytes(27))])
    assert codec.mav.seq == 0 and codec.signing_timestamp == ts


@settings(max_examples=100, deadline=None)
@given(t_us=st.integers(0, 2**63), u=st.tuples(anyf, anyf), sys_id=st.integers(1, 255),
       signed=st.booleans())
def test_the_correction_frames_as_the_message(t_us, u, sys_id, signed) -> None:
    by_msg, by_payload = pair(signed)
    controls = list(u) + [0.0] * 6
    want = by_msg.encode(by_msg.mav.set_actuator_control_target_encode(
        t_us, 0, sys_id, VEHICLE_COMPID, controls))
    assert encode_correction(by_payload, Correction(sys_id, t_us, u)) == want
    assert by_payload.signing_timestamp == by_msg.signing_timestamp


def test_a_correction_beyond_float32_is_refused() -> None:
    codec, _ = pair(False)
    with pytest.raises(LinkError, match="cannot pack SET_ACTUATOR_CONTROL_TARGET"):
        encode_correction(codec, Correction(1, 4000, (1e39, 0.0)))
    assert codec.mav.seq == 0


def test_the_layouts_are_pymavlinks() -> None:
    """The wire orders the payload packers rely on."""
    att = mavlink2.MAVLink_attitude_message
    pos = mavlink2.MAVLink_local_position_ned_message
    act = mavlink2.MAVLink_actuator_control_target_message
    set_act = mavlink2.MAVLink_set_actuator_control_target_message
    assert att.ordered_fieldnames == ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed",
                                      "pitchspeed", "yawspeed"]
    assert pos.ordered_fieldnames == ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"]
    assert act.ordered_fieldnames == ["time_usec", "controls", "group_mlx"]
    assert set_act.ordered_fieldnames == ["time_usec", "controls", "group_mlx", "target_system",
                                          "target_component"]
    assert [c.unpacker.format for c in (att, pos, act, set_act)] == \
        ["<Iffffff", "<Iffffff", "<Q8fB", "<Q8fBBB"]
    assert struct.calcsize(set_act.unpacker.format) == 43
