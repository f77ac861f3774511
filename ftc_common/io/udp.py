"""A thin asyncio UDP adapter with an explicit peer policy, and MAVLink-style URLs.

Invariants
----------
* Datagrams go only to *allowed* peers: those given in configuration, plus those the application
  explicitly authenticated (after a verified signed frame) or, with ``learn_peers``, those that
  sent a valid frame while signing is off. Unlike pymavlink's ``udpin`` (trap P5), a source
  address never becomes a peer just by sending something. The one exception is
  :meth:`UdpLink.send_unlisted`, for a notice the application rate-limits itself.
* Added peers are bounded (``max_peers``) and expire: one not heard from (authenticated, learned
  or touched again) for ``peer_timeout_s`` is forgotten by :meth:`UdpLink.expire_peers`, and at
  once when the table is full and a new peer is to be added. Configured peers never expire.
  Time is the link's ``clock`` (monotonic by default), or passed in (:class:`PeerTable`).
* Sending to an address that is not allowed raises :class:`~ftc_common.errors.LinkError`.
* An exception raised by ``on_datagram`` is logged and counted, never propagated into the event
  loop; the link keeps serving.
* Addresses are IPv4 literals normalised to ``(str(IPv4Address), port)``, the form asyncio
  reports for received datagrams, so that policy lookups compare like with like.
* The default host is 127.0.0.1, never 0.0.0.0.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Literal
from urllib.parse import urlsplit

from ftc_common.errors import ConfigError, LinkError
from ftc_common.io.netem import Netem

__all__ = ["DEFAULT_MAX_PEERS", "DEFAULT_PEER_TIMEOUT_S", "Address", "LinkCounters", "MavUrl",
           "PeerTable", "UdpLink", "parse_mavlink_url"]

logger = logging.getLogger(__name__)

Address = tuple[str, int]
DEFAULT_HOST = "127.0.0.1"
_LOG_FIRST_ERRORS = 10  # then one in _LOG_EVERY, so a hostile sender cannot flood the log
_LOG_EVERY = 1000
_MAX_DATAGRAM = 65535  # the largest UDP payload
BUSY_POLL_MAX_S = 0.01  # busy_poll starts no poll after this long: back to the event loop
BUSY_POLL_MAX_US = 100_000  # the largest --busy-poll-us budget
DEFAULT_MAX_PEERS = 16
"""Peers a link adds (authenticated or learned) at most, besides the configured ones."""
DEFAULT_PEER_TIMEOUT_S = 5.0
"""Silence after which an added peer is forgotten: five missed 1 Hz heartbeats, the GCS link
timeout MAVLink ground stations and autopilots use (ArduPilot's FS_GCS_TIMEOUT default)."""


def busy_poll_budget_s(us: float) -> float:
    """A ``--busy-poll-us`` value (µs, 0 = off) as the budget of :meth:`UdpLink.busy_poll` (s).

    Raises
    ------
    ConfigError
        Unless 0 <= ``us`` <= 100000 (NaN too).
    """
    if not 0 <= us <= BUSY_POLL_MAX_US:
        raise ConfigError(f"--busy-poll-us: expected 0..{BUSY_POLL_MAX_US} (0 = off), got {us:g}")
    return us * 1e-6


@dataclass(frozen=True, slots=True)
class MavUrl:
    """A parsed ``udpin://host:port`` (bind) or ``udpout://host:port`` (send to peer) URL."""

    mode: Literal["udpin", "udpout"]
    host: str
    port: int

    @property
    def address(self) -> Address:
        """``(host, port)``."""
        return (self.host, self.port)


def _normalise_host(host: str, what: str) -> str:
    if host == "localhost":
        return DEFAULT_HOST
    try:
        return str(ipaddress.IPv4Address(host))
    except ValueError:
        raise ConfigError(f"{what}: expected an IPv4 address such as 127.0.0.1, got {host!r}") from None


def _normalise(addr: Iterable[object], what: str) -> Address:
    try:
        host, port = addr
    except (TypeError, ValueError):
        raise ConfigError(f"{what}: expected a (host, port) pair, got {addr!r}") from None
    if not isinstance(host, str) or not isinstance(port, int) or isinstance(port, bool):
        raise ConfigError(f"{what}: expected (str, int), got {addr!r}")
    if not 0 <= port <= 65535:
        raise ConfigError(f"{what}: port must be in 0..65535, got {port}")
    return (_normalise_host(host, what), port)


def parse_mavlink_url(url: str) -> MavUrl:
    """Parse a MAVLink-style UDP connection URL.

    Parameters
    ----------
    url : str
        ``udpin://[host]:port`` to bind (port 0 lets the OS pick) or ``udpout://[host]:port`` to
        send to a peer (port 1..65535); a missing host means 127.0.0.1. pymavlink's and
        MAVProxy's forms ``udpin:host:port`` and ``udpout:host:port`` mean the same (bind, send
        to); there the host is required, because pymavlink reads a missing one as "every
        interface".

    Returns
    -------
    MavUrl

    Raises
    ------
    ConfigError
        For any other scheme, a missing or invalid port, a non-IPv4 host, or extra URL parts.
    """
    what = f"connection URL {url!r}"
    if not isinstance(url, str):
        raise ConfigError(f"connection URL: expected a string, got {type(url).__name__}")
    scheme, sep, rest = url.partition(":")
    if scheme in ("udpin", "udpout") and sep and not rest.startswith("//"):
        return _parse_pymavlink_form(scheme, rest, what)
    parts = urlsplit(url)
    if parts.scheme not in ("udpin", "udpout") or not url.startswith(parts.scheme + "://"):
        raise ConfigError(f"{what}: expected udpin://host:port or udpout://host:port "
                          "(or pymavlink's udpin:host:port, udpout:host:port)")
    if parts.path or parts.query or parts.fragment or parts.username or parts.password:
        raise ConfigError(f"{what}: expected only host:port after the scheme")
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None:
        raise ConfigError(f"{what}: expected a port in 0..65535")
    if parts.scheme == "udpout" and port == 0:
        raise ConfigError(f"{what}: a udpout peer needs a port in 1..65535")
    host = _normalise_host(parts.hostname or DEFAULT_HOST, what)
    return MavUrl(mode=parts.scheme, host=host, port=port)  # type: ignore[arg-type]


def _parse_pymavlink_form(scheme: str, rest: str, what: str) -> MavUrl:
    """``host:port`` after pymavlink's ``udpin:`` or ``udpout:`` (as ``mavutil.mavudp`` splits it)."""
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"{what}: expected {scheme}:HOST:PORT with a host, e.g. "
                          f"{scheme}:127.0.0.1:14550")
    if not (port_text.isascii() and port_text.isdigit()) or int(port_text) > 65535:
        raise ConfigError(f"{what}: expected a port in 0..65535")
    port = int(port_text)
    if scheme == "udpout" and port == 0:
        raise ConfigError(f"{what}: a udpout peer needs a port in 1..65535")
    return MavUrl(mode=scheme, host=_normalise_host(host, what), port=port)  # type: ignore[arg-type]


class PeerTable:
    """The peers a link may send to: configured ones, and added ones that expire.

    Pure: time is passed in (s, any monotonic clock). Addresses must already be normalised.

    Parameters
    ----------
    configured : addresses always allowed, never expired or revoked.
    max_peers : at most this many added peers (0: none).
    timeout_s : an added peer not heard from for longer than this expires; None: never.
    """

    def __init__(self, configured: Iterable[Address] = (), *, max_peers: int = DEFAULT_MAX_PEERS,
                 timeout_s: float | None = DEFAULT_PEER_TIMEOUT_S) -> None:
        if not isinstance(max_peers, int) or isinstance(max_peers, bool) or max_peers < 0:
            raise ConfigError(f"max peers: expected an integer >= 0, got {max_peers!r}")
        if timeout_s is not None and not timeout_s > 0:   # NaN too
            raise ConfigError(f"peer timeout: expected a duration > 0 s, got {timeout_s!r}")
        self.configured = frozenset(configured)
        self.max_peers = max_peers
        self.timeout_s = timeout_s
        self._heard: dict[Address, float] = {}   # added peer -> when last heard
        self._changed()

    def _changed(self) -> None:
        # Kept ready: the receive and send paths consult them for every datagram.
        self.allowed: frozenset[Address] = self.configured | self._heard.keys()
        self.targets: tuple[Address, ...] = tuple(sorted(self.allowed))

    @property
    def added(self) -> dict[Address, float]:
        """Added peers and when each was last heard (a copy)."""
        return dict(self._heard)

    @property
    def n_added(self) -> int:
        """How many peers are added (not configured)."""
        return len(self._heard)

    def add(self, addr: Address, now: float) -> bool:
        """Allow ``addr`` (or refresh it) as heard at ``now``; False if the table is full of
        peers that have not expired."""
        if addr in self._heard:
            self._heard[addr] = now
            return True
        if addr in self.configured:
            return True
        if len(self._heard) >= self.max_peers:
            self.expire(now)
            if len(self._heard) >= self.max_peers:
                return False
        self._heard[addr] = now
        self._changed()
        return True

    def touch(self, addr: Address, now: float) -> None:
        """``addr`` was heard at ``now``: an added peer's silence restarts; others unchanged."""
        if addr in self._heard:
            self._heard[addr] = now

    def expire(self, now: float) -> list[Address]:
        """Forget the added peers silent for longer than the timeout; return them."""
        if self.timeout_s is None:
            return []
        limit = now - self.timeout_s
        gone = [a for a, t in self._heard.items() if t < limit]
        for a in gone:
            del self._heard[a]
        if gone:
            self._changed()
        return gone

    def revoke(self, addr: Address) -> None:
        """Forget an added peer (configured peers stay)."""
        if self._heard.pop(addr, None) is not None:
            self._changed()


@dataclass(slots=True)
class LinkCounters:
    """Datagram counts of one :class:`UdpLink`."""

    received: int = 0
    sent: int = 0
    callback_errors: int = 0  #: exceptions raised by ``on_datagram``
    socket_errors: int = 0  #: errors reported by the transport (e.g. ICMP port unreachable)
    peers_refused: int = 0  #: authenticate/learn refused because ``max_peers`` was reached
    peers_expired: int = 0  #: added peers forgotten after ``peer_timeout_s`` of silence


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._link._deliver(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        self._link._socket_error(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._lost(exc)


class UdpLink:
    """A bound UDP socket that sends only to allowed peers.

    Parameters
    ----------
    on_datagram : callable
        ``on_datagram(data, addr)`` called for every received datagram, allowed peer or not (the
        application needs unknown senders' frames to authenticate them).
    on_datagrams : callable or None
        If given, called instead of ``on_datagram`` with every datagram ready at one wake-up
        of the event loop, ``[(data, addr), ...]`` in arrival order (at most ``max_batch``):
        a service with many peers then does its per-wake-up work once, not per datagram.
    recv_buffer_bytes : int or None
        The socket's receive buffer (``SO_RCVBUF``, capped by the kernel's ``rmem_max``);
        None keeps the system's default.
    local : (str, int)
        Address to bind; port 0 lets the OS pick (see :attr:`local_address`).
    peers : iterable of (str, int)
        Configured peers: always allowed, never revoked.
    learn_peers : bool
        Allow :meth:`learn_peer` to add senders of valid frames. Use only with signing off.
    max_peers : int
        Bound on dynamically added peers, so that a sender cannot grow the table without limit.
    peer_timeout_s : float or None
        An added peer not heard from for this long (s) expires (:meth:`expire_peers`, and when
        the table is full); None: never.
    clock : callable
        Monotonic time in s for peer expiry (default ``time.monotonic``; tests pass a fake).
    sock : socket.socket or None
        An already bound UDP socket to use instead of binding ``local`` (an inherited one, as
        in socket activation); the link owns it from here and closes it.

    Examples
    --------
    >>> async with UdpLink(on_datagram=cb, peers=[("127.0.0.1", 14550)]) as link:  # doctest: +SKIP
    ...     link.send(frame)
    """

    def __init__(
        self,
        *,
        on_datagram: Callable[[bytes, Address], None],
        local: Address = (DEFAULT_HOST, 0),
        peers: Iterable[Address] = (),
        learn_peers: bool = False,
        max_peers: int = DEFAULT_MAX_PEERS,
        peer_timeout_s: float | None = DEFAULT_PEER_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        sock: socket.socket | None = None,
        on_datagrams: Callable[[list[tuple[bytes, Address]]], None] | None = None,
        max_batch: int = 256,
        recv_buffer_bytes: int | None = None,
    ) -> None:
        self._rcvbuf = recv_buffer_bytes
        self._on_datagram = on_datagram
        self._on_datagrams = on_datagrams
        self._max_batch = max_batch
        self._sock = sock
        if sock is not None:
            if sock.family != socket.AF_INET or sock.type != socket.SOCK_DGRAM:
                raise ConfigError(f"UdpLink socket: expected a bound IPv4 UDP socket, got {sock!r}")
            local = sock.getsockname()
            if local[1] == 0:
                raise ConfigError("UdpLink socket: it is not bound to an address")
        self._local = _normalise(local, "UdpLink local address")
        if self._local[0] == "0.0.0.0":
            logger.warning("UdpLink binds all interfaces (0.0.0.0); prefer an explicit address")
        configured = frozenset(_normalise(p, "UdpLink peer") for p in peers)
        for p in configured:
            if p[1] == 0:
                raise ConfigError(f"UdpLink peer {p!r}: port must be in 1..65535")
        self._peers = PeerTable(configured, max_peers=max_peers, timeout_s=peer_timeout_s)
        self._clock = clock
        self._learn = learn_peers
        self._transport: asyncio.DatagramTransport | None = None
        self._closed: asyncio.Future[None] | None = None
        self.counters = LinkCounters()
        self._busy_polling = False
        self.coalesce_s = 0.0
        """With ``on_datagrams``: begin batches at least this long (s) apart. A wake-up that
        comes sooner after the last batch began leaves the socket unread until then, and
        delivers in one batch the datagram that woke it and every one that came meanwhile;
        one that comes later (the first after a quiet spell, or datagrams that queued while a
        long batch was served) is served at once. 0 (the default): deliver what is ready at
        once. Many peers whose datagrams arrive one by one then cost one wake-up and one
        batch per window instead of one per datagram, at the price of at most this much
        added latency, never a window on top of the time the last batch took."""
        self._held: list[tuple[bytes, Address]] | None = None
        self._batch_at = -math.inf        # when the last batch began (the event loop's clock)
        self._held_timer: asyncio.TimerHandle | None = None
        self.netem: Netem | None = None
        """Optional emulation of a bad network on the send path (tests and benchmarks)."""

    # -- lifecycle -------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind the socket.

        Raises
        ------
        LinkError
            If the address cannot be bound or the link is already open.
        """
        if self._transport is not None:
            raise LinkError("UdpLink is already open")
        loop = asyncio.get_running_loop()
        self._closed = loop.create_future()
        sock = self._sock
        try:
            if sock is None:               # bound here, so that poll() can read it directly
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind(self._local)
                except OSError:
                    sock.close()
                    raise
            if self._rcvbuf is not None:
                # Room for a stall of the event loop (the kernel caps it at rmem_max).
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self._rcvbuf)
            transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        except OSError as exc:
            raise LinkError(f"cannot bind UDP {self._local[0]}:{self._local[1]}: {exc.strerror or exc}") from None
        self._sock = sock
        self._transport = transport

    def poll(self, timeout_s: float) -> bool:
        """Busy-wait up to ``timeout_s`` for the next datagram and deliver it now, as the event
        loop would (``on_datagram``); False if none came, or the link is not open.

        For a process that expects an answer within microseconds and has a CPU to itself: it
        sees the datagram without sleeping in the event loop and being woken. Call it from a
        datagram callback to go on with the exchange inline; the event loop waits meanwhile.
        """
        sock, transport = self._sock, self._transport
        if sock is None or transport is None or transport.is_closing():
            return False
        recvfrom, clock = sock.recvfrom, time.perf_counter
        end = clock() + timeout_s
        while True:
            try:
                data, addr = recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                if clock() >= end:
                    return False
                continue
            except OSError as exc:        # e.g. an ICMP port unreachable for an earlier send
                self._socket_error(exc)
                return False
            self._deliver(data, (addr[0], addr[1]))
            return True

    def busy_poll(self, budget_s: float, keep_on: Callable[[], bool] | None = None,
                  max_s: float = BUSY_POLL_MAX_S) -> int:
        """Go on with an exchange inline: :meth:`poll` for each next datagram, while
        ``keep_on()`` (if given) holds, until one does not come within ``budget_s``; no poll
        starts after ``max_s``, so the event loop gets back within ``max_s + budget_s`` to
        run its timers and signal handlers. Called again from a datagram it delivers, it
        returns at once: the outer call goes on. Returns how many datagrams it delivered."""
        if self._busy_polling:
            return 0
        self._busy_polling = True
        n = 0
        try:
            until = time.perf_counter() + max_s
            while ((keep_on is None or keep_on()) and time.perf_counter() < until
                   and self.poll(budget_s)):
                n += 1
        finally:
            self._busy_polling = False
        return n

    async def close(self) -> None:
        """Deliver what a coalescing window holds, close the socket and wait until asyncio
        has released it."""
        if self._held_timer is not None:
            self._held_timer.cancel()
            self._release()
        transport, self._transport = self._transport, None
        if transport is None:
            return
        self._sock = None                 # closed with the transport
        transport.close()
        if self._closed is not None:
            await self._closed

    async def __aenter__(self) -> UdpLink:
        await self.open()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    # -- peers -----------------------------------------------------------------------------

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)``; the real port once open, even if 0 was requested."""
        if self._transport is None:
            return self._local
        host, port = self._transport.get_extra_info("sockname")[:2]
        return (host, port)

    @property
    def allowed_peers(self) -> frozenset[Address]:
        """Configured peers plus authenticated or learned ones."""
        return self._peers.allowed

    @property
    def peer_table(self) -> PeerTable:
        """The peer table (configured and added peers, with when each added one was heard)."""
        return self._peers

    def authenticate_peer(self, addr: Address) -> bool:
        """Allow sending to ``addr``, or restart its silence if it is allowed already; call it
        after each frame from it that verified its signature.

        Returns
        -------
        bool
            True if ``addr`` is now allowed, False if ``max_peers`` peers are allowed and
            none of them has expired.
        """
        peers = self._peers
        if type(addr) is tuple and addr in peers.allowed:  # a known peer, already normalised
            peers.touch(addr, self._clock())
            return True
        peer = _normalise(addr, "UdpLink peer")
        if peer in peers.allowed:
            peers.touch(peer, self._clock())
            return True
        if peers.n_added >= peers.max_peers:
            self.expire_peers()               # a full table first makes room by expiry
        if not peers.add(peer, self._clock()):
            self.counters.peers_refused += 1
            n = self.counters.peers_refused
            if n <= _LOG_FIRST_ERRORS or n % _LOG_EVERY == 0:
                logger.warning("UdpLink: peer table full (%d), not adding %s:%d", peers.max_peers,
                               *peer)
            return False
        logger.info("UdpLink: peer %s:%d allowed", *peer)
        return True

    def touch_peer(self, addr: Address) -> None:
        """``addr`` was heard from: an added peer's silence restarts (nothing else changes)."""
        self._peers.touch(addr, self._clock())

    def expire_peers(self) -> list[Address]:
        """Forget the added peers not heard from for ``peer_timeout_s``; return them."""
        gone = self._peers.expire(self._clock())
        if gone:
            self.counters.peers_expired += len(gone)
            for peer in gone:
                logger.info("UdpLink: peer %s:%d expired", *peer)
        return gone

    def learn_peer(self, addr: Address) -> bool:
        """Allow ``addr`` after a valid (unsigned) frame, only if ``learn_peers`` was set.

        Returns
        -------
        bool
            True if ``addr`` is now allowed.
        """
        if not self._learn:
            return _normalise(addr, "UdpLink peer") in self.allowed_peers
        return self.authenticate_peer(addr)

    def revoke_peer(self, addr: Address) -> None:
        """Forget an authenticated or learned peer (configured peers stay)."""
        self._peers.revoke(_normalise(addr, "UdpLink peer"))

    # -- data ------------------------------------------------------------------------------

    def send(self, data: bytes, addr: Address | None = None) -> int:
        """Send one datagram to ``addr``, or to every allowed peer if ``addr`` is None.

        Returns
        -------
        int
            Number of peers the datagram was handed to.

        Raises
        ------
        LinkError
            If the link is not open or ``addr`` is not an allowed peer.
        """
        transport = self._transport
        if transport is None or transport.is_closing():
            raise LinkError("UdpLink is not open")
        if addr is None:
            targets: Sequence[Address] = self._peers.targets
        elif type(addr) is tuple and addr in self._peers.allowed:
            targets = (addr,)  # already normalised: every allowed peer was, when it was added
        else:
            try:
                peer = _normalise(addr, "UdpLink send address")
            except ConfigError as exc:
                raise LinkError(str(exc)) from None
            if peer not in self.allowed_peers:
                raise LinkError(f"UdpLink: {peer[0]}:{peer[1]} is not a configured or authenticated peer")
            targets = [peer]
        netem = self.netem
        for peer in targets:
            if netem is None:
                transport.sendto(data, peer)
            else:
                netem.send(asyncio.get_running_loop(), self._deferred(data, peer))
        self.counters.sent += len(targets)
        return len(targets)

    def send_unlisted(self, data: bytes, addr: Address) -> None:
        """Send one datagram to ``addr`` whether or not it is an allowed peer.

        Only for a rare notice that the application bounds itself (at most one a second, say),
        to a sender that proved who it is but is not allowed, such as one whose signed frame
        verified and was refused as stale: every other datagram follows the peer policy.

        Raises
        ------
        LinkError
            If the link is not open or ``addr`` is not an IPv4 address.
        """
        transport = self._transport
        if transport is None or transport.is_closing():
            raise LinkError("UdpLink is not open")
        try:
            peer = _normalise(addr, "UdpLink send address")
        except ConfigError as exc:
            raise LinkError(str(exc)) from None
        transport.sendto(data, peer)
        self.counters.sent += 1

    def _deferred(self, data: bytes, peer: Address) -> Callable[[], None]:
        def deliver() -> None:
            transport = self._transport
            if transport is not None and not transport.is_closing():
                transport.sendto(data, peer)
        return deliver

    # -- protocol callbacks ----------------------------------------------------------------

    def _drain(self, batch: list[tuple[bytes, Address]]) -> list[tuple[bytes, Address]]:
        """``batch`` (what the event loop delivered) and every other datagram ready on the
        socket now (at most ``max_batch`` in all), without waiting."""
        sock = self._sock
        if sock is None:
            return batch
        recvfrom = sock.recvfrom
        for _ in range(self._max_batch - len(batch)):
            try:
                data, a = recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:        # e.g. an ICMP port unreachable for an earlier send
                self._socket_error(exc)
                break
            batch.append((data, (a[0], a[1])))
        return batch

    def _deliver(self, data: bytes, addr: Address) -> None:
        if self._on_datagrams is not None:
            transport = self._transport
            if self.coalesce_s > 0.0 and transport is not None and not self._busy_polling:
                if self._held is not None:      # read in the wake-up that paused reading
                    self._held.append((data, addr))
                    return
                loop = asyncio.get_running_loop()
                wait = self._batch_at + self.coalesce_s - loop.time()
                if wait > 0.0:
                    # The window is counted from the last batch's beginning, not from this
                    # wake-up: a datagram that queued while that batch was served waits for
                    # what is left of it only.
                    self._held = [(data, addr)]
                    transport.pause_reading()
                    self._held_timer = loop.call_later(wait, self._release)
                    return
                self._batch_at = loop.time()
            self._deliver_batch(self._drain([(data, addr)]))
            return
        self.counters.received += 1
        try:
            self._on_datagram(data, addr)
        except Exception:
            # A bug or a hostile datagram must not kill the receive path or leak into asyncio.
            self.counters.callback_errors += 1
            n = self.counters.callback_errors
            if n <= _LOG_FIRST_ERRORS or n % _LOG_EVERY == 0:
                logger.exception("UdpLink: on_datagram raised (%d so far) for a datagram from %s:%d", n, *addr)

    def _release(self) -> None:
        """The end of a coalescing window: read again, and deliver what the window held."""
        held, self._held, self._held_timer = self._held, None, None
        if held is None:
            return
        transport = self._transport
        if transport is not None and not transport.is_closing():
            self._batch_at = asyncio.get_running_loop().time()
            transport.resume_reading()
            held = self._drain(held)
        self._deliver_batch(held)

    def _deliver_batch(self, batch: list[tuple[bytes, Address]]) -> None:
        assert self._on_datagrams is not None
        self.counters.received += len(batch)
        try:
            self._on_datagrams(batch)
        except Exception:
            self.counters.callback_errors += 1
            n = self.counters.callback_errors
            if n <= _LOG_FIRST_ERRORS or n % _LOG_EVERY == 0:
                logger.exception("UdpLink: on_datagrams raised (%d so far)", n)

    def _socket_error(self, exc: Exception) -> None:
        self.counters.socket_errors += 1
        n = self.counters.socket_errors
        if n <= _LOG_FIRST_ERRORS or n % _LOG_EVERY == 0:
            logger.warning("UdpLink: socket error (%d so far): %s", n, exc)

    def _lost(self, exc: Exception | None) -> None:
        if exc is not None:
            logger.warning("UdpLink: connection lost: %s", exc)
        if self._closed is not None and not self._closed.done():
            self._closed.set_result(None)
