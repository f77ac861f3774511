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

from gcs_service.core.detector import detector_for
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
                clear_hold: int, warmup_s: float) -> list[tuple[str, float]]:
    """Raise/clear events the detector's hysteresis would give for another threshold."""
    events: list[tuple[str, float]] = []
    alarm, below = False, 0
    for k, s in enumerate(stat):
        if not np.isfinite(s) or t_s[k] < warmup_s:
            continue
        if not alarm and s > threshold:
            alarm, below = True, 0
            events.append(("raise", float(t_s[k])))
        elif alarm:
            below = below + 1 if s < clear_ratio * threshold else 0
            if below >= clear_hold:
                alarm = False
                events.append(("clear", float(t_s[k])))
    return events
