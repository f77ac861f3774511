"""The fast engine's worker processes: the choice of their number, the results they write into
shared memory, the errors they report and the children they leave behind (none)."""

from __future__ import annotations

import dataclasses
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from ftc_common.config import VehicleConfig
from ftc_common.errors import LinkError
from ftc_common.model.gains import GainSet
from gcs_service.sim import batch
from gcs_service.core.detector import detector_for
from gcs_service.sim.simulate import FIELDS, METRIC_FIELDS, simulate

ROOT = Path(__file__).resolve().parents[2]

needs_fork = pytest.mark.skipif(not batch._FORK, reason="worker processes need os.fork (Linux)")


@pytest.fixture(scope="session")
def gains(synth: GainSet) -> GainSet:
    return synth


def noisy_batch(cfg: VehicleConfig, n: int, duration_s: float) -> list:  # type: ignore[type-arg]
    return [dataclasses.replace(cfg.scenario, duration_s=duration_s, seed=1000 + i,
                                sensor_noise_std=np.full(cfg.plant.p, 0.002))
            for i in range(n)]


class Forks:
    """Records the workers ``batch._fork`` starts (to check that they were reaped)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.workers: list[batch._Worker] = []
        self.pids: list[int] = []
        real = batch._fork

        def fork(part, j, inherited):  # type: ignore[no-untyped-def]
            w = real(part, j, inherited)
            self.workers.append(w)
            self.pids.append(w.pid)
            return w

        monkeypatch.setattr(batch, "_fork", fork)

    def clear(self) -> None:
        self.workers.clear()
        self.pids.clear()


def assert_reaped(pids: list[int]) -> None:
    """Each process is gone, not a zombie (a zombie still accepts signal 0)."""
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


# -- how many -----------------------------------------------------------------------------------


def test_workers_for_explicit_and_automatic(monkeypatch: pytest.MonkeyPatch) -> None:
    big_n, big_t = 1000, 15001
    monkeypatch.setattr(batch, "usable_cores", lambda: 2)
    if batch._FORK:
        assert batch.workers_for(big_n, big_t) == 2
        assert batch.workers_for(big_n, big_t, 3) == 3              # explicit: kept
        assert batch.workers_for(10, 10, 2) == 2
    assert batch.workers_for(big_n, big_t, 1) == 1
    # Small batches: one process.
    assert batch.workers_for(2 * batch.TILE - 1, big_t) == 1
    assert batch.workers_for(big_n, batch._WORKERS_MIN_SAMPLES // big_n - 1) == 1
    # Bounded by the parts a batch splits into.
    monkeypatch.setattr(batch, "usable_cores", lambda: 64)
    if batch._FORK:
        assert batch.workers_for(3 * batch.TILE, 100_000) == 3
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            batch.workers_for(big_n, big_t, bad)


def test_one_process_inside_a_worker_or_without_fork(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(batch, "usable_cores", lambda: 2)
    monkeypatch.setattr(batch, "_IN_WORKER", True)
    assert batch.workers_for(1000, 15001) == 1
    monkeypatch.setattr(batch, "_IN_WORKER", False)
    import multiprocessing
    monkeypatch.setattr(multiprocessing, "parent_process", lambda: object())
    assert batch.workers_for(1000, 15001) == 1                # e.g. a ProcessPoolExecutor's
    monkeypatch.undo()
    monkeypatch.setattr(batch, "_FORK", False)
    assert batch.workers_for(1000, 15001) == 1
    assert batch.workers_for(1000, 15001, 4) == 1


def test_without_fork_one_process_gives_the_same_numbers(cfg: VehicleConfig, gains: GainSet,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    scen = noisy_batch(cfg, 2 * batch.TILE + 3, 0.5)
    ref = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, workers=1)
    monkeypatch.setattr(batch, "_FORK", False)

    def no_fork() -> int:
        raise AssertionError("forked without os.fork")

    monkeypatch.setattr(os, "fork", no_fork)
    res = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, workers=2)
    np.testing.assert_array_equal(res.y, ref.y)


# -- results ------------------------------------------------------------------------------------


@needs_fork
def test_results_identical_on_a_large_batch(cfg: VehicleConfig, gains: GainSet,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """A thousand scenarios (calls above the BLAS's small-matrix sizes, parts of 512 and 488
    columns): every trace is the same for 1, 2 and 3 processes, and comes back as ordinary
    writable arrays.

    Parts start on multiples of batch.TILE and each scenario's noise comes from its own seed,
    so the split changes no operand. It can change the BLAS's blocking of a product, and so
    the order of a sum: with numpy 1.26's OpenBLAS on an AMD EPYC the traces of 2 processes
    differ from one process's by up to 1.8e-11 relative (1.0e-14 absolute on outputs of
    order 1). So floats are held to 1e-12 of each trace's scale, and the alarms exactly."""
    forks = Forks(monkeypatch)
    det = detector_for(cfg, gains)
    scen = noisy_batch(cfg, 1000, 0.6)
    one = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det, workers=1)
    assert not forks.workers
    for workers in (2, 3):
        par = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det,
                       workers=workers)
        assert len(forks.workers) == workers - 1
        for name in FIELDS:
            got, want = getattr(par, name), getattr(one, name)
            if want.dtype.kind == "f":
                scale = max(1.0, float(np.abs(want).max()))
                np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-12 * scale,
                                           err_msg=f"{name}, workers={workers}")
            else:
                np.testing.assert_array_equal(got, want, err_msg=f"{name}, workers={workers}")
        assert_reaped(forks.pids)
        forks.clear()
    for name in ("y", "u_add", "u_mean", "e_y", "statistic", "alarm"):
        arr = getattr(par, name)
        assert type(arr) is np.ndarray and arr.flags.writeable, name
        arr[0] = 0                                     # writable
    assert np.isfinite(one.y).all() and np.abs(one.y).max() > 0


@needs_fork
def test_metric_traces_without_detector_stay_zero(cfg: VehicleConfig, gains: GainSet) -> None:
    scen = noisy_batch(cfg, 2 * batch.TILE, 0.4)
    res = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, record=METRIC_FIELDS, workers=2)
    assert not res.statistic.any() and not res.alarm.any()
    assert res.alarm.dtype == bool and res.statistic.dtype == np.float64
    one = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, record=METRIC_FIELDS, workers=1)
    np.testing.assert_array_equal(res.u_add, one.u_add)


def test_shared_array_is_zeroed_and_shared_with_a_fork() -> None:
    a = batch.shared_array((3, 4, 2), np.float64)
    own = batch.shared_array((3, 4, 2), np.float64, shared=False)
    b = batch.shared_array((0, 5), bool)
    assert a.shape == (3, 4, 2) and not a.any() and not own.any() and b.shape == (0, 5)
    if not batch._FORK:
        return
    pid = os.fork()
    if pid == 0:
        a[1, 2, 1] = 7.5
        own[1, 2, 1] = 7.5
        os._exit(0)
    os.waitpid(pid, 0)
    assert a[1, 2, 1] == 7.5 and a.sum() == 7.5
    assert not own.any()                                  # private: the fork wrote its copy


# -- the plumbing, with parts that are plain functions ------------------------------------------


class BlockError(RuntimeError):
    pass


def block_error(msg: str, block: int) -> BlockError:
    err = BlockError(msg)
    err._ftc_block = block  # type: ignore[attr-defined]
    return err


@needs_fork
def test_abort_block_is_seen_across_processes(monkeypatch: pytest.MonkeyPatch) -> None:
    abort = batch._Abort(3)
    assert abort.block == np.iinfo(np.int64).max

    def part(j: int) -> None:
        if j == 2:
            abort.part(2).at(7)
        if j == 1:
            abort.part(1).at(9)

    forks = Forks(monkeypatch)
    batch._run_parts(part, 3)
    assert abort.block == 7 and len(forks.pids) == 2
    assert_reaped(forks.pids)


@needs_fork
def test_the_earliest_block_error_wins_and_keeps_its_type(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    blocks = {0: 192, 1: 128, 2: 64, 3: None}

    def part(j: int) -> None:
        if blocks[j] is not None:
            raise block_error(f"part {j}", blocks[j])

    forks = Forks(monkeypatch)
    with pytest.raises(BlockError) as err:
        batch._run_parts(part, 4)
    assert str(err.value) == "part 2" and err.value._ftc_block == 64
    assert any("batch worker process 2" in n for n in getattr(err.value, "__notes__", []))
    assert_reaped(forks.pids)


@needs_fork
def test_parent_error_is_raised_when_earliest(monkeypatch: pytest.MonkeyPatch) -> None:
    def part(j: int) -> None:
        raise LinkError(f"part {j}") if j == 0 else block_error(f"part {j}", 64)

    with pytest.raises(LinkError, match="part 0"):         # no block: the first sample
        batch._run_parts(part, 2)


@needs_fork
@pytest.mark.parametrize("how,expect", [("exit", "exited with status 3"),
                                        ("signal", "killed by signal SIGKILL")])
def test_a_worker_that_dies_without_reporting(monkeypatch: pytest.MonkeyPatch, how: str,
                                              expect: str) -> None:
    def part(j: int) -> None:
        if j == 1:
            if how == "exit":
                os._exit(3)
            os.kill(os.getpid(), signal.SIGKILL)

    forks = Forks(monkeypatch)
    with pytest.raises(RuntimeError, match=f"batch worker process 1 .*{expect}") as err:
        batch._run_parts(part, 2)
    assert "\n" not in str(err.value)
    assert_reaped(forks.pids)


class BadInit(Exception):
    """Pickles, but does not unpickle (its __init__ wants two arguments, args holds one)."""

    def __init__(self, msg: str, code: int) -> None:
        super().__init__(f"{msg} ({code})")


@needs_fork
def test_an_exception_that_does_not_pickle(monkeypatch: pytest.MonkeyPatch) -> None:
    def part(j: int) -> None:
        if j == 1:
            err = ValueError("bad value")
            err.payload = lambda: None  # type: ignore[attr-defined]
            err._ftc_block = 64  # type: ignore[attr-defined]
            raise err

    with pytest.raises(RuntimeError, match="batch worker process 1: ValueError: bad value") as e:
        batch._run_parts(part, 2)
    assert e.value._ftc_block == 64  # type: ignore[attr-defined]

    def part2(j: int) -> None:
        if j == 1:
            raise BadInit("oops", 3)

    with pytest.raises(RuntimeError, match="batch worker process 1: BadInit: "):
        batch._run_parts(part2, 2)


@needs_fork
def test_interrupt_in_the_parent_kills_and_reaps_the_workers(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """The worker blocks for ever (reading a pipe nobody writes); the parent's part is
    interrupted; the worker is killed and reaped, and the interrupt propagates."""
    rfd, wfd = os.pipe()
    forks = Forks(monkeypatch)

    def part(j: int) -> None:
        if j == 1:
            os.read(rfd, 1)
            os._exit(0)
        assert len(forks.workers) == 1
        raise KeyboardInterrupt

    try:
        with pytest.raises(KeyboardInterrupt):
            batch._run_parts(part, 2)
    finally:
        os.close(rfd)
        os.close(wfd)
    assert_reaped(forks.pids)


@needs_fork
def test_a_real_batch_error_in_a_worker_leaves_no_children(cfg: VehicleConfig,
                                                           gains: GainSet,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    forks = Forks(monkeypatch)
    scen = noisy_batch(cfg, 2 * batch.TILE, 0.5)
    scen[-1] = dataclasses.replace(scen[-1], x0=np.full(cfg.plant.n, 1e12))
    with pytest.raises(LinkError, match="first sample"):
        simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, workers=2)
    assert len(forks.workers) == 1
    assert_reaped(forks.pids)


@needs_fork
def test_a_worker_leaves_interrupts_and_handlers_to_the_caller(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """SIGINT is the caller's to act on (the worker ignores it); a signal the caller handles in
    Python gets its default action in a worker, not the caller's handler."""
    handled = []
    previous = signal.signal(signal.SIGUSR1, lambda *_: handled.append(os.getpid()))
    try:
        def part(j: int) -> None:
            if j == 1:
                os.kill(os.getpid(), signal.SIGINT)
                os.kill(os.getpid(), signal.SIGUSR1)

        forks = Forks(monkeypatch)
        with pytest.raises(RuntimeError, match="killed by signal SIGUSR1"):
            batch._run_parts(part, 2)
        assert_reaped(forks.pids)
        assert handled == []
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_in_shared_memory_follows_views() -> None:
    shared = batch.shared_array((4, 6, 2), float)
    private = batch.shared_array((4, 6, 2), float, shared=False)
    assert batch.in_shared_memory(shared) and batch.in_shared_memory(shared[:, 2:4, 1])
    assert not batch.in_shared_memory(private)
    assert not batch.in_shared_memory(np.zeros((4, 6, 2)))


@needs_fork
def test_a_split_into_private_arrays_is_refused_before_anything_runs(
        cfg: VehicleConfig, gains: GainSet, monkeypatch: pytest.MonkeyPatch) -> None:
    """Workers would write their columns into their own copies of private memory: the call
    is refused instead of returning arrays with those columns left empty."""
    forks = Forks(monkeypatch)
    scen = noisy_batch(cfg, 2 * batch.TILE, 0.1)
    T, N = 26, len(scen)
    out = {"y": np.zeros((T, N, cfg.plant.p)),
           "u_add": batch.shared_array((T, N, cfg.plant.m), float)}
    r = np.zeros((N, cfg.plant.p))
    with pytest.raises(ValueError, match="result array.s. y not in shared memory"):
        spec = batch.BatchSpec(cfg.plant, gains, cfg.rates, 10.0, cfg.ftc.u_add_limit,
                               cfg.ftc.u_add_rate_limit_per_s, True, None, T, 256)
        batch.simulate_fast(spec, scen, None, r, out, workers=2)
    assert forks.workers == []
