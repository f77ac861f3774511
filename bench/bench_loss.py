"""The paper scenario live, in real time, under packet loss, delay and reordering.

    python bench/bench_loss.py [--gamma 10] [--json PATH] [--settings "loss=0.1,delay=20ms,jitter=10ms" ...]

Each setting runs the whole paper scenario (60 s, synthesized gains) through real
``sim-vehicle`` and ``gcs-service run`` processes in REAL-TIME mode, with the seeded netem shim
(``--netem``) on both send paths (vehicle seed 1, service seed 2). The vehicle's correction
watchdog SIM_WDOG_MS is raised to 150 ms in every run, the lossless one included, because the
default (5 telemetry intervals, 20 ms) rejects every correction once the round trip exceeds it.
The table gives the RMS tracking error per fault window (e = r - y over the three outputs,
from the vehicle's tlog) and its ratio to the lossless run measured in the same invocation,
and the stability envelope (max |y|).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.discrete import reference  # noqa: E402
from gcs_service.paper import figures as report  # noqa: E402
from gcs_service.runs.live import LiveSpec, run_live_async  # noqa: E402

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
DEFAULT_SETTINGS = ("loss=0.05,delay=10ms,jitter=5ms", "loss=0.1,delay=20ms,jitter=10ms",
                    "loss=0.2,delay=20ms,jitter=10ms")
WDOG_MS = 150.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gamma", type=float, default=10.0)
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    machine = print_machine("pymavlink")
    cfg = load_vehicle_config(CONFIG)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_loss_"))
    windows = report.fault_windows(cfg.scenario)
    rows: dict[str, dict[str, object]] = {}
    for setting in ["lossless", *args.settings]:
        spec = LiveSpec(config=CONFIG, gains=SYNTH, scenario=cfg.scenario,
                        out_dir=str(out / setting.replace("=", "").replace(",", "_")),
                        gamma=args.gamma, realtime=True,
                        netem=None if setting == "lossless" else setting,
                        params=(("SIM_WDOG_MS", WDOG_MS),), timeout_s=cfg.scenario.duration_s + 120)
        res = asyncio.run(run_live_async(spec))
        e = r[None] - res.y
        rms = {}
        for name, t0, t1 in windows:
            sel = (res.t_s >= t0) & (res.t_s <= t1)
            rms[name] = float(np.sqrt(np.mean(e[sel] ** 2)))
        rows[setting] = {"rms_error": rms, "max_abs_y": float(np.abs(res.y).max()),
                         "samples": res.samples, "wall_s": res.wall_s,
                         "finite": bool(np.isfinite(res.y).all())}
        print(f"{setting}: done ({res.samples} samples, {res.wall_s:.0f} s)", file=sys.stderr)
    base = rows["lossless"]["rms_error"]
    names = [w[0] for w in windows]
    print(f"\npaper scenario, real time, Gamma = {args.gamma:g}, SIM_WDOG_MS = {WDOG_MS:g}")
    print(f"{'setting':<34}" + "".join(f"{'RMS ' + n:>11}{'ratio':>7}" for n in names) + f"{'max|y|':>9}")
    for setting, row in rows.items():
        rms = row["rms_error"]
        cells = "".join(f"{rms[n]:>11.5f}{rms[n] / base[n]:>7.2f}" for n in names)  # type: ignore[index]
        print(f"{setting:<34}{cells}{row['max_abs_y']:>9.3f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "gamma": args.gamma,
                                         "wdog_ms": WDOG_MS, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
