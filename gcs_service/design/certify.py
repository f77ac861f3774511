"""Synthesize a complete gain set and certify any gain set, as it is actually run.

A certificate records, for a gain set and a vehicle configuration:

* the solver status and the largest eigenvalue of every LMI at its solution (must be < 0);
* eig(A - L C), eig(A + B Kx), and eig(A - B (Gamma - I) K C) for every configured Gamma;
* the spectral radius of A + B Kx sampled with a zero-order hold at the autopilot rate;
* the spectral radius of the whole sampled loop (vehicle, autopilot, observer, Delta-e filter
  and correction, at the telemetry rate) for every Gamma, obtained by probing the very step
  functions the simulator and the processes run;
* the gain of the autopilot loop from the actuator faults, and from the disturbance, to the
  tracking error e = r - y, as it runs (ZOH at the autopilot rate, or in continuous time): its
  peak over a frequency grid, refined around the peak, and its DC value. For a gain set
  designed in discrete time the disturbance's peak must stay below the bound its LMI
  certified.

A gain set passes when every one of these says "stable". Invariant: no I/O here.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from ftc_common.config import Plant, Rates, VehicleConfig
from ftc_common.errors import SynthesisError
from ftc_common.model.gains import GainSet
from ftc_common.model.discrete import spectral_abscissa, spectral_radius, zoh
from ftc_common.model.closed_loop import VehicleDynamics

from gcs_service.design import synthesis as syn
from gcs_service.core.ftc import FtcCore, gamma_matrix
from gcs_service.core.predictor import LAWS, PredictorModel, predictor_model

FloatArray = NDArray[np.float64]


def _eigs(M: FloatArray) -> list[list[float]]:
    ev = np.linalg.eigvals(M)
    ev = ev[np.lexsort((ev.imag, ev.real))]
    return [[float(v.real), float(v.imag)] for v in ev]


def sampled_loop_matrix(plant: Plant, gains: GainSet, rates: Rates, gamma: FloatArray,
                        f3: float = 0.0) -> FloatArray:
    """The linear map of one telemetry interval of the closed loop, with r = 0, f = 0, w = 0,
    and the plant under the parameter fault ``f3`` (dA = A f3; the service keeps the nominal
    model).

    The state is [x (n), service memory (2n + 2p), u_add (m)]. It is probed through
    ``VehicleDynamics.advance`` and ``FtcCore.step`` with one batch column per state entry, so
    it is the loop as implemented, not a re-derivation.
    """
    n, m, p = plant.n, plant.m, plant.p
    dim = n + 2 * n + 2 * p + m
    basis = np.eye(dim)
    veh = VehicleDynamics(plant, gains.Kx, gains.Kr, np.zeros(p), rates, gains.autopilot,
                          basis[:, :n])
    core = FtcCore(plant, gains, gamma, rates.dt_s, None, batch=dim)
    core.memory[:] = basis[:, n:n + 2 * n + 2 * p]
    core.t_s = 0.0
    u_add = basis[:, -m:].copy()
    d = plant.D.shape[1]
    veh.advance(u_add, np.zeros((dim, veh.n_sub * (m + d))), np.full(dim, float(f3)))
    core.step(rates.dt_s, veh.output(), veh.u_mean)
    nxt = np.hstack([veh.x, core.memory, core.u_add])
    return nxt.T   # column form: z_next = M z


def delayed_loop_matrix(M0: FloatArray, m: int, delay: int) -> FloatArray:
    """The loop of ``M0`` (:func:`sampled_loop_matrix`, state [s, u]) with the correction
    held back ``delay`` telemetry intervals: the u_add computed from sample k is applied over
    (t_{k+d}, t_{k+d+1}].

    With ``M0 = [[A_s, B_s], [C_s, D_s]]`` (s the plant and service state, u the correction
    applied over the next interval) the state becomes [s, u_0 ... u_d], u_j to be applied j
    intervals from now, and one interval maps s' = A_s s + B_s u_0, u_j' = u_{j+1} (j < d),
    u_d' = C_s s + D_s u_0. ``delay = 0`` gives ``M0``.
    """
    k = M0.shape[0] - m
    dim = k + m * (delay + 1)
    M = np.zeros((dim, dim))
    M[:k, :k] = M0[:k, :k]
    M[:k, k:k + m] = M0[:k, k:]
    for j in range(delay):
        M[k + j * m:k + (j + 1) * m, k + (j + 1) * m:k + (j + 2) * m] = np.eye(m)
    M[dim - m:, :k] = M0[k:, :k]
    M[dim - m:, k:k + m] = M0[k:, k:]
    return M


def predicted_loop_matrix(M0: FloatArray, m: int, delay: int, model: PredictorModel
                          ) -> FloatArray:
    """:func:`delayed_loop_matrix` with the corrections computed by the state predictor
    (:class:`~gcs_service.core.predictor.DelayPredictor`, without limits) for the moment they
    are applied. ``delay = 0`` gives ``M0`` (the predictor is not used without delay).

    State [s, q_0 ... q_d, dx, h_0 ... h_{N-1}]: q_j the correction applied j intervals from
    now, dx the predictor's displacement, h_i the law's correction of the sample i before the
    coming one (N = 1 for the held law, the slope's window for the slope law). One interval
    maps (docs/mathematics.md):

        s'  = A_s s + B_s q_0
        u^' = C_s s + D_s q_0                       (the law (39) at the new sample)
        dx' = Phi dx + Gamma_u (q_0 - h_0)
        v'  = (u^' - h_{N-1}) / N                   (0 for the held law)
        q_j' = q_{j+1}  (j < d),
        q_d' = u^' - K_c (Phi^d dx' + H_d [q_1 ... q_d] - S_d u^') + W_d v'
        h_0' = u^',  h_i' = h_{i-1}
    """
    if delay == 0:
        return M0.copy()
    k = M0.shape[0] - m
    n = model.n
    N = model.slope[0] if model.slope is not None else 1
    As, Bs, Cs, Ds = M0[:k, :k], M0[:k, k:], M0[k:, :k], M0[k:, k:]
    Pd, H, S = model.horizon(delay)
    iq = k                                   # q_0 at iq, q_j at iq + j m
    ix = k + m * (delay + 1)
    iu = ix + n                              # h_i at iu + i m
    dim = iu + m * N
    M = np.zeros((dim, dim))
    M[:k, :k] = As
    M[:k, iq:iq + m] = Bs
    for j in range(delay):
        M[iq + j * m:iq + (j + 1) * m, iq + (j + 1) * m:iq + (j + 2) * m] = np.eye(m)
    # u^' and dx' as rows over the old state
    U = np.zeros((m, dim))
    U[:, :k] = Cs
    U[:, iq:iq + m] = Ds
    X = np.zeros((n, dim))
    X[:, ix:ix + n] = model.Phi
    X[:, iq:iq + m] = model.Gu
    X[:, iu:iu + m] = -model.Gu
    M[ix:ix + n] = X
    M[iu:iu + m] = U
    for i in range(1, N):
        M[iu + i * m:iu + (i + 1) * m, iu + (i - 1) * m:iu + i * m] = np.eye(m)
    # q_d' = u^' - K_c (Phi^d dx' + H_d [q_1..q_d] - S_d u^') + W_d v'
    pred = Pd @ X - S @ U
    pred[:, iq + m:iq + m * (delay + 1)] += H
    row = U - model.Kc @ pred
    if model.slope is not None:
        V = U.copy()
        V[:, iu + (N - 1) * m:iu + N * m] -= np.eye(m)
        row = row + model.slope_weight(delay) @ (V / N)
    M[iq + delay * m:iq + (delay + 1) * m] = row
    return M


def delay_margin(plant: Plant, gains: GainSet, rates: Rates, gamma: FloatArray, *,
                 sweep_s: float = 0.3, f3_values: Sequence[float] = (0.0, 0.15, 0.3),
                 predictor: PredictorModel | None = None) -> dict[str, Any]:
    """The largest correction delay d (telemetry intervals) such that the delayed loop is
    stable, rho(M(d')) < 1, for every d' <= d and every parameter fault in ``f3_values``;
    with ``predictor``, the loop whose corrections come from the state predictor
    (:func:`predicted_loop_matrix`) with that model's law (stored as ``law``, and the slope
    law's N and J).

    Swept from 0 to ``sweep_s`` (rounded down to intervals); ``bounded`` says whether an
    unstable delay was found inside the sweep. If not, the margin is at least the sweep.
    """
    h = rates.dt_s
    top = int(np.floor(sweep_s / h + 1e-9))
    loops = {f: sampled_loop_matrix(plant, gains, rates, gamma, f) for f in f3_values}

    def loop(M0: FloatArray, delay: int) -> FloatArray:
        if predictor is None:
            return delayed_loop_matrix(M0, plant.m, delay)
        return predicted_loop_matrix(M0, plant.m, delay, predictor)

    worst: list[float] = []
    first_unstable: int | None = None
    for delay in range(top + 1):
        worst.append(max(float(np.abs(sla.eigvals(loop(M0, delay), overwrite_a=True,
                                                   check_finite=False)).max())
                         for M0 in loops.values()))
        if not worst[-1] < 1.0:
            first_unstable = delay
            break
    margin = (first_unstable - 1) if first_unstable is not None else top
    return {"samples": margin, "ms": margin * h * 1e3, "bounded": first_unstable is not None,
            "sweep_samples": top, "sweep_ms": top * h * 1e3,
            "f3_covered": [float(f) for f in f3_values],
            "predictor": predictor is not None,
            **({} if predictor is None else {"law": predictor.law}),
            **({} if predictor is None or predictor.slope is None else
               {"slope_window_samples": predictor.slope[0],
                "slope_horizon_samples": predictor.slope[1]}),
            "rho_at_margin": worst[margin] if margin >= 0 else None,
            "rho_first_unstable": worst[-1] if first_unstable is not None else None}


def _perturbation_model(plant: Plant, gains: GainSet, rates: Rates, channel: str
                        ) -> tuple[FloatArray, FloatArray, FloatArray, float | None]:
    """(A_cl, B_p, C_z, h) of the autopilot loop from the actuator faults f (``channel``
    "fault") or the disturbance w ("disturbance") to y: discrete (ZOH at the autopilot rate,
    h its interval) or continuous (h None)."""
    m = plant.m
    cols = slice(0, m) if channel == "fault" else slice(m, None)
    if gains.autopilot == "discrete":
        h = 1.0 / rates.autopilot_rate_hz
        d = zoh(plant.A, np.hstack([plant.B, plant.D]), h)
        return d.Phi + d.Gamma[:, :m] @ gains.Kx, d.Gamma[:, cols], plant.C, h
    return (plant.A + plant.B @ gains.Kx, np.hstack([plant.B, plant.D])[:, cols], plant.C,
            None)


def peak_gain(Acl: FloatArray, Bp: FloatArray, Cz: FloatArray, h: float | None,
              points: int = 4000) -> dict[str, float]:
    """Largest singular value of Cz (zI - Acl)^-1 Bp over z = exp(j w h) (discrete, interval h)
    or of Cz (jw I - Acl)^-1 Bp (continuous, h None), and where it peaks.

    Evaluated on ``points`` log-spaced frequencies from 1e-3 rad/s to the Nyquist frequency
    (1e4 rad/s in continuous time), and at 0; then refined between the grid's neighbours of
    the peak. The result is a lower bound of the H-infinity norm, exact to the refinement's
    tolerance when the peak is where the grid found it.
    """
    n = Acl.shape[0]
    top = np.pi / h if h is not None else 1e4

    def sigma(w: FloatArray) -> FloatArray:
        s = np.exp(1j * w * h) if h is not None else 1j * w
        M = s[:, None, None] * np.eye(n) - Acl[None]
        H = Cz[None] @ np.linalg.solve(M, np.broadcast_to(Bp, (w.size, *Bp.shape)))
        return np.linalg.svd(H, compute_uv=False)[:, 0]

    grid = np.concatenate([[0.0], np.logspace(-3, np.log10(top), points)])
    vals = sigma(grid)
    i = int(np.argmax(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    peak, at = float(vals[i]), float(grid[i])
    if hi > lo:
        res = minimize_scalar(lambda w: -float(sigma(np.array([w]))[0]), bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-9 * max(hi, 1.0)})
        if -res.fun > peak:
            peak, at = float(-res.fun), float(res.x)
    return {"peak": peak, "at_rad_s": at, "dc": float(vals[0]), "grid_points": points}


def perturbation_gain(plant: Plant, gains: GainSet, rates: Rates, channel: str,
                      points: int = 4000) -> dict[str, float]:
    """:func:`peak_gain` of the autopilot loop as it runs, from the actuator faults
    (``channel`` "fault") or the disturbance ("disturbance") to e = r - y."""
    return peak_gain(*_perturbation_model(plant, gains, rates, channel), points)


def certify(gains: GainSet, cfg: VehicleConfig, lmi_records: Sequence[syn.LmiRecord] = (),
            gammas: Sequence[FloatArray] | None = None, *,
            delay_sweep_s: float | None = None) -> dict[str, Any]:
    """Build the certificate of ``gains`` for ``cfg``; ``passed`` says whether it holds.

    With ``delay_sweep_s``, each Gamma's entry also holds its :func:`delay_margin` over that
    sweep, without the predictor (``delay_margin``) and with it (``delay_margin_predicted``):
    information, not a check. The margins say which delays the loop survives; the service
    schedules Gamma from them and goes to monitor-only beyond the largest."""
    P, rates = cfg.plant, cfg.rates
    m = P.m
    if gammas is None:
        gammas = [gamma_matrix(g, m) for g in cfg.ftc.gammas] + [gamma_matrix(cfg.ftc.gamma, m)]
    uniq: dict[tuple[float, ...], FloatArray] = {}
    for G in gammas:
        uniq.setdefault(tuple(np.round(np.diag(G), 9)), G)
    checks: dict[str, bool] = {}
    cert: dict[str, Any] = {"gain_set": gains.name, "autopilot": gains.autopilot,
                            "telemetry_rate_hz": rates.telemetry_rate_hz,
                            "autopilot_rate_hz": rates.autopilot_rate_hz}
    lmis = {}
    for rec in lmi_records:
        lmis[rec.name] = rec.as_dict()
        checks[f"LMI {rec.name}"] = max(rec.max_eig.values()) < -syn.LMI_TOL
    if lmis:
        cert["lmi"] = lmis
    obs = P.A - gains.L @ P.C
    cl = P.A + P.B @ gains.Kx
    cert["eig_A_minus_LC"] = _eigs(obs)
    cert["eig_A_plus_BKx"] = _eigs(cl)
    checks["A - LC Hurwitz"] = spectral_abscissa(obs) < 0
    checks["A + BKx Hurwitz"] = spectral_abscissa(cl) < 0
    if gains.autopilot == "discrete":
        d = zoh(P.A, P.B, 1.0 / rates.autopilot_rate_hz)
        rho = spectral_radius(d.Phi + d.Gamma @ gains.Kx)
        cert["rho_autopilot_zoh"] = rho
        checks["autopilot loop stable at its rate"] = rho < 1
    else:
        # Reported for information: why this gain set needs a continuous autopilot.
        d = zoh(P.A, P.B, 1.0 / rates.autopilot_rate_hz)
        cert["rho_autopilot_zoh_if_discrete"] = spectral_radius(d.Phi + d.Gamma @ gains.Kx)
    if checks["A + BKx Hurwitz"] and (gains.autopilot != "discrete"
                                      or checks["autopilot loop stable at its rate"]):
        gains_to_e = {ch: perturbation_gain(P, gains, rates, ch)
                      for ch in ("fault", "disturbance")}
        # The design LMI's bound: from this solve, or as stored with the gain set (re-checked).
        stored = (gains.certificate or {}).get("lmi", {}).get("discrete", {})
        bound = lmis.get("discrete", stored).get("objective")
        if bound is not None:
            w = gains_to_e["disturbance"]
            w["lmi_bound"] = bound
            checks["disturbance-to-error gain within its LMI bound"] = (
                w["peak"] <= bound * (1 + 1e-6))
        cert["gain_to_error"] = gains_to_e
    per_gamma = {}
    models: dict[str, PredictorModel] | None = None
    for key, G in uniq.items():
        label = "diag(" + ", ".join(f"{g:g}" for g in key) + ")"
        filt = P.A - P.B @ (G - np.eye(m)) @ gains.K @ P.C
        rho_loop = spectral_radius(sampled_loop_matrix(P, gains, rates, G))
        per_gamma[label] = {"eig_A_minus_B_GammaI_KC": _eigs(filt),
                            "rho_sampled_loop": rho_loop}
        if delay_sweep_s is not None and rho_loop < 1:
            per_gamma[label]["delay_margin"] = delay_margin(P, gains, rates, G,
                                                            sweep_s=delay_sweep_s)
            if models is None:
                models = {law: predictor_model(P, gains, rates, law=law) for law in LAWS}
            # The slope law (the service's default) under the key the service reads first;
            # the held law beside it (docs/mathematics.md, "The margin with the predictor").
            per_gamma[label]["delay_margin_predicted"] = delay_margin(
                P, gains, rates, G, sweep_s=delay_sweep_s, predictor=models["slope"])
            per_gamma[label]["delay_margin_predicted_held"] = delay_margin(
                P, gains, rates, G, sweep_s=delay_sweep_s, predictor=models["held"])
        checks[f"filter Gamma={label} Hurwitz"] = spectral_abscissa(filt) < 0
        checks[f"sampled loop Gamma={label} stable"] = rho_loop < 1
    cert["gamma"] = per_gamma
    cert["checks"] = checks
    cert["passed"] = all(checks.values())
    return cert


def synthesize(cfg: VehicleConfig, *, solver: str = "CLARABEL", name: str = "synth",
               delay_sweep_s: float | None = None) -> tuple[GainSet, dict[str, float]]:
    """L (10'), Kx (region or (12)), Kr (17), K (28)/(34) for ``cfg``; certified or refused.

    Returns the certified gain set and the solve time of each stage in seconds.
    """
    P, s = cfg.plant, cfg.synthesis
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    L, rec_l = syn.observer_gain(P.A, P.C, s.Q, s.R, solver=solver)
    times["L"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if s.kx_profile == "discrete":
        d = zoh(P.A, np.hstack([P.B, P.D]), 1.0 / cfg.rates.autopilot_rate_hz)
        Kx, rec_kx = syn.state_feedback_discrete(
            d.Phi, d.Gamma[:, :P.m], d.Gamma[:, P.m:], P.C, disk_center=s.disk_center,
            disk_radius=s.disk_radius, max_gain_norm=s.kx_max_norm, solver=solver)
    elif s.kx_profile == "region":
        Kx, rec_kx = syn.state_feedback_region(
            P.A, P.B, decay_rad_s=s.region_decay_rad_s, radius_rad_s=s.region_radius_rad_s,
            damping_deg=s.region_damping_deg, max_gain_norm=s.max_gain_norm, solver=solver)
    else:
        Kx, rec_kx = syn.state_feedback_paper12(P.A, P.B, s.alpha, max_gain_norm=s.max_gain_norm,
                                                solver=solver)
    times["Kx"] = time.perf_counter() - t0
    Kr = syn.feedforward(P.A, P.B, P.C, Kx)
    m = P.m
    gammas = [gamma_matrix(g, m) for g in cfg.ftc.gammas] + [gamma_matrix(cfg.ftc.gamma, m)]
    t0 = time.perf_counter()
    K, rec_k = syn.additive_gain(P.A, P.B, P.C, P.D, delta=s.delta, gamma=s.gamma, gammas=gammas,
                                 iterations=s.k_iterations, max_gain_norm=s.max_gain_norm,
                                 solver=solver)
    times["K"] = time.perf_counter() - t0
    gains = GainSet(name=name, L=L, Kx=Kx, Kr=Kr, K=K, autopilot="discrete")
    t0 = time.perf_counter()
    cert = certify(gains, cfg, [rec_l, rec_kx, rec_k], gammas, delay_sweep_s=delay_sweep_s)
    times["certify"] = time.perf_counter() - t0
    cert["solver"] = solver
    if not cert["passed"]:
        failed = [k for k, ok in cert["checks"].items() if not ok]
        raise SynthesisError(f"synthesized gains refused: {', '.join(failed)} failed")
    return GainSet(name=name, L=L, Kx=Kx, Kr=Kr, K=K, autopilot="discrete",
                   certificate=cert), times
