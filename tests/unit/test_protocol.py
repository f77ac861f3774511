"""The sans-I/O ground-station protocol against the sans-I/O vehicle, in memory, lockstep.

No socket, no process, no clock: the harness moves bytes between the vehicle's core
(``sim_vehicle.core.vehicle``) with its codec and :class:`GcsProtocol` with its own, and
passes both the time. These tests hold what the process tests hold where processes add
nothing: compensation of a bias through signed MAVLink 2, the signed service dropping and
counting unsigned, forged and foreign telemetry, link supervision on the protocol's timer,
and that the asyncio service is the same protocol behind a socket. (The process tests in
``tests/integration/test_signing_e2e.py`` keep the end-to-end versions: key files, timestamp
files, real sockets.)
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig
from ftc_common.model.gains import GainSet
from gcs_service.core.reorder import HOLD_S
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import (AlarmChanged, ControlOutcome, FramesReceived,
                                          GcsProtocol, GcsSettings, SampleAnswered,
                                          StatusReport)
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings
from support import inject_bias, telemetry_at_rest, telemetry_frames

VEHICLE = ("127.0.0.1", 14560)
KEY = bytes(range(32))
T0_US = 1_800_000_000_000_000          # a fixed signing clock (µs since 1970)



def without_watchdog_reads(out: list[tuple[bytes, Any]]) -> list[tuple[bytes, Any]]:
    """The datagrams less the service's PARAM_REQUEST_READ of SIM_WDOG_MS (one frame each,
    to a vehicle whose watchdog it has not read yet), checked to be exactly that."""
    rx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    kept = []
    for data, to in out:
        frames = rx.decode(data)
        if len(frames) == 1 and frames[0].name == "PARAM_REQUEST_READ":
            assert frames[0].msg.param_id == "SIM_WDOG_MS" and to is not None
            continue
        kept.append((data, to))
    return kept


def clock() -> int:
    return T0_US


class Harness:
    """One vehicle core and one GcsProtocol joined by two codecs, stepped in lockstep."""

    def __init__(self, cfg: VehicleConfig, gains: GainSet, *, signed: bool,
                 gamma: float = 10.0, record: bool = False) -> None:
        sign = SigningConfig(key=KEY, link_id=1) if signed else None
        self.vehicle = Vehicle(cfg, gains, VehicleSettings(lockstep=True, signing_required=signed))
        self.vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID, signing=sign,
                               now_us=clock)
        gcs_sign = SigningConfig(key=KEY, link_id=2) if signed else None
        self.proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), gamma=(gamma, gamma),
                                                        record_frames=record),
                                 codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID,
                                                signing=gcs_sign, now_us=clock))
        self.events: list = []
        self.u_applied: list[np.ndarray] = []
        self.t: list[float] = []

    def telemetry(self) -> bytes:
        return b"".join(self.vcodec.encode_payloads(self.vehicle.sample_payloads()))

    def step(self) -> int:
        """Send the current sample, deliver what the protocol answers, advance; the number
        of corrections the vehicle accepted as answering this sample."""
        v = self.vehicle
        now = v.t_s
        self.proto.receive_datagram(self.telemetry(), VEHICLE, now)
        answered = 0
        for data, to in self.proto.datagrams_to_send():
            assert to in (VEHICLE, None)                 # a correction, or a heartbeat
            for frame in self.vcodec.decode(data):
                v.handle(frame, now, VEHICLE)
                answered += frame.name == "SET_ACTUATOR_CONTROL_TARGET"
        self.events += self.proto.events()
        self.t.append(now)
        v.advance()
        self.u_applied.append(v.applied.copy())
        return answered

    def inject_bias(self, actuator: int, offset: float, t0_s: float) -> None:
        inject_bias(self.vehicle, actuator, offset, t0_s)


@pytest.mark.parametrize("signed", [True, False])
def test_a_bias_is_compensated_through_mavlink_in_memory(cfg: VehicleConfig, synth: GainSet,
                                                         signed: bool) -> None:
    """A 0.5 bias on delta_l from t = 3 s (after the service's observer warm-up): every sample
    answered, the fault alarm raised once, and the applied u_add settles at -0.5 (within 10 %
    of the bias) as in the live loop."""
    h = Harness(cfg, synth, signed=signed)
    h.inject_bias(1, 0.5, 3.0)
    answered = [h.step() for _ in range(round(6.0 / cfg.rates.dt_s))]
    assert answered == [1] * len(answered)                 # lockstep: each sample, once
    t = np.array(h.t)
    ua = np.array(h.u_applied)
    late = t > 5.0
    assert np.abs(ua[late, 1] + 0.5).max() < 0.05
    assert np.abs(ua[(t > 1.0) & (t < 3.0)]).max() < 0.05  # nothing to correct before the onset
    alarms = [(e.alarm.event, e.alarm.kind) for e in h.events if type(e) is AlarmChanged]
    assert alarms == [("raise", "fault")]
    samples = [e for e in h.events if type(e) is SampleAnswered]
    assert len(samples) == len(answered) and samples[0].vehicle == "vehicle1"
    assert h.proto.codec.counters.as_dict()["accepted"] == 3 * len(answered)
    assert h.proto.codec.signing_active is signed


def test_the_signed_protocol_acts_on_no_unsigned_forged_or_foreign_telemetry(
        cfg: VehicleConfig, synth: GainSet) -> None:
    h = Harness(cfg, synth, signed=True)
    proto = h.proto
    plain = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    forger = MavCodec(system_id=1, component_id=VEHICLE_COMPID,
                      signing=SigningConfig(key=random.Random(5).randbytes(32), link_id=1))
    for k in range(1, 6):
        proto.receive_datagram(telemetry_at_rest(plain, k), VEHICLE, 0.004 * k)
        proto.receive_datagram(telemetry_at_rest(forger, 10 + k), VEHICLE, 0.004 * k)
    stranger = ("127.0.0.1", 40000)
    for k in range(3):
        proto.receive_datagram(h.telemetry(), stranger, 0.1)      # well signed, wrong address
    assert proto.datagrams_to_send() == [] and proto.events() == []
    assert proto.channels == {}
    drops = proto.codec.counters.as_dict()
    assert drops["unsigned"] == 15 and drops["bad_signature"] == 15, drops
    assert proto.foreign_datagrams == 3
    # The genuine vehicle is still served.
    assert h.step() == 1


def test_a_final_status_needs_no_timer_and_sends_nothing(
    cfg: VehicleConfig, synth: GainSet
) -> None:
    """The status the service reports when it stops: the counters so far, for every vehicle,
    with no heartbeat, no parameter read and no link verdict of its own."""
    h = Harness(cfg, synth, signed=False)
    for _ in range(7):
        h.step()
    proto = h.proto
    proto.datagrams_to_send()
    proto.events()
    proto.report_status(h.t[-1] + 0.01)
    assert proto.datagrams_to_send() == []
    events = proto.events()
    assert [type(e) for e in events] == [StatusReport]
    assert events[0].document["samples"] == 7 and events[0].document["link_up"] is True


def test_link_supervision_runs_on_the_protocol_timer(cfg: VehicleConfig, synth: GainSet) -> None:
    h = Harness(cfg, synth, signed=False)
    for _ in range(50):
        h.step()
    last = h.t[-1]
    proto = h.proto
    proto.handle_timer(last + 0.1)
    out = without_watchdog_reads(proto.datagrams_to_send())
    assert [to for _, to in out] == [None]                 # a heartbeat for every vehicle
    [beat] = h.vcodec.decode(out[0][0])
    assert beat.name == "HEARTBEAT" and beat.msg.type == mav.MAV_TYPE_GCS
    status = [e for e in proto.events() if type(e) is StatusReport]
    assert len(status) == 1 and status[0].document["link_up"] is True
    assert status[0].document["samples"] == 50
    proto.handle_timer(last + 1.0)                         # 1 s without telemetry: > 0.5 s
    events = proto.events()
    link = [(e.alarm.event, e.alarm.kind) for e in events if type(e) is AlarmChanged]
    assert link == [("raise", "link")]
    assert [e.document["link_up"] for e in events if type(e) is StatusReport] == [False]
    before = len(h.events)
    h.step()                                               # telemetry again
    cleared = [(e.alarm.event, e.alarm.kind) for e in h.events[before:]
               if type(e) is AlarmChanged]
    assert cleared == [("clear", "link")]


def test_frames_are_handed_over_for_recording_only_when_asked(cfg: VehicleConfig,
                                                              synth: GainSet) -> None:
    quiet = Harness(cfg, synth, signed=False)
    quiet.step()
    assert not [e for e in quiet.events if type(e) is FramesReceived]
    rec = Harness(cfg, synth, signed=False, record=True)
    sent = rec.telemetry()
    rec.proto.receive_datagram(sent, VEHICLE, 0.0)
    frames = [e for e in rec.proto.events() if type(e) is FramesReceived]
    assert len(frames) == 1 and b"".join(frames[0].frames) == sent


def test_the_asyncio_service_is_this_protocol_behind_a_socket(cfg: VehicleConfig,
                                                              synth: GainSet) -> None:
    """Service.handle_datagram gives the bytes the protocol gives (the adapter adds nothing
    to a correction)."""
    from gcs_service.service.app import Service, ServiceOptions

    svc = Service(ServiceOptions(listen=("127.0.0.1", 0), vehicles=(VEHICLE,), gamma=(10.0, 10.0)),
                  cfg, synth)

    class Link:
        allowed_peers = frozenset({VEHICLE})

        def __init__(self) -> None:
            self.sent: list[tuple[bytes, object]] = []

        def send(self, data: bytes, addr: object = None) -> int:
            self.sent.append((data, addr))
            return 1

    svc.link = Link()  # type: ignore[assignment]
    svc.protocol.codec.mav.seq = 0
    ref = Harness(cfg, synth, signed=False)
    ref.proto.codec.mav.seq = 0
    data = ref.telemetry()
    svc.handle_datagram(data, VEHICLE)
    ref.proto.receive_datagram(data, VEHICLE, 0.0)
    assert svc.link.sent == ref.proto.datagrams_to_send()  # type: ignore[attr-defined]
    assert len(svc.link.sent) == 1                         # type: ignore[attr-defined]


def test_the_service_records_a_lockstep_run_in_simulated_time(cfg: VehicleConfig,
                                                               synth: GainSet, tmp_path) -> None:
    """With ``--tlog-clock sim`` the service's tlog stamps each received sample, and the
    correction answering it, at one fixed unix time plus the sample's time, however fast the
    exchange went (here: as fast as memory)."""
    import argparse

    from ftc_common.mavlink.tlog import TlogWriter, read_tlog
    from gcs_service.service.app import (
        Service,
        ServiceOptions,
        add_arguments,
        options_from_args,
    )

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--vehicle", "udpout:127.0.0.1:14560", "--no-zenoh",
                              "--tlog-clock", "sim"])
    assert options_from_args(args).tlog_clock == "sim"
    assert options_from_args(parser.parse_args(["--vehicle", "udpout://127.0.0.1:1",
                                                "--no-zenoh"])).tlog_clock == "wall"

    svc = Service(ServiceOptions(vehicles=(VEHICLE,), gamma=(10.0, 10.0), tlog_clock="sim"),
                  cfg, synth)

    class Link:
        def send(self, data: bytes, addr: object = None) -> int:
            return 1

    svc.link = Link()  # type: ignore[assignment]
    ref = Harness(cfg, synth, signed=False)
    with TlogWriter(tmp_path / "service.tlog") as tlog:
        svc.tlog = tlog
        for _ in range(30):
            svc.handle_datagram(ref.telemetry(), VEHICLE)
            ref.vehicle.advance()
    reader = mav.MAVLink(None)
    anchors = {}
    for t_us, raw in read_tlog(tmp_path / "service.tlog"):
        for m in reader.parse_buffer(raw) or []:
            if m.get_type() in ("ACTUATOR_CONTROL_TARGET", "SET_ACTUATOR_CONTROL_TARGET"):
                anchors.setdefault(m.get_type(), set()).add(t_us - m.time_usec)
    assert len(anchors) == 2 and len(set.union(*anchors.values())) == 1


def test_a_stranger_gets_nothing_and_the_vehicle_its_answers(cfg: VehicleConfig,
                                                              synth: GainSet) -> None:
    """Replaces the process test ``test_service_sends_only_to_configured_peers`` (formerly in
    ``tests/integration/test_packet_loss.py``): a stranger sending heartbeats and complete
    samples with the sysid of a real vehicle and valid CRCs is answered nothing, not even by
    the heartbeat, which goes to the configured vehicles (``None``; the link's peer policy
    that resolves it is ``tests/integration/test_udp.py::test_exchange_and_peer_policy``),
    while the configured vehicle, interleaved with it, gets a correction echoing each of its
    samples and nothing else."""
    h = Harness(cfg, synth, signed=False)
    proto = h.proto
    tx = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    stranger = ("127.0.0.1", 40001)
    beat = tx.encode(tx.mav.heartbeat_encode(mav.MAV_TYPE_VTOL_TILTROTOR,
                                             mav.MAV_AUTOPILOT_GENERIC, 0, 0,
                                             mav.MAV_STATE_ACTIVE))
    for k in range(100):
        proto.receive_datagram(beat + telemetry_at_rest(tx, k), stranger, 0.004 * k)
    assert proto.datagrams_to_send() == [] and proto.events() == []
    assert proto.foreign_datagrams == 100 and proto.channels == {}
    out = []
    for k in range(100, 150):
        proto.receive_datagram(beat + telemetry_at_rest(tx, k), VEHICLE, 0.004 * k)
        proto.receive_datagram(beat + telemetry_at_rest(tx, k + 1000), stranger, 0.004 * k)
        out += proto.datagrams_to_send()
    proto.handle_timer(0.6)
    out += without_watchdog_reads(proto.datagrams_to_send())
    assert {to for _, to in out} == {VEHICLE, None}
    frames = [(f.name, to) for data, to in out for f in h.vcodec.decode(data)]
    assert ("HEARTBEAT", None) in frames
    echoed = [f.msg.time_usec for data, to in out if to == VEHICLE
              for f in h.vcodec.decode(data)]
    assert echoed == [4000 * k for k in range(100, 150)]
    assert proto.foreign_datagrams == 150


def test_a_signed_protocol_counts_what_it_drops_in_its_status(cfg: VehicleConfig,
                                                               synth: GainSet) -> None:
    """Replaces the process test ``test_signed_service_drops_and_counts_unsigned_telemetry``
    (``tests/integration/test_signing_e2e.py``), sample for sample: signed telemetry is
    answered with signed corrections; unsigned and wrong-key telemetry from the vehicle's
    address, a byte-identical replay, and telemetry from a stranger get none; the status
    document counts each by reason (``mavlink_drops``), the stranger's as foreign, and says
    ``"signing": true``. (That the bus publishes this document is held by the Zenoh tests.)"""
    h = Harness(cfg, synth, signed=True)
    proto = h.proto
    signed = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=KEY, link_id=0),
                      now_us=clock)
    plain = MavCodec(system_id=1, component_id=1)
    forger = MavCodec(system_id=1, component_id=1,
                      signing=SigningConfig(key=random.Random(98).randbytes(32), link_id=0))
    stranger = ("127.0.0.1", 40002)
    answered: list[int] = []

    def send(data: bytes, addr: tuple[str, int], k: int) -> None:
        proto.receive_datagram(data, addr, 0.004 * k)
        collect()

    def collect() -> None:
        for out, to in proto.datagrams_to_send():
            assert to == VEHICLE
            for f in h.vcodec.decode(out):
                assert f.name == "SET_ACTUATOR_CONTROL_TARGET" and f.signed and f.sys_id == 255
                answered.append(int(f.msg.time_usec) // 4000)

    kept = {}
    for k in range(10):                                   # signed: answered
        kept[k] = telemetry_at_rest(signed, k)
        send(kept[k], VEHICLE, k)
    for k in range(10, 15):
        send(telemetry_at_rest(plain, k), VEHICLE, k)     # 5 x 3 unsigned
    for k in range(15, 17):
        send(telemetry_at_rest(forger, k), VEHICLE, k)    # 2 x 3 bad_signature
    send(kept[5], VEHICLE, 17)                            # 3 replay
    for k in range(17, 20):
        send(telemetry_at_rest(plain, k), stranger, k)    # 3 foreign
    send(kept[6], stranger, 20)                           # 1 foreign
    send(telemetry_at_rest(signed, 20), VEHICLE, 20)      # answered, after the hold
    assert answered == [*range(10)]                       # held for the 10 missing
    proto.release_due(0.004 * 20 + HOLD_S)
    collect()
    assert answered == [*range(10), 20]
    proto.handle_timer(0.1)
    [status] = [e.document for e in proto.events() if type(e) is StatusReport]
    assert status["signing"] is True and status["samples"] == 11
    drops = status["mavlink_drops"]
    assert (drops["unsigned"], drops["bad_signature"], drops["replay"]) == (15, 6, 3)
    assert drops["accepted"] == 33
    assert status["foreign_datagrams"] == 4 and status["corrections"] == 11


# -- operator control ----------------------------------------------------------------------------

def _status(h: Harness) -> dict:
    h.proto.handle_timer(h.t[-1])
    h.proto.datagrams_to_send()
    [st] = [e.document for e in h.proto.events() if type(e) is StatusReport]
    return st


def test_operator_control_of_one_vehicle_through_the_protocol(cfg: VehicleConfig,
                                                              synth: GainSet) -> None:
    """FTC off: the vehicle gets zero corrections and its applied u_add returns to zero; on
    again, it compensates again; Gamma only as certified; an alarm acknowledged."""
    h = Harness(cfg, synth, signed=False)
    h.inject_bias(1, 0.5, 3.0)
    steps = round(1.0 / cfg.rates.dt_s)
    for _ in range(5 * steps):
        h.step()
    assert abs(h.u_applied[-1][1] + 0.5) < 0.05
    out = h.proto.set_ftc_enabled("vehicle1", False)
    assert (out.accepted, out.ftc_enabled, out.pending, out.reason) == (True, False, False, None)
    assert out.t_s == pytest.approx(h.t[-1])
    before = len(h.events)
    for _ in range(steps):
        h.step()
    sent = [e.output.correction.u_add for e in h.events[before:] if type(e) is SampleAnswered]
    assert len(sent) == steps and set(sent) == {(0.0, 0.0)}   # answered, with zeros
    assert np.abs(h.u_applied[-1]).max() == 0.0            # ramped to zero by the vehicle
    assert _status(h)["ftc_enabled"] is False
    assert h.proto.set_ftc_enabled("vehicle1", True).ftc_enabled is True
    for _ in range(steps):
        h.step()
    assert abs(h.u_applied[-1][1] + 0.5) < 0.05           # compensating again

    refused = h.proto.set_gamma("vehicle1", 5.0)
    assert not refused.accepted and refused.gamma == (10.0, 10.0)
    assert refused.reason == ("Gamma [5, 5]: not covered by the certificate of gain set "
                              "'synth' (certified: diag(1, 1), diag(10, 10))")
    accepted = h.proto.set_gamma("vehicle1", (1.0, 1.0))
    assert accepted.accepted and accepted.gamma == (1.0, 1.0)
    assert _status(h)["gamma"] == [1.0, 1.0]
    assert h.proto.gains_document("vehicle1")["gamma"] == [1.0, 1.0]
    assert h.proto.gains_document("vehicle1")["certified_gamma"] == [[1.0, 1.0], [10.0, 10.0]]

    ack = h.proto.acknowledge("vehicle1")
    assert ack.accepted and ack.acknowledged == ("fault",)
    assert _status(h)["acknowledged"] == ["fault"]
    again = h.proto.acknowledge("vehicle1", "link")
    assert not again.accepted and "no raised link alarm" in str(again.reason)
    unknown = h.proto.set_ftc_enabled("uav9", False)
    assert unknown == ControlOutcome("uav9", "ftc", False, "unknown vehicle 'uav9'", True,
                                     (10.0, 10.0))


def test_control_before_the_first_sample_applies_at_it(cfg: VehicleConfig,
                                                       synth: GainSet) -> None:
    h = Harness(cfg, synth, signed=False)
    off = h.proto.set_ftc_enabled("vehicle1", False)
    assert off.accepted and off.pending and off.ftc_enabled is False and off.t_s is None
    low = h.proto.set_gamma("vehicle1", 1.0)
    assert low.accepted and low.pending and low.gamma == (1.0, 1.0)
    ack = h.proto.acknowledge("vehicle1")
    assert not ack.accepted and "not heard from" in str(ack.reason)
    h.inject_bias(1, 0.5, 0.5)
    for _ in range(round(1.0 / cfg.rates.dt_s)):
        h.step()
    ch = h.proto.channels[1]
    assert (ch.ftc_enabled, ch.gamma) == (False, (1.0, 1.0))
    assert np.abs(np.array(h.u_applied)).max() == 0.0


def test_alarms_left_open_by_a_previous_run_are_closed_or_confirmed(cfg: VehicleConfig,
                                                                    synth: GainSet) -> None:
    h = Harness(cfg, synth, signed=False)
    h.proto.resume_alarms([
        {"vehicle": "vehicle1", "kind": "fault", "event": "raise", "t_s": 7.5, "threshold": 5.5},
        {"vehicle": "vehicle1", "kind": "link", "event": "raise", "t_s": 8.0,
         "statistic": 0.6, "threshold": 0.5}])
    events = [e for e in h.proto.events() if type(e) is AlarmChanged]
    assert [(e.vehicle, e.alarm.event, e.alarm.kind, e.alarm.reason, e.alarm.t_s)
            for e in events] == [("vehicle1", "clear", "fault", "restart", 7.5),
                                 ("vehicle1", "raise", "link", "restart", 8.0)]
    assert events[0].alarm.as_dict()["reason"] == "restart"
    h.step()                                           # the vehicle is heard from again
    cleared = [(e.alarm.event, e.alarm.kind) for e in h.events if type(e) is AlarmChanged]
    assert cleared == [("clear", "link")]


# -- each sysid bound to its address; per-vehicle keys -------------------------------------

V1, V2 = ("127.0.0.1", 14561), ("127.0.0.1", 14562)
FAR_US = 10**12                                 # a far-future time_usec


class Fleet:
    """Two vehicle cores (sysids 1 and 2, at V1 and V2) and one GcsProtocol, in lockstep.

    ``keys`` gives each vehicle's signing key (None: unsigned); ``shared`` is the service's
    key for vehicles without their own (``own``: sysid -> key, as ``--vehicle-key``)."""

    def __init__(self, cfg: VehicleConfig, gains: GainSet, *, keys: dict[int, bytes | None],
                 shared: bytes | None = None, own: dict[int, bytes] | None = None,
                 pinned: dict[int, tuple[str, int]] | None = None) -> None:
        self.addr = {1: V1, 2: V2}
        self.vehicles, self.codecs = {}, {}
        for s, key in keys.items():
            self.vehicles[s] = Vehicle(cfg, gains, VehicleSettings(
                sysid=s, lockstep=True, signing_required=key is not None))
            self.codecs[s] = MavCodec(system_id=s, component_id=VEHICLE_COMPID, now_us=clock,
                                      signing=None if key is None else SigningConfig(key=key))

        def gcs(key: bytes | None) -> MavCodec:
            return MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, now_us=clock,
                            signing=None if key is None else SigningConfig(key=key, link_id=1))

        self.proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(V1, V2), gamma=(10.0, 10.0),
                                                         bindings=pinned or {}),
                                 codec=gcs(shared),
                                 vehicle_codecs={s: gcs(k) for s, k in (own or {}).items()})
        self.answered = {s: 0 for s in keys}
        self.stray: list[tuple[bytes, object]] = []
        self.now = 0.0

    def telemetry(self, s: int) -> bytes:
        return b"".join(self.codecs[s].encode_payloads(self.vehicles[s].sample_payloads()))

    def deliver(self) -> None:
        for data, to in self.proto.datagrams_to_send():
            targets = [s for s, a in self.addr.items() if to in (a, None) and s in self.codecs]
            if not targets:
                self.stray.append((data, to))
            for s in targets:
                for frame in self.codecs[s].decode(data):
                    self.vehicles[s].handle(frame, self.vehicles[s].t_s, to)
                    if frame.name == "SET_ACTUATOR_CONTROL_TARGET" \
                            and frame.msg.target_system == s:
                        self.answered[s] += 1

    def step(self, *sysids: int) -> None:
        for s in sysids or tuple(self.vehicles):
            self.proto.receive_datagram(self.telemetry(s), self.addr[s], self.now)
            self.deliver()
            self.vehicles[s].advance()
        self.now += 0.004


@pytest.mark.parametrize("signed", [False, True])
def test_a_sample_claiming_sysid_1_from_vehicle_2s_address_is_dropped_and_counted(
        cfg: VehicleConfig, synth: GainSet, signed: bool) -> None:
    """One datagram from vehicle 2's address claiming sysid 1, far in the future (signed with
    the fleet's shared key, or unsigned): dropped and counted; vehicle 1 is answered every
    sample, before and after, and nothing goes to vehicle 2 for it."""
    key = KEY if signed else None
    fleet = Fleet(cfg, synth, keys={1: key, 2: key}, shared=key)
    for _ in range(50):
        fleet.step()
    impostor = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock,
                        signing=None if key is None else SigningConfig(key=KEY, link_id=7))
    ch1 = fleet.proto.channels[1]
    samples = ch1.counters.samples
    forged = b"".join(telemetry_frames(impostor, FAR_US, np.zeros(3), np.zeros(2), np.zeros(2)))
    fleet.proto.receive_datagram(forged, V2, fleet.now)
    assert fleet.proto.datagrams_to_send() == []
    assert fleet.proto.bindings.refused == {1: 1} and ch1.counters.samples == samples
    for _ in range(50):
        fleet.step()
    assert fleet.answered == {1: 100, 2: 100}
    assert ch1.counters.rejected == {"non_finite_or_range": 0, "out_of_order": 0, "time_jump": 0}
    fleet.proto.handle_timer(fleet.now)
    status = {e.vehicle: e.document for e in fleet.proto.events() if type(e) is StatusReport}
    assert status["vehicle1"]["wrong_address"] == 1 and status["vehicle2"]["wrong_address"] == 0
    assert status["vehicle1"]["wrong_address_samples"] == 1


def test_a_pinned_sysid_is_refused_from_anywhere_else_even_first(cfg: VehicleConfig,
                                                                  synth: GainSet) -> None:
    fleet = Fleet(cfg, synth, keys={2: None}, pinned={1: V1})
    impostor = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock)
    for k in range(1, 4):
        fleet.proto.receive_datagram(telemetry_at_rest(impostor, k), V2, 0.004 * k)
    assert fleet.proto.channels == {} and fleet.proto.bindings.refused == {1: 3}
    fleet.proto.receive_datagram(telemetry_at_rest(impostor, 100), V2, 100.0)  # pinned for good
    assert fleet.proto.channels == {}
    fleet.proto.receive_datagram(telemetry_at_rest(impostor, 4), V1, 0.02)
    assert 1 in fleet.proto.channels and fleet.proto.address_of[1] == V1


def test_a_learned_binding_is_released_after_the_telemetry_timeout(cfg: VehicleConfig,
                                                                   synth: GainSet) -> None:
    """A vehicle heard at V1 that went quiet for longer than the telemetry timeout may come
    back from V2 (a new port); before that, V2's samples of it are refused."""
    fleet = Fleet(cfg, synth, keys={2: None})
    moved = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock)
    proto = fleet.proto
    proto.receive_datagram(telemetry_at_rest(moved, 1), V1, 1.0)
    proto.receive_datagram(telemetry_at_rest(moved, 2), V2, 1.4)
    assert proto.bindings.refused == {1: 1} and proto.address_of[1] == V1
    proto.handle_timer(1.6)                        # 0.6 s > 0.5 s: released
    assert proto.bindings.address(1) is None
    proto.receive_datagram(telemetry_at_rest(moved, 3), V2, 1.7)
    assert proto.address_of[1] == V2 and proto.bindings.address(1) == V2
    assert [to for _, to in without_watchdog_reads(proto.datagrams_to_send())
            if to is not None] == [V1, V2]


def test_a_vehicle_with_its_own_key(cfg: VehicleConfig, synth: GainSet) -> None:
    """Vehicle 1 has a key of its own, vehicle 2 the shared one. Frames claiming sysid 1
    signed with the shared key (vehicle 2 could make them) are dropped as wrong_key; vehicle
    1's own are corrected with its key; a sample signed with its key moves its binding at
    once; the heartbeats are signed with the key each address can verify."""
    own1 = bytes(range(100, 132))
    fleet = Fleet(cfg, synth, keys={1: own1, 2: KEY}, shared=KEY, own={1: own1})
    proto = fleet.proto
    proto.handle_timer(0.0)
    beats = proto.datagrams_to_send()
    assert sorted(to for _, to in beats) == [V1, V1, V2, V2]   # shared + own1 to each, unbound
    for _ in range(20):
        fleet.step()
    assert fleet.answered == {1: 20, 2: 20}
    by_shared = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock,
                         signing=SigningConfig(key=KEY, link_id=0))
    forged = b"".join(telemetry_frames(by_shared, FAR_US, np.zeros(3), np.zeros(2), np.zeros(2)))
    proto.receive_datagram(forged, V2, fleet.now)           # checked with vehicle 1's key
    assert proto.codec_of(1).counters.bad_signature == 3
    beat = fleet.codecs[2].encode(fleet.codecs[2].mav.heartbeat_encode(2, 12, 0, 0, 4))
    proto.receive_datagram(beat + forged, V2, fleet.now)    # checked with the shared key
    assert proto.wrong_key_frames == 3 and proto.datagrams_to_send() == []
    assert proto.channels[1].counters.rejected["time_jump"] == 0
    proto.handle_timer(fleet.now)
    beats = without_watchdog_reads(proto.datagrams_to_send())
    assert sorted(to for _, to in beats) == [V1, V2]           # bound: one key each
    for data, to in beats:
        [frame] = fleet.codecs[1 if to == V1 else 2].decode(data)
        assert frame.signed                                     # verified with the right key
    # Vehicle 1 signs from V2 now (its port changed): its own key proves it, at once.
    fleet.addr[1] = V2
    fleet.step(1)
    assert proto.address_of[1] == V2 and fleet.answered[1] == 21
    assert proto.bindings.moves == 1
    proto.handle_timer(fleet.now)
    docs = {e.vehicle: e.document for e in proto.events() if type(e) is StatusReport}
    assert docs["vehicle1"]["own_key"] and not docs["vehicle2"]["own_key"]
    assert docs["vehicle1"]["wrong_key_frames"] == 3


def test_vehicle_options_bind_and_key_by_sysid(tmp_path: Path) -> None:
    from ftc_common.errors import ConfigError
    from gcs_service.service.app import vehicle_endpoints, vehicle_keys

    addrs, pinned = vehicle_endpoints(["udpout://127.0.0.1:14561", "2=udpout://localhost:14562"])
    assert addrs == [V1, V2] and pinned == {2: V2}
    key = tmp_path / "v2.key"
    key.write_text(KEY.hex())
    key.chmod(0o600)
    assert vehicle_keys([f"2={key}"]) == {2: key}
    for bad in (["0=udpout://127.0.0.1:1"], ["x=udpout://127.0.0.1:1"],
                ["2=udpout://127.0.0.1:1", "2=udpout://127.0.0.1:2"], ["2=udpin://127.0.0.1:1"]):
        with pytest.raises(ConfigError) as err:
            vehicle_endpoints(bad)
        assert "--vehicle" in str(err.value) and "\n" not in str(err.value)
    for bad in ([f"{key}"], [f"256={key}"], [f"2={tmp_path / 'missing.key'}"],
                [f"2={key}", f"2={key}"]):
        with pytest.raises(ConfigError) as err:
            vehicle_keys(bad)
        assert "\n" not in str(err.value)


def test_the_timer_in_slices_serves_every_vehicle_once_a_cycle(cfg: VehicleConfig,
                                                                synth: GainSet) -> None:
    """``handle_timer(now, part, parts)``: over one cycle of ``parts`` calls every vehicle gets
    one heartbeat, one watchdog read and one status, and no call serves more than its slice;
    one call with the default serves them all, as before."""
    from gcs_service.service.protocol import StatusReport

    n, parts = 23, 10
    addrs = [("127.0.0.1", 15000 + s) for s in range(1, n + 1)]
    proto = GcsProtocol(cfg, synth, GcsSettings(vehicles=tuple(addrs), gamma=(10.0, 10.0)),
                        codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID))
    for s, addr in enumerate(addrs, start=1):
        proto.receive_datagram(telemetry_at_rest(MavCodec(system_id=s, component_id=VEHICLE_COMPID),
                                                 0), addr, 0.0)
    proto.datagrams_to_send(), proto.events()
    reader = MavCodec(system_id=200, component_id=1)

    def served(now: float, *args: int) -> tuple[list[tuple[str, Any]], list[str]]:
        proto.handle_timer(now, *args)
        sent = [(f.name, to) for data, to in proto.datagrams_to_send() for f in reader.decode(data)]
        return sent, [e.vehicle for e in proto.events() if type(e) is StatusReport]

    beats: list[Any] = []
    reads: list[Any] = []
    statuses: list[str] = []
    for part in range(parts):
        sent, st = served(1.0 + 0.1 * part, part, parts)
        assert len(st) <= -(-n // parts)
        assert {proto.vehicle_name(s) for s in range(1, n + 1) if s % parts == part} == set(st)
        beats += [to for name, to in sent if name == "HEARTBEAT"]
        reads += [to for name, to in sent if name == "PARAM_REQUEST_READ"]
        statuses += st
    assert sorted(beats) == sorted(addrs) and sorted(reads) == sorted(addrs)
    assert sorted(statuses) == sorted(proto.vehicle_name(s) for s in range(1, n + 1))
    sent, st = served(2.0)                       # all at once, as before
    assert [to for name, to in sent if name == "HEARTBEAT"] == [None]
    assert len(st) == n and len([1 for name, _ in sent if name == "PARAM_REQUEST_READ"]) == n
    with pytest.raises(ValueError, match="part 10 of 10"):
        proto.handle_timer(3.0, 10, 10)
