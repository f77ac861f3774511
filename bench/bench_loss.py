"""The paper scenario live, in real time, under packet loss, delay and reordering.

    python bench/bench_loss.py [--gamma 10] [--json PATH] [--compare-predictor]
        [--settings "loss=0.1,delay=20ms,jitter=10ms" ...] [--config config/vtol_50hz.toml
        --gains config/gains/discrete_50hz.toml]

Each setting runs the whole paper scenario (60 s) through real ``sim-vehicle`` and
``gcs-service run`` processes in REAL-TIME mode, with the seeded netem shim (``--netem``) on
both send paths (vehicle seed 1, service seed 2). The vehicle's correction watchdog
SIM_WDOG_MS is raised to 1000 ms in every run, the lossless one included, so that the
watchdog does not decide. Gamma is the service's certified schedule from ``--gamma`` down
(``--fixed-gamma``: that Gamma whatever the delay).

``--lockstep`` runs the same processes in LOCKSTEP instead, with no netem and the vehicle's
SIM_CORR_DELAY_N = ceil(round trip / T) (round trip = twice the one-way delay): the correction
delay of the setting in simulated time, deterministic and independent of the host's load,
without its jitter; settings with loss are skipped (in lockstep a lost sample would be waited
for).

The table gives, per fault window, the RMS tracking error (e = r - y over the three outputs,
from the vehicle's tlog), its ratio to the lossless run measured in the same invocation, the
causal floor of the setting and the ratio's ratio to it, and the target cap where the
setting is one of the targets (MET / NOT MET). The causal floor is the lossless run's error
everywhere except over the first round trip (twice the one-way delay) after each onset,
where it is the error of the run without compensation (also measured here): no information
about the fault can have arrived and acted there. It is optimistic (after the blind interval
the state is still displaced).

``--in-memory [--seeds N]`` runs the same vehicle and service code (``sim_vehicle.core.vehicle``
and ``GcsProtocol``) joined by the same seeded netem model on a simulated clock
(``tests/link_sim.py``) instead of processes: deterministic and independent of the host, with
the jitter and the loss that lockstep leaves out. Each setting runs with N seed pairs
(vehicle 1 + 2i, service 2 + 2i; i = 0 is the real-time run's pair) and the table gives, per
window, the median ratio over the seeds, its range, and how many seeds keep every window
within the cap: one real-time run is one draw of the link's jitter, and this shows how wide
the draws spread. The last column is the delay the service measured at the end of each run
(its status document's ``delay_ms``, the median age of the applied corrections), median over
the draws.

In real time the table also gives, per run, the longest wall-clock gap between two samples the
vehicle sent (``stall ms``: the vehicle sends every interval whatever the link does, so a gap
well beyond it is the host holding the vehicle process), the longest gap within it of a canary
process pinned to each CPU (``canary ms``: as long as the stall, the host held that CPU) and the simulated seconds the service
held monitor-only for a delay beyond the certified margin (``held s``, from its alarm log): a
run the host disturbed says so in its own row.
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
sys.path.insert(0, str(ROOT / "tests"))

from _machine import print_machine
from support import HostCanary

from ftc_common.config import load_vehicle_config
from ftc_common.io.netem import NetemSpec
from ftc_common.model.discrete import reference
from gcs_service.core.predictor import LAWS
from gcs_service.paper import figures as report
from gcs_service.runs.live import LiveSpec, run_live_async
from gcs_service.sim.delayed import causal_floor

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
DEFAULT_SETTINGS = ("loss=0,delay=50ms,jitter=5ms", "loss=0,delay=100ms,jitter=5ms",
                    "loss=0.1,delay=20ms,jitter=10ms")
WDOG_MS = 1000.0
#: The issue's target caps on the ratio, every window, by (telemetry rate, setting).
CAPS = {(250.0, "loss=0,delay=50ms,jitter=5ms"): 1.5,
        (250.0, "loss=0,delay=100ms,jitter=5ms"): 3.0,
        (250.0, "loss=0.1,delay=20ms,jitter=10ms"): 1.3,
        (50.0, "loss=0,delay=100ms,jitter=5ms"): 3.0}


def _rms(t: np.ndarray, e: np.ndarray, windows: list[tuple[str, float, float]]
         ) -> dict[str, float]:
    out = {}
    for name, t0, t1 in windows:
        sel = (t >= t0) & (t <= t1)
        out[name] = float(np.sqrt(np.mean(e[sel] ** 2)))
    return out


STALL_KEYS = ("vehicle_stall_ms", "canary_ms", "canary_in_stall_ms")


def stalls(out_dir: Path, canary: Any, sysid: int = 1) -> dict[str, float | None]:
    """What held the run, from the vehicle's tlog (stamped with the wall clock in real time)
    and the canaries (a process pinned to each CPU noting the clock every 4 ms,
    ``tests/support.py``), in ms; None where there is nothing to measure:

    ``vehicle_stall_ms``: the longest gap between two samples the vehicle sent. It sends one
    every interval whatever the link does, so a gap well beyond the interval is the host
    holding the vehicle process, not the link.
    ``canary_ms``: the canaries' longest gap from the vehicle's first sample to its last.
    ``canary_in_stall_ms``: their longest gap within the vehicle's longest one; as long as it,
    the host held a CPU then."""
    from pymavlink.dialects.v20 import common as mavlink2

    from ftc_common.mavlink.tlog import stamps_us

    out: dict[str, float | None] = dict.fromkeys(STALL_KEYS)
    t = np.asarray(stamps_us(out_dir / "vehicle.tlog", sysid, mavlink2.MAVLINK_MSG_ID_ATTITUDE),
                   dtype=float) * 1e-6
    if len(t) < 2:
        return out
    i = int(np.diff(t).argmax())
    ticks = canary.ticks()
    out["vehicle_stall_ms"] = float((t[i + 1] - t[i]) * 1e3)
    for key, (t0, t1) in (("canary_ms", (t[0], t[-1])), ("canary_in_stall_ms", (t[i], t[i + 1]))):
        gap = canary.longest_gap_s(float(t0), float(t1), ticks)
        out[key] = float(gap * 1e3) if np.isfinite(gap) else None
    return out


def monitor_only_s(out_dir: Path) -> float:
    """Simulated seconds the service held the vehicle in monitor-only for a delay beyond the
    certified margin (its alarm log: delay_beyond_margin raise to clear; to the last alarm's
    time if never cleared)."""
    from gcs_service.bus.alarm_log import alarms_only, replay_file

    held, since, last = 0.0, None, 0.0
    for a in alarms_only(replay_file(out_dir / "alarms_service.jsonl")):
        last = float(a.get("t_s", last))
        if a.get("kind") != "link" or a.get("reason") != "delay_beyond_margin":
            continue
        if a.get("event") == "raise" and since is None:
            since = last
        elif a.get("event") == "clear" and since is not None:
            held, since = held + last - since, None
    return held + (last - since if since is not None else 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gamma", type=float, default=10.0)
    ap.add_argument("--fixed-gamma", action="store_true",
                    help="pass --gamma to the service (no schedule)")
    ap.add_argument("--config", default=CONFIG)
    ap.add_argument("--gains", default=SYNTH)
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    ap.add_argument("--compare-predictor", action="store_true",
                    help="run every setting also with --no-predictor")
    ap.add_argument("--wdog-ms", type=float, default=WDOG_MS)
    ap.add_argument("--reorder-hold-ms", type=float, default=None, metavar="MS",
                    help="the service's --reorder-hold-ms (default: its own; 0: samples "
                         "step as they come)")
    ap.add_argument("--predictor-law", choices=LAWS, default=None,
                    help="the service's --predictor-law (default: its own, slope)")
    ap.add_argument("--lockstep", action="store_true",
                    help="lockstep with SIM_CORR_DELAY_N for the round trip, no netem")
    ap.add_argument("--in-memory", action="store_true",
                    help="the vehicle and service code on a simulated clock and link, no processes")
    ap.add_argument("--seeds", type=int, default=10, help="seed pairs per setting (--in-memory)")
    ap.add_argument("--workers", type=int, default=2, help="processes (--in-memory)")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.in_memory and args.lockstep:
        ap.error("--in-memory and --lockstep: choose one")
    if args.seeds < 1:
        ap.error(f"--seeds: expected >= 1, got {args.seeds}")
    machine = print_machine("pymavlink")
    if args.in_memory:
        return _in_memory(args, machine)
    cfg = load_vehicle_config(args.config)
    rate = cfg.rates.telemetry_rate_hz
    r = reference(cfg.plant, cfg.scenario.u_ref)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_loss_"))
    windows = report.fault_windows(cfg.scenario)
    onsets = [t0 for _, t0, _ in windows]
    runs: list[tuple[str, str | None, bool, float | None]] = [
        ("lossless", None, True, args.gamma), ("no FTC", None, True, None)]
    for setting in args.settings:
        if args.lockstep and NetemSpec.parse(setting).loss > 0:
            print(f"{setting}: skipped in lockstep (loss)", file=sys.stderr)
            continue
        runs.append((setting, setting, True, args.gamma))
        if args.compare_predictor:
            runs.append((setting + " (no predictor)", setting, False, args.gamma))
    traces: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rows: dict[str, dict[str, object]] = {}
    for label, netem, predictor, gamma in runs:
        params: tuple[tuple[str, float], ...] = (("SIM_WDOG_MS", args.wdog_ms),)
        if args.lockstep and netem is not None:
            d = int(np.ceil(2 * NetemSpec.parse(netem).delay_s * rate - 1e-9))
            params += (("SIM_CORR_DELAY_N", float(d)),)
        spec = LiveSpec(config=args.config, gains=args.gains, scenario=cfg.scenario,
                        out_dir=str(out / label.replace("=", "").replace(",", "_")
                                    .replace(" ", "_").replace("(", "").replace(")", "")),
                        gamma=gamma, realtime=not args.lockstep,
                        netem=None if args.lockstep else netem,
                        scheduled=not args.fixed_gamma, predictor=predictor, params=params,
                        reorder_hold_ms=args.reorder_hold_ms, predictor_law=args.predictor_law,
                        timeout_s=cfg.scenario.duration_s + 120)
        run_dir = Path(spec.out_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        with HostCanary(run_dir / "canary.txt") as canary:
            res = asyncio.run(run_live_async(spec))
        e = r[None] - res.y
        traces[label] = (res.t_s, e)
        rows[label] = {"setting": netem, "predictor": predictor, "rms_error": _rms(res.t_s, e, windows),
                       "max_abs_y": float(np.abs(res.y).max()), "samples": res.samples,
                       "wall_s": res.wall_s, "finite": bool(np.isfinite(res.y).all()),
                       **(stalls(run_dir, canary) if not args.lockstep else
                          dict.fromkeys(STALL_KEYS)),
                       "monitor_only_s": monitor_only_s(run_dir)}
        print(f"{label}: done ({res.samples} samples, {res.wall_s:.0f} s)", file=sys.stderr)
    t_b, e_b = traces["lossless"]
    t_o, e_o = traces["no FTC"]
    n = min(len(t_b), len(t_o))
    base = rows["lossless"]["rms_error"]
    names = [w[0] for w in windows]
    for label, netem, _, _ in runs[2:]:
        assert netem is not None
        rtt_s = 2 * NetemSpec.parse(netem).delay_s
        floor_e = causal_floor(t_b[:n], e_b[:n], e_o[:n], onsets, rtt_s)
        floor = _rms(t_b[:n], floor_e, windows)
        rows[label]["floor_ratio"] = {k: floor[k] / base[k] for k in names}  # type: ignore[index]
    mode = "fixed" if args.fixed_gamma else "as scheduled from"
    how = "lockstep, SIM_CORR_DELAY_N = round trip" if args.lockstep else "real time"
    print(f"\npaper scenario, {how}, {rate:g} Hz, {Path(args.gains).name}, Gamma {mode} "
          f"{args.gamma:g}, SIM_WDOG_MS = {args.wdog_ms:g}{_hold_text(args)}")
    head = "".join(f"{'RMS ' + k:>11}{'ratio':>7}{'floor':>7}{'/floor':>7}" for k in names)
    print(f"{'setting':<44}{head}{'cap':>6}{'target':>9}{'max|y|':>9}{'stall ms':>10}"
          f"{'canary ms':>11}{'held s':>8}")
    for label, row in rows.items():
        rms = row["rms_error"]
        fr = row.get("floor_ratio") or {}
        cells = ""
        ratios = []
        for k in names:
            ratio = rms[k] / base[k]  # type: ignore[index]
            ratios.append(ratio)
            f = fr.get(k)  # type: ignore[union-attr]
            cells += (f"{rms[k]:>11.5f}{ratio:>7.2f}"  # type: ignore[index]
                      + (f"{f:>7.2f}{ratio / f:>7.2f}" if f else f"{'':>7}{'':>7}"))
        cap = CAPS.get((rate, str(row["setting"]))) if row["predictor"] else None
        verdict = "" if cap is None else ("MET" if max(ratios) <= cap else "NOT MET")
        row["cap"], row["target"] = cap, verdict or None
        stall, c_in = row["vehicle_stall_ms"], row["canary_in_stall_ms"]
        print(f"{label:<44}{cells}{'' if cap is None else f'{cap:g}':>6}{verdict:>9}"
              f"{row['max_abs_y']:>9.3f}{'-' if stall is None else f'{stall:.0f}':>10}"
              f"{'-' if c_in is None else f'{c_in:.0f}':>11}"
              f"{row['monitor_only_s']:>8.2f}")
    if not args.lockstep:
        print(f"stall ms: the longest wall-clock gap between two samples the vehicle sent "
              f"({1e3 / rate:g} ms apart on an undisturbed host; a gap far beyond it is the host "
              f"holding the vehicle, whatever the link); canary ms: the longest gap of a "
              f"canary process pinned to a CPU within that gap (as long as it: the host held "
              f"that CPU); held s: simulated seconds in monitor-only for a delay beyond the "
              f"certified margin")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "gamma": args.gamma,
                                         "scheduled": not args.fixed_gamma,
                                         "lockstep": args.lockstep,
                                         "config": args.config, "gains": args.gains,
                                         "wdog_ms": args.wdog_ms,
                                         "reorder_hold_ms": args.reorder_hold_ms,
                                         "rows": rows}, indent=2))
    return 0


def _hold_text(args: argparse.Namespace) -> str:
    """The heading's note of a reorder hold or a predictor law other than the service's
    default."""
    h, law = args.reorder_hold_ms, args.predictor_law
    return (("" if h is None else f", reorder hold {h:g} ms") +
            ("" if law is None else f", predictor law {law}"))


def _memory_run(job: tuple[str, str, str | None, int, bool, bool, float,
                           tuple[float, ...] | None, float | None, str | None]
                ) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(t, e, the delay the service last measured in ms) of the paper scenario on the
    simulated link (``tests/link_sim.py``); the last three items of ``job`` are the service's
    Gamma (None for the configuration's and its certified schedule), its reorder hold in
    ms and its predictor law (None: its defaults)."""
    config, gains_path, setting, i, predictor, enabled, wdog_ms, gamma, hold_ms, law = job
    if str(ROOT / "tests") not in sys.path:
        sys.path.insert(0, str(ROOT / "tests"))
    from link_sim import run_link

    from ftc_common.model.gains import load_gains

    cfg = load_vehicle_config(config)
    gains = load_gains(gains_path, cfg.plant)
    specs = (None, None) if setting is None else (
        NetemSpec.parse(f"{setting},seed={1 + 2 * i}"),
        NetemSpec.parse(f"{setting},seed={2 + 2 * i}"))
    run = run_link(cfg, gains, *specs, fault=None, duration_s=cfg.scenario.duration_s,
                   wdog=(0.0, wdog_ms), gamma=gamma, predictor=predictor, enabled=enabled,
                   reorder_hold_s=None if hold_ms is None else hold_ms / 1000.0,
                   **({} if law is None else {"predictor_law": law}))
    return (run.t, reference(cfg.plant, cfg.scenario.u_ref)[None] - run.y,
            run.status.get("delay_ms"))


def _in_memory(args: argparse.Namespace, machine: dict[str, object]) -> int:
    from concurrent.futures import ProcessPoolExecutor

    cfg = load_vehicle_config(args.config)
    if not args.fixed_gamma and not np.allclose(cfg.ftc.gamma, args.gamma):
        # As with the processes, the schedule starts from the configuration's Gamma.
        raise SystemExit(f"bench_loss: --gamma {args.gamma:g} without --fixed-gamma: the "
                         f"schedule starts from the configuration's Gamma "
                         f"{np.asarray(cfg.ftc.gamma).tolist()}")
    gamma = (float(args.gamma),) * cfg.plant.m if args.fixed_gamma else None
    rate = cfg.rates.telemetry_rate_hz
    windows = report.fault_windows(cfg.scenario)
    names = [w[0] for w in windows]
    onsets = [t0 for _, t0, _ in windows]
    hold = args.reorder_hold_ms
    law = args.predictor_law
    base_jobs = [(args.config, args.gains, None, 0, True, True, args.wdog_ms, gamma, hold, law),
                 (args.config, args.gains, None, 0, True, False, args.wdog_ms, gamma, hold, law)]
    rows: list[tuple[str, str, bool]] = []
    for setting in args.settings:
        rows.append((setting, setting, True))
        if args.compare_predictor:
            rows.append((setting + " (no predictor)", setting, False))
    jobs = base_jobs + [(args.config, args.gains, setting, i, pred, True, args.wdog_ms, gamma,
                         hold, law) for _, setting, pred in rows for i in range(args.seeds)]
    sys.stdout.flush()
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = []
        for n, res in enumerate(pool.map(_memory_run, jobs), 1):
            results.append(res)
            print(f"\r{n}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    (t_b, e_b, _), (t_o, e_o, _) = results[0], results[1]
    base = _rms(t_b, e_b, windows)
    print(f"\npaper scenario, in memory (simulated clock and link), {rate:g} Hz, "
          f"{Path(args.gains).name}, Gamma {'fixed' if args.fixed_gamma else 'as scheduled from'} "
          f"{args.gamma:g}, SIM_WDOG_MS = {args.wdog_ms:g}, {args.seeds} seed pairs per setting"
          f"{_hold_text(args)}")
    print("lossless RMS " + " / ".join(f"{base[k]:.5f}" for k in names) + " (" +
          " / ".join(names) + ")")
    head = "".join(f"{k + ' ratio (range)':>22}{'floor':>7}" for k in names)
    print(f"{'setting':<48}{head}{'cap':>6}{'seeds within':>14}{'delay':>8}")
    out_rows: dict[str, object] = {}
    n = min(len(t_b), len(t_o))
    floors = {setting: _rms(t_b[:n], causal_floor(t_b[:n], e_b[:n], e_o[:n], onsets,
                                                   2 * NetemSpec.parse(setting).delay_s),
                            windows) for setting in args.settings}
    for r_i, (label, setting, pred) in enumerate(rows):
        mine = results[2 + r_i * args.seeds: 2 + (r_i + 1) * args.seeds]
        per_run = [_rms(t, e, windows) for t, e, _ in mine]
        ratios = np.array([[got[k] / base[k] for k in names] for got in per_run])
        delays = [d for _, _, d in mine if d is not None]
        delay = float(np.median(delays)) if delays else None
        floor = floors[setting]
        med = np.median(ratios, axis=0)
        cells = "".join(f"{med[j]:>8.3f} ({ratios[:, j].min():.2f}-{ratios[:, j].max():.2f})"
                        f"{floor[k] / base[k]:>7.2f}" for j, k in enumerate(names))
        cap = CAPS.get((rate, setting)) if pred else None
        within = None if cap is None else int((ratios.max(axis=1) <= cap).sum())
        print(f"{label:<48}{cells}{'' if cap is None else f'{cap:g}':>6}"
              f"{'' if within is None else f'{within} of {args.seeds}':>14}"
              f"{'' if delay is None else f'{delay:.0f} ms':>8}")
        out_rows[label] = {"setting": setting, "predictor": pred, "cap": cap,
                           "ratios_per_seed": ratios.tolist(), "median": med.tolist(),
                           "floor_ratio": {k: floor[k] / base[k] for k in names},
                           "seeds_within_cap": within, "delay_ms_median": delay}
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "in_memory": True,
                                         "seeds": args.seeds, "config": args.config,
                                         "reorder_hold_ms": args.reorder_hold_ms,
                                         "gains": args.gains, "wdog_ms": args.wdog_ms,
                                         "lossless_rms": base, "rows": out_rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
