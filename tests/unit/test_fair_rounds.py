"""Fair rounds (gcs_service.service.protocol.fair_rounds): a sender flooding one configured
address cannot hold another vehicle's sample behind its backlog in the service."""

from __future__ import annotations

import random

from hypothesis import given
from hypothesis import strategies as st

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID
from gcs_service.service.protocol import fair_rounds
from support import telemetry_at_rest

VEHICLE = ("127.0.0.1", 14560)
FLOODER = ("127.0.0.1", 14561)


@given(st.lists(st.integers(0, 4), max_size=40))
def test_rounds_keep_each_address_in_order_and_lose_nothing(addrs: list[int]) -> None:
    batch = [(bytes([i]), ("127.0.0.1", 40000 + a)) for i, a in enumerate(addrs)]
    rounds = fair_rounds(batch)
    flat = [item for r in rounds for item in r]
    assert sorted(flat) == sorted(batch)
    for a in set(addrs):
        mine = [d for d, addr in flat if addr[1] == 40000 + a]
        assert mine == [d for d, addr in batch if addr[1] == 40000 + a]
    # every round but the last holds each address at most once, and more than one address
    for r in rounds[:-1]:
        assert len({addr for _, addr in r}) == len(r) > 1


@given(st.lists(st.integers(0, 4), max_size=40), st.sets(st.integers(0, 4)))
def test_the_first_addresses_come_first_and_nothing_is_lost(addrs: list[int],
                                                            first: set[int]) -> None:
    batch = [(bytes([i]), ("127.0.0.1", 40000 + a)) for i, a in enumerate(addrs)]
    known = {("127.0.0.1", 40000 + a) for a in first}
    flat = [item for r in fair_rounds(batch, known) for item in r]
    assert sorted(flat) == sorted(batch)
    n_known = sum(1 for _, addr in batch if addr in known)
    assert all(addr in known for _, addr in flat[:n_known])
    for a in set(addrs):
        mine = [d for d, addr in flat if addr[1] == 40000 + a]
        assert mine == [d for d, addr in batch if addr[1] == 40000 + a]


def test_one_datagram_per_address_is_one_round() -> None:
    batch = [(b"x", ("127.0.0.1", 40000 + i)) for i in range(5)]
    assert fair_rounds(batch) == [batch]
    assert fair_rounds([]) == [[]]


def test_a_flooded_address_does_not_delay_the_vehicle_s_correction(cfg: VehicleConfig,
                                                                   synth: GainSet) -> None:
    """One wake-up: 30 garbage datagrams from a configured address, then the vehicle's sample.
    The vehicle's address (it sent a sample before) comes first: the correction is sent before
    any of them is decoded (before fair rounds: after all 30)."""
    from gcs_service.service.app import Service, ServiceOptions

    svc = Service(ServiceOptions(vehicles=(VEHICLE, FLOODER), gamma=(10.0, 10.0)), cfg, synth)
    decoded_at_send: list[int] = []
    counters = svc.protocol.codec.counters
    rx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)

    class Link:
        allowed_peers = frozenset({VEHICLE, FLOODER})

        def send(self, data: bytes, addr: object = None) -> int:
            if any(f.name == "SET_ACTUATOR_CONTROL_TARGET" for f in rx.decode(data)):
                decoded_at_send.append(counters.bad_data)
            return 1

    svc.link = Link()  # type: ignore[assignment]
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    svc.handle_datagrams([(telemetry_at_rest(vcodec, 0), VEHICLE)])
    assert decoded_at_send == [0]
    rng = random.Random(5)
    garbage = [(bytes(rng.randrange(256) for _ in range(60)).replace(b"\xfd", b"\x00")
                .replace(b"\xfe", b"\x00"), FLOODER) for _ in range(30)]
    svc.handle_datagrams([*garbage, (telemetry_at_rest(vcodec, 1), VEHICLE)])
    assert counters.bad_data == 30                       # every one was decoded, and dropped
    assert decoded_at_send == [0, 0]                     # the sample's answer before any
