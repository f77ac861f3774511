"""The batched hot path (``GcsProtocol.receive_datagrams``) against each vehicle served alone.

A mixed fleet, in memory and lockstep: vehicles with another Gamma, with FTC off, with a
fault, one starting late, one losing a sample (a bridged gap), one sending a non-finite and
an out-of-range sample, one sending two samples in one wake-up. The fleet's protocol gets each
round's datagrams in one call; each vehicle's twin is served by a protocol of its own, one
datagram at a time (``receive_datagram``, the single-vehicle path). Per vehicle, the telemetry
and corrections agree to 1e-12 of their scale, and the alarm events and the drop and
rejection counts are identical. What is sent to a vehicle's address is addressed to its
sysid only, and a sample of a sysid nobody configured is dropped and counted.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]
from support import telemetry_frames
from tolerance import assert_close

from ftc_common.config import VehicleConfig
from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import (
    AlarmChanged,
    GcsProtocol,
    GcsSettings,
    SampleAnswered,
    SamplesAnswered,
    StatusReport,
)
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

SYSIDS = (1, 2, 3, 4, 5, 6)
ADDR = {s: ("127.0.0.1", 14560 + s) for s in SYSIDS}
ROUNDS = 1000
FAULTY, LOW_GAMMA, NO_FTC, LATE, GAPPY, BAD, DOUBLE = 1, 2, 3, 4, 5, 6, 1
LATE_FROM, GAP_AT, BAD_AT, DOUBLE_AT, FAULT_AT = 60, (200, 201), (300, 310), 800, 600


def _arm_fault(v: Vehicle) -> None:
    for name, value in (("FLT1_TYPE", 1.0), ("FLT1_OFFSET", 0.6)):
        assert v.params.set(name, value) is None
    result, text = v.inject_failure(
        mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG, 1.0, now_s=v.t_s
    )
    assert result == mav.MAV_RESULT_ACCEPTED, text


def _protocol(
    cfg: VehicleConfig, gains: GainSet, sysids: tuple[int, ...]
) -> GcsProtocol:
    proto = GcsProtocol(
        cfg,
        gains,
        GcsSettings(
            vehicles=tuple(ADDR[s] for s in sysids),
            bindings={s: ADDR[s] for s in sysids},
        ),
        codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID),
    )
    for s in sysids:
        if s == LOW_GAMMA:
            assert proto.set_gamma(f"vehicle{s}", (1.0, 1.0)).accepted
        if s == NO_FTC:
            assert proto.set_ftc_enabled(f"vehicle{s}", False).accepted
    return proto


class Side:
    """The vehicles and their protocol(s): one for all (batched) or one each (alone)."""

    def __init__(self, cfg: VehicleConfig, gains: GainSet, batched: bool,
                 prepared: bool = False) -> None:
        self.batched = batched
        self.vehicles = {
            s: Vehicle(cfg, gains, VehicleSettings(sysid=s, lockstep=True))
            for s in SYSIDS
        }
        self.codecs = {
            s: MavCodec(system_id=s, component_id=VEHICLE_COMPID) for s in SYSIDS
        }
        if batched:
            shared = _protocol(cfg, gains, SYSIDS)
            if prepared:
                # Built before any is heard; LOW_GAMMA's and NO_FTC's pending choices are
                # then applied by building theirs anew at their first sample.
                assert shared.prepare_channels() == len(SYSIDS)
                assert shared.prepare_channels() == 0 and shared.channels == {}
                self.prepared = dict(shared._prepared)
            self.protos = {s: shared for s in SYSIDS}
        else:
            self.protos = {s: _protocol(cfg, gains, (s,)) for s in SYSIDS}
        self.y: dict[int, list[np.ndarray]] = {s: [] for s in SYSIDS}
        self.corrections: dict[int, list[tuple[int, float, float]]] = {
            s: [] for s in SYSIDS
        }
        self.alarms: dict[int, list[dict[str, Any]]] = {s: [] for s in SYSIDS}
        self.u_add: dict[int, list[tuple[float, ...]]] = {s: [] for s in SYSIDS}
        """The service's (t_s, u_add, e_y) of each sample answered, in double precision."""
        self.answered_events = 0

    def datagrams(self, s: int, k: int) -> list[bytes]:
        v, codec = self.vehicles[s], self.codecs[s]
        if s == LATE and k < LATE_FROM or s == GAPPY and k in GAP_AT:
            return []
        if s == BAD and k in BAD_AT:
            y = (
                np.array([np.nan, 0.0, 0.0])
                if k == BAD_AT[0]
                else np.array([5e3, 0.0, 0.0])
            )
            return [b"".join(telemetry_frames(codec, v.t_us, y, v.u_mean, v.applied))]
        self.y[s].append(v.y.copy())
        return [b"".join(codec.encode_payloads(v.sample_payloads()))]

    def round(self, k: int) -> None:
        if k == FAULT_AT:
            _arm_fault(self.vehicles[FAULTY])
        ready: list[tuple[int, bytes]] = []
        for s in SYSIDS:
            ready += [(s, d) for d in self.datagrams(s, k)]
            if s == DOUBLE and k == DOUBLE_AT:
                # Its next sample is ready in the same wake-up (the correction of this one is
                # still on its way): the vehicle steps without it.
                self.vehicles[s].advance()
                ready += [(s, d) for d in self.datagrams(s, k)]
        now = k * 0.004
        if self.batched:
            self.protos[SYSIDS[0]].receive_datagrams(
                [(d, ADDR[s]) for s, d in ready], now
            )
        else:
            for s, d in ready:
                self.protos[s].receive_datagram(d, ADDR[s], now)
                self._events(self.protos[s])  # a SampleAnswered holds views of the core
        for proto in dict.fromkeys(self.protos.values()):
            self._deliver(proto)
            self._events(proto)
        for v in self.vehicles.values():
            v.advance()

    def _deliver(self, proto: GcsProtocol) -> None:
        by_addr = {a: s for s, a in ADDR.items()}
        for data, to in proto.datagrams_to_send():
            if to is None:
                continue  # a heartbeat to every vehicle (handle_timer)
            s = by_addr[to]
            v = self.vehicles[s]
            for frame in self.codecs[s].decode(data):
                assert frame.msg.target_system == s  # never another vehicle's
                if frame.name == "PARAM_REQUEST_READ":
                    assert frame.msg.param_id == "SIM_WDOG_MS"   # the service reads it
                    continue
                assert frame.name == "SET_ACTUATOR_CONTROL_TARGET"
                self.corrections[s].append(
                    (int(frame.msg.time_usec), *map(float, frame.msg.controls[:2]))
                )
                v.handle(frame, v.t_s, to)

    def _events(self, proto: GcsProtocol) -> None:
        for ev in proto.events():
            if type(ev) is AlarmChanged:
                self.alarms[int(ev.vehicle.removeprefix("vehicle"))].append(
                    ev.alarm.as_dict()
                )
            elif type(ev) is SampleAnswered:
                self.answered_events += 1
                s = int(ev.vehicle.removeprefix("vehicle"))
                self.u_add[s].append((ev.output.t_s, *ev.output.u_add, *ev.output.e_y))
            elif type(ev) is SamplesAnswered:
                self.answered_events += 1
                for name, t, u, e in zip(ev.vehicles, ev.t_s, ev.u_add, ev.e_y):
                    self.u_add[int(name.removeprefix("vehicle"))].append((t, *u, *e))


@pytest.mark.parametrize("prepared", [False, True], ids=["built_when_heard", "prepared"])
def test_each_vehicle_of_a_mixed_fleet_equals_itself_served_alone(
    cfg: VehicleConfig, synth: GainSet, prepared: bool
) -> None:
    """Also with the pinned vehicles' channels built before any is heard
    (``prepare_channels``): the same numbers, counters and alarms."""
    fleet, alone = Side(cfg, synth, True, prepared), Side(cfg, synth, False)
    for k in range(ROUNDS):
        fleet.round(k)
        alone.round(k)
    proto = fleet.protos[1]
    if prepared:
        assert proto._prepared == {}
        for s in SYSIDS:          # the prepared channel itself, unless the operator chose
            assert (proto.channels[s] is fleet.prepared[s]) == (s not in (LOW_GAMMA, NO_FTC))
            assert proto.channels[s].core._r == fleet.prepared[s].core._r
    assert fleet.answered_events < alone.answered_events / 3  # one event per wake-up
    for s in SYSIDS:
        a, b = np.array(fleet.y[s]), np.array(alone.y[s])
        assert a.shape == b.shape and len(a) > ROUNDS // 2
        assert_close(a, b, rel=1e-12, err_msg=f"telemetry of vehicle {s}")
        ch, ref = proto.channels[s], alone.protos[s].channels[s]
        ua, ub = np.array(fleet.u_add[s]), np.array(alone.u_add[s])
        assert ua.shape == ub.shape
        np.testing.assert_array_equal(ua[:, 0], ub[:, 0])  # the samples answered
        # u_add = -Gamma K (e_y + C De) (39) is a sum of terms of order |Gamma K| |y|, which
        # is much larger than u_add itself once the loop has settled: that is its scale.
        gk = np.abs(alone.protos[s].channels[s].core._GK).sum(axis=1).max()
        assert_close(
            ua[:, 1:3],
            ub[:, 1:3],
            rel=1e-12,
            scale=gk * float(np.abs(b).max()),
            err_msg=f"u_add of {s}",
        )
        assert_close(
            ua[:, 3:], ub[:, 3:], rel=1e-12, err_msg=f"residual of vehicle {s}"
        )
        # On the wire the corrections are float32: equal, or one float32 step apart where
        # the doubles straddle a rounding boundary.
        ca, cb = np.array(fleet.corrections[s]), np.array(alone.corrections[s])
        assert ca.shape == cb.shape and len(ca) == len(ua)
        np.testing.assert_array_equal(ca[:, 0], cb[:, 0])
        np.testing.assert_allclose(ca[:, 1:], cb[:, 1:], rtol=2.0**-23, atol=0.0)

        # Alarms: the same events at the same samples; the statistic each carries is a sum of
        # terms e_i S_ij e_j, of order |Sigma^-1| |e_y|^2.
        def decisions(alarms: list[dict[str, Any]]) -> list[dict[str, Any]]:
            return [{k: v for k, v in a.items() if k != "statistic"} for a in alarms]

        assert decisions(fleet.alarms[s]) == decisions(alone.alarms[s]), (
            f"alarms of {s}"
        )
        stat = [
            [a["statistic"] or 0.0 for a in side.alarms[s]] for side in (fleet, alone)
        ]
        sig = np.abs(ch.detector.sigma_inv).sum()
        assert_close(
            stat[0], stat[1], rel=1e-12, scale=sig * float(np.abs(ub[:, 3:]).max()) ** 2
        )
        assert ch.counters == ref.counters, f"counters of vehicle {s}"
        assert ch.gamma == ref.gamma and ch.ftc_enabled == ref.ftc_enabled
    # The mix really exercised what it is for.
    assert [a["event"] for a in fleet.alarms[FAULTY]][:1] == ["raise"]
    assert np.abs(np.array(fleet.corrections[NO_FTC])[:, 1:]).max() == 0.0
    bad = proto.channels[BAD].counters
    assert (
        bad.rejected["non_finite_or_range"] == 1
        and proto.assembler.counters.non_finite == 1
    )
    assert proto.channels[GAPPY].counters.gaps_bridged == 1
    assert proto.channels[LOW_GAMMA].gamma == (1.0, 1.0)
    assert (
        sum(p.assembler.counters.samples for p in alone.protos.values())
        == proto.assembler.counters.samples
    )


def test_a_sample_of_an_unknown_sysid_is_dropped_and_counted(
    cfg: VehicleConfig, synth: GainSet
) -> None:
    """From vehicle 1's address, a sample claiming sysid 99 (configured nowhere) and one
    claiming vehicle 2's: both dropped and counted; nothing is sent for them, and vehicle 1
    and 2 are answered as before."""
    fleet = Side(cfg, synth, True)
    for k in range(50):
        fleet.round(k)
    proto = fleet.protos[1]
    before = {s: len(fleet.corrections[s]) for s in SYSIDS}
    stranger = MavCodec(system_id=99, component_id=VEHICLE_COMPID)
    impostor = MavCodec(system_id=2, component_id=VEHICLE_COMPID)
    zeros = np.zeros(2)
    forged = [
        b"".join(telemetry_frames(c, 10**9, np.zeros(3), zeros, zeros))
        for c in (stranger, impostor)
    ]
    proto.receive_datagrams([(d, ADDR[1]) for d in forged], 0.2)
    assert proto.datagrams_to_send() == []
    assert 99 not in proto.channels and proto.unknown_sysid_samples == 1
    assert proto.bindings.refused == {2: 1}
    proto.handle_timer(0.2)
    status = {e.vehicle: e.document for e in proto.events() if type(e) is StatusReport}
    assert status["vehicle1"]["unknown_sysid_samples"] == 1
    for k in range(50, 60):
        fleet.round(k)
    assert all(len(fleet.corrections[s]) == before[s] + 10 for s in SYSIDS if s != LATE)


@pytest.mark.parametrize("gamma", [(1.0, 1.0), (10.0, 10.0)])
def test_a_core_row_steps_the_same_alone_and_in_a_batch(
    cfg: VehicleConfig, synth: GainSet, gamma: tuple[float, float]
) -> None:
    """FtcCore rows: per-row time, per-row Gamma, one bad row rejected without the others."""
    from gcs_service.core.ftc import FtcCore

    batch = FtcCore(
        cfg.plant,
        synth,
        (10.0, 10.0),
        cfg.rates.dt_s,
        cfg.ftc.u_add_limit,
        batch=4,
        y_abs_max=1e3,
    )
    rows = [batch.row(r) for r in range(4)]
    rows[1].set_gamma(gamma)
    solo = [
        FtcCore(cfg.plant, synth, g, cfg.rates.dt_s, cfg.ftc.u_add_limit, y_abs_max=1e3)
        for g in ((10.0, 10.0), gamma, (10.0, 10.0), (10.0, 10.0))
    ]
    rng = np.random.default_rng(3)
    for k in range(1, 40):
        t = (
            np.array([k, k, k + 0.5, k if k != 20 else k - 30]) * 0.004
        )  # row 3 goes back
        y = rng.normal(size=(4, 3)) * 0.1
        u = rng.normal(size=(4, 2)) * 0.1
        if k == 10:
            y[2, 0] = np.nan
        rejected = batch.step(t, y, u, rows=np.arange(4))
        for r in range(4):
            try:
                solo[r].step(float(t[r]), y[r], u[r])
                assert not rejected[r]
            except LinkError:
                assert rejected[r]
            assert_close(batch.u_add[r], solo[r].u_add[0], rel=1e-12, scale=1.0)
            assert_close(
                batch.memory[r],
                solo[r].memory[0],
                rel=1e-12,
                scale=float(np.abs(solo[r].memory).max()),
            )
    assert rows[1].t_s == pytest.approx(39 * 0.004) and rows[3].t_s == pytest.approx(
        39 * 0.004
    )
    assert rows[1].Gamma[0, 0] == gamma[0] and rows[0].Gamma[0, 0] == 10.0


@pytest.mark.parametrize("signed", [False, True])
def test_one_vehicle_gets_the_same_bytes_from_the_batched_path(
    cfg: VehicleConfig, synth: GainSet, signed: bool
) -> None:
    """The service now drains its socket and calls ``receive_datagrams``: for one vehicle
    that must send exactly what ``receive_datagram`` sends, byte for byte, sample after
    sample (the same arithmetic: the row steps as an N = 1 core), signed or not."""
    from ftc_common.mavlink.signing import SigningConfig

    key = bytes(range(32))

    def run(batched: bool) -> list[bytes]:
        def sign(link: int) -> SigningConfig | None:
            return SigningConfig(key=key, link_id=link) if signed else None

        v = Vehicle(cfg, synth, VehicleSettings(lockstep=True, signing_required=signed))
        vc = MavCodec(
            system_id=1,
            component_id=VEHICLE_COMPID,
            signing=sign(1),
            now_us=lambda: 1_800_000_000_000_000,
        )
        proto = GcsProtocol(
            cfg,
            synth,
            GcsSettings(vehicles=(ADDR[1],)),
            codec=MavCodec(
                system_id=GCS_SYSID,
                component_id=GCS_COMPID,
                signing=sign(2),
                now_us=lambda: 1_800_000_000_000_000,
            ),
        )
        sent = []
        for k in range(300):
            if k == 150:
                _arm_fault(v)
            data = b"".join(vc.encode_payloads(v.sample_payloads()))
            if batched:
                proto.receive_datagrams([(data, ADDR[1])], k * 0.004)
            else:
                proto.receive_datagram(data, ADDR[1], k * 0.004)
            for out, _ in proto.datagrams_to_send():
                sent.append(out)
                for frame in vc.decode(out):
                    v.handle(frame, v.t_s, ADDR[1])
            v.advance()
        return sent

    one, batched = run(False), run(True)
    assert len(one) == 300 and batched == one
