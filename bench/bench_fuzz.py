"""Fuzz both processes' UDP ports at a large count: requirement 4 of RELIABILITY.md.

    python bench/bench_fuzz.py [--count 20000] [--seed 1] [--json PATH] [--keep DIR]

The harness of ``tests/integration/test_fuzz_processes.py`` (read its docstring for the phases and the
datagram mix), at ``--count`` datagrams per process instead of a few hundred:

* a signed ``sim-vehicle`` (about --count datagrams: half while it holds, the rest during two
  lockstep runs, one answered by a signed client and one by the service);
* a signed ``gcs-service run`` (--count datagrams during the service's lockstep run);
* an unsigned ``gcs-service run`` (--count datagrams, a barrier sample every 30).

Reported per process:

datagrams fuzzed      sent to its port by the fuzzer (the stranger's, to the signed service,
                      are counted as "foreign" separately).
accepted from fuzz    frames of the fuzz its codec accepted, from its .tlog (every accepted frame
                      is logged): unsigned HEARTBEAT / RADIO_STATUS are allowed; "forged" counts
                      any other accepted frame that is not signed with the key on a legitimate
                      stream (checked with hashlib, not the codec), "replayed" any authentic
                      frame not newer than the previous accepted one on its stream.
exceptions escaped    "Traceback" in its stderr, plus codec internal_error (pymavlink raised and
                      was caught), plus 1 if it died or did not exit 0 on SIGTERM.
forged acted upon     vehicle: parameters differing from what the signed client set, lockstep
                      samples (run R) whose outputs differ from an untouched vehicle or whose
                      applied u_add is not 0, forged/replayed frames accepted, correction-guard
                      drops (only a correction past the codec can cause one), replies to forged
                      frames and datagrams sent to the fuzzer. Signed service: channels for a
                      forged system id, corrections for anything but the fuzzer's own signed
                      barrier samples, forged/replayed frames accepted, real-vehicle samples
                      rejected, datagrams to the stranger. Unsigned service (the configured
                      address is trusted by design): corrections not finite or beyond the limit,
                      corrections of non-finite samples, barrier samples not corrected, datagrams
                      to the stranger.
drops by reason       final counters, read after a stale-stream sentinel (the vehicle's
                      "drops:" STATUSTEXT; the service's Zenoh status mavlink_drops); for the
                      unsigned service none are published without Zenoh.
datagrams/s           fuzz datagrams / wall time of the phases that fuzzed that port, barriers and
                      lockstep pacing included (phase V alone is also given for the vehicle).

Exit status 1 if anything escaped or was acted upon.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "integration"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from gcs_service.runs.live import read_vehicle_tlog  # noqa: E402
from test_fuzz_processes import (BARRIER_SYSID, CODEC_REASONS, CORRECTION_REASONS,  # noqa: E402
                                 FuzzResult, FuzzSettings, UnsignedResult, reference_outputs,
                                 run_signed_fuzz, run_unsigned_service_fuzz, tracebacks)


def vehicle_row(r: FuzzResult) -> dict[str, Any]:
    audit = r.vehicle_audit
    assert audit is not None
    t, y, _u, applied = read_vehicle_tlog(r.vehicle_tlog)
    n = r.r_samples
    ref = reference_outputs(n)
    y_diff = int(np.sum(np.any(y[:n].astype(np.float32) != ref, axis=1))) + max(0, n - len(t))
    u_diff = int(np.sum(np.any(applied[:n] != 0.0, axis=1)))
    params = sorted(k for k in r.expected_params if r.final_params.get(k) != r.expected_params[k])
    guard = {k: r.vehicle_drops.get(k, 0) for k in CORRECTION_REASONS if r.vehicle_drops.get(k)}
    acted = {"parameters changed": len(params), "run R outputs differ": y_diff,
             "run R u_add applied": u_diff, "forged frames accepted": len(audit.forged),
             "replayed frames accepted": len(audit.replayed),
             "correction-guard drops": sum(guard.values()),
             "replies to forged frames": len(r.unexpected_replies),
             "datagrams to the fuzzer": r.from_vehicle_to_fuzzer}
    walls = r.wall_s
    fuzz_s = walls["V"] + walls["R"] + walls["S"]
    mix = r.vehicle_mix
    return {
        "datagrams": mix.datagrams, "bytes": mix.bytes, "by_category": dict(mix.sent),
        "accepted_from_fuzz": dict(audit.whitelisted_unsigned),
        "escaped": tracebacks(r.vehicle_log) + r.vehicle_drops.get("internal_error", 0)
        + int(not r.alive["vehicle"] or r.returncodes.get("vehicle") != 0),
        "tracebacks": tracebacks(r.vehicle_log),
        "acted_upon": acted, "acted_upon_total": sum(acted.values()),
        "changed_parameters": params, "forged_examples": (audit.forged + audit.replayed)[:5],
        "drops": {k: v for k, v in r.vehicle_drops.items() if v},
        "expected_at_least": dict(mix.expected),
        "datagrams_per_s": mix.datagrams / fuzz_s if fuzz_s > 0 else math.nan,
        "phase_v_datagrams_per_s": None,
        "wall_s": walls, "harness_errors": r.harness_errors,
    }


def service_row(r: FuzzResult) -> dict[str, Any]:
    audit = r.service_audit
    assert audit is not None
    st = r.service_status
    extra = sorted(r.zenoh_vehicles - {"vehicle1", f"vehicle{BARRIER_SYSID}"})
    wrong_corr = sum(n for s, n in r.corrections_to_fuzzer.items() if s != BARRIER_SYSID) \
        + max(0, r.corrections_to_fuzzer.get(BARRIER_SYSID, 0) - r.barrier_sent)
    rejected = sum(r.vehicle1_status.get("rejected", {}).values())
    acted = {"forged channels": len(extra), "corrections for forged samples": wrong_corr,
             "forged frames accepted": len(audit.forged),
             "replayed frames accepted": len(audit.replayed),
             "real-vehicle samples rejected": rejected,
             "datagrams to the stranger": r.stranger_received}
    drops = st.get("mavlink_drops", {})
    mix = r.service_mix
    return {
        "datagrams": mix.datagrams, "bytes": mix.bytes, "by_category": dict(mix.sent),
        "foreign": r.foreign_sent, "foreign_counted": st.get("foreign_datagrams"),
        "accepted_from_fuzz": dict(audit.whitelisted_unsigned),
        "escaped": tracebacks(r.service_log) + drops.get("internal_error", 0)
        + int(not r.alive["service"] or r.returncodes.get("service") != 0),
        "tracebacks": tracebacks(r.service_log),
        "acted_upon": acted, "acted_upon_total": sum(acted.values()), "forged_channels": extra,
        "forged_examples": (audit.forged + audit.replayed)[:5],
        "drops": {k: v for k, v in drops.items() if v and k != "accepted"},
        "codec_accepted_total": drops.get("accepted"),
        "expected_at_least": dict(mix.expected),
        "datagrams_per_s": mix.datagrams / r.wall_s["S"] if r.wall_s["S"] > 0 else math.nan,
        "corrections_served": r.vehicle1_status.get("corrections"),
        "barriers": [r.barrier_sent, r.barrier_answered],
    }


def unsigned_row(u: UnsignedResult) -> dict[str, Any]:
    bad = sum(1 for _, _, c in u.corrections
              if not all(math.isfinite(x) for x in c)
              or any(abs(x) > lim for x, lim in zip(c, u.u_add_limit)))
    nonfinite = sum(1 for _, t, _ in u.corrections if t in u.non_finite_times)
    acted = {"corrections not finite / beyond limit": bad,
             "corrections of non-finite samples": nonfinite,
             "barrier samples not corrected": u.barriers - u.answered,
             "datagrams to the stranger": u.stranger_received}
    return {
        "datagrams": u.mix.datagrams, "bytes": u.mix.bytes, "by_category": dict(u.mix.sent),
        "accepted_from_fuzz": "all well-formed (no signing)",
        "escaped": tracebacks(u.log) + int(not u.alive or u.returncode != 0),
        "tracebacks": tracebacks(u.log),
        "acted_upon": acted, "acted_upon_total": sum(acted.values()),
        "drops": None, "datagrams_per_s": u.mix.datagrams / u.wall_s,
        "corrections": len(u.corrections), "barriers": [u.barriers, u.answered],
    }


def fmt_drops(d: dict[str, int] | None) -> list[str]:
    if d is None:
        return ["n/a (no Zenoh)"]
    order = [k for k in CODEC_REASONS + CORRECTION_REASONS if k in d] + \
        [k for k in d if k not in CODEC_REASONS + CORRECTION_REASONS]
    return [f"{k}={d[k]}" for k in order] or ["none"]


def print_table(rows: dict[str, dict[str, Any]]) -> None:
    cols = list(rows)
    width = 40

    def line(label: str, cells: list[str]) -> None:
        print(f"{label:<24}" + "".join(f"{c:<{width}}" for c in cells))

    line("", cols)
    line("", ["-" * (width - 2)] * len(cols))
    line("datagrams fuzzed", [f"{r['datagrams']} ({r['bytes'] / 1e6:.2f} MB)"
                              for r in rows.values()])
    line("  foreign (stranger)", [str(r.get("foreign", "-")) + (
        f" counted {r['foreign_counted']}" if r.get("foreign_counted") is not None else "")
        for r in rows.values()])
    acc = []
    for r in rows.values():
        a = r["accepted_from_fuzz"]
        acc.append(a if isinstance(a, str) else
                   (", ".join(f"{k}={v}" for k, v in sorted(a.items())) or "0"))
    line("accepted from fuzz", acc)
    line("exceptions escaped", [f"{r['escaped']} (Tracebacks {r['tracebacks']})"
                                for r in rows.values()])
    line("forged acted upon", [str(r["acted_upon_total"]) for r in rows.values()])
    keys = []
    for r in rows.values():
        keys += [k for k in r["acted_upon"] if k not in keys]
    cells_by_col = [[f"  {k}={v}" for k, v in r["acted_upon"].items()] for r in rows.values()]
    for i in range(max(len(c) for c in cells_by_col)):
        line("", [c[i] if i < len(c) else "" for c in cells_by_col])
    drops = [fmt_drops(r["drops"]) for r in rows.values()]
    for i in range(max(len(d) for d in drops)):
        line("drops by reason" if i == 0 else "", [d[i] if i < len(d) else "" for d in drops])
    line("datagrams/s", [f"{r['datagrams_per_s']:.0f}" for r in rows.values()])
    extra = []
    for r in rows.values():
        if "phase_v_datagrams_per_s" in r and r["phase_v_datagrams_per_s"]:
            extra.append(f"{r['phase_v_datagrams_per_s']:.0f} (phase V, holding)")
        elif "corrections_served" in r:
            extra.append(f"{r['corrections_served']} samples corrected")
        else:
            extra.append(f"{r['barriers'][1]}/{r['barriers'][0]} barriers corrected")
    line("", extra)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=20000, help="datagrams per process")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="keep logs and tlogs in this dir")
    args = ap.parse_args(argv)
    print_machine("pymavlink")
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuzz_")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        settings = FuzzSettings(vehicle_count=args.count, service_count=args.count, seed=args.seed)
        for sub in ("signed", "unsigned"):
            (tmp / sub).mkdir(exist_ok=True)
        t0 = time.perf_counter()
        signed = asyncio.run(run_signed_fuzz(tmp / "signed", settings))
        t1 = time.perf_counter()
        unsigned = asyncio.run(run_unsigned_service_fuzz(tmp / "unsigned", args.count,
                                                         seed=args.seed))
        t2 = time.perf_counter()
        v = vehicle_row(signed)
        if signed.wall_s["V"] > 0:
            v["phase_v_datagrams_per_s"] = signed.phase_v_datagrams / signed.wall_s["V"]
        rows = {"sim-vehicle (signed)": v, "gcs-service (signed)": service_row(signed),
                "gcs-service (unsigned)": unsigned_row(unsigned)}
        print(f"\nseed {args.seed}, --count {args.count}; signed deployment {t1 - t0:.1f} s "
              f"(phases V/R/S {signed.wall_s['V']:.1f}/{signed.wall_s['R']:.1f}/"
              f"{signed.wall_s['S']:.1f} s, {signed.r_samples} + {signed.s_samples} lockstep "
              f"samples), unsigned service {t2 - t1:.1f} s\n")
        print_table(rows)
        problems = signed.harness_errors + [
            f"{name}: {what}" for name, r in rows.items()
            for what, n in [("escaped", r["escaped"]), ("acted upon", r["acted_upon_total"])] if n]
        for name, r in list(rows.items())[:2]:        # the signed ones: fates known in advance
            exp, got = r["expected_at_least"], r["drops"]
            short = [f"{k} {got.get(k, 0)} < {n}" for k, n in exp.items()
                     if k != "accepted" and got.get(k, 0) < n]
            if got.get("replay", 0) != exp.get("replay", 0):
                short.append(f"replay {got.get('replay', 0)} != {exp.get('replay', 0)}")
            print(f"{name}: drops of certain fate " + (
                "all counted (replay exactly, the rest at least: "
                + ", ".join(f"{k}>={n}" for k, n in sorted(exp.items()) if k != "accepted") + ")"
                if not short else "MISSING " + "; ".join(short)))
            problems += [f"{name}: {x}" for x in short]
        if problems:
            print("\nPROBLEMS: " + "; ".join(problems))
        if args.json is not None:
            args.json.write_text(json.dumps({"seed": args.seed, "count": args.count,
                                             "rows": rows, "problems": problems},
                                            indent=2, default=str))
        return 1 if problems else 0
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
