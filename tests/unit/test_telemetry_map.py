"""Monitor-only telemetry from a real autopilot (docs/mavlink.md §12), with synthesized frames.

The frames are those ArduPilot sends: ATTITUDE, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW, each
in its own datagram, with the servo outputs as PWM, the autopilot's own 32-bit microsecond
clock in SERVO_OUTPUT_RAW, a gimbal component of the same system, and messages the map does
not read. Their values come from the simulated vehicle flying the paper's plant at 50 Hz, so
that the same flight through the simulated vehicle's own contract is the reference.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]
from support import inject_bias

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet, load_gains
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import (AlarmChanged, GcsProtocol, GcsSettings,
                                          SampleAnswered, StatusReport)
from gcs_service.service.telemetry_map import load_telemetry_map, telemetry_map_from_mapping
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

ROOT = Path(__file__).resolve().parents[2]
ARDUPILOT = ROOT / "config" / "autopilots" / "ardupilot.toml"
VEHICLE = ("127.0.0.1", 14555)
GIMBAL = mav.MAV_COMP_ID_GIMBAL
SHIPPED_PWM = (10.0, 1500.0)  # the shipped map: 10 us per input unit, centred on 1500 us


@pytest.fixture(scope="module")
def cfg() -> VehicleConfig:
    return load_vehicle_config(ROOT / "config" / "vtol_50hz.toml")


@pytest.fixture(scope="module")
def gains(cfg: VehicleConfig) -> GainSet:
    return load_gains(ROOT / "config" / "gains" / "discrete_50hz.toml", cfg.plant)


def clock() -> int:
    return 1_700_000_000_000_000


class ArduPilotLike:
    """The simulated vehicle's flight, sent as ArduPilot sends its telemetry."""

    def __init__(self, cfg: VehicleConfig, gains: GainSet,
                 pwm: tuple[float, float] = SHIPPED_PWM) -> None:
        self.pwm_per_unit, self.pwm_centre = pwm
        self.vehicle = Vehicle(cfg, gains, VehicleSettings(lockstep=True))
        self.own = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock)
        self.ap = MavCodec(system_id=1, component_id=VEHICLE_COMPID, now_us=clock)
        self.gimbal = MavCodec(system_id=1, component_id=GIMBAL, now_us=clock)
        self.exact: list[tuple[int, np.ndarray, np.ndarray]] = []

    def inject_bias(self, actuator: int, offset: float, t0_s: float) -> None:
        inject_bias(self.vehicle, actuator, offset, t0_s)

    def step(self, *, servo: bool = True) -> tuple[bytes, list[bytes]]:
        """The simulated vehicle's datagram of this sample, and the same sample as an
        ArduPilot's datagrams (servo outputs first, the clock message last); then advance."""
        v = self.vehicle
        own = b"".join(self.own.encode_payloads(v.sample_payloads()))
        att, pos, act = mav.MAVLink(None).parse_buffer(own)
        t_us = int(act.time_usec)
        y = np.array([pos.vx, pos.vz, att.pitch])
        u = np.array(act.controls[:2], dtype=float)
        self.exact.append((t_us, y, u))
        pwm = [int(round(self.pwm_centre + self.pwm_per_unit * x)) for x in u]
        servos = [1500] * 8
        servos[2], servos[1] = pwm          # servo3 = delta_c, servo2 = delta_l (the map)
        ms = t_us // 1000
        ap, enc = self.ap, self.ap.mav
        out = []
        if servo:
            # ArduPilot's own microsecond clock (32 bits, wrapping): not the sample's time.
            out.append(ap.encode(enc.servo_output_raw_encode((t_us + 2**32 - 5000) % 2**32, 0,
                                                             *servos)))
        out += [ap.encode(enc.local_position_ned_encode(ms, 0.0, 0.0, -50.0, pos.vx, 0.0,
                                                        pos.vz)),
                ap.encode(enc.vfr_hud_encode(18.0, 18.0, 0, 55, 50.0, 0.0)),
                self.gimbal.encode(self.gimbal.mav.attitude_encode(ms, 0.0, 1.0, 0.0, 0, 0, 0)),
                ap.encode(enc.attitude_encode(ms, 0.0, att.pitch, 0.0, 0.0, att.pitchspeed,
                                              0.0))]
        v.advance()
        return own, out


def protocols(cfg: VehicleConfig, gains: GainSet,
              pwm: tuple[float, float] = SHIPPED_PWM) -> tuple[GcsProtocol, GcsProtocol]:
    """The service on the real autopilot's map (the shipped one, with the servos' scale and
    centre ``pwm``), and the same service, monitor only, on the simulated vehicle's own
    contract (the reference)."""
    mapping = load_telemetry_map(ARDUPILOT, cfg.plant.p, cfg.plant.m)
    per_unit, centre = pwm
    mapping = dataclasses.replace(mapping, u=tuple(
        dataclasses.replace(v, scale=1.0 / per_unit, offset=centre) for v in mapping.u))

    def codec() -> MavCodec:
        return MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, now_us=clock)

    mapped = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), telemetry=mapping),
                         codec=codec())
    reference = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), enabled=False),
                            codec=codec())
    return mapped, reference


def sent_messages(proto: GcsProtocol) -> list[mav.MAVLink_message]:
    reader = mav.MAVLink(None)
    return [m for data, _ in proto.datagrams_to_send() for m in reader.parse_buffer(data) or []]


@pytest.mark.parametrize("pwm", [SHIPPED_PWM, (100.0, 3000.0)], ids=["10us", "100us"])
def test_a_bias_is_detected_from_ardupilot_s_messages_as_from_the_vehicle_s_own(
        cfg: VehicleConfig, gains: GainSet, pwm: tuple[float, float]) -> None:
    """A 0.5 bias on delta_l from 3 s, 6 s at 50 Hz: every ATTITUDE makes one sample with the
    vehicle's y exactly and its input to the PWM's resolution; the fault alarm is raised
    after the onset, within 2 samples of the reference's; and the service sends no
    correction and reads no simulator parameter.

    The PWM's resolution is what the map costs: at 10 us per input unit (0.1 units) the
    statistic before the onset moves by up to about 20 % of the threshold, and by a tenth of
    that at 100 us per unit; the bound checked scales with the resolution."""
    ap = ArduPilotLike(cfg, gains, pwm)
    ap.inject_bias(1, 0.5, 3.0)
    mapped, reference = protocols(cfg, gains, pwm)
    dt = cfg.rates.dt_s
    events: dict[str, list] = {"mapped": [], "reference": []}
    sent = []
    next_tick = 1.0
    for k in range(round(6.0 / dt)):
        now = k * dt
        own, datagrams = ap.step()
        reference.receive_datagram(own, VEHICLE, now + 0.002)
        for j, data in enumerate(datagrams):
            mapped.receive_datagram(data, VEHICLE, now + 0.0005 * j)
        if now >= next_tick:
            for p in (mapped, reference):
                p.handle_timer(now)
            next_tick += 1.0
        sent += sent_messages(mapped)
        reference.datagrams_to_send()
        events["mapped"] += mapped.events()
        events["reference"] += reference.events()
    answered = {name: [e for e in evs if type(e) is SampleAnswered]
                for name, evs in events.items()}
    assert len(answered["mapped"]) == len(answered["reference"]) == len(ap.exact)
    for e, (t_us, y, u) in zip(answered["mapped"], ap.exact):
        assert e.output.t_s == t_us * 1e-6
        np.testing.assert_array_equal(e.sample.y, y)            # float32 both ways
        assert np.max(np.abs(e.sample.u_mean - u)) <= 0.5 / pwm[0] * (1 + 1e-6)
        np.testing.assert_array_equal(e.sample.u_add_applied, [0.0, 0.0])
    # Before the onset: within 25 % of the threshold of the reference's at 10 us per unit, ten
    # times closer at 100; well below the threshold.
    status = [e for e in events["mapped"] if type(e) is StatusReport][-1].document
    threshold = status["threshold"]
    stats = {name: np.array([e.output.statistic for e in a]) for name, a in answered.items()}
    before = np.array([t_us for t_us, _, _ in ap.exact]) < 3_000_000
    np.testing.assert_allclose(stats["mapped"][before], stats["reference"][before], rtol=0,
                               atol=0.25 * threshold * SHIPPED_PWM[0] / pwm[0])
    assert np.max(stats["mapped"][before]) < 0.5 * threshold
    raises = {name: [e.alarm.t_s for e in evs if type(e) is AlarmChanged
                     and e.alarm.kind == "fault" and e.alarm.event == "raise"]
              for name, evs in events.items()}
    assert len(raises["reference"]) == 1 and raises["reference"][0] >= 3.0, raises
    assert len(raises["mapped"]) == 1 and raises["mapped"][0] >= 3.0, raises
    assert abs(raises["mapped"][0] - raises["reference"][0]) <= 2 * dt + 1e-9
    names = {m.get_type() for m in sent}
    assert names == {"HEARTBEAT"}, names    # 50 Hz streams: nothing more to ask for
    assert status["ftc_enabled"] is False and status["incomplete_samples"] == 0


def test_slow_or_missing_streams_are_asked_for_at_the_gain_set_s_rate(
        cfg: VehicleConfig, gains: GainSet) -> None:
    """ArduPilot's default streams are a few Hz: each mapped message that came at under 80 %
    of 50 Hz in the last second is asked for with MAV_CMD_SET_MESSAGE_INTERVAL (20 000 µs),
    addressed to the autopilot; while SERVO_OUTPUT_RAW is missing no sample is made."""
    ap = ArduPilotLike(cfg, gains)
    mapped, _ = protocols(cfg, gains)
    mapped.handle_timer(0.0)
    assert {m.get_type() for m in sent_messages(mapped)} == {"HEARTBEAT"}
    for k in range(10):                         # 10 Hz, no servo outputs at all
        for data in ap.step(servo=False)[1]:
            mapped.receive_datagram(data, VEHICLE, 0.1 * k)
        for _ in range(4):
            ap.step()
    mapped.handle_timer(1.0)
    asks = [m for m in sent_messages(mapped) if m.get_type() == "COMMAND_LONG"]
    assert sorted((int(m.param1), m.param2) for m in asks) == [(30, 20000.0), (32, 20000.0),
                                                               (36, 20000.0)]
    assert all(m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and m.target_system == 1
               and m.target_component == VEHICLE_COMPID for m in asks)
    assert mapped.channels == {}
    assert mapped.assembler.counters.incomplete_dropped == 10   # each ATTITUDE, no servo


def test_a_stale_servo_output_makes_no_sample(cfg: VehicleConfig, gains: GainSet) -> None:
    """Values older than max_age_ms (30 ms) by the receive clock are not combined with a new
    ATTITUDE: once SERVO_OUTPUT_RAW stops, samples stop, and are counted as incomplete."""
    ap = ArduPilotLike(cfg, gains)
    mapped, _ = protocols(cfg, gains)
    dt = cfg.rates.dt_s
    for k in range(20):
        for data in ap.step(servo=k < 10)[1]:
            mapped.receive_datagram(data, VEHICLE, k * dt)
    answered = [e for e in mapped.events() if type(e) is SampleAnswered]
    # The first sample without servo output still finds the last one 20 ms old (< 30 ms).
    assert len(answered) == 11
    assert mapped.assembler.counters.incomplete_dropped == 9


def test_corrections_cannot_be_turned_on_for_a_real_autopilot(
        cfg: VehicleConfig, gains: GainSet) -> None:
    mapped, _ = protocols(cfg, gains)
    out = mapped.set_ftc_enabled("vehicle1", True)
    assert not out.accepted and "takes no corrections" in out.reason
    assert mapped.set_ftc_enabled("vehicle1", False).accepted


def test_the_shipped_map_reads_ardupilot_s_standard_messages() -> None:
    m = load_telemetry_map(ARDUPILOT, 3, 2)
    assert m.clock == "ATTITUDE" and m.clock_field == "time_boot_ms"
    assert m.messages == ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW")
    assert [(v.message, v.field) for v in m.y] == [("LOCAL_POSITION_NED", "vx"),
                                                   ("LOCAL_POSITION_NED", "vz"),
                                                   ("ATTITUDE", "pitch")]
    assert [(v.field, v.offset, v.scale) for v in m.u] == [("servo3_raw", 1500.0, 0.1),
                                                           ("servo2_raw", 1500.0, 0.1)]


def _table(**over: object) -> dict:
    t: dict = {"clock": "ATTITUDE", "max_age_ms": 30,
               "y": [{"message": "ATTITUDE", "field": "pitch"}] * 3,
               "u": [{"message": "ACTUATOR_OUTPUT_STATUS", "field": "actuator[0]"},
                     {"message": "ACTUATOR_OUTPUT_STATUS", "field": "actuator[1]"}]}
    t.update(over)
    return {"telemetry": t}


@pytest.mark.parametrize(("over", "words"), [
    ({"clock": "ATTITUDES"}, "key 'telemetry.clock': expected a message name"),
    ({"clock": "VFR_HUD"}, "time_boot_ms or time_usec (VFR_HUD has neither)"),
    ({"y": [{"message": "ATTITUDE", "field": "pich"}] * 3}, "key 'telemetry.y[0].field'"),
    ({"u": [{"message": "ACTUATOR_OUTPUT_STATUS", "field": "actuator"}] * 2},
     "actuator[0..31] (actuator is an array)"),
    ({"u": [{"message": "ACTUATOR_OUTPUT_STATUS", "field": "actuator[32]"}] * 2},
     "actuator[0..31]"),
    ({"y": [{"message": "ATTITUDE", "field": "pitch"}] * 2}, "3 entries, one per output"),
    ({"y": [{"message": "ATTITUDE", "field": "pitch", "scale": 0}] * 3}, "non-zero"),
    ({"max_age_ms": 0}, "key 'telemetry.max_age_ms': expected a number > 0.0"),
])
def test_a_bad_map_is_one_line_naming_the_key(over: dict, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        telemetry_map_from_mapping(_table(**over), "map.toml", 3, 2)
    text = str(err.value)
    assert "\n" not in text and text.startswith("map.toml: ") and words in text, text


def test_an_array_field_is_read_by_index() -> None:
    """PX4's ACTUATOR_OUTPUT_STATUS carries its outputs as an array."""
    m = telemetry_map_from_mapping(_table(), "map.toml", 3, 2)
    assert [(v.field, v.index) for v in m.u] == [("actuator", 0), ("actuator", 1)]
    msg = mav.MAVLink_actuator_output_status_message(0, 3, [0.25, -0.5] + [0.0] * 30)
    assert [v.read(msg) for v in m.u] == [0.25, -0.5]
