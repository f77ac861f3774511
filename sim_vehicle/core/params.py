"""The vehicle's MAVLink parameter table, its validation, and fault profiles built from it.

Pure: no I/O, no clock, no pymavlink. The vehicle state machine owns one :class:`ParamTable`.

Invariants
----------
* The table is fixed at start-up: names, order (hence ``param_index``) and count never change.
* Every value in force is finite and inside its documented range (plus its sentinel, if any);
  a rejected write leaves the table unchanged and returns the reason as one line.
* Every parameter travels as ``MAV_PARAM_TYPE_REAL32``. Integer parameters hold exact small
  integers (|v| <= 2**24), so their float32 wire value is exact too.
* Range checks compare against float32-rounded bounds: a GCS that sends exactly the bound it
  read (already rounded to float32 on the wire) is never refused for a rounding error.
* Fault profiles are snapshots: :func:`actuator_fault` reads the FLTi_* values once, when a
  fault is armed; later writes take effect at the next injection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from ftc_common.config import FaultSpec
from ftc_common.errors import ConfigError
from ftc_common.mavlink.fault_params import KIND_OF_TYPE, PARAMETER_SLOT, prefix

__all__ = ["ArmingDenied", "FAULT_TYPES", "ParamDef", "ParamTable", "actuator_fault",
           "default_params", "parameter_fault"]

FLOAT32_EXACT_INT = 1 << 24
"""Largest integer range float32 represents exactly (the wire type of every parameter)."""

FAULT_TYPES = KIND_OF_TYPE
"""FLTi_TYPE codes (0 = none) and the FaultSpec kind each one maps to (the shared table)."""

_MAX_TIME_S = 1e6        # fault windows and durations: about 11.6 days of simulated time
_MAG = 100.0             # "magnitudes within +/-100": offsets, amplitudes, omega
MAX_CORR_DELAY_N = 2500  # SIM_CORR_DELAY_N at most: 10 s at 250 Hz


def _f32(value: float) -> float:
    return float(np.float32(value))


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter: its name, default, valid range and documentation.

    Attributes
    ----------
    name : str
        At most 16 ASCII characters (the ``param_id`` field).
    default : float
        Value at start-up.
    lo, hi : float
        Inclusive bounds (``lo`` exclusive if ``lo_open``).
    unit : str
        Unit of the value ("" for pure numbers and flags).
    doc : str
        One-line meaning, reproduced in ``docs/mavlink.md``.
    read_only : bool
        PARAM_SET is refused (the echo carries the unchanged value).
    integer : bool
        Only whole numbers are accepted.
    sentinel : float or None
        One extra accepted value outside the range (``-1`` = "when injected" / "until cleared").
    """

    name: str
    default: float
    lo: float
    hi: float
    unit: str
    doc: str
    read_only: bool = False
    integer: bool = False
    lo_open: bool = False
    sentinel: float | None = None

    def check(self, value: float) -> str | None:
        """Return why ``value`` cannot be written, or None if it can (read-only aside)."""
        if not math.isfinite(value):
            return "not a finite number"
        if self.sentinel is not None and value == self.sentinel:
            return None
        if self.integer and value != round(value):
            return "not an integer"
        lo, hi = _f32(self.lo), _f32(self.hi)
        if value < lo or (self.lo_open and value == lo) or value > hi:
            # Short enough for one STATUSTEXT with the name: "FLT1_START refused: out of ...".
            extra = f" or {self.sentinel:g}" if self.sentinel is not None else ""
            return f"out of range {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]{extra}"
        return None


class ParamTable:
    """Parameter values in force, addressed by name or by index.

    Parameters
    ----------
    defs : iterable of ParamDef
        The table, in ``param_index`` order.

    Raises
    ------
    ConfigError
        If a name repeats, is longer than 16 characters, or a default is outside its range.
    """

    def __init__(self, defs: Iterable[ParamDef]) -> None:
        self.defs: tuple[ParamDef, ...] = tuple(defs)
        self._index = {d.name: i for i, d in enumerate(self.defs)}
        if len(self._index) != len(self.defs):
            raise ConfigError("parameter table: duplicate names")
        self._values = [d.default for d in self.defs]
        for d in self.defs:
            if len(d.name) > 16 or not d.name.isascii():
                raise ConfigError(f"parameter {d.name!r}: expected at most 16 ASCII characters")
            reason = d.check(d.default)
            if reason is not None:
                raise ConfigError(f"parameter {d.name}: default {d.default:g} is {reason}")

    def __len__(self) -> int:
        return len(self.defs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __getitem__(self, name: str) -> float:
        return self._values[self._index[name]]

    def index(self, name: str) -> int:
        """``param_index`` of ``name`` (KeyError if unknown)."""
        return self._index[name]

    def name_at(self, index: int) -> str | None:
        """Name at ``param_index``, or None if out of range."""
        return self.defs[index].name if 0 <= index < len(self.defs) else None

    def refusal(self, name: str, value: float) -> str | None:
        """Why writing ``value`` to ``name`` is refused, or None if it would be accepted."""
        d = self.defs[self._index[name]]
        if d.read_only:
            return "read-only"
        return d.check(value)

    def set(self, name: str, value: float) -> str | None:
        """Write ``value`` if allowed; return None on success, else the refusal reason."""
        reason = self.refusal(name, value)
        if reason is None:
            self._values[self._index[name]] = float(value)
        return reason


def default_params(*, rate_hz: float, lockstep: bool, hold: bool, duration_s: float, seed: int,
                   noise_std: Iterable[float], u_add_limit: Iterable[float],
                   u_add_rate_limit_per_s: Iterable[float]) -> list[ParamDef]:
    """The vehicle's parameter table with defaults taken from configuration and the CLI.

    Parameters
    ----------
    rate_hz : telemetry rate (Hz); SIM_WDOG_MS defaults to 5 intervals.
    lockstep, hold : process mode; SIM_RUN starts at 0 when holding.
    duration_s : SIM_DURATION default (0 = forever).
    seed : SIM_SEED, the sensor-noise seed (read-only).
    noise_std : (3,) sensor noise std of [Vh (m/s), Vv (m/s), theta (rad)].
    u_add_limit, u_add_rate_limit_per_s : (2,) vehicle-side limits on u_add.
    """
    nv, nw, nt = (float(v) for v in noise_std)
    lc, ll = (float(v) for v in u_add_limit)
    rc, rl = (float(v) for v in u_add_rate_limit_per_s)
    if not 0 <= seed <= FLOAT32_EXACT_INT:
        raise ConfigError(f"sensor-noise seed {seed}: expected 0..{FLOAT32_EXACT_INT} "
                          "(SIM_SEED travels as an exact float32)")
    P = ParamDef
    defs = [
        P("SIM_RUN", 0.0 if hold else 1.0, 0, 1, "", "1 = stepping, 0 = holding (heartbeats only)",
          integer=True),
        P("SIM_DURATION", duration_s, 0, _MAX_TIME_S, "s",
          "stop stepping when the simulated time reaches this (0 = forever)"),
        P("SIM_RATE_HZ", rate_hz, 1, 10000, "Hz", "telemetry rate, one sample per 1/rate",
          read_only=True),
        P("SIM_LOCKSTEP", 1.0 if lockstep else 0.0, 0, 1, "", "1 = lockstep, 0 = real time",
          read_only=True, integer=True),
        P("SIM_WDOG_MS", max(1.0, 5000.0 / rate_hz), 1, 10000, "ms",
          "correction timeout: stale after this, nominal autopilot after this without one"),
        P("SIM_DIST_SCALE", 1.0, 0, 100, "", "scale of the configured disturbance w(t)"),
        P("SIM_NOISE_VH", nv, 0, 1, "m/s", "sensor noise std on Vh"),
        P("SIM_NOISE_VV", nw, 0, 1, "m/s", "sensor noise std on Vv"),
        P("SIM_NOISE_TH", nt, 0, 1, "rad", "sensor noise std on theta"),
        P("SIM_SEED", float(seed), 0, FLOAT32_EXACT_INT, "", "seed of the sensor noise",
          read_only=True, integer=True),
        P("UADD_LIM_C", lc, 0, 100, "", "|u_add| bound on delta_c"),
        P("UADD_LIM_L", ll, 0, 100, "", "|u_add| bound on delta_l"),
        P("UADD_RATE_C", rc, 0, 1e5, "1/s", "u_add slew bound on delta_c"),
        P("UADD_RATE_L", rl, 0, 1e5, "1/s", "u_add slew bound on delta_l"),
    ]
    kinds = ", ".join(f"{code} {kind}" for code, kind in sorted(KIND_OF_TYPE.items()))
    for i, label in ((1, "delta_c"), (2, "delta_l")):
        f = prefix(i)
        defs += [
            P(f + "TYPE", 0, 0, max(KIND_OF_TYPE), "", f"fault kind on {label}: 0 none, {kinds}",
              integer=True),
            P(f + "OFFSET", 0, -_MAG, _MAG, "", "bias / sinusoid offset / ramp end / pulse value"),
            P(f + "AMP", 0, -_MAG, _MAG, "", "sinusoid amplitude"),
            P(f + "OMEGA", 0, -_MAG, _MAG, "rad/s", "sinusoid angular frequency"),
            P(f + "RAMP_S", 1, 0, _MAX_TIME_S, "s", "ramp rise time", lo_open=True),
            P(f + "PERIOD_S", 1, 0, _MAX_TIME_S, "s", "intermittent period", lo_open=True),
            P(f + "DUTY", 0.5, 0, 1, "", "intermittent fraction of the period that is on"),
            P(f + "START", -1, 0, _MAX_TIME_S, "s", "onset in simulated time (-1 = when injected)",
              sentinel=-1.0),
            P(f + "STOP", -1, 0, _MAX_TIME_S, "s", "end in simulated time (-1 = until cleared)",
              sentinel=-1.0),
        ]
    q = prefix(PARAMETER_SLOT)
    defs += [
        P(q + "GAIN", 0, -0.9, 5, "", "parameter fault f3: dA = A * f3"),
        P(q + "START", -1, 0, _MAX_TIME_S, "s", "onset (-1 = when injected)", sentinel=-1.0),
        P(q + "STOP", -1, 0, _MAX_TIME_S, "s", "end (-1 = until cleared)", sentinel=-1.0),
        # Last, so that adding it moved no other parameter's index.
        P("SIM_CORR_DELAY_N", 0, 0, MAX_CORR_DELAY_N, "samples",
          "hold each correction this many samples of simulated time before the guard sees it",
          integer=True),
    ]
    return defs


class ArmingDenied(ValueError):
    """A fault profile that cannot be armed now; the message is one line for a STATUSTEXT."""


def _window(params: ParamTable, prefix: str, now_s: float) -> tuple[float, float]:
    # float32 cannot hold 0.1 exactly; read onsets and ends at µs resolution, as SIM_DURATION.
    start, stop = (round(params[prefix + k] * 1e6) / 1e6 for k in ("START", "STOP"))
    t0 = now_s if start < 0 else start
    t1 = math.inf if stop < 0 else stop
    if t1 <= now_s:
        raise ArmingDenied(f"{prefix}STOP={stop:g} s has already passed (t={now_s:.3f})")
    if t1 <= t0:
        raise ArmingDenied(f"{prefix}STOP must be after the onset ({t0:g} s)")
    return t0, t1


def actuator_fault(params: ParamTable, actuator: int, now_s: float, *,
                   intermittent: bool = False) -> FaultSpec:
    """The FaultSpec that FLTi_* describes, armed at simulated time ``now_s``.

    Parameters
    ----------
    params : the table in force.
    actuator : 0 (delta_c, FLT1_*) or 1 (delta_l, FLT2_*).
    now_s : simulated time of the injection; used when FLTi_START = -1.
    intermittent : FAILURE_TYPE_INTERMITTENT forces the intermittent kind.

    Raises
    ------
    ArmingDenied
        If FLTi_TYPE = 0 or the window has already ended.
    """
    p = prefix(actuator + 1)
    code = int(params[p + "TYPE"])
    if code == 0:
        raise ArmingDenied(f"{p}TYPE is 0 (no fault profile to arm)")
    kind = "intermittent" if intermittent else FAULT_TYPES[code]
    t0, t1 = _window(params, p, now_s)
    return FaultSpec(
        name=f"servo{actuator + 1}:{kind}", kind=kind, actuator=actuator,
        offset=params[p + "OFFSET"], amplitude=params[p + "AMP"],
        omega_rad_s=params[p + "OMEGA"], t0_s=t0, t1_s=t1, ramp_s=params[p + "RAMP_S"],
        period_s=params[p + "PERIOD_S"], duty=params[p + "DUTY"],
    )


def parameter_fault(params: ParamTable, now_s: float) -> FaultSpec:
    """The parameter fault dA = A * FLT3_GAIN on its window, armed at ``now_s``.

    Raises
    ------
    ArmingDenied
        If FLT3_GAIN = 0 (nothing to inject) or the window has already ended.
    """
    q = prefix(PARAMETER_SLOT)
    gain = params[q + "GAIN"]
    if gain == 0.0:
        raise ArmingDenied(f"{q}GAIN is 0 (no parameter fault to arm)")
    t0, t1 = _window(params, q, now_s)
    return FaultSpec(name="motor:parameter", kind="parameter", actuator=-1, offset=gain,
                     amplitude=0.0, omega_rad_s=0.0, t0_s=t0, t1_s=t1)
