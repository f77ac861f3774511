"""``sim-vehicle --fleet N``: N simulated vehicles in one process, as multi-instance SITL.

Vehicle i (0-based) has sysid ``--sysid + i``, listens on ``--listen`` port + i (port 0: a
port the OS picks for each), draws its sensor noise from seed ``--seed + i`` and has its own
codec (signing key and timestamp), peers, parameters, armed faults, correction guard and
watchdog, message intervals and reply budget: each is the :class:`~sim_vehicle.process._Runner`
that ``sim-vehicle`` runs for one vehicle. Only the plant's dynamics are batched
(:class:`~sim_vehicle.core.fleet.Fleet`), and one task steps them for every vehicle.

Invariants
----------
* A datagram reaches the vehicle whose port it was sent to and no other: there is no shared
  socket, and each vehicle's codec and peer table are its own.
* Lockstep: every stepping vehicle's sample is sent, then the fleet waits until each has its
  correction (or the lockstep timeout), then steps all of them at once. The step is taken
  inline by the datagram that brings the last missing correction. Real time: the fleet steps
  every stepping vehicle at each tick of one clock.
* A vehicle that holds (SIM_RUN = 0) or has reached its SIM_DURATION is left out of the step;
  with ``--exit-at-end`` the process ends when every vehicle has reached its end.
* Files that belong to one vehicle are named by it: ``{sysid}`` in ``--tlog`` and
  ``--key-file`` / ``--signing-ts-file`` is replaced by the vehicle's sysid. A key file shared
  by the fleet gets one timestamp file per vehicle (``<key-file>.<sysid>.ts``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from ftc_common.config import load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.io.endpoint import listen_address, peer_addresses, print_listening
from ftc_common.io.udp import Address
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig, signing_for_key_file
from ftc_common.mavlink.tlog import TlogWriter
from ftc_common.model.gains import load_gains
from sim_vehicle.core.fleet import MAX_FLEET, Fleet, fleet_settings
from sim_vehicle.core.requests import RequestLimits
from sim_vehicle.core.vehicle import VehicleSettings
from sim_vehicle.process import ProcessOptions, _check, _Runner

__all__ = ["FleetStepper", "fleet_addresses", "serve_fleet"]

logger = logging.getLogger(__name__)

_SYSID = "{sysid}"


def fleet_addresses(opts: ProcessOptions) -> list[Address]:
    """The listening address of each vehicle: ``--listen`` port + i (all 0: the OS picks).

    Raises
    ------
    ConfigError
        One line, if N is out of range, the ports leave 1..65535, or a ``--peer`` on the same
        host lies in the fleet's port range (a vehicle would send to itself or a sibling).
    """
    n = opts.fleet
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_FLEET:
        raise ConfigError(f"--fleet: expected 1..{MAX_FLEET} vehicles, got {n!r}")
    host, port = listen_address(opts.listen)
    if opts.listen_fd is not None:
        raise ConfigError(
            "--fleet: --listen-fd serves one vehicle; give --listen "
            "udpin://HOST:PORT (vehicle i listens on PORT + i)"
        )
    if port == 0:
        return [(host, 0)] * n
    last = port + n - 1
    if last > 65535:
        raise ConfigError(
            f"--fleet {n} from --listen port {port}: ports {port}..{last} "
            "leave 1..65535"
        )
    for peer in peer_addresses(opts.peers, "--peer"):
        if port <= peer[1] <= last and (peer[0] == host or host == "0.0.0.0"):
            raise ConfigError(
                f"--fleet {n}: --peer {peer[0]}:{peer[1]} collides with the "
                f"fleet's ports {port}..{last} on {host}"
            )
    return [(host, port + i) for i in range(n)]


def _per_vehicle(path: Path | None, sysid: int, option: str, n: int) -> Path | None:
    """``path`` with ``{sysid}`` replaced; a fleet of more than one needs it in ``option``."""
    if path is None:
        return None
    text = str(path)
    if _SYSID in text:
        return Path(text.replace(_SYSID, str(sysid)))
    if n > 1 and option == "--tlog":
        raise ConfigError(
            f"--tlog {path}: with --fleet {n}, the path needs {_SYSID}, "
            "replaced by each vehicle's sysid (one recording per vehicle)"
        )
    return path


def _signing(opts: ProcessOptions, sysid: int) -> SigningConfig | None:
    key = _per_vehicle(opts.key_file, sysid, "--key-file", opts.fleet or 1)
    if key is None:
        return None
    ts = _per_vehicle(opts.signing_ts_file, sysid, "--signing-ts-file", opts.fleet or 1)
    if (
        ts is not None
        and _SYSID not in str(opts.signing_ts_file)
        and (opts.fleet or 1) > 1
    ):
        raise ConfigError(
            f"--signing-ts-file {opts.signing_ts_file}: with --fleet, the path "
            f"needs {_SYSID} (each vehicle keeps its own signing timestamp)"
        )
    suffix = "ts" if _SYSID in str(opts.key_file) else f"{sysid}.ts"
    return signing_for_key_file(
        key,
        link_id=0,
        timestamp_suffix=suffix,
        timestamp_file=ts,
        require_signed=not opts.allow_unsigned_read,
    )


class FleetStepper:
    """Steps the vehicles of several runners together (see the module's invariants)."""

    def __init__(
        self,
        fleet: Fleet,
        runners: list[_Runner],
        opts: ProcessOptions,
        stop: asyncio.Event,
    ) -> None:
        self.fleet = fleet
        self.runners = runners
        self.lockstep = opts.lockstep
        self.exit_at_end = opts.exit_at_end
        self.timeout_s = opts.lockstep_timeout_ms / 1e3
        self.stop = stop
        self.loop = asyncio.get_running_loop()
        self.state = asyncio.Event()  # a vehicle's SIM_RUN or SIM_DURATION changed
        self.wake = asyncio.Event()  # ... or a correction arrived
        self.rounds = 0  # steps taken, inline or by the task
        self._deadline = 0.0
        self._anchor = self.loop.time()
        self._tick = 0
        for r in runners:
            r.fleet = self
            r.stop = stop
            r._state = self.state
            r._wake = self.wake

    def _stepping(self) -> list[int]:
        return [i for i, r in enumerate(self.runners) if r.v.stepping]

    def _emit(self) -> None:
        """Send every running vehicle's current sample once (the last one too, at its end),
        and start the round's deadline."""
        now = self.loop.time()
        for r in self.runners:
            v = r.v
            if v.running and r._sent_k != v.k:
                r._emit()
                r._anchor = now - v.t_s  # real time: sim_now runs from this sample
        self._deadline = now + self.timeout_s

    def _step(self, rows: list[int]) -> None:
        self.fleet.step(rows)
        self.rounds += 1

    def _all_answered(self) -> bool:
        for r in self.runners:
            v = r.v
            if v.stepping and not v.answered:
                return False
        return True

    def answered(self) -> None:
        """A vehicle's correction for its current sample arrived (from its datagram callback).
        Lockstep: the last one missing steps the fleet and sends the next samples now."""
        if not self.lockstep or self.stop.is_set() or not self._all_answered():
            return
        rows = self._stepping()
        if rows and all(self.runners[i]._sent_k == self.runners[i].v.k for i in rows):
            self._step(rows)
            self._emit()
        self.wake.set()

    async def _wait_state(self) -> None:
        self.state.clear()
        await self.state.wait()

    async def _wait_round(self) -> None:
        """Lockstep: until every stepping vehicle has its correction, the round was taken
        inline, or the timeout. Real time: until the next tick of the fleet's clock."""
        if self.lockstep:
            start = self.rounds
            while self.rounds == start and not self._all_answered():
                remaining = self._deadline - self.loop.time()
                if remaining <= 0:
                    for r in self.runners:
                        if r.v.stepping and not r.v.answered:
                            r.lockstep_timeouts += 1
                    return
                self.wake.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(remaining):
                        await self.wake.wait()
            return
        dt = self.runners[0].v.dt_s
        deadline = self._anchor + (self._tick + 1) * dt
        late = self.loop.time() - deadline
        if late > 1.0:
            self._anchor += late  # give up on the backlog rather than burst through it
            for r in self.runners:
                r.overruns += 1
            logger.warning("real time: %.3f s behind, re-anchored", late)
        elif late > dt:
            for r in self.runners:
                r.overruns += 1
        await asyncio.sleep(max(0.0, -late))

    async def run(self) -> None:
        """Send, wait for the round, step; until the stop (or every vehicle's end)."""
        while not self.stop.is_set():
            for r in self.runners:
                r.broadcast(r.v.take_notices())
            rows = self._stepping()
            if not rows:
                self._emit()
                if self.exit_at_end and all(r.v.at_end for r in self.runners):
                    logger.info("every vehicle's scenario complete, exiting")
                    self.stop.set()
                    return
                await self._wait_state()
                self._anchor = self.loop.time() - self._tick * self.runners[0].v.dt_s
                self._deadline = self.loop.time() + self.timeout_s
                continue
            self._emit()
            start = self.rounds
            await self._wait_round()
            self._tick += 1
            if self.rounds == start:
                self._step(
                    [
                        i
                        for i in self._stepping()
                        if self.runners[i]._sent_k == self.runners[i].v.k
                    ]
                )


async def serve_fleet(
    opts: ProcessOptions,
    *,
    announce: Callable[[list[Address]], None] | None = None,
    stop: asyncio.Event | None = None,
) -> int:
    """Run ``opts.fleet`` vehicles until SIGINT/SIGTERM, ``stop``, or (``exit_at_end``) the
    end of every vehicle's scenario; see :func:`sim_vehicle.process.serve`.

    ``announce`` gets the vehicles' bound addresses in sysid order; by default one JSON line
    ``{"event":"listening",...}`` with the first vehicle's address and ``"fleet"``, the list of
    ``{"sysid":..,"port":..}`` of all of them.
    """
    locals_ = fleet_addresses(opts)
    _, peers = _check(dataclasses.replace(opts, fleet=None))
    config = load_vehicle_config(opts.config_path)
    gains = load_gains(opts.gains_path, config.plant)
    duration = opts.duration_s
    if duration is None:
        duration = config.scenario.duration_s if opts.scenario else 0.0
    seed = config.scenario.seed if opts.seed is None else opts.seed
    base = VehicleSettings(
        sysid=opts.sysid,
        lockstep=opts.lockstep,
        hold=opts.hold,
        signing_required=opts.key_file is not None,
        allow_unsigned_read=opts.allow_unsigned_read,
        seed=seed,
        duration_s=duration,
        scenario_faults=opts.scenario,
    )
    settings = fleet_settings(base, len(locals_), seed)
    signings = [_signing(opts, s.sysid) for s in settings]
    tlogs = [
        _per_vehicle(opts.tlog, s.sysid, "--tlog", len(settings)) for s in settings
    ]
    fleet = Fleet(config, gains, settings)
    if announce is None:

        def announce(addrs: list[Address]) -> None:
            print_listening(
                sys.stdout,
                addrs[0],
                sysid=opts.sysid,
                fleet=[
                    {"sysid": s.sysid, "port": a[1]} for s, a in zip(settings, addrs)
                ],
            )

    loop = asyncio.get_running_loop()
    shared_stop = asyncio.Event()
    with contextlib.ExitStack() as files:
        runners: list[_Runner] = []
        for i, (v, local) in enumerate(zip(fleet.vehicles, locals_)):
            sysid = v.settings.sysid
            codec = files.enter_context(
                MavCodec(
                    system_id=sysid,
                    component_id=v.settings.compid,
                    signing=signings[i],
                    max_frames=RequestLimits().max_frames_per_datagram,
                )
            )
            tlog = None
            if tlogs[i] is not None:
                tlog = TlogWriter(tlogs[i])
                tlog.open()
                files.callback(tlog.close)
            one = dataclasses.replace(opts, sysid=sysid, busy_poll_us=0.0, fleet=None)
            runners.append(
                _Runner(one, v, codec, tlog, local, peers, signings[i] is not None)
            )
        stepper = FleetStepper(fleet, runners, opts, shared_stop)
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, shared_stop.set)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread: the caller stops us via ``stop``
        gc.freeze()
        try:
            async with contextlib.AsyncExitStack() as links:
                for r in runners:
                    await links.enter_async_context(r.link)
                announce([r.link.local_address for r in runners])
                async with asyncio.TaskGroup() as tg:
                    tasks = [tg.create_task(stepper.run())]
                    tasks += [tg.create_task(r.ticker()) for r in runners]
                    if stop is not None:

                        async def relay(external: asyncio.Event) -> None:
                            await external.wait()
                            shared_stop.set()

                        tasks.append(tg.create_task(relay(stop)))
                    await shared_stop.wait()
                    for t in tasks:
                        t.cancel()
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
    logger.info(
        "fleet of %d stopped after %d steps; lockstep timeouts %s",
        len(runners),
        stepper.rounds,
        [r.lockstep_timeouts for r in runners],
    )
    return max(r.exit_status for r in runners)
