"""Programs started for one run die with the process that started them.

A parent that starts ``sim-vehicle`` or ``gcs-service`` for a run (``gcs_service.runs.live``)
puts its own pid in the child's environment as ``FTC_PARENT_PID``. The child, first thing in
``main``, asks the kernel to SIGKILL it when that parent ends (Linux
``prctl(PR_SET_PDEATHSIG)``), and exits at once if the parent has already ended, since the
request would then come too late. So a campaign worker killed by ``kill -9`` (or a Ray task
whose node is lost) leaves no vehicle or service behind. Elsewhere this does nothing.

The variable is removed from the environment once read, so that it binds only the child it
was set for.
"""

from __future__ import annotations

import os
import signal
import sys

PARENT_ENV = "FTC_PARENT_PID"

_PR_SET_PDEATHSIG = 1


def child_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with ``FTC_PARENT_PID`` set to this process."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def die_with_parent() -> bool:
    """Honour ``FTC_PARENT_PID`` (see the module docstring); True if the request was made."""
    want = os.environ.pop(PARENT_ENV, None)
    if not want:
        return False
    try:
        parent = int(want)
    except ValueError:
        return False
    return die_with(parent)


def die_with(parent: int) -> bool:
    """Ask the kernel to SIGKILL this process when ``parent`` (its parent now) ends, and
    exit at once if it has ended already; True if the request was made (Linux only).

    For worker processes a pool starts (``initializer=die_with, initargs=(os.getpid(),)``):
    a campaign killed with SIGTERM or SIGKILL runs no clean-up, and its idle workers would
    otherwise wait on their queue for ever."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        return False
    if os.getppid() != parent:
        os._exit(1)                       # the parent ended before the request was made
    return True
