"""The link campaign (gcs_service.campaigns.link): its file, its grid, its report and plot."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import GAINS_DIR, VTOL

from ftc_common.errors import ConfigError
from gcs_service.campaigns.link import load_link_campaign, run_link_campaign

SHIPPED = Path(__file__).resolve().parents[2] / "config" / "campaigns" / "link.toml"


def write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "link.toml"
    p.write_text(f'[campaign]\nname = "t"\n[link]\n{body}\n[[link.rates]]\n'
                 f'config = "{VTOL}"\ngains = "{Path(GAINS_DIR) / "synth.toml"}"\n')
    return p


def test_the_shipped_campaign_is_the_documented_grid() -> None:
    camp = load_link_campaign(SHIPPED)
    assert camp.round_trip_ms[0] == 0 and camp.round_trip_ms[-1] == 300
    assert min(camp.loss) == 0 and max(camp.loss) == 0.2 and camp.predictor == (False, True)
    assert len(camp.rates) == 2 and camp.duration_s is None


def test_a_bad_grid_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="link.loss"):
        load_link_campaign(write(tmp_path, "round_trip_ms = [0]\nloss = [1.5]"))


def test_a_small_campaign_reports_the_predictor_and_the_floor(tmp_path: Path) -> None:
    camp = load_link_campaign(write(tmp_path, "round_trip_ms = [0, 100]\nloss = [0.0, 0.2]\n"
                                              "duration_s = 10.0\nseed = 3"))
    report = run_link_campaign(camp, tmp_path / "out", workers=1)
    rows = {(r["round_trip_ms"], r["loss"], r["predictor"]): r for r in report["rows"]}
    assert set(rows) == {(rtt, loss, p) for rtt in (0.0, 100.0) for loss in (0.0, 0.2)
                         for p in (False, True)}
    assert rows[(0.0, 0.0, False)]["ratio"] == {"f2": 1.0}
    plain, pred = rows[(100.0, 0.0, False)], rows[(100.0, 0.0, True)]
    assert pred["ratio"]["f2"] < plain["ratio"]["f2"]
    assert plain["delay_samples"] == 25
    # The floor is the link's, equal for both, and below what the loop without the predictor
    # reaches. The predictor's loop may go below it: its K_c feedback and its slope act after
    # the blind interval, where the lossless loop has neither (docs/mathematics.md).
    assert pred["floor_ratio"] == plain["floor_ratio"]
    assert 1.0 < pred["floor_ratio"]["f2"] < plain["ratio"]["f2"]
    margin = report["rates"][0]["margin"][True]
    assert margin == {"ms": 300.0, "samples": 75, "bounded": False}
    assert (tmp_path / "out" / "link_ratio.png").stat().st_size > 0
    assert (tmp_path / "out" / "link.json").stat().st_size > 0
