"""Placement of a lockstep pair: the CPU choice and its refusals; live runs on one CPU and on
two busy-polling CPUs that step exactly as an unpinned one."""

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
from gcs_service import cli
from gcs_service.campaigns import runner as campaign
from gcs_service.runs import live
from gcs_service.runs.live import BUSY_POLL_US, LiveSpec, lockstep_cpus, run_live_async

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")

can_pin = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                             reason="this platform cannot pin processes")


def test_no_pinning_unless_asked() -> None:
    assert lockstep_cpus(None) is None
    assert lockstep_cpus("none") is None


@can_pin
def test_auto_takes_the_two_highest_allowed_cpus() -> None:
    assert lockstep_cpus("auto") == tuple(sorted(os.sched_getaffinity(0), reverse=True)[:2])


@can_pin
def test_allowed_cpus_are_taken_as_given() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    assert lockstep_cpus(cpus[0]) == (cpus[0],)
    assert lockstep_cpus(str(cpus[0])) == (cpus[0],)      # as it comes from the command line
    if len(cpus) > 1:
        assert lockstep_cpus(f"{cpus[1]},{cpus[0]}") == (cpus[1], cpus[0])
        assert lockstep_cpus((cpus[0], cpus[1])) == (cpus[0], cpus[1])


@can_pin
def test_a_cpu_outside_the_affinity_set_is_refused() -> None:
    outside = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(ConfigError, match=rf"cpu {outside}: not one of the CPUs"):
        lockstep_cpus(outside)
    with pytest.raises(ConfigError, match=rf"cpu {outside}: not one of the CPUs"):
        lockstep_cpus(f"{min(os.sched_getaffinity(0))},{outside}")


@pytest.mark.parametrize("bad", ["0,0", "0,1,2", ""])
def test_the_same_cpu_twice_or_more_than_two_are_refused(bad: str) -> None:
    with pytest.raises(ConfigError, match="cpus"):
        lockstep_cpus(bad)


def test_a_word_other_than_auto_or_none_is_refused() -> None:
    with pytest.raises(ConfigError, match="expected auto, none, a CPU number or two"):
        lockstep_cpus("fastest")


@can_pin
def test_demo_refuses_a_bad_cpu_before_starting_anything(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    outside = max(os.sched_getaffinity(0)) + 1
    code = cli.main(["demo", "--out", str(tmp_path / "demo"), "--cpus", str(outside)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [f"gcs-service: error: cpu {outside}: not one of the CPUs this process may use "
                   f"({', '.join(map(str, sorted(os.sched_getaffinity(0))))})"]
    assert not (tmp_path / "demo").exists()


def test_campaign_workers_take_cpus_round_robin() -> None:
    counter = multiprocessing.Value("i", 0)
    taken = []
    for _ in range(5):
        campaign._init_worker(None, counter, (3, 1, 0))
        taken.append(campaign._WORKER_CPU)
    assert taken == [3, 1, 0, 3, 1]


@can_pin
def test_pinned_and_busy_polling_runs_step_exactly_as_an_unpinned_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """On one CPU, and (with two CPUs to use) on two busy-polling ones, the main threads are
    where they were put while stepping (on one CPU every thread of both programs is, the
    service's Zenoh threads too), and the samples are those of an unpinned run, bit for bit:
    lockstep does not depend on where or how fast the processes run."""
    cfg = load_vehicle_config(CONFIG)
    scen = dataclasses.replace(cfg.scenario, duration_s=2.0)
    allowed = sorted(os.sched_getaffinity(0), reverse=True)
    placements = [(allowed[0],)] + ([tuple(allowed[:2])] if len(allowed) > 1 else [])
    seen: list[list[set[int]]] = []
    threads: list[tuple[int, set[int]]] = []     # (how many threads, where they may run)
    real_pin = live._pin

    def pin_and_look(pids, cpus):  # type: ignore[no-untyped-def]
        ok = real_pin(pids, cpus)
        seen.append([os.sched_getaffinity(pid) for pid in pids])
        tids = [t for pid in pids for t in live._threads(pid)]
        threads.append((len(tids), set().union(*(os.sched_getaffinity(t) for t in tids))))
        return ok

    monkeypatch.setattr(live, "_pin", pin_and_look)

    def run(tag: str, cpus: tuple[int, ...] | None) -> live.LiveResult:
        return asyncio.run(run_live_async(LiveSpec(config=CONFIG, gains=SYNTH, scenario=scen,
                                                   out_dir=str(tmp_path / tag), gamma=10.0,
                                                   cpus=cpus)))

    free = run("free", None)
    assert free.extra["cpus"] is None and free.extra["busy_poll_us"] == 0.0
    assert seen == []                            # not called for the unpinned run
    assert free.samples == 501
    assert np.abs(free.u_add).max() > 0.0        # the comparison covers corrections, not zeros
    for cpus in placements:
        res = run("_".join(map(str, cpus)), cpus)
        assert res.extra["cpus"] == list(cpus)
        assert res.extra["busy_poll_us"] == (BUSY_POLL_US if len(cpus) == 2 else 0.0)
        assert seen.pop() == ([{cpus[0]}, {cpus[1]}] if len(cpus) == 2 else [{cpus[0]}] * 2)
        n_threads, where = threads.pop()
        if len(cpus) == 1:
            assert n_threads > 2 and where == {cpus[0]}   # the service runs Zenoh threads
        assert res.samples == free.samples
        # Equal corrections also mean that no sample was stepped past unanswered.
        for a, b in ((res.y, free.y), (res.u_add, free.u_add), (res.u_mean, free.u_mean)):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("value", ["-1", "100001", "nan"])
def test_the_service_refuses_a_bad_busy_poll_budget(value: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(["run", "--config", CONFIG, "--gains", SYNTH, "--no-zenoh",
                     "--vehicle", "udpout://127.0.0.1:14560", "--busy-poll-us", value])
    assert code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"gcs-service: error: --busy-poll-us: expected 0..100000 (0 = off), got {float(value):g}"]


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_vehicle_busy_polls_in_lockstep_only(lockstep: bool,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """--busy-poll-us is a lockstep option: in real time the vehicle never spins between its
    ticks, whatever the budget; in lockstep each datagram goes on into a busy poll."""
    from ftc_common.io.udp import UdpLink
    from gcs_service.runs.mavclient import MavClient
    from sim_vehicle.process import ProcessOptions, serve

    budgets: list[float] = []
    real = UdpLink.busy_poll

    def record(self, budget_s, keep_on=None, max_s=0.01):  # type: ignore[no-untyped-def]
        budgets.append(budget_s)
        return real(self, budget_s, keep_on, max_s)

    monkeypatch.setattr(UdpLink, "busy_poll", record)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        addr: asyncio.Future[tuple[str, int]] = loop.create_future()
        stop = asyncio.Event()
        vehicle = asyncio.ensure_future(serve(
            ProcessOptions(config_path=Path(CONFIG), gains_path=Path(SYNTH),
                           listen="udpin://127.0.0.1:0", lockstep=lockstep, hold=False,
                           busy_poll_us=2000.0, duration_s=0.0),
            announce=addr.set_result, stop=stop))
        try:
            async with MavClient(await addr) as cli:
                await cli.connect()
                await cli.set_param("SIM_WDOG_MS", 40.0)
        finally:
            stop.set()
            assert await vehicle == 0

    asyncio.run(main())
    assert budgets == ([0.002] * len(budgets) if lockstep else [])
    assert len(budgets) >= (2 if lockstep else 0)    # the heartbeat and the PARAM_SET at least
