"""The service's numerical core: Luenberger observer (7), Delta-e filter and u_add (39).

Invariants
----------
* No I/O, no clock: ``step`` takes the sample's time, y and the mean applied input.
* Designed once, stepped cheaply: discretization and the fused step matrix are built in the
  constructor; a step is one matrix product into preallocated buffers and allocates nothing.
* Batch-polymorphic: state arrays have shape (N, .); the live service uses N = 1.
* A rejected sample (non-finite, out of range, out of order) leaves the state untouched.
* Rows of one core can also be stepped apart (a fleet of vehicles, each on its own clock):
  :meth:`FtcCore.row` is an N = 1 core on one row of the buffers, with its own time, Gamma and
  on/off state, and ``step(t_s, y, u_mean, rows=...)`` steps any set of rows in one product,
  with a time per row; a rejected row is reported in the returned mask and changes nothing,
  the other rows step. A row's result is the same arithmetic whichever rows share its step.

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

import math
from typing import overload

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
        self._C_pinv_T = np.linalg.pinv(self.C).T   # reset's least-squares x^ from y, once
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
        # Per-row state for stepping rows apart (``row``, ``step(..., rows=...)``): the time
        # of each row's last step (NaN: none), its on/off state and its step matrix.
        self._t_row = np.full(batch, np.nan)
        self._en_row = np.full(batch, bool(enabled))
        self._W_row: list[FloatArray] = [self._W] * batch
        self.rejected = np.zeros(0, dtype=bool)
        """The rows rejected by the last ``step(..., rows=...)``, in the order of ``rows``."""

    def _design(self, gamma: float | FloatArray) -> None:
        """Build the fused step matrix for ``gamma``; the state is not touched."""
        self._W, self.Gamma, self._GK = self._matrices(gamma)

    def _matrices(self, gamma: float | FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The fused step matrix (row form), Gamma and Gamma K for ``gamma``."""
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
        return np.ascontiguousarray(M.T), G, GK       # row form: o = s @ W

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

    def row(self, r: int) -> FtcCore:
        """An N = 1 core whose state is row ``r`` of this core's buffers (views, not copies).

        Stepping it alone (``step(t_s, y, u_mean)``, as a single vehicle's core) and stepping
        this core with ``rows`` containing ``r`` move the same numbers. Its time, its Gamma
        (:meth:`set_gamma`) and its on/off state are the row's own; it starts with this core's
        Gamma and on/off state.
        """
        if not 0 <= r < self.N:
            raise IndexError(f"row {r} of a core with {self.N} rows")
        core = _RowCore.__new__(_RowCore)
        core.__dict__.update(self.__dict__)
        core._parent, core._r = self, r
        core.N = 1
        p, m = self.p, self.m
        core._s = self._s[r:r + 1]
        core._o = self._o[r:r + 1]
        core.u_add = self.u_add[r:r + 1]
        n, iu, iy = self.n, self._sl[4], self._sl[5]
        core.e_y = core._o[:, 2 * n:2 * n + p]
        core._sample = core._s[:, iu.start:iy.stop]
        core._y_shapes = frozenset({(p,), (1, p)})
        core._u_shapes = frozenset({(m,), (1, m)})
        core.t_s = None
        return core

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
            x_hat0 = y @ self._C_pinv_T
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

    @overload
    def step(self, t_s: float, y: FloatArray, u_mean: FloatArray) -> FloatArray: ...

    @overload
    def step(self, t_s: FloatArray, y: FloatArray, u_mean: FloatArray, *,
             rows: NDArray[np.intp]) -> NDArray[np.bool_]: ...

    def step(self, t_s: float | FloatArray, y: FloatArray, u_mean: FloatArray, *,
             rows: NDArray[np.intp] | None = None) -> FloatArray | NDArray[np.bool_]:
        """Advance by one telemetry interval ending at ``t_s``; return u_add (N, m).

        ``y`` is y(t_s) and ``u_mean`` the mean input applied over (t_s - T, t_s]. The returned
        array is an internal buffer, overwritten by the next step.

        With ``rows`` (B distinct row indices), only those rows step, each on its own time:
        ``t_s`` (B,), ``y`` (B, p) and ``u_mean`` (B, m) are per row, each row uses its own
        Gamma and on/off state, and nothing raises for a bad row. A row whose time is not
        after its last one, or whose values are non-finite or out of range, is left untouched
        and marked in the returned mask (B,) of rejected rows (also ``self.rejected``); the
        corrections of the others are ``self.u_add[rows]``.
        """
        if rows is not None:
            return self._step_rows(np.asarray(t_s, dtype=float), y, u_mean,
                                   np.asarray(rows, dtype=np.intp))
        t_s = float(t_s)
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

    def _step_rows(self, t: FloatArray, y: FloatArray, u_mean: FloatArray,
                   rows: NDArray[np.intp]) -> NDArray[np.bool_]:
        B = rows.shape[0]
        p, m, n2 = self.p, self.m, 2 * self.n
        if t.shape != (B,) or np.shape(y) != (B, p) or np.shape(u_mean) != (B, m):
            raise LinkError(f"batch step: t_s {t.shape}, y {np.shape(y)} and u_mean "
                            f"{np.shape(u_mean)} for {B} rows, expected ({B},), ({B}, {p}) "
                            f"and ({B}, {m})")
        s, o = self._s, self._o
        _, _, iyp, ieyp, iu, iy = self._sl
        s[rows, iu] = u_mean
        s[rows, iy] = y
        lim = self.y_abs_max
        # NaN fails every comparison: a non-finite value, or time, rejects its row; a row
        # never stepped (NaN time) accepts any finite time.
        ok = np.abs(s[rows, iu.start:iy.stop]).max(axis=1) <= lim
        ok &= np.isfinite(t)
        ok &= ~(t <= self._t_row[rows])
        self.rejected = ~ok
        good = rows[ok] if not ok.all() else rows
        if good.shape[0] == 0:
            return self.rejected
        S = s[good]
        Ws = self._W_row
        w0 = Ws[good[0]]
        if all(Ws[r] is w0 for r in good.tolist()):
            O = S @ w0
        else:
            O = np.empty((good.shape[0], o.shape[1]))
            groups: dict[int, list[int]] = {}
            for j, r in enumerate(good.tolist()):
                groups.setdefault(id(Ws[r]), []).append(j)
            for js in groups.values():
                O[js] = S[js] @ Ws[good[js[0]]]
        o[good] = O
        s[good, :n2] = O[:, :n2]
        s[good, iyp] = y[ok]
        s[good, ieyp] = O[:, n2:n2 + p]
        en = self._en_row[good]
        ua = np.clip(O[:, -m:], self._lo, self._hi)
        if en.all():
            self.u_add[good] = ua
        else:
            self.u_add[good[en]] = ua[en]
        self._t_row[good] = t[ok]
        return self.rejected


class _RowCore(FtcCore):
    """:meth:`FtcCore.row`: one row of a batch core; its time, on/off state and step matrix
    are held in the batch core's per-row arrays, where a batched step finds them."""

    _parent: FtcCore
    _r: int

    @property
    def t_s(self) -> float | None:
        t = float(self._parent._t_row[self._r])
        return None if math.isnan(t) else t

    @t_s.setter
    def t_s(self, value: float | None) -> None:
        self._parent._t_row[self._r] = np.nan if value is None else value

    @property
    def _enabled(self) -> bool:
        return bool(self._parent._en_row[self._r])

    @_enabled.setter
    def _enabled(self, on: bool) -> None:
        self._parent._en_row[self._r] = on

    @property
    def _W(self) -> FloatArray:
        return self._parent._W_row[self._r]

    @_W.setter
    def _W(self, W: FloatArray) -> None:
        self._parent._W_row[self._r] = W
