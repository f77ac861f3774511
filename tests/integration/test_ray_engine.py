"""The Ray campaign engine (``--engine ray``): the same records as the local engine, resumed
by it and resuming it, a task killed mid-run retried and recorded once, a run that keeps
dying recorded as failed once, and an interrupted campaign resumed without duplicates.

Ray runs on this machine (``ray.init(num_cpus=2)``); each run is a short lockstep scenario."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray")

from gcs_service import cli
from gcs_service.campaigns import runner
from gcs_service.campaigns.engines import run_on_ray
from gcs_service.campaigns.runner import jobs_for, run_campaign, run_job
from gcs_service.campaigns.spec import load_campaign
from support import process_gone

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "vtol.toml"
SYNTH = ROOT / "config" / "gains" / "synth.toml"
#: What depends on the host's timing: how many alarms the end of a run had to fetch from the
#: service's history queryable, rather than receive live, is one of them.
TIMINGS = {"wall_s", "finished_unix_s", "cpus", "alarms_fetched"}


def write(tmp: Path, scenarios: str, duration_s: float = 4.0) -> Path:
    path = tmp / "c.toml"
    path.write_text(f'[campaign]\nname = "r"\nconfig = "{CONFIG}"\ngains = "{SYNTH}"\n'
                    f"duration_s = {duration_s}\ngamma = [10.0]\n{scenarios}")
    return path


BIAS = """
[[scenario]]
name = "bias"
faults = [{ name = "fl", kind = "bias", actuator = 1, offset = 0.5, t0_s = 2.2, t1_s = 3.5 }]
"""


def records(out: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def untimed(rec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in rec.items() if k not in TIMINGS}


def test_ray_and_local_engines_give_the_same_records_and_resume_each_other(tmp_path: Path
                                                                            ) -> None:
    """A: one run local, the other resumed with Ray; B: one run with Ray, the other resumed
    locally. Every record once, and the same records either way (lockstep is deterministic):
    each run's Ray record equals its local one, apart from timings. Without --address the
    local Ray is started and stopped by the command."""
    if ray.is_initialized():
        ray.shutdown()                          # the command is to start its own
    path = write(tmp_path, BIAS)
    a, b = tmp_path / "a", tmp_path / "b"
    base = ["campaign", str(path), "--cpus", "none"]
    assert cli.main([*base, "--out", str(a), "--limit", "1"]) == 0
    assert cli.main([*base, "--out", str(a), "--engine", "ray"]) == 0
    assert not ray.is_initialized()
    assert cli.main([*base, "--out", str(b), "--engine", "ray", "--limit", "1"]) == 0
    assert cli.main([*base, "--out", str(b)]) == 0
    ra, rb = records(a), records(b)
    assert sorted(r["run"] for r in ra) == sorted(r["run"] for r in rb) == [
        "bias/gamma_10", "bias/none"]
    assert all(r["status"] == "ok" for r in ra + rb)
    by_b = {r["run"]: untimed(r) for r in rb}
    for r in ra:
        assert untimed(r) == by_b[r["run"]]
    assert ra[0]["run"] == rb[0]["run"]         # A's local run is B's Ray run, and so on
    inv = [json.loads(x) for x in (b / "invocations.jsonl").read_text().splitlines()]
    assert [i.get("engine", "local") for i in inv] == ["ray", "local"]


@pytest.fixture(scope="module")
def _ray_for_the_module():
    yield
    if ray.is_initialized():
        ray.shutdown()


@pytest.fixture
def local_ray(_ray_for_the_module):
    """A local Ray in this process for the engine to use (two CPUs), started once."""
    if not ray.is_initialized():
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _children() -> set[int]:
    pids: set[int] = set()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            pids |= {int(p) for p in (task / "children").read_text().split()}
        except OSError:
            continue
    return pids


def killed_once(job: Any) -> dict[str, Any]:
    """The job's run; on its first attempt the task's process is SIGKILLed (kill -9) once
    its vehicle and service are up, their pids left in the job's directory. A run named
    ``*/none`` is killed on every attempt."""
    out = Path(job.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "attempts"
    attempts = int(marker.read_text()) if marker.exists() else 0
    marker.write_text(str(attempts + 1))
    if attempts and not job.run.endswith("/none"):
        return run_job(job)
    threading.Thread(target=run_job, args=(job,), daemon=True).start()
    while len(_children()) < 2:
        threading.Event().wait(0.01)            # the vehicle and the service being started
    (out / f"pids{attempts}").write_text(" ".join(map(str, sorted(_children()))))
    os.kill(os.getpid(), signal.SIGKILL)
    raise AssertionError("not reached")


@pytest.mark.usefixtures("local_ray")
def test_a_killed_task_is_retried_and_recorded_once_and_its_processes_die(tmp_path: Path
                                                                          ) -> None:
    camp = load_campaign(write(tmp_path, BIAS))
    jobs = jobs_for(camp, tmp_path / "out", (), None)
    got: list[dict[str, Any]] = []
    run_on_ray(jobs, got.append, retries=1, fn=killed_once)
    assert sorted(r["run"] for r in got) == ["bias/gamma_10", "bias/none"]   # once each
    by = {r["run"]: r for r in got}
    assert by["bias/gamma_10"]["status"] == "ok"
    assert by["bias/gamma_10"]["scores"]["faults"][0]["detected"]
    died = by["bias/none"]
    assert died["status"] == "failed" and died["reason"].startswith("ray: ")
    assert "after 1 retries" in died["reason"]
    runs = tmp_path / "out" / "runs" / "bias"
    assert (runs / "gamma_10" / "attempts").read_text() == "2"
    assert (runs / "none" / "attempts").read_text() == "2"
    pids = [int(p) for f in runs.glob("*/pids*") for p in f.read_text().split()]
    assert len(pids) == 6                       # 3 killed attempts, a vehicle and a service each
    deadline = threading.Event()
    for _ in range(500):                        # SIGKILL is delivered at once; reaping may lag
        if all(process_gone(p) for p in pids):
            break
        deadline.wait(0.02)
    assert all(process_gone(p) for p in pids), [p for p in pids if not process_gone(p)]


@pytest.mark.usefixtures("local_ray")
def test_interrupted_ray_campaign_resumes_without_duplicates(tmp_path: Path, monkeypatch
                                                             ) -> None:
    """Ctrl-C once the first run is recorded: the other tasks are cancelled, nothing more is
    recorded; the resumed campaign records every run exactly once."""
    scen = BIAS + '\n[[scenario]]\nname = "free"\ncompare_no_ftc = false\n'
    camp = load_campaign(write(tmp_path, scen))
    out = tmp_path / "out"
    real = runner._record

    def interrupt_after_first(log, rec, *args):
        real(log, rec, *args)
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_record", interrupt_after_first)
    with pytest.raises(KeyboardInterrupt):
        run_campaign(camp, out, engine="ray")
    first = [r["run"] for r in records(out)]
    assert len(first) == 1
    monkeypatch.setattr(runner, "_record", real)
    done = run_campaign(camp, out, engine="ray")
    runs = [r["run"] for r in records(out)]
    assert runs[:1] == first
    assert sorted(runs) == sorted(done) == ["bias/gamma_10", "bias/none", "free/gamma_10"]
    assert all(r["status"] == "ok" for r in done.values())
