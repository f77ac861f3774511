"""One telemetry sample on the wire: the three common-dialect messages of ``docs/mavlink.md`` §3.

The vehicle sends them (``sim_vehicle.core.vehicle.Vehicle.sample``); the service's
``gcs_service.service.mavlink_adapter.SampleAssembler`` puts them back together. Anything else that
has to produce a sample (the service's warm-up, benchmarks) builds it here too, so that the
field mapping is written in one place: as pymavlink messages (:func:`telemetry_messages`) and
as packed payloads for the vehicle's hot path (:func:`telemetry_payloads`), which a test holds
to the same bytes on the wire.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.errors import LinkError

# The classes' own payload layouts (wire order: fields sorted by size, arrays expanded).
_ATT = mav.MAVLink_attitude_message.unpacker      # time_boot_ms, roll, pitch, yaw, p, q, r
_POS = mav.MAVLink_local_position_ned_message.unpacker   # time_boot_ms, x, y, z, vx, vy, vz
_ACT = mav.MAVLink_actuator_control_target_message.unpacker  # time_usec, controls[8], group_mlx

#: Where each quantity sits in the unpacked payloads (the tuples of the layouts above), for
#: readers that unpack payloads without building messages (the tlog reader): Vh = vx and
#: Vv = vz of LOCAL_POSITION_NED, theta = pitch of ATTITUDE, and controls[0:4] of
#: ACTUATOR_CONTROL_TARGET = u_mean (2), then u_add applied (2); controls[4] the age of the
#: applied correction (ms, -1 none), controls[5] corrections rejected, controls[6] of them stale.
#: tests/unit/test_telemetry.py holds these, the message fields and the packers to one another.
ATT_PITCH = 2
POS_VX, POS_VZ = 4, 6
ACT_U_MEAN = (1, 2)
ACT_U_APPLIED = (3, 4)
ACT_AGE, ACT_REJECTED, ACT_STALE = 5, 6, 7

NO_CORRECTION = -1.0
"""controls[4] when no correction is in force (none accepted yet, or the watchdog tripped)."""
COUNT_WRAP = 1 << 24
"""The counts of controls[5:7] travel modulo this: a float32 holds every smaller integer."""


def telemetry_messages(t_us: int, y: Sequence[float], u_mean: Sequence[float],
                       u_applied: Sequence[float], q_rad_s: float = 0.0, *,
                       age_ms: float = NO_CORRECTION, rejected: int = 0, stale: int = 0
                       ) -> list[Any]:
    """ATTITUDE, LOCAL_POSITION_NED and ACTUATOR_CONTROL_TARGET of the sample at ``t_us``.

    ``y`` = [Vh, Vv, theta] (m/s, m/s positive down, rad); ``u_mean`` is the mean input
    commanded over the interval ending at ``t_us`` and ``u_applied`` the u_add applied over
    it, both [delta_c, delta_l]; ``q_rad_s`` is the pitch rate (not used by the service).
    ``age_ms`` is the age of the correction in force over that interval at its start (the
    interval's start minus the sample time the correction answers), -1 for none; ``rejected``
    and ``stale`` count the corrections the vehicle refused so far, and the stale ones among
    them (modulo :data:`COUNT_WRAP`).
    """
    ms = t_us // 1000
    vh, vv, theta = (float(v) for v in y)
    controls = [float(u_mean[0]), float(u_mean[1]), float(u_applied[0]), float(u_applied[1]),
                float(age_ms), float(rejected % COUNT_WRAP), float(stale % COUNT_WRAP), 0.0]
    return [
        mav.MAVLink_attitude_message(ms, 0.0, theta, 0.0, 0.0, float(q_rad_s), 0.0),
        mav.MAVLink_local_position_ned_message(ms, 0.0, 0.0, 0.0, vh, 0.0, vv),
        mav.MAVLink_actuator_control_target_message(t_us, 0, controls),
    ]


def telemetry_payloads(t_us: int, y: Sequence[float], u_mean: Sequence[float],
                       u_applied: Sequence[float], q_rad_s: float = 0.0, *,
                       age_ms: float = NO_CORRECTION, rejected: int = 0, stale: int = 0
                       ) -> tuple[tuple[int, bytes], tuple[int, bytes], tuple[int, bytes]]:
    """The payloads of :func:`telemetry_messages`, packed directly: ``(msg_id, payload)``
    each, for :meth:`~ftc_common.mavlink.codec.MavCodec.encode_payload`, which frames them
    into the same bytes as encoding the messages.

    Raises
    ------
    LinkError
        If a value does not fit its wire type (e.g. beyond the float32 range), as encoding
        the messages would.
    """
    ms = t_us // 1000
    vh, vv, theta = y
    try:
        return ((mav.MAVLINK_MSG_ID_ATTITUDE, _ATT.pack(ms, 0.0, theta, 0.0, 0.0, q_rad_s, 0.0)),
                (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _POS.pack(ms, 0.0, 0.0, 0.0, vh, 0.0, vv)),
                (mav.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
                 _ACT.pack(t_us, u_mean[0], u_mean[1], u_applied[0], u_applied[1],
                           age_ms, rejected % COUNT_WRAP, stale % COUNT_WRAP, 0.0, 0)))
    except (struct.error, OverflowError, TypeError) as exc:
        raise LinkError(f"cannot pack telemetry at t = {t_us} us: {exc}") from None
