"""The live loop on a bad link (RELIABILITY.md requirements 2 and 5), in REAL-TIME mode.

Two real processes, ``sim-vehicle`` (no ``--lockstep``: it runs against the wall clock) and
``gcs-service run``, talk MAVLink 2 over UDP on 127.0.0.1. Both apply the seeded ``--netem``
shim (``ftc_common/netem.py``) to everything they send: 10 % loss and a one-way delay of
20 +/- 10 ms, hence reordering (the jitter spans five telemetry intervals of 4 ms).

Scenario (12 s of simulated time, the same for the lossy and the lossless run):

* a bias of 0.5 on delta_l (FLT2_*) from t = 4 s, armed by PARAM_SET + MAV_CMD_INJECT_FAILURE;
* 0 <= t < ~2 s: SIM_WDOG_MS at its default, 5 T = 20 ms. A 20 +/- 10 ms one-way delay makes
  every round trip at least 20 ms plus processing, so on the lossy link every correction is
  stale: the vehicle drops them all and flies its nominal autopilot;
* at t ~ 2 s SIM_WDOG_MS is raised to 150 ms by PARAM_SET: a round trip of at most 60 ms plus
  processing is then fresh, and the service's corrections take effect.

The vehicle's .tlog holds every sample it sent and every frame it received, in processing
order; its STATUSTEXT drop reports carry the guard's counters. The service's status on Zenoh
carries its channel counters (gaps bridged, out-of-order samples rejected, resets).

The lossless run these used to be compared with, and the comparisons themselves, are in
``tests/unit/test_lossy_link.py``: the same scenario with the sans-I/O vehicle and protocol on
a simulated clock, through the same seeded ``Netem``, lossless and lossy, where every count is
exact. Here the lossy run's RMS error is held against that in-memory lossless run. The test
that the service sends only to configured peers is in-memory too
(``tests/unit/test_protocol.py::test_a_stranger_gets_nothing_and_the_vehicle_its_answers``,
with the link's peer policy in ``tests/integration/test_udp.py``).
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from ftc_common.config import load_vehicle_config
from ftc_common.model.discrete import reference
from ftc_common.mavlink.tlog import read_tlog
from gcs_service.runs.live import start_process, stop_process, read_vehicle_tlog, service_command, vehicle_command
from gcs_service.runs.mavclient import InjectionError, MavClient
from gcs_service.bus.zenoh_config import ZenohConfig
from link_sim import (AGE_MAX_MS, DURATION_S, FAULT, LOSSY,  # the scenario, defined once
                      SERVICE_SEED, VEHICLE_SEED, WDOG_AT_S, WDOG_MS, longest_gap_s, run_link)

STALL_S = 0.1
"""No accepted correction for this long is a host stall; the link alone makes under 50 ms."""

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
CFG = load_vehicle_config(CONFIG)
R = reference(CFG.plant, CFG.scenario.u_ref)



async def retry(call: Callable[[], Awaitable[Any]], tries: int = 5) -> Any:
    """MavClient already resends 3 times; on a 10 % lossy link give it a few more rounds."""
    for i in range(tries):
        try:
            return await call()
        except InjectionError:
            if i == tries - 1:
                raise
    return None


class StatusSubscriber:
    """A zenoh peer connected to the service, keeping the last ftc.status/1 document."""

    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        # A loopback-only peer that connects to the given endpoints and listens nowhere.
        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self.last: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._changed = threading.Event()
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("ftc/*/status", self._on)

    def _on(self, sample: Any) -> None:
        with self._lock:
            self.last = json.loads(sample.payload.to_bytes())
            self._changed.set()

    async def wait_for(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float
                       ) -> dict[str, Any] | None:
        """The first status document (the current one included) for which ``pred`` holds."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                doc, self._changed = self.last, threading.Event()
            if doc is not None and pred(doc):
                return dict(doc)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            changed = self._changed
            await asyncio.get_running_loop().run_in_executor(None, changed.wait, remaining)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@dataclass
class Run:
    t: np.ndarray
    y: np.ndarray
    u_applied: np.ndarray
    drop_reports: list[tuple[int, dict[str, int]]]
    """(time_usec of the newest sample sent before it, counts) for every drop report sent."""
    wdog_set_at_us: int
    corrections: int
    reordered: int
    """Corrections received whose time_usec is not newer than one received before them."""
    replicated: dict[str, int]
    """The guard's order and staleness rules replayed on the tlog (see replay_guard)."""
    status: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)

    def rms(self, t0: float, t1: float) -> float:
        sel = (self.t >= t0) & (self.t <= t1)
        return float(np.sqrt(np.mean((R[None] - self.y[sel]) ** 2)))

    @property
    def final_drops(self) -> dict[str, int]:
        return self.drop_reports[-1][1] if self.drop_reports else {}


@dataclass
class GuardReplay:
    """What :func:`replay_guard` reads off a vehicle tlog."""

    corrections: int
    reordered: int
    wdog_at_us: int
    """The newest sample time sent when SIM_WDOG_MS was first set (-1: never)."""
    counts: dict[str, int]
    """Drops by reason over the whole run."""
    before_wdog: dict[str, int]
    """Corrections received before SIM_WDOG_MS was set: received, stale, accepted."""
    reports: list[tuple[int, dict[str, int]]]
    accepted_at_us: list[int] = field(default_factory=list)
    """The vehicle's simulated time at which each accepted correction was judged."""
    max_age_ms: float = -1.0
    """The largest age of the correction in force the vehicle reported (ACTUATOR_CONTROL_TARGET
    controls[4]) after SIM_WDOG_MS was set; -1: none in force."""

    def longest_gap_s(self, t0_s: float, t1_s: float) -> float:
        """The longest stretch of simulated time in [t0_s, t1_s] with no accepted correction."""
        return longest_gap_s([a * 1e-6 for a in self.accepted_at_us], t0_s, t1_s)


def _frames(tlog: Path) -> Iterator[tuple[int, Any]]:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    for t_us, raw in read_tlog(tlog):
        for m in mav.parse_buffer(raw) or []:
            yield t_us, m


def replay_guard(tlog: Path) -> GuardReplay:
    """Replay sim_vehicle/safety.py's order and staleness rules on the vehicle's tlog.

    The tlog is in processing order, and each record carries the wall-clock time at which it
    was sent or received. The vehicle's simulated clock in real time is that wall clock less a
    fixed anchor (the vehicle is never early, only late), so the anchor is the smallest
    difference between a sample's send time and its sample time, and the simulated time at
    which a correction was judged is its receipt time less the anchor, or the newest sample
    sent if that is later. This holds whether or not the vehicle ran late, so the replay does
    not depend on the host's load. (A vehicle more than 1 s behind re-anchors; it logs that,
    and the tests check that it did not happen.)
    """
    frames = list(_frames(tlog))
    anchor_us = min((t_us - int(m.time_usec) for t_us, m in frames
                     if m.get_type() == "ACTUATOR_CONTROL_TARGET" and m.get_srcSystem() == 1),
                    default=0)
    newest_sent = 0
    timeout_us = 20_000
    wdog_at = -1
    last_accepted = -1
    run_max = -1
    n = reordered = 0
    counts = {"out_of_order": 0, "stale": 0}
    before = {"received": 0, "stale": 0, "accepted": 0}
    reports: list[tuple[int, dict[str, int]]] = []
    accepted_at: list[int] = []
    max_age = -1.0
    for t_us, m in frames:
        kind, src = m.get_type(), m.get_srcSystem()
        if kind == "ACTUATOR_CONTROL_TARGET" and src == 1:
            newest_sent = int(m.time_usec)
            if wdog_at >= 0 and m.controls[4] == m.controls[4]:      # NaN: none reported
                max_age = max(max_age, float(m.controls[4]))
        elif kind == "PARAM_SET" and m.param_id == "SIM_WDOG_MS" and wdog_at < 0:
            # The first one changes the watchdog; a retry (its echo lost on the lossy link,
            # or late on a loaded host) arrives later and changes nothing.
            timeout_us = int(round(m.param_value * 1000))
            wdog_at = newest_sent
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            n += 1
            t = int(m.time_usec)
            reordered += t <= run_max
            run_max = max(run_max, t)
            now_us = max(newest_sent, t_us - anchor_us)
            early = wdog_at < 0
            before["received"] += early
            if t <= last_accepted:
                counts["out_of_order"] += 1
            elif now_us - t > timeout_us:
                counts["stale"] += 1
                before["stale"] += early
            else:
                last_accepted = t
                accepted_at.append(now_us)
                before["accepted"] += early
        elif kind == "STATUSTEXT" and src == 1 and m.text.startswith("drops:"):
            reports.append((newest_sent, {k: int(v) for k, v in
                                          (item.split("=") for item in m.text.split()[1:])}))
    return GuardReplay(n, reordered, wdog_at, counts, before, reports, accepted_at, max_age)


async def run_realtime(tmp: Path, vehicle_netem: str | None, service_netem: str | None) -> Run:
    tmp.mkdir(parents=True, exist_ok=True)
    veh_cmd = vehicle_command(CONFIG, SYNTH, "--tlog", str(tmp / "vehicle.tlog"))
    if vehicle_netem:
        veh_cmd += ["--netem", vehicle_netem]
    vehicle, vinfo = await start_process(veh_cmd, tmp / "vehicle.log", 30.0)
    port = int(vinfo["port"])
    svc_cmd = service_command(CONFIG, SYNTH, [port], "--gamma", "10",
                              "--zenoh-listen", "tcp/127.0.0.1:0", "--zenoh-adminspace",
                              "--alarm-log", str(tmp / "alarms.jsonl"))
    if service_netem:
        svc_cmd += ["--netem", service_netem]
    service = None
    sub = None
    status: dict[str, Any] = {}
    try:
        async with MavClient(("127.0.0.1", port)) as cli:
            await cli.connect()
            axis, value, t0 = FAULT
            p = f"FLT{axis + 1}_"
            for name, v in (("SIM_DURATION", DURATION_S), (p + "TYPE", 1.0), (p + "OFFSET", value),
                            (p + "START", t0), (p + "STOP", -1.0)):
                await retry(lambda: cli.set_param(name, v))
            await retry(lambda: cli.command_long(mavlink2.MAV_CMD_INJECT_FAILURE,
                                                 mavlink2.FAILURE_UNIT_SYSTEM_SERVO,
                                                 mavlink2.FAILURE_TYPE_WRONG, axis + 1))
            service, sinfo = await start_process(svc_cmd, tmp / "service.log", 60.0)
            sub = StatusSubscriber(sinfo["zenoh"])
            # The vehicle learns the service from its first heartbeat; samples sent before that
            # reach only this client. The first WDOG_AT_S seconds are judged from the tlog, by
            # what was actually received, so the start needs no synchronisation.
            await retry(lambda: cli.set_param("SIM_RUN", 1.0))

            async def reach(t_s: float, timeout_s: float) -> None:
                f = await cli.wait_for(lambda f: f.name == "ACTUATOR_CONTROL_TARGET"
                                       and f.msg.time_usec >= t_s * 1e6, timeout_s)
                assert f is not None, f"vehicle did not reach t = {t_s} s"

            await reach(WDOG_AT_S, 15.0)
            # Phase 1 must hold corrections to judge, however slowly the service came up on a
            # loaded host: its status must show half a second of answers (~1 s at 250 Hz by
            # t = 2 s on an idle host, so this normally waits for nothing).
            answering = await sub.wait_for(lambda st: st.get("corrections", 0) >= 125, 30.0)
            assert answering is not None, "the service never answered 125 samples"
            await retry(lambda: cli.set_param("SIM_WDOG_MS", WDOG_MS))
            await reach(DURATION_S - 0.2, DURATION_S + 15.0)
            # Wait for a 1 Hz status that covers the whole run (the service's last sample).
            near_end = await sub.wait_for(lambda st: st.get("t_s", 0.0) >= DURATION_S - 0.2, 10.0)
            assert near_end is not None, "no status from the service on Zenoh near the end"
            # The vehicle sends nothing after its last sample, so the next status is final.
            status = await sub.wait_for(lambda st: st["uptime_s"] > near_end["uptime_s"] + 0.5, 10.0)
            assert status is not None, "no final status from the service on Zenoh"
            await stop_process(service)
            service = None
            # The vehicle checks its drop counters on each 1 Hz tick, right after its heartbeat:
            # three heartbeats after the service stopped, a tick has run after the last correction.
            for _ in range(3):
                beat = await cli.wait_for(lambda f: f.name == "HEARTBEAT" and f.sys_id == 1, 5.0)
                assert beat is not None, "the vehicle stopped sending heartbeats"
    finally:
        if sub is not None:
            sub.close()
        if service is not None:
            await stop_process(service)
        await stop_process(vehicle)
    t, y, _u_mean, u_applied = read_vehicle_tlog(tmp / "vehicle.tlog")
    g = replay_guard(tmp / "vehicle.tlog")
    alarms = [json.loads(line) for line in (tmp / "alarms.jsonl").read_text().splitlines()]
    return Run(t=t, y=y, u_applied=u_applied, drop_reports=g.reports, wdog_set_at_us=g.wdog_at_us,
               corrections=g.corrections, reordered=g.reordered, replicated=g.counts,
               status=status, extra={"alarms": alarms, "before_wdog": g.before_wdog,
                                     "vehicle_log": (tmp / "vehicle.log").read_text(),
                                     "stall_s": g.longest_gap_s(FAULT[2], FAULT[2] + 2.0),
                                     "max_age_ms": g.max_age_ms})


def host_shaped(run: Run) -> str | None:
    """Why a real-time run was shaped by the host rather than the link, or None."""
    if run.extra["stall_s"] >= STALL_S:
        return f"no accepted correction for {run.extra['stall_s']:.3f} s after the onset"
    if run.extra["max_age_ms"] > AGE_MAX_MS:
        return f"a correction in force {run.extra['max_age_ms']:.0f} ms old"
    return None

@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    """The lossy run, once more (at most twice) if the host stalled the loop at the fault's onset.

    The seeded link loses 10 % of frames and delays each by at most 30 ms, so the longest
    stretch without an accepted correction it makes is a few lost frames in a row: 37 ms in the
    two seconds after the onset on this seeded link in memory, held under 50 ms by
    ``tests/unit/test_lossy_link.py`` (30 to 41 ms on 13 other seed pairs). A stretch of
    STALL_S or more there is the host (a process not scheduled), not the link, and the
    compensation verdicts below would measure it; so is a correction in force older than
    AGE_MAX_MS anywhere after the watchdog is raised (a host that held a process back before
    the onset left the loop displaced there: two such runs of one CI invocation had
    corrections at the ±3 limit). Such a run is reported and repeated; every verdict is then
    passed on a run the link alone shaped, and fails if none was."""
    tmp = tmp_path_factory.mktemp("loss")
    for attempt in range(3):
        lossy = asyncio.run(run_realtime(tmp / f"lossy{attempt}", f"{LOSSY},seed={VEHICLE_SEED}",
                                         f"{LOSSY},seed={SERVICE_SEED}"))
        why = host_shaped(lossy)
        if why is None:
            break
        print(f"lossy run {attempt}: {why} (the host, not the link); repeating")
    return {"lossy": lossy}


def test_no_host_stall_at_the_onset(runs: dict[str, Run]) -> None:
    assert runs["lossy"].extra["stall_s"] < STALL_S, runs["lossy"].extra["stall_s"]
    assert host_shaped(runs["lossy"]) is None, host_shaped(runs["lossy"])


def test_the_whole_scenario_ran_in_real_time(runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        # The tlog records a sample when it is sent, whatever netem does to it afterwards.
        assert len(run.t) == round(DURATION_S * 250) + 1, name
        assert run.t[-1] == pytest.approx(DURATION_S)
        # Raised after t = 2 s, and before the fault's onset, which phase 2 compensates.
        assert 1.9 <= run.wdog_set_at_us * 1e-6 < FAULT[2], name
        assert "re-anchored" not in run.extra["vehicle_log"], name    # replay_guard's premise


def test_loop_stays_stable_and_bounded_under_loss(runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        assert np.all(np.isfinite(run.y)) and np.all(np.isfinite(run.u_applied)), name
        assert np.abs(run.y).max() < 10.0, name
        assert np.abs(run.u_applied).max() <= 3.0, name          # UADD_LIM_C/L


def test_compensation_survives_loss(runs: dict[str, Run]) -> None:
    """u_add applied on delta_l approaches -f = -0.5.

    Tolerance: 2 s after the onset, |u_add + 0.5| <= 0.025 on average and <= 0.05 at worst
    (5 % and 10 % of the fault). The lossless run itself is ~0.006 / ~0.013 off, because the
    correction also answers the disturbance (0.1 sin 1.3 t + 0.05 sin 5.1 t) through the
    observer; under loss a correction is ~40 ms old and refreshed every ~12 ms on average
    (about a third of the samples end in an accepted correction), which at 5.1 rad/s adds a
    phase lag of ~0.2 rad on a 0.05 component, i.e. ~0.01.

    Here the worst single value is not held to a bound, only the 99th percentile (<= 0.05):
    above a zero delay the service's state predictor adds to the fault estimate the
    correction of the displacement a late correction left (docs/mathematics.md), so single
    values leave -f by design when the host delays a correction, and how far depends on the
    host's load (0.115 seen on a loaded CI host). On the same link without host stalls, in
    memory and deterministic, ``tests/unit/test_lossy_link.py`` holds the worst to 0.05.
    """
    for name, run in runs.items():
        sel = run.t >= FAULT[2] + 2.0
        err = np.abs(run.u_applied[sel, FAULT[0]] + FAULT[1])
        p99 = float(np.percentile(err, 99))
        assert err.mean() <= 0.025 and p99 <= 0.05, (name, err.mean(), p99, err.max())
        assert np.abs(run.u_applied[sel, 1 - FAULT[0]]).max() < 0.05, name


def test_rms_error_in_the_fault_window_is_within_a_factor_of_the_lossless_run(
        runs: dict[str, Run], cfg: Any, synth: Any) -> None:
    """Factor 4: measured 1.28 here on an idle host (1.64 with ``--no-predictor``), but 2.59
    once in a CI run, where host stalls delayed corrections beyond what the link does; a
    verdict of this real-time test must not hang on the host's load, and without
    compensation the ratio is about 40, so 4 still tells compensation from none
    (bench/bench_loss.py gives the paper scenario's figures; ``tests/unit/test_lossy_link.py``
    checks the same link deterministically, in memory). The excess comes from the onset
    transient: the first corrections after t = 4 s reach the vehicle ~40 ms later and a third
    as often, so the fault acts uncompensated a little longer.

    The lossless reference is the in-memory run of the same scenario
    (``tests/unit/test_lossy_link.py``): on an idle loopback a correction reaches the vehicle
    within the sample interval it answers, which is what that run models."""
    lossless = run_link(cfg, synth, None, None)
    rms = lambda run, t0: float(np.sqrt(np.mean((R[None] - run.y[run.t >= t0]) ** 2)))
    lossy = runs["lossy"].rms(FAULT[2], DURATION_S)
    assert lossy <= 4.0 * rms(lossless, FAULT[2]), (lossy, rms(lossless, FAULT[2]))
    # And with the fault compensated, the late window is as good as without loss (+50 %).
    assert runs["lossy"].rms(8.0, DURATION_S) <= 1.5 * rms(lossless, 8.0)


def test_vehicle_drops_out_of_order_and_stale_corrections(runs: dict[str, Run]) -> None:
    run = runs["lossy"]
    drops = run.final_drops
    assert drops.get("out_of_order", 0) > 0 and drops.get("stale", 0) > 0, drops
    assert set(drops) <= {"out_of_order", "stale"}, drops          # nothing else went wrong
    # Reordering on the wire is visible in the tlog; an out-of-order drop needs one.
    assert run.reordered > 0
    assert drops["out_of_order"] <= run.reordered
    # The guard's rules replayed on the tlog, with the vehicle's clock read off it, give the
    # vehicle's own counts, loaded host or not (measured: equal). The tolerance covers ages
    # within the clock estimate's error (the smallest send latency, tens of microseconds) of
    # the timeout.
    tol = max(3, int(0.005 * run.corrections))
    for reason in ("out_of_order", "stale"):
        assert abs(run.replicated[reason] - drops[reason]) <= tol, (reason, run.replicated, drops)
    # Loss: about 10 % of the corrections sent never arrived (the service answers every sample
    # it accepts; it accepts fewer than it receives, see test_service_bridges_gaps...).
    answered = run.status["corrections"]
    assert 0.8 * answered <= run.corrections <= 0.97 * answered, (run.corrections, answered)


def test_default_watchdog_rejects_a_40_ms_round_trip(runs: dict[str, Run]) -> None:
    """Before SIM_WDOG_MS is raised, every correction on the lossy link is stale (a round trip
    is >= 20 ms + processing, the default timeout is 20 ms): none is applied and the vehicle
    flies on its nominal autopilot, stably.

    Judged on what the vehicle received before the change (the tlog), not on its 1 Hz drop
    reports, whose phase against the scenario depends on how fast the processes started."""
    run = runs["lossy"]
    phase1 = (run.t > 0.05) & (run.t < run.wdog_set_at_us * 1e-6)
    assert phase1.sum() > 400
    assert np.all(run.u_applied[phase1] == 0.0)
    before = run.extra["before_wdog"]
    assert before["received"] >= 50, before          # corrections did arrive ...
    assert before["accepted"] == 0, before           # ... and none was fresh
    assert before["stale"] >= 0.9 * before["received"], before


def test_service_bridges_gaps_and_rejects_reordered_telemetry(runs: dict[str, Run]) -> None:
    st = runs["lossy"].status
    assert st["gaps_bridged"] > 50, st                        # lost samples bridged ...
    assert st["resets"] <= 2, st                              # ... not re-initialised
    assert st["rejected"]["out_of_order"] > 50, st            # overtaken samples dropped
    assert st["rejected"]["non_finite_or_range"] == 0


def test_loss_raises_no_false_link_alarm_and_the_fault_is_still_detected(
        runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        # The telemetry watch's alarms; those of the delay watch (reason "delay_near_watchdog":
        # before SIM_WDOG_MS is raised every correction on the lossy link is stale, and the
        # service says so) are true alarms about the watchdog, not about lost telemetry.
        alarms = [(a["event"], a["kind"], a["t_s"]) for a in run.extra["alarms"]
                  if a.get("reason") is None]
        link = [a for a in alarms if a[1] == "link"]
        # The only link alarm is the end of the scenario (telemetry stops at t = 12 s).
        assert [(e, k) for e, k, _ in link] == [("raise", "link")], (name, alarms)
        # It carries the time of the last sample received: on the lossy link the last few
        # samples may be among the 10 % lost.
        lost_tail_s = 0.05
        assert DURATION_S - lost_tail_s - 1e-9 <= link[0][2] <= DURATION_S + 1e-9, (name, link)
        fault = [a for a in alarms if a[1] == "fault"]
        assert fault and fault[0][0] == "raise", (name, alarms)
        assert FAULT[2] < fault[0][2] < FAULT[2] + 0.2, (name, alarms)
