"""Gain synthesis and certification: the paper's numbers, our synthesized gains, the sampled loop.

Every check is numerical: eigenvalues, LMI residuals, spectral radii, and an independent
re-derivation of the sampled closed loop that ``certify`` relies on.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from ftc_common.config import VehicleConfig
from ftc_common.errors import SynthesisError
from ftc_common.model.gains import GainSet
from ftc_common.model.discrete import dc_gain, spectral_radius, zoh
from gcs_service.design import synthesis as syn
from gcs_service.design.certify import certify, sampled_loop_matrix, synthesize
from gcs_service.core.ftc import gamma_matrix
from gcs_service.sim.simulate import simulate
from tolerance import assert_close, magnitude

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def synth_file(synth: GainSet) -> GainSet:
    return synth


@pytest.fixture(scope="session")
def synthesized(cfg: VehicleConfig) -> GainSet:
    gains, _ = synthesize(cfg)
    return gains


def configured_gammas(cfg: VehicleConfig) -> list[np.ndarray]:
    m = cfg.plant.m
    return [gamma_matrix(g, m) for g in cfg.ftc.gammas] + [gamma_matrix(cfg.ftc.gamma, m)]


def sorted_eigs(M: np.ndarray) -> np.ndarray:
    ev = np.linalg.eigvals(M)
    return ev[np.lexsort((ev.imag, ev.real))]


# ------------------------------------------------------------------ the paper's printed numbers


def test_feedforward_17_reproduces_the_paper_kr(cfg: VehicleConfig, paper: GainSet) -> None:
    P = cfg.plant
    Kr = syn.feedforward(P.A, P.B, P.C, paper.Kx)
    # The paper prints Kr to 4 decimals: the tolerance is that printing precision.
    np.testing.assert_allclose(Kr, paper.Kr, rtol=0, atol=1e-4)


def test_open_loop_eigenvalues(cfg: VehicleConfig) -> None:
    expected = np.array([-6.83, -2.55, -1.01 - 1.51j, -1.01 + 1.51j])
    got = sorted_eigs(cfg.plant.A)
    # Quoted to 2 decimals: the tolerance is that precision.
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), atol=1e-2)


def test_paper_kx_is_stable_only_in_continuous_time(cfg: VehicleConfig, paper: GainSet) -> None:
    P = cfg.plant
    ev = np.linalg.eigvals(P.A + P.B @ paper.Kx)
    osc = ev[np.argmax(np.abs(ev.imag))]
    # Quoted values (-1.47 +/- 87.6j, rho 1.05 and 1.002): tolerances are their last digit.
    assert abs(osc.real - (-1.47)) < 0.01
    assert abs(abs(osc.imag) - 87.6) < 0.05
    assert np.all(ev.real < 0)

    cert = certify(paper, cfg)
    assert cfg.rates.autopilot_rate_hz == 250.0
    rho_250 = cert["rho_autopilot_zoh_if_discrete"]
    assert rho_250 > 1.0
    assert rho_250 == pytest.approx(1.05, abs=0.005)
    # Independently, with model.zoh: unstable at 250 Hz and 1 kHz, stable at 5 kHz.
    rho = {hz: spectral_radius(zoh(P.A, P.B, 1.0 / hz).Phi + zoh(P.A, P.B, 1.0 / hz).Gamma
                               @ paper.Kx) for hz in (250.0, 1000.0, 5000.0)}
    assert rho[250.0] == pytest.approx(rho_250, rel=1e-10)      # the same radius, twice
    assert rho[1000.0] == pytest.approx(1.002, abs=5e-4)
    assert rho[5000.0] < 1.0


def test_paper_gain_set_passes_with_a_continuous_autopilot(cfg: VehicleConfig,
                                                           paper: GainSet) -> None:
    cert = certify(paper, cfg)
    assert paper.autopilot == "continuous"
    assert cert["passed"] is True
    assert all(cert["checks"].values())


def test_printed_sign_of_22_is_corrected(cfg: VehicleConfig, paper: GainSet) -> None:
    """(22) prints A + BKC; the loop run by (6)/(23) is A - BKC, which the paper's K stabilizes."""
    P = cfg.plant
    minus = np.linalg.eigvals(P.A - P.B @ paper.K @ P.C)
    plus = np.linalg.eigvals(P.A + P.B @ paper.K @ P.C)
    assert minus.real.max() < -0.5
    assert plus.real.max() > 0.0


# ------------------------------------------------------------------ our synthesized gains


def test_synthesize_returns_a_certified_gain_set(cfg: VehicleConfig, synthesized: GainSet) -> None:
    cert = synthesized.certificate
    assert cert is not None
    assert cert["passed"] is True
    assert len(cert["checks"]) >= 10
    assert all(v is True for v in cert["checks"].values()), cert["checks"]
    for name, lmi in cert["lmi"].items():
        assert lmi["max_eig"], name
        for block, value in lmi["max_eig"].items():
            assert value < -syn.LMI_TOL, (name, block, value)
    for g in cert["gamma"].values():
        assert g["rho_sampled_loop"] < 1.0


def test_synthesized_gains_are_stable_and_in_the_region(cfg: VehicleConfig,
                                                        synthesized: GainSet) -> None:
    P, s = cfg.plant, cfg.synthesis
    g = synthesized
    assert np.linalg.eigvals(P.A - g.L @ P.C).real.max() < 0
    ev = np.linalg.eigvals(P.A + P.B @ g.Kx)
    assert ev.real.max() < 0
    # The interior-point solution meets the region to the solver's tolerance, relative to the
    # region's size (its radius, tens of rad/s).
    tol = 1e-6 * s.region_radius_rad_s
    assert np.all(ev.real <= -s.region_decay_rad_s + tol)
    assert np.all(np.abs(ev) <= s.region_radius_rad_s + tol)
    theta = np.deg2rad(s.region_damping_deg)
    # |arg(-lambda)| <= theta  <=>  |Im| <= -Re tan(theta)
    assert np.all(np.abs(ev.imag) <= -ev.real * np.tan(theta) + tol)
    assert np.linalg.norm(g.Kx, 2) <= s.max_gain_norm
    # Kr is (17) of the synthesized Kx.
    assert_close(g.Kr, syn.feedforward(P.A, P.B, P.C, g.Kx), rel=1e-12)


def test_synthesized_k_inverts_the_dc_gain(cfg: VehicleConfig, synthesized: GainSet) -> None:
    G0 = dc_gain(cfg.plant)
    np.testing.assert_allclose(G0, -cfg.plant.C @ np.linalg.solve(cfg.plant.A, cfg.plant.B))
    # K is a (pseudo-)inverse of G0: K G0 = I up to the conditioning of G0, relative to the
    # magnitude of the product's terms.
    K = synthesized.K
    assert_close(K @ G0, np.eye(cfg.plant.m), rel=1e-8, scale=magnitude(np.abs(K) @ np.abs(G0)))


def test_synthesized_filter_and_sampled_loop_stable_for_every_gamma(
        cfg: VehicleConfig, synthesized: GainSet) -> None:
    P = cfg.plant
    for G in configured_gammas(cfg):
        filt = P.A - P.B @ (G - np.eye(P.m)) @ synthesized.K @ P.C
        assert np.linalg.eigvals(filt).real.max() < 0, np.diag(G)
        rho = spectral_radius(sampled_loop_matrix(P, synthesized, cfg.rates, G))
        assert rho < 1.0, (np.diag(G), rho)
    d = zoh(P.A, P.B, 1.0 / cfg.rates.autopilot_rate_hz)
    assert spectral_radius(d.Phi + d.Gamma @ synthesized.Kx) < 1.0


def test_checked_in_synth_file_passes_certify(cfg: VehicleConfig, synth_file: GainSet) -> None:
    cert = certify(synth_file, cfg)        # recomputed, not read from the file
    assert cert["passed"] is True
    assert all(cert["checks"].values())
    assert cert["rho_autopilot_zoh"] < 1.0
    stored = synth_file.certificate
    assert stored is not None and stored["passed"] is True
    for label, g in cert["gamma"].items():
        # Stored on another machine: the radius (of order 1) of a 20 x 20 loop matrix, to 1e-9
        # of itself, which allows for an eigenvalue's sensitivity to rounding.
        assert g["rho_sampled_loop"] == pytest.approx(stored["gamma"][label]["rho_sampled_loop"],
                                                      rel=1e-9)
    K, G0 = synth_file.K, dc_gain(cfg.plant)
    assert_close(K @ G0, np.eye(cfg.plant.m), rel=1e-8, scale=magnitude(np.abs(K) @ np.abs(G0)))


# ------------------------------------------------------------------ LMI (10)


def test_lmi_10_infeasible_for_identity_weights(cfg: VehicleConfig) -> None:
    P = cfg.plant
    with pytest.raises(SynthesisError) as info:
        syn.observer_gain(P.A, P.C, np.eye(P.n), np.eye(P.p))
    msg = str(info.value)
    assert "(10)" in msg and "infeasible" in msg
    assert "\n" not in msg


def test_lmi_10_feasible_for_configured_weights(cfg: VehicleConfig) -> None:
    P = cfg.plant
    Q, R = 0.01 * np.eye(P.n), 10.0 * np.eye(P.p)
    L, rec = syn.observer_gain(P.A, P.C, Q, R)
    assert L.shape == (P.n, P.p)
    assert rec.objective is not None and rec.objective > 0
    assert max(rec.max_eig.values()) < -syn.LMI_TOL
    assert np.linalg.eigvals(P.A - L @ P.C).real.max() < 0


# ------------------------------------------------------------------ the printed recipe (36)


def test_paper36_recipe_gives_an_unstable_gamma10_filter(cfg: VehicleConfig,
                                                         synth_file: GainSet) -> None:
    P, s = cfg.plant, cfg.synthesis
    K36, rec = syn.additive_gain_paper36(P.A, P.B, P.C, P.D, delta=s.delta, gamma=s.gamma)
    assert max(rec.max_eig.values()) < 0         # the LMIs hold ...
    filt10 = P.A - 9.0 * P.B @ K36 @ P.C          # ... but the Gamma = 10 filter is unstable
    assert np.linalg.eigvals(filt10).real.max() > 0
    gains = dataclasses.replace(synth_file, name="paper36", K=K36, certificate=None)
    cert = certify(gains, cfg)
    assert cert["passed"] is False
    failed = {k for k, ok in cert["checks"].items() if not ok}
    assert "filter Gamma=diag(10, 10) Hurwitz" in failed
    assert cert["checks"]["filter Gamma=diag(1, 1) Hurwitz"] is True


# ------------------------------------------------------------------ the sampled loop, re-derived


def _foh_vanloan(F: np.ndarray, G: np.ndarray, T: float) -> tuple[np.ndarray, ...]:
    """x(T) = Phi x0 + H0 v0 + H1 v1 for v linear on [0, T], via a different Van Loan block."""
    n, k = G.shape
    M = np.zeros((n + 2 * k, n + 2 * k))
    M[:n, :n] = F
    M[:n, n:n + k] = G
    M[n:n + k, n + k:] = np.eye(k)
    E = sla.expm(M * T)
    Phi, G0, G1 = E[:n, :n], E[:n, n:n + k], E[:n, n + k:]
    # G0 = int_0^T e^{F s} ds G;  G1 = int_0^T e^{F (T - s)} G s ds.
    return Phi, G0 - G1 / T, G1 / T


def _hand_built_loop(cfg: VehicleConfig, gains: GainSet, G: np.ndarray) -> np.ndarray:
    """One telemetry interval of vehicle (discrete autopilot, one update per interval) + core."""
    P = cfg.plant
    n, m, p = P.n, P.m, P.p
    T = cfg.rates.dt_s
    A, B, C, L, K, Kx = P.A, P.B, P.C, gains.L, gains.K, gains.Kx
    E = sla.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * T)
    Phi, Gam = E[:n, :n], E[:n, n:]
    Eo = sla.expm(np.block([[A - L @ C, B], [np.zeros((m, n + m))]]) * T)
    Phi_o, Gam_o = Eo[:n, :n], Eo[:n, n:]
    _, H0, H1 = _foh_vanloan(A - L @ C, L, T)
    BGK = B @ (G - np.eye(m)) @ K
    Phi_d, J0, J1 = _foh_vanloan(A - BGK @ C, L - BGK, T)

    def step(z: np.ndarray) -> np.ndarray:
        x, xh, de = z[:n], z[n:2 * n], z[2 * n:3 * n]
        yp, eyp, ua = z[3 * n:3 * n + p], z[3 * n + p:3 * n + 2 * p], z[3 * n + 2 * p:]
        u = Kx @ x + ua                      # held over the interval (r = 0)
        x1 = Phi @ x + Gam @ u
        y = C @ x1
        xh1 = Phi_o @ xh + Gam_o @ u + H0 @ yp + H1 @ y
        ey = y - C @ xh1
        de1 = Phi_d @ de + J0 @ eyp + J1 @ ey
        ua1 = -G @ K @ (ey + C @ de1)
        return np.concatenate([x1, xh1, de1, y, ey, ua1])

    dim = 3 * n + 2 * p + m
    return np.column_stack([step(e) for e in np.eye(dim)])


@pytest.mark.parametrize("gamma", [1.0, 10.0])
def test_sampled_loop_matrix_matches_a_hand_built_loop(cfg: VehicleConfig, synth_file: GainSet,
                                                       gamma: float) -> None:
    assert synth_file.autopilot == "discrete"
    assert cfg.rates.autopilot_rate_hz == cfg.rates.telemetry_rate_hz   # one update per interval
    G = gamma * np.eye(cfg.plant.m)
    M = sampled_loop_matrix(cfg.plant, synth_file, cfg.rates, G)
    H = _hand_built_loop(cfg, synth_file, G)
    assert M.shape == H.shape == (20, 20)
    # Built by two routes from the same blocks (entries up to ~16 for Gamma = 10; measured
    # difference 2e-15): to 1e-12 of the largest entry; the radius to 1e-9 of itself.
    assert_close(M, H, rel=1e-12)
    assert spectral_radius(M) == pytest.approx(spectral_radius(H), rel=1e-9)


@pytest.mark.parametrize("which", ["paper", "synth"])
def test_stepping_the_loop_matrix_reproduces_simulate(cfg: VehicleConfig, paper: GainSet,
                                                      synth_file: GainSet, which: str) -> None:
    gains = paper if which == "paper" else synth_file
    P = cfg.plant
    n, m, p = P.n, P.m, P.p
    rng = np.random.default_rng(42)
    x0 = rng.uniform(-0.05, 0.05, size=n)
    scen = dataclasses.replace(cfg.scenario, duration_s=2.0, x0=x0, u_ref=np.zeros(m),
                               faults=(), disturbance=(), sensor_noise_std=np.zeros(p))
    gamma = 10.0
    res = simulate(P, gains, cfg.rates, [scen], cfg.ftc, gamma=gamma)
    M = sampled_loop_matrix(P, gains, cfg.rates, gamma * np.eye(m))
    # State after core.reset(0, y0): x^ = C+ y0, De = 0, y_prev = y0, ey_prev = 0, u_add = 0.
    y0 = P.C @ x0
    z = np.concatenate([x0, np.linalg.pinv(P.C) @ y0, np.zeros(n), y0, np.zeros(p), np.zeros(m)])
    ys, uas, eys = [], [], []
    for _ in range(len(res.t_s) - 1):
        uas.append(z[-m:].copy())
        z = M @ z
        ys.append(z[3 * n:3 * n + p])        # y_prev after the step is y at this sample
        eys.append(z[3 * n + p:3 * n + 2 * p])
    # The limits never bind here, so the linear map is the loop.
    assert np.abs(res.u_add).max() < 0.5 * cfg.ftc.u_add_rate_limit_per_s.min() * cfg.rates.dt_s
    assert np.abs(res.y[1:, 0]).max() > 1e-3              # something actually moves
    # A linear loop driven by its initial state alone: every signal is exact to rounding
    # relative to the state's magnitude (the largest |y|, 0.07 here; measured difference 1e-15).
    drive = magnitude(res.y)
    assert_close(np.array(ys), res.y[1:, 0], rel=1e-10, scale=drive)
    assert_close(np.array(eys), res.e_y[1:, 0], rel=1e-10, scale=drive)
    assert_close(np.array(uas), res.u_add[:-1, 0], rel=1e-10, scale=drive)
