"""The CPUs this process may run on: the one reading of the affinity mask that the batch
simulator's worker count and the live runner's CPU placement both use; and the priority of a
bookkeeping thread."""

from __future__ import annotations

import os
import threading

BACKGROUND_NICE = 10
"""How much lower a bookkeeping thread (a recording's or a timestamp's writer) runs than the
process's event loop (:func:`lower_this_thread`)."""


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


def lower_this_thread(increment: int = BACKGROUND_NICE) -> bool:
    """Lower the calling thread's scheduling priority by ``increment`` nice levels (at most
    to 19), leaving the process's other threads as they are: on a host with few CPUs a
    writer thread then never takes a CPU that the event loop's thread, serving a sample,
    wants. On Linux a thread's nice value is its own (``setpriority`` on its native id); an
    increase needs no privilege. Returns False where it cannot be done (the thread runs on
    unchanged)."""
    try:
        tid = threading.get_native_id()
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + increment))
    except (AttributeError, OSError):
        return False
    return True
