"""Campaign engines beyond the local process pool: Ray (the optional ``[cluster]`` extra).

``gcs-service campaign FILE --out DIR --engine ray [--address ADDR] [--run-cpus N]``

* Each live run is one Ray task that reserves ``run_cpus`` CPUs (``num_cpus``), runs
  :func:`gcs_service.campaigns.runner.run_job` and returns its record. Only the driver (this
  process) appends to ``results.jsonl``, once per run, as each task's result arrives; so the
  file has the same records as with the local engine (apart from timings), and a campaign
  started with one engine resumes with the other.
* A task that dies (its worker process killed, its node lost) is retried by Ray up to
  ``retries`` times; after that the run is recorded once, as failed, with Ray's reason. A
  run's own failure (a live run that errs) is its record, as with the local engine, and is
  not retried.
* The vehicle and service processes of a run die with the task's process: they are started
  with ``FTC_PARENT_PID`` (:mod:`ftc_common.lifetime`), and so receive SIGKILL when it dies.
* On an interrupt (Ctrl-C), the tasks still running are cancelled (their processes killed)
  and nothing more is recorded; the next invocation redoes them.
* Without an address, a local Ray is started with this machine's usable CPUs and stopped at
  the end; with one, the cluster there is joined and left running. A Ray already initialised
  in this process is used as it is.

Placement: a task pins its lockstep pair to CPUs of its node that no other run of this node
holds (a lock file per CPU, released when the task's process ends, however it ends), so that
concurrent runs on one node never share a CPU; with ``cpus="none"`` the pair is unpinned.

Ray is imported only here, and only when this engine is chosen (import-linter holds the rest
of the package to that).
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ftc_common.cpus import usable_cpus
from ftc_common.errors import ConfigError

#: Retries of a task whose process or node died, before the run is recorded as failed.
RETRIES = 2

_HELD: list[int] = []          # lock-file descriptors of this process's CPU slots


def ray_module() -> Any:
    """``ray``, or a ConfigError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--engine ray: Ray is not installed; install the cluster extra "
                          "(pip install 'ftc-gcs[cluster]')") from None
    return ray


def take_cpus(n: int, lock_dir: str | None = None) -> tuple[int, ...]:
    """``n`` CPUs of this node that no other process holds, held until this process ends.

    A CPU is held by an exclusive ``flock`` on its lock file, which the kernel releases when
    the holder's process ends, even by SIGKILL. Raises ConfigError when fewer than ``n`` are
    free (the engine reserves CPUs per task, so that means another program holds them)."""
    while _HELD:
        os.close(_HELD.pop())            # a worker process runs one task at a time
    where = Path(lock_dir or tempfile.gettempdir()) / f"ftc-gcs-cpus-{os.getuid()}"
    where.mkdir(parents=True, exist_ok=True)
    got: list[int] = []
    for cpu in sorted(usable_cpus(), reverse=True):
        fd = os.open(where / f"cpu{cpu}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        _HELD.append(fd)
        got.append(cpu)
        if len(got) == n:
            return tuple(got)
    while _HELD:
        os.close(_HELD.pop())
    raise ConfigError(f"{n} free CPU(s) wanted for a run, {len(got)} free on this node")


def start_local_ray(ray: Any) -> None:
    """Start the local Ray of a command given no ``--address``: a new instance with this
    machine's usable CPUs ("local": even where RAY_ADDRESS or a `ray start` names another)."""
    ray.init(address="local", num_cpus=len(usable_cpus()), include_dashboard=False,
             log_to_driver=False, configure_logging=False)


def run_task(job: Any, run_cpus: int, fn: Callable[[Any], dict[str, Any]] | None = None
             ) -> dict[str, Any]:
    """The body of one Ray task: place the run, then ``fn(job)`` (default ``run_job``)."""
    import dataclasses

    from gcs_service.campaigns import runner

    if job.cpus == "slot":
        job = dataclasses.replace(job, cpus=take_cpus(run_cpus))
    return (fn or runner.run_job)(job)


def run_on_ray(jobs: Sequence[Any], record: Callable[[dict[str, Any]], None], *,
               address: str | None = None, run_cpus: int = 1, retries: int = RETRIES,
               fn: Callable[[Any], dict[str, Any]] | None = None) -> None:
    """Run ``jobs`` as Ray tasks; ``record(rec)`` is called in this process once per job, in
    the order they finish (see the module docstring)."""
    ray = ray_module()
    started = False
    if not ray.is_initialized():
        if address is None:
            start_local_ray(ray)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        started = True
    try:
        task = ray.remote(run_task).options(num_cpus=run_cpus, max_retries=retries,
                                            retry_exceptions=False)
        pending = {task.remote(job, run_cpus, fn): job for job in jobs}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(done[0])
                try:
                    rec = ray.get(done[0])
                except ray.exceptions.RayError as exc:
                    rec = _failed(job, f"ray: {type(exc).__name__} (after {retries} "
                                       f"retries): {_first_line(exc)}")
                record(rec)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return next((line.strip() for line in text if line.strip()), type(exc).__name__)


def _failed(job: Any, reason: str) -> dict[str, Any]:
    import time

    from gcs_service.campaigns.spec import Run, record_base

    base = record_base(Run(job.scenario, job.gamma, job.link, job.predictor))
    return {**base, "status": "failed", "reason": reason, "wall_s": 0.0,
            "finished_unix_s": time.time()}
