"""The ground station's side of the MAVLink link, without I/O (in the manner of h11 and aioquic's
``QuicConnection``): bytes and times in, datagrams to send and typed events out.

    proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(addr,)), now=t0)
    proto.receive_datagram(data, addr, now)      # telemetry in
    proto.handle_timer(now)                      # once a second: heartbeat, link watch, status
    for data, to in proto.datagrams_to_send():   # corrections and heartbeats out
        ...
    for event in proto.events():                 # SampleAnswered, AlarmChanged, StatusReport,
        ...                                      # FaultStateReported
    proto.set_gamma("vehicle1", (1.0, 1.0))       # operator control: a ControlOutcome back

Invariants
----------
* No socket, no clock, no Zenoh: the adapter (:mod:`gcs_service.service.app`) reads the clock,
  moves the bytes and publishes the events; tests drive it in memory.
* Every decision is the per-vehicle :class:`~gcs_service.core.channel.VehicleChannel`'s; this
  class decodes, routes by sysid and encodes.
* Only the configured vehicles' addresses are listened to; any other datagram is counted as
  foreign and otherwise ignored. Corrections go back to the address the sample came from.
* Each sysid is bound to one address (:class:`~gcs_service.core.binding.SysidBindings`): the
  configured one, or the first it was authenticated from. A sample of that sysid from another
  address is dropped and counted (``wrong_address``); frames from two addresses never make one
  sample.
* A vehicle may have a key of its own (``vehicle_codecs``): its frames must verify with that
  key, a frame claiming its sysid that does not is dropped (``wrong_key_frames``), and what is
  sent to it is signed with it. A datagram is decoded with the key of the sysid its first frame
  carries.
* ``datagrams_to_send`` and ``events`` hand over what accumulated since the last call, in
  order; a datagram addressed to ``None`` goes to every configured vehicle.
* Operator control (``set_ftc_enabled``, ``set_gamma``, ``acknowledge``) names a vehicle; the
  channel validates and applies. A request for a vehicle known by name but not heard from yet
  is kept and applied to its channel at its first sample (``pending`` in the outcome); an
  acknowledgement needs a raised alarm, so it needs the channel.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.fault_state import MSG_ID as FAULT_STATE_ID
from ftc_common.mavlink.fault_state import FaultState, read_fault_state
from ftc_common.mavlink.telemetry import telemetry_messages
from ftc_common.model.gains import GainSet

from ftc_common.errors import LinkError
from gcs_service.core.binding import SysidBindings
from gcs_service.core.channel import (OUTPUT_NAMES, Y_ABS_MAX, AlarmEvent, StepOutcome,
                                      TelemetrySample, VehicleChannel)
from gcs_service.core.ftc import FtcCore
from gcs_service.core.predictor import PredictorModel, predictor_model
from gcs_service.core.delay_schedule import certified_law
from gcs_service.core.reorder import HOLD_S, ReorderBuffer
from gcs_service.core.control import ControlRefused, certified_gammas, check_gamma
from gcs_service.core.detector import DetectorSamples, detector_for
from gcs_service.service.telemetry_map import MappedAssembler, interval_request
from gcs_service.service.mavlink_adapter import (GCS_COMPID, GCS_SYSID, NON_FINITE,
                                                 VEHICLE_COMPID, SampleAssembler,
                                                 encode_correction, encode_correction_values,
                                                 encode_heartbeat, raw_telemetry)

Address = tuple[str, int]
MAX_CHANNELS = 256
"""Vehicles one protocol serves at most: one per sysid, 0..255."""


@dataclass(frozen=True, slots=True)
class GcsSettings:
    """What the protocol needs to know of its deployment (the service's options, less I/O)."""

    vehicles: tuple[Address, ...] = ()
    """The vehicles' addresses: the only ones listened to, heartbeats go to each."""
    gamma: tuple[float, ...] | None = None
    """Per-input Gamma; None uses the configuration's ftc.gamma."""
    enabled: bool = True
    """False: monitor only, corrections are zero."""
    telemetry_timeout_s: float = 0.5
    sys_id: int = GCS_SYSID
    vehicle_names: dict[int, str] = field(default_factory=dict)
    record_frames: bool = False
    """Emit :class:`FramesReceived` for every datagram, for the adapter's recording."""
    bindings: dict[int, Address] = field(default_factory=dict)
    """Sysids pinned to their configured address (each among ``vehicles``)."""
    predictor: bool = True
    """Predict corrections over the measured loop delay (docs/mathematics.md)."""
    predictor_law: str | None = None
    """The predictor's law (:data:`~gcs_service.core.predictor.LAWS`): the fault estimate
    extrapolated along its slope over the delay, or held; None: the configuration's
    ``ftc.predictor_law``. A gain set whose certificate has margins for the held law only
    runs the held one."""
    reorder_hold_s: float = HOLD_S
    """How long a sample that arrives ahead of a missing one waits for it (local clock, s),
    so that a sample the link delivered late still steps in its place
    (:mod:`~gcs_service.core.reorder`); 0: samples step as they come."""
    telemetry: Any = None
    """A :class:`~gcs_service.service.telemetry_map.TelemetryMap`: the vehicle is a real
    autopilot, its samples are read from its standard messages, and the service is monitor
    only (no correction is sent, none can be turned on); None: the simulated vehicle's
    contract (docs/mavlink.md §3)."""


@dataclass(frozen=True, slots=True)
class SampleAnswered:
    """A vehicle's sample went through its channel (the correction, if any, is queued)."""

    vehicle: str
    output: StepOutcome
    sample: TelemetrySample | None = None
    """The sample answered: y and the input the vehicle applied (for recording and viewing)."""


@dataclass(frozen=True, slots=True)
class FaultStateReported:
    """A vehicle's fault state (DEBUG_FLOAT_ARRAY ``FTC_FAULTS``, docs/mavlink.md §3), from
    the address its samples come from."""

    vehicle: str
    state: FaultState


@dataclass(frozen=True, slots=True)
class AlarmChanged:
    """A fault or link alarm was raised or cleared."""

    vehicle: str
    alarm: AlarmEvent


@dataclass(frozen=True, slots=True)
class StatusReport:
    """A vehicle's status document (``ftc.status/1`` without the bus's own block)."""

    vehicle: str
    document: dict[str, Any]


@dataclass(frozen=True, slots=True)
class FramesReceived:
    """The accepted frames of one datagram, in order (only with ``record_frames``)."""

    frames: list[bytes]


@dataclass(frozen=True, slots=True)
class SamplesAnswered:
    """The samples one batched step answered (:meth:`GcsProtocol.receive_datagrams`): row j
    is vehicle ``vehicles[j]``'s sample at ``t_s[j]``, in arrays rather than one object per
    sample (its correction is queued unless hot standby withholds it)."""

    vehicles: tuple[str, ...]
    t_s: np.ndarray
    """(B,) sample times (s)."""
    u_add: np.ndarray
    """(B, m) the corrections."""
    e_y: np.ndarray
    """(B, p) the output residuals."""
    statistic: np.ndarray
    """(B,) the detector statistics."""
    y: np.ndarray
    """(B, p) the outputs the vehicles reported."""
    u_mean: np.ndarray
    """(B, m) the mean commanded inputs they reported."""
    u_add_applied: np.ndarray
    """(B, m) the u_add they report having applied."""


Event = (SampleAnswered | SamplesAnswered | AlarmChanged | StatusReport | FramesReceived
         | FaultStateReported)

# Unit of every numeric field of a status document the protocol writes ("1": a count or a
# dimensionless value; for an object of counts, each count). ``sys_id`` is an identifier.
STATUS_UNITS = {"uptime_s": "s", "threshold": "1", "samples": "1", "corrections": "1",
                "rejected": "1", "resets": "1", "gaps_bridged": "1", "mavlink_drops": "1",
                "foreign_datagrams": "1", "incomplete_samples": "1", "non_finite_samples": "1",
                "gamma": "1", "wrong_address": "1", "wrong_address_samples": "1",
                "wrong_key_frames": "1", "delay_ms": "ms", "delay_samples": "1",
                "delay_max_ms": "ms", "jitter_ms": "ms", "applied_age_ms": "ms",
                "loss_down": "1", "loss_up": "1", "vehicle_rejected": "1",
                "vehicle_stale": "1", "delay_margin_ms": "ms", "watchdog_ms": "ms",
                "unknown_sysid_samples": "1", "samples_held": "1",
                "samples_reordered": "1"}
_WDOG = "SIM_WDOG_MS"
WATCHDOG_REREAD = 10
"""Timer ticks (s) between reads of a vehicle's SIM_WDOG_MS once it is known."""
_DEFAULT_NAME = re.compile(r"vehicle([1-9][0-9]{0,2})")


@dataclass(frozen=True, slots=True)
class ControlOutcome:
    """The answer to one operator request, accepted or refused, with the vehicle's state."""

    vehicle: str
    action: str
    """"ftc" (on/off), "gamma" or "ack"."""
    accepted: bool
    reason: str | None
    """Why it was refused (one line); None when accepted."""
    ftc_enabled: bool | None
    gamma: tuple[float, ...] | None
    acknowledged: tuple[str, ...] = ()
    """Alarm kinds this request acknowledged."""
    pending: bool = False
    """The vehicle has not been heard from: applied to its channel at its first sample."""
    t_s: float | None = None
    """The vehicle's last sample time (s), None before its first."""

    def as_dict(self) -> dict[str, Any]:
        return {"action": self.action, "accepted": self.accepted, "reason": self.reason,
                "ftc_enabled": self.ftc_enabled,
                "gamma": None if self.gamma is None else list(self.gamma),
                "acknowledged": list(self.acknowledged), "pending": self.pending,
                "t_s": self.t_s}


class GcsProtocol:
    """The ground station's MAVLink protocol state: codec, sample assembly, one channel per
    vehicle (by sysid), counters.

    Parameters
    ----------
    cfg, gains : the vehicle configuration and the certified gain set.
    settings : see :class:`GcsSettings`.
    codec : the MAVLink codec (its signing configuration decides what is accepted); by
        default an unsigned one with the settings' sysid.
    vehicle_codecs : codecs signing with a vehicle's own key, by its sysid (MAVLink 2 signing
        keys are per link); the others share ``codec``.
    now : the local clock at start (s), for ``uptime_s``.
    """

    def __init__(self, cfg: VehicleConfig, gains: GainSet, settings: GcsSettings, *,
                 codec: MavCodec | None = None, vehicle_codecs: dict[int, MavCodec] | None = None,
                 now: float = 0.0) -> None:
        self.cfg, self.gains, self.settings = cfg, gains, settings
        self.codec = codec if codec is not None else MavCodec(system_id=settings.sys_id,
                                                              component_id=GCS_COMPID)
        self.vehicle_codecs = dict(vehicle_codecs or {})
        self.bindings = SysidBindings(settings.bindings, settings.telemetry_timeout_s)
        self.wrong_key_frames = 0
        """Frames claiming a sysid that has its own key, not verified with it."""
        self.mapped = settings.telemetry
        """The real autopilot's telemetry map (monitor only), or None."""
        self.assembler: Any = (SampleAssembler() if self.mapped is None
                               else MappedAssembler(self.mapped))
        self._enabled = settings.enabled and self.mapped is None
        """Whether a vehicle's corrections start on (a real autopilot's never do)."""
        self._last_tick: float | None = None
        self._model: PredictorModel | None = None
        self.channels: dict[int, VehicleChannel] = {}
        self.address_of: dict[int, Address] = {}
        self.vehicles = frozenset(settings.vehicles)
        """The addresses listened to; an adapter whose link resolves names sets its own."""
        self.foreign_datagrams = 0
        self.record_frames = settings.record_frames
        """Emit FramesReceived; an adapter sets it when it attaches or detaches a recording."""
        self.started = now
        self.detector = detector_for(cfg, gains)
        g = cfg.ftc.gamma if settings.gamma is None else np.asarray(settings.gamma, float)
        self.gamma = np.broadcast_to(np.asarray(g, float), (cfg.plant.m,)).copy()
        self.certified_gammas = certified_gammas(gains.certificate, cfg.plant.m)
        self._pending: dict[str, dict[str, Any]] = {}   # control for vehicles not heard yet
        self._prepared: dict[int, VehicleChannel] = {}  # built before heard (prepare_channels)
        self._rows = 0                                  # rows of the batched core taken
        self._confirmed_link_alarms: set[str] = set()   # names whose link alarm is still open
        self._out: list[tuple[bytes, Address | None]] = []
        self._events: list[Event] = []
        self.may_correct: Callable[[int], bool] | None = None
        """Whether a sysid's corrections are sent (hot standby: only the vehicles this
        instance owns, :mod:`gcs_service.service.standby`); None: every vehicle's. The
        channel steps either way: a standby's observer stays warm."""
        self._ticks = 0
        # Every channel's core is a row of this one, so that the vehicles whose samples are
        # ready together step in one product (receive_datagrams); alone, a row steps as an
        # N = 1 core, with the same arithmetic as a core of its own.
        self._core = FtcCore(cfg.plant, gains, self.gamma, cfg.rates.dt_s, cfg.ftc.u_add_limit,
                             enabled=self._enabled, batch=MAX_CHANNELS, y_abs_max=Y_ABS_MAX)
        n, p = cfg.plant.n, cfg.plant.p
        self._ey_cols = slice(2 * n, 2 * n + p)   # e_y in the core's output row
        self._detector = DetectorSamples.of(self.detector, cfg.rates.dt_s,
                                            cfg.plant.p).detector(MAX_CHANNELS)
        self.unknown_sysid_samples = 0
        """Samples of a sysid not pinned, from an address pinned to other sysids, dropped."""
        self._pinned_addrs = frozenset(settings.bindings.values())
        if settings.reorder_hold_s < 0 or settings.reorder_hold_s != settings.reorder_hold_s:
            raise ValueError(f"reorder hold: expected >= 0 s, got {settings.reorder_hold_s!r}")
        self._hold_s = settings.reorder_hold_s
        self._reorder: dict[int, ReorderBuffer[tuple[TelemetrySample, Address]]] = {}
        """Per sysid, the samples held for an earlier one (:meth:`_answer`); a buffer is kept
        once made, for its counters."""
        self._holding: set[int] = set()
        """The sysids whose buffer holds a sample now."""

    # ------------------------------------------------------------------ what goes out

    def datagrams_to_send(self) -> list[tuple[bytes, Address | None]]:
        """The datagrams queued since the last call, with their destination (None: every
        configured vehicle)."""
        out, self._out = self._out, []
        return out

    def events(self) -> list[Event]:
        """The events since the last call, in order."""
        ev, self._events = self._events, []
        return ev

    def vehicle_name(self, sys_id: int) -> str:
        return self.settings.vehicle_names.get(sys_id, f"vehicle{sys_id}")

    # ------------------------------------------------------------------ what comes in

    def codec_of(self, sys_id: int) -> MavCodec:
        """The codec that verifies ``sys_id``'s frames and signs what is sent to it."""
        return self.vehicle_codecs.get(sys_id, self.codec)

    def receive_datagrams(self, datagrams: Sequence[tuple[bytes, Address]], now: float) -> None:
        """Every datagram that was ready at one wake-up, received at local time ``now`` (s).

        The same decisions as :meth:`receive_datagram` on each in turn, with the hot path
        batched: a datagram that is one whole sample is decoded without building messages,
        and the samples that are one ordinary step of their vehicle's channel
        (:meth:`VehicleChannel.plain`) step in one core call; each then goes through its
        channel (:meth:`VehicleChannel.stepped`), and one :class:`SamplesAnswered` carries
        them. A vehicle's second sample in the same wake-up steps after its first. Anything
        else (a first sample, a gap, another message, a partial sample) takes the path of
        :meth:`receive_datagram`.
        """
        if self._holding:
            self.release_due(now)
        batch = _Batch()
        own = self.vehicle_codecs
        for data, addr in datagrams:
            if addr not in self.vehicles:
                self.foreign_datagrams += 1
                continue
            codec = self._codec_for(data)
            raw = None if self.assembler.pending else codec.decode_raw(data)
            if raw is None:
                self._flush_batch(batch, now)
                self._receive_frames(self._decode(codec, data), addr, now)
                continue
            if own:
                kept = [f for f in raw if own.get(f[0][7], self.codec) is codec]
                self.wrong_key_frames += len(raw) - len(kept)
                raw = kept
            if self.record_frames:
                self._events.append(FramesReceived([f[2] for f in raw]))
            tel = raw_telemetry(raw)
            if tel is None:
                self._flush_batch(batch, now)
                self._receive_frames(codec.frames_of(data, raw), addr, now, recorded=True)
                continue
            if tel == NON_FINITE:
                self.assembler.counters.non_finite += 1
                continue
            assert not isinstance(tel, int)
            self.assembler.counters.samples += 1
            sys_id, t_us = tel[0], tel[1]
            ch = self._channel_for(sys_id, addr, now)
            if ch is None:
                continue
            if sys_id in batch.sysids:
                self._flush_batch(batch, now)   # its earlier sample steps first
            if ch.plain(t_us) and sys_id not in self._holding:
                batch.add(ch, addr, t_us, tel[2:5], tel[5:7], tel[7:9], tel[9:12])
                continue
            self._answer(ch, TelemetrySample(sys_id, t_us, np.array(tel[2:5]),
                                             np.array(tel[5:7]), np.array(tel[7:9]),
                                             age_ms=tel[9], rejected=tel[10], stale=tel[11]),
                         addr, now)
        self._flush_batch(batch, now)

    def _flush_batch(self, b: _Batch, now: float) -> None:
        """Step the batched samples in one core call, then each through its channel."""
        B = len(b.channels)
        if B == 0:
            return
        core = self._core
        t_us = b.t_us
        ey = self._ey_cols
        stat_rows: list[float | None]
        if B == 1:
            # One vehicle: its row steps as an N = 1 core (and detector), exactly as a core
            # of its own.
            ch = b.channels[0]
            try:
                ch.core.step(t_us[0] * 1e-6, np.array(b.y[0]), np.array(b.u[0]))
                rejected = [False]
            except LinkError:
                rejected = [True]
            stat_rows = [None]
        else:
            rows = np.array(b.rows, dtype=np.intp)
            mask = core.step(np.array(t_us, dtype=float) * 1e-6, np.array(b.y),
                             np.array(b.u), rows=rows)
            rejected = mask.tolist()
            stat_rows = [None] * B
            rows_ok = rows[~mask] if mask.any() else rows
            if rows_ok.shape[0]:
                stats_ok = self._detector.step_rows(rows_ok, core._o[rows_ok, ey]).tolist()
                it = iter(stats_ok)
                stat_rows = [None if r else next(it) for r in rejected]
        names, good, stats, sent = [], [], [], []
        gate = self.may_correct
        for j, ch in enumerate(b.channels):
            if rejected[j]:
                ch.rejected_by_core()
                continue
            age_ms, n_rejected, n_stale = b.link[j]
            events, stat = ch.stepped(t_us[j], b.y[j], now, stat_rows[j], age_ms=age_ms,
                                      rejected=n_rejected, stale=n_stale)
            sys_id = ch.sys_id
            u = ch.u_sent.tolist()        # the core's u_add, or the predictor's
            if gate is None or gate(sys_id):
                self._out.append((encode_correction_values(self.codec_of(sys_id), sys_id,
                                                           t_us[j], u), b.addrs[j]))
            name = self.vehicle_name(sys_id)
            for ev in events:
                self._events.append(AlarmChanged(name, ev))
            names.append(name)
            good.append(j)
            stats.append(stat)
            sent.append(u)
        if good:
            rows_g = np.array([b.rows[j] for j in good], dtype=np.intp)
            self._events.append(SamplesAnswered(
                tuple(names), np.array([t_us[j] for j in good], dtype=float) * 1e-6,
                np.array(sent), core._o[rows_g, ey], np.array(stats),
                np.array([b.y[j] for j in good]), np.array([b.u[j] for j in good]),
                np.array([b.applied[j] for j in good])))
        b.clear()

    def _codec_for(self, data: bytes) -> MavCodec:
        """The codec that verifies a datagram: chosen by the sysid of its first frame (a
        vehicle sends its own frames only); frames of other sysids must then verify with it
        too (:meth:`_decode`)."""
        own = self.vehicle_codecs
        if own and len(data) > 5 and data[0] == 0xFD:
            return own.get(data[5], self.codec)
        return self.codec

    def _channel_for(self, sys_id: int, addr: Address, now: float) -> VehicleChannel | None:
        """The channel a sample of ``sys_id`` from ``addr`` goes to, or None if it may not be
        used (:meth:`_admit_sysid`); the sysid's address is then ``addr``."""
        if not self._admit_sysid(sys_id, addr, now):
            return None                   # bound to another address, or unknown there
        ch = self._channel(sys_id)
        if ch is not None:
            self.address_of[sys_id] = addr
        return ch

    def _decode(self, codec: MavCodec, data: bytes) -> list[Any]:
        frames = codec.decode(data)
        own = self.vehicle_codecs
        if own:
            kept = [f for f in frames if own.get(f.sys_id, self.codec) is codec]
            self.wrong_key_frames += len(frames) - len(kept)
            frames = kept
        return frames

    def _admit_sysid(self, sys_id: int, addr: Address, now: float) -> bool:
        """Whether a sample of ``sys_id`` from ``addr`` may be used: refused if the sysid is
        bound to another address (:class:`SysidBindings`), or if ``addr`` is the pinned
        address of other sysids only (an address pinned to a vehicle speaks for it alone;
        counted as ``unknown_sysid_samples``)."""
        if addr in self._pinned_addrs and sys_id not in self.settings.bindings:
            self.unknown_sysid_samples += 1
            return False
        return self.bindings.accept(sys_id, addr, now, proven=sys_id in self.vehicle_codecs)

    def _channel(self, sys_id: int) -> VehicleChannel | None:
        ch = self.channels.get(sys_id)
        if ch is None:
            if sys_id not in self._prepared and self._rows >= MAX_CHANNELS:
                return None                            # cannot happen: sysids are 8 bits
            ch = self.channels[sys_id] = self._new_channel(sys_id)
        return ch

    def _receive_frames(self, frames: list[Any], addr: Address, now: float,
                        recorded: bool = False) -> None:
        """The accepted frames of one datagram: recorded, assembled, each sample answered."""
        if self.record_frames and not recorded:
            self._events.append(FramesReceived([frame.raw for frame in frames]))
        for frame in frames:
            if frame.msg_id == FAULT_STATE_ID and self.address_of.get(frame.sys_id) == addr:
                state = read_fault_state(frame.msg)
                if state is not None:
                    self._events.append(FaultStateReported(self.vehicle_name(frame.sys_id),
                                                           state))
        self._param_values(frames, addr)
        for sample in self.assembler.feed_datagram(frames, addr, now):
            ch = self._channel_for(sample.sys_id, addr, now)
            if ch is not None:
                self._answer(ch, sample, addr, now)

    def _answer(self, ch: VehicleChannel, sample: TelemetrySample, addr: Address,
                now: float) -> None:
        """Step a sample through its channel and queue what answers it; or hold it, if it
        arrived ahead of a missing one (:mod:`~gcs_service.core.reorder`), until that one comes
        or the hold ends. Held samples of the vehicle that can step then follow, in order."""
        sys_id, t_us = sample.sys_id, sample.t_us
        if self._hold_s > 0 and self.mapped is None:
            buf = self._reorder.get(sys_id)
            if buf is not None and len(buf) and t_us < (buf.head_t_us or 0) and \
                    (ch.plain(t_us) or ch.would_bridge(t_us)):
                buf.recovered += 1            # late, and in time: it steps in its place
            if ch.would_bridge(t_us):
                if buf is None:
                    buf = self._reorder[sys_id] = ReorderBuffer(self._hold_s)
                if not buf.hold(t_us, (sample, addr), now):
                    ch.counters.rejected["out_of_order"] += 1   # a time already held
                    return
                self._holding.add(sys_id)
                self._release(ch, buf, now)   # over its limit, the earliest goes now
                return
            if buf is not None and len(buf):
                self._step(ch, sample, addr, now)
                self._release(ch, buf, now)
                return
        self._step(ch, sample, addr, now)

    def _release(self, ch: VehicleChannel, buf: ReorderBuffer[tuple[TelemetrySample, Address]],
                 now: float) -> None:
        """Step the vehicle's held samples that no longer skip one, or whose hold is over."""
        while len(buf):
            head = buf.head_t_us
            assert head is not None
            if ch.would_bridge(head) and not buf.head_due(now):
                break
            sample, addr = buf.pop()
            self._step(ch, sample, addr, now)
        if not len(buf):
            self._holding.discard(ch.sys_id)

    def release_due(self, now: float) -> None:
        """Step the held samples whose hold has ended at local time ``now`` (s), bridging what
        is still missing before them. Every call that passes ``now`` does this first; an
        adapter calls it at :meth:`next_deadline` when nothing else comes."""
        for sys_id in sorted(self._holding):
            ch = self.channels.get(sys_id)
            buf = self._reorder[sys_id]
            if ch is not None and buf.head_due(now):
                self._release(ch, buf, now)

    @property
    def holding(self) -> bool:
        """Whether a sample is held for an earlier one (:meth:`next_deadline` is then set)."""
        return bool(self._holding)

    def next_deadline(self) -> float | None:
        """The local time (s) at which a held sample must step, None when none is held."""
        ds = [d for s in self._holding if (d := self._reorder[s].deadline) is not None]
        return min(ds) if ds else None

    def _step(self, ch: VehicleChannel, sample: TelemetrySample, addr: Address,
              now: float) -> None:
        out = ch.on_sample(sample, now)
        if out is None:
            return
        sys_id = sample.sys_id
        gate = self.may_correct
        if out.correction is not None and (gate is None or gate(sys_id)) and \
                self.mapped is None:
            self._out.append((encode_correction(self.codec_of(sys_id), out.correction), addr))
        name = self.vehicle_name(sys_id)
        for ev in out.events:
            self._events.append(AlarmChanged(name, ev))
        self._events.append(SampleAnswered(name, out, sample))

    def receive_datagram(self, data: bytes, addr: Address, now: float) -> None:
        """One datagram from ``addr``, received at local time ``now`` (s)."""
        if self._holding:
            self.release_due(now)
        if addr not in self.vehicles:
            self.foreign_datagrams += 1
            return
        codec = self._codec_for(data)
        self._receive_frames(self._decode(codec, data), addr, now)

    def handle_timer(self, now: float, part: int = 0, parts: int = 1) -> None:
        """Once a second: a heartbeat to every vehicle, link supervision, a status per vehicle.

        With ``parts`` > 1 the second is served in that many calls, ``part`` = 0 .. parts - 1
        in turn: each serves the vehicles whose system id is ``part`` modulo ``parts`` (and
        the configured addresses of that rank), and part 0 also what is not per vehicle. So a
        fleet's heartbeats, watchdog reads and status documents are spread over the second
        instead of holding the event loop at once (100 vehicles in one call: 9 to 16 ms on
        the machine of docs/performance.md, every sample arriving meanwhile waiting). Every vehicle is
        still served once per cycle of ``parts`` calls."""
        if not 0 <= part < parts:
            raise ValueError(f"handle_timer: part {part} of {parts}")
        if self._holding:
            self.release_due(now)
        first = part == 0
        if first:
            self.bindings.release_stale(now)
        self._out.extend(self._heartbeats(part, parts))
        if self.mapped is None:
            self._out.extend(self._watchdog_reads(part, parts))
        elif first:
            self._out.extend(self._stream_requests(now))
        for sys_id, ch in self._channel_slice(part, parts):
            for ev in ch.on_tick(now):
                self._events.append(AlarmChanged(self.vehicle_name(sys_id), ev))
        self.report_status(now, part, parts)

    def _channel_slice(self, part: int, parts: int) -> list[tuple[int, VehicleChannel]]:
        """The channels of the vehicles whose system id is ``part`` modulo ``parts`` (all of
        them for one part), as a list: a copy, so that the table may change while it is served."""
        return [(s, ch) for s, ch in self.channels.items() if s % parts == part]

    def report_status(self, now: float, part: int = 0, parts: int = 1) -> None:
        """A :class:`StatusReport` per vehicle heard from (of those whose system id is
        ``part`` modulo ``parts``): once a second from :meth:`handle_timer`, and once more
        for all when the service stops, so that every recording and subscriber ends with
        each vehicle's final counters however short the run."""
        drops = self.drop_counts()
        for sys_id, ch in self._channel_slice(part, parts):
            name = self.vehicle_name(sys_id)
            st = ch.status()
            st.update({"t_s": ch.last_t_s or 0.0, "uptime_s": now - self.started,
                       "mavlink_drops": drops,
                       "foreign_datagrams": self.foreign_datagrams,
                       "wrong_address": self.bindings.refused.get(sys_id, 0),
                       "wrong_address_samples": self.bindings.refused_total,
                       "wrong_key_frames": self.wrong_key_frames,
                       "unknown_sysid_samples": self.unknown_sysid_samples,
                       "samples_held": 0 if (buf := self._reorder.get(sys_id)) is None
                       else buf.held,
                       "samples_reordered": 0 if buf is None else buf.recovered,
                       "incomplete_samples": self.assembler.counters.incomplete_dropped,
                       "non_finite_samples": self.assembler.counters.non_finite,
                       "signing": self.codec_of(sys_id).signing_active,
                       "own_key": sys_id in self.vehicle_codecs,
                       "gain_set": self.gains.name, "units": dict(STATUS_UNITS)})
            self._events.append(StatusReport(name, st))

    def _watchdog_reads(self, part: int = 0, parts: int = 1) -> list[tuple[bytes, Address | None]]:
        """A PARAM_REQUEST_READ of SIM_WDOG_MS, in a datagram of its own (one frame per
        datagram, as every recording expects), to each vehicle heard from whose value is due
        (of those whose system id is ``part`` modulo ``parts``). The service reads that
        safety limit and never writes it."""
        out: list[tuple[bytes, Address | None]] = []
        if part == 0:
            self._ticks += 1
        for sys_id, ch in self._channel_slice(part, parts):
            addr = self.address_of.get(sys_id)
            # Read until known, then every WATCHDOG_REREAD ticks and every tick while its
            # alarm is raised: a PARAM_SET's broadcast echo may have been lost on the link.
            due = (ch.watchdog_ms is None or ch.watchdog_alarm is not None
                   or self._ticks % WATCHDOG_REREAD == 0)
            if due and addr is not None:
                codec = self.codec_of(sys_id)
                out.append((codec.encode(codec.mav.param_request_read_encode(
                    sys_id, VEHICLE_COMPID, _WDOG.encode(), -1)), addr))
        return out

    def _stream_requests(self, now: float) -> list[tuple[bytes, Address | None]]:
        """A real autopilot: MAV_CMD_SET_MESSAGE_INTERVAL at the gain set's rate for every
        mapped message that arrived from a vehicle's address at under 80 % of that rate
        since the last tick (none yet included), one frame per datagram. An autopilot that
        honours the request stops being asked; one that cannot (a rate above its own) is
        asked again each tick, at one datagram per message per second."""
        last, self._last_tick = self._last_tick, now
        received = self.assembler.take_received()
        if last is None or now - last <= 0.0:
            return []
        rate = 1.0 / self.cfg.rates.dt_s
        want = 0.8 * rate * (now - last)
        mapping = self.mapped
        out: list[tuple[bytes, Address | None]] = []
        for (sys_id, addr), counts in sorted(received.items(), key=lambda kv: kv[0][0]):
            codec = self.codec_of(sys_id)
            for name, msg_id in zip(mapping.messages, mapping.message_ids()):
                if counts.get(name, 0) < want:
                    out.append((interval_request(codec, sys_id, mapping.component, msg_id,
                                                 rate), addr))
        return out

    def _param_values(self, frames: Sequence[Any], addr: Address) -> None:
        """SIM_WDOG_MS in a PARAM_VALUE (our read's answer, or the broadcast echo of anyone's
        PARAM_SET) from a vehicle's bound address: its channel's watchdog."""
        for frame in frames:
            if frame.name != "PARAM_VALUE" or frame.msg.param_id != _WDOG:
                continue
            ch = self.channels.get(frame.sys_id)
            value = float(frame.msg.param_value)
            if ch is not None and self.address_of.get(frame.sys_id) == addr and \
                    0.0 < value < 1e7:
                ch.watchdog_ms = value

    def drop_counts(self) -> dict[str, int]:
        """The drop counters of every codec, summed by reason."""
        total = self.codec.counters.as_dict()
        for codec in self.vehicle_codecs.values():
            for k, n in codec.counters.as_dict().items():
                total[k] = total.get(k, 0) + n
        return total

    def _heartbeats(self, part: int = 0, parts: int = 1) -> list[tuple[bytes, Address | None]]:
        """One HEARTBEAT for every vehicle (None: all of them), signed with the key each
        verifies: the key of the sysid bound to its address; for an address not bound yet, the
        shared key and every key of a vehicle not bound yet (whichever vehicle is there finds
        the one it can verify, and learns the service from it). With ``parts`` > 1: the
        configured addresses of rank ``part`` modulo ``parts`` in sorted order, each sent to
        its own address."""
        own = self.vehicle_codecs
        if not own:
            if parts == 1:
                return [(encode_heartbeat(self.codec), None)]
            beat = encode_heartbeat(self.codec)
            return [(beat, a) for i, a in enumerate(sorted(self.vehicles)) if i % parts == part]
        unbound = [c for s, c in own.items() if self.bindings.address(s) is None]
        out: list[tuple[bytes, Address | None]] = []
        for i, addr in enumerate(sorted(self.vehicles)):
            if i % parts != part:
                continue
            sysids = self.bindings.sysids_at(addr)
            codecs = [self.codec, *unbound] if not sysids else []
            for s in sysids:
                c = own.get(s, self.codec)
                if c not in codecs:
                    codecs.append(c)
            out += [(encode_heartbeat(c), addr) for c in codecs]
        return out

    # ------------------------------------------------------------------ operator control

    def set_ftc_enabled(self, vehicle: str, enabled: bool) -> ControlOutcome:
        """Turn one vehicle's correction on or off (off: zero corrections from now on)."""
        if enabled and self.mapped is not None:
            return self._outcome(vehicle, "ftc", self._channel_named(vehicle),
                                 f"ftc: {self.mapped.autopilot} (--telemetry-map) takes no "
                                 "corrections; the service is monitor only")
        return self._control(vehicle, "ftc", lambda ch: ch.set_ftc_enabled(enabled),
                             lambda: self._pend(vehicle, "enabled", _bool(enabled)))

    def set_gamma(self, vehicle: str, gamma: Sequence[float] | float) -> ControlOutcome:
        """Use another Gamma for one vehicle; refused unless the certificate covers it."""
        m = self.cfg.plant.m
        return self._control(vehicle, "gamma", lambda ch: ch.set_gamma(gamma),
                             lambda: self._pend(vehicle, "gamma", check_gamma(
                                 gamma, self.certified_gammas, m, self.gains.name)))

    def acknowledge(self, vehicle: str, kind: str | None = None) -> ControlOutcome:
        """Acknowledge a raised alarm of one vehicle (``kind`` None: every raised one)."""
        acked: list[tuple[str, ...]] = []

        def no_channel() -> None:
            raise ControlRefused(f"acknowledge: no raised alarm on vehicle {vehicle!r} "
                                 "(not heard from since the service started)")

        return self._control(vehicle, "ack", lambda ch: acked.append(ch.acknowledge(kind)),
                             no_channel, acked)

    def _control(self, vehicle: str, action: str, apply: Any, pend: Any,
                 acked: list[tuple[str, ...]] | None = None) -> ControlOutcome:
        ch = self._channel_named(vehicle)
        try:
            if ch is None:
                self._sys_id_of(vehicle)          # refuses a name no vehicle can have
                pend()
            else:
                apply(ch)
        except ControlRefused as exc:
            return self._outcome(vehicle, action, ch, str(exc))
        return self._outcome(vehicle, action, ch, None, acked[0] if acked else ())

    def _outcome(self, vehicle: str, action: str, ch: VehicleChannel | None, reason: str | None,
                 acknowledged: tuple[str, ...] = ()) -> ControlOutcome:
        if ch is not None:
            return ControlOutcome(vehicle, action, reason is None, reason, ch.ftc_enabled,
                                  ch.gamma, acknowledged, False, ch.last_t_s)
        pending = self._pending.get(vehicle, {})
        gamma = pending.get("gamma", tuple(self.gamma.tolist()))
        known = vehicle in self._pending or reason is None
        return ControlOutcome(vehicle, action, reason is None, reason,
                              pending.get("enabled", self._enabled), tuple(gamma),
                              acknowledged, known, None)

    def _pend(self, vehicle: str, key: str, value: Any) -> None:
        self._pending.setdefault(vehicle, {})[key] = value

    def _channel_named(self, vehicle: str) -> VehicleChannel | None:
        for sys_id, ch in list(self.channels.items()):   # also read from Zenoh's threads
            if self.vehicle_name(sys_id) == vehicle:
                return ch
        return None

    def _sys_id_of(self, vehicle: str) -> int:
        for sys_id, name in self.settings.vehicle_names.items():
            if name == vehicle:
                return sys_id
        m = _DEFAULT_NAME.fullmatch(vehicle)
        if m is not None and int(m.group(1)) <= 255 and \
                int(m.group(1)) not in self.settings.vehicle_names:
            return int(m.group(1))
        raise ControlRefused(f"unknown vehicle {vehicle!r}")

    # ------------------------------------------------------------------ restart

    def resume_alarms(self, open_alarms: Iterable[Mapping[str, Any]]) -> None:
        """Close or confirm the alarms a previous run left raised (from its durable log).

        The service knows nothing of a vehicle before its first sample. A fault alarm is
        closed (``reason: "restart"``): the detector raises it again, after its warm-up, if the
        fault is still there. A link alarm is confirmed (raised again, ``reason: "restart"``):
        nothing has been heard since, and it clears with the vehicle's first sample. A reader
        that follows only the alarm stream thus ends in the true state.
        """
        for doc in open_alarms:
            name, kind = str(doc.get("vehicle")), doc.get("kind")
            t_s = doc.get("t_s")
            t_s = float(t_s) if isinstance(t_s, int | float) else 0.0
            threshold = doc.get("threshold")
            threshold = float(threshold) if isinstance(threshold, int | float) else None
            if kind == "fault":
                ev = AlarmEvent("clear", "fault", t_s, None, threshold, reason="restart")
            elif kind == "link":
                ev = AlarmEvent("raise", "link", t_s, None, self.settings.telemetry_timeout_s,
                                reason="restart")
                self._confirmed_link_alarms.add(name)
                ch = self._channel_named(name)
                if ch is not None:
                    ch.confirm_link_alarm()
            else:
                continue
            self._events.append(AlarmChanged(name, ev))

    # ------------------------------------------------------------------ helpers

    def prepare_channels(self) -> int:
        """Build the channels of the vehicles pinned to their address (``bindings``) now,
        before any is heard; returns how many were built.

        A channel costs about 0.2 ms to build (observer rows, detector, link estimate,
        predictor state). Built at its vehicle's first sample, a fleet that starts together
        pays for all of them in one turn of the event loop: 100 vehicles held it for about
        20 ms, and the samples that queued meanwhile were late for the next 0.15 s. A
        prepared channel is taken at its vehicle's first sample, and only then counts as
        heard (status, alarms); until then nothing of it is visible."""
        built = 0
        for sys_id in sorted(self.settings.bindings):
            if sys_id not in self.channels and sys_id not in self._prepared:
                self._prepared[sys_id] = self._make_channel(sys_id, self.gamma, self._enabled,
                                                            row=self._take_row())
                built += 1
        return built

    def _take_row(self) -> int:
        """The next free row of the batched core and detector (rows are never given back)."""
        row, self._rows = self._rows, self._rows + 1
        return row

    def _new_channel(self, sys_id: int) -> VehicleChannel:
        name = self.vehicle_name(sys_id)
        pending = self._pending.pop(name, {})
        gamma = pending.get("gamma")
        ch = self._prepared.pop(sys_id, None)
        if ch is None or "gamma" in pending or "enabled" in pending:
            # Not prepared, or the operator chose for it before it was heard: built now with
            # that choice (on the prepared channel's row, if it had one).
            row = self._take_row() if ch is None else ch.core._r  # type: ignore[attr-defined]
            ch = self._make_channel(sys_id, self.gamma if gamma is None else np.asarray(gamma),
                                    pending.get("enabled", self._enabled), row=row)
        if gamma is not None:
            ch.gamma_schedule = False          # the operator's Gamma holds whatever the delay
        if name in self._confirmed_link_alarms:
            self._confirmed_link_alarms.discard(name)
            ch.confirm_link_alarm()
        return ch

    def _make_channel(self, sys_id: int, gamma: Any, enabled: bool, *,
                      row: int | None = None) -> VehicleChannel:
        return VehicleChannel(sys_id, self.cfg.plant, self.gains, self.detector, gamma,
                              self.cfg.rates.dt_s, self.cfg.ftc.u_add_limit, enabled=enabled,
                              telemetry_timeout_s=self.settings.telemetry_timeout_s,
                              rates=self.cfg.rates, predictor=self.settings.predictor,
                              gamma_schedule=self.settings.gamma is None,
                              y_abs_max=Y_ABS_MAX,
                              core=None if row is None else self._core.row(row),
                              detector_row=None if row is None else self._detector.row(row),
                              model=self._predictor_model())

    def _predictor_model(self) -> PredictorModel | None:
        """The predictor's model, one for every vehicle (it depends on the configuration
        and the gain set only): solved at the first vehicle, not at each."""
        if not self.settings.predictor:
            return None
        if self._model is None:
            self._model = predictor_model(self.cfg.plant, self.gains, self.cfg.rates,
                                          law=self.predictor_law)
        return self._model

    @property
    def predictor_law(self) -> str:
        """The law the predictor runs: the configured one, or the held law when the gain set's
        certificate has margins for that one only (:func:`~gcs_service.core.delay_schedule.
        certified_law`)."""
        return certified_law(self.gains.certificate, self.configured_predictor_law)

    @property
    def configured_predictor_law(self) -> str:
        """The law asked for: the settings' ``predictor_law``, else the configuration's."""
        return self.settings.predictor_law or self.cfg.ftc.predictor_law

    def warm_up(self, samples: int = 3) -> None:
        """Take a few synthetic samples through throwaway codecs, assembler and channel.

        The first sample otherwise pays for lazy imports, the codec's per-class plans and
        first-call paths in numpy and scipy (20-30 ms here), and a vehicle's first samples
        would miss its correction watchdog. Nothing of the protocol's own state is touched.
        """
        vehicle = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
        gcs = MavCodec(system_id=self.settings.sys_id, component_id=GCS_COMPID)
        asm, ch = SampleAssembler(), self._make_channel(1, self.gamma, self.settings.enabled)
        dt_us = round(self.cfg.rates.dt_s * 1e6)
        for k in range(1, samples + 1):
            messages = telemetry_messages(k * dt_us, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
            datagram = b"".join(vehicle.encode(m) for m in messages)
            for sample in asm.feed_datagram(gcs.decode(datagram)):   # as receive_datagram
                out = ch.on_sample(sample, 0.0)
                if out is not None and out.correction is not None:
                    vehicle.decode(encode_correction(gcs, out.correction))

    def gains_document(self, vehicle: str) -> dict[str, Any]:
        """``ftc.gains/1`` for a vehicle: the gain set, its certificate, this Gamma."""
        doc = self.gains.as_dict()
        doc.pop("detector", None)
        ch = self._channel_named(vehicle)
        gamma = list(ch.gamma) if ch is not None else \
            list(self._pending.get(vehicle, {}).get("gamma", self.gamma.tolist()))
        return {"schema": "ftc.gains/1", "vehicle": vehicle, "gamma": gamma,
                "certified_gamma": [list(g) for g in self.certified_gammas],
                "channels": {"y": list(OUTPUT_NAMES), "u": ["delta_c", "delta_l"]},
                "units": {"t_s": "s", "gamma": "1", "certified_gamma": "1"}, **doc}


class _Batch:
    """The plain samples of one wake-up, waiting for their batched core step."""

    __slots__ = ("addrs", "applied", "channels", "link", "rows", "sysids", "t_us", "u", "y")

    def __init__(self) -> None:
        self.channels: list[VehicleChannel] = []
        self.rows: list[int] = []
        self.addrs: list[Address] = []
        self.t_us: list[int] = []
        self.y: list[tuple[float, ...]] = []
        self.u: list[tuple[float, ...]] = []
        self.applied: list[tuple[float, ...]] = []
        self.link: list[tuple[float, int, int]] = []     # the vehicle's (age_ms, rejected, stale)
        self.sysids: set[int] = set()

    def add(self, ch: VehicleChannel, addr: Address, t_us: int, y: tuple[float, ...],
            u: tuple[float, ...], applied: tuple[float, ...], link: tuple[float, int, int]
            ) -> None:
        self.channels.append(ch)
        self.rows.append(ch.core._r)  # type: ignore[attr-defined]
        self.addrs.append(addr)
        self.t_us.append(t_us)
        self.y.append(y)
        self.u.append(u)
        self.applied.append(applied)
        self.link.append(link)
        self.sysids.add(ch.sys_id)

    def clear(self) -> None:
        for part in (self.channels, self.rows, self.addrs, self.t_us, self.y, self.u,
                     self.applied, self.link):
            part.clear()
        self.sysids.clear()


def _bool(value: Any) -> bool:
    if not isinstance(value, bool):
        raise ControlRefused(f"FTC on/off: expected true or false, got {value!r}")
    return value


def fair_rounds(batch: Sequence[tuple[bytes, Address]],
                first: Iterable[Address] = ()) -> list[list[tuple[bytes, Address]]]:
    """The datagrams of one wake-up in rounds: round r holds the r-th datagram of every address
    that sent more than r, in arrival order; once a round would hold a single address's
    datagrams, the rest of them form the last round. Each address's datagrams keep their order.
    With ``first`` (the addresses vehicles' samples were accepted from), the datagrams of those
    addresses come first, in rounds of their own, and the others' after them.

    A sender that floods one address (a configured one, a hostile peer) then delays a
    vehicle's sample by none of its datagrams, and another unknown address's by at most one
    per round, not by its whole backlog: an adapter that serves the rounds in turn and sends
    what each answered (``Service.handle_datagrams``) answers every vehicle's first sample
    after the first round. With one datagram per address (a fleet's usual wake-up) there is
    one round, the batch itself."""
    if len(batch) < 2:
        return [list(batch)]
    queues: dict[Address, list[tuple[bytes, Address]]] = {}
    for item in batch:
        q = queues.get(item[1])
        if q is None:
            queues[item[1]] = [item]
        else:
            q.append(item)
    known = set(first)
    if known:
        mine = [q for a, q in queues.items() if a in known]
        if 0 < len(mine) < len(queues):
            return _rounds(mine) + _rounds([q for a, q in queues.items() if a not in known])
    if len(queues) == len(batch):
        return [list(batch)]
    return _rounds(list(queues.values()))


def _rounds(live: list[list[tuple[bytes, Address]]]) -> list[list[tuple[bytes, Address]]]:
    """Rounds over per-address queues (in order of first arrival), as :func:`fair_rounds`."""
    rounds: list[list[tuple[bytes, Address]]] = []
    r = 0
    while len(live) > 1:
        rounds.append([q[r] for q in live])
        r += 1
        live = [q for q in live if len(q) > r]
    if live:
        rounds.append(live[0][r:])
    return rounds
