"""The vehicle's guard on incoming corrections: freshness, order, finiteness, amplitude and slew.

Invariants
----------
* Pure: time is passed in, nothing is read from a clock.
* A correction that is stale, not newer than the last one accepted, or non-finite is dropped
  and counted by reason; it never reaches the actuators.
* What is applied is clamped to ``limit`` and slewed by at most ``rate_limit_per_s * dt``.
* With no fresh correction for ``timeout_s`` the target returns to zero: the nominal
  autopilot alone flies the vehicle (it is stable without corrections).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def limit_step(applied: FloatArray, target: FloatArray, limit: FloatArray, max_step: FloatArray
               ) -> FloatArray:
    """Clamp ``target`` to +/- limit, then move ``applied`` towards it by at most ``max_step``.

    A target within reach is taken as it is: ``applied + (clamped - applied)`` can differ from
    ``clamped`` by an ulp, which may lie beyond the limit.
    """
    clamped = np.clip(target, -limit, limit)
    delta = clamped - applied
    return np.where(np.abs(delta) <= max_step, clamped,
                    applied + np.clip(delta, -max_step, max_step))


@dataclass
class CorrectionGuard:
    """Accepts or drops corrections and produces the u_add to apply over each interval.

    Parameters
    ----------
    limit : (m,) amplitude bound.
    rate_limit_per_s : (m,) slew bound.
    timeout_s : a correction older than this (by its sample time) is stale.
    """

    limit: FloatArray
    rate_limit_per_s: FloatArray
    timeout_s: float
    target: FloatArray = field(init=False)
    applied: FloatArray = field(init=False)
    last_sample_us: int = field(default=-1, init=False)
    last_accept_s: float = field(default=-np.inf, init=False)
    drops: dict[str, int] = field(default_factory=lambda: {"stale": 0, "out_of_order": 0,
                                                           "non_finite": 0, "wrong_size": 0})
    """Corrections dropped by the guard, by reason (the vehicle adds its own reasons)."""
    accepted: int = field(default=0, init=False)
    watchdog_trips: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.limit = np.asarray(self.limit, float)
        self.rate_limit_per_s = np.asarray(self.rate_limit_per_s, float)
        self.target = np.zeros_like(self.limit)
        self.applied = np.zeros_like(self.limit)

    def offer(self, now_s: float, sample_time_us: int, values: FloatArray) -> str | None:
        """Offer a correction answering the sample taken at ``sample_time_us``.

        Returns None when accepted, else the drop reason (also counted).
        """
        values = np.asarray(values, float)
        reason = None
        if values.shape != self.limit.shape:
            reason = "wrong_size"
        elif not all(map(math.isfinite, values.tolist())):   # a few values: no numpy reduction
            reason = "non_finite"
        elif sample_time_us <= self.last_sample_us:
            reason = "out_of_order"
        elif now_s - sample_time_us * 1e-6 > self.timeout_s:
            reason = "stale"
        if reason is not None:
            self.drops[reason] += 1
            return reason
        self.target = values.copy()
        self.last_sample_us = int(sample_time_us)
        self.last_accept_s = now_s
        self.accepted += 1
        return None

    def fresh(self, now_s: float) -> bool:
        return now_s - self.last_accept_s <= self.timeout_s

    def apply(self, now_s: float, dt_s: float) -> FloatArray:
        """The u_add to hold over the next interval of length ``dt_s`` starting at ``now_s``."""
        target = self.target.tolist()
        if not self.fresh(now_s) and any(t != 0.0 for t in target):
            self.target = np.zeros_like(self.target)
            target = self.target.tolist()
            self.watchdog_trips += 1
        # Same arithmetic as limit_step, element by element on Python floats: for the two
        # inputs of one vehicle this is several times cheaper than numpy on tiny arrays.
        out = []
        for cur, tgt, lim, rate in zip(self.applied.tolist(), target, self.limit.tolist(),
                                       self.rate_limit_per_s.tolist()):
            step = rate * dt_s
            tgt = min(max(tgt, -lim), lim)
            delta = tgt - cur
            out.append(tgt if -step <= delta <= step else cur + (step if delta > 0 else -step))
        self.applied = np.array(out)
        return self.applied
