"""Vehicle side: the exact interval map, batch consistency, the correction guard, fault profiles."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from ftc_common.config import FaultSpec, Plant, Rates, Sinusoid, VehicleConfig
from ftc_common.model.faults import FaultSchedule, disturbance, fault_value
from ftc_common.model.gains import GainSet
from ftc_common.model.closed_loop import VehicleDynamics, interval_map, substeps
from ftc_common.model.guard import CorrectionGuard, limit_step
from tolerance import assert_close, magnitude

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- interval map


def reference_interval(plant: Plant, Kx: np.ndarray, f3: float, dt_s: float, n_sub: int,
                       autopilot: str, x0: np.ndarray, u_ff: np.ndarray,
                       fw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x(t + dt) and the mean commanded input over the interval, by fine ODE integration.

    ``fw`` is (n_sub, m + d): f and w held over each substep.
    """
    n, m = plant.n, plant.m
    A = plant.A * (1.0 + f3)
    h = dt_s / n_sub
    x = x0.copy()
    u_int = np.zeros(m)
    for j in range(n_sub):
        f, w = fw[j, :m], fw[j, m:]
        if autopilot == "continuous":
            def rhs(_t: float, z: np.ndarray) -> np.ndarray:
                xs = z[:n]
                u = Kx @ xs + u_ff
                return np.concatenate([A @ xs + plant.B @ u + plant.E @ f + plant.D @ w, u])
        else:
            u_held = Kx @ x + u_ff

            def rhs(_t: float, z: np.ndarray) -> np.ndarray:
                xs = z[:n]
                return np.concatenate([A @ xs + plant.B @ u_held + plant.E @ f + plant.D @ w,
                                       u_held])
        sol = solve_ivp(rhs, (0.0, h), np.concatenate([x, np.zeros(m)]), method="DOP853",
                        rtol=1e-12, atol=1e-13)
        x = sol.y[:n, -1]
        u_int += sol.y[n:, -1]
    return x, u_int / dt_s


@pytest.mark.parametrize("which,autopilot,n_sub,f3", [
    ("paper", "continuous", 4, 0.0),
    ("paper", "continuous", 4, 0.3),
    ("paper", "continuous", 1, 0.0),
    ("synth", "discrete", 1, 0.0),
    ("synth", "discrete", 4, 0.3),
])
@pytest.mark.parametrize("varying", [False, True])
def test_interval_map_matches_fine_integration(cfg: VehicleConfig, gain_sets: dict[str, GainSet],
                                               which: str, autopilot: str, n_sub: int, f3: float,
                                               varying: bool) -> None:
    P = cfg.plant
    n, m = P.n, P.m
    d = P.D.shape[1]
    Kx = gain_sets[which].Kx
    dt = cfg.rates.dt_s
    rng = np.random.default_rng(n_sub * 10 + int(f3 * 10) + varying)
    x0 = rng.uniform(-1, 1, n)
    u_ff = rng.uniform(-1, 1, m)
    fw = np.tile(rng.uniform(-1, 1, m + d), (n_sub, 1))
    if varying:                                           # different values per substep
        fw = rng.uniform(-1, 1, (n_sub, m + d))
    mp = interval_map(P, Kx, f3, dt, n_sub, autopilot)
    out = x0 @ mp.Mx + u_ff @ mp.Mu + fw.ravel() @ mp.Mfw
    x_next, x_mean = out[:n], out[n:]
    u_mean = Kx @ x_mean + u_ff
    x_ref, u_ref = reference_interval(P, Kx, f3, dt, n_sub, autopilot, x0, u_ff, fw)
    # The reference integrates to rtol 1e-12; the map is exact up to the substep hold. Both
    # are held to 1e-6 of the magnitude that drives the interval (state and inputs, order 1).
    drive = magnitude(x0, u_ff, fw)
    assert_close(x_next, x_ref, rel=1e-6, scale=drive)
    assert_close(u_mean, u_ref, rel=1e-6, scale=magnitude(Kx) * drive + magnitude(u_ff))
    assert np.abs(x_next - x0).max() > 1e-3                # the interval does move the state


def test_parameter_fault_scales_a(cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    P = cfg.plant
    for which, mode in (("paper", "continuous"), ("synth", "discrete")):
        Kx = gain_sets[which].Kx
        faulty = interval_map(P, Kx, 0.3, cfg.rates.dt_s, 4, mode)
        scaled = interval_map(dataclasses.replace(P, A=1.3 * P.A), Kx, 0.0, cfg.rates.dt_s, 4,
                              mode)
        nominal = interval_map(P, Kx, 0.0, cfg.rates.dt_s, 4, mode)
        # The maps are blocks of one matrix exponential, of order 1 (Mx ~ e^{A dt}): they
        # agree to rounding relative to that, the Mu and Mfw blocks (order 1e-2) included.
        expm_scale = magnitude(scaled.Mx)
        for a, b in ((faulty.Mx, scaled.Mx), (faulty.Mu, scaled.Mu), (faulty.Mfw, scaled.Mfw)):
            assert_close(a, b, rel=1e-12, scale=expm_scale)
        assert np.abs(faulty.Mx - nominal.Mx).max() > 1e-3
        # B, E and D are not scaled: with x = 0 the input response changes only through A.
        nb = interval_map(dataclasses.replace(P, B=1.3 * P.B, E=1.3 * P.E, D=1.3 * P.D), Kx,
                          0.3, cfg.rates.dt_s, 4, mode)
        assert np.abs(nb.Mu - faulty.Mu).max() > 1e-6


def test_substeps(cfg: VehicleConfig) -> None:
    assert substeps(cfg.rates, "continuous") == cfg.rates.plant_substeps
    assert substeps(Rates(250.0, 1000.0, 3), "discrete") == 4
    assert substeps(Rates(250.0, 1000.0, 3), "continuous") == 3


@pytest.mark.parametrize("which", ["paper", "synth"])
def test_batch_equals_single_runs(cfg: VehicleConfig, gain_sets: dict[str, GainSet],
                                  which: str) -> None:
    P, g = cfg.plant, gain_sets[which]
    rates = Rates(250.0, 1000.0, 4)
    N, steps = 5, 60
    rng = np.random.default_rng(7)
    x0 = rng.uniform(-1, 1, (N, P.n))
    r = rng.uniform(-1, 1, (N, P.p))
    batch = VehicleDynamics(P, g.Kx, g.Kr, r, rates, g.autopilot, x0)
    singles = [VehicleDynamics(P, g.Kx, g.Kr, r[i], rates, g.autopilot, x0[i:i + 1])
               for i in range(N)]
    k = batch.n_sub * (P.m + P.D.shape[1])
    assert_close(batch.u_mean, x0 @ g.Kx.T + r @ g.Kr.T, rel=1e-13,
                 scale=magnitude(np.abs(x0) @ np.abs(g.Kx.T) + np.abs(r) @ np.abs(g.Kr.T)))
    for step in range(steps):
        u_add = rng.uniform(-0.5, 0.5, (N, P.m))
        fw = rng.uniform(-0.5, 0.5, (N, k))
        # Alternate between one shared f3 and per-copy values (both code paths).
        f3 = np.full(N, 0.3) if step % 3 == 0 else rng.choice([0.0, 0.3, -0.2], N)
        batch.advance(u_add, fw, f3)
        for i, s in enumerate(singles):
            s.advance(u_add[i:i + 1], fw[i:i + 1], f3[i:i + 1])
    # The same maps on 1 and on N rows: BLAS may block them differently, so they agree to
    # rounding, relative to each trace's largest magnitude over the batch.
    for i, s in enumerate(singles):
        assert_close(batch.x[i], s.x[0], rel=1e-12, scale=magnitude(batch.x))
        assert_close(batch.u_mean[i], s.u_mean[0], rel=1e-12, scale=magnitude(batch.u_mean))
        assert_close(batch.output()[i], s.output()[0], rel=1e-12,
                     scale=magnitude(batch.output()))
    assert np.abs(batch.x).max() > 1e-3


# ----------------------------------------------------------------------------- correction guard


def make_guard(limit: float = 3.0, rate: float = 200.0, timeout: float = 0.1) -> CorrectionGuard:
    return CorrectionGuard(np.array([limit, limit]), np.array([rate, rate]), timeout)


def test_guard_drops_and_counts_each_reason() -> None:
    g = make_guard()
    assert g.offer(1.0, 1_000_000, np.array([0.5, -0.5])) is None
    target = g.target.copy()
    cases = [
        ((1.01, 1_010_000, np.array([1.0, 2.0, 3.0])), "wrong_size"),
        ((1.01, 1_010_000, np.array([[1.0, 2.0]])), "wrong_size"),
        ((1.01, 1_010_000, np.array([np.nan, 0.0])), "non_finite"),
        ((1.01, 1_010_000, np.array([0.0, np.inf])), "non_finite"),
        ((1.01, 500_000, np.array([np.nan, 0.0])), "non_finite"),     # non-finite wins
        ((1.01, 1_000_000, np.array([0.1, 0.1])), "out_of_order"),    # same sample again
        ((1.01, 999_999, np.array([0.1, 0.1])), "out_of_order"),
        ((2.0, 1_500_000, np.array([0.1, 0.1])), "stale"),            # 0.5 s old, timeout 0.1
    ]
    for (now, t_us, values), reason in cases:
        assert g.offer(now, t_us, values) == reason
        np.testing.assert_array_equal(g.target, target)
    assert g.drops == {"wrong_size": 2, "non_finite": 3, "out_of_order": 2, "stale": 1}
    assert g.accepted == 1
    assert g.last_sample_us == 1_000_000
    # Younger than the timeout is fresh.
    assert g.offer(2.0, 1_950_000, np.array([0.2, 0.2])) is None
    assert g.accepted == 2


def test_guard_clamps_to_the_limit() -> None:
    g = make_guard(limit=3.0, rate=1e6)
    g.offer(0.0, 0, np.array([10.0, -7.0]))
    out = g.apply(0.0, 0.004)
    np.testing.assert_array_equal(out, [3.0, -3.0])
    np.testing.assert_array_equal(limit_step(np.zeros(2), np.array([10.0, 0.5]),
                                             np.array([3.0, 3.0]), np.array([1.0, 1.0])),
                                  [1.0, 0.5])


@settings(max_examples=60, deadline=None, derandomize=True)
@given(targets=st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1,
                        max_size=30),
       limit=st.floats(0.0, 5.0), rate=st.sampled_from([0.0, 0.5, 10.0, 200.0, 500.0]),
       dt=st.sampled_from([0.001, 0.004, 0.02]))
def test_guard_slews_at_most_rate_dt_and_stays_within_limit(targets: list[tuple[float, float]],
                                                            limit: float, rate: float,
                                                            dt: float) -> None:
    g = make_guard(limit, rate, timeout=10.0)
    prev = g.applied.copy()
    for k, tv in enumerate(targets):
        now = k * dt
        g.offer(now, int(round(now * 1e6)) + 1, np.array(tv))
        out = g.apply(now, dt)
        # A slew step is a difference of values of order the limit: rate * dt, up to a few
        # ulps of the limit.
        assert np.all(np.abs(out - prev) <= rate * dt + 1e-12 * limit)
        assert np.all(np.abs(out) <= limit)
        prev = out.copy()
    # With enough time at a constant target it reaches the clamped target.
    last = np.clip(np.array(targets[-1]), -limit, limit)
    if rate >= 10.0:
        steps = int(np.ceil(2 * limit / (rate * dt))) + 1
        for _ in range(steps):
            out = g.apply(len(targets) * dt, dt)
        assert_close(out, last, rel=1e-12, scale=limit)


def test_watchdog_returns_the_target_to_zero_and_counts_the_trip() -> None:
    g = make_guard(limit=3.0, rate=100.0, timeout=0.1)
    assert g.offer(0.0, 0, np.array([1.0, -1.0])) is None
    a = g.apply(0.05, 0.004)
    np.testing.assert_allclose(a, [0.4, -0.4])
    assert g.watchdog_trips == 0
    assert g.apply(0.1, 0.004).tolist() == pytest.approx([0.8, -0.8])    # still fresh at 0.1
    assert g.watchdog_trips == 0
    out = g.apply(0.11, 0.004)                                           # stale now
    assert g.watchdog_trips == 1
    np.testing.assert_array_equal(g.target, [0.0, 0.0])
    np.testing.assert_allclose(out, [0.4, -0.4])                         # slewing back
    out = g.apply(0.12, 0.004)
    assert_close(out, [0.0, 0.0], rel=1e-12, scale=0.4)                   # back at zero
    g.apply(0.2, 0.004)
    assert g.watchdog_trips == 1                                          # counted once
    # A fresh correction re-arms it.
    assert g.offer(0.3, 300_000, np.array([0.2, 0.2])) is None
    g.apply(0.3, 0.004)
    g.apply(0.5, 0.004)
    assert g.watchdog_trips == 2


# ----------------------------------------------------------------------------- fault profiles


def spec(kind: str, **kw: float) -> FaultSpec:
    base = dict(name=kind, kind=kind, actuator=-1 if kind == "parameter" else 0, offset=0.0,
                amplitude=0.0, omega_rad_s=0.0, t0_s=0.0, t1_s=np.inf)
    base.update(kw)
    return FaultSpec(**base)  # type: ignore[arg-type]


PROFILES = [
    (spec("bias", offset=0.5, t0_s=2.0, t1_s=5.0),
     {1.999: 0.0, 2.0: 0.5, 3.0: 0.5, 4.999: 0.5, 5.0: 0.0, 7.0: 0.0}),
    (spec("step", offset=-0.3, t0_s=1.0, t1_s=np.inf), {0.5: 0.0, 1.0: -0.3, 1e4: -0.3}),
    (spec("sinusoid", offset=1.0, amplitude=0.05, omega_rad_s=2.0, t0_s=45.0, t1_s=60.0),
     {44.9: 0.0, 45.0: 1.0 + 0.05 * np.sin(90.0), 50.0: 1.0 + 0.05 * np.sin(100.0),
      59.99: 1.0 + 0.05 * np.sin(119.98), 60.0: 0.0}),
    (spec("ramp", offset=2.0, ramp_s=4.0, t0_s=1.0, t1_s=10.0),
     {0.5: 0.0, 1.0: 0.0, 2.0: 0.5, 3.0: 1.0, 5.0: 2.0, 8.0: 2.0, 10.0: 0.0}),
    (spec("intermittent", offset=1.0, period_s=2.0, duty=0.25, t0_s=1.0, t1_s=9.0),
     {0.9: 0.0, 1.0: 1.0, 1.49: 1.0, 1.5: 0.0, 2.9: 0.0, 3.0: 1.0, 3.4: 1.0, 8.0: 0.0,
      8.9: 0.0, 9.0: 0.0}),
    (spec("parameter", offset=0.3, t0_s=30.0, t1_s=40.0),
     {29.99: 0.0, 30.0: 0.3, 35.0: 0.3, 39.99: 0.3, 40.0: 0.0}),
]


@pytest.mark.parametrize("fault,expected", PROFILES, ids=[p[0].kind for p in PROFILES])
def test_fault_profile_values(fault: FaultSpec, expected: dict[float, float]) -> None:
    t = np.array(list(expected))
    want = list(expected.values())
    assert_close(fault_value(fault, t), want, rel=1e-12, scale=max(1.0, magnitude(want)))
    # Zero everywhere outside [t0, t1).
    outside = np.concatenate([np.linspace(-5.0, fault.t0_s, 50, endpoint=False),
                              np.linspace(min(fault.t1_s, 1e6), min(fault.t1_s, 1e6) + 5, 50)])
    outside = outside[(outside < fault.t0_s) | (outside >= fault.t1_s)]
    assert np.all(fault_value(fault, outside) == 0.0)


def test_fault_schedule_routes_actuator_and_parameter_faults() -> None:
    s0 = [spec("bias", offset=0.5, t0_s=1.0, t1_s=3.0),
          dataclasses.replace(spec("bias", offset=0.25, t0_s=2.0), actuator=0),   # adds up
          spec("parameter", offset=0.3, t0_s=2.0, t1_s=4.0)]
    s1 = [dataclasses.replace(spec("ramp", offset=1.0, ramp_s=2.0, t0_s=0.0), actuator=1)]
    sched = FaultSchedule([s0, s1, []], m=2)
    f, f3 = sched.evaluate(np.array([0.5, 1.0, 2.5, 3.5]))
    assert f.shape == (4, 3, 2) and f3.shape == (4, 3)
    np.testing.assert_allclose(f[:, 0, 0], [0.0, 0.5, 0.75, 0.25])
    np.testing.assert_allclose(f[:, 0, 1], 0.0)
    np.testing.assert_allclose(f3[:, 0], [0.0, 0.0, 0.3, 0.3])
    np.testing.assert_allclose(f[:, 1, 1], [0.25, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(f[:, 1, 0], 0.0)
    assert np.all(f[:, 2] == 0.0) and np.all(f3[:, 1:] == 0.0)
    # Per-scenario times (T, N).
    tt = np.array([[1.0, 0.5, 0.0], [2.5, 1.0, 0.0]])
    f, _ = sched.evaluate(tt)
    np.testing.assert_allclose(f[:, 0, 0], [0.5, 0.75])
    np.testing.assert_allclose(f[:, 1, 1], [0.25, 0.5])


def test_disturbance_formula() -> None:
    terms = (Sinusoid(0.1, 1.3), Sinusoid(0.05, 5.1, 0.2))
    t = np.array([0.0, 0.7, 12.3])
    expected = 0.1 * np.sin(1.3 * t) + 0.05 * np.sin(5.1 * t + 0.2)
    assert_close(disturbance(terms, t), expected, rel=1e-13, scale=0.15)  # sum of amplitudes
    off = np.array([[0.5, 0.0], [0.0, 1.0]])
    w = disturbance(terms, t, off)
    assert w.shape == (3, 2)
    np.testing.assert_allclose(w[:, 0], 0.1 * np.sin(1.3 * t + 0.5) + 0.05 * np.sin(5.1 * t + 0.2))
    np.testing.assert_allclose(w[:, 1], 0.1 * np.sin(1.3 * t) + 0.05 * np.sin(5.1 * t + 1.2))
    assert np.all(disturbance((), t) == 0.0)


def test_a_target_within_reach_is_taken_exactly_never_an_ulp_beyond_the_limit() -> None:
    """From 0.8 to the clamped -1.0 with a step larger than the distance: 0.8 + (-l - 0.8) is
    an ulp beyond -l for this l; the guard and limit_step give -l itself."""
    lim = 0.8231213657503434
    g = make_guard(lim, 200.0, timeout=10.0)
    g.offer(0.0, 1, np.array([0.8, 0.0]))
    g.apply(0.0, 0.02)
    g.offer(0.02, 20_001, np.array([-1.0, 0.0]))
    out = g.apply(0.02, 0.02)
    assert out[0] == -lim and np.all(np.abs(out) <= lim)
    step = limit_step(np.array([0.8]), np.array([-1.0]), np.array([lim]), np.array([4.0]))
    assert step[0] == -lim
