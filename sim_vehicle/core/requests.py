"""Which received frames the vehicle acts on, and how many replies each peer may cost it.

One datagram packed with thousands of PARAM_REQUEST_LIST frames once made the vehicle build
35 replies for each, for an address it would not even send them to, and its telemetry stopped
for seconds. The adapter (:mod:`sim_vehicle.process`) now asks this gate about every accepted
frame before the vehicle handles it.

Invariants
----------
* Pure: links are opaque hashable keys (the adapter passes the sender's address); time is
  passed in, in s of a monotonic clock, not simulated time (a hostile sender acts in real
  time, whatever the simulation's pace).
* A frame from a sender that is not a peer is not acted upon and gets no answer; only its
  credentials count, and the adapter has judged those before (a verified signature, or a
  HEARTBEAT when signing is off). Each such frame but a HEARTBEAT is counted ``not_peer``.
* Each peer has a budget of reply frames, a token bucket of ``burst_frames`` refilled at
  ``rate_frames_per_s``. A request whose replies the budget cannot pay is dropped whole
  (nothing executed, nothing answered) and counted ``over_budget``; a GCS retries it, as it
  retries a lost frame. Frames that are never answered (corrections, HEARTBEAT, RADIO_STATUS)
  cost nothing and are never refused.
* The table is bounded by the peers: :meth:`RequestGate.retain` drops the buckets of links
  that are no longer peers.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Hashable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ftc_common.errors import ConfigError

if TYPE_CHECKING:      # the adapter's frame type; the gate needs no codec at run time
    from ftc_common.mavlink.codec import Frame

__all__ = ["RequestGate", "RequestLimits"]

_FREE = frozenset({"HEARTBEAT", "RADIO_STATUS", "SET_ACTUATOR_CONTROL_TARGET"})
"""Frames the vehicle never answers: they cost no budget."""


@dataclass(frozen=True, slots=True)
class RequestLimits:
    """How much the vehicle does for one datagram and for one peer.

    Attributes
    ----------
    max_frames_per_datagram : frames of one datagram looked at, at most (the codec's
        ``max_frames``); a GCS sends one frame per datagram, the vehicle's telemetry three.
    burst_frames : reply frames a peer may cost at once (about five parameter lists).
    rate_frames_per_s : reply frames per second a peer's budget regains, up to the burst.
    """

    max_frames_per_datagram: int = 16
    burst_frames: float = 200.0
    rate_frames_per_s: float = 100.0

    def __post_init__(self) -> None:
        if not isinstance(self.max_frames_per_datagram, int) or self.max_frames_per_datagram < 1:
            raise ConfigError("request limits: max_frames_per_datagram must be an integer >= 1, "
                              f"got {self.max_frames_per_datagram!r}")
        for name in ("burst_frames", "rate_frames_per_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"request limits: {name} must be finite and > 0, got {value!r}")


class _Bucket:
    __slots__ = ("t_s", "tokens")

    def __init__(self, tokens: float, t_s: float) -> None:
        self.tokens = tokens
        self.t_s = t_s


class RequestGate:
    """The vehicle's door: peers only, and a reply budget per peer.

    Parameters
    ----------
    limits : see :class:`RequestLimits`.
    n_params : parameters in the vehicle's table: what one PARAM_REQUEST_LIST costs.
    """

    def __init__(self, limits: RequestLimits, n_params: int) -> None:
        self.limits = limits
        self.n_params = int(n_params)
        self.drops = {"not_peer": 0, "over_budget": 0}
        self._buckets: dict[Hashable, _Bucket] = {}

    def estimate(self, frame: Frame) -> int:
        """Reply frames the vehicle will send for ``frame``, as far as known before handling
        it (a refusal's STATUSTEXT is paid afterwards, by :meth:`spend`)."""
        name = frame.name
        if name in _FREE:
            return 0
        if name == "PARAM_REQUEST_LIST":
            return self.n_params
        return 1

    def _bucket(self, link: Hashable, now_s: float) -> _Bucket:
        lim = self.limits
        b = self._buckets.get(link)
        if b is None:
            b = self._buckets[link] = _Bucket(lim.burst_frames, now_s)
        elif now_s > b.t_s:
            b.tokens = min(lim.burst_frames, b.tokens + (now_s - b.t_s) * lim.rate_frames_per_s)
            b.t_s = now_s
        return b

    def admit(self, frame: Frame, link: Hashable, *, peer: bool, now_s: float) -> bool:
        """Whether the vehicle may handle ``frame`` from ``link`` now.

        Parameters
        ----------
        frame : a frame the codec accepted.
        link : its sender.
        peer : whether the sender is an allowed peer (after its credentials in this very
            datagram were judged).
        now_s : the adapter's monotonic clock (s).
        """
        if not peer:
            if frame.name != "HEARTBEAT":
                self.drops["not_peer"] += 1
            return False
        cost = self.estimate(frame)
        if cost == 0:
            return True
        if self._bucket(link, now_s).tokens < cost:
            self.drops["over_budget"] += 1
            return False
        return True

    def spend(self, link: Hashable, n_frames: int, now_s: float) -> None:
        """``link`` was sent ``n_frames`` reply frames (the budget may go below zero: the
        excess is paid back by the next refills)."""
        if n_frames:
            self._bucket(link, now_s).tokens -= n_frames

    def tokens(self, link: Hashable, now_s: float) -> float:
        """The budget ``link`` has left at ``now_s`` (reply frames)."""
        if link not in self._buckets:
            return self.limits.burst_frames
        return self._bucket(link, now_s).tokens

    def retain(self, links: Collection[Hashable]) -> None:
        """Forget the budgets of links not in ``links`` (peers that expired)."""
        for link in [k for k in self._buckets if k not in links]:
            del self._buckets[link]

    def __len__(self) -> int:
        return len(self._buckets)
