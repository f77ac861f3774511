"""``gcs-service sitl``: a simulated session in one command, as ArduPilot's ``sim_vehicle.py``.

It starts one vehicle per ``--vehicles`` (real time, system ids 1..N, ports the OS picks), the
service serving all of them, and optionally the terminal monitor or the Foxglove view. Each
vehicle's MAVLink is forwarded to every ``--out`` endpoint (default ``udp:127.0.0.1:14550``,
where QGroundControl listens and where ``mavproxy.py --master=udp:127.0.0.1:14550`` attaches),
and what comes back from an ``--out`` endpoint goes to that vehicle, so a ground station sees
telemetry, heartbeats and the fault state, and can read and set parameters and inject faults.

Invariants
----------
* One forwarding socket per vehicle, on 127.0.0.1 and a port the OS picks; the vehicle has it
  as a configured peer, so telemetry flows before any ground station has said anything. A
  forwarding socket sends only to its vehicle and to the ``--out`` endpoints, and takes
  datagrams only from them; anything else is counted and dropped (trap P5).
* Every child is started by this process and is stopped by it: on SIGINT or SIGTERM (Ctrl-C),
  when a child exits, or when the monitor is quit, each child gets SIGTERM, then SIGKILL after
  ``STOP_TIMEOUT_S``, and is waited for, before this process exits. On Linux each child also
  gets SIGTERM from the kernel if this process dies first (``PR_SET_PDEATHSIG``).
* The first line on stdout is one JSON object (``"event": "listening"``) with the children's
  ports and process ids; what a person reads goes to stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import os
import signal
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ftc_common.errors import ConfigError
from ftc_common.io.endpoint import peer_addresses, print_listening
from ftc_common.paths import CONFIG_DIR_ENV, default_config, default_synth_gains
from gcs_service.runs.live import _listening, service_command, vehicle_command

Address = tuple[str, int]
DEFAULT_OUT = "udp:127.0.0.1:14550"
"""Where QGroundControl listens by default, and ArduPilot's SITL sends."""
STOP_TIMEOUT_S = 10.0
START_TIMEOUT_S = 60.0
_PR_SET_PDEATHSIG = 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default=default_config(),
        help=f"vehicle configuration (TOML); ${CONFIG_DIR_ENV} changes the "
        "default's directory",
    )
    p.add_argument("--gains", default=default_synth_gains(), help="gain file (TOML)")
    p.add_argument(
        "--vehicles",
        type=int,
        default=1,
        metavar="N",
        help="vehicles to start, system ids 1..N (default: 1)",
    )
    p.add_argument(
        "--out",
        action="append",
        default=None,
        metavar="udp:HOST:PORT",
        help=f"forward each vehicle's MAVLink there, repeatable (default: "
        f"{DEFAULT_OUT}, QGroundControl's port); udpout:HOST:PORT and "
        "udpout://HOST:PORT mean the same",
    )
    p.add_argument("--no-out", action="store_true", help="forward nowhere")
    p.add_argument(
        "--scenario",
        action="store_true",
        help="arm the configuration's [[scenario.faults]] and stop the vehicles "
        "after its duration_s (default: no fault, run until Ctrl-C)",
    )
    p.add_argument(
        "--gamma",
        default=None,
        help="Gamma of the service (default: the configuration's ftc.gamma)",
    )
    p.add_argument(
        "--no-ftc", action="store_true", help="monitor only: corrections are zero"
    )
    p.add_argument(
        "--monitor",
        action="store_true",
        help="run the terminal monitor in the foreground (quitting it ends the "
        "session)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="HOST:PORT",
        help="the service serves the Foxglove live view there (default when given: "
        "127.0.0.1:8765; needs the [viz] extra)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE",
        help="the service records the session as MCAP (default: no recording; needs the [viz] extra)",
    )
    p.add_argument(
        "--zenoh-listen",
        default="tcp/127.0.0.1:7447",
        metavar="ENDPOINT",
        help="the service's Zenoh endpoint (default: tcp/127.0.0.1:7447; port 0: "
        "the OS picks)",
    )
    p.add_argument(
        "--no-zenoh",
        action="store_true",
        help="the service publishes nothing on Zenoh (no --monitor then)",
    )
    p.add_argument(
        "--name",
        default="sitl",
        help="service name (default: sitl; its alarm log is alarms-NAME.jsonl)",
    )


@dataclass(frozen=True)
class SitlOptions:
    config: str
    gains: str
    vehicles: int = 1
    outs: tuple[Address, ...] = ()
    scenario: bool = False
    service_args: tuple[str, ...] = ()
    monitor: bool = False
    zenoh: bool = True


def parse_out(values: list[str] | None, none: bool) -> tuple[Address, ...]:
    """``--out`` values (MAVProxy's ``udp:HOST:PORT``, or ``udpout:``) as addresses."""
    if none:
        return ()
    out = []
    for value in values or [DEFAULT_OUT]:
        url = "udpout:" + value[len("udp:") :] if value.startswith("udp:") else value
        try:
            out += peer_addresses([url], "--out")
        except ConfigError:
            raise ConfigError(
                f"--out {value}: expected udp:HOST:PORT (as MAVProxy's --out), "
                "udpout:HOST:PORT or udpout://HOST:PORT"
            ) from None
    return tuple(out)


def options_from_args(args: argparse.Namespace) -> SitlOptions:
    if not 1 <= args.vehicles <= 32:
        raise ConfigError(f"--vehicles {args.vehicles}: expected 1..32")
    if args.monitor and args.no_zenoh:
        raise ConfigError(
            "--monitor reads the service's Zenoh documents: drop --no-zenoh"
        )
    extra: list[str] = ["--name", args.name]
    if args.no_zenoh:
        extra.append("--no-zenoh")
    else:
        extra += ["--zenoh-listen", args.zenoh_listen, "--zenoh-adminspace"]
    if args.gamma is not None:
        extra += ["--gamma", args.gamma]
    if args.no_ftc:
        extra.append("--no-ftc")
    if args.foxglove is not None:
        from gcs_service.viz import require
        from gcs_service.viz.address import parse_address

        require("foxglove", "--foxglove")
        host, port = parse_address(args.foxglove)
        extra += ["--foxglove", f"{host}:{port}"]
    if args.record is not None:
        extra += ["--record", str(args.record)]
    return SitlOptions(
        config=str(args.config),
        gains=str(args.gains),
        vehicles=args.vehicles,
        outs=parse_out(args.out, args.no_out),
        scenario=args.scenario,
        service_args=tuple(extra),
        monitor=args.monitor,
        zenoh=not args.no_zenoh,
    )


class Forwarder(asyncio.DatagramProtocol):
    """One vehicle's MAVLink to and from the ``--out`` endpoints (see the module's invariants)."""

    def __init__(self, outs: tuple[Address, ...]) -> None:
        self.outs = outs
        self.vehicle: Address | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.forwarded = {"to_out": 0, "to_vehicle": 0, "refused": 0, "send_errors": 0}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Address) -> None:
        t = self.transport
        if t is None:
            return
        addr = (addr[0], addr[1])
        if addr == self.vehicle:
            for out in self.outs:
                t.sendto(data, out)
            self.forwarded["to_out"] += 1
        elif addr in self.outs and self.vehicle is not None:
            t.sendto(data, self.vehicle)
            self.forwarded["to_vehicle"] += 1
        else:
            self.forwarded["refused"] += 1

    def error_received(self, exc: Exception) -> None:
        # An --out endpoint with nobody listening yet answers ICMP "port unreachable".
        self.forwarded["send_errors"] += 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """The kernel sends this child SIGTERM when its parent dies (Linux; elsewhere nothing)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


@dataclass
class Session:
    """The children of one ``sitl``, for stopping them all."""

    children: list[asyncio.subprocess.Process] = field(default_factory=list)

    async def start(
        self,
        cmd: list[str],
        *,
        stdout: Any = asyncio.subprocess.PIPE,
        stdin: Any = asyncio.subprocess.DEVNULL,
        stderr: Any = None,
    ) -> asyncio.subprocess.Process:
        proc = await asyncio.create_subprocess_exec(
            *cmd,
            stdout=stdout,
            stdin=stdin,
            stderr=stderr,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=_die_with_parent if sys.platform == "linux" else None,
        )
        self.children.append(proc)
        return proc

    async def stop(self) -> None:
        """SIGTERM to every child still running, newest first; SIGKILL after the timeout;
        each one waited for."""
        for proc in reversed(self.children):
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.children):
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()


async def run_async(opts: SitlOptions, stop: asyncio.Event | None = None) -> int:
    """Start the session, print its listening line, and run until a signal, ``stop``, a
    child's exit or the monitor's end; 0, or 1 if a child failed."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    session = Session()
    transports: list[asyncio.DatagramTransport] = []
    status = 0
    try:
        forwarders: list[Forwarder] = []
        for _ in range(opts.vehicles):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            fwd = Forwarder(opts.outs)
            transport, _ = await loop.create_datagram_endpoint(_factory(fwd), sock=sock)
            transports.append(transport)
            forwarders.append(fwd)
        vehicles = []
        for sysid, fwd in enumerate(forwarders, start=1):
            port = transport_port(transports[sysid - 1])
            cmd = vehicle_command(opts.config, opts.gains, "--sysid", str(sysid), "--peer",
                                  f"udpout://127.0.0.1:{port}", hold=False)
            cmd += (
                ["--scenario", "--exit-at-end"]
                if opts.scenario
                else ["--duration", "0"]
            )
            proc = await session.start(cmd)
            info = await _listening(proc, cmd, Path(os.devnull), START_TIMEOUT_S)
            fwd.vehicle = ("127.0.0.1", int(info["port"]))
            vehicles.append(
                {
                    "sysid": sysid,
                    "port": int(info["port"]),
                    "pid": proc.pid,
                    "forward_port": port,
                }
            )
        # Each sysid pinned to its vehicle's address, rather than learned.
        pinned = [arg for v in vehicles
                  for arg in ("--vehicle", f"{v['sysid']}=udpout://127.0.0.1:{v['port']}")]
        svc_cmd = service_command(opts.config, opts.gains, (), *pinned, *opts.service_args)
        service = await session.start(svc_cmd)
        sinfo = await _listening(service, svc_cmd, Path(os.devnull), START_TIMEOUT_S)
        line: dict[str, Any] = {
            "vehicles": vehicles,
            "service": {
                "port": sinfo["port"],
                "pid": service.pid,
                "zenoh": sinfo.get("zenoh", []),
            },
            "out": [f"{h}:{p}" for h, p in opts.outs],
        }
        if "foxglove" in sinfo:
            line["foxglove"] = sinfo["foxglove"]
        monitor = None
        if opts.monitor:
            mon_cmd = [sys.executable, "-m", "gcs_service.cli", "monitor"]
            for ep in sinfo.get("zenoh", []):
                mon_cmd += ["--connect", ep]
            monitor = await session.start(mon_cmd, stdout=None, stdin=None)
            line["monitor"] = {"pid": monitor.pid}
        line["pids"] = [p.pid for p in session.children]
        print_listening(sys.stdout, ("127.0.0.1", int(sinfo["port"])), **line)
        _tell(opts, line)
        waiters = [asyncio.ensure_future(p.wait()) for p in session.children]
        stopper = asyncio.ensure_future(stop.wait())
        await asyncio.wait([stopper, *waiters], return_when=asyncio.FIRST_COMPLETED)
        ended = [p for p in session.children if p.returncode is not None]
        if not stopper.done():
            stopper.cancel()
            for p in ended:
                if p is not monitor and not (opts.scenario and p.returncode == 0):
                    status = 1
                    print(
                        f"gcs-service sitl: process {p.pid} exited with {p.returncode}; "
                        "stopping the session",
                        file=sys.stderr,
                    )
        for w in waiters:
            w.cancel()
    finally:
        await session.stop()
        for t in transports:
            t.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    print("gcs-service sitl: stopped", file=sys.stderr)
    return status


def _factory(fwd: Forwarder) -> Callable[[], Forwarder]:
    return lambda: fwd


def transport_port(transport: asyncio.DatagramTransport) -> int:
    return int(transport.get_extra_info("sockname")[1])


def _tell(opts: SitlOptions, line: dict[str, Any]) -> None:
    err = sys.stderr
    for v in line["vehicles"]:
        print(
            f"gcs-service sitl: vehicle {v['sysid']} on udp 127.0.0.1:{v['port']}",
            file=err,
        )
    for out in line["out"]:
        print(
            f"gcs-service sitl: forwarding MAVLink to udp {out} (QGroundControl listens on "
            f"14550; MAVProxy: mavproxy.py --master=udp:{out})",
            file=err,
        )
    if line["service"]["zenoh"]:
        eps = " ".join(f"--connect {ep}" for ep in line["service"]["zenoh"])
        print(f"gcs-service sitl: Zenoh: gcs-service monitor {eps}", file=err)
    if "foxglove" in line:
        print(
            f"gcs-service sitl: Foxglove: open {line['foxglove']} (layout "
            "config/foxglove/ftc.json)",
            file=err,
        )
    print("gcs-service sitl: Ctrl-C stops everything", file=err)


def command(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    return asyncio.run(run_async(opts))
