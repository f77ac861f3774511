"""Tests of ftc_common.io.udp: URL parsing, peer policy (P5), callback isolation, real sockets."""

from __future__ import annotations

import asyncio
import logging
import socket
from typing import Any

import pytest

from ftc_common.errors import ConfigError, LinkError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig
from ftc_common.io.udp import MavUrl, UdpLink, parse_mavlink_url

TIMEOUT_S = 5.0
KEY = bytes(range(32))


class Inbox:
    """Collects datagrams and lets a test await the n-th one."""

    def __init__(self) -> None:
        self.items: list[tuple[bytes, tuple[str, int]]] = []
        self._event = asyncio.Event()

    def __call__(self, data: bytes, addr: tuple[str, int]) -> None:
        self.items.append((data, addr))
        self._event.set()

    async def wait(self, n: int = 1) -> None:
        while len(self.items) < n:
            self._event.clear()
            await asyncio.wait_for(self._event.wait(), TIMEOUT_S)


# -- URLs ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin://127.0.0.1:14550", MavUrl("udpin", "127.0.0.1", 14550)),
        ("udpout://127.0.0.1:14550", MavUrl("udpout", "127.0.0.1", 14550)),
        ("udpin://:14540", MavUrl("udpin", "127.0.0.1", 14540)),
        ("udpin://0.0.0.0:0", MavUrl("udpin", "0.0.0.0", 0)),
        ("udpout://localhost:5760", MavUrl("udpout", "127.0.0.1", 5760)),
        ("udpout://10.0.0.7:14555", MavUrl("udpout", "10.0.0.7", 14555)),
        # pymavlink's and MAVProxy's forms, with their meaning: udpin binds, udpout sends to.
        ("udpin:127.0.0.1:14550", MavUrl("udpin", "127.0.0.1", 14550)),
        ("udpin:0.0.0.0:0", MavUrl("udpin", "0.0.0.0", 0)),
        ("udpout:localhost:5760", MavUrl("udpout", "127.0.0.1", 5760)),
        ("udpout:10.0.0.7:14555", MavUrl("udpout", "10.0.0.7", 14555)),
    ],
)
def test_parse_url(url: str, expected: MavUrl) -> None:
    assert parse_mavlink_url(url) == expected
    assert parse_mavlink_url(url).address == (expected.host, expected.port)


@pytest.mark.parametrize(
    "url",
    [
        "udp://127.0.0.1:14550",
        "tcp://127.0.0.1:5760",
        "udp:127.0.0.1:14550",
        "udpin::14550",               # pymavlink reads a missing host as every interface
        "udpin:14550",
        "udpin:127.0.0.1:",
        "udpin:127.0.0.1:99999",
        "udpin:127.0.0.1:+1",
        "udpout:127.0.0.1:0",
        "udpout:example.com:14550",
        "udpout:[::1]:14550",
        "udpin://127.0.0.1",
        "udpin://127.0.0.1:99999",
        "udpin://127.0.0.1:port",
        "udpout://127.0.0.1:0",
        "udpout://[::1]:14550",
        "udpout://example.com:14550",
        "udpin://127.0.0.1:14550/path",
        "udpin://user@127.0.0.1:14550",
        "serial:///dev/ttyUSB0",
        "",
    ],
)
def test_parse_url_rejects(url: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_mavlink_url(url)
    assert "\n" not in str(err.value)


def test_options_take_both_url_forms_and_keep_their_meaning() -> None:
    from ftc_common.io.endpoint import listen_address, peer_addresses

    assert listen_address("udpin:127.0.0.1:0") == listen_address("udpin://127.0.0.1:0")
    assert peer_addresses(["udpout:127.0.0.1:14550", "udpout://127.0.0.1:14551"], "--peer") == [
        ("127.0.0.1", 14550), ("127.0.0.1", 14551)]
    with pytest.raises(ConfigError, match="--listen udpout:127.0.0.1:14550: expected udpin"):
        listen_address("udpout:127.0.0.1:14550")
    with pytest.raises(ConfigError, match="--peer udpin:127.0.0.1:14550: expected udpout"):
        peer_addresses(["udpin:127.0.0.1:14550"], "--peer")


def test_bad_configuration() -> None:
    with pytest.raises(ConfigError):
        UdpLink(on_datagram=lambda d, a: None, peers=[("127.0.0.1", 0)])
    with pytest.raises(ConfigError):
        UdpLink(on_datagram=lambda d, a: None, local=("::1", 0))


# -- real sockets on 127.0.0.1, port 0 -----------------------------------------------------


def test_exchange_and_peer_policy() -> None:
    async def main() -> None:
        inbox_a, inbox_b = Inbox(), Inbox()
        async with UdpLink(on_datagram=inbox_a) as a:
            assert a.local_address[0] == "127.0.0.1" and a.local_address[1] != 0
            async with UdpLink(on_datagram=inbox_b, peers=[a.local_address]) as b:
                assert b.send(b"ping") == 1
                await inbox_a.wait()
                assert inbox_a.items == [(b"ping", b.local_address)]
                # Receiving from b does not make it a peer of a (unlike pymavlink udpin, P5).
                with pytest.raises(LinkError, match="not a configured or authenticated peer"):
                    a.send(b"pong", b.local_address)
                assert a.send(b"pong") == 0
                assert a.learn_peer(b.local_address) is False  # learn_peers is off
                assert a.authenticate_peer(b.local_address)
                assert a.send(b"pong", b.local_address) == 1
                await inbox_b.wait()
                assert inbox_b.items == [(b"pong", a.local_address)]
                a.revoke_peer(b.local_address)
                with pytest.raises(LinkError):
                    a.send(b"again", b.local_address)
                # The one way around the policy, for a notice the application bounds itself;
                # it adds no peer.
                a.send_unlisted(b"notice", b.local_address)
                await inbox_b.wait(2)
                assert inbox_b.items[1] == (b"notice", a.local_address)
                assert b.local_address not in a.allowed_peers
                with pytest.raises(LinkError):
                    b.send(b"x", ("127.0.0.1", 9))  # never configured
        with pytest.raises(LinkError, match="not open"):
            a.send(b"closed")
        with pytest.raises(LinkError, match="not open"):
            a.send_unlisted(b"closed", ("127.0.0.1", 9))

    asyncio.run(main())


def test_learn_peers_and_peer_table_bound() -> None:
    async def main() -> None:
        async with UdpLink(on_datagram=lambda d, a: None, learn_peers=True, max_peers=2) as link:
            assert link.learn_peer(("127.0.0.1", 40001))
            assert link.learn_peer(("localhost", 40002))
            assert not link.learn_peer(("127.0.0.1", 40003))
            assert link.counters.peers_refused == 1
            assert link.allowed_peers == {("127.0.0.1", 40001), ("127.0.0.1", 40002)}

    asyncio.run(main())


def test_callback_exception_is_caught_logged_and_counted(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        inbox = Inbox()

        def callback(data: bytes, addr: tuple[str, int]) -> None:
            inbox(data, addr)
            if data == b"boom":
                raise RuntimeError("handler bug")

        async with UdpLink(on_datagram=callback) as a, UdpLink(on_datagram=Inbox(), peers=[a.local_address]) as b:
            b.send(b"boom")
            b.send(b"fine")
            await inbox.wait(2)
            assert [d for d, _ in inbox.items] == [b"boom", b"fine"]
            assert a.counters.callback_errors == 1 and a.counters.received == 2

    with caplog.at_level(logging.ERROR, logger="ftc_common.io.udp"):
        asyncio.run(main())
    assert "on_datagram raised" in caplog.text and "handler bug" in caplog.text


def test_signed_frame_authenticates_sender() -> None:
    """The intended use: a peer becomes a send target only after a verified signed frame."""

    async def main() -> None:
        rx_codec = MavCodec(system_id=255, component_id=190, signing=SigningConfig(key=KEY))
        tx_codec = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=KEY))
        forger = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=bytes(32)))
        inbox = Inbox()

        def on_datagram(data: bytes, addr: tuple[str, int]) -> None:
            for frame in rx_codec.decode(data):
                if frame.signed:
                    link.authenticate_peer(addr)
            inbox(data, addr)

        link = UdpLink(on_datagram=on_datagram)
        async with link, UdpLink(on_datagram=Inbox(), peers=[link.local_address]) as vehicle:
            vehicle.send(forger.encode(forger.mav.heartbeat_encode(2, 12, 0, 0, 4)))
            await inbox.wait(1)
            assert link.allowed_peers == frozenset()
            vehicle.send(tx_codec.encode(tx_codec.mav.heartbeat_encode(2, 12, 0, 0, 4)))
            await inbox.wait(2)
            assert link.allowed_peers == {vehicle.local_address}
        assert rx_codec.counters.bad_signature == 1 and rx_codec.counters.accepted == 1

    asyncio.run(main())


def test_bind_failure_is_link_error() -> None:
    async def main() -> None:
        async with UdpLink(on_datagram=lambda d, a: None) as a:
            with pytest.raises(LinkError, match="cannot bind"):
                async with UdpLink(on_datagram=lambda d, a: None, local=a.local_address):
                    pass

    asyncio.run(main())


def test_an_inherited_socket_is_served_on() -> None:
    """A socket bound by someone else (socket activation): the link serves on its address."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    got: list[bytes] = []

    async def main() -> None:
        arrived = asyncio.Event()

        def on_datagram(data: bytes, addr: object) -> None:
            got.append(data)
            arrived.set()

        async with UdpLink(on_datagram=on_datagram, sock=sock) as link:
            assert link.local_address == ("127.0.0.1", port)
            async with UdpLink(on_datagram=lambda d, a: None,
                               peers=[("127.0.0.1", port)]) as sender:
                sender.send(b"ping")
                await asyncio.wait_for(arrived.wait(), 10.0)
        assert sock.fileno() == -1                   # the link closed it

    asyncio.run(main())
    assert got == [b"ping"]


def test_an_inherited_socket_of_the_wrong_kind_is_refused() -> None:
    import os
    import socket

    from sim_vehicle.process import inherited_socket

    tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    tcp.bind(("127.0.0.1", 0))
    unbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r, w = os.pipe()
    try:
        with pytest.raises(ConfigError, match="expected a bound IPv4 UDP socket"):
            UdpLink(on_datagram=lambda d, a: None, sock=tcp)
        with pytest.raises(ConfigError, match="not bound"):
            UdpLink(on_datagram=lambda d, a: None, sock=unbound)
        with pytest.raises(ConfigError, match=rf"--listen-fd {tcp.fileno()}: expected a bound IPv4 UDP"):
            inherited_socket(tcp.fileno())
        assert tcp.fileno() >= 0                      # refused, and left open for its owner
        with pytest.raises(ConfigError, match=rf"--listen-fd {r}: not an open socket"):
            inherited_socket(r)
    finally:
        tcp.close()
        unbound.close()
        os.close(r)
        os.close(w)


def test_poll_delivers_a_waiting_datagram_and_times_out_without_one() -> None:
    got: list[tuple[bytes, tuple[str, int]]] = []

    async def main() -> None:
        async with UdpLink(on_datagram=lambda d, a: got.append((d, a))) as link:
            port = link.local_address[1]
            async with UdpLink(on_datagram=lambda d, a: None,
                               peers=[("127.0.0.1", port)]) as sender:
                sender.send(b"one")
                assert link.poll(5.0)                # delivered through on_datagram, at once
                assert got == [(b"one", sender.local_address)]
                assert not link.poll(0.001)          # nothing more: False after the budget
                assert link.counters.received == 1
        assert not link.poll(0.001)                  # closed: False, nothing raised

    asyncio.run(main())


def test_busy_poll_goes_on_inline_while_asked_and_not_when_nested() -> None:
    """Each delivered datagram may answer and be answered in turn; the outer call handles
    them all, a call from inside a delivered datagram returns 0, and keep_on stops it."""
    got: list[bytes] = []
    nested: list[int] = []

    async def main() -> None:
        link: UdpLink | None = None

        def on_datagram(data: bytes, addr: object) -> None:
            got.append(data)
            assert link is not None
            nested.append(link.busy_poll(0.001))       # inside a delivery: returns at once

        link = UdpLink(on_datagram=on_datagram)
        async with link:
            port = link.local_address[1]
            async with UdpLink(on_datagram=lambda d, a: None,
                               peers=[("127.0.0.1", port)]) as sender:
                for i in range(5):
                    sender.send(b"%d" % i)
                assert link.busy_poll(5.0, keep_on=lambda: len(got) < 3) == 3
                assert link.busy_poll(0.5) == 2        # the rest, then none within the budget
                assert link.busy_poll(0.001) == 0

    asyncio.run(main())
    assert got == [b"0", b"1", b"2", b"3", b"4"]
    assert nested == [0] * 5


def test_on_datagrams_gets_every_datagram_ready_at_one_wake_up() -> None:
    """Five datagrams queued on the socket before the event loop looks: one call with all
    five, in order, from their sender; the single-datagram callback is not used."""
    batches: list[list[tuple[bytes, tuple[str, int]]]] = []

    async def main() -> None:
        done = asyncio.Event()

        def on_batch(batch: list[tuple[bytes, tuple[str, int]]]) -> None:
            batches.append(batch)
            if sum(map(len, batches)) >= 5:
                done.set()

        def single(data: bytes, addr: object) -> None:
            raise AssertionError("on_datagram called with on_datagrams given")

        async with UdpLink(on_datagram=single, on_datagrams=on_batch) as link:
            port = link.local_address[1]
            async with UdpLink(on_datagram=lambda d, a: None,
                               peers=[("127.0.0.1", port)]) as sender:
                for i in range(5):      # sent before this task yields: all queued at once
                    sender.send(b"%d" % i)
                await asyncio.wait_for(done.wait(), 5.0)
                assert batches == [[(b"%d" % i, sender.local_address) for i in range(5)]]
                assert link.counters.received == 5

    asyncio.run(main())


def test_a_coalescing_window_serves_what_came_during_it_in_one_batch() -> None:
    """With ``coalesce_s``: batches begin at least a window apart. The first datagram is served
    at once; one that wakes the link within the window is held and the socket left unread;
    what comes meanwhile waits in the kernel; the window's end delivers all of it in one
    batch, in order, and reading resumes; a wake-up after the window (here: the last batch's
    beginning moved an hour back) is served at once, with what queued meanwhile; a window
    open at close is delivered, not lost. The window's timer is run by hand (its length is an
    hour), so nothing waits on the clock."""
    batches: list[list[bytes]] = []

    async def turns(n: int = 20) -> None:
        for _ in range(n):
            await asyncio.sleep(0)

    async def until(done: Any) -> None:
        """Yield to the event loop until ``done()`` holds (the wake-up has run)."""
        for _ in range(1000):
            if done():
                return
            await asyncio.sleep(0)
        raise AssertionError("the link never woke")

    async def main() -> None:
        def on_batch(batch: list[tuple[bytes, tuple[str, int]]]) -> None:
            batches.append([d for d, _ in batch])

        async with UdpLink(on_datagram=lambda d, a: None, on_datagrams=on_batch) as link:
            link.coalesce_s = 3600.0
            port = link.local_address[1]
            async with UdpLink(on_datagram=lambda d, a: None,
                               peers=[("127.0.0.1", port)]) as sender:
                sender.send(b"0")                  # no batch yet: served at once
                await until(lambda: batches)
                assert batches == [[b"0"]] and link._held is None
                sender.send(b"1")                  # within the window: held
                await until(lambda: link._held is not None)
                assert link._held == [(b"1", sender.local_address)]
                for i in range(2, 5):
                    sender.send(b"%d" % i)
                await turns()
                assert batches == [[b"0"]] and link._held == [(b"1", sender.local_address)]
                assert link._held_timer is not None
                link._held_timer.cancel()
                link._release()                    # the window's end
                assert batches == [[b"0"], [b"1", b"2", b"3", b"4"]]
                assert link.counters.received == 5 and link._held is None
                link._batch_at -= 7200.0           # as if that batch began two hours ago
                sender.send(b"5")
                sender.send(b"6")
                await until(lambda: len(batches) == 3)
                assert batches[2][0] == b"5" and link._held is None   # served at once
                if batches[2] == [b"5"]:           # "6" came after the wake-up's drain:
                    await until(lambda: link._held is not None)     # it opens a window
                    assert link._held == [(b"6", sender.local_address)]
                else:
                    assert batches[2] == [b"5", b"6"]
                    sender.send(b"6")
                    await until(lambda: link._held is not None)
        assert batches[-1] == [b"6"]               # delivered at close

    asyncio.run(main())


def test_a_receive_buffer_asked_for_is_set_up_to_the_kernels_cap() -> None:
    from pathlib import Path

    cap = int(Path("/proc/sys/net/core/rmem_max").read_text())
    want = 1 << 20

    async def main() -> int:
        async with UdpLink(on_datagram=lambda d, a: None, recv_buffer_bytes=want) as link:
            assert link._sock is not None
            return int(link._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

    got = asyncio.run(main())
    assert got >= min(want, cap)    # Linux reports twice what was set (its bookkeeping)
