"""The CPUs this process may run on: the one reading of the affinity mask that the batch
simulator's worker count and the live runner's CPU placement both use."""

from __future__ import annotations

import os


def usable_cpus() -> tuple[int, ...]:
    """The CPUs this process may run on, highest-numbered first (CPU 0 usually serves the
    most interrupts, so it is taken last). Where the platform has no affinity mask, all of
    ``os.cpu_count()``."""
    try:
        cpus = os.sched_getaffinity(0)
    except (AttributeError, OSError):
        cpus = set(range(os.cpu_count() or 1))
    return tuple(sorted(cpus, reverse=True)) or (0,)


def usable_cores() -> int:
    """How many CPUs this process may run on (at least 1)."""
    return len(usable_cpus())
