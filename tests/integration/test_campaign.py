"""Campaigns: validation before anything starts, end-to-end runs through real processes,
scores against known answers, resumption after a kill, and refused injections."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ftc_common.errors import ConfigError
from gcs_service import cli
from gcs_service.campaigns.runner import run_campaign
from gcs_service.campaigns.spec import load_campaign
from gcs_service.campaigns.replay import alarm_times
from gcs_service.campaigns.scoring import detections, score_run

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")


def write(tmp: Path, body: str, name: str = "c.toml") -> Path:
    path = tmp / name
    head = (f'[campaign]\nname = "t"\nconfig = "{CONFIG}"\ngains = "{SYNTH}"\n'
            "duration_s = 8.0\ngamma = [10.0]\n")
    path.write_text(head + body)
    return path


BIAS = """
[[scenario]]
name = "free"

[[scenario]]
name = "bias"
faults = [{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 3.0, t1_s = 6.0 }]
"""


@pytest.mark.parametrize("body, fragment", [
    ("[[scenario]]\nname = 'x'\nfaults = [{ kind = 'bogus', actuator = 0, t0_s = 1.0 }]\n",
     "kind"),
    ("[[scenario]]\nname = 'x'\nfaults = [{ kind = 'bias', actuator = 0, t0_s = 9.0 }]\n",
     "t0_s"),
    ("[[scenario]]\nname = 'x'\nfaults = [{ kind = 'bias', actuator = 5, t0_s = 1.0 }]\n",
     "actuator"),
    ("[[scenario]]\nname = 'x'\nfaults = [{ kind = 'bias', actuator = 0, t0_s = 1.0 },"
     " { kind = 'ramp', actuator = 0, t0_s = 2.0 }]\n", "FLT1"),
    ("[[scenario]\nname = 'x'\n", "malformed TOML"),
])
def test_bad_campaign_refused_before_anything_starts(tmp_path, capsys, body, fragment):
    path = write(tmp_path, body)
    out = tmp_path / "out"
    code = cli.main(["campaign", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("gcs-service: error:") and "\n" not in err
    assert fragment in err and str(path) in err
    assert not out.exists()                          # nothing started


def test_scores_of_a_known_scenario(tmp_path):
    """Scoring a synthetic run whose answers are known by construction."""
    camp = load_campaign(write(tmp_path, BIAS))
    scen = camp.scenarios[1].scenario
    t = np.arange(0, 8.0 + 1e-9, 0.004)
    r = np.array([0.1, 0.2, 0.3])
    y = np.tile(r, (len(t), 1))
    y[(t >= 3.0) & (t < 3.5)] += 0.2          # 0.5 s outside the band, then recovered
    u = np.zeros((len(t), 2))
    u[t >= 3.0, 1] = -0.5
    alarms = [{"kind": "fault", "event": "raise", "t_s": 3.064},
              {"kind": "fault", "event": "clear", "t_s": 7.0},
              {"kind": "fault", "event": "raise", "t_s": 2.5},   # before onset: false alarm
              {"kind": "fault", "event": "clear", "t_s": 2.7}]
    s = score_run(scen, t, y, r, u, alarms, tolerance=0.05, grace_s=1.0, settle_s=1.5,
                  warmup_s=2.0, fault_free_s=6.0 - 4.5)
    f = s["faults"][0]
    assert f["detected"] and f["delay_s"] == pytest.approx(0.064)
    assert f["recovery_s"] == pytest.approx(0.5)
    window = (t >= 3.0) & (t <= 6.0)
    assert f["rms_error"] == pytest.approx(0.2 * np.sqrt(((t >= 3.0) & (t < 3.5)).sum()
                                                          / window.sum()))
    assert s["false_alarms"] == 1 and s["false_alarm_times_s"] == [2.5]
    assert s["false_alarm_rate_per_h"] == pytest.approx(1 / (1.5 / 3600))
    assert s["peak_abs_u_add"] == [0.0, 0.5]


def test_replay_holds_a_raise_as_the_live_detector_does():
    """With raise_hold > 0 a statistic above the threshold for fewer samples than the hold
    raises nothing, live or replayed; a long enough excursion raises at the hold's end."""
    from gcs_service.core.detector import ResidualDetector
    t = np.arange(0, 4.0, 0.004)
    stat = np.zeros_like(t)
    stat[(t >= 2.5) & (t < 2.508)] = 10.0              # 2 samples above 5
    stat[(t >= 3.0) & (t < 3.2)] = 10.0                # 50 samples above 5
    live = ResidualDetector(np.eye(1), 1, 5.0, clear_ratio=0.5, raise_hold=3, clear_hold=1)
    raised = []
    for k, s in enumerate(stat):
        live.step(np.array([[np.sqrt(s)]]))
        if live.raised[0]:
            raised.append(float(t[k]))
    events = alarm_times(stat, t, 5.0, 0.5, 3, 1, warmup_s=2.0)
    assert [t for kind, t in events if kind == "raise"] == raised == [pytest.approx(3.008)]


def test_replayed_thresholds_are_scored_by_the_live_rules(tmp_path):
    """The threshold trade-off re-scores replayed statistics with ``scoring.detections``, the
    rules of the live scores: an alarm still raised at an onset detects that fault at once."""
    camp = load_campaign(write(tmp_path, BIAS))
    scen = camp.scenarios[1].scenario                 # one bias from t = 3 s
    t = np.arange(0, 8.0 + 1e-9, 0.004)
    stat = np.zeros_like(t)
    stat[(t >= 2.9) & (t < 6.0)] = 10.0               # raised 0.1 s before the onset
    events = alarm_times(stat, t, 5.0, 0.5, 1, 1, camp.warmup_s)
    assert [k for k, _ in events] == ["raise", "clear"]
    delays, false = detections(scen, events, grace_s=1.0, settle_s=1.5, warmup_s=2.0)
    assert false == [pytest.approx(2.9)]              # outside the fault window ...
    assert delays == [0.0]                            # ... and still up at the onset
    late = [("raise", 3.0 + 3.0 + 1.0 + 0.1)]         # after t1 + grace: missed
    assert detections(scen, late, grace_s=1.0, settle_s=1.5, warmup_s=2.0)[0] == [None]


def test_small_campaign_end_to_end(tmp_path):
    """Two scenarios through real processes: the fault-free run has no alarm; the bias run is
    detected within 0.2 s, compensated (u_add -> -f, proved in docs/mathematics.md), and
    without FTC ends with the steady-state error the plant's gain predicts.

    The caller holds a Zenoh session meanwhile, as a tool that monitors while it runs a
    campaign would: its threads must not hang the pool's workers (they are spawned, not
    forked). Each worker pins its runs' lockstep pairs to a CPU of its own."""
    import zenoh

    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import load_gains
    from gcs_service.bus.zenoh_config import ZenohConfig

    camp = load_campaign(write(tmp_path, BIAS))
    out = tmp_path / "out"
    session = zenoh.open(ZenohConfig(listen=(), connect=()).to_zenoh_config())
    try:
        records = run_campaign(camp, out, jobs=2, cpus="auto")
    finally:
        session.close()
    assert set(records) == {"free/none", "free/gamma_10", "bias/none", "bias/gamma_10"}
    assert all(r["status"] == "ok" for r in records.values()), records
    if hasattr(os, "sched_setaffinity"):                # one CPU per worker, for both processes
        assert all(len(r["cpus"]) == 1 for r in records.values())
        assert {r["cpus"][0] for r in records.values()} <= os.sched_getaffinity(0)
    for v in ("none", "gamma_10"):
        free = records[f"free/{v}"]["scores"]
        assert free["false_alarms"] == 0 and free["faults"] == []
        fl = records[f"bias/{v}"]["scores"]["faults"][0]
        assert fl["detected"] and 0.0 < fl["delay_s"] <= 0.2
    ftc = records["bias/gamma_10"]["scores"]
    # u_add's peak on delta_l is the 0.5 bias it cancels, within 16 % of it (overshoot).
    assert ftc["peak_abs_u_add"][1] == pytest.approx(0.5, abs=0.16 * 0.5)
    none = records["bias/none"]["scores"]
    assert ftc["faults"][0]["rms_error"] < 0.1 * none["faults"][0]["rms_error"]
    # Steady state without FTC: y shifts by C (-(A + B Kx)^-1) E f, computed by hand here.
    cfg = load_vehicle_config(CONFIG)
    g = load_gains(SYNTH, cfg.plant)
    P = cfg.plant
    shift = -P.C @ np.linalg.solve(P.A + P.B @ g.Kx, P.E @ np.array([0.0, 0.5]))
    with np.load(out / "runs" / "bias" / "none" / "trace.npz") as z:
        t, y = z["t_s"], z["y"]
    with np.load(out / "runs" / "free" / "none" / "trace.npz") as z:
        y_free = z["y"]
    k = np.searchsorted(t, 5.996)
    assert np.allclose(y[k] - y_free[k], shift, atol=0.02 * np.abs(shift).max())
    # Every score again, from each run's MCAP recording alone (its y, reference, applied
    # u_add and alarms), by the campaign's own rules: equal to the scores of the live run.
    from gcs_service.campaigns.spec import fault_free_seconds
    from gcs_service.viz.replay import read_run

    for rid, record in records.items():
        name, variant = rid.split("/")
        recorded = read_run(out / "runs" / name / variant / "run.mcap")
        scenario = next(s.scenario for s in camp.scenarios if s.name == name)
        again = score_run(scenario, recorded.t_s, recorded.y, recorded.r, recorded.u_add,
                          recorded.alarms, tolerance=camp.tolerance,
                          grace_s=camp.detection_grace_s, settle_s=camp.settle_s,
                          warmup_s=camp.warmup_s,
                          fault_free_s=fault_free_seconds(scenario, camp.settle_s,
                                                          camp.warmup_s))
        assert again == record["scores"], rid
    # Recorded artefacts: standard tlogs and the alarms received on Zenoh.
    run = out / "runs" / "bias" / "gamma_10"
    assert (run / "vehicle.tlog").stat().st_size > 0 and (run / "service.tlog").stat().st_size > 0
    zenoh_alarms = [json.loads(x) for x in (run / "alarms.jsonl").read_text().splitlines()]
    assert [a["event"] for a in zenoh_alarms if a["kind"] == "fault"][:1] == ["raise"]


def test_killed_campaign_resumes_with_every_run_once(tmp_path):
    path = write(tmp_path, BIAS)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gcs_service.cli", "campaign", str(path), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, start_new_session=True,
                            env={**os.environ, "COLUMNS": "200"})
    assert proc.stdout is not None
    for line in proc.stdout:                     # wait for the first finished run
        if ": ok (" in line:
            break
    os.killpg(proc.pid, signal.SIGKILL)          # the campaign and its vehicle/service children
    proc.wait(timeout=30)
    first = [json.loads(x)["run"] for x in (out / "results.jsonl").read_text().splitlines()]
    assert 1 <= len(first) < 4
    # A torn last line, as a crash in the middle of a write would leave.
    with open(out / "results.jsonl", "a") as fh:
        fh.write('{"run": "bias/gam')
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "resuming: " in done.stdout
    runs = []
    for x in (out / "results.jsonl").read_text().splitlines():
        try:
            runs.append(json.loads(x)["run"])
        except json.JSONDecodeError:
            continue
    assert sorted(runs) == sorted({"free/none", "free/gamma_10", "bias/none", "bias/gamma_10"})
    assert runs[:len(first)] == first            # nothing finished was redone


def test_rejected_injections_fail_the_run_and_the_campaign_goes_on(tmp_path):
    body = """
[[scenario]]
name = "denied"
faults = [{ name = "p", kind = "parameter", offset = 0.0, t0_s = 3.0, t1_s = 5.0 }]

[[scenario]]
name = "not_echoed"
faults = [{ name = "p", kind = "parameter", offset = 10.0, t0_s = 3.0, t1_s = 5.0 }]

[[scenario]]
name = "fine"
duration_s = 4.0
"""
    camp = load_campaign(write(tmp_path, body.replace("[[scenario]]",
                                                       "[[scenario]]\ncompare_no_ftc = false")))
    records = run_campaign(camp, tmp_path / "out", jobs=1)
    assert records["denied/gamma_10"]["status"] == "failed"
    assert "DENIED" in records["denied/gamma_10"]["reason"]
    assert records["not_echoed/gamma_10"]["status"] == "failed"
    assert "FLT3_GAIN" in records["not_echoed/gamma_10"]["reason"]
    assert "echoed" in records["not_echoed/gamma_10"]["reason"]
    assert records["fine/gamma_10"]["status"] == "ok"


def test_campaign_refuses_another_campaigns_directory(tmp_path):
    a = load_campaign(write(tmp_path, BIAS, "a.toml"))
    out = tmp_path / "out"
    from gcs_service.campaigns.runner import prepare
    prepare(a, out).close()
    b = load_campaign(write(tmp_path, BIAS.replace("0.5", "0.6"), "b.toml"))
    with pytest.raises(ConfigError, match="another campaign"):
        prepare(b, out)
