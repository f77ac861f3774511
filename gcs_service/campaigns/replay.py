"""Replay recorded telemetry through the service's own channel, offline.

The service core is deterministic and pure, so the detector statistic of a recorded run can
be recomputed exactly from the samples in the vehicle's ``.tlog`` (y and the mean applied
input). Campaign reports use it to sweep detection thresholds without re-running anything.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import VehicleConfig
from ftc_common.model.gains import load_gains

from gcs_service.core.detector import alarm_events, detector_for
from gcs_service.core.channel import TelemetrySample, VehicleChannel

FloatArray = NDArray[np.float64]


def replay_statistic(cfg: VehicleConfig, gains_path: str, t_s: FloatArray, y: FloatArray,
                     u_mean: FloatArray, gamma: float | None) -> FloatArray:
    """The detector statistic S_k the service computed for each recorded sample."""
    gains = load_gains(gains_path, cfg.plant)
    g = np.broadcast_to(np.asarray(cfg.ftc.gamma if gamma is None else gamma, float),
                        (cfg.plant.m,))
    ch = VehicleChannel(1, cfg.plant, gains, detector_for(cfg, gains), g, cfg.rates.dt_s,
                        cfg.ftc.u_add_limit, enabled=gamma is not None,
                        telemetry_timeout_s=np.inf)
    out = np.full(len(t_s), np.nan)
    for k in range(len(t_s)):
        res = ch.on_sample(TelemetrySample(1, int(round(t_s[k] * 1e6)), y[k], u_mean[k],
                                           np.zeros(cfg.plant.m)), 0.0)
        if res is not None:
            out[k] = res.statistic
    return out


def alarm_times(stat: FloatArray, t_s: FloatArray, threshold: float, clear_ratio: float,
                raise_hold: int, clear_hold: int, warmup_s: float) -> list[tuple[str, float]]:
    """Raise/clear events the service's detector would give for another threshold.

    The rule is the detector's own (:class:`~gcs_service.core.detector.Hysteresis`, both
    holds included), applied to the recorded samples after ``warmup_s`` that have a finite
    statistic, in order."""
    keep = np.isfinite(stat) & (t_s >= warmup_s)
    return alarm_events(stat[keep], t_s[keep], threshold, clear_ratio, raise_hold,
                        clear_hold)[0]
