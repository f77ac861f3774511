"""A recording that fails (``--tlog`` on a full disk) never stops the service's corrections."""

from __future__ import annotations

from typing import Any

from ftc_common.config import VehicleConfig
from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID
from support import telemetry_at_rest

VEHICLE = ("127.0.0.1", 14560)


def test_a_failing_tlog_is_counted_and_the_corrections_still_go_out(
        cfg: VehicleConfig, synth: GainSet) -> None:
    from gcs_service.service.app import Service, ServiceOptions

    svc = Service(ServiceOptions(vehicles=(VEHICLE,), gamma=(10.0, 10.0)), cfg, synth)
    rx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    corrections: list[int] = []

    class Link:
        allowed_peers = frozenset({VEHICLE})

        def send(self, data: bytes, addr: object = None) -> int:
            corrections.extend(1 for f in rx.decode(data)
                               if f.name == "SET_ACTUATOR_CONTROL_TARGET")
            return 1

    class FullDisk:
        def write_many(self, frames: Any, *, t_us: int) -> None:
            raise LinkError("service.tlog: tlog write failed (No space left on device)")

    svc.link = Link()  # type: ignore[assignment]
    svc.tlog = FullDisk()  # type: ignore[assignment]
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    for k in range(5):
        svc.handle_datagrams([(telemetry_at_rest(vcodec, k), VEHICLE)])
    assert len(corrections) == 5                  # one correction a sample, as without a tlog
    assert svc.tlog_errors == 10                  # each sample's frames, and its correction
