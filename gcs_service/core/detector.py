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
        self._above = np.zeros(batch, dtype=np.int64)     # the one-vehicle path's run lengths
        self._below = np.zeros(batch, dtype=np.int64)
        self.raised = np.zeros(batch, dtype=bool)
        self.cleared = np.zeros(batch, dtype=bool)
        self._hysteresis = Hysteresis(self.threshold, self.clear_level, self.raise_hold,
                                      self.clear_hold, batch)
        self._row = np.zeros((1, batch), dtype=bool)
        self._k_row = np.zeros(batch, dtype=np.int64)   # per-row sample counts (step_rows)

    def row(self, r: int) -> ResidualDetector:
        """An N = 1 detector whose state is row ``r`` of this one's (views): stepping it
        alone, and :meth:`step_rows` with ``r`` among the rows, move the same numbers."""
        if not 0 <= r < self.N:
            raise IndexError(f"row {r} of a detector with {self.N} rows")
        d = _RowDetector.__new__(_RowDetector)
        d.__dict__.update(self.__dict__)
        d._parent, d._r, d.N = self, r, 1
        d._ring = self._ring[:, r:r + 1]
        for name in ("_sum", "statistic", "alarm", "_above", "_below", "raised", "cleared"):
            setattr(d, name, getattr(self, name)[r:r + 1])
        d._tmp = np.zeros((1, self.sigma_inv.shape[0]))
        d._q = np.zeros(1)
        d._hysteresis = Hysteresis(self.threshold, self.clear_level, self.raise_hold,
                                   self.clear_hold, 1)
        d._row = np.zeros((1, 1), dtype=bool)
        d._k = 0
        return d

    def step_rows(self, rows: NDArray[np.intp], e_y: FloatArray) -> FloatArray:
        """Add one residual (B, p) to each of the detectors ``rows`` (distinct), each at its
        own place in its window; the statistics of those rows (B,). The rule is the one-row
        path of :meth:`step`, for many rows at once (its rows from :meth:`row`)."""
        W = self.window
        k = self._k_row[rows]
        slot = k % W
        q = (e_y * (e_y @ self.sigma_inv.T)).sum(axis=1)      # e^T (Sigma^-1 e), per row
        self._sum[rows] += q - self._ring[slot, rows]
        self._ring[slot, rows] = q
        k += 1
        self._k_row[rows] = k
        full = slot == W - 1
        if full.any():
            # Re-sum once per window so that rounding in the running sum cannot drift.
            rr = rows[full]
            self._sum[rr] = self._ring[:, rr].sum(axis=0)
        stat = self._sum[rows] / np.minimum(k, W)
        self.statistic[rows] = stat
        if self.threshold <= 0.0:
            self.raised[rows] = False
            self.cleared[rows] = False
            return stat
        above = np.where(stat > self.threshold, self._above[rows] + 1, 0)
        below = np.where(stat < self.clear_level, self._below[rows] + 1, 0)
        self._above[rows] = above
        self._below[rows] = below
        alarm = self.alarm[rows]
        raised = ~alarm & (above >= self.raise_hold)
        cleared = alarm & (below >= self.clear_hold)
        self.raised[rows] = raised
        self.cleared[rows] = cleared
        self.alarm[rows] = alarm ^ (raised | cleared)
        return stat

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
        self._hysteresis.reset()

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
            # Scalar specialisation of Hysteresis for the live service (no temporaries);
            # tests/unit/test_detector.py holds the two equal on any input.
            stat = float(self.statistic[0])
            self._above[0] = self._above[0] + 1 if stat > self.threshold else 0
            self._below[0] = self._below[0] + 1 if stat < self.clear_level else 0
            alarm = bool(self.alarm[0])
            self.raised[0] = (not alarm) and self._above[0] >= self.raise_hold
            self.cleared[0] = alarm and self._below[0] >= self.clear_hold
            self.alarm[0] = alarm ^ (self.raised[0] or self.cleared[0])
            return self.statistic
        prev = self.alarm.copy()
        self._hysteresis.run(self.statistic[None], self._row)
        self.alarm[:] = self._row[0]
        np.logical_and(~prev, self.alarm, out=self.raised)
        np.logical_and(prev, ~self.alarm, out=self.cleared)
        return self.statistic



class _RowDetector(ResidualDetector):
    """:meth:`ResidualDetector.row`: its sample count lives in the batch's per-row array."""

    _parent: ResidualDetector
    _r: int

    @property
    def _k(self) -> int:
        return int(self._parent._k_row[self._r])

    @_k.setter
    def _k(self, value: int) -> None:
        self._parent._k_row[self._r] = value


@dataclass(frozen=True, slots=True)
class DetectorSamples:
    """:class:`~ftc_common.config.DetectorSettings` counted in samples of ``dt_s``: the one
    conversion from seconds, used by the service, both simulators, calibration and replay."""

    sigma_inv: FloatArray
    """(p, p); the identity when the settings are not calibrated."""
    window: int
    threshold: float
    clear_ratio: float
    raise_hold: int
    clear_hold: int

    @classmethod
    def of(cls, settings: DetectorSettings, dt_s: float, p: int) -> DetectorSamples:
        def samples(t_s: float) -> int:
            return max(1, int(round(t_s / dt_s)))
        sig = settings.sigma_inv if settings.sigma_inv is not None else np.eye(p)
        return cls(np.asarray(sig, float), samples(settings.window_s), settings.threshold,
                   settings.clear_ratio, samples(settings.raise_hold_s),
                   samples(settings.clear_hold_s))

    def detector(self, batch: int = 1) -> ResidualDetector:
        """A :class:`ResidualDetector` with these settings for ``batch`` detectors."""
        return ResidualDetector(self.sigma_inv, self.window, self.threshold,
                                clear_ratio=self.clear_ratio, raise_hold=self.raise_hold,
                                clear_hold=self.clear_hold, batch=batch)

class Hysteresis:
    """The detector's raise/clear rule, for N detectors over a chunk of C samples at a time.

    The alarm rises after the statistic has been above ``threshold`` for ``raise_hold``
    consecutive samples, and clears after it has been below ``clear_level`` for
    ``clear_hold`` consecutive samples; the run lengths carry over from one chunk to the
    next. This is the one implementation of the rule: :class:`ResidualDetector` (its
    one-vehicle path is a scalar specialisation held equal to this by a property test), the
    batch simulator and the campaign's threshold replay all use it.

    Parameters
    ----------
    threshold : h, a scalar or one per detector (N,); a level <= 0 never raises.
    clear_level : the clear level (clear_ratio * h), scalar or (N,).
    raise_hold, clear_hold : samples the condition must hold (>= 1).
    N : detectors.
    """

    def __init__(self, threshold: float | FloatArray, clear_level: float | FloatArray,
                 raise_hold: int, clear_hold: int, N: int) -> None:
        self.threshold = np.broadcast_to(np.asarray(threshold, float), (N,)).copy()
        self.clear_level = np.broadcast_to(np.asarray(clear_level, float), (N,)).copy()
        self.raise_hold = max(1, int(raise_hold))
        self.clear_hold = max(1, int(clear_hold))
        self.enabled = self.threshold > 0.0
        self.above = np.zeros(N, dtype=np.int32)   # run lengths at the last sample
        self.below = np.zeros(N, dtype=np.int32)
        self.alarm = np.zeros(N, dtype=bool)

    def reset(self) -> None:
        self.above[:] = 0
        self.below[:] = 0
        self.alarm[:] = False

    def run(self, statistic: FloatArray, alarm_out: BoolArray) -> None:
        """Statistics (C, N) in sample order; writes the alarm state after each sample (C, N)."""
        C = statistic.shape[0]
        if not self.enabled.any():
            alarm_out[:] = False
            return
        rise, self.above = _held(statistic > self.threshold, self.above, self.raise_hold)
        fall, self.below = _held(statistic < self.clear_level, self.below, self.clear_hold)
        rise &= self.enabled
        alarm = self.alarm
        if np.any(self.clear_level >= self.threshold) and np.any(rise & fall):
            # Raise and clear possible at once (clear level >= h): the rules sample by sample.
            alarm = alarm.copy()
            for i in range(C):
                alarm ^= (~alarm & rise[i]) | (alarm & fall[i])
                alarm_out[i] = alarm
        elif not alarm.any() and not rise.any():
            alarm_out[:] = False
        else:
            # Then the rules are a latch: raised by a rise, cleared by a fall (never both).
            np.logical_not(fall, out=fall)
            prev = alarm
            for i in range(C):
                cur = alarm_out[i]
                np.logical_and(prev, fall[i], out=cur)
                np.logical_or(cur, rise[i], out=cur)
                prev = cur
        self.alarm = alarm_out[-1].copy() if C else self.alarm


def _held(cond: BoolArray, carry: NDArray[np.int32], hold: int
          ) -> tuple[BoolArray, NDArray[np.int32]]:
    """Whether ``cond`` has held for ``hold`` samples at each sample (C, N), continuing a run of
    ``carry`` (N,) samples; and the run length at the last sample."""
    if hold == 1:
        return cond, carry                    # the run before does not matter
    C = cond.shape[0]
    if C == 0:
        return cond, carry
    run = np.empty(cond.shape, dtype=np.int32)
    prev = carry
    for i in range(C):
        cur = run[i]
        np.add(prev, 1, out=cur)
        np.multiply(cur, cond[i], out=cur)
        prev = cur
    return run >= hold, run[-1].copy()


def alarm_events(statistic: FloatArray, t_s: FloatArray, threshold: float | FloatArray,
                 clear_ratio: float, raise_hold: int, clear_hold: int
                 ) -> list[list[tuple[str, float]]]:
    """Raise and clear events of :class:`Hysteresis` over one trace, for each threshold.

    ``statistic`` (T,) and ``t_s`` (T,) are the samples the rule sees, in order; thresholds
    (H,) are run side by side. Returns, per threshold, ``[("raise" | "clear", t_s), ...]``.
    """
    h = np.atleast_1d(np.asarray(threshold, float))
    H, T = h.size, len(statistic)
    hyst = Hysteresis(h, clear_ratio * h, raise_hold, clear_hold, H)
    alarm = np.zeros((T, H), dtype=bool)
    stat = np.ascontiguousarray(np.broadcast_to(np.asarray(statistic, float)[:, None], (T, H)))
    hyst.run(stat, alarm)
    changed = np.diff(np.vstack([np.zeros((1, H), dtype=bool), alarm]).astype(np.int8), axis=0)
    out: list[list[tuple[str, float]]] = []
    for j in range(H):
        ks = np.flatnonzero(changed[:, j])
        out.append([("raise" if changed[k, j] > 0 else "clear", float(t_s[k])) for k in ks])
    return out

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
    return np.asarray(np.linalg.inv(sigma), dtype=np.float64)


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
