"""State predictor for corrections that arrive d telemetry intervals after the sample they answer.

The derivation is in ``docs/mathematics.md`` (section "The correction over a delayed link");
in short:

* The law (39) gives u^_k = -Gamma K (e_y,k + C De_k) from sample k. The observer (7) is driven
  by the input actually applied, so e_x = x - x^ and De do not depend on u_add on the nominal
  plant: u^_k is an estimate of the fault, the same whatever the delay.
* Over a delay of d intervals the plant gets c_{k-d}, the correction sent d samples earlier,
  instead of u^_k. The difference (the deficit) drives the state away from where the loop
  without delay would have it: with the vehicle's interval map (Phi, Gamma_u) of the plant
  under its nominal autopilot (exact, from ``ftc_common.model.closed_loop``),

      dx_{k+1} = Phi dx_k + Gamma_u (c_{k-d} - u^_k),

  c_{k-d} being the correction the delay puts in force over (t_k, t_k+1]. The model's own
  corrections are used, not the vehicle's report of what it applied: with jitter the report
  is a random pick among the last few corrections, and feeding it back through the high gain
  K_c makes the corrections chatter (measured on a 20 +/- 10 ms link).
* Predicted over the corrections in flight, with the fault estimate held,

      dx_{k+d|k} = Phi^d dx_k + sum_{j<d} Phi^{d-1-j} Gamma_u (c_{k-d+j} - u^_k),

  the correction sent for the moment it will be applied is

      c_k = u^_k - K_c dx_{k+d|k},

  K_c the discrete LQR gain of (Phi, Gamma_u) with weights q_y C^T C and r_u I. This is the
  Smith-predictor form: on the nominal model the loop of dx closes without delay and its
  eigenvalues are those of Phi - Gamma_u K_c, whatever d.

Invariants
----------
* No I/O, no clock; the sample time is passed in (to place the corrections in flight).
* With d = 0 the caller does not use the predictor: the path without delay is unchanged.
* The correction is finite and within ``u_add_limit`` (when given): a non-finite prediction
  leaves the fault estimate u^_k unchanged and restarts the predictor.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from ftc_common.config import Plant, Rates
from ftc_common.model.closed_loop import interval_map, substeps
from ftc_common.model.gains import GainSet

FloatArray = NDArray[np.float64]

__all__ = ["DelayPredictor", "PredictorModel", "predictor_model"]

Q_Y = 1e3
"""Default weight on the predicted output displacement C dx (per unit of output squared)."""
R_U = 1.0
"""Default weight on the extra correction (per input unit squared)."""


class PredictorModel:
    """Phi, Gamma_u of the plant under its nominal autopilot over one telemetry interval, the
    gain K_c, and the horizon maps of each delay (built on first use).

    ``horizon(d)`` is (Phi^d, H_d, S_d) with ``H_d = [Phi^{d-1} Gamma_u, ..., Gamma_u]`` (the
    corrections in flight, oldest first) and ``S_d = sum_j Phi^j Gamma_u`` (the held estimate).
    """

    def __init__(self, Phi: FloatArray, Gu: FloatArray, Kc: FloatArray) -> None:
        self.Phi, self.Gu, self.Kc = Phi, Gu, Kc
        self.n, self.m = Gu.shape
        self._maps: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}

    def horizon(self, d: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        got = self._maps.get(d)
        if got is None:
            n, m = self.n, self.m
            P = np.eye(n)
            H = np.zeros((n, m * d))
            S = np.zeros((n, m))
            for j in range(d):                  # P = Phi^j: the input j intervals before k+d
                PG = P @ self.Gu
                H[:, m * (d - 1 - j):m * (d - j)] = PG
                S += PG
                P = self.Phi @ P
            got = self._maps[d] = (P, H, S)
        return got


def predictor_model(plant: Plant, gains: GainSet, rates: Rates, *, q_y: float = Q_Y,
                    r_u: float = R_U) -> PredictorModel:
    """The predictor's model for a gain set at the configured rates (nominal plant, f3 = 0)."""
    n, m = plant.n, plant.m
    im = interval_map(plant, gains.Kx, 0.0, rates.dt_s, substeps(rates, gains.autopilot),
                      gains.autopilot)
    Phi = np.ascontiguousarray(im.Mx[:, :n].T)      # row form x_next = x @ Mx[:, :n]
    Gu = np.ascontiguousarray(im.Mu[:, :n].T)
    Q = q_y * plant.C.T @ plant.C
    R = r_u * np.eye(m)
    X = sla.solve_discrete_are(Phi, Gu, Q, R)
    Kc = np.linalg.solve(R + Gu.T @ X @ Gu, Gu.T @ X @ Phi)
    return PredictorModel(Phi, Gu, Kc)


class DelayPredictor:
    """The predictor of one vehicle: the displacement dx, the fault estimate of the previous
    sample and the corrections sent over the last ``max_delay`` samples.

    Parameters
    ----------
    model : :func:`predictor_model`.
    dt_s : telemetry interval (sample times are placed on its grid).
    u_add_limit : (m,) bound on the correction sent; None: none (the certificate's loop).
    max_delay : the longest delay predicted over, in intervals; a longer one is clipped to it.
    """

    def __init__(self, model: PredictorModel, dt_s: float, u_add_limit: FloatArray | None = None,
                 max_delay: int = 2500) -> None:
        self.model = model
        self.dt_us = round(dt_s * 1e6)
        self.max_delay = int(max_delay)
        m = model.m
        self._lo = None if u_add_limit is None else -np.asarray(u_add_limit, float)
        self._hi = None if u_add_limit is None else np.asarray(u_add_limit, float)
        self._ring = np.zeros((self.max_delay + 1, m))   # sent correction by sample index
        self.dx = np.zeros(model.n)
        self._uhat_prev: FloatArray | None = None
        self._k: int | None = None                       # index of the last sample

    def reset(self) -> None:
        """Forget the displacement and the corrections in flight (a new link session)."""
        self._ring[:] = 0.0
        self.dx[:] = 0.0
        self._uhat_prev = None
        self._k = None

    def step(self, t_us: int, u_hat: FloatArray, d: int) -> FloatArray:
        """The correction to send for the sample at ``t_us``.

        ``u_hat`` is the law's (39) correction from this sample, ``d`` the delay in intervals
        with which the correction will be applied.
        """
        mdl = self.model
        L = self._ring.shape[0]
        k = round(t_us / self.dt_us)
        prev = self._k
        d = max(0, min(int(d), self.max_delay))
        if prev is not None and k > prev:
            # No correction was sent for missing samples: the one before stays in force.
            last = self._ring[prev % L]
            for j in range(prev + 1, min(k, prev + L)):
                self._ring[j % L] = last
            if self._uhat_prev is not None:
                # Deficit of each interval since the last sample: the correction the delay put
                # in force over it, against the estimate the loop without delay applied (over
                # a missing sample that loop, too, keeps the last one in force).
                for j in range(max(prev + 1, k - L + 1), k + 1):
                    self.dx = mdl.Phi @ self.dx + mdl.Gu @ (self._ring[(j - 1 - d) % L] -
                                                            self._uhat_prev)
        u_hat = np.asarray(u_hat, float)
        x = self.dx
        if d:
            Pd, H, S = mdl.horizon(d)
            idx = np.arange(k - d, k) % L                 # corrections in flight, oldest first
            x = Pd @ self.dx + H @ self._ring[idx].ravel() - S @ u_hat
        c = u_hat - mdl.Kc @ x
        if self._lo is not None:
            c = np.clip(c, self._lo, self._hi)
        if not np.isfinite(c).all():
            self.reset()
            c = u_hat.copy()
        self._ring[k % L] = c
        self._uhat_prev = u_hat.copy()
        self._k = k
        return c
