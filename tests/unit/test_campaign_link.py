"""The link dimension of a campaign file: parsing and one-line errors, run ids (unchanged
without the new keys, so that existing results resume), the jobs' live settings, and the
screening, which never screens a run on a link other than the ideal one."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import pytest

from ftc_common.errors import ConfigError
from gcs_service.campaigns.runner import _fingerprint, jobs_for
from gcs_service.campaigns.screen import (
    ScreenSettings,
    has_link,
    live_runs,
    screen_campaign,
    select_live,
)
from gcs_service.campaigns.spec import (
    LinkSetting,
    as_mapping,
    load_campaign,
    record_base,
)

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "vtol.toml"
SYNTH = ROOT / "config" / "gains" / "synth.toml"

SCENARIOS = """
[[scenario]]
name = "bias"
faults = [{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 2.0, t1_s = 4.0 }]

[[scenario]]
name = "free"
"""

LINKS = """link = [
  { name = "ideal" },
  { name = "rtt40", corr_delay_n = 10, wdog_ms = 1000 },
  { name = "lossy", netem = "loss=0.1,delay=20ms,jitter=10ms" },
]
"""


def write(tmp: Path, campaign: str = "", body: str = SCENARIOS) -> Path:
    path = tmp / "c.toml"
    path.write_text(
        f'[campaign]\nname = "t"\nconfig = "{CONFIG}"\ngains = "{SYNTH}"\n'
        f"duration_s = 6.0\ngamma = [1.0, 10.0]\n{campaign}{body}"
    )
    return path


def test_without_link_keys_run_ids_records_and_fingerprint_are_unchanged(
    tmp_path: Path,
) -> None:
    """No ``link`` and no ``predictor`` (or ``predictor = true``): the run ids, the records'
    variants and the fingerprint of campaign.json are the ones of files written before the
    link dimension existed, so that their results.jsonl still resume."""
    for extra in ("", "predictor = true\n", "predictor = [true]\n"):
        camp = load_campaign(write(tmp_path, extra))
        ids = [r.id for r in camp.runs()]
        assert ids == [
            "bias/none",
            "bias/gamma_1",
            "bias/gamma_10",
            "free/none",
            "free/gamma_1",
            "free/gamma_10",
        ]
        assert all(
            r.link is None and r.predictor and not r.has_link for r in camp.runs()
        )
        # The fingerprint as it was computed before: scenarios and Γ only.
        doc = [as_mapping(s) | {"gammas": list(s.gammas)} for s in camp.scenarios]
        old = hashlib.sha256(
            json.dumps(
                {
                    "config": camp.config_path,
                    "gains": camp.gains_path,
                    "scenarios": doc,
                },
                sort_keys=True,
            ).encode()
        ).hexdigest()[:16]
        assert _fingerprint(camp) == old
        rec = record_base(camp.runs()[2])
        assert (
            "link" not in rec and rec["variant"] == "gamma_10" and rec["run"] == ids[2]
        )
        jobs = jobs_for(camp, tmp_path / "out", done=["bias/none"])
        assert [j.run for j in jobs] == ids[1:]
        assert all(j.link is None and j.predictor for j in jobs)


def test_a_link_dimension_is_crossed_with_the_scenarios_and_gammas(
    tmp_path: Path,
) -> None:
    camp = load_campaign(write(tmp_path, LINKS + "predictor = [true, false]\n"))
    ideal, rtt, lossy = camp.scenarios[0].links
    assert ideal == LinkSetting("ideal") and ideal.ideal and not ideal.realtime
    assert ideal.params == ()
    assert (
        rtt == LinkSetting("rtt40", corr_delay_n=10, wdog_ms=1000.0) and not rtt.ideal
    )
    assert rtt.params == (("SIM_CORR_DELAY_N", 10.0), ("SIM_WDOG_MS", 1000.0))
    assert (
        not rtt.realtime and lossy.realtime and lossy.params == () and not lossy.ideal
    )
    runs = camp.runs()
    # 2 scenarios x 3 links x (no FTC + 2 Γ x 2 predictor settings)
    assert len(runs) == 2 * 3 * 5
    assert [r.id for r in runs[:5]] == [
        "bias/ideal/none",
        "bias/ideal/gamma_1",
        "bias/ideal/gamma_1_no_predictor",
        "bias/ideal/gamma_10",
        "bias/ideal/gamma_10_no_predictor",
    ]
    assert len({r.id for r in runs}) == len(runs)
    assert "bias/rtt40/gamma_10_no_predictor" in {r.id for r in runs}
    assert [r.has_link for r in runs[:15]] == [False] * 5 + [True] * 10
    # The jobs carry the link to the live run: netem runs in real time, the delay in lockstep.
    jobs = {j.run: j for j in jobs_for(camp, tmp_path / "out", done=())}
    j = jobs["free/rtt40/gamma_10_no_predictor"]
    assert j.link == rtt and j.predictor is False and j.gamma == 10.0
    assert j.out_dir.endswith("runs/free/rtt40/gamma_10_no_predictor")
    rec = record_base(next(r for r in runs if r.id == "free/lossy/gamma_1"))
    assert rec["link"] == {
        "name": "lossy",
        "corr_delay_n": 0,
        "netem": "loss=0.1,delay=20ms,jitter=10ms",
        "wdog_ms": None,
        "realtime": True,
    }
    assert rec["predictor"] is True and rec["variant"] == "gamma_1"
    # The link dimension is part of the fingerprint: its results are another campaign's.
    assert _fingerprint(camp) != _fingerprint(load_campaign(write(tmp_path, "")))


def test_a_scenario_or_grid_overrides_the_campaigns_link(tmp_path: Path) -> None:
    body = """
[[scenario]]
name = "bias"
link = [{ name = "rtt40", corr_delay_n = 10 }]
predictor = false
faults = [{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 2.0 }]

[grid]
name = "g{offset}"
kind = "bias"
actuator = 1
offset = [0.1, 0.2]
t0_s = 2.0
link = [{ name = "ideal" }, { name = "d5", corr_delay_n = 5 }]
"""
    camp = load_campaign(write(tmp_path, 'link = [{ name = "ideal" }]\n', body))
    ids = [r.id for r in camp.runs()]
    assert ids[:3] == [
        "bias/rtt40/none",
        "bias/rtt40/gamma_1_no_predictor",
        "bias/rtt40/gamma_10_no_predictor",
    ]
    # The grid's link list is a variant of each of its scenarios, not a grid dimension.
    assert [s.name for s in camp.scenarios] == ["bias", "g0.1", "g0.2"]
    assert (
        "g0.2/d5/gamma_10" in ids and "g0.1/ideal/none" in ids and len(ids) == 3 + 2 * 6
    )


@pytest.mark.parametrize(
    "campaign, key, fragment",
    [
        ('link = "ideal"\n', "campaign.link", "array of tables"),
        ("link = []\n", "campaign.link", "non-empty"),
        ("link = [{ corr_delay_n = 3 }]\n", "campaign.link[0].name", "missing"),
        ('link = [{ name = "a/b" }]\n', "campaign.link[0].name", "letters"),
        ('link = [{ name = "none" }]\n', "campaign.link[0].name", "not 'none'"),
        (
            'link = [{ name = "x" }, { name = "x" }]\n',
            "campaign.link[1].name",
            "used twice",
        ),
        (
            'link = [{ name = "x", delay_ms = 3 }]\n',
            "campaign.link[0].delay_ms",
            "no such key",
        ),
        (
            'link = [{ name = "x", corr_delay_n = -1 }]\n',
            "campaign.link[0].corr_delay_n",
            "[0, 2500]",
        ),
        (
            'link = [{ name = "x", corr_delay_n = 2.5 }]\n',
            "campaign.link[0].corr_delay_n",
            "an integer",
        ),
        (
            'link = [{ name = "x", netem = "loss=2" }]\n',
            "campaign.link[0].netem",
            "loss",
        ),
        (
            'link = [{ name = "x", netem = "delay=5ms,seed=3" }]\n',
            "campaign.link[0].netem",
            "without seed",
        ),
        (
            'link = [{ name = "x", netem = "delay=5ms", corr_delay_n = 2 }]\n',
            "campaign.link[0].corr_delay_n",
            "real time",
        ),
        (
            'link = [{ name = "x", wdog_ms = 0 }]\n',
            "campaign.link[0].wdog_ms",
            ">= 1.0",
        ),
        ("predictor = [1]\n", "campaign.predictor", "true, false"),
        ("predictor = [true, true]\n", "campaign.predictor", "distinct"),
        ("predictor = []\n", "campaign.predictor", "true, false"),
    ],
)
def test_a_bad_link_dimension_is_one_line_naming_file_and_key(
    tmp_path: Path, campaign: str, key: str, fragment: str
) -> None:
    path = write(tmp_path, campaign)
    with pytest.raises(ConfigError) as exc:
        load_campaign(path)
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"{path}: key '{key}'"), text
    assert fragment in text, text


def test_a_bad_link_in_a_scenario_names_the_scenario(tmp_path: Path) -> None:
    body = '[[scenario]]\nname = "s"\nlink = [{ name = "x", corr_delay_n = "3" }]\n'
    with pytest.raises(
        ConfigError, match=r"key 'scenario\[0\]\.s\.link\[0\]\.corr_delay_n'"
    ):
        load_campaign(write(tmp_path, "", body))


def test_delayed_runs_run_live_and_are_never_screened(tmp_path: Path) -> None:
    """One ideal and one delayed link: the ideal runs are screened (the batch engine has the
    ideal link), every delayed run is in the live set and none is among the screened records,
    whatever the sample; a scenario with the delayed link only is selected for ``link``."""
    body = (
        SCENARIOS
        + """
[[scenario]]
name = "late"
link = [{ name = "rtt40", corr_delay_n = 10, wdog_ms = 1000 }]
faults = [{ name = "fl", kind = "bias", actuator = 0, offset = 0.3, t0_s = 2.0 }]
"""
    )
    links = 'link = [{ name = "ideal" }, { name = "rtt40", corr_delay_n = 10, wdog_ms = 1000 }]\n'
    camp = load_campaign(write(tmp_path, links, body))
    assert [has_link(s) for s in camp.scenarios] == [True, True, True]
    ideal = dataclasses.replace(camp.scenarios[0], links=(LinkSetting("ideal"),))
    assert not has_link(ideal)
    runs = camp.runs()
    delayed = {r.id for r in runs if r.link is not None and r.link.name == "rtt40"}
    assert len(delayed) == 3 * 3 and all(r.has_link == (r.id in delayed) for r in runs)
    settings = ScreenSettings(live=0, worst_rms=0)
    scr = screen_campaign(camp, settings)
    assert set(scr.records) == {r.id for r in runs} - delayed
    assert set(scr.live_only) == delayed
    assert not delayed & set(scr.records)
    assert all(
        rec["link"]["name"] == "ideal" and rec["engine"] == "screen"
        for rec in scr.records.values()
    )
    sel = select_live(camp, scr, settings)
    assert sel.reasons.get("late") == ("link",)
    live = live_runs(camp, sel)
    assert delayed <= live
    # Nothing else was chosen (no sample, no boundary case): the ideal runs stay screened.
    boundary = {n for n, why in sel.reasons.items() if why != ("link",)}
    assert (
        live - delayed == {r.id for r in runs if r.scenario.name in boundary} - delayed
    )


def _record(link: str, variant: str, rms: float) -> dict:
    return {
        "run": f"s/{link}/{variant}",
        "scenario": "s",
        "variant": variant,
        "gamma": None if variant == "none" else 10.0,
        "status": "ok",
        "link": {
            "name": link,
            "corr_delay_n": 25 if link == "late" else 0,
            "netem": None,
            "wdog_ms": None,
            "realtime": False,
        },
        "link_measured": {"delay_ms": 100.0 if link == "late" else 0.0},
        "scores": {
            "faults": [{"delay_s": 0.05, "rms_error": rms, "recovery_s": None}],
            "fault_free_s": 1.0,
            "false_alarms": 0,
            "peak_abs_u_add": [0.1, 0.5],
        },
    }


def test_an_ftc_run_is_compared_with_the_no_ftc_run_on_its_own_link() -> None:
    """Per link, the RMS ratio is to the no-FTC run of the same scenario on the same link;
    over all links, the median of those ratios."""
    from gcs_service.campaigns.report import summarize, summarize_links

    recs = [
        _record("ideal", "none", 0.4),
        _record("ideal", "gamma_10", 0.02),
        _record("late", "none", 0.5),
        _record("late", "gamma_10", 0.1),
    ]
    records = {r["run"]: r for r in recs}
    rows = {(r["link"], r["variant"]): r for r in summarize_links(records)}
    assert rows[("ideal", "gamma_10")]["rms_ratio_vs_no_ftc_median"] == pytest.approx(
        0.05
    )
    assert rows[("late", "gamma_10")]["rms_ratio_vs_no_ftc_median"] == pytest.approx(
        0.2
    )
    assert rows[("late", "none")]["measured_delay_ms_median"] == 100.0
    assert rows[("ideal", "gamma_10")]["corr_delay_n"] == 0
    overall = {r["variant"]: r for r in summarize(records)}
    assert overall["gamma_10"]["rms_ratio_vs_no_ftc_median"] == pytest.approx(0.125)
    # One link setting only: no per-link summary.
    assert summarize_links({k: v for k, v in records.items() if "/ideal/" in k}) == []
