"""What the vehicle does for a datagram: nothing for a stranger, a budget for a peer.

The pure :class:`~sim_vehicle.core.requests.RequestGate`, then the vehicle's adapter
(``sim_vehicle.process._Runner``) driven in memory: its datagram callback is called directly,
its link is never opened (a send goes to a recorder that refuses non-peers as the link does),
and the event loop only runs the reply queue's callbacks. The time the gate sees is read once
per datagram, so the budgets below are exact.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]
from support import GAINS_DIR, VTOL

from ftc_common.errors import ConfigError, LinkError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig
from sim_vehicle.core.requests import RequestGate, RequestLimits
from sim_vehicle.process import ProcessOptions, _Runner, build_vehicle

KEY = bytes(range(32))
STRANGER = ("127.0.0.1", 40001)
GCS = ("127.0.0.1", 40002)
N_PARAMS = 36
SET_INTERVAL = mav.MAV_CMD_SET_MESSAGE_INTERVAL


def frame_of(msg: Any, *, sys_id: int = 254) -> Any:
    """One accepted frame, as the vehicle's codec returns it."""
    tx = MavCodec(system_id=sys_id, component_id=190)
    (frame,) = MavCodec(system_id=1, component_id=1).decode(tx.encode(msg))
    return frame


# -- the gate alone ------------------------------------------------------------------------


def test_strangers_are_refused_and_counted_heartbeats_aside() -> None:
    gate = RequestGate(RequestLimits(), N_PARAMS)
    for msg in (mav.MAVLink_param_request_list_message(1, 1),
                mav.MAVLink_param_set_message(1, 1, b"SIM_RUN", 1.0, 9),
                mav.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8)):
        assert not gate.admit(frame_of(msg), STRANGER, peer=False, now_s=0.0)
    beat = frame_of(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert not gate.admit(beat, STRANGER, peer=False, now_s=0.0)
    assert gate.drops == {"not_peer": 3, "over_budget": 0}
    assert len(gate) == 0                         # a stranger gets no budget either


def test_a_peer_budget_pays_replies_and_refills() -> None:
    limits = RequestLimits(burst_frames=100.0, rate_frames_per_s=10.0)
    gate = RequestGate(limits, 35)                 # a table of 35 parameters
    listing = frame_of(mav.MAVLink_param_request_list_message(1, 1))
    read = frame_of(mav.MAVLink_param_request_read_message(1, 1, b"SIM_RUN", -1))
    correction = frame_of(mav.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8))
    assert (gate.estimate(listing), gate.estimate(read), gate.estimate(correction)) == (35, 1, 0)
    granted = 0
    while gate.admit(listing, GCS, peer=True, now_s=0.0):
        gate.spend(GCS, 35, now_s=0.0)
        granted += 1
    assert granted == 2 and gate.tokens(GCS, 0.0) == 30.0    # 100 = 2 x 35 + 30
    assert gate.drops["over_budget"] == 1
    assert gate.admit(correction, GCS, peer=True, now_s=0.0)  # never answered: always free
    assert gate.admit(read, GCS, peer=True, now_s=0.0)
    gate.spend(GCS, 40, now_s=0.0)                             # a refusal's STATUSTEXT chunks
    assert gate.tokens(GCS, 0.0) == -10.0 and not gate.admit(read, GCS, peer=True, now_s=0.5)
    assert gate.tokens(GCS, 4.5) == 35.0                       # 10 frames/s
    assert gate.admit(listing, GCS, peer=True, now_s=4.5)
    assert gate.tokens(GCS, 1e6) == 100.0                      # never above the burst
    gate.retain([])
    assert len(gate) == 0


@pytest.mark.parametrize("bad", [{"max_frames_per_datagram": 0}, {"burst_frames": 0.0},
                                 {"rate_frames_per_s": float("nan")}])
def test_bad_limits_are_refused(bad: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        RequestLimits(**bad)


# -- the adapter, in memory ----------------------------------------------------------------


class Sent:
    """What the runner's link was asked to send, refusing non-peers as UdpLink does."""

    def __init__(self, runner: _Runner) -> None:
        self.runner = runner
        self.items: list[tuple[bytes, Any]] = []
        runner.link.send = self.send  # type: ignore[method-assign]

    def send(self, data: bytes, addr: Any = None) -> int:
        allowed = self.runner.link.allowed_peers
        if addr is not None and addr not in allowed:
            raise LinkError("not a configured or authenticated peer")
        self.items.append((data, addr))
        return 1 if addr is not None else len(allowed)

    def frames_to(self, addr: Any) -> list[str]:
        rx = MavCodec(system_id=254, component_id=190)
        return [f.name for data, to in self.items if to == addr for f in rx.decode(data)]


def run_with_runner(test: Callable[[_Runner, Sent], Awaitable[None]], *, signed: bool = False,
                    allow_unsigned_read: bool = False, **opts: Any) -> None:
    async def main() -> None:
        o = ProcessOptions(config_path=VTOL, gains_path=GAINS_DIR / "synth.toml", hold=True,
                           key_file=None, allow_unsigned_read=allow_unsigned_read, **opts)
        vehicle = build_vehicle(o)
        if signed:                         # as build_vehicle does for a --key-file
            vehicle.settings = dataclasses.replace(vehicle.settings, signing_required=True)
        signing = (SigningConfig(key=KEY, link_id=0, require_signed=not allow_unsigned_read)
                   if signed else None)
        codec = MavCodec(system_id=1, component_id=1, signing=signing,
                         max_frames=RequestLimits().max_frames_per_datagram)
        runner = _Runner(o, vehicle, codec, None, ("127.0.0.1", 0), [], signed)
        await test(runner, Sent(runner))

    asyncio.run(main())


def packed(codec: MavCodec, msg: Callable[[Any], Any], size: int = 65507) -> bytes:
    """One UDP datagram full of frames of ``msg`` (4679 PARAM_REQUEST_LIST unsigned)."""
    out: list[bytes] = []
    n = 0
    while True:
        frame = codec.encode(msg(codec.mav))
        if n + len(frame) > size:
            return b"".join(out)
        out.append(frame)
        n += len(frame)


def count_handled(runner: _Runner) -> list[int]:
    """Replace the vehicle's handle with a spy: [frames handled, replies built]."""
    counts = [0, 0]
    real = runner.v.handle

    def spy(frame: Any, now_s: float, link: Any = None) -> list[Any]:
        replies = real(frame, now_s, link)
        counts[0] += 1
        counts[1] += len(replies)
        return replies

    runner.v.handle = spy  # type: ignore[method-assign]
    return counts


async def loop_rounds(n: int = 100) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


def list_request(m: Any) -> Any:
    return m.param_request_list_encode(1, 1)


@pytest.mark.parametrize(("signed", "unsigned_read"), [(False, False), (True, True)])
def test_a_packed_datagram_from_a_stranger_costs_16_frames_and_gets_nothing(
        signed: bool, unsigned_read: bool) -> None:
    """The 64 KB datagram of 4679 PARAM_REQUEST_LIST from a socket that never sent a
    HEARTBEAT (unsigned, also to a signed vehicle that allows unsigned reads): the codec
    looks at 16 frames, the vehicle handles none and builds no reply."""
    async def test(runner: _Runner, sent: Sent) -> None:
        handled = count_handled(runner)
        data = packed(MavCodec(system_id=200, component_id=1), list_request)
        assert data.count(b"\xfd\x02\x00") == 4679
        runner._handle_datagram(data, STRANGER)
        await loop_rounds()
        assert handled == [0, 0] and sent.items == []
        drops = runner._link_drops()
        assert drops["oversized"] == 1 and drops["not_peer"] == 16
        assert runner.codec.counters.accepted == 16

    run_with_runner(test, signed=signed, allow_unsigned_read=unsigned_read)


def test_a_packed_datagram_from_a_peer_is_answered_within_its_budget() -> None:
    """From a peer (its HEARTBEAT first, in the same datagram): 15 lists looked at, 5 answered
    (the burst of 200 reply frames pays 5 x 36), 10 refused; the replies leave 8 per round of
    the event loop."""
    async def test(runner: _Runner, sent: Sent) -> None:
        handled = count_handled(runner)
        gcs = MavCodec(system_id=254, component_id=190)
        beat = gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
        runner._handle_datagram(beat + packed(gcs, list_request), GCS)
        assert handled == [6, 5 * N_PARAMS]                # the HEARTBEAT and 5 lists
        assert runner.gate.drops == {"not_peer": 0, "over_budget": 10}
        first = sent.frames_to(GCS)
        assert first == ["HEARTBEAT"] + ["PARAM_VALUE"] * 8   # the welcome beat, one chunk
        rounds = 0
        while runner._replies:
            await asyncio.sleep(0)
            rounds += 1
        assert rounds >= (5 * N_PARAMS - 8) // 8
        assert sent.frames_to(GCS).count("PARAM_VALUE") == 5 * N_PARAMS

    run_with_runner(test)


def test_a_due_sample_goes_out_between_reply_chunks() -> None:
    """The telemetry deadline wins: a callback due while a long reply queue drains (here the
    stepper's, scheduled right after the request) runs after at most one more chunk, not
    after the whole queue."""
    async def test(runner: _Runner, sent: Sent) -> None:
        gcs = MavCodec(system_id=254, component_id=190)
        runner._handle_datagram(gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4)), GCS)
        runner._handle_datagram(b"".join(gcs.encode(gcs.mav.param_request_list_encode(1, 1))
                                         for _ in range(5)), GCS)
        queued = len(runner._replies)
        assert queued == 5 * N_PARAMS - 8
        when: list[int] = []
        asyncio.get_running_loop().call_soon(
            lambda: when.append(sent.frames_to(GCS).count("PARAM_VALUE")))
        while runner._replies:
            await asyncio.sleep(0)
        assert when and when[0] <= 16, when

    run_with_runner(test)


def test_strangers_cannot_fill_the_message_interval_table() -> None:
    """SET_MESSAGE_INTERVAL from 100 addresses that are not peers leaves the 64-entry table
    empty; a peer's setting lasts as long as the peer."""
    async def test(runner: _Runner, sent: Sent) -> None:
        tx = MavCodec(system_id=200, component_id=1)
        off = tx.mav.command_long_encode(1, 1, SET_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, -1,
                                         0, 0, 0, 0, 0)
        for i in range(100):
            runner._handle_datagram(tx.encode(off), ("127.0.0.1", 41000 + i))
        assert not runner.v.streams.active and sent.items == []
        assert runner.gate.drops["not_peer"] == 100
        gcs = MavCodec(system_id=254, component_id=190)
        runner._handle_datagram(gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
                                + gcs.encode(off), GCS)
        assert runner.v.streams.active and "COMMAND_ACK" in sent.frames_to(GCS)
        runner.link.revoke_peer(GCS)                       # as expiry would
        runner.expire_peers()
        assert not runner.v.streams.active and len(runner.gate) == 0

    run_with_runner(test)


def test_a_silent_peer_expires_and_a_heard_one_stays() -> None:
    """Peer expiry as the vehicle's 1 Hz ticker runs it, on a fake clock: the learned GCS
    that keeps sending stays, the one that went quiet is forgotten with its intervals."""
    clock = [100.0]

    async def test(runner: _Runner, sent: Sent) -> None:
        runner.link._clock = lambda: clock[0]
        quiet, talker = ("127.0.0.1", 40010), ("127.0.0.1", 40011)
        gcs = MavCodec(system_id=254, component_id=190)
        beat = gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
        off = gcs.encode(gcs.mav.command_long_encode(1, 1, SET_INTERVAL, 0,
                                                     mav.MAVLINK_MSG_ID_ATTITUDE, -1, 0, 0, 0, 0, 0))
        for addr in (quiet, talker):
            runner._handle_datagram(beat + off, addr)
        for _ in range(4):
            clock[0] += 2.0
            correction = gcs.encode(gcs.mav.set_actuator_control_target_encode(
                0, 0, 1, 1, [0.0] * 8))
            runner._handle_datagram(correction, talker)    # any valid frame, signing off
            runner.expire_peers()
        assert runner.link.allowed_peers == {talker}
        assert runner.link.counters.peers_expired == 1
        assert runner.v.streams.get(quiet, mav.MAVLINK_MSG_ID_ATTITUDE) == runner.v.streams.dt_us
        assert runner.v.streams.get(talker, mav.MAVLINK_MSG_ID_ATTITUDE) == -1

    run_with_runner(test, peer_timeout_ms=5000.0)
