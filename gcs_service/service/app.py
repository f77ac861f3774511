"""Run the ground-station service: MAVLink telemetry in, corrections out, alarms on Zenoh.

Invariants
----------
* Thin adapter: every decision is made by :class:`~gcs_service.core.channel.VehicleChannel`;
  this module moves bytes, reads the clock and publishes.
* It sends only to the vehicles it was configured with (``--vehicle udpout://...``);
  telemetry from any other address is dropped and counted.
* One ``asyncio.run``; the heartbeat/status task and the receive path live under one
  TaskGroup and end together on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import sys
import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.model.gains import GainSet, load_gains
from ftc_common.mavlink.codec import MavCodec
from ftc_common.io.netem import Netem, NetemSpec
from ftc_common.mavlink.signing import SigningConfig, load_key_file
from ftc_common.mavlink.telemetry import telemetry_messages
from ftc_common.mavlink.tlog import TlogWriter
from ftc_common.io.endpoint import listen_address, peer_addresses, print_listening
from ftc_common.io.udp import Address, UdpLink, busy_poll_budget_s

from gcs_service.core.detector import detector_for
from gcs_service.core.channel import OUTPUT_NAMES, VehicleChannel
from gcs_service.service.mavlink_adapter import (GCS_COMPID, GCS_SYSID, VEHICLE_COMPID, SampleAssembler, encode_correction, encode_heartbeat)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceOptions:
    listen: Address = ("127.0.0.1", 0)
    vehicles: tuple[Address, ...] = ()
    gamma: tuple[float, ...] | None = None
    """Per-input Gamma; None uses the configuration's ftc.gamma."""
    enabled: bool = True
    """False: monitor only, corrections are zero."""
    telemetry_timeout_s: float = 0.5
    key_file: Path | None = None
    tlog: Path | None = None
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


def vehicle_name(opts: ServiceOptions, sys_id: int) -> str:
    return opts.vehicle_names.get(sys_id, f"vehicle{sys_id}")


class Service:
    """The running service; ``handle_datagram`` is the hot path."""

    def __init__(self, opts: ServiceOptions, cfg: VehicleConfig, gains: GainSet,
                 bus: Any = None) -> None:
        self.opts, self.cfg, self.gains, self.bus = opts, cfg, gains, bus
        signing = None
        if opts.key_file is not None:
            ts_file = opts.key_file.with_name(opts.key_file.name + ".gcs.ts")
            signing = SigningConfig(key=load_key_file(opts.key_file), link_id=1,
                                    timestamp_file=ts_file)
        self.codec = MavCodec(system_id=opts.sys_id, component_id=GCS_COMPID, signing=signing)
        self.assembler = SampleAssembler()
        self.channels: dict[int, VehicleChannel] = {}
        self.address_of: dict[int, Address] = {}
        self.link: UdpLink | None = None
        self.tlog: TlogWriter | None = None
        self.foreign_datagrams = 0
        self.send_errors = 0
        self.started = time.monotonic()
        self._poll_s = busy_poll_budget_s(opts.busy_poll_us)
        self.detector = detector_for(cfg, gains)
        g = cfg.ftc.gamma if opts.gamma is None else np.asarray(opts.gamma, float)
        self.gamma = np.broadcast_to(np.asarray(g, float), (cfg.plant.m,)).copy()

    # ------------------------------------------------------------------ receive path

    def _new_channel(self, sys_id: int) -> VehicleChannel:
        return VehicleChannel(sys_id, self.cfg.plant, self.gains, self.detector, self.gamma,
                              self.cfg.rates.dt_s, self.cfg.ftc.u_add_limit,
                              enabled=self.opts.enabled,
                              telemetry_timeout_s=self.opts.telemetry_timeout_s)

    def _channel(self, sys_id: int) -> VehicleChannel:
        ch = self.channels.get(sys_id)
        if ch is None:
            ch = self.channels[sys_id] = self._new_channel(sys_id)
        return ch

    def warm_up(self, samples: int = 3) -> None:
        """Take a few synthetic samples through throwaway codecs, assembler and channel.

        The first sample otherwise pays for lazy imports, the codec's per-class plans and
        first-call paths in numpy and scipy (20-30 ms here), and a vehicle's first samples
        would miss its correction watchdog. Nothing of the service's own state is touched.
        """
        vehicle = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
        gcs = MavCodec(system_id=self.opts.sys_id, component_id=GCS_COMPID)
        asm, ch = SampleAssembler(), self._new_channel(1)
        dt_us = round(self.cfg.rates.dt_s * 1e6)
        for k in range(1, samples + 1):
            messages = telemetry_messages(k * dt_us, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
            datagram = b"".join(vehicle.encode(m) for m in messages)
            for sample in asm.feed_datagram(gcs.decode(datagram)):   # as handle_datagram
                out = ch.on_sample(sample, 0.0)
                if out is not None and out.correction is not None:
                    vehicle.decode(encode_correction(gcs, out.correction))

    def handle_datagram(self, data: bytes, addr: Address) -> None:
        self._handle_datagram(data, addr)
        if self._poll_s > 0 and self.link is not None:
            # Busy polling: the next datagram (a lockstep vehicle's next sample) is handled
            # as it comes, instead of after a sleep in the event loop.
            self.link.busy_poll(self._poll_s)

    def _handle_datagram(self, data: bytes, addr: Address) -> None:
        assert self.link is not None
        if addr not in self.link.allowed_peers:
            self.foreign_datagrams += 1
            return
        now = time.monotonic()
        frames = self.codec.decode(data)
        if self.tlog is not None:
            self.tlog.write_many([frame.raw for frame in frames], t_us=time.time_ns() // 1000)
        for sample in self.assembler.feed_datagram(frames):
            ch = self._channel(sample.sys_id)
            self.address_of[sample.sys_id] = addr
            out = ch.on_sample(sample, now)
            if out is None:
                continue
            if out.correction is not None:
                self._send(encode_correction(self.codec, out.correction), addr)
            if self.bus is not None:
                name = vehicle_name(self.opts, sample.sys_id)
                for ev in out.events:
                    self._publish_alarm(name, ev.as_dict())
                self.bus.publish_u_add(name, out.t_s, out.u_add)
                self.bus.publish_residual(name, out.t_s, out.e_y, out.statistic)

    def _publish_alarm(self, name: str, event: dict[str, Any]) -> None:
        try:
            self.bus.publish_alarm(name, event)
        except OSError as exc:   # the log failed; the alarm itself went out
            log.error("alarm log write failed: %s", exc)

    def _send(self, data: bytes, addr: Address | None = None) -> None:
        assert self.link is not None
        try:
            self.link.send(data, addr)
        except Exception as exc:  # noqa: BLE001 - a send failure must not stop the loop
            self.send_errors += 1
            log.warning("send to %s failed: %s", addr, exc)
            return
        if self.tlog is not None:
            self.tlog.write(data, t_us=time.time_ns() // 1000)

    # ------------------------------------------------------------------ timers

    def tick(self) -> None:
        """Once a second: heartbeat to every vehicle, link supervision, status."""
        now = time.monotonic()
        self._send(encode_heartbeat(self.codec))
        for sys_id, ch in self.channels.items():
            name = vehicle_name(self.opts, sys_id)
            events = ch.on_tick(now)
            if self.bus is None:
                continue
            for ev in events:
                self._publish_alarm(name, ev.as_dict())
            st = ch.status()
            st.update({"t_s": (ch._last_t_us or 0) * 1e-6, "uptime_s": now - self.started,
                       "mavlink_drops": self.codec.counters.as_dict(),
                       "foreign_datagrams": self.foreign_datagrams,
                       "incomplete_samples": self.assembler.counters.incomplete_dropped,
                       "non_finite_samples": self.assembler.counters.non_finite,
                       "signing": self.codec.signing_active,
                       "gamma": self.gamma.tolist(), "ftc_enabled": self.opts.enabled,
                       "gain_set": self.gains.name, "units": {"uptime_s": "s"}})
            self.bus.publish_status(name, st)

    def gains_document(self, vehicle: str) -> dict[str, Any]:
        doc = self.gains.as_dict()
        doc.pop("detector", None)
        return {"schema": "ftc.gains/1", "vehicle": vehicle, "gamma": self.gamma.tolist(),
                "channels": {"y": list(OUTPUT_NAMES), "u": ["delta_c", "delta_l"]}, **doc}

    # ------------------------------------------------------------------ lifecycle

    async def run(self, stop: asyncio.Event, ready: Any = None) -> None:
        link = UdpLink(on_datagram=self.handle_datagram, local=self.opts.listen,
                       peers=self.opts.vehicles)
        if self.opts.netem is not None:
            link.netem = Netem(self.opts.netem)
        async with link:
            self.link = link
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
                self.link = None

    async def _ticker(self, stop: asyncio.Event) -> None:
        """Tick once a second after the first (which :meth:`run` does itself)."""
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=1.0)
            except TimeoutError:
                self.tick()


# ---------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="config/vtol.toml")
    p.add_argument("--gains", default="config/gains/synth.toml")
    p.add_argument("--listen", default="udpin://127.0.0.1:14550",
                   help="local MAVLink endpoint (port 0: the OS picks)")
    p.add_argument("--vehicle", action="append", default=[], metavar="URL",
                   help="vehicle endpoint udpout://HOST:PORT (repeatable)")
    p.add_argument("--gamma", default=None, help="per-input Gamma, e.g. 10 or 10,5")
    p.add_argument("--no-ftc", action="store_true", help="monitor only: corrections are zero")
    p.add_argument("--telemetry-timeout-ms", type=float, default=500.0)
    p.add_argument("--key-file", type=Path, default=None, help="MAVLink 2 signing key")
    p.add_argument("--tlog", type=Path, default=None, help="record the session as a .tlog")
    p.add_argument("--zenoh-listen", action="append", default=None,
                   help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-connect", action="append", default=[])
    p.add_argument("--zenoh-mode", default="peer", choices=("peer", "client", "router"))
    p.add_argument("--zenoh-config", type=Path, default=None,
                   help="TOML file whose [zenoh] table configures the session")
    p.add_argument("--no-zenoh", action="store_true")
    p.add_argument("--alarm-log", type=Path, default=Path("ftc_alarms.jsonl"))
    p.add_argument("--name", default="gcs", help="service name (liveliness token)")
    p.add_argument("--busy-poll-us", type=float, default=0.0, metavar="US",
                   help="after each datagram, poll for the next one for up to US microseconds "
                        "before sleeping (default 0: off); for a service with a CPU to itself "
                        "serving a lockstep vehicle")
    p.add_argument("--netem", default=None, metavar="SPEC",
                   help="emulate a bad link on what the service sends, e.g. "
                        "loss=0.1,delay=20ms,jitter=10ms,seed=1")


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
    if any(str(e).endswith(":0") for e in table.get("listen", [])):
        table.setdefault("adminspace", True)   # so the bound port can be reported
    return ZenohConfig.from_mapping(table, source=source)


def options_from_args(args: argparse.Namespace) -> ServiceOptions:
    listen = listen_address(args.listen)
    vehicles = peer_addresses(args.vehicle, "--vehicle", required=True)
    busy_poll_budget_s(args.busy_poll_us)
    return ServiceOptions(
        listen=listen, vehicles=tuple(vehicles), gamma=_parse_gamma(args.gamma),
        enabled=not args.no_ftc, telemetry_timeout_s=args.telemetry_timeout_ms / 1000.0,
        key_file=args.key_file, tlog=args.tlog,
        zenoh=None if args.no_zenoh else zenoh_config_from_args(args),
        alarm_log=args.alarm_log, service_name=args.name,
        netem=None if args.netem is None else NetemSpec.parse(args.netem),
        busy_poll_us=args.busy_poll_us)


def run(opts: ServiceOptions, cfg: VehicleConfig, gains: GainSet) -> int:
    """Run until SIGINT/SIGTERM. Prints one JSON line when listening."""
    from contextlib import ExitStack

    with ExitStack() as stack:
        bus = None
        service = Service(opts, cfg, gains)
        stack.callback(service.codec.close)
        service.warm_up()
        # Everything allocated so far lives as long as the process: keep it out of the cyclic
        # collector, so that a full collection in the hot path has only the new objects to scan.
        gc.freeze()
        if opts.zenoh is not None:
            from gcs_service.bus.alarm_log import AlarmLog
            from gcs_service.bus.zenoh_bus import StreamChannels, ZenohBus

            alarm_log = stack.enter_context(AlarmLog(opts.alarm_log)) if opts.alarm_log else None
            bus = stack.enter_context(ZenohBus(
                opts.zenoh, service_name=opts.service_name, alarm_log=alarm_log,
                gains_provider=service.gains_document,
                u_add_channels=StreamChannels(("delta_c", "delta_l"), ("1", "1")),
                residual_channels=StreamChannels(OUTPUT_NAMES, ("m/s", "m/s", "rad"))))
            service.bus = bus
        if opts.tlog is not None:
            service.tlog = stack.enter_context(TlogWriter(opts.tlog))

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
                        info["zenoh"] = list(opts.zenoh.listen)
                print_listening(sys.stdout, addr, **info)

            await service.run(stop, ready)

        asyncio.run(main())
    return 0


def command(args: argparse.Namespace) -> int:
    cfg = load_vehicle_config(args.config)
    gains = load_gains(args.gains, cfg.plant)
    return run(options_from_args(args), cfg, gains)
