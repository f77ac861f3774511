"""MAVLink 2 signing end to end: real ``sim-vehicle`` and ``gcs-service`` processes on 127.0.0.1.

Requirement 1 of ``/work/shared/RELIABILITY.md`` (and the key hygiene of its signing facts),
checked through the processes' sockets rather than on the codec alone:

* a signed lockstep run with a fault armed completes and corrections are applied;
* unsigned, wrong-key, replayed and MAVLink 1 writes, unsigned fault commands and unsigned
  corrections are ignored by a signed vehicle (no reply, nothing changed, nothing armed) and
  counted by reason in its ``drops: ...`` STATUSTEXT; a forged far-future frame (trap P2) does
  not block the legitimate client;
* a signed service drops unsigned and badly signed telemetry and never answers it: in memory,
  ``tests/unit/test_protocol.py::test_a_signed_protocol_counts_what_it_drops_in_its_status``
  (it replaces the process test ``test_signed_service_drops_and_counts_unsigned_telemetry``;
  the processes added only the bus, which the Zenoh tests hold);
* the vehicle's signing timestamp persists across a restart;
* the key appears in no log, PARAM_VALUE, Zenoh document or tlog.

Every wait is on process output, a MAVLink reply or a Zenoh message, with a timeout; nothing
sleeps to synchronise. "Nothing was answered" is proved with a barrier: a signed request sent
after the frames under test on the same socket, whose reply arrives after any reply to them.
Ports are chosen by the OS (port 0) and read from each process's first stdout line.
"""

from __future__ import annotations

import asyncio
import json
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mavlink1  # type: ignore[import-untyped]
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.mavlink.signing import SigningConfig, unix_us_to_signing_ts
from ftc_common.mavlink.tlog import read_tlog
from ftc_common.io.udp import Address, UdpLink
from gcs_service.runs.live import start_process, stop_process, read_vehicle_tlog
from gcs_service.runs.mavclient import MavClient, _param_id
from gcs_service.bus.zenoh_config import ZenohConfig
from gcs_service.bus.zenoh_bus import wait_for_queryable
from sim_vehicle.process import ProcessOptions, build_vehicle
from support import f32

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
PY = sys.executable
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
TIMEOUT_S = 20.0
SERVO, MOTOR = mavlink2.FAILURE_UNIT_SYSTEM_SERVO, mavlink2.FAILURE_UNIT_SYSTEM_MOTOR
WRONG, OK = mavlink2.FAILURE_TYPE_WRONG, mavlink2.FAILURE_TYPE_OK
INJECT = mavlink2.MAV_CMD_INJECT_FAILURE
N_PARAMS = 36


def make_key(tmp: Path, seed: int, name: str = "mav.key") -> tuple[bytes, Path]:
    """A seeded 32-byte key written as 64 hex characters (mode 0600)."""
    key = random.Random(seed).randbytes(32)
    path = tmp / name
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    return key, path


def frame_ts(raw: bytes) -> int:
    """The 48-bit signing timestamp of a signed MAVLink 2 frame (10 µs units since 2015)."""
    assert raw[0] == 0xFD and raw[2] & 0x01, "not a signed MAVLink 2 frame"
    return int.from_bytes(raw[-12:-6], "little")


def parse_drops(text: str) -> dict[str, int]:
    """``"drops: a=1 b=2"`` -> ``{"a": 1, "b": 2}``."""
    assert text.startswith("drops: "), text
    return {k: int(v) for k, v in (kv.split("=") for kv in text[len("drops: "):].split())}


def no_traceback(log: Path) -> None:
    text = log.read_text(errors="replace")
    assert "Traceback" not in text, f"{log.name}:\n{text[-3000:]}"


# -- processes ----------------------------------------------------------------------------


async def start_vehicle(tmp: Path, tag: str, *args: str, listen: str = "udpin://127.0.0.1:0"
                        ) -> tuple[Any, int, Path]:
    log = tmp / f"{tag}.log"
    cmd = [PY, "-m", "sim_vehicle.cli", "--config", CONFIG, "--gains", SYNTH, "--listen", listen,
           *args]
    proc, info = await start_process(cmd, log, 30.0)
    assert info["event"] == "listening" and info["host"] == "127.0.0.1"
    return proc, int(info["port"]), log


async def start_service(tmp: Path, tag: str, vehicles: list[int], *args: str
                        ) -> tuple[Any, dict[str, Any], Path]:
    log = tmp / f"{tag}.log"
    cmd = [PY, "-m", "gcs_service.cli", "-v", "-v", "run", "--config", CONFIG, "--gains", SYNTH,
           "--listen", "udpin://127.0.0.1:0", "--alarm-log", str(tmp / f"{tag}_alarms.jsonl"),
           *args]
    for port in vehicles:
        cmd += ["--vehicle", f"udpout://127.0.0.1:{port}"]
    proc, info = await start_process(cmd, log, 60.0)
    assert info["event"] == "listening"
    return proc, info, log


# -- a signing GCS ------------------------------------------------------------------------


@dataclass
class SignedClient(MavClient):
    """``MavClient`` whose codec signs (and requires signed replies), plus what the tests need:
    every accepted frame in order, reassembled STATUSTEXTs, raw sends and a barrier."""

    key: bytes | None = None
    link_id: int = 2
    clock_offset_us: int = 0
    on_sample: Callable[[Frame], None] | None = None
    frames: list[Frame] = field(default_factory=list, repr=False)
    texts: list[str] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        offset = self.clock_offset_us
        signing = None if self.key is None else SigningConfig(key=self.key, link_id=self.link_id)
        self.codec = MavCodec(system_id=self.system_id, component_id=self.component_id,
                              signing=signing, now_us=lambda: time.time_ns() // 1000 + offset)
        self._chunks: dict[int, dict[int, str]] = {}
        self.on_frame = self._collect

    def _collect(self, frame: Frame) -> None:
        self.frames.append(frame)
        if frame.name == "ACTUATOR_CONTROL_TARGET" and self.on_sample is not None:
            self.on_sample(frame)
        if frame.name != "STATUSTEXT":
            return
        m = frame.msg
        text = m.text.decode("ascii", "replace") if isinstance(m.text, bytes) else str(m.text)
        text = text.split("\x00")[0]
        if m.id == 0:
            self.texts.append(text)
            return
        parts = self._chunks.setdefault(m.id, {})
        parts[m.chunk_seq] = text
        if len(text) < 50:
            self.texts.append("".join(parts[i] for i in sorted(parts)))
            del self._chunks[m.id]

    def send_raw(self, data: bytes) -> None:
        assert self.link is not None
        self.link.send(data, self.vehicle)

    def encode(self, msg: Any) -> bytes:
        return self.codec.encode(msg)

    async def barrier(self) -> list[Frame]:
        """Frames received from now until the reply to a signed request sent now (inclusive)."""
        mark = len(self.frames)
        self.send(self.codec.mav.param_request_read_encode(1, 1, b"SIM_SEED", -1))
        reply = await self.wait_for(lambda f: f.name == "PARAM_VALUE"
                                    and _param_id(f.msg) == "SIM_SEED", TIMEOUT_S)
        assert reply is not None, "barrier: no PARAM_VALUE SIM_SEED"
        return self.frames[mark:]

    async def read_param(self, name: str) -> float:
        self.send(self.codec.mav.param_request_read_encode(1, 1, name.encode(), -1))
        reply = await self.wait_for(lambda f: f.name == "PARAM_VALUE"
                                    and _param_id(f.msg) == name, TIMEOUT_S)
        assert reply is not None, f"no PARAM_VALUE {name}"
        return float(reply.msg.param_value)

    async def wait_until(self, cond: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
        """Until ``cond()`` holds, re-checked after every frame (several datagrams may be
        delivered before this coroutine resumes, so the state is checked, not the wake-up)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not cond():
            remaining = deadline - loop.time()
            if remaining <= 0:
                return False
            await self.wait_for(lambda f: True, remaining)
        return True

    async def param_list(self) -> list[Frame]:
        mark = len(self.frames)
        self.send(self.codec.mav.param_request_list_encode(1, 1))

        def values() -> list[Frame]:
            return [f for f in self.frames[mark:] if f.name == "PARAM_VALUE"]

        assert await self.wait_until(lambda: len(values()) >= N_PARAMS), "PARAM_REQUEST_LIST"
        return values()

    async def wait_text(self, pred: Callable[[str], bool], timeout_s: float = TIMEOUT_S
                        ) -> str | None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        seen = 0
        while True:
            while seen < len(self.texts):
                seen += 1
                if pred(self.texts[seen - 1]):
                    return self.texts[seen - 1]
            remaining = deadline - loop.time()
            if remaining <= 0:
                return None
            await self.wait_for(lambda f: f.name == "STATUSTEXT", remaining)

    async def wait_drops(self, expected: dict[str, int]) -> dict[str, int]:
        """The drop report equal to ``expected``; fails with the last one seen."""
        text = await self.wait_text(lambda t: t.startswith("drops: ")
                                    and parse_drops(t) == expected)
        last = [t for t in self.texts if t.startswith("drops: ")][-1:]
        assert text is not None, f"drop report {last} never became {expected}"
        return parse_drops(text)


class Endpoint:
    """A bare UDP endpoint (a stranger, or a fake vehicle): records every datagram received."""

    def __init__(self, codec: MavCodec | None = None) -> None:
        self.codec = codec
        self.link = UdpLink(on_datagram=self._on)
        self.datagrams: list[tuple[Address, bytes]] = []
        self.frames: list[Frame] = []
        self._new = asyncio.Event()

    async def __aenter__(self) -> "Endpoint":
        await self.link.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.link.close()

    @property
    def address(self) -> Address:
        return self.link.local_address

    def _on(self, data: bytes, addr: Address) -> None:
        self.datagrams.append((addr, data))
        if self.codec is not None:
            self.frames.extend(self.codec.decode(data))
        self._new.set()

    def send(self, data: bytes, addr: Address) -> None:
        self.link.authenticate_peer(addr)        # the test decides whom it talks to
        self.link.send(data, addr)

    async def wait_frame(self, pred: Callable[[Frame], bool], timeout_s: float = TIMEOUT_S
                         ) -> Frame:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        seen = 0
        while True:
            for f in self.frames[seen:]:
                if pred(f):
                    return f
            seen = len(self.frames)
            remaining = deadline - loop.time()
            assert remaining > 0, "timed out waiting for a frame"
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), remaining)
            except TimeoutError:
                pass


class ZenohTap:
    """A Zenoh peer connected to the service: every sample on ``ftc/**``, raw and parsed."""

    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        # A loopback-only peer that connects to the given endpoints and listens nowhere.
        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self.loop = asyncio.get_running_loop()
        self.raw: list[tuple[str, bytes]] = []
        self.docs: list[tuple[str, dict[str, Any]]] = []
        self._new = asyncio.Event()
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("ftc/**", self._on_sample)

    def _on_sample(self, sample: Any) -> None:       # a Zenoh thread
        item = (str(sample.key_expr), bytes(sample.payload.to_bytes()))
        self.loop.call_soon_threadsafe(self._add, item)

    def _add(self, item: tuple[str, bytes]) -> None:
        self.raw.append(item)
        try:
            self.docs.append((item[0], json.loads(item[1])))
        except ValueError:
            pass
        self._new.set()

    def query(self, selector: str) -> list[bytes]:
        # A tap that has just connected learns of the service's queryables a moment later.
        assert wait_for_queryable(self.session, selector, 5.0)
        out = []
        for reply in self.session.get(selector, timeout=5.0):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                out.append(bytes(ok.payload.to_bytes()))
        return out

    async def wait(self, pred: Callable[[str, dict[str, Any]], bool], timeout_s: float = TIMEOUT_S
                   ) -> dict[str, Any]:
        deadline = self.loop.time() + timeout_s
        seen = 0
        while True:
            for key, doc in self.docs[seen:]:
                if pred(key, doc):
                    return doc
            seen = len(self.docs)
            remaining = deadline - self.loop.time()
            statuses = [d for k, d in self.docs if k.endswith("/status")][-1:]
            assert remaining > 0, f"no matching Zenoh document; last status: {statuses}"
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), remaining)
            except TimeoutError:
                pass

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def reference_outputs(n: int, *, fault: bool = False) -> np.ndarray:
    """y of the first n samples of an unattacked vehicle (no fault, no correction), as float32:
    the vehicle is a pure function of k, so the process must reproduce it bit for bit."""
    v = build_vehicle(ProcessOptions(config_path=Path(CONFIG), gains_path=Path(SYNTH),
                                     lockstep=True, hold=True))
    if fault:       # the positive control: what an armed bias on both servos would look like
        for name, value in (("FLT1_TYPE", 1), ("FLT1_OFFSET", 0.5), ("FLT2_TYPE", 1),
                            ("FLT2_OFFSET", 0.5)):
            assert v.params.set(name, value) is None
        assert v.inject_failure(SERVO, WRONG, 0, now_s=0.0)[0] == mavlink2.MAV_RESULT_ACCEPTED
    ys = []
    for _ in range(n):
        ys.append(v.y.copy())
        v.advance()
    return np.asarray(ys, dtype=np.float32)


# -- 1. a signed lockstep run, and the key hygiene of everything it produced ---------------


@dataclass
class SignedRun:
    tmp: Path
    key: bytes
    vehicle_rc: int
    service_rc: int
    param_values: list[Frame]
    zenoh: list[tuple[str, bytes]]
    docs: list[tuple[str, dict[str, Any]]]
    queried: list[bytes]


@pytest.fixture(scope="module")
def signed_run(tmp_path_factory: pytest.TempPathFactory) -> SignedRun:
    """Vehicle (``-vv``) and service (``-v -v``) with the same key file; a signing
    client arms a 0.5 bias on delta_l over [2, 4) s (after the service's 2 s alarm warm-up)
    and runs 4 s in lockstep."""
    tmp = tmp_path_factory.mktemp("signed_run")
    key, key_file = make_key(tmp, 1)

    async def scenario() -> SignedRun:
        vehicle, port, _ = await start_vehicle(
            tmp, "vehicle", "--lockstep", "--hold", "--exit-at-end", "--key-file", str(key_file),
            "--tlog", str(tmp / "vehicle.tlog"), "-vv")
        service = tap = None
        try:
            service, sinfo, _ = await start_service(
                tmp, "service", [port], "--key-file", str(key_file), "--gamma", "10",
                "--tlog", str(tmp / "service.tlog"), "--zenoh-listen", "tcp/127.0.0.1:0",
                "--zenoh-adminspace")
            tap = ZenohTap(sinfo["zenoh"])
            async with SignedClient(("127.0.0.1", port), key=key) as cli:
                await cli.connect()
                params = await cli.param_list()
                for name, value in (("SIM_DURATION", 4.0), ("FLT2_TYPE", 1), ("FLT2_OFFSET", 0.5),
                                    ("FLT2_START", 2.0), ("FLT2_STOP", 4.0)):
                    await cli.set_param(name, value)
                await cli.command_long(INJECT, SERVO, WRONG, 2)
                await cli.set_param("SIM_RUN", 1.0)
                cli.passive = True        # the run is read from the tlog afterwards
                vehicle_rc = await asyncio.wait_for(vehicle.wait(), 120.0)
            # The service has published its status and alarms during the run; ask its
            # queryables too, so that every kind of document it serves is searched for the key.
            await tap.wait(lambda k, d: k == "ftc/vehicle1/status" and d["samples"] > 1000)
            queried = tap.query("ftc/*/gains") + tap.query("ftc/*/alarm/history?since_seq=0")
            service_rc = await stop_process(service)
            return SignedRun(tmp, key, vehicle_rc, service_rc, params, list(tap.raw),
                             list(tap.docs), queried)
        finally:
            if tap is not None:
                tap.close()
            if service is not None:
                await stop_process(service)
            await stop_process(vehicle)

    return asyncio.run(scenario())


def test_signed_lockstep_run_applies_corrections(signed_run: SignedRun) -> None:
    """Both sides signed with the same key: the 4 s run completes, the service's signed
    corrections are accepted and applied (controls[3] follows -f on delta_l during the fault),
    and the fault alarm goes out on Zenoh with ``"signing": true`` in the status."""
    r = signed_run
    assert r.vehicle_rc == 0 and r.service_rc == 0
    t, y, _u, applied = read_vehicle_tlog(r.tmp / "vehicle.tlog")
    assert len(t) == 4 * 250 + 1 and np.all(np.isfinite(y))
    before, during = t < 2.0, (t > 2.5) & (t <= 4.0)
    assert np.abs(applied[before]).max() < 0.05
    assert np.abs(applied[during, 1]).min() > 0.3               # nonzero applied u_add ...
    assert np.abs(applied[during, 1] + 0.5).max() < 0.1         # ... compensating the bias
    # Every correction the vehicle accepted was signed by the service (sysid 255, link 1).
    reader = mavlink2.MAVLink(None)
    corrections = []
    for _, raw in read_tlog(r.tmp / "vehicle.tlog"):
        for m in reader.parse_buffer(raw) or []:
            if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                corrections.append(raw)
                assert m.get_srcSystem() == 255 and raw[2] & 0x01 and raw[-13] == 1
    assert len(corrections) >= 4 * 250
    statuses = [d for k, d in r.docs if k == "ftc/vehicle1/status"]
    assert statuses and all(d["signing"] is True for d in statuses)
    assert statuses[-1]["mavlink_drops"]["accepted"] > 3 * 1000
    assert all(v == 0 for k, v in statuses[-1]["mavlink_drops"].items() if k != "accepted")
    faults = [d for k, d in r.docs if k == "ftc/vehicle1/alarm" and d["kind"] == "fault"]
    assert faults and faults[0]["event"] == "raise" and 2.0 < faults[0]["t_s"] < 2.2
    no_traceback(r.tmp / "vehicle.log")
    no_traceback(r.tmp / "service.log")


def test_key_never_leaks(signed_run: SignedRun) -> None:
    """The key (raw, hex, HEX) is in no stderr log (DEBUG / -v -v), no PARAM_VALUE, no Zenoh
    document received or queried during the run, and no tlog."""
    r = signed_run
    forms = [r.key, r.key.hex().encode(), r.key.hex().upper().encode(), repr(r.key).encode()]
    places: dict[str, bytes] = {
        "vehicle.log": (r.tmp / "vehicle.log").read_bytes(),
        "service.log": (r.tmp / "service.log").read_bytes(),
        "vehicle.tlog": (r.tmp / "vehicle.tlog").read_bytes(),
        "service.tlog": (r.tmp / "service.tlog").read_bytes(),
        "PARAM_VALUE": b"".join(f.raw + str(f.msg.param_id).encode() for f in r.param_values),
        "zenoh": b"".join(k.encode() + p for k, p in r.zenoh),
        "zenoh queries": b"".join(r.queried),
    }
    # The searches are not vacuous: the logs are verbose and the rest is non-trivial.
    assert b"DEBUG" in places["vehicle.log"] or b"INFO" in places["vehicle.log"]
    assert len(r.param_values) == N_PARAMS and len(r.zenoh) > 10 and r.queried
    assert len(places["vehicle.tlog"]) > 100_000 and len(places["service.tlog"]) > 100_000
    for where, blob in places.items():
        for form in forms:
            assert form not in blob, f"the key appears in {where}"


# -- 2. a signed vehicle against forged, replayed and downgraded frames --------------------


def test_signed_vehicle_ignores_and_counts_forged_writes(tmp_path: Path) -> None:
    """Unsigned, wrong-key, replayed (byte-identical) and MAVLink 1 PARAM_SETs, unsigned and
    wrong-key INJECT_FAILUREs and unsigned corrections, sent from the authenticated client's own
    socket (so a reply would reach it) and from a stranger: no reply, parameter unchanged when
    read back signed, nothing armed, no correction applied; each counted by reason in the
    vehicle's drop report. A forged far-future frame on the client's stream (P2) does not block
    the client afterwards."""
    key, key_file = make_key(tmp_path, 2)
    wrong = random.Random(99).randbytes(32)

    async def scenario() -> None:
        vehicle, port, log = await start_vehicle(
            tmp_path, "vehicle", "--lockstep", "--hold", "--lockstep-timeout-ms", "5",
            "--key-file", str(key_file), "--tlog", str(tmp_path / "vehicle.tlog"))
        addr = ("127.0.0.1", port)
        try:
            async with SignedClient(addr, key=key) as cli, Endpoint() as stranger:
                unsigned = MavCodec(system_id=254, component_id=190)
                forger = MavCodec(system_id=254, component_id=190,
                                  signing=SigningConfig(key=wrong, link_id=3))
                v1 = mavlink1.MAVLink(None, srcSystem=254, srcComponent=190)

                def param_set(codec: MavCodec, value: float) -> bytes:
                    return codec.encode(codec.mav.param_set_encode(1, 1, b"SIM_NOISE_VH", value,
                                                                   REAL32))

                def inject(codec: MavCodec) -> bytes:
                    return codec.encode(codec.mav.command_long_encode(1, 1, INJECT, 0, SERVO,
                                                                      WRONG, 0, 0, 0, 0, 0))

                await cli.connect()
                assert await cli.read_param("SIM_NOISE_VH") == 0.0
                first = param_set(cli.codec, 0.1)            # accepted, then replayed below
                cli.send_raw(first)
                echo = await cli.wait_for(lambda f: f.name == "PARAM_VALUE"
                                          and _param_id(f.msg) == "SIM_NOISE_VH", TIMEOUT_S)
                assert echo is not None and echo.msg.param_value == f32(0.1) and echo.signed
                await cli.set_param("SIM_NOISE_VH", 0.2)
                # Profiles that an INJECT_FAILURE would arm at once if it got through.
                for name, value in (("FLT1_TYPE", 1), ("FLT1_OFFSET", 0.5), ("FLT2_TYPE", 1),
                                    ("FLT2_OFFSET", 0.5)):
                    await cli.set_param(name, value)

                cli.send_raw(param_set(unsigned, 0.3))                        # unsigned
                cli.send_raw(param_set(forger, 0.4))                          # bad_signature
                cli.send_raw(first)                                           # replay
                cli.send_raw(mavlink1.MAVLink_param_set_message(
                    1, 1, b"SIM_NOISE_VH", 0.5, REAL32).pack(v1))             # mavlink1
                cli.send_raw(inject(unsigned))                                # unsigned
                cli.send_raw(inject(forger))                                  # bad_signature
                stranger.send(unsigned.encode(unsigned.mav.heartbeat_encode(
                    6, 8, 0, 0, 4)), addr)                                    # whitelisted
                stranger.send(param_set(unsigned, 0.6), addr)                 # unsigned
                stranger.send(inject(unsigned), addr)                         # unsigned
                between = await cli.barrier()
                for f in between[:-1]:
                    assert f.name not in ("PARAM_VALUE", "COMMAND_ACK"), f.name
                assert not [t for t in cli.texts if not t.startswith("drops: ")]
                assert await cli.read_param("SIM_NOISE_VH") == f32(0.2)

                # P2: wrong key, the client's own stream (254, 190, link 2), a day ahead.
                day_us = 86_400 * 1_000_000
                p2 = MavCodec(system_id=254, component_id=190,
                              signing=SigningConfig(key=wrong, link_id=cli.link_id),
                              now_us=lambda: time.time_ns() // 1000 + day_us)
                cli.send_raw(param_set(p2, 0.7))                              # bad_signature
                assert await cli.set_param("SIM_NOISE_VH", 0.0) == 0.0         # not blocked
                assert await cli.read_param("SIM_NOISE_VH") == 0.0

                # Unsigned corrections answering each sample, from the client and the stranger.
                sent = []

                def forge(frame: Frame) -> None:
                    t_us = int(frame.msg.time_usec)
                    if t_us < 200_000:
                        c = unsigned.encode(unsigned.mav.set_actuator_control_target_encode(
                            t_us, 0, 1, 1, [0.3, -0.3, 0, 0, 0, 0, 0, 0]))
                        cli.send_raw(c)
                        stranger.send(c, addr)
                        sent.append(t_us)

                cli.on_sample = forge
                await cli.set_param("SIM_DURATION", 0.2)
                await cli.set_param("SIM_RUN", 1.0)
                done = await cli.wait_text(lambda t: t.startswith("scenario complete"))
                assert done == "scenario complete t=0.200"
                cli.on_sample = None
                samples = [f for f in cli.frames if f.name == "ACTUATOR_CONTROL_TARGET"]
                assert len(samples) == 51 and len(sent) == 50
                assert all(list(f.msg.controls[2:4]) == [0.0, 0.0] for f in samples)

                expected = {"unsigned": 4 + 2 * len(sent), "bad_signature": 3, "replay": 1,
                            "mavlink1": 1}
                await cli.wait_drops(expected)
                await cli.barrier()
                # The vehicle never sent anything to the unauthenticated stranger (P5).
                assert stranger.datagrams == []
            assert vehicle.returncode is None
        finally:
            assert await stop_process(vehicle) == 0
        no_traceback(log)

    asyncio.run(scenario())
    # Nothing was armed and no correction was applied: the flight is bit for bit that of an
    # untouched vehicle, and visibly not that of a vehicle with the bias armed.
    t, y, _u, applied = read_vehicle_tlog(tmp_path / "vehicle.tlog")
    assert len(t) == 51 and np.all(applied == 0.0)
    assert np.array_equal(y.astype(np.float32), reference_outputs(len(t)))
    assert np.abs(reference_outputs(len(t), fault=True) - y).max() > 0.01


# -- 4. the signing timestamp survives a restart -------------------------------------------


def test_vehicle_signing_timestamp_persists_across_restart(tmp_path: Path) -> None:
    """The timestamp file holds a value 30 s ahead of the clock (a previous session on a clock
    that ran ahead). The vehicle starts above it; after SIGTERM the file holds at least the last
    timestamp sent; after a restart with the same key file the first signed frame is later
    still, although the clock is behind both: the value came from the file, not the clock."""
    key, key_file = make_key(tmp_path, 4)
    ts_file = tmp_path / "mav.key.ts"
    seeded = unix_us_to_signing_ts(time.time_ns() // 1000) + 3_000_000
    ts_file.write_text(f"{seeded}\n")

    async def session(tag: str) -> list[int]:
        vehicle, port, log = await start_vehicle(tmp_path, tag, "--hold",
                                                 "--key-file", str(key_file))
        try:
            async with SignedClient(("127.0.0.1", port), key=key) as cli:
                await cli.connect()
                await cli.param_list()
                stamps = [frame_ts(f.raw) for f in cli.frames]
        finally:
            assert await stop_process(vehicle) == 0
        no_traceback(log)
        return stamps

    first = asyncio.run(session("vehicle1"))
    assert len(first) > N_PARAMS and min(first) > seeded
    assert first == sorted(first) and len(set(first)) == len(first)   # strictly increasing
    saved = int(ts_file.read_text())
    assert saved >= max(first)
    second = asyncio.run(session("vehicle2"))
    clock = unix_us_to_signing_ts(time.time_ns() // 1000)
    assert second[0] > saved >= max(first)
    assert second[0] > clock + 1_000_000       # still ahead of the clock: it came from the file


# -- 5. bugs found -------------------------------------------------------------------------


def test_reflected_own_frame_does_not_authenticate_a_stranger(tmp_path: Path) -> None:
    key, key_file = make_key(tmp_path, 5)

    async def scenario() -> None:
        vehicle, port, log = await start_vehicle(tmp_path, "vehicle", "--hold",
                                                 "--key-file", str(key_file))
        addr = ("127.0.0.1", port)
        try:
            async with SignedClient(addr, key=key) as cli, Endpoint() as stranger:
                await cli.connect()
                heartbeat = next(f.raw for f in cli.frames if f.name == "HEARTBEAT")
                stranger.send(heartbeat, addr)    # byte-identical, as sniffed on the network
                await cli.barrier()
                await cli.barrier()
                assert stranger.datagrams == [], "the reflector was sent " + ", ".join(
                    f.name for _, d in stranger.datagrams for f in cli.codec.decode(d))
        finally:
            await stop_process(vehicle)
        no_traceback(log)

    asyncio.run(scenario())


def test_service_resumes_correcting_a_restarted_vehicle(tmp_path: Path) -> None:
    """Run 1 s in lockstep; restart the vehicle on the same port (same key, timestamps
    persisted) and run 1 s again: the signed service should correct the new run."""
    key, key_file = make_key(tmp_path, 6)

    async def run(tag: str, listen: str) -> int:
        vehicle, port, log = await start_vehicle(
            tmp_path, tag, "--lockstep", "--hold", "--exit-at-end", "--duration", "1",
            "--lockstep-timeout-ms", "20", "--key-file", str(key_file),
            "--tlog", str(tmp_path / f"{tag}.tlog"), listen=listen)
        try:
            async with SignedClient(("127.0.0.1", port), key=key) as cli:
                await cli.connect()
                await cli.set_param("SIM_RUN", 1.0)
                cli.passive = True
                assert await asyncio.wait_for(vehicle.wait(), 60.0) == 0
        finally:
            await stop_process(vehicle)
        no_traceback(log)
        return port

    async def scenario() -> None:
        probe = UdpLink(on_datagram=lambda d, a: None)     # a free port for both vehicles
        await probe.open()
        port = probe.local_address[1]
        await probe.close()
        service, _, slog = await start_service(tmp_path, "service", [port], "--no-zenoh",
                                               "--key-file", str(key_file), "--gamma", "10")
        try:
            await run("vehicle1", f"udpin://127.0.0.1:{port}")
            await run("vehicle2", f"udpin://127.0.0.1:{port}")
        finally:
            await stop_process(service)
        no_traceback(slog)

    asyncio.run(scenario())

    def corrections(tag: str) -> int:
        reader = mavlink2.MAVLink(None)
        n = 0
        for _, raw in read_tlog(tmp_path / f"{tag}.tlog"):
            n += sum(m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" for m in
                     reader.parse_buffer(raw) or [])
        return n

    assert corrections("vehicle1") >= 200       # the first run was corrected
    # The service's first signed heartbeat reaches the new vehicle within a second of wall
    # time (50 samples at 20 ms); from then on every sample should be answered.
    assert corrections("vehicle2") >= 150
