"""Gain synthesis from the paper's LMIs, with cvxpy and Clarabel, checked after solving.

Invariants
----------
* No I/O. Every function takes arrays and returns arrays plus a record of what was solved.
* No LMI is solved as a pure feasibility problem: each has a bounded variable set and either a
  margin to maximise or a gain norm to minimise. Clarabel is unreliable on zero objectives.
* A result is accepted only when the LMI, re-evaluated at the returned point with numpy, has
  a largest eigenvalue below zero. Otherwise :class:`SynthesisError` names the LMI.

Corrections of the paper (equation numbers of Allous & Zanzouri)
-----------------------------------------------------------------
* (9) prints ``P C R^-1 C^T P``, which does not conform; it is ``P C^T R^-1 C P``.
* (9)-(10) print ``A^T P + P A``. With ``L = P C^T R^-1`` (8) the Lyapunov argument for
  ``A - L C`` needs the dual form: if ``A P + P A^T + P C^T R^-1 C P + Q < 0`` then
  ``(A - LC) P + P (A - LC)^T = A P + P A^T - 2 P C^T R^-1 C P < 0``. We solve the dual (10').
* (22)-(29) write ``A + B K C`` while (6) and (23) apply ``u_add = -K C dx``; the loop is
  ``A - B K C``, so (29) reads ``Psi = A X + X A^T - B Kbar - Kbar^T B^T``.
* (35) stacks (28) and (34) into one matrix, which drops ``Psi`` from the diagonal and no
  longer implies (28). We impose (28) and (34) as two LMIs sharing X and Kbar.
* (36) ``K = Kbar X^-1 C+`` is exact only if ``Kbar = K C X``, which the LMI does not enforce.
  ``additive_gain`` therefore solves (28), (34) and the stability of ``A - B (Gamma - I) K C``
  for every configured Gamma with ``Kbar = K C X`` exactly, by alternating LMIs in K and X.
  ``additive_gain_paper36`` keeps the printed recipe for comparison; its loop is verified and
  may be refused.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import cvxpy as cp
import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from ftc_common.errors import SynthesisError

FloatArray = NDArray[np.float64]

#: LMIs must hold with at least this margin (largest eigenvalue <= -LMI_TOL) when re-checked.
LMI_TOL = 1e-7
_STRICT = 1e-6


@dataclass
class LmiRecord:
    """What one LMI solve returned and how the LMI looks at the returned point."""

    name: str
    status: str
    max_eig: dict[str, float] = field(default_factory=dict)
    objective: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"status": self.status, "objective": self.objective, "max_eig": self.max_eig}


def _sym(M: Any) -> Any:
    return (M + M.T) / 2


def _max_eig(M: FloatArray) -> float:
    return float(np.linalg.eigvalsh((M + M.T) / 2).max())


def _solve(problem: cp.Problem, name: str, solver: str) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as exc:
            raise SynthesisError(f"LMI {name}: solver {solver} failed ({exc})") from None
    return str(problem.status)


def _check(record: LmiRecord) -> None:
    worst = max(record.max_eig.values())
    if not worst < -LMI_TOL:
        bad = max(record.max_eig, key=record.max_eig.get)  # type: ignore[arg-type]
        raise SynthesisError(
            f"LMI {record.name} is infeasible or not certified: largest eigenvalue of {bad} "
            f"at the solution is {worst:.3g} (must be < 0; solver status {record.status})")


# ------------------------------------------------------------------------------ L, (8)-(10)


def observer_gain(A: FloatArray, C: FloatArray, Q: FloatArray, R: FloatArray, *,
                  solver: str = "CLARABEL", p_max: float = 1e3) -> tuple[FloatArray, LmiRecord]:
    r"""Luenberger gain from LMI (10'), the dual form of (10), and L = P C^T R^-1 (8).

    .. math:: \begin{bmatrix} AP + PA^T + Q & PC^T \\ CP & -R\end{bmatrix} \preceq -tI,
              \quad 10^{-6} I \preceq P \preceq p_{max} I, \quad \max t

    The LMI is feasible iff the optimal margin t is positive.
    """
    n, p = A.shape[0], C.shape[0]
    P = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    M = cp.bmat([[A @ P + P @ A.T + Q, P @ C.T], [C @ P, -R]])
    prob = cp.Problem(cp.Maximize(t), [_sym(M) << -t * np.eye(n + p), P >> _STRICT * np.eye(n),
                                       P << p_max * np.eye(n), t <= 1.0])
    status = _solve(prob, "(10)", solver)
    if P.value is None or t.value is None or t.value <= 0:
        margin = "none" if t.value is None else f"{float(t.value):.3g}"
        raise SynthesisError(f"LMI (10) is infeasible for the configured Q and R: best margin "
                             f"{margin} (must be > 0; status {status})")
    Pv = _sym(P.value)
    Mv = np.block([[A @ Pv + Pv @ A.T + Q, Pv @ C.T], [C @ Pv, -R]])
    rec = LmiRecord("(10)", status, {"(10)": _max_eig(Mv), "-P": _max_eig(-Pv)},
                    objective=float(t.value))
    _check(rec)
    return Pv @ C.T @ np.linalg.inv(R), rec


# ------------------------------------------------------------------------------ Kx, (12)


def _norm_bound(Y: cp.Variable, tau: cp.Variable) -> Any:
    m, n = Y.shape
    return _sym(cp.bmat([[tau * np.eye(m), Y], [Y.T, tau * np.eye(n)]])) >> 0


def state_feedback_paper12(A: FloatArray, B: FloatArray, alpha: float, *, max_gain_norm: float,
                           solver: str = "CLARABEL", x_max: float = 1e2
                           ) -> tuple[FloatArray, LmiRecord]:
    r"""Kx = Y Xn^-1 from (12): :math:`AX_n + X_nA^T + BY + Y^TB^T + \alpha^2 X_n \prec 0`.

    Solved with :math:`I \preceq X_n \preceq x_{max} I` and :math:`\min \|Y\|`, so that
    :math:`\|K_x\| \le \|Y\|`.
    """
    n, m = B.shape
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    tau = cp.Variable()
    M = A @ X + X @ A.T + B @ Y + Y.T @ B.T + alpha**2 * X
    prob = cp.Problem(cp.Minimize(tau), [_sym(M) << -_STRICT * np.eye(n), X >> np.eye(n),
                                         X << x_max * np.eye(n), _norm_bound(Y, tau),
                                         tau <= max_gain_norm])
    status = _solve(prob, "(12)", solver)
    if X.value is None:
        raise SynthesisError(f"LMI (12) is infeasible for alpha = {alpha} (status {status})")
    Xv, Yv = _sym(X.value), Y.value
    Mv = A @ Xv + Xv @ A.T + B @ Yv + Yv.T @ B.T + alpha**2 * Xv
    rec = LmiRecord("(12)", status, {"(12)": _max_eig(Mv), "-Xn": _max_eig(-Xv)},
                    objective=float(tau.value))
    _check(rec)
    return Yv @ np.linalg.inv(Xv), rec


def _region_blocks(Mx: Any, X: Any, decay: float, radius: float, angle_rad: float,
                   bmat: Any) -> dict[str, Any]:
    """LMI-region blocks (Chilali & Gahinet) of Acl X, with Mx = A X + B Y = Acl X."""
    s, c = np.sin(angle_rad), np.cos(angle_rad)
    return {
        "decay": Mx + Mx.T + 2 * decay * X,
        "disk": bmat([[-radius * X, Mx], [Mx.T, -radius * X]]),
        "sector": bmat([[s * (Mx + Mx.T), c * (Mx - Mx.T)], [c * (Mx.T - Mx), s * (Mx + Mx.T)]]),
    }


def state_feedback_region(A: FloatArray, B: FloatArray, *, decay_rad_s: float, radius_rad_s: float,
                          damping_deg: float, max_gain_norm: float, solver: str = "CLARABEL",
                          x_max: float = 1e2) -> tuple[FloatArray, LmiRecord]:
    r"""Kx placing eig(A + B Kx) in a region, with the smallest gain norm.

    The region is the intersection of :math:`\Re\lambda \le -\sigma` (decay), the disk
    :math:`|\lambda| \le \omega` (so the loop stays well inside the Nyquist band of the
    autopilot rate) and the sector :math:`|\arg(-\lambda)| \le \theta` (damping ratio
    :math:`\ge \cos\theta`). This replaces (12) by default: the paper's Kx is stable in
    continuous time only, with poles at -1.47 +/- 87.6j.
    """
    n, m = B.shape
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    tau = cp.Variable()
    blocks = _region_blocks(A @ X + B @ Y, X, decay_rad_s, radius_rad_s,
                            np.deg2rad(damping_deg), cp.bmat)
    cons = [_sym(b) << -_STRICT * np.eye(b.shape[0]) for b in blocks.values()]
    cons += [X >> np.eye(n), X << x_max * np.eye(n), _norm_bound(Y, tau), tau <= max_gain_norm]
    status = _solve(cp.Problem(cp.Minimize(tau), cons), "region", solver)
    if X.value is None:
        raise SynthesisError(
            f"pole-region LMI is infeasible (decay {decay_rad_s} rad/s, radius {radius_rad_s} "
            f"rad/s, sector {damping_deg} deg, gain norm <= {max_gain_norm}; status {status})")
    Xv, Yv = _sym(X.value), Y.value
    vals = _region_blocks(A @ Xv + B @ Yv, Xv, decay_rad_s, radius_rad_s,
                          np.deg2rad(damping_deg), np.block)
    rec = LmiRecord("region", status, {k: _max_eig(v) for k, v in vals.items()} |
                    {"-X": _max_eig(-Xv)}, objective=float(tau.value))
    _check(rec)
    return Yv @ np.linalg.inv(Xv), rec


def _discrete_blocks(Mx: Any, X: Any, Y: Any, Bp: FloatArray, Cz: FloatArray, g: Any,
                     center: float, radius: float, bmat: Any) -> dict[str, Any]:
    """The discrete-time LMIs of :func:`state_feedback_discrete`, each required negative
    definite, for numeric or cvxpy X, Y (Mx = Phi X + Gamma Y) and g."""
    n, q, p = X.shape[0], Bp.shape[1], Cz.shape[0]
    Z = np.zeros
    brl = bmat([[X, Mx, Bp, Z((n, p))],
                [Mx.T, X, Z((n, q)), X @ Cz.T],
                [Bp.T, Z((q, n)), g * np.eye(q), Z((q, p))],
                [Z((p, n)), Cz @ X, Z((p, q)), g * np.eye(p)]])
    S = Mx - center * X
    return {"bounded-real": -brl,
            "disk": bmat([[-radius * X, S], [S.T, -radius * X]])}


def state_feedback_discrete(Phi: FloatArray, Gamma: FloatArray, Bp: FloatArray, Cz: FloatArray, *,
                            disk_center: float, disk_radius: float, max_gain_norm: float,
                            solver: str = "CLARABEL", x_min: float = 1e-2, x_max: float = 1e4
                            ) -> tuple[FloatArray, LmiRecord]:
    r"""Kx for the autopilot as it runs, in discrete time at its rate, on the ZOH model
    :math:`x_{k+1} = \Phi x_k + \Gamma (u_k + f_k) + \Gamma_w w_k`.

    With :math:`X = P^{-1}` and :math:`Y = K_x X`, :math:`M = \Phi X + \Gamma Y`:

    * bounded-real lemma from the disturbance to the output deviation, ``Bp`` =
      :math:`\Gamma_w`, ``Cz`` = C (e = r - y moves by -C dx). The actuator faults are left
      out of the objective on purpose: u_add cancels them, and what the autopilot must reject
      is the disturbance (and what is left of a fault while u_add converges). Including them
      (``Bp`` = :math:`[\Gamma\;\Gamma_w]`) puts the peak at DC, where two inputs cannot
      cancel three outputs, and the optimum then spends little gain (measured on the paper's
      plant: the f1 error with Gamma = 10 grows by 40 % at 50 Hz);

      .. math:: \begin{bmatrix} X & M & B_p & 0\\ M^T & X & 0 & X C_z^T\\
                B_p^T & 0 & g I & 0\\ 0 & C_z X & 0 & g I\end{bmatrix} \succ 0
                \;\Rightarrow\; \|C_z (zI - \Phi - \Gamma K_x)^{-1} B_p\|_\infty < g;

    * the disk :math:`|z - c| \le r` inside the unit circle (Chilali-Gahinet):
      :math:`\begin{bmatrix} -rX & M - cX\\ (M - cX)^T & -rX\end{bmatrix} \prec 0`;
    * the effort bound :math:`\begin{bmatrix} \tau I & Y\\ Y^T & X\end{bmatrix} \succeq 0`
      with :math:`X \succeq x_{min} I`, so that :math:`x_{min}\|K_x\|^2 \le \|K_x X K_x^T\|
      \le \tau \le x_{min}` ``max_gain_norm``:sup:`2`. The bounded-real LMI is not
      homogeneous in X, so ``x_min`` sets how much of the Lyapunov cone the effort bound
      keeps. With 1e-2 the certified bound g is conservative (measured on the paper's plant:
      0.193 against a true peak of 0.0167 at 250 Hz, 0.042 against 0.017 at 50 Hz;
      ``certify`` reports both), while the gain itself is the one that a larger x_min (1)
      also gives; a smaller one (1e-4) tightens g but leaves the effort bound unused and the
      loop slow;

    minimising g. The record's objective is g, an upper bound of the H-infinity norm that
    :func:`gcs_service.design.certify.certify` checks again on a frequency grid.
    """
    n, m = Gamma.shape
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    g = cp.Variable()
    tau = cp.Variable()
    blocks = _discrete_blocks(Phi @ X + Gamma @ Y, X, Y, Bp, Cz, g, disk_center, disk_radius,
                              cp.bmat)
    cons = [_sym(b) << -_STRICT * np.eye(b.shape[0]) for b in blocks.values()]
    cons += [X >> x_min * np.eye(n), X << x_max * np.eye(n),
             _sym(cp.bmat([[tau * np.eye(m), Y], [Y.T, X]])) >> 0,
             tau <= x_min * max_gain_norm**2,
             g <= 1e6]
    status = _solve(cp.Problem(cp.Minimize(g), cons), "discrete", solver)
    if X.value is None or g.value is None:
        raise SynthesisError(
            f"discrete-time LMIs are infeasible (disk |z - {disk_center}| <= {disk_radius}, "
            f"||Kx|| <= {max_gain_norm}; status {status})")
    Xv, Yv, gv = _sym(X.value), Y.value, float(g.value)
    vals = _discrete_blocks(Phi @ Xv + Gamma @ Yv, Xv, Yv, Bp, Cz, gv, disk_center,
                            disk_radius, np.block)
    rec = LmiRecord("discrete", status, {k: _max_eig(v) for k, v in vals.items()} |
                    {"-X": _max_eig(-Xv)}, objective=gv)
    _check(rec)
    Kx = Yv @ np.linalg.inv(Xv)
    norm = float(np.linalg.norm(Kx, 2))
    if norm > max_gain_norm * (1 + 1e-6):
        raise SynthesisError(f"discrete-time Kx: ||Kx|| = {norm:.6g} exceeds the bound "
                             f"{max_gain_norm:g} at the solution (solver status {status})")
    return Kx, rec


# ------------------------------------------------------------------------------ Kr, (17)


def feedforward(A: FloatArray, B: FloatArray, C: FloatArray, Kx: FloatArray) -> FloatArray:
    """Kr = -[C (A + B Kx)^-1 B]^+ (17)."""
    return -np.linalg.pinv(C @ np.linalg.solve(A + B @ Kx, B))


# ------------------------------------------------------------------------------ K, (28)-(37)


def _k_lmis(A: FloatArray, B: FloatArray, C: FloatArray, D: FloatArray, K: Any, Xs: Sequence[Any],
            gammas: Sequence[FloatArray], delta: float, gamma: float,
            sigma: Any = 0.0) -> dict[str, Any]:
    """The matrices that must be negative definite, for numeric or cvxpy K, X and sigma.

    ``Xs[0]`` is the X of (28)/(34); ``Xs[1:]`` are the Lyapunov matrices of the Delta-e filter
    ``A - B (Gamma - I) K C`` for each Gamma, with decay rate ``sigma``.
    """
    n = A.shape[0]
    I = np.eye(n)
    symbolic = any(isinstance(v, cp.Expression) for v in (K, sigma, *Xs))
    bmat = cp.bmat if symbolic else np.block
    X = Xs[0]
    BKC = B @ K @ C
    Psi = A @ X + X @ A.T - BKC @ X - X @ BKC.T   # (29), sign corrected
    d = D.shape[1]
    out = {
        "(28)": bmat([[Psi, D], [D.T, -gamma**2 * np.eye(d)]]),
        "(34)": bmat([[-(delta**2 * I + X), Psi], [Psi.T, -(I + X)]]),
    }
    for G, Xg in zip(gammas, Xs[1:]):
        Acl = A - B @ (G - np.eye(G.shape[0])) @ K @ C
        label = ", ".join(f"{g:g}" for g in np.diag(G))
        out[f"filter Gamma=diag({label})"] = Acl @ Xg + Xg @ Acl.T + 2 * sigma * Xg
    return out


def additive_gain(A: FloatArray, B: FloatArray, C: FloatArray, D: FloatArray, *, delta: float,
                  gamma: float, gammas: Sequence[FloatArray], iterations: int,
                  max_gain_norm: float, solver: str = "CLARABEL", x_min: float = 1e-3,
                  x_max: float = 10.0) -> tuple[FloatArray, LmiRecord]:
    r"""Additive gain K satisfying (28) and (34) with Kbar = K C X exactly.

    K is restricted to :math:`K G_0 = I` with :math:`G_0 = -CA^{-1}B`, i.e.
    :math:`K = G_0^+ + Z N^T` with N spanning null(G_0^T). Then for a constant actuator fault f,
    the steady state of (39) is :math:`u_{add} = \Gamma N_0 (I - (\Gamma - I) N_0)^{-1} f` with
    :math:`N_0 = K C A^{-1} B = -I`, that is :math:`u_{add} = -f` for every Gamma.

    Each Gamma in ``gammas`` (diagonal m x m) adds the LMI of the Delta-e filter matrix
    :math:`A - B(\Gamma - I)KC` with decay rate sigma. The problem is bilinear in (K, X); it is
    solved by alternating two LMIs, each compiled once:

    * K-step (every X fixed): maximise sigma over Z, with (28) and (34) kept negative definite;
    * X-step (K and sigma fixed): maximise the common margin t over the X's.

    sigma never decreases from one iteration to the next: the previous K stays feasible.
    """
    n, m = B.shape
    G0 = -C @ np.linalg.solve(A, B)
    K0 = np.linalg.pinv(G0)
    N = sla.null_space(G0.T)
    gammas = [G for G in gammas if np.any(np.abs(np.diag(G) - 1.0) > 1e-12)]
    n_x = 1 + len(gammas)

    # X-step: K and sigma are parameters.
    Kp = cp.Parameter((m, C.shape[0]))
    sp = cp.Parameter(nonneg=True)
    Xv = [cp.Variable((n, n), symmetric=True) for _ in range(n_x)]
    tx = cp.Variable()
    lm = _k_lmis(A, B, C, D, Kp, Xv, gammas, delta, gamma, sp)
    cons = [_sym(M) << -tx * np.eye(M.shape[0]) for M in lm.values()]
    cons += [x >> x_min * np.eye(n) for x in Xv] + [x << x_max * np.eye(n) for x in Xv]
    x_step = cp.Problem(cp.Maximize(tx), cons + [tx <= 1.0])

    # K-step: every X is a parameter.
    Xp = [cp.Parameter((n, n), symmetric=True) for _ in range(n_x)]
    Z = cp.Variable((m, N.shape[1]))
    sigma = cp.Variable()
    Kexpr = K0 + Z @ N.T
    lm = _k_lmis(A, B, C, D, Kexpr, Xp, gammas, delta, gamma, sigma)
    cons = [_sym(M) << -_STRICT * np.eye(M.shape[0]) for M in lm.values()]
    k_step = cp.Problem(cp.Maximize(sigma), cons + [sigma <= 1e3,
                                                    cp.norm(Kexpr, 2) <= max_gain_norm])

    K, sig = K0, 0.0
    status = "not run"
    for _ in range(iterations):
        Kp.value, sp.value = K, sig
        status = _solve(x_step, "(28)/(34) X-step", solver)
        if Xv[0].value is None or tx.value is None or tx.value <= 0:
            break
        for p_, v in zip(Xp, Xv):
            p_.value = _sym(v.value)
        status = _solve(k_step, "(28)/(34) K-step", solver)
        if Z.value is None or sigma.value is None:
            break
        K, sig = K0 + Z.value @ N.T, max(0.0, 0.999 * float(sigma.value))
    # Certify the final K with its own best X at the decay rate reached.
    Kp.value, sp.value = K, sig
    status = _solve(x_step, "(28)/(34)", solver)
    if Xv[0].value is None or tx.value is None or tx.value <= 0:
        raise SynthesisError(f"LMIs (28)/(34) are infeasible for delta = {delta}, "
                             f"gamma = {gamma} (status {status})")
    Xs = [_sym(v.value) for v in Xv]
    vals = _k_lmis(A, B, C, D, K, Xs, gammas, delta, gamma, sig)
    rec = LmiRecord("(28)/(34)", status, {k: _max_eig(v) for k, v in vals.items()} |
                    {"-X": max(_max_eig(-x) for x in Xs)}, objective=sig)
    _check(rec)
    return K, rec


def additive_gain_paper36(A: FloatArray, B: FloatArray, C: FloatArray, D: FloatArray, *,
                          delta: float, gamma: float, solver: str = "CLARABEL",
                          x_max: float = 1e2) -> tuple[FloatArray, LmiRecord]:
    """The printed recipe: solve (28) and (34) for (X, Kbar), then K = Kbar X^-1 C+ (36)-(37).

    The LMI certifies A - B Kbar X^-1, not the loop A - B K C that is run; callers must verify.
    """
    n, m = B.shape
    X = cp.Variable((n, n), symmetric=True)
    Kb = cp.Variable((m, n))
    t = cp.Variable()
    I = np.eye(n)
    Psi = A @ X + X @ A.T - B @ Kb - Kb.T @ B.T
    d = D.shape[1]
    L28 = cp.bmat([[Psi, D], [D.T, -gamma**2 * np.eye(d)]])
    L34 = cp.bmat([[-(delta**2 * I + X), Psi], [Psi.T, -(I + X)]])
    prob = cp.Problem(cp.Maximize(t), [_sym(L28) << -t * np.eye(n + d),
                                       _sym(L34) << -t * np.eye(2 * n),
                                       X >> 1e-3 * I, X << x_max * I, t <= 1.0])
    status = _solve(prob, "(35)", solver)
    if X.value is None:
        raise SynthesisError(f"LMI (35) is infeasible (status {status})")
    Xv, Kbv = _sym(X.value), Kb.value
    Cplus = C.T @ np.linalg.inv(C @ C.T)                        # (37)
    K = Kbv @ np.linalg.inv(Xv) @ Cplus                         # (36)
    Psiv = A @ Xv + Xv @ A.T - B @ Kbv - Kbv.T @ B.T
    rec = LmiRecord("(35)", status, {
        "(28)": _max_eig(np.block([[Psiv, D], [D.T, -gamma**2 * np.eye(d)]])),
        "(34)": _max_eig(np.block([[-(delta**2 * I + Xv), Psiv], [Psiv.T, -(I + Xv)]])),
    }, objective=float(t.value))
    _check(rec)
    return K, rec
