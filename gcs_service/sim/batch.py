"""The fast engine of :func:`gcs_service.sim.simulate.simulate`: the closed loop as one fused map per step.

One telemetry interval of the closed loop (vehicle under its autopilot, FtcCore, the vehicle's
limits on u_add) is, apart from the limits, linear in

    record_{k-1} = [x, x^, De, a | v_{k-1}, v_k, f_k, w_k, Kr r, 1]     (column form, (D, N))

with x the vehicle state, x^ / De the core's observer and filter states, a the applied u_add
of interval k, v the sensor noise, f / w the fault and disturbance at the substeps of interval
k. So a step is ``[report_k; state_k] = W_k @ record_{k-1}`` (one matmul: the reported
[y, e_y, u_mean] of the sample and the next state) followed by the limits; a block of steps'
reports are then copied into the result arrays a channel at a time.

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
  split into parts: the step matmuls are cut into whole ``TILE``s of columns from each
  block's start and the rest (BLAS can sum a call's last columns in another order), the
  matmuls over the scenario axis outside the step loop (initial record, reference input, the
  detector's quadratic form) are elementwise ufuncs in index order, and the record layout
  and the fused maps are those of the whole batch (:class:`_Maps`, all built before the
  first step).
* ``workers`` > 1 splits the sorted scenario axis into contiguous parts, at multiples of
  ``TILE`` that leave every call's tiles unchanged. The calling process runs the first part
  and a worker process forked for each other part runs that one (``os.fork``: the worker
  inherits the arguments, only its outcome is pickled), each with its own buffers, writing
  its columns of the result arrays, which are then in anonymous shared memory
  (:func:`shared_array`); each part starts its copies at a different trace. Results are
  identical to one process's. Every worker is reaped before :func:`simulate_fast` returns or
  raises (killed first if the caller is interrupted); one that dies without reporting raises
  a RuntimeError naming it. Without ``os.fork`` (not Linux) one process runs the whole
  batch; :func:`workers_for` is the automatic choice.
* Only the requested outputs are stored (``out`` holds them); the rest are computed per
  block and dropped.
* The per-step loop (:func:`step_loop`) does the matmul and three elementwise ufunc calls,
  all into preallocated buffers; it allocates nothing. Steps run in blocks of ``SUB`` so that
  a block's records are still in cache for the output and detector passes after it; faults,
  disturbance and the fused matrices are evaluated per block.
* Noise comes from each scenario's own generator, drawn in chunks of ``CHUNK`` samples as in
  the reference engine, so a scenario gives the same numbers alone or inside a batch. For
  large batches in one process the next chunk is drawn in a thread while the steps run (not
  when the batch is split: every core has a part then); the numbers do not depend on it.
* The detector does not feed back, so it runs after each block, with the reference's window
  (re-summed at the same samples, the same additions in the same order) and hysteresis rules;
  its prefix sums, run lengths and latch go a sample (a row of N) at a time.
* A sample the core would reject (non-finite or above its range) raises the core's
  :class:`LinkError`, once per block instead of at the sample (with workers, the earliest
  block's error, whichever process met it; the other parts stop before that block, which
  they read from a slot per part in shared memory, :class:`_Abort`).
* No I/O but the workers' plumbing: a pipe per worker for its outcome, anonymous shared
  memory for the results (no files, no sockets, no printing).
"""

from __future__ import annotations

import inspect
import mmap
import os
import pickle
import signal
import sys
import traceback
import weakref
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, Plant, Rates, Scenario
from ftc_common.errors import LinkError
from ftc_common.model.faults import FaultSchedule, _FaultTable, disturbance
from ftc_common.model.gains import GainSet
from ftc_common.cpus import usable_cores
from ftc_common.model.closed_loop import VehicleDynamics, substeps

from gcs_service.core.detector import DetectorSamples, Hysteresis
from gcs_service.core.ftc import FtcCore

FloatArray = NDArray[np.float64]

#: The core's default range check, which the reference engine's core applies to y and u_mean.
_CORE_Y_ABS_MAX = float(inspect.signature(FtcCore).parameters["y_abs_max"].default)


@dataclass(frozen=True, slots=True)
class BatchSpec:
    """What every part of a batch simulates alike: the loop, its limits and the horizon.

    Attributes
    ----------
    plant, gains, rates : the plant (40), the gain set and the rates.
    gamma : Gamma of (39), scalar or per input.
    u_add_limit, rate_limit : the vehicle guard's amplitude (per input) and slew (per s).
    enabled : False runs observer and detector but applies no correction.
    detector : the residual detector's settings; None computes no statistic.
    T : samples per scenario (the first at t = 0).
    chunk : samples per block of noise, faults and recorded traces.
    """

    plant: Plant
    gains: GainSet
    rates: Rates
    gamma: float | FloatArray
    u_add_limit: FloatArray
    rate_limit: FloatArray
    enabled: bool
    detector: DetectorSettings | None
    T: int
    chunk: int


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
        h = float(threshold)
        self.hysteresis = Hysteresis(h, clear_ratio * h, raise_hold, clear_hold, N)
        self.P_cur = np.zeros((self.W, N))      # prefix sums of q in the current block of W
        self.P_prev = np.zeros((self.W, N))     # and in the previous one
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
        self.hysteresis.run(stat_out, alarm_out)


def simulate_fast(spec: BatchSpec, scenarios: Sequence[Scenario],
                  disturbance_phase: FloatArray | None, r: FloatArray,
                  out: dict[str, FloatArray], workers: int = 1,
                  schedule: FaultSchedule | None = None) -> None:
    """Fill the arrays in ``out`` (any of y, u_add, u_mean, e_y, statistic, alarm, in the
    reference's shapes (T, N, .)); the fields not in ``out`` are computed but not stored.
    ``schedule``: the scenarios' FaultSchedule if the caller has it.

    ``workers`` > 1 splits the scenario axis (in sorted order) into up to that many contiguous
    parts: this process runs the first, a forked worker process each of the others, each with
    its own buffers writing its columns of the arrays, which must then be in shared memory
    (:func:`shared_array`). It changes no number: a scenario's arithmetic does not depend on
    the split (see TILE). Without ``os.fork`` (not Linux) one process runs everything.
    """
    plant, gains, rates, T = spec.plant, spec.gains, spec.rates, spec.T
    N = len(scenarios)
    workers = max(1, int(workers)) if _FORK else 1
    perm, bounds = _order(scenarios)
    cuts = _split_points(bounds, N, workers)
    private = sorted(name for name, arr in out.items() if not in_shared_memory(arr)) if cuts else []
    if private:
        # A worker's writes to private memory would be lost without a trace.
        raise ValueError(f"simulate_fast with workers > 1: result array(s) {', '.join(private)} "
                         "not in shared memory (allocate them with shared_array)")
    maps = _Maps(plant, gains, rates, spec.gamma, spec.enabled,
                 _Flags.of(plant, gains, scenarios, disturbance_phase, r, schedule))
    # All maps before the first step, in this process: building one runs scipy's expm, after
    # which its BLAS threads spin for a while, on the core another part needs (OpenBLAS ends
    # its threads at a fork, and the parts build none).
    maps.build(scenarios, bounds, perm, T)
    if not cuts:
        _simulate_part(spec, scenarios, disturbance_phase, r, out, _Abort(), maps, None)
        return
    edges = [0, *cuts, N]
    identity = bool(np.array_equal(perm, np.arange(N)))
    abort = _Abort(len(edges) - 1)
    phases = None if disturbance_phase is None else np.asarray(disturbance_phase, float)

    def part(j: int) -> None:
        a, b = edges[j], edges[j + 1]
        idx = perm[a:b]                           # this part's scenarios, in sorted order
        if identity:
            dst, cols = {name: arr[:, a:b] for name, arr in out.items()}, None
        else:
            dst, cols = out, idx
        mine = abort.part(j)
        try:
            _simulate_part(spec, [scenarios[i] for i in idx],
                           None if phases is None else phases[idx], r[idx], dst, mine, maps, cols,
                           noise_thread=False, stagger=j / (len(edges) - 1))
        except BaseException as exc:
            mine.at(getattr(exc, "_ftc_block", 0))
            raise

    _run_parts(part, len(edges) - 1)


# -- worker processes ---------------------------------------------------------------------------

#: Whether parts can run in forked worker processes (Linux: ``os.fork`` with copy-on-write
#: memory and shared anonymous mappings).
_FORK = hasattr(os, "fork") and sys.platform.startswith("linux")

#: True in a worker process of :func:`_run_parts`.
_IN_WORKER = False

#: Scenario-samples (N * T) below which the automatic choice is one process. A worker costs
#: its fork, its exit and a second pass of the per-step interpreter overhead: on 2 cores two
#: processes broke even with one at about 1.3e5 scenario-samples (128 to 512 scenarios) and
#: were 1.2 to 1.5 times as fast from 2.5e5 on.
_WORKERS_MIN_SAMPLES = 250_000


def workers_for(N: int, T: int, workers: int | None = None) -> int:
    """Processes :func:`simulate_fast` is to use on N scenarios of T samples.

    An explicit ``workers`` (at least 1) is kept, except that it is 1 without ``os.fork``.
    None chooses: the usable cores, but 1 for a small batch (N * T below
    ``_WORKERS_MIN_SAMPLES``, or fewer than 2 * TILE scenarios, which cannot be split), 1
    without ``os.fork``, and 1 in a worker process already (one of ours, or a
    ``multiprocessing`` child such as a ProcessPoolExecutor's, whose parent spreads the work).
    """
    if workers is not None:
        if isinstance(workers, bool) or int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a whole number of at least 1, got {workers!r}")
        return int(workers) if _FORK else 1
    if not _FORK or _IN_WORKER or N < 2 * TILE or N * T < _WORKERS_MIN_SAMPLES:
        return 1
    mp = sys.modules.get("multiprocessing")
    if mp is not None and mp.parent_process() is not None:
        return 1
    return min(usable_cores(), N // TILE)


def shared_array(shape: tuple[int, ...], dtype: type | np.dtype,  # type: ignore[type-arg]
                 shared: bool = True) -> NDArray:  # type: ignore[type-arg]
    """A zero-filled writable array in anonymous shared memory: the worker processes forked
    after it write into the parent's pages. ``shared=False``: the same in private memory (for
    one process; its pages fault in a little cheaper)."""
    dt = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64))
    flags = mmap.MAP_SHARED if shared else mmap.MAP_PRIVATE
    buf = mmap.mmap(-1, max(1, count * dt.itemsize), flags=flags)
    if shared:
        _SHARED.add(buf)
    return np.frombuffer(buf, dtype=dt, count=count).reshape(shape)


#: The mappings made by :func:`shared_array` with ``shared=True`` (an mmap object does not say
#: whether it is shared).
_SHARED: "weakref.WeakSet[mmap.mmap]" = weakref.WeakSet()


def in_shared_memory(arr: NDArray) -> bool:  # type: ignore[type-arg]
    """Whether ``arr`` (or the array it views) is memory from ``shared_array(shared=True)``."""
    b: object = arr
    for _ in range(64):
        if isinstance(b, memoryview):
            b = b.obj
        if isinstance(b, mmap.mmap):
            return b in _SHARED
        if not isinstance(b, np.ndarray):
            return False
        b = b.base
    return False


class _Worker:
    """A forked process running one part; its report comes back through a pipe."""

    def __init__(self, j: int, pid: int, fd: int) -> None:
        self.j, self.pid, self.fd = j, pid, fd

    def collect(self) -> BaseException | None:
        """Wait for the worker: None if its part succeeded, else the part's exception (or a
        RuntimeError if the worker ended without a report)."""
        chunks = []
        while True:
            data = os.read(self.fd, 1 << 16)
            if not data:
                break
            chunks.append(data)
        os.close(self.fd)
        self.fd = -1
        _, status = os.waitpid(self.pid, 0)
        pid, self.pid = self.pid, 0
        blob = b"".join(chunks)
        if blob:
            try:
                return pickle.loads(blob)  # type: ignore[no-any-return]
            except Exception:  # noqa: BLE001 - a truncated report: the worker died writing it
                pass
        if os.WIFSIGNALED(status):
            sig = os.WTERMSIG(status)
            name = signal.Signals(sig).name if sig in signal.valid_signals() else str(sig)
            how = f"was killed by signal {name}"
        else:
            how = f"exited with status {os.waitstatus_to_exitcode(status)}"
        return RuntimeError(f"batch worker process {self.j} (pid {pid}) {how} without "
                            "reporting its part of the batch")

    def kill(self) -> None:
        """End and reap the worker if it was not collected."""
        if self.pid:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(self.pid, 0)
            self.pid = 0
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _run_parts(part: Callable[[int], None], n: int) -> None:
    """part(0) in this process and part(1) .. part(n-1) in forked workers, all to the end;
    then the error of the earliest block, if any part raised (the one the single-process run
    raises). Every worker is reaped, also when this process's part or the wait is interrupted
    (they are killed then)."""
    workers: list[_Worker] = []
    errors: list[BaseException] = []
    try:
        for j in range(1, n):
            workers.append(_fork(part, j, [w.fd for w in workers]))
        try:
            part(0)
        except Exception as exc:  # noqa: BLE001 - re-raised below, the earliest first
            errors.append(exc)
        for w in workers:
            exc_ = w.collect()
            if exc_ is not None:
                errors.append(exc_)
    finally:
        for w in workers:
            w.kill()
    if errors:
        # The error of the earliest block, as the single-process run would raise it (a worker
        # that died without a report first).
        raise min(errors, key=lambda e: getattr(e, "_ftc_block", -1))


def _fork(part: Callable[[int], None], j: int, inherited: list[int]) -> _Worker:
    """Start a worker process running part(j). It inherits everything (no pickling), sends
    back None or the part's exception (its attributes kept, ``_ftc_block`` among them), and
    leaves with ``os._exit``: it never returns into the caller's code."""
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:                                        # the worker
        code = 70
        try:
            global _IN_WORKER
            _IN_WORKER = True
            os.close(rfd)
            for fd in inherited:
                os.close(fd)
            _worker_signals()
            report: BaseException | None = None
            try:
                part(j)
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                report = exc
            _report(wfd, report, j)
            code = 0
        finally:
            os._exit(code)
    os.close(wfd)
    return _Worker(j, pid, rfd)


def _worker_signals() -> None:
    """Signals in a worker: the caller's Python handlers (and its wakeup fd) stay the caller's,
    the default action applies instead; an interrupt is the caller's to handle (it kills its
    workers), so the worker ignores SIGINT."""
    try:
        signal.set_wakeup_fd(-1)
    except (ValueError, OSError):
        pass
    for sig in signal.valid_signals():
        try:
            if callable(signal.getsignal(sig)):
                signal.signal(sig, signal.SIG_DFL)
        except (ValueError, OSError, RuntimeError):
            pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _report(fd: int, exc: BaseException | None, j: int) -> None:
    """Write a worker's outcome to its pipe: the pickled exception (with the worker's
    traceback as a note), a RuntimeError naming it if it does not pickle and unpickle, or
    None."""
    if exc is not None:
        exc.add_note(f"raised in batch worker process {j}:\n"
                     + "".join(traceback.format_tb(exc.__traceback__)).rstrip())
    try:
        blob = pickle.dumps(exc)
        pickle.loads(blob)                    # e.g. an __init__ that does not take its args
    except Exception:  # noqa: BLE001 - an exception that does not pickle
        assert exc is not None
        sub = RuntimeError(f"batch worker process {j}: {type(exc).__name__}: {exc}")
        if hasattr(exc, "_ftc_block"):
            sub._ftc_block = exc._ftc_block  # type: ignore[attr-defined]
        blob = pickle.dumps(sub)
    view = memoryview(blob)
    while view:
        view = view[os.write(fd, view):]
    os.close(fd)


#: Column tile of the step matmuls: a call covers a multiple of TILE columns, or is the tail of
#: a block. BLAS may sum a column differently depending on where it falls in a call (the last
#: few columns of a call can go to another kernel); with calls cut at the same multiples of
#: TILE from a block's start, a column's arithmetic is the same whatever the split into parts.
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


def _split_points(bounds: list[tuple[int, int]], N: int, parts: int) -> list[int]:
    """Cuts of the sorted scenario axis into ``parts`` parts that leave every column's
    arithmetic unchanged: multiples of TILE that are a block's start, or inside a block that
    starts at a multiple of TILE. Nearest the even split; [] for one part (or none found)."""
    if parts <= 1:
        return []
    ok: list[int] = []
    for j0, j1 in bounds:
        if j0 % TILE == 0:
            ok += range(j0 if j0 > 0 else TILE, j1, TILE)
    ok = sorted(set(c for c in ok if 0 < c < N))
    cuts: list[int] = []
    for q in range(1, parts):
        best = min((c for c in ok if not cuts or c > cuts[-1]),
                   key=lambda c: abs(c - q * N / parts), default=None)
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
    """The earliest block at which a part failed: the other parts stop before reaching it.

    One slot per part, in shared memory when there are several (the parts run in different
    processes); a part writes only its own slot and reads the minimum of all.
    """

    def __init__(self, parts: int = 1) -> None:
        big = np.iinfo(np.int64).max
        self._slots = shared_array((parts,), np.int64) if parts > 1 else np.zeros(1, np.int64)
        self._slots[:] = big
        self._own = 0

    def part(self, j: int) -> "_Abort":
        """The view of part j: the same slots, writing slot j."""
        view = _Abort.__new__(_Abort)
        view._slots, view._own = self._slots, j
        return view

    @property
    def block(self) -> int:
        return int(self._slots.min())

    def at(self, c0: int) -> None:
        self._slots[self._own] = min(int(self._slots[self._own]), c0)


class _Maps:
    """The record layout of a batch and its fused maps in the step's form, one per value of
    the parameter fault f3 (built on first use, or ahead with :meth:`build`). Every part of a
    split uses the batch's: the same record rows and the same matrices.

    Record rows: the state [x, x^, De, a], the per-scenario exogenous inputs, a row of ones
    that carries the inputs common to all scenarios (they enter W's last column).
    """

    def __init__(self, plant: Plant, gains: GainSet, rates: Rates, gamma: float | FloatArray,
                 enabled: bool, flags: _Flags) -> None:
        n, m, p = plant.n, plant.m, plant.p
        n_sub = substeps(rates, gains.autopilot)
        self.lay = lay = Layout(n, m, p, n_sub, plant.D.shape[1])
        self.flags = flags
        self.plant, self.gains, self.rates, self.enabled = plant, gains, rates, enabled
        S = lay.n_state
        probe = lay.probe_slices()
        rows: list[tuple[str, int]] = []
        if flags.noisy:
            rows += [("vprev", p), ("v", p)]
        if not flags.f_common:
            rows.append(("f", n_sub * m))
        if flags.w_per_scen:
            rows.append(("w", n_sub))
        if not flags.uref_common:
            rows.append(("uref", m))
        self.common_names = [nm for nm in ("f", "w", "uref") if nm not in dict(rows)]
        rows.append(("one", 1))
        self.rs: dict[str, slice] = {}
        pos = S
        for nm, width in rows:
            self.rs[nm] = slice(pos, pos + width)
            pos += width
        self.D = pos
        self.rec_cols = np.concatenate(
            [np.arange(S)] + [np.arange(probe[nm].start, probe[nm].stop)
                              for nm, _ in rows if nm != "one"])
        self.com_cols = (np.concatenate([np.arange(probe[nm].start, probe[nm].stop)
                                         for nm in self.common_names])
                         if self.common_names else np.zeros(0, np.intp))
        self.n_com = self.com_cols.size
        self.core = FtcCore(plant, gains, gamma, rates.dt_s, None, enabled=True,
                            batch=lay.n_probe, y_abs_max=np.inf)
        self._ids: dict[float, int] = {}
        # Per map, column form, rows [y, e_y, u_mean; state] (the order of the record's rows
        # that the step writes): W_rec (O + S, D - 1) on the record, W_com (O + S, n_com) on
        # the common inputs.
        self.W_rec: list[FloatArray] = []
        self.W_com: list[FloatArray] = []

    def id(self, value: float) -> int:
        """Index of the map at f3 = value in W_rec / W_com."""
        i = self._ids.get(value)
        if i is None:
            M = fused_map(self.plant, self.gains, self.rates, self.core, value, self.lay)
            if not self.enabled:
                M[:, 3 * self.lay.n:self.lay.n_state] = 0.0      # u_add stays zero
            i = self._ids[value] = len(self.W_rec)
            S = self.lay.n_state
            rows = np.r_[S:M.shape[1], 0:S]               # outputs [state; reported] reordered
            self.W_rec.append(np.ascontiguousarray(M[self.rec_cols].T[rows]))
            self.W_com.append(np.ascontiguousarray(M[self.com_cols].T[rows]))
        return i

    def build(self, scenarios: Sequence[Scenario], bounds: list[tuple[int, int]],
              perm: NDArray[np.intp], T: int) -> None:
        """The maps of every f3 value the steps will meet, evaluated as the step loop does
        (at the same times, on one fault list per parameter-fault block)."""
        sched = FaultSchedule([scenarios[perm[j0]].faults for j0, _ in bounds], self.lay.m)
        dt = self.rates.dt_s
        for c0 in range(0, T, 4096):
            ks = np.arange(c0, min(T, c0 + 4096))
            _, f3 = sched.evaluate_groups((ks - 1) * dt + 0.5 * dt)
            for value in np.unique(f3).tolist():
                self.id(value)


def _simulate_part(spec: BatchSpec, scenarios: Sequence[Scenario],
                   disturbance_phase: FloatArray | None, r: FloatArray,
                   out: dict[str, FloatArray], abort: "_Abort", maps: "_Maps",
                   cols: NDArray[np.intp] | None, noise_thread: bool = True,
                   stagger: float = 0.0) -> None:
    """:func:`simulate_fast` on one set of scenarios, into ``out`` (views allowed), or into
    the columns ``cols`` of ``out``, with the record layout and fused maps of the whole
    batch (``maps``). ``noise_thread``: noise may be drawn in a thread (a large part alone in
    its process); ``stagger`` in [0, 1): where in the list of traces a block's copies start."""
    plant, gains, rates, T, chunk = spec.plant, spec.gains, spec.rates, spec.T, spec.chunk
    u_add_limit, rate_limit, enabled, detector = (spec.u_add_limit, spec.rate_limit, spec.enabled,
                                                  spec.detector)
    N = len(scenarios)
    dt = rates.dt_s
    m, p = plant.m, plant.p
    lay = maps.lay
    n, n_sub, S = lay.n, lay.n_sub, lay.n_state
    ia = slice(3 * n, S)

    # Scenario order: equal parameter-fault schedules contiguous.
    lperm, bounds = _order(scenarios)
    bstarts = np.array([j0 for j0, _ in bounds], dtype=np.intp)
    B = len(bounds)
    scen = [scenarios[i] for i in lperm]
    perm = lperm if cols is None else np.asarray(cols)[lperm]     # columns of ``out``
    identity = bool(np.array_equal(perm, np.arange(N))) and cols is None

    schedule = FaultSchedule([s.faults for s in scen], m)
    flags = maps.flags
    f_common, w_per_scen = flags.f_common, flags.w_per_scen
    uref_common, noisy = flags.uref_common, flags.noisy
    dist_terms = scen[0].disturbance
    phase = None if disturbance_phase is None else np.asarray(disturbance_phase, float)[lperm]
    u_ref = _rowdot(r[lperm], np.asarray(gains.Kr, float))             # (N, m)
    noise_std = np.stack([s.sensor_noise_std for s in scen])           # (N, p)
    rngs = [np.random.default_rng(s.seed) for s in scen]
    x0 = np.stack([s.x0 for s in scen]).astype(float)                  # (N, n)

    rs, D, common_names = maps.rs, maps.D, maps.common_names
    n_com = maps.n_com
    W_rec, W_com, map_id = maps.W_rec, maps.W_com, maps.id
    stacked: list[FloatArray] = []
    O = 2 * p + m                                      # reported rows [y, e_y, u_mean]

    lim = np.asarray(u_add_limit, float).reshape(m, 1)
    ms = (np.asarray(rate_limit, float) * dt).reshape(m, 1)
    pm = np.stack([-ms, ms])                        # (2, m, 1)
    lo, hi = -lim, lim

    # Steps go in blocks of SUB (records stay in cache); noise in blocks of ``chunk``.
    C = min(SUB, chunk) if chunk % SUB == 0 else chunk
    # Record rows: [y, e_y, u_mean] reported (``rep``), then [state | exogenous inputs | one]
    # (``rec``), which feed the step; a step writes the reported rows and the state at once.
    mem = _record_buffer(O + D, C + 1, N)
    rep, rec = mem[:O], mem[O:]
    rec[rs["one"]] = 1.0
    if "uref" in rs:
        rec[rs["uref"]] = u_ref.T[:, None, :]
    bnd = np.empty((2, m, N))
    # The matmul calls of a step, (map, columns): all scenarios under map 0 when every block
    # has the same map, else block by block; each cut into whole TILEs and the rest.
    calls = ([(0, a, b) for a, b in _tiles(0, N)],
             [(k, a, b) for k, (j0, j1) in enumerate(bounds) for a, b in _tiles(j0, j1)])
    views = [(rec[:D, i], mem[:O + S, i], rec[ia, i][None], rec[ia, i]) for i in range(C + 1)]
    W_step = np.empty((C + 1, B, O + S, D))
    common_in = np.zeros((C + 1, n_com))
    h = dt / n_sub
    det = None
    if detector is not None:
        ds = DetectorSamples.of(detector, dt, p)
        det = _Detector(ds.sigma_inv, ds.window, ds.threshold, ds.clear_ratio, ds.raise_hold,
                        ds.clear_hold, N)
    stat_buf = np.empty((C, N))
    alarm_buf = np.empty((C, N), dtype=bool)
    pinvC = np.linalg.pinv(plant.C)
    GK = maps.core.Gamma @ gains.K
    noise = (_Noise(rngs, noise_std, chunk, threaded=noise_thread and N * chunk >= _THREAD_MIN)
             if noisy else None)
    if noise is not None:
        noise.request(min(T, chunk))

    # The stored traces, in an order that starts ``stagger`` of the way along: parts in
    # different processes then fault in fresh pages of different arrays at a time (faults on
    # one shared-memory array contend in the kernel).
    put_order = [nm for nm in ("y", "e_y", "u_mean", "u_add", "statistic", "alarm")
                 if nm in out and (det is not None or nm not in ("statistic", "alarm"))]
    k = int(stagger * len(put_order))
    put_order = put_order[k:] + put_order[:k]

    def emit(c0: int, c1: int) -> None:
        """Reported outputs and detector of samples c0..c1-1 (record rows 1..nc)."""
        nc = c1 - c0
        rep_rows = rep[:, 1:nc + 1]
        yv = rep_rows[:p]
        uv = rep_rows[2 * p:]
        if not (max(yv.max(), uv.max()) <= _CORE_Y_ABS_MAX
                and min(yv.min(), uv.min()) >= -_CORE_Y_ABS_MAX):
            abort.at(c0)
            err = LinkError("sample rejected: non-finite y or applied input, or |value| "
                            f"above {_CORE_Y_ABS_MAX:g} (between samples {c0} and {c1 - 1})")
            err._ftc_block = c0  # type: ignore[attr-defined]
            raise err
        if det is not None:
            det.run(rep_rows[p:2 * p].reshape(p, nc * N), nc, c0, stat_buf[:nc],
                    alarm_buf[:nc])
        srcs = {"y": yv, "e_y": rep_rows[p:2 * p], "u_mean": uv, "u_add": rec[ia, 1:nc + 1],
                "statistic": stat_buf[:nc], "alarm": alarm_buf[:nc]}
        for name in put_order:
            _put(out[name], c0, c1, srcs[name], identity, perm)

    def load_inputs(c0: int, c1: int) -> NDArray[np.float64]:
        """Exogenous inputs of intervals c0..c1-1 into record rows 0..nc-1 (row i-1 feeds
        row i): noise (the next chunk is drawn meanwhile), faults, disturbance, the common
        inputs. Returns the intervals' start times."""
        nc = c1 - c0
        ks = np.arange(c0, c1)
        starts = (ks - 1) * dt
        sub_t = (starts[:, None] + (np.arange(n_sub) + 0.5) * h).ravel()   # (nc * n_sub,)
        if noise is not None:
            off = c0 % chunk
            if off == 0:
                noise.take()
                nxt = c0 + chunk
                if nxt < T:
                    noise.request(min(T, nxt + chunk) - nxt)
            v = rec[rs["v"], :nc]
            noise.fill(off, v)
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
        return starts

    def load_step_maps(starts: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Each interval's fused map per block (by its f3), the common inputs folded into
        the last column; whether all blocks share one map at each step."""
        nc = len(starts)
        _, f3_groups = schedule.evaluate_groups(starts + 0.5 * dt)
        f3_blk = f3_groups[:, schedule.group[bstarts]]               # (nc, B)
        ids = np.empty((nc, B), dtype=np.intp)
        for val in np.unique(f3_blk):
            ids[f3_blk == val] = map_id(float(val))
        if len(stacked) != 2 or len(stacked[0]) != len(W_rec):
            # Stacked once (maps.build made every map before the first step), not per block.
            stacked[:] = [np.stack(W_rec), np.stack(W_com)]
        W_step[1:nc + 1, :, :, :D - 1] = stacked[0][ids]              # (nc, B, O+S, D-1)
        W_step[1:nc + 1, :, :, D - 1] = np.einsum("ibok,ik->ibo", stacked[1][ids],
                                                  common_in[1:nc + 1])
        return np.all(ids == ids[:, :1], axis=1)                      # (nc,)

    def run_steps(c0: int, nc: int, uniform: NDArray[np.bool_]) -> None:
        """The step loop over the block (the first block starts from the initial record)."""
        i0 = 1
        if c0 == 0:
            _init_record(rec, rep, x0, plant.C, pinvC, GK, enabled, lo, hi, ms, n, ia, rs,
                         noisy)
            rep[2 * p:, 1] = (_rowdot(x0, np.asarray(gains.Kx, float)) + u_ref).T
            i0 = 2
        step_loop(W_step, views, uniform, calls, i0, nc + 1, enabled, pm, lo, hi, bnd)

    def carry(nc: int) -> None:
        """Row 0 carries the block's last record into the next block."""
        rec[:S, 0] = rec[:S, nc]
        if noisy:
            rec[rs["vprev"], 0] = rec[rs["vprev"], nc]

    try:
        for c0 in range(0, T, C):
            if c0 >= abort.block:
                return
            c1 = min(T, c0 + C)
            starts = load_inputs(c0, c1)
            uniform = load_step_maps(starts)
            run_steps(c0, c1 - c0, uniform)
            emit(c0, c1)
            carry(c1 - c0)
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

#: Samples and scenarios of noise transposed at once into the (p, samples, N) layout.
_NOISE_TILE = 64


class _Noise:
    """Sensor noise of each scenario from its own generator, drawn a chunk at a time in order.

    The draws can run in one worker thread (the generators release the GIL while filling) so
    that they overlap the step loop, which then copies the scaled chunk; without the thread a
    chunk is drawn when it is taken and scaled straight into the record. The numbers do not
    depend on it.
    """

    def __init__(self, rngs: list[np.random.Generator], std: FloatArray, chunk: int,
                 threaded: bool) -> None:
        N, p = std.shape
        self.rngs = rngs
        self.std = std.T[:, None, :]                   # (p, 1, N)
        self.raw = np.empty((N, chunk, p))
        self.requested = 0
        self.pool = None
        self.pending = None
        if threaded:
            from concurrent.futures import ThreadPoolExecutor
            self.stage = [np.empty((p, chunk, N)), np.empty((p, chunk, N))]
            self.sizes = [0, 0]
            self.turn = 0
            self.current = self.stage[0]
            self.pool = ThreadPoolExecutor(max_workers=1)

    def _draw(self, n: int) -> None:
        for j, g in enumerate(self.rngs):
            g.standard_normal(out=self.raw[j, :n])

    def _scale(self, t0: int, dst: FloatArray) -> None:
        """Samples t0.. of the drawn chunk, times the std, into dst (p, n, N): in tiles of
        samples by scenarios whose rows stay in cache for all p."""
        src = self.raw.transpose(2, 1, 0)
        std = self.std
        n, N = dst.shape[1], dst.shape[2]
        for j0 in range(0, N, _NOISE_TILE):
            j1 = min(N, j0 + _NOISE_TILE)
            for a in range(0, n, _NOISE_TILE):
                b = min(n, a + _NOISE_TILE)
                np.multiply(src[:, t0 + a:t0 + b, j0:j1], std[:, :, j0:j1],
                            out=dst[:, a:b, j0:j1])

    def _draw_staged(self, n: int, slot: int) -> None:
        self._draw(n)
        self._scale(0, self.stage[slot][:, :n])
        self.sizes[slot] = n

    def request(self, n: int) -> None:
        """Ask for the next ``n`` samples of every scenario (drawing starts now in the thread)."""
        if self.pool is None:
            self.requested = n
        else:
            self.pending = self.pool.submit(self._draw_staged, n, self.turn)

    def take(self) -> int:
        """Make the requested chunk the current one; its number of samples."""
        if self.pool is None:
            self._draw(self.requested)
            return self.requested
        assert self.pending is not None
        self.pending.result()
        self.pending = None
        slot = self.turn
        self.turn ^= 1
        self.current = self.stage[slot]
        return self.sizes[slot]

    def fill(self, t0: int, out: FloatArray) -> None:
        """Samples t0.. of the current chunk, scaled by the std, into out (p, n, N)."""
        if self.pool is None:
            self._scale(t0, out)
        else:
            out[...] = self.current[:, t0:t0 + out.shape[1]]

    def close(self) -> None:
        if self.pool is not None:
            if self.pending is not None:
                self.pending.cancel()
                try:
                    self.pending.result()
                except Exception:  # noqa: BLE001 - the caller's exception matters more
                    pass
            self.pool.shutdown(wait=True)


def step_loop(W: FloatArray, views: list[tuple[FloatArray, ...]], uniform: NDArray[np.bool_],
              calls: tuple[list[tuple[int, int, int]], list[tuple[int, int, int]]],
              i0: int, i1: int,
              enabled: bool, pm: FloatArray, lo: FloatArray, hi: FloatArray, bnd: FloatArray
              ) -> None:
    """Record rows i0..i1-1 from their predecessors: the fused matmul for the reported
    [y, e_y, u_mean] and the state, then u_add clamped to +/- limit and slewed by at most
    max_step from the previous interval's (``limit_step``, as one clip to the intersection of
    the two intervals). ``views[i]`` is (record i, its reported rows and state, u_add as
    (1, m, N), u_add); ``calls`` are the (map, j0, j1) matmuls of a step whose blocks share
    one map, and of one whose blocks do not. Allocates nothing."""
    mm, add, clip = np.matmul, np.add, _clip
    b0, b1 = bnd[0], bnd[1]
    one_call = len(calls[0]) == 1
    uniform = uniform.tolist()
    for i in range(i0, i1):
        prev, _, a3, _ = views[i - 1]
        _, cur, _, raw = views[i]
        if uniform[i - 1] and one_call:
            mm(W[i, 0], prev, out=cur)
        else:
            for b, j0, j1 in calls[0] if uniform[i - 1] else calls[1]:
                mm(W[i, b], prev[:, j0:j1], out=cur[:, j0:j1])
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


def _init_record(rec: FloatArray, rep: FloatArray, x0: FloatArray, C: FloatArray,
                 pinvC: FloatArray, GK: FloatArray, enabled: bool, lo: FloatArray,
                 hi: FloatArray, ms: FloatArray, n: int, ia: slice, rs: dict[str, slice],
                 noisy: bool) -> None:
    """Record of sample 0 into row 1: the vehicle's x0 and ``FtcCore.reset`` on y0; the
    reported y0 and e_y0 into ``rep`` (u_mean is the caller's)."""
    y0 = _rowdot(x0, C)
    if noisy:
        y0 = y0 + rec[rs["v"], 0].T
    if not (np.isfinite(y0).all() and np.abs(y0).max(initial=0.0) <= _CORE_Y_ABS_MAX):
        raise LinkError("sample rejected: non-finite or out-of-range first sample")
    xh = _rowdot(y0, pinvC)
    ey = y0 - _rowdot(xh, C)
    p = C.shape[0]
    rep[:p, 1] = y0.T
    rep[p:2 * p, 1] = ey.T
    rec[:n, 1] = x0.T
    rec[n:2 * n, 1] = xh.T
    rec[2 * n:3 * n, 1] = 0.0
    if enabled:
        u_add = np.clip(-_rowdot(ey, GK), lo.T, hi.T)
        # limit_step from a = 0; u_add is within the amplitude limit already.
        rec[ia, 1] = np.clip(u_add, -ms.T, ms.T).T
    else:
        rec[ia, 1] = 0.0
