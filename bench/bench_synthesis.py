"""Time to synthesize and certify every gain, with Clarabel and with SCS in the same run.

    python bench/bench_synthesis.py [--runs 5] [--config config/vtol.toml] [--json PATH]

Each run calls :func:`gcs_service.design.certify.synthesize` (L from (10), Kx from the pole-region
profile, Kr from (17), K from (28)/(34), then the certificate) once per solver, alternating the
solvers so that a busy machine slows both alike. Imports and the first (warm-up) call of each
solver are excluded: the figure is what a user waits for after the program has started. Times
are wall-clock medians over the runs; the per-stage split is the median of each stage. A solver
whose result fails its certificate is reported as refused, not timed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.errors import SynthesisError  # noqa: E402
from gcs_service.design.certify import synthesize  # noqa: E402

SOLVERS = ("CLARABEL", "SCS")
STAGES = ("L", "Kx", "K", "certify")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "vtol.toml")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    machine = print_machine("cvxpy", "clarabel", "scs")
    cfg = load_vehicle_config(args.config)
    times: dict[str, list[dict[str, float]]] = {s: [] for s in SOLVERS}
    refused: dict[str, str] = {}
    for solver in SOLVERS:  # warm-up: cvxpy's first canonicalization, solver imports
        try:
            synthesize(cfg, solver=solver)
        except SynthesisError as exc:
            refused[solver] = str(exc)
    for run in range(args.runs):
        for solver in SOLVERS:
            if solver in refused:
                continue
            t0 = time.perf_counter()
            gains, stage = synthesize(cfg, solver=solver)
            stage["total"] = time.perf_counter() - t0
            times[solver].append(stage)
        print(f"run {run + 1}/{args.runs} done", file=sys.stderr)
    rows = {}
    print(f"\nsynthesize + certify, median of {args.runs} runs (seconds)")
    print(f"{'solver':<10}" + "".join(f"{s:>10}" for s in (*STAGES, "total")))
    for solver in SOLVERS:
        if solver in refused:
            print(f"{solver:<10}refused: {refused[solver]}")
            rows[solver] = {"refused": refused[solver]}
            continue
        med = {k: statistics.median(r[k] for r in times[solver]) for k in (*STAGES, "total")}
        rows[solver] = med
        print(f"{solver:<10}" + "".join(f"{med[k]:>10.3f}" for k in (*STAGES, "total")))
    if all(s in rows and "total" in rows[s] for s in SOLVERS):
        ratio = rows["SCS"]["total"] / rows["CLARABEL"]["total"]
        print(f"\nSCS / Clarabel total time: {ratio:.2f}x")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "runs": args.runs, "median_s": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
