"""A small MAVLink client for scripted sessions: parameters, commands and telemetry.

Used by ``demo`` and ``campaign`` to drive a vehicle the way any ground station would.

Protocol rules (RELIABILITY.md):

* A HEARTBEAT goes out once a second while the client is open, as every MAVLink GCS does: a
  vehicle forgets a peer it has not heard from for its peer timeout (5 s).

* PARAM_SET succeeds only when the PARAM_VALUE echo carries the requested name *and* value
  (pymavlink's mavparm matches the name only; that is not enough).
* COMMAND_LONG is resent after ``ack_timeout_s`` without a COMMAND_ACK, with ``confirmation``
  incremented, up to ``tries`` times. ACCEPTED succeeds; TEMPORARILY_REJECTED is retried;
  DENIED, UNSUPPORTED and FAILED are final.

Invariant: failures raise :class:`InjectionError` with the reason; nothing is silently ignored.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from dataclasses import dataclass
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.io.udp import Address, UdpLink

RESULT_NAMES = {v: k for k, v in vars(mavlink2).items()
                if k.startswith("MAV_RESULT_") and isinstance(v, int) and k != "MAV_RESULT_ENUM_END"}


class InjectionError(LinkError):
    """A parameter write or command the vehicle did not confirm."""


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


@dataclass
class MavClient:
    """One UDP endpoint talking to one vehicle (sysid/compid) at ``vehicle``."""

    vehicle: Address
    target_system: int = 1
    target_component: int = mavlink2.MAV_COMP_ID_AUTOPILOT1
    system_id: int = 254
    component_id: int = mavlink2.MAV_COMP_ID_MISSIONPLANNER
    ack_timeout_s: float = 0.5
    tries: int = 3
    on_frame: Callable[[Frame], None] | None = None
    heartbeat_period_s: float | None = 1.0
    """HEARTBEAT period while open (s); None: only those :meth:`connect` sends."""

    def __post_init__(self) -> None:
        self.codec = MavCodec(system_id=self.system_id, component_id=self.component_id)
        self.link: UdpLink | None = None
        self._waiters: list[tuple[Callable[[Frame], bool], asyncio.Future[Frame]]] = []
        self.passive = False
        """When True, datagrams are only counted: a scripted client that has nothing left to
        ask must not compete for the CPU with the processes it is measuring."""
        self.datagrams = 0
        self._beating: asyncio.Task[None] | None = None

    async def __aenter__(self) -> "MavClient":
        self.link = UdpLink(on_datagram=self._on_datagram, peers=[self.vehicle])
        await self.link.open()
        if self.heartbeat_period_s is not None:
            self._beating = asyncio.get_running_loop().create_task(self._heartbeats())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._beating is not None:
            self._beating.cancel()
            await asyncio.gather(self._beating, return_exceptions=True)
            self._beating = None
        if self.link is not None:
            await self.link.close()
        self.codec.close()

    async def _heartbeats(self) -> None:
        assert self.heartbeat_period_s is not None
        while True:
            await asyncio.sleep(self.heartbeat_period_s)
            try:
                self.heartbeat()
            except LinkError:          # the link closed under us: __aexit__ is on its way
                return

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        if addr != self.vehicle:
            return
        self.datagrams += 1
        if self.passive:
            return
        for frame in self.codec.decode(data):
            if self.on_frame is not None:
                self.on_frame(frame)
            for pred, fut in list(self._waiters):
                if not fut.done() and pred(frame):
                    fut.set_result(frame)

    def send(self, msg: Any) -> None:
        assert self.link is not None
        self.link.send(self.codec.encode(msg), self.vehicle)

    async def wait_for(self, pred: Callable[[Frame], bool], timeout_s: float) -> Frame | None:
        fut: asyncio.Future[Frame] = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiters.append(entry)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._waiters.remove(entry)

    def heartbeat(self) -> None:
        self.send(self.codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS,
                                                  mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  mavlink2.MAV_STATE_ACTIVE))

    async def connect(self, timeout_s: float = 10.0) -> None:
        """Heartbeat until the vehicle's heartbeat is seen (it learns us from ours)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.heartbeat()
            hb = await self.wait_for(lambda f: f.name == "HEARTBEAT"
                                     and f.sys_id == self.target_system, 0.2)
            if hb is not None:
                return
        raise InjectionError(f"no HEARTBEAT from {self.vehicle[0]}:{self.vehicle[1]} "
                             f"within {timeout_s:g} s")

    async def set_param(self, name: str, value: float) -> float:
        """PARAM_SET confirmed by an echo with the same name and value (as REAL32)."""
        if not math.isfinite(value):
            raise InjectionError(f"PARAM_SET {name}: value {value} is not finite")
        want = _f32(value)
        for _ in range(self.tries):
            self.send(self.codec.mav.param_set_encode(
                self.target_system, self.target_component, name.encode(), value,
                mavlink2.MAV_PARAM_TYPE_REAL32))
            echo = await self.wait_for(lambda f: f.name == "PARAM_VALUE"
                                       and _param_id(f.msg) == name, self.ack_timeout_s)
            if echo is None:
                continue
            if _f32(float(echo.msg.param_value)) == want:
                return float(echo.msg.param_value)
            raise InjectionError(f"PARAM_SET {name}={value:g} refused: vehicle echoed "
                                 f"{float(echo.msg.param_value):g}")
        raise InjectionError(f"PARAM_SET {name}: no PARAM_VALUE after {self.tries} tries")

    async def command_long(self, command: int, *params: float) -> int:
        """COMMAND_LONG with retries; returns MAV_RESULT_ACCEPTED or raises with the result."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(self.tries):
            self.send(self.codec.mav.command_long_encode(
                self.target_system, self.target_component, command, confirmation, *p))
            ack = await self.wait_for(lambda f: f.name == "COMMAND_ACK"
                                      and f.msg.command == command, self.ack_timeout_s)
            if ack is None:
                continue
            result = int(ack.msg.result)
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return result
            if result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED:
                continue
            raise InjectionError(f"COMMAND_LONG {command} refused: "
                                 f"{RESULT_NAMES.get(result, str(result))}")
        raise InjectionError(f"COMMAND_LONG {command}: no COMMAND_ACK after {self.tries} tries")

    async def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on this client's link: -1 off, 0 default, else µs."""
        return await self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id),
                                       float(interval_us))


def _param_id(msg: Any) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")
