"""Offline screening of a campaign: every run through the batch engine, scored like a live run.

``gcs-service campaign FILE --out DIR --screen``

* Every run on the ideal link (a campaign without a link dimension, or a link setting without
  delay and netem) is simulated by the batch engine
  (:func:`gcs_service.sim.simulate.simulate`, vectorized, no sockets), grouped by duration,
  Γ and disturbance scale, a bounded number of scenarios at a time. Its alarms come from the
  detector's own hysteresis (:class:`gcs_service.core.detector.Hysteresis`), run over all
  the scenarios and all the thresholds of the trade-off at once (:func:`alarm_events_batch`,
  held equal to the live detector by a property test), with the replay's rule: the samples
  after ``warmup_s``, as for the trade-off of a live campaign. Each run is then scored by the
  live runs' own :func:`~gcs_service.campaigns.scoring.score_run`.
* Runs on any other link always run live and are never screened: the batch engine has no
  link model. A run with the predictor off on the ideal link is screened as with it on
  (without delay the predictor changes nothing, ``tests/unit/test_link_in_the_loop.py``).
* Then a stratified sample, plus every scenario near a decision boundary (a missed detection,
  a false alarm, or among the worst RMS errors), runs live (:func:`select_live`), and the
  report compares screened and live scores on them (:func:`agreement`).

Invariants: screening is a pure function of the campaign (seeded noise, deterministic
engine), so it is recomputed, not resumed; its records have the live records' form
(``engine: "screen"``). The live runs go to ``results.jsonl`` as in any campaign.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import TableReader, read_toml
from gcs_service.campaigns.spec import (
    Campaign,
    CampaignScenario,
    Run,
    fault_free_seconds,
    record_base,
)
from gcs_service.core.detector import Hysteresis

FloatArray = NDArray[np.float64]

SCREEN = "screen.jsonl"

#: Threshold multipliers k of the trade-off curve (h = k · h_cal), as the live report's.
SCALES = (0.25, 0.4, 0.6, 0.8, 1.0, 1.25, 1.6, 2.5, 4.0)


@dataclass(frozen=True)
class ScreenSettings:
    """The ``[screen]`` table of a campaign file."""

    live: int = 20
    """Scenarios run live in all: the near-boundary ones, then a stratified sample up to this
    count (every near-boundary and link scenario runs live even beyond it)."""
    seed: int = 0
    """Seed of the stratified sample."""
    worst_rms: int = 5
    """The scenarios with the largest RMS error in a fault window (FTC runs) that count as
    near a boundary."""
    tolerance: float = 0.05
    """Largest relative difference |screened − live| / live of a fault window's RMS error
    that counts as agreement."""
    delay_tolerance_s: float = 0.02
    """Largest difference of a detection delay that counts as agreement (s)."""
    batch: int = 1000
    """Scenarios simulated at once (memory: about 60 kB per scenario and 10 s)."""


def screen_settings(campaign: Campaign) -> ScreenSettings:
    """The campaign file's ``[screen]`` table (defaults without one); a bad value raises a
    ConfigError naming the file and the key."""
    data = read_toml(campaign.source)
    if "screen" not in data:
        return ScreenSettings()
    r = TableReader(data, campaign.source).table("screen")
    d = ScreenSettings()
    return ScreenSettings(
        live=r.integer("live", d.live, lo=0), seed=r.integer("seed", d.seed, lo=0),
        worst_rms=r.integer("worst_rms", d.worst_rms, lo=0),
        tolerance=r.number("tolerance", d.tolerance, lo=0.0, lo_open=True),
        delay_tolerance_s=r.number("delay_tolerance_s", d.delay_tolerance_s, lo=0.0),
        batch=r.integer("batch", d.batch, lo=1))


def has_link(scenario: CampaignScenario) -> bool:
    """Whether a scenario has a run on a link other than the ideal one (a delay or a netem
    shim): the batch engine has no link model, so those runs always run live."""
    return any(not link.ideal for link in scenario.links)


# ---------------------------------------------------------------------- vectorized hysteresis


def alarm_events_batch(stat: FloatArray, t_s: FloatArray, thresholds: Sequence[float],
                       clear_ratio: float, raise_hold: int, clear_hold: int, warmup_s: float,
                       chunk: int = 512) -> list[list[list[tuple[str, float]]]]:
    """Raise/clear events of the detector's hysteresis for N traces and H thresholds at once.

    ``stat`` (T, N) is the statistic of N runs at the sample times ``t_s`` (T,), all finite.
    The rule is :class:`~gcs_service.core.detector.Hysteresis` on the N·H columns side by
    side, over the samples at or after ``warmup_s``, in chunks of ``chunk`` samples (its run
    lengths carry over): the events of :func:`gcs_service.campaigns.replay.alarm_times` for
    each trace and threshold. Returns ``events[n][i]``, ``[("raise" | "clear", t_s), ...]``.
    """
    stat = np.asarray(stat, float)
    N = stat.shape[1]
    h = np.asarray(thresholds, float)
    H = h.size
    rows = np.flatnonzero(np.asarray(t_s) >= warmup_s)
    level = np.tile(h, N)                                  # column n·H + i: run n, threshold i
    hyst = Hysteresis(level, clear_ratio * level, raise_hold, clear_hold, N * H)
    prev = np.zeros(N * H, dtype=bool)
    cols, times, kinds = [], [], []
    for c0 in range(0, rows.size, chunk):
        rr = rows[c0:c0 + chunk]
        s = np.repeat(stat[rr], H, axis=1)
        if not np.isfinite(s).all():
            raise ValueError("alarm_events_batch: the statistic has non-finite samples")
        alarm = np.empty(s.shape, dtype=bool)
        hyst.run(s, alarm)
        changed = alarm.copy()
        changed[0] ^= prev
        changed[1:] ^= alarm[:-1]
        r_idx, c_idx = np.nonzero(changed)
        cols.append(c_idx)
        times.append(np.asarray(t_s)[rr[r_idx]])
        kinds.append(alarm[r_idx, c_idx])
        prev = alarm[-1].copy()
    out: list[list[list[tuple[str, float]]]] = [[[] for _ in range(H)] for _ in range(N)]
    if cols:
        col = np.concatenate(cols)
        order = np.argsort(col, kind="stable")           # by column, in time order within one
        for c, t, up in zip(col[order].tolist(), np.concatenate(times)[order].tolist(),
                            np.concatenate(kinds)[order].tolist()):
            out[c // H][c % H].append(("raise" if up else "clear", float(t)))
    return out


# ---------------------------------------------------------------------- screening


@dataclass
class Screened:
    """The outcome of screening: a record per screened run, the trade-off curve, timings."""

    records: dict[str, dict[str, Any]]
    curve: list[dict[str, Any]]
    threshold: float
    live_only: list[str]
    """Run ids not screened (on a link other than the ideal one): they run live."""
    wall_s: float
    samples: int
    """Scenario-samples simulated."""


def _batch_scenario(cs: CampaignScenario) -> Any:
    """The scenario as the live run has it: its own noise seed, the disturbance scaled."""
    dist = tuple(dataclasses.replace(w, amplitude=w.amplitude * cs.disturbance_scale)
                 for w in cs.scenario.disturbance)
    return dataclasses.replace(cs.scenario, seed=cs.seed, disturbance=dist)


def screen_campaign(campaign: Campaign, settings: ScreenSettings,
                    progress: Callable[[int], None] | None = None,
                    workers: int | None = None) -> Screened:
    """Simulate and score every run of the campaign on the ideal link (:attr:`Run.has_link`).

    ``progress(n)`` is called after each batch with the runs it scored."""
    from ftc_common.model.discrete import reference
    from ftc_common.model.gains import load_gains
    from gcs_service.campaigns.report import curve_point
    from gcs_service.campaigns.scoring import score_run
    from gcs_service.core.detector import DetectorSamples, detector_for
    from gcs_service.sim.simulate import METRIC_FIELDS, simulate

    t0 = time.monotonic()
    cfg = campaign.config
    gains = load_gains(campaign.gains_path, cfg.plant)
    det = detector_for(cfg, gains)
    holds = DetectorSamples.of(det, cfg.rates.dt_s, cfg.plant.p)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    scales = SCALES if det.threshold > 0 else (1.0,)
    # Per group, each scenario once, with its runs that this one simulation stands for.
    groups: dict[tuple[float, float | None, float], dict[str, tuple[CampaignScenario, list[Run]]]
                 ] = {}
    live_only = []
    for run in campaign.runs():
        if run.has_link:
            live_only.append(run.id)
            continue
        cs = run.scenario
        key = (cs.scenario.duration_s, run.gamma, cs.disturbance_scale)
        groups.setdefault(key, {}).setdefault(cs.name, (cs, []))[1].append(run)
    records: dict[str, dict[str, Any]] = {}
    traded: list[tuple[Any, list[list[tuple[str, float]]], float]] = []
    samples = 0
    for (_, gamma, _), by_name in sorted(groups.items(), key=lambda kv: repr(kv[0])):
        members = list(by_name.values())
        for b0 in range(0, len(members), settings.batch):
            part = [cs for cs, _ in members[b0:b0 + settings.batch]]
            res = simulate(cfg.plant, gains, cfg.rates, [_batch_scenario(cs) for cs in part],
                           cfg.ftc, gamma=gamma, enabled=gamma is not None, detector=det,
                           record=METRIC_FIELDS, workers=workers)
            assert res.statistic is not None and res.y is not None and res.u_add is not None
            samples += res.statistic.size
            ks = scales if gamma is not None else (1.0,)
            events = alarm_events_batch(res.statistic, res.t_s,
                                        [det.threshold * k for k in ks], det.clear_ratio,
                                        holds.raise_hold, holds.clear_hold, campaign.warmup_s)
            for n, cs in enumerate(part):
                ev = events[n][ks.index(1.0)]
                alarms = [{"kind": "fault", "event": e, "t_s": t} for e, t in ev]
                free_s = fault_free_seconds(cs.scenario, campaign.settle_s, campaign.warmup_s)
                scores = score_run(cs.scenario, res.t_s, res.y[:, n], r, res.u_add[:, n],
                                   alarms, tolerance=campaign.tolerance,
                                   grace_s=campaign.detection_grace_s,
                                   settle_s=campaign.settle_s, warmup_s=campaign.warmup_s,
                                   fault_free_s=free_s)
                runs = by_name[cs.name][1]
                for run in runs:
                    records[run.id] = {**record_base(run), "status": "ok", "reason": None,
                                       "engine": "screen", "scores": scores,
                                       "samples": int(res.t_s.size), "wall_s": 0.0}
                    if gamma is not None:
                        traded.append((cs.scenario, events[n], free_s))
            if progress is not None:
                progress(sum(len(by_name[cs.name][1]) for cs in part))
    curve = []
    if det.threshold > 0:
        for i, k in enumerate(scales):
            curve.append(curve_point(campaign, k, det.threshold * k,
                                     [(s, ev[i], free) for s, ev, free in traded]))
    return Screened(records, curve, det.threshold, live_only, time.monotonic() - t0, samples)


def write_screened(path: Path, records: Mapping[str, dict[str, Any]]) -> None:
    """All screened records as JSONL, replaced atomically (screening is recomputed)."""
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.writelines(json.dumps(records[rid]) + "\n" for rid in sorted(records))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# ---------------------------------------------------------------------- the live subset


@dataclass(frozen=True)
class Selection:
    scenarios: tuple[str, ...]
    """In campaign order."""
    reasons: dict[str, tuple[str, ...]]
    """Why each runs live: link, missed, false_alarm, worst_rms, sample."""
    link_runs: tuple[str, ...] = ()
    """Runs on a link other than the ideal one (never screened): live whatever the rest."""


def _ftc(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["variant"] != "none" and r["status"] == "ok"]


def select_live(campaign: Campaign, screened: Screened, settings: ScreenSettings) -> Selection:
    """Every run on a link other than the ideal one (``link_runs``; a scenario with no other
    run is selected for ``link``), every near-boundary scenario (a missed detection or a false
    alarm in any screened run, or among the ``worst_rms`` largest fault-window RMS errors of
    the FTC runs), then a stratified sample of the others up to ``settings.live`` in all.

    Strata are (Γ variants, fault kinds) of a scenario; each gets a share of the sample in
    proportion to its size (largest remainders), drawn with ``settings.seed``."""
    by_scen: dict[str, list[dict[str, Any]]] = {}
    for rec in screened.records.values():
        by_scen.setdefault(rec["scenario"], []).append(rec)
    unscreened = {cs.name for cs in campaign.scenarios if cs.name not in by_scen}
    reasons: dict[str, list[str]] = {cs.name: ["link"] for cs in campaign.scenarios
                                     if cs.name in unscreened and has_link(cs)}
    for name, recs in by_scen.items():
        if any(rec["scores"]["missed"] for rec in recs):
            reasons.setdefault(name, []).append("missed")
        if any(rec["scores"]["false_alarms"] for rec in recs):
            reasons.setdefault(name, []).append("false_alarm")
    worst = sorted(((max([f["rms_error"] or 0.0 for f in rec["scores"]["faults"]] or [0.0]),
                     rec["scenario"]) for rec in _ftc(screened.records.values())),
                   reverse=True)
    seen: set[str] = set()
    for _, name in worst:
        if len(seen) >= settings.worst_rms:
            break
        if name not in seen:
            seen.add(name)
            reasons.setdefault(name, []).append("worst_rms")
    quota = max(0, settings.live - len(reasons))
    strata: dict[tuple[Any, ...], list[str]] = {}
    for cs in campaign.scenarios:
        if cs.name not in reasons:
            key = (tuple("none" if g is None else g for g in cs.gammas),
                   tuple(sorted(f.kind for f in cs.scenario.faults)))
            strata.setdefault(key, []).append(cs.name)
    pool = sum(len(v) for v in strata.values())
    if quota and pool:
        quota = min(quota, pool)
        keys = sorted(strata, key=repr)
        exact = [quota * len(strata[k]) / pool for k in keys]
        take = [int(e) for e in exact]
        for j in sorted(range(len(keys)), key=lambda j: (take[j] - exact[j], repr(keys[j])))[
                :quota - sum(take)]:
            take[j] += 1
        rng = np.random.default_rng(settings.seed)
        for k, n in zip(keys, take):
            for i in sorted(rng.choice(len(strata[k]), size=n, replace=False).tolist()):
                reasons[strata[k][i]] = ["sample"]
    order = [cs.name for cs in campaign.scenarios if cs.name in reasons]
    return Selection(tuple(order), {n: tuple(reasons[n]) for n in order},
                     tuple(screened.live_only))


def agreement(screened: Mapping[str, dict[str, Any]], live: Mapping[str, dict[str, Any]],
              settings: ScreenSettings) -> list[dict[str, Any]]:
    """Per live run that finished and was screened: the differences of its scores, and
    whether any exceeds the tolerances (``flagged``, with the reasons)."""
    rows = []
    for rid in sorted(live):
        lv, sc = live[rid], screened.get(rid)
        if sc is None or lv["status"] != "ok":
            continue
        ls, ss = lv["scores"], sc["scores"]
        why = []
        rms_rel, delay_diff = 0.0, 0.0
        for fl, fs in zip(ls["faults"], ss["faults"]):
            if fl["detected"] != fs["detected"]:
                why.append(f"{fl['name']}: {'detected' if fs['detected'] else 'missed'} "
                           f"screened, {'detected' if fl['detected'] else 'missed'} live")
            elif fl["delay_s"] is not None and fs["delay_s"] is not None:
                delay_diff = max(delay_diff, abs(fs["delay_s"] - fl["delay_s"]))
            if fl["rms_error"] and fs["rms_error"] is not None:
                rms_rel = max(rms_rel, abs(fs["rms_error"] - fl["rms_error"]) / fl["rms_error"])
        if delay_diff > settings.delay_tolerance_s:
            why.append(f"delay differs by {delay_diff:.3f} s")
        if rms_rel > settings.tolerance:
            why.append(f"RMS differs by {100 * rms_rel:.1f} %")
        if ss["false_alarms"] != ls["false_alarms"]:
            why.append(f"{ss['false_alarms']} false alarm(s) screened, {ls['false_alarms']} live")
        rows.append({"run": rid, "rms_rel_diff": rms_rel, "delay_diff_s": delay_diff,
                     "false_alarms_screened": ss["false_alarms"],
                     "false_alarms_live": ls["false_alarms"],
                     "flagged": bool(why), "why": why})
    return rows


def live_runs(campaign: Campaign, selection: Selection) -> set[str]:
    """The run ids of the selected scenarios, every variant, and every run on a link other
    than the ideal one."""
    chosen = set(selection.scenarios)
    return {run.id for run in campaign.runs() if run.scenario.name in chosen
            } | set(selection.link_runs)

