"""Offline simulation: a batch equals its scenarios run one by one; the paper scenario's order."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from ftc_common.config import FaultSpec, Scenario, VehicleConfig, load_vehicle_config
from ftc_common.gains import GainSet, load_gains
from gcs_service import report
from gcs_service.calibration import detector_for
from gcs_service.reproduce import reproduce
from gcs_service.simulate import SimResult, rms_error, simulate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def cfg() -> VehicleConfig:
    return load_vehicle_config(ROOT / "config" / "vtol.toml")


@pytest.fixture(scope="session")
def gain_sets(cfg: VehicleConfig) -> dict[str, GainSet]:
    return {n: load_gains(ROOT / "config" / "gains" / f"{n}.toml", cfg.plant)
            for n in ("paper", "synth")}


def fault(kind: str, actuator: int = 0, **kw: float) -> FaultSpec:
    base = dict(name=kind, kind=kind, actuator=-1 if kind == "parameter" else actuator,
                offset=0.0, amplitude=0.0, omega_rad_s=0.0, t0_s=0.0, t1_s=np.inf)
    base.update(kw)
    return FaultSpec(**base)  # type: ignore[arg-type]


def six_scenarios(cfg: VehicleConfig, duration_s: float) -> list[Scenario]:
    base = dataclasses.replace(cfg.scenario, duration_s=duration_s)
    noise = np.full(3, 0.002)
    return [
        dataclasses.replace(base, faults=(), seed=0),
        dataclasses.replace(base, faults=(fault("bias", 0, offset=0.5, t0_s=1.0),),
                            sensor_noise_std=noise, seed=11),
        dataclasses.replace(base, faults=(fault("sinusoid", 1, offset=0.3, amplitude=0.1,
                                                omega_rad_s=2.0, t0_s=1.5, t1_s=4.0),),
                            sensor_noise_std=5 * noise, seed=12),
        dataclasses.replace(base, faults=(fault("parameter", offset=0.3, t0_s=2.0, t1_s=4.0),),
                            sensor_noise_std=noise, seed=13),
        dataclasses.replace(base, faults=(fault("ramp", 1, offset=-0.4, ramp_s=1.0, t0_s=0.5),
                                          fault("intermittent", 0, offset=0.2, period_s=0.5,
                                                duty=0.5, t0_s=2.5)),
                            x0=np.array([0.1, -0.2, 0.05, 0.02]), sensor_noise_std=noise, seed=14),
        dataclasses.replace(base, faults=(fault("parameter", offset=-0.2, t0_s=1.0, t1_s=3.0),
                                          fault("bias", 1, offset=-0.3, t0_s=3.5)),
                            u_ref=np.array([0.5, -1.0]), seed=15),
    ]


FIELDS = ("y", "u_add", "u_mean", "e_y", "statistic", "f", "f3")


@pytest.mark.parametrize("which,duration_s", [("synth", 6.0), ("paper", 5.0)])
def test_batch_equals_one_by_one(cfg: VehicleConfig, gain_sets: dict[str, GainSet], which: str,
                                 duration_s: float) -> None:
    gains = gain_sets[which]
    det = detector_for(cfg, gains)
    scen = six_scenarios(cfg, duration_s)
    phases = np.random.default_rng(5).uniform(0, 2 * np.pi, size=(6, len(cfg.scenario.disturbance)))
    batch = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det,
                     disturbance_phase=phases)
    T = int(round(duration_s / cfg.rates.dt_s)) + 1
    assert batch.y.shape == (T, 6, 3) and batch.alarm.shape == (T, 6)
    for i, s in enumerate(scen):
        one = simulate(cfg.plant, gains, cfg.rates, [s], cfg.ftc, detector=det,
                       disturbance_phase=phases[i:i + 1])
        np.testing.assert_array_equal(one.t_s, batch.t_s)
        np.testing.assert_allclose(one.r[0], batch.r[i], rtol=0, atol=1e-12)
        for name in FIELDS:
            a, b = getattr(one, name)[:, 0], getattr(batch, name)[:, i]
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=f"{name} of #{i}")
        np.testing.assert_array_equal(one.alarm[:, 0], batch.alarm[:, i], err_msg=f"alarm #{i}")
    # The scenarios really differ (faults, noise, phases), so the comparison means something.
    for i in range(1, 6):
        assert np.abs(batch.y[:, i] - batch.y[:, 0]).max() > 1e-3
    assert batch.alarm[:, 1].any() and not batch.alarm[:, 0].any()


def test_noise_comes_from_the_scenario_seed(cfg: VehicleConfig,
                                            gain_sets: dict[str, GainSet]) -> None:
    base = dataclasses.replace(cfg.scenario, duration_s=1.0, faults=(), disturbance=(),
                               sensor_noise_std=np.array([0.01, 0.0, 0.02]))
    a = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [base], cfg.ftc)
    b = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [base], cfg.ftc)
    c = simulate(cfg.plant, gain_sets["synth"], cfg.rates,
                 [dataclasses.replace(base, seed=base.seed + 1)], cfg.ftc)
    clean = simulate(cfg.plant, gain_sets["synth"], cfg.rates,
                     [dataclasses.replace(base, sensor_noise_std=np.zeros(3))], cfg.ftc)
    np.testing.assert_array_equal(a.y, b.y)
    assert np.abs(a.y - c.y).max() > 1e-3
    dev = (a.y - clean.y)[:, 0]
    # The deviation is the noise plus the loop's reaction to it; output 1 has no noise of its own.
    assert 0.005 < dev[:, 0].std() < 0.02 and 0.01 < dev[:, 2].std() < 0.04


def test_rms_error_definition(cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    s = dataclasses.replace(cfg.scenario, duration_s=2.0, faults=())
    res: SimResult = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [s], cfg.ftc)
    sel = (res.t_s >= 0.5) & (res.t_s <= 1.5)
    e = res.r[0][None] - res.y[sel, 0]
    assert rms_error(res, 0.5, 1.5)[0] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    tr = report.Trace(res.t_s, res.r[0], res.y[:, 0], res.u_add[:, 0])
    assert tr.rms(0.5, 1.5) == pytest.approx(rms_error(res, 0.5, 1.5)[0], rel=1e-12)


def test_paper_scenario_order_and_metrics_schema(cfg: VehicleConfig,
                                                 gain_sets: dict[str, GainSet],
                                                 tmp_path: Path) -> None:
    """The full 60 s paper scenario, both gain sets: Gamma = 10 < Gamma = 1 < no FTC."""
    assert cfg.scenario.duration_s == 60.0
    console = Console(file=io.StringIO(), width=200)
    metrics = reproduce(cfg, gain_sets, tmp_path, figures=False, console=console)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    assert not list(tmp_path.glob("*.png"))
    assert on_disk["scenario"] == "paper"
    assert on_disk["telemetry_rate_hz"] == 250
    assert set(on_disk["gain_sets"]) == {"paper", "synth"}
    for name, gs in on_disk["gain_sets"].items():
        windows = {w["name"]: w for w in gs["windows"]}
        assert set(windows) == {"f1", "f2", "f3"}
        expected_t = {"f1": (45.0, 60.0), "f2": (8.0, 20.0), "f3": (30.0, 40.0)}
        for wname, w in windows.items():
            assert set(w) == {"name", "t0_s", "t1_s", "rms_error"}
            assert (w["t0_s"], w["t1_s"]) == expected_t[wname]
            assert set(w["rms_error"]) == {"none", "gamma_1", "gamma_10"}
            assert all(isinstance(v, float) and np.isfinite(v) for v in w["rms_error"].values())
        for wname in ("f1", "f2"):
            e = windows[wname]["rms_error"]
            assert e["gamma_10"] < e["gamma_1"] < e["none"], (name, wname, e)
            assert e["gamma_10"] < 0.5 * e["none"], (name, wname, e)
        assert gs["autopilot"] == gain_sets[name].autopilot
        assert all(v <= 3.0 for v in gs["peak_abs_u_add"].values())
    assert report.order_holds(on_disk)
    # order_holds really checks: swap two entries and it must say no.
    broken = json.loads(json.dumps(on_disk))
    e = broken["gain_sets"]["synth"]["windows"][0]["rms_error"]
    e["gamma_10"], e["none"] = e["none"], e["gamma_10"]
    assert not report.order_holds(broken)
    assert "f2" in console.file.getvalue()  # type: ignore[attr-defined]
