"""The CPUs this process may run on: the one reading of the affinity mask that the batch
simulator's worker count and the live runner's CPU placement both use; and the bookkeeping
thread (a recording's or a timestamp's writer) that runs below the event loop's."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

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


class BackgroundWorker:
    """A daemon thread that calls ``work()`` whenever it is woken, below the priority of the
    thread that wakes it (:func:`lower_this_thread`), so that a caller serving samples hands
    slow I/O over and goes on. A wake-up while ``work`` runs makes one more call, never a
    queue: ``work`` takes whatever is due when it runs. The thread starts at the first
    wake-up; a process that ends without :meth:`stop` is not held up by it.

    Parameters
    ----------
    work : callable
        Called on the worker's thread; an exception it raises ends the thread (``work``
        catches and records its own failures).
    name : str
        The thread's name.
    """

    def __init__(self, work: Callable[[], object], name: str) -> None:
        self._work = work
        self._name = name
        self._cond = threading.Condition()
        self._due = False
        self._stopped = False
        self._thread: threading.Thread | None = None

    @property
    def native_id(self) -> int | None:
        """The thread's native id once started (None before the first wake-up)."""
        return self._thread.native_id if self._thread is not None else None

    def wake(self) -> None:
        """Have ``work`` called soon, on the worker's thread (nothing after :meth:`stop`)."""
        with self._cond:
            if self._stopped:
                return
            self._due = True
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        lower_this_thread()          # the waking thread comes first when CPUs are short
        while True:
            with self._cond:
                while not (self._due or self._stopped):
                    self._cond.wait()
                if not self._due:
                    return
                self._due = False
            self._work()

    def stop(self) -> None:
        """Let a call that is due or under way finish, and end the thread."""
        with self._cond:
            self._stopped = True
            self._cond.notify()
            thread = self._thread
        if thread is not None:
            thread.join()
