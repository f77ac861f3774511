"""The fast engine of :func:`gcs_service.simulate.simulate`: the closed loop as one fused map per step.

One telemetry interval of the closed loop (vehicle under its autopilot, FtcCore, the vehicle's
limits on u_add) is, apart from the limits, linear in

    record_{k-1} = [x, x^, De, a | v_{k-1}, v_k, f_k, w_k, Kr r, 1]     (column form, (D, N))

with x the vehicle state, x^ / De the core's observer and filter states, a the applied u_add
of interval k, v the sensor noise, f / w the fault and disturbance at the substeps of interval
k. So a step is ``state_k = W_k @ record_{k-1}`` (one matmul) followed by the limits; the
reported y and e_y of a block of steps are one matrix product over its records, written
straight into the result arrays, and u_mean one product per run of steps with the same map.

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
* The per-step loop (:func:`step_loop`) does one matmul and five elementwise ufunc calls, all
  into preallocated buffers; it allocates nothing. Steps run in blocks of ``SUB`` so that a
  block's records are still in cache for the output and detector passes after it; faults,
  disturbance and the fused matrices are evaluated per block.
* Noise comes from each scenario's own generator, drawn in chunks of ``CHUNK`` samples as in
  the reference engine, so a scenario gives the same numbers alone or inside a batch. For
  large batches the next chunk is drawn in one worker thread while the steps run; the
  numbers do not depend on it.
* The detector does not feed back, so it runs after each block, vectorized over time, with
  the reference's window (re-summed at the same samples) and hysteresis rules.
* A sample the core would reject (non-finite or above its range) raises the core's
  :class:`LinkError`, once per block instead of at the sample.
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
    """ResidualDetector's rules, evaluated a chunk of samples at a time (it does not feed back)."""

    def __init__(self, sigma_inv: FloatArray, window: int, threshold: float, clear_ratio: float,
                 raise_hold: int, clear_hold: int, N: int) -> None:
        self.sig = np.asarray(sigma_inv, float)
        self.W = max(1, int(window))
        self.h = float(threshold)
        self.clear_level = clear_ratio * self.h
        self.raise_hold = max(1, int(raise_hold))
        self.clear_hold = max(1, int(clear_hold))
        self.hist = np.zeros((0, N))       # q since the start of the block before the last one
        self.hist_start = 0
        self.above = np.zeros(N, dtype=np.int64)   # run lengths at the last sample
        self.below = np.zeros(N, dtype=np.int64)
        self.alarm = np.zeros(N, dtype=bool)
        try:
            self.chol: FloatArray | None = np.linalg.cholesky(self.sig).T
        except np.linalg.LinAlgError:
            self.chol = None

    def run(self, e_y: FloatArray, C: int, k0: int, stat_out: FloatArray,
            alarm_out: NDArray[np.bool_]) -> None:
        """Residuals (p, C*N) of samples k0..k0+C-1; writes statistic and alarm (C, N)."""
        N = stat_out.shape[1]
        W = self.W
        if self.chol is not None:
            z = self.chol @ e_y                                      # |L^T e|^2
            z *= z
        else:
            z = self.sig @ e_y
            z *= e_y
        q = z.sum(axis=0).reshape(C, N)                              # e^T Sigma^-1 e
        # Window sums by blocks of W aligned on sample 0, where the reference re-sums its ring:
        # S_k = P(k) + (total of the previous block - P(k - W)), P the prefix sum in a block.
        base = self.hist_start
        nq = self.hist.shape[0] + C
        nb = -(-nq // W)
        blocks = np.empty((nb * W, N))
        blocks[:self.hist.shape[0]] = self.hist
        blocks[self.hist.shape[0]:nq] = q
        blocks[nq:] = 0.0
        P = np.cumsum(blocks.reshape(nb, W, N), axis=1)
        Sb = P.copy()
        Sb[1:] -= P[:-1]
        Sb[1:] += P[:-1, -1:]
        Sv = Sb.reshape(nb * W, N)[k0 - base:k0 - base + C]
        counts = np.minimum(np.arange(k0 + 1, k0 + C + 1), W).astype(float)
        np.divide(Sv, counts[:, None], out=stat_out)
        new_start = max(0, ((k0 + C - 1) // W - 1) * W)
        self.hist = blocks[new_start - base:nq].copy()
        self.hist_start = new_start
        if self.h <= 0.0:
            alarm_out[:] = False
            return
        idx = np.arange(C, dtype=np.int64)[:, None]
        rise, self.above = _held(stat_out > self.h, self.above, self.raise_hold, idx)
        fall, self.below = _held(stat_out < self.clear_level, self.below, self.clear_hold, idx)
        if self.clear_level >= self.h and np.any(rise & fall):
            # Raise and clear possible at once (clear_ratio > 1): the rules sample by sample.
            alarm = self.alarm.copy()
            for i in range(C):
                alarm ^= (~alarm & rise[i]) | (alarm & fall[i])
                alarm_out[i] = alarm
        else:
            # Then the rules are a latch: the last event (2 i + 1 rises, 2 i clears) decides;
            # before any, the carried state (-1 is odd, -2 even).
            code = np.where(rise | fall, 2 * idx + rise, self.alarm.astype(np.int64) - 2)
            np.maximum.accumulate(code, axis=0, out=code)
            np.bitwise_and(code, 1, out=code)
            np.copyto(alarm_out, code, casting="unsafe")
        self.alarm = alarm_out[-1].copy()


def _held(cond: NDArray[np.bool_], carry: NDArray[np.int64], hold: int, idx: NDArray[np.int64]
          ) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Whether ``cond`` has held for ``hold`` samples at each sample (C, N), continuing a run of
    ``carry`` (N,) samples; and the run length at the last sample."""
    last_false = np.where(cond, -1 - carry, idx)          # a run of carry ends at sample -1
    np.maximum.accumulate(last_false, axis=0, out=last_false)
    held = last_false <= idx - hold
    return held, (idx[-1, 0] - last_false[-1])


def simulate_fast(plant: Plant, gains: GainSet, rates: Rates, scenarios: Sequence[Scenario],
                  gamma: float | FloatArray, u_add_limit: FloatArray, rate_limit: FloatArray,
                  enabled: bool, detector: DetectorSettings | None,
                  disturbance_phase: FloatArray | None, T: int, r: FloatArray, chunk: int,
                  out: dict[str, FloatArray]) -> None:
    """Fill ``out`` (y, u_add, u_mean, e_y, statistic, alarm in the reference's shapes)."""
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
    sig_ids: dict[tuple, int] = {}  # type: ignore[type-arg]
    sig_of = np.array([sig_ids.setdefault(_param_signature(s.faults), len(sig_ids))
                       for s in scenarios], dtype=np.intp)
    perm = np.argsort(sig_of, kind="stable")
    identity = bool(np.array_equal(perm, np.arange(N)))
    scen = [scenarios[i] for i in perm]
    sig_sorted = sig_of[perm]
    bstarts = np.flatnonzero(np.r_[True, sig_sorted[1:] != sig_sorted[:-1]])
    bounds = list(zip(bstarts.tolist(), np.r_[bstarts[1:], N].tolist()))
    B = len(bounds)

    schedule = FaultSchedule([s.faults for s in scen], m)
    f_common = schedule.n_groups == 1
    dist_terms = scen[0].disturbance
    phase = None if disturbance_phase is None else np.asarray(disturbance_phase, float)[perm]
    w_per_scen = phase is not None and len(dist_terms) > 0
    u_ref = r[perm] @ np.asarray(gains.Kr, float).T                   # (N, m)
    uref_common = bool(np.all(u_ref == u_ref[:1]))
    noise_std = np.stack([s.sensor_noise_std for s in scen])           # (N, p)
    noisy = bool(np.any(noise_std > 0))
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
    rec = np.zeros((D + O, C + 1, N))
    rec[rs["one"]] = 1.0
    if "uref" in rs:
        rec[rs["uref"]] = u_ref.T[:, None, :]
    bnd = np.empty((2, m, N))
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
    tmp_out = {name: np.empty((C, N) + out[name].shape[2:], out[name].dtype)
               for name in ("y", "e_y", "u_mean", "u_add")} if not identity else None
    pinvC = np.linalg.pinv(plant.C)
    GK = core.Gamma @ gains.K
    noise = _Noise(rngs, noise_std, chunk, threaded=N * chunk >= _THREAD_MIN) if noisy else None
    v_chunk = None
    if noise is not None:
        noise.request(min(T, chunk))

    try:
        for c0 in range(0, T, C):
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
            _, f3_all = schedule.evaluate(starts + 0.5 * dt)
            f3_blk = f3_all[:, bstarts]                                  # (nc, B)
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
                rec[D + 2 * p:, 1] = (x0 @ np.asarray(gains.Kx, float).T + u_ref).T
                i0 = 2
            step_loop(W_state, W_out, views, uniform, bounds, i0, nc + 1, enabled, pm, lo, hi,
                      bnd)

            # --- reported outputs of samples c0..c1-1 (record rows 1..nc)
            dst = out if tmp_out is None else tmp_out
            o0, o1 = (c0, c1) if tmp_out is None else (0, nc)
            rep_rows = rec[D:, 1:nc + 1]
            yv = dst["y"][o0:o1]
            uv = dst["u_mean"][o0:o1]
            np.copyto(yv, rep_rows[:p].transpose(1, 2, 0))
            np.copyto(dst["e_y"][o0:o1], rep_rows[p:2 * p].transpose(1, 2, 0))
            np.copyto(uv, rep_rows[2 * p:].transpose(1, 2, 0))
            np.copyto(dst["u_add"][o0:o1], rec[ia, 1:nc + 1].transpose(1, 2, 0))
            if not (max(yv.max(), uv.max()) <= _CORE_Y_ABS_MAX
                    and min(yv.min(), uv.min()) >= -_CORE_Y_ABS_MAX):
                raise LinkError("sample rejected: non-finite y or applied input, or |value| "
                                f"above {_CORE_Y_ABS_MAX:g} (between samples {c0} and {c1 - 1})")
            if tmp_out is not None:
                for name, arr in tmp_out.items():
                    out[name][c0:c1, perm] = arr[:nc]
            if det is not None:
                det.run(rep_rows[p:2 * p].reshape(p, nc * N), nc, c0, stat_buf[:nc],
                        alarm_buf[:nc])
                _put(out["statistic"], c0, c1, stat_buf[:nc], identity, perm)
                _put(out["alarm"], c0, c1, alarm_buf[:nc], identity, perm)
            rec[:S, 0] = rec[:S, nc]
            if noisy:
                rec[rs["vprev"], 0] = rec[rs["vprev"], nc]
    finally:
        if noise is not None:
            noise.close()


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
              uniform: NDArray[np.bool_], bounds: list[tuple[int, int]], i0: int, i1: int,
              enabled: bool, pm: FloatArray, lo: FloatArray, hi: FloatArray, bnd: FloatArray
              ) -> None:
    """Record rows i0..i1-1 from their predecessors: the fused matmul for the state and one for
    the reported [y, e_y, u_mean], then u_add clamped to +/- limit and slewed by at most
    max_step from the previous interval's (``limit_step``, as one clip to the intersection of
    the two intervals). Allocates nothing."""
    mm, mx, mn, add = np.matmul, np.maximum, np.minimum, np.add
    b0, b1 = bnd[0], bnd[1]
    for i in range(i0, i1):
        prev, _, a3, _, _ = views[i - 1]
        _, cur_s, _, raw, cur_o = views[i]
        if uniform[i - 1]:
            mm(W_state[i, 0], prev, out=cur_s)
            mm(W_out[i, 0], prev, out=cur_o)
        else:
            for b, (j0, j1) in enumerate(bounds):
                mm(W_state[i, b], prev[:, j0:j1], out=cur_s[:, j0:j1])
                mm(W_out[i, b], prev[:, j0:j1], out=cur_o[:, j0:j1])
        if enabled:
            add(a3, pm, out=bnd)          # [a - max_step, a + max_step]
            mx(b0, lo, out=b0)
            mn(b1, hi, out=b1)
            mx(raw, b0, out=raw)
            mn(raw, b1, out=raw)


def _put(dst: NDArray, c0: int, c1: int, src: NDArray, identity: bool, perm: NDArray[np.intp]
         ) -> None:
    """dst[c0:c1] (T, N, .) or (T, N) from src (., C, N) or (C, N) in sorted scenario order."""
    val = src.transpose(1, 2, 0) if src.ndim == 3 else src
    if identity:
        dst[c0:c1] = val
    else:
        dst[c0:c1, perm] = val


def _init_record(rec: FloatArray, x0: FloatArray, C: FloatArray, pinvC: FloatArray,
                 GK: FloatArray, enabled: bool, lo: FloatArray, hi: FloatArray, ms: FloatArray,
                 n: int, ia: slice, rs: dict[str, slice], noisy: bool, D: int) -> None:
    """Record of sample 0 into row 1: the vehicle's x0 and ``FtcCore.reset`` on y0; the
    reported y0 and e_y0 into rows D.. (u_mean is the caller's)."""
    y0 = x0 @ C.T
    if noisy:
        y0 = y0 + rec[rs["v"], 0].T
    if not (np.isfinite(y0).all() and np.abs(y0).max(initial=0.0) <= _CORE_Y_ABS_MAX):
        raise LinkError("sample rejected: non-finite or out-of-range first sample")
    xh = y0 @ pinvC.T
    ey = y0 - xh @ C.T
    p = C.shape[0]
    rec[D:D + p, 1] = y0.T
    rec[D + p:D + 2 * p, 1] = ey.T
    rec[:n, 1] = x0.T
    rec[n:2 * n, 1] = xh.T
    rec[2 * n:3 * n, 1] = 0.0
    if enabled:
        u_add = np.clip(-ey @ GK.T, lo.T, hi.T)
        # limit_step from a = 0; u_add is within the amplitude limit already.
        rec[ia, 1] = np.clip(u_add, -ms.T, ms.T).T
    else:
        rec[ia, 1] = 0.0
