"""Benchmark of MavCodec: the fast path against the pymavlink reference path.

Measures the median per-call time of

* ``decode`` of one telemetry datagram (ATTITUDE + LOCAL_POSITION_NED + ACTUATOR_CONTROL_TARGET,
  as the vehicle sends every sample), and
* ``encode`` of one SET_ACTUATOR_CONTROL_TARGET (the service's correction),

unsigned and signed, with ``MavCodec(fast=True)`` and ``MavCodec(fast=False)``. Runs of the two
paths alternate so that a busy machine slows both alike; each figure is the median over runs of
the mean time per call within a run. Signed datagrams are all distinct (fresh timestamps), so
every decode verifies an HMAC and passes the replay window, as in the live loop.

Usage::

    python bench/bench_codec.py [--quick] [--runs N] [--calls N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig

KEY = bytes(range(32))
T0_US = 1_700_000_000_000_000
_clock = time.process_time  # CPU time of this process: a busy machine does not inflate it


class _FixedClock:
    """A clock that never moves: timestamps then advance only by pymavlink's +1 per frame."""

    def __call__(self) -> int:
        return T0_US


def _codec(sys_id: int, comp_id: int, signed: bool, fast: bool) -> MavCodec:
    cfg = SigningConfig(key=KEY, link_id=1) if signed else None
    return MavCodec(system_id=sys_id, component_id=comp_id, signing=cfg, now_us=_FixedClock(), fast=fast)


def telemetry_datagrams(count: int, signed: bool) -> list[bytes]:
    """``count`` distinct telemetry datagrams, as the vehicle would send them."""
    tx = _codec(1, 1, signed, fast=False)
    mav = tx.mav
    out = []
    for k in range(count):
        t_ms = 4 * k
        frames = [
            tx.encode(mav.attitude_encode(t_ms, 0.01 * k, -0.02, 0.5, 0.1, -0.2, 0.3)),
            tx.encode(mav.local_position_ned_encode(t_ms, 1.0, -2.0, -10.0 + 0.001 * k, 0.1, 0.2, -0.3)),
            tx.encode(mav.actuator_control_target_encode(1000 * t_ms, 0, [0.1, -0.2, 0.3, 0.55, 0, 0, 0, 0])),
        ]
        out.append(b"".join(frames))
    return out


def _correction(codec: MavCodec) -> Any:
    return codec.mav.set_actuator_control_target_encode(987654321, 0, 1, 1, [0.5, -0.5, 0.25, 0, 0, 0, 0, 1.0])


def _time_decode(datagrams: list[bytes], signed: bool, fast: bool) -> float:
    rx = _codec(255, 190, signed, fast)  # a fresh receiver: every signed datagram is new to it
    decode = rx.decode
    t0 = _clock()
    for dg in datagrams:
        decode(dg)
    elapsed = _clock() - t0
    if rx.counters.accepted != 3 * len(datagrams):
        raise RuntimeError(f"decode accepted {rx.counters.accepted} of {3 * len(datagrams)} frames: {rx.counters}")
    return elapsed / len(datagrams)


def _time_encode(calls: int, signed: bool, fast: bool) -> float:
    tx = _codec(1, 1, signed, fast)
    msg = _correction(tx)
    encode = tx.encode
    t0 = _clock()
    for _ in range(calls):
        encode(msg)
    return (_clock() - t0) / calls


def run(runs: int, calls: int) -> list[dict[str, Any]]:
    """Measure every case; return one row per (operation, signing) with both paths."""
    cases: list[tuple[str, bool, Callable[[bool], float]]] = []
    for signed in (False, True):
        pool = telemetry_datagrams(calls, signed)
        cases.append(("decode(telemetry datagram)", signed, lambda fast, p=pool, s=signed: _time_decode(p, s, fast)))
        cases.append(("encode(SET_ACTUATOR_CONTROL_TARGET)", signed,
                      lambda fast, s=signed: _time_encode(calls, s, fast)))
    rows = []
    for name, signed, measure in cases:
        for fast in (True, False):  # warm-up: fast-path plans, caches, allocator
            measure(fast)
        samples: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(runs):
            for fast in (False, True):  # interleaved, so that background load hits both
                samples[fast].append(measure(fast))
        ref, fast_t = statistics.median(samples[False]), statistics.median(samples[True])
        rows.append({
            "operation": name,
            "signed": signed,
            "reference_us": ref * 1e6,
            "fast_us": fast_t * 1e6,
            "speedup": ref / fast_t,
            "reference_runs_us": [s * 1e6 for s in samples[False]],
            "fast_runs_us": [s * 1e6 for s in samples[True]],
        })
    return rows


def _table(rows: list[dict[str, Any]]) -> str:
    head = f"{'operation':<38} {'signing':<9} {'reference µs':>13} {'fast µs':>9} {'speedup':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['operation']:<38} {'signed' if r['signed'] else 'unsigned':<9} "
                     f"{r['reference_us']:>13.1f} {r['fast_us']:>9.1f} {r['speedup']:>7.2f}x")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print a table; return 0 on success, 2 on bad arguments."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 runs of 300 calls (a smoke test)")
    parser.add_argument("--runs", type=int, default=None, help="runs per case and path (default 9; at least 5)")
    parser.add_argument("--calls", type=int, default=None, help="calls per run (default 3000)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the results as JSON")
    args = parser.parse_args(argv)
    runs = args.runs if args.runs is not None else (5 if args.quick else 9)
    calls = args.calls if args.calls is not None else (300 if args.quick else 3000)
    if runs < 5 or calls < 1:
        parser.error("--runs must be at least 5 and --calls at least 1")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _machine import print_machine

    machine = print_machine("pymavlink")
    rows = run(runs, calls)
    print(f"MavCodec fast path vs pymavlink reference: median of {runs} runs x {calls} calls")
    print(_table(rows))
    if args.json is not None:
        report = {"runs": runs, "calls": calls, "machine": machine, "results": rows}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
