"""The fast engine of :func:`gcs_service.simulate.simulate`: the closed loop as one fused map per step.

One telemetry interval of the closed loop (vehicle under its autopilot, FtcCore, the vehicle's
limits on u_add) is, apart from the limits, linear in

    record_{k-1} = [x, x^, De, a | v_{k-1}, v_k, f_k, w_k, Kr r, 1]     (column form, (D, N))

with x the vehicle state, x^ / De the core's observer and filter states, a the applied u_add
of interval k, v the sensor noise, f / w the fault and disturbance at the substeps of interval
k. So a step is ``state_k = W_k @ record_{k-1}`` (one matmul) followed by the limits, and one
more matmul gives the reported [y, e_y, u_mean] of the sample; a block of steps' reports are
then copied into the result arrays a channel at a time.

Invariants
----------
* Same model as the reference engine: the fused matrices are obtained by probing the very
  step functions the live processes run (``VehicleDynamics.advance``, ``FtcCore.step``) with
  unit inputs, one map per distinct value of the parameter fault f3; the limits are
  ``limit_step``'s (clamp, then slew) written as one clip to the intersection of the two
  intervals. The engines agree to rounding (the tests hold them to 1e-9).
* Scenario axis last; the scenarios are reordered internally so that equal parameter-fault
  schedules are contiguous (a step with different f3 values is one matmul per block), and
  put back in the caller's order in the result.
* A scenario's arithmetic does not depend on the other scenarios of the batch or on the
  thread split: the step matmuls are cut into whole ``TILE``s of columns from each block's
  start and the rest (BLAS can sum a call's last columns in another order), the matmuls over
  the scenario axis outside the step loop (initial record, reference input, the detector's
  quadratic form) are elementwise ufuncs in index order, and the record layout is decided
  on the whole batch.
* ``threads`` > 1 splits the sorted scenario axis at multiples of ``TILE`` that leave every
  call's tiles unchanged, one thread per part with its own buffers writing its columns of
  the shared result arrays; results are identical to one thread. (Default one thread: the
  step loop is many small numpy calls under the GIL, and two threads measured slower.)
* Only the requested outputs are stored (``out`` holds them); the rest are computed per
  block and dropped.
* The per-step loop (:func:`step_loop`) does the matmuls and three elementwise ufunc calls,
  all into preallocated buffers; it allocates nothing. Steps run in blocks of ``SUB`` so that
  a block's records are still in cache for the output and detector passes after it; faults,
  disturbance and the fused matrices are evaluated per block.
* Noise comes from each scenario's own generator, drawn in chunks of ``CHUNK`` samples as in
  the reference engine, so a scenario gives the same numbers alone or inside a batch. For
  large batches the next chunk is drawn in one worker thread while the steps run; the
  numbers do not depend on it.
* The detector does not feed back, so it runs after each block, with the reference's window
  (re-summed at the same samples, the same additions in the same order) and hysteresis rules;
  its prefix sums, run lengths and latch go a sample (a row of N) at a time.
* A sample the core would reject (non-finite or above its range) raises the core's
  :class:`LinkError`, once per block instead of at the sample (with threads, the earliest
  block's error; the other parts stop before that block).
* No I/O.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, Plant, Rates, Scenario
from ftc_common.errors import LinkError
from ftc_common.faults import FaultSchedule, _FaultTable, disturbance
from ftc_common.gains import GainSet
from sim_vehicle.dynamics import VehicleDynamics, substeps

from .ftc import FtcCore

FloatArray = NDArray[np.float64]

#: The core's default range check, which the reference engine's core applies to y and u_mean.
_CORE_Y_ABS_MAX = float(inspect.signature(FtcCore).parameters["y_abs_max"].default)


@dataclass(frozen=True, slots=True)
class Layout:
    """Sizes of the loop, and the slices of the probe's input vector
    ``[x, x^, De, a, v_{k-1}, v_k, f (n_sub m), w (n_sub), Kr r]``."""

    n: int
    m: int
    p: int
    n_sub: int
    d: int

    @property
    def n_state(self) -> int:
        return 3 * self.n + self.m

    @property
    def n_probe(self) -> int:
        return self.n_state + 2 * self.p + self.n_sub * self.m + self.n_sub + self.m

    def probe_slices(self) -> dict[str, slice]:
        n, m, p, ns = self.n, self.m, self.p, self.n_sub
        s = self.n_state
        return {"x": slice(0, n), "xh": slice(n, 2 * n), "De": slice(2 * n, 3 * n),
                "a": slice(3 * n, s), "vprev": slice(s, s + p), "v": slice(s + p, s + 2 * p),
                "f": slice(s + 2 * p, s + 2 * p + ns * m),
                "w": slice(s + 2 * p + ns * m, s + 2 * p + ns * m + ns),
                "uref": slice(s + 2 * p + ns * m + ns, self.n_probe)}


def fused_map(plant: Plant, gains: GainSet, rates: Rates, core: FtcCore, f3: float,
              lay: Layout) -> FloatArray:
    """Row-form matrix M (n_probe, n_out): outputs = inputs @ M for one interval at this f3.

    Outputs, in this order: the next state [x, x^, De, raw u_add] and the reported
    [y, e_y, u_mean] of the sample that ends the interval.

    Built by running ``VehicleDynamics.advance`` and ``FtcCore.step`` on the unit inputs.
    """
    P = lay.n_probe
    sl = lay.probe_slices()
    n, m, p, ns = lay.n, lay.m, lay.p, lay.n_sub
    eye = np.eye(P)
    C = plant.C
    veh = VehicleDynamics(plant, gains.Kx, gains.Kr, np.zeros(p), rates, gains.autopilot,
                          eye[:, sl["x"]])
    veh.u_ref = eye[:, sl["uref"]]
    k = m + lay.d
    fw = np.zeros((P, ns * k))
    for j in range(ns):
        fw[:, j * k:j * k + m] = eye[:, sl["f"]][:, j * m:(j + 1) * m]
        fw[:, j * k + m:(j + 1) * k] = eye[:, sl["w"]][:, j:j + 1]
    veh.advance(eye[:, sl["a"]], fw, np.full(P, f3))
    y = veh.output() + eye[:, sl["v"]]
    u_mean = veh.u_mean
    y_prev = eye[:, sl["x"]] @ C.T + eye[:, sl["vprev"]]
    ey_prev = y_prev - eye[:, sl["xh"]] @ C.T
    core.t_s = None
    mem = core.memory
    mem[:, :n] = eye[:, sl["xh"]]
    mem[:, n:2 * n] = eye[:, sl["De"]]
    mem[:, 2 * n:2 * n + p] = y_prev
    mem[:, 2 * n + p:] = ey_prev
    raw = core.step(1.0, y, u_mean)
    return np.hstack([veh.x, core.x_hat, core.delta_e, raw, y, core.e_y, u_mean])


def _param_signature(faults: Sequence) -> tuple:  # type: ignore[type-arg]
    par = [f for f in faults if f.actuator < 0]
    return tuple(_FaultTable.of([par]).keys()) if par else ()


class _Detector:
    """ResidualDetector's rules, evaluated a chunk of samples at a time (it does not feed back).

    The window sums follow the reference's ring, re-summed at blocks of W samples aligned on
    sample 0: S_k = (P(k) - P'(k - W)) + P'(end), with P the prefix sum in k's block and P'
    the previous block's (the same additions in the same order). Prefix sums and the run
    lengths of the hysteresis go a sample (a row of N) at a time with elementwise ufuncs, the
    rest per chunk; nothing depends on N but the row length.
    """

    def __init__(self, sigma_inv: FloatArray, window: int, threshold: float, clear_ratio: float,
                 raise_hold: int, clear_hold: int, N: int) -> None:
        self.sig = np.asarray(sigma_inv, float)
        self.W = max(1, int(window))
        self.h = float(threshold)
        self.clear_level = clear_ratio * self.h
        self.raise_hold = max(1, int(raise_hold))
        self.clear_hold = max(1, int(clear_hold))
        self.P_cur = np.zeros((self.W, N))      # prefix sums of q in the current block of W
        self.P_prev = np.zeros((self.W, N))     # and in the previous one
        self.above = np.zeros(N, dtype=np.int32)   # run lengths at the last sample
        self.below = np.zeros(N, dtype=np.int32)
        self.alarm = np.zeros(N, dtype=bool)
        try:
            self.chol: FloatArray | None = np.linalg.cholesky(self.sig).T
        except np.linalg.LinAlgError:
            self.chol = None

    def _quad(self, e_y: FloatArray) -> FloatArray:
        """e^T Sigma^-1 e per column of e_y (p, M): |L^T e|^2 (or e . Sigma^-1 e), summed in
        index order with elementwise ufuncs (a column's value does not depend on M), in
        pieces that stay in cache."""
        Lm = self.chol if self.chol is not None else self.sig
        terms = [[(j, float(Lm[i, j])) for j in range(Lm.shape[1]) if Lm[i, j] != 0.0]
                 for i in range(Lm.shape[0])]
        M = e_y.shape[1]
        q = np.empty(M)
        piece = _QUAD_PIECE
        z = np.empty(min(M, piece))
        t = np.empty(min(M, piece))
        mul, add = np.multiply, np.add
        for a in range(0, M, piece):
            b = min(M, a + piece)
            e = e_y[:, a:b]
            qv, zv, tv = q[a:b], z[:b - a], t[:b - a]
            for i, row in enumerate(terms):
                if not row:
                    zv.fill(0.0)
                else:
                    mul(e[row[0][0]], row[0][1], out=zv)
                    for j, c in row[1:]:
                        mul(e[j], c, out=tv)
                        add(zv, tv, out=zv)
                mul(zv, zv if self.chol is not None else e[i], out=zv)
                if i == 0:
                    qv[...] = zv
                else:
                    add(qv, zv, out=qv)
        return q

    def run(self, e_y: FloatArray, C: int, k0: int, stat_out: FloatArray,
            alarm_out: NDArray[np.bool_]) -> None:
        """Residuals (p, C*N) of samples k0..k0+C-1; writes statistic and alarm (C, N)."""
        N = stat_out.shape[1]
        W = self.W
        q = self._quad(e_y).reshape(C, N)
        add = np.add
        i0 = 0
        while i0 < C:
            k = k0 + i0
            r0 = k % W
            i1 = min(C, i0 + W - r0)
            r1 = r0 + i1 - i0
            P = self.P_cur
            if r0 == 0:
                P[0] = q[i0]
            else:
                add(P[r0 - 1], q[i0], out=P[r0])
            for r in range(r0 + 1, r1):
                add(P[r - 1], q[i0 + r - r0], out=P[r])
            seg = stat_out[i0:i1]
            if k >= W:
                np.subtract(P[r0:r1], self.P_prev[r0:r1], out=seg)
                seg += self.P_prev[W - 1]
            else:
                seg[...] = P[r0:r1]
            if r1 == W:
                self.P_cur, self.P_prev = self.P_prev, self.P_cur
            i0 = i1
        if k0 < W:
            counts = np.minimum(np.arange(k0 + 1, k0 + C + 1), W).astype(float)
            np.divide(stat_out, counts[:, None], out=stat_out)
        else:
            stat_out /= float(W)
        if self.h <= 0.0:
            alarm_out[:] = False
            return
        rise, self.above = _held(stat_out > self.h, self.above, self.raise_hold)
        fall, self.below = _held(stat_out < self.clear_level, self.below, self.clear_hold)
        alarm = self.alarm
        if self.clear_level >= self.h and np.any(rise & fall):
            # Raise and clear possible at once (clear_ratio > 1): the rules sample by sample.
            alarm = alarm.copy()
            for i in range(C):
                alarm ^= (~alarm & rise[i]) | (alarm & fall[i])
                alarm_out[i] = alarm
        elif not alarm.any() and not rise.any():
            alarm_out[:] = False
        else:
            # Then the rules are a latch: raised by a rise, cleared by a fall (never both).
            np.logical_not(fall, out=fall)
            prev = alarm
            for i in range(C):
                cur = alarm_out[i]
                np.logical_and(prev, fall[i], out=cur)
                np.logical_or(cur, rise[i], out=cur)
                prev = cur
        self.alarm = alarm_out[-1].copy()


def _held(cond: NDArray[np.bool_], carry: NDArray[np.int32], hold: int
          ) -> tuple[NDArray[np.bool_], NDArray[np.int32]]:
    """Whether ``cond`` has held for ``hold`` samples at each sample (C, N), continuing a run of
    ``carry`` (N,) samples; and the run length at the last sample."""
    if hold == 1:
        return cond, carry                    # the run before does not matter
    C = cond.shape[0]
    run = np.empty(cond.shape, dtype=np.int32)
    prev = carry
    for i in range(C):
        cur = run[i]
        np.add(prev, 1, out=cur)
        np.multiply(cur, cond[i], out=cur)
        prev = cur
    return run >= hold, run[-1].copy()


def simulate_fast(plant: Plant, gains: GainSet, rates: Rates, scenarios: Sequence[Scenario],
                  gamma: float | FloatArray, u_add_limit: FloatArray, rate_limit: FloatArray,
                  enabled: bool, detector: DetectorSettings | None,
                  disturbance_phase: FloatArray | None, T: int, r: FloatArray, chunk: int,
                  out: dict[str, FloatArray], threads: int = 1) -> None:
    """Fill the arrays in ``out`` (any of y, u_add, u_mean, e_y, statistic, alarm, in the
    reference's shapes (T, N, .)); the fields not in ``out`` are computed but not stored.

    ``threads`` > 1 splits the scenario axis (in sorted order) into that many contiguous parts,
    each run in its own thread with its own buffers into its columns of the arrays. It changes
    no number: a scenario's arithmetic does not depend on the split (see TILE).
    """
    N = len(scenarios)
    threads = max(1, int(threads))
    perm, bounds = _order(scenarios)
    cuts = _split_points(bounds, N, threads)
    if not cuts:
        _simulate_part(plant, gains, rates, scenarios, gamma, u_add_limit, rate_limit, enabled,
                       detector, disturbance_phase, T, r, chunk, out, _Abort(), None, None)
        return
    flags = _Flags.of(plant, gains, scenarios, disturbance_phase, r)
    from concurrent.futures import ThreadPoolExecutor
    edges = [0, *cuts, N]
    identity = bool(np.array_equal(perm, np.arange(N)))
    abort = _Abort()
    phases = None if disturbance_phase is None else np.asarray(disturbance_phase, float)

    def part(j: int) -> None:
        a, b = edges[j], edges[j + 1]
        idx = perm[a:b]                           # this part's scenarios, in sorted order
        if identity:
            dst, cols = {name: arr[:, a:b] for name, arr in out.items()}, None
        else:
            dst, cols = out, idx
        try:
            _simulate_part(plant, gains, rates, [scenarios[i] for i in idx], gamma, u_add_limit,
                           rate_limit, enabled, detector,
                           None if phases is None else phases[idx], T, r[idx], chunk, dst, abort,
                           flags, cols)
        except BaseException as exc:
            abort.at(getattr(exc, "_ftc_block", 0))
            raise

    with ThreadPoolExecutor(max_workers=len(edges) - 2) as pool:
        futures = [pool.submit(part, j) for j in range(1, len(edges) - 1)]
        errors: list[BaseException] = []
        try:
            part(0)
        except BaseException as exc:  # noqa: BLE001 - re-raised below, the earliest first
            errors.append(exc)
        for fut in futures:
            exc_ = fut.exception()
            if exc_ is not None:
                errors.append(exc_)
    if errors:
        # The error of the earliest block, as the single-threaded run would raise it.
        raise min(errors, key=lambda e: getattr(e, "_ftc_block", -1))


#: Column tile of the step matmuls: a call covers a multiple of TILE columns, or is the tail of
#: a block. BLAS may sum a column differently depending on where it falls in a call (the last
#: few columns of a call can go to another kernel); with calls cut at the same multiples of
#: TILE from a block's start, a column's arithmetic is the same whatever the thread split.
TILE = 64


def _order(scenarios: Sequence[Scenario]) -> tuple[NDArray[np.intp], list[tuple[int, int]]]:
    """Scenario order with equal parameter-fault schedules contiguous (stable), and the
    [start, end) of each schedule's block in that order."""
    N = len(scenarios)
    sig_ids: dict[tuple, int] = {}  # type: ignore[type-arg]
    memo: dict[int, tuple] = {}  # type: ignore[type-arg]  # by fault list (often shared)

    def signature(faults: Sequence) -> tuple:  # type: ignore[type-arg]
        key = id(faults)
        if key not in memo:
            memo[key] = _param_signature(faults)
        return memo[key]

    sig_of = np.array([sig_ids.setdefault(signature(s.faults), len(sig_ids))
                       for s in scenarios], dtype=np.intp)
    perm = np.argsort(sig_of, kind="stable")
    sig_sorted = sig_of[perm]
    bstarts = np.flatnonzero(np.r_[True, sig_sorted[1:] != sig_sorted[:-1]])
    return perm, list(zip(bstarts.tolist(), np.r_[bstarts[1:], N].tolist()))


def _tiles(j0: int, j1: int) -> list[tuple[int, int]]:
    """[j0, j1) as the calls of the step loop: the whole TILEs, then the rest."""
    k = j0 + (j1 - j0) // TILE * TILE
    return [(a, b) for a, b in ((j0, k), (k, j1)) if b > a]


def _split_points(bounds: list[tuple[int, int]], N: int, threads: int) -> list[int]:
    """Cuts of the sorted scenario axis into ``threads`` parts that leave every column's
    arithmetic unchanged: multiples of TILE that are a block's start, or inside a block that
    starts at a multiple of TILE. Nearest the even split; [] for one part (or none found)."""
    if threads <= 1:
        return []
    ok: list[int] = []
    for j0, j1 in bounds:
        if j0 % TILE == 0:
            ok += range(j0 if j0 > 0 else TILE, j1, TILE)
    ok = sorted(set(c for c in ok if 0 < c < N))
    cuts: list[int] = []
    for q in range(1, threads):
        best = min((c for c in ok if not cuts or c > cuts[-1]),
                   key=lambda c: abs(c - q * N / threads), default=None)
        if best is not None:
            cuts.append(best)
    return cuts


@dataclass(frozen=True, slots=True)
class _Flags:
    """Which exogenous inputs get record rows (per scenario) or enter as common inputs: decided
    on the whole batch, so that every part of a split uses the same record layout."""

    f_common: bool
    w_per_scen: bool
    uref_common: bool
    noisy: bool

    @staticmethod
    def of(plant: Plant, gains: GainSet, scenarios: Sequence[Scenario],
           disturbance_phase: FloatArray | None, r: FloatArray,
           schedule: FaultSchedule | None = None) -> "_Flags":
        if schedule is None:
            schedule = FaultSchedule([s.faults for s in scenarios], plant.m)
        u_ref = _rowdot(r, np.asarray(gains.Kr, float))
        return _Flags(
            f_common=schedule.n_groups == 1,
            w_per_scen=disturbance_phase is not None and len(scenarios[0].disturbance) > 0,
            uref_common=bool(np.all(u_ref == u_ref[:1])),
            noisy=bool(any(np.any(np.asarray(s.sensor_noise_std) > 0) for s in scenarios)))


def _rowdot(a: FloatArray, B: FloatArray) -> FloatArray:
    """``a @ B.T`` for a (N, k), B (q, k), summed in index order per element with elementwise
    ufuncs, so a row's value does not depend on N (a BLAS call's might)."""
    a = np.asarray(a, float)
    B = np.asarray(B, float)
    out = a[:, :1] * B[:, 0]
    for j in range(1, B.shape[1]):
        out += a[:, j:j + 1] * B[:, j]
    return out


class _Abort:
    """The earliest block at which a part failed: the other parts stop before reaching it."""

    def __init__(self) -> None:
        self.block = np.iinfo(np.int64).max

    def at(self, c0: int) -> None:
        self.block = min(self.block, c0)


def _simulate_part(plant: Plant, gains: GainSet, rates: Rates, scenarios: Sequence[Scenario],
                   gamma: float | FloatArray, u_add_limit: FloatArray, rate_limit: FloatArray,
                   enabled: bool, detector: DetectorSettings | None,
                   disturbance_phase: FloatArray | None, T: int, r: FloatArray, chunk: int,
                   out: dict[str, FloatArray], abort: "_Abort", flags: "_Flags | None",
                   cols: NDArray[np.intp] | None) -> None:
    """:func:`simulate_fast` on one set of scenarios, into ``out`` (views allowed), or into
    the columns ``cols`` of ``out``; ``flags`` of the whole batch (None: these scenarios are
    the whole batch)."""
    N = len(scenarios)
    dt = rates.dt_s
    n, m, p = plant.n, plant.m, plant.p
    d = plant.D.shape[1]
    n_sub = substeps(rates, gains.autopilot)
    lay = Layout(n, m, p, n_sub, d)
    S = lay.n_state
    ia = slice(3 * n, S)
    probe = lay.probe_slices()

    # Scenario order: equal parameter-fault schedules contiguous.
    lperm, bounds = _order(scenarios)
    bstarts = np.array([j0 for j0, _ in bounds], dtype=np.intp)
    B = len(bounds)
    scen = [scenarios[i] for i in lperm]
    perm = lperm if cols is None else np.asarray(cols)[lperm]     # columns of ``out``
    identity = bool(np.array_equal(perm, np.arange(N))) and cols is None

    schedule = FaultSchedule([s.faults for s in scen], m)
    if flags is None:
        flags = _Flags.of(plant, gains, scenarios, disturbance_phase, r, schedule)
    f_common, w_per_scen = flags.f_common, flags.w_per_scen
    uref_common, noisy = flags.uref_common, flags.noisy
    dist_terms = scen[0].disturbance
    phase = None if disturbance_phase is None else np.asarray(disturbance_phase, float)[lperm]
    u_ref = _rowdot(r[lperm], np.asarray(gains.Kr, float))             # (N, m)
    noise_std = np.stack([s.sensor_noise_std for s in scen])           # (N, p)
    rngs = [np.random.default_rng(s.seed) for s in scen]
    x0 = np.stack([s.x0 for s in scen]).astype(float)                  # (N, n)

    # Record rows: the state [x, x^, De, a], the per-scenario exogenous inputs, a row of ones
    # that carries the inputs common to all scenarios (they enter W's last column).
    rows: list[tuple[str, int]] = []
    if noisy:
        rows += [("vprev", p), ("v", p)]
    if not f_common:
        rows.append(("f", n_sub * m))
    if w_per_scen:
        rows.append(("w", n_sub))
    if not uref_common:
        rows.append(("uref", m))
    common_names = [nm for nm in ("f", "w", "uref") if nm not in dict(rows)]
    rows.append(("one", 1))
    rs: dict[str, slice] = {}
    pos = S
    for nm, width in rows:
        rs[nm] = slice(pos, pos + width)
        pos += width
    D = pos
    rec_cols = np.concatenate([np.arange(S)] + [np.arange(probe[nm].start, probe[nm].stop)
                                                  for nm, _ in rows if nm != "one"])
    com_cols = np.concatenate([np.arange(probe[nm].start, probe[nm].stop)
                               for nm in common_names]) if common_names else np.zeros(0, np.intp)
    n_com = com_cols.size

    core = FtcCore(plant, gains, gamma, dt, None, enabled=True, batch=lay.n_probe,
                   y_abs_max=np.inf)
    maps: dict[float, int] = {}
    W_rec: list[FloatArray] = []      # (S + m, D - 1) per map, column form: [state; u_mean]
    W_com: list[FloatArray] = []      # (S + m, n_com)
    O = 2 * p + m                                      # reported rows [y, e_y, u_mean]

    def map_id(value: float) -> int:
        i = maps.get(value)
        if i is None:
            M = fused_map(plant, gains, rates, core, value, lay)
            if not enabled:
                M[:, ia] = 0.0                      # u_add stays zero
            i = maps[value] = len(W_rec)
            W_rec.append(np.ascontiguousarray(M[rec_cols].T))
            W_com.append(np.ascontiguousarray(M[com_cols].T))
        return i

    lim = np.asarray(u_add_limit, float).reshape(m, 1)
    ms = (np.asarray(rate_limit, float) * dt).reshape(m, 1)
    pm = np.stack([-ms, ms])                        # (2, m, 1)
    lo, hi = -lim, lim

    # Steps go in blocks of SUB (records stay in cache); noise in blocks of ``chunk``.
    C = min(SUB, chunk) if chunk % SUB == 0 else chunk
    # Record rows: [state | exogenous inputs | one] feed the step, [y, e_y, u_mean] reported.
    rec = _record_buffer(D + O, C + 1, N)
    rec[rs["one"]] = 1.0
    if "uref" in rs:
        rec[rs["uref"]] = u_ref.T[:, None, :]
    bnd = np.empty((2, m, N))
    # The matmul calls of a step, (map, columns): all scenarios under map 0 when every block
    # has the same map, else block by block; each cut into whole TILEs and the rest.
    calls = ([(0, a, b) for a, b in _tiles(0, N)],
             [(k, a, b) for k, (j0, j1) in enumerate(bounds) for a, b in _tiles(j0, j1)])
    views = [(rec[:D, i], rec[:S, i], rec[ia, i][None], rec[ia, i], rec[D:, i])
             for i in range(C + 1)]
    W_state = np.empty((C + 1, B, S, D))
    W_out = np.empty((C + 1, B, O, D))
    common_in = np.zeros((C + 1, n_com))
    h = dt / n_sub
    det = None
    if detector is not None:
        sig = detector.sigma_inv if detector.sigma_inv is not None else np.eye(p)
        det = _Detector(sig, int(round(detector.window_s / dt)), detector.threshold,
                        detector.clear_ratio, max(1, int(round(detector.raise_hold_s / dt))),
                        max(1, int(round(detector.clear_hold_s / dt))), N)
    stat_buf = np.empty((C, N))
    alarm_buf = np.empty((C, N), dtype=bool)
    pinvC = np.linalg.pinv(plant.C)
    GK = core.Gamma @ gains.K
    noise = _Noise(rngs, noise_std, chunk, threaded=N * chunk >= _THREAD_MIN) if noisy else None
    v_chunk = None
    if noise is not None:
        noise.request(min(T, chunk))

    def emit(c0: int, c1: int) -> None:
        """Reported outputs and detector of samples c0..c1-1 (record rows 1..nc)."""
        nc = c1 - c0
        rep_rows = rec[D:, 1:nc + 1]
        yv = rep_rows[:p]
        uv = rep_rows[2 * p:]
        if not (max(yv.max(), uv.max()) <= _CORE_Y_ABS_MAX
                and min(yv.min(), uv.min()) >= -_CORE_Y_ABS_MAX):
            abort.at(c0)
            err = LinkError("sample rejected: non-finite y or applied input, or |value| "
                            f"above {_CORE_Y_ABS_MAX:g} (between samples {c0} and {c1 - 1})")
            err._ftc_block = c0  # type: ignore[attr-defined]
            raise err
        for name, src in (("y", yv), ("e_y", rep_rows[p:2 * p]), ("u_mean", uv),
                          ("u_add", rec[ia, 1:nc + 1])):
            if name in out:
                _put(out[name], c0, c1, src, identity, perm)
        if det is not None:
            det.run(rep_rows[p:2 * p].reshape(p, nc * N), nc, c0, stat_buf[:nc],
                    alarm_buf[:nc])
            for name, src in (("statistic", stat_buf[:nc]), ("alarm", alarm_buf[:nc])):
                if name in out:
                    _put(out[name], c0, c1, src, identity, perm)

    try:
        for c0 in range(0, T, C):
            if c0 >= abort.block:
                return
            c1 = min(T, c0 + C)
            nc = c1 - c0
            ks = np.arange(c0, c1)
            starts = (ks - 1) * dt
            sub_t = (starts[:, None] + (np.arange(n_sub) + 0.5) * h).ravel()   # (nc * n_sub,)
            # --- exogenous inputs of intervals c0..c1-1 into record rows 0..nc-1 (row i-1
            # feeds row i); noise of the next chunk is drawn meanwhile
            if noise is not None:
                off = c0 % chunk
                if off == 0:
                    v_chunk = noise.take()
                    nxt = c0 + chunk
                    if nxt < T:
                        noise.request(min(T, nxt + chunk) - nxt)
                v = rec[rs["v"], :nc]
                v[...] = v_chunk[:, off:off + nc]
                rec[rs["vprev"], 1:nc + 1] = v     # row 0's is the previous block's last v
            com_parts = []
            if f_common:
                fg, _ = schedule.evaluate_groups(sub_t)                  # (nc*n_sub, 1, m)
                com_parts.append(fg.reshape(nc, n_sub * m))
            else:
                f_sub, _ = schedule.evaluate(sub_t)                      # (nc*n_sub, N, m)
                rec[rs["f"], :nc] = f_sub.reshape(nc, n_sub, N, m).transpose(
                    1, 3, 0, 2).reshape(n_sub * m, nc, N)
            if w_per_scen:
                w_sub = disturbance(dist_terms, sub_t, phase)            # (nc*n_sub, N)
                rec[rs["w"], :nc] = w_sub.reshape(nc, n_sub, N).transpose(1, 0, 2)
            elif "w" in common_names:
                w_sub = disturbance(dist_terms, sub_t)                   # (nc*n_sub,)
                com_parts.append(w_sub.reshape(nc, n_sub))
            if uref_common:
                com_parts.append(np.broadcast_to(u_ref[0], (nc, m)))
            if n_com:
                common_in[1:nc + 1] = np.concatenate(com_parts, axis=1)
            _, f3_groups = schedule.evaluate_groups(starts + 0.5 * dt)
            f3_blk = f3_groups[:, schedule.group[bstarts]]               # (nc, B)
            ids = np.empty((nc, B), dtype=np.intp)
            for val in np.unique(f3_blk):
                ids[f3_blk == val] = map_id(float(val))
            Wr = np.stack(W_rec)[ids]                                     # (nc, B, S+m, D-1)
            Wcol = np.einsum("ibok,ik->ibo", np.stack(W_com)[ids], common_in[1:nc + 1])
            W_state[1:nc + 1, :, :, :D - 1] = Wr[:, :, :S]
            W_state[1:nc + 1, :, :, D - 1] = Wcol[:, :, :S]
            W_out[1:nc + 1, :, :, :D - 1] = Wr[:, :, S:]
            W_out[1:nc + 1, :, :, D - 1] = Wcol[:, :, S:]
            uniform = np.all(ids == ids[:, :1], axis=1)                   # (nc,)

            # --- the step loop
            i0 = 1
            if c0 == 0:
                _init_record(rec, x0, plant.C, pinvC, GK, enabled, lo, hi, ms, n, ia, rs, noisy, D)
                rec[D + 2 * p:, 1] = (_rowdot(x0, np.asarray(gains.Kx, float)) + u_ref).T
                i0 = 2
            step_loop(W_state, W_out, views, uniform, calls, i0, nc + 1, enabled, pm, lo, hi,
                      bnd)

            # --- reported outputs and detector of the block
            emit(c0, c1)
            rec[:S, 0] = rec[:S, nc]               # row 0 carries the block's last record
            if noisy:
                rec[rs["vprev"], 0] = rec[rs["vprev"], nc]
    finally:
        if noise is not None:
            noise.close()


#: Columns of the detector's quadratic form evaluated at once (they stay in cache).
_QUAD_PIECE = 4096

#: Steps per block of the step loop (a divisor of CHUNK): the block's records stay in cache
#: for the output and detector passes that follow it.
SUB = 64

#: Scenario-samples per chunk above which noise is drawn in a worker thread.
_THREAD_MIN = 32768


class _Noise:
    """Sensor noise of each scenario from its own generator, drawn a chunk at a time in order.

    The draws can run in one worker thread (the generators release the GIL while filling) so
    that they overlap the step loop; the numbers do not depend on it.
    """

    def __init__(self, rngs: list[np.random.Generator], std: FloatArray, chunk: int,
                 threaded: bool) -> None:
        N, p = std.shape
        self.rngs = rngs
        self.std = std.T[:, None, :]                   # (p, 1, N)
        self.raw = np.empty((N, chunk, p))
        self.stage = [np.empty((p, chunk, N)), np.empty((p, chunk, N))]
        self.turn = 0
        self.n = [0, 0]
        self.pool = None
        self.pending = None
        if threaded:
            from concurrent.futures import ThreadPoolExecutor
            self.pool = ThreadPoolExecutor(max_workers=1)

    def _draw(self, n: int, slot: int) -> None:
        raw = self.raw[:, :n]
        for j, g in enumerate(self.rngs):
            g.standard_normal(out=self.raw[j, :n])
        np.multiply(raw.transpose(2, 1, 0), self.std, out=self.stage[slot][:, :n])
        self.n[slot] = n

    def request(self, n: int) -> None:
        """Start drawing the next ``n`` samples of every scenario."""
        slot = self.turn
        if self.pool is None:
            self._draw(n, slot)
        else:
            self.pending = self.pool.submit(self._draw, n, slot)

    def take(self) -> FloatArray:
        """The requested chunk, scaled by the std: (p, n, N), valid until the next take."""
        if self.pending is not None:
            self.pending.result()
            self.pending = None
        slot = self.turn
        self.turn ^= 1
        return self.stage[slot][:, :self.n[slot]]

    def close(self) -> None:
        if self.pool is not None:
            if self.pending is not None:
                self.pending.cancel()
                try:
                    self.pending.result()
                except Exception:  # noqa: BLE001 - the caller's exception matters more
                    pass
            self.pool.shutdown(wait=True)


def step_loop(W_state: FloatArray, W_out: FloatArray, views: list[tuple[FloatArray, ...]],
              uniform: NDArray[np.bool_],
              calls: tuple[list[tuple[int, int, int]], list[tuple[int, int, int]]],
              i0: int, i1: int,
              enabled: bool, pm: FloatArray, lo: FloatArray, hi: FloatArray, bnd: FloatArray
              ) -> None:
    """Record rows i0..i1-1 from their predecessors: the fused matmul for the state and one for
    the reported [y, e_y, u_mean], then u_add clamped to +/- limit and slewed by at most
    max_step from the previous interval's (``limit_step``, as one clip to the intersection of
    the two intervals). ``calls`` are the (map, j0, j1) matmuls of a step whose blocks share one
    map, and of one whose blocks do not. Allocates nothing."""
    mm, add, clip = np.matmul, np.add, _clip
    b0, b1 = bnd[0], bnd[1]
    one_call = len(calls[0]) == 1
    uniform = uniform.tolist()
    for i in range(i0, i1):
        prev, _, a3, _, _ = views[i - 1]
        _, cur_s, _, raw, cur_o = views[i]
        if uniform[i - 1] and one_call:
            mm(W_state[i, 0], prev, out=cur_s)
            mm(W_out[i, 0], prev, out=cur_o)
        else:
            for b, j0, j1 in calls[0] if uniform[i - 1] else calls[1]:
                mm(W_state[i, b], prev[:, j0:j1], out=cur_s[:, j0:j1])
                mm(W_out[i, b], prev[:, j0:j1], out=cur_o[:, j0:j1])
        if enabled:
            # [a - max_step, a + max_step] within [lo, hi]: as |a| <= limit, the same as
            # [max(a - max_step, lo), min(a + max_step, hi)]; then raw clipped into it.
            add(a3, pm, out=bnd)
            clip(bnd, lo, hi, out=bnd)
            clip(raw, b0, b1, out=raw)


try:  # the clip ufunc itself (np.clip adds a Python wrapper per call)
    from numpy._core.umath import clip as _clip
except ImportError:  # pragma: no cover - older numpy
    _clip = np.clip


def _put(dst: NDArray, c0: int, c1: int, src: NDArray, identity: bool, perm: NDArray[np.intp]
         ) -> None:
    """dst[c0:c1] (T, N, .) or (T, N) from src (., C, N) or (C, N) in sorted scenario order
    (a channel at a time: faster than one transposing copy)."""
    cols = slice(None) if identity else perm
    if src.ndim == 2:
        dst[c0:c1, cols] = src
        return
    for j in range(src.shape[0]):
        dst[c0:c1, cols, j] = src[j]


def _record_buffer(rows: int, steps: int, N: int) -> FloatArray:
    """Zeroed record (rows, steps, N) whose rows (the matmuls' inner dimension) lie an odd
    number of cache lines apart: at a multiple of 4 KiB (e.g. 65 steps of 512 scenarios) the
    rows of a column would share one L1 set, and the step's matmul takes 1.4 times as long."""
    R = steps * N
    R += (8 - R % 16) % 16                     # R = 8 (mod 16): R * 8 bytes = 64 * odd
    return np.zeros((rows, R))[:, :steps * N].reshape(rows, steps, N)


def _init_record(rec: FloatArray, x0: FloatArray, C: FloatArray, pinvC: FloatArray,
                 GK: FloatArray, enabled: bool, lo: FloatArray, hi: FloatArray, ms: FloatArray,
                 n: int, ia: slice, rs: dict[str, slice], noisy: bool, D: int) -> None:
    """Record of sample 0 into row 1: the vehicle's x0 and ``FtcCore.reset`` on y0; the
    reported y0 and e_y0 into rows D.. (u_mean is the caller's)."""
    y0 = _rowdot(x0, C)
    if noisy:
        y0 = y0 + rec[rs["v"], 0].T
    if not (np.isfinite(y0).all() and np.abs(y0).max(initial=0.0) <= _CORE_Y_ABS_MAX):
        raise LinkError("sample rejected: non-finite or out-of-range first sample")
    xh = _rowdot(y0, pinvC)
    ey = y0 - _rowdot(xh, C)
    p = C.shape[0]
    rec[D:D + p, 1] = y0.T
    rec[D + p:D + 2 * p, 1] = ey.T
    rec[:n, 1] = x0.T
    rec[n:2 * n, 1] = xh.T
    rec[2 * n:3 * n, 1] = 0.0
    if enabled:
        u_add = np.clip(-_rowdot(ey, GK), lo.T, hi.T)
        # limit_step from a = 0; u_add is within the amplitude limit already.
        rec[ia, 1] = np.clip(u_add, -ms.T, ms.T).T
    else:
        rec[ia, 1] = 0.0
