"""The vehicle's fault state on the wire: one DEBUG_FLOAT_ARRAY (id 350) named ``FTC_FAULTS``.

The vehicle broadcasts it to every peer whenever an armed fault profile changes or a fault
window opens or closes, and once per second besides (``docs/mavlink.md`` §3, "Fault state"),
so that any ground station, not only the one that injected the fault, sees what is in force.
The vehicle builds the message here and the ground station reads it back here: the layout is
written once.

Layout of ``data`` (float32; the remaining entries are 0), slot 1 = delta_c, 2 = delta_l,
3 = the parameter fault:

=========  ==============================================================================
index      meaning
=========  ==============================================================================
0, 1       f of delta_c and delta_l in force at ``time_usec`` (input units)
2          f3 in force at ``time_usec`` (dA = A f3, dimensionless)
3, 4, 5    1 if slot 1, 2, 3 has a fault whose window contains ``time_usec``, else 0
6, 7, 8    the fault kind armed in slot 1, 2, 3: the FLTi_TYPE code (1 bias/step,
           2 sinusoid, 3 ramp, 4 intermittent), 5 for the parameter fault, 0 none
9, 10, 11  onset t0 of each slot's armed fault (s, simulated time), -1 if none
12, 13, 14 end t1 of each slot's armed fault (s), -1 if none or until cleared
=========  ==============================================================================

Invariant: constants and pure functions; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.mavlink.fault_params import TYPE_CODES

NAME = "FTC_FAULTS"
"""DEBUG_FLOAT_ARRAY.name of the fault state (10 characters, the field's size)."""
ARRAY_ID = 1
"""DEBUG_FLOAT_ARRAY.array_id: the layout's version."""
MSG_ID = mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY
PARAMETER_CODE = 5
"""The kind code of slot 3 when a parameter fault is armed."""
SLOTS = ("delta_c", "delta_l", "f3")
_LEN = 58  # DEBUG_FLOAT_ARRAY.data is float[58]
_KIND = {**TYPE_CODES, "step": TYPE_CODES["bias"], "parameter": PARAMETER_CODE}
_KIND_NAME = {code: kind for kind, code in TYPE_CODES.items()} | {
    PARAMETER_CODE: "parameter",
    0: "none",
}


@dataclass(frozen=True, slots=True)
class FaultState:
    """The faults in force on one vehicle at ``t_us`` (its sample time), per slot."""

    t_us: int
    value: tuple[float, float, float]
    """f of delta_c, f of delta_l (input units), f3 (1)."""
    active: tuple[bool, bool, bool]
    kind: tuple[int, int, int]
    """Kind codes (0 none, FLTi_TYPE codes, 5 parameter)."""
    t0_s: tuple[float, float, float]
    """Onsets, -1 if none."""
    t1_s: tuple[float, float, float]
    """Ends, -1 if none or until cleared."""

    @property
    def kind_names(self) -> tuple[str, ...]:
        return tuple(_KIND_NAME.get(k, "unknown") for k in self.kind)

    def change_key(self) -> tuple[Any, ...]:
        """What a change is judged on: what is armed, and which windows are open (the values
        of a sinusoid move all the time; they are sent once a second)."""
        return (self.active, self.kind, self.t0_s, self.t1_s)


def kind_code(kind: str) -> int:
    """The code of a FaultSpec kind (ValueError for an unknown one)."""
    try:
        return _KIND[kind]
    except KeyError:
        raise ValueError(f"unknown fault kind {kind!r}") from None


def _time(t: float) -> float:
    return -1.0 if not math.isfinite(t) else float(t)


def fault_state_message(state: FaultState) -> Any:
    """The DEBUG_FLOAT_ARRAY carrying ``state``."""
    data = [
        *state.value,
        *(1.0 if a else 0.0 for a in state.active),
        *(float(k) for k in state.kind),
        *(_time(t) for t in state.t0_s),
        *(_time(t) for t in state.t1_s),
    ]
    data += [0.0] * (_LEN - len(data))
    return mav.MAVLink_debug_float_array_message(
        state.t_us, NAME.encode("ascii"), ARRAY_ID, data
    )


def read_fault_state(msg: Any) -> FaultState | None:
    """The fault state a DEBUG_FLOAT_ARRAY carries, or None if it is another array (another
    name or layout) or holds a non-finite value."""
    name = msg.name
    if isinstance(name, bytes):
        name = name.rstrip(b"\0").decode("ascii", "replace")
    if name != NAME or int(msg.array_id) != ARRAY_ID:
        return None
    d = [float(v) for v in msg.data[:15]]
    if not all(math.isfinite(v) for v in d):
        return None
    return FaultState(
        int(msg.time_usec),
        (d[0], d[1], d[2]),
        (d[3] != 0.0, d[4] != 0.0, d[5] != 0.0),
        (int(d[6]), int(d[7]), int(d[8])),
        (d[9], d[10], d[11]),
        (d[12], d[13], d[14]),
    )
