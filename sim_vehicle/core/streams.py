"""Per-link message intervals: MAV_CMD_SET_MESSAGE_INTERVAL and MAV_CMD_GET_MESSAGE_INTERVAL.

A ground station that only needs the vehicle's replies (a scripted campaign client, a
parameter tool) can turn the telemetry down or off on its own link, while the link of the
service keeps every sample. As in ArduPilot, an interval applies to the link the command came
in on, not to the vehicle as a whole.

Invariants
----------
* Pure: links are opaque hashable keys (the adapter uses the peer's UDP address), time is the
  simulated sample time passed in.
* Intervals count in simulated time, so a lockstep run and a real-time run send the same
  samples; an interval at or below the telemetry interval means every sample.
* With no interval set on any link, :meth:`select` returns None and costs one attribute test.
* The table is bounded: at most ``max_links`` links hold settings, and the adapter drops the
  settings of a link whose peer expired (:meth:`StreamIntervals.retain`); only peers reach it.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Hashable, Sequence

from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

__all__ = ["StreamIntervals"]

DISABLED = -1
"""``param2`` of SET_MESSAGE_INTERVAL (and ``interval_us`` of MESSAGE_INTERVAL): stream off."""
DEFAULT = 0
"""``param2`` of SET_MESSAGE_INTERVAL: back to the default (every sample)."""


class StreamIntervals:
    """Intervals of the streamed messages ``msg_ids``, per link, in µs of simulated time.

    Parameters
    ----------
    msg_ids : the message ids of one telemetry sample, in the order they are sent.
    dt_us : the telemetry interval (the default interval of every streamed message).
    max_links : at most this many links hold non-default settings.
    """

    def __init__(self, msg_ids: Sequence[int], dt_us: int, max_links: int = 64) -> None:
        self.msg_ids = tuple(int(i) for i in msg_ids)
        self.dt_us = int(dt_us)
        self.max_links = max_links
        # link -> message id -> [interval µs (-1 off), sample time last sent (-1: never)];
        # only non-default settings, and only links that hold one.
        self._links: dict[Hashable, dict[int, list[int]]] = {}

    @property
    def active(self) -> bool:
        """Some link has a non-default interval."""
        return bool(self._links)

    def _streamed(self, msg_id: float) -> int | None:
        """``msg_id`` as one of ``msg_ids``, or None (not finite, not whole, not streamed)."""
        if math.isfinite(msg_id) and msg_id == int(msg_id) and int(msg_id) in self.msg_ids:
            return int(msg_id)
        return None

    def set(self, link: Hashable, msg_id: float, interval_us: float) -> tuple[int, str]:
        """SET_MESSAGE_INTERVAL(``msg_id``, ``interval_us``) from ``link``: (MAV_RESULT, text).

        ``interval_us`` -1 turns the message off on this link, 0 restores the default, a
        value in 1..1e9 (rounded to whole µs) sends it at most once per that many µs of
        simulated time; anything else is denied.
        """
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return mav.MAV_RESULT_DENIED, "message interval: non-finite parameter"
        mid = self._streamed(msg_id)
        if mid is None:
            return mav.MAV_RESULT_DENIED, not_streamed(msg_id)
        # A fraction of a µs is not "default": 0 < interval < 1 would round to 0 and silently
        # mean something else than asked.
        if not (interval_us in (DISABLED, DEFAULT) or 1 <= interval_us <= 1e9):
            return mav.MAV_RESULT_DENIED, f"message interval: {interval_us:g} us invalid"
        iv = int(round(interval_us))
        table = self._links.get(link)
        if iv == DEFAULT:
            if table is not None:
                table.pop(mid, None)
                if not table:
                    del self._links[link]
            return mav.MAV_RESULT_ACCEPTED, f"message {mid}: default interval"
        if table is None:
            if len(self._links) >= self.max_links:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED, "message interval: too many links"
            table = self._links[link] = {}
        table.setdefault(mid, [iv, -1])[0] = iv
        what = "off" if iv == DISABLED else f"every {iv} us"
        return mav.MAV_RESULT_ACCEPTED, f"message {mid}: {what} on this link"

    def retain(self, links: Collection[Hashable]) -> None:
        """Forget the settings of links not in ``links`` (peers that expired): a link's
        intervals live as long as the link."""
        for link in [k for k in self._links if k not in links]:
            del self._links[link]

    def get(self, link: Hashable, msg_id: float) -> int | None:
        """``interval_us`` of MESSAGE_INTERVAL for ``msg_id`` on ``link`` (-1 off), or None if
        the message is not streamed."""
        mid = self._streamed(msg_id)
        if mid is None:
            return None
        entry = self._links.get(link, {}).get(mid)
        if entry is None:
            return self.dt_us
        iv = entry[0]
        return DISABLED if iv == DISABLED else max(iv, self.dt_us)

    def select(self, link: Hashable, t_us: int) -> tuple[bool, ...] | None:
        """Which of ``msg_ids`` go to ``link`` with the sample at ``t_us``; None: all of them.

        A message with an interval is sent with the first sample, then with the first sample
        at least the interval after the last one sent.
        """
        table = self._links.get(link)
        if table is None:
            return None
        due = []
        for mid in self.msg_ids:
            entry = table.get(mid)
            if entry is None:
                due.append(True)
                continue
            iv, prev = entry
            ok = iv != DISABLED and (iv <= self.dt_us or prev < 0 or t_us - prev >= iv
                                     or t_us < prev)
            if ok:
                entry[1] = t_us
            due.append(ok)
        return tuple(due)


def not_streamed(msg_id: float) -> str:
    """STATUSTEXT of a SET or GET_MESSAGE_INTERVAL for a message the vehicle does not stream."""
    return f"message interval: message {msg_id:g} not streamed"
