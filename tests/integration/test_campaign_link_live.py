"""A campaign with a link dimension through real processes, in lockstep: the delay reaches the
vehicle (SIM_CORR_DELAY_N), the service measures it, the records carry the link, and the
report groups by it."""

from __future__ import annotations

import io
import json
from pathlib import Path

from rich.console import Console

from gcs_service.campaigns.report import write_report
from gcs_service.campaigns.runner import run_campaign
from gcs_service.campaigns.spec import load_campaign

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "vtol.toml"
SYNTH = ROOT / "config" / "gains" / "synth.toml"

CAMPAIGN = f"""
[campaign]
name = "link"
config = "{CONFIG}"
gains = "{SYNTH}"
duration_s = 5.0
gamma = [10.0]
compare_no_ftc = false
warmup_s = 1.0
link = [{{ name = "ideal" }}, {{ name = "rtt40", corr_delay_n = 10, wdog_ms = 1000 }}]

[[scenario]]
name = "bias"
faults = [{{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 2.0 }}]
"""


def test_a_delayed_link_reaches_the_vehicle_and_the_records(tmp_path: Path) -> None:
    """Two lockstep runs of one scenario, on the ideal link and with every correction held
    10 samples (40 ms at 250 Hz) on the vehicle: the service's own estimate of the loop's
    delay is 10 intervals on the delayed link and 0 on the ideal one, the corrections
    differ, and the report has the link in its run table and a per-link
    summary."""
    path = tmp_path / "link.toml"
    path.write_text(CAMPAIGN)
    camp = load_campaign(path)
    out = tmp_path / "out"
    console = Console(file=io.StringIO())
    records = run_campaign(camp, out, jobs=1, console=console, cpus="none")
    assert set(records) == {"bias/ideal/gamma_10", "bias/rtt40/gamma_10"}
    assert all(r["status"] == "ok" for r in records.values()), records
    ideal, late = records["bias/ideal/gamma_10"], records["bias/rtt40/gamma_10"]
    assert ideal["link"] == {
        "name": "ideal",
        "corr_delay_n": 0,
        "netem": None,
        "wdog_ms": None,
        "realtime": False,
    }
    assert late["link"]["corr_delay_n"] == 10 and late["link"]["realtime"] is False
    assert ideal["predictor"] is True and late["predictor"] is True
    # What the service measured: the vehicle held each correction 10 samples.
    assert ideal["link_measured"]["delay_samples"] == 0
    assert late["link_measured"]["delay_samples"] == 10
    assert late["link_measured"]["delay_ms"] == 40.0
    assert late["link_measured"]["vehicle_stale"] == 0  # the 1 s watchdog let them in
    assert late["link_measured"]["predicting"] is True
    # Both compensate the fault. On the delayed link the predictor adds its correction of
    # the displacement (peak |u_add| on the first input measured 0.188 against 0.052), and
    # the error over the fault stays that of the ideal link (0.01997 against 0.02003).
    # Lockstep is deterministic; the margins are for another numpy or BLAS.
    rms_ideal = ideal["scores"]["faults"][0]["rms_error"]
    rms_late = late["scores"]["faults"][0]["rms_error"]
    assert abs(rms_late - rms_ideal) < 0.1 * rms_ideal
    peak_ideal = ideal["scores"]["peak_abs_u_add"][0]
    assert late["scores"]["peak_abs_u_add"][0] > 2.0 * peak_ideal
    # The same records come back from results.jsonl, and resuming runs nothing again.
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert {x["run"]: x["link"]["name"] for x in lines} == {
        "bias/ideal/gamma_10": "ideal",
        "bias/rtt40/gamma_10": "rtt40",
    }
    again = run_campaign(camp, out, jobs=1, console=console, cpus="none")
    assert again == records
    assert len((out / "results.jsonl").read_text().splitlines()) == 2
    report = write_report(camp, records, out, console).read_text()
    assert "## Per link setting" in report
    assert "rtt40: SIM_CORR_DELAY_N = 10, SIM_WDOG_MS = 1000" in report
    assert "| bias/rtt40/gamma_10 | rtt40 | bias +0.5 on delta_l" in report
    rows = json.loads((out / "summary_links.json").read_text())
    assert {(r["link"], r["variant"]): r["measured_delay_ms_median"] for r in rows} == {
        ("ideal", "gamma_10"): 0.0,
        ("rtt40", "gamma_10"): 40.0,
    }
    by_link = {r["link"]: r["rms_fault_windows_mean"] for r in rows}
    assert by_link == {"ideal": rms_ideal, "rtt40": rms_late}
