"""The campaign report: summary tables (terminal and Markdown) and plots (PNG and SVG).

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

from gcs_service import plotting
from gcs_service.campaigns.spec import Campaign
from gcs_service.campaigns.replay import alarm_times
from gcs_service.campaigns.scoring import detections


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def _delay_cell(delay_s: float | None) -> str:
    outcome = detection_outcome(delay_s)
    return {"missed": "missed", "at_onset": "at onset"}.get(outcome, _fmt(delay_s))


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


def detection_outcome(delay_s: float | None) -> str:
    """``"missed"`` (no delay), ``"at_onset"`` or ``"delay"``.

    The scores give a delay of 0 to a fault whose onset finds a fault alarm already raised
    (by an earlier fault, or a false alarm): it was not detected by its own effect, and its 0
    is no measured delay. A raise on the onset sample itself counts the same way: that sample
    was measured before the fault could act on it."""
    if delay_s is None:
        return "missed"
    return "at_onset" if delay_s <= 0.0 else "delay"


def link_name(record: Mapping[str, Any]) -> str | None:
    """The link setting a record ran on; None in a campaign without a link dimension."""
    link = record.get("link")
    return None if link is None else str(link["name"])


def _baseline_key(record: Mapping[str, Any]) -> tuple[str, str | None]:
    """An FTC run is compared with the no-FTC run of its scenario on its own link."""
    return record["scenario"], link_name(record)


def summarize(records: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per variant: detection, false alarms, tracking error, effort, recovery.

    ``detected`` counts every detected fault, ``detected_at_onset`` those of them that found a
    fault alarm already raised at their onset; the delay percentiles are over the others, the
    delays actually measured (see :func:`detection_outcome`)."""
    by_var: dict[str, list[dict[str, Any]]] = {}
    for r in records.values():
        by_var.setdefault(r["variant"], []).append(r)
    none = {_baseline_key(r): r for r in by_var.get("none", []) if r["status"] == "ok"}
    rows = []
    for var in sorted(by_var, key=lambda v: (v != "none", v)):
        recs = by_var[var]
        ok = [r for r in recs if r["status"] == "ok"]
        faults = [f for r in ok for f in r["scores"]["faults"]]
        outcomes = [detection_outcome(f["delay_s"]) for f in faults]
        delays = [f["delay_s"] for f, o in zip(faults, outcomes) if o == "delay"]
        free_h = sum(r["scores"]["fault_free_s"] for r in ok) / 3600.0
        fa = sum(r["scores"]["false_alarms"] for r in ok)
        ratios = []
        for r in ok:
            base = none.get(_baseline_key(r))
            if base is None or var == "none":
                continue
            for f, fb in zip(r["scores"]["faults"], base["scores"]["faults"]):
                if f["rms_error"] is not None and fb["rms_error"]:
                    ratios.append(f["rms_error"] / fb["rms_error"])
        rec = [f["recovery_s"] for f in faults if f["recovery_s"] is not None]
        rows.append({
            "variant": var, "runs": len(recs), "failed": len(recs) - len(ok),
            "faults": len(faults), "detected": len(faults) - outcomes.count("missed"),
            "detected_at_onset": outcomes.count("at_onset"),
            "missed": outcomes.count("missed"),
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


def summarize_links(records: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per link setting and variant (:func:`summarize`'s, with the link's name and
    what the service measured of it): empty unless the records have more than one link
    setting."""
    by_link: dict[str, dict[str, dict[str, Any]]] = {}
    for rid, r in records.items():
        name = link_name(r)
        if name is not None:
            by_link.setdefault(name, {})[rid] = r
    if len(by_link) < 2:
        return []
    rows = []
    for name, recs in by_link.items():
        measured = [r["link_measured"]["delay_ms"] for r in recs.values()
                    if r["status"] == "ok" and r.get("link_measured")
                    and r["link_measured"].get("delay_ms") is not None]
        setting = next(iter(recs.values()))["link"]
        for row in summarize(recs):
            rows.append({"link": name, "corr_delay_n": setting["corr_delay_n"],
                         "netem": setting["netem"], "wdog_ms": setting.get("wdog_ms"),
                         "measured_delay_ms_median": statistics.median(measured)
                         if measured else None, **row})
    return rows


_LINK_COLUMNS = [("link", "link", "s"), ("variant", "variant", "s"), ("runs", "runs", "d"),
                 ("failed", "failed", "d"),
                 ("measured_delay_ms_median", "measured delay p50 (ms)", ".1f"),
                 ("missed", "missed", "d"), ("delay_median_s", "delay p50 (s)", ".3f"),
                 ("false_alarms", "false alarms", "d"),
                 ("rms_fault_windows_mean", "RMS in windows", ".4f"),
                 ("rms_ratio_vs_no_ftc_median", "RMS / no-FTC (p50)", ".3f")]


def _link_setting(row: Mapping[str, Any]) -> str:
    parts = ([f"SIM_CORR_DELAY_N = {row['corr_delay_n']}"] if row["corr_delay_n"] else []) + (
        [f"netem {row['netem']} (real time)"] if row["netem"] else []) + (
        [f"SIM_WDOG_MS = {row['wdog_ms']:g}"] if row["wdog_ms"] is not None else [])
    return ", ".join(parts) or "ideal"


_COLUMNS = [("variant", "variant", "s"), ("runs", "runs", "d"), ("failed", "failed", "d"),
            ("detected", "detected", "d"), ("detected_at_onset", "of them at onset", "d"),
            ("missed", "missed", "d"),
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


def _markdown_table(rows: list[dict[str, Any]],
                    columns: Sequence[tuple[str, str, str]] = _COLUMNS) -> str:
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_fmt(r[k], f) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


_COUNTED = ("delay", "at_onset", "missed")
_OUTCOME_ROWS = (("at_onset", "in alarm at onset"), ("missed", "missed"))
_OUTCOME_COLOURS = {"delay": "tab:blue", "at_onset": "tab:orange", "missed": "tab:red"}


def _fault_points(campaign: Campaign, records: Mapping[str, dict[str, Any]]
                  ) -> list[tuple[str, float, str, float | None]]:
    """(kind, size |offset|, outcome, delay_s) of every fault of every FTC run that finished."""
    spec = {s.name: s for s in campaign.scenarios}
    out = []
    for r in records.values():
        if r["status"] != "ok" or r["variant"] == "none":
            continue
        for f, fs in zip(r["scores"]["faults"], spec[r["scenario"]].scenario.faults):
            out.append((f["kind"], abs(fs.offset), detection_outcome(f["delay_s"]),
                        f["delay_s"]))
    return out


def figure_delay_vs_size(campaign: Campaign, records: Mapping[str, dict[str, Any]]) -> Any:
    """Measured detection delays against fault size (upper panel, log scale) and, apart from
    them, the faults already in alarm at their onset and the missed ones (lower panel): a
    delay of 0 by definition, or none, is not drawn as a delay."""
    plt = plotting.pyplot()
    pts = _fault_points(campaign, records)
    fig, (ax, strip) = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True, layout="constrained",
                                    gridspec_kw={"height_ratios": [3, 1]})
    kinds = sorted({k for k, *_ in pts})
    colours = {k: f"C{i}" for i, k in enumerate(kinds)}
    for i, kind in enumerate(kinds):
        mine = [p for p in pts if p[0] == kind]
        got = np.array([(size, d) for _, size, o, d in mine if o == "delay"]).reshape(-1, 2)
        ax.scatter(got[:, 0], got[:, 1] * 1e3, s=14, alpha=0.7, color=colours[kind],
                   label=f"{kind}: {len(got)} of {len(mine)}")
        jitter = 0.12 * (i - (len(kinds) - 1) / 2) / max(len(kinds) - 1, 1)
        for row, (outcome, _) in enumerate(_OUTCOME_ROWS):
            xs = [size for _, size, o, _ in mine if o == outcome]
            strip.scatter(xs, np.full(len(xs), row + jitter), s=14, alpha=0.7,
                          color=colours[kind], marker="x" if outcome == "missed" else "o")
    if any(o == "delay" for _, _, o, _ in pts):
        ax.set_yscale("log")
    n = {o: sum(1 for p in pts if p[2] == o) for o in _COUNTED}
    ax.set_ylabel("detection delay [ms]")
    ax.set_title("Detection delay against fault size (faults of the FTC runs)", fontsize=10)
    ax.grid(True, alpha=0.3, which="both")
    if kinds:
        ax.legend(fontsize=8, title=f"measured delays ({n['delay']})", title_fontsize=8,
                  loc="upper left", bbox_to_anchor=(1.01, 1.0))
    # Categories, not a scale: the y axis of this panel has no unit.
    strip.set_yticks(range(len(_OUTCOME_ROWS)),
                     [f"{name} ({n[o]})" for o, name in _OUTCOME_ROWS])
    strip.set_ylim(-0.5, len(_OUTCOME_ROWS) - 0.5)
    strip.grid(True, alpha=0.3, axis="x")
    strip.set_xlabel("fault size |offset| [1]\n(the input offset of a δc or δl fault; "
                     "f3 of ΔA = A·f3 for a parameter fault)")
    return fig


def _rms_ratios(records: Mapping[str, dict[str, Any]]) -> dict[float, list[float]]:
    """Per Γ, RMS of e in each fault window with FTC over the same window without FTC."""
    none = {_baseline_key(r): r for r in records.values()
            if r["variant"] == "none" and r["status"] == "ok"}
    by_gamma: dict[float, list[float]] = {}
    for r in records.values():
        if r["status"] != "ok" or r["variant"] == "none":
            continue
        base = none.get(_baseline_key(r))
        if base is None:
            continue
        for f, fb in zip(r["scores"]["faults"], base["scores"]["faults"]):
            if f["rms_error"] is not None and fb["rms_error"]:
                by_gamma.setdefault(float(r["gamma"]), []).append(f["rms_error"] / fb["rms_error"])
    return by_gamma


def figure_compensation(by_gamma: Mapping[float, Sequence[float]]) -> Any:
    """One box per Γ of the RMS ratio FTC / no FTC over the fault windows, log scale."""
    plt = plotting.pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    gs = sorted(by_gamma)
    # Labels set on the axis: boxplot's own keyword is `labels` before matplotlib 3.9 and
    # `tick_labels` from 3.9 on; set_xticks takes labels on every supported release.
    ax.boxplot([by_gamma[g] for g in gs])
    ax.set_xticks(range(1, len(gs) + 1), [f"{g:g}\n({len(by_gamma[g])} windows)" for g in gs])
    ax.set_yscale("log")
    ax.set_xlabel("Γ, the learning rate of (39) on both inputs [1]")
    ax.set_ylabel("RMS of e with FTC / without FTC [1]")
    ax.set_title("Compensation error against Γ, per fault window", fontsize=10)
    ax.grid(True, alpha=0.3)
    return fig


def figure_tradeoff(curve: Sequence[Mapping[str, Any]], threshold: float) -> Any:
    """The threshold trade-off over the multipliers k of the calibrated threshold h_cal.

    Upper panel: median measured delay against false-alarm rate, one point per k, labelled.
    Lower panel: per k, the faults detected after their onset, already in alarm at their
    onset, and missed; a k whose every detection was at onset has no median delay to draw."""
    plt = plotting.pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, (ax, bars) = plt.subplots(2, 1, figsize=(7.5, 6.5), layout="constrained",
                                   gridspec_kw={"height_ratios": [3, 2]})
    ks = [c["threshold_scale"] for c in curve]
    fa = [c["false_alarm_rate_per_h"] for c in curve]
    dl = [c["delay_median_s"] * 1e3 if c["delay_median_s"] is not None else np.nan
          for c in curve]
    ax.plot(fa, dl, "o-", label="median measured delay at h = k · h_cal")
    one = [i for i, k in enumerate(ks) if k == 1.0 and np.isfinite(dl[i])]
    if one:
        ax.plot([fa[one[0]]], [dl[one[0]]], "o", ms=12, mfc="none", mec="k",
                label="k = 1: the threshold the service runs with")
    ax.set_xscale("symlog", linthresh=1.0)
    # Rates are >= 0: no negative decades, and room for the points at 0 and at the largest.
    ax.set_xlim(-0.3, max([10.0] + [2.0 * v for v in fa]))
    ax.set_xlabel("false-alarm rate [1/h] (per hour of fault-free time)")
    ax.set_ylabel("median detection delay [ms]")
    ax.set_title(f"Threshold trade-off: h = k · h_cal, calibrated h_cal = {threshold:.4g}",
                 fontsize=10)
    ax.grid(True, alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2,
               fontsize=8)
    x = np.arange(len(curve))
    bottom = np.zeros(len(curve))
    names = {"delay": "detected after onset", "at_onset": "in alarm at onset",
             "missed": "missed"}
    for key, field in (("delay", None), ("at_onset", "detected_at_onset"),
                       ("missed", "missed")):
        if field is None:
            vals = np.array([c["detected"] - c["detected_at_onset"] for c in curve], float)
        else:
            vals = np.array([c[field] for c in curve], float)
        bars.bar(x, vals, bottom=bottom, color=_OUTCOME_COLOURS[key], label=names[key])
        bottom += vals
    bars.set_xticks(x, [f"{k:g}" for k in ks])
    bars.set_xlabel("threshold multiplier k = h / h_cal [1]")
    bars.set_ylabel("faults [count]")
    bars.yaxis.set_major_locator(MaxNLocator(integer=True))
    bars.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    bars.grid(True, alpha=0.3, axis="y")
    plotting.label_points(ax, list(zip(fa, dl)), [f"k = {k:g}" for k in ks])
    return fig


def _plots(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path
           ) -> list[tuple[str, str]]:
    """Draw the plots (PNG and SVG each); returns (PNG file name, caption) for the report."""
    ok = [r for r in records.values() if r["status"] == "ok" and r["variant"] != "none"]
    if not ok:
        return []
    plots = []
    plotting.save(figure_delay_vs_size(campaign, records), out / "delay_vs_size")
    plots.append(("delay_vs_size.png", _CAPTIONS["delay_vs_size"]))
    by_gamma = _rms_ratios(records)
    if by_gamma:
        plotting.save(figure_compensation(by_gamma), out / "compensation_vs_gamma")
        plots.append(("compensation_vs_gamma.png", _CAPTIONS["compensation_vs_gamma"]))
    curve = tradeoff_curve(campaign, records, out)
    if curve:
        h_cal = curve[0]["threshold"] / curve[0]["threshold_scale"]
        plotting.save(figure_tradeoff(curve, h_cal), out / "tradeoff_thresholds")
        (out / "tradeoff_thresholds.json").write_text(json.dumps(curve, indent=2))
        plots.append(("tradeoff_thresholds.png", _CAPTIONS["tradeoff_thresholds"].format(
            runs=curve[0]["runs_replayed"], h=h_cal)))
    return plots


_CAPTIONS = {
    "delay_vs_size": (
        "Detection delay against fault size, over the faults of the FTC runs. Upper panel: "
        "the delays measured, from onset to the first fault alarm (log scale). Lower panel, "
        "apart: the faults in alarm at onset, whose onset found a fault alarm already raised "
        "by an earlier fault or a false alarm (scored as delay 0, which measures nothing), "
        "and the missed faults."),
    "compensation_vs_gamma": (
        "RMS of e = r − y over each fault window of an FTC run, divided by the RMS over the "
        "same window in the no-FTC run of the same scenario; one box per Γ."),
    "tradeoff_thresholds": (
        "Threshold trade-off. The threshold multiplier k scales the calibrated threshold "
        "h_cal = {h:.4g} of the gain file (`[detector]`, `gcs-service calibrate`): the "
        "detector statistic of each of the {runs} FTC runs is replayed from its recording, "
        "thresholded at h = k · h_cal, and scored by the rules of the live alarms. k = 1 is "
        "the threshold the service ran with, so its point agrees with the summary table; "
        "k < 1 raises sooner and more often, k > 1 later and more rarely. Upper panel: median "
        "measured delay against false alarms per hour of fault-free time. Lower panel: per k, "
        "the faults detected after their onset, in alarm at their onset, and missed. Numbers: "
        "`tradeoff_thresholds.json`."),
}


def tradeoff_curve(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path,
                   scales: tuple[float, ...] = (0.25, 0.4, 0.6, 0.8, 1.0, 1.25, 1.6, 2.5, 4.0)
                   ) -> list[dict[str, Any]]:
    """Re-threshold the replayed statistics of every FTC run at ``scale`` times the
    calibrated threshold: detections (after onset, at onset), misses, the median measured
    delay and the false-alarm rate at each multiplier."""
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
    per_run = [(spec[r["scenario"]].scenario, t, stat, r["scores"]["fault_free_s"])
               for r, t, stat in traces]
    curve = []
    for scale in scales:
        h = det.threshold * scale
        curve.append(curve_point(campaign, scale, h, [
            (scen, alarm_times(stat, t, h, det.clear_ratio, holds.raise_hold, holds.clear_hold,
                               campaign.warmup_s), free_s)
            for scen, t, stat, free_s in per_run]))
    return curve


def curve_point(campaign: Campaign, scale: float, h: float,
                runs: Sequence[tuple[Any, Sequence[tuple[str, float]], float]]
                ) -> dict[str, Any]:
    """One point of the trade-off curve: the runs' (scenario, fault-alarm events at h,
    fault-free seconds) scored by the rules of the live scores (``scoring.detections``), so
    that the k = 1 point agrees with the summary table."""
    delays, outcomes, fa, free_s = [], [], 0, 0.0
    for scen, events, free in runs:
        found, false = detections(scen, events, grace_s=campaign.detection_grace_s,
                                  settle_s=campaign.settle_s, warmup_s=campaign.warmup_s)
        outcomes += [detection_outcome(d) for d in found]
        delays += [d for d in found if detection_outcome(d) == "delay"]
        fa += len(false)
        free_s += free
    n_faults = sum(len(scen.faults) for scen, _, _ in runs)
    return {"threshold_scale": scale, "threshold": h, "runs_replayed": len(runs),
            "faults": n_faults, "detected": len(outcomes) - outcomes.count("missed"),
            "detected_at_onset": outcomes.count("at_onset"),
            "missed": outcomes.count("missed"),
            "delay_median_s": statistics.median(delays) if delays else None,
            "false_alarms": fa, "fault_free_h": free_s / 3600,
            "false_alarm_rate_per_h": fa / (free_s / 3600) if free_s else 0.0}


def write_report(campaign: Campaign, records: Mapping[str, dict[str, Any]], out: Path,
                 console: Any, *, invocations: Sequence[dict[str, Any]] = (), jobs: int = 1
                 ) -> Path:
    rows = summarize(records)
    print_summary(rows, f"Campaign {campaign.name}", console)
    link_rows = summarize_links(records)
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
        how = (f"--engine {inv['engine']}" if inv.get("engine") else
               f"--jobs {inv['jobs']}")
        lines.append(f"* an invocation with {how} ran {inv['runs']} runs in "
                     f"{inv['wall_s']:.1f} s of wall time")
    lines += ["", "Definitions: docs/campaigns.md (delays are from onset to the first fault "
              "alarm raised by the service, as logged durably; a fault whose onset finds a "
              "fault alarm already raised is detected \"at onset\" and counted apart, and the "
              "delay percentiles are over the other detections; false alarms are raises "
              "outside every fault window extended by the settle time).", "",
              "## Summary", "", _markdown_table(rows), ""]
    if link_rows:
        settings = {r["link"]: _link_setting(r) for r in link_rows}
        lines += ["## Per link setting", "",
                  ("Each link setting's runs apart; an FTC run's RMS ratio is to the no-FTC "
                   "run of its scenario on the same link. Measured delay: the service's "
                   "estimate in its last status of the run. Settings: "
                   + "; ".join(f"{k}: {v}" for k, v in settings.items()) + "."), "",
                  _markdown_table(link_rows, _LINK_COLUMNS), ""]
    for png, caption in plots:
        svg = png.removesuffix(".png") + ".svg"
        lines += [f"![{png}]({png})", "", f"{caption} (SVG: [{svg}]({svg}))", ""]
    if len(campaign.scenarios) <= 60:
        linked = any(link_name(r) is not None for r in records.values())
        head = "| run | link | " if linked else "| run | "
        lines += ["## Runs", "", head + "faults | detected (delay s) | false alarms | "
                  "RMS per window | peak abs u_add | recovery (s) |",
                  "|---|---|---|---|---|---|---|" + ("---|" if linked else "")]
        for rid in sorted(records):
            r = records[rid]
            where = f"| {rid} | {link_name(r) or '-'} | " if linked else f"| {rid} | "
            if r["status"] != "ok":
                lines.append(f"{where}failed: {r['reason']} | | | | | |")
                continue
            s = r["scores"]
            lines.append(
                f"{where}{'; '.join(r['spec']['faults']) or 'none'} | "
                + ", ".join(f"{f['name']}: {_delay_cell(f['delay_s'])}" for f in s["faults"])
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
    if link_rows:
        (out / "summary_links.json").write_text(json.dumps(link_rows, indent=2))
    return path
