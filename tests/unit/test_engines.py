"""The campaign engines' plumbing without Ray itself: Ray stays out of every other import
path, a missing Ray is one clear error, CPU slots are exclusive per node, and the programs
of a run die with their parent."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from ftc_common import lifetime
from ftc_common.errors import ConfigError
from gcs_service import cli
from gcs_service.campaigns import engines
from support import process_gone

ROOT = Path(__file__).resolve().parents[2]


def test_the_campaign_commands_import_no_ray(tmp_path: Path) -> None:
    """A whole local campaign invocation (validation, output directory, report) and the
    screening modules leave Ray unimported."""
    code = textwrap.dedent(f"""
        import sys
        from gcs_service import cli
        import gcs_service.campaigns.screen, gcs_service.campaigns.screen_cli
        assert cli.main(["campaign", "smoke", "--out", {str(tmp_path / 'o')!r},
                         "--limit", "0"]) == 0
        assert "ray" not in sys.modules, "ray was imported"
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=False, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_engine_ray_without_ray_is_one_clear_error(tmp_path: Path, capsys, monkeypatch
                                                   ) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)          # import ray raises ImportError
    out = tmp_path / "out"
    assert cli.main(["campaign", "smoke", "--out", str(out), "--engine", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gcs-service: error: --engine ray") and "\n" not in err
    assert "[cluster]" in err
    assert not out.exists()


def test_address_needs_the_ray_engine(tmp_path: Path, capsys) -> None:
    assert cli.main(["campaign", "smoke", "--out", str(tmp_path / "o"), "--address",
                     "127.0.0.1:6379"]) == 2
    assert "--address" in capsys.readouterr().err


HOLD = """
import sys
from gcs_service.campaigns.engines import take_cpus
print(",".join(map(str, take_cpus(int(sys.argv[1]), sys.argv[2]))), flush=True)
sys.stdin.read()
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_cpu_slots_are_exclusive_until_their_holder_ends(tmp_path: Path) -> None:
    lock_dir = str(tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, "1", lock_dir], text=True,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=ROOT)
    assert holder.stdout is not None and holder.stdin is not None
    held = {int(holder.stdout.readline())}
    mine = engines.take_cpus(1, lock_dir)
    assert set(mine).isdisjoint(held) and set(mine) <= os.sched_getaffinity(0)
    n = len(os.sched_getaffinity(0))
    with pytest.raises(ConfigError, match="free"):
        engines.take_cpus(n, lock_dir)                     # one is the holder's
    holder.kill()                                          # its lock goes with it
    holder.wait(timeout=30)
    assert len(engines.take_cpus(n, lock_dir)) == n


CHILD = """
import sys
from ftc_common.lifetime import die_with_parent
print(die_with_parent(), flush=True)
sys.stdin.read()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_a_bound_program_dies_with_its_parent(tmp_path: Path) -> None:
    """The parent (an intermediate process) is SIGKILLed; its bound child is then killed by
    the kernel, and the variable does not reach the child's own children."""
    parent = textwrap.dedent(f"""
        import subprocess, sys
        from ftc_common.lifetime import child_environment
        child = subprocess.Popen([sys.executable, "-c", {CHILD!r}], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=child_environment())
        print(child.pid, child.stdout.readline().strip(), flush=True)
        sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", parent], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    pid_s, bound = proc.stdout.readline().split()
    assert bound == "True"
    proc.kill()
    proc.wait(timeout=30)
    child = int(pid_s)
    wait = threading.Event()
    for _ in range(500):                      # SIGKILL is delivered at once; reaping may lag
        if process_gone(child):
            break
        wait.wait(0.02)
    assert process_gone(child), f"the bound child {child} outlived its parent"
    assert lifetime.PARENT_ENV not in os.environ


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_a_killed_campaign_s_pool_workers_die_with_it(tmp_path: Path) -> None:
    """The local engine's pool, as `gcs-service campaign --jobs 2` makes it (spawned
    workers, the runner's initializer): SIGKILL of the campaign process, which runs no
    clean-up, leaves no idle worker waiting on its queue."""
    campaign = textwrap.dedent("""
        import concurrent.futures as cf, multiprocessing, os, sys
        from gcs_service.campaigns import runner
        if __name__ == "__main__":
            ctx = multiprocessing.get_context("spawn")
            pool = cf.ProcessPoolExecutor(max_workers=2, mp_context=ctx,
                                          initializer=runner._init_worker,
                                          initargs=(os.getpid(), None, ()))
            pids = {pool.submit(os.getpid).result() for _ in range(8)}
            print(*sorted(pids), flush=True)
            sys.stdin.read()
    """)
    script = tmp_path / "campaign.py"
    script.write_text(campaign)
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout is not None
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert workers and proc.pid not in workers
    assert not any(process_gone(w) for w in workers)      # alive while the campaign is
    proc.kill()
    proc.wait(timeout=30)
    wait = threading.Event()
    for _ in range(500):                      # SIGKILL is delivered at once; reaping may lag
        if all(process_gone(w) for w in workers):
            break
        wait.wait(0.02)
    assert all(process_gone(w) for w in workers), f"workers {workers} outlived the campaign"
