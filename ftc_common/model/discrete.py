"""Exact discretization of linear systems, and the plant facts both ends rely on.

Invariants
----------
* Pure functions of arrays; no I/O, no clocks.
* Every discretization is an exact matrix exponential of an augmented system: zero-order hold
  (ZOH) for inputs held over the interval, first-order hold (FOH) for inputs interpolated
  linearly between two samples, and the exact integral of the state over the interval (used to
  report the *mean* applied input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from ftc_common.config import Plant

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Discrete:
    """x[k+1] = Phi x[k] + Gamma v[k];  integral of x over the step = Phi_int x[k] + Gamma_int v[k]."""

    Phi: FloatArray
    Gamma: FloatArray
    Phi_int: FloatArray
    Gamma_int: FloatArray


def zoh(F: FloatArray, G: FloatArray, dt_s: float) -> Discrete:
    r"""Exact zero-order-hold discretization of :math:`\dot x = F x + G v`, with the state integral.

    The block exponential

    .. math:: \exp\left(\begin{bmatrix} F & G & 0\\ 0 & 0 & 0\\ I & 0 & 0\end{bmatrix}\Delta t\right)

    gives :math:`\Phi = e^{F\Delta t}` and :math:`\Gamma = \int_0^{\Delta t} e^{Fs}G\,ds` in its
    first block row and :math:`\int_0^{\Delta t} x(s)\,ds` in its last one.
    """
    n, k = G.shape
    M = np.zeros((2 * n + k, 2 * n + k))
    M[:n, :n] = F
    M[:n, n:n + k] = G
    M[n + k:, :n] = np.eye(n)
    E = sla.expm(M * dt_s)
    return Discrete(Phi=E[:n, :n], Gamma=E[:n, n:n + k],
                    Phi_int=E[n + k:, :n], Gamma_int=E[n + k:, n:n + k])


def foh(F: FloatArray, G: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""Exact first-order-hold discretization of :math:`\dot x = F x + G v`.

    With :math:`v` linear between :math:`v_0 = v(t_k)` and :math:`v_1 = v(t_{k+1})`,
    :math:`x_{k+1} = \Phi x_k + H_0 v_0 + H_1 v_1`. Returns ``(Phi, H0, H1)``.
    """
    n, k = G.shape
    M = np.zeros((n + 2 * k, n + 2 * k))
    M[:n, :n] = F
    M[:n, n:n + k] = G
    M[n:n + k, n + k:] = np.eye(k) / dt_s  # d v / dt = (v1 - v0) / dt
    E = sla.expm(M * dt_s)
    Phi = E[:n, :n]
    E_v0 = E[:n, n:n + k]      # response to v(0) carried along the ramp
    E_slope = E[:n, n + k:]    # response to the slope state (v1 - v0)
    return Phi, E_v0 - E_slope, E_slope


def dc_gain(plant: Plant) -> FloatArray:
    """Open-loop steady-state gain G0 = -C A^-1 B (p x m)."""
    return -plant.C @ np.linalg.solve(plant.A, plant.B)


def reference(plant: Plant, u_ref: FloatArray) -> FloatArray:
    """The reference r = G0 u_ref.

    Correction of Section 4: the paper's "reference input u = [1 1]^T" has two entries while
    r in (5) has p = 3. With m = 2 inputs and p = 3 outputs only references in range(G0) can be
    tracked offset-free, and range(G0) = range(C (A + B Kx)^-1 B) for every stabilising Kx, so
    this r does not depend on the gain set.
    """
    return dc_gain(plant) @ u_ref


def spectral_radius(M: FloatArray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def spectral_abscissa(M: FloatArray) -> float:
    return float(np.max(np.linalg.eigvals(M).real))
