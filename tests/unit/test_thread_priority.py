"""A bookkeeping thread runs below the event loop's (ftc_common.cpus.lower_this_thread,
BackgroundWorker)."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import pytest

from ftc_common.cpus import BACKGROUND_NICE, lower_this_thread
from ftc_common.mavlink.tlog import TlogWriter

linux = pytest.mark.skipif(not sys.platform.startswith("linux"),
                           reason="a thread's own nice value is Linux's")


def _nice_of(tid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, tid)


@linux
def test_lower_this_thread_lowers_that_thread_only() -> None:
    main = _nice_of(threading.get_native_id())
    seen: list[int] = []

    def body() -> None:
        assert lower_this_thread()
        seen.append(_nice_of(threading.get_native_id()))

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == [min(19, main + BACKGROUND_NICE)]
    assert _nice_of(threading.get_native_id()) == main       # the caller's thread unchanged


@linux
def test_the_tlog_writer_thread_runs_below_its_caller(tmp_path: Path) -> None:
    from ftc_common.mavlink.codec import MavCodec

    codec = MavCodec(system_id=1, component_id=1)
    frame = codec.encode(codec.mav.heartbeat_encode(2, 12, 0, 0, 4))
    main = _nice_of(threading.get_native_id())
    w = TlogWriter(tmp_path / "p.tlog", background=True, flush_interval_us=0)
    w.open()
    w.write(frame, t_us=1)             # handed over: the thread lowers itself, then writes it
    with w._cond:
        assert w._cond.wait_for(lambda: w._behind == 0 and not w._queue, timeout=10.0)
    assert w._worker is not None and w._worker.native_id is not None
    assert _nice_of(w._worker.native_id) == min(19, main + BACKGROUND_NICE)
    w.close()
