"""The fault-parameter contract both sides speak (docs/mavlink.md, fault injection).

Each actuator has one fault profile, ``FLT1_*`` for delta_c and ``FLT2_*`` for delta_l, and the
plant has one parameter-fault profile, ``FLT3_*``. ``FLTi_TYPE`` says which profile an actuator
slot holds; a profile is written with PARAM_SET and armed with MAV_CMD_INJECT_FAILURE. The
vehicle (``sim_vehicle.core.params``) reads these names and codes, and the ground station's
injection (``gcs_service.runs.injection``) writes them: both take them from here.

Invariant: constants and pure functions, no I/O.
"""

from __future__ import annotations

TYPE_CODES: dict[str, int] = {"bias": 1, "sinusoid": 2, "ramp": 3, "intermittent": 4}
"""FaultSpec kind -> FLTi_TYPE code (0 = no fault)."""

KIND_OF_TYPE: dict[int, str] = {code: kind for kind, code in TYPE_CODES.items()}
"""FLTi_TYPE code -> the FaultSpec kind the vehicle arms."""

PROFILE_TYPE: dict[str, int] = {**TYPE_CODES, "step": TYPE_CODES["bias"]}
"""The code a scenario's fault kind is written with: a step is a bias from its onset."""

PARAMETER_SLOT = 3
"""The profile slot of the parameter fault (FLT3_*)."""


def slot_of(kind: str, actuator: int) -> int:
    """The profile slot (1, 2 or 3) of a fault: its actuator's, or the parameter fault's."""
    return PARAMETER_SLOT if kind == "parameter" else actuator + 1


def prefix(slot: int) -> str:
    """``FLT<slot>_``, the start of the slot's parameter names."""
    return f"FLT{slot}_"
