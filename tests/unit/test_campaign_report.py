"""The campaign report's numbers, plots and text (``gcs_service.campaigns.report``), from
synthetic records and recordings whose answers are known by construction: detections at onset
and misses apart from measured delays, the threshold multiplier explained, labels with units
that neither collide nor are clipped, each plot as PNG and SVG."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from figure_checks import (
    assert_axes_labelled,
    assert_inside_figure,
    assert_no_overlaps,
    assert_symbols,
    drawn_texts,
)
from matplotlib.collections import PathCollection
from rich.console import Console
from support import GAINS_DIR, VTOL

from ftc_common.model.gains import load_gains
from gcs_service import plotting
from gcs_service.campaigns import report
from gcs_service.campaigns.spec import Campaign, load_campaign
from gcs_service.core.detector import detector_for

CAMPAIGN = f"""
[campaign]
name = "t"
config = "{VTOL}"
gains = "{GAINS_DIR / 'synth.toml'}"
duration_s = 8.0
gamma = [10.0]

[[scenario]]
name = "free"

[[scenario]]
name = "small"
faults = [{{ name = "a", kind = "bias", actuator = 0, offset = 0.05, t0_s = 3.0, t1_s = 6.0 }}]

[[scenario]]
name = "big"
faults = [{{ name = "b", kind = "bias", actuator = 1, offset = 0.5, t0_s = 3.0, t1_s = 6.0 }},
          {{ name = "c", kind = "parameter", offset = 0.2, t0_s = 4.0, t1_s = 7.0 }}]

[[scenario]]
name = "tiny"
faults = [{{ name = "d", kind = "ramp", actuator = 0, offset = 0.01, t0_s = 3.0, t1_s = 6.0 }}]
"""

# Scores per scenario: (fault name, kind, delay_s) with delay 0 for "already in alarm at the
# onset" (c starts while b's alarm is raised) and None for a miss.
FAULTS = {"free": [], "small": [("a", "bias", 0.4)],
          "big": [("b", "bias", 0.064), ("c", "parameter", 0.0)],
          "tiny": [("d", "ramp", None)]}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Campaign:
    path = tmp_path_factory.mktemp("campaign") / "t.toml"
    path.write_text(CAMPAIGN)
    return load_campaign(path)


def _record(scenario: str, variant: str, gamma: float | None, rms: float) -> dict:
    faults = [{"name": n, "kind": k, "t0_s": 3.0, "t1_s": 6.0, "detected": d is not None,
               "delay_s": d, "rms_error": rms, "recovery_s": None}
              for n, k, d in FAULTS[scenario]]
    return {"run": f"{scenario}/{variant}", "scenario": scenario, "variant": variant,
            "gamma": gamma, "status": "ok", "reason": None, "wall_s": 1.0,
            "spec": {"name": scenario, "duration_s": 8.0, "faults": []},
            "scores": {"faults": faults, "missed": sum(f["delay_s"] is None for f in faults),
                       "false_alarms": 0, "false_alarm_times_s": [], "fault_free_s": 2.0,
                       "false_alarm_rate_per_h": 0.0, "peak_abs_u_add": [0.1, 0.2],
                       "rms_error_whole_run": rms, "link_alarms": 0}}


@pytest.fixture()
def records() -> dict[str, dict]:
    out = {}
    for scen in FAULTS:
        for variant, gamma, rms in (("none", None, 0.5), ("gamma_10", 10.0, 0.02)):
            r = _record(scen, variant, gamma, rms)
            out[r["run"]] = r
    return out


def _h_cal(campaign: Campaign) -> float:
    return detector_for(campaign.config, load_gains(campaign.gains_path,
                                                    campaign.config.plant)).threshold


def _write_traces(campaign: Campaign, out: Path) -> None:
    """Recorded statistics of the FTC runs, in units of the calibrated threshold h_cal:
    ``big`` 3 h_cal from 3.1 s (b detected, c in alarm at its onset); ``tiny`` 1.5 h_cal from
    2.5 s, before its onset (a false alarm at k = 1, then d in alarm at onset; below 2 h_cal,
    so missed at k = 2); ``small`` and ``free`` stay at 0."""
    t = np.arange(0.0, 8.0 + 1e-9, campaign.config.rates.dt_s)
    level = {"free": (0.0, 0.0), "small": (0.0, 0.0), "big": (3.0, 3.1), "tiny": (1.5, 2.5)}
    for scen, (k, t_on) in level.items():
        stat = np.where(t >= t_on, k * _h_cal(campaign), 0.0) if k else np.zeros_like(t)
        d = out / "runs" / scen / "gamma_10"
        d.mkdir(parents=True)
        np.savez(d / "trace.npz", t_s=t, statistic=stat)


def test_summary_counts_onset_detections_apart_from_measured_delays(records):
    ftc = next(r for r in report.summarize(records) if r["variant"] == "gamma_10")
    assert (ftc["faults"], ftc["detected"], ftc["detected_at_onset"], ftc["missed"]) == (4, 3, 1, 1)
    assert ftc["delay_median_s"] == pytest.approx((0.4 + 0.064) / 2)   # 0.0 is no delay
    assert [report.detection_outcome(d) for d in (None, 0.0, 0.004)] == \
        ["missed", "at_onset", "delay"]


def test_delay_plot_draws_onset_detections_and_misses_apart(campaign, records):
    fig = report.figure_delay_vs_size(campaign, records)
    delays, strip = fig.axes
    measured = np.concatenate([c.get_offsets() for c in delays.collections
                               if isinstance(c, PathCollection)])
    assert sorted(measured[:, 1]) == pytest.approx([64.0, 400.0])      # ms; no 0 drawn
    assert delays.get_yscale() == "log"
    rows = np.concatenate([c.get_offsets() for c in strip.collections
                           if isinstance(c, PathCollection) and len(c.get_offsets())])
    # Row 0: in alarm at onset (c, f3 = 0.2), row 1: missed (d, size 0.01); jitter < 0.1.
    got = sorted((round(float(y)), float(x)) for x, y in rows)
    assert got == [(0, pytest.approx(0.2)), (1, pytest.approx(0.01))]
    assert [t.get_text() for t in strip.get_yticklabels()] == ["in alarm at onset (1)",
                                                                "missed (1)"]
    legend = [t.get_text() for t in delays.get_legend().get_texts()]
    assert legend == ["bias: 2 of 2", "parameter: 0 of 1", "ramp: 0 of 1"]
    assert delays.get_legend().get_title().get_text() == "measured delays (2)"


def test_delay_plot_of_a_campaign_without_faults(campaign, records):
    """Nothing to draw but the axes, with counts of 0 and no legend of nothing."""
    free = {k: r for k, r in records.items() if r["scenario"] == "free"}
    fig = report.figure_delay_vs_size(campaign, free)
    delays, strip = fig.axes
    assert delays.get_legend() is None
    assert [t.get_text() for t in strip.get_yticklabels()] == ["in alarm at onset (0)",
                                                                "missed (0)"]
    plotting.pyplot().close(fig)


def test_tradeoff_counts_onset_detections_and_misses_per_multiplier(campaign, records,
                                                                     tmp_path):
    _write_traces(campaign, tmp_path)
    curve = report.tradeoff_curve(campaign, records, tmp_path, scales=(1.0, 2.0, 4.0))
    got = [(c["threshold_scale"], c["faults"], c["detected"], c["detected_at_onset"],
            c["missed"], c["false_alarms"]) for c in curve]
    assert got == [(1.0, 4, 3, 2, 1, 1), (2.0, 4, 2, 1, 2, 0), (4.0, 4, 0, 0, 4, 0)]
    assert all(c["runs_replayed"] == 4 for c in curve)
    assert curve[0]["threshold"] == pytest.approx(_h_cal(campaign))
    # Only b's delay is measured at k = 1 and 2 (from 3.1 s, plus the raise hold).
    assert 0.1 <= curve[0]["delay_median_s"] < 0.5
    assert curve[0]["delay_median_s"] == curve[1]["delay_median_s"]
    assert curve[2]["delay_median_s"] is None


# The trade-off of a Monte-Carlo campaign: two points near each other at high false-alarm
# rates, six stacked at 0 per hour (their labels collided when placed at a fixed offset).
CROWDED = [(0.25, 1250.5, 0.0004), (0.4, 1102.0, 0.0006), (0.6, 79.9, 0.039), (0.8, 0, 0.054),
           (1.0, 0, 0.063), (1.25, 0, 0.072), (1.6, 0, 0.085), (2.5, 0, 0.108), (4.0, 0, 0.137)]


def _crowded_curve() -> list[dict]:
    return [{"threshold_scale": k, "threshold": 5.0 * k, "runs_replayed": 9, "faults": 10,
             "detected": 10, "detected_at_onset": 2 if k < 0.5 else 0, "missed": 0,
             "delay_median_s": d, "false_alarms": 0, "fault_free_h": 1.0,
             "false_alarm_rate_per_h": fa} for k, fa, d in CROWDED]


def test_tradeoff_plot_labels_every_multiplier_without_collisions():
    fig = report.figure_tradeoff(_crowded_curve(), 5.0)
    curve_ax, bars = fig.axes
    labels = [t.get_text() for t in curve_ax.texts]
    assert labels == [f"k = {k:g}" for k, _, _ in CROWDED]
    texts = drawn_texts(fig)
    assert_inside_figure(fig, texts)
    assert_no_overlaps(texts)
    assert "k = h / h_cal" in bars.get_xlabel()
    assert "h = k · h_cal" in curve_ax.get_title() and "5" in curve_ax.get_title()
    stacked = [[p.get_height() for p in c] for c in bars.containers]
    assert stacked[1] == [2, 2, 0, 0, 0, 0, 0, 0, 0]                    # in alarm at onset


def test_campaign_plots_have_units_and_no_clipped_or_colliding_text(campaign, records):
    curve = _crowded_curve()
    figs = [report.figure_delay_vs_size(campaign, records),
            report.figure_compensation(report._rms_ratios(records)),
            report.figure_tradeoff(curve, 5.0)]
    for fig in figs:
        assert_axes_labelled(fig)
        texts = drawn_texts(fig)
        assert_inside_figure(fig, texts)
        assert_no_overlaps(texts)
        assert_symbols(texts)
    assert figs[1].axes[0].get_xlabel().startswith("Γ")
    for fig in figs:
        plotting.pyplot().close(fig)


def test_report_writes_each_plot_twice_and_explains_it(campaign, records, tmp_path):
    _write_traces(campaign, tmp_path)
    path = report.write_report(campaign, records, tmp_path, Console(file=io.StringIO()))
    for stem in ("delay_vs_size", "compensation_vs_gamma", "tradeoff_thresholds"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 0
        assert (tmp_path / f"{stem}.svg").stat().st_size > 0
    text = path.read_text()
    assert "| of them at onset |" in text
    assert "b: 0.064, c: at onset" in text and "d: missed" in text
    assert "threshold multiplier k scales the calibrated threshold" in text
    assert f"h_cal = {_h_cal(campaign):.4g}" in text
    assert "[tradeoff_thresholds.svg](tradeoff_thresholds.svg)" in text
    assert "in alarm at onset" in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {r["variant"]: r["detected_at_onset"] for r in summary} == {"none": 1, "gamma_10": 1}
