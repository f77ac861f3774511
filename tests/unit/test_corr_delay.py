"""The vehicle's simulated correction delay (SIM_CORR_DELAY_N) and what its telemetry reports
about the corrections: the age of the one in force (controls[4]) and the refusals
(controls[5], stale ones in controls[6]). Lockstep in memory: each sample is answered at once,
as the lockstep process waits for it."""

from __future__ import annotations

from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.gains import GainSet
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

GCS = MavCodec(system_id=255, component_id=190)
RX = MavCodec(system_id=1, component_id=1)


def correction(t_us: int, u: tuple[float, float]) -> Any:
    msg = mav.MAVLink_set_actuator_control_target_message(t_us, 0, 1, 1, [*u, 0, 0, 0, 0, 0, 0])
    (frame,) = RX.decode(GCS.encode(msg))
    return frame


def run(cfg: VehicleConfig, gains: GainSet, n: int, steps: int, wdog_ms: float = 1000.0
        ) -> tuple[Vehicle, list[Any]]:
    """Answer every sample k with u_add = (k / 1000, 0); the ACTUATOR_CONTROL_TARGET of each."""
    v = Vehicle(cfg, gains, VehicleSettings())
    assert v.params.set("SIM_CORR_DELAY_N", float(n)) is None
    assert v.params.set("SIM_WDOG_MS", wdog_ms) is None
    v.guard.timeout_s = wdog_ms * 1e-3
    acts = []
    for k in range(steps):
        acts.append(v.sample()[2])
        v.handle(correction(v.t_us, (k / 1000.0, 0.0)), v.t_s)
        v.advance()
    acts.append(v.sample()[2])
    return v, acts


def test_no_delay_applies_each_correction_over_the_next_interval(cfg: VehicleConfig,
                                                                 synth: GainSet) -> None:
    v, acts = run(cfg, synth, 0, 10)
    assert v.params["SIM_CORR_DELAY_N"] == 0.0
    # Sample k + 1 reports the u_add applied over (t_k, t_k+1]: the answer to sample k, age 0.
    for k in range(1, 10):
        assert acts[k + 1].controls[2] == np.float32(k / 1000.0)
        assert acts[k + 1].controls[4] == 0.0
    assert acts[0].controls[4] == -1.0             # nothing in force before the first answer


def test_a_delay_of_n_samples_holds_each_correction_n_intervals(cfg: VehicleConfig,
                                                                synth: GainSet) -> None:
    n, steps = 7, 40
    v, acts = run(cfg, synth, n, steps)
    dt_ms = 1e3 / cfg.rates.telemetry_rate_hz
    for k in range(n + 1):
        assert acts[k].controls[4] == -1.0 and acts[k].controls[2] == 0.0
    for k in range(n + 1, steps + 1):
        # Applied over (t_{k-1}, t_k]: the answer to sample k - 1 - n, n intervals old.
        assert acts[k].controls[2] == np.float32((k - 1 - n) / 1000.0), k
        assert acts[k].controls[4] == np.float32(n * dt_ms)
    assert acts[-1].controls[5] == 0.0 and v.guard.accepted == steps - n


def test_the_guard_judges_a_held_correction_when_it_is_released(cfg: VehicleConfig,
                                                                 synth: GainSet) -> None:
    """Held 10 intervals (40 ms) behind a 20 ms watchdog: every correction is stale when the
    guard sees it; the telemetry counts them, and no correction is ever in force."""
    n, steps = 10, 30
    v, acts = run(cfg, synth, n, steps, wdog_ms=20.0)
    assert v.guard.accepted == 0 and v.guard.drops["stale"] == steps - n
    assert all(a.controls[2] == 0.0 and a.controls[4] == -1.0 for a in acts)
    assert acts[-1].controls[5] == acts[-1].controls[6] == steps - n
    assert v.corrections_refused == (steps - n, steps - n)


def test_refusals_of_every_reason_are_counted_in_telemetry(cfg: VehicleConfig,
                                                           synth: GainSet) -> None:
    v = Vehicle(cfg, synth, VehicleSettings())
    v.advance()
    v.handle(correction(v.t_us + 4000, (0.1, 0.0)), v.t_s)          # from the future
    v.handle(correction(v.t_us, (float("nan"), 0.0)), v.t_s)        # non-finite
    v.handle(correction(v.t_us, (0.1, 0.0)), v.t_s)                 # accepted
    v.handle(correction(v.t_us, (0.2, 0.0)), v.t_s)                 # out of order (a repeat)
    act = v.sample()[2]
    assert act.controls[5] == 3.0 and act.controls[6] == 0.0
    assert v.drop_counts()["future"] == 1


def test_the_delay_parameter_is_an_integer_within_range(cfg: VehicleConfig,
                                                        synth: GainSet) -> None:
    v = Vehicle(cfg, synth, VehicleSettings())
    assert v.params.set("SIM_CORR_DELAY_N", 2.5) == "not an integer"
    assert v.params.set("SIM_CORR_DELAY_N", -1.0) is not None
    assert v.params.set("SIM_CORR_DELAY_N", 2500.0) is None
    assert v.params.set("SIM_CORR_DELAY_N", 2501.0) is not None


def test_a_flood_of_held_corrections_is_bounded(cfg: VehicleConfig, synth: GainSet) -> None:
    v = Vehicle(cfg, synth, VehicleSettings())
    assert v.params.set("SIM_CORR_DELAY_N", 2.0) is None
    for _ in range(250):
        v.advance()
    for j in range(200):
        v.handle(correction(v.t_us - 4000 * j, (0.1, 0.0)), v.t_s)
    assert len(v.held) == 2 + 1 + 64 and v.drops["delay_overflow"] == 200 - 67


def test_no_delay_keeps_the_lockstep_trajectory(cfg: VehicleConfig, synth: GainSet) -> None:
    """SIM_CORR_DELAY_N = 0 is the vehicle without the parameter: the same states, bit for bit,
    as a vehicle whose guard is offered each correction directly."""
    a, _ = run(cfg, synth, 0, 50)
    b = Vehicle(cfg, synth, VehicleSettings())
    b.guard.timeout_s = 1.0
    for k in range(50):
        b.guard.offer(b.t_s, b.t_us, np.array([np.float32(k / 1000.0), 0.0]))  # as on the wire
        b.advance()
    assert np.array_equal(a.dynamics.x, b.dynamics.x)
    assert np.array_equal(a.guard.applied, b.guard.applied)
    assert (a.guard.accepted, a.guard.last_sample_us) == (b.guard.accepted, b.guard.last_sample_us)
