"""Per-vehicle estimate of the correction loop's delay, its jitter and the link's loss, without I/O.

What is measured
----------------
The vehicle reports, with each sample k, the age of the correction in force over the interval
before it (ACTUATOR_CONTROL_TARGET controls[4], docs/mavlink.md §3): t_{k-1} minus the sample
time that correction answers, -1 when none is in force. That age is the loop's delay as the
plant feels it: the round trip (sample out, correction back) rounded up to the next interval
boundary, the quantity the predictor (:mod:`gcs_service.core.predictor`) and the certified
delay margin speak of. In lockstep with SIM_CORR_DELAY_N = N it is exactly N intervals.

* ``delay_samples``: the median age over the window, in telemetry intervals (what the
  predictor predicts over); ``delay_ms`` the same in ms.
* ``delay_max_ms``: the largest age over the window (what the margin must cover).
* ``jitter_ms``: the standard deviation of the ages over the window.
* ``loss_down``: the fraction of samples that did not arrive (gaps in the sample times).
* ``loss_up``: the fraction of corrections sent that never came into force (lost, refused by
  the vehicle, or superseded by a later one within the same interval).
* the vehicle's refusal counters (controls[5], controls[6]: stale).

Invariants
----------
* Pure: sample times and counts in, numbers out; no clock.
* O(1) per sample, a few integer updates: the window is four blocks of ``window / 4``
  samples, each with its own histogram of ages (whole numbers of intervals) and counts. The
  maximum follows every sample (what the margin is judged on, at once); the median, the
  jitter and the losses are those of the last four blocks, renewed at each block's end (the
  median is taken from the first age on, before the first block ends).
* Before any age was reported every estimate is None: nothing is claimed about a link that
  has not shown its delay.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["LinkEstimate"]


class _Block:
    __slots__ = ("hist", "n", "s", "s2", "vmax", "samples", "expected", "sent", "new")

    def __init__(self) -> None:
        self.hist: dict[int, int] = {}
        self.n = self.s = self.s2 = 0
        self.vmax = -1
        self.samples = self.expected = self.sent = self.new = 0


class LinkEstimate:
    """Sliding-window estimates of one vehicle's correction loop.

    Parameters
    ----------
    dt_s : telemetry interval.
    window : samples the estimates cover (default 250, 1 s at 250 Hz), in four blocks.
    """

    BLOCKS = 4

    def __init__(self, dt_s: float, window: int = 250) -> None:
        if window < 1:
            raise ValueError(f"window: expected >= 1 sample, got {window}")
        self.dt_s = float(dt_s)
        self._dt_ms = self.dt_s * 1e3
        self._inv_dt_ms = 1.0 / self._dt_ms
        self._dt_us = round(self.dt_s * 1e6)
        self.window = window
        self._block_len = max(1, window // self.BLOCKS)
        self._done: list[_Block] = []               # the last BLOCKS - 1 finished blocks
        self._cur = _Block()
        self._max_done = -1                        # largest age in the finished blocks
        self._median: int | None = None
        self._answered_us: int | None = None        # sample time of the correction in force
        self.in_force_us: int | None = None
        """The sample time (µs) the correction in force over the interval that ended at the
        last sample answers, None when the vehicle reported none (or no age)."""
        self.last_age_ms: float | None = None
        """The age reported with the last sample (ms), None when none was in force."""
        self.rejected = 0
        """The vehicle's count of refused corrections (its controls[5])."""
        self.stale = 0
        """Of them, stale: older than SIM_WDOG_MS when judged (controls[6])."""

    # ---------------------------------------------------------------- updates

    def on_sample(self, t_us: int, gap: int, age_ms: float, rejected: int, stale: int) -> None:
        """One accepted sample at ``t_us`` that ended ``gap`` intervals after the previous one
        (1: none missing), with the vehicle's report of the correction in force and refusals."""
        b = self._cur
        if b.samples >= self._block_len:    # rolled here, so that on_sent counts in its block
            self._roll()
            b = self._cur
        b.samples += 1
        b.expected += gap if gap > 1 else 1
        self.rejected, self.stale = rejected, stale
        if age_ms >= 0.0:                           # NaN and -1 (none in force) fail this
            self.last_age_ms = age_ms
            d = round(age_ms * self._inv_dt_ms)
            h = b.hist
            h[d] = h.get(d, 0) + 1
            b.n += 1
            b.s += d
            b.s2 += d * d
            if d > b.vmax:
                b.vmax = d
            if self._median is None:
                self._median = d
            # The interval before t_us started one interval earlier; the correction in force
            # answers the sample that much older.
            answered = t_us - self._dt_us - round(age_ms * 1e3)
            self.in_force_us = answered
            if answered != self._answered_us:
                b.new += 1
                self._answered_us = answered
        else:
            self.last_age_ms = None
            self.in_force_us = None

    def on_sent(self, sent: bool) -> None:
        """Whether a correction was sent for the sample just taken."""
        if sent:
            self._cur.sent += 1

    def _roll(self) -> None:
        done = self._done
        done.append(self._cur)
        if len(done) > self.BLOCKS:
            del done[0]
        self._cur = _Block()
        self._max_done = max(b.vmax for b in done)
        hist: dict[int, int] = {}
        for b in done:
            for d, c in b.hist.items():
                hist[d] = hist.get(d, 0) + c
        n = sum(hist.values())
        if n:
            half, seen = n // 2, 0              # the upper median of an even count
            for d in sorted(hist):
                seen += hist[d]
                if seen > half:
                    self._median = d
                    break

    def reset(self) -> None:
        """Forget everything (a new link session)."""
        self.__init__(self.dt_s, self.window)  # type: ignore[misc]

    # ---------------------------------------------------------------- estimates

    @property
    def delay_samples(self) -> int | None:
        """The median age over the window, in intervals; None before any was reported."""
        return self._median

    @property
    def delay_max_samples(self) -> int | None:
        """The largest age over the window and the current block, in intervals."""
        m = self._cur.vmax if self._cur.vmax > self._max_done else self._max_done
        return None if m < 0 else m

    def as_dict(self) -> dict[str, Any]:
        """The estimates for a status document (ms, fractions, counts; None when unknown)."""
        blocks = [*self._done, self._cur]
        n = sum(b.n for b in blocks)
        d, dmax = self.delay_samples, self.delay_max_samples
        jitter = None
        if n:
            mean = sum(b.s for b in blocks) / n
            var = max(sum(b.s2 for b in blocks) / n - mean * mean, 0.0)
            jitter = math.sqrt(var) * self._dt_ms
        expected = sum(b.expected for b in blocks)
        got = sum(b.samples for b in blocks)
        sent = sum(b.sent for b in blocks)
        new = sum(b.new for b in blocks)
        return {"delay_ms": None if d is None else d * self._dt_ms,
                "delay_samples": d,
                "delay_max_ms": None if dmax is None else dmax * self._dt_ms,
                "jitter_ms": jitter,
                "applied_age_ms": self.last_age_ms,
                "loss_down": (expected - got) / expected if expected else None,
                "loss_up": max(0.0, 1.0 - new / sent) if sent and n else None,
                "vehicle_rejected": self.rejected, "vehicle_stale": self.stale}
