"""Gains designed for the sampled loop: the discrete-time synthesis profile at 250 and 50 Hz,
its certificate (the bounded-real bound re-checked on a frequency grid), the shipped gain
sets, and the ``extends`` chain of the configurations that select it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ftc_common.config import VehicleConfig, load_vehicle_config
from ftc_common.errors import ConfigError
from ftc_common.model.discrete import zoh
from ftc_common.model.gains import GainSet, load_gains
from gcs_service.design import synthesis as syn
from gcs_service.design.certify import certify, peak_gain, synthesize
from gcs_service.paper import figures as report
from gcs_service.paper.reproduce import run_variants
from support import CONFIG_DIR, GAINS_DIR
from tolerance import assert_close

DISCRETE = CONFIG_DIR / "vtol_discrete.toml"
FIFTY = CONFIG_DIR / "vtol_50hz.toml"


@pytest.fixture(scope="module")
def cfg250() -> VehicleConfig:
    return load_vehicle_config(DISCRETE)


@pytest.fixture(scope="module")
def cfg50() -> VehicleConfig:
    return load_vehicle_config(FIFTY)


@pytest.fixture(scope="module")
def designed(cfg250: VehicleConfig) -> GainSet:
    return synthesize(cfg250, name="discrete")[0]


def gamma10_rms(cfg: VehicleConfig, gains: GainSet) -> dict[str, float]:
    traces, _ = run_variants(cfg, gains)
    return {w["name"]: w["rms_error"]["gamma_10"]
            for w in report.metrics_for(cfg.scenario, traces)["windows"]}


# ------------------------------------------------------------------ extends


def test_a_configuration_extends_another_table_by_table(cfg: VehicleConfig,
                                                        cfg50: VehicleConfig) -> None:
    assert (cfg50.rates.telemetry_rate_hz, cfg50.rates.autopilot_rate_hz) == (50.0, 50.0)
    assert cfg50.synthesis.kx_profile == "discrete" and cfg50.synthesis.kx_max_norm == 40.0
    # Everything else is vtol.toml's, through two levels.
    assert np.array_equal(cfg50.plant.A, cfg.plant.A)
    assert cfg50.raw["scenario"] == cfg.raw["scenario"]
    assert cfg50.scenario.faults == cfg.scenario.faults
    assert cfg50.synthesis.Q.tolist() == cfg.synthesis.Q.tolist()
    assert cfg50.rates.plant_substeps == cfg.rates.plant_substeps


def test_extends_errors_are_one_line(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    (tmp_path / "c.toml").write_text("extends = 3\n")
    (tmp_path / "d.toml").write_text('extends = "missing.toml"\n')
    for name, needle in (("a.toml", "cycle"), ("c.toml", "expected the path"),
                         ("d.toml", "missing.toml: file not found")):
        with pytest.raises(ConfigError) as info:
            load_vehicle_config(tmp_path / name)
        assert needle in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_a_disk_outside_the_unit_circle_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(f'extends = "{DISCRETE.as_posix()}"\n[synthesis]\ndisk_center = 0.2\n')
    with pytest.raises(ConfigError, match="inside the unit circle"):
        load_vehicle_config(f)


# ------------------------------------------------------------------ the frequency-grid gain


@pytest.mark.parametrize("a", [0.9, -0.5])
def test_peak_gain_of_a_first_order_system(a: float) -> None:
    """x+ = a x + b w, y = c x: |H(z)| = |cb| / |z - a| peaks at z = 1 (a > 0) or at the
    Nyquist frequency, z = -1 (a < 0)."""
    b, c, h = 2.0, 0.5, 0.01
    g = peak_gain(np.array([[a]]), np.array([[b]]), np.array([[c]]), h)
    exact = abs(c * b) / (1 - abs(a))
    assert_close(g["peak"], exact, rel=1e-9)
    assert_close(g["dc"], abs(c * b) / (1 - a), rel=1e-12)
    assert_close(g["at_rad_s"], 0.0 if a > 0 else np.pi / h, rel=1e-6, scale=np.pi / h)


def test_peak_gain_finds_a_resonance_between_grid_points() -> None:
    """A lightly damped continuous mode at 87.6 rad/s: the refined peak is the analytic one."""
    wn, zeta = 87.6, 0.017
    A = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    B, C = np.array([[0.0], [wn**2]]), np.array([[1.0, 0.0]])
    g = peak_gain(A, B, C, None, points=300)
    exact = 1 / (2 * zeta * np.sqrt(1 - zeta**2))
    assert_close(g["peak"], exact, rel=1e-6)
    assert_close(g["at_rad_s"], wn * np.sqrt(1 - 2 * zeta**2), rel=1e-4)


# ------------------------------------------------------------------ the discrete profile


def test_the_discrete_profile_is_certified_with_its_bound(cfg250: VehicleConfig,
                                                          designed: GainSet) -> None:
    cert = designed.certificate
    assert cert is not None and cert["passed"] is True
    assert cert["checks"]["LMI discrete"] is True
    assert cert["checks"]["disturbance-to-error gain within its LMI bound"] is True
    w = cert["gain_to_error"]["disturbance"]
    assert 0 < w["peak"] <= w["lmi_bound"]
    P, s = cfg250.plant, cfg250.synthesis
    d = zoh(P.A, P.B, 1.0 / cfg250.rates.autopilot_rate_hz)
    z = np.linalg.eigvals(d.Phi + d.Gamma @ designed.Kx)
    assert np.all(np.abs(z - s.disk_center) <= s.disk_radius * (1 + 1e-9))
    assert np.linalg.norm(designed.Kx, 2) <= s.kx_max_norm * (1 + 1e-6)
    assert_close(designed.Kr, syn.feedforward(P.A, P.B, P.C, designed.Kx), rel=1e-12)


def test_the_bounded_real_bound_holds_at_the_worst_frequency(cfg250: VehicleConfig,
                                                             designed: GainSet) -> None:
    """The LMI's bound g, checked against the loop's own frequency response (not the
    certificate's): at the grid's peak and at 200 random frequencies."""
    P = cfg250.plant
    h = 1.0 / cfg250.rates.autopilot_rate_hz
    d = zoh(P.A, np.hstack([P.B, P.D]), h)
    Acl = d.Phi + d.Gamma[:, :P.m] @ designed.Kx
    Bw = d.Gamma[:, P.m:]
    g = designed.certificate["lmi"]["discrete"]["objective"]  # type: ignore[index]
    rng = np.random.default_rng(3)
    for w in [designed.certificate["gain_to_error"]["disturbance"]["at_rad_s"],  # type: ignore[index]
              *rng.uniform(0, np.pi / h, 200)]:
        H = P.C @ np.linalg.solve(np.exp(1j * w * h) * np.eye(P.n) - Acl, Bw)
        assert np.linalg.svd(H, compute_uv=False)[0] <= g


def test_the_shipped_discrete_gain_sets_are_what_synthesis_gives(
        cfg250: VehicleConfig, cfg50: VehicleConfig, designed: GainSet) -> None:
    for cfg_, name, fresh in ((cfg250, "discrete", designed), (cfg50, "discrete_50hz", None)):
        shipped = load_gains(GAINS_DIR / f"{name}.toml", cfg_.plant)
        cert = certify(shipped, cfg_)                      # recomputed, not read
        assert cert["passed"] is True, [k for k, ok in cert["checks"].items() if not ok]
        assert cert["telemetry_rate_hz"] == cfg_.rates.telemetry_rate_hz
        assert "disturbance-to-error gain within its LMI bound" in cert["checks"]
        assert shipped.detector is not None and shipped.detector["threshold"] > 0
        if fresh is not None:
            # Interior-point solutions agree across machines to the solver's tolerance, not
            # to the last bit: relative to the gain's norm.
            assert_close(fresh.Kx, shipped.Kx, rel=1e-4, scale=np.linalg.norm(shipped.Kx, 2))


def test_discrete_gains_meet_the_paper_gains_in_every_window(
        cfg250: VehicleConfig, cfg50: VehicleConfig, paper: GainSet) -> None:
    """Gamma = 10, the paper scenario: at 250 Hz the discrete-time design is no worse than the
    paper's gains (with their continuous-time autopilot) in any fault window; at 50 Hz it is
    within 1.5 times the paper's 250 Hz figures."""
    ref = gamma10_rms(cfg250, paper)
    at250 = gamma10_rms(cfg250, load_gains(GAINS_DIR / "discrete.toml", cfg250.plant))
    at50 = gamma10_rms(cfg50, load_gains(GAINS_DIR / "discrete_50hz.toml", cfg50.plant))
    for window, r in ref.items():
        assert at250[window] <= r, (window, at250[window], r)
        assert at50[window] <= 1.5 * r, (window, at50[window], r)
