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

  c_{k-d} being the correction the delay puts in force over (t_k, t_k+1]. Where the vehicle
  reports which correction was in force over the interval that ended at the sample (the age
  of the applied correction, ACTUATOR_CONTROL_TARGET controls[4], gives the sample it
  answers), that one is used instead: the service's own copy of it, not the value the vehicle
  reports. On a jittery link a correction comes into force an interval early or late, or
  not at all (overtaken); the constant delay d would leave that in the plant and out of dx,
  and nothing but the autopilot would remove it.
* Predicted over the corrections in flight, with the fault estimate held,

      dx_{k+d|k} = Phi^d dx_k + sum_{j<d} Phi^{d-1-j} Gamma_u (c_{k-d+j} - u^_k),

  the correction sent for the moment it will be applied is

      c_k = u^_k - K_c dx_{k+d|k},

  K_c the discrete LQR gain of (Phi, Gamma_u) with weights q_y C^T C and r_u I. This is the
  Smith-predictor form: on the nominal model the loop of dx closes without delay and its
  eigenvalues are those of Phi - Gamma_u K_c, whatever d.
* The slope law (the default, ``law="slope"``) does not hold the estimate over the horizon:
  the fault and the disturbance move over 100 ms, and a held estimate lags them. It is
  extrapolated along its slope v_k = (u^_k - u^_{k-N}) / N, at most J intervals ahead
  (N, J = 40 ms, 100 ms in intervals): u^_{k+j} = u^_k + min(j, J) v_k. The prediction then
  loses R_d v_k, R_d = sum_{j<d} min(j, J) Phi^{d-1-j} Gamma_u, and the correction becomes

      c_k = u^_k + min(d, J) v_k - K_c (dx_{k+d|k} - R_d v_k) = c_k(held) + W_d v_k,

  W_d = min(d, J) I + K_c R_d (``PredictorModel.slope_weight``). A slope is taken only between
  two samples that each followed their predecessor (the estimate of the sample after a gap is
  that of bridged samples); otherwise the last slope is kept. ``law="held"`` is v = 0.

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

__all__ = ["DelayPredictor", "LAWS", "NONE_IN_FORCE", "PredictorModel", "predictor_model",
           "slope_intervals"]

Q_Y = 1e3
"""Default weight on the predicted output displacement C dx (per unit of output squared)."""
R_U = 1.0
"""Default weight on the extra correction (per input unit squared)."""


NONE_IN_FORCE = -1
"""``DelayPredictor.step``'s ``in_force`` when the vehicle reports no correction in force."""

LAWS = ("slope", "held")
"""The predictor's laws: the estimate extrapolated along its slope (default), or held."""
SLOPE_WINDOW_S = 0.04
"""The slope's window N, in seconds (10 intervals at 250 Hz, 2 at 50 Hz)."""
SLOPE_HORIZON_S = 0.1
"""The longest extrapolation J, in seconds (25 intervals at 250 Hz, 5 at 50 Hz)."""


def slope_intervals(dt_s: float) -> tuple[int, int]:
    """(N, J) of the slope law at the telemetry interval ``dt_s``: N >= 1."""
    return max(1, round(SLOPE_WINDOW_S / dt_s)), max(0, round(SLOPE_HORIZON_S / dt_s))


class PredictorModel:
    """Phi, Gamma_u of the plant under its nominal autopilot over one telemetry interval, the
    gain K_c, the law, and the horizon maps of each delay (built on first use).

    ``horizon(d)`` is (Phi^d, H_d, S_d) with ``H_d = [Phi^{d-1} Gamma_u, ..., Gamma_u]`` (the
    corrections in flight, oldest first) and ``S_d = sum_j Phi^j Gamma_u`` (the held estimate).
    ``slope`` is (N, J) for the slope law, None for the held one.
    """

    def __init__(self, Phi: FloatArray, Gu: FloatArray, Kc: FloatArray,
                 slope: tuple[int, int] | None = None) -> None:
        self.Phi, self.Gu, self.Kc = Phi, Gu, Kc
        self.n, self.m = Gu.shape
        if slope is not None and not (int(slope[0]) >= 1 and int(slope[1]) >= 0):
            raise ValueError(f"predictor slope (N, J) = {slope}: N must be >= 1 and J >= 0")
        self.slope = None if slope is None else (int(slope[0]), int(slope[1]))
        self._maps: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        self._weights: dict[int, FloatArray] = {}

    @property
    def law(self) -> str:
        return "held" if self.slope is None else "slope"

    def slope_weight(self, d: int) -> FloatArray:
        """W_d = min(d, J) I + K_c R_d, R_d = sum_{j<d} min(j, J) Phi^{d-1-j} Gamma_u: the
        slope's weight in the correction at delay d (zero for the held law)."""
        got = self._weights.get(d)
        if got is None:
            if self.slope is None:
                got = np.zeros((self.m, self.m))
            else:
                J = self.slope[1]
                R = np.zeros_like(self.Gu)
                P = np.eye(self.n)
                for i in range(d):              # P = Phi^i: interval j = d-1-i from now
                    R += min(d - 1 - i, J) * (P @ self.Gu)
                    P = self.Phi @ P
                got = min(d, J) * np.eye(self.m) + self.Kc @ R
            self._weights[d] = got
        return got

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
                    r_u: float = R_U, law: str = "slope") -> PredictorModel:
    """The predictor's model for a gain set at the configured rates (nominal plant, f3 = 0),
    with the law ``law`` (:data:`LAWS`)."""
    if law not in LAWS:
        raise ValueError(f"predictor law {law!r}: expected one of {', '.join(LAWS)}")
    n, m = plant.n, plant.m
    im = interval_map(plant, gains.Kx, 0.0, rates.dt_s, substeps(rates, gains.autopilot),
                      gains.autopilot)
    Phi = np.ascontiguousarray(im.Mx[:, :n].T)      # row form x_next = x @ Mx[:, :n]
    Gu = np.ascontiguousarray(im.Mu[:, :n].T)
    Q = q_y * plant.C.T @ plant.C
    R = r_u * np.eye(m)
    X = sla.solve_discrete_are(Phi, Gu, Q, R)
    Kc = np.linalg.solve(R + Gu.T @ X @ Gu, Gu.T @ X @ Phi)
    return PredictorModel(Phi, Gu, Kc,
                          slope_intervals(rates.dt_s) if law == "slope" else None)


class DelayPredictor:
    """The predictor of one vehicle: the displacement dx, the fault estimates of the last
    N + 1 samples (the previous one for the held law), their slope, and the corrections sent
    over the last ``max_delay`` samples.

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
        self._zero = np.zeros(m)
        self.dx = np.zeros(model.n)
        self._uhat_prev: FloatArray | None = None
        self._k: int | None = None                       # index of the last sample
        E = (model.slope[0] if model.slope else 0) + 1
        self._est = np.zeros((E, m))                     # estimates by sample index
        self._clean = np.zeros(E, bool)                  # that sample followed its predecessor
        self._known = 0                                  # samples of history in _est
        self.v = np.zeros(m)
        """The estimate's slope per interval (zero for the held law)."""

    def reset(self) -> None:
        """Forget the displacement and the corrections in flight (a new link session)."""
        self._ring[:] = 0.0
        self.dx[:] = 0.0
        self._uhat_prev = None
        self._k = None
        self._est[:] = 0.0
        self._clean[:] = False
        self._known = 0
        self.v = np.zeros(self.model.m)

    def _track(self, prev: int | None, k: int, u_hat: FloatArray) -> None:
        """Record the estimate of sample k and update the slope (the slope law only)."""
        if self.model.slope is None:
            return
        N = self.model.slope[0]
        E = N + 1
        if prev is not None and k > prev:
            for j in range(prev + 1, min(k, prev + E)):  # missing samples: estimate held
                self._est[j % E] = self._est[prev % E]
                self._clean[j % E] = False
            self._known = min(self._known + (k - prev), E)
        else:
            self._known = 1
        self._est[k % E] = u_hat
        self._clean[k % E] = prev is not None and k == prev + 1
        if self._known == E and self._clean[k % E] and self._clean[(k - N) % E]:
            self.v = (u_hat - self._est[(k - N) % E]) / N

    def step(self, t_us: int, u_hat: FloatArray, d: int, in_force: int | None = None
             ) -> FloatArray:
        """The correction to send for the sample at ``t_us``.

        ``u_hat`` is the law's (39) correction from this sample, ``d`` the delay in intervals
        with which the correction will be applied. ``in_force`` is the index (sample time over
        the interval) of the sample whose correction the vehicle reports in force over the
        interval that ended at ``t_us``, :data:`NONE_IN_FORCE` when it reports none (the
        vehicle holds zero then), None when it says nothing (or names a sample this predictor
        no longer holds): then the delay ``d`` places it.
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
                # Deficit of each interval since the last sample: the correction in force over
                # it (the vehicle's report for the last one, else where the delay put it),
                # against the estimate the loop without delay applied (over a missing sample
                # that loop, too, keeps the last one in force).
                last_in: FloatArray | None = None
                if in_force == NONE_IN_FORCE:
                    last_in = self._zero
                elif in_force is not None and k - L < in_force < k:
                    last_in = self._ring[in_force % L]
                for j in range(max(prev + 1, k - L + 1), k + 1):
                    if j == k and last_in is not None:
                        c_in = last_in
                    else:
                        c_in = self._ring[(j - 1 - d) % L]
                    self.dx = mdl.Phi @ self.dx + mdl.Gu @ (c_in - self._uhat_prev)
        u_hat = np.asarray(u_hat, float)
        self._track(prev, k, u_hat)
        x = self.dx
        if d:
            Pd, H, S = mdl.horizon(d)
            idx = np.arange(k - d, k) % L                 # corrections in flight, oldest first
            x = Pd @ self.dx + H @ self._ring[idx].ravel() - S @ u_hat
        c = u_hat - mdl.Kc @ x
        if d and mdl.slope is not None:
            c = c + mdl.slope_weight(d) @ self.v
        if self._lo is not None:
            c = np.clip(c, self._lo, self._hi)
        if not np.isfinite(c).all():
            self.reset()
            c = u_hat.copy()
        self._ring[k % L] = c
        self._uhat_prev = u_hat.copy()
        self._k = k
        return c
