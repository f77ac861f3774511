"""The state predictor for delayed corrections (gcs_service.core.predictor) against a reference
simulation of the delayed loop.

The reference steps the vehicle's dynamics, the service's core and the predictor themselves,
with a queue that holds each correction back d intervals, exactly as the live loop does with
SIM_CORR_DELAY_N = d in lockstep. It checks the derivation twice: the certificate's loop matrix
with the predictor (``predicted_loop_matrix``) is that simulation, step for step; and the
predictor makes the paper scenario's error smaller than the same delay without it."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from tolerance import assert_close, magnitude

from ftc_common.config import VehicleConfig
from ftc_common.model.closed_loop import VehicleDynamics
from ftc_common.model.gains import GainSet
from gcs_service.core.ftc import FtcCore, gamma_matrix
from gcs_service.core.predictor import DelayPredictor, predictor_model
from gcs_service.design.certify import predicted_loop_matrix, sampled_loop_matrix
from gcs_service.sim.delayed import delayed_scenario


def stepped(cfg: VehicleConfig, gains: GainSet, gamma: float, delay: int, f3: float,
            steps: int, seed: int = 3, law: str = "held") -> tuple[np.ndarray, np.ndarray]:
    """Trajectory of [x, core memory] from a random state, r = f = w = 0, no limits; and the
    same state's initial vector in the layout of ``predicted_loop_matrix``."""
    P, rates = cfg.plant, cfg.rates
    rng = np.random.default_rng(seed)
    x0 = rng.standard_normal(P.n)
    veh = VehicleDynamics(P, gains.Kx, gains.Kr, np.zeros(P.p), rates, gains.autopilot,
                          x0[None])
    core = FtcCore(P, gains, gamma_matrix(gamma, P.m), rates.dt_s, None, y_abs_max=1e300)
    mem0 = rng.standard_normal(core.memory.shape[1])
    core.memory[:] = mem0
    core.t_s = 0.0
    model = predictor_model(P, gains, rates, law=law)
    pred = DelayPredictor(model, rates.dt_s, None, max_delay=delay)
    # Corrections in flight at the start: q_0 .. q_d, the last one "computed from sample 0".
    q0 = rng.standard_normal((delay + 1, P.m))
    queue = deque(q0)
    dx0 = rng.standard_normal(P.n)
    # The law's estimates of the last N samples, h_i of sample -i (N = 1 held).
    N = model.slope[0] if model.slope else 1
    hist = rng.standard_normal((N, P.m))
    pred.dx[:] = dx0
    pred._uhat_prev = hist[0].copy()
    pred._k = 0
    E = pred._est.shape[0]
    for i in range(min(N, E)):
        pred._est[(-i) % E] = hist[i]
    pred._clean[:] = True
    pred._known = E
    dt_us = round(rates.dt_s * 1e6)
    for j in range(delay + 1):                  # q_j was sent for sample j - d
        pred._ring[(j - delay) % pred._ring.shape[0]] = q0[j]
    fw = np.zeros((1, veh.n_sub * (P.m + P.D.shape[1])))
    traj = np.empty((steps, P.n + core.memory.shape[1]))
    for k in range(steps):
        applied = queue.popleft()
        veh.advance(applied[None], fw, np.array([f3]))
        u_hat = core.step((k + 1) * rates.dt_s, veh.output(), veh.u_mean)[0].copy()
        queue.append(pred.step((k + 1) * dt_us, u_hat, delay))
        traj[k] = np.concatenate([veh.x[0], core.memory[0]])
    z0 = np.concatenate([x0, mem0, q0.ravel(), dx0, hist.ravel()])
    return traj, z0


@pytest.mark.parametrize("law", ["held", "slope"])
@pytest.mark.parametrize("delay,f3", [(1, 0.0), (6, 0.3), (30, 0.15)])
def test_the_certificate_matrix_is_the_stepped_loop(cfg: VehicleConfig, synth: GainSet,
                                                    delay: int, f3: float, law: str) -> None:
    """Both laws; with the slope law the delays straddle its horizon J = 25 (the weight
    min(d, J) saturates past it)."""
    G = gamma_matrix(10.0, cfg.plant.m)
    M0 = sampled_loop_matrix(cfg.plant, synth, cfg.rates, G, f3)
    model = predictor_model(cfg.plant, synth, cfg.rates, law=law)
    M = predicted_loop_matrix(M0, cfg.plant.m, delay, model)
    steps = 40
    traj, z = stepped(cfg, synth, 10.0, delay, f3, steps, law=law)
    k = traj.shape[1]
    want = np.empty_like(traj)
    for i in range(steps):
        z = M @ z
        want[i] = z[:k]
    assert_close(traj, want, rel=1e-9, scale=magnitude(traj, want))


def test_without_delay_the_matrix_is_the_sampled_loop(cfg: VehicleConfig, synth: GainSet
                                                      ) -> None:
    M0 = sampled_loop_matrix(cfg.plant, synth, cfg.rates, gamma_matrix(10.0, cfg.plant.m))
    model = predictor_model(cfg.plant, synth, cfg.rates)
    np.testing.assert_array_equal(predicted_loop_matrix(M0, cfg.plant.m, 0, model), M0)


def test_the_predictor_loop_has_the_lqr_poles_on_the_nominal_plant(cfg: VehicleConfig,
                                                                  synth: GainSet) -> None:
    """Smith-predictor form: on the nominal model the displacement's loop closes without delay.
    Its eigenvalues are those of Phi - Gamma_u K_c, inside the unit circle, and faster than the
    autopilot's own Phi."""
    model = predictor_model(cfg.plant, synth, cfg.rates)
    rho_cl = np.abs(np.linalg.eigvals(model.Phi - model.Gu @ model.Kc)).max()
    rho_ol = np.abs(np.linalg.eigvals(model.Phi)).max()
    assert rho_cl < rho_ol < 1.0


def test_the_predictor_makes_the_delayed_error_smaller(cfg: VehicleConfig, synth: GainSet
                                                       ) -> None:
    """The paper scenario's f2 window (8-20 s) with a 100 ms loop delay (25 intervals at
    250 Hz), the vehicle's limits on u_add, Gamma = 10: the RMS error per window with the
    predictor is below the error without it, and neither is below the run without delay."""
    res = delayed_scenario(cfg, synth, delays=(0, 25), predictor=(False, True), t_end_s=20.0,
                           gamma=10.0)
    base, plain, pred = (res.rms("f2", d, p) for d, p in ((0, False), (25, False), (25, True)))
    assert base < pred < plain, (base, pred, plain)
    assert pred < 0.75 * plain


def test_certify_prints_both_margins_with_their_plant_set(capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    from gcs_service.cli import main
    from support import GAINS_DIR, VTOL

    assert main(["certify", "--config", str(VTOL), "--gains", str(GAINS_DIR / "synth.toml"),
                 "--delay-sweep-ms", "8"]) == 0
    out = capsys.readouterr().out
    for how in ("without the predictor", "with the predictor (slope law)",
                "with the predictor (held law)"):
        assert (f"correction delay margin {how} >= 8 ms (2 samples, the sweep's "
                "limit), for the nominal plant and f3 in {0, 0.15, 0.3}") in out


def test_a_gap_advances_the_displacement_over_every_missing_interval(cfg: VehicleConfig,
                                                                     synth: GainSet) -> None:
    """Missing samples: the vehicle keeps the last correction in force, and so would the loop
    without delay (no correction arrives for a sample that was not received), so each missing
    interval adds its deficit ring[j - 1 - d] - u^_prev, not only the last one."""
    model = predictor_model(cfg.plant, synth, cfg.rates)
    dt_us = round(cfg.rates.dt_s * 1e6)
    d, gap = 3, 6
    p = DelayPredictor(model, cfg.rates.dt_s)
    u0, u1 = np.array([0.4, -0.2]), np.array([0.5, -0.1])
    c0 = p.step(0, u0, d)
    ring = {j: np.zeros(model.m) for j in range(-d - 1, 0)} | {0: c0}
    ring |= {j: c0 for j in range(1, gap)}         # no correction sent: c0 stays in force
    dx = np.zeros(model.n)
    for j in range(1, gap + 1):
        dx = model.Phi @ dx + model.Gu @ (ring[j - 1 - d] - u0)
    p.step(gap * dt_us, u1, d)
    assert_close(p.dx, dx, rel=1e-9, scale=magnitude(dx))
    # The single-interval update this replaces would leave a displacement far from it.
    one = model.Phi @ np.zeros(model.n) + model.Gu @ (ring[gap - 1 - d] - u0)
    assert np.linalg.norm(one - dx) > 0.1 * np.linalg.norm(dx)
