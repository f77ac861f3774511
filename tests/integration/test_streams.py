"""Per-link message intervals (MAV_CMD_SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL): the pure
table, the vehicle's replies, and the process sending each link what it asked for."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import load_vehicle_config
from ftc_common.model.gains import load_gains
from ftc_common.mavlink.codec import MavCodec
from sim_vehicle.core.streams import StreamIntervals
from sim_vehicle.core.vehicle import TELEMETRY_IDS, Vehicle, VehicleSettings

from test_vehicle_process import Client, procs, spawn  # noqa: F401 - procs is a fixture

ROOT = Path(__file__).resolve().parents[2]
ATT, POS, ACT = TELEMETRY_IDS
ACCEPTED, DENIED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
DT_US = 4000


def sent(table: StreamIntervals, link: Any, n: int) -> list[tuple[bool, ...] | None]:
    return [table.select(link, k * DT_US) for k in range(n)]


def test_no_setting_means_every_message_on_every_link() -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US)
    assert not t.active and sent(t, "a", 3) == [None, None, None]
    assert t.get("a", ACT) == DT_US


def test_interval_off_and_default_are_per_link() -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US)
    assert t.set("a", ATT, -1)[0] == ACCEPTED
    assert t.set("a", ACT, 10_000)[0] == ACCEPTED          # not a multiple of 4 ms: 12 ms
    assert t.active
    got = sent(t, "a", 7)
    assert [g[0] for g in got] == [False] * 7                             # ATTITUDE off
    assert [g[1] for g in got] == [True] * 7                              # untouched
    assert [g[2] for g in got] == [True, False, False, True, False, False, True]
    assert sent(t, "b", 2) == [None, None]                                # other link: all
    assert t.get("a", ATT) == -1 and t.get("a", ACT) == 10_000 and t.get("b", ATT) == DT_US
    # Back to the default: the link no longer holds settings at all.
    assert t.set("a", ATT, 0)[0] == ACCEPTED and t.set("a", ACT, 0)[0] == ACCEPTED
    assert not t.active and t.select("a", 0) is None


def test_interval_at_or_below_the_telemetry_interval_is_every_sample() -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US)
    t.set("a", POS, 1000)
    assert all(g[1] for g in sent(t, "a", 5))


def test_a_restart_of_simulated_time_sends_at_once() -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US)
    t.set("a", ACT, 1_000_000)
    assert t.select("a", 5_000_000)[2] and not t.select("a", 5_004_000)[2]
    assert t.select("a", 0)[2]                # time went back (vehicle restarted): due again


@pytest.mark.parametrize("msg_id, interval, why", [
    (mav.MAVLINK_MSG_ID_HEARTBEAT, -1, "not streamed"),
    (30.5, -1, "not streamed"),
    (math.nan, -1, "non-finite"),
    (math.inf, -1, "non-finite"),
    (-math.inf, 0, "non-finite"),
    (ATT, math.nan, "non-finite"),
    (ATT, math.inf, "non-finite"),
    (ATT, -2, "invalid"),
    (ATT, 2e9, "invalid"),
    (ATT, 0.4, "invalid"),          # would round to 0, the default: not what was asked
    (ATT, 0.999, "invalid"),
    (ATT, -0.5, "invalid"),
])
def test_bad_requests_are_denied_and_change_nothing(msg_id: float, interval: float, why: str
                                                    ) -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US)
    result, text = t.set("a", msg_id, interval)
    assert result == DENIED and why in text
    assert not t.active


def test_the_table_is_bounded() -> None:
    t = StreamIntervals(TELEMETRY_IDS, DT_US, max_links=2)
    assert t.set("a", ATT, -1)[0] == ACCEPTED and t.set("b", ATT, -1)[0] == ACCEPTED
    assert t.set("c", ATT, -1)[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert t.set("a", POS, -1)[0] == ACCEPTED              # a link already held is not refused
    assert t.select("c", 0) is None


def _vehicle() -> tuple[Vehicle, MavCodec, MavCodec]:
    cfg = load_vehicle_config(ROOT / "config" / "vtol.toml")
    gains = load_gains(ROOT / "config" / "gains" / "paper.toml", cfg.plant)
    return (Vehicle(cfg, gains, VehicleSettings()), MavCodec(system_id=254, component_id=190),
            MavCodec(system_id=1, component_id=1))


def _command(v: Vehicle, tx: MavCodec, rx: MavCodec, link: Any, command: int, *p: float
             ) -> list[Any]:
    args = list(p) + [0.0] * (7 - len(p))
    msg = mav.MAVLink_command_long_message(1, 1, command, 0, *args)
    (frame,) = rx.decode(tx.encode(msg))
    return v.handle(frame, v.t_s, link)


def test_vehicle_answers_set_and_get_message_interval() -> None:
    v, tx, rx = _vehicle()
    (ack,) = _command(v, tx, rx, "a", mav.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, -1)
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        mav.MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED, 254, 190)
    iv, ack = _command(v, tx, rx, "a", mav.MAV_CMD_GET_MESSAGE_INTERVAL, ATT)
    assert (iv.get_type(), iv.message_id, iv.interval_us) == ("MESSAGE_INTERVAL", ATT, -1)
    assert (ack.command, ack.result) == (mav.MAV_CMD_GET_MESSAGE_INTERVAL, ACCEPTED)
    iv, _ = _command(v, tx, rx, "b", mav.MAV_CMD_GET_MESSAGE_INTERVAL, ATT)
    assert iv.interval_us == 4000                          # another link: every sample
    ack, text = _command(v, tx, rx, "a", mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, -1)
    assert ack.result == DENIED and "not streamed" in text.text and len(text.text) <= 50
    ack, text = _command(v, tx, rx, "a", mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0)
    assert ack.result == DENIED and "not streamed" in text.text and len(text.text) <= 50
    for bad in (math.inf, math.nan):
        ack, _ = _command(v, tx, rx, "a", mav.MAV_CMD_GET_MESSAGE_INTERVAL, bad)
        assert ack.result == DENIED
        ack, _ = _command(v, tx, rx, "a", mav.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, bad)
        assert ack.result == DENIED


def test_each_link_gets_the_telemetry_it_asked_for(tmp_path: Path, procs: list[Any]  # noqa: F811
                                                   ) -> None:
    proc, port = spawn(tmp_path, "--lockstep", "--hold", "--lockstep-timeout-ms", "200",
                       "--exit-at-end")
    procs.append(proc)
    gcs, watcher = Client(port), Client(port, sysid=253)
    for c in (gcs, watcher):
        c.connect()
    for msg_id, interval in ((ATT, -1), (POS, -1), (ACT, 100_000)):
        watcher.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                      interval, 0, 0, 0, 0, 0)
        ack = watcher.of("COMMAND_ACK")
        assert (ack.command, ack.result) == (mav.MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED)
    assert gcs.param_set("SIM_DURATION", 0.4).param_value == pytest.approx(0.4)
    assert gcs.param_set("SIM_RUN", 1).param_value == 1.0
    times = []
    while True:
        msg = gcs.next(lambda m: m.get_type() in ("ACTUATOR_CONTROL_TARGET", "STATUSTEXT"))
        if msg.get_type() == "STATUSTEXT":
            break
        times.append(msg.time_usec)
        if msg.time_usec < 400_000:
            gcs.mav.set_actuator_control_target_send(msg.time_usec, 0, 1, 1, [0.0] * 8)
    assert times == [4000 * k for k in range(101)]
    assert proc.wait(10.0) == 0
    watcher.next(lambda m: m.get_type() == "STATUSTEXT")     # everything sent has arrived
    seen = [d for d in watcher.datagrams if any(n in d for n in
                                                ("ATTITUDE", "LOCAL_POSITION_NED",
                                                 "ACTUATOR_CONTROL_TARGET"))]
    assert seen == [["ACTUATOR_CONTROL_TARGET"]] * 5         # t = 0, 0.1, 0.2, 0.3, 0.4 s
    gcs.close()
    watcher.close()


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from([mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL]),
       p1=st.floats(width=32), p2=st.floats(width=32))
def test_any_float32_parameters_get_an_answer(shared_vehicle: Any, command: int, p1: float,
                                              p2: float) -> None:
    """Whatever two float32 parameters arrive, the vehicle answers with a COMMAND_ACK of a
    defined result and never raises."""
    v, tx, rx = shared_vehicle
    replies = _command(v, tx, rx, "fuzz", command, p1, p2)
    acks = [r for r in replies if r.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == command
    assert acks[0].result in (ACCEPTED, DENIED, mav.MAV_RESULT_TEMPORARILY_REJECTED)
    v.streams.set("fuzz", ATT, 0)            # leave the shared vehicle at the default
    v.streams.set("fuzz", POS, 0)
    v.streams.set("fuzz", ACT, 0)
    assert v.streams.select("fuzz", 0) is None



@pytest.fixture(scope="module")
def shared_vehicle() -> tuple[Vehicle, MavCodec, MavCodec]:
    return _vehicle()
