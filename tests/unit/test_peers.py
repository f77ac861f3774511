"""The peer table of ``ftc_common.io.udp``: bounded, and added peers expire after a silence.

Time is passed in (``PeerTable``) or read from a fake clock (``UdpLink``): no socket is opened
and nothing sleeps.
"""

from __future__ import annotations

import math

import pytest

from ftc_common.errors import ConfigError
from ftc_common.io.udp import (
    DEFAULT_MAX_PEERS,
    DEFAULT_PEER_TIMEOUT_S,
    PeerTable,
    UdpLink,
)

CONFIGURED = ("127.0.0.1", 14550)


def session(i: int) -> tuple[str, int]:
    """The address of the i-th GCS session (a restarted MAVProxy gets a new source port)."""
    return ("127.0.0.1", 40000 + i)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_defaults_are_the_documented_ones() -> None:
    assert (DEFAULT_MAX_PEERS, DEFAULT_PEER_TIMEOUT_S) == (16, 5.0)
    table = PeerTable()
    assert (table.max_peers, table.timeout_s) == (16, 5.0)


def test_added_peers_expire_after_the_timeout_and_configured_ones_never() -> None:
    table = PeerTable([CONFIGURED], max_peers=4, timeout_s=5.0)
    assert table.add(session(1), now=0.0) and table.add(session(2), now=2.0)
    assert table.allowed == {CONFIGURED, session(1), session(2)}
    assert table.expire(now=5.0) == []                     # silent for exactly the timeout
    assert table.expire(now=5.5) == [session(1)]           # 5.5 s > 5 s
    assert table.allowed == {CONFIGURED, session(2)} and table.targets == (CONFIGURED, session(2))
    assert table.expire(now=1e9) == [session(2)]
    assert table.allowed == {CONFIGURED}                   # configured peers never expire
    table.revoke(CONFIGURED)
    assert table.allowed == {CONFIGURED}


def test_a_peer_heard_again_stays() -> None:
    table = PeerTable(max_peers=2, timeout_s=5.0)
    table.add(session(1), now=0.0)
    for t in (4.0, 8.0, 12.0):                             # a 0.25 Hz heartbeat keeps it
        table.touch(session(1), now=t)
        assert table.expire(now=t + 1.0) == []
    assert table.add(session(1), now=16.0)                 # authenticated again: refreshed
    assert table.expire(now=20.0) == [] and table.expire(now=21.5) == [session(1)]
    table.touch(session(1), now=30.0)                      # touching never adds
    assert table.allowed == frozenset()


def test_a_full_table_admits_the_next_session_once_a_dead_one_has_expired() -> None:
    """16 sessions from different ports in quick succession, each heard once: the 17th is
    refused while all 16 are fresh, and admitted once the oldest has been silent for longer
    than the timeout."""
    table = PeerTable(max_peers=16, timeout_s=5.0)
    for i in range(16):
        assert table.add(session(i), now=0.25 * i)
    assert not table.add(session(16), now=4.0)             # every one heard within 5 s
    assert not table.add(session(16), now=5.0)
    assert table.add(session(16), now=5.1)                 # session 0, silent 5.1 s, is gone
    assert session(0) not in table.allowed and session(1) in table.allowed
    assert table.n_added == 16
    assert table.add(session(17), now=9.0)                 # expiry makes room for the rest
    assert set(table.added) == {session(16), session(17)}


def test_no_timeout_means_never_and_zero_peers_means_none() -> None:
    table = PeerTable(max_peers=1, timeout_s=None)
    assert table.add(session(1), now=0.0)
    assert table.expire(now=1e12) == [] and not table.add(session(2), now=1e12)
    assert not PeerTable(max_peers=0).add(session(1), now=0.0)


@pytest.mark.parametrize(("max_peers", "timeout_s"),
                         [(-1, 5.0), (2.5, 5.0), (True, 5.0), (16, 0.0), (16, -1.0),
                          (16, math.nan)])
def test_bad_limits_are_refused(max_peers: object, timeout_s: float) -> None:
    with pytest.raises(ConfigError) as err:
        PeerTable(max_peers=max_peers, timeout_s=timeout_s)  # type: ignore[arg-type]
    assert "\n" not in str(err.value)


def test_the_link_expires_its_peers_on_its_clock() -> None:
    """UdpLink (not opened: the peer policy needs no socket) with a fake clock."""
    clock = Clock()
    link = UdpLink(on_datagram=lambda d, a: None, peers=[CONFIGURED], max_peers=16,
                   peer_timeout_s=5.0, clock=clock)
    for i in range(16):
        assert link.authenticate_peer(session(i))
        clock.t += 0.1
    assert not link.authenticate_peer(session(16)) and link.counters.peers_refused == 1
    clock.t += 4.0
    link.authenticate_peer(session(15))                    # the last session is still alive
    link.touch_peer(session(14))
    clock.t += 1.0                                         # sessions 0..13 silent > 5 s
    assert link.authenticate_peer(session(16))             # room made by expiry
    assert link.counters.peers_expired == 14
    assert link.allowed_peers == {CONFIGURED, session(14), session(15), session(16)}
    clock.t += 5.5
    assert sorted(link.expire_peers()) == [session(14), session(15), session(16)]
    assert link.allowed_peers == {CONFIGURED} and link.counters.peers_expired == 17
