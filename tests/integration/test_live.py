"""The live loop: real vehicle and service processes, MAVLink over UDP on 127.0.0.1 with ports
the OS picks, and real Zenoh sessions on loopback.

Synchronisation is on process output, MAVLink replies and Zenoh messages, each with a timeout;
lockstep makes the runs deterministic.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ftc_common.config import FaultSpec
from ftc_common.model.gains import load_gains
from ftc_common.model.discrete import reference
from gcs_service.paper import figures as report
from gcs_service.runs.live import (LiveSpec, start_process, stop_process, read_vehicle_tlog, run_live_async,
                              service_command, vehicle_command)
from gcs_service.runs.mavclient import MavClient
from gcs_service.paper.reproduce import run_variants
from ftc_common.mavlink.tlog import read_tlog

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")


def bias(name: str, actuator: int, value: float, t0: float, t1: float) -> FaultSpec:
    return FaultSpec(name=name, kind="bias", actuator=actuator, offset=value, amplitude=0.0,
                     omega_rad_s=0.0, t0_s=t0, t1_s=t1)


def alarms_of(res: Any, kind: str = "fault") -> list[tuple[str, float]]:
    return [(a["event"], a["t_s"]) for a in res.alarms if a["kind"] == kind]


def test_injected_fault_raises_and_clears_alarm_on_zenoh(cfg, tmp_path):
    """A bias on delta_l injected over MAVLink raises a fault alarm within 50 samples (0.2 s),
    and the alarm clears once the fault is gone."""
    scen = dataclasses.replace(cfg.scenario, duration_s=10.0,
                               faults=(bias("fl", 1, 0.5, 2.0, 4.0),))
    spec = LiveSpec(config=CONFIG, gains=SYNTH, scenario=scen, out_dir=str(tmp_path), gamma=10.0)
    res = asyncio.run(run_live_async(spec))
    assert res.samples == int(10.0 * 250) + 1
    assert res.extra["client_telemetry"] == "1 Hz"
    events = alarms_of(res)
    assert events, f"no fault alarm received on Zenoh: {res.alarms}"
    kind, t_raise = events[0]
    assert kind == "raise"
    assert 2.0 < t_raise <= 2.0 + 50 / 250.0
    assert events[1][0] == "clear"
    assert 4.0 < events[1][1] < 10.0
    assert len(events) == 2
    # The alarms on Zenoh are exactly those the service logged durably.
    logged = [json.loads(line) for line in (tmp_path / "alarms_service.jsonl").read_text()
              .splitlines()]
    assert [(d["event"], d["t_s"]) for d in logged if d["kind"] == "fault"] == events
    # While compensating, u_add approaches -f on delta_l.
    sel = (res.t_s > 3.5) & (res.t_s < 4.0)
    assert np.abs(res.u_add[sel, 1] + 0.5).max() < 0.05
    # Both recordings of the lockstep run are stamped in simulated time: each of the
    # vehicle's samples at one fixed unix time plus its sample time, so that a tlog player
    # replays the 10 s flight in 10 s, however fast the run went.
    for name in ("vehicle.tlog", "service.tlog"):
        assert len(sample_anchors(tmp_path / name)) == 1, name


def sample_anchors(tlog: Path, sysid: int = 1) -> set[int]:
    """Record stamp less time_usec of every ACTUATOR_CONTROL_TARGET of ``sysid`` in a tlog."""
    from pymavlink.dialects.v20 import common as m2
    mav = m2.MAVLink(None)
    out: set[int] = set()
    for t_us, raw in read_tlog(tlog):
        for m in mav.parse_buffer(raw) or []:
            if m.get_type() == "ACTUATOR_CONTROL_TARGET" and m.get_srcSystem() == sysid:
                out.add(t_us - int(m.time_usec))
    return out


def test_a_vehicle_refusing_message_intervals_still_runs(cfg, tmp_path, monkeypatch):
    """The scripted client's 1 Hz telemetry is a saving, not a condition: refused, the run
    goes on with the client taking every sample, and every sample is stepped."""
    from gcs_service.runs.mavclient import InjectionError, MavClient

    real = MavClient.set_message_interval
    asked: list[tuple[int, float]] = []

    async def refuse_one(self, msg_id, interval_us):  # type: ignore[no-untyped-def]
        asked.append((msg_id, interval_us))
        if msg_id == 140 and interval_us != 0:
            raise InjectionError("COMMAND_LONG 511 refused: MAV_RESULT_DENIED")
        return await real(self, msg_id, interval_us)

    monkeypatch.setattr(MavClient, "set_message_interval", refuse_one)
    scen = dataclasses.replace(cfg.scenario, duration_s=2.0, faults=())
    res = asyncio.run(run_live_async(LiveSpec(config=CONFIG, gains=SYNTH, scenario=scen,
                                              out_dir=str(tmp_path), gamma=10.0)))
    assert res.extra["client_telemetry"] == "every sample"
    assert asked == [(30, -1), (32, -1), (140, 1_000_000), (30, 0), (32, 0)]
    assert res.samples == 501
    assert np.array_equal(np.round(res.t_s * 1e6).astype(int), np.arange(501) * 4000)


def test_live_paper_scenario_matches_offline(cfg, tmp_path):
    """The paper scenario through processes and sockets agrees with the offline simulator to
    within 10 % in every window, and Gamma = 10 < Gamma = 1 < no FTC in f1 and f2."""
    gains = load_gains(SYNTH, cfg.plant)
    offline, _ = run_variants(cfg, gains)
    off = report.metrics_for(cfg.scenario, offline)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    variants = (None, 1.0, 10.0)

    async def all_runs() -> list[Any]:
        # Lockstep runs are deterministic whatever the load, so they may share the cores.
        return await asyncio.gather(*(run_live_async(LiveSpec(
            config=CONFIG, gains=SYNTH, scenario=cfg.scenario,
            out_dir=str(tmp_path / report.variant_key(g)), gamma=g)) for g in variants))

    traces = {report.variant_key(g): report.Trace(res.t_s, r, res.y, res.u_add)
              for g, res in zip(variants, asyncio.run(all_runs()))}
    live = report.metrics_for(cfg.scenario, traces)
    for wl, wo in zip(live["windows"], off["windows"]):
        for k, v in wo["rms_error"].items():
            assert abs(wl["rms_error"][k] - v) <= 0.10 * v, (wl["name"], k, wl["rms_error"][k], v)
    assert report.order_holds({"gain_sets": {"synth": live}})


async def _vehicle(tmp: Path, *extra: str, sysid: int = 1) -> tuple[Any, int]:
    cmd = vehicle_command(CONFIG, SYNTH, "--lockstep", "--exit-at-end", "--sysid", str(sysid),
                          "--tlog", str(tmp / f"vehicle{sysid}.tlog"), *extra)
    proc, info = await start_process(cmd, tmp / f"vehicle{sysid}.log", 30.0)
    return proc, int(info["port"])


async def _service(tmp: Path, ports: list[int], tag: str = "svc") -> tuple[Any, dict]:
    cmd = service_command(CONFIG, SYNTH, ports, "--zenoh-listen", "tcp/127.0.0.1:0",
                          "--zenoh-adminspace", "--alarm-log", str(tmp / f"{tag}_alarms.jsonl"), "--gamma", "10")
    return await start_process(cmd, tmp / f"{tag}.log", 60.0)


async def _wait_sample_time(cli: MavClient, t_s: float, timeout_s: float) -> float:
    frame = await cli.wait_for(lambda f: f.name == "ACTUATOR_CONTROL_TARGET"
                               and f.msg.time_usec * 1e-6 >= t_s, timeout_s)
    assert frame is not None, f"vehicle did not reach t = {t_s} s"
    return frame.msg.time_usec * 1e-6


def answered_sample_times(tlog: Path) -> set[int]:
    """time_usec of every sample whose correction the vehicle received (its tlog)."""
    from pymavlink.dialects.v20 import common as m2
    mav = m2.MAVLink(None)
    mav.robust_parsing = True
    out: set[int] = set()
    for _t, raw in read_tlog(tlog):
        for m in mav.parse_buffer(raw) or []:
            if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                out.add(int(m.time_usec))
    return out


def test_service_killed_vehicle_stays_nominal_and_restart_resumes(cfg, tmp_path):
    """SIGKILL the service mid-run: the vehicle's watchdog returns it to the nominal autopilot
    and it stays stable; a restarted service picks the vehicle up and corrects again."""

    async def scenario() -> tuple[np.ndarray, ...]:
        vehicle, port = await _vehicle(tmp_path, "--lockstep-timeout-ms", "2")
        try:
            async with MavClient(("127.0.0.1", port)) as cli:
                await cli.connect()
                await cli.set_param("SIM_DURATION", 20.0)
                await cli.set_param("FLT2_TYPE", 1.0)
                await cli.set_param("FLT2_OFFSET", 0.5)
                await cli.set_param("FLT2_START", 1.0)
                await cli.set_param("FLT2_STOP", 20.0)
                from pymavlink.dialects.v20 import common as m2
                await cli.command_long(m2.MAV_CMD_INJECT_FAILURE, m2.FAILURE_UNIT_SYSTEM_SERVO,
                                       m2.FAILURE_TYPE_WRONG, 2)
                svc, _ = await _service(tmp_path, [port], "svc1")
                await cli.set_param("SIM_RUN", 1.0)
                await _wait_sample_time(cli, 4.0, 60.0)
                svc.kill()
                await svc.wait()
                t_killed = await _wait_sample_time(cli, 0.0, 5.0)
                # Every sample before t_launch was stepped before the second service existed.
                t_launch = await _wait_sample_time(cli, t_killed + 3.0, 60.0)
                svc2, _ = await _service(tmp_path, [port], "svc2")
                t_restart = await _wait_sample_time(cli, 0.0, 5.0)
                await asyncio.wait_for(vehicle.wait(), 120.0)
                await stop_process(svc2)
        finally:
            await stop_process(vehicle)
        t, y, _u, u_applied = read_vehicle_tlog(tmp_path / "vehicle1.tlog")
        return t, y, u_applied, np.array([t_launch, t_restart])

    t, y, u_applied, (t_launch, t_restart) = asyncio.run(scenario())
    assert t[-1] == pytest.approx(20.0)
    # With a 2 ms lockstep timeout, a service stalled by a loaded host leaves some samples
    # unanswered (the vehicle steps on, and its watchdog trips after 20 ms). Compensation is
    # judged on the samples that had their correction and the five before them, so the
    # verdict does not depend on the host's load.
    answered = answered_sample_times(tmp_path / "vehicle1.tlog")
    k_us = np.round(t * 1e6).astype(np.int64)
    fed = np.array([all(int(k - j * 4000) in answered for j in range(6)) for k in k_us])
    # At least 0.2 s of fed samples on each side to judge (a second is there on an idle host).
    # The kill and the relaunch are placed from the vehicle's own log, not from when the test
    # client happened to read a frame: the last correction of the first service, and the
    # last sample stepped before the second one was started.
    svc1_last = max(k for k in answered if k < t_launch * 1e6) * 1e-6
    before = (t > 3.0) & (t <= svc1_last) & fed
    assert before.sum() >= 50
    # Compensating: u_add within 0.1 of -0.5 on at least 90 % of the judged samples (a stall
    # of the service beyond its telemetry timeout resets its observer, whose warm-up sends
    # zeros that the vehicle applies; that is the loaded host, not the loop).
    assert np.mean(np.abs(u_applied[before, 1] + 0.5) < 0.1) >= 0.9   # before the kill
    orphan = (t > svc1_last + 0.1) & (t < t_launch)
    assert orphan.sum() > 250                                  # ran on without a service
    assert np.all(u_applied[orphan] == 0.0)                    # watchdog: nominal autopilot
    assert np.all(np.isfinite(y)) and np.abs(y).max() < 10.0   # and stable
    after = (t > t_restart + 4.0) & fed
    assert after.sum() >= 50
    assert np.mean(np.abs(u_applied[after, 1] + 0.5) < 0.1) >= 0.9    # the new service too
    assert np.median(np.abs(u_applied[after, 1] + 0.5)) < 0.05


def test_two_vehicles_have_independent_observers_and_alarms(cfg, tmp_path):
    """One service, two vehicles (sysid 1 and 2); a fault on vehicle 1 alarms vehicle 1 only."""

    async def scenario() -> list[dict]:
        v1, p1 = await _vehicle(tmp_path, sysid=1)
        v2, p2 = await _vehicle(tmp_path, sysid=2)
        try:
            svc, _ = await _service(tmp_path, [p1, p2])
            try:
                from pymavlink.dialects.v20 import common as m2
                async with MavClient(("127.0.0.1", p1), target_system=1) as c1, \
                        MavClient(("127.0.0.1", p2), target_system=2) as c2:
                    await c1.connect()
                    await c2.connect()
                    for c in (c1, c2):
                        await c.set_param("SIM_DURATION", 6.0)
                    # Onset after the service's 2 s warm-up, during which alarms are held.
                    for name, v in (("FLT1_TYPE", 1), ("FLT1_OFFSET", 0.8), ("FLT1_START", 3.0),
                                    ("FLT1_STOP", 6.0)):
                        await c1.set_param(name, v)
                    await c1.command_long(m2.MAV_CMD_INJECT_FAILURE,
                                          m2.FAILURE_UNIT_SYSTEM_SERVO, m2.FAILURE_TYPE_WRONG, 1)
                    await c1.set_param("SIM_RUN", 1.0)
                    await c2.set_param("SIM_RUN", 1.0)
                    await asyncio.wait_for(asyncio.gather(v1.wait(), v2.wait()), 120.0)
            finally:
                await stop_process(svc)
        finally:
            await stop_process(v1)
            await stop_process(v2)
        return [json.loads(line) for line in
                (tmp_path / "svc_alarms.jsonl").read_text().splitlines()]

    alarms = asyncio.run(scenario())
    faults = [a for a in alarms if a["kind"] == "fault"]
    assert {a["vehicle"] for a in faults} == {"vehicle1"}
    assert faults[0]["event"] == "raise" and 3.0 < faults[0]["t_s"] < 3.2
    t1, y1, _, ua1 = read_vehicle_tlog(tmp_path / "vehicle1.tlog", sysid=1)
    t2, y2, _, ua2 = read_vehicle_tlog(tmp_path / "vehicle2.tlog", sysid=2)
    assert len(t1) == len(t2) == 6 * 250 + 1
    assert np.abs(ua1[t1 > 5.0, 0] + 0.8).max() < 0.1   # vehicle 1 is compensated
    assert np.abs(ua2).max() < 0.05                     # vehicle 2 sees no fault
