"""The vehicle's plant (40) under its nominal autopilot, advanced one telemetry interval at a time.

Invariants
----------
* Pure numerics: arrays and times in, arrays out. No I/O, no clock.
* Batch-polymorphic: the state has shape (N, n) for N independent scenarios; N = 1 is the
  live vehicle. The arithmetic is the same for every N.
* Exact: within a substep of length dt the fault f and the disturbance w are held at their
  midpoint values and everything else is the exact matrix exponential. The autopilot
  u = Kx x + Kr r + u_add is either continuous (exact exponential of the closed loop) or a
  zero-order hold at the autopilot rate (one update per substep).
* The reported input is the mean of the input actually commanded over the interval (nominal
  plus u_add, without the unknown fault), which is what the observer must be driven by.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import Plant, Rates
from ftc_common.model.discrete import zoh

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class IntervalMap:
    """Linear map of one telemetry interval for one value of the parameter fault f3.

    ``[x_next | x_mean] = x @ Mx + u_ff @ Mu + fw @ Mfw`` with ``fw`` the substep values
    ``[f_0, w_0, f_1, w_1, ...]`` and ``u_ff = Kr r + u_add`` held over the interval.
    """

    Mx: FloatArray
    Mu: FloatArray
    Mfw: FloatArray


def substeps(rates: Rates, autopilot: str) -> int:
    """Substeps per telemetry interval: one per autopilot update, or the configured count."""
    if autopilot == "discrete":
        return int(round(rates.autopilot_rate_hz / rates.telemetry_rate_hz))
    return rates.plant_substeps


def interval_map(plant: Plant, Kx: FloatArray, f3: float, dt_s: float, n_sub: int,
                 autopilot: str) -> IntervalMap:
    """Build the interval map by running the substep recursion on unit inputs."""
    n, m = plant.n, plant.m
    d = plant.D.shape[1]
    A = plant.A * (1.0 + f3)                               # dA = A f3 (40)
    h = dt_s / n_sub
    if autopilot == "continuous":
        G = np.hstack([plant.B, plant.E, plant.D])           # inputs [u_ff, f, w]
        disc = zoh(A + plant.B @ Kx, G, h)
        Phi, Gam, Phi_i, Gam_i = disc.Phi, disc.Gamma, disc.Phi_int / h, disc.Gamma_int / h
    else:
        disc = zoh(A, np.hstack([plant.B, plant.E, plant.D]), h)
        GB = disc.Gamma[:, :m]
        Phi = disc.Phi + GB @ Kx                             # u_j = Kx x_j + u_ff, held
        Gam = disc.Gamma
        Phi_i, Gam_i = np.eye(n), np.zeros_like(Gam)         # mean of the held u_j uses x_j
    k = m + d
    # Probe: columns are x0 (n), u_ff (m), fw (n_sub * k) unit vectors, all at once.
    width = n + m + n_sub * k
    x = np.zeros((n, width))
    x[:, :n] = np.eye(n)
    mean = np.zeros((n, width))
    u_ff = np.zeros((m, width))
    u_ff[:, n:n + m] = np.eye(m)
    for j in range(n_sub):
        fw = np.zeros((k, width))
        fw[:, n + m + j * k:n + m + (j + 1) * k] = np.eye(k)
        v = np.vstack([u_ff, fw])
        mean += Phi_i @ x + Gam_i @ v
        x = Phi @ x + Gam @ v
    mean /= n_sub
    out = np.vstack([x, mean]).T                             # rows: inputs; columns: [x, mean]
    return IntervalMap(Mx=np.ascontiguousarray(out[:n]), Mu=np.ascontiguousarray(out[n:n + m]),
                       Mfw=np.ascontiguousarray(out[n + m:]))


class VehicleDynamics:
    """N copies of the plant under the nominal autopilot.

    Parameters
    ----------
    plant, Kx, Kr : the model and the autopilot gains, u = Kx x + Kr r (5) with K_f = 0.
        Correction of (5): K_f (r - x_f) does not conform (r in R^p, x in R^n); K_f = 0.
    r : (p,) reference, or (N, p) one per copy.
    rates : telemetry rate and substeps.
    autopilot : "continuous" or "discrete".
    x0 : (N, n) initial states.
    """

    def __init__(self, plant: Plant, Kx: FloatArray, Kr: FloatArray, r: FloatArray, rates: Rates,
                 autopilot: str, x0: FloatArray) -> None:
        self.plant = plant
        self.Kx = np.asarray(Kx, float)
        self.u_ref = np.asarray(r, float) @ np.asarray(Kr, float).T  # Kr r, (m,) or (N, m)
        self.dt_s = rates.dt_s
        self.autopilot = autopilot
        self.n_sub = substeps(rates, autopilot)
        self.x = np.array(x0, dtype=float, ndmin=2)
        self.N = self.x.shape[0]
        self._maps: dict[float, IntervalMap] = {}
        n = plant.n
        self._out = np.empty((self.N, 2 * n))
        self._u_ff = np.empty((self.N, plant.m))
        self._fused: dict[float, FloatArray] = {}
        self._z = np.empty((1, 0))          # one copy: [x | u_ff | fw], sized on first use
        self._zo = np.empty((1, n + plant.m))
        self.u_mean = self.x @ self.Kx.T + self.u_ref                 # input at t = 0

    def _map(self, f3: float) -> IntervalMap:
        mp = self._maps.get(f3)
        if mp is None:
            mp = interval_map(self.plant, self.Kx, f3, self.dt_s, self.n_sub, self.autopilot)
            self._maps[f3] = mp
        return mp

    def substep_times(self, t_start_s: float) -> FloatArray:
        """Midpoints of the substeps of the interval that starts at ``t_start_s``."""
        h = self.dt_s / self.n_sub
        return t_start_s + h * (np.arange(self.n_sub) + 0.5)

    def advance(self, u_add: FloatArray, fw: FloatArray, f3: FloatArray) -> None:
        """Advance every copy by one telemetry interval.

        Parameters
        ----------
        u_add : (N, m) additive correction held over the interval (already limited).
        fw : (N, n_sub * (m + d)) substep values [f_0, w_0, f_1, w_1, ...].
        f3 : (N,) parameter fault over the interval.
        """
        n = self.plant.n
        f3_first = float(f3[0])
        if self.N == 1:
            self._advance_one(u_add, fw, f3_first)
            return
        np.add(u_add, self.u_ref, out=self._u_ff)
        if np.all(f3 == f3_first):
            mp = self._map(f3_first)
            np.matmul(self.x, mp.Mx, out=self._out)
            self._out += self._u_ff @ mp.Mu
            self._out += fw @ mp.Mfw
        else:
            for value in np.unique(f3):
                idx = np.flatnonzero(f3 == value)
                mp = self._map(float(value))
                self._out[idx] = self.x[idx] @ mp.Mx + self._u_ff[idx] @ mp.Mu + fw[idx] @ mp.Mfw
        self.x[:] = self._out[:, :n]
        # Mean commanded input over the interval: Kx mean(x) + Kr r + u_add.
        self.u_mean = self._out[:, n:] @ self.Kx.T + self._u_ff

    def advance_rows(self, rows: NDArray[np.intp], u_add: FloatArray, fw: FloatArray,
                     f3: FloatArray) -> None:
        """Advance the copies ``rows`` (distinct indices) by one telemetry interval; the
        others keep their state. The arguments are those of :meth:`advance` for these rows.

        This is how several vehicles hosted by one process (``sim-vehicle --fleet``) step
        together while one of them holds: the same interval maps, applied to a subset.
        """
        n = self.plant.n
        u_ref = self.u_ref if self.u_ref.ndim == 1 else self.u_ref[rows]
        u_ff = u_add + u_ref
        x = self.x[rows]
        out = np.empty((len(rows), 2 * n))
        for value in np.unique(f3):
            idx = np.flatnonzero(f3 == value)
            mp = self._map(float(value))
            out[idx] = x[idx] @ mp.Mx + u_ff[idx] @ mp.Mu + fw[idx] @ mp.Mfw
        self.x[rows] = out[:, :n]
        self.u_mean[rows] = out[:, n:] @ self.Kx.T + u_ff

    def _advance_one(self, u_add: FloatArray, fw: FloatArray, f3: float) -> None:
        """One copy: ``[x_next | u_mean] = [x | u_ff | fw] @ W`` in one product, W the
        interval map stacked, with u_mean = Kx x_mean + u_ff folded into its last columns."""
        W = self._fused.get(f3)
        n, m = self.plant.n, self.plant.m
        if W is None:
            mp = self._map(f3)
            M = np.vstack([mp.Mx, mp.Mu, mp.Mfw])            # rows: x, u_ff, fw
            U = M[:, n:] @ self.Kx.T                         # Kx x_mean ...
            U[n:n + m] += np.eye(m)                          # ... + u_ff
            W = self._fused[f3] = np.ascontiguousarray(np.hstack([M[:, :n], U]))
            self._z = np.empty((1, W.shape[0]))
        z = self._z
        z[:, :n] = self.x
        np.add(u_add, self.u_ref, out=z[:, n:n + m])
        z[:, n + m:] = fw
        np.matmul(z, W, out=self._zo)
        self.x[:] = self._zo[:, :n]
        self.u_mean = self._zo[:, n:].copy()

    def output(self) -> FloatArray:
        """y = C x, shape (N, p), noise-free."""
        return self.x @ self.plant.C.T
