"""The hold for reordered samples (gcs_service.core.reorder): a sample the link delivers after
its successor steps in its place, a lost one is bridged when the hold ends, and with the hold
the service's answers to a reordered stream are exactly its answers to the stream in order.

The samples are a vehicle's own (``sim_vehicle.core.vehicle``, a bias on delta_l from 0.4 s,
so that the observer and the predictor have something to do), encoded once; the protocol is
fed them in memory with the local time passed in."""

from __future__ import annotations

from typing import Any

import pytest

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet
from gcs_service.core.reorder import HOLD_S, ReorderBuffer
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import GcsProtocol, GcsSettings, StatusReport
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings
from support import inject_bias

VEHICLE = ("127.0.0.1", 14560)
DT = 0.004
N = 300


@pytest.fixture(scope="module")
def datagrams(cfg: VehicleConfig, synth: GainSet) -> list[bytes]:
    """N telemetry datagrams of one vehicle, sample k at 4 ms k."""
    v = Vehicle(cfg, synth, VehicleSettings(duration_s=N * DT + 1.0))
    inject_bias(v, 1, 0.5, 0.4)
    assert v.params.set("SIM_RUN", 1.0) is None
    codec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    out = []
    for _ in range(N):
        out.append(b"".join(codec.encode_payloads(v.sample_payloads())))
        v.advance()
    return out


def protocol(cfg: VehicleConfig, gains: GainSet, hold_s: float = HOLD_S) -> GcsProtocol:
    return GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), gamma=(10.0, 10.0),
                                               reorder_hold_s=hold_s),
                       codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID))


def answers(proto: GcsProtocol) -> list[tuple[int, tuple[float, ...]]]:
    """(sample time answered, u_add) of every correction queued since the last call."""
    rx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    out = []
    for data, _ in proto.datagrams_to_send():
        for f in rx.decode(data):
            if f.name == "SET_ACTUATOR_CONTROL_TARGET":
                out.append((int(f.msg.time_usec), tuple(f.msg.controls[:2])))
    return out


def feed(proto: GcsProtocol, order: list[int], datagrams: list[bytes],
         arrival: dict[int, float] | None = None, *, batched: bool = False
         ) -> list[tuple[int, tuple[float, ...]]]:
    """Deliver the samples in ``order``, sample k at local time ``arrival[k]`` (default
    k dt), releasing held samples at their deadline as an adapter's timer does."""
    arrival = arrival or {}
    out: list[tuple[int, tuple[float, ...]]] = []
    for k in order:
        now = arrival.get(k, k * DT)
        d = proto.next_deadline()
        if d is not None and d <= now:
            proto.release_due(d)             # the adapter's timer fired before this datagram
        if batched:
            proto.receive_datagrams([(datagrams[k], VEHICLE)], now)
        else:
            proto.receive_datagram(datagrams[k], VEHICLE, now)
        out += answers(proto)
    d = proto.next_deadline()
    if d is not None:
        proto.release_due(d)
    return out + answers(proto)


def status(proto: GcsProtocol) -> dict[str, Any]:
    proto.report_status(10.0)
    [doc] = [e.document for e in proto.events() if type(e) is StatusReport]
    return doc


SWAPS = (40, 41, 120, 200, 201, 202)
"""Samples that arrive after their successor (k and k + 1 exchanged, in turn)."""


def swapped(n: int, swaps: tuple[int, ...] = SWAPS) -> tuple[list[int], dict[int, float]]:
    """An arrival order with each k of ``swaps`` delivered 2 ms after k + 1 (k + 1 on time);
    a k already moved is not moved again."""
    order = list(range(n))
    arrival = {k: k * DT for k in range(n)}
    for k in swaps:
        i = order.index(k)
        if i + 1 < n and order[i + 1] == k + 1:
            order[i], order[i + 1] = k + 1, k
            arrival[k] = arrival[k + 1] + 0.002
    return order, arrival


@pytest.mark.parametrize("batched", [False, True], ids=["datagram", "batch"])
def test_a_reordered_stream_is_answered_exactly_as_the_stream_in_order(
        cfg: VehicleConfig, synth: GainSet, datagrams: list[bytes], batched: bool) -> None:
    """Samples exchanged with their successor step in their place: every correction equals
    the in-order run's bit for bit, nothing is rejected or bridged, and the status says how
    many samples were held and how many late ones stepped in their place."""
    ref = protocol(cfg, synth)
    expected = feed(ref, list(range(N)), datagrams, batched=batched)
    proto = protocol(cfg, synth)
    order, arrival = swapped(N)
    got = feed(proto, order, datagrams, arrival, batched=batched)
    assert len(expected) == N
    assert sorted(got) == expected                 # the same answers, value for value
    assert [t for t, _ in got] == [t for t, _ in expected]     # and sent in sample order
    st = status(proto)
    assert st["rejected"]["out_of_order"] == 0 and st["gaps_bridged"] == 0
    assert (st["samples_held"], st["samples_reordered"]) == (4, 4)   # 40, 120, 200 and 202
    assert st["samples"] == N
    assert status(ref)["samples_held"] == 0


def test_without_the_hold_a_reordered_sample_is_bridged_and_rejected(
        cfg: VehicleConfig, synth: GainSet, datagrams: list[bytes]) -> None:
    """The behaviour the hold replaces (``--reorder-hold-ms 0``): the successor bridges the
    late sample's interval with the held input, and the late sample is rejected, so the
    answers differ from the in-order run's."""
    expected = feed(protocol(cfg, synth, 0.0), list(range(N)), datagrams)
    proto = protocol(cfg, synth, 0.0)
    order, arrival = swapped(N)
    got = feed(proto, order, datagrams, arrival)
    st = status(proto)
    assert st["rejected"]["out_of_order"] == 4 and st["gaps_bridged"] == 4
    assert len(got) == N - 4
    assert dict(got) != dict(expected)


def test_a_lost_sample_is_bridged_when_the_hold_ends(cfg: VehicleConfig, synth: GainSet,
                                                     datagrams: list[bytes]) -> None:
    """Sample 50 never comes: 51 waits exactly the hold for it, then steps bridging 50, as
    without the hold; a sample that comes meanwhile (52) waits behind it, and the two are
    answered in order."""
    proto = protocol(cfg, synth)
    ref = protocol(cfg, synth, 0.0)
    order = [k for k in range(60) if k != 50]
    before = feed(proto, list(range(50)), datagrams)
    assert before == feed(ref, list(range(50)), datagrams)
    proto.receive_datagram(datagrams[51], VEHICLE, 51 * DT)
    assert answers(proto) == [] and proto.next_deadline() == pytest.approx(51 * DT + HOLD_S)
    proto.receive_datagram(datagrams[52], VEHICLE, 51 * DT + 0.9 * HOLD_S)
    assert answers(proto) == []                    # 52 waits behind 51
    proto.release_due(51 * DT + 0.99 * HOLD_S)
    assert answers(proto) == []                    # not yet
    proto.release_due(51 * DT + HOLD_S)
    got = answers(proto)
    assert [t for t, _ in got] == [51 * 4000, 52 * 4000] and not proto.holding
    ref.receive_datagram(datagrams[51], VEHICLE, 51 * DT)
    ref.receive_datagram(datagrams[52], VEHICLE, 52 * DT)
    assert got == answers(ref)                     # bridged, as without the hold
    assert status(proto)["gaps_bridged"] == 1
    rest = feed(proto, order[52:], datagrams)
    assert [t for t, _ in rest] == [k * 4000 for k in range(53, 60)]


def test_the_held_samples_are_bounded(cfg: VehicleConfig, synth: GainSet,
                                      datagrams: list[bytes]) -> None:
    """Beyond HOLD_LIMIT held samples of one vehicle, the earliest steps at once."""
    proto = protocol(cfg, synth)
    feed(proto, list(range(10)), datagrams)
    buf_limit = ReorderBuffer().limit
    for k in range(11, 11 + buf_limit):
        proto.receive_datagram(datagrams[k], VEHICLE, 10 * DT)
    assert answers(proto) == []
    proto.receive_datagram(datagrams[11 + buf_limit], VEHICLE, 10 * DT)
    assert [t for t, _ in answers(proto)] == [k * 4000 for k in range(11, 12 + buf_limit)]


def test_the_buffer_keeps_sample_order_and_the_first_hold_to_end() -> None:
    buf: ReorderBuffer[str] = ReorderBuffer(0.01)
    assert buf.deadline is None and not buf.head_due(1e9)
    assert buf.hold(3000, "c", 1.0) and buf.hold(2000, "b", 1.005)
    assert not buf.hold(3000, "again", 1.006)      # a time already held
    assert buf.head_t_us == 2000 and buf.deadline == pytest.approx(1.01)
    assert not buf.head_due(1.0099) and buf.head_due(1.01)   # c's hold ends first
    assert (buf.pop(), buf.pop(), len(buf), buf.held) == ("b", "c", 0, 2)
    with pytest.raises(ValueError, match="expected > 0 s"):
        ReorderBuffer(0.0)


def test_a_bad_hold_is_refused_with_one_line(cfg: VehicleConfig, synth: GainSet) -> None:
    with pytest.raises(ValueError, match=r"reorder hold: expected >= 0 s, got -0\.001"):
        protocol(cfg, synth, -0.001)
    from ftc_common.errors import ConfigError
    from gcs_service.service.app import add_arguments, options_from_args
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["--vehicle", "udpout://127.0.0.1:1", "--no-zenoh"]
    assert options_from_args(p.parse_args(base)).reorder_hold_s == HOLD_S
    assert options_from_args(p.parse_args(base + ["--reorder-hold-ms", "0"])).reorder_hold_s == 0
    with pytest.raises(ConfigError, match=r"--reorder-hold-ms nan: expected 0\.\.1000"):
        options_from_args(p.parse_args(base + ["--reorder-hold-ms", "nan"]))


def service_on_a_fake_link(cfg: VehicleConfig, gains: GainSet) -> tuple[Any, list[bytes]]:
    """The asyncio service with a link that keeps what it is given to send, and that list."""
    from gcs_service.service.app import Service, ServiceOptions

    svc = Service(ServiceOptions(vehicles=(VEHICLE,), gamma=(10.0, 10.0)), cfg, gains)
    sent: list[bytes] = []

    class Link:
        allowed_peers = frozenset({VEHICLE})

        def send(self, data: bytes, addr: object = None) -> int:
            sent.append(data)
            return 1

    svc.link = Link()
    return svc, sent


def test_the_service_steps_a_held_sample_on_its_timer(cfg: VehicleConfig, synth: GainSet,
                                                      datagrams: list[bytes]) -> None:
    """The asyncio adapter: a sample held for a lost one is answered when its hold ends,
    on the event loop's timer, with nothing else arriving."""
    import asyncio

    svc, sent = service_on_a_fake_link(cfg, synth)
    rx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)

    def answered() -> list[int]:
        return [int(f.msg.time_usec) // 4000 for d in sent for f in rx.decode(d)
                if f.name == "SET_ACTUATOR_CONTROL_TARGET"]

    async def main() -> None:
        svc._loop = asyncio.get_running_loop()
        ended = asyncio.Event()
        hold_ended = svc._hold_ended

        def on_hold_ended() -> None:
            hold_ended()
            ended.set()

        svc._hold_ended = on_hold_ended  # type: ignore[method-assign]
        for k in range(5):
            svc.handle_datagram(datagrams[k], VEHICLE)
        svc.handle_datagram(datagrams[6], VEHICLE)           # 5 is lost
        assert answered() == [0, 1, 2, 3, 4] and svc.protocol.holding
        await asyncio.wait_for(ended.wait(), timeout=10.0)
        assert answered() == [0, 1, 2, 3, 4, 6] and not svc.protocol.holding

    asyncio.run(main())


def test_a_hold_that_ends_after_the_service_stopped_sends_nothing(
        cfg: VehicleConfig, synth: GainSet, datagrams: list[bytes],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A held sample's timer that fires once the link is closed (the service stopping) is a
    no-op: no send on a closed link, no exception in the event loop."""
    import time

    import gcs_service.service.app as app_mod

    svc, sent = service_on_a_fake_link(cfg, synth)
    for k in (0, 1, 2, 4):                                   # 3 is lost: 4 is held
        svc.handle_datagram(datagrams[k], VEHICLE)
    assert svc.protocol.holding
    n = len(sent)
    svc.link = None                                          # as run() leaves it at its end

    class Later:                                             # the service's clock, 1 s on
        @staticmethod
        def monotonic() -> float:
            return time.monotonic() + 1.0

        time_ns = staticmethod(time.time_ns)

    monkeypatch.setattr(app_mod, "time", Later)
    svc._hold_ended()
    assert len(sent) == n and svc.protocol.holding           # nothing stepped, nothing sent
