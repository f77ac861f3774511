"""Monitor-only telemetry from a real autopilot's standard messages (docs/mavlink.md §12).

The simulated vehicle sends one datagram per sample whose three frames share one time
(§3); a real autopilot does not. ArduPilot and PX4 stream each message on its own schedule
(``SRx_*`` parameters, MAV_CMD_SET_MESSAGE_INTERVAL), report their outputs as servo PWM in
SERVO_OUTPUT_RAW rather than in ACTUATOR_CONTROL_TARGET, and act on no additive correction.
A :class:`TelemetryMap`, read from a TOML file (``gcs-service run --telemetry-map FILE``,
e.g. ``config/autopilots/ardupilot.toml``), says where each output of y and each applied input
lies in those messages; :class:`MappedAssembler` turns the frames into the service's
:class:`~gcs_service.core.channel.TelemetrySample`, with u_add = 0 (monitor only).

Invariants
----------
* A sample is made when the *clock* message arrives; its time is that message's own
  (``time_boot_ms``, or ``time_usec``). Every other value is the latest one received from the
  same source address, sysid and component, and no older (by the local receive clock) than
  ``max_age_ms``: otherwise no sample is made, and ``incomplete_dropped`` counts it.
* value = ``scale`` * (field - ``offset``), in the model's units (deviations from trim, as the
  model's y and u are). A non-finite value drops the sample (``non_finite``): it never
  reaches the observer.
* Nothing here sends: the protocol asks for the mapped messages at the gain set's rate
  (:meth:`TelemetryMap.interval_requests`) and never sends a correction.
"""

from __future__ import annotations

import math
import re
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.config import TableReader, read_toml
from ftc_common.mavlink.codec import Frame

from gcs_service.core.channel import TelemetrySample
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID, AssemblerCounters

_FIELD = re.compile(r"([a-z_][a-z0-9_]*)(?:\[(\d+)\])?")
MAX_SOURCES = 16
"""(address, sysid, component) triples whose latest values are kept, at most."""


@dataclass(frozen=True, slots=True)
class MappedValue:
    """One quantity of the model read from one field of one message."""

    name: str
    message: str
    field: str
    index: int | None
    scale: float
    offset: float

    def read(self, msg: Any) -> float:
        raw = getattr(msg, self.field)
        if self.index is not None:
            raw = raw[self.index]
        return self.scale * (float(raw) - self.offset)


@dataclass(frozen=True, slots=True)
class TelemetryMap:
    """Where y and the applied input lie in a real autopilot's messages."""

    source: str
    autopilot: str
    clock: str
    """The message whose arrival makes a sample (its own time is the sample's)."""
    clock_field: str
    """``time_boot_ms`` or ``time_usec`` of the clock message."""
    max_age_ms: float
    component: int
    """The autopilot's component id: frames of the vehicle's other components are ignored."""
    y: tuple[MappedValue, ...]
    u: tuple[MappedValue, ...]

    @property
    def messages(self) -> tuple[str, ...]:
        """Every message the map reads, the clock first, each once."""
        names = [self.clock] + [v.message for v in self.y + self.u]
        return tuple(dict.fromkeys(names))

    def message_ids(self) -> tuple[int, ...]:
        return tuple(getattr(mavlink2, f"MAVLINK_MSG_ID_{n}") for n in self.messages)


def _message_class(r: TableReader, key: str) -> tuple[str, Any]:
    name = r.string(key)
    cls = getattr(mavlink2, f"MAVLink_{name.lower()}_message", None)
    if cls is None or name != name.upper():
        raise r.fail(key, f"a message name of the common dialect (e.g. ATTITUDE), got '{name}'")
    return name, cls


def _value(r: TableReader) -> MappedValue:
    message, cls = _message_class(r, "message")
    text = r.string("field")
    m = _FIELD.fullmatch(text)
    if m is None or m.group(1) not in cls.fieldnames:
        raise r.fail("field", f"a field of {message} ({', '.join(cls.fieldnames)}), got '{text}'")
    name, idx = m.group(1), m.group(2)
    length = cls.array_lengths[cls.fieldnames.index(name)]
    if (idx is None) != (length == 0) or (idx is not None and int(idx) >= length):
        want = f"{name}[0..{length - 1}]" if length else name
        raise r.fail("field", f"{want} ({name} is {'an array' if length else 'a number'}), "
                              f"got '{text}'")
    scale = r.number("scale", 1.0)
    if scale == 0.0:
        raise r.fail("scale", "a non-zero number")
    return MappedValue(r.string("name", f"{message}.{text}"), message, name,
                       None if idx is None else int(idx), scale, r.number("offset", 0.0))


def telemetry_map_from_mapping(data: Mapping[str, Any], source: str, p: int,
                               m: int) -> TelemetryMap:
    """The ``[telemetry]`` table of ``data`` as a map for a plant of ``p`` outputs and ``m``
    inputs; one ConfigError line naming the key for anything wrong."""
    r = TableReader(data, source).table("telemetry")
    clock, cls = _message_class(r, "clock")
    clock_field = next((f for f in ("time_boot_ms", "time_usec") if f in cls.fieldnames), None)
    if clock_field is None:
        raise r.fail("clock", f"a message with time_boot_ms or time_usec ({clock} has neither)")
    ys = tuple(_value(t) for t in r.tables("y"))
    us = tuple(_value(t) for t in r.tables("u"))
    if len(ys) != p:
        raise r.fail("y", f"{p} entries, one per output of the model in its order, got {len(ys)}")
    if len(us) != m:
        raise r.fail("u", f"{m} entries, one per input of the model in its order, got {len(us)}")
    return TelemetryMap(source=source, autopilot=r.string("autopilot", "unnamed"), clock=clock,
                        clock_field=clock_field,
                        max_age_ms=r.number("max_age_ms", lo=0.0, hi=10_000.0, lo_open=True),
                        component=r.integer("component", VEHICLE_COMPID, lo=0, hi=255),
                        y=ys, u=us)


def load_telemetry_map(path: str | Path, p: int, m: int) -> TelemetryMap:
    return telemetry_map_from_mapping(read_toml(path), str(path), p, m)


@dataclass
class MappedAssembler:
    """Makes samples from a real autopilot's separate streams (module docstring)."""

    mapping: TelemetryMap
    counters: AssemblerCounters = field(default_factory=AssemblerCounters)
    received: dict[tuple[int, Any], dict[str, int]] = field(default_factory=dict)
    """Frames of each mapped message by (sysid, source) since the last
    :meth:`take_received`."""
    _latest: OrderedDict[tuple[Any, int, int], dict[str, tuple[float, Any]]] = field(
        default_factory=OrderedDict)

    def __post_init__(self) -> None:
        self._wanted = frozenset(self.mapping.messages)
        self._values = self.mapping.y + self.mapping.u
        self._p = len(self.mapping.y)
        self._max_age_s = self.mapping.max_age_ms * 1e-3
        self._ms = self.mapping.clock_field == "time_boot_ms"

    @property
    def pending(self) -> bool:
        """Always: no datagram of a real autopilot is one whole sample, so every frame takes
        the message path (the raw fast path is the simulated vehicle's)."""
        return True

    def take_received(self) -> dict[tuple[int, Any], dict[str, int]]:
        out, self.received = self.received, {}
        return out

    def feed_datagram(self, frames: list[Frame], source: Any = None,
                      now: float = 0.0) -> list[TelemetrySample]:
        """The frames of one datagram from ``source``, received at local time ``now`` (s);
        the samples their clock messages complete, in order."""
        out = []
        for frame in frames:
            if frame.name not in self._wanted or frame.comp_id != self.mapping.component:
                continue
            counts = self.received.setdefault((frame.sys_id, source), {})
            counts[frame.name] = counts.get(frame.name, 0) + 1
            key = (source, frame.sys_id, frame.comp_id)
            latest = self._latest.get(key)
            if latest is None:
                latest = self._latest[key] = {}
                while len(self._latest) > MAX_SOURCES:
                    self._latest.popitem(last=False)
            else:
                self._latest.move_to_end(key)
            latest[frame.name] = (now, frame.msg)
            if frame.name == self.mapping.clock:
                sample = self._sample(frame, latest, now)
                if sample is not None:
                    out.append(sample)
        return out

    def _sample(self, clock: Frame, latest: dict[str, tuple[float, Any]],
                now: float) -> TelemetrySample | None:
        vals = []
        for v in self._values:
            got = latest.get(v.message)
            if got is None or now - got[0] > self._max_age_s:
                self.counters.incomplete_dropped += 1
                return None
            vals.append(v.read(got[1]))
        if not math.isfinite(sum(vals)):
            self.counters.non_finite += 1
            return None
        self.counters.samples += 1
        t = int(getattr(clock.msg, self.mapping.clock_field))
        p = self._p
        return TelemetrySample(sys_id=clock.sys_id, t_us=t * 1000 if self._ms else t,
                               y=np.array(vals[:p], dtype=float),
                               u_mean=np.array(vals[p:], dtype=float),
                               u_add_applied=np.zeros(len(vals) - p))


def interval_request(codec: Any, sys_id: int, component: int, msg_id: int,
                     rate_hz: float) -> bytes:
    """MAV_CMD_SET_MESSAGE_INTERVAL for ``msg_id`` at ``rate_hz`` (the standard request,
    honoured by ArduPilot and PX4), as one encoded frame."""
    return codec.encode(codec.mav.command_long_encode(
        sys_id, component, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msg_id),
        1e6 / rate_hz, 0.0, 0.0, 0.0, 0.0, 0.0))
