"""What one sample costs the service when it comes alone, every interval, as in real time.

The protocol's whole per-sample path for one vehicle (``GcsProtocol.receive_datagrams``:
raw decode, core and detector step, channel, the correction encoded), measured in thread CPU
time per sample, first back to back, then with the process asleep for one telemetry interval
before each sample, as a service serving one vehicle at 250 Hz is. No socket and no event
loop: the difference is the cost of running the same code after a sleep (caches and branch
predictors cold, the CPU woken), which bounds what one vehicle can cost in real time.

    python bench/bench_wakeup.py --rate 250 --samples 1000 --runs 5

Prints the median over the runs of each; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import bench_fleet  # noqa: E402  (the fleet bench's pre-encoded telemetry)
import numpy as np  # noqa: E402

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.gains import load_gains  # noqa: E402
from gcs_service.service.protocol import GcsProtocol, GcsSettings  # noqa: E402

ADDR = ("127.0.0.1", 20000)
WARM = 300


def one_run(data: list[bytes], rate_hz: float, samples: int, gap_s: float) -> float:
    """CPU µs per sample over ``samples`` samples, each after ``gap_s`` of sleep."""
    cfg = load_vehicle_config(bench_fleet.CONFIG)
    gains = load_gains(bench_fleet.SYNTH, cfg.plant)
    proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(ADDR,), bindings={1: ADDR}))

    def serve(k: int) -> None:
        proto.receive_datagrams([(data[k], ADDR)], k / rate_hz)
        proto.datagrams_to_send()
        proto.events()

    for k in range(WARM):
        serve(k)
    cpu = 0.0
    clock = time.thread_time
    for k in range(WARM, WARM + samples):
        if gap_s:
            time.sleep(gap_s)
        c0 = clock()
        serve(k)
        cpu += clock() - c0
    return cpu / samples * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=250.0, help="telemetry rate (Hz)")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    data = bench_fleet.encode_fleet(1, args.rate, WARM + args.samples)[0]
    gap = 1.0 / args.rate
    back, asleep = [], []
    for _ in range(args.runs):                # alternating, so that drift hits both alike
        back.append(one_run(data, args.rate, args.samples, 0.0))
        asleep.append(one_run(data, args.rate, args.samples, gap))
    res = {"machine": f"{platform.processor() or platform.machine()}, python "
                      f"{platform.python_version()}, numpy {np.__version__}",
           "rate_hz": args.rate, "samples": args.samples, "runs": args.runs,
           "back_to_back_us": back, "after_sleep_us": asleep,
           "median_back_to_back_us": statistics.median(back),
           "median_after_sleep_us": statistics.median(asleep)}
    share = res["median_after_sleep_us"] * args.rate * 1e-4
    print(f"one vehicle's sample, whole protocol path: back to back "
          f"{res['median_back_to_back_us']:.1f} us, after {gap * 1e3:.1f} ms asleep "
          f"{res['median_after_sleep_us']:.1f} us of CPU (median of {args.runs}); at "
          f"{args.rate:g} Hz the latter alone is {share:.1f} % of a core")
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
