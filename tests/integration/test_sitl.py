"""``gcs-service sitl``: one command starts the vehicle and the service (with its Foxglove view,
which a client written against the Foxglove protocol finds with every channel of the vehicle);
a raw pymavlink client on the ``--out`` port sees HEARTBEAT, telemetry and the fault state,
and sets a parameter through the forwarder; SIGINT (Ctrl-C) stops everything and leaves no
process behind.

Real processes on 127.0.0.1 with ports the OS picks (the client's port is bound first and
given as ``--out``); waiting is on the listening line and on MAVLink messages, with timeouts.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from foxglove_client import FoxgloveClient

from ftc_common.errors import ConfigError
from gcs_service.runs.sitl import Forwarder, parse_out
from gcs_service.viz.channels import KINDS

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 30.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _line(proc: subprocess.Popen[str]) -> dict[str, Any]:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 60.0)
    assert ready, "sitl printed no listening line within 60 s"
    return json.loads(proc.stdout.readline())  # type: ignore[no-any-return]


def test_sitl_forwards_to_out_and_ctrl_c_leaves_no_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MAVLINK20", "1")  # MAVLink 2 from the first frame (trap P1)
    from pymavlink import mavutil

    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=254)
    port = client.port.getsockname()[1]
    with open(tmp_path / "sitl.log", "w") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gcs_service.cli",
                "sitl",
                "--out",
                f"udp:127.0.0.1:{port}",
                "--zenoh-listen",
                "tcp/127.0.0.1:0",
                "--name",
                "sitl-test",
                "--foxglove",
                "127.0.0.1:0",
            ],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            stdin=subprocess.DEVNULL,
            cwd=tmp_path,
        )
    pids: list[int] = []
    try:
        line = _line(proc)
        pids = line["pids"]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        assert line["out"] == [f"127.0.0.1:{port}"] and line["service"]["zenoh"]
        hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=TIMEOUT_S)
        assert hb is not None and hb.get_srcSystem() == 1
        assert hb.type == mavutil.mavlink.MAV_TYPE_VTOL_TILTROTOR
        # The service's Foxglove view (run --foxglove) advertises the vehicle's channels.
        host, _, fport = line["foxglove"].removeprefix("ws://").rpartition(":")
        viewer = FoxgloveClient(host, int(fport), TIMEOUT_S)
        try:
            assert viewer.next_op()["op"] == "serverInfo"
            viewer.wait_for_channels({f"/vehicle1/{k}" for k in KINDS})
        finally:
            viewer.close()
        att = client.recv_match(type="ATTITUDE", blocking=True, timeout=TIMEOUT_S)
        assert att is not None
        faults = client.recv_match(
            type="DEBUG_FLOAT_ARRAY", blocking=True, timeout=TIMEOUT_S
        )
        assert faults is not None and faults.name == "FTC_FAULTS"
        # A parameter set through the forwarder: its echo carries the name and the new value.
        # Telemetry on this link at 5 Hz (it is per link: the service's keeps every sample),
        # so that a test process starved of CPU on a loaded host does not overflow its socket
        # buffer. Then a parameter set through the forwarder, resent until echoed (as the
        # parameter protocol has a GCS do): the echo carries the name and the new value.
        m = mavutil.mavlink
        for msg_id in (
            m.MAVLINK_MSG_ID_ATTITUDE,
            m.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            m.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
        ):
            client.mav.command_long_send(
                1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 200_000, 0, 0, 0, 0, 0
            )
        echo = None
        for _ in range(5):
            client.mav.param_set_send(
                1, 1, b"SIM_NOISE_VH", 0.02, m.MAV_PARAM_TYPE_REAL32
            )
            echo = client.recv_match(
                type="PARAM_VALUE",
                blocking=True,
                timeout=TIMEOUT_S / 5,
                condition="PARAM_VALUE.param_id == 'SIM_NOISE_VH'",
            )
            if echo is not None:
                break
        assert echo is not None and echo.param_value == pytest.approx(0.02, rel=1e-6)
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()
        client.close()
    assert pids and not [p for p in pids if _alive(p)], "a child outlived sitl"
    assert "Ctrl-C stops everything" in (tmp_path / "sitl.log").read_text()


class _Transport:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple[str, int]]] = []

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sent.append((data, addr))


def test_the_forwarder_talks_only_to_its_vehicle_and_the_out_endpoints() -> None:
    outs = (("127.0.0.1", 14550), ("127.0.0.1", 14551))
    fwd = Forwarder(outs)
    t = _Transport()
    fwd.connection_made(t)  # type: ignore[arg-type]
    fwd.vehicle = ("127.0.0.1", 14560)
    fwd.datagram_received(b"telemetry", ("127.0.0.1", 14560))
    fwd.datagram_received(b"param set", ("127.0.0.1", 14551))
    fwd.datagram_received(b"stranger", ("127.0.0.1", 9999))
    assert t.sent == [
        (b"telemetry", outs[0]),
        (b"telemetry", outs[1]),
        (b"param set", ("127.0.0.1", 14560)),
    ]
    assert fwd.forwarded == {
        "to_out": 1,
        "to_vehicle": 1,
        "refused": 1,
        "send_errors": 0,
    }


def test_out_takes_mavproxy_and_url_forms_and_refuses_others() -> None:
    assert parse_out(None, False) == (("127.0.0.1", 14550),)
    assert parse_out(["udp:127.0.0.1:14551", "udpout://127.0.0.1:14552"], False) == (
        ("127.0.0.1", 14551),
        ("127.0.0.1", 14552),
    )
    assert parse_out(["udp:127.0.0.1:14551"], True) == ()
    with pytest.raises(ConfigError, match="--out"):
        parse_out(["tcp:127.0.0.1:5760"], False)
