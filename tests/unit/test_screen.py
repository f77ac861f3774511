"""Offline screening: the vectorized hysteresis against the live detector and the replay, the
screened scores against the batch engine's own alarms, the live selection and the
agreement flags."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.errors import ConfigError
from gcs_service.campaigns.replay import alarm_times
from gcs_service.campaigns.screen import (
    ScreenSettings,
    agreement,
    alarm_events_batch,
    has_link,
    live_runs,
    screen_campaign,
    screen_settings,
    select_live,
)
from gcs_service.campaigns.spec import LinkSetting, load_campaign
from gcs_service.core.detector import ResidualDetector

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "vtol.toml"
SYNTH = ROOT / "config" / "gains" / "synth.toml"
LEVELS = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0]


def live_events(q: np.ndarray, t: np.ndarray, h: float, ratio: float, rh: int, ch: int
                ) -> tuple[np.ndarray, list[tuple[str, float]]]:
    """The service's detector (its one-vehicle path) on residuals e = sqrt(q): the statistic
    it computed and its raise/clear events."""
    det = ResidualDetector(np.eye(1), 1, h, clear_ratio=ratio, raise_hold=rh, clear_hold=ch)
    stat, events = [], []
    for k, v in enumerate(q):
        stat.append(float(det.step(np.array([[np.sqrt(v)]]))[0]))
        if det.raised[0] or det.cleared[0]:
            events.append(("raise" if det.raised[0] else "clear", float(t[k])))
    return np.array(stat), events


@settings(max_examples=60, deadline=None, derandomize=True)
@given(q=st.lists(st.lists(st.sampled_from(LEVELS), min_size=3, max_size=3), min_size=1,
                  max_size=120),
       h=st.lists(st.sampled_from([0.0, 1.0, 2.0, 3.0]), min_size=1, max_size=3),
       rh=st.integers(1, 5), ch=st.integers(1, 5), ratio=st.sampled_from([0.25, 0.5, 1.0]),
       warm=st.integers(0, 20), chunk=st.integers(1, 50))
def test_the_vectorized_hysteresis_is_the_live_detector(q: list[list[float]], h: list[float],
                                                        rh: int, ch: int, ratio: float,
                                                        warm: int, chunk: int) -> None:
    """For every trace and threshold side by side, in chunks of any length, after any
    warm-up: the events of the live detector fed the same statistic from the warm-up on, and
    those of the replay's alarm_times (one trace, one threshold at a time)."""
    q_arr = np.asarray(q)
    T, N = q_arr.shape
    t = np.arange(T) * 0.004
    warmup_s = warm * 0.004
    stats = np.stack([live_events(q_arr[:, n], t, 1.0, ratio, rh, ch)[0] for n in range(N)],
                     axis=1)
    got = alarm_events_batch(stats, t, h, ratio, rh, ch, warmup_s, chunk=chunk)
    keep = t >= warmup_s
    for n in range(N):
        for i, hi in enumerate(h):
            stat_live, want = live_events(stats[keep, n], t[keep], hi, ratio, rh, ch)
            # The statistic is the one fed (window 1, e = sqrt(q) rounds back to q or next to it).
            np.testing.assert_array_equal(stat_live, stats[keep, n])
            assert got[n][i] == want
            assert got[n][i] == alarm_times(stats[:, n], t, hi, ratio, rh, ch, warmup_s)


def write(tmp: Path, body: str) -> Path:
    path = tmp / "c.toml"
    path.write_text(f'[campaign]\nname = "t"\nconfig = "{CONFIG}"\ngains = "{SYNTH}"\n'
                    f"duration_s = 6.0\n{body}")
    return path


RANDOM = """
[random]
count = 24
seed = 5
faults_per_scenario = [1, 2]
magnitude = [0.05, 1.0]
onset_s = [2.5, 3.5]
length_s = [1.0, 2.0]
noise_std = [0.0, 0.002]
gamma_choices = [1.0, 10.0]
"""


def test_screened_alarms_are_the_batch_engines_and_scores_are_complete(tmp_path: Path) -> None:
    """With no warm-up the k = 1 events are exactly the changes of the batch engine's own
    alarm trace (its detector runs the same hysteresis); every run is scored."""
    from ftc_common.model.gains import load_gains
    from gcs_service.campaigns.screen import _batch_scenario
    from gcs_service.core.detector import detector_for
    from gcs_service.sim.simulate import simulate

    camp = dataclasses.replace(load_campaign(write(tmp_path, RANDOM)), warmup_s=0.0)
    scr = screen_campaign(camp, ScreenSettings(batch=7))
    assert set(scr.records) == {
        f"{r.scenario.name}/{'none' if r.gamma is None else f'gamma_{r.gamma:g}'}"
        for r in camp.runs()}
    assert all(r["status"] == "ok" and len(r["scores"]["faults"]) ==
               len(r["spec"]["faults"]) for r in scr.records.values())
    cfg = camp.config
    gains = load_gains(camp.gains_path, cfg.plant)
    g10 = [s for s in camp.scenarios if s.gammas[-1] == 10.0]
    res = simulate(cfg.plant, gains, cfg.rates, [_batch_scenario(s) for s in g10], cfg.ftc,
                   gamma=10.0, detector=detector_for(cfg, gains), record=("alarm", "y"))
    assert res.alarm is not None
    raised = 0
    for n, cs in enumerate(g10):
        a = res.alarm[:, n].astype(int)
        ks = np.flatnonzero(np.diff(np.concatenate([[0], a])))
        want = [("raise" if a[k] else "clear", float(res.t_s[k])) for k in ks]
        rec = scr.records[f"{cs.name}/gamma_10"]
        first = [d for d in (f["delay_s"] for f in rec["scores"]["faults"]) if d is not None]
        raised += sum(1 for e, _ in want if e == "raise")
        # The scores were computed from these events: the first raise after each onset.
        for f, fs in zip(rec["scores"]["faults"], cs.scenario.faults):
            after = [t for e, t in want if e == "raise" and fs.t0_s <= t]
            if f["delay_s"] not in (None, 0.0):
                assert f["delay_s"] == after[0] - fs.t0_s
        del first
    assert raised > 0                                     # the check is not vacuous
    k1 = next(c for c in scr.curve if c["threshold_scale"] == 1.0)
    ftc = [r for r in scr.records.values() if r["variant"] != "none"]
    assert k1["runs_replayed"] == len(ftc)
    assert k1["missed"] == sum(r["scores"]["missed"] for r in ftc)
    assert k1["false_alarms"] == sum(r["scores"]["false_alarms"] for r in ftc)


def test_selection_takes_every_boundary_and_link_scenario_then_a_stratified_sample(
        tmp_path: Path) -> None:
    camp = load_campaign(write(tmp_path, RANDOM))
    linked = dataclasses.replace(camp.scenarios[0],
                                 links=(LinkSetting("lossy", netem="delay=50ms"),))
    assert has_link(linked) and not has_link(camp.scenarios[0])
    camp = dataclasses.replace(camp, scenarios=(linked,) + camp.scenarios[1:])
    cfg = ScreenSettings(live=10, seed=3, worst_rms=2)
    scr = screen_campaign(camp, cfg)
    assert scr.live_only == [r.id for r in camp.runs() if r.scenario is linked] and not any(
        r["scenario"] == linked.name for r in scr.records.values())
    # Make two scenarios boundary cases: a missed detection, a false alarm.
    names = [s.name for s in camp.scenarios[1:]]
    scr.records[f"{names[3]}/none"]["scores"]["missed"] = 1
    scr.records[f"{names[5]}/none"]["scores"]["false_alarms"] = 2
    sel = select_live(camp, scr, cfg)
    assert len(sel.scenarios) == 10
    assert sel.reasons[linked.name] == ("link",)
    assert "missed" in sel.reasons[names[3]] and "false_alarm" in sel.reasons[names[5]]
    assert sum("worst_rms" in r for r in sel.reasons.values()) == 2
    sampled = [n for n, r in sel.reasons.items() if r == ("sample",)]
    assert len(sampled) == 10 - sum(r != ("sample",) for r in sel.reasons.values())
    assert select_live(camp, scr, cfg) == sel                   # seeded
    assert live_runs(camp, sel) == {r.id for r in camp.runs()
                                    if r.scenario.name in sel.scenarios}
    # Fewer live slots than boundary scenarios: every boundary scenario still runs live.
    few = select_live(camp, scr, dataclasses.replace(cfg, live=1))
    assert {linked.name, names[3], names[5]} <= set(few.scenarios)
    assert all(r != ("sample",) for r in few.reasons.values())


def _rec(rms: float, delay: float | None, fa: int = 0) -> dict:
    return {"status": "ok", "scores": {"false_alarms": fa, "faults": [
        {"name": "f1", "detected": delay is not None, "delay_s": delay, "rms_error": rms}]}}


def test_agreement_flags_only_what_exceeds_the_tolerances() -> None:
    cfg = ScreenSettings(tolerance=0.05, delay_tolerance_s=0.02)
    live = {"a": _rec(0.100, 0.080), "b": _rec(0.100, 0.080), "c": _rec(0.1, 0.08),
            "d": _rec(0.1, None), "e": _rec(0.1, 0.08, fa=1), "f": _rec(0.1, 0.08)}
    screened = {"a": _rec(0.104, 0.096), "b": _rec(0.106, 0.080), "c": _rec(0.1, 0.104),
                "d": _rec(0.1, 0.5), "e": _rec(0.1, 0.08)}
    rows = {r["run"]: r for r in agreement(screened, live, cfg)}
    assert set(rows) == {"a", "b", "c", "d", "e"}                  # f was not screened
    assert not rows["a"]["flagged"]                                  # 4 %, 16 ms
    assert rows["b"]["flagged"] and "RMS" in rows["b"]["why"][0]     # 6 %
    assert rows["c"]["flagged"] and "delay" in rows["c"]["why"][0]   # 24 ms
    assert rows["d"]["flagged"] and "missed live" in rows["d"]["why"][0]
    assert rows["e"]["flagged"] and "false alarm" in rows["e"]["why"][0]


def test_bad_screen_table_is_refused_naming_the_key(tmp_path: Path) -> None:
    camp = load_campaign(write(tmp_path, RANDOM + "\n[screen]\nlive = -1\n"))
    try:
        screen_settings(camp)
    except ConfigError as exc:
        assert "live" in str(exc) and str(tmp_path) in str(exc)
    else:
        raise AssertionError("a negative [screen] live was accepted")
    camp = load_campaign(write(tmp_path, RANDOM + "\n[screen]\nlive = 3\nseed = 4\n"))
    assert screen_settings(camp) == ScreenSettings(live=3, seed=4)
