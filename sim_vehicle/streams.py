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
* The table is bounded: at most ``max_links`` links hold settings.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence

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
        self._interval: dict[Hashable, dict[int, int]] = {}
        self._last: dict[Hashable, dict[int, int]] = {}

    @property
    def active(self) -> bool:
        """Some link has a non-default interval."""
        return bool(self._interval)

    def set(self, link: Hashable, msg_id: float, interval_us: float) -> tuple[int, str]:
        """SET_MESSAGE_INTERVAL(``msg_id``, ``interval_us``) from ``link``: (MAV_RESULT, text).

        ``interval_us`` -1 turns the message off on this link, 0 restores the default, a
        positive value sends it at most once per that many µs of simulated time.
        """
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return mav.MAV_RESULT_DENIED, "message interval: non-finite parameter"
        if msg_id != int(msg_id) or int(msg_id) not in self.msg_ids:
            return mav.MAV_RESULT_DENIED, f"message interval: message {msg_id:g} not streamed"
        if not (interval_us == DISABLED or 0 <= interval_us <= 1e9):
            return mav.MAV_RESULT_DENIED, f"message interval: {interval_us:g} us invalid"
        mid, iv = int(msg_id), int(round(interval_us))
        table = self._interval.get(link)
        if table is None:
            if iv == DEFAULT:
                return mav.MAV_RESULT_ACCEPTED, f"message {mid}: default interval"
            if len(self._interval) >= self.max_links:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED, "message interval: too many links"
            table = self._interval[link] = {}
            self._last[link] = {}
        if iv == DEFAULT:
            table.pop(mid, None)
            self._last[link].pop(mid, None)
            if not table:
                del self._interval[link], self._last[link]
            return mav.MAV_RESULT_ACCEPTED, f"message {mid}: default interval"
        table[mid] = iv
        what = "off" if iv == DISABLED else f"every {iv} us"
        return mav.MAV_RESULT_ACCEPTED, f"message {mid}: {what} on this link"

    def get(self, link: Hashable, msg_id: float) -> int | None:
        """``interval_us`` of MESSAGE_INTERVAL for ``msg_id`` on ``link`` (-1 off), or None if
        the message is not streamed."""
        if not math.isfinite(msg_id) or msg_id != int(msg_id) or int(msg_id) not in self.msg_ids:
            return None
        iv = self._interval.get(link, {}).get(int(msg_id), DEFAULT)
        return DISABLED if iv == DISABLED else max(iv, self.dt_us)

    def select(self, link: Hashable, t_us: int) -> tuple[bool, ...] | None:
        """Which of ``msg_ids`` go to ``link`` with the sample at ``t_us``; None: all of them.

        A message with an interval is sent with the first sample, then with the first sample
        at least the interval after the last one sent.
        """
        table = self._interval.get(link)
        if table is None:
            return None
        last = self._last[link]
        due = []
        for mid in self.msg_ids:
            iv = table.get(mid, DEFAULT)
            if iv == DISABLED:
                due.append(False)
                continue
            prev = last.get(mid)
            ok = iv <= self.dt_us or prev is None or t_us - prev >= iv or t_us < prev
            if ok:
                last[mid] = t_us
            due.append(ok)
        return tuple(due)
