"""A hot-standby pair live: one ``sim-vehicle`` and two ``gcs-service run --hot-standby``
processes on one loopback Zenoh network, the owner killed with SIGKILL during a fault window.

Used by ``tests/integration/test_standby_processes.py`` (lockstep, the kill after the owner's
fault alarm) and ``bench/bench_standby.py`` (real time, the kill at a set time, and the same
run without it).

The services are ``gcs-a`` (MAVLink sysid 255, the owner: the lower name) and ``gcs-b``
(sysid 254, its standby, connected to ``gcs-a``'s Zenoh listener); every port is chosen by
the OS. What the vehicle received and sent is read back from its tlog (wall-clock stamps).
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.mavlink.tlog import frame_ids, read_tlog
from gcs_service.runs.live import (
    read_vehicle_tlog,
    service_command,
    start_process,
    stop_process,
    vehicle_command,
)
from gcs_service.runs.mavclient import MavClient

__all__ = ["OWNER", "STANDBY", "StandbyResult", "StandbySpec", "run_standby"]

FloatArray = NDArray[np.float64]

OWNER = ("gcs-a", 255)
STANDBY = ("gcs-b", 254)
_SET_ACTUATOR_CONTROL_TARGET = mav.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
_ACTUATOR_CONTROL_TARGET = mav.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
_STATUSTEXT = mav.MAVLINK_MSG_ID_STATUSTEXT


@dataclass(frozen=True)
class StandbySpec:
    config: str
    gains: str
    out_dir: Path
    realtime: bool = True
    duration_s: float = 12.0
    fault: tuple[int, float, float, float] = (2, 0.5, 4.0, 10.0)
    """Servo instance (1 delta_c, 2 delta_l), bias, start and stop (s, simulated time)."""
    kill_at_s: float | None = 7.0
    """Real time: SIGKILL the owner this long after SIM_RUN (s); None: no kill."""
    kill_after_fault_alarm: bool = False
    """Instead: SIGKILL the owner once its fault alarm is seen on Zenoh."""
    gamma: float = 10.0
    discovery_ms: float = 200.0
    timeout_s: float = 120.0


@dataclass
class StandbyResult:
    t: FloatArray
    """Sample times (s, simulated)."""
    y: FloatArray
    wall_us: FloatArray
    """When the vehicle sent each sample (unix µs)."""
    corrections: list[tuple[int, int, int]]
    """(received at, unix µs; sender sysid; time_usec answered), in arrival order."""
    switches: list[tuple[int, str]]
    """The vehicle's "control: GCS ..." notices: (sent at, unix µs; text)."""
    kill_wall_us: int | None
    docs: list[tuple[int, str, dict[str, Any]]]
    """Every document seen on ``ftc/**``: (received at, unix µs; key; document)."""
    logs: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """Each service's alarm log."""

    def alarms(self) -> list[dict[str, Any]]:
        return [d for _, key, d in self.docs if key.endswith("/alarm")]

    def kill_t_s(self) -> float | None:
        """The simulated time of the last sample sent before the kill."""
        if self.kill_wall_us is None:
            return None
        before = np.flatnonzero(self.wall_us <= self.kill_wall_us)
        return float(self.t[before[-1]]) if before.size else None


class _Tap:
    """A Zenoh peer connected to both services, keeping what it sees on ``ftc/**``."""

    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        from gcs_service.bus.zenoh_config import ZenohConfig

        self.docs: list[tuple[int, str, dict[str, Any]]] = []
        self._cond = threading.Condition()
        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("ftc/**", self._on)

    def _on(self, sample: Any) -> None:
        doc = json.loads(sample.payload.to_bytes())
        with self._cond:
            self.docs.append((time.time_ns() // 1000, str(sample.key_expr), doc))
            self._cond.notify_all()

    def wait_for(self, test: Any, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(test(k, d) for _, k, d in self.docs),
                                       timeout_s)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _service(spec: StandbySpec, vport: int, who: tuple[str, int], *args: str) -> list[str]:
    name, sysid = who
    return service_command(spec.config, spec.gains, [vport], "--hot-standby", "--name", name,
                           "--sysid", str(sysid), "--zenoh-listen", "tcp/127.0.0.1:0",
                           "--zenoh-adminspace", "--alarm-log",
                           str(spec.out_dir / f"alarms-{name}.jsonl"),
                           "--gamma", f"{spec.gamma:g}", "--discovery-ms",
                           f"{spec.discovery_ms:g}", *args)


def _is_fault_raise(key: str, doc: dict[str, Any]) -> bool:
    return key.endswith("/alarm") and doc.get("kind") == "fault" and doc.get("event") == "raise"


def _is_link_raise(key: str, doc: dict[str, Any]) -> bool:
    return key.endswith("/alarm") and doc.get("kind") == "link" and doc.get("event") == "raise"


async def run_standby(spec: StandbySpec) -> StandbyResult:
    """Run the pair once; the processes are stopped on every exit path."""
    out = spec.out_dir
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("*"):
        if stale.suffix in (".tlog", ".jsonl"):
            stale.unlink()
    tlog = out / "vehicle.tlog"
    mode = () if spec.realtime else ("--lockstep",)
    veh, vinfo = await start_process(vehicle_command(spec.config, spec.gains, *mode,
                                                     "--exit-at-end", "--tlog", str(tlog),
                                                     "--tlog-clock", "wall"),
                                     out / "vehicle.log", 30.0)
    procs = [veh]
    tap: _Tap | None = None
    kill_us: int | None = None
    try:
        vport = int(vinfo["port"])
        a, ainfo = await start_process(_service(spec, vport, OWNER), out / "gcs-a.log", 60.0)
        procs.append(a)
        b, binfo = await start_process(_service(spec, vport, STANDBY, "--zenoh-connect",
                                                *ainfo["zenoh"]), out / "gcs-b.log", 60.0)
        procs.append(b)
        tap = _Tap([*ainfo["zenoh"], *binfo["zenoh"]])
        inst, bias, t0, t1 = spec.fault
        async with MavClient(("127.0.0.1", vport)) as cli:
            await cli.connect()
            await cli.set_param("SIM_DURATION", spec.duration_s)
            for name, value in (("TYPE", 1.0), ("OFFSET", bias), ("START", t0), ("STOP", t1)):
                await cli.set_param(f"FLT{inst}_{name}", value)
            await cli.command_long(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_SERVO,
                                   mav.FAILURE_TYPE_WRONG, inst)
            await cli.set_param("SIM_RUN", 1.0)
            started = time.monotonic()
            if spec.kill_after_fault_alarm:
                seen = await asyncio.to_thread(tap.wait_for, _is_fault_raise, spec.timeout_s)
                if not seen:
                    raise TimeoutError("the owner raised no fault alarm")
            elif spec.kill_at_s is not None:
                await asyncio.sleep(max(0.0, started + spec.kill_at_s - time.monotonic()))
            if spec.kill_after_fault_alarm or spec.kill_at_s is not None:
                kill_us = time.time_ns() // 1000
                a.kill()                                          # SIGKILL: no goodbye
                await a.wait()
            await asyncio.wait_for(veh.wait(), spec.timeout_s)
        # The end of the run: the surviving service raises the link alarm.
        end_s = spec.duration_s - 0.5

        def ended(key: str, doc: dict[str, Any]) -> bool:
            return _is_link_raise(key, doc) and doc.get("t_s", 0.0) >= end_s

        await asyncio.to_thread(tap.wait_for, ended, 10.0)
        await asyncio.to_thread(tap.wait_for, lambda key, doc: key.endswith("/status")
                                and doc.get("link_up") is False, 10.0)
    finally:
        if tap is not None:
            tap.close()
        for p in reversed(procs):
            await stop_process(p)
    t, y, _, _ = read_vehicle_tlog(tlog)
    return StandbyResult(t=t, y=y, wall_us=_sample_wall_us(tlog, t), corrections=_corrections(tlog),
                         switches=_switches(tlog), kill_wall_us=kill_us,
                         docs=list(tap.docs) if tap is not None else [],
                         logs={name: _read_jsonl(out / f"alarms-{name}.jsonl")
                               for name, _ in (OWNER, STANDBY)})


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _corrections(path: Path) -> list[tuple[int, int, int]]:
    out = []
    for t_us, frame in read_tlog(path):
        ids = frame_ids(frame)
        if ids is not None and ids[1] == _SET_ACTUATOR_CONTROL_TARGET and ids[0] != 1:
            (time_usec,) = struct.unpack_from("<Q", frame[10:] + bytes(8))
            out.append((t_us, ids[0], int(time_usec)))
    return out


def _switches(path: Path) -> list[tuple[int, str]]:
    out = []
    for t_us, frame in read_tlog(path):
        ids = frame_ids(frame)
        if ids is not None and ids == (1, _STATUSTEXT):
            payload = frame[10:10 + frame[1]]      # severity, then text (char[50])
            text = payload[1:51].split(b"\0", 1)[0].decode("ascii", "replace")
            if text.startswith("control: GCS"):
                out.append((t_us, text))
    return out


def _sample_wall_us(path: Path, t: FloatArray) -> FloatArray:
    """When each sample of ``t`` was sent: the tlog stamp of its ACTUATOR_CONTROL_TARGET."""
    sent: dict[int, int] = {}
    for t_us, frame in read_tlog(path):
        ids = frame_ids(frame)
        if ids == (1, _ACTUATOR_CONTROL_TARGET):          # time_usec first
            (time_usec,) = struct.unpack_from("<Q", frame[10:] + bytes(8))
            sent.setdefault(int(time_usec), t_us)
    return np.array([sent.get(round(x * 1e6), 0) for x in t], dtype=float)
