"""An alarm held up by its log does not hold up the corrections (``AlarmPublisher``).

The alarm log acknowledges an alarm only once it is fsync'd, and an fsync on a busy disk can
take tens of milliseconds. The running service, on 127.0.0.1 with an OS-picked port, is given
a bus whose ``publish_alarm`` does not return until the test lets it: a vehicle core, in
lockstep with this test, keeps sending samples with a fault armed, and every sample must still
be answered while the alarm it raised is held. Nothing is timed: each step waits for the
datagram it needs.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any

from ftc_common.mavlink.codec import MavCodec
from gcs_service.service.app import Service, ServiceOptions
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings
from support import inject_bias


class HeldBus:
    """Records what is published; ``publish_alarm`` waits for ``release`` (a slow disk)."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.alarms: list[dict[str, Any]] = []
        self.held = threading.Event()
        self.release = threading.Event()
        self.threads: set[str] = set()

    def publish_alarm(self, vehicle: str, event: dict[str, Any]) -> dict[str, Any]:
        self.threads.add(threading.current_thread().name)
        self.held.set()
        assert self.release.wait(20.0), "the test never released the alarm"
        self.alarms.append(dict(event, vehicle=vehicle))
        self.calls.append("publish_alarm")
        return event

    def __getattr__(self, name: str) -> Any:
        if name.startswith("publish_"):
            def record(*_args: Any) -> bool:
                self.calls.append(name)
                return True
            return record
        raise AttributeError(name)


class VehicleEnd(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.queue.put_nowait(data)


def test_a_held_alarm_log_does_not_hold_the_corrections(cfg: Any, synth: Any) -> None:
    bus = HeldBus()
    v = Vehicle(cfg, synth, VehicleSettings(lockstep=True))
    inject_bias(v, 1, 1.0, 0.0)
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)

    async def scenario() -> tuple[int, int, int]:
        loop = asyncio.get_running_loop()
        transport, end = await loop.create_datagram_endpoint(VehicleEnd,
                                                             local_addr=("127.0.0.1", 0))
        vehicle_addr = transport.get_extra_info("sockname")[:2]
        svc = Service(ServiceOptions(vehicles=(vehicle_addr,), gamma=(10.0, 10.0)),
                      cfg, synth, bus=bus)
        listening: asyncio.Future[Any] = loop.create_future()
        stop = asyncio.Event()
        task = asyncio.create_task(svc.run(stop, ready=listening.set_result))
        service_addr = await asyncio.wait_for(listening, 30.0)

        async def step() -> None:
            """One sample out, and its correction back (the heartbeats aside)."""
            t_us = round(v.t_s * 1e6)
            transport.sendto(b"".join(vcodec.encode_payloads(v.sample_payloads())), service_addr)
            while True:
                data = await asyncio.wait_for(end.queue.get(), 10.0)
                if any(f.name == "SET_ACTUATOR_CONTROL_TARGET" and f.msg.time_usec == t_us
                       for f in vcodec.decode(data)):
                    break
            v.advance()

        try:
            k = 0
            while not bus.held.is_set():       # until the fault alarm reaches the bus
                await step()
                k += 1
                assert k < 5000, "no alarm raised"
            for _ in range(250):               # a second of samples while the alarm is held
                await step()
            published_while_held = bus.calls.count("publish_alarm")
            bus.release.set()
        finally:
            bus.release.set()
            stop.set()
            await asyncio.wait_for(task, 30.0)
            transport.close()
        return k, published_while_held, bus.calls.count("publish_alarm")

    raised_at, while_held, published = asyncio.run(scenario())
    assert raised_at > 0
    assert while_held == 0                     # the alarm was still held as samples flowed
    assert published >= 1                      # and went out once released, before the stop
    assert bus.alarms[0]["kind"] == "fault" and bus.alarms[0]["event"] == "raise"
    assert bus.threads == {"alarm-publisher"}  # never on the event loop's thread
