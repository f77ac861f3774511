"""The report of a screened campaign: the screened scores of every run, the trade-off curve
over all of them, and the agreement of screened and live scores on the runs that also ran
live.

Invariant: reads only the screened records, the live records (``results.jsonl``) and the
agreement rows; every number in the report comes from them.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs_service import plotting
from gcs_service.campaigns.report import (
    _CAPTIONS,
    _machine,
    _markdown_table,
    _rms_ratios,
    figure_compensation,
    figure_delay_vs_size,
    figure_tradeoff,
    print_summary,
    summarize,
)
from gcs_service.campaigns.screen import Screened, ScreenSettings, Selection
from gcs_service.campaigns.spec import Campaign

_TRADEOFF = ("Threshold trade-off over the screened FTC runs. The batch engine's detector "
             "statistic of each of the {runs} FTC runs is thresholded at h = k · h_cal "
             "(h_cal = {h:.4g}, the gain file's calibrated threshold) by the detector's own "
             "hysteresis, run over all runs and thresholds at once, and scored by the rules "
             "of the live alarms. Upper panel: median measured delay against false alarms "
             "per hour of fault-free time. Lower panel: per k, the faults detected after "
             "their onset, in alarm at their onset, and missed. Numbers: "
             "`tradeoff_thresholds.json`.")


def _plots(campaign: Campaign, screened: Screened, out: Path) -> list[tuple[str, str]]:
    recs = screened.records
    plots = []
    if any(r["variant"] != "none" for r in recs.values()):
        plotting.save(figure_delay_vs_size(campaign, recs), out / "delay_vs_size")
        plots.append(("delay_vs_size.png", "Screened: " + _CAPTIONS["delay_vs_size"]))
    by_gamma = _rms_ratios(recs)
    if by_gamma:
        plotting.save(figure_compensation(by_gamma), out / "compensation_vs_gamma")
        plots.append(("compensation_vs_gamma.png",
                      "Screened: " + _CAPTIONS["compensation_vs_gamma"]))
    if screened.curve:
        plotting.save(figure_tradeoff(screened.curve, screened.threshold),
                      out / "tradeoff_thresholds")
        (out / "tradeoff_thresholds.json").write_text(json.dumps(screened.curve, indent=2))
        plots.append(("tradeoff_thresholds.png", _TRADEOFF.format(
            runs=screened.curve[0]["runs_replayed"], h=screened.threshold)))
    return plots


def _agreement_lines(rows: Sequence[dict[str, Any]], settings: ScreenSettings) -> list[str]:
    if not rows:
        return ["No run ran both screened and live yet.", ""]
    flagged = [r for r in rows if r["flagged"]]
    rms = [r["rms_rel_diff"] for r in rows]
    delay = [r["delay_diff_s"] for r in rows]
    lines = [(f"* runs compared: {len(rows)}; in agreement: {len(rows) - len(flagged)}; "
             f"**flagged: {len(flagged)}** (a detection outcome or a false-alarm count that "
             f"differs, a delay differing by more than {settings.delay_tolerance_s:g} s, or a "
             f"fault window's RMS error differing by more than "
             f"{100 * settings.tolerance:g} % of the live one)"),
             (f"* relative RMS difference of the fault windows, per run: median "
             f"{statistics.median(rms):.2e}, p95 {float(np.percentile(rms, 95)):.2e}, "
             f"max {max(rms):.2e}"),
             (f"* detection-delay difference, per run: median {statistics.median(delay):.3f} s, "
             f"max {max(delay):.3f} s"), ""]
    if flagged:
        lines += ["| run | disagreement |", "|---|---|"]
        lines += [f"| {r['run']} | {'; '.join(r['why'])} |" for r in flagged]
        lines.append("")
    return lines


def write_screen_report(campaign: Campaign, screened: Screened, selection: Selection,
                        live: Mapping[str, dict[str, Any]], rows: Sequence[dict[str, Any]],
                        settings: ScreenSettings, out: Path, console: Any, *,
                        command: str, invocations: Sequence[dict[str, Any]] = ()) -> Path:
    """``report.md`` (with the plots), ``summary.json`` (screened and live rows) and
    ``agreement.json``; prints the summaries and the agreement on ``console``."""
    srows = summarize(screened.records)
    lrows = summarize(live) if live else []
    print_summary(srows, f"Campaign {campaign.name}: screened", console)
    if lrows:
        print_summary(lrows, f"Campaign {campaign.name}: live subset", console)
    plots = _plots(campaign, screened, out)
    flagged = sum(1 for r in rows if r["flagged"])
    console.print(f"screened vs live: {len(rows)} runs compared, {flagged} flagged",
                  style="red" if flagged else None)
    why: dict[str, int] = {}
    for reasons in selection.reasons.values():
        for reason in reasons:
            why[reason] = why.get(reason, 0) + 1
    failed = [r for r in live.values() if r["status"] != "ok"]
    n_sel = len(selection.scenarios)
    lines = [f"# Campaign report: {campaign.name} (screened)", "",
             (f"Campaign file `{campaign.source}`, configuration `{campaign.config_path}`, "
             f"gains `{campaign.gains_path}`."), f"Reproduce: `{command}`.", "",
             (f"* scenarios: {len(campaign.scenarios)}; screened runs: {len(screened.records)} "
             f"({screened.samples / 1e6:.1f} million scenario-samples), every one scored"),
             (f"* screening (batch engine, vectorized hysteresis and threshold trade-off, "
             f"scoring): {screened.wall_s:.1f} s of wall time in this invocation"),
             (f"* runs not screened (on a link other than the ideal one, live only): "
              f"{len(screened.live_only)}"),
             f"* scenarios selected to run live: {n_sel} ("
             + ", ".join(f"{k}: {v}" for k, v in sorted(why.items())) + "); live runs "
             f"recorded: {len(live)} ({len(live) - len(failed)} ok, {len(failed)} failed)",
             f"* machine: {_machine()}"]
    for inv in invocations:
        how = f"--engine {inv['engine']}" if inv.get("engine") else f"--jobs {inv['jobs']}"
        lines.append(f"* an invocation with {how} ran {inv['runs']} live runs in "
                     f"{inv['wall_s']:.1f} s of wall time")
    lines += ["", ("Definitions: docs/campaigns.md (\"Scores\" and \"Screening\"). Screened "
              "runs are the batch engine's: the same model, detector and scoring code as the "
              "live runs, without sockets; the selection reasons are `missed` and "
              "`false_alarm` (in a screened run), `worst_rms` (among the largest screened "
              "fault-window RMS errors), `link` and `sample` (stratified by Γ variants and "
              "fault kinds)."), "",
              "## Screened summary (every run)", "", _markdown_table(srows), ""]
    for png, caption in plots:
        svg = png.removesuffix(".png") + ".svg"
        lines += [f"![{png}]({png})", "", f"{caption} (SVG: [{svg}]({svg}))", ""]
    lines += ["## Live subset", ""]
    if lrows:
        lines += [_markdown_table(lrows), ""]
    lines += ["## Screened against live", ""] + _agreement_lines(rows, settings)
    if n_sel:
        lines += ["<details><summary>Scenarios run live, and why</summary>", "",
                  ", ".join(f"{n} ({'+'.join(selection.reasons[n])})"
                            for n in selection.scenarios), "", "</details>", ""]
    if failed:
        lines += ["## Failed live runs", ""] + [f"* `{r['run']}`: {r['reason']}" for r in failed]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps({"screened": srows, "live": lrows}, indent=2))
    (out / "agreement.json").write_text(json.dumps(list(rows), indent=2))
    return path
