"""Hostile and long-lived links against a real ``sim-vehicle`` process on 127.0.0.1.

* One 64 KB datagram packed with 4679 PARAM_REQUEST_LIST frames, from a socket that never sent
  a HEARTBEAT and from a peer: the stranger hears nothing, the peer gets the replies its budget
  pays for, and the vehicle's telemetry does not stall (judged from the send times in its own
  tlog; the bound is loose, the figures are ``bench/bench_fuzz.py``'s).
* Peers expire: with room for two, the third GCS session is admitted once the first two have
  gone quiet, and from then on nothing is sent to them.

Every wait is on a datagram, with a timeout; ports are chosen by the OS.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]
from support import HostCanary
from test_signing_e2e import Endpoint, parse_drops, start_vehicle

from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.mavlink.tlog import stamps_us
from gcs_service.runs.live import stop_process

DT_S = 0.004                                       # 250 Hz in config/vtol.toml
N_PARAMS = 36
ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
TIMEOUT_S = 20.0


def packed_lists(codec: MavCodec, size: int = 65507) -> bytes:
    frame = codec.encode(codec.mav.param_request_list_encode(1, 1))
    return frame * (size // len(frame))            # unsigned: identical frames are fine


def heartbeat(codec: MavCodec) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS,
                                                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4))


async def until(ep: Endpoint, cond: Any, timeout_s: float = TIMEOUT_S) -> None:
    """Wait until ``cond()`` holds, re-checked after every datagram ``ep`` receives."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        remaining = deadline - loop.time()
        assert remaining > 0, "timed out"
        ep._new.clear()
        try:
            await asyncio.wait_for(ep._new.wait(), remaining)
        except TimeoutError:
            pass


def names(frames: list[Frame], name: str) -> list[Frame]:
    return [f for f in frames if f.name == name]


def sample_send_times_s(tlog: Path) -> np.ndarray:
    """Wall-clock send times (s) of the vehicle's samples, from its own tlog."""
    return np.array(stamps_us(tlog, 1, ATTITUDE), dtype=float) * 1e-6


HOST_STALL_S = 0.05
"""A gap of the canary's own ticks this long means the host held it."""


def test_a_packed_datagram_stalls_no_telemetry_and_reaches_only_the_budget(tmp_path: Path
                                                                           ) -> None:
    """The gap bound is on wall time; a run whose longest gap the host caused (the canary
    process was held at the same moment) is repeated, up to three runs."""
    for attempt in range(3):
        held = _packed_datagram_run(tmp_path / f"run{attempt}")
        if not held:
            return
    raise AssertionError(f"the host held every run at the vehicle's longest gap: {held}")


def _packed_datagram_run(tmp_path: Path) -> str | None:
    tmp_path.mkdir()
    tlog = tmp_path / "vehicle.tlog"
    canary = HostCanary(tmp_path / "canary.txt")

    async def scenario() -> tuple[list[Frame], int, dict[str, int]]:
        vehicle, port, _log = await start_vehicle(tmp_path, "vehicle", "--tlog", str(tlog))
        vaddr = ("127.0.0.1", port)
        try:
            gcs_codec = MavCodec(system_id=254, component_id=190)
            async with Endpoint(MavCodec(system_id=254, component_id=190)) as gcs, \
                    Endpoint() as stranger:
                gcs.send(heartbeat(gcs_codec), vaddr)
                await until(gcs, lambda: len(names(gcs.frames, "ATTITUDE")) >= 100)
                stranger.send(packed_lists(MavCodec(system_id=200, component_id=1)), vaddr)
                gcs.send(packed_lists(gcs_codec), vaddr)
                n0 = len(names(gcs.frames, "ATTITUDE"))
                await until(gcs, lambda: len(names(gcs.frames, "PARAM_VALUE")) >= 5 * N_PARAMS
                            and len(names(gcs.frames, "ATTITUDE")) >= n0 + 250)
                # A read the budget still pays for (25 frames left) closes the count.
                gcs.send(gcs_codec.encode(gcs_codec.mav.param_request_read_encode(
                    1, 1, b"SIM_SEED", -1)), vaddr)
                await until(gcs, lambda: sum(f.msg.param_id == "SIM_SEED"
                                             for f in names(gcs.frames, "PARAM_VALUE")) == 6)
                await until(gcs, lambda: any("not_peer" in f.msg.text
                                             for f in names(gcs.frames, "STATUSTEXT")))
                report = [f.msg.text for f in names(gcs.frames, "STATUSTEXT")
                          if f.msg.text.startswith("drops: ")][-1]
                return list(gcs.frames), len(stranger.datagrams), parse_drops(report)
        finally:
            assert await stop_process(vehicle) == 0

    with canary:
        frames, to_stranger, drops = asyncio.run(scenario())
    assert to_stranger == 0
    values = names(frames, "PARAM_VALUE")
    assert len(values) == 5 * N_PARAMS + 1             # 5 lists of the 16 looked at, the read
    assert drops["oversized"] == 2 and drops["not_peer"] == 16 and drops["over_budget"] == 11
    t = sample_send_times_s(tlog)
    gaps = np.diff(t)
    assert len(t) >= 340                               # the samples the GCS waited for
    # Before the request budgets a datagram like these stopped the telemetry for 1.7-3.1 s.
    if gaps.max() < 25 * DT_S:
        return None
    i = int(gaps.argmax())
    assert canary.longest_gap_s(t[i], t[i + 1]) >= HOST_STALL_S, (
        f"a {gaps.max():.3f} s telemetry gap while the host ran another process on time")
    return f"{gaps.max():.3f} s gap at t = {t[i]:.3f}"


def test_quiet_sessions_expire_and_the_next_one_is_served(tmp_path: Path) -> None:
    """Room for two peers, a 300 ms peer timeout: two GCS sessions that sent one HEARTBEAT
    each and went quiet, then a third. The third is answered once the first two have expired
    (it keeps sending heartbeats, as a GCS does), and from then on the vehicle sends the
    quiet ones nothing: every sample they got is older than every sample the third got."""
    async def scenario() -> list[list[int]]:
        vehicle, port, _log = await start_vehicle(tmp_path, "vehicle", "--max-peers", "2",
                                                  "--peer-timeout-ms", "300")
        vaddr = ("127.0.0.1", port)
        try:
            codecs = [MavCodec(system_id=250 + i, component_id=190) for i in range(3)]
            async with Endpoint(MavCodec(system_id=250, component_id=190)) as a, \
                    Endpoint(MavCodec(system_id=251, component_id=190)) as b, \
                    Endpoint(MavCodec(system_id=252, component_id=190)) as c:
                for ep, codec in ((a, codecs[0]), (b, codecs[1])):
                    ep.send(heartbeat(codec), vaddr)
                    await until(ep, lambda ep=ep: len(names(ep.frames, "ATTITUDE")) >= 10)
                loop = asyncio.get_running_loop()
                deadline = loop.time() + TIMEOUT_S
                while not names(c.frames, "HEARTBEAT"):
                    assert loop.time() < deadline, "the third session was never answered"
                    c.send(heartbeat(codecs[2]), vaddr)
                    try:
                        await until(c, lambda: bool(names(c.frames, "HEARTBEAT")), 0.2)
                    except AssertionError:
                        pass
                await until(c, lambda: len(names(c.frames, "ATTITUDE")) >= 50)
                # One more exchange with the vehicle: whatever it sent a or b before is read.
                c.send(codecs[2].encode(codecs[2].mav.param_request_read_encode(
                    1, 1, b"SIM_SEED", -1)), vaddr)
                await until(c, lambda: bool(names(c.frames, "PARAM_VALUE")))
                return [[int(f.msg.time_boot_ms) for f in names(ep.frames, "ATTITUDE")]
                        for ep in (a, b, c)]
        finally:
            assert await stop_process(vehicle) == 0

    t_a, t_b, t_c = asyncio.run(scenario())
    assert len(t_a) >= 10 and len(t_b) >= 10
    assert max(t_a) < min(t_c) and max(t_b) < min(t_c)
