"""The service's MAVLink boundary: frames in, TelemetrySample out; Correction in, bytes out.

Invariants
----------
* No pymavlink message travels past this module.
* A sample is complete only when ATTITUDE, LOCAL_POSITION_NED and ACTUATOR_CONTROL_TARGET of
  the same vehicle and the same time have arrived from the same source (ATTITUDE/
  LOCAL_POSITION_NED time_boot_ms equals ACTUATOR_CONTROL_TARGET time_usec // 1000), so that
  frames from two addresses never make one sample. Incomplete samples are bounded in number.
* Only the fields the service uses are converted; a sample with a non-finite one is dropped
  and counted here, so it never reaches the observer.
"""

from __future__ import annotations

import math
import struct
from collections import OrderedDict
from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.errors import LinkError
from ftc_common.mavlink.codec import Frame, MavCodec

from gcs_service.core.channel import Correction, TelemetrySample

GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER
VEHICLE_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1

_PARTS = ("ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET")
_SET_ACT = mavlink2.MAVLink_set_actuator_control_target_message.unpacker
_SET_ACT_ID = mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET


@dataclass
class AssemblerCounters:
    non_finite: int = 0
    incomplete_dropped: int = 0
    samples: int = 0


@dataclass
class SampleAssembler:
    """Groups the three telemetry messages of one sample."""

    max_pending: int = 16
    counters: AssemblerCounters = field(default_factory=AssemblerCounters)
    _pending: "OrderedDict[tuple[Any, int, int], dict[str, Any]]" = field(default_factory=OrderedDict)

    @property
    def pending(self) -> bool:
        """Some sample is partly assembled (then every frame takes the message path)."""
        return bool(self._pending)

    def feed(self, frame: Frame, source: Any = None) -> TelemetrySample | None:
        """One frame from ``source`` (any hashable: the protocol passes the sender's address);
        the sample it completes, if any."""
        if frame.name not in _PARTS:
            return None
        msg = frame.msg
        if frame.name == "ACTUATOR_CONTROL_TARGET":
            t_ms = int(msg.time_usec) // 1000
        else:
            t_ms = int(msg.time_boot_ms)
        key = (source, frame.sys_id, t_ms)
        parts = self._pending.get(key)
        if parts is None:
            parts = self._pending[key] = {}
            while len(self._pending) > self.max_pending:
                self._pending.popitem(last=False)
                self.counters.incomplete_dropped += 1
        parts[frame.name] = msg
        if len(parts) < len(_PARTS):
            return None
        del self._pending[key]
        return self._complete(frame.sys_id, *(parts[k] for k in _PARTS))

    def feed_datagram(self, frames: list[Frame], source: Any = None,
                      now: float = 0.0) -> list[TelemetrySample]:
        """:meth:`feed` for each frame of one datagram from ``source``; the samples completed,
        in order.

        ``now`` (the local receive time) is not used: the three frames of a sample carry
        one time of their own (it is :class:`MappedAssembler`'s freshness clock).

        The datagram of one sample (ATTITUDE, LOCAL_POSITION_NED, ACTUATOR_CONTROL_TARGET of
        one vehicle and one time, as the vehicle sends them) is assembled at once when
        nothing is pending, which is what feeding its frames one by one would give.
        """
        if len(frames) == 3 and not self._pending:
            a, p, c = frames
            if (a.name, p.name, c.name) == _PARTS and a.sys_id == p.sys_id == c.sys_id:
                att, pos, act = a.msg, p.msg, c.msg
                if int(att.time_boot_ms) == int(pos.time_boot_ms) == int(act.time_usec) // 1000:
                    sample = self._complete(a.sys_id, att, pos, act)
                    return [] if sample is None else [sample]
        out = []
        for frame in frames:
            sample = self.feed(frame, source)
            if sample is not None:
                out.append(sample)
        return out

    def _complete(self, sys_id: int, att: Any, pos: Any, act: Any) -> TelemetrySample | None:
        c = act.controls
        # A sum of floats is finite iff every term is (an overflow is out of range anyway).
        if not math.isfinite(pos.vx + pos.vz + att.pitch + c[0] + c[1] + c[2] + c[3]):
            self.counters.non_finite += 1
            return None
        self.counters.samples += 1
        # The vehicle's report on the corrections (docs/mavlink.md §3): the age of the one in
        # force (-1: none) and the refusals. A value that is not a finite, non-negative count
        # is taken as "none" / unchanged: it only feeds the link estimate, never an actuator.
        age, rej, stale = c[4], c[5], c[6]
        return TelemetrySample(
            sys_id=sys_id, t_us=int(act.time_usec),
            y=np.array([pos.vx, pos.vz, att.pitch], dtype=float),
            u_mean=np.array([c[0], c[1]], dtype=float),
            u_add_applied=np.array([c[2], c[3]], dtype=float),
            age_ms=age if 0.0 <= age <= 1e7 else -1.0,
            rejected=int(rej) if 0.0 <= rej < 1e8 else 0,
            stale=int(stale) if 0.0 <= stale < 1e8 else 0)


_TELEMETRY_IDS = (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                  mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET)
_TELEMETRY_CLASSES = (mavlink2.MAVLink_attitude_message, mavlink2.MAVLink_local_position_ned_message,
                      mavlink2.MAVLink_actuator_control_target_message)
# The wire layouts unpacked below, as the dialect defines them; another dialect's would
# switch the raw path off (every datagram then takes the message path).
_RAW_LAYOUT = (["time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"],
               ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"],
               ["time_usec", "controls", "group_mlx"])
_RAW_OK = [c.ordered_fieldnames for c in _TELEMETRY_CLASSES] == list(_RAW_LAYOUT) and \
    [c.unpacker.format for c in _TELEMETRY_CLASSES] == ["<Iffffff", "<Iffffff", "<Q8fB"]
_ATT = struct.Struct("<I4xf")                 # ATTITUDE: time_boot_ms, pitch
_POS = struct.Struct("<I12xf4xf")             # LOCAL_POSITION_NED: time_boot_ms, vx, vz
_ACT = struct.Struct("<Q7f")                  # ACTUATOR_CONTROL_TARGET: time_usec, controls[0:7]
_PAD = bytes(41)
NON_FINITE = -1
"""What :func:`raw_telemetry` returns for a complete sample with a non-finite value."""


def raw_telemetry(raw: list[Any]) -> tuple[int, int, float, float, float, float, float, float,
                                           float, float, int, int] | int | None:
    """The sample of one datagram of raw frames (:meth:`MavCodec.decode_raw`) without
    building messages: ``(sys_id, t_us, vh, vv, theta, u0, u1, u_add0, u_add1, age_ms,
    rejected, stale)`` (the last three as :class:`TelemetrySample` reads them) when it is
    exactly ATTITUDE, LOCAL_POSITION_NED and ACTUATOR_CONTROL_TARGET of one sysid and one
    time (what :meth:`SampleAssembler.feed_datagram` assembles at once), :data:`NON_FINITE`
    for such a sample with a non-finite value, and None for anything else (the caller then
    takes the message path). The same values, bit for bit, as the message path's."""
    if len(raw) != 3 or not _RAW_OK:
        return None
    (fa, _, a), (fp, _, p), (fc, _, c) = raw
    if (fa[9], fp[9], fc[9]) != _TELEMETRY_IDS or not fa[7] == fp[7] == fc[7]:
        return None
    # MAVLink 2 cuts a payload's trailing zeros: pad each back to the length read.
    t_att, pitch = _ATT.unpack_from(a[10:10 + a[1]] + _PAD if a[1] < 12 else a, 0 if a[1] < 12 else 10)
    t_pos, vx, vz = _POS.unpack_from(p[10:10 + p[1]] + _PAD if p[1] < 28 else p, 0 if p[1] < 28 else 10)
    t_us, c0, c1, c2, c3, age, rej, stale = _ACT.unpack_from(
        c[10:10 + c[1]] + _PAD if c[1] < 36 else c, 0 if c[1] < 36 else 10)
    if not t_att == t_pos == t_us // 1000:
        return None
    if not math.isfinite(vx + vz + pitch + c0 + c1 + c2 + c3):
        return NON_FINITE
    # As SampleAssembler._complete: a report that is not a finite, non-negative count is
    # "none" / unchanged (it only feeds the link estimate).
    return (fa[7], t_us, vx, vz, pitch, c0, c1, c2, c3, age if 0.0 <= age <= 1e7 else -1.0,
            int(rej) if 0.0 <= rej < 1e8 else 0, int(stale) if 0.0 <= stale < 1e8 else 0)


def encode_correction(codec: MavCodec, corr: Correction) -> bytes:
    """SET_ACTUATOR_CONTROL_TARGET: time_usec echoes the sample, controls[0:2] = u_add.

    Packed in the class's wire order (time_usec, controls[8], group_mlx, target_system,
    target_component) and framed by the codec: the same bytes as encoding the message.
    """
    return encode_correction_values(codec, corr.sys_id, corr.t_us, corr.u_add)


def encode_correction_values(codec: MavCodec, sys_id: int, t_us: int,
                             u_add: Sequence[float]) -> bytes:
    """:func:`encode_correction` from its values, without a :class:`Correction` (the
    batched hot path); the same bytes."""
    controls = (*u_add, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:8]
    try:
        payload = _SET_ACT.pack(t_us, *controls, 0, sys_id, VEHICLE_COMPID)
    except (struct.error, OverflowError, TypeError) as exc:
        raise LinkError(f"cannot pack SET_ACTUATOR_CONTROL_TARGET: {exc}") from None
    return codec.encode_payload(_SET_ACT_ID, payload)


def encode_heartbeat(codec: MavCodec) -> bytes:
    msg = codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mavlink2.MAV_STATE_ACTIVE)
    return codec.encode(msg)
