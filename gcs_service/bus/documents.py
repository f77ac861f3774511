"""The ``ftc.*`` documents of one sample and of a vehicle's fault state, as plain dicts.

The Zenoh bus publishes these (``<prefix>/<vehicle>/{output,error,u_applied,fault}``), and the
recording and the Foxglove view (:mod:`gcs_service.viz`) write the same documents, with the
same schemas (``gcs_service/bus/schemas``), so that a reader of one reads the others.

Invariants
----------
* Pure: dicts from numbers; no Zenoh, no clock. Non-finite numbers become ``None`` (JSON has
  no NaN), as in every other ``ftc.*`` document.
* Every numeric field has its unit in ``units`` (:func:`gcs_service.bus.contract.missing_units`).
* Output channels are ``OUTPUT_NAMES`` = [Vh, Vv, theta] in m/s, m/s, rad; input channels
  [delta_c, delta_l], normalised (unit "1").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from ftc_common.mavlink.fault_state import SLOTS, FaultState

OUTPUT_CHANNELS = ("Vh", "Vv", "theta")
OUTPUT_UNITS = ("m/s", "m/s", "rad")
INPUT_CHANNELS = ("delta_c", "delta_l")
INPUT_UNITS = ("1", "1")
ALARM_UNITS = {
    "fault": {"t_s": "s", "statistic": "1", "threshold": "1"},
    "link": {"t_s": "s", "statistic": "s", "threshold": "s"},
}


def finite(x: Any) -> float | None:
    """``x`` as a float, or None when it is not a finite number."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def values(xs: Iterable[Any]) -> list[float | None]:
    return [finite(x) for x in xs]


def output_doc(
    vehicle: str, t_s: float, y: Sequence[float], r: Sequence[float]
) -> dict[str, Any]:
    """``ftc.output/1``: the measured outputs y and the reference r of one sample."""
    return {
        "schema": "ftc.output/1",
        "vehicle": vehicle,
        "t_s": float(t_s),
        "channels": list(OUTPUT_CHANNELS),
        "y": values(y),
        "r": values(r),
        "units": {"t_s": "s", "y": list(OUTPUT_UNITS), "r": list(OUTPUT_UNITS)},
    }


def error_doc(
    vehicle: str, t_s: float, y: Sequence[float], r: Sequence[float]
) -> dict[str, Any]:
    """``ftc.error/1``: the tracking error e = r - y of one sample."""
    return {
        "schema": "ftc.error/1",
        "vehicle": vehicle,
        "t_s": float(t_s),
        "channels": list(OUTPUT_CHANNELS),
        "values": values(float(a) - float(b) for a, b in zip(r, y)),
        "units": {"t_s": "s", "values": list(OUTPUT_UNITS)},
    }


def u_applied_doc(
    vehicle: str, t_s: float, u_mean: Sequence[float], u_add_applied: Sequence[float]
) -> dict[str, Any]:
    """``ftc.u_applied/1``: the input the vehicle applied over the interval ending at ``t_s``
    (its mean, nominal autopilot plus u_add) and the u_add it applied over that interval."""
    return {
        "schema": "ftc.u_applied/1",
        "vehicle": vehicle,
        "t_s": float(t_s),
        "channels": list(INPUT_CHANNELS),
        "values": values(u_mean),
        "u_add": values(u_add_applied),
        "units": {"t_s": "s", "values": list(INPUT_UNITS), "u_add": list(INPUT_UNITS)},
    }


def u_add_doc(vehicle: str, t_s: float, u_add: Sequence[float]) -> dict[str, Any]:
    """``ftc.u_add/1``: the correction the service computed for one sample."""
    return {
        "schema": "ftc.u_add/1",
        "vehicle": vehicle,
        "t_s": float(t_s),
        "channels": list(INPUT_CHANNELS),
        "values": values(u_add),
        "units": {"t_s": "s", "values": list(INPUT_UNITS)},
    }


def residual_doc(
    vehicle: str,
    t_s: float,
    e_y: Sequence[float],
    statistic: float,
    threshold: float | None = None,
) -> dict[str, Any]:
    """``ftc.residual/1``: the output residual e_y and the detector statistic (with its
    threshold when given: the recording and the live view carry it on every sample)."""
    doc: dict[str, Any] = {
        "schema": "ftc.residual/1",
        "vehicle": vehicle,
        "t_s": float(t_s),
        "channels": list(OUTPUT_CHANNELS),
        "values": values(e_y),
        "statistic": finite(statistic),
        "units": {"t_s": "s", "values": list(OUTPUT_UNITS), "statistic": "1"},
    }
    if threshold is not None:
        doc["threshold"] = finite(threshold)
        doc["units"]["threshold"] = "1"
    return doc


def fault_doc(vehicle: str, state: FaultState) -> dict[str, Any]:
    """``ftc.fault/1``: the faults the vehicle reports armed and in force (DEBUG_FLOAT_ARRAY
    ``FTC_FAULTS``, docs/mavlink.md §3), at the vehicle's sample time."""
    return {
        "schema": "ftc.fault/1",
        "vehicle": vehicle,
        "t_s": state.t_us * 1e-6,
        "slots": list(SLOTS),
        "value": values(state.value),
        "active": list(state.active),
        "kind": list(state.kind_names),
        "t0_s": [None if t < 0 else t for t in state.t0_s],
        "t1_s": [None if t < 0 else t for t in state.t1_s],
        "units": {"t_s": "s", "value": ["1", "1", "1"], "t0_s": "s", "t1_s": "s"},
    }


def alarm_doc(vehicle: str, event: Mapping[str, Any], seq: int) -> dict[str, Any]:
    """``ftc.alarm/1`` as the bus writes it (for a recording made without a bus)."""
    doc: dict[str, Any] = {
        "schema": "ftc.alarm/1",
        "vehicle": vehicle,
        "event": event["event"],
        "kind": event["kind"],
        "t_s": float(event["t_s"]),
        "statistic": finite(event.get("statistic")),
        "threshold": finite(event.get("threshold")),
        "channels": list(event.get("channels", ())),
        "seq": seq,
        "units": dict(ALARM_UNITS[str(event["kind"])]),
    }
    doc.update({k: v for k, v in event.items() if k not in doc})
    return doc


def status_doc(vehicle: str, status: Mapping[str, Any]) -> dict[str, Any]:
    """``ftc.status/1`` without the bus's ``zenoh`` block (a recording made without a bus)."""
    doc: dict[str, Any] = {
        "schema": "ftc.status/1",
        "vehicle": vehicle,
        "t_s": float(status["t_s"]),
    }
    doc.update({k: v for k, v in status.items() if k not in doc and k != "units"})
    doc["units"] = {"t_s": "s", **dict(status.get("units", {}))}
    return doc
