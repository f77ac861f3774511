"""Configuration and gain files: every bad input is one ConfigError line naming file and key;
the CLI turns it into one ``gcs-service: error:`` line; gain files round-trip exactly."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.model.gains import GainSet, load_gains, write_gains
from gcs_service import cli
from gcs_service.design.certify import certify

ROOT = Path(__file__).resolve().parents[2]
VTOL = ROOT / "config" / "vtol.toml"
BASE_TEXT = VTOL.read_text()
PAPER_TEXT = (ROOT / "config" / "gains" / "paper.toml").read_text()


def edited(text: str, old: str, new: str) -> str:
    """Replace the first occurrence of ``old`` (e.g. the first fault's kind is faults[0])."""
    assert old in text, old
    return text.replace(old, new, 1)


# (case id, old text, new text, key that must be named)
VEHICLE_CASES = [
    ("A_not_square", "-19.2774],\n     [0.0, 0.0, 1.0, 0.0]]", "-19.2774]]", "plant.A"),
    ("A_ragged", "[-9.9477, -0.7476, 0.2632, 5.0337]", "[-9.9477, -0.7476, 0.2632]", "plant.A"),
    ("D_wrong_rows", "D = [[0.15], [0.30], [0.20], [0.0]]", "D = [[0.15], [0.30], [0.20]]",
     "plant.D"),
    ("C_wrong_cols", "C = [[1.0, 0.0, 0.0, 0.0],\n     [0.0, 1.0, 0.0, 0.0],\n     [0.0, 0.0, 0.0, 1.0]]",
     "C = [[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0]]",
     "plant.C"),
    ("C_ragged", "C = [[1.0, 0.0, 0.0, 0.0],", "C = [[1.0, 0.0, 0.0, 0.0, 0.0],", "plant.C"),
    ("E_wrong_shape", "[0.0, 0.0]]\n\n[rates]", "[0.0, 0.0], [0.0, 0.0]]\n\n[rates]", "plant.E"),
    ("x0_wrong_size", "x0 = [0.0, 0.0, 0.0, 0.0]", "x0 = [0.0, 0.0, 0.0]", "scenario.x0"),
    ("A_nan", "A = [[-9.9477,", "A = [[nan,", "plant.A"),
    ("B_inf", "B = [[0.4422,", "B = [[inf,", "plant.B"),
    ("duration_inf", "duration_s = 60.0", "duration_s = inf", "scenario.duration_s"),
    ("limit_neg_inf", "u_add_limit = [3.0, 3.0]", "u_add_limit = [-inf, 3.0]", "ftc.u_add_limit"),
    ("Q_nan", "Q = 0.01", "Q = nan", "synthesis.Q"),
    ("duration_string", "duration_s = 60.0", 'duration_s = "60"', "scenario.duration_s"),
    ("rate_string", "telemetry_rate_hz = 250 ", 'telemetry_rate_hz = "250" ',
     "rates.telemetry_rate_hz"),
    ("seed_string", "seed = 0", 'seed = "0"', "scenario.seed"),
    ("x0_string", "x0 = [0.0, 0.0, 0.0, 0.0]", 'x0 = [0.0, "a", 0.0, 0.0]', "scenario.x0"),
    ("A_word", "A = [[-9.9477,", 'A = [["abc",', "plant.A"),
    ("A_bool", "A = [[-9.9477,", "A = [[true,", "plant.A"),
    ("negative_duration", "duration_s = 60.0", "duration_s = -1.0", "scenario.duration_s"),
    ("zero_duration", "duration_s = 60.0", "duration_s = 0.0", "scenario.duration_s"),
    ("autopilot_not_multiple", "autopilot_rate_hz = 250 ", "autopilot_rate_hz = 300 ",
     "rates.autopilot_rate_hz"),
    ("autopilot_slower", "autopilot_rate_hz = 250 ", "autopilot_rate_hz = 125 ",
     "rates.autopilot_rate_hz"),
    ("substeps_zero", "plant_substeps = 4 ", "plant_substeps = 0 ", "rates.plant_substeps"),
    ("actuator_out_of_range", "actuator = 1\n", "actuator = 2\n", "scenario.faults[1].actuator"),
    ("actuator_negative", "actuator = 0\n", "actuator = -1\n", "scenario.faults[0].actuator"),
    ("onset_past_duration", "t0_s = 45.0\nt1_s = 60.0", "t0_s = 70.0\nt1_s = 80.0",
     "scenario.faults[0].t0_s"),
    ("end_before_onset", "t0_s = 8.0\nt1_s = 20.0", "t0_s = 8.0\nt1_s = 5.0",
     "scenario.faults[1].t1_s"),
    ("unknown_fault_kind", 'kind = "sinusoid"', 'kind = "explode"', "scenario.faults[0].kind"),
    ("negative_noise", "sensor_noise_std = [0.0, 0.0, 0.0]", "sensor_noise_std = [0.0, -0.1, 0.0]",
     "scenario.sensor_noise_std"),
    ("gamma_below_one", "gammas = [1.0, 10.0]", "gammas = [0.5, 10.0]", "ftc.gammas"),
    ("clear_ratio_above_one", "clear_ratio = 0.5 ", "clear_ratio = 2.0 ", "detector.clear_ratio"),
    ("kx_profile_unknown", 'kx_profile = "region"', 'kx_profile = "magic"', "synthesis.kx_profile"),
    ("R_not_positive", "R = 10.0", "R = -1.0", "synthesis.R"),
    ("plant_missing", "[plant]", "[plant_typo]", "plant"),
]


def check_one_line(exc: ConfigError, path: Path, key: str | None) -> str:
    msg = str(exc)
    assert "\n" not in msg and "\r" not in msg, msg
    assert str(path) in msg, msg
    if key is not None:
        assert f"'{key}'" in msg, msg
    return msg


@pytest.mark.parametrize("case,old,new,key", VEHICLE_CASES, ids=[c[0] for c in VEHICLE_CASES])
def test_bad_vehicle_config(tmp_path: Path, case: str, old: str, new: str, key: str) -> None:
    path = tmp_path / f"{case}.toml"
    path.write_text(edited(BASE_TEXT, old, new))
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    check_one_line(info.value, path, key)


def test_malformed_toml(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text(BASE_TEXT + "\n[plant\nA = \n")
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    assert "malformed TOML" in check_one_line(info.value, path, None)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    assert "not found" in check_one_line(info.value, path, None)


def test_unmodified_config_loads(cfg: VehicleConfig) -> None:
    assert cfg.plant.A.shape == (4, 4) and cfg.plant.B.shape == (4, 2)
    assert [f.name for f in cfg.scenario.faults] == ["f1", "f2", "f3"]
    assert cfg.scenario.faults[2].kind == "parameter" and cfg.scenario.faults[2].actuator == -1
    np.testing.assert_array_equal(cfg.synthesis.Q, 0.01 * np.eye(4))
    assert cfg.rates.dt_s == pytest.approx(0.004)


def test_numeric_string_in_a_matrix_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "strmat.toml"
    path.write_text(edited(BASE_TEXT, "B = [[0.4422,", 'B = [["0.4422",'))
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    check_one_line(info.value, path, "plant.B")


def test_onset_past_duration_without_end_names_t0(tmp_path: Path) -> None:
    path = tmp_path / "onset.toml"
    path.write_text(edited(BASE_TEXT, "t0_s = 45.0\nt1_s = 60.0", "t0_s = 70.0"))
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    check_one_line(info.value, path, "scenario.faults[0].t0_s")


# ----------------------------------------------------------------------------- gain files


GAIN_CASES = [
    ("L_wrong_shape", "L = [[0.6559, 0.0294, -0.1451], ", "L = [[0.6559, 0.0294], ", "gains.L"),
    ("Kx_nan", "Kx = [[-7.5581,", "Kx = [[nan,", "gains.Kx"),
    ("K_string", "K = [[4.869,", 'K = [["x",', "gains.K"),
    ("autopilot_unknown", 'autopilot = "continuous"', 'autopilot = "hybrid"', "gains.autopilot"),
    ("no_gains_table", "[gains]", "[gainz]", "gains"),
]


@pytest.mark.parametrize("case,old,new,key", GAIN_CASES, ids=[c[0] for c in GAIN_CASES])
def test_bad_gain_file(tmp_path: Path, cfg: VehicleConfig, case: str, old: str, new: str,
                       key: str) -> None:
    path = tmp_path / f"{case}.toml"
    path.write_text(edited(PAPER_TEXT, old, new))
    with pytest.raises(ConfigError) as info:
        load_gains(path, cfg.plant)
    check_one_line(info.value, path, key)


def test_write_then_load_round_trips_exactly(tmp_path: Path, cfg: VehicleConfig,
                                             synth: GainSet) -> None:
    assert synth.certificate is not None and synth.detector is not None
    out = tmp_path / "sub" / "g.toml"
    write_gains(out, synth, "line one\nline two")
    back = load_gains(out, cfg.plant)
    for name in ("L", "Kx", "Kr", "K"):
        np.testing.assert_array_equal(getattr(back, name), getattr(synth, name))
    assert (back.name, back.autopilot) == (synth.name, synth.autopilot)
    assert back.certificate == synth.certificate
    assert back.detector == synth.detector
    text = out.read_text()
    assert text.startswith("# line one\n# line two\n")
    assert [p.name for p in out.parent.iterdir()] == ["g.toml"]     # no temp file left behind


def test_round_trip_of_a_fresh_certificate(tmp_path: Path, cfg: VehicleConfig) -> None:
    paper = load_gains(ROOT / "config" / "gains" / "paper.toml", cfg.plant)
    rng = np.random.default_rng(0)
    cert = certify(paper, cfg)
    g = dataclasses.replace(paper, name="odd", certificate=cert,
                            L=paper.L + rng.normal(scale=1e-7, size=paper.L.shape) / 3.0)
    out = tmp_path / "odd.toml"
    write_gains(out, g)
    back = load_gains(out, cfg.plant)
    np.testing.assert_array_equal(back.L, g.L)          # repr() of floats is exact
    assert back.certificate == cert
    assert back.detector == paper.detector


# ----------------------------------------------------------------------------- CLI


def run_cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = cli.main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("case", ["negative_duration", "unknown_fault_kind", "A_nan"])
def test_cli_synth_with_bad_config_prints_one_line(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str],
                                                   case: str) -> None:
    _, old, new, key = next(c for c in VEHICLE_CASES if c[0] == case)
    bad = tmp_path / "bad.toml"
    bad.write_text(edited(BASE_TEXT, old, new))
    out = tmp_path / "x.toml"
    code, stdout, stderr = run_cli(capsys, ["synth", "--config", str(bad), "--out", str(out)])
    assert code == 2
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("gcs-service: error:")
    assert str(bad) in lines[0] and f"'{key}'" in lines[0]
    assert "Traceback" not in stderr and stdout == ""
    assert not out.exists()


def test_cli_synth_with_infeasible_lmi_prints_one_line(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "qr.toml"
    bad.write_text(edited(edited(BASE_TEXT, "Q = 0.01", "Q = 1.0"), "R = 10.0", "R = 1.0"))
    out = tmp_path / "x.toml"
    code, _, stderr = run_cli(capsys, ["synth", "--config", str(bad), "--out", str(out)])
    assert code == 2
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs-service: error:")
    assert "(10)" in lines[0] and "infeasible" in lines[0]
    assert not out.exists()


def test_cli_missing_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = run_cli(capsys, ["synth", "--config", str(tmp_path / "none.toml"),
                                       "--out", str(tmp_path / "x.toml")])
    assert code == 2
    assert stderr.count("\n") == 1 and stderr.startswith("gcs-service: error:")
