"""The simulated vehicle as a MAVLink state machine, without sockets or clocks ("bring your own I/O").

The adapter (:mod:`sim_vehicle.process`) feeds it accepted frames with the current simulated
time and sends what it returns; tests drive it directly. The contract is ``docs/mavlink.md``.

Invariants
----------
* Time is passed in; nothing here reads a clock or touches a socket. The vehicle's own time is
  the sample index ``k``: ``t_k = k / SIM_RATE_HZ``, ``t_us = round(k * 1e6 / rate)``.
* The sample for ``k`` (y with its seeded noise, u_mean and u_add over (t_{k-1}, t_k]) is
  computed once, in :meth:`advance`; :meth:`sample` only formats it, so resending a sample or
  reading it twice never changes the noise stream.
* Nothing reaches the actuators without passing :class:`~ftc_common.model.guard.CorrectionGuard`:
  a correction that is unauthenticated, mis-addressed, non-finite, stale, out of order or
  answers a sample not yet sent is dropped and counted by reason.
* When signing is required, every handler that changes state also requires ``frame.signed``
  (defence in depth behind the codec, trap P3); such frames are dropped silently and counted.
* Every COMMAND_LONG and COMMAND_INT addressed to this vehicle (its sysid or 0, component 1
  or 0) that passes the signing rule is answered by exactly one COMMAND_ACK; a command
  addressed elsewhere gets none.
* Parameter values in force are always finite and in range (see :mod:`sim_vehicle.core.params`).
* The fault in force is ``FaultSchedule`` of the armed specs: f at substep midpoints, f3 at the
  interval midpoint, exactly as the offline simulator evaluates it.
* The fault state (:mod:`ftc_common.mavlink.fault_state`) goes to every peer as a notice when
  what is armed changes or a fault window opens or closes, and with the first sample of every
  simulated second; :meth:`Vehicle.fault_report` gives it on demand (the adapter's 1 Hz while
  the vehicle is not stepping).
* ``SIM_CORR_DELAY_N`` = N > 0 holds every correction that passed the checks of arrival
  (addressing, finiteness, not from the future) for N samples of simulated time: one that
  arrives while the vehicle is at sample k reaches the guard at t_{k+N}, and the guard judges
  it then, as if the link had carried it for N intervals. N = 0 offers it on arrival, as
  without the parameter. Lockstep still waits for each sample's correction, so a lockstep run
  with N reproduces a round trip of N intervals deterministically.
* Each sample reports the age of the correction in force over its interval (controls[4]) and
  the corrections refused so far (controls[5], the stale ones in controls[6]).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import deque
from dataclasses import dataclass
from collections.abc import Hashable
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import FaultSpec, VehicleConfig
from ftc_common.errors import ConfigError
from ftc_common.model.faults import FaultSchedule, disturbance
from ftc_common.model.gains import GainSet
from ftc_common.model.discrete import reference
from ftc_common.mavlink.fault_state import FaultState, fault_state_message, kind_code
from ftc_common.mavlink.telemetry import NO_CORRECTION, telemetry_messages, telemetry_payloads

from ftc_common.model.closed_loop import VehicleDynamics
from sim_vehicle.core.params import ArmingDenied, ParamTable, actuator_fault, default_params, parameter_fault
from ftc_common.model.guard import CorrectionGuard
from sim_vehicle.core.streams import StreamIntervals, not_streamed

if TYPE_CHECKING:      # the adapter's frame type; the state machine needs no codec at run time
    from ftc_common.mavlink.codec import Frame

__all__ = ["CUSTOM_MODE_CORRECTING", "CUSTOM_MODE_NOMINAL", "CUSTOM_MODE_WATCHDOG", "Vehicle",
           "VehicleSettings"]

#: The telemetry messages of one sample, in the order they are sent (docs/mavlink.md §3).
TELEMETRY_IDS = (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mav.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET)
_BLOCK = 256                                # intervals of faults/disturbance evaluated at once
_TEXT_LEN = 50                              # STATUSTEXT.text is char[50]
_PARAM = mav.MAV_PARAM_TYPE_REAL32
_READS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "FILE_TRANSFER_PROTOCOL")
_WRITES = ("PARAM_SET", "COMMAND_LONG", "COMMAND_INT", "SET_ACTUATOR_CONTROL_TARGET")
#: Commands executed when they come as COMMAND_LONG; as COMMAND_INT they are answered
#: MAV_RESULT_COMMAND_LONG_ONLY, every other command MAV_RESULT_UNSUPPORTED either way.
_LONG_COMMANDS = frozenset({mav.MAV_CMD_INJECT_FAILURE, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                            mav.MAV_CMD_GET_MESSAGE_INTERVAL})
_NOISE = ("SIM_NOISE_VH", "SIM_NOISE_VV", "SIM_NOISE_TH")
_CHANNEL = {0: "servo1", 1: "servo2", -1: "motor"}    # delta_c, delta_l, dA = A f3
#: Corrections held back by SIM_CORR_DELAY_N at most, beyond the N + 1 a lockstep run holds:
#: a flood of them is dropped ("delay_overflow") instead of growing the queue.
_HELD_SPARE = 64
# MAVLink FTP (the payload of FILE_TRANSFER_PROTOCOL): seq, session, opcode, size, req_opcode,
# burst_complete, padding, offset; then data. The vehicle has no files: every request is
# answered NAK UnknownCommand, so that a client (MAVProxy fetching parameters) falls back to
# the parameter protocol at once instead of waiting for its timeout.
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_PAYLOAD_LEN = 251
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_ERR_UNKNOWN_COMMAND = 7

# HEARTBEAT.custom_mode (docs/mavlink.md §3): what flies the vehicle, as its guard sees it.
CUSTOM_MODE_NOMINAL = 0
"""No correction accepted yet: the nominal autopilot alone."""
CUSTOM_MODE_CORRECTING = 1
"""A correction accepted within SIM_WDOG_MS: the GCS's u_add is in force."""
CUSTOM_MODE_WATCHDOG = 2
"""Corrections were accepted, then none for SIM_WDOG_MS: the watchdog returned the vehicle to
its nominal autopilot (until corrections come back)."""


@dataclass(frozen=True, slots=True)
class VehicleSettings:
    """Process-level choices that the configuration files do not hold.

    Attributes
    ----------
    sysid, compid : MAVLink ids of the vehicle (compid 1 = MAV_COMP_ID_AUTOPILOT1).
    lockstep : reported in SIM_LOCKSTEP; the adapter does the waiting.
    hold : start with SIM_RUN = 0.
    signing_required : state-changing messages must arrive signed.
    allow_unsigned_read : PARAM_REQUEST_* may arrive unsigned even when signing is required.
    seed : sensor-noise seed; None takes ``scenario.seed`` from the configuration.
    duration_s : SIM_DURATION default in s (0 = forever).
    scenario_faults : arm the configuration's ``[[scenario.faults]]`` at start.
    """

    sysid: int = 1
    compid: int = mav.MAV_COMP_ID_AUTOPILOT1
    lockstep: bool = False
    hold: bool = False
    signing_required: bool = False
    allow_unsigned_read: bool = False
    seed: int | None = None
    duration_s: float = 0.0
    scenario_faults: bool = False


def _printable(s: str) -> str:
    """Printable ASCII only: names from the wire end up in STATUSTEXT and logs."""
    return "".join(c if c.isascii() and c.isprintable() else "?" for c in s)


def _name(s: object) -> str:
    """A parameter name taken from the wire, made safe to echo (at most 16 characters)."""
    return _printable(str(s))[:16]


class Vehicle:
    """One simulated VTOL (plant (40) under its nominal autopilot) behind a MAVLink contract.

    Parameters
    ----------
    config : the vehicle configuration (plant, rates, scenario, ftc limits).
    gains : Kx, Kr and the autopilot mode ("continuous" or "discrete").
    settings : ids and modes, see :class:`VehicleSettings`.

    Raises
    ------
    ConfigError
        If the plant is not the 4-state, 2-input, 3-output VTOL model this contract maps onto
        MAVLink, or a configured default lies outside its parameter range.
    """

    def __init__(self, config: VehicleConfig, gains: GainSet,
                 settings: VehicleSettings = VehicleSettings(), *,
                 dynamics: VehicleDynamics | None = None) -> None:
        plant = config.plant
        if (plant.n, plant.m, plant.p) != (4, 2, 3):
            raise ConfigError(f"{config.source}: sim-vehicle maps x = [Vh, Vv, q, theta], "
                              f"u = [delta_c, delta_l], y = [Vh, Vv, theta] onto MAVLink; got "
                              f"n={plant.n}, m={plant.m}, p={plant.p}")
        self.config = config
        self.settings = settings
        self.rate_hz = config.rates.telemetry_rate_hz
        self.dt_s = config.rates.dt_s
        sc = config.scenario
        seed = sc.seed if settings.seed is None else settings.seed
        try:
            self.params = ParamTable(default_params(
                rate_hz=self.rate_hz, lockstep=settings.lockstep, hold=settings.hold,
                duration_s=settings.duration_s, seed=seed, noise_std=sc.sensor_noise_std,
                u_add_limit=config.ftc.u_add_limit,
                u_add_rate_limit_per_s=config.ftc.u_add_rate_limit_per_s))
        except ConfigError as exc:
            raise ConfigError(f"{config.source}: {exc}") from None
        # A fleet (sim_vehicle.core.fleet) passes a view of its row of the batched dynamics.
        self.dynamics = dynamics if dynamics is not None else VehicleDynamics(
            plant, gains.Kx, gains.Kr, reference(plant, sc.u_ref), config.rates,
            gains.autopilot, sc.x0[None])
        self.guard = CorrectionGuard(config.ftc.u_add_limit.copy(),
                                     config.ftc.u_add_rate_limit_per_s.copy(),
                                     self.params["SIM_WDOG_MS"] * 1e-3)
        self._rng = np.random.default_rng(seed)
        self._noise_std = np.array([self.params[n] for n in _NOISE])
        self._dist = sc.disturbance
        self._d = plant.D.shape[1]
        self._block: tuple[int, np.ndarray, np.ndarray] | None = None
        self.armed: dict[int, tuple[FaultSpec, ...]] = {}
        if settings.scenario_faults:
            for spec in sc.faults:
                self.armed[spec.actuator] = self.armed.get(spec.actuator, ()) + (spec,)
        self._schedule: FaultSchedule | None = None
        self._rebuild_schedule()
        self.k = 0
        self.t_us = 0
        """Time of the current sample in µs (exact for rates that divide 1e6), kept with k."""
        self.applied = np.zeros(plant.m)             # u_add held over (t_{k-1}, t_k]
        self.answered = False                        # a correction for t_k has arrived
        self.drops = {"unsigned": 0, "wrong_target": 0, "wrong_group": 0, "future": 0,
                      "not_in_control": 0, "delay_overflow": 0}
        self.gcs_in_control: tuple[int, int] | None = None
        """(sysid, compid) of the GCS whose corrections fly the vehicle (docs/mavlink.md,
        "One ground station at a time"); None before the first accepted correction."""
        self.control_switches = 0
        self.held: deque[tuple[int, int, np.ndarray, tuple[int, int]]] = deque()
        """Corrections held back by SIM_CORR_DELAY_N: (release k, sample time µs, values,
        the sender's (sysid, compid))."""
        self.applied_age_ms = NO_CORRECTION
        """Age of the correction in force over (t_{k-1}, t_k] at t_{k-1} (ms), -1 none."""
        self._reported: dict[str, int] = {}
        self._notices: list[Any] = []
        self._end_noticed = False
        self._text_id = 0
        self._refused_at_s = -math.inf
        self._fault_key: tuple[Any, ...] | None = None   # the fault state last broadcast
        self._last_command: dict[tuple[int, int], tuple[tuple[float, ...], int]] = {}
        self.streams = StreamIntervals(TELEMETRY_IDS, round(self.dt_s * 1e6))
        """Per-link intervals of the telemetry messages (MAV_CMD_SET_MESSAGE_INTERVAL)."""
        self._measure()

    # -- time and state ----------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time of the current sample in s."""
        return self.k * self.dt_s    # k * dt, as the offline simulator computes it

    @property
    def running(self) -> bool:
        """SIM_RUN = 1."""
        return self.params["SIM_RUN"] == 1.0

    @property
    def at_end(self) -> bool:
        """SIM_DURATION > 0 and the current sample is at or past it."""
        d = self.params["SIM_DURATION"]
        return d > 0 and self.t_us >= round(d * 1e6)

    @property
    def stepping(self) -> bool:
        """Running and not at the end: the adapter should keep advancing."""
        return self.running and not self.at_end

    def fault_at(self, t_s: float) -> tuple[np.ndarray, float]:
        """Actuator fault f (m,) and parameter fault f3 in force at simulated time ``t_s``."""
        if self._schedule is None:
            return np.zeros(self.config.plant.m), 0.0
        f, f3 = self._schedule.evaluate(np.array([t_s]))
        return f[0, 0], float(f3[0, 0])

    # -- stepping ---------------------------------------------------------------------------

    def advance(self) -> None:
        """Advance one telemetry interval (t_k, t_{k+1}] and measure sample k + 1.

        The u_add held over the interval comes from the guard (clamped, slewed, or back to 0
        by the watchdog); f and w are taken at the substep midpoints, f3 at the interval
        midpoint.
        """
        u_add, fw, f3 = self.interval_inputs()
        self.dynamics.advance(u_add[None], fw, f3)
        self.advanced(u_add)

    def interval_inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What drives the interval (t_k, t_{k+1}]: u_add (m,) from the guard, fw (1, K) and
        f3 (1,); the first half of :meth:`advance`, for a fleet that steps the dynamics of
        all its vehicles in one call and then calls :meth:`advanced` on each."""
        t0 = self.t_s
        if self.held:
            self._release()
        u_add = self.guard.apply(t0, self.dt_s).copy()
        g = self.guard
        self.applied_age_ms = ((self.t_us - g.last_sample_us) / 1000.0
                               if g.accepted and g.fresh(t0) else NO_CORRECTION)
        fw, f3 = self._inputs(self.k)
        return u_add, fw, f3

    def advanced(self, u_add: np.ndarray) -> None:
        """The dynamics went through the interval with ``u_add``: move to sample k + 1."""
        self.k += 1
        self.t_us = int(round(self.k * 1_000_000 / self.rate_hz))
        self.applied = u_add
        self.answered = False
        self._measure()
        self._check_end()
        self._fault_notice(force=self.t_us % 1_000_000 < round(self.dt_s * 1e6))

    def _release(self) -> None:
        """Offer the held corrections whose SIM_CORR_DELAY_N samples are over to the guard,
        judged at the current sample time."""
        held, k, now = self.held, self.k, self.t_s
        while held and held[0][0] <= k:
            _, sample_us, values, source = held.popleft()
            self._offer(now, sample_us, values, source)

    @property
    def corrections_refused(self) -> tuple[int, int]:
        """Corrections refused so far, all reasons (addressing to another vehicle aside), and
        the stale ones among them: controls[5] and controls[6] of the telemetry."""
        d, g = self.drops, self.guard.drops       # every sample: no dict is built
        return (d["future"] + d["wrong_group"] + d["delay_overflow"] + sum(g.values()),
                g["stale"])

    def _inputs(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """fw (1, n_sub (m + d)) and f3 (1,) of interval (t_k, t_{k+1}].

        Faults and disturbance are pure functions of time, so they are evaluated for a block
        of _BLOCK intervals at once (as the offline simulator does) and the block is dropped
        whenever the armed faults change.
        """
        b = self._block
        if b is None or not b[0] <= k < b[0] + _BLOCK:
            dyn, m, d = self.dynamics, self.config.plant.m, self._d
            starts = np.asarray((k + np.arange(_BLOCK)) * self.dt_s, dtype=np.float64)
            tau = np.asarray(starts[:, None] + (np.arange(dyn.n_sub) + 0.5) * (self.dt_s / dyn.n_sub),
                             dtype=np.float64).ravel()
            fw = np.zeros((_BLOCK, dyn.n_sub, m + d))
            f3 = np.zeros(_BLOCK)
            if self._schedule is not None:
                fw[:, :, :m] = self._schedule.evaluate(tau)[0][:, 0, :].reshape(_BLOCK, dyn.n_sub, m)
                f3 = self._schedule.evaluate(starts + 0.5 * self.dt_s)[1][:, 0]
            if self._dist:
                fw[:, :, m:] = self.params["SIM_DIST_SCALE"] * disturbance(
                    self._dist, tau).reshape(_BLOCK, dyn.n_sub, 1)
            b = self._block = (k, fw.reshape(_BLOCK, 1, -1), f3)
        i = k - b[0]
        return b[1][i], b[2][i:i + 1]

    def _measure(self) -> None:
        # One draw per sample, whatever the std: the noise stream depends on k only.
        noise = self._rng.standard_normal(self.config.plant.p) * self._noise_std
        self.y = self.dynamics.output()[0] + noise
        self.q_rad_s = float(self.dynamics.x[0, 2])
        self.u_mean = self.dynamics.u_mean[0].copy()

    def _check_end(self) -> None:
        if self.at_end and not self._end_noticed:
            self._end_noticed = True
            self._notices += self._statustext(mav.MAV_SEVERITY_NOTICE,
                                              f"scenario complete t={self.t_s:.3f}")
        elif not self.at_end:
            self._end_noticed = False

    # -- outgoing ---------------------------------------------------------------------------

    def sample(self) -> list[Any]:
        """Telemetry of the current sample: ATTITUDE, LOCAL_POSITION_NED, ACTUATOR_CONTROL_TARGET."""
        rejected, stale = self.corrections_refused
        return telemetry_messages(self.t_us, self.y, self.u_mean, self.applied, self.q_rad_s,
                                  age_ms=self.applied_age_ms, rejected=rejected, stale=stale)

    def sample_payloads(self) -> tuple[tuple[int, bytes], ...]:
        """:meth:`sample` as packed ``(msg_id, payload)`` pairs, the form the adapter sends
        (same bytes on the wire, no message objects).

        Raises
        ------
        LinkError
            If a value does not fit its wire type (|y| beyond the float32 range).
        """
        rejected, stale = self.corrections_refused
        return telemetry_payloads(self.t_us, self.y.tolist(), self.u_mean.tolist(),
                                  self.applied.tolist(), self.q_rad_s,
                                  age_ms=self.applied_age_ms, rejected=rejected, stale=stale)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode at the current sample: NOMINAL, CORRECTING or WATCHDOG."""
        g = self.guard
        if g.accepted == 0:
            return CUSTOM_MODE_NOMINAL
        return CUSTOM_MODE_CORRECTING if g.fresh(self.t_s) else CUSTOM_MODE_WATCHDOG

    def heartbeat(self) -> Any:
        """HEARTBEAT: ACTIVE and armed while stepping, STANDBY and disarmed while holding or
        after the end; base_mode says that custom_mode (:attr:`custom_mode`) is meaningful."""
        stepping = self.stepping
        state = mav.MAV_STATE_ACTIVE if stepping else mav.MAV_STATE_STANDBY
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if stepping
                                                         else 0)
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_VTOL_TILTROTOR, mav.MAV_AUTOPILOT_GENERIC,
                                             base, self.custom_mode, state, 3)

    def fault_state(self) -> FaultState:
        """The faults armed and in force at the current sample (``docs/mavlink.md`` §3)."""
        t = self.t_s
        f, f3 = self.fault_at(t)
        active, kind, t0, t1 = [False] * 3, [0] * 3, [-1.0] * 3, [-1.0] * 3
        for ch, specs in self.armed.items():
            slot = 2 if ch < 0 else ch
            if not specs:
                continue
            spec = specs[0]
            active[slot] = any(s.t0_s <= t < s.t1_s for s in specs)
            kind[slot] = kind_code(spec.kind)
            t0[slot] = spec.t0_s
            t1[slot] = spec.t1_s if math.isfinite(spec.t1_s) else -1.0
        return FaultState(self.t_us, (float(f[0]), float(f[1]), f3), tuple(active),  # type: ignore[arg-type]
                          tuple(kind), tuple(t0), tuple(t1))  # type: ignore[arg-type]

    def fault_report(self) -> list[Any]:
        """The fault state as one DEBUG_FLOAT_ARRAY, whatever changed."""
        state = self.fault_state()
        self._fault_key = state.change_key()
        return [fault_state_message(state)]

    def _fault_notice(self, *, force: bool = False, compare: bool = False) -> None:
        """Queue the fault state for every peer if it changed (or ``force``). Unless
        ``compare``, only a window that opened or closed at this sample counts as a change."""
        if not (force or compare or self._fault_key is None or self._windows_changed()):
            return
        state = self.fault_state()
        key = state.change_key()
        if force or key != self._fault_key:
            self._fault_key = key
            self._notices.append(fault_state_message(state))

    def _windows_changed(self) -> bool:
        """A cheap test run every sample: did a window open or close at this sample?"""
        t, prev = self.t_s, (self.k - 1) * self.dt_s
        for specs in self.armed.values():
            for s in specs:
                if (s.t0_s <= t < s.t1_s) != (s.t0_s <= prev < s.t1_s):
                    return True
        return False

    def take_notices(self) -> list[Any]:
        """Messages for every peer, each returned once: the PARAM_VALUE that answers a
        PARAM_SET (MAVLink broadcasts it, so that every GCS stays in sync) and the "scenario
        complete" STATUSTEXT. The adapter sends them before the replies of :meth:`handle`."""
        out, self._notices = self._notices, []
        return out

    def drop_counts(self, link_drops: Mapping[str, int] | None = None) -> dict[str, int]:
        """Drops by reason: the codec's (``link_drops``), the vehicle's and the guard's, summed."""
        total: dict[str, int] = dict(link_drops or {})
        for source in (self.drops, self.guard.drops):
            for key, n in source.items():
                total[key] = total.get(key, 0) + n
        return total

    def drop_report(self, link_drops: Mapping[str, int] | None = None) -> list[Any]:
        """STATUSTEXT "drops: reason=N ..." (non-zero reasons) if any count changed since the
        last report, else nothing. The adapter calls this at most once per second."""
        counts = {k: n for k, n in self.drop_counts(link_drops).items() if n}
        if counts == self._reported:
            return []
        self._reported = counts
        text = "drops: " + " ".join(f"{k}={n}" for k, n in counts.items())
        return self._statustext(mav.MAV_SEVERITY_WARNING, text)

    def signing_refused(self, behind_s: float, vehicle_ahead: bool, now_s: float) -> list[Any]:
        """STATUSTEXT telling a sender why its signed frames are refused (a new stream more
        than a minute behind the vehicle's signing timestamp), at most once a second.

        Parameters
        ----------
        behind_s : how far the sender's timestamp is behind the vehicle's (s).
        vehicle_ahead : the vehicle's own timestamp is ahead of its clock (a saved timestamp
            restored ahead of it), rather than the sender's clock behind.
        now_s : the adapter's clock (s), for the rate limit; any monotonic clock.
        """
        if now_s - self._refused_at_s < 1.0:
            return []
        self._refused_at_s = now_s
        cause = " (vehicle's ahead)" if vehicle_ahead else ""
        return self._statustext(mav.MAV_SEVERITY_WARNING,
                                f"signing refused: {behind_s:.0f} s behind{cause}")

    def _statustext(self, severity: int, text: str) -> list[Any]:
        """One STATUSTEXT, or MAVLink 2 chunks (shared id, chunk_seq) if over 50 characters."""
        data = _printable(text).encode("ascii")
        if len(data) <= _TEXT_LEN:
            return [mav.MAVLink_statustext_message(severity, data, 0, 0)]
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + _TEXT_LEN] for i in range(0, len(data), _TEXT_LEN)]
        if len(chunks[-1]) == _TEXT_LEN:
            chunks.append(b"")  # a chunk with a NUL ends the sequence
        return [mav.MAVLink_statustext_message(severity, c, self._text_id, i)
                for i, c in enumerate(chunks)]

    def _param_value(self, name: str) -> Any:
        return mav.MAVLink_param_value_message(name.encode("ascii"), self.params[name], _PARAM,
                                               len(self.params), self.params.index(name))

    # -- incoming ---------------------------------------------------------------------------

    def handle(self, frame: Frame, now_s: float, link: Hashable = None) -> list[Any]:
        """React to one accepted frame; return the replies for its sender (what every peer
        must see, the echo of a PARAM_SET, is queued for :meth:`take_notices`).

        Parameters
        ----------
        frame : an accepted frame from :class:`~ftc_common.mavlink.codec.MavCodec`.
        now_s : current simulated time (s): ``t_s`` in lockstep, the wall-clock-driven
            simulated time in real time. Used for correction staleness and fault onsets.
        link : the link the frame came in on (the adapter passes the sender's address);
            message intervals are set per link.
        """
        name = frame.name
        if self.settings.signing_required and not frame.signed:
            if name in _WRITES or (name in _READS and not self.settings.allow_unsigned_read):
                self.drops["unsigned"] += 1
                return []
        msg = frame.msg
        if name == "SET_ACTUATOR_CONTROL_TARGET":
            self._correction(msg, now_s, (frame.sys_id, frame.comp_id))
            return []
        if name == "PARAM_SET":
            return self._param_set(msg) if self._for_me(msg) else []
        if name == "PARAM_REQUEST_LIST":
            return [self._param_value(d.name) for d in self.params.defs] if self._for_me(msg) else []
        if name == "PARAM_REQUEST_READ":
            return self._param_read(msg) if self._for_me(msg) else []
        if name == "COMMAND_LONG":
            return self._command(frame, now_s, link) if self._for_me(msg) else []
        if name == "FILE_TRANSFER_PROTOCOL":
            return self._ftp_nak(frame) if self._for_me(msg) else []
        if name == "COMMAND_INT":
            if not self._for_me(msg):
                return []
            result = (mav.MAV_RESULT_COMMAND_LONG_ONLY if msg.command in _LONG_COMMANDS
                      else mav.MAV_RESULT_UNSUPPORTED)
            return [self._ack(msg.command, result, (frame.sys_id, frame.comp_id))]
        return []

    def _ftp_nak(self, frame: Frame) -> list[Any]:
        """NAK UnknownCommand for any MAVLink FTP request, addressed to its sender; a reply
        (ACK or NAK) is never answered, so two such servers cannot keep each other busy."""
        seq, session, opcode = _FTP_HEADER.unpack_from(bytes(frame.msg.payload))[:3]
        if opcode in (_FTP_ACK, _FTP_NAK):
            return []
        head = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, _FTP_NAK, 1, opcode, 0, 0, 0)
        data = head + bytes((_FTP_ERR_UNKNOWN_COMMAND,))
        payload = list(data + bytes(_FTP_PAYLOAD_LEN - len(data)))
        return [mav.MAVLink_file_transfer_protocol_message(0, frame.sys_id, frame.comp_id, payload)]

    def _for_me(self, msg: Any) -> bool:
        # MAVLink routing: 0 is broadcast, as autopilots accept it. Signing, not addressing,
        # is what protects the vehicle; corrections alone must name it exactly.
        return (msg.target_system in (0, self.settings.sysid)
                and msg.target_component in (0, self.settings.compid))

    def _correction(self, msg: Any, now_s: float, source: tuple[int, int] = (0, 0)) -> None:
        s = self.settings
        if msg.target_system != s.sysid or msg.target_component != s.compid:
            self.drops["wrong_target"] += 1
            return
        if msg.group_mlx != 0:
            self.drops["wrong_group"] += 1
            return
        sample_us = int(msg.time_usec)
        if sample_us == self.t_us:
            self.answered = True      # even if dropped below: waiting longer cannot help
        controls = list(msg.controls)
        if not all(math.isfinite(c) for c in controls):
            self.guard.drops["non_finite"] += 1   # all 8 count, not only the 2 the guard sees
            return
        if sample_us > self.t_us:
            # Answers a sample not sent yet: accepting it would block every real correction
            # as out of order until simulated time caught up.
            self.drops["future"] += 1
            return
        holder = self.gcs_in_control
        if holder is not None and source != holder and self.guard.fresh(now_s):
            # One ground station at a time: another one's corrections count only once the
            # one in control has gone silent for SIM_WDOG_MS (its last one is stale).
            self.drops["not_in_control"] += 1
            return
        n = int(self.params["SIM_CORR_DELAY_N"])
        if n == 0:
            self._offer(now_s, sample_us, np.array(controls[:2]), source)
        elif len(self.held) >= n + 1 + _HELD_SPARE:
            self.drops["delay_overflow"] += 1
        else:
            self.held.append((self.k + n, sample_us, np.array(controls[:2]), source))

    def _offer(self, now_s: float, sample_us: int, values: np.ndarray,
               source: tuple[int, int]) -> None:
        """The guard judges a correction; one it accepts from a GCS other than the one in
        control makes its sender the one in control (a handover, told to every peer)."""
        holder = self.gcs_in_control
        if self.guard.offer(now_s, sample_us, values) is None and source != holder:
            self.gcs_in_control = source
            if holder is not None:
                self.control_switches += 1
                self._notices += self._statustext(
                    mav.MAV_SEVERITY_NOTICE,
                    f"control: GCS {source[0]}/{source[1]} t={now_s:.3f}")

    def _param_read(self, msg: Any) -> list[Any]:
        index = int(msg.param_index)
        name = self.params.name_at(index) if index >= 0 else msg.param_id
        if name is None or name not in self.params:
            what = f"index {index}" if index >= 0 else _name(msg.param_id)
            return self._statustext(mav.MAV_SEVERITY_WARNING, f"param read {what}: unknown")
        return [self._param_value(name)]

    def _param_set(self, msg: Any) -> list[Any]:
        name = msg.param_id
        if name not in self.params:
            return self._statustext(mav.MAV_SEVERITY_WARNING,
                                    f"PARAM_SET {_name(name)}: unknown parameter")
        value = float(msg.param_value)
        reason = self.params.set(name, value)
        # The value now in force goes to every peer, written or not (the parameter protocol
        # broadcasts it); only the sender is told why a write was refused.
        self._notices.append(self._param_value(name))
        if reason is not None:
            return self._statustext(mav.MAV_SEVERITY_WARNING, f"{name} refused: {reason}")
        self._apply_param(name)
        return []

    def _apply_param(self, name: str) -> None:
        p = self.params
        if name == "SIM_WDOG_MS":
            self.guard.timeout_s = p[name] * 1e-3
        elif name in _NOISE:
            self._noise_std = np.array([p[n] for n in _NOISE])
        elif name.startswith("UADD_"):
            self.guard.limit = np.array([p["UADD_LIM_C"], p["UADD_LIM_L"]])
            self.guard.rate_limit_per_s = np.array([p["UADD_RATE_C"], p["UADD_RATE_L"]])
        elif name == "SIM_DURATION":
            self._check_end()
        elif name == "SIM_DIST_SCALE":
            self._block = None          # the disturbance of the coming intervals changed

    # -- fault injection --------------------------------------------------------------------

    def _command(self, frame: Frame, now_s: float, link: Hashable = None) -> list[Any]:
        msg = frame.msg
        sender = (frame.sys_id, frame.comp_id)
        if msg.command in (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL):
            return self._message_interval(msg, link, sender)
        if msg.command != mav.MAV_CMD_INJECT_FAILURE:
            return [self._ack(msg.command, mav.MAV_RESULT_UNSUPPORTED, sender)]
        args = (float(msg.param1), float(msg.param2), float(msg.param3))
        last = self._last_command.get(sender)
        if msg.confirmation > 0 and last is not None and last[0] == args:
            # A retry of the command just executed: answer the same, do not execute twice.
            return [self._ack(msg.command, last[1], sender)]
        result, text = self.inject_failure(*args, now_s=now_s)
        self._last_command[sender] = (args, result)
        if result == mav.MAV_RESULT_ACCEPTED:
            self._fault_notice(compare=True)
        severity = mav.MAV_SEVERITY_INFO if result == mav.MAV_RESULT_ACCEPTED else mav.MAV_SEVERITY_WARNING
        return [self._ack(msg.command, result, sender), *self._statustext(severity, text)]

    def _message_interval(self, msg: Any, link: Hashable, sender: tuple[int, int]) -> list[Any]:
        """SET_MESSAGE_INTERVAL (param1 message id, param2 interval µs: -1 off, 0 default) on
        the sender's link, answered by COMMAND_ACK; GET_MESSAGE_INTERVAL (param1 message id),
        answered by MESSAGE_INTERVAL and COMMAND_ACK. Refusals also get a STATUSTEXT."""
        msg_id = float(msg.param1)
        if msg.command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            iv = self.streams.get(link, msg_id)
            if iv is None:
                return [self._ack(msg.command, mav.MAV_RESULT_DENIED, sender),
                        *self._statustext(mav.MAV_SEVERITY_WARNING, not_streamed(msg_id))]
            return [mav.MAVLink_message_interval_message(int(msg_id), iv),
                    self._ack(msg.command, mav.MAV_RESULT_ACCEPTED, sender)]
        result, text = self.streams.set(link, msg_id, float(msg.param2))
        replies = [self._ack(msg.command, result, sender)]
        if result != mav.MAV_RESULT_ACCEPTED:
            replies += self._statustext(mav.MAV_SEVERITY_WARNING, text)
        return replies

    def _ack(self, command: int, result: int, sender: tuple[int, int]) -> Any:
        return mav.MAVLink_command_ack_message(command, result, 0, 0, sender[0], sender[1])

    def inject_failure(self, unit: float, ftype: float, instance: float, *,
                       now_s: float) -> tuple[int, str]:
        """Execute MAV_CMD_INJECT_FAILURE(unit, type, instance); return (MAV_RESULT, text).

        Servo instance 1 / 2 / 0 = delta_c / delta_l / both, motor instance 0 or 1 = the
        parameter fault. WRONG arms the profile, INTERMITTENT arms it as intermittent, OK
        clears. Arming is all-or-nothing and idempotent: an identical profile already in
        force (onset "when injected") keeps its onset.
        """
        if not all(math.isfinite(v) for v in (unit, ftype, instance)):
            return mav.MAV_RESULT_DENIED, "inject failure: non-finite parameter"
        servo, motor = mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_UNIT_SYSTEM_MOTOR
        kinds = {servo: (mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_WRONG, mav.FAILURE_TYPE_INTERMITTENT),
                 motor: (mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_WRONG)}
        if unit not in kinds or ftype not in kinds[int(unit)]:
            return mav.MAV_RESULT_UNSUPPORTED, f"inject failure: unit {unit:g} type {ftype:g} unsupported"
        valid = (0.0, 1.0, 2.0) if unit == servo else (0.0, 1.0)
        if instance not in valid:
            return mav.MAV_RESULT_DENIED, f"inject failure: invalid instance {instance:g}"
        channels = [-1] if unit == motor else ([0, 1] if instance == 0 else [int(instance) - 1])
        if ftype == mav.FAILURE_TYPE_OK:
            for ch in channels:
                self.armed.pop(ch, None)
            self._rebuild_schedule()
            return mav.MAV_RESULT_ACCEPTED, "fault cleared: " + ", ".join(_CHANNEL[c] for c in channels)
        try:
            specs = [parameter_fault(self.params, now_s) if ch < 0 else
                     actuator_fault(self.params, ch, now_s,
                                    intermittent=ftype == mav.FAILURE_TYPE_INTERMITTENT)
                     for ch in channels]
        except ArmingDenied as exc:
            return mav.MAV_RESULT_DENIED, f"inject failure: {exc}"
        for ch, spec in zip(channels, specs):
            self.armed[ch] = (self._keep_onset(ch, spec, now_s),)
        self._rebuild_schedule()
        parts = []
        for ch in channels:
            spec = self.armed[ch][0]
            end = "" if math.isinf(spec.t1_s) else f"..{spec.t1_s:.3f}"
            parts.append(f"{_CHANNEL[ch]} {spec.kind} t={spec.t0_s:.3f}{end}")
        return mav.MAV_RESULT_ACCEPTED, "fault armed: " + "; ".join(parts)

    def _keep_onset(self, ch: int, spec: FaultSpec, now_s: float) -> FaultSpec:
        old = self.armed.get(ch)
        if old and len(old) == 1 and old[0].t0_s <= now_s < old[0].t1_s:
            same = dataclasses.replace(spec, t0_s=old[0].t0_s)
            start = self.params[f"FLT{ch + 1}_START" if ch >= 0 else "FLT3_START"]
            if start < 0 and same == old[0]:
                return old[0]
        return spec

    def _rebuild_schedule(self) -> None:
        specs = [s for group in self.armed.values() for s in group]
        self._schedule = FaultSchedule([specs], self.config.plant.m) if specs else None
        self._block = None
