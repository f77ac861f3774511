"""How a scenario's faults are put on a vehicle over MAVLink (docs/mavlink.md).

Each actuator has one fault profile (parameters FLT1_* for delta_c, FLT2_* for delta_l) and
the plant has one parameter-fault profile (FLT3_*). A profile is written with PARAM_SET and
armed with MAV_CMD_INJECT_FAILURE; its START/STOP parameters put the onset and the end on
exact sample times of the vehicle's clock, so a lockstep run is deterministic.

Invariant: pure mapping, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.config import FaultSpec
from ftc_common.errors import ConfigError
from ftc_common.mavlink.fault_params import PARAMETER_SLOT, PROFILE_TYPE, prefix, slot_of



@dataclass(frozen=True, slots=True)
class Injection:
    params: tuple[tuple[str, float], ...]
    command: tuple[float, float, float]
    """MAV_CMD_INJECT_FAILURE (unit, type, instance)."""


def injection_for(spec: FaultSpec) -> Injection:
    stop = -1.0 if math.isinf(spec.t1_s) else spec.t1_s
    if spec.kind == "parameter":
        p = prefix(PARAMETER_SLOT)
        return Injection(
            params=((p + "GAIN", spec.offset), (p + "START", spec.t0_s), (p + "STOP", stop)),
            command=(mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_WRONG, 1))
    slot = slot_of(spec.kind, spec.actuator)
    ftype = (mavlink2.FAILURE_TYPE_INTERMITTENT if spec.kind == "intermittent"
             else mavlink2.FAILURE_TYPE_WRONG)
    p = prefix(slot)
    return Injection(
        params=((p + "TYPE", PROFILE_TYPE[spec.kind]), (p + "OFFSET", spec.offset),
                (p + "AMP", spec.amplitude), (p + "OMEGA", spec.omega_rad_s),
                (p + "RAMP_S", spec.ramp_s), (p + "PERIOD_S", spec.period_s),
                (p + "DUTY", spec.duty), (p + "START", spec.t0_s), (p + "STOP", stop)),
        command=(mavlink2.FAILURE_UNIT_SYSTEM_SERVO, ftype, slot))


def injections_for(faults: Sequence[FaultSpec]) -> list[Injection]:
    """One injection per fault; at most one fault per profile slot."""
    used: dict[int, str] = {}
    out = []
    for f in faults:
        slot = slot_of(f.kind, f.actuator)
        if slot in used:
            raise ConfigError(f"fault '{f.name}': profile FLT{slot} is already used by "
                              f"'{used[slot]}' (one fault per actuator and one parameter fault)")
        used[slot] = f.name
        out.append(injection_for(f))
    return out
