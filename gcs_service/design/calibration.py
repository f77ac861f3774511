"""Detector calibration on seeded fault-free runs.

The residual e_y = C (x - x^) does not depend on u_add (the observer sees the applied input),
so it depends on the observer gain L, the disturbance and the sensor noise only. A calibration
therefore belongs to a gain set and is stored in its file, under ``[detector]``, with the data
it came from.

Invariant: pure computation on simulated arrays; writing the file is the caller's business.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, VehicleConfig
from ftc_common.model.gains import GainSet

from gcs_service.core.detector import (Calibration, DetectorSamples, calibrate_threshold,
                                        residual_covariance_inverse)
from gcs_service.sim.simulate import simulate

FloatArray = NDArray[np.float64]


def windowed_statistic(e_y: FloatArray, sigma_inv: FloatArray, window: int) -> FloatArray:
    """S_k of :class:`ResidualDetector` for residuals (T, N, p), computed at once: (T, N)."""
    q = np.einsum("tni,ij,tnj->tn", e_y, sigma_inv, e_y)
    c = np.cumsum(q, axis=0)
    s = c.copy()
    s[window:] -= c[:-window]
    counts = np.minimum(np.arange(1, q.shape[0] + 1), window)[:, None]
    return s / counts


def fault_free_residuals(cfg: VehicleConfig, gains: GainSet, *, runs: int, duration_s: float,
                         noise_std: FloatArray, seed: int,
                         progress: Callable[[int, int], None] | None = None,
                         batch: int = 64) -> FloatArray:
    """Residuals (T, runs, p) of seeded fault-free runs with random disturbance phases."""
    base = dataclasses.replace(cfg.scenario, faults=(), duration_s=duration_s,
                               sensor_noise_std=np.asarray(noise_std, float))
    k = len(cfg.scenario.disturbance)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2 * np.pi, size=(runs, k))
    chunks = []
    for b0 in range(0, runs, batch):
        b1 = min(runs, b0 + batch)
        scen = [dataclasses.replace(base, seed=seed + 1 + i) for i in range(b0, b1)]
        res = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc,
                       disturbance_phase=phases[b0:b1] if k else None)
        assert res.e_y is not None              # recorded by default
        chunks.append(res.e_y)
        if progress is not None:
            progress(b1, runs)
    return np.concatenate(chunks, axis=1)


def calibrate(cfg: VehicleConfig, gains: GainSet, *, runs: int | None = None,
              duration_s: float | None = None,
              progress: Callable[[int, int], None] | None = None
              ) -> tuple[Calibration, dict[str, Any]]:
    """Sigma^-1 and the threshold for the configured false-alarm target.

    Returns the calibration and the ``[detector]`` table to store in the gain set's file.
    """
    d = cfg.detector
    runs = d.calibration_runs if runs is None else runs
    duration_s = d.calibration_duration_s if duration_s is None else duration_s
    noise = d.calibration_noise_std if d.calibration_noise_std is not None else np.zeros(cfg.plant.p)
    e_y = fault_free_residuals(cfg, gains, runs=runs, duration_s=duration_s, noise_std=noise,
                               seed=d.calibration_seed, progress=progress)
    sigma_inv = residual_covariance_inverse(e_y)
    window = DetectorSamples.of(d, cfg.rates.dt_s, cfg.plant.p).window
    stat = windowed_statistic(e_y, sigma_inv, window)
    cal = calibrate_threshold(stat, cfg.rates.dt_s, d.target_false_alarm_per_h,
                              segment_s=d.calibration_segment_s, margin=d.calibration_margin,
                              sigma_inv=sigma_inv)
    table: dict[str, Any] = {
        "threshold": cal.threshold,
        "sigma_inv": sigma_inv.tolist(),
        "window_s": d.window_s,
        "calibration": {
            "target_false_alarm_per_h": d.target_false_alarm_per_h,
            "runs": runs,
            "duration_s": duration_s,
            "fault_free_hours": cal.fault_free_hours,
            "noise_std": list(map(float, noise)),
            "seed": d.calibration_seed,
            "segment_s": cal.segment_s,
            "segments": cal.segments,
            "quantile_level": cal.quantile_level,
            "margin": cal.margin,
            "statistic_max": float(stat.max()),
        },
    }
    return cal, table


def count_false_alarms(cfg: VehicleConfig, gains: GainSet, detector: DetectorSettings, *,
                       runs: int, duration_s: float, seed: int) -> tuple[int, float]:
    """Alarm raises on fresh fault-free seeds and the hours they span, through the online detector."""
    base = dataclasses.replace(cfg.scenario, faults=(), duration_s=duration_s,
                               sensor_noise_std=detector.calibration_noise_std
                               if detector.calibration_noise_std is not None
                               else cfg.scenario.sensor_noise_std)
    k = len(cfg.scenario.disturbance)
    phases = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, size=(runs, k))
    scen = [dataclasses.replace(base, seed=seed + 1 + i) for i in range(runs)]
    res = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=detector,
                   disturbance_phase=phases if k else None)
    alarm = res.alarm
    assert alarm is not None                        # recorded by default
    raises = int(np.sum(np.diff(alarm.astype(np.int8), axis=0) == 1) + np.sum(alarm[0]))
    return raises, runs * duration_s / 3600.0
