"""Run a scripted MAVLink fault campaign through the live loop; score, report, resume.

``gcs-service campaign FILE --out DIR [--jobs N]``

* Each run (a scenario with one Gamma, or without FTC; on one link setting and with or without
  the predictor when the file has those dimensions) gets its own vehicle and service
  processes in lockstep (in real time on a ``netem`` link) on ports the OS picks (:func:`gcs_service.runs.live.run_live`), its own
  ``.tlog`` recordings and the JSONL of the alarms received on Zenoh.
* Each finished run is appended to ``DIR/results.jsonl`` (written, flushed, fsync'd). Running
  the same command on the same DIR resumes: finished runs are skipped, an interrupted one is
  redone from scratch. A DIR holding another campaign's results is refused.
* ``run_job`` is independent of the pool: it takes a picklable job and returns a dict, so any
  executor (local processes here, a distributed engine later) can run it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import hashlib
import json
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Collection, Iterable

import numpy as np

from ftc_common.errors import ConfigError, FtcError
from ftc_common.lifetime import die_with
from ftc_common.model.discrete import reference
from ftc_common.paths import check_output_dir

from gcs_service.campaigns.spec import (Campaign, CampaignScenario, LinkSetting, Run, as_mapping,
                                        fault_free_seconds, load_campaign, locate, record_base)

RESULTS = "results.jsonl"
INVOCATIONS = "invocations.jsonl"


@dataclass(frozen=True)
class Job:
    run: str
    scenario: CampaignScenario
    gamma: float | None
    config_path: str
    gains_path: str
    out_dir: str
    tolerance: float
    grace_s: float
    settle_s: float
    warmup_s: float
    cpus: int | str | tuple[int, ...] | None = None
    """Where the run's lockstep pair runs (:attr:`LiveSpec.cpus`); ``"worker"``: on the CPU
    this pool worker was given at start-up; ``"slot"``: on CPUs of its node that no other run
    holds (the Ray engine, :func:`gcs_service.campaigns.engines.take_cpus`)."""
    link: LinkSetting | None = None
    """The run's link setting; None: the campaign has no link dimension."""
    predictor: bool = True
    """False: the service runs with ``--no-predictor``."""


_WORKER_CPU: int | None = None


def _init_worker(parent: int | None, counter: Any, cpus: tuple[int, ...]) -> None:
    """Pool worker start-up: die with the campaign (``parent``; None: not bound), and take
    the next of ``cpus``, so that concurrent runs' lockstep pairs are pinned to different
    CPUs (round robin when there are more jobs than CPUs)."""
    global _WORKER_CPU
    if parent is not None:
        die_with(parent)
    if not cpus:
        return
    with counter.get_lock():
        slot = counter.value
        counter.value += 1
    _WORKER_CPU = cpus[slot % len(cpus)]


def run_job(job: Job) -> dict[str, Any]:
    """One live run and its scores; failures come back as a record with the reason."""
    from ftc_common.config import load_vehicle_config

    from gcs_service.runs.live import LiveSpec, run_live
    from gcs_service.campaigns.replay import replay_statistic
    from gcs_service.campaigns.scoring import score_run

    t0 = time.time()
    base = record_base(Run(job.scenario, job.gamma, job.link, job.predictor))
    link = job.link
    try:
        spec = LiveSpec(config=job.config_path, gains=job.gains_path,
                        scenario=job.scenario.scenario, out_dir=job.out_dir, gamma=job.gamma,
                        sensor_noise=job.scenario.noise_std, seed=job.scenario.seed,
                        disturbance_scale=job.scenario.disturbance_scale,
                        cpus=_WORKER_CPU if job.cpus == "worker" else job.cpus,
                        realtime=link is not None and link.realtime,
                        netem=None if link is None else link.netem,
                        params=() if link is None else link.params,
                        predictor=job.predictor)
        res = run_live(spec)
        cfg = load_vehicle_config(job.config_path)
        r = reference(cfg.plant, cfg.scenario.u_ref)
        logged = _read_jsonl(Path(job.out_dir) / "alarms_service.jsonl")
        free_s = fault_free_seconds(job.scenario.scenario, job.settle_s, job.warmup_s)
        scores = score_run(job.scenario.scenario, res.t_s, res.y, r, res.u_add, logged,
                           tolerance=job.tolerance, grace_s=job.grace_s, settle_s=job.settle_s,
                           warmup_s=job.warmup_s, fault_free_s=free_s)
        expected = int(round(job.scenario.scenario.duration_s * cfg.rates.telemetry_rate_hz)) + 1
        stat = replay_statistic(cfg, job.gains_path, res.t_s, res.y, res.u_mean, job.gamma)
        np.savez_compressed(Path(job.out_dir) / "trace.npz", t_s=res.t_s, y=res.y,
                            u_add=res.u_add, u_mean=res.u_mean, statistic=stat)
        status = "ok" if res.samples == expected else "failed"
        measured = {} if link is None else {"link_measured": measured_link(Path(job.out_dir))}
        return {**base, **measured, "status": status,
                "reason": None if status == "ok" else
                f"{res.samples} samples recorded, {expected} expected",
                "scores": scores, "samples": res.samples, "wall_s": time.time() - t0,
                "cpus": res.extra["cpus"],
                "alarms_logged": len(logged), "alarms_zenoh": len(res.alarms),
                "alarms_fetched": res.extra.get("alarms_fetched", 0),
                "finished_unix_s": time.time()}
    except FtcError as exc:
        return {**base, "status": "failed", "reason": str(exc), "wall_s": time.time() - t0,
                "finished_unix_s": time.time()}
    except Exception as exc:  # noqa: BLE001 - one broken run must not end the campaign
        return {**base, "status": "failed",
                "reason": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=5), "wall_s": time.time() - t0,
                "finished_unix_s": time.time()}


#: What the service measured of the link, from the last status of its recording.
MEASURED_LINK = ("delay_samples", "delay_ms", "delay_max_ms", "jitter_ms", "loss_down",
                 "loss_up", "vehicle_stale", "predicting", "delay_margin_ms")


def measured_link(out_dir: Path) -> dict[str, Any] | None:
    """The link figures of the last ``ftc.status/1`` the service recorded in the run's
    ``run.mcap`` (:data:`MEASURED_LINK`); None without a recording (no ``[viz]`` extra)."""
    from gcs_service.runs.live import RECORDING
    from gcs_service.viz import available

    path = out_dir / RECORDING
    if not available("mcap") or not path.exists():
        return None
    from gcs_service.viz.record import read_documents

    status = read_documents(path, topics=("/vehicle1/status",)).get("/vehicle1/status", [])
    if not status:
        return None
    return {k: status[-1].get(k) for k in MEASURED_LINK}


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Lines of a JSONL file; a torn last line (interrupted write) is ignored."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class ResultLog:
    """``results.jsonl``: one record per finished run, durable before the next starts."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records = {r["run"]: r for r in _read_jsonl(path) if "run" in r}
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        # Cut a torn last line so that the next record starts on a line of its own.
        size = os.fstat(self._fd).st_size
        if size:
            with open(path, "rb") as fh:
                fh.seek(size - 1)
                if fh.read(1) != b"\n":
                    os.write(self._fd, b"\n")

    def append(self, record: dict[str, Any]) -> None:
        os.write(self._fd, (json.dumps(record) + "\n").encode())
        os.fsync(self._fd)
        self.records[record["run"]] = record

    def close(self) -> None:
        os.close(self._fd)


def _fingerprint(campaign: Campaign) -> str:
    # The link keys only when there are any: a file without them keeps its fingerprint.
    doc = [as_mapping(s) | {"gammas": list(s.gammas)}
           | ({"links": [x.as_mapping() for x in s.links]} if s.links else {})
           | ({"predictors": list(s.predictors)} if s.predictors != (True,) else {})
           for s in campaign.scenarios]
    blob = json.dumps({"config": campaign.config_path, "gains": campaign.gains_path,
                       "scenarios": doc}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def prepare(campaign: Campaign, out: Path) -> ResultLog:
    out.mkdir(parents=True, exist_ok=True)
    meta = out / "campaign.json"
    fp = _fingerprint(campaign)
    if meta.exists():
        old = json.loads(meta.read_text())
        if old.get("fingerprint") != fp:
            raise ConfigError(f"{out}: holds results of another campaign "
                              f"('{old.get('name')}', fingerprint {old.get('fingerprint')}); "
                              f"use a new --out")
    else:
        tmp = meta.with_suffix(".tmp")
        tmp.write_text(json.dumps({"name": campaign.name, "source": campaign.source,
                                   "fingerprint": fp, "config": campaign.config_path,
                                   "gains": campaign.gains_path,
                                   "runs": len(campaign.runs())}, indent=2))
        os.replace(tmp, meta)
    return ResultLog(out / RESULTS)


def jobs_for(campaign: Campaign, out: Path, done: Iterable[str],
             cpus: int | str | tuple[int, ...] | None = None) -> list[Job]:
    skip = set(done)
    jobs = []
    for run in campaign.runs():
        rid = run.id
        if rid in skip:
            continue
        jobs.append(Job(run=rid, scenario=run.scenario, gamma=run.gamma,
                        config_path=campaign.config_path,
                        gains_path=campaign.gains_path, out_dir=str(out / "runs" / rid),
                        tolerance=campaign.tolerance, grace_s=campaign.detection_grace_s,
                        settle_s=campaign.settle_s, warmup_s=campaign.warmup_s, cpus=cpus,
                        link=run.link, predictor=run.predictor))
    return jobs


def run_campaign(campaign: Campaign, out: Path, jobs: int = 1, console: Any = None,
                 limit: int | None = None, cpus: str | int | tuple[int, ...] | None = None,
                 *, select: Collection[str] | None = None, engine: str = "local",
                 address: str | None = None, run_cpus: int = 1
                 ) -> dict[str, dict[str, Any]]:
    """Run what is not yet in DIR/results.jsonl; return every record (old and new).

    ``cpus`` places each run's lockstep pair (:attr:`LiveSpec.cpus`): with ``"auto"`` and one
    job, as ``demo`` does; with several jobs, each pool worker takes a CPU of its own for
    both processes of its runs (two busy-polling CPUs per run would oversubscribe them).
    ``select``: only these run ids (a screened campaign's live subset). ``engine="ray"`` runs
    each run as a Ray task reserving ``run_cpus`` CPUs (:mod:`~gcs_service.campaigns.engines`;
    ``address``: the cluster's, None starts a local one); ``jobs`` is then unused.
    """
    import multiprocessing

    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    from gcs_service.runs.live import lockstep_cpus, usable_cpus

    console = console or Console()
    log = prepare(campaign, out)
    try:
        placed = lockstep_cpus(cpus)
        per_worker: tuple[int, ...] = ()
        if placed is not None and jobs > 1 and cpus == "auto":
            per_worker = usable_cpus()
        if engine == "ray":
            # Placed on the task's node, on CPUs no other run there holds.
            placed, per_worker = (None, ()) if cpus == "none" or placed is None else (
                "slot", ())
        todo = jobs_for(campaign, out, log.records, "worker" if per_worker else placed)
        wanted = [run.id for run in campaign.runs()]
        if select is not None:
            chosen = set(select)
            todo = [j for j in todo if j.run in chosen]
            wanted = [rid for rid in wanted if rid in chosen]
        if limit is not None:
            todo = todo[:limit]
        total = len(wanted)
        done = sum(1 for rid in wanted if rid in log.records)
        if done:
            console.print(f"resuming: {done} of {total} runs already recorded")
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
            task = bar.add_task(f"campaign {campaign.name}", total=total, completed=done)
            if engine == "ray":
                from gcs_service.campaigns.engines import run_on_ray

                run_on_ray(todo, lambda rec: _record(log, rec, bar, task, console),
                           address=address, run_cpus=run_cpus)
            elif jobs <= 1:
                for job in todo:
                    _record(log, run_job(job), bar, task, console)
            else:
                # Spawned, not forked: a caller that has used Zenoh (or any library with
                # threads) holds locks that a forked child would inherit locked, and hang on.
                ctx = multiprocessing.get_context("spawn")
                init: dict[str, Any] = {"initializer": _init_worker, "initargs": (
                    os.getpid(), ctx.Value("i", 0), per_worker)}
                with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, **init) as pool:
                    futures = [pool.submit(run_job, j) for j in todo]
                    try:
                        for fut in cf.as_completed(futures):
                            _record(log, fut.result(), bar, task, console)
                    except KeyboardInterrupt:
                        for f in futures:
                            f.cancel()
                        raise
        return dict(log.records)
    finally:
        log.close()


def _record(log: ResultLog, rec: dict[str, Any], bar: Any, task: Any, console: Any) -> None:
    log.append(rec)
    bar.advance(task)
    if rec["status"] != "ok":
        console.print(f"[red]{rec['run']} failed:[/red] {rec['reason']}")
    else:
        console.print(f"{rec['run']}: ok ({rec['wall_s']:.1f} s)", highlight=False)


# ---------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE",
                   help="campaign file (TOML, docs/campaigns.md), whose paths are relative to "
                        "it; or the name of one in the configuration set: smoke, paper, "
                        "sweep, montecarlo, montecarlo_10k")
    p.add_argument("--out", required=True, help="output directory (resumable)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    p.add_argument("--cpus", default="auto", metavar="auto|none|N|V,S",
                   help="where each run's vehicle and service run (see demo --cpus; default: "
                        "auto, as demo with one job, one CPU per job with several)")
    p.add_argument("--limit", type=int, default=None,
                   help="run at most this many of the remaining runs, then report "
                        "(default: all)")
    p.add_argument("--screen", action="store_true",
                   help="screen every run offline with the batch engine first, then run live "
                        "only the scenarios near a decision boundary and a stratified sample "
                        "(the file's [screen] table; docs/campaigns.md)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: a pool of --jobs processes (default); ray: one Ray task per "
                        "run (the [cluster] extra)")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="--engine ray: the Ray cluster to join (default: start a local one)")
    p.add_argument("--run-cpus", type=int, choices=(1, 2), default=1,
                   help="--engine ray: CPUs each run's task reserves: 1, vehicle and service "
                        "sharing one; 2, one each, busy-polling (default: 1)")


def command(args: argparse.Namespace) -> int:
    from rich.console import Console

    from gcs_service.campaigns.report import write_report
    from gcs_service.runs.live import lockstep_cpus

    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: expected an integer >= 1")
    lockstep_cpus(args.cpus)                # a bad --cpus is refused before anything starts
    check_output_dir(args.out, "--out")     # as is an --out that cannot be a directory
    if args.engine == "ray":
        from gcs_service.campaigns.engines import ray_module

        ray_module()                        # as is an engine that is not installed
    elif args.address is not None:
        raise ConfigError("--address: only with --engine ray")
    campaign = load_campaign(locate(args.file))
    console = Console()
    out = Path(args.out)
    if args.screen:
        from gcs_service.campaigns.screen_cli import screened_command

        return screened_command(args, campaign, console)
    console.print(f"campaign '{campaign.name}': {len(campaign.scenarios)} scenarios, "
                  f"{len(campaign.runs())} runs, {args.jobs} job(s)")
    before = len(_read_jsonl(out / RESULTS))
    t0 = time.monotonic()
    records = run_campaign(campaign, out, args.jobs, console, args.limit, args.cpus,
                           engine=args.engine, address=args.address, run_cpus=args.run_cpus)
    wall = time.monotonic() - t0
    note_invocation(out, args, len(records) - before, wall)
    report = write_report(campaign, records, out, console,
                          invocations=_read_jsonl(out / INVOCATIONS), jobs=args.jobs)
    console.print(f"wrote {report} and {out / RESULTS}")
    failed = sum(1 for r in records.values() if r["status"] != "ok")
    return 1 if failed else 0


def note_invocation(out: Path, args: argparse.Namespace, ran: int, wall_s: float) -> None:
    """Keep every invocation that ran something, so that a report rewritten by a resumed (or
    an all-done) invocation still gives the wall time the runs took."""
    if ran <= 0:
        return
    doc: dict[str, Any] = {"jobs": args.jobs, "runs": ran, "wall_s": wall_s}
    if args.engine != "local":
        doc["engine"] = args.engine
    with open(out / INVOCATIONS, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(doc) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
