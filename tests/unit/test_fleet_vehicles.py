"""Several vehicles in one process (sim_vehicle.core.fleet): batched dynamics, nothing shared.

Each fleet vehicle is held against the same vehicle run alone (its sysid, its seed, the same
corrections offered at the same samples): the traces agree to 1e-12 of their scale, which is
rounding of the batched matrix product, not a different computation. A fault injected on one
vehicle changes that vehicle's trace and no other's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]
from tolerance import assert_close

from ftc_common.errors import ConfigError
from sim_vehicle.core.fleet import Fleet, fleet_settings
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

STEPS = 400
SEED = 7
FAULTY = 1  # the vehicle (index) a fault is injected on


def _arm_fault(v: Vehicle) -> None:
    """A bias on delta_c from now on, as MAV_CMD_INJECT_FAILURE after FLT1_* are set."""
    for name, value in (("FLT1_TYPE", 1.0), ("FLT1_OFFSET", 0.5)):
        assert v.params.set(name, value) is None
    result, text = v.inject_failure(
        mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG, 1.0, now_s=v.t_s
    )
    assert result == mav.MAV_RESULT_ACCEPTED, text


def _correct(v: Vehicle) -> None:
    """Offer a correction for the current sample, a function of its telemetry only."""
    v.guard.offer(v.t_s, v.t_us, -0.05 * v.y[:2])


def _trace(vs: list[Vehicle], step: Any, fault_at: int | None) -> np.ndarray:
    out = np.empty((STEPS, len(vs), 3))
    for k in range(STEPS):
        if fault_at is not None and k == 50:
            _arm_fault(vs[fault_at])
        for v in vs:
            _correct(v)
        step()
        for i, v in enumerate(vs):
            out[k, i] = v.y
    return out


def _alone(cfg: Any, gains: Any, sysid: int, seed: int, faulty: bool) -> np.ndarray:
    v = Vehicle(cfg, gains, VehicleSettings(sysid=sysid, lockstep=True, seed=seed))
    return _trace([v], v.advance, 0 if faulty else None)[:, 0]


def test_each_fleet_vehicle_equals_itself_alone_and_a_fault_stays_on_its_vehicle(
    cfg: Any, paper: Any
) -> None:
    settings = fleet_settings(VehicleSettings(sysid=3, lockstep=True), 3, SEED)
    fleet = Fleet(cfg, paper, settings)
    rows = list(range(len(fleet)))
    together = _trace(fleet.vehicles, lambda: fleet.step(rows), FAULTY)
    for i, v in enumerate(fleet.vehicles):
        assert (v.settings.sysid, v.k) == (3 + i, STEPS)
        alone = _alone(cfg, paper, 3 + i, SEED + i, i == FAULTY)
        assert_close(together[:, i], alone, rel=1e-12, err_msg=f"vehicle {i}")
    # The fault moved the faulty vehicle far from where it flies without it; the others fly
    # exactly where they fly with no fault anywhere.
    clean = _alone(cfg, paper, 3 + FAULTY, SEED + FAULTY, False)
    assert np.abs(together[:, FAULTY] - clean).max() > 1e-3
    assert not fleet.vehicles[0].armed and not fleet.vehicles[2].armed


def test_a_vehicle_left_out_of_a_step_keeps_its_state(cfg: Any, paper: Any) -> None:
    fleet = Fleet(cfg, paper, fleet_settings(VehicleSettings(lockstep=True), 2, SEED))
    fleet.step([0, 1])
    x1 = fleet.vehicles[1].dynamics.x.copy()
    fleet.step([0])
    assert (fleet.vehicles[0].k, fleet.vehicles[1].k) == (2, 1)
    np.testing.assert_array_equal(
        fleet.vehicles[1].dynamics.x, x1
    )  # not touched at all


@pytest.mark.parametrize(
    ("size", "sysid", "message"),
    [
        (0, 1, "--fleet: expected 1..255 vehicles, got 0"),
        (256, 1, "--fleet: expected 1..255 vehicles, got 256"),
        (10, 250, "--fleet 10 from --sysid 250: sysids 250..259 leave 1..255"),
    ],
)
def test_fleet_settings_refuse_bad_sizes_in_one_line(
    size: int, sysid: int, message: str
) -> None:
    with pytest.raises(ConfigError) as err:
        fleet_settings(VehicleSettings(sysid=sysid), size, 0)
    assert str(err.value) == message
