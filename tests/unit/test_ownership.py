"""Tests of the ownership rule of a standby group (gcs_service.core.ownership) and of the
vehicle's one-ground-station-at-a-time rule (sim_vehicle.core.vehicle): no I/O, time passed in.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.errors import ConfigError
from ftc_common.mavlink.codec import MavCodec
from gcs_service.core.ownership import (
    CANDIDATE,
    OWNER,
    Claim,
    DeclareCandidate,
    OwnershipSettings,
    Release,
    StandbyGroup,
)
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

D = 0.5   # discovery_s


def group(name: str) -> StandbyGroup:
    return StandbyGroup(OwnershipSettings(name, discovery_s=D))


def test_alone_an_instance_claims_after_discovery_only() -> None:
    g = group("gcs-a")
    assert g.meet("uav1", 0.0) == [DeclareCandidate("uav1")]
    assert g.meet("uav1", 0.1) == []                              # idempotent
    assert g.tick(D - 1e-6) == [] and not g.owns("uav1")
    assert g.next_deadline() == pytest.approx(D)
    assert g.tick(D) == [Claim("uav1")] and g.owns("uav1") and g.owned() == ["uav1"]
    assert g.tick(D + 1.0) == [] and g.next_deadline() is None


def test_the_lowest_live_candidate_claims_and_the_others_wait() -> None:
    a, b = group("gcs-a"), group("gcs-b")
    for g in (a, b):
        g.meet("uav1", 0.0)
    for g in (a, b):                                 # each sees both candidates
        for name in ("gcs-a", "gcs-b"):
            g.token("uav1", CANDIDATE, name, True, 0.01)
    assert a.tick(D) == [Claim("uav1")]
    assert b.tick(D) == []
    a_owner = b.token("uav1", OWNER, "gcs-a", True, D)
    assert a_owner == [] and not b.owns("uav1")
    # The owner dies: both its tokens vanish, the standby claims at once.
    assert b.token("uav1", CANDIDATE, "gcs-a", False, 3.0) == []     # owner token still there
    assert b.token("uav1", OWNER, "gcs-a", False, 3.0) == [Claim("uav1")]


def test_an_owner_is_not_preempted_by_a_lower_candidate() -> None:
    b = group("gcs-b")
    b.meet("uav1", 0.0)
    assert b.tick(D) == [Claim("uav1")]
    # gcs-a (lower) comes back: a candidate only, it does not take the vehicle.
    assert b.token("uav1", CANDIDATE, "gcs-a", True, 5.0) == [] and b.owns("uav1")
    a = group("gcs-a")
    a.token("uav1", CANDIDATE, "gcs-b", True, 5.0)
    a.token("uav1", OWNER, "gcs-b", True, 5.0)       # learnt during its discovery wait
    a.meet("uav1", 5.0)
    assert a.tick(5.0 + D) == [] and not a.owns("uav1")


def test_two_owners_the_higher_name_releases() -> None:
    a, b = group("gcs-a"), group("gcs-b")
    for g in (a, b):
        g.meet("uav1", 0.0)
        g.tick(D)                                     # a partition: each alone, each owns
    assert a.owns("uav1") and b.owns("uav1")
    # Healed: each sees the other's tokens.
    assert a.token("uav1", CANDIDATE, "gcs-b", True, 9.0) == []
    assert a.token("uav1", OWNER, "gcs-b", True, 9.0) == [] and a.owns("uav1")
    assert b.token("uav1", CANDIDATE, "gcs-a", True, 9.0) == [] and b.owns("uav1")
    [rel] = b.token("uav1", OWNER, "gcs-a", True, 9.0)
    assert isinstance(rel, Release) and "gcs-a" in rel.reason and not b.owns("uav1")
    # Its own owner token seen vanishing changes nothing; the other's death gives it back,
    # once both of the dead one's tokens are gone.
    assert b.token("uav1", OWNER, "gcs-b", False, 9.1) == []
    assert b.token("uav1", CANDIDATE, "gcs-a", False, 10.0) == [] and not b.owns("uav1")
    assert b.token("uav1", OWNER, "gcs-a", False, 10.0) == [Claim("uav1")]


def test_tokens_before_the_vehicle_is_met_are_kept_and_bad_input_refused() -> None:
    c = group("gcs-c")
    assert c.token("uav2", OWNER, "gcs-a", True, 0.0) == []
    c.meet("uav2", 0.0)
    assert c.tick(10.0) == [] and not c.owns("uav2")
    with pytest.raises(ValueError, match="kind"):
        c.token("uav2", "leader", "gcs-a", True, 0.0)
    for bad in ({"name": ""}, {"name": "x", "discovery_s": -1.0},
                {"name": "x", "discovery_s": float("nan")}):
        with pytest.raises(ConfigError):
            OwnershipSettings(**bad)


# -- the vehicle: one ground station at a time -----------------------------------------------

def _correction(codec: MavCodec, rx: MavCodec, t_us: int, value: float) -> Any:
    msg = mav.MAVLink_set_actuator_control_target_message(t_us, 0, 1, 1, [value] + [0.0] * 7)
    (frame,) = rx.decode(codec.encode(msg))
    return frame


def test_the_vehicle_takes_corrections_from_one_gcs_until_it_goes_silent(cfg: Any,
                                                                        paper: Any) -> None:
    v = Vehicle(cfg, paper, VehicleSettings())
    rx = MavCodec(system_id=1, component_id=1)
    a, b = MavCodec(system_id=255, component_id=190), MavCodec(system_id=254, component_id=190)
    wdog_s = v.params["SIM_WDOG_MS"] * 1e-3
    dt = v.dt_s
    n_hold = int(np.floor(wdog_s / dt + 1e-9))       # samples during which A stays fresh
    v.handle(_correction(a, rx, v.t_us, 0.1), v.t_s)
    assert v.gcs_in_control == (255, 190)
    t_last_a = v.t_s
    for _ in range(n_hold):
        v.advance()
        v.handle(_correction(b, rx, v.t_us, 0.2), v.t_s)   # B while A is fresh: dropped
        assert v.gcs_in_control == (255, 190)
    assert v.drops["not_in_control"] == n_hold and v.guard.target[0] == pytest.approx(0.1)
    v.advance()
    assert v.t_s - t_last_a > wdog_s
    v.handle(_correction(b, rx, v.t_us, 0.2), v.t_s)        # A silent: B takes over
    assert v.gcs_in_control == (254, 190) and v.control_switches == 1
    assert v.guard.target[0] == pytest.approx(0.2)
    # (the vehicle's fault-state broadcasts, DEBUG_FLOAT_ARRAY, go out beside it)
    [notice] = [n for n in v.take_notices() if n.get_type() == "STATUSTEXT"]
    assert notice.text.startswith("control: GCS 254/190")
    # And now A is the one refused while B is fresh.
    v.advance()
    v.handle(_correction(a, rx, v.t_us, 0.3), v.t_s)
    assert v.gcs_in_control == (254, 190) and v.drops["not_in_control"] == n_hold + 1
