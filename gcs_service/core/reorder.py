"""A short hold for samples that arrive ahead of a missing one (a jitter buffer), without I/O.

On a link whose jitter exceeds the telemetry interval, datagrams overtake each other: with
+/- 5 ms of uniform jitter at 250 Hz (4 ms apart), about one sample in six arrives after its
successor. Stepped as it comes, the successor bridges the "missing" interval (y interpolated,
the reported input held, :class:`~gcs_service.core.channel.VehicleChannel`), and the late
sample is then rejected as out of order. The held input is wrong over that interval, so the
fault estimate moves a little; through the state predictor's horizon the correction sent
moves by much more, is applied a round trip later, and the input jump it causes meets the next
bridged interval: an echo (docs/mathematics.md, "Reordered samples").

So a sample that would bridge is held for at most ``hold_s`` (local clock) for the one it
skips. The missing sample, if it comes in time, steps first with its own input, and the held
one follows as an ordinary step. If it does not come (a lost sample), the held one steps when
its hold ends, bridging as before. A hold never reorders what it releases: samples leave in
sample-time order.

The buffer only keeps the samples and their deadlines; which samples to hold, and whether a
held one can step, is the channel's decision (:meth:`VehicleChannel.would_bridge`).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")

HOLD_S = 0.006
"""The default hold: the lateness a sample can have behind its successor on a link with
+/- 5 ms of uniform jitter at 250 Hz (10 ms of spread less the 4 ms between samples)."""
HOLD_LIMIT = 8
"""Samples held per vehicle at most; beyond it the earliest is released at once."""


@dataclass
class ReorderBuffer(Generic[T]):
    """The samples of one vehicle held for an earlier one, in sample-time order."""

    hold_s: float = HOLD_S
    limit: int = HOLD_LIMIT
    _t_us: list[int] = field(default_factory=list)
    _items: list[tuple[float, T]] = field(default_factory=list)
    held: int = 0
    """Samples held so far (each counted once)."""
    recovered: int = 0
    """Late samples that arrived while a successor was held, and so stepped in their place."""

    def __post_init__(self) -> None:
        if not self.hold_s > 0:
            raise ValueError(f"reorder hold: expected > 0 s, got {self.hold_s!r}")
        if self.limit < 1:
            raise ValueError(f"reorder hold: expected a limit >= 1, got {self.limit!r}")

    def __len__(self) -> int:
        return len(self._t_us)

    def hold(self, t_us: int, item: T, now_s: float) -> bool:
        """Hold a sample until ``now_s + hold_s``; False (not held) for a time already held."""
        i = bisect.bisect_left(self._t_us, t_us)
        if i < len(self._t_us) and self._t_us[i] == t_us:
            return False
        self._t_us.insert(i, t_us)
        self._items.insert(i, (now_s + self.hold_s, item))
        self.held += 1
        return True

    @property
    def head_t_us(self) -> int | None:
        """Sample time of the earliest held sample, None when empty."""
        return self._t_us[0] if self._t_us else None

    @property
    def deadline(self) -> float | None:
        """When the earliest held sample must step (local clock), None when empty: the end of
        the first hold to end. A later sample may have come first; once its hold is over, the
        samples before it cannot wait longer, since they would step after it otherwise."""
        return min(d for d, _ in self._items) if self._items else None

    def head_due(self, now_s: float) -> bool:
        """Whether the earliest held sample must step now: a hold has ended (:attr:`deadline`),
        or the buffer is over its limit."""
        d = self.deadline
        return d is not None and (d <= now_s or len(self) > self.limit)

    def pop(self) -> T:
        """Release the earliest held sample."""
        self._t_us.pop(0)
        return self._items.pop(0)[1]
