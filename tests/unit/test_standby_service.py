"""The asyncio service's hot-standby glue (``gcs_service.service.app``) without sockets or
Zenoh: a fake bus and a fake token link record what the service does with each decision of
its standby group. Time: ``discovery_s = 0``, so that meeting a vehicle decides at once.
"""

from __future__ import annotations

from typing import Any

from ftc_common.mavlink.codec import MavCodec
from gcs_service.bus.zenoh_bus import ControlRequest
from gcs_service.service.app import Service, ServiceOptions
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

VEHICLE = ("127.0.0.1", 14560)


class FakeBus:
    def __init__(self, raised: set[str] | None = None) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.raised = raised or set()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("publish_") or name in ("answer_control", "drop_control",
                                                   "mirror_alarm"):
            def record(*args: Any) -> int:
                self.calls.append((name, args))
                return 0
            return record
        raise AttributeError(name)

    def raised_alarms(self, vehicle: str) -> set[str]:
        return set(self.raised)

    def names(self) -> list[str]:
        return [n for n, _ in self.calls]


class FakeTokens:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def declare_candidate(self, vehicle: str) -> None:
        self.calls.append(("candidate", vehicle))

    def declare_owner(self, vehicle: str) -> None:
        self.calls.append(("owner", vehicle))

    def undeclare_owner(self, vehicle: str) -> None:
        self.calls.append(("release", vehicle))


class Udp:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes, addr: object = None) -> int:
        self.sent.append(data)
        return 1


def service(cfg: Any, gains: Any, name: str, bus: FakeBus) -> tuple[Service, FakeTokens, Udp]:
    svc = Service(ServiceOptions(vehicles=(VEHICLE,), gamma=(10.0, 10.0), hot_standby=True,
                                 service_name=name, discovery_s=0.0), cfg, gains, bus=bus)
    tokens, udp = FakeTokens(), Udp()
    assert svc.standby is not None
    svc.standby.link, svc.link = tokens, udp  # type: ignore[assignment]
    return svc, tokens, udp


def corrections(udp: Udp, vcodec: MavCodec) -> int:
    n = sum(f.name == "SET_ACTUATOR_CONTROL_TARGET" for d in udp.sent for f in vcodec.decode(d))
    udp.sent.clear()
    return n


def test_a_standby_corrects_and_publishes_nothing_until_it_takes_over(cfg: Any,
                                                                     synth: Any) -> None:
    v = Vehicle(cfg, synth, VehicleSettings(lockstep=True))
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    bus = FakeBus(raised={"fault"})            # the owner had raised a fault
    svc, tokens, udp = service(cfg, synth, "gcs-b", bus)
    assert svc.standby is not None
    svc.standby.on_token("vehicle1", "candidate", "gcs-a", True)
    svc.standby.on_token("vehicle1", "owner", "gcs-a", True)

    def sample() -> int:
        svc.handle_datagram(b"".join(vcodec.encode_payloads(v.sample_payloads())), VEHICLE)
        v.advance()
        return corrections(udp, vcodec)

    assert [sample() for _ in range(20)] == [0] * 20
    assert tokens.calls == [("candidate", "vehicle1")]
    assert bus.calls == []                              # no u_add, residual, status, alarm
    assert svc.protocol.channels[1].counters.samples == 20   # but the observer is stepped

    # The owner's alarms are recorded; an operator request is applied here, answered there.
    svc.standby.on_mirror({"vehicle": "vehicle1", "seq": 1, "kind": "fault", "event": "raise"})
    assert bus.names() == ["mirror_alarm"]
    svc.handle_control(ControlRequest("vehicle1", "gamma", {"value": "1"}, gamma=(1.0,)))
    assert bus.names()[-1] == "drop_control"
    assert svc.protocol.channels[1].gamma == (1.0, 1.0)

    # The owner dies: both its tokens vanish; the standby claims, declares its owner token,
    # closes the fault its own (warm, fault-free) detector does not see, and corrects.
    svc.standby.on_token("vehicle1", "owner", "gcs-a", False)
    assert tokens.calls[-1] == ("candidate", "vehicle1")      # the candidate still there
    svc.standby.on_token("vehicle1", "candidate", "gcs-a", False)
    assert tokens.calls[-1] == ("owner", "vehicle1")
    [(_, (vehicle, alarm))] = [c for c in bus.calls if c[0] == "publish_alarm"]
    assert (vehicle, alarm["kind"], alarm["event"], alarm["reason"]) == \
        ("vehicle1", "fault", "clear", "takeover")
    assert [sample() for _ in range(5)] == [1] * 5
    assert "publish_u_add" in bus.names()
    # The mirror now ignores what is published: this instance's own alarms are its own.
    n = len(bus.calls)
    svc.standby.on_mirror({"vehicle": "vehicle1", "seq": 2, "kind": "fault", "event": "raise"})
    assert len(bus.calls) == n


def test_alone_a_member_claims_its_vehicle_at_the_end_of_discovery(cfg: Any,
                                                                   synth: Any) -> None:
    v = Vehicle(cfg, synth, VehicleSettings(lockstep=True))
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    bus = FakeBus()
    svc, tokens, udp = service(cfg, synth, "gcs-a", bus)
    counts = []
    for _ in range(3):
        svc.handle_datagram(b"".join(vcodec.encode_payloads(v.sample_payloads())), VEHICLE)
        v.advance()
        counts.append(corrections(udp, vcodec))
    # The first sample met the vehicle (its correction was not sent: not owned yet); the
    # claim came with it, and the next samples are corrected.
    assert counts == [0, 1, 1]
    assert tokens.calls == [("candidate", "vehicle1"), ("owner", "vehicle1")]
    assert "publish_alarm" not in bus.names()           # nothing raised: no takeover alarm
