"""What the link estimate and the predictor cost the service per sample, under cProfile.

    python bench/bench_link_cost.py [--samples 20000]

Feeds one VehicleChannel (synthesized gains, 250 Hz) with samples at rest whose reported
correction age is -1 (none in force), 0 (no delay) and 100 ms (d = 25, the predictor works),
and prints the own time of FtcCore.step, LinkEstimate.on_sample and DelayPredictor.step.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.gains import load_gains  # noqa: E402
from gcs_service.core.channel import TelemetrySample, VehicleChannel  # noqa: E402
from gcs_service.core.detector import detector_for  # noqa: E402

WATCH = {"ftc.py": "FtcCore.step", "link_estimate.py": "LinkEstimate.on_sample",
         "predictor.py": "DelayPredictor.step"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20_000)
    args = ap.parse_args(argv)
    cfg = load_vehicle_config(ROOT / "config" / "vtol.toml")
    gains = load_gains(ROOT / "config" / "gains" / "synth.toml", cfg.plant)
    det = detector_for(cfg, gains)
    print(f"{'age [ms]':>9}" + "".join(f"{v:>26}" for v in WATCH.values()) + f"{'total':>10}")
    for age in (-1.0, 0.0, 100.0):
        ch = VehicleChannel(1, cfg.plant, gains, det, np.array([10.0, 10.0]), cfg.rates.dt_s,
                            cfg.ftc.u_add_limit, rates=cfg.rates, predictor=True,
                            gamma_schedule=True)
        z3, z2 = np.zeros(3), np.zeros(2)
        samples = [TelemetrySample(1, 4000 * k, z3, z2, z2, age, 0, 0)
                   for k in range(1, args.samples + 1)]
        prof = cProfile.Profile()
        prof.enable()
        for s in samples:
            ch.on_sample(s, 0.0)
        prof.disable()
        stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
        own = dict.fromkeys(WATCH, 0.0)
        total = 0.0
        for (fname, _, func), (_, _, tt, _, _) in stats.items():
            total += tt
            for f, label in WATCH.items():
                if fname.endswith(f) and func == label.split(".")[1]:
                    own[f] += tt
        print(f"{age:>9g}" + "".join(f"{own[f]:>24.2f} s" for f in WATCH) + f"{total:>8.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
