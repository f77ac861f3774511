"""Run the ground-station service: MAVLink telemetry in, corrections out, alarms on Zenoh.

Invariants
----------
* Thin adapter: every decision is made by the sans-I/O
  :class:`~gcs_service.service.protocol.GcsProtocol` (and its per-vehicle channels); this
  module moves bytes, reads the clock, records and publishes.
* It sends only to the vehicles it was configured with (``--vehicle [SYSID=]udpout://...``);
  telemetry from any other address is dropped and counted.
* One ``asyncio.run``; the heartbeat/status task and the receive path live under one
  TaskGroup and end together on SIGINT/SIGTERM.
* Operator requests arrive on Zenoh's threads and are handed to the event loop
  (``call_soon_threadsafe``): the protocol is only ever touched from the loop's thread.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import math
import queue
import re
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError, LinkError
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet, load_gains
from ftc_common.mavlink.codec import MavCodec
from ftc_common.io.netem import Netem, NetemSpec
from ftc_common.mavlink.signing import load_key_file, signing_for_key_file
from ftc_common.mavlink.tlog import SampleClock, TlogWriter
from ftc_common.io.endpoint import listen_address, peer_addresses, print_listening
from ftc_common.io.udp import Address, UdpLink, busy_poll_budget_s
from ftc_common.paths import (CONFIG_DIR_ENV, check_output_file, default_config,
                              default_synth_gains)

from gcs_service.core.channel import OUTPUT_NAMES
from gcs_service.core.ownership import OwnershipSettings
from gcs_service.core.reorder import HOLD_S
from gcs_service.core.predictor import LAWS
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID
from gcs_service.bus.documents import fault_doc
from gcs_service.service.protocol import (AlarmChanged, FaultStateReported, FramesReceived,
                                          GcsProtocol, GcsSettings, SampleAnswered,
                                          SamplesAnswered, StatusReport, fair_rounds)
from gcs_service.service.standby_adapter import StandbyAdapter

log = logging.getLogger(__name__)

DEFAULT_LISTEN_PORT = 14540
"""The service's default MAVLink port: where PX4's SITL sends to an offboard program (MAVSDK's
default), leaving 14550 to QGroundControl and MAVProxy (``gcs-service sitl --out``)."""

RECV_BUFFER_BYTES = 4 << 20
DEFAULT_BATCH_WINDOW_US = 1000.0
"""``--batch-window-us``: a fleet's datagrams, which arrive one by one as the vehicles'
phases are spread over the interval, are served about ten at a time at 10 000 samples/s, in
batches that begin at least a window apart (docs/performance.md, "A fleet on one service");
one vehicle is served at once."""
"""The service socket's receive buffer: a fleet's telemetry queued while the event loop was
held up (e.g. 40 vehicles at 250 Hz for about half a second) is not dropped by the kernel,
which would turn a short stall into gaps the channels must bridge."""

MAX_FRAMES_PER_DATAGRAM = 16
"""Frames of one datagram the service looks at, at most (the vehicle sends three)."""

_NAME = re.compile(r"[A-Za-z0-9_.-]+")   # one Zenoh key chunk, and a file name
_SYSID_PREFIX = re.compile(r"\s*[^=:/]*=")  # "SYSID=" before a URL (a URL has no "=" first)


TIMER_PARTS = 10
"""The once-a-second timer runs in at most this many slices of the vehicles (100 ms apart)."""
VEHICLES_PER_SLICE = 10
"""About this many vehicles per slice of the timer (100 vehicles: 10 slices)."""


class AlarmPublisher:
    """Logs and publishes alarms on a thread of its own, in the order they were raised.

    The alarm log acknowledges an alarm only once it is ``fsync``'d
    (:mod:`gcs_service.bus.alarm_log`), and on a busy disk an fsync takes tens of
    milliseconds: 76 ms was seen under ``bench/bench_fuzz.py``'s flood, long enough for the
    vehicle to step nineteen samples uncorrected. Here the event loop only queues the alarm,
    and the thread (which waits on the disk without the GIL) writes it, then publishes it: an
    alarm seen on Zenoh is in the log first, as before.
    """

    def __init__(self, publish: Any) -> None:
        self._publish = publish
        self._queue: queue.SimpleQueue[tuple[str, dict[str, Any]] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="alarm-publisher", daemon=True)
        self._thread.start()

    def submit(self, vehicle: str, event: dict[str, Any]) -> None:
        self._queue.put((vehicle, event))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            self._publish(*item)

    def close(self) -> None:
        """Publish what is queued, then stop the thread."""
        self._queue.put(None)
        self._thread.join()


@dataclass(frozen=True)
class ServiceOptions:
    listen: Address = ("127.0.0.1", 0)
    vehicles: tuple[Address, ...] = ()
    gamma: tuple[float, ...] | None = None
    """Per-input Gamma; None uses the configuration's ftc.gamma, scheduled for the delay."""
    predictor: bool = True
    """Predict corrections over the measured loop delay (``--no-predictor``: off)."""
    predictor_law: str | None = None
    """The predictor's law, ``--predictor-law`` (:data:`~gcs_service.core.predictor.LAWS`);
    None: the configuration's."""
    enabled: bool = True
    """False: monitor only, corrections are zero."""
    telemetry_timeout_s: float = 0.5
    reorder_hold_s: float = HOLD_S
    """How long a sample that arrives ahead of a missing one waits for it
    (``--reorder-hold-ms``; :mod:`~gcs_service.core.reorder`)."""
    key_file: Path | None = None
    tlog: Path | None = None
    tlog_clock: str = "wall"
    """How tlog records are stamped: "wall" (the wall clock) or "sim" (the simulated time of
    the samples received, :class:`~ftc_common.mavlink.tlog.SampleClock`: for recording a
    lockstep vehicle, whose run goes at the pace of the exchange, not of the clock)."""
    zenoh: Any = None
    """A ZenohConfig, or None for no Zenoh."""
    alarm_log: Path | None = None
    service_name: str = "gcs"
    sys_id: int = GCS_SYSID
    vehicle_names: dict[int, str] = field(default_factory=dict)
    netem: NetemSpec | None = None
    """Emulated loss/delay/reordering on everything the service sends (tests, benchmarks)."""
    busy_poll_us: float = 0.0
    """After a datagram, poll the socket for the next one for up to this long (µs) before
    sleeping in the event loop; 0 = off. For a service with a CPU to itself, serving a
    lockstep vehicle that answers within microseconds."""
    batch_window_us: float = 0.0
    """While two or more vehicles are heard, begin batches at least this long (µs) apart: a
    datagram that comes sooner after the last batch began waits for the rest of the window
    with those that come meanwhile, and is served with them in one batch
    (:attr:`UdpLink.coalesce_s`); 0: off. The command line's default is
    :data:`DEFAULT_BATCH_WINDOW_US`."""
    operator_control: bool = True
    """Answer operator requests on ``<prefix>/<vehicle>/control/*`` (who may: the ACL)."""
    bindings: dict[int, Address] = field(default_factory=dict)
    """Sysids pinned to their vehicle's address (``--vehicle SYSID=udpout://...``)."""
    vehicle_keys: dict[int, Path] = field(default_factory=dict)
    """A vehicle's own signing key file, by sysid (``--vehicle-key SYSID=PATH``)."""
    hot_standby: bool = False
    """Take part in a standby group (``--hot-standby``): correct only the vehicles this
    instance owns (``docs/zenoh.md``, "Hot standby"); needs Zenoh."""
    discovery_s: float = 0.5
    """Hot standby: wait this long (s) after meeting a vehicle before claiming it."""
    record: Path | None = None
    """Record the run as MCAP (``--record``; the ``[viz]`` extra)."""
    foxglove: tuple[str, int] | None = None
    """Serve the Foxglove WebSocket protocol there (``--foxglove``; the ``[viz]`` extra)."""
    foxglove_decimation: int = 5
    telemetry_map: Any = None
    """A real autopilot's :class:`~gcs_service.service.telemetry_map.TelemetryMap`
    (``--telemetry-map``): monitor only."""


class Service:
    """The asyncio adapter around :class:`~gcs_service.service.protocol.GcsProtocol`: it owns
    the socket, the clock, the recording and the bus; ``handle_datagram`` is the hot path."""

    def __init__(self, opts: ServiceOptions, cfg: VehicleConfig, gains: GainSet,
                 bus: Any = None) -> None:
        self.opts, self.cfg, self.gains, self.bus = opts, cfg, gains, bus
        signing = None
        if opts.key_file is not None:
            signing = signing_for_key_file(opts.key_file, link_id=1, timestamp_suffix="gcs.ts")

        def codec(signing: Any) -> MavCodec:
            return MavCodec(system_id=opts.sys_id, component_id=GCS_COMPID, signing=signing,
                            max_frames=MAX_FRAMES_PER_DATAGRAM)

        own = {sys_id: codec(signing_for_key_file(path, link_id=1, timestamp_suffix="gcs.ts"))
               for sys_id, path in sorted(opts.vehicle_keys.items())}
        self.protocol = GcsProtocol(
            cfg, gains,
            GcsSettings(vehicles=opts.vehicles, gamma=opts.gamma, enabled=opts.enabled,
                        telemetry_timeout_s=opts.telemetry_timeout_s, sys_id=opts.sys_id,
                        vehicle_names=opts.vehicle_names, bindings=dict(opts.bindings),
                        predictor=opts.predictor, predictor_law=opts.predictor_law,
                        telemetry=opts.telemetry_map,
                        reorder_hold_s=opts.reorder_hold_s),
            codec=codec(signing), vehicle_codecs=own, now=time.monotonic())
        self.link: UdpLink | None = None
        self._tlog: TlogWriter | None = None
        self._sample_clock = SampleClock() if opts.tlog_clock == "sim" else None
        self.send_errors = 0
        self.tlog_errors = 0
        """Recording failures (``--tlog``); the loop goes on without them."""
        self._poll_s = busy_poll_budget_s(opts.busy_poll_us)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hold_timer: asyncio.TimerHandle | None = None
        self._hold_at = math.inf
        self.standby: StandbyAdapter | None = None
        """Hot standby (``--hot-standby``): this instance's membership of its group."""
        if opts.hot_standby:
            self.standby = StandbyAdapter(self, OwnershipSettings(opts.service_name,
                                                                  opts.discovery_s))
        self._r = reference(cfg.plant, cfg.scenario.u_ref).tolist()
        """The reference r the vehicle tracks (the configuration's, as the vehicle's own)."""
        self.sinks: list[Any] = []
        """Recording and viewing (:mod:`gcs_service.viz.sink`): each gets every batch of
        events and the datagrams sent."""
        self._alarms: AlarmPublisher | None = None
        """While :meth:`run` runs: the thread that logs and publishes alarms."""

    # The protocol's state, as the service's (tests and the status document read these).
    codec = property(lambda self: self.protocol.codec)
    assembler = property(lambda self: self.protocol.assembler)
    channels = property(lambda self: self.protocol.channels)
    address_of = property(lambda self: self.protocol.address_of)
    foreign_datagrams = property(lambda self: self.protocol.foreign_datagrams)
    gamma = property(lambda self: self.protocol.gamma)

    @property
    def tlog(self) -> TlogWriter | None:
        """The session recording; the protocol hands over received frames only while one is
        attached."""
        return self._tlog

    @tlog.setter
    def tlog(self, writer: TlogWriter | None) -> None:
        self._tlog = writer
        self.protocol.record_frames = writer is not None or bool(self.sinks)

    def add_sink(self, sink: Any) -> None:
        """Hand every batch of events, received frames included, to ``sink.consume``."""
        self.sinks.append(sink)
        self.protocol.record_frames = True

    def warm_up(self, samples: int = 3) -> None:
        """See :meth:`GcsProtocol.warm_up`."""
        self.protocol.warm_up(samples)

    def gains_document(self, vehicle: str) -> dict[str, Any]:
        return self.protocol.gains_document(vehicle)

    # ------------------------------------------------------------------ receive path

    def handle_datagram(self, data: bytes, addr: Address) -> None:
        self.protocol.receive_datagram(data, addr, time.monotonic())
        self._flush()
        if self.protocol.holding:
            self._arm_hold_timer()
        if self._poll_s > 0 and self.link is not None:
            # Busy polling: the next datagram (a lockstep vehicle's next sample) is handled
            # as it comes, instead of after a sleep in the event loop.
            self.link.busy_poll(self._poll_s)

    def handle_datagrams(self, batch: list[tuple[bytes, Address]]) -> None:
        """Every datagram ready at one wake-up (the link drains the socket), in fair rounds with
        the vehicles' addresses first (:func:`~gcs_service.service.protocol.fair_rounds`): a
        batched pass of the protocol and a flush per round; one round when each address sent
        one datagram."""
        proto = self.protocol
        for part in fair_rounds(batch, proto.address_of.values()):
            # The vehicles' addresses first, then round by round (one datagram per address
            # each), each answered before the next: a sender flooding its address cannot hold
            # a vehicle's sample behind its backlog.
            proto.receive_datagrams(part, time.monotonic())
            self._flush()
        if proto.holding:
            self._arm_hold_timer()

    def _arm_hold_timer(self) -> None:
        """Wake at the end of the first hold of a sample held for an earlier one
        (:meth:`GcsProtocol.next_deadline`), unless a wake-up is due before it already."""
        when = self.protocol.next_deadline()
        loop = self._loop
        if when is None or loop is None or when >= self._hold_at:
            return
        if self._hold_timer is not None:
            self._hold_timer.cancel()
        self._hold_at = when
        self._hold_timer = loop.call_later(max(0.0, when - time.monotonic()), self._hold_ended)

    def _hold_ended(self) -> None:
        self._hold_timer, self._hold_at = None, math.inf
        if self.link is None:
            return                            # the service stopped: nothing more is sent
        self.protocol.release_due(time.monotonic())
        self._flush()
        if self.protocol.holding:
            self._arm_hold_timer()

    def _flush(self) -> None:
        """Record what came in, send what the protocol queued, then publish its events (the
        order of the recording: received frames before the correction that answers them)."""
        proto = self.protocol
        events = proto.events()
        bus, tlog = self.bus, self.tlog
        if tlog is not None:
            wall_us = time.time_ns() // 1000
            clock = self._sample_clock
            if clock is not None:       # received frames carry the time of their sample
                for ev in events:
                    if type(ev) is SampleAnswered:
                        clock.observe(round(ev.output.t_s * 1e6), wall_us)
                    elif type(ev) is SamplesAnswered:
                        for t_s in ev.t_s.tolist():
                            clock.observe(round(t_s * 1e6), wall_us)
                wall_us = clock.stamp(wall_us)
            for ev in events:
                if type(ev) is FramesReceived:
                    self._record(tlog, ev.frames, wall_us)
        sent = proto.datagrams_to_send()
        for data, addr in sent:
            self._send(data, addr)
        for sink in self.sinks:
            sink.consume(events, sent)
        if bus is None:
            return
        if self.standby is not None:
            events = self.standby.filter(events)
        r = self._r
        for ev in events:
            if type(ev) is SampleAnswered:
                out = ev.output
                bus.publish_u_add(ev.vehicle, out.t_s, out.u_add)
                bus.publish_residual(ev.vehicle, out.t_s, out.e_y, out.statistic)
                s = ev.sample
                if s is not None:
                    bus.publish_sample(ev.vehicle, out.t_s, s.y, r, s.u_mean, s.u_add_applied)
            elif type(ev) is SamplesAnswered:
                bus.publish_streams(ev.vehicles, ev.t_s, ev.u_add, ev.e_y, ev.statistic)
                for j, vehicle in enumerate(ev.vehicles):
                    bus.publish_sample(vehicle, float(ev.t_s[j]), ev.y[j], r, ev.u_mean[j],
                                       ev.u_add_applied[j])
            elif type(ev) is AlarmChanged:
                self._publish_alarm(ev.vehicle, ev.alarm.as_dict())
            elif type(ev) is StatusReport:
                bus.publish_status(ev.vehicle, ev.document)
            elif type(ev) is FaultStateReported:
                bus.publish_fault(ev.vehicle, fault_doc(ev.vehicle, ev.state))

    def _publish_alarm(self, name: str, event: dict[str, Any]) -> None:
        """Log and publish an alarm: on the alarm thread while the service runs, else here."""
        if self._alarms is not None:
            self._alarms.submit(name, event)
        else:
            self._publish_alarm_now(name, event)

    def _publish_alarm_now(self, name: str, event: dict[str, Any]) -> None:
        try:
            self.bus.publish_alarm(name, event)
        except OSError as exc:   # the log failed; the alarm itself went out
            log.error("alarm log write failed: %s", exc)
        except Exception:        # noqa: BLE001 - an alarm that cannot go out must not stop the service
            log.exception("alarm for %s not published", name)

    def _send(self, data: bytes, addr: Address | None = None) -> None:
        assert self.link is not None
        try:
            self.link.send(data, addr)
        except Exception as exc:  # noqa: BLE001 - a send failure must not stop the loop
            self.send_errors += 1
            log.warning("send to %s failed: %s", addr, exc)
            return
        if self.tlog is not None:
            wall_us = time.time_ns() // 1000
            clock = self._sample_clock
            self._record(self.tlog, (data,), wall_us if clock is None else clock.stamp(wall_us))

    def _record(self, tlog: TlogWriter, frames: Sequence[bytes], t_us: int) -> None:
        """Record frames; a recording that fails (a full disk) is counted and logged, and
        never stops the corrections."""
        try:
            tlog.write_many(frames, t_us=t_us)
        except LinkError as exc:
            self.tlog_errors += 1
            n = self.tlog_errors
            if n == 1 or n % 1000 == 0:
                log.error("%s (%d recording failures so far)", exc, n)

    # ------------------------------------------------------------------ operator control

    def submit_control(self, request: Any) -> None:
        """Called on a Zenoh thread with a :class:`~gcs_service.bus.zenoh_bus.ControlRequest`:
        hand it to the event loop, which alone touches the protocol."""
        loop = self._loop
        if loop is None:
            self.bus.answer_control(request, {"accepted": False,
                                              "reason": "the service is not running yet"})
            return
        loop.call_soon_threadsafe(self.handle_control, request)

    def handle_control(self, request: Any) -> None:
        """Carry out one operator request through the protocol, then log, publish and answer
        it (the bus does the three)."""
        proto = self.protocol
        if request.action == "ftc":
            out = proto.set_ftc_enabled(request.vehicle, bool(request.enabled))
        elif request.action == "gamma":
            out = proto.set_gamma(request.vehicle, request.gamma)
        else:
            out = proto.acknowledge(request.vehicle, request.kind)
        if self.standby is not None and not self.standby.answers(request.vehicle):
            self.bus.drop_control(request)   # applied here too, answered by the owner
            return
        self.bus.answer_control(request, out.as_dict())

    def resume_alarms(self) -> None:
        """Close or confirm what the alarm log holds as still raised (a crash, a kill): see
        :meth:`GcsProtocol.resume_alarms`. Before the link is open: only events go out."""
        if self.bus is None:
            return
        self.protocol.resume_alarms(self.bus.open_alarms())
        for ev in self.protocol.events():
            if type(ev) is AlarmChanged:
                self._publish_alarm(ev.vehicle, ev.alarm.as_dict())

    # ------------------------------------------------------------------ timers

    def tick(self, part: int = 0, parts: int = 1) -> None:
        """Heartbeats, link supervision and status, once a second per vehicle: all of them,
        or the ``part``-th of ``parts`` slices (:meth:`GcsProtocol.handle_timer`); and whether
        datagrams gather before they are served (two vehicles heard or more)."""
        self.protocol.handle_timer(time.monotonic(), part, parts)
        self._flush()
        link = self.link
        if link is not None and self._poll_s <= 0:
            heard = sum(1 for ch in list(self.protocol.channels.values()) if ch.link_up)
            link.coalesce_s = self.opts.batch_window_us * 1e-6 if heard >= 2 else 0.0

    # ------------------------------------------------------------------ lifecycle

    async def run(self, stop: asyncio.Event, ready: Any = None) -> None:
        # Every datagram ready at a wake-up is handled in one batched pass (handle_datagrams);
        # busy polling serves one lockstep vehicle datagram by datagram instead.
        link = UdpLink(on_datagram=self.handle_datagram, local=self.opts.listen,
                       peers=self.opts.vehicles,
                       on_datagrams=self.handle_datagrams if self._poll_s <= 0 else None,
                       recv_buffer_bytes=RECV_BUFFER_BYTES)
        if self.opts.netem is not None:
            link.netem = Netem(self.opts.netem)
        async with link:
            self.link = link
            self._loop = asyncio.get_running_loop()
            if self.bus is not None:
                self._alarms = AlarmPublisher(self._publish_alarm_now)
            if self.standby is not None:
                self.standby.attach(self._loop)
            self.protocol.vehicles = link.allowed_peers     # as the link resolved them
            # The first tick (heartbeat to every configured vehicle) goes out before the
            # service says it is listening: whoever starts a vehicle's scenario on that word
            # finds the service already known to the vehicle, so no first sample goes
            # unanswered because the heartbeat was still on its way (on loopback the
            # heartbeat is queued at the vehicle before anything sent after the word).
            self.tick()
            if ready is not None:
                ready(link.local_address)
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._ticker(stop))
                    await stop.wait()
            finally:
                # The final status, before the link closes: a run shorter than the status
                # period still ends its recording and its Zenoh stream with one.
                self.protocol.report_status(time.monotonic())
                self._flush()
                if self._alarms is not None:
                    # Every alarm raised is logged and published before the service stops.
                    self._alarms.close()
                    self._alarms = None
                if self.standby is not None:
                    self.standby.detach()
                if self._hold_timer is not None:
                    self._hold_timer.cancel()
                    self._hold_timer, self._hold_at = None, math.inf
                self.link = None
                self._loop = None

    async def _ticker(self, stop: asyncio.Event) -> None:
        """After the first tick (which :meth:`run` does itself, for every vehicle), the second
        in slices of about VEHICLES_PER_SLICE vehicles, at most TIMER_PARTS: every vehicle is
        still served once a second, and no turn of the event loop serves more than a slice
        of the fleet. With fewer than 2 × VEHICLES_PER_SLICE heard, one tick a second, as an
        idle service's wake-ups cost more than the slices save (0.6 % of a core idle at
        10 ticks a second, against 0.0 % at one)."""
        part, parts = 0, 1
        while not stop.is_set():
            if part == 0:          # the number of slices changes between cycles only
                heard = len(self.protocol.channels)
                parts = max(1, min(TIMER_PARTS, heard // VEHICLES_PER_SLICE))
            try:
                await asyncio.wait_for(stop.wait(), timeout=1.0 / parts)
            except TimeoutError:
                self.tick(part, parts)
                part = (part + 1) % parts


# ---------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=default_config(),
                   help=f"vehicle configuration (TOML); ${CONFIG_DIR_ENV} changes the "
                        "default's directory")
    p.add_argument("--gains", default=default_synth_gains(), help="gain file (TOML)")
    p.add_argument("--listen", default=f"udpin://127.0.0.1:{DEFAULT_LISTEN_PORT}", metavar="URL",
                   help="local MAVLink endpoint (port 0: the OS picks)")
    p.add_argument("--vehicle", action="append", default=[], metavar="[SYSID=]URL",
                   help="vehicle endpoint udpout://HOST:PORT, repeatable (no default: at "
                        "least one is needed); with SYSID=, that system id is bound to this "
                        "address only (otherwise to the first address it is authenticated from)")
    p.add_argument("--vehicle-key", action="append", default=[], metavar="SYSID=PATH",
                   help="the signing key of vehicle SYSID alone, repeatable (default: none, "
                        "every vehicle uses --key-file): its frames must be signed with it, "
                        "and what is sent to it is")
    p.add_argument("--gamma", default=None,
                   help="Gamma of (39), one value or one per input, e.g. 10 or 10,5; it "
                        "turns the certified delay schedule off (default: ftc.gamma of the "
                        "configuration, the largest the schedule may choose)")
    p.add_argument("--no-ftc", action="store_true", help="monitor only: corrections are zero")
    p.add_argument("--telemetry-map", type=Path, default=None, metavar="FILE",
                   help="the vehicle is a real autopilot: read y and the applied input from "
                        "its standard messages as FILE maps them (e.g. "
                        "config/autopilots/ardupilot.toml; docs/mavlink.md §12); monitor "
                        "only, no correction is sent (default: none, the simulated "
                        "vehicle's contract)")
    p.add_argument("--no-predictor", action="store_true",
                   help="send the law's correction as it is, without predicting it over the "
                        "measured loop delay (docs/mathematics.md)")
    p.add_argument("--predictor-law", choices=LAWS, default=None,
                   help="slope: extrapolate the fault estimate along its slope over the "
                        "delay; held: hold it (default: the configuration's "
                        "ftc.predictor_law; a gain set certified for the held law only runs "
                        "the held one; docs/mathematics.md)")
    p.add_argument("--telemetry-timeout-ms", type=float, default=500.0, metavar="MS",
                   help="no telemetry for this long raises the link alarm")
    p.add_argument("--reorder-hold-ms", type=float, default=HOLD_S * 1e3, metavar="MS",
                   help="a sample that arrives ahead of a missing one waits this long for "
                        "it, so that a sample the link reordered still steps in its place "
                        f"(default {HOLD_S * 1e3:g}; 0: samples step as they come; "
                        "docs/reliability.md)")
    p.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                   help="MAVLink 2 signing key (default: none, unsigned)")
    p.add_argument("--tlog", type=Path, default=None, metavar="PATH",
                   help="record the session as a .tlog (default: no recording)")
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="record the run as MCAP: every document of every vehicle and the raw "
                        "MAVLink frames, in the vehicle's time (default: none; needs the [viz] "
                        "extra)")
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                   metavar="HOST:PORT",
                   help="serve the live view to Foxglove over its WebSocket protocol (default "
                        "when given: 127.0.0.1:8765; port 0: the OS picks; needs the [viz] "
                        "extra)")
    p.add_argument("--foxglove-decimation", type=int, default=5, metavar="N",
                   help="send every N-th sample to Foxglove (default: 5; alarms, status and "
                        "faults: every one)")
    p.add_argument("--tlog-clock", choices=("wall", "sim"), default="wall",
                   help="stamp tlog records by the wall clock or in the simulated time of the "
                        "samples received (for a lockstep vehicle, so that a player replays "
                        "the run at the speed of the simulated flight)")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, repeatable (default: tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, repeatable (default: none)")
    p.add_argument("--zenoh-mode", default="peer", choices=("peer", "client", "router"),
                   help="Zenoh session mode")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="TOML file whose [zenoh] table configures the session; its paths are "
                        "relative to it (default: none)")
    p.add_argument("--zenoh-adminspace", action="store_true",
                   help="turn Zenoh's admin space on (read-only), e.g. so that the listening "
                        "line reports the port picked for a port-0 --zenoh-listen")
    p.add_argument("--no-operator-control", action="store_true",
                   help="answer no operator request (FTC on/off, Gamma, acknowledge) on Zenoh")
    p.add_argument("--no-zenoh", action="store_true", help="publish nothing on Zenoh")
    p.add_argument("--alarm-log", type=Path, default=None, metavar="PATH",
                   help="durable log of the alarms, one writer at a time (default: "
                        "alarms-NAME.jsonl in the user's state directory, "
                        f"{state_dir()})")
    p.add_argument("--name", default="gcs",
                   help="service name: liveliness token and default alarm log")
    p.add_argument("--hot-standby", action="store_true",
                   help="take part in a standby group of services with distinct --name and "
                        "--sysid on one Zenoh network: correct only the vehicles this one "
                        "owns, keep the others' observers warm, take over when their owner "
                        "dies (docs/zenoh.md, \"Hot standby\")")
    p.add_argument("--discovery-ms", type=float, default=500.0, metavar="MS",
                   help="hot standby: after meeting a vehicle, wait this long before claiming "
                        "it (time to learn the group's tokens)")
    p.add_argument("--sysid", type=int, default=GCS_SYSID, metavar="SYSID",
                   help="the service's own MAVLink system id; each service of a standby "
                        "group needs its own")
    p.add_argument("--busy-poll-us", type=float, default=0.0, metavar="US",
                   help="after each datagram, poll for the next one for up to US microseconds "
                        "before sleeping (0: off); for a service with a CPU to itself "
                        "serving a lockstep vehicle")
    p.add_argument("--batch-window-us", type=float, default=DEFAULT_BATCH_WINDOW_US,
                   metavar="US",
                   help="while two or more vehicles are heard: begin batches at least US "
                        "microseconds apart, serving what came meanwhile in one batch (at "
                        f"most US of added latency; default {DEFAULT_BATCH_WINDOW_US:g}; "
                        "0: off)")
    p.add_argument("--netem", default=None, metavar="SPEC",
                   help="emulate a bad link on what the service sends, e.g. "
                        "loss=0.1,delay=20ms,jitter=10ms,seed=1 (default: none)")


def state_dir() -> Path:
    """The user's state directory of ftc-gcs (``$XDG_STATE_HOME/ftc-gcs`` on Linux)."""
    import platformdirs

    return Path(platformdirs.user_state_dir("ftc-gcs", appauthor=False))


def default_alarm_log(name: str) -> Path:
    """The alarm log of the service called ``name``: one file per name, so that two services
    on one host never share one."""
    return state_dir() / f"alarms-{name}.jsonl"


def _parse_gamma(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--gamma {text!r}: expected numbers separated by commas") from None
    if not all(np.isfinite(vals)) or min(vals) < 1.0:
        raise ConfigError(f"--gamma {text!r}: expected finite values >= 1")
    return vals


def zenoh_config_from_args(args: argparse.Namespace) -> Any:
    from gcs_service.bus.zenoh_config import ZenohConfig, read_zenoh_table

    table, source = read_zenoh_table(args.zenoh_config)
    if args.zenoh_listen is not None:
        table["listen"] = args.zenoh_listen
    else:
        table.setdefault("listen", ["tcp/127.0.0.1:7447"])
    if args.zenoh_connect:
        table["connect"] = args.zenoh_connect
    table.setdefault("mode", args.zenoh_mode)
    if args.zenoh_adminspace:
        table["adminspace"] = True
    return ZenohConfig.from_mapping(table, source=source)


def _sysid_prefixed(text: str, option: str, what: str) -> tuple[int, str]:
    """``SYSID=REST`` as (sysid, rest); ConfigError naming the option otherwise."""
    head, sep, rest = text.partition("=")
    if not sep or not head.strip().isdigit() or not 1 <= int(head) <= 255 or not rest:
        raise ConfigError(f"{option} {text}: expected SYSID={what} with SYSID in 1..255")
    return int(head), rest


def vehicle_endpoints(values: list[str]) -> tuple[list[Address], dict[int, Address]]:
    """``--vehicle`` values as (addresses, sysids pinned to their address)."""
    urls, pinned = [], {}
    for value in values:
        if _SYSID_PREFIX.match(value):
            sys_id, url = _sysid_prefixed(value, "--vehicle", "udpout://HOST:PORT")
            if sys_id in pinned:
                raise ConfigError(f"--vehicle {value}: sysid {sys_id} is bound twice")
            pinned[sys_id] = peer_addresses([url], "--vehicle")[0]
            urls.append(url)
        else:
            urls.append(value)
    return peer_addresses(urls, "--vehicle", required=True), pinned


def vehicle_keys(values: list[str]) -> dict[int, Path]:
    """``--vehicle-key SYSID=PATH`` values by sysid; each key file is read once here, so that
    a bad one stops the service before anything starts."""
    keys: dict[int, Path] = {}
    for value in values:
        sys_id, path = _sysid_prefixed(value, "--vehicle-key", "PATH")
        if sys_id in keys:
            raise ConfigError(f"--vehicle-key {value}: sysid {sys_id} has a key already")
        load_key_file(path)
        keys[sys_id] = Path(path)
    return keys


def options_from_args(args: argparse.Namespace) -> ServiceOptions:
    listen = listen_address(args.listen)
    vehicles, pinned = vehicle_endpoints(args.vehicle)
    keys = vehicle_keys(args.vehicle_key)
    busy_poll_budget_s(args.busy_poll_us)
    if not (np.isfinite(args.batch_window_us) and 0 <= args.batch_window_us <= 100_000):
        raise ConfigError(f"--batch-window-us {args.batch_window_us:g}: expected 0..100000")
    if not _NAME.fullmatch(args.name):
        raise ConfigError(f"--name {args.name!r}: expected letters, digits, '_', '.' or '-'")
    alarm_log = args.alarm_log
    if alarm_log is None and not args.no_zenoh:
        alarm_log = default_alarm_log(args.name)
    if alarm_log is not None:
        check_output_file(alarm_log, "--alarm-log")
    if args.tlog is not None:
        check_output_file(args.tlog, "--tlog")
    if not 1 <= args.sysid <= 255:
        raise ConfigError(f"--sysid {args.sysid}: expected 1..255")
    if not (np.isfinite(args.reorder_hold_ms) and 0 <= args.reorder_hold_ms <= 1000):
        raise ConfigError(f"--reorder-hold-ms {args.reorder_hold_ms:g}: expected 0..1000")
    if args.hot_standby and args.no_zenoh:
        raise ConfigError("--hot-standby needs Zenoh (the group's tokens): drop --no-zenoh")
    if not (np.isfinite(args.discovery_ms) and 0 <= args.discovery_ms <= 60_000):
        raise ConfigError(f"--discovery-ms {args.discovery_ms:g}: expected 0..60000")
    foxglove = None
    if args.record is not None:
        from gcs_service.viz import require

        require("mcap", "--record")
        check_output_file(args.record, "--record")
    if args.foxglove is not None:
        from gcs_service.viz import require
        from gcs_service.viz.address import parse_address

        require("foxglove", "--foxglove")
        foxglove = parse_address(args.foxglove)
    if args.foxglove_decimation < 1:
        raise ConfigError(f"--foxglove-decimation {args.foxglove_decimation}: expected an "
                          "integer >= 1")
    return ServiceOptions(
        hot_standby=args.hot_standby, discovery_s=args.discovery_ms / 1000.0, sys_id=args.sysid,
        record=args.record, foxglove=foxglove, foxglove_decimation=args.foxglove_decimation,
        bindings=pinned, vehicle_keys=keys,
        listen=listen, vehicles=tuple(vehicles), gamma=_parse_gamma(args.gamma),
        enabled=not args.no_ftc, predictor=not args.no_predictor,
        predictor_law=args.predictor_law,
        telemetry_timeout_s=args.telemetry_timeout_ms / 1000.0,
        reorder_hold_s=args.reorder_hold_ms / 1000.0, key_file=args.key_file, tlog=args.tlog, tlog_clock=args.tlog_clock,
        zenoh=None if args.no_zenoh else zenoh_config_from_args(args),
        alarm_log=alarm_log, service_name=args.name,
        netem=None if args.netem is None else NetemSpec.parse(args.netem),
        busy_poll_us=args.busy_poll_us, batch_window_us=args.batch_window_us,
        operator_control=not args.no_operator_control)


def run(opts: ServiceOptions, cfg: VehicleConfig, gains: GainSet) -> int:
    """Run until SIGINT/SIGTERM. Prints one JSON line when listening."""
    from contextlib import ExitStack

    with ExitStack() as stack:
        bus = None
        service = Service(opts, cfg, gains)     # reads the signing key: a bad one stops here
        stack.callback(service.codec.close)
        for own in service.protocol.vehicle_codecs.values():
            stack.callback(own.close)
        alarm_log = None
        if opts.zenoh is not None and opts.alarm_log is not None:
            # Before any work: a log another service holds is refused in one line.
            alarm_log = stack.enter_context(_open_alarm_log(opts.alarm_log))
            print(f"gcs-service: alarm log {opts.alarm_log}", file=sys.stderr, flush=True)
        for notice in (law_notice(service.protocol), reorder_notice(service.protocol)):
            if notice is not None:
                print(f"gcs-service: {notice}", file=sys.stderr, flush=True)
        service.warm_up()
        service.protocol.prepare_channels()
        # Everything allocated so far lives as long as the process: keep it out of the cyclic
        # collector, so that a full collection in the hot path has only the new objects to scan.
        gc.freeze()
        if opts.zenoh is not None:
            from gcs_service.bus.zenoh_bus import StreamChannels, ZenohBus

            bus = stack.enter_context(ZenohBus(
                opts.zenoh, service_name=opts.service_name, alarm_log=alarm_log,
                gains_provider=service.gains_document,
                u_add_channels=StreamChannels(("delta_c", "delta_l"), ("1", "1")),
                residual_channels=StreamChannels(OUTPUT_NAMES, ("m/s", "m/s", "rad")),
                control_handler=service.submit_control if opts.operator_control else None))
            service.bus = bus
            # The vehicles pinned to their address are known: their publishers are ready
            # before their first sample.
            bus.declare_vehicles([service.protocol.vehicle_name(s) for s in sorted(opts.bindings)])
            if service.standby is not None:
                # A group member takes over the stream from its owner, not from its own log:
                # the takeover alarms replace the restart ones (docs/zenoh.md, "Hot standby").
                from gcs_service.bus.standby import StandbyLink

                service.standby.link = stack.enter_context(
                    StandbyLink(bus, service.standby.token, service.standby.alarm))
            else:
                service.resume_alarms()
        if opts.tlog is not None:
            # Written on a thread of its own: a slow write never holds a sample.
            service.tlog = stack.enter_context(TlogWriter(opts.tlog, background=True))
        viz_info: dict[str, Any] = {}
        if opts.record is not None or opts.foxglove is not None:
            from gcs_service.viz.attach import attach

            viz_info = attach(service, opts, stack)

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)

            def ready(addr: Address) -> None:
                info: dict[str, Any] = {}
                if bus is not None:
                    try:
                        info["zenoh"] = bus.local_endpoints()
                    except ConfigError:
                        log.warning("zenoh: the port picked for %s is not reported without "
                                    "the admin space (--zenoh-adminspace)",
                                    ", ".join(opts.zenoh.listen))
                        info["zenoh"] = list(opts.zenoh.listen)
                print_listening(sys.stdout, addr, **info, **viz_info)

            await service.run(stop, ready)

        asyncio.run(main())
    return 0


def _open_alarm_log(path: Path) -> Any:
    from gcs_service.bus.alarm_log import AlarmLog

    try:
        return AlarmLog(path)
    except OSError as exc:
        if exc.errno is None:   # the log's own reason: another writer holds it
            raise ConfigError(f"--alarm-log {path}: {exc}; give each service its own "
                              "--name or --alarm-log") from None
        raise ConfigError(f"--alarm-log {path}: cannot open: {exc.strerror}") from None


def law_notice(protocol: GcsProtocol) -> str | None:
    """The line that says the predictor runs another law than the one asked for (a gain set
    certified for the held law only), or None."""
    wanted = protocol.configured_predictor_law
    if not protocol.settings.predictor or protocol.predictor_law == wanted:
        return None
    return (f"gain set {protocol.gains.name} is certified for the {protocol.predictor_law} "
            f"predictor law only, so the predictor runs it, not the {wanted} law "
            f"(`gcs-service certify --gains FILE --write` stores the margins of both)")


def reorder_notice(protocol: GcsProtocol) -> str | None:
    """The line that warns of the slope law without the reorder hold, or None: on a link that
    reorders samples, the slope law carries the step of every bridged interval into the
    correction (docs/mathematics.md, "The estimate extrapolated along its slope")."""
    if not protocol.settings.predictor or protocol.predictor_law != "slope" or \
            protocol.settings.reorder_hold_s > 0:
        return None
    return ("the slope predictor law runs without the reorder hold (--reorder-hold-ms 0): "
            "on a link that reorders samples it amplifies every bridged interval; keep the "
            "hold, or run --predictor-law held")


def command(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    cfg = load_vehicle_config(args.config)
    gains = load_gains(args.gains, cfg.plant)
    if args.telemetry_map is not None:
        from gcs_service.service.telemetry_map import load_telemetry_map

        mapping = load_telemetry_map(args.telemetry_map, cfg.plant.p, cfg.plant.m)
        opts = replace(opts, telemetry_map=mapping, enabled=False)
        print(f"gcs-service: {mapping.autopilot} telemetry from {args.telemetry_map}: "
              "monitor only, no correction is sent", file=sys.stderr, flush=True)
    if opts.gamma is not None and len(opts.gamma) not in (1, cfg.plant.m):
        raise ConfigError(f"--gamma {args.gamma!r}: expected 1 or {cfg.plant.m} values (one "
                          f"per input), got {len(opts.gamma)}")
    return run(opts, cfg, gains)
