"""What the once-a-minute save of the signing timestamp costs the call it falls due in.

A live codec saves its signing timestamp at start, once a minute and at exit
(``ftc_common/mavlink/signing.py``). The save is a write, an ``fsync`` and a rename. This bench
times, in the calling thread, a due ``SigningState.maybe_save`` written in the caller
(``save_in_background=False``) and handed to the writer thread (``save_in_background=True``; the
first hand-over starts the thread, so it is left out), in a directory beside the repository,
``--saves`` times each, alternating, and prints the medians and the largest.

    python bench/bench_signing_save.py --saves 40
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from _machine import print_machine  # noqa: E402

from ftc_common.mavlink.signing import SAVE_INTERVAL_US, SigningConfig, SigningState  # noqa: E402

KEY = bytes(range(32))


def caller_ms(directory: Path, saves: int) -> dict[str, list[float]]:
    """The caller's time (ms) of ``saves`` due saves of each kind, a minute of clock apart,
    the two kinds alternating (each its own state and file in ``directory``)."""
    now = 1_700_000_000_000_000
    states = {label: SigningState(SigningConfig(key=KEY, timestamp_file=directory / f"{i}.ts",
                                                save_in_background=background), now)
              for i, (label, background) in enumerate(KINDS)}
    out: dict[str, list[float]] = {label: [] for label, _ in KINDS}
    for _ in range(saves):
        now += SAVE_INTERVAL_US + 1
        for label, state in states.items():
            state.local_timestamp(now)
            t = time.perf_counter()
            state.maybe_save(now)
            out[label].append((time.perf_counter() - t) * 1e3)
            time.sleep(0.05)    # the writer's write ends before the next; the disk settles
    for state in states.values():
        state.close(now)
    return out


KINDS = (("in the caller", False), ("in the background", True))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--saves", type=int, default=40)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.saves < 1:
        p.error(f"--saves: expected at least 1, got {a.saves}")
    info = print_machine()
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp:
        times = caller_ms(Path(tmp), a.saves + 1)
    times = {k: v[1:] for k, v in times.items()}    # the first: the writer thread's start
    rows = {k: {"median_ms": statistics.median(v), "max_ms": max(v)} for k, v in times.items()}
    for k, r in rows.items():
        print(f"  a due save {k:18s}: the caller waits {r['median_ms']:7.3f} ms median, "
              f"{r['max_ms']:7.3f} ms at most ({a.saves} saves)")
    if a.json is not None:
        a.json.write_text(json.dumps({"machine": info, "saves": a.saves, "rows": rows,
                                      "times_ms": times}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
