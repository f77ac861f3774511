"""A seeded, in-process network emulator for the UDP path: loss, delay, jitter, reordering.

Used to test and measure how the loop degrades on a bad link (``--netem`` on both programs).
Invariants:

* Deterministic for a seed: the same sequence of datagrams gets the same fate.
* Only outgoing datagrams are affected; each is dropped with probability ``loss`` or handed
  to the socket after ``delay +/- jitter`` (uniform), so datagrams overtake each other
  (reordering) whenever the jitter exceeds their spacing.
* Parsing errors are one ConfigError line.
"""

from __future__ import annotations

import asyncio
import random
from dataclasses import dataclass
from typing import Callable

from ftc_common.errors import ConfigError


@dataclass(frozen=True, slots=True)
class NetemSpec:
    loss: float = 0.0
    """Probability that a datagram is dropped, 0..1."""
    delay_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0

    @staticmethod
    def parse(text: str) -> "NetemSpec":
        """``loss=0.1,delay=20ms,jitter=10ms,seed=1`` (delays in ms or s)."""
        fields: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = part.partition("=")
            if not sep or key not in ("loss", "delay", "jitter", "seed"):
                raise ConfigError(f"--netem {text!r}: expected loss=P,delay=MS ms,jitter=MS ms,"
                                  f"seed=N; bad item {part!r}")
            scale = 1.0
            if key in ("delay", "jitter"):
                if value.endswith("ms"):
                    value, scale = value[:-2], 1e-3
                elif value.endswith("s"):
                    value = value[:-1]
                else:
                    scale = 1e-3
            try:
                fields[key] = float(value) * scale
            except ValueError:
                raise ConfigError(f"--netem {text!r}: {key} must be a number") from None
        spec = NetemSpec(loss=fields.get("loss", 0.0), delay_s=fields.get("delay", 0.0),
                         jitter_s=fields.get("jitter", 0.0), seed=int(fields.get("seed", 0)))
        if not 0.0 <= spec.loss <= 1.0:
            raise ConfigError(f"--netem {text!r}: loss must be in [0, 1]")
        if spec.delay_s < 0 or spec.jitter_s < 0 or spec.jitter_s > spec.delay_s:
            raise ConfigError(f"--netem {text!r}: need 0 <= jitter <= delay")
        return spec


class Netem:
    """Applies a NetemSpec to a send function on an event loop."""

    def __init__(self, spec: NetemSpec) -> None:
        self.spec = spec
        self._rng = random.Random(spec.seed)
        self.dropped = 0
        self.delayed = 0

    def send(self, loop: asyncio.AbstractEventLoop, deliver: Callable[[], None]) -> None:
        if self._rng.random() < self.spec.loss:
            self.dropped += 1
            return
        d = self.spec.delay_s + self._rng.uniform(-self.spec.jitter_s, self.spec.jitter_s)
        if d <= 0:
            deliver()
            return
        self.delayed += 1
        loop.call_later(d, deliver)
