"""Co-location of a lockstep pair: the CPU choice, its refusals, and a pinned live run that
steps exactly as an unpinned one."""

from __future__ import annotations

import asyncio
import dataclasses
import multiprocessing
import os
from pathlib import Path

import numpy as np
import pytest

from ftc_common.config import load_vehicle_config
from ftc_common.errors import ConfigError
from gcs_service import campaign, cli, live
from gcs_service.live import LiveSpec, lockstep_cpu, run_live_async

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")

can_pin = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                             reason="this platform cannot pin processes")


def test_no_pinning_unless_asked() -> None:
    assert lockstep_cpu(None) is None
    assert lockstep_cpu("none") is None


@can_pin
def test_auto_takes_the_highest_allowed_cpu() -> None:
    assert lockstep_cpu("auto") == max(os.sched_getaffinity(0))


@can_pin
def test_an_allowed_cpu_is_taken_as_given() -> None:
    cpu = min(os.sched_getaffinity(0))
    assert lockstep_cpu(cpu) == cpu
    assert lockstep_cpu(str(cpu)) == cpu       # as it comes from the command line


@can_pin
def test_a_cpu_outside_the_affinity_set_is_refused() -> None:
    outside = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(ConfigError, match=rf"cpu {outside}: not one of the CPUs"):
        lockstep_cpu(outside)


def test_a_word_other_than_auto_or_none_is_refused() -> None:
    with pytest.raises(ConfigError, match="expected auto, none or a CPU number"):
        lockstep_cpu("fastest")


@can_pin
def test_demo_refuses_a_bad_cpu_before_starting_anything(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    outside = max(os.sched_getaffinity(0)) + 1
    code = cli.main(["demo", "--out", str(tmp_path / "demo"), "--cpu", str(outside)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [f"gcs-service: error: cpu {outside}: not one of the CPUs this process may use "
                   f"({', '.join(map(str, sorted(os.sched_getaffinity(0))))})"]
    assert not (tmp_path / "demo").exists()


def test_campaign_workers_take_cpus_round_robin() -> None:
    counter = multiprocessing.Value("i", 0)
    taken = []
    for _ in range(5):
        campaign._init_worker(counter, (3, 1, 0))
        taken.append(campaign._WORKER_CPU)
    assert taken == [3, 1, 0, 3, 1]


@can_pin
def test_a_pinned_run_steps_exactly_as_an_unpinned_one(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Both main threads are on the chosen CPU while stepping, and the samples are the same,
    bit for bit (lockstep does not depend on where or how fast the processes run)."""
    cfg = load_vehicle_config(CONFIG)
    scen = dataclasses.replace(cfg.scenario, duration_s=2.0)
    cpu = lockstep_cpu("auto")
    seen: list[set[int]] = []
    real_pin = live._pin

    def pin_and_look(pids, where):  # type: ignore[no-untyped-def]
        pids = list(pids)
        ok = real_pin(pids, where)
        seen.extend(os.sched_getaffinity(pid) for pid in pids)
        return ok

    monkeypatch.setattr(live, "_pin", pin_and_look)

    def run(tag: str, where: int | None) -> live.LiveResult:
        return asyncio.run(run_live_async(LiveSpec(config=CONFIG, gains=SYNTH, scenario=scen,
                                                   out_dir=str(tmp_path / tag), gamma=10.0,
                                                   cpu=where)))

    pinned = run("pinned", cpu)
    assert pinned.extra["cpu"] == cpu
    assert seen == [{cpu}, {cpu}]
    free = run("free", None)
    assert free.extra["cpu"] is None
    assert len(seen) == 2                       # not called for the unpinned run
    assert pinned.samples == free.samples == 501
    for a, b in ((pinned.y, free.y), (pinned.u_add, free.u_add), (pinned.u_mean, free.u_mean)):
        assert np.array_equal(a, b)
    assert np.abs(pinned.u_add).max() > 0.0     # the comparison covers corrections, not zeros
