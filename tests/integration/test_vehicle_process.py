"""End-to-end tests of the ``sim-vehicle`` process over real UDP on 127.0.0.1.

The client is independent of the project's codec: plain ``pymavlink.dialects.v20.common``
MAVLink objects over a socket bound to 127.0.0.1:0, as MAVProxy would use them. Every wait is
on a datagram or the process, with a timeout; nothing sleeps to synchronise.
"""

from __future__ import annotations

import collections
import json
import math
import os
import random
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.mavlink.tlog import read_tlog
from sim_vehicle.cli import main
from support import f32, fix_crc

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 10.0
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
SIGNING_EPOCH_S = 1_420_070_400


class Client:
    """A GCS on its own socket: pymavlink packs into ``write``; datagrams are parsed in order."""

    def __init__(self, port: int, *, key: bytes | None = None, sysid: int = 254, compid: int = 190,
                 link_id: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.vehicle = ("127.0.0.1", port)
        self.mav = mavlink2.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, link_id
            s.timestamp = int((time.time() - SIGNING_EPOCH_S) * 100_000)
        self.pending: collections.deque[Any] = collections.deque()
        self.datagrams: list[list[str]] = []

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.vehicle)

    def close(self) -> None:
        self.sock.close()

    def _receive(self, timeout_s: float) -> None:
        self.sock.settimeout(max(timeout_s, 1e-3))
        data = self.sock.recv(65535)
        msgs = self.mav.parse_buffer(data) or []
        self.datagrams.append([m.get_type() for m in msgs])
        self.pending.extend(msgs)

    def next(self, pred: Callable[[Any], bool], timeout_s: float = TIMEOUT_S) -> Any:
        """The next received message satisfying ``pred``; earlier ones are consumed."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self.pending:
                msg = self.pending.popleft()
                if pred(msg):
                    return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError("timed out waiting for a message")
            try:
                self._receive(remaining)
            except socket.timeout:
                pass

    def of(self, kind: str, timeout_s: float = TIMEOUT_S, **fields: Any) -> Any:
        return self.next(lambda m: m.get_type() == kind and all(
            getattr(m, k) == v for k, v in fields.items()), timeout_s)

    def param_set(self, name: str, value: float) -> Any:
        self.mav.param_set_send(1, 1, name.encode(), value, REAL32)
        return self.of("PARAM_VALUE", param_id=name)

    def connect(self) -> Any:
        """Signing off: our first HEARTBEAT makes us a peer; the vehicle's answering one."""
        self.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        return self.of("HEARTBEAT")


def spawn(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[str], int]:
    stderr = open(tmp_path / f"stderr-{len(list(tmp_path.iterdir()))}.txt", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_vehicle.cli", "--config", str(ROOT / "config" / "vtol.toml"),
         "--gains", str(ROOT / "config" / "gains" / "paper.toml"),
         "--listen", "udpin://127.0.0.1:0", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True)
    stderr.close()
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], TIMEOUT_S)
    assert ready, "sim-vehicle did not announce its port"
    event = json.loads(proc.stdout.readline())
    assert event["event"] == "listening" and event["host"] == "127.0.0.1" and event["sysid"] == 1
    return proc, int(event["port"])


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:           # only the processes this test started, by their handle
        if p.poll() is None:
            p.kill()
            p.wait(TIMEOUT_S)


def test_lockstep_session_with_an_independent_client(tmp_path: Path, procs: list[Any]) -> None:
    tlog = tmp_path / "vehicle.tlog"
    proc, port = spawn(tmp_path, "--lockstep", "--hold", "--lockstep-timeout-ms", "200",
                       "--exit-at-end", "--tlog", str(tlog))
    procs.append(proc)
    gcs = Client(port)
    hb = gcs.connect()                              # the vehicle answers at once
    assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_VTOL_TILTROTOR, mavlink2.MAV_AUTOPILOT_GENERIC)
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY
    assert (hb.base_mode, hb.custom_mode) == (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)

    gcs.mav.param_request_list_send(1, 1)
    values = [gcs.of("PARAM_VALUE") for _ in range(36)]
    assert sorted(v.param_index for v in values) == list(range(36))
    assert {v.param_count for v in values} == {36} and {v.param_type for v in values} == {REAL32}
    table = {v.param_id: v.param_value for v in values}
    assert table["SIM_RUN"] == 0.0 and table["SIM_LOCKSTEP"] == 1.0 and table["SIM_RATE_HZ"] == 250.0

    echo = gcs.param_set("FLT1_TYPE", 1)
    assert echo.param_value == 1.0                  # name and value both confirm the write
    assert gcs.param_set("FLT1_OFFSET", 0.5).param_value == 0.5
    refused = gcs.param_set("SIM_WDOG_MS", math.nan)
    assert refused.param_value == table["SIM_WDOG_MS"]
    assert gcs.of("STATUSTEXT").text == "SIM_WDOG_MS refused: not a finite number"

    gcs.mav.command_long_send(1, 1, mavlink2.MAV_CMD_INJECT_FAILURE, 0,
                              mavlink2.FAILURE_UNIT_SYSTEM_SERVO, mavlink2.FAILURE_TYPE_WRONG, 1, 0, 0, 0, 0)
    ack = gcs.of("COMMAND_ACK")
    assert (ack.command, ack.result) == (mavlink2.MAV_CMD_INJECT_FAILURE, mavlink2.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (254, 190)

    assert gcs.param_set("SIM_DURATION", 0.2).param_value == f32(0.2)
    assert gcs.param_set("SIM_RUN", 1).param_value == 1.0
    samples: list[Any] = []
    skip = {10, 30}                                  # unanswered: the lockstep timeout advances
    while True:
        msg = gcs.next(lambda m: m.get_type() in ("ACTUATOR_CONTROL_TARGET", "STATUSTEXT"))
        if msg.get_type() == "STATUSTEXT":
            assert msg.text == "scenario complete t=0.200"
            break
        k = len(samples)
        samples.append(msg)
        # The sample at SIM_DURATION is the last: the vehicle exits without waiting for it.
        if k not in skip and msg.time_usec < 200_000:
            gcs.mav.set_actuator_control_target_send(msg.time_usec, 0, 1, 1,
                                                     [0.1, -0.1, 0, 0, 0, 0, 0, 0])
    assert [s.time_usec for s in samples] == [4000 * k for k in range(51)]    # each sent once
    assert samples[0].controls[2:4] == [0.0, 0.0]
    assert all(s.controls[2:4] == [f32(0.1), f32(-0.1)] for s in samples[1:])
    # controls[4]: the age of the correction in force (-1 before the first; a skipped answer
    # leaves the one before in force, an interval older); nothing refused (controls[5:7]).
    assert samples[0].controls[4] == -1.0
    assert all(s.controls[4] >= 0.0 and s.controls[4] % 4.0 == 0.0 for s in samples[1:])
    assert all(s.controls[5:] == [0.0] * 3 for s in samples)
    telemetry = [d for d in gcs.datagrams if "ACTUATOR_CONTROL_TARGET" in d]
    assert telemetry and all(d == ["ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET"]
                             for d in telemetry)
    assert proc.wait(TIMEOUT_S) == 0
    gcs.close()

    reader = mavlink2.MAVLink(None)
    names: collections.Counter[tuple[int, str]] = collections.Counter()
    anchors: set[int] = set()
    for t_us, frame in read_tlog(tlog):
        for m in reader.parse_buffer(frame) or []:
            names[(m.get_srcSystem(), m.get_type())] += 1
            if m.get_type() in ("ACTUATOR_CONTROL_TARGET", "SET_ACTUATOR_CONTROL_TARGET"):
                anchors.add(t_us - m.time_usec)
    assert names[(1, "ACTUATOR_CONTROL_TARGET")] == 51
    assert names[(254, "SET_ACTUATOR_CONTROL_TARGET")] == 50 - len(skip)
    assert names[(254, "PARAM_SET")] == 5 and names[(1, "COMMAND_ACK")] == 1
    # A lockstep tlog is stamped in simulated time: every sample, and every correction, at one
    # fixed unix time plus its sample time, though two lockstep timeouts of 200 ms each made
    # the run last longer than its 0.2 s of simulated time.
    (anchor,) = anchors
    assert abs(anchor - time.time() * 1e6) < 120e6


def test_commands_and_ftp_get_one_answer_over_the_wire(tmp_path: Path,
                                                       procs: list[Any]) -> None:
    """COMMAND_INT and COMMAND_LONG from plain pymavlink: one COMMAND_ACK for each command
    addressed to the vehicle, none for one addressed elsewhere; a MAVLink FTP request gets a
    NAK (checked up to a barrier: the vehicle answers in order, and loopback keeps it)."""
    proc, port = spawn(tmp_path, "--hold")
    procs.append(proc)
    gcs = Client(port)
    gcs.connect()
    inject = (mavlink2.FAILURE_UNIT_SYSTEM_SERVO, mavlink2.FAILURE_TYPE_WRONG, 1, 0)
    gcs.mav.command_int_send(1, 1, mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_CMD_INJECT_FAILURE,
                             0, 0, *inject, 0, 0, 0)
    gcs.mav.command_int_send(0, 0, mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_CMD_DO_REPOSITION,
                             0, 0, -1, 0, 0, 0, 0, 0, 0)
    gcs.mav.command_int_send(2, 1, mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_CMD_DO_REPOSITION,
                             0, 0, -1, 0, 0, 0, 0, 0, 0)
    gcs.mav.command_long_send(1, 2, mavlink2.MAV_CMD_INJECT_FAILURE, 0, *inject, 0, 0, 0)
    gcs.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    # MAVLink FTP, as MAVProxy opens the parameter file: a NAK comes back at once.
    name = b"@PARAM/param.pck?withdefaults=1"
    request = struct.pack("<HBBBBBBI", 9, 2, 4, len(name), 0, 0, 0, 0) + name
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(request + bytes(251 - len(request))))
    gcs.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)                 # the barrier
    seen: list[Any] = []
    gcs.next(lambda m: seen.append(m) or m.get_type() == "PARAM_VALUE")
    acks = [(m.command, m.result) for m in seen if m.get_type() == "COMMAND_ACK"]
    assert acks == [(mavlink2.MAV_CMD_INJECT_FAILURE, mavlink2.MAV_RESULT_COMMAND_LONG_ONLY),
                    (mavlink2.MAV_CMD_DO_REPOSITION, mavlink2.MAV_RESULT_UNSUPPORTED),
                    (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_RESULT_UNSUPPORTED)]
    (nak,) = [m for m in seen if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert (nak.target_system, nak.target_component) == (254, 190)
    assert struct.unpack("<HBBBBBBI", bytes(nak.payload[:12]))[:5] == (10, 2, 129, 1, 4)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    gcs.close()


def test_a_parameter_write_is_seen_by_every_gcs(tmp_path: Path, procs: list[Any]) -> None:
    """The PARAM_VALUE answering a PARAM_SET goes to every peer (MAVLink broadcasts it), so a
    second GCS's parameter list stays in sync; the refusal's reason goes to the writer only."""
    proc, port = spawn(tmp_path, "--hold")
    procs.append(proc)
    writer, other = Client(port), Client(port, sysid=253)
    writer.connect()
    other.connect()
    assert writer.param_set("SIM_NOISE_VH", 0.25).param_value == 0.25
    assert other.of("PARAM_VALUE", param_id="SIM_NOISE_VH").param_value == 0.25
    assert writer.param_set("SIM_RATE_HZ", 100).param_value == 250.0     # refused: read-only
    assert writer.of("STATUSTEXT").text == "SIM_RATE_HZ refused: read-only"
    seen: list[Any] = []
    other.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)             # a barrier for "other"
    other.next(lambda m: seen.append(m) or m.get_type() == "PARAM_VALUE"
               and m.param_id == "SIM_RUN")
    assert [(m.param_id, m.param_value) for m in seen if m.get_type() == "PARAM_VALUE"] == [
        ("SIM_RATE_HZ", 250.0), ("SIM_RUN", 0.0)]
    assert not [m for m in seen if m.get_type() == "STATUSTEXT"]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    writer.close()
    other.close()


def _key_file(tmp_path: Path) -> tuple[bytes, Path]:
    key = os.urandom(32)
    key_file = tmp_path / "vehicle.key"
    key_file.write_text(key.hex() + "\n")
    key_file.chmod(0o600)
    return key, key_file


def _assert_sent_nothing_to(*clients: Any) -> None:
    """Nothing is waiting on these clients' sockets: the vehicle sent them nothing."""
    for other in clients:
        other.sock.setblocking(False)
        with pytest.raises(BlockingIOError):
            other.sock.recv(65535)


def test_signed_vehicle_ignores_unsigned_writes(tmp_path: Path, procs: list[Any]) -> None:
    key, key_file = _key_file(tmp_path)
    proc, port = spawn(tmp_path, "--lockstep", "--hold", "--key-file", str(key_file))
    procs.append(proc)
    stranger = Client(port)
    forger = Client(port, key=os.urandom(32), sysid=253)
    gcs = Client(port, key=key)

    stranger.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    stranger.mav.param_set_send(1, 1, b"SIM_NOISE_VH", 0.5, REAL32)     # unsigned: ignored
    forger.mav.param_set_send(1, 1, b"SIM_NOISE_VH", 0.5, REAL32)       # wrong key: ignored
    gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = gcs.of("HEARTBEAT")
    assert hb.get_signed()
    echo = gcs.param_set("SIM_NOISE_VV", 0.25)
    assert echo.param_value == 0.25 and echo.get_signed()
    gcs.mav.param_request_read_send(1, 1, b"SIM_NOISE_VH", -1)
    assert gcs.of("PARAM_VALUE", param_id="SIM_NOISE_VH").param_value == 0.0
    report = gcs.next(lambda m: m.get_type() == "STATUSTEXT" and "unsigned=1" in m.text
                      and "bad_signature=1" in m.text)
    assert report.text.startswith("drops: ")
    # The vehicle never sent anything to the unauthenticated senders (P5).
    _assert_sent_nothing_to(stranger, forger)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    saved = int((tmp_path / "vehicle.key.ts").read_text())
    assert saved > (time.time() - SIGNING_EPOCH_S - 120) * 100_000
    for c in (stranger, forger, gcs):
        c.close()


def test_a_vehicle_ahead_of_the_clock_says_why_it_refuses_a_gcs(tmp_path: Path,
                                                                procs: list[Any]) -> None:
    """Restarted with a saved signing timestamp two hours ahead of the clock, the vehicle
    refuses a GCS with a correct clock (a new stream more than a minute behind), and says
    so: a signed STATUSTEXT to the GCS, whose signature verified, a log line naming the
    cause, the stale_stream counter. Nothing goes to an unsigned or wrongly keyed sender. The
    GCS's pymavlink then follows the vehicle's newer time (MAVLink's rule) and is accepted."""
    key, key_file = _key_file(tmp_path)
    ts_file = tmp_path / "vehicle.ts"
    ts_file.write_text(f"{int((time.time() - SIGNING_EPOCH_S + 7200) * 100_000)}\n")
    proc, port = spawn(tmp_path, "--hold", "--key-file", str(key_file),
                       "--signing-ts-file", str(ts_file))
    procs.append(proc)
    stranger, forger = Client(port, sysid=252), Client(port, key=os.urandom(32), sysid=253)
    gcs = Client(port, key=key)
    for other in (stranger, forger):
        other.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        other.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)
    gcs.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)
    text = gcs.of("STATUSTEXT")
    assert text.get_signed() and text.severity == mavlink2.MAV_SEVERITY_WARNING
    said = re.fullmatch(r"signing refused: (\d+) s behind \(vehicle's ahead\)", text.text)
    assert said and 7000 < int(said.group(1)) < 7300
    gcs.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)
    echo = gcs.of("PARAM_VALUE", param_id="SIM_RUN")
    assert echo.get_signed() and echo.param_value == 0.0
    _assert_sent_nothing_to(stranger, forger)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    log = "".join(f.read_text() for f in tmp_path.glob("stderr-*.txt"))
    assert "refused a new stream sysid 254 compid 190 link 1" in log
    assert re.search(r"signing timestamp is 7[12]\d\d s ahead of its clock", log)
    assert "counted as stale_stream" in log
    for c in (stranger, forger, gcs):
        c.close()


def test_allow_unsigned_read_serves_a_configured_reader(tmp_path: Path, procs: list[Any]) -> None:
    """``--allow-unsigned-read`` lets an unsigned reader read, at a configured peer: unsigned
    senders are never learned, so an unlisted one gets nothing, and the vehicle says why."""
    _key, key_file = _key_file(tmp_path)
    reader, stranger = Client(0), Client(0, sysid=252)
    proc, port = spawn(tmp_path, "--hold", "--key-file", str(key_file), "--allow-unsigned-read",
                       "--peer", f"udpout:127.0.0.1:{reader.port}")
    procs.append(proc)
    for c in (reader, stranger):
        c.vehicle = ("127.0.0.1", port)
    stranger.mav.param_request_read_send(1, 1, b"SIM_RUN", -1)
    reader.mav.param_set_send(1, 1, b"SIM_NOISE_VH", 0.5, REAL32)      # a write: dropped
    reader.mav.param_request_read_send(1, 1, b"SIM_NOISE_VH", -1)
    value = reader.of("PARAM_VALUE", param_id="SIM_NOISE_VH")
    assert value.param_value == 0.0            # the write did not land
    _assert_sent_nothing_to(stranger)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    log = "".join(f.read_text() for f in tmp_path.glob("stderr-*.txt"))
    assert (f"unsigned PARAM_REQUEST_READ from 127.0.0.1:{stranger.port} not answered" in log
            and f"--peer udpout://127.0.0.1:{stranger.port}" in log)
    reader.close()
    stranger.close()


def test_real_time_to_a_configured_peer(tmp_path: Path, procs: list[Any]) -> None:
    gcs = Client(0)
    proc, _ = spawn(tmp_path, "--peer", f"udpout:127.0.0.1:{gcs.port}")   # pymavlink's form
    procs.append(proc)
    t0 = time.monotonic()
    times: list[int] = []
    beats: list[Any] = []
    while not times or times[-1] < times[0] + 200_000:
        msg = gcs.next(lambda m: m.get_type() in ("ACTUATOR_CONTROL_TARGET", "HEARTBEAT"))
        if msg.get_type() == "HEARTBEAT":
            beats.append(msg)
        else:
            times.append(msg.time_usec)
    assert times[0] == 0 and beats and beats[0].system_status == mavlink2.MAV_STATE_ACTIVE
    elapsed = time.monotonic() - t0
    assert np.all(np.diff(times) == 4000)            # loopback loses nothing
    assert elapsed >= 0.15                           # paced by the clock, not free-running
    proc.send_signal(signal.SIGINT)
    assert proc.wait(TIMEOUT_S) == 0
    gcs.close()


def test_bad_configuration_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\nA = 1\n")
    res = subprocess.run([sys.executable, "-m", "sim_vehicle.cli", "--config", str(bad)],
                         cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sim-vehicle: error: ") and "bad.toml" in lines[0]


def test_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert all(flag in out for flag in ("--lockstep", "--key-file", "--peer", "--exit-at-end"))


def test_fuzzed_datagrams_leave_the_vehicle_serving(tmp_path: Path, procs: list[Any]) -> None:
    proc, port = spawn(tmp_path, "--lockstep", "--hold")
    procs.append(proc)
    gcs = Client(port)
    packer = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
    seeds = [m.pack(packer) for m in (
        mavlink2.MAVLink_param_set_message(1, 1, b"SIM_WDOG_MS", 30.0, REAL32),
        mavlink2.MAVLink_command_long_message(1, 1, 420, 0, 102, 4, 1, 0, 0, 0, 0),
        mavlink2.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.5] * 8),
        mavlink2.MAVLink_param_request_read_message(1, 1, b"SIM_RUN", -1),
        mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))]
    rng = random.Random(1234)
    gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    for batch in range(12):
        for i in range(50):
            if i % 4 == 0:
                data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 300)))
            else:
                frame = bytearray(rng.choice(seeds))
                for _ in range(rng.randrange(1, 6)):   # mutate the payload, keep the CRC valid
                    frame[rng.randrange(10, len(frame) - 2)] = rng.getrandbits(8)
                fix_crc(frame)
                data = bytes(frame)
            gcs.write(data)
        # Still serving after every batch (which also keeps both socket buffers from overflowing).
        # The fuzz spends this client's reply budget: the read is retried, as a GCS retries.
        for _ in range(40):
            gcs.mav.param_request_read_send(1, 1, b"SIM_SEED", -1)
            try:
                seed = gcs.of("PARAM_VALUE", 0.5, param_id="SIM_SEED")
                break
            except AssertionError:
                continue
        else:
            raise AssertionError("no PARAM_VALUE SIM_SEED in 40 tries")
        assert math.isfinite(seed.param_value)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(TIMEOUT_S) == 0
    errors = [p.read_text() for p in tmp_path.glob("stderr-*.txt")]
    assert not any("Traceback" in e for e in errors)
    gcs.close()


def start_lockstep(tmp_path: Path, procs: list[Any], timeout_ms: int, duration_s: float,
                   *args: str) -> tuple[subprocess.Popen[str], Client]:
    """A lockstep vehicle logging at INFO, connected, running for ``duration_s``."""
    proc, port = spawn(tmp_path, "--lockstep", "--hold", "--lockstep-timeout-ms",
                       str(timeout_ms), "-v", *args)
    procs.append(proc)
    gcs = Client(port)
    gcs.connect()
    assert gcs.param_set("SIM_DURATION", duration_s).param_value == f32(duration_s)
    assert gcs.param_set("SIM_RUN", 1).param_value == 1.0
    return proc, gcs


def first_log(tmp_path: Path) -> str:
    """stderr of the first process ``spawn`` started in ``tmp_path``."""
    return (tmp_path / "stderr-0.txt").read_text()


def test_lockstep_pause_gives_the_unanswered_sample_its_whole_timeout(tmp_path: Path,
                                                                      procs: list[Any]) -> None:
    """A sample left unanswered across SIM_RUN = 0 waits for its answer after SIM_RUN = 1,
    instead of being stepped past at once as if its timeout had run during the pause."""
    proc, gcs = start_lockstep(tmp_path, procs, 500, 0.1, "--exit-at-end")
    times = []
    paused = False
    while True:
        msg = gcs.next(lambda m: m.get_type() in ("ACTUATOR_CONTROL_TARGET", "STATUSTEXT"))
        if msg.get_type() == "STATUSTEXT":
            break
        times.append(msg.time_usec)
        if msg.time_usec == 20_000 and not paused:
            # Leave this sample unanswered over a pause longer than the timeout: the vehicle's
            # wall-clock heartbeats while holding mark the time passing.
            paused = True
            assert gcs.param_set("SIM_RUN", 0).param_value == 0.0
            for _ in range(2):
                gcs.of("HEARTBEAT")
            assert gcs.param_set("SIM_RUN", 1).param_value == 1.0
        if msg.time_usec < 100_000:
            gcs.mav.set_actuator_control_target_send(msg.time_usec, 0, 1, 1, [0.0] * 8)
    assert times == [4000 * k for k in range(26)]
    assert proc.wait(TIMEOUT_S) == 0
    assert "lockstep timeouts 0" in first_log(tmp_path)
    gcs.close()


def test_lockstep_extended_after_its_end_steps_on_at_once(tmp_path: Path, procs: list[Any]
                                                          ) -> None:
    """Raising SIM_DURATION after the end sample was answered continues stepping at once,
    without waiting out the lockstep timeout."""
    proc, gcs = start_lockstep(tmp_path, procs, 2000, 0.04)
    times = []
    extended = False
    while True:
        msg = gcs.next(lambda m: m.get_type() in ("ACTUATOR_CONTROL_TARGET", "STATUSTEXT"))
        if msg.get_type() == "STATUSTEXT":
            if extended:
                break
            assert msg.text == "scenario complete t=0.040"
            extended = True
            assert gcs.param_set("SIM_DURATION", 0.08).param_value == f32(0.08)
            continue
        times.append(msg.time_usec)
        gcs.mav.set_actuator_control_target_send(msg.time_usec, 0, 1, 1, [0.0] * 8)
    assert times == [4000 * k for k in range(21)]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    assert "lockstep timeouts 0" in first_log(tmp_path)
    gcs.close()


@pytest.mark.parametrize("value", ["-1", "100001", "nan"])
def test_a_bad_busy_poll_budget_is_one_line_and_exit_2(value: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--busy-poll-us", value, "--listen", "udpin://127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sim-vehicle: error: --busy-poll-us: expected 0..100000 (0 = off), got {float(value):g}"]


def test_a_bad_listen_fd_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    r, w = os.pipe()
    try:
        assert main(["--listen-fd", str(r)]) == 2
    finally:
        os.close(w)
        try:
            os.close(r)
        except OSError:
            pass                                  # closed already by the refused socket
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sim-vehicle: error: --listen-fd {r}: not an open socket")
