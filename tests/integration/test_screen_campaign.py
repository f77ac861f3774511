"""A screened campaign end to end: every run screened by the batch engine, the selected
scenarios run live through real processes, and screened and live scores agreeing within the
campaign's tolerances."""

from __future__ import annotations

import json
from pathlib import Path

from gcs_service import cli

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "vtol.toml"
SYNTH = ROOT / "config" / "gains" / "synth.toml"

CAMPAIGN = f"""
[campaign]
name = "screened"
config = "{CONFIG}"
gains = "{SYNTH}"
duration_s = 6.0
gamma = [10.0]

[[scenario]]
name = "free"
noise_std = [0.001, 0.001, 0.001]

[[scenario]]
name = "bias"
faults = [{{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 3.0, t1_s = 5.0 }}]

[[scenario]]
name = "ramp"
faults = [{{ name = "fc", kind = "ramp", actuator = 0, offset = -0.3, ramp_s = 1.0, t0_s = 2.5, t1_s = 5.5 }}]

[screen]
live = 2
seed = 3
worst_rms = 1
tolerance = 0.02
delay_tolerance_s = 0.008
"""


def test_screened_and_live_scores_agree_on_a_small_campaign(tmp_path: Path, capsys) -> None:
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN)
    out = tmp_path / "out"
    assert cli.main(["campaign", str(path), "--out", str(out), "--screen"]) == 0
    screened = [json.loads(x) for x in (out / "screen.jsonl").read_text().splitlines()]
    assert len(screened) == 6 and all(r["status"] == "ok" for r in screened)
    live = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(live) == 4 and all(r["status"] == "ok" for r in live)     # 2 scenarios live
    assert len({r["scenario"] for r in live}) == 2
    rows = json.loads((out / "agreement.json").read_text())
    assert {r["run"] for r in rows} == {r["run"] for r in live}
    # Within the tolerances: detection outcomes, false alarms, delays (2 samples) and the
    # windows' RMS errors (2 %) of the live runs are the screened ones.
    assert not any(r["flagged"] for r in rows), rows
    by_run = {r["run"]: r for r in screened}
    faults = [f for r in live for f in r["scores"]["faults"]]
    assert faults and all(f["detected"] for f in faults)
    for r in live:
        for fl, fs in zip(r["scores"]["faults"], by_run[r["run"]]["scores"]["faults"]):
            assert abs(fl["delay_s"] - fs["delay_s"]) <= 0.008
    report = (out / "report.md").read_text()
    assert "## Screened against live" in report and "flagged: 0" in report
    assert (out / "tradeoff_thresholds.png").exists()
    # Resumed: nothing is run again, the same report numbers.
    assert cli.main(["campaign", str(path), "--out", str(out), "--screen"]) == 0
    again = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [r["run"] for r in again] == [r["run"] for r in live]
    assert "resuming: 4 of 4" in capsys.readouterr().out
