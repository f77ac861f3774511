"""The paper scenario live: vehicle and service processes in lockstep, faults over MAVLink, alarms on Zenoh.

For each gain set and each variant (no FTC, each configured Gamma) a vehicle process and a
service process are started, the faults (41)-(43) are written and armed over MAVLink, and the
run is measured from the vehicle's own .tlog. ``DIR/metrics.json`` has the schema of
``reproduce`` (``"source": "live"``), plus the offline figures of the same runs and their
relative difference.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.model.faults import disturbance
from ftc_common.model.gains import load_gains
from ftc_common.model.discrete import reference
from ftc_common.paths import CONFIG_DIR_ENV, check_output_dir, default_config, default_gains

from gcs_service.paper import figures as report
from gcs_service.runs.live import LiveSpec, lockstep_cpus, run_live_async
from gcs_service.paper.reproduce import run_variants

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=default_config(),
                   help=f"vehicle configuration (TOML); ${CONFIG_DIR_ENV} changes the "
                        "default's directory")
    p.add_argument("--gains", nargs="+", default=default_gains(), help="gain files")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulate only the first S seconds of the scenario, with the faults "
                        "that start before S (default: the scenario's duration_s)")
    p.add_argument("--no-figures", action="store_true", help="metrics and table only")
    p.add_argument("--cpus", default="auto", metavar="auto|none|N|V,S",
                   help="where each run's vehicle and service run: on two CPUs V and S, each "
                        "busy-polling for the other's datagram, or both on CPU N, or none: left "
                        "to the scheduler (default: auto, the two highest-numbered CPUs this "
                        "process may use, or its only one)")


def shortened(cfg: VehicleConfig, duration_s: float | None) -> VehicleConfig:
    """The configuration with its scenario cut to ``duration_s`` (None: as it is): faults
    that start before the end are kept, and end at the end at the latest."""
    if duration_s is None:
        return cfg
    if not 0.0 < duration_s <= cfg.scenario.duration_s:
        raise ConfigError(f"--duration {duration_s:g}: expected a time in (0, "
                          f"{cfg.scenario.duration_s:g}] s, the scenario's duration_s")
    faults = tuple(dataclasses.replace(f, t1_s=min(f.t1_s, duration_s))
                   for f in cfg.scenario.faults if f.t0_s < duration_s)
    scenario = dataclasses.replace(cfg.scenario, duration_s=duration_s, faults=faults)
    return dataclasses.replace(cfg, scenario=scenario)


async def _run_all(args: argparse.Namespace, console: Console) -> dict[str, Any]:
    check_output_dir(args.out, "--out")
    cfg = shortened(load_vehicle_config(args.config), args.duration)
    cpus = lockstep_cpus(args.cpus)          # a bad --cpus is refused before anything starts
    for gains_path in args.gains:            # as are gain files that do not load
        load_gains(gains_path, cfg.plant)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants: list[float | None] = [None, *cfg.ftc.gammas]
    metrics: dict[str, Any] = {"scenario": cfg.scenario.name,
                               "telemetry_rate_hz": int(round(cfg.rates.telemetry_rate_hz)),
                               "source": "live", "gain_sets": {}}
    w_t = np.arange(0.0, cfg.scenario.duration_s, 0.01)
    w = disturbance(cfg.scenario.disturbance, w_t)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    total = len(args.gains) * len(variants) * cfg.scenario.duration_s
    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.completed:.0f}/{task.total:.0f} s simulated"),
                  TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task("live runs", total=total)
        done = 0.0
        for gains_path in args.gains:
            gains = load_gains(gains_path, cfg.plant)
            traces: dict[str, report.Trace] = {}
            runs: dict[str, Any] = {}
            for gamma in variants:
                key = report.variant_key(gamma)
                bar.update(task, description=f"{gains.name} {key}")
                spec = LiveSpec(config=args.config, gains=gains_path, scenario=cfg.scenario,
                                out_dir=str(out / "runs" / f"{gains.name}_{key}"), gamma=gamma,
                                cpus=cpus)
                base = done
                res = await run_live_async(spec, progress=lambda t: bar.update(
                    task, completed=base + t))
                done += cfg.scenario.duration_s
                bar.update(task, completed=done)
                traces[key] = report.Trace(res.t_s, r, res.y, res.u_add)
                raises = [a for a in res.alarms if a.get("event") == "raise"]
                runs[key] = {"samples": res.samples, "wall_s": res.wall_s, "cpus": res.extra["cpus"],
                             "real_time_factor": cfg.scenario.duration_s / res.wall_s,
                             "alarms_received": len(res.alarms),
                             "first_fault_alarm_t_s": min((a["t_s"] for a in raises
                                                           if a.get("kind") == "fault"),
                                                          default=None)}
            entry = report.metrics_for(cfg.scenario, traces)
            entry["runs"] = runs
            offline, _ = run_variants(cfg, gains)
            off = report.metrics_for(cfg.scenario, offline)
            for wl, wo in zip(entry["windows"], off["windows"]):
                wl["rms_error_offline"] = wo["rms_error"]
                wl["relative_difference"] = {k: abs(wl["rms_error"][k] - v) / v
                                             for k, v in wo["rms_error"].items()}
            metrics["gain_sets"][gains.name] = entry
            if not args.no_figures:
                report.plot_figures(out, gains.name, cfg.scenario, traces, w_t, w)
    return metrics


def command(args: argparse.Namespace) -> int:
    console = Console()
    metrics = asyncio.run(_run_all(args, console))
    out = Path(args.out)
    report.write_json(out / "metrics.json", metrics)
    report.print_table(metrics, "Paper scenario, live loop (vehicle + service processes, "
                                "MAVLink/UDP, Zenoh), RMS of e = r - y", console)
    worst = max((d for gs in metrics["gain_sets"].values() for w in gs["windows"]
                 for d in w["relative_difference"].values()), default=None)
    speed = min(r["real_time_factor"] for gs in metrics["gain_sets"].values()
                for r in gs["runs"].values())
    compared = ("no fault window to compare" if worst is None
                else f"largest relative RMS difference {worst:.2%}")
    console.print(f"live vs offline: {compared}; slowest run {speed:.1f}x real time")
    console.print(f"wrote {out / 'metrics.json'}, figures and per-run logs under {out / 'runs'}")
    return 0
