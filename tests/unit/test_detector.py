"""ResidualDetector (windowed chi-square, hysteresis) and its calibration."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.config import FaultSpec, VehicleConfig
from ftc_common.model.gains import GainSet
from gcs_service.core.detector import detector_for
from gcs_service.design.calibration import count_false_alarms, windowed_statistic
from gcs_service.core.detector import (Hysteresis, ResidualDetector, alarm_events,
                                        calibrate_threshold, residual_covariance_inverse)
from gcs_service.sim.simulate import simulate
from tolerance import assert_close, magnitude

ROOT = Path(__file__).resolve().parents[2]


def feed(det: ResidualDetector, q: list[float]) -> tuple[np.ndarray, ...]:
    """Feed scalar residuals e = sqrt(q) (sigma_inv = 1, so each q_k is exactly q)."""
    stat, alarm, raised, cleared = [], [], [], []
    for v in q:
        stat.append(float(det.step(np.array([[np.sqrt(v)]]))[0]))
        alarm.append(bool(det.alarm[0]))
        raised.append(bool(det.raised[0]))
        cleared.append(bool(det.cleared[0]))
    return np.array(stat), np.array(alarm), np.array(raised), np.array(cleared)


def test_hysteresis_known_answer_window_1() -> None:
    det = ResidualDetector(np.eye(1), window=1, threshold=4.0, clear_ratio=0.5, raise_hold=3,
                           clear_hold=2)
    #    k: 0  1  2  3  4  5  6  7  8  9 10 11 12 13 14 15 16 17
    q = [1, 5, 5, 1, 5, 5, 5, 5, 3, 1, 3, 1, 1, 1, 4, 5, 5, 5]
    # k=3 breaks the first run above h; k=6 is the third consecutive sample above -> raise.
    # k=8 (3) is between clear level 2 and h: no counter runs. k=9 below, k=10 resets,
    # k=11, 12 below -> clear at 12. k=14 equals h (not above); 15, 16, 17 above -> raise at 17.
    stat, alarm, raised, cleared = feed(det, q)
    np.testing.assert_allclose(stat, q, rtol=1e-12)
    expected_alarm = np.zeros(len(q), bool)
    expected_alarm[6:12] = True
    expected_alarm[17:] = True
    np.testing.assert_array_equal(alarm, expected_alarm)
    assert list(np.flatnonzero(raised)) == [6, 17]
    assert list(np.flatnonzero(cleared)) == [12]


def test_clear_level_is_strict_and_window_mean_is_used() -> None:
    det = ResidualDetector(np.eye(1), window=4, threshold=2.0, clear_ratio=0.5, raise_hold=1,
                           clear_hold=1)
    q = [9.0, 0.0, 0.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0]
    # Window means: 9, 4.5, 3, 2.25, 0 (raise at 0; clear at 4), 0, 1 (= clear level: stays
    # clear), ...
    stat, alarm, raised, cleared = feed(det, q)
    np.testing.assert_allclose(stat, [9, 4.5, 3, 2.25, 0, 0, 1, 1, 1, 1, 0], rtol=1e-12)
    assert list(np.flatnonzero(raised)) == [0]
    assert list(np.flatnonzero(cleared)) == [4]
    assert not alarm[4:].any()


def reference_detector(q: np.ndarray, window: int, h: float, ratio: float, rh: int, ch: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A plain re-statement of the rules: mean of the last `window` q; raise after `rh`
    consecutive means > h; clear after `ch` consecutive means < ratio * h."""
    stat = np.array([q[max(0, k - window + 1):k + 1].mean() for k in range(len(q))])
    alarm = np.zeros(len(q), bool)
    on, above, below = False, 0, 0
    for k, s in enumerate(stat):
        above = above + 1 if s > h else 0
        below = below + 1 if s < ratio * h else 0
        if not on and above >= rh:
            on = True
        elif on and below >= ch:
            on = False
        alarm[k] = on
    return stat, alarm


@settings(max_examples=60, deadline=None, derandomize=True)
@given(q=st.lists(st.integers(0, 3).map(lambda e: float(e * e)), min_size=1, max_size=120),
       window=st.integers(1, 7), rh=st.integers(1, 4), ch=st.integers(1, 4),
       ratio=st.sampled_from([0.25, 0.5, 1.0]), h=st.sampled_from([1.0, 3.0, 5.0]))
def test_detector_follows_the_stated_rules(q: list[float], window: int, rh: int, ch: int,
                                           ratio: float, h: float) -> None:
    det = ResidualDetector(np.eye(1), window, h, clear_ratio=ratio, raise_hold=rh, clear_hold=ch)
    stat, alarm, _, _ = feed(det, q)
    ref_stat, ref_alarm = reference_detector(np.array(q), window, h, ratio, rh, ch)
    # Window sums of integers are exact; only the division by W rounds, relative to the
    # largest q (at most 9).
    assert_close(stat, ref_stat, rel=1e-12, scale=max(1.0, magnitude(q)))
    # q = e^2 with integer e: sqrt in `feed` is exact and every window sum is exact, so a mean
    # equal to a level compares the same way in both.
    np.testing.assert_array_equal(alarm, ref_alarm)



# -- one hysteresis rule: the live detector, the batch path and the threshold replay ----------

statistics = st.lists(st.sampled_from([0.0, 1.0, 2.0, 3.0, 4.0, 6.0]), min_size=1, max_size=150)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(stat=statistics, rh=st.integers(1, 5), ch=st.integers(1, 5),
       ratio=st.sampled_from([0.25, 0.5, 1.0, 1.5]), h=st.sampled_from([0.0, 1.0, 3.0]),
       chunk=st.integers(1, 40))
def test_the_scalar_detector_and_the_shared_rule_agree(stat: list[float], rh: int, ch: int,
                                                       ratio: float, h: float,
                                                       chunk: int) -> None:
    """ResidualDetector's one-vehicle path (a scalar specialisation) gives the alarms of
    Hysteresis run in chunks of any length, and alarm_events the same raise/clear times."""
    det = ResidualDetector(np.eye(1), 1, h, clear_ratio=ratio, raise_hold=rh, clear_hold=ch)
    # The rule is compared on the statistic the detector computed (sqrt(q)^2 may round).
    q, alarm, raised, cleared = feed(det, stat)
    hyst = Hysteresis(h, ratio * h, rh, ch, 1)
    shared = np.zeros((len(q), 1), dtype=bool)
    for a in range(0, len(q), chunk):
        hyst.run(q[a:a + chunk, None], shared[a:a + chunk])
    np.testing.assert_array_equal(shared[:, 0], alarm)
    t = np.arange(len(q)) * 0.004
    want = [("raise" if r else "clear", float(t[k]))
            for k, (r, c) in enumerate(zip(raised, cleared)) if r or c]
    assert alarm_events(q, t, h, ratio, rh, ch)[0] == want


@settings(max_examples=40, deadline=None, derandomize=True)
@given(stat=st.lists(st.lists(st.sampled_from([0.0, 2.0, 4.0, 6.0]), min_size=3, max_size=3),
                     min_size=1, max_size=80),
       rh=st.integers(1, 4), ch=st.integers(1, 4))
def test_the_batch_detector_is_the_scalar_one_per_column(stat: list[list[float]], rh: int,
                                                         ch: int) -> None:
    q = np.asarray(stat)                                   # (T, 3): three detectors
    batch = ResidualDetector(np.eye(1), 2, 3.0, clear_ratio=0.5, raise_hold=rh,
                             clear_hold=ch, batch=3)
    alarms = []
    for row in q:
        batch.step(np.sqrt(row)[:, None])                 # same e as feed() gives each one
        alarms.append(batch.alarm.copy())
    for j in range(3):
        one = ResidualDetector(np.eye(1), 2, 3.0, clear_ratio=0.5, raise_hold=rh, clear_hold=ch)
        _, alarm, _, _ = feed(one, list(q[:, j]))
        np.testing.assert_array_equal(np.array(alarms)[:, j], alarm)


def test_alarm_events_run_thresholds_side_by_side() -> None:
    stat = np.array([0, 2, 2, 5, 5, 5, 0, 0, 0, 0], float)
    t = np.arange(10.0)
    lo, hi = alarm_events(stat, t, [1.0, 4.0], 0.5, 2, 2)
    assert lo == [("raise", 2.0), ("clear", 7.0)]          # above 1 from k = 1, held 2
    assert hi == [("raise", 4.0), ("clear", 7.0)]          # above 4 from k = 3, held 2

def test_zero_threshold_never_raises() -> None:
    det = ResidualDetector(np.eye(3), window=5, threshold=0.0, batch=2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = det.step(rng.normal(scale=1e3, size=(2, 3)))
        assert not det.alarm.any() and not det.raised.any()
    assert s.min() > 1.0          # the statistic is still computed


def test_windowed_statistic_equals_the_online_detector() -> None:
    rng = np.random.default_rng(123)
    T, N, p, W = 1037, 3, 3, 50          # T is not a multiple of W: a partial last window
    e = rng.normal(size=(T, N, p))
    e[300:340] *= 30.0                   # a burst, so the running sum really has to forget it
    Ml = rng.normal(size=(p, p))
    sigma_inv = Ml @ Ml.T + p * np.eye(p)
    batch = windowed_statistic(e, sigma_inv, W)
    det = ResidualDetector(sigma_inv, W, threshold=0.0, batch=N)
    online = np.array([det.step(e[k]).copy() for k in range(T)])
    assert batch.shape == online.shape == (T, N)
    # A running sum and a cumulative sum both carry rounding of the largest q they have seen
    # (the burst, ~1e4): they agree to 1e-10 of that, and a sum that did not forget the burst
    # would be off by ~1e2.
    history = magnitude(batch)
    assert_close(online, batch, rel=1e-10, scale=history)
    # First samples: the mean over the samples seen so far.
    q0 = np.einsum("ni,ij,nj->n", e[0], sigma_inv, e[0])
    q1 = np.einsum("ni,ij,nj->n", e[1], sigma_inv, e[1])
    np.testing.assert_allclose(online[0], q0, rtol=1e-12)
    np.testing.assert_allclose(online[1], (q0 + q1) / 2, rtol=1e-12)
    # A full window later: exactly the mean of the last W.
    q = np.einsum("tni,ij,tnj->tn", e, sigma_inv, e)
    assert_close(online[999], q[950:1000].mean(axis=0), rel=1e-10, scale=history)


def test_calibrate_threshold_known_quantile() -> None:
    dt, seg_s, R = 0.5, 5.0, 36
    seg = 10                             # samples per segment
    T = 10 * seg + 5                     # ten segments and a tail that must be ignored
    rng = np.random.default_rng(9)
    stats = rng.uniform(0.0, 0.5, size=(T, R))
    maxima = rng.permutation(np.arange(1, 10 * R + 1)).reshape(R, 10)   # 1..360, shuffled
    for r in range(R):
        for s in range(10):
            stats[s * seg + rng.integers(seg), r] = maxima[r, s]
    stats[10 * seg:] = 1e9               # partial segment
    target = 72.0                        # 1 - 72 * 5 / 3600 = 0.9
    cal = calibrate_threshold(stats, dt, target, segment_s=seg_s, margin=0.25)
    assert cal.quantile_level == pytest.approx(0.9)
    assert cal.segments == 360
    assert cal.segment_s == pytest.approx(5.0)
    # np.quantile (linear) of 1..360 at 0.9 = 1 + 0.9 * 359 = 324.1
    assert cal.threshold == pytest.approx(324.1 * 1.25, rel=1e-12)
    assert cal.fault_free_hours == pytest.approx(T * R * dt / 3600.0)


def test_calibrate_threshold_rejects_short_runs() -> None:
    with pytest.raises(ValueError):
        calibrate_threshold(np.ones((5, 2)), 0.5, 1.0, segment_s=10.0)


def test_residual_covariance_inverse_recovers_sigma() -> None:
    rng = np.random.default_rng(4)
    sigma = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]])
    r = rng.multivariate_normal(np.zeros(3), sigma, size=(20000, 4))
    # Estimated from 80 000 draws: sampling error ~ 1 / sqrt(80 000) of the entries (their
    # largest is 1.17; measured error 0.005). Held to 2.5 % of that largest entry.
    want = np.linalg.inv(sigma)
    assert_close(residual_covariance_inverse(r), want, rel=0.025)


def test_calibrated_synth_detector_false_alarm_rate_on_fresh_seeds(cfg: VehicleConfig,
                                                                   synth: GainSet) -> None:
    det = detector_for(cfg, synth)
    assert synth.detector is not None
    assert det.threshold == synth.detector["threshold"] > 0
    np.testing.assert_array_equal(det.sigma_inv, np.array(synth.detector["sigma_inv"]))
    seed = 5000
    assert seed != synth.detector["calibration"]["seed"]
    raises, hours = count_false_alarms(cfg, synth, det, runs=16, duration_s=120.0, seed=seed)
    assert hours == pytest.approx(16 * 120 / 3600)
    assert raises / hours <= cfg.detector.target_false_alarm_per_h


def test_calibrated_synth_detector_detects_a_bias_quickly(cfg: VehicleConfig,
                                                          synth: GainSet) -> None:
    det = detector_for(cfg, synth)
    fault = FaultSpec(name="b", kind="bias", actuator=1, offset=0.2, amplitude=0.0,
                      omega_rad_s=0.0, t0_s=3.0, t1_s=np.inf)
    scen = dataclasses.replace(cfg.scenario, duration_s=5.0, faults=(fault,),
                               sensor_noise_std=np.full(3, 0.002), seed=77)
    res = simulate(cfg.plant, synth, cfg.rates, [scen], cfg.ftc, detector=det)
    assert not res.alarm[res.t_s < 3.0].any()
    first = res.t_s[np.flatnonzero(res.alarm[:, 0])[0]]
    assert 3.0 < first < 3.5
    assert res.alarm[-1, 0]             # "fault present, compensating" while it lasts


def test_reset_clears_event_flags() -> None:
    det = ResidualDetector(np.eye(1), window=1, threshold=1.0)
    det.step(np.array([[2.0]]))
    assert det.raised[0] and det.alarm[0]
    det.reset()
    assert not det.alarm[0]
    assert not det.raised[0] and not det.cleared[0]
