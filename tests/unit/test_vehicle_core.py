"""Tests of the pure vehicle (sim_vehicle.core.vehicle, sim_vehicle.core.params): no sockets, no clocks.

Frames are built the way they travel: packed by a client MavCodec and decoded by the vehicle's,
so float32 rounding and NaN transport are the real ones.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.errors import ConfigError
from ftc_common.model.faults import FaultSchedule, disturbance
from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.model.discrete import reference
from ftc_common.model.closed_loop import VehicleDynamics
from sim_vehicle.core.params import ParamTable, default_params
from sim_vehicle.core.vehicle import (CUSTOM_MODE_CORRECTING, CUSTOM_MODE_NOMINAL,
                                      CUSTOM_MODE_WATCHDOG, Vehicle, VehicleSettings)
from tolerance import assert_close, magnitude
from support import f32

ROOT = Path(__file__).resolve().parents[2]
GCS = (254, 190)
REAL32 = mav.MAV_PARAM_TYPE_REAL32
SERVO, MOTOR = mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_UNIT_SYSTEM_MOTOR
WRONG, OK, INTERMITTENT = mav.FAILURE_TYPE_WRONG, mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_INTERMITTENT
ACCEPTED, DENIED, UNSUPPORTED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED


@pytest.fixture(scope="session")
def config(cfg: Any) -> Any:
    return cfg


@pytest.fixture(scope="session")
def gains(paper: Any) -> Any:
    return paper


@pytest.fixture
def make(config: Any, gains: Any):  # type: ignore[no-untyped-def]
    def build(**kw: Any) -> Vehicle:
        return Vehicle(config, gains, VehicleSettings(**kw))
    return build


class Wire:
    """Client codec -> vehicle codec: real frames without sockets."""

    def __init__(self) -> None:
        self.tx = MavCodec(system_id=GCS[0], component_id=GCS[1])
        self.rx = MavCodec(system_id=1, component_id=1)

    def frame(self, msg: Any, *, signed: bool = False) -> Frame:
        (frame,) = self.rx.decode(self.tx.encode(msg))
        return dataclasses.replace(frame, signed=signed) if signed else frame


@pytest.fixture
def wire() -> Wire:
    return Wire()


def param_set(v: Vehicle, wire: Wire, name: str, value: float, **kw: Any) -> list[Any]:
    """What the sender gets, in the order the process sends it: the broadcast echo, then the
    replies for the sender alone."""
    msg = mav.MAVLink_param_set_message(1, 1, name.encode(), value, REAL32)
    replies = v.handle(wire.frame(msg, **kw), v.t_s)
    return v.take_notices() + replies


def inject(v: Vehicle, wire: Wire, unit: float, ftype: float, inst: float, confirmation: int = 0
           ) -> list[Any]:
    msg = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_INJECT_FAILURE, confirmation,
                                           unit, ftype, inst, 0, 0, 0, 0)
    return v.handle(wire.frame(msg), v.t_s)


def correct(v: Vehicle, wire: Wire, time_usec: int, c: list[float], *, now_s: float | None = None,
            target: tuple[int, int] = (1, 1), group: int = 0) -> None:
    msg = mav.MAVLink_set_actuator_control_target_message(time_usec, group, target[0], target[1],
                                                          c + [0.0] * (8 - len(c)))
    assert v.handle(wire.frame(msg), v.t_s if now_s is None else now_s) == []


def types(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


# -- parameters ---------------------------------------------------------------------------


def test_param_list_is_complete_and_indexed(make: Any, wire: Wire) -> None:
    v = make()
    out = v.handle(wire.frame(mav.MAVLink_param_request_list_message(1, 1)), 0.0)
    assert len(out) == len(v.params) == 36
    assert [m.param_index for m in out] == list(range(36))
    assert {m.param_count for m in out} == {36} and {m.param_type for m in out} == {REAL32}
    names = [m.param_id for m in out]
    assert names[:5] == ["SIM_RUN", "SIM_DURATION", "SIM_RATE_HZ", "SIM_LOCKSTEP", "SIM_WDOG_MS"]
    assert "FLT3_GAIN" in names and "UADD_RATE_L" in names
    values = {m.param_id: m.param_value for m in out}
    assert values["SIM_WDOG_MS"] == pytest.approx(5000.0 / v.rate_hz)
    assert values["SIM_RATE_HZ"] == v.rate_hz and values["SIM_RUN"] == 1.0


def test_param_read_by_name_and_index(make: Any, wire: Wire) -> None:
    v = make(hold=True)
    by_name = v.handle(wire.frame(mav.MAVLink_param_request_read_message(1, 1, b"SIM_RUN", -1)), 0.0)
    assert types(by_name) == ["PARAM_VALUE"] and by_name[0].param_value == 0.0
    by_index = v.handle(wire.frame(mav.MAVLink_param_request_read_message(1, 1, b"", 4)), 0.0)
    assert by_index[0].param_id == "SIM_WDOG_MS" and by_index[0].param_index == 4
    for msg in (mav.MAVLink_param_request_read_message(1, 1, b"NOPE", -1),
                mav.MAVLink_param_request_read_message(1, 1, b"", 99)):
        assert types(v.handle(wire.frame(msg), 0.0)) == ["STATUSTEXT"]


def test_param_set_accepted_echoes_value_in_force(make: Any, wire: Wire) -> None:
    v = make()
    out = param_set(v, wire, "SIM_NOISE_VH", 0.1)
    assert types(out) == ["PARAM_VALUE"]
    assert out[0].param_id == "SIM_NOISE_VH" and out[0].param_value == f32(0.1)
    assert v.params["SIM_NOISE_VH"] == f32(0.1)
    # A bound written back exactly as float32 is not refused for rounding.
    assert types(param_set(v, wire, "FLT3_GAIN", -0.9)) == ["PARAM_VALUE"]
    assert types(param_set(v, wire, "FLT1_START", -1)) == ["PARAM_VALUE"]


@pytest.mark.parametrize(("name", "value", "reason"), [
    ("SIM_WDOG_MS", math.nan, "not a finite number"),
    ("SIM_WDOG_MS", math.inf, "not a finite number"),
    ("FLT1_OFFSET", -math.inf, "not a finite number"),
    ("SIM_WDOG_MS", 0.0, "out of range"),
    ("SIM_WDOG_MS", 10001.0, "out of range"),
    ("FLT3_GAIN", -0.95, "out of range"),
    ("FLT1_RAMP_S", 0.0, "out of range"),
    ("FLT1_START", -0.5, "out of range"),
    ("FLT2_DUTY", 1.5, "out of range"),
    ("FLT1_TYPE", 2.5, "not an integer"),
    ("SIM_RUN", 2.0, "out of range"),
    ("SIM_RATE_HZ", 100.0, "read-only"),
    ("SIM_LOCKSTEP", 1.0, "read-only"),
    ("SIM_SEED", 7.0, "read-only"),
])
def test_param_set_refused_echoes_unchanged_value(make: Any, wire: Wire, name: str, value: float,
                                                  reason: str) -> None:
    v = make()
    before = v.params[name]
    out = param_set(v, wire, name, value)
    assert types(out) == ["PARAM_VALUE", "STATUSTEXT"]
    assert out[0].param_id == name and out[0].param_value == f32(before)
    assert v.params[name] == before
    assert out[1].severity == mav.MAV_SEVERITY_WARNING
    assert out[1].text.startswith(f"{name} refused: {reason}")


def test_param_set_echo_goes_to_every_peer_and_the_reason_to_the_sender(make: Any,
                                                                          wire: Wire) -> None:
    """MAVLink broadcasts the PARAM_VALUE answering a PARAM_SET, accepted or not, so that
    every GCS stays in sync; a refusal's reason is for the sender only."""
    v = make()
    msg = mav.MAVLink_param_set_message(1, 1, b"SIM_NOISE_VH", 0.1, REAL32)
    assert v.handle(wire.frame(msg), 0.0) == []
    (echo,) = v.take_notices()
    assert (echo.get_type(), echo.param_id, echo.param_value) == ("PARAM_VALUE", "SIM_NOISE_VH",
                                                                  f32(0.1))
    msg = mav.MAVLink_param_set_message(1, 1, b"SIM_RATE_HZ", 100.0, REAL32)
    (why,) = v.handle(wire.frame(msg), 0.0)
    assert why.get_type() == "STATUSTEXT" and "read-only" in why.text
    (echo,) = v.take_notices()
    assert (echo.param_id, echo.param_value) == ("SIM_RATE_HZ", v.rate_hz)
    # Reads stay replies to the requester.
    read = mav.MAVLink_param_request_read_message(1, 1, b"SIM_RUN", -1)
    assert types(v.handle(wire.frame(read), 0.0)) == ["PARAM_VALUE"] and v.take_notices() == []


def test_param_set_unknown_gets_statustext_only(make: Any, wire: Wire) -> None:
    v = make()
    out = param_set(v, wire, "NO_SUCH", 1.0)
    assert types(out) == ["STATUSTEXT"] and "unknown parameter" in out[0].text


def test_param_set_for_other_system_is_ignored(make: Any, wire: Wire) -> None:
    v = make()
    msg = mav.MAVLink_param_set_message(2, 1, b"SIM_NOISE_VH", 0.5, REAL32)
    assert v.handle(wire.frame(msg), 0.0) == [] and v.params["SIM_NOISE_VH"] == 0.0


def test_param_table_rejects_bad_defaults() -> None:
    kw = dict(rate_hz=250.0, lockstep=False, hold=False, duration_s=0.0, seed=0,
              noise_std=[0, 0, 0], u_add_limit=[3, 3], u_add_rate_limit_per_s=[200, 200])
    assert len(ParamTable(default_params(**kw))) == 36  # type: ignore[arg-type]
    for bad in (dict(u_add_limit=[300, 3]), dict(noise_std=[0, 2, 0]), dict(duration_s=-1.0),
                dict(seed=1 << 30)):
        with pytest.raises(ConfigError):
            ParamTable(default_params(**{**kw, **bad}))  # type: ignore[arg-type]


def test_param_effects(make: Any, wire: Wire) -> None:
    v = make()
    param_set(v, wire, "SIM_WDOG_MS", 100)
    param_set(v, wire, "UADD_LIM_L", 0.25)
    param_set(v, wire, "UADD_RATE_C", 10)
    assert v.guard.timeout_s == pytest.approx(0.1)
    assert v.guard.limit[1] == 0.25 and v.guard.rate_limit_per_s[0] == 10


# -- signing and addressing ---------------------------------------------------------------


def test_unsigned_writes_dropped_silently_when_signing_required(make: Any, wire: Wire) -> None:
    v = make(signing_required=True)
    assert param_set(v, wire, "SIM_NOISE_VH", 0.5) == []
    assert inject(v, wire, SERVO, OK, 1) == []
    read = wire.frame(mav.MAVLink_param_request_list_message(1, 1))
    assert v.handle(read, 0.0) == []
    assert v.drops["unsigned"] == 3 and v.params["SIM_NOISE_VH"] == 0.0
    assert types(param_set(v, wire, "SIM_NOISE_VH", 0.5, signed=True)) == ["PARAM_VALUE"]
    lenient = make(signing_required=True, allow_unsigned_read=True)
    assert len(lenient.handle(read, 0.0)) == 36
    assert param_set(lenient, wire, "SIM_NOISE_VH", 0.5) == []


# -- fault injection ----------------------------------------------------------------------


@pytest.mark.parametrize(("setup", "args", "result"), [
    ({"FLT1_TYPE": 1, "FLT1_OFFSET": 0.5}, (SERVO, WRONG, 1), ACCEPTED),
    ({"FLT2_TYPE": 2}, (SERVO, INTERMITTENT, 2), ACCEPTED),
    ({"FLT1_TYPE": 1, "FLT2_TYPE": 3}, (SERVO, WRONG, 0), ACCEPTED),
    ({"FLT1_TYPE": 1}, (SERVO, WRONG, 0), DENIED),           # FLT2_TYPE = 0: all or nothing
    ({}, (SERVO, WRONG, 1), DENIED),                          # FLT1_TYPE = 0
    ({"FLT1_TYPE": 1}, (SERVO, WRONG, 3), DENIED),            # invalid instance
    ({"FLT1_TYPE": 1}, (SERVO, WRONG, 1.5), DENIED),
    ({"FLT1_TYPE": 1}, (SERVO, WRONG, math.nan), DENIED),     # non-finite
    ({"FLT1_TYPE": 1}, (math.inf, WRONG, 1), DENIED),
    ({"FLT1_TYPE": 1, "FLT1_START": 5, "FLT1_STOP": 2}, (SERVO, WRONG, 1), DENIED),
    ({}, (SERVO, OK, 0), ACCEPTED),
    ({"FLT3_GAIN": 0.3}, (MOTOR, WRONG, 1), ACCEPTED),
    ({"FLT3_GAIN": 0.3}, (MOTOR, WRONG, 0), ACCEPTED),
    ({}, (MOTOR, WRONG, 0), DENIED),                          # FLT3_GAIN = 0
    ({"FLT3_GAIN": 0.3}, (MOTOR, WRONG, 2), DENIED),
    ({}, (MOTOR, OK, 1), ACCEPTED),
    ({"FLT3_GAIN": 0.3}, (MOTOR, INTERMITTENT, 1), UNSUPPORTED),
    ({"FLT1_TYPE": 1}, (SERVO, mav.FAILURE_TYPE_STUCK, 1), UNSUPPORTED),
    ({"FLT1_TYPE": 1}, (SERVO, mav.FAILURE_TYPE_OFF, 1), UNSUPPORTED),
    ({}, (mav.FAILURE_UNIT_SENSOR_GPS, WRONG, 0), UNSUPPORTED),
    ({}, (102.5, WRONG, 1), UNSUPPORTED),
])
def test_inject_failure_results(make: Any, wire: Wire, setup: dict[str, float],
                                args: tuple[float, float, float], result: int) -> None:
    v = make()
    for name, value in setup.items():
        assert types(param_set(v, wire, name, value)) == ["PARAM_VALUE"]
    out = inject(v, wire, *args)
    assert types(out)[0] == "COMMAND_ACK"
    ack = out[0]
    assert (ack.command, ack.result) == (mav.MAV_CMD_INJECT_FAILURE, result)
    assert (ack.target_system, ack.target_component) == GCS
    assert out[1:] and set(types(out[1:])) == {"STATUSTEXT"}
    if result != ACCEPTED:
        assert v.armed == {}


def test_other_commands_unsupported(make: Any, wire: Wire) -> None:
    v = make()
    msg = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    (ack,) = v.handle(wire.frame(msg), 0.0)
    assert (ack.command, ack.result) == (mav.MAV_CMD_COMPONENT_ARM_DISARM, UNSUPPORTED)


_COMMANDS = (mav.MAV_CMD_INJECT_FAILURE, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
             mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_COMPONENT_ARM_DISARM,
             mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_DO_REPOSITION, 0, 65535)
_TARGETS = [(1, 1), (0, 0), (1, 0), (0, 1), (2, 1), (1, 2), (2, 0), (0, 2), (255, 255)]


def _command_msg(kind: str, command: int, target: tuple[int, int], confirmation: int = 0) -> Any:
    # Parameters a real GCS might send: a servo fault, message id 30 off, arm.
    p = (SERVO, WRONG, 1, 0) if command == mav.MAV_CMD_INJECT_FAILURE else (30, -1, 0, 0)
    if kind == "COMMAND_LONG":
        return mav.MAVLink_command_long_message(*target, command, confirmation, *p, 0, 0, 0)
    return mav.MAVLink_command_int_message(*target, mav.MAV_FRAME_GLOBAL, command, 0, 0, *p,
                                           0, 0, 0.0)


@pytest.mark.parametrize("kind", ["COMMAND_LONG", "COMMAND_INT"])
@pytest.mark.parametrize("target", _TARGETS)
def test_each_addressed_command_gets_exactly_one_ack(make: Any, wire: Wire, kind: str,
                                                     target: tuple[int, int]) -> None:
    """The standard command protocol: one COMMAND_ACK per command addressed to this vehicle
    (its sysid or 0, component 1 or 0), to the sender, for the command it answers; none for a
    command addressed to another system or component. COMMAND_INT of a command the vehicle
    executes as COMMAND_LONG says so (COMMAND_LONG_ONLY)."""
    v = make()
    param_set(v, wire, "FLT1_TYPE", 1)
    v.take_notices()
    addressed = target[0] in (0, 1) and target[1] in (0, 1)
    for command in _COMMANDS:
        for confirmation in (0, 1):                  # a retry is answered too, once
            out = v.handle(wire.frame(_command_msg(kind, command, target, confirmation)), v.t_s)
            out += v.take_notices()
            acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
            if not addressed:
                assert out == []
                continue
            assert len(acks) == 1, (command, confirmation)
            ack = acks[0]
            assert ack.command == command and (ack.target_system, ack.target_component) == GCS
            if kind == "COMMAND_INT":
                assert ack.result == (mav.MAV_RESULT_COMMAND_LONG_ONLY if command in _COMMANDS[:3]
                                      else UNSUPPORTED)
            elif command not in _COMMANDS[:3]:
                assert ack.result == UNSUPPORTED
            else:
                assert ack.result == ACCEPTED


def test_unsigned_command_int_is_dropped_silently_when_signing_required(make: Any, wire: Wire
                                                                        ) -> None:
    v = make(signing_required=True, allow_unsigned_read=True)
    msg = _command_msg("COMMAND_INT", mav.MAV_CMD_INJECT_FAILURE, (1, 1))
    assert v.handle(wire.frame(msg), 0.0) == [] and v.drops["unsigned"] == 1
    (ack,) = v.handle(wire.frame(msg, signed=True), 0.0)
    assert ack.result == mav.MAV_RESULT_COMMAND_LONG_ONLY


def _ftp(target: tuple[int, int], seq: int, session: int, opcode: int, data: bytes = b"") -> Any:
    head = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, 0)
    body = head + data
    return mav.MAVLink_file_transfer_protocol_message(0, *target, list(body + bytes(251 - len(body))))


def test_ftp_requests_get_a_nak_at_once(make: Any, wire: Wire) -> None:
    """MAVProxy asks for parameters over MAVLink FTP first; a NAK to the sender (session and
    request echoed, seq + 1, as its FTP client matches them) makes it fall back to
    PARAM_REQUEST_LIST at once instead of after its timeout."""
    v = make()
    open_ro = 4
    (nak,) = v.handle(wire.frame(_ftp((1, 1), 41, 3, open_ro, b"@PARAM/param.pck?withdefaults=1")),
                      0.0)
    assert nak.get_type() == "FILE_TRANSFER_PROTOCOL"
    assert (nak.target_network, nak.target_system, nak.target_component) == (0, *GCS)
    seq, session, opcode, size, req_opcode, burst, _pad, offset = struct.unpack(
        "<HBBBBBBI", bytes(nak.payload[:12]))
    assert (seq, session, opcode, size, req_opcode, burst, offset) == (42, 3, 129, 1, open_ro, 0, 0)
    assert nak.payload[12] == 7 and not any(nak.payload[13:])          # UnknownCommand
    (wrap,) = v.handle(wire.frame(_ftp((0, 0), 65535, 0, 2)), 0.0)      # ResetSessions, broadcast
    assert struct.unpack("<H", bytes(wrap.payload[:2]))[0] == 0
    for reply in (128, 129):                                           # replies are not answered
        assert v.handle(wire.frame(_ftp((1, 1), 7, 0, reply)), 0.0) == []
    assert v.handle(wire.frame(_ftp((2, 1), 7, 0, open_ro)), 0.0) == []  # another vehicle's
    assert v.handle(wire.frame(_ftp((1, 1), 7, 0, open_ro)), 0.0)[0].get_type() == \
        "FILE_TRANSFER_PROTOCOL"
    signed = make(signing_required=True, allow_unsigned_read=True)    # a read, as far as it goes
    assert len(signed.handle(wire.frame(_ftp((1, 1), 7, 0, open_ro)), 0.0)) == 1
    strict = make(signing_required=True)
    assert strict.handle(wire.frame(_ftp((1, 1), 7, 0, open_ro)), 0.0) == []


def test_window_already_ended_is_denied(make: Any, wire: Wire) -> None:
    v = make()
    param_set(v, wire, "FLT1_TYPE", 1)
    param_set(v, wire, "FLT1_STOP", 0.02)
    for _ in range(10):
        v.advance()
    assert inject(v, wire, SERVO, WRONG, 1)[0].result == DENIED


def test_arm_then_ok_clears(make: Any, wire: Wire) -> None:
    v = make()
    for name, value in {"FLT1_TYPE": 2, "FLT1_OFFSET": 1.0, "FLT1_AMP": 0.05, "FLT1_OMEGA": 2.0}.items():
        param_set(v, wire, name, value)
    for _ in range(5):
        v.advance()
    t_arm = v.t_s
    assert inject(v, wire, SERVO, WRONG, 1)[0].result == ACCEPTED
    (spec,) = v.armed[0]
    assert (spec.kind, spec.t0_s, spec.t1_s) == ("sinusoid", t_arm, math.inf)
    f, f3 = v.fault_at(t_arm + 0.5)
    assert f[0] == pytest.approx(1.0 + 0.05 * math.sin(2.0 * (t_arm + 0.5)), rel=1e-6)
    assert f[1] == 0.0 and f3 == 0.0
    assert v.fault_at(t_arm - 1e-3)[0][0] == 0.0
    assert inject(v, wire, SERVO, OK, 1)[0].result == ACCEPTED
    assert v.armed == {} and v.fault_at(t_arm + 0.5)[0][0] == 0.0


def test_parameter_fault_window(make: Any, wire: Wire) -> None:
    v = make()
    param_set(v, wire, "FLT3_GAIN", 0.3)
    param_set(v, wire, "FLT3_START", 0.1)
    param_set(v, wire, "FLT3_STOP", 0.2)
    assert inject(v, wire, MOTOR, WRONG, 0)[0].result == ACCEPTED
    # START/STOP travel as float32 but are read at µs resolution: the window is [0.1, 0.2).
    assert [v.fault_at(t)[1] for t in (0.05, 0.1, 0.15, 0.2)] == pytest.approx([0, 0.3, 0.3, 0])
    (spec,) = v.armed[-1]
    assert (spec.t0_s, spec.t1_s) == (0.1, 0.2)


def test_duplicate_commands_are_idempotent(make: Any, wire: Wire) -> None:
    v = make()
    param_set(v, wire, "FLT1_TYPE", 1)
    param_set(v, wire, "FLT1_OFFSET", 0.5)
    assert inject(v, wire, SERVO, WRONG, 1)[0].result == ACCEPTED
    first = v.armed[0]
    v.advance()
    retry = inject(v, wire, SERVO, WRONG, 1, confirmation=1)
    assert retry[0].result == ACCEPTED and v.armed[0] is first
    assert inject(v, wire, SERVO, WRONG, 1)[0].result == ACCEPTED      # resent, confirmation 0
    assert v.armed[0] == first                                         # onset kept


def test_fault_changes_the_flight_and_intermittent_is_forced(make: Any, wire: Wire) -> None:
    plain, faulty = make(), make()
    for name, value in {"FLT2_TYPE": 1, "FLT2_OFFSET": 0.5, "FLT2_PERIOD_S": 0.1}.items():
        param_set(faulty, wire, name, value)
    assert inject(faulty, wire, SERVO, INTERMITTENT, 2)[0].result == ACCEPTED
    assert faulty.armed[1][0].kind == "intermittent"
    assert [faulty.fault_at(t)[0][1] for t in (0.01, 0.06)] == [pytest.approx(0.5), 0.0]
    for _ in range(50):
        plain.advance()
        faulty.advance()
    assert not np.allclose(plain.y, faulty.y)
    assert not np.allclose(plain.u_mean, faulty.u_mean)   # the autopilot reacts to the fault


# -- corrections and the guard ------------------------------------------------------------


def test_corrections_dropped_by_reason(make: Any, wire: Wire) -> None:
    v = make()
    for _ in range(20):
        v.advance()
    t = v.t_us
    dt_us = round(1e6 / v.rate_hz)
    correct(v, wire, t, [0.1, 0.2], target=(2, 1))
    correct(v, wire, t, [0.1, 0.2], target=(1, 0))
    correct(v, wire, t, [0.1, 0.2], group=1)
    correct(v, wire, t, [0.1, 0.2, 0, 0, 0, math.nan])          # any of the 8 controls
    correct(v, wire, t, [math.inf, 0.2])
    correct(v, wire, t + dt_us, [0.1, 0.2])                      # a sample not sent yet
    correct(v, wire, 0, [0.1, 0.2])                              # older than SIM_WDOG_MS
    assert v.guard.accepted == 0
    correct(v, wire, t, [0.1, 0.2])
    correct(v, wire, t, [0.3, 0.3])                              # not newer than the last
    correct(v, wire, t - dt_us, [0.3, 0.3])
    assert v.guard.accepted == 1
    counts = v.drop_counts()
    assert counts["wrong_target"] == 2 and counts["wrong_group"] == 1
    assert counts["non_finite"] == 2 and counts["future"] == 1
    assert counts["stale"] == 1 and counts["out_of_order"] == 2
    assert v.answered
    v.advance()
    assert v.applied == pytest.approx([0.1, 0.2], rel=1e-6)
    assert not v.answered


def test_clamp_and_slew(make: Any, wire: Wire) -> None:
    v = make()
    limit = v.config.ftc.u_add_limit
    step = v.config.ftc.u_add_rate_limit_per_s * v.dt_s
    correct(v, wire, v.t_us, [100.0, -100.0])
    v.advance()
    assert v.applied == pytest.approx([min(step[0], limit[0]), -min(step[1], limit[1])])
    for _ in range(50):
        correct(v, wire, v.t_us, [100.0, -100.0])
        v.advance()
        assert np.all(np.abs(v.applied) <= limit + 1e-12)
    assert v.applied == pytest.approx([limit[0], -limit[1]])
    controls = v.sample()[2].controls
    assert controls[2:4] == pytest.approx(list(v.applied))


def test_watchdog_returns_to_nominal_and_stays_bounded(make: Any, wire: Wire, gains: Any) -> None:
    assert gains.autopilot == "continuous"
    v, nominal = make(), make()
    for _ in range(25):
        correct(v, wire, v.t_us, [1.0, -1.0])
        v.advance()
        nominal.advance()
    assert np.any(v.applied != 0)
    wdog_s = v.params["SIM_WDOG_MS"] * 1e-3
    rate = v.config.ftc.u_add_rate_limit_per_s
    settle = wdog_s + np.max(np.abs(v.applied) / rate) + 2 * v.dt_s
    steps = int(math.ceil(settle / v.dt_s))
    for _ in range(steps):
        v.advance()
    assert np.all(v.applied == 0.0) and v.guard.watchdog_trips == 1
    peak = 0.0
    while v.t_s < 60.0:
        v.advance()
        peak = max(peak, float(np.max(np.abs(v.dynamics.x))))
    assert np.all(np.isfinite(v.dynamics.x)) and peak < 50.0
    # The autopilot alone tracks r = G0 u_ref: y settles at the reference.
    r = reference(v.config.plant, v.config.scenario.u_ref)
    assert v.y == pytest.approx(r, abs=0.2)


# -- telemetry ----------------------------------------------------------------------------


def test_heartbeat_mode_says_what_flies_the_vehicle(make: Any, wire: Wire) -> None:
    """base_mode: custom mode enabled, armed while stepping; custom_mode 0 nominal (no
    correction yet), 1 correcting, 2 watchdog tripped (corrections stopped), back to 1 when
    they return."""
    enabled, armed = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mav.MAV_MODE_FLAG_SAFETY_ARMED
    held = make(hold=True).heartbeat()
    assert (held.base_mode, held.custom_mode, held.system_status) == (
        enabled, CUSTOM_MODE_NOMINAL, mav.MAV_STATE_STANDBY)
    v = make()
    modes = []
    for k in range(30):
        if k < 5 or k >= 20:                       # corrections stop for 15 intervals
            correct(v, wire, v.t_us, [0.1, 0.0])
        hb = v.heartbeat()
        assert hb.base_mode == enabled | armed and hb.system_status == mav.MAV_STATE_ACTIVE
        modes.append(hb.custom_mode)
        v.advance()
    # The last correction is for k = 4 and SIM_WDOG_MS is 5 intervals: k = 9 lies on the
    # boundary, where the guard's own float comparison decides.
    assert modes[:9] == [CUSTOM_MODE_CORRECTING] * 9
    assert modes[10:20] == [CUSTOM_MODE_WATCHDOG] * 10
    assert modes[20:] == [CUSTOM_MODE_CORRECTING] * 10
    assert make().heartbeat().custom_mode == CUSTOM_MODE_NOMINAL
    encoded = MavCodec(system_id=1, component_id=1).encode(v.heartbeat())
    (frame,) = MavCodec(system_id=2, component_id=1).decode(encoded)
    assert (frame.msg.base_mode, frame.msg.custom_mode) == (enabled | armed, CUSTOM_MODE_CORRECTING)


def test_telemetry_fields_and_units(make: Any, gains: Any, config: Any) -> None:
    v = make()
    att, pos, act = v.sample()
    assert types([att, pos, act]) == ["ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET"]
    x0 = config.scenario.x0
    r = reference(config.plant, config.scenario.u_ref)
    assert act.time_usec == 0 and att.time_boot_ms == 0 and pos.time_boot_ms == 0
    assert act.controls[:2] == pytest.approx(list(gains.Kx @ x0 + gains.Kr @ r))
    # Nothing applied, no correction in force (age -1), nothing refused.
    assert act.controls[2:] == [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]
    codec = MavCodec(system_id=1, component_id=1)
    for k in range(1, 6):
        v.advance()
        att, pos, act = v.sample()
        t_us = round(k * 1e6 / v.rate_hz)
        assert act.time_usec == t_us and att.time_boot_ms == pos.time_boot_ms == t_us // 1000
        x = v.dynamics.x[0]
        assert (pos.vx, pos.vz, att.pitch, att.pitchspeed) == (x[0], x[1], x[3], x[2])
        assert (pos.x, pos.y, pos.z, pos.vy, att.roll, att.yaw, att.rollspeed, att.yawspeed) == (0,) * 8
        assert act.group_mlx == 0 and act.controls[:2] == list(v.dynamics.u_mean[0])
        assert act.controls[4:] == [-1.0, 0.0, 0.0, 0.0]   # no correction in force
        data = b"".join(codec.encode(m) for m in (att, pos, act))     # fits the wire types
        assert len(MavCodec(system_id=9, component_id=9).decode(data)) == 3


def test_noise_is_seeded_and_scaled(make: Any, wire: Wire) -> None:
    a, b, c = make(seed=7), make(seed=7), make(seed=8)
    for v in (a, b, c):
        for name in ("SIM_NOISE_VH", "SIM_NOISE_VV", "SIM_NOISE_TH"):
            param_set(v, wire, name, 0.01)
    ya: list[Any] = []
    yb: list[Any] = []
    yc: list[Any] = []
    for _ in range(200):
        for v, out in ((a, ya), (b, yb), (c, yc)):
            v.advance()
            out.append(v.y - v.dynamics.output()[0])
    assert np.array_equal(ya, yb) and not np.array_equal(ya, yc)
    assert np.std(ya) == pytest.approx(0.01, rel=0.2)
    assert a.params["SIM_SEED"] == 7.0


def test_matches_independent_integration(make: Any, wire: Wire, config: Any, gains: Any) -> None:
    """fw layout and fault timing: the same numbers as VehicleDynamics driven by hand."""
    v = make()
    for name, value in {"FLT1_TYPE": 2, "FLT1_OFFSET": 1.0, "FLT1_AMP": 0.5, "FLT1_OMEGA": 7.0,
                        "FLT1_START": 0.1, "FLT3_GAIN": 0.3, "FLT3_START": 0.2}.items():
        param_set(v, wire, name, value)
    inject(v, wire, SERVO, WRONG, 1)
    inject(v, wire, MOTOR, WRONG, 0)
    specs = [s for group in v.armed.values() for s in group]
    sched = FaultSchedule([specs], 2)
    plant = config.plant
    ref = VehicleDynamics(plant, gains.Kx, gains.Kr, reference(plant, config.scenario.u_ref),
                          config.rates, gains.autopilot, config.scenario.x0[None])
    dt = config.rates.dt_s
    for k in range(100):
        tau = ref.substep_times(k * dt)
        f, _ = sched.evaluate(tau)
        w = disturbance(config.scenario.disturbance, tau)
        fw = np.concatenate([f[:, 0, :], w.reshape(-1, 1)], axis=1).reshape(1, -1)
        _, f3 = sched.evaluate(np.array([k * dt + dt / 2]))
        ref.advance(np.zeros((1, 2)), fw, f3[0])
        v.advance()
    # The same maps stepped by the vehicle and by hand: equal to rounding of the state's scale.
    assert_close(v.dynamics.x, ref.x, rel=1e-12, scale=magnitude(ref.x))


# -- run state, heartbeat, notices --------------------------------------------------------


def test_hold_run_and_duration(make: Any, wire: Wire) -> None:
    v = make(hold=True, lockstep=True)
    assert not v.stepping and v.heartbeat().system_status == mav.MAV_STATE_STANDBY
    hb = v.heartbeat()
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_VTOL_TILTROTOR, mav.MAV_AUTOPILOT_GENERIC)
    param_set(v, wire, "SIM_RUN", 1)
    assert v.stepping and v.heartbeat().system_status == mav.MAV_STATE_ACTIVE
    assert v.params["SIM_LOCKSTEP"] == 1.0
    param_set(v, wire, "SIM_DURATION", 0.02)
    while v.stepping:
        v.advance()
    assert v.t_us == 20_000 and v.at_end
    # The first sample's fault state (none armed), then the end.
    faults, note = v.take_notices()
    assert faults.get_type() == "DEBUG_FLOAT_ARRAY" and faults.time_usec == 4_000
    assert note.text == "scenario complete t=0.020" and v.take_notices() == []
    assert v.heartbeat().system_status == mav.MAV_STATE_STANDBY
    param_set(v, wire, "SIM_DURATION", 0)
    assert v.stepping


def test_scenario_faults_armed_from_config(make: Any, config: Any) -> None:
    v = make(scenario_faults=True, duration_s=config.scenario.duration_s)
    assert v.params["SIM_DURATION"] == config.scenario.duration_s
    assert sorted(v.armed) == sorted({f.actuator for f in config.scenario.faults})


def test_signing_refusal_is_told_at_most_once_a_second(make: Any) -> None:
    v = make(signing_required=True)
    (text,) = v.signing_refused(7200.4, True, now_s=10.0)
    assert text.text == "signing refused: 7200 s behind (vehicle's ahead)" and len(text.text) <= 50
    assert text.severity == mav.MAV_SEVERITY_WARNING
    assert v.signing_refused(90.0, False, now_s=10.5) == []
    (text,) = v.signing_refused(90.0, False, now_s=11.0)
    assert text.text == "signing refused: 90 s behind"


def test_drop_report_only_when_changed(make: Any, wire: Wire) -> None:
    v = make()
    assert v.drop_report({"crc": 0}) == []
    correct(v, wire, v.t_us, [math.nan, 0.0])
    (text,) = v.drop_report({"crc": 0, "unsigned": 2})
    assert text.text == "drops: unsigned=2 non_finite=1"     # non-zero counters only, summed
    assert v.drop_report({"crc": 0, "unsigned": 2}) == []
    long = {f"reason_{i}": i + 1 for i in range(8)}
    chunks = v.drop_report(long)
    assert len(chunks) > 1 and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == list(range(len(chunks)))
    assert "".join(c.text for c in chunks).startswith("drops: reason_0=1")


def test_core_imports_no_io_and_no_service() -> None:
    code = ("import sys, sim_vehicle.core.vehicle, sim_vehicle.core.params;"
            "bad = [m for m in ('asyncio', 'ftc_common.io.udp', 'ftc_common.mavlink.tlog', 'ftc_common.mavlink.codec',"
            " 'ftc_common.mavlink.signing') if m in sys.modules];"
            "import sim_vehicle.cli;"
            "bad += [m for m in sys.modules if m.startswith(('gcs_service', 'zenoh'))];"
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# -- hostile but well-formed input --------------------------------------------------------

_NAMES = st.sampled_from(["SIM_RUN", "SIM_DURATION", "SIM_WDOG_MS", "UADD_LIM_C", "UADD_RATE_L",
                          "FLT1_TYPE", "FLT1_START", "FLT1_STOP", "FLT2_PERIOD_S", "FLT3_GAIN",
                          "SIM_RATE_HZ", "SIM_NOISE_TH"]) | st.text(max_size=16)
_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.sampled_from(
    [0.0, 1.0, 2.0, 4.0, 7.0, 101.0, 102.0, -1.0])
_MESSAGES = st.one_of(
    st.builds(lambda n, v, s: mav.MAVLink_param_set_message(s, 1, n.encode("utf-8")[:16], v, REAL32),
              _NAMES, _ANY_FLOAT, st.sampled_from([0, 1, 2])),
    st.builds(lambda n, i: mav.MAVLink_param_request_read_message(1, 1, n.encode("utf-8")[:16], i),
              _NAMES, st.integers(-32768, 32767)),
    st.builds(lambda a, b, c, conf: mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_INJECT_FAILURE, conf, a, b, c, 0, 0, 0, 0),
        _ANY_FLOAT, _ANY_FLOAT, _ANY_FLOAT, st.integers(0, 3)),
    st.builds(lambda t, c, tgt: mav.MAVLink_set_actuator_control_target_message(t, 0, tgt, 1, c),
              st.integers(0, 2**64 - 1) | st.integers(0, 100_000), st.lists(_ANY_FLOAT, min_size=8,
                                                                            max_size=8),
              st.sampled_from([0, 1])),
)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(_MESSAGES, st.booleans()), max_size=30))
def test_any_well_formed_message_keeps_the_invariants(config: Any, gains: Any,
                                                      script: list[tuple[Any, bool]]) -> None:
    """Whatever arrives (NaN, inf, huge times, junk names), handle() never raises, every
    parameter stays valid, and the applied correction stays within its limits."""
    v = Vehicle(config, gains, VehicleSettings())
    # The u_add applied over an interval obeys the limit in force when the interval was
    # stepped; a PARAM_SET may lower the limit afterwards, for the intervals to come.
    limit = v.guard.limit.copy()
    for msg, step in script:
        frame = Frame(msg=msg, msg_id=msg.get_msgId(), name=msg.get_type(), sys_id=254, comp_id=190,
                      signed=False, link_id=None, raw=b"")
        for reply in v.handle(frame, v.t_s):
            assert reply.get_type() in ("PARAM_VALUE", "STATUSTEXT", "COMMAND_ACK")
        if step and v.stepping:
            limit = v.guard.limit.copy()
            v.advance()
        for d in v.params.defs:
            assert d.check(v.params[d.name]) is None
        assert np.all(np.abs(v.applied) <= limit + 1e-12)
        assert np.all(np.isfinite(v.dynamics.x))


# -- fault state broadcast (docs/mavlink.md §3, "Fault state") ---------------------------------


def _fault_notices(v: Vehicle) -> list[Any]:
    from ftc_common.mavlink.fault_state import read_fault_state

    return [read_fault_state(m) for m in v.take_notices() if m.get_type() == "DEBUG_FLOAT_ARRAY"]


def test_the_fault_state_goes_out_on_change_and_every_simulated_second(make: Any,
                                                                        wire: Wire) -> None:
    v = make(lockstep=True)
    rate = round(v.rate_hz)
    for name, value in (("FLT2_TYPE", 1), ("FLT2_OFFSET", 0.5), ("FLT2_START", 0.5),
                        ("FLT2_STOP", 1.5)):
        param_set(v, wire, name, value)
    v.advance()
    [first] = _fault_notices(v)                      # the first sample: nothing armed
    assert first.kind == (0, 0, 0) and not any(first.active)
    inject(v, wire, mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG, 2)
    [armed] = _fault_notices(v)                      # armed, its window not open yet
    assert armed.kind == (0, 1, 0) and armed.active == (False, False, False)
    assert armed.t0_s == (-1.0, 0.5, -1.0) and armed.t1_s == (-1.0, 1.5, -1.0)
    seen: dict[int, Any] = {}
    for _ in range(2 * rate):
        v.advance()
        for state in _fault_notices(v):
            seen[state.t_us] = state
    dt_us = 1_000_000 // rate
    # The window opened at 0.5 s and closed at 1.5 s; each whole second was reported once.
    assert sorted(seen) == [500_000, 1_000_000, 1_500_000, 2_000_000]
    assert all(seen[t].t_us % dt_us == 0 for t in seen)
    assert seen[500_000].active == (False, True, False)
    assert seen[500_000].value[1] == pytest.approx(0.5, abs=1e-6)   # float32 on the wire
    assert seen[1_000_000].active == (False, True, False)
    assert seen[1_500_000].active == (False, False, False) and seen[1_500_000].value[1] == 0.0
    inject(v, wire, mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_OK, 2)
    [cleared] = _fault_notices(v)
    assert cleared.kind == (0, 0, 0)
    [report] = [m for m in v.fault_report()]          # on demand: the same state
    assert report.name == "FTC_FAULTS" and report.array_id == 1


def test_the_fault_state_round_trips_through_the_codec(make: Any, wire: Wire) -> None:
    from ftc_common.mavlink.fault_state import read_fault_state

    v = make(scenario_faults=True)
    v.k, v.t_us = 12_500, 50_000_000          # t = 50 s: f1 = 1 + 0.05 sin 2t in force
    [msg] = v.fault_report()
    (frame,) = wire.tx.decode(wire.rx.encode(msg))
    state = read_fault_state(frame.msg)
    assert state is not None
    # The paper scenario (41)-(43): f1 from 45 s, f2 on [8, 20) s, f3 on [30, 40) s.
    assert state.t_us == 50_000_000 and state.kind_names == ("sinusoid", "sinusoid", "parameter")
    assert state.active == (True, False, False)
    assert state.t0_s == (45.0, 8.0, 30.0) and state.t1_s == (60.0, 20.0, 40.0)
    assert state.value[0] == pytest.approx(1 + 0.05 * math.sin(100.0), abs=1e-6)
