"""Campaign throughput: paper-scenario runs per minute with --jobs 1 and --jobs 2.

    python bench/bench_campaign.py [--repeats 3] [--campaign config/campaigns/paper.toml] [--json PATH]

Each repeat runs the real command, ``gcs-service campaign FILE --out TMP --jobs J``, into a
fresh directory (so nothing is resumed), for J = 1 and J = 2 alternately. A run is one scenario
variant (the paper campaign has three: no FTC, Gamma = 1, Gamma = 10, each 60 s simulated in
lockstep through its own vehicle and service processes). The figure is the median over repeats
of runs per minute of wall time, start-up and report writing included.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402


def _once(campaign: Path, jobs: int) -> tuple[float, int]:
    out = Path(tempfile.mkdtemp(prefix=f"bench_campaign_j{jobs}_"))
    try:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gcs_service.cli", "campaign", str(campaign),
                        "--out", str(out), "--jobs", str(jobs)], cwd=ROOT, check=True,
                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        lines = (out / "results.jsonl").read_text().splitlines()
        ok = sum(json.loads(line).get("status") == "ok" for line in lines)
        if ok != len(lines):
            raise SystemExit(f"bench_campaign: {len(lines) - ok} of {len(lines)} runs failed in {out}")
        return wall, len(lines)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--campaign", type=Path, default=ROOT / "config" / "campaigns" / "paper.toml")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    machine = print_machine("pymavlink", "eclipse-zenoh")
    walls: dict[int, list[float]] = {1: [], 2: []}
    runs = 0
    for rep in range(args.repeats):
        for jobs in (1, 2):
            wall, runs = _once(args.campaign, jobs)
            walls[jobs].append(wall)
            print(f"repeat {rep + 1}/{args.repeats}, --jobs {jobs}: {runs} runs in {wall:.1f} s",
                  file=sys.stderr)
    print(f"\n{args.campaign.name}: {runs} runs per campaign, median of {args.repeats} repeats")
    print(f"{'jobs':>6}{'wall (s)':>12}{'runs/min':>12}")
    res = {}
    for jobs, w in walls.items():
        med = statistics.median(w)
        res[jobs] = {"wall_s": w, "wall_s_median": med, "runs_per_min": runs / med * 60}
        print(f"{jobs:>6}{med:>12.1f}{runs / med * 60:>12.2f}")
    print(f"speed-up of --jobs 2 over --jobs 1: {res[1]['wall_s_median'] / res[2]['wall_s_median']:.2f}x")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "campaign": str(args.campaign),
                                         "runs": runs, "results": res}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
