"""The service on a delayed link, in lockstep: the sans-I/O vehicle with SIM_CORR_DELAY_N and
``GcsProtocol`` joined frame for frame (both ways, so the vehicle's PARAM_VALUE answers reach
the service). Deterministic: the delay is simulated time, nothing waits on a clock.

* the predictor makes the error after a fault's onset smaller than without it;
* beyond the certified margin the service goes to monitor-only and raises the link alarm,
  naming the delay and the margin, within 1 s;
* the service reads SIM_WDOG_MS and raises the link alarm when the delay approaches it, or
  when the vehicle reports stale corrections;
* the status reports the delay, jitter and loss it measured.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from gcs_service.core.link_estimate import LinkEstimate
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import (
    AlarmChanged,
    GcsProtocol,
    GcsSettings,
    StatusReport,
)
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

VEHICLE = ("127.0.0.1", 14560)
FAULT_AT_S = 2.0


@dataclass
class Lockstep:
    t: np.ndarray
    y: np.ndarray
    u_sent: list[tuple[int, float, float]]
    alarms: list[Any]
    status: list[dict[str, Any]] = field(default_factory=list)

    def rms(self, cfg: VehicleConfig, t0: float, t1: float) -> float:
        r = reference(cfg.plant, cfg.scenario.u_ref)
        sel = (self.t >= t0) & (self.t <= t1)
        return float(np.sqrt(np.mean((r[None] - self.y[sel]) ** 2)))


def lockstep(cfg: VehicleConfig, gains: GainSet, *, delay_n: int, predictor: bool,
             wdog_ms: float = 1000.0, duration_s: float = 5.0, gamma: tuple[float, ...] | None
             = None) -> Lockstep:
    v = Vehicle(cfg, gains, VehicleSettings(duration_s=duration_s))
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), predictor=predictor,
                                                gamma=gamma),
                        codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID))
    for name, val in (("SIM_CORR_DELAY_N", float(delay_n)), ("SIM_WDOG_MS", wdog_ms),
                      ("FLT2_TYPE", 1.0), ("FLT2_OFFSET", 0.5), ("FLT2_START", FAULT_AT_S)):
        assert v.params.set(name, val) is None
    v.guard.timeout_s = wdog_ms * 1e-3
    result, text = v.inject_failure(mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG, 2,
                                    now_s=0.0)
    assert result == mav.MAV_RESULT_ACCEPTED, text
    events: list[Any] = []
    sent: list[tuple[int, float, float]] = []

    def to_vehicle() -> None:
        for data, _to in proto.datagrams_to_send():
            for frame in vcodec.decode(data):
                if frame.name == "SET_ACTUATOR_CONTROL_TARGET":
                    sent.append((int(frame.msg.time_usec), *frame.msg.controls[:2]))
                replies = v.handle(frame, v.t_s, VEHICLE)
                if replies:
                    proto.receive_datagram(b"".join(vcodec.encode(m) for m in replies),
                                           VEHICLE, v.t_s)
        events.extend(proto.events())

    ts, ys = [], []
    next_tick = 0.5
    while True:
        if v.t_s >= next_tick:
            proto.handle_timer(next_tick)
            to_vehicle()
            next_tick += 1.0
        ts.append(v.t_s)
        ys.append(v.y.copy())
        proto.receive_datagram(b"".join(vcodec.encode_payloads(v.sample_payloads())), VEHICLE,
                               v.t_s)
        to_vehicle()
        if not v.stepping:
            break
        v.advance()
    return Lockstep(np.array(ts), np.array(ys), sent,
                    [e.alarm for e in events if type(e) is AlarmChanged],
                    [e.document for e in events if type(e) is StatusReport])


def test_the_predictor_makes_the_error_smaller_with_a_fixed_delay(cfg: VehicleConfig,
                                                                  synth: GainSet) -> None:
    """SIM_CORR_DELAY_N = 25 (100 ms at 250 Hz), a 0.5 bias on delta_l at t = 2 s: the RMS
    tracking error over the 3 s after the onset is smaller with the predictor, and the delay
    the status reports is the one the vehicle was given."""
    plain = lockstep(cfg, synth, delay_n=25, predictor=False)
    pred = lockstep(cfg, synth, delay_n=25, predictor=True)
    base = lockstep(cfg, synth, delay_n=0, predictor=True)
    window = (FAULT_AT_S, 5.0)
    e_plain, e_pred, e_base = (r.rms(cfg, *window) for r in (plain, pred, base))
    assert e_base < e_pred < 0.8 * e_plain, (e_base, e_pred, e_plain)
    st = pred.status[-1]
    assert st["delay_samples"] == 25 and st["delay_ms"] == 100.0 and st["jitter_ms"] == 0.0
    assert st["predicting"] is True and st["loss_down"] == 0.0 and st["loss_up"] == 0.0
    assert st["watchdog_ms"] == 1000.0 and st["monitor_only"] is None
    assert not [a for a in pred.alarms if a.kind == "link" and a.event == "raise"
                and a.reason is not None]
    assert base.status[-1]["predicting"] is False and base.status[-1]["delay_samples"] == 0


def test_without_delay_the_predictor_changes_nothing(cfg: VehicleConfig, synth: GainSet
                                                     ) -> None:
    """SIM_CORR_DELAY_N = 0: the corrections, hence the flight, are the same bit for bit with
    and without the predictor."""
    a = lockstep(cfg, synth, delay_n=0, predictor=True, duration_s=3.0)
    b = lockstep(cfg, synth, delay_n=0, predictor=False, duration_s=3.0)
    assert a.u_sent == b.u_sent
    np.testing.assert_array_equal(a.y, b.y)


def test_beyond_the_margin_the_service_goes_to_monitor_only(cfg: VehicleConfig,
                                                            synth: GainSet) -> None:
    """A delay of 80 samples (320 ms) is beyond the certified 300 ms (the sweep's limit): the
    link alarm is raised within 1 s of the first correction applied that late, its reason
    names the delay and the margin, and every later correction is zero."""
    run = lockstep(cfg, synth, delay_n=80, predictor=True, duration_s=3.0)
    first_late = 81 * cfg.rates.dt_s            # sample 81 reports the answer to sample 0
    raised = [a for a in run.alarms if a.reason == "delay_beyond_margin" and a.event == "raise"]
    assert len(raised) == 1
    alarm = raised[0]
    assert alarm.kind == "link" and alarm.t_s - first_late <= 1.0
    assert "320 ms" in alarm.detail and "300 ms" in alarm.detail
    assert alarm.statistic == 0.32 and alarm.threshold == 0.3
    after = [(u0, u1) for t_us, u0, u1 in run.u_sent if t_us * 1e-6 > alarm.t_s]
    assert after and all(u == (0.0, 0.0) for u in after)
    st = run.status[-1]
    assert st["monitor_only"] == alarm.detail and st["ftc_enabled"] is True
    assert st["delay_margin_ms"] == 300.0


def test_a_delay_near_the_watchdog_raises_the_link_alarm(cfg: VehicleConfig,
                                                         synth: GainSet) -> None:
    """100 ms of delay against a 110 ms SIM_WDOG_MS (read from the vehicle, never written):
    the link alarm names both."""
    run = lockstep(cfg, synth, delay_n=25, predictor=True, wdog_ms=110.0, duration_s=3.0)
    near = [a for a in run.alarms if a.reason == "delay_near_watchdog"]
    assert near and near[0].event == "raise" and near[0].kind == "link"
    assert "100 ms" in near[0].detail and "110 ms" in near[0].detail
    assert run.status[-1]["watchdog_ms"] == 110.0


def test_stale_corrections_raise_the_link_alarm(cfg: VehicleConfig, synth: GainSet) -> None:
    """A 100 ms delay against a 20 ms watchdog: the vehicle refuses every correction as stale,
    so no correction is ever in force and no delay can be measured; the stale count it
    reports raises the alarm."""
    run = lockstep(cfg, synth, delay_n=25, predictor=True, wdog_ms=20.0, duration_s=3.0)
    near = [a for a in run.alarms if a.reason == "delay_near_watchdog"]
    assert near and "stale" in near[0].detail and "20 ms" in near[0].detail
    st = run.status[-1]
    assert st["delay_ms"] is None and st["vehicle_stale"] > 0
    assert st["vehicle_rejected"] >= st["vehicle_stale"]


def test_an_explicit_gamma_turns_the_schedule_off(cfg: VehicleConfig, synth: GainSet) -> None:
    run = lockstep(cfg, synth, delay_n=5, predictor=True, duration_s=2.0, gamma=(1.0, 1.0))
    assert run.status[-1]["gamma_schedule"] is False and run.status[-1]["gamma"] == [1.0, 1.0]
    sched = lockstep(cfg, synth, delay_n=5, predictor=True, duration_s=2.0)
    assert sched.status[-1]["gamma_schedule"] is True
    assert sched.status[-1]["gamma"] == [10.0, 10.0]      # certified for 300 ms, the largest


def test_the_link_estimate_counts_loss_both_ways() -> None:
    est = LinkEstimate(0.004, window=100)
    assert est.as_dict()["delay_ms"] is None and est.delay_samples is None
    t = 0
    for k in range(1, 101):
        gap = 2 if k % 10 == 0 else 1              # one sample in ten missing
        t += 4000 * gap
        # Corrections in force 3 or 5 intervals old; every other one superseded.
        age = 12.0 if (k // 2) % 2 else 20.0
        est.on_sample(t, gap, age, rejected=k // 10, stale=0)
        est.on_sent(True)
    d = est.as_dict()
    assert d["loss_down"] == 10 / 110
    assert est.delay_samples in (3, 5) and est.delay_max_samples == 5
    assert d["jitter_ms"] == 4.0 and d["vehicle_rejected"] == 10
    assert 0.0 < d["loss_up"] < 1.0


def test_a_delay_alarm_is_a_link_alarm_the_operator_can_acknowledge(cfg: VehicleConfig,
                                                                    synth: GainSet) -> None:
    v = Vehicle(cfg, synth, VehicleSettings())
    proto = GcsProtocol(cfg, synth, GcsSettings(vehicles=(VEHICLE,)))
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    assert v.params.set("SIM_CORR_DELAY_N", 80.0) is None and v.params.set("SIM_WDOG_MS", 1000.0) is None
    v.guard.timeout_s = 1.0
    for _ in range(100):
        proto.receive_datagram(b"".join(vcodec.encode_payloads(v.sample_payloads())), VEHICLE,
                               v.t_s)
        for data, _to in proto.datagrams_to_send():
            for frame in vcodec.decode(data):
                v.handle(frame, v.t_s, VEHICLE)
        v.advance()
    ch = proto.channels[1]
    assert ch.monitor_only is not None and ch.status()["link_alarm"] is True
    assert ch.link_up and not ch.link_alarm             # the telemetry itself arrives
    out = proto.acknowledge("vehicle1", "link")
    assert out.accepted and out.acknowledged == ("link",)
