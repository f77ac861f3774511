"""The campaign report: summary tables (terminal and Markdown) and PNG plots.

Invariant: reads only ``results.jsonl`` records and the runs' ``trace.npz``; every number in the
report comes from them.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from gcs_service.campaigns.spec import Campaign
from gcs_service.campaigns.replay import alarm_times
from gcs_service.campaigns.scoring import detections


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}, Python {platform.python_version()}"


def summarize(records: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per variant: detection, false alarms, tracking error, effort, recovery."""
    by_var: dict[str, list[dict[str, Any]]] = {}
    for r in records.values():
        by_var.setdefault(r["variant"], []).append(r)
    none = {r["scenario"]: r for r in by_var.get("none", []) if r["status"] == "ok"}
    rows = []
    for var in sorted(by_var, key=lambda v: (v != "none", v)):
        recs = by_var[var]
        ok = [r for r in recs if r["status"] == "ok"]
        faults = [f for r in ok for f in r["scores"]["faults"]]
        delays = [f["delay_s"] for f in faults if f["delay_s"] is not None]
        free_h = sum(r["scores"]["fault_free_s"] for r in ok) / 3600.0
        fa = sum(r["scores"]["false_alarms"] for r in ok)
        ratios = []
        for r in ok:
            base = none.get(r["scenario"])
            if base is None or var == "none":
                continue
            for f, fb in zip(r["scores"]["faults"], base["scores"]["faults"]):
                if f["rms_error"] is not None and fb["rms_error"]:
                    ratios.append(f["rms_error"] / fb["rms_error"])
        rec = [f["recovery_s"] for f in faults if f["recovery_s"] is not None]
        rows.append({
            "variant": var, "runs": len(recs), "failed": len(recs) - len(ok),
            "faults": len(faults), "detected": len(delays),
            "missed": len(faults) - len(delays),
            "delay_median_s": statistics.median(delays) if delays else None,
            "delay_p95_s": float(np.percentile(delays, 95)) if delays else None,
            "false_alarms": fa, "fault_free_h": free_h,
            "false_alarm_rate_per_h": fa / free_h if free_h > 0 else None,
            "rms_fault_windows_mean": statistics.fmean([f["rms_error"] for f in faults
                                                        if f["rms_error"] is not None])
            if faults else None,
            "rms_ratio_vs_no_ftc_median": statistics.median(ratios) if ratios else None,
            "peak_abs_u_add_max": max((max(r["scores"]["peak_abs_u_add"] or [0]) for r in ok),
                                      default=None),
            "recovered": len(rec),
            "recovery_median_s": statistics.median(rec) if rec else None,
        })
    return rows


_COLUMNS = [("variant", "variant", "s"), ("runs", "runs", "d"), ("failed", "failed", "d"),
            ("detected", "detected", "d"), ("missed", "missed", "d"),
            ("delay_median_s", "delay p50 (s)", ".3f"), ("delay_p95_s", "delay p95 (s)", ".3f"),
            ("false_alarms", "false alarms", "d"),
            ("false_alarm_rate_per_h", "FA rate (/h)", ".2f"),
            ("rms_fault_windows_mean", "RMS in windows", ".4f"),
            ("rms_ratio_vs_no_ftc_median", "RMS / no-FTC (p50)", ".3f"),
            ("peak_abs_u_add_max", "peak abs u_add", ".3f"),
            ("recovery_median_s", "recovery p50 (s)", ".2f")]


def print_summary(rows: list[dict[str, Any]], title: str, console: Any) -> None:
    from rich.table import Table

    # Metrics as rows and variants as columns: fits a terminal whatever the metric count.
    table = Table(title=title)
    table.add_column("metric")
    for row in rows:
        table.add_column(str(row["variant"]), justify="right")
    for key, head, f in _COLUMNS[1:]:
        table.add_row(head, *[_fmt(row[key], f) for row in rows])
    console.print(table)


def _markdown_table(rows: list[dict[str, Any]]) -> str:
    head = "| " + " | ".join(h for _, h, _ in _COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in _COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(r[k], f) for k, _, f in _COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def _plots(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    ok = [r for r in records.values() if r["status"] == "ok" and r["variant"] != "none"]
    if not ok:
        return files
    spec = {s.name: s for s in campaign.scenarios}
    # Detection delay against fault size.
    fig, ax = plt.subplots(figsize=(7, 4))
    kinds: dict[str, list[tuple[float, float]]] = {}
    for r in ok:
        for f, fs in zip(r["scores"]["faults"], spec[r["scenario"]].scenario.faults):
            if f["delay_s"] is not None:
                kinds.setdefault(f["kind"], []).append((abs(fs.offset), f["delay_s"]))
    for kind, pts in sorted(kinds.items()):
        a = np.array(pts)
        ax.scatter(a[:, 0], a[:, 1] * 1e3, s=14, label=kind, alpha=0.7)
    ax.set_xlabel("fault size |offset| (input units; f3 for parameter faults)")
    ax.set_ylabel("detection delay (ms)")
    ax.set_title("Detection delay against fault size")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "delay_vs_size.png", dpi=110)
    plt.close(fig)
    files.append("delay_vs_size.png")
    # Compensation error against Gamma, relative to no FTC.
    none = {r["scenario"]: r for r in records.values()
            if r["variant"] == "none" and r["status"] == "ok"}
    by_gamma: dict[float, list[float]] = {}
    for r in ok:
        base = none.get(r["scenario"])
        if base is None:
            continue
        for f, fb in zip(r["scores"]["faults"], base["scores"]["faults"]):
            if f["rms_error"] is not None and fb["rms_error"]:
                by_gamma.setdefault(float(r["gamma"]), []).append(f["rms_error"] / fb["rms_error"])
    if by_gamma:
        fig, ax = plt.subplots(figsize=(7, 4))
        gs = sorted(by_gamma)
        # Labels set on the axis: boxplot's own keyword is `labels` before matplotlib 3.9 and
        # `tick_labels` from 3.9 on; set_xticks takes labels on every supported release.
        ax.boxplot([by_gamma[g] for g in gs])
        ax.set_xticks(range(1, len(gs) + 1), [f"{g:g}" for g in gs])
        ax.set_yscale("log")
        ax.set_xlabel("Gamma")
        ax.set_ylabel("RMS error in fault window / RMS without FTC")
        ax.set_title("Compensation error against Gamma")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "compensation_vs_gamma.png", dpi=110)
        plt.close(fig)
        files.append("compensation_vs_gamma.png")
    curve = tradeoff_curve(campaign, records, out)
    if curve:
        fig, ax = plt.subplots(figsize=(7, 4))
        fa = [c["false_alarm_rate_per_h"] for c in curve]
        dl = [c["delay_median_s"] * 1e3 if c["delay_median_s"] is not None else np.nan
              for c in curve]
        ax.plot(fa, dl, "o-")
        for c, x, yv in zip(curve, fa, dl):
            ax.annotate(f"{c['threshold_scale']:g}x", (x, yv), fontsize=7,
                        textcoords="offset points", xytext=(3, 3))
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("false alarms per hour of fault-free time")
        ax.set_ylabel("median detection delay (ms)")
        ax.set_title("Detection delay against false-alarm rate, over thresholds")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "tradeoff_thresholds.png", dpi=110)
        plt.close(fig)
        files.append("tradeoff_thresholds.png")
        (out / "tradeoff_thresholds.json").write_text(json.dumps(curve, indent=2))
    return files


def tradeoff_curve(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path,
                   scales: tuple[float, ...] = (0.25, 0.4, 0.6, 0.8, 1.0, 1.25, 1.6, 2.5, 4.0)
                   ) -> list[dict[str, Any]]:
    """Re-threshold the replayed statistics of every FTC run: delay and false-alarm rate."""
    from gcs_service.core.detector import DetectorSamples, detector_for
    from ftc_common.model.gains import load_gains

    cfg = campaign.config
    det = detector_for(cfg, load_gains(campaign.gains_path, cfg.plant))
    if det.threshold <= 0:
        return []
    holds = DetectorSamples.of(det, cfg.rates.dt_s, cfg.plant.p)
    spec = {s.name: s for s in campaign.scenarios}
    traces = []
    for r in records.values():
        if r["status"] != "ok" or r["variant"] == "none":
            continue
        path = out / "runs" / r["run"] / "trace.npz"
        if path.exists():
            with np.load(path) as z:
                traces.append((r, z["t_s"], z["statistic"]))
    curve = []
    for scale in scales:
        h = det.threshold * scale
        delays, fa, free_s = [], 0, 0.0
        for r, t, stat in traces:
            scen = spec[r["scenario"]].scenario
            events = alarm_times(stat, t, h, det.clear_ratio, holds.raise_hold,
                                 holds.clear_hold, campaign.warmup_s)
            # The same rules as the live scores (scoring.detections), so that the 1x point
            # of the curve agrees with the summary table.
            found, false = detections(scen, events, grace_s=campaign.detection_grace_s,
                                      settle_s=campaign.settle_s, warmup_s=campaign.warmup_s)
            delays += [d for d in found if d is not None]
            fa += len(false)
            free_s += r["scores"]["fault_free_s"]
        n_faults = sum(len(spec[r["scenario"]].scenario.faults) for r, _, _ in traces)
        curve.append({"threshold_scale": scale, "threshold": h,
                      "detected": len(delays), "faults": n_faults,
                      "delay_median_s": statistics.median(delays) if delays else None,
                      "false_alarms": fa, "fault_free_h": free_s / 3600,
                      "false_alarm_rate_per_h": fa / (free_s / 3600) if free_s else 0.0})
    return curve


def write_report(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path,
                 console: Any, *, invocations: Sequence[dict[str, Any]] = (), jobs: int = 1
                 ) -> Path:
    rows = summarize(records)
    print_summary(rows, f"Campaign {campaign.name}", console)
    plots = _plots(campaign, records, out)
    ok = [r for r in records.values() if r["status"] == "ok"]
    failed = [r for r in records.values() if r["status"] != "ok"]
    lines = [f"# Campaign report: {campaign.name}", "",
             f"Campaign file `{campaign.source}`, configuration `{campaign.config_path}`, "
             f"gains `{campaign.gains_path}`.",
             f"Reproduce: `gcs-service campaign {campaign.source} --out {out} --jobs {jobs}`.", "",
             f"* scenarios: {len(campaign.scenarios)}, runs: {len(records)} "
             f"({len(ok)} ok, {len(failed)} failed)",
             f"* simulated time: {sum(r['spec']['duration_s'] for r in ok):.0f} s"
             f", run wall time (sum): {sum(r['wall_s'] for r in records.values()):.0f} s",
             f"* machine: {_machine()}"]
    for inv in invocations:
        lines.append(f"* an invocation with --jobs {inv['jobs']} ran {inv['runs']} runs in "
                     f"{inv['wall_s']:.1f} s of wall time")
    lines += ["", "Definitions: docs/campaigns.md (delays are from onset to the first fault "
              "alarm raised by the service, as logged durably; false alarms are raises outside "
              "every fault window extended by the settle time).", "",
              "## Summary", "", _markdown_table(rows), ""]
    for p in plots:
        lines += [f"![{p}]({p})", ""]
    if len(campaign.scenarios) <= 60:
        lines += ["## Runs", "", "| run | faults | detected (delay s) | false alarms | "
                  "RMS per window | peak abs u_add | recovery (s) |", "|---|---|---|---|---|---|---|"]
        for rid in sorted(records):
            r = records[rid]
            if r["status"] != "ok":
                lines.append(f"| {rid} | failed: {r['reason']} | | | | | |")
                continue
            s = r["scores"]
            lines.append(
                f"| {rid} | {'; '.join(r['spec']['faults']) or 'none'} | "
                + ", ".join(f"{f['name']}: {_fmt(f['delay_s'])}" for f in s["faults"])
                + f" | {s['false_alarms']} | "
                + ", ".join(_fmt(f["rms_error"], ".4f") for f in s["faults"])
                + f" | {', '.join(_fmt(v) for v in s['peak_abs_u_add'])} | "
                + ", ".join(_fmt(f["recovery_s"], ".2f") for f in s["faults"]) + " |")
        lines.append("")
    if failed:
        lines += ["## Failed runs", ""] + [f"* `{r['run']}`: {r['reason']}" for r in failed]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    return path
