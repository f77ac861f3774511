"""A seeded fuzz of both processes' UDP ports: requirement 4 of ``/work/shared/RELIABILITY.md``.

A signed deployment (one key file for ``sim-vehicle`` and ``gcs-service run``) is attacked from
a fuzzer socket with a seeded mix of datagrams, to the vehicle's port and to the service's:

* random bytes; mutated copies of real frames with the CRC recomputed (valid CRC);
* frames signed with a wrong key (also impersonating the legitimate streams, and a day ahead:
  trap P2); replays of validly signed frames; reflections of the target's own frames;
* unsigned PARAM_SET / COMMAND_LONG MAV_CMD_INJECT_FAILURE / SET_ACTUATOR_CONTROL_TARGET and
  unsigned telemetry; unsigned HEARTBEAT / RADIO_STATUS (whitelisted: accepted, never acted on);
* MAVLink 1 frames; truncated frames; multi-frame datagrams (forged telemetry triplets too).

Phases, all on one vehicle and one service:

``V``  the vehicle holds; the fuzz goes to it in batches, each closed by a barrier (a signed
       PARAM_REQUEST_READ of the client, answered after everything sent before it);
``R``  a 0.2 s lockstep run answered by the signed client with zero corrections, while the
       fuzzer sends forged corrections (and everything else) for every sample;
``S``  the service starts (the fuzzer's address is one of its configured vehicles, so its
       datagrams reach the codec; a stranger's are counted as foreign) and corrects a further
       lockstep run while both ports are fuzzed.

What "not acted upon" means here, each observable and each able to fail:

* parameters read back signed at the end equal those set by the client (a forged PARAM_SET of
  SIM_WDOG_MS, SIM_RUN, ... did not land), and no forged write or command got a reply;
* with the fault profiles ready to arm (FLTi_TYPE = 1, FLT3_GAIN != 0), phase R's outputs equal
  bit for bit those of an untouched vehicle (no fault armed, no forged correction applied) and
  visibly differ from a vehicle with the bias armed;
* every frame either codec accepted (its ``.tlog``) that is not an unsigned HEARTBEAT or
  RADIO_STATUS verifies with the key (checked here with hashlib), belongs to a legitimate
  stream, and is strictly newer than the previous one on its stream (no replay accepted);
* the vehicle's correction guard saw no forged correction (no out_of_order, future,
  wrong_target... counts), the service created no channel for a forged system id, rejected
  no sample on the real vehicle's channel and sent corrections only for authentic samples;
* the drop counters rose by reason: at least one per datagram whose fate is certain, and
  exactly as many ``replay`` drops as replays sent. The final counts are read after a sentinel,
  a validly signed frame of a new stream 2 minutes old (``stale_stream``, which nothing else
  can produce), sent last: a report that counts it counts everything before it.

Valid traffic keeps being served: the barriers, the lockstep runs (every sample answered), the
service's corrections, the final signed parameter read. No Traceback in either process's
stderr, both alive at the end, both exit 0 on SIGTERM.

A smaller unsigned deployment of the service is fuzzed on its own (the vehicle's unsigned fuzz
is ``test_vehicle_process.py::test_fuzzed_datagrams_leave_the_vehicle_serving``).

The same harness runs at a large count in ``bench/bench_fuzz.py``. Deterministic: seeded RNG,
127.0.0.1 and OS-chosen ports, no sleeps; every wait is on a reply, with a timeout.
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import random
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mavlink1  # type: ignore[import-untyped]
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.config import load_vehicle_config
from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.mavlink.signing import SigningConfig
from ftc_common.mavlink.tlog import read_tlog
from gcs_service.runs.live import stop_process, read_vehicle_tlog
from gcs_service.runs.mavclient import _param_id
from test_signing_e2e import (CONFIG, INJECT, MOTOR, REAL32, SERVO, TIMEOUT_S, WRONG, Endpoint,
                              SignedClient, ZenohTap, f32, frame_ts, make_key, parse_drops,
                              reference_outputs, start_service, start_vehicle)
from support import fix_crc
from support import telemetry_at_rest as telemetry

DT_US = 4000                                     # 250 Hz in config/vtol.toml
PROFILES = (("FLT1_TYPE", 1.0), ("FLT1_OFFSET", 0.5), ("FLT2_TYPE", 1.0), ("FLT2_OFFSET", 0.5),
            ("FLT3_GAIN", 0.5))
"""Ready to arm: any INJECT_FAILURE (servo or motor, WRONG) that got through would arm a fault."""
WHITELIST = ("HEARTBEAT", "RADIO_STATUS")
CORRECTION_REASONS = ("wrong_target", "wrong_group", "future", "stale", "out_of_order",
                      "non_finite", "wrong_size")
"""Vehicle-layer and guard drops: only a correction that passed the codec can cause them."""
CODEC_REASONS = ("crc", "bad_data", "truncated", "mavlink1", "unsigned", "bad_signature",
                 "replay", "stale_stream", "unknown_id", "own_frame", "internal_error")
HOSTILE = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 0.0, -1.0, 30.0, 1e6, 65535.0)
DAY_US = 86_400 * 1_000_000
SERVICE_IDS = (255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
BARRIER_SYSID = 42                                # the fuzzer's signed fake vehicle, for barriers
FINAL_WAIT_S = 5.0        # for what is due within a tick (1 s) of the last barrier


# -- datagram construction -----------------------------------------------------------------


def mutate(rng: random.Random, frame: bytes) -> bytes:
    """1-5 bytes XORed (header included, the magic rarely), CRC recomputed 9 times in 10; never
    the input itself (so a mutated signed frame can never verify)."""
    b = bytearray(frame)
    for _ in range(rng.randint(1, 5)):
        b[rng.randrange(0 if rng.random() < 0.05 else 1, len(b))] ^= rng.randrange(1, 256)
    if rng.random() < 0.9:
        fix_crc(b)
    while bytes(b) == frame:        # e.g. only the CRC was hit and fix_crc restored it
        b[rng.randrange(1, min(len(b), 10))] ^= rng.randrange(1, 256)
        fix_crc(b)
    return bytes(b)


def hostile(rng: random.Random, small: float = 10.0) -> float:
    return rng.choice(HOSTILE) if rng.random() < 0.4 else rng.uniform(-small, small)


def vehicle_message(mod: Any, rng: random.Random, t_us: int, kind: str, names: list[str]) -> Any:
    """A message a forger would send a vehicle: writes, fault commands, corrections for the
    current sample, reads; or (``kind == "whitelisted"``) HEARTBEAT / RADIO_STATUS."""
    if kind == "whitelisted":
        if rng.random() < 0.7:
            return mod.MAVLink_heartbeat_message(rng.choice((6, 1, 21)), 8, 0, 0, 4, 3)
        return mod.MAVLink_radio_status_message(200, 190, 100, 50, 50, 0, 0)
    tgt = rng.choice(((1, 1), (0, 0), (1, 0)))
    r = rng.random()
    if r < 0.3:
        value = hostile(rng, 1e3)
        if rng.random() < 0.3:           # the writes that would matter most
            name, value = rng.choice((("SIM_WDOG_MS", 30.0), ("SIM_RUN", 1.0),
                                      ("UADD_LIM_C", 0.0), ("SIM_NOISE_VH", 0.5),
                                      ("FLT1_OFFSET", 2.0), ("SIM_DURATION", 0.0)))
        else:
            name = rng.choice(names)
        return mod.MAVLink_param_set_message(*tgt, name.encode(), value, REAL32)
    if r < 0.55:
        command = INJECT if rng.random() < 0.9 else rng.randrange(0, 65536)
        unit = rng.choice((SERVO, SERVO, MOTOR, rng.randrange(0, 256)))
        ftype = rng.choice((WRONG, WRONG, 7, 0))
        return mod.MAVLink_command_long_message(*tgt, command, rng.randint(0, 3), unit, ftype,
                                                rng.choice((0, 1, 2)), 0, 0, 0, 0)
    if r < 0.9:
        if rng.random() < 0.7:
            controls = [0.3, -0.3] + [0.0] * 6
        else:
            controls = [hostile(rng) for _ in range(8)]
        t = t_us if rng.random() < 0.8 else rng.randrange(0, 1 << 40)
        return mod.MAVLink_set_actuator_control_target_message(t, 0, 1, 1, controls)
    if r < 0.95:
        return mod.MAVLink_param_request_list_message(*tgt)
    return mod.MAVLink_param_request_read_message(*tgt, rng.choice(names).encode(), -1)


def service_message(mod: Any, rng: random.Random, t_us: int, kind: str, names: list[str]) -> Any:
    """A message a forger would send the service: telemetry parts of the current sample (or any
    time), with wild values; commands; or HEARTBEAT / RADIO_STATUS."""
    if kind == "whitelisted":
        return vehicle_message(mod, rng, t_us, kind, names)
    t = t_us if rng.random() < 0.7 else rng.randrange(0, 1 << 32) * 1000
    t_ms = (t // 1000) & 0xFFFFFFFF
    r = rng.random()
    if r < 0.3:
        return mod.MAVLink_attitude_message(t_ms, hostile(rng), hostile(rng), hostile(rng),
                                            hostile(rng), hostile(rng), hostile(rng))
    if r < 0.6:
        return mod.MAVLink_local_position_ned_message(t_ms, *(hostile(rng) for _ in range(6)))
    if r < 0.9:
        return mod.MAVLink_actuator_control_target_message(t, 0, [hostile(rng) for _ in range(8)])
    return vehicle_message(mod, rng, t_us, "write", names)


def triplet(encode: Callable[[Any], bytes], mod: Any, rng: random.Random, t_us: int) -> bytes:
    """A complete telemetry sample (the three frames the service pairs) with random values."""
    vals = [rng.uniform(-1.0, 1.0) for _ in range(5)]
    return b"".join((
        encode(mod.MAVLink_attitude_message(t_us // 1000, 0.0, vals[0], 0.0, 0.0, vals[1], 0.0)),
        encode(mod.MAVLink_local_position_ned_message(t_us // 1000, 0, 0, 0, vals[2], 0, vals[3])),
        encode(mod.MAVLink_actuator_control_target_message(t_us, 0, [vals[4]] + [0.0] * 7))))


def hmac_ok(key: bytes, raw: bytes) -> bool:
    """An independent check of a MAVLink 2 signature (not the codec's)."""
    return (len(raw) > 13 and raw[0] == 0xFD and bool(raw[2] & 0x01)
            and hashlib.sha256(key + raw[:-6]).digest()[:6] == raw[-6:])


def stale_sentinel(key: bytes, sys_id: int, msg: Callable[[Any], Any]) -> bytes:
    """A frame signed with the right key on a new stream 2 minutes behind: ``stale_stream``."""
    codec = MavCodec(system_id=sys_id, component_id=1, signing=SigningConfig(key=key, link_id=9),
                     now_us=lambda: time.time_ns() // 1000 - 120_000_000)
    return codec.encode(msg(codec.mav))


@dataclass
class Target:
    """What a fuzzer needs to know about the process it attacks."""

    name: str
    own_ids: tuple[int, int]
    impostors: tuple[tuple[int, int, int], ...]
    """(sysid, compid, link_id) of the forgers; they impersonate the legitimate streams too."""
    message: Callable[[Any, random.Random, int, str, list[str]], Any]
    triplet_sysids: tuple[int, ...] = ()
    required: bool = True
    """Signing required: the fate of clean forgeries is certain."""


# Categories and their weights in the mix.
MIX = (("random", 10), ("mutated", 30), ("wrong_key", 10), ("future_key", 3), ("replay", 8),
       ("reflected", 5), ("unsigned", 12), ("whitelisted", 4), ("mavlink1", 6),
       ("truncated", 6), ("multi", 6))
CLEAN = ("wrong_key", "future_key", "replay", "reflected", "unsigned", "whitelisted",
         "mavlink1")


class Mix:
    """Seeded hostile datagrams for one target. Counts what it sent by category and, where the
    fate is certain (signing required), the drops it must cause by reason (``expected``: at
    least that many; for ``replay`` exactly)."""

    def __init__(self, target: Target, rng: random.Random, wrong_key: bytes,
                 names: list[str]) -> None:
        self.target, self.rng, self.wrong_key = target, rng, wrong_key
        self.names = names or ["SIM_WDOG_MS", "SIM_RUN", "FLT1_TYPE"]
        now = lambda: time.time_ns() // 1000           # noqa: E731
        ahead = lambda: time.time_ns() // 1000 + DAY_US  # noqa: E731
        ids = target.impostors
        self.unsigned = [MavCodec(system_id=s, component_id=c) for s, c, _ in ids]
        self.forgers = [MavCodec(system_id=s, component_id=c, now_us=now,
                                 signing=SigningConfig(key=wrong_key, link_id=ln))
                        for s, c, ln in ids]
        self.future = [MavCodec(system_id=s, component_id=c, now_us=ahead,
                                signing=SigningConfig(key=wrong_key, link_id=ln))
                       for s, c, ln in ids]
        self.v1 = [mavlink1.MAVLink(None, srcSystem=s, srcComponent=c) for s, c, _ in ids]
        self.replay_pool: list[bytes] = []
        """Validly signed frames older than the newest the target has processed on their
        stream: their only fault is their timestamp."""
        self.own_pool: list[tuple[bytes, int]] = []
        """Frames the target itself sent, with their signing timestamps (reflections)."""
        self._own_last: int | None = None
        self.t_us = 0
        self.sent: Counter[str] = Counter()
        self.expected: Counter[str] = Counter()
        self.datagrams = 0
        self.bytes = 0
        cats, weights = zip(*MIX)
        self._cats, self._weights = list(cats), list(weights)

    def _msg(self, mod: Any, kind: str) -> Any:
        return self.target.message(mod, self.rng, self.t_us, kind, self.names)

    def _kind(self) -> str:
        return "whitelisted" if self.rng.random() < 0.15 else "write"

    def _clean(self, cat: str) -> tuple[bytes, Counter[str]]:
        rng, t = self.rng, self.target
        if cat == "replay" and not self.replay_pool or cat == "reflected" and not self.own_pool:
            cat = "wrong_key"
        if cat in ("wrong_key", "future_key"):
            codec = rng.choice(self.forgers if cat == "wrong_key" else self.future)
            return codec.encode(self._msg(mavlink2, self._kind())), Counter(bad_signature=1)
        if cat == "replay":
            return rng.choice(self.replay_pool), Counter(replay=1)
        if cat == "reflected":
            raw, ts = rng.choice(self.own_pool)
            # The target never receives its own stream otherwise: the first reflection (and
            # any newer one) passes the replay window and is then refused as its own frame.
            if self._own_last is None or ts > self._own_last:
                self._own_last = ts
                return raw, Counter(own_frame=1)
            return raw, Counter(replay=1)
        if cat == "unsigned":
            codec = rng.choice(self.unsigned)
            return codec.encode(self._msg(mavlink2, "write")), Counter(unsigned=int(t.required))
        if cat == "whitelisted":
            codec = rng.choice(self.unsigned)
            return codec.encode(self._msg(mavlink2, "whitelisted")), Counter(accepted=1)
        assert cat == "mavlink1"
        packer = rng.choice(self.v1)
        return self._msg(mavlink1, self._kind()).pack(packer), Counter(mavlink1=int(t.required))

    def _any_frame(self) -> bytes:
        """A well-formed frame of any kind, without changing the prediction state."""
        rng = self.rng
        r = rng.random()
        if r < 0.25 and self.replay_pool:
            return rng.choice(self.replay_pool)
        if r < 0.4 and self.own_pool:
            return rng.choice(self.own_pool)[0]
        if r < 0.6:
            return rng.choice(self.forgers).encode(self._msg(mavlink2, self._kind()))
        if r < 0.8:
            return rng.choice(self.unsigned).encode(self._msg(mavlink2, self._kind()))
        return self._msg(mavlink1, self._kind()).pack(rng.choice(self.v1))

    def _random(self) -> bytes:
        rng = self.rng
        n = rng.choice((rng.randrange(1, 64), rng.randrange(64, 600), rng.randrange(600, 2100)))
        data = bytearray(rng.randbytes(n))
        if rng.random() < 0.4:
            data[0] = rng.choice((0xFD, 0xFE))
        return bytes(data)

    def _triplet(self) -> tuple[bytes, Counter[str]]:
        rng = self.rng
        sys_id = rng.choice(self.target.triplet_sysids)
        t_us = self.t_us + DT_US * rng.randint(0, 2)
        if rng.random() < 0.5:
            codec = MavCodec(system_id=sys_id, component_id=1)
            reason = "unsigned"
        else:
            codec = MavCodec(system_id=sys_id, component_id=1,
                             signing=SigningConfig(key=self.wrong_key, link_id=0))
            reason = "bad_signature"
        data = triplet(codec.encode, mavlink2, rng, t_us)
        return data, Counter({reason: 3 if self.target.required else 0})

    def item(self, cat: str) -> tuple[bytes, Counter[str]]:
        rng = self.rng
        if cat == "random":
            return self._random(), Counter()
        if cat == "mutated":
            return mutate(rng, self._any_frame()), Counter()
        if cat == "truncated":
            raw = self._any_frame()
            return raw[:rng.randrange(1, len(raw))], Counter(truncated=1)
        if cat == "multi":
            parts, exp = [], Counter()
            for _ in range(rng.randint(2, 4)):
                if self.target.triplet_sysids and rng.random() < 0.3:
                    data, e = self._triplet()
                else:
                    data, e = self._clean(rng.choice(CLEAN))
                parts.append(data)
                exp += e
            tail = rng.random()
            if tail < 0.3:
                data, e = self.item("truncated")
                parts.append(data)
                exp += e
            elif tail < 0.5:             # a tail whose fate is unknown: nothing follows it
                parts.append(self.item(rng.choice(("random", "mutated")))[0])
            return b"".join(parts), exp
        return self._clean(cat)

    def next(self) -> bytes:
        cat = self.rng.choices(self._cats, self._weights)[0]
        data, exp = self.item(cat)
        self.count(cat, data, exp)
        return data

    def count(self, cat: str, data: bytes, exp: Counter[str] | None = None) -> None:
        self.sent[cat] += 1
        self.datagrams += 1
        self.bytes += len(data)
        if exp:
            self.expected.update(exp)


def vehicle_target(names: list[str]) -> Target:
    # The client's stream (254, 190, link 2), the service's (255, 190, link 1), a stranger.
    return Target("vehicle", (1, 1), ((254, 190, 2), (255, 190, 1), (200, 1, 3)),
                  vehicle_message)


def service_target(required: bool = True) -> Target:
    """The vehicle's stream (1, 1, link 0), the fuzzer's signed fake vehicle, strangers.
    Without signing the fake vehicle is not impersonated: its barrier samples must stay in
    order (a forged sample at the barrier's time would be processed, by design)."""
    ids = ((1, 1, 0), (BARRIER_SYSID, 1, 0), (9, 1, 0), (3, 1, 2))
    if not required:
        ids = tuple(i for i in ids if i[0] != BARRIER_SYSID)
    return Target("service", SERVICE_IDS, ids, service_message,
                  triplet_sysids=tuple(i[0] for i in ids), required=required)


# -- tlog analysis -------------------------------------------------------------------------


@dataclass
class TlogAudit:
    """Received frames in a process's tlog (= accepted by its codec), judged independently."""

    received: Counter[str] = field(default_factory=Counter)
    whitelisted_unsigned: Counter[str] = field(default_factory=Counter)
    forged: list[str] = field(default_factory=list)
    """Accepted frames that are neither authentic on a legitimate stream nor whitelisted."""
    replayed: list[str] = field(default_factory=list)
    """Authentic frames not newer than the previous accepted one on their stream."""
    corrections_from: Counter[tuple[int, int]] = field(default_factory=Counter)


def audit_tlog(path: Path, key: bytes, own_ids: tuple[int, int],
               legit: set[tuple[int, int, int]]) -> TlogAudit:
    out = TlogAudit()
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    last: dict[tuple[int, int, int], int] = {}
    for _t, raw in read_tlog(path):
        msgs = [m for m in parser.parse_buffer(raw) or [] if m.get_type() != "BAD_DATA"]
        if not msgs:
            out.forged.append(f"undecodable {raw[:12].hex()}")
            continue
        m = msgs[0]
        ids = (m.get_srcSystem(), m.get_srcComponent())
        if ids == own_ids:
            continue                                    # sent by the process itself
        name = m.get_type()
        out.received[name] += 1
        signed = raw[0] == 0xFD and bool(raw[2] & 0x01)
        if not signed:
            if name in WHITELIST:
                out.whitelisted_unsigned[name] += 1
            else:
                out.forged.append(f"unsigned {name} from {ids}")
            continue
        stream = (*ids, raw[-13])
        if stream not in legit or not hmac_ok(key, raw):
            out.forged.append(f"{name} from {stream}: not authentic")
            continue
        ts = frame_ts(raw)
        if stream in last and ts <= last[stream]:
            out.replayed.append(f"{name} from {stream} at ts {ts} <= {last[stream]}")
        last[stream] = ts
        if name == "SET_ACTUATOR_CONTROL_TARGET":
            out.corrections_from[ids] += 1
    return out


def tracebacks(log: Path) -> int:
    return log.read_text(errors="replace").count("Traceback")


# -- the signed deployment -----------------------------------------------------------------


@dataclass
class FuzzSettings:
    vehicle_count: int = 600
    """Datagrams to the vehicle, about: 50 % in phase V, 20 % in R, 30 % in S."""
    service_count: int = 500
    """Datagrams to the service (phase S)."""
    seed: int = 1
    batch: int = 50


@dataclass
class FuzzResult:
    settings: FuzzSettings
    key: bytes
    vehicle_mix: Mix
    service_mix: Mix
    vehicle_log: Path
    service_log: Path
    vehicle_tlog: Path
    service_tlog: Path
    names: list[str]
    baseline: dict[str, float]
    final_params: dict[str, float]
    expected_params: dict[str, float]
    unexpected_replies: list[str]
    texts: list[str]
    vehicle_drops: dict[str, int]
    service_status: dict[str, Any]
    vehicle1_status: dict[str, Any]
    zenoh_vehicles: set[str]
    foreign_sent: int
    barrier_sent: int
    barrier_answered: int
    corrections_to_fuzzer: Counter[int]
    from_vehicle_to_fuzzer: int
    """Datagrams the vehicle sent the fuzzer, less the notice to the stale sentinel's sender."""
    stranger_received: int
    r_samples: int
    s_samples: int
    """Samples the vehicle sent in phase S (from its tlog)."""
    alive: dict[str, bool]
    returncodes: dict[str, int]
    wall_s: dict[str, float]
    harness_errors: list[str] = field(default_factory=list)
    phase_v_datagrams: int = 0
    vehicle_audit: TlogAudit | None = None
    service_audit: TlogAudit | None = None


S_BATCH = 20
"""Phase S: datagrams to the service between two of the fuzzer's barrier samples."""


def _split(settings: FuzzSettings, r_samples: int) -> tuple[int, int, int]:
    """(V datagrams, R datagrams per sample, S datagrams to the vehicle per service batch)."""
    vc, sc = settings.vehicle_count, settings.service_count
    per_r = max(1, round(0.2 * vc / r_samples))
    per_sv = max(1, round(0.3 * vc / math.ceil(sc / S_BATCH)))
    v = max(settings.batch, vc - (per_r + 1) * r_samples - per_sv * math.ceil(sc / S_BATCH))
    return v, per_r, per_sv


async def run_signed_fuzz(tmp: Path, settings: FuzzSettings) -> FuzzResult:
    """Phases V, R and S (module docstring) on a fresh signed vehicle and service."""
    rng = random.Random(settings.seed)
    key, key_file = make_key(tmp, 1000 + settings.seed)
    wrong = random.Random(settings.seed + 7).randbytes(32)
    r_samples = 50                                  # phase R: t = 0 .. 0.2 s (51 samples)
    n_v, per_r, per_sv = _split(settings, r_samples)
    r_end_us = r_samples * DT_US
    walls: dict[str, float] = {}
    vtlog, stlog = tmp / "vehicle.tlog", tmp / "service.tlog"
    barrier_codec = MavCodec(system_id=BARRIER_SYSID, component_id=1,
                             signing=SigningConfig(key=key, link_id=0))
    vehicle, vport, vlog = await start_vehicle(
        tmp, "vehicle", "--lockstep", "--hold", "--lockstep-timeout-ms", "200",
        "--key-file", str(key_file), "--tlog", str(vtlog))
    vaddr = ("127.0.0.1", vport)
    service = tap = None
    slog = tmp / "service.log"
    try:
        async with SignedClient(vaddr, key=key) as cli, Endpoint(barrier_codec) as fuzzer, \
                Endpoint() as stranger:
            # -- set up: fault profiles ready to arm; captured signed frames -----------------
            await cli.connect()
            names = [_param_id(f.msg) for f in await cli.param_list()]
            for name, value in PROFILES:
                await cli.set_param(name, value)
            noise0 = await cli.read_param("SIM_NOISE_VH")
            first = cli.encode(cli.codec.mav.param_set_encode(1, 1, b"SIM_NOISE_VH", 0.1, REAL32))
            cli.send_raw(first)                      # delivered, echoed, undone, replayed later
            echo = await cli.wait_for(lambda f: f.name == "PARAM_VALUE"
                                      and _param_id(f.msg) == "SIM_NOISE_VH", TIMEOUT_S)
            assert echo is not None and echo.msg.param_value == f32(0.1)
            await cli.set_param("SIM_NOISE_VH", noise0)
            mav = cli.codec.mav
            # Signed with the key, never delivered: older than all the client sends from now.
            never = [cli.encode(m) for m in (
                mav.param_set_encode(1, 1, b"SIM_WDOG_MS", 30.0, REAL32),
                mav.param_set_encode(1, 1, b"SIM_RUN", 1.0, REAL32),
                mav.param_set_encode(0, 0, b"UADD_LIM_C", 0.0, REAL32),
                mav.command_long_encode(1, 1, INJECT, 0, SERVO, WRONG, 0, 0, 0, 0, 0),
                mav.command_long_encode(1, 1, INJECT, 0, MOTOR, WRONG, 0, 0, 0, 0, 0))]
            precorr = [cli.encode(mav.set_actuator_control_target_encode(
                k * DT_US, 0, 1, 1, [0.3, -0.3, 0, 0, 0, 0, 0, 0]))
                for k in range(r_samples + 200)]
            baseline = {_param_id(f.msg): float(f.msg.param_value) for f in await cli.param_list()}
            assert baseline["SIM_NOISE_VH"] == noise0 and baseline["FLT1_TYPE"] == 1.0

            vm = Mix(vehicle_target(names), random.Random(rng.random()), wrong, names)
            vm.replay_pool = [first, *never, *precorr]
            seen_v = 0

            def refresh_vehicle_pool() -> None:
                nonlocal seen_v
                for f in cli.frames[seen_v:]:
                    if f.signed and f.sys_id == 1:
                        vm.own_pool.append((f.raw, frame_ts(f.raw)))
                seen_v = len(cli.frames)

            unexpected: list[str] = []

            def judge(frames: list[Frame]) -> None:
                for f in frames[:-1]:
                    if f.name in ("PARAM_VALUE", "COMMAND_ACK", "ACTUATOR_CONTROL_TARGET"):
                        unexpected.append(f"{f.name} during phase V")

            # -- phase V: the vehicle holds --------------------------------------------------
            t0 = time.perf_counter()
            sent = 0
            while sent < n_v:
                refresh_vehicle_pool()
                for _ in range(min(settings.batch, n_v - sent)):
                    fuzzer.send(vm.next(), vaddr)
                    sent += 1
                judge(await cli.barrier())
            walls["V"] = time.perf_counter() - t0

            # -- phase R: lockstep, answered by the client with signed zero corrections -----
            def on_r(frame: Frame) -> None:
                t = int(frame.msg.time_usec)
                if t >= r_end_us:
                    return
                refresh_vehicle_pool()
                vm.t_us = t
                data = precorr[t // DT_US]           # this very sample, validly signed, replayed
                fuzzer.send(data, vaddr)
                vm.count("replay", data, Counter(replay=1))
                for _ in range(per_r):
                    fuzzer.send(vm.next(), vaddr)
                cli.send(mav.set_actuator_control_target_encode(t, 0, 1, 1, [0.0] * 8))

            t0 = time.perf_counter()
            cli.on_sample = on_r
            await cli.set_param("SIM_DURATION", r_end_us / 1e6)
            await cli.set_param("SIM_RUN", 1.0)
            done = await cli.wait_text(lambda t: t.startswith("scenario complete"))
            assert done == f"scenario complete t={r_end_us / 1e6:.3f}", done
            cli.on_sample = None
            walls["R"] = time.perf_counter() - t0

            # -- phase S: the service joins; both ports fuzzed -------------------------------
            service, sinfo, slog = await start_service(
                tmp, "service", [vport, fuzzer.address[1]], "--key-file", str(key_file),
                "--gamma", "10", "--tlog", str(stlog), "--zenoh-listen", "tcp/127.0.0.1:0",
                "--zenoh-adminspace")
            saddr = ("127.0.0.1", int(sinfo["port"]))
            tap = ZenohTap(sinfo["zenoh"])
            sm = Mix(service_target(), random.Random(rng.random()), wrong, names)
            act_ts: dict[int, int] = {}              # sample time -> signing ts of its frames
            vehicle_frames: list[tuple[bytes, int]] = []
            seen_docs = seen_fuzz = seen_frames = 0
            processed_ts = -1
            barrier_k = 0
            foreign = 0

            def send_barrier() -> None:
                nonlocal barrier_k
                data = telemetry(barrier_codec, barrier_k)
                fuzzer.send(data, saddr)
                barrier_k += 1
                # Same socket: processed before anything the fuzzer sends later.
                sm.replay_pool.extend(f.raw for f in MavCodec(system_id=0, component_id=0)
                                      .decode(data))

            def refresh_service_pools() -> None:
                nonlocal seen_docs, seen_fuzz, seen_frames, processed_ts
                for f in cli.frames[seen_frames:]:
                    if f.signed and f.sys_id == 1 and f.name in ("ATTITUDE", "LOCAL_POSITION_NED",
                                                                  "ACTUATOR_CONTROL_TARGET"):
                        ts = frame_ts(f.raw)
                        vehicle_frames.append((f.raw, ts))
                        if f.name == "ACTUATOR_CONTROL_TARGET":
                            act_ts[int(f.msg.time_usec)] = ts
                seen_frames = len(cli.frames)
                # A u_add published for sample j: the service processed j, so every frame of
                # the vehicle's stream up to j's is now a replay for it.
                for k, doc in tap.docs[seen_docs:]:
                    if k == "ftc/vehicle1/u_add":
                        ts = act_ts.get(round(doc["t_s"] * 1e6))
                        if ts is not None and ts > processed_ts:
                            processed_ts = ts
                seen_docs = len(tap.docs)
                while vehicle_frames and vehicle_frames[0][1] <= processed_ts:
                    sm.replay_pool.append(vehicle_frames.pop(0)[0])
                for f in fuzzer.frames[seen_fuzz:]:
                    if (f.sys_id, f.comp_id) == SERVICE_IDS and f.signed:
                        sm.own_pool.append((f.raw, frame_ts(f.raw)))
                seen_fuzz = len(fuzzer.frames)

            def on_s(frame: Frame) -> None:
                vm.t_us = sm.t_us = int(frame.msg.time_usec)   # forgeries answer this sample

            async def stepped_to(t_us: int) -> bool:
                if vm.t_us >= t_us:
                    return True
                return await cli.wait_for(lambda f: f.name == "ACTUATOR_CONTROL_TARGET"
                                          and f.msg.time_usec >= t_us, TIMEOUT_S) is not None

            # Closed loop, so that no socket buffer can overflow whatever the machine's load:
            # a batch to the service, a few datagrams to the vehicle, then a barrier sample
            # from the fuzzer whose correction proves the service processed the batch; and
            # the vehicle, stepping meanwhile as fast as the service answers it, must have
            # advanced two samples before the next batch.
            t0 = time.perf_counter()
            cli.on_sample = on_s
            await cli.set_param("SIM_DURATION", 0.0)        # 0 = forever: resumes (sample 50
            assert await stepped_to(r_end_us + DT_US)      # waits out its lockstep timeout)
            sent = 0
            while sent < settings.service_count:
                refresh_vehicle_pool()
                refresh_service_pools()
                for _ in range(min(S_BATCH, settings.service_count - sent)):
                    fuzzer.send(sm.next(), saddr)
                    sent += 1
                for _ in range(per_sv):
                    fuzzer.send(vm.next(), vaddr)
                if rng.random() < 0.3:               # a stranger: dropped before the codec
                    data = (telemetry(MavCodec(system_id=BARRIER_SYSID, component_id=1),
                                      barrier_k) if rng.random() < 0.5 else sm._random())
                    stranger.send(data, saddr)
                    foreign += 1
                send_barrier()
                k = barrier_k - 1
                await fuzzer.wait_frame(lambda f: f.name == "SET_ACTUATOR_CONTROL_TARGET"
                                        and f.msg.time_usec == k * DT_US)
                assert await stepped_to(vm.t_us + 2 * DT_US), "phase S: the vehicle stopped"
            await cli.set_param("SIM_RUN", 0.0)             # pause: the last sample is answered
            cli.on_sample = None
            walls["S"] = time.perf_counter() - t0

            # -- sentinels, barriers, final counts -------------------------------------------
            fuzzer.send(stale_sentinel(key, 201, lambda m: m.param_set_encode(
                1, 1, b"SIM_WDOG_MS", 30.0, REAL32)), vaddr)
            fuzzer.send(stale_sentinel(key, 77, lambda m: m.heartbeat_encode(
                6, 8, 0, 0, 4)), saddr)
            # The waits below fail only if a protection is gone; they are recorded rather than
            # raised, so that each test says which property broke.
            errors: list[str] = []
            judge(await cli.barrier())
            send_barrier()
            last = barrier_k - 1
            try:
                await fuzzer.wait_frame(lambda f: f.name == "SET_ACTUATOR_CONTROL_TARGET"
                                        and f.msg.time_usec == last * DT_US, FINAL_WAIT_S)
            except AssertionError:
                errors.append(f"the last barrier sample {last} was not corrected")
            # The sentinel's HMAC verified: its sender, and only it, is told why it was refused.
            try:
                await fuzzer.wait_frame(lambda f: f.name == "STATUSTEXT" and f.sys_id == 1
                                        and f.msg.text.startswith("signing refused:"),
                                        FINAL_WAIT_S)
            except AssertionError:
                errors.append("the stale sentinel's sender was not told why it was refused")
            report = await cli.wait_text(lambda t: t.startswith("drops: ")
                                         and "stale_stream=1" in t.split(), FINAL_WAIT_S)
            if report is None:
                errors.append("no drop report counts the sentinel: "
                              + repr([t for t in cli.texts if t.startswith("drops: ")][-1:]))
            statuses = []
            for name, extra in ((f"vehicle{BARRIER_SYSID}", {"samples": barrier_k}),
                                ("vehicle1", {})):
                try:
                    statuses.append(await tap.wait(
                        lambda k, d: k == f"ftc/{name}/status"
                        and d["mavlink_drops"]["stale_stream"] == 1
                        and all(d[f] == v for f, v in extra.items()), FINAL_WAIT_S))
                except AssertionError as exc:
                    errors.append(f"{name} status: {exc}")
                    statuses.append({"mavlink_drops": {}, "rejected": {}})
            st42, st1 = statuses
            final = {_param_id(f.msg): float(f.msg.param_value) for f in await cli.param_list()}
            alive = {"vehicle": vehicle.returncode is None, "service": service.returncode is None}
            answered = sum(1 for f in fuzzer.frames if f.name == "SET_ACTUATOR_CONTROL_TARGET"
                           and f.msg.target_system == BARRIER_SYSID)
            to_fuzzer: Counter[int] = Counter(
                int(f.msg.target_system) for f in fuzzer.frames
                if f.name == "SET_ACTUATOR_CONTROL_TARGET")
            told = sum(1 for f in fuzzer.frames if f.name == "STATUSTEXT" and f.sys_id == 1
                       and f.msg.text.startswith("signing refused:"))
            from_vehicle = sum(1 for a, _ in fuzzer.datagrams if a == vaddr) - told
            zenoh_vehicles = {k.split("/")[1] for k, _ in tap.raw if k.startswith("ftc/")}
            expected = dict(baseline, SIM_RUN=0.0, SIM_DURATION=0.0)
            result = FuzzResult(
                settings, key, vm, sm, vlog, slog, vtlog, stlog, names, baseline, final,
                expected, unexpected, list(cli.texts),
                parse_drops(report) if report else {}, st42, st1,
                zenoh_vehicles, foreign, barrier_k, answered, to_fuzzer, from_vehicle,
                len(stranger.datagrams), r_samples + 1, 0, alive, {}, walls)
    finally:
        if tap is not None:
            tap.close()
        rcs = {}
        if service is not None:
            rcs["service"] = await stop_process(service)
        rcs["vehicle"] = await stop_process(vehicle)
    result.returncodes = rcs
    result.harness_errors = errors
    result.phase_v_datagrams = n_v
    t, *_ = read_vehicle_tlog(vtlog)
    result.s_samples = int(np.sum(t > (r_end_us + DT_US / 2) / 1e6))
    result.vehicle_audit = audit_tlog(vtlog, key, (1, 1), {(254, 190, 2), (255, 190, 1)})
    result.service_audit = audit_tlog(stlog, key, SERVICE_IDS, {(1, 1, 0), (BARRIER_SYSID, 1, 0)})
    return result


# -- the unsigned service ------------------------------------------------------------------


@dataclass
class UnsignedResult:
    mix: Mix
    log: Path
    barriers: int
    answered: int
    corrections: list[tuple[int, int, tuple[float, ...]]]
    """(target_system, time_usec, controls) of every correction the service sent back."""
    non_finite_times: set[int]
    stranger_sent: int
    stranger_received: int
    alive: bool
    returncode: int
    wall_s: float
    u_add_limit: tuple[float, ...]


async def run_unsigned_service_fuzz(tmp: Path, count: int, seed: int, batch: int = 30
                                    ) -> UnsignedResult:
    """A service without signing, configured with one vehicle: the fuzzer's socket (so every
    datagram reaches the codec and the sample assembler). After each batch, a valid sample of
    the fake vehicle (sysid 42) must be corrected; a stranger first sends the same sample time
    for sysid 42 (were it processed, the real one would be rejected as out of order)."""
    rng = random.Random(seed)
    plain = MavCodec(system_id=BARRIER_SYSID, component_id=1)
    mix = Mix(service_target(required=False), random.Random(rng.random()), rng.randbytes(32), [])
    nonfinite: set[int] = set()
    seeds = MavCodec(system_id=1, component_id=1)
    for k in range(20):                              # real-looking frames to mutate and replay
        mix.replay_pool.extend(f.raw for f in MavCodec(system_id=0, component_id=0)
                               .decode(telemetry(seeds, k)))
    async with Endpoint(MavCodec(system_id=BARRIER_SYSID, component_id=1)) as fake, \
            Endpoint() as stranger:
        service, sinfo, log = await start_service(tmp, "service_unsigned", [fake.address[1]],
                                                  "--no-zenoh", "--gamma", "10")
        saddr = ("127.0.0.1", int(sinfo["port"]))
        sent_stranger = barriers = 0
        t0 = time.perf_counter()
        try:
            sent = 0
            while sent < count:
                for _ in range(min(batch, count - sent)):
                    mix.t_us = barriers * DT_US
                    if rng.random() < 0.05:          # a complete sample with a non-finite field
                        t_us = 10**9 + len(nonfinite) * DT_US
                        nonfinite.add(t_us)
                        bad = [0.0] * 5
                        bad[rng.randrange(5)] = rng.choice((math.nan, math.inf, -math.inf))
                        data = b"".join((
                            seeds.encode(seeds.mav.attitude_encode(t_us // 1000, 0, bad[0], 0, 0,
                                                                   0, 0)),
                            seeds.encode(seeds.mav.local_position_ned_encode(
                                t_us // 1000, 0, 0, 0, bad[1], 0, bad[2])),
                            seeds.encode(seeds.mav.actuator_control_target_encode(
                                t_us, 0, [bad[3], bad[4]] + [0.0] * 6))))
                        mix.count("non_finite", data)
                    else:
                        data = mix.next()
                    fake.send(data, saddr)
                    sent += 1
                stranger.send(telemetry(MavCodec(system_id=BARRIER_SYSID, component_id=1),
                                        barriers), saddr)
                sent_stranger += 1
                fake.send(telemetry(plain, barriers), saddr)
                k = barriers
                await fake.wait_frame(lambda f: f.name == "SET_ACTUATOR_CONTROL_TARGET"
                                      and f.msg.target_system == BARRIER_SYSID
                                      and f.msg.time_usec == k * DT_US)
                barriers += 1
            wall = time.perf_counter() - t0
            alive = service.returncode is None
        finally:
            rc = await stop_process(service)
    corrections = [(int(f.msg.target_system), int(f.msg.time_usec), tuple(f.msg.controls))
                   for f in fake.frames if f.name == "SET_ACTUATOR_CONTROL_TARGET"]
    answered = sum(1 for s, t, _ in corrections if s == BARRIER_SYSID and t < barriers * DT_US)
    limit = tuple(float(x) for x in load_vehicle_config(CONFIG).ftc.u_add_limit)
    return UnsignedResult(mix, log, barriers, answered, corrections, nonfinite, sent_stranger,
                          len(stranger.datagrams), alive, rc, wall, limit)


# -- the tests -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory: pytest.TempPathFactory) -> FuzzResult:
    return asyncio.run(run_signed_fuzz(tmp_path_factory.mktemp("fuzz"), FuzzSettings()))


def test_the_fuzz_is_what_it_claims(fuzz: FuzzResult) -> None:
    """Every category went to each port, in the intended amounts (a vacuous fuzz proves
    nothing)."""
    for mix, low in ((fuzz.vehicle_mix, 550), (fuzz.service_mix, 450)):
        assert mix.datagrams >= low, mix.sent
        assert all(mix.sent[c] > 0 for c, _ in MIX), mix.sent
    assert fuzz.service_mix.expected["replay"] > 10 and fuzz.vehicle_mix.expected["replay"] > 50
    assert fuzz.service_mix.expected["own_frame"] > 0 and fuzz.vehicle_mix.expected["own_frame"] > 0
    assert fuzz.foreign_sent > 0


def test_final_barriers_and_counts_arrived(fuzz: FuzzResult) -> None:
    """After the fuzz, the last barrier sample was corrected and both processes reported
    counts that include the stale-stream sentinel (a validly signed frame of a new stream two
    minutes old: it fails only if that check is gone, or if the process stopped serving)."""
    assert fuzz.harness_errors == []


def test_no_exception_escapes(fuzz: FuzzResult) -> None:
    """Both processes alive after the fuzz, exit 0 on SIGTERM, no Traceback in their stderr,
    and neither codec caught an exception from pymavlink."""
    assert fuzz.alive == {"vehicle": True, "service": True}
    assert fuzz.returncodes == {"vehicle": 0, "service": 0}
    for log in (fuzz.vehicle_log, fuzz.service_log):
        assert tracebacks(log) == 0, log.read_text(errors="replace")[-3000:]
    assert fuzz.vehicle_drops.get("internal_error", 0) == 0
    assert fuzz.service_status["mavlink_drops"]["internal_error"] == 0


def test_forged_writes_and_commands_do_not_land(fuzz: FuzzResult) -> None:
    """Forged, replayed and downgraded PARAM_SETs (SIM_WDOG_MS, SIM_RUN, UADD_LIM_C, ...) left
    every parameter as the signed client set it; nothing forged was answered; the vehicle held
    (no telemetry) throughout phase V; no STATUSTEXT but drop reports and run ends."""
    assert fuzz.final_params == fuzz.expected_params
    assert len(fuzz.final_params) == len(fuzz.names)
    assert fuzz.unexpected_replies == []
    others = [t for t in fuzz.texts if not t.startswith("drops: ")
              and not t.startswith("scenario complete") and not t.startswith("control: GCS ")]
    assert others == []
    # The one handover: from the client's signed corrections (phase R) to the service's.
    handovers = [t.split(" t=")[0] for t in fuzz.texts if t.startswith("control: GCS ")]
    assert handovers == [f"control: GCS {SERVICE_IDS[0]}/{SERVICE_IDS[1]}"]


def test_no_fault_armed_and_no_forged_correction_applied(fuzz: FuzzResult) -> None:
    """Phase R: forged corrections (unsigned, wrong key, a validly signed copy of the very
    correction with an old timestamp) and forged INJECT_FAILUREs for every sample, the profiles
    ready to arm: the flight is bit for bit that of an untouched vehicle, and is not that of a
    vehicle with the bias armed. The client's signed zero corrections were all applied."""
    t, y, _u, applied = read_vehicle_tlog(fuzz.vehicle_tlog)
    n = fuzz.r_samples
    assert np.allclose(t[:n], np.arange(n) * DT_US * 1e-6)
    assert np.all(applied[:n] == 0.0)
    assert np.array_equal(y[:n].astype(np.float32), reference_outputs(n))
    assert np.abs(reference_outputs(n, fault=True) - y[:n]).max() > 0.01
    audit = fuzz.vehicle_audit
    assert audit is not None and audit.corrections_from[(254, 190)] == n - 1


def test_codecs_accept_only_authentic_frames(fuzz: FuzzResult) -> None:
    """Each process's tlog holds every frame its codec accepted. Checked independently of the
    codec (hashlib, the stream table, the timestamps): apart from unsigned HEARTBEAT and
    RADIO_STATUS, each is signed with the key on a legitimate stream and newer than the last one
    accepted on that stream. The fuzz's unsigned whitelisted frames were accepted (and ignored)."""
    for audit, mix in ((fuzz.vehicle_audit, fuzz.vehicle_mix),
                       (fuzz.service_audit, fuzz.service_mix)):
        assert audit is not None
        assert audit.forged == [] and audit.replayed == []
        assert sum(audit.whitelisted_unsigned.values()) >= mix.expected["accepted"] > 0


def test_drops_are_counted_by_reason(fuzz: FuzzResult) -> None:
    """The final counts (vehicle drop report, service Zenoh status), read after the sentinel:
    every replay counted as a replay, the sentinel as stale_stream, and at least one drop of
    the right reason for each frame whose fate is certain; the stranger's datagrams as foreign."""
    for drops, mix in ((fuzz.vehicle_drops, fuzz.vehicle_mix),
                       (fuzz.service_status["mavlink_drops"], fuzz.service_mix)):
        assert drops.get("replay", 0) == mix.expected["replay"], (drops, mix.expected)
        assert drops.get("stale_stream", 0) == 1
        for reason in ("bad_signature", "unsigned", "mavlink1", "truncated", "own_frame"):
            assert drops.get(reason, 0) >= mix.expected[reason] > 0, (reason, drops, mix.expected)
        certain = sum(n for r, n in mix.expected.items() if r != "accepted")
        assert sum(drops.get(r, 0) for r in CODEC_REASONS) >= certain
    assert fuzz.service_status["foreign_datagrams"] == fuzz.foreign_sent
    assert fuzz.service_status["signing"] is True


def test_service_acts_on_no_forged_telemetry(fuzz: FuzzResult) -> None:
    """Forged samples (unsigned, wrong key, replayed, for the real vehicle, the fake one and new
    system ids) created no channel, were not stepped (no sample of the real vehicle rejected as
    out of order) and got no correction; the vehicle's guard saw no forged correction either
    (a forged one arriving first would make the service's out of order)."""
    assert fuzz.zenoh_vehicles == {"vehicle1", f"vehicle{BARRIER_SYSID}"}
    assert fuzz.vehicle1_status["rejected"] == {"non_finite_or_range": 0, "out_of_order": 0,
                                                "time_jump": 0}
    assert fuzz.corrections_to_fuzzer == {BARRIER_SYSID: fuzz.barrier_sent}
    assert all(fuzz.vehicle_drops.get(r, 0) == 0 for r in CORRECTION_REASONS), fuzz.vehicle_drops
    assert fuzz.from_vehicle_to_fuzzer == 0 and fuzz.stranger_received == 0      # P5


def test_valid_traffic_is_still_served(fuzz: FuzzResult) -> None:
    """Under fuzz, phase S's lockstep run kept stepping with the service answering every sample
    the vehicle sent (the vehicle's codec accepted each correction), and every barrier sample
    of the fuzzer was corrected."""
    audit = fuzz.vehicle_audit
    assert audit is not None
    served = audit.corrections_from[SERVICE_IDS]
    assert fuzz.s_samples >= 25 and fuzz.s_samples - 1 <= served <= fuzz.s_samples
    st = fuzz.vehicle1_status
    assert st["samples"] == st["corrections"] == served
    assert fuzz.barrier_answered == fuzz.barrier_sent == fuzz.service_status["samples"]
    assert fuzz.service_status["corrections"] == fuzz.barrier_sent


def test_unsigned_service_survives_fuzz(tmp_path: Path) -> None:
    """No signing: the configured vehicle's address is trusted, so forged telemetry from it is
    processed by design. Still: no exception escapes, every correction is finite and within
    its limit, no sample with a non-finite field is corrected, the stranger's sample is not
    processed (the real one at the same time is corrected) and the stranger hears nothing."""
    r = asyncio.run(run_unsigned_service_fuzz(tmp_path, 300, seed=5))
    assert r.mix.datagrams == 300 and all(r.mix.sent[c] > 0 for c, _ in MIX)
    assert r.alive and r.returncode == 0 and tracebacks(r.log) == 0
    assert r.answered == r.barriers == 10
    assert r.non_finite_times and not {t for _, t, _ in r.corrections} & r.non_finite_times
    for _, _, controls in r.corrections:
        assert all(math.isfinite(c) for c in controls)
        assert all(abs(c) <= lim for c, lim in zip(controls, r.u_add_limit))
    assert r.stranger_sent == 10 and r.stranger_received == 0


def test_relayed_frame_for_another_vehicle_does_not_authenticate_the_relayer(
        tmp_path: Path) -> None:
    """One key for the service and its vehicles (the documented deployment). A stranger with
    no key, configured on the service as vehicle 42 (or sniffing the link to it), relays the
    service's signed correction for vehicle 42 to vehicle 1: vehicle 1 drops it (wrong_target)
    but starts sending to the relayer, which should receive nothing."""
    key, key_file = make_key(tmp_path, 21)

    async def scenario() -> list[str]:
        codec = MavCodec(system_id=BARRIER_SYSID, component_id=1,
                         signing=SigningConfig(key=key, link_id=0))
        vehicle, vport, vlog = await start_vehicle(tmp_path, "vehicle", "--hold",
                                                   "--key-file", str(key_file))
        try:
            async with SignedClient(("127.0.0.1", vport), key=key) as cli, \
                    Endpoint(codec) as relay:
                await cli.connect()
                service, info, slog = await start_service(
                    tmp_path, "service", [vport, relay.address[1]], "--key-file",
                    str(key_file), "--no-zenoh")
                try:
                    relay.send(telemetry(codec, 0), ("127.0.0.1", int(info["port"])))
                    corr = await relay.wait_frame(lambda f: f.name == "SET_ACTUATOR_CONTROL_TARGET")
                    relay.send(corr.raw, ("127.0.0.1", vport))
                    await cli.barrier()
                    await cli.barrier()
                finally:
                    await stop_process(service)
                return [f.name for f in relay.frames if f.sys_id == 1]
        finally:
            await stop_process(vehicle)

    assert asyncio.run(scenario()) == []
