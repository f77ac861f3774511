"""Hot standby: kill -9 of the owning service in the middle of a fault window, in real time.

    python bench/bench_standby.py [--kill-at 7] [--repeat 1] [--json PATH]

Real ``sim-vehicle`` (250 Hz, real time) and two ``gcs-service run --hot-standby`` processes
(``gcs-a`` owns, ``gcs-b`` stands by, Zenoh on loopback) run the same 12 s scenario twice: a
bias of 0.5 on delta_l from 4 s to 10 s (simulated time), Gamma = 10, synthesized gains; once
with the owner killed with SIGKILL ``--kill-at`` seconds after SIM_RUN, once without a kill.
From the vehicle's tlog (wall-clock stamps) and the documents seen on Zenoh it reports:

* resume latency: from the kill to the first correction of the standby the vehicle received,
  and to the one it accepted (its "control: GCS" notice; the vehicle switches once the dead
  owner's last correction is older than SIM_WDOG_MS);
* the fault window's RMS of e = r - y without [kill, kill + 2 s], against the run without a
  kill (same window, same samples excluded), and the RMS over [kill, kill + 2 s] in both;
* the alarm seq seen on Zenoh and logged by the standby: gaps and duplicates.

Targets (docs/performance.md): resume within 100 ms; RMS ratio <= 1.2; no gap, no duplicate.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.discrete import reference  # noqa: E402
from gcs_service.runs.standby import STANDBY, StandbyResult, StandbySpec, run_standby  # noqa: E402

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
FAULT = (2, 0.5, 4.0, 10.0)
DURATION_S = 12.0
GAP_S = 2.0


def _rms(r: np.ndarray, res: StandbyResult, sel: np.ndarray) -> float:
    return float(np.sqrt(np.mean((r[None] - res.y[sel]) ** 2)))


def seq_check(docs: list[dict[str, Any]]) -> dict[str, int]:
    seqs = [int(d["seq"]) for d in docs]
    dup = len(seqs) - len(set(seqs))
    gaps = sum(b - a - 1 for a, b in zip(sorted(set(seqs)), sorted(set(seqs))[1:]) if b > a + 1)
    return {"alarms": len(seqs), "duplicates": dup, "gaps": gaps,
            "first": min(seqs, default=0), "last": max(seqs, default=0)}


def measure(kill: StandbyResult, ref: StandbyResult, r: np.ndarray) -> dict[str, Any]:
    k_s = kill.kill_t_s()
    assert k_s is not None and kill.kill_wall_us is not None
    _, _, t0, t1 = FAULT
    out: dict[str, Any] = {"kill_t_s": k_s}
    after = [(t, s) for t, s, _ in kill.corrections if t > kill.kill_wall_us and s == STANDBY[1]]
    out["resume_received_ms"] = (after[0][0] - kill.kill_wall_us) / 1e3 if after else None
    out["resume_accepted_ms"] = ((kill.switches[0][0] - kill.kill_wall_us) / 1e3
                                 if kill.switches else None)
    for name, res in (("kill", kill), ("ref", ref)):
        window = (res.t >= t0) & (res.t <= t1)
        gap = (res.t >= k_s) & (res.t <= k_s + GAP_S)
        out[f"rms_window_wo_gap_{name}"] = _rms(r, res, window & ~gap)
        out[f"rms_gap_{name}"] = _rms(r, res, gap)
        out[f"samples_{name}"] = int(res.t.size)
    out["rms_ratio_wo_gap"] = out["rms_window_wo_gap_kill"] / out["rms_window_wo_gap_ref"]
    out["rms_ratio_gap"] = out["rms_gap_kill"] / out["rms_gap_ref"]
    out["seq_zenoh"] = seq_check(kill.alarms())
    out["seq_standby_log"] = seq_check([d for d in kill.logs[STANDBY[0]]
                                        if d.get("schema") == "ftc.alarm/1"])
    # Samples the vehicle sent with no correction from anyone, around the kill.
    answered = {t for _, _, t in kill.corrections}
    near = (kill.t >= k_s) & (kill.t <= k_s + GAP_S)
    out["unanswered_after_kill"] = int(sum(round(t * 1e6) not in answered for t in kill.t[near]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kill-at", type=float, default=7.0, metavar="S",
                    help="SIGKILL the owner this long after SIM_RUN (default: 7)")
    ap.add_argument("--repeat", type=int, default=1, help="runs with a kill (default: 1)")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: temp)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    machine = print_machine("eclipse-zenoh", "pymavlink")
    cfg = load_vehicle_config(CONFIG)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_standby_"))

    def spec(name: str, kill_at: float | None) -> StandbySpec:
        return StandbySpec(config=CONFIG, gains=SYNTH, out_dir=out / name, realtime=True,
                           duration_s=DURATION_S, fault=FAULT, kill_at_s=kill_at)

    ref = asyncio.run(run_standby(spec("no_kill", None)))
    print(f"run without kill: {ref.t.size} samples", file=sys.stderr)
    rows = []
    for i in range(args.repeat):
        kill = asyncio.run(run_standby(spec(f"kill_{i}", args.kill_at)))
        rows.append(measure(kill, ref, r))
        print(f"run with kill {i}: {kill.t.size} samples", file=sys.stderr)
    print(f"\nhot standby, real time 250 Hz, Gamma = 10, fault delta_l +0.5 on "
          f"[{FAULT[2]:g}, {FAULT[3]:g}] s, kill -9 of the owner at ~{args.kill_at:g} s")
    for row in rows:
        print(f"  resume (first standby correction received): {row['resume_received_ms']} ms")
        print(f"  resume (accepted by the vehicle):           {row['resume_accepted_ms']} ms")
        print(f"  window RMS w/o [kill, kill+2s]: {row['rms_window_wo_gap_kill']:.5f} vs "
              f"{row['rms_window_wo_gap_ref']:.5f} without kill: ratio "
              f"{row['rms_ratio_wo_gap']:.3f}")
        print(f"  RMS over [kill, kill+2s]:       {row['rms_gap_kill']:.5f} vs "
              f"{row['rms_gap_ref']:.5f} without kill: ratio {row['rms_ratio_gap']:.3f}")
        print(f"  unanswered samples in [kill, kill+2s]: {row['unanswered_after_kill']}")
        print(f"  alarm seq on Zenoh: {row['seq_zenoh']}; in the standby's log: "
              f"{row['seq_standby_log']}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "runs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
