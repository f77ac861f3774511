"""``gcs-service run --telemetry-map``: the real process against an autopilot's socket.

The autopilot here is a bare socket sending ArduPilot's messages, each in its own datagram:
the service answers with its heartbeat and asks for the slow streams at the gain set's rate,
and sends nothing that commands. A bad map stops it before it starts, in one line.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from gcs_service.runs.live import service_command

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol_50hz.toml")
GAINS = str(ROOT / "config" / "gains" / "discrete_50hz.toml")
MAP = str(ROOT / "config" / "autopilots" / "ardupilot.toml")
WAIT_S = 30.0


class Out:
    def __init__(self, sock: socket.socket, to: tuple[str, int]) -> None:
        self.sock, self.to = sock, to

    def write(self, buf: bytes) -> None:
        self.sock.sendto(bytes(buf), self.to)


def test_the_service_watches_an_autopilot_and_asks_for_its_streams(tmp_path: Path) -> None:
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(1.0)
    cmd = service_command(CONFIG, GAINS, [ap.getsockname()[1]], "--telemetry-map", MAP,
                          "--no-zenoh")
    with open(tmp_path / "service.log", "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None
        port = int(json.loads(proc.stdout.readline())["port"])
        link = mav.MAVLink(Out(ap, ("127.0.0.1", port)), srcSystem=1, srcComponent=1)
        link.heartbeat_send(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        # One of each at first, as ArduPilot's default streams give them: too slow for 50 Hz.
        link.servo_output_raw_send(123_456, 0, 1500, 1520, 1480, 1500, 1500, 1500, 1500, 1500)
        link.local_position_ned_send(1000, 0.0, 0.0, -50.0, 0.1, 0.0, 0.02)
        link.attitude_send(1000, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0)
        reader = mav.MAVLink(None)
        seen: list[mav.MAVLink_message] = []
        asked: set[int] = set()
        end = time.monotonic() + WAIT_S
        while asked != {30, 32, 36} and time.monotonic() < end:
            try:
                data = ap.recv(4096)
            except TimeoutError:
                continue
            for m in reader.parse_buffer(data) or []:
                seen.append(m)
                if m.get_type() == "COMMAND_LONG" and \
                        m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                    assert m.param2 == 20000.0 and m.target_system == 1
                    asked.add(int(m.param1))
        assert asked == {30, 32, 36}, [m.get_type() for m in seen]
        kinds = {m.get_type() for m in seen}
        assert "HEARTBEAT" in kinds
        assert not kinds & {"SET_ACTUATOR_CONTROL_TARGET", "PARAM_REQUEST_READ", "PARAM_SET"}
    finally:
        proc.terminate()
        code = proc.wait(timeout=30)
        ap.close()
    assert code == 0
    log = (tmp_path / "service.log").read_text()
    assert "ArduPilot telemetry from" in log and "monitor only" in log
    assert "Traceback" not in log


def test_a_bad_map_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[telemetry]\nclock = "ATTITUDE"\nmax_age_ms = 30\n'
                   '[[telemetry.y]]\nmessage = "ATTITUDE"\nfield = "pich"\n')
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ap:
        ap.bind(("127.0.0.1", 0))
        cmd = service_command(CONFIG, GAINS, [ap.getsockname()[1]], "--no-zenoh",
                              "--telemetry-map", str(bad))
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert str(bad) in lines[0] and "telemetry.y[0].field" in lines[0] and "pich" in lines[0]
