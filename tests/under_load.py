"""Run the test suite several times in a row while other processes keep cores busy.

No verdict of the suite may depend on the host's load. This is how that is shown:

    python tests/under_load.py                    # 3 runs, one core kept busy
    python tests/under_load.py --runs 5 --burners 2 -- -k packet_loss

Each burner is a process spinning on arithmetic for as long as the runs last; it is killed on
every exit. Arguments after ``--`` go to pytest. The exit status is 0 only if every run passed;
a table of the runs (exit status, duration, pytest's summary line) is printed at the end.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_SUMMARY = re.compile(r"^=*\s*(\d+ (passed|failed|error).*?)\s*=*$")


def _burn(parent: int) -> None:                # pragma: no cover - runs in the burner
    """Spin until killed, or until the parent is gone (killed itself, it cannot kill us)."""
    x = 0
    while os.getppid() == parent:
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def summary_line(output: str) -> str:
    """pytest's closing line ('773 passed in 150.07s'), or the last line if there is none."""
    lines = [ln.strip() for ln in output.splitlines() if ln.strip()]
    for ln in reversed(lines):
        m = _SUMMARY.match(ln)
        if m:
            return m.group(1)
    return lines[-1] if lines else "(no output)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="consecutive pytest runs (default 3)")
    ap.add_argument("--burners", type=int, default=1,
                    help="processes kept busy during the runs (default 1: one core)")
    ap.add_argument("--python", default=sys.executable,
                    help="the interpreter whose pytest runs (default: this one)")
    ap.add_argument("pytest_args", nargs="*", help="arguments for pytest, after --")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.burners < 0:
        ap.error("--runs must be >= 1 and --burners >= 0")

    ctx = mp.get_context("spawn")
    burners = [ctx.Process(target=_burn, args=(os.getpid(),), daemon=True, name=f"burner-{i}")
               for i in range(args.burners)]
    rows: list[tuple[int, int, float, str]] = []
    try:
        for b in burners:
            b.start()
        for i in range(1, args.runs + 1):
            print(f"run {i}/{args.runs} with {args.burners} busy process(es) ...", flush=True)
            t0 = time.monotonic()
            proc = subprocess.run([args.python, "-m", "pytest", "-p", "no:cacheprovider",
                                   *args.pytest_args], cwd=ROOT, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            dt = time.monotonic() - t0
            line = summary_line(proc.stdout)
            rows.append((i, proc.returncode, dt, line))
            print(f"  exit {proc.returncode} in {dt:.0f} s: {line}", flush=True)
            if proc.returncode != 0:
                tail = "\n".join(proc.stdout.splitlines()[-60:])
                print(tail, flush=True)
    finally:
        for b in burners:
            b.kill()
            b.join()
    print()
    print(f"{'run':>3}  {'exit':>4}  {'seconds':>7}  pytest")
    for i, rc, dt, line in rows:
        print(f"{i:>3}  {rc:>4}  {dt:>7.0f}  {line}")
    failed = sum(rc != 0 for _, rc, _, _ in rows)
    print(f"{len(rows) - failed} of {len(rows)} runs passed with {args.burners} busy process(es)")
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
