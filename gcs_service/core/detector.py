"""Residual evaluation: a windowed chi-square statistic with a calibrated threshold and hysteresis.

The paper generates the residual e_y but does not turn it into a decision. This module does:

    q_k = e_y,k^T Sigma^-1 e_y,k,    S_k = (1 / W) sum_{j = k-W+1..k} q_j

Sigma is the covariance of the fault-free residual (noise and disturbance), so q is the
squared Mahalanobis length. The alarm rises when S_k > h for ``raise_hold`` samples and clears
when S_k < clear_ratio * h for ``clear_hold`` samples. The threshold h comes from seeded
fault-free runs (:func:`calibrate_threshold`), for a target false-alarm rate per hour.

Invariants
----------
* No I/O, no clock: the caller passes residuals in sample order.
* Batch-polymorphic: N detectors advance together; the per-sample step allocates nothing.
* An uncalibrated detector (h = 0) never raises; the service reports it as uncalibrated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, TableReader, VehicleConfig, detector_from_reader
from ftc_common.model.gains import GainSet

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class ResidualDetector:
    """N windowed chi-square detectors with hysteresis.

    Parameters
    ----------
    sigma_inv : (p, p) inverse covariance of the fault-free residual.
    window : samples in the sliding window W (>= 1).
    threshold : h; 0 disables raising.
    clear_ratio : clear below clear_ratio * h.
    raise_hold, clear_hold : samples the condition must hold before the state changes.
    batch : N.
    """

    def __init__(self, sigma_inv: FloatArray, window: int, threshold: float, *,
                 clear_ratio: float = 0.5, raise_hold: int = 1, clear_hold: int = 1,
                 batch: int = 1) -> None:
        self.sigma_inv = np.asarray(sigma_inv, float)
        self.window = max(1, int(window))
        self.threshold = float(threshold)
        self.clear_level = clear_ratio * self.threshold
        self.raise_hold = max(1, int(raise_hold))
        self.clear_hold = max(1, int(clear_hold))
        self.N = batch
        self._ring = np.zeros((self.window, batch))
        self._sum = np.zeros(batch)
        self._k = 0
        self._tmp = np.zeros((batch, self.sigma_inv.shape[0]))
        self._q = np.zeros(batch)
        self.statistic = np.zeros(batch)
        self.alarm = np.zeros(batch, dtype=bool)
        self._above = np.zeros(batch, dtype=np.int64)
        self._below = np.zeros(batch, dtype=np.int64)
        self.raised = np.zeros(batch, dtype=bool)
        self.cleared = np.zeros(batch, dtype=bool)

    def reset(self) -> None:
        self._ring[:] = 0.0
        self._sum[:] = 0.0
        self._k = 0
        self.statistic[:] = 0.0
        self.alarm[:] = False
        self.raised[:] = False
        self.cleared[:] = False
        self._above[:] = 0
        self._below[:] = 0

    def step(self, e_y: FloatArray) -> FloatArray:
        """Add one residual per detector (N, p); update ``statistic``, ``alarm``, ``raised``, ``cleared``."""
        slot = self._k % self.window
        if self.N == 1:
            e = e_y[0]
            q = float(e @ (self.sigma_inv @ e))
            self._sum[0] += q - self._ring[slot, 0]
            self._ring[slot, 0] = q
        else:
            np.matmul(e_y, self.sigma_inv, out=self._tmp)
            self._tmp *= e_y
            self._tmp.sum(axis=1, out=self._q)
            self._sum -= self._ring[slot]
            self._sum += self._q
            self._ring[slot] = self._q
        self._k += 1
        if slot == self.window - 1:
            # Re-sum once per window so that rounding in the running sum cannot drift.
            self._ring.sum(axis=0, out=self._sum)
        np.divide(self._sum, min(self._k, self.window), out=self.statistic)
        if self.threshold <= 0.0:
            self.raised[:] = False
            self.cleared[:] = False
            return self.statistic
        if self.N == 1:
            # Scalar fast path for the live service: same rules, no temporaries.
            stat = float(self.statistic[0])
            self._above[0] = self._above[0] + 1 if stat > self.threshold else 0
            self._below[0] = self._below[0] + 1 if stat < self.clear_level else 0
            alarm = bool(self.alarm[0])
            self.raised[0] = (not alarm) and self._above[0] >= self.raise_hold
            self.cleared[0] = alarm and self._below[0] >= self.clear_hold
            self.alarm[0] = alarm ^ (self.raised[0] or self.cleared[0])
            return self.statistic
        hi = self.statistic > self.threshold
        lo = self.statistic < self.clear_level
        self._above = np.where(hi, self._above + 1, 0)
        self._below = np.where(lo, self._below + 1, 0)
        np.logical_and(~self.alarm, self._above >= self.raise_hold, out=self.raised)
        np.logical_and(self.alarm, self._below >= self.clear_hold, out=self.cleared)
        self.alarm ^= self.raised | self.cleared
        return self.statistic


@dataclass(frozen=True, slots=True)
class Calibration:
    """Where a threshold came from."""

    threshold: float
    quantile_level: float
    segment_s: float
    segments: int
    fault_free_hours: float
    margin: float
    sigma_inv: FloatArray


def residual_covariance_inverse(residuals: FloatArray, floor: float = 1e-12) -> FloatArray:
    """Sigma^-1 from fault-free residuals (samples, p); a floor keeps it finite without noise."""
    r = residuals.reshape(-1, residuals.shape[-1])
    sigma = np.cov(r, rowvar=False)
    sigma = np.atleast_2d(sigma) + floor * np.eye(r.shape[1])
    return np.linalg.inv(sigma)


def calibrate_threshold(statistics: FloatArray, dt_s: float, target_per_h: float, *,
                        segment_s: float = 60.0, margin: float = 0.25,
                        sigma_inv: FloatArray | None = None) -> Calibration:
    """Threshold for a false-alarm rate at most ``target_per_h``.

    ``statistics`` has shape (samples, runs): S_k of seeded fault-free runs. Each run is cut
    into segments of ``segment_s``; a segment "alarms" when its maximum exceeds h. With h at
    the (1 - target * segment_s / 3600) quantile of segment maxima, the expected alarm count
    per hour is the target; ``margin`` multiplies h by (1 + margin) to stay below it on
    unseen seeds.
    """
    seg = max(1, int(round(segment_s / dt_s)))
    T, R = statistics.shape
    n_seg = T // seg
    if n_seg < 1:
        raise ValueError(f"calibration runs are shorter than one {segment_s} s segment")
    maxima = statistics[: n_seg * seg].reshape(n_seg, seg, R).max(axis=1).ravel()
    level = float(np.clip(1.0 - target_per_h * segment_s / 3600.0, 0.0, 1.0))
    h = float(np.quantile(maxima, level)) * (1.0 + margin)
    return Calibration(threshold=h, quantile_level=level, segment_s=seg * dt_s,
                       segments=int(maxima.size), fault_free_hours=T * R * dt_s / 3600.0,
                       margin=margin, sigma_inv=np.eye(1) if sigma_inv is None else sigma_inv)


def detector_for(cfg: VehicleConfig, gains: GainSet) -> DetectorSettings:
    """The configuration's detector settings, overridden by the gain set's calibration."""
    if not gains.detector:
        return cfg.detector
    merged = dict(cfg.raw.get("detector", {})) | dict(gains.detector)
    merged.pop("calibration", None)
    return detector_from_reader(TableReader(merged, f"{gains.name} [detector]"), cfg.plant.p)
