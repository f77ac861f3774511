"""The certified correction-delay margin against a simulation of the delayed loop.

The margin comes from the eigenvalues of the loop matrix augmented with the corrections in
flight (``gcs_service.design.certify.delay_margin``); the reference here steps the vehicle's
dynamics and the service's core themselves, with a queue that holds each correction back,
from a random initial state, and watches the state grow or decay."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from ftc_common.config import VehicleConfig
from ftc_common.model.closed_loop import VehicleDynamics
from ftc_common.model.gains import GainSet
from gcs_service.core.ftc import FtcCore, gamma_matrix
from gcs_service.design.certify import delay_margin, delayed_loop_matrix, sampled_loop_matrix

F3 = (0.0, 0.15, 0.3)


def simulate_delayed(cfg: VehicleConfig, gains: GainSet, gamma: float, delay: int,
                     steps: int) -> np.ndarray:
    """||[x, service memory]|| at every step, one column per f3 in F3, r = f = w = 0."""
    P, rates = cfg.plant, cfg.rates
    N, m = len(F3), P.m
    rng = np.random.default_rng(7)
    veh = VehicleDynamics(P, gains.Kx, gains.Kr, np.zeros(P.p), rates, gains.autopilot,
                          np.tile(rng.standard_normal(P.n), (N, 1)))
    core = FtcCore(P, gains, gamma_matrix(gamma, m), rates.dt_s, None, batch=N, y_abs_max=1e300)
    core.memory[:] = np.tile(rng.standard_normal(core.memory.shape[1]), (N, 1))
    core.t_s = 0.0
    queue: deque[np.ndarray] = deque(np.zeros((N, m)) for _ in range(delay + 1))
    fw = np.zeros((N, veh.n_sub * (m + P.D.shape[1])))
    f3 = np.array(F3)
    norms = np.empty((steps, N))
    for k in range(steps):
        veh.advance(queue.popleft(), fw, f3)
        queue.append(core.step((k + 1) * rates.dt_s, veh.output(), veh.u_mean).copy())
        norms[k] = np.hypot(np.linalg.norm(veh.x, axis=1), np.linalg.norm(core.memory, axis=1))
    return norms


def test_no_delay_is_the_sampled_loop(cfg: VehicleConfig, synth: GainSet) -> None:
    G = gamma_matrix(10.0, cfg.plant.m)
    M0 = sampled_loop_matrix(cfg.plant, synth, cfg.rates, G)
    assert np.array_equal(sampled_loop_matrix(cfg.plant, synth, cfg.rates, G, 0.0), M0)
    assert np.array_equal(delayed_loop_matrix(M0, cfg.plant.m, 0), M0)
    # d = 3: three more corrections in flight, and the plant sees the oldest.
    M3 = delayed_loop_matrix(M0, cfg.plant.m, 3)
    assert M3.shape == (M0.shape[0] + 3 * cfg.plant.m,) * 2


def test_the_margin_agrees_with_a_simulated_sweep(cfg: VehicleConfig, paper: GainSet) -> None:
    """The paper's gains with Gamma = 1000 have a finite margin inside 300 ms: the loop with
    the margin's delay decays for every covered f3, and one sample more grows for one."""
    dm = delay_margin(cfg.plant, paper, cfg.rates, gamma_matrix(1000.0, cfg.plant.m),
                      sweep_s=0.3, f3_values=F3)
    assert dm["bounded"] and 0 < dm["samples"] < dm["sweep_samples"]
    assert dm["rho_at_margin"] < 1.0 <= dm["rho_first_unstable"]
    assert dm["ms"] == pytest.approx(dm["samples"] * cfg.rates.dt_s * 1e3)
    steps = 20_000
    # Decay or growth over 18 000 steps at the measured spectral radii is a factor of
    # rho^18000: < 1e-6 below the margin, > 1e6 above it; the transient is long gone.
    stable = simulate_delayed(cfg, paper, 1000.0, dm["samples"], steps)
    unstable = simulate_delayed(cfg, paper, 1000.0, dm["samples"] + 1, steps)
    grow_stable = stable[-1] / stable[2000]
    grow_unstable = unstable[-1] / unstable[2000]
    assert np.all(grow_stable < 1e-3), grow_stable
    assert np.any(grow_unstable > 1e3), grow_unstable


def test_the_shipped_gains_keep_a_300_ms_margin(cfg: VehicleConfig, synth: GainSet) -> None:
    """The observer is driven by the applied input, so the correction does not feed back into
    the residual on the nominal plant; only the parameter fault closes a loop through it. With
    Gamma = 10 no delay up to 300 ms destabilises the synthesized set."""
    dm = delay_margin(cfg.plant, synth, cfg.rates, gamma_matrix(10.0, cfg.plant.m),
                      sweep_s=0.3, f3_values=F3)
    assert not dm["bounded"] and dm["samples"] == dm["sweep_samples"] == 75
    assert dm["rho_at_margin"] < 1.0
