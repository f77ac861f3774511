"""The service's numerical core: Luenberger observer (7), Delta-e filter and u_add (39).

Invariants
----------
* No I/O, no clock: ``step`` takes the sample's time, y and the mean applied input.
* Designed once, stepped cheaply: discretization and the fused step matrix are built in the
  constructor; a step is one matrix product into preallocated buffers and allocates nothing.
* Batch-polymorphic: state arrays have shape (N, .); the live service uses N = 1.
* A rejected sample (non-finite, out of range, out of order) leaves the state untouched.

Equations (Allous & Zanzouri), with the corrections stated
----------------------------------------------------------
Observer (7), corrected: the printed (7) reads ``A x + B u`` and ``y^ = C x``; it must read
``x^' = A x^ + B u + L (y - C x^)``, ``y^ = C x^``. It is driven by the input that was actually
applied over the interval (nominal plus u_add), so that e_x = x - x^ sees the fault.

Delta-e filter and additive control (39), corrected: ``(Gamma - I) B K`` is dimensionally
wrong (m x m times n x m); it is ``B (Gamma - I) K``::

    Delta e' = A Delta e + L e_y - B (Gamma - I) K (e_y + C Delta e)
    u_add    = -Gamma K (e_y + C Delta e)

Discretization at the telemetry interval T: the observer holds the mean applied input (ZOH)
and interpolates y linearly between samples (FOH); the filter interpolates e_y (FOH). Both are
exact matrix exponentials.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import Plant
from ftc_common.errors import LinkError
from ftc_common.model.gains import GainSet
from ftc_common.model.discrete import foh, zoh

FloatArray = NDArray[np.float64]


def gamma_matrix(gamma: float | FloatArray, m: int) -> FloatArray:
    """Gamma = diag(n_1 ... n_m) of (39) from a scalar, a vector or a matrix."""
    g = np.asarray(gamma, float)
    if g.ndim == 0:
        return float(g) * np.eye(m)
    if g.ndim == 1:
        return np.diag(g)
    return g


def _layout(n: int, p: int, m: int) -> tuple[slice, ...]:
    """Columns of the step input s = [x^, De, y_prev, ey_prev, u_mean, y]: the slices
    (ix, ide, iyp, ieyp, iu, iy); the last one ends at the width of s."""
    ix = slice(0, n)
    ide = slice(n, 2 * n)
    iyp = slice(2 * n, 2 * n + p)
    ieyp = slice(2 * n + p, 2 * n + 2 * p)
    iu = slice(2 * n + 2 * p, 2 * n + 2 * p + m)
    iy = slice(2 * n + 2 * p + m, 2 * n + 3 * p + m)
    return ix, ide, iyp, ieyp, iu, iy


class FtcCore:
    """Observer, Delta-e filter and additive correction for N vehicles or scenarios.

    Parameters
    ----------
    plant : the nominal model (A, B, C).
    gains : L and K are used here (Kx, Kr belong to the vehicle's autopilot).
    gamma : Gamma of (39), scalar, per-input vector or m x m matrix.
    dt_s : telemetry interval T.
    u_add_limit : (m,) bound on |u_add|; the service never commands more.
    enabled : when False u_add is zero (monitor-only), the observer still runs.
    batch : N.
    """

    def __init__(self, plant: Plant, gains: GainSet, gamma: float | FloatArray, dt_s: float,
                 u_add_limit: FloatArray | None = None, *, enabled: bool = True,
                 batch: int = 1, y_abs_max: float = 1e6) -> None:
        n, m, p = plant.n, plant.m, plant.p
        self.n, self.m, self.p, self.N = n, m, p, batch
        self.dt_s = float(dt_s)
        self._enabled = enabled
        self.y_abs_max = y_abs_max
        self.C = plant.C
        self._plant, self._gains = plant, gains
        self._sl = _layout(n, p, m)
        self._design(gamma)
        iu, iy = self._sl[4], self._sl[5]
        d_in = iy.stop
        self._s = np.zeros((batch, d_in))
        self._o = np.zeros((batch, 2 * n + p + m))
        self.u_add = np.zeros((batch, m))
        lim = np.full(m, np.inf) if u_add_limit is None else np.asarray(u_add_limit, float)
        self._lo, self._hi = -lim, lim
        self._bounds = list(zip((-lim).tolist(), lim.tolist()))  # per input, for N = 1
        self.e_y = self._o[:, 2 * n:2 * n + p]        # view of the latest residual
        self._sample = self._s[:, iu.start:iy.stop]   # view of the input columns [u_mean, y]
        self._y_shapes = frozenset({(p,), (batch, p)})
        self._u_shapes = frozenset({(m,), (batch, m)})
        self.t_s: float | None = None

    def _design(self, gamma: float | FloatArray) -> None:
        """Build the fused step matrix for ``gamma``; the state is not touched."""
        plant, gains = self._plant, self._gains
        A, B, C = plant.A, plant.B, plant.C
        n, m, p = plant.n, plant.m, plant.p
        L, K = gains.L, gains.K
        G = gamma_matrix(gamma, m)
        dt_s = self.dt_s

        # Observer: x^' = (A - L C) x^ + B u + L y.
        F_o = A - L @ C
        Phi_o = zoh(F_o, B, dt_s)
        Phi, Gu = Phi_o.Phi, Phi_o.Gamma
        _, H0, H1 = foh(F_o, L, dt_s)
        # Filter: De' = (A - B (G - I) K C) De + (L - B (G - I) K) e_y.
        BGK = B @ (G - np.eye(m)) @ K
        F_d = A - BGK @ C
        Phi_d, J0, J1 = foh(F_d, L - BGK, dt_s)
        GK = G @ K

        # Fused step: input s = [x^, De, y_prev, ey_prev, u_mean, y], output
        # o = [x^_new, De_new, e_y, u_add_raw], o = M s (column form).
        ix, ide, iyp, ieyp, iu, iy = self._sl
        d_in = iy.stop
        Xn = np.zeros((n, d_in))                      # x^_new
        Xn[:, ix], Xn[:, iyp], Xn[:, iu], Xn[:, iy] = Phi, H0, Gu, H1
        Ey = -C @ Xn                                  # e_y = y - C x^_new
        Ey[:, iy] += np.eye(p)
        Dn = J1 @ Ey                                  # De_new
        Dn[:, ide] += Phi_d
        Dn[:, ieyp] += J0
        Ua = -GK @ (Ey + C @ Dn)                      # u_add = -Gamma K (e_y + C De_new)
        M = np.vstack([Xn, Dn, Ey, Ua])
        self._W = np.ascontiguousarray(M.T)           # row form: o = s @ W
        self.Gamma = G
        self._GK = GK

    @property
    def enabled(self) -> bool:
        """False: u_add is zero (monitor only); the observer and the filter still run."""
        return self._enabled

    @enabled.setter
    def enabled(self, on: bool) -> None:
        # Switched off, the correction is zero from this moment, not from the next step.
        self._enabled = bool(on)
        if not self._enabled:
            self.u_add[:] = 0.0

    def set_gamma(self, gamma: float | FloatArray) -> None:
        """Use another Gamma of (39) from the next step on, keeping the observer and filter
        state: the step matrix is rebuilt (as at construction), nothing else changes."""
        self._design(gamma)

    # -------------------------------------------------------------------- state

    @property
    def x_hat(self) -> FloatArray:
        return self._s[:, : self.n]

    @property
    def delta_e(self) -> FloatArray:
        return self._s[:, self.n: 2 * self.n]

    @property
    def memory(self) -> FloatArray:
        """View of everything the core remembers between samples: [x^, De, y_prev, ey_prev]."""
        return self._s[:, : 2 * self.n + 2 * self.p]

    def reset(self, t_s: float, y: FloatArray, x_hat0: FloatArray | None = None) -> FloatArray:
        """Start from a first sample: x^ = x_hat0 (default: least-squares C x^ = y), De = 0."""
        y = np.asarray(y, float).reshape(self.N, self.p)
        self.check(y, np.zeros((self.N, self.m)))
        ix, ide, iyp, ieyp, _, _ = self._sl
        if x_hat0 is None:
            x_hat0 = y @ np.linalg.pinv(self.C).T
        self._s[:, ix] = x_hat0
        self._s[:, ide] = 0.0
        self._s[:, iyp] = y
        e_y = y - self._s[:, ix] @ self.C.T
        self._s[:, ieyp] = e_y
        self._o[:, 2 * self.n: 2 * self.n + self.p] = e_y
        if self.enabled:
            np.clip(-e_y @ self._GK.T, self._lo, self._hi, out=self.u_add)
        else:
            self.u_add[:] = 0.0
        self.t_s = float(t_s)
        return self.u_add

    def check(self, y: FloatArray, u: FloatArray) -> None:
        """Raise :class:`LinkError` if ``step(t, y, u)`` would reject these values; change nothing."""
        if np.shape(y) not in ((self.p,), (self.N, self.p)) or \
                np.shape(u) not in ((self.m,), (self.N, self.m)):
            raise LinkError(f"sample rejected: y has shape {np.shape(y)} and u {np.shape(u)}, "
                            f"expected ({self.p},) and ({self.m},) per vehicle")
        if not (np.isfinite(y).all() and np.isfinite(u).all()):
            raise LinkError("sample rejected: non-finite y or applied input")
        if np.abs(y).max(initial=0.0) > self.y_abs_max or np.abs(u).max(initial=0.0) > self.y_abs_max:
            raise LinkError(f"sample rejected: |value| above {self.y_abs_max:g}")

    # -------------------------------------------------------------------- step

    def step(self, t_s: float, y: FloatArray, u_mean: FloatArray) -> FloatArray:
        """Advance by one telemetry interval ending at ``t_s``; return u_add (N, m).

        ``y`` is y(t_s) and ``u_mean`` the mean input applied over (t_s - T, t_s]. The returned
        array is an internal buffer, overwritten by the next step.
        """
        if self.t_s is not None and not t_s > self.t_s:
            raise LinkError(f"sample rejected: time {t_s:.6f} s is not after {self.t_s:.6f} s")
        s, o = self._s, self._o
        _, _, iyp, ieyp, iu, iy = self._sl
        # The sample goes into the input columns [u_mean, y] of s, which the core does not
        # remember between steps, and is checked there with two reductions: min and max
        # propagate NaN and every comparison with NaN is False, so one test rejects non-finite
        # and out-of-range values alike. A rejected sample leaves the memory columns untouched.
        if getattr(y, "shape", None) not in self._y_shapes or getattr(u_mean, "shape", None) not in self._u_shapes:
            self.check(y, u_mean)  # a list, a wrong shape...: the full check, with its message
        s[:, iu] = u_mean
        s[:, iy] = y
        v = self._sample
        lim = self.y_abs_max
        if self.N == 1:
            # One vehicle: a few Python floats are cheaper to test than two numpy reductions;
            # a comparison with NaN is False, so non-finite values fail the same test.
            if not all(-lim <= x <= lim for x in v[0].tolist()):
                self.check(y, u_mean)
        elif not (v.max() <= lim and v.min() >= -lim):
            self.check(y, u_mean)  # names the cause: non-finite or out of range
        np.matmul(s, self._W, out=o)
        n2 = 2 * self.n
        s[:, :n2] = o[:, :n2]
        s[:, iyp] = y
        s[:, ieyp] = self.e_y
        if self.enabled:
            if self.N == 1:     # np.clip on two values costs more than the step's matmul
                self.u_add[0] = [min(max(x, lo), hi) for x, (lo, hi)
                                 in zip(o[0, -self.m:].tolist(), self._bounds)]
            else:
                np.clip(o[:, -self.m:], self._lo, self._hi, out=self.u_add)
        self.t_s = float(t_s)
        return self.u_add
