"""``sim-vehicle --fleet N`` over real UDP on 127.0.0.1: one process, N vehicles, N ports.

The fleet runs in a thread of this process (``serve_fleet``, ports the OS picks) against one
GCS socket that answers every sample with a correction, in lockstep; every wait is on a
datagram with a timeout. The numerical agreement of each fleet vehicle with the same vehicle
alone is ``tests/unit/test_fleet_vehicles.py``; this holds the process: its own port and
sysid per vehicle, a fault armed through one vehicle's port reaching that vehicle alone, and
the one-line refusals of bad fleets.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.mavlink.codec import MavCodec
from sim_vehicle.cli import main
from sim_vehicle.fleet import serve_fleet
from sim_vehicle.process import ProcessOptions

TIMEOUT_S = 10.0
N = 3
BASE_SYSID = 11
FAULTY = 1
END_US = 200_000


class Gcs:
    """One socket, one codec: sends to a vehicle's port, answers each sample at once."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(TIMEOUT_S)
        self.codec = MavCodec(system_id=254, component_id=190)

    def send(self, msg: Any, port: int) -> None:
        self.sock.sendto(self.codec.encode(msg), ("127.0.0.1", port))

    def receive(self) -> tuple[list[Any], int]:
        data, addr = self.sock.recvfrom(65535)
        return self.codec.decode(data), addr[1]


def _param_set(gcs: Gcs, port: int, sysid: int, name: str, value: float) -> None:
    gcs.send(
        mav.MAVLink_param_set_message(
            sysid, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32
        ),
        port,
    )


def test_each_vehicle_has_its_port_and_sysid_and_a_fault_reaches_one(
    tmp_path: Path,
) -> None:
    ready: list[list[tuple[str, int]]] = []
    got = threading.Event()
    stop_box: list[Any] = []
    result: list[int] = []

    def announce(addrs: list[tuple[str, int]]) -> None:
        ready.append(addrs)
        got.set()

    async def fleet_main() -> None:
        stop = asyncio.Event()
        stop_box.append((asyncio.get_running_loop(), stop))
        opts = ProcessOptions(
            sysid=BASE_SYSID,
            listen="udpin://127.0.0.1:0",
            lockstep=True,
            hold=True,
            exit_at_end=True,
            duration_s=0.2,
            fleet=N,
            lockstep_timeout_ms=5000.0,
        )
        result.append(await serve_fleet(opts, announce=announce, stop=stop))

    thread = threading.Thread(target=lambda: asyncio.run(fleet_main()), daemon=True)
    thread.start()
    gcs = Gcs()
    heartbeat = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
    )
    try:
        assert got.wait(TIMEOUT_S)
        ports = [a[1] for a in ready[0]]
        assert len(set(ports)) == N and 0 not in ports
        sysids = [BASE_SYSID + i for i in range(N)]
        for port in ports:
            gcs.send(heartbeat, port)
        # Arm a bias on the faulty vehicle only, through its own port, then start all.
        p, s = ports[FAULTY], sysids[FAULTY]
        _param_set(gcs, p, s, "FLT1_TYPE", 1.0)
        _param_set(gcs, p, s, "FLT1_OFFSET", 0.5)
        gcs.send(
            mav.MAVLink_command_long_message(
                s,
                1,
                mav.MAV_CMD_INJECT_FAILURE,
                0,
                mav.FAILURE_UNIT_SYSTEM_SERVO,
                mav.FAILURE_TYPE_WRONG,
                1,
                0,
                0,
                0,
                0,
            ),
            p,
        )
        acks: dict[int, list[int]] = {port: [] for port in ports}
        samples: dict[int, list[tuple[int, int, float]]] = {port: [] for port in ports}
        started = False
        deadline = time.monotonic() + 4 * TIMEOUT_S

        def done() -> bool:
            return all(samples[p] and samples[p][-1][1] == END_US for p in ports)

        while not done() and time.monotonic() < deadline:
            try:
                frames, port = gcs.receive()
            except TimeoutError:
                break
            for f in frames:
                if f.name == "COMMAND_ACK":
                    acks[port].append(f.msg.result)
                    if not started:  # the fault is armed: run every vehicle
                        started = True
                        for port_i, sysid_i in zip(ports, sysids):
                            # A GCS heartbeats at 1 Hz, and a vehicle forgets a peer silent
                            # for 5 s: a host that held this test that long before the start
                            # must not leave a vehicle deaf to its SIM_RUN.
                            gcs.send(heartbeat, port_i)
                            _param_set(gcs, port_i, sysid_i, "SIM_RUN", 1.0)
                elif f.name == "ACTUATOR_CONTROL_TARGET":
                    t_us = int(f.msg.time_usec)
                    samples[port].append((f.sys_id, t_us, float(f.msg.controls[0])))
                    gcs.send(
                        mav.MAVLink_set_actuator_control_target_message(
                            t_us, 0, f.sys_id, 1, [0.0] * 8
                        ),
                        port,
                    )
        thread.join(TIMEOUT_S)
        assert not thread.is_alive() and result == [0]  # every vehicle reached its end
    finally:
        if thread.is_alive():
            loop, stop = stop_box[0]
            loop.call_soon_threadsafe(stop.set)
            thread.join(TIMEOUT_S)
        gcs.sock.close()
    assert acks == {
        port: ([mav.MAV_RESULT_ACCEPTED] if i == FAULTY else [])
        for i, port in enumerate(ports)
    }
    for i, port in enumerate(ports):
        got_sysids = {s for s, _, _ in samples[port]}
        times = [t for _, t, _ in samples[port]]
        assert got_sysids == {sysids[i]}, f"port {port} carried {got_sysids}"
        assert times == sorted(set(times)) and times[-1] == END_US  # every sample, once
        assert np.diff(times).max() == 4000  # none skipped
    # delta_c reported by each vehicle: the two without a fault fly the same (no noise, same
    # disturbance); the faulty one does not.
    n = min(len(samples[p]) for p in ports)
    u = np.array([[c for _, _, c in samples[p][:n]] for p in ports])
    np.testing.assert_array_equal(u[0], u[2])
    assert np.abs(u[FAULTY] - u[0]).max() > 1e-3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fleet", "0"], "--fleet: expected 1..255 vehicles, got 0"),
        (["--fleet", "300"], "--fleet: expected 1..255 vehicles, got 300"),
        (
            [
                "--fleet",
                "20",
                "--listen",
                "udpin://127.0.0.1:14540",
                "--peer",
                "udpout://127.0.0.1:14550",
            ],
            (
                "--fleet 20: --peer 127.0.0.1:14550 collides with the fleet's ports 14540..14559 on "
                "127.0.0.1"
            ),
        ),
        (
            ["--fleet", "10", "--listen", "udpin://127.0.0.1:65530"],
            "--fleet 10 from --listen port 65530: ports 65530..65539 leave 1..65535",
        ),
        (
            ["--fleet", "10", "--sysid", "250"],
            "--fleet 10 from --sysid 250: sysids 250..259 leave 1..255",
        ),
    ],
)
def test_a_bad_fleet_is_one_line_and_exit_2(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err == f"sim-vehicle: error: {message}\n"


def test_a_fleet_against_one_service_each_vehicle_answered_by_its_own_corrections(
    tmp_path: Path,
) -> None:
    """``sim-vehicle --fleet 3 --lockstep`` and ``gcs-service run`` with each sysid pinned to
    its vehicle's port, as processes: every sample of every vehicle is answered (the vehicles'
    tlogs), and every correction a vehicle received names that vehicle."""
    import json
    import os
    import subprocess
    import sys

    from ftc_common.mavlink.tlog import read_tlog

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    fleet = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_vehicle.cli",
            "--fleet",
            "3",
            "--sysid",
            "21",
            "--listen",
            "udpin://127.0.0.1:0",
            "--lockstep",
            "--hold",
            "--duration",
            "0.4",
            "--exit-at-end",
            "--tlog",
            str(tmp_path / "v{sysid}.tlog"),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    service = None
    try:
        assert fleet.stdout is not None
        ports = [v["port"] for v in json.loads(fleet.stdout.readline())["fleet"]]
        service = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gcs_service.cli",
                "run",
                "--listen",
                "udpin://127.0.0.1:0",
                "--no-zenoh",
                *[
                    a
                    for i, p in enumerate(ports)
                    for a in ("--vehicle", f"{21 + i}=udpout://127.0.0.1:{p}")
                ],
            ],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert service.stdout is not None
        json.loads(
            service.stdout.readline()
        )  # listening: its heartbeats went out first
        gcs = Gcs()
        for i, port in enumerate(ports):
            beat = mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_GCS,
                mav.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mav.MAV_STATE_ACTIVE,
                3,
            )
            run = mav.MAVLink_param_set_message(
                21 + i, 1, b"SIM_RUN", 1.0, mav.MAV_PARAM_TYPE_REAL32
            )
            gcs.sock.sendto(
                gcs.codec.encode(beat) + gcs.codec.encode(run), ("127.0.0.1", port)
            )
        assert fleet.wait(4 * TIMEOUT_S) == 0
        gcs.sock.close()
    finally:
        for proc in (fleet, service):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(TIMEOUT_S)
    codec = MavCodec(system_id=200, component_id=1)
    for i in range(3):
        sysid = 21 + i
        sent, answered = set(), set()
        for _, raw in read_tlog(tmp_path / f"v{sysid}.tlog"):
            for f in codec.decode(raw):
                if f.name == "ACTUATOR_CONTROL_TARGET":
                    sent.add(int(f.msg.time_usec))
                elif f.name == "SET_ACTUATOR_CONTROL_TARGET":
                    assert f.msg.target_system == sysid
                    answered.add(int(f.msg.time_usec))
        # Every sample answered; the last one's answer may come after the vehicle ended.
        assert len(sent) == 101 and answered <= sent and sent - answered <= {END_US * 2}
