"""The Zenoh contract, checked on a live run: every document the service publishes or answers
validates against its shipped JSON Schema, declares no field the schema does not, and names a
unit for every numeric field; the monitor, reading the same run, fills every column; operator
requests are answered, logged and published; a restarted service answers the wildcard history
and confirms the link alarm its predecessor left raised.

Real processes (a lockstep vehicle, the service) on 127.0.0.1 with ports the OS picks; the
service's Zenoh listener is on port 0 with the admin space asked for, to learn the port.
Synchronisation is on process output, MAVLink replies and Zenoh messages, each with a timeout.
"""

from __future__ import annotations

import asyncio
import io
import json
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from pymavlink.dialects.v20 import common as m2
from rich.console import Console

from gcs_service.bus.contract import SCHEMAS, missing_units, undeclared_fields, validate
from gcs_service.bus.monitor import MonitorState, run_monitor
from gcs_service.bus.zenoh_config import ZenohConfig
from gcs_service.bus.zenoh_bus import wait_for_queryable
from gcs_service.runs.live import service_command, start_process, stop_process, vehicle_command
from gcs_service.runs.mavclient import MavClient

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
TIMEOUT_S = 20.0


class Tap:
    """A Zenoh peer connected to the service, keeping every document it sees on ``ftc/**``."""

    def __init__(self, endpoints: list[str]) -> None:
        cfg = ZenohConfig(listen=(), connect=tuple(endpoints))
        self.session = zenoh.open(cfg.to_zenoh_config())
        self.docs: list[tuple[str, str, Any]] = []
        self._cond = threading.Condition()
        self.sub = self.session.declare_subscriber("ftc/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.docs.append((str(sample.key_expr), str(sample.encoding),
                              json.loads(sample.payload.to_bytes())))
            self._cond.notify_all()

    def wait_for(self, test: Callable[[str, Any], bool]) -> Any:
        with self._cond:
            found: list[Any] = []

            def seen() -> bool:
                found[:] = [d for k, _, d in self.docs if test(k, d)]
                return bool(found)

            assert self._cond.wait_for(seen, TIMEOUT_S), [k for k, _, _ in self.docs[-5:]]
            return found[0]

    def ask(self, selector: str) -> list[tuple[bool, str, Any]]:
        # A tap that has just connected learns of the service's queryables a moment later.
        assert wait_for_queryable(self.session, selector, TIMEOUT_S)
        out = []
        for reply in self.session.get(selector, timeout=TIMEOUT_S):
            sample = reply.ok if reply.ok is not None else reply.err
            out.append((reply.ok is not None, str(sample.encoding),
                        json.loads(sample.payload.to_bytes())))
        return out

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def check(doc: Any, encoding: str = "application/json") -> str:
    """The contract for one document; its schema."""
    assert encoding == "application/json"
    validate(doc)
    assert undeclared_fields(doc) == [], (doc["schema"], undeclared_fields(doc))
    assert missing_units(doc) == [], (doc["schema"], missing_units(doc))
    return str(doc["schema"])


def test_every_document_of_a_live_run_keeps_the_contract(tmp_path: Path) -> None:
    log_path = tmp_path / "alarms.jsonl"

    async def service() -> tuple[Any, dict[str, Any]]:
        cmd = service_command(CONFIG, SYNTH, [vport], "--zenoh-listen", "tcp/127.0.0.1:0",
                              "--zenoh-adminspace", "--alarm-log", str(log_path),
                              "--gamma", "10")
        return await start_process(cmd, tmp_path / "service.log", 60.0)

    async def scenario() -> dict[str, Any]:
        nonlocal vport
        veh, vinfo = await start_process(vehicle_command(CONFIG, SYNTH, "--lockstep",
                                                         "--exit-at-end"),
                                         tmp_path / "vehicle.log", 30.0)
        vport = int(vinfo["port"])
        svc, sinfo = await service()
        tap = Tap(sinfo["zenoh"])
        keys: queue.Queue[str] = queue.Queue()
        states: list[MonitorState] = []
        subscribed = threading.Event()

        def on_state(state: MonitorState) -> None:
            states.append(state)
            if state.services:
                subscribed.set()
        monitor_cfg = ZenohConfig(listen=(), connect=tuple(sinfo["zenoh"]))
        monitor = threading.Thread(target=run_monitor, args=(monitor_cfg,), kwargs={
            "duration_s": 4 * TIMEOUT_S, "console": Console(file=io.StringIO(), width=240),
            "keys": keys, "on_state": on_state}, daemon=True)
        monitor.start()
        # The monitor has subscribed once it has the service's liveliness token (its history
        # comes after its subscribers are declared): only then may the run start, or a fast
        # lockstep run can end before the monitor sees any residual.
        assert await asyncio.to_thread(subscribed.wait, TIMEOUT_S), "the monitor never connected"
        answers: dict[str, list[tuple[bool, str, Any]]] = {}
        try:
            # Before the vehicle is heard from: a certified Gamma waits for its first sample,
            # another is refused.
            answers["gamma 1"] = tap.ask("ftc/vehicle1/control/gamma?value=1")
            answers["gamma 5"] = tap.ask("ftc/vehicle1/control/gamma?value=5,5")
            async with MavClient(("127.0.0.1", vport)) as cli:
                await cli.connect()
                await cli.set_param("SIM_DURATION", 4.0)
                for name, value in (("FLT2_TYPE", 1.0), ("FLT2_OFFSET", 0.5),
                                    ("FLT2_START", 2.5), ("FLT2_STOP", 10.0)):
                    await cli.set_param(name, value)
                await cli.command_long(m2.MAV_CMD_INJECT_FAILURE, m2.FAILURE_UNIT_SYSTEM_SERVO,
                                       m2.FAILURE_TYPE_WRONG, 2)
                await cli.set_param("SIM_RUN", 1.0)
                await asyncio.wait_for(veh.wait(), 60.0)
            # The vehicle has ended: its link alarm is raised and stays so.
            await asyncio.to_thread(tap.wait_for, lambda k, d: k == "ftc/vehicle1/alarm"
                                    and d["kind"] == "link" and d["event"] == "raise")
            answers["ack link"] = tap.ask("ftc/vehicle1/control/ack?kind=link")
            answers["ftc off"] = tap.ask("ftc/vehicle1/control/ftc?enabled=false")
            answers["gains"] = tap.ask("ftc/vehicle1/gains")
            answers["history"] = tap.ask("ftc/*/alarm/history")
            await asyncio.to_thread(tap.wait_for, lambda k, d: k == "ftc/vehicle1/status"
                                    and d["ftc_enabled"] is False
                                    and d["acknowledged"] == ["link"])
            await asyncio.to_thread(tap.wait_for, lambda k, d: k.endswith("/operator")
                                    and d["action"] == "ftc")
            keys.put("q")
            await asyncio.to_thread(monitor.join, TIMEOUT_S)
            docs = list(tap.docs)
            logged = [json.loads(line) for line in log_path.read_text().splitlines()]
            # A crash with the link alarm raised; the restarted service, before any vehicle
            # publishes, answers the wildcard history and has confirmed that alarm.
            svc.kill()
            await svc.wait()
            tap.close()
            svc, sinfo = await service()
            tap = Tap(sinfo["zenoh"])
            answers["history after restart"] = tap.ask("ftc/*/alarm/history")
        finally:
            tap.close()
            await stop_process(svc)
            await stop_process(veh)
        return {"docs": docs, "answers": answers, "states": states, "logged": logged}

    vport = 0
    run = asyncio.run(scenario())
    docs, answers, states, logged = run["docs"], run["answers"], run["states"], run["logged"]

    # Every published document keeps the contract; every kind was seen.
    kinds = {check(doc, encoding) for _, encoding, doc in docs}
    assert kinds == {"ftc.alarm/1", "ftc.u_add/1", "ftc.residual/1", "ftc.status/1",
                     "ftc.operator/1", "ftc.output/1", "ftc.error/1", "ftc.u_applied/1",
                     "ftc.fault/1"}
    replied = [(ok, doc) for replies in answers.values() for ok, encoding, doc in replies
               if check(doc, encoding)]
    assert {d["schema"] for _, d in replied} | kinds == set(SCHEMAS)

    # The sample documents are published for the same samples as u_add, with y and r from
    # one sample and e = r - y; the fault state is the vehicle's: armed at once, active from
    # its onset at 2.5 s.
    by_kind: dict[str, list[Any]] = {}
    for _, _, doc in docs:
        by_kind.setdefault(doc["schema"], []).append(doc)
    t_u = [d["t_s"] for d in by_kind["ftc.u_add/1"]]
    for kind in ("ftc.output/1", "ftc.error/1", "ftc.u_applied/1"):
        assert [d["t_s"] for d in by_kind[kind]] == t_u, kind
    for out, err in zip(by_kind["ftc.output/1"], by_kind["ftc.error/1"]):
        assert err["values"] == [r - y for r, y in zip(out["r"], out["y"])]
    faults = by_kind["ftc.fault/1"]
    assert all(f["kind"] == ["none", "bias", "none"] and f["t0_s"][1] == 2.5 for f in faults)
    assert [f["active"][1] for f in faults] == sorted(f["active"][1] for f in faults)
    assert any(f["active"][1] and f["value"][1] == 0.5 for f in faults)

    # Operator requests: each answered once (an error reply when refused), as published
    # and as logged.
    [(ok, _, pending)] = answers["gamma 1"]
    assert ok and pending["pending"] and pending["gamma"] == [1.0, 1.0]
    [(ok, _, refused)] = answers["gamma 5"]
    assert not ok and "not covered by the certificate of gain set 'synth'" in refused["reason"]
    [(ok, _, acked)] = answers["ack link"]
    assert ok and acked["acknowledged"] == ["link"]
    [(ok, _, off)] = answers["ftc off"]
    assert ok and off["ftc_enabled"] is False and off["gamma"] == [1.0, 1.0]
    operator = [d for _, _, d in docs if d["schema"] == "ftc.operator/1"]
    assert operator == [pending, refused, acked, off]
    assert [d for d in logged if d["schema"] == "ftc.operator/1"] == operator
    status = [d for _, _, d in docs if d["schema"] == "ftc.status/1"]
    assert status[0]["gamma"] == [1.0, 1.0]                 # the pending Gamma was applied

    # The fault was raised and then ended with the link; the alarms are those logged.
    alarms = [d for _, _, d in docs if d["schema"] == "ftc.alarm/1"]
    assert [(a["kind"], a["event"]) for a in alarms] == [("fault", "raise"), ("link", "raise"),
                                                         ("fault", "clear")]
    assert [d for d in logged if d["schema"] == "ftc.alarm/1"] == alarms
    [(_, _, history)] = answers["history"]
    assert history["alarms"] == alarms

    # The monitor read the same run: every column filled.
    v = states[-1].vehicles["vehicle1"]
    assert (v.link, v.alarm, v.acknowledged, v.ftc_enabled, v.gamma) == \
        ("lost", "clear", ("link",), False, (1.0, 1.0))
    assert v.statistic is not None and v.threshold == status[-1]["threshold"] > 0
    assert v.u_channels == ("delta_c", "delta_l") and v.u_units == ("1", "1") and v.u_add
    assert (v.drops, v.service, v.missed_alarms) == (0, "gcs", 0)
    assert v.certified_gamma == ((1.0, 1.0), (10.0, 10.0))
    assert states[-1].rejected == 0 and states[-1].services == frozenset({"gcs"})

    # After the restart: the history answers at once, and the link alarm left raised by the
    # crash is confirmed (the fault had ended), so the alarm stream ends in the true state.
    [(_, _, after)] = answers["history after restart"]
    assert after["vehicle"] == "vehicle1"
    assert after["alarms"][:3] == alarms
    [confirm] = after["alarms"][3:]
    assert (confirm["kind"], confirm["event"], confirm["reason"], confirm["seq"]) == \
        ("link", "raise", "restart", 4)
