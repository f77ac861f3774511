"""``gcs-service reproduce``: the paper scenario offline, for each gain set, without FTC and
with each configured Gamma; metrics, figures and a table.

Invariant: the numbers come from :func:`gcs_service.sim.simulate.simulate`, the same step
functions the live processes run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ftc_common.config import VehicleConfig
from ftc_common.model.faults import disturbance
from ftc_common.model.gains import GainSet

from gcs_service.paper import figures as report
from gcs_service.core.detector import detector_for
from gcs_service.sim.simulate import SimResult, simulate


def detection_summary(cfg: VehicleConfig, res: SimResult) -> dict[str, Any]:
    """Detection delay of each fault window from the detector trace of one run (index 0)."""
    out: dict[str, Any] = {}
    alarm = res.alarm[:, 0]
    for name, t0, t1 in report.fault_windows(cfg.scenario):
        sel = (res.t_s >= t0) & (res.t_s <= t1)
        hit = np.flatnonzero(alarm[sel])
        out[name] = {"detected": bool(hit.size),
                     "delay_s": float(res.t_s[sel][hit[0]] - t0) if hit.size else None}
    free = np.ones_like(alarm)
    for _, t0, t1 in report.fault_windows(cfg.scenario):
        free &= ~((res.t_s >= t0) & (res.t_s <= t1 + 2.0))
    rises = np.flatnonzero(np.diff(alarm.astype(int)) == 1) + 1
    out["false_alarms"] = int(np.sum(free[rises]))
    return out


def run_variants(cfg: VehicleConfig, gains: GainSet) -> tuple[dict[str, report.Trace], SimResult]:
    """No FTC and each configured scalar Gamma; returns traces and the last run's result."""
    traces: dict[str, report.Trace] = {}
    det = detector_for(cfg, gains)
    last = None
    for gamma in (None, *cfg.ftc.gammas):
        res = simulate(cfg.plant, gains, cfg.rates, [cfg.scenario], cfg.ftc,
                       gamma=1.0 if gamma is None else gamma, enabled=gamma is not None,
                       detector=det)
        traces[report.variant_key(gamma)] = report.Trace(res.t_s, res.r[0], res.y[:, 0],
                                                         res.u_add[:, 0], res.alarm[:, 0])
        last = res
    assert last is not None
    return traces, last


def reproduce(cfg: VehicleConfig, gain_sets: Mapping[str, GainSet], out_dir: Path,
              *, figures: bool = True, console: Any = None) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics: dict[str, Any] = {"scenario": cfg.scenario.name,
                               "telemetry_rate_hz": int(round(cfg.rates.telemetry_rate_hz)),
                               "source": "offline", "gain_sets": {}}
    w_t = np.arange(0.0, cfg.scenario.duration_s, 0.01)
    w = disturbance(cfg.scenario.disturbance, w_t)
    for name, gains in gain_sets.items():
        traces, last = run_variants(cfg, gains)
        entry = report.metrics_for(cfg.scenario, traces)
        entry["autopilot"] = gains.autopilot
        entry["detection"] = detection_summary(cfg, last)
        metrics["gain_sets"][name] = entry
        if figures:
            report.plot_figures(out_dir, name, cfg.scenario, traces, w_t, w)
    report.write_json(out_dir / "metrics.json", metrics)
    report.print_table(metrics, f"Paper scenario, offline, RMS of e = r - y "
                                f"({metrics['telemetry_rate_hz']} Hz)", console)
    return metrics
