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
* O(1) per sample: ages are whole numbers of intervals, kept as a histogram over a sliding
  window of ``window`` samples.
* Before any age was reported every estimate is None: nothing is claimed about a link that
  has not shown its delay.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

__all__ = ["LinkEstimate"]


class LinkEstimate:
    """Sliding-window estimates of one vehicle's correction loop.

    Parameters
    ----------
    dt_s : telemetry interval.
    window : samples the estimates cover (default 250, 1 s at 250 Hz).
    """

    def __init__(self, dt_s: float, window: int = 250) -> None:
        if window < 1:
            raise ValueError(f"window: expected >= 1 sample, got {window}")
        self.dt_s = float(dt_s)
        self._dt_ms = self.dt_s * 1e3
        self.window = window
        self._ages: deque[int] = deque()           # ages (intervals) in the window
        self._hist: dict[int, int] = {}
        self._sum = 0
        self._sum2 = 0
        self._gaps: deque[int] = deque()            # intervals each accepted sample covered
        self._gap_sum = 0
        self._sent: deque[int] = deque()            # per sample: corrections sent (0 or 1)
        self._new: deque[int] = deque()             # per sample: a new correction in force
        self._sent_sum = 0
        self._new_sum = 0
        self._answered_us: int | None = None        # sample time of the correction in force
        self.last_age_ms: float | None = None
        """The age reported with the last sample (ms), None when none was in force."""
        self.rejected = 0
        """The vehicle's count of refused corrections (its controls[5])."""
        self.stale = 0
        """Of them, stale: older than SIM_WDOG_MS when judged (controls[6])."""
        self._median: int | None = None

    # ---------------------------------------------------------------- updates

    def on_sample(self, t_us: int, gap: int, age_ms: float, rejected: int, stale: int) -> None:
        """One accepted sample at ``t_us`` that ended ``gap`` intervals after the previous one
        (1: none missing), with the vehicle's report of the correction in force and refusals."""
        gap = max(int(gap), 1)
        self._push(self._gaps, gap)
        self._gap_sum += gap
        self.rejected, self.stale = int(rejected), int(stale)
        new = 0
        if age_ms >= 0 and math.isfinite(age_ms):
            self.last_age_ms = float(age_ms)
            d = round(age_ms / self._dt_ms)
            ages = self._ages
            ages.append(d)
            self._hist[d] = self._hist.get(d, 0) + 1
            self._sum += d
            self._sum2 += d * d
            if len(ages) > self.window:
                old = ages.popleft()
                c = self._hist[old] - 1
                if c:
                    self._hist[old] = c
                else:
                    del self._hist[old]
                self._sum -= old
                self._sum2 -= old * old
            self._median = None
            # The interval before t_us started one interval earlier; the correction in force
            # answers the sample that much older.
            answered = t_us - round((age_ms / 1e3 + self.dt_s) * 1e6)
            if answered != self._answered_us:
                new = 1
                self._answered_us = answered
        else:
            self.last_age_ms = None
        self._new.append(new)
        self._new_sum += new
        if len(self._new) > self.window:
            self._new_sum -= self._new.popleft()

    def on_sent(self, sent: bool) -> None:
        """Whether a correction was sent for the sample just taken."""
        s = 1 if sent else 0
        self._sent.append(s)
        self._sent_sum += s
        if len(self._sent) > self.window:
            self._sent_sum -= self._sent.popleft()

    def _push(self, q: deque[int], v: int) -> None:
        q.append(v)
        if len(q) > self.window:
            self._gap_sum -= q.popleft()

    def reset(self) -> None:
        """Forget everything (a new link session)."""
        self.__init__(self.dt_s, self.window)  # type: ignore[misc]

    # ---------------------------------------------------------------- estimates

    @property
    def delay_samples(self) -> int | None:
        """The median age over the window, in intervals; None before any was reported."""
        if not self._ages:
            return None
        if self._median is None:
            half = len(self._ages) // 2          # the upper median of an even count
            seen = 0
            for d in sorted(self._hist):
                seen += self._hist[d]
                if seen > half:
                    self._median = d
                    break
        return self._median

    @property
    def delay_max_samples(self) -> int | None:
        """The largest age over the window, in intervals."""
        return max(self._hist) if self._hist else None

    def as_dict(self) -> dict[str, Any]:
        """The estimates for a status document (ms, fractions, counts; None when unknown)."""
        n = len(self._ages)
        d, dmax = self.delay_samples, self.delay_max_samples
        jitter = None
        if n:
            var = max(self._sum2 / n - (self._sum / n) ** 2, 0.0)
            jitter = math.sqrt(var) * self._dt_ms
        lost = self._gap_sum - len(self._gaps)
        return {"delay_ms": None if d is None else d * self._dt_ms,
                "delay_samples": d,
                "delay_max_ms": None if dmax is None else dmax * self._dt_ms,
                "jitter_ms": jitter,
                "applied_age_ms": self.last_age_ms,
                "loss_down": lost / self._gap_sum if self._gap_sum else None,
                "loss_up": (max(0.0, 1.0 - self._new_sum / self._sent_sum)
                            if self._sent_sum and n else None),
                "vehicle_rejected": self.rejected, "vehicle_stale": self.stale}
