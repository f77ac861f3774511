"""The ``sim-vehicle`` process: the pure :class:`~sim_vehicle.core.vehicle.Vehicle` behind UDP, a codec
and a clock.

Invariants
----------
* One ``asyncio.run``; the stepper and the 1 Hz ticker run under one ``TaskGroup``; the socket,
  the codec (signing timestamp) and the tlog are context-managed and closed on every exit path.
* Datagrams go only to configured peers, peers authenticated by a verified signed frame, or
  (signing off) peers learned from a valid HEARTBEAT (trap P5). An added peer expires after
  ``peer_timeout_ms`` without such a frame (signing off: without any valid frame), checked
  once a second; its message intervals and reply budget go with it. Replies go to their sender
  only if it is such a peer; the PARAM_VALUE answering a PARAM_SET goes to every peer. The one
  datagram to another address is the STATUSTEXT telling a sender whose signature verified that
  its stream is refused as stale, at most one a second.
* A frame from a sender that is not a peer is not acted upon and not answered. The work per
  datagram is bounded (the codec looks at 16 frames at most) and so are the replies per peer
  (:class:`~sim_vehicle.core.requests.RequestGate`). Replies leave through a queue drained a
  few frames per event-loop callback, so that a sample due meanwhile is sent between them.
* The fault state goes to every peer on change and once per simulated second while stepping
  (the vehicle core queues it), once per wall-clock second otherwise (the ticker).
* Lockstep: sample k is sent once, then the vehicle waits for its correction or for the
  lockstep timeout, then advances. Real time: interval k ends at ``anchor + (k+1) dt`` on the
  loop clock; a late tick is caught up by stepping and counted as an overrun. Sleeping until
  the next tick is the only sleep.
* The first line on stdout is ``{"event":"listening",...}``; logs go to stderr.
* A codec whose signing was switched off (``SigningError``, trap P1) stops the process with
  exit status 1: it fails closed.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import signal
import socket
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ftc_common.config import load_vehicle_config
from ftc_common.errors import ConfigError, LinkError, SigningError
from ftc_common.model.gains import load_gains
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig, signing_for_key_file
from ftc_common.mavlink.tlog import TLOG_CLOCKS, TlogWriter
from ftc_common.io.netem import Netem, NetemSpec
from ftc_common.io.endpoint import listen_address, peer_addresses, print_listening
from ftc_common.io.udp import DEFAULT_MAX_PEERS, Address, UdpLink, busy_poll_budget_s
from ftc_common import paths

from sim_vehicle.core.requests import RequestGate, RequestLimits
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

__all__ = ["ProcessOptions", "run", "serve"]

logger = logging.getLogger(__name__)

_TICK_S = 1.0            # heartbeat (real time / holding) and drop-report period, wall clock
_MAX_BEHIND_S = 1.0      # real time: further behind than this, re-anchor instead of bursting
_REPLY_CHUNK = 8         # reply frames sent per event-loop callback
_READS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ")   # what --allow-unsigned-read lets through
_MAX_QUEUED_REPLIES = 4096  # beyond this, replies are dropped (the budgets keep it far away)


@dataclass(frozen=True, slots=True)
class ProcessOptions:
    """Everything ``sim-vehicle`` is started with (the CLI flags, typed)."""

    config_path: Path = field(default_factory=lambda: Path(paths.default_config()))
    """The vehicle file (default: the configuration set's ``vtol.toml``)."""
    gains_path: Path = field(default_factory=lambda: Path(paths.default_synth_gains()))
    sysid: int = 1
    listen: str = "udpin://127.0.0.1:14560"
    listen_fd: int | None = None
    """An inherited, bound UDP socket to serve on instead of binding ``listen``."""
    peers: tuple[str, ...] = ()
    lockstep: bool = False
    lockstep_timeout_ms: float = 1000.0
    """Wall-clock wait for the correction of a sample before advancing without it (ms)."""
    busy_poll_us: float = 0.0
    """Lockstep: after sending a sample, poll the socket for its correction for up to this
    long (µs) before sleeping in the event loop; 0 = off. For a vehicle with a CPU to itself."""
    hold: bool = False
    exit_at_end: bool = False
    duration_s: float | None = None
    """SIM_DURATION at start (s, 0 = forever); None = 0, or the scenario's with ``scenario``."""
    scenario: bool = False
    """Arm the configuration's [[scenario.faults]] and default SIM_DURATION to its duration_s."""
    seed: int | None = None
    key_file: Path | None = None
    signing_ts_file: Path | None = None
    allow_unsigned_read: bool = False
    tlog: Path | None = None
    tlog_clock: str | None = None
    """How tlog records are stamped: "sim" (the wall time at start plus the simulated time) or
    "wall"; None is "sim" in lockstep, so that a player replays the run at the speed of the
    simulated flight, and "wall" in real time."""
    netem: str | None = None
    """Emulated loss/delay/reordering on what the vehicle sends, e.g. loss=0.1,delay=20ms."""
    max_peers: int = DEFAULT_MAX_PEERS
    """Peers the vehicle adds (authenticated or learned) at most, besides ``peers``."""
    peer_timeout_ms: float = 5000.0
    """An added peer not heard from for this long (ms, wall clock) is forgotten."""
    fleet: int | None = None
    """Host this many vehicles (``--fleet``, :mod:`sim_vehicle.fleet`); None: one vehicle."""


def _now_us() -> int:
    return time.time_ns() // 1000


class _Runner:
    """The live vehicle: callbacks from the socket and the two timed loops."""

    def __init__(self, opts: ProcessOptions, vehicle: Vehicle, codec: MavCodec,
                 tlog: TlogWriter | None, local: Address, peers: list[Address], signing: bool,
                 sock: socket.socket | None = None) -> None:
        self.opts = opts
        self.v = vehicle
        self.codec = codec
        self.tlog = tlog
        self.signing = signing
        # Without signing a valid HEARTBEAT is the only credential; with it, a verified signature.
        self.link = UdpLink(on_datagram=self._on_datagram, local=local, peers=peers,
                            learn_peers=not signing, max_peers=opts.max_peers,
                            peer_timeout_s=opts.peer_timeout_ms / 1e3, sock=sock)
        self.gate = RequestGate(RequestLimits(), len(vehicle.params))
        self._replies: deque[tuple[Any, Address]] = deque()
        self._draining = False              # a drain of the reply queue is scheduled
        if opts.netem is not None:
            self.link.netem = Netem(NetemSpec.parse(opts.netem))
        self.loop = asyncio.get_running_loop()
        self.stop = asyncio.Event()
        self._state = asyncio.Event()       # SIM_RUN or SIM_DURATION changed what is due
        self._wake = asyncio.Event()        # ... or the correction for the current sample arrived
        self._anchor = self.loop.time()     # real time: loop time of simulated t = 0
        self._last_beat = -1e9              # loop time of the last heartbeat sent
        self._sent_k = -1                   # the sample last sent
        self._deadline = 0.0                # lockstep: loop time to give up waiting for its answer
        self._dt_us = round(vehicle.dt_s * 1e6)
        self._poll_s = busy_poll_budget_s(opts.busy_poll_us) if opts.lockstep else 0.0
        clock = opts.tlog_clock or ("sim" if opts.lockstep else "wall")
        self._tlog_sim = clock == "sim"
        self._tlog_anchor_us = _now_us()    # "sim": unix time of simulated t = 0
        self._readers_told: set[Address] = set()
        self.exit_status = 0
        self.overruns = 0
        self.lockstep_timeouts = 0
        self.encode_errors = 0
        self.replies_refused = 0
        self.replies_dropped = 0
        self.tlog_errors = 0
        self.fleet: Any = None
        """The :class:`sim_vehicle.fleet.FleetStepper` that steps this vehicle with others
        (``--fleet``), or None: this runner steps its vehicle itself."""

    # -- sending ----------------------------------------------------------------------------

    def _fail_closed(self, exc: SigningError) -> None:
        logger.critical("%s", exc)
        self.exit_status = 1
        self.stop.set()

    def _encode(self, msgs: list[Any]) -> list[bytes]:
        frames = []
        for m in msgs:
            try:
                frames.append(self.codec.encode(m))
            except SigningError as exc:
                self._fail_closed(exc)
                return []
            except LinkError as exc:     # a field that does not fit (e.g. |y| > float32 max)
                self.encode_errors += 1
                if self.encode_errors <= 10:
                    logger.warning("cannot encode %s: %s", m.get_type(), exc)
        return frames

    def _encode_sample(self) -> list[bytes]:
        """The current sample's three frames, or none if a value does not fit the wire."""
        try:
            payloads = self.v.sample_payloads()
        except LinkError as exc:        # e.g. |y| > float32 max: the sample cannot be sent
            self.encode_errors += 1
            if self.encode_errors <= 10:
                logger.warning("cannot encode sample k=%d: %s", self.v.k, exc)
            return []
        try:
            return self.codec.encode_payloads(payloads)
        except SigningError as exc:
            self._fail_closed(exc)
            return []

    def _record(self, frames: list[bytes]) -> None:
        if self.tlog is None:
            return
        # In simulated time a record carries the time of the current sample: a correction the
        # time of the sample it answers, the next sample the next interval's.
        t_us = self._tlog_anchor_us + self.v.t_us if self._tlog_sim else _now_us()
        try:
            self.tlog.write_many(frames, t_us=t_us)
        except LinkError as exc:
            self.tlog_errors += 1
            if self.tlog_errors == 1:
                logger.error("%s", exc)

    def _send(self, frames: list[bytes], addr: Address | None) -> None:
        if not frames:
            return
        try:
            sent = self.link.send(b"".join(frames), addr)
        except LinkError:
            self.replies_refused += 1    # sender is not an allowed peer, or the link closed
            return
        if sent:
            self._record(frames)

    def _reply(self, msgs: list[Any], addr: Address) -> None:
        """Queue replies for ``addr``; the first few go at once if nothing is queued before
        them, the rest a few per event-loop callback (:meth:`_drain`)."""
        if len(self._replies) + len(msgs) > _MAX_QUEUED_REPLIES:
            self.replies_dropped += len(msgs)
            return
        self._replies.extend((m, addr) for m in msgs)
        if not self._draining:
            self._drain()

    def _drain(self) -> None:
        """Send up to _REPLY_CHUNK queued replies, and schedule the rest for the next round of
        the event loop: between two rounds the loop runs what is due, the next sample first."""
        self._draining = False
        queue = self._replies
        for _ in range(min(_REPLY_CHUNK, len(queue))):
            msg, addr = queue.popleft()
            for f in self._encode([msg]):
                self._send([f], addr)
        if queue and not self.stop.is_set():
            self._draining = True
            self.loop.call_soon(self._drain)

    def broadcast(self, msgs: list[Any]) -> None:
        """Send to every allowed peer, one datagram per message (telemetry: :meth:`send_sample`)."""
        for f in self._encode(msgs):
            self._send([f], None)

    def _emit(self) -> None:
        """Send the current sample (once per sample), preceded in lockstep by the heartbeat
        of every simulated second, and start its lockstep deadline."""
        v = self.v
        if self.opts.lockstep and v.t_us % 1_000_000 < self._dt_us:
            self._heartbeat()             # 1 Hz of simulated time
        self.send_sample(self._encode_sample())
        self._sent_k = v.k
        self._restart_deadline()

    def _restart_deadline(self) -> None:
        """Lockstep: a sample sent before a pause (SIM_RUN = 0, or the end) gets the whole
        timeout again when stepping resumes."""
        self._deadline = self.loop.time() + self.opts.lockstep_timeout_ms / 1e3

    def send_sample(self, frames: list[bytes]) -> None:
        """The sample's frames as one datagram to every peer; on a link with message intervals
        set (MAV_CMD_SET_MESSAGE_INTERVAL) only the frames due on it, and nothing if none is."""
        streams = self.v.streams
        if not streams.active or len(frames) != len(streams.msg_ids):
            self._send(frames, None)
            return
        t_us = self.v.t_us
        whole: bytes | None = None
        sent_all = False                  # some peer took every frame: all are recorded
        used: list[bool] | None = None    # else the frames some peer took
        for peer in self.link.allowed_peers:
            due = streams.select(peer, t_us)
            if due is None:
                if whole is None:
                    whole = b"".join(frames)
                data = whole
            elif not any(due):
                continue
            else:
                data = b"".join([f for f, d in zip(frames, due) if d])
            try:
                self.link.send(data, peer)
            except LinkError:
                self.replies_refused += 1
                continue
            if due is None:
                sent_all = True
            elif not sent_all:
                used = list(due) if used is None else [u or d for u, d in zip(used, due)]
        if sent_all:
            self._record(frames)
        elif used is not None:
            self._record([f for f, u in zip(frames, used) if u])

    def _heartbeat(self, addr: Address | None = None) -> None:
        self._last_beat = self.loop.time()
        for f in self._encode([self.v.heartbeat()]):
            self._send([f], addr)

    # -- receiving --------------------------------------------------------------------------

    def sim_now(self) -> float:
        """Current simulated time: the sample time, or the clock while stepping in real time."""
        if self.opts.lockstep or not self.v.stepping:
            return self.v.t_s
        return max(self.v.t_s, self.loop.time() - self._anchor)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        self._handle_datagram(data, addr)
        if self._poll_s > 0:
            # Busy polling (lockstep only): while the sample just sent waits for its
            # correction, poll for it instead of sleeping in the event loop; each answer steps
            # and sends the next sample, so the exchange goes on inline until an answer is
            # late, or the end.
            v = self.v
            self.link.busy_poll(self._poll_s, lambda: not v.answered and self._sample_pending())

    def _sample_pending(self) -> bool:
        """Lockstep, stepping, and the current sample sent: its answer decides what is next."""
        v = self.v
        return (self.opts.lockstep and v.stepping and self._sent_k == v.k
                and not self.stop.is_set())

    def _handle_datagram(self, data: bytes, addr: Address) -> None:
        try:
            frames = self.codec.decode(data)
        except SigningError as exc:
            self._fail_closed(exc)
            return
        v = self.v
        before = (v.running, v.at_end)
        was_stepping = before[0] and not before[1]
        self._record([frame.raw for frame in frames])
        if self.codec.stale_streams:
            self._tell_refused(addr)
        link, gate = self.link, self.gate
        now = self.loop.time()
        for frame in frames:
            allowed = addr in link.allowed_peers
            # A signature proves who made a frame, not who sent it: a frame signed for another
            # vehicle and relayed here must not make its relayer a peer (P5). Only frames
            # addressed to this vehicle, broadcast, or untargeted (HEARTBEAT) authenticate.
            if frame.signed and getattr(frame.msg, "target_system", 0) in (0, self.opts.sysid):
                link.authenticate_peer(addr)      # or restarts its silence
            elif not self.signing:
                if frame.name == "HEARTBEAT":
                    link.learn_peer(addr)
                elif allowed:
                    link.touch_peer(addr)
            peer = addr in link.allowed_peers
            if not allowed and peer:
                self._heartbeat(addr)     # a new peer need not wait a second to find us
            if not gate.admit(frame, addr, peer=peer, now_s=now):
                if not peer and not frame.signed and frame.name in _READS:
                    self._unanswered_reader(frame.name, addr)
                continue                  # not a peer, or over its reply budget
            replies = v.handle(frame, self.sim_now(), addr)
            notices = v.take_notices()          # a PARAM_SET's echo, to every peer
            if replies or notices:
                gate.spend(addr, len(replies) + len(notices), now)
            self.broadcast(notices)             # before the reason why, if any
            if replies:
                self._reply(replies, addr)
        stepping = v.stepping
        if stepping and not was_stepping:
            self._anchor = self.loop.time() - v.t_s    # real time resumes from here
        if self.fleet is not None:
            if v.answered:
                self.fleet.answered()     # the fleet steps every vehicle together
        elif v.answered and self._sample_pending():
            # Lockstep: the answer to the current sample is here, so step and send the next
            # sample now, without a round through the event loop to the stepper task (which
            # keeps waiting, and only acts on a timeout, a mode change or the end).
            v.advance()
            self._emit()
        if (v.running, v.at_end) != before:
            self._state.set()
            self._wake.set()
        if v.answered:
            self._wake.set()
        self.broadcast(v.take_notices())

    def _unanswered_reader(self, name: str, addr: Address) -> None:
        """With signing and ``--allow-unsigned-read``: an unsigned read from an address that
        is not a peer is let through, but its replies cannot go out (unsigned senders are never
        learned). Say once per address what would serve it."""
        if not self.signing or addr in self._readers_told or len(self._readers_told) >= 16:
            return
        self._readers_told.add(addr)
        logger.warning("unsigned %s from %s:%d not answered: with --key-file, replies go only "
                       "to configured or authenticated peers; to serve this reader, also give "
                       "--peer udpout://%s:%d", name, addr[0], addr[1], addr[0], addr[1])

    def _tell_refused(self, addr: Address) -> None:
        """A signed frame from ``addr`` verified but was refused as a stale stream: tell the
        sender why (at most once a second; it holds the key, though it need not be a peer)."""
        stale = self.codec.stale_streams[-1]
        msgs = self.v.signing_refused(stale.behind_s, stale.local_ahead_s > 60.0,
                                      self.loop.time())
        frames = self._encode(msgs)
        if not frames:
            return
        try:
            self.link.send_unlisted(b"".join(frames), addr)
        except LinkError:
            self.replies_refused += 1
            return
        self._record(frames)

    # -- loops ------------------------------------------------------------------------------

    async def _wait_state(self) -> None:
        self._state.clear()
        await self._state.wait()

    async def _wait_interval(self) -> None:
        """Lockstep: until the correction arrives or the timeout. Real time: until the tick."""
        v = self.v
        if self.opts.lockstep:
            # The deadline is the current sample's: a sample stepped to and sent by the
            # datagram callback while this waits brings its own.
            while v.stepping and not v.answered:
                remaining = self._deadline - self.loop.time()
                if remaining <= 0:
                    self.lockstep_timeouts += 1
                    break
                self._wake.clear()
                try:
                    async with asyncio.timeout(remaining):  # no task per wait, unlike wait_for
                        await self._wake.wait()
                except TimeoutError:
                    pass
            return
        deadline = self._anchor + (self.v.k + 1) * self.v.dt_s
        late = self.loop.time() - deadline
        if late > _MAX_BEHIND_S:
            self.overruns += 1
            self._anchor += late          # give up on the backlog rather than burst through it
            logger.warning("real time: %.3f s behind, re-anchored (%d overruns)", late, self.overruns)
        elif late > self.v.dt_s:
            self.overruns += 1            # caught up by stepping at once
        # Always yield, also when late: datagrams must be served while catching up.
        await asyncio.sleep(max(0.0, -late))

    async def stepper(self) -> None:
        """Send each sample once, wait for its answer (lockstep) or its tick, then advance."""
        v = self.v
        while not self.stop.is_set():
            if not v.running:
                await self._wait_state()
                self._restart_deadline()
                continue
            if self._sent_k != v.k:
                self._emit()
            self.broadcast(v.take_notices())
            if v.at_end:
                if self.opts.exit_at_end:
                    logger.info("scenario complete at t=%.3f s, exiting", v.t_s)
                    self.stop.set()
                    return
                await self._wait_state()
                self._restart_deadline()
                continue
            k = v.k
            await self._wait_interval()
            if v.stepping and v.k == k:   # SIM_RUN may have dropped to 0 while waiting, or
                v.advance()               # the datagram callback stepped already

    def _link_drops(self) -> dict[str, int]:
        """The codec's drop counters (everything but ``accepted``) and the request gate's."""
        drops = self.codec.counters.as_dict()
        drops.pop("accepted", None)
        drops.update(self.gate.drops)
        return drops

    def expire_peers(self) -> None:
        """Forget the peers silent for the peer timeout, with their intervals and budgets."""
        self.link.expire_peers()
        allowed = self.link.allowed_peers
        self.v.streams.retain(allowed)
        self.gate.retain(allowed)

    async def ticker(self) -> None:
        """Wall-clock 1 Hz: peer expiry, heartbeat when the stepper sent none, drop report
        when changed."""
        next_tick = self.loop.time()
        while True:
            self.expire_peers()
            if self.loop.time() - self._last_beat >= 0.9 * _TICK_S:
                self._heartbeat()
            if not self.v.stepping:       # stepping, the vehicle sends it each simulated second
                self.broadcast(self.v.fault_report())
            self.broadcast(self.v.drop_report(self._link_drops()))
            next_tick += _TICK_S
            await asyncio.sleep(max(0.0, next_tick - self.loop.time()))

    async def _relay(self, external: asyncio.Event) -> None:
        await external.wait()
        self.stop.set()

    async def main(self, announce: Callable[[Address], None], external_stop: asyncio.Event | None
                   ) -> None:
        async with self.link:
            announce(self.link.local_address)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self.stepper()), tg.create_task(self.ticker())]
                if external_stop is not None:
                    tasks.append(tg.create_task(self._relay(external_stop)))
                await self.stop.wait()
                for t in tasks:
                    t.cancel()
        logger.info("stopped at t=%.3f s: drops %s, overruns %d, lockstep timeouts %d, "
                    "peers refused %d, peers expired %d",
                    self.v.t_s, self.v.drop_counts(self._link_drops()), self.overruns,
                    self.lockstep_timeouts, self.link.counters.peers_refused,
                    self.link.counters.peers_expired)


def _signing(opts: ProcessOptions) -> SigningConfig | None:
    if opts.key_file is None:
        return None
    # With unsigned reads allowed the codec must let unsigned frames through; the vehicle
    # then requires frame.signed for every write itself.
    return signing_for_key_file(opts.key_file, link_id=0, timestamp_suffix="ts",
                                timestamp_file=opts.signing_ts_file,
                                require_signed=not opts.allow_unsigned_read)


def build_vehicle(opts: ProcessOptions) -> Vehicle:
    """Load configuration and gains and build the vehicle (raises ConfigError)."""
    config = load_vehicle_config(opts.config_path)
    gains = load_gains(opts.gains_path, config.plant)
    duration = opts.duration_s
    if duration is None:
        duration = config.scenario.duration_s if opts.scenario else 0.0
    settings = VehicleSettings(
        sysid=opts.sysid, lockstep=opts.lockstep, hold=opts.hold,
        signing_required=opts.key_file is not None, allow_unsigned_read=opts.allow_unsigned_read,
        seed=opts.seed, duration_s=duration, scenario_faults=opts.scenario)
    return Vehicle(config, gains, settings)


def _check(opts: ProcessOptions) -> tuple[Address, list[Address]]:
    if not 1 <= opts.sysid <= 255:
        raise ConfigError(f"--sysid: expected 1..255, got {opts.sysid}")
    busy_poll_budget_s(opts.busy_poll_us)
    if not 0 < opts.lockstep_timeout_ms <= 60_000:
        raise ConfigError("--lockstep-timeout-ms: expected 0 < ms <= 60000, "
                          f"got {opts.lockstep_timeout_ms:g}")
    if opts.duration_s is not None and not 0 <= opts.duration_s <= 1e6:
        raise ConfigError(f"--duration: expected 0..1e6 s (0 = forever), got {opts.duration_s:g}")
    if opts.seed is not None and not 0 <= opts.seed <= 1 << 24:
        raise ConfigError(f"--seed: expected 0..{1 << 24} (SIM_SEED is an exact float32), got {opts.seed}")
    if opts.tlog_clock not in (None, *TLOG_CLOCKS):
        raise ConfigError(f"--tlog-clock: expected one of {', '.join(TLOG_CLOCKS)}, "
                          f"got {opts.tlog_clock!r}")
    if opts.netem is not None:
        NetemSpec.parse(opts.netem)          # refuse a bad spec before anything starts
    if isinstance(opts.max_peers, bool) or not isinstance(opts.max_peers, int) \
            or not 0 <= opts.max_peers <= 1024:
        raise ConfigError(f"--max-peers: expected 0..1024, got {opts.max_peers}")
    if not 0 < opts.peer_timeout_ms <= 3_600_000:
        raise ConfigError("--peer-timeout-ms: expected 0 < ms <= 3600000, "
                          f"got {opts.peer_timeout_ms:g}")
    return listen_address(opts.listen), peer_addresses(opts.peers, "--peer")


def inherited_socket(fd: int) -> socket.socket:
    """The bound UDP socket inherited as file descriptor ``fd`` (``--listen-fd``).

    Raises
    ------
    ConfigError
        If ``fd`` is not an open, bound IPv4 UDP socket.
    """
    try:
        sock = socket.socket(fileno=fd)
    except OSError as exc:
        raise ConfigError(f"--listen-fd {fd}: not an open socket ({exc.strerror or exc})") from None
    if sock.family != socket.AF_INET or sock.type != socket.SOCK_DGRAM or sock.getsockname()[1] == 0:
        sock.detach()                     # not ours to close
        raise ConfigError(f"--listen-fd {fd}: expected a bound IPv4 UDP socket")
    return sock




async def serve(opts: ProcessOptions, *, announce: Callable[[Address], None] | None = None,
                stop: asyncio.Event | None = None) -> int:
    """Run the vehicle until SIGINT/SIGTERM, ``stop``, or the end with ``exit_at_end``.

    Parameters
    ----------
    opts : the options.
    announce : called with the bound address once listening; default prints the JSON line.
    stop : optional event that stops the vehicle when set (for embedding and tests).

    Returns
    -------
    int
        0 on a clean stop, 1 if signing failed closed.

    Raises
    ------
    ConfigError
        For bad options, configuration, gains or key file (before anything is bound).
    LinkError
        If the socket cannot be bound or the tlog cannot be opened.
    """
    if opts.fleet is not None:
        from sim_vehicle.fleet import serve_fleet

        return await serve_fleet(opts, stop=stop,
                                 announce=None if announce is None else lambda a: announce(a[0]))
    local, peers = _check(opts)
    if opts.allow_unsigned_read and opts.key_file is None:
        logger.warning("--allow-unsigned-read has no effect without --key-file")
    elif opts.allow_unsigned_read and not peers:
        logger.warning("--allow-unsigned-read: unsigned readers are answered only at a "
                       "configured peer (--peer udpout://HOST:PORT), and none is given")
    sock = inherited_socket(opts.listen_fd) if opts.listen_fd is not None else None
    vehicle = build_vehicle(opts)
    signing = _signing(opts)
    if announce is None:
        def announce(addr: Address) -> None:
            print_listening(sys.stdout, addr, sysid=opts.sysid)

    # The recording is written on a thread of its own: a slow write never holds a sample.
    tlog = TlogWriter(opts.tlog, background=True) if opts.tlog is not None else None
    loop = asyncio.get_running_loop()
    with MavCodec(system_id=opts.sysid, component_id=vehicle.settings.compid, signing=signing,
                  max_frames=RequestLimits().max_frames_per_datagram) as codec:
        if tlog is not None:
            tlog.open()
        try:
            runner = _Runner(opts, vehicle, codec, tlog, local, peers, signing is not None, sock)
            installed = []
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, runner.stop.set)
                    installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass                  # not the main thread: the caller stops us via ``stop``
            # Everything allocated so far lives as long as the process: keep it out of the
            # cyclic collector, so that collections while stepping scan only new objects.
            gc.freeze()
            try:
                await runner.main(announce, stop)
            finally:
                for sig in installed:
                    loop.remove_signal_handler(sig)
        finally:
            if tlog is not None:
                tlog.close()
    return runner.exit_status


def run(opts: ProcessOptions) -> int:
    """Blocking entry point: ``asyncio.run(serve(opts))``; see :func:`serve`."""
    return asyncio.run(serve(opts))
