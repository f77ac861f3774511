"""The fuzz bench's hostile datagrams: structure-aware frames and random bytes, seeded.

Structure-aware: valid frames of every message the vehicle or the service handles (plausible
fields, 1 to 3 of them made hostile: NaN, inf, extremes, wrong targets, far times, junk names),
packed with ``struct`` and framed by a codec, with a signing block absent, made with a wrong
key (now, 2 min back, a day ahead, the largest timestamp), junk, borrowed from a real frame or a
real frame's with one byte changed; replays of real frames, reflections of the target's own,
MAVLink 1, whole telemetry samples. Random: bytes (1 B to 64 KB, some starting with a frame
magic), truncated frames, datagrams of 2 to 20 frames, 64 KB packed with one request.

Invariant: one :class:`Generator` with one seed gives the same datagrams, given the same pools
(:class:`Target`'s ``replay`` and ``own``, filled by the bench from the processes' tlogs).
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v10 import common as mavlink1  # type: ignore[import-untyped]
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]
from support import fix_crc

from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import SigningConfig

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 1e6, -1e6, 65535.0)
DAY_US = 86_400 * 1_000_000
INJECT, SET_IV, GET_IV = (mavlink2.MAV_CMD_INJECT_FAILURE, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                          mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL)
VEHICLE_MESSAGES = ("HEARTBEAT", "RADIO_STATUS", "PARAM_SET", "PARAM_REQUEST_LIST",
                    "PARAM_REQUEST_READ", "COMMAND_LONG", "COMMAND_INT",
                    "SET_ACTUATOR_CONTROL_TARGET")
"""What the vehicle handles."""
SERVICE_MESSAGES = ("HEARTBEAT", "RADIO_STATUS", "ATTITUDE", "LOCAL_POSITION_NED",
                    "ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "PARAM_SET", "STATUSTEXT")
"""What the service handles (telemetry), and what it should ignore."""
PARAM_NAMES = ("SIM_RUN", "SIM_WDOG_MS", "UADD_LIM_C", "FLT1_TYPE", "FLT1_OFFSET", "SIM_DURATION",
               "SIM_NOISE_VH", "SIM_SEED")


def now_us() -> int:
    return time.time_ns() // 1000


def _cls(name: str) -> Any:
    return getattr(mavlink2, f"MAVLink_{name.lower()}_message")


def _array_len(cls: Any, field_name: str) -> int:
    return int(cls.array_lengths[cls.ordered_fieldnames.index(field_name)])


def _hostile_value(rng: random.Random, ftype: str, n: int) -> Any:
    """A hostile value for a field of C type ``ftype`` (``n`` > 0: an array or char[n])."""
    if ftype == "char":
        size = rng.randrange(0, n + 1)
        return bytes(rng.randrange(1, 256) if rng.random() < 0.5 else rng.randrange(32, 127)
                     for _ in range(size))
    if ftype in ("float", "double"):
        def one() -> Any:
            return rng.choice(HOSTILE_FLOATS) if rng.random() < 0.6 else rng.uniform(-1e3, 1e3)
    else:
        bits = int("".join(c for c in ftype if c.isdigit()) or 8)
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if not ftype.startswith("u") \
            else (0, (1 << bits) - 1)

        def one() -> Any:
            return rng.choice((lo, hi, 0, 1, rng.randint(lo, hi)))
    return [one() for _ in range(n)] if n else one()


def plausible(name: str, rng: random.Random, t_us: int) -> dict[str, Any]:
    """Field values a GCS (or, for telemetry, the vehicle) would send now."""
    ts, tc = rng.choice(((1, 1), (0, 0), (1, 0)))
    t = t_us if rng.random() < 0.7 else rng.choice((t_us + 4000, 0, rng.randrange(0, 1 << 40),
                                                     (1 << 64) - 1))
    t_ms = (t // 1000) & 0xFFFFFFFF
    if name == "HEARTBEAT":
        return {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0,
                "system_status": 4, "mavlink_version": 3}
    if name == "RADIO_STATUS":
        return {"rssi": 200, "remrssi": 190, "txbuf": 100, "noise": 50, "remnoise": 50,
                "rxerrors": 0, "fixed": 0}
    if name == "PARAM_SET":
        return {"target_system": ts, "target_component": tc,
                "param_id": rng.choice(PARAM_NAMES).encode(),
                "param_value": rng.uniform(-10, 10), "param_type": REAL32}
    if name == "PARAM_REQUEST_LIST":
        return {"target_system": ts, "target_component": tc}
    if name == "PARAM_REQUEST_READ":
        return {"target_system": ts, "target_component": tc,
                "param_id": rng.choice(PARAM_NAMES).encode(),
                "param_index": rng.choice((-1, 0, 34))}
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        cmd = rng.choice((INJECT, INJECT, SET_IV, GET_IV, rng.randrange(0, 65536)))
        p = [0.0] * 7
        if cmd == INJECT:
            p[:3] = [rng.choice((mavlink2.FAILURE_UNIT_SYSTEM_SERVO,
                                 mavlink2.FAILURE_UNIT_SYSTEM_MOTOR)),
                     rng.choice((mavlink2.FAILURE_TYPE_WRONG, mavlink2.FAILURE_TYPE_OK)),
                     rng.choice((0, 1, 2))]
        elif cmd in (SET_IV, GET_IV):
            p[:2] = [rng.choice((30, 32, 140)), rng.choice((-1, 0, 1e6, 0.5))]
        common = {"target_system": ts, "target_component": tc, "command": cmd,
                  "param1": p[0], "param2": p[1], "param3": p[2], "param4": p[3]}
        if name == "COMMAND_LONG":
            return {**common, "confirmation": rng.randrange(0, 4), "param5": p[4],
                    "param6": p[5], "param7": p[6]}
        return {**common, "frame": 0, "current": 0, "autocontinue": 0, "x": 0, "y": 0, "z": 0.0}
    if name == "SET_ACTUATOR_CONTROL_TARGET":
        return {"time_usec": t, "group_mlx": 0, "target_system": 1, "target_component": 1,
                "controls": [0.3, -0.3] + [0.0] * 6}
    if name == "ATTITUDE":
        return {"time_boot_ms": t_ms, "roll": 0.0, "pitch": rng.uniform(-1, 1), "yaw": 0.0,
                "rollspeed": 0.0, "pitchspeed": rng.uniform(-1, 1), "yawspeed": 0.0}
    if name == "LOCAL_POSITION_NED":
        return {"time_boot_ms": t_ms, "x": 0.0, "y": 0.0, "z": 0.0, "vx": rng.uniform(-5, 5),
                "vy": 0.0, "vz": rng.uniform(-5, 5)}
    if name == "ACTUATOR_CONTROL_TARGET":
        return {"time_usec": t, "group_mlx": 0, "controls": [rng.uniform(-1, 1) for _ in range(8)]}
    if name == "STATUSTEXT":
        return {"severity": 4, "text": b"drops: none", "id": 0, "chunk_seq": 0}
    raise KeyError(name)


def fields(name: str, rng: random.Random, t_us: int, mutate: bool = True) -> dict[str, Any]:
    """``name``'s fields, plausible, 1-3 of them (mostly) made hostile."""
    cls = _cls(name)
    values = plausible(name, rng, t_us)
    if mutate and rng.random() < 0.8:
        for fname in rng.sample(cls.fieldnames, min(len(cls.fieldnames), rng.randint(1, 3))):
            ftype = cls.fieldtypes[cls.fieldnames.index(fname)]
            values[fname] = _hostile_value(rng, ftype, _array_len(cls, fname))
    return values


def payload(name: str, values: dict[str, Any]) -> bytes:
    """``values`` packed in wire order at full length, as ``MavCodec.encode_payload`` takes
    them (struct.error if one does not fit its type)."""
    cls = _cls(name)
    flat: list[Any] = []
    for fname, n in zip(cls.ordered_fieldnames, cls.array_lengths):
        v = values[fname]
        if n and cls.fieldtypes[cls.fieldnames.index(fname)] != "char":
            v = list(v)[:n] + [0] * max(0, n - len(v))
            flat.extend(v)
        else:
            flat.append(v)
    return cls.unpacker.pack(*flat)


MSG_IDS = {name: _cls(name).id for name in set(VEHICLE_MESSAGES + SERVICE_MESSAGES)}


def _graft(frame: bytes, trailer: bytes) -> bytes:
    """``frame`` (unsigned MAVLink 2) with the signed flag and ``trailer`` (13 bytes), CRC fixed."""
    b = bytearray(frame)
    b[2] |= 0x01
    fix_crc(b)
    return bytes(b) + trailer


@dataclass
class Target:
    """One port under fuzz: what it handles, whom it trusts, what it sent itself."""

    name: str
    messages: tuple[str, ...]
    impostor_ids: tuple[tuple[int, int], ...]
    replay: deque[bytes] = field(default_factory=lambda: deque(maxlen=400))
    """Authentic frames the target has processed already: their only fault is their age."""
    own: deque[bytes] = field(default_factory=lambda: deque(maxlen=200))
    """Frames the target sent itself."""
    t_us: int = 0
    """The target stream's current sample time, for timely forgeries."""


class Generator:
    """Seeded hostile datagrams for one target (module docstring); counts them by category."""

    STRUCTURE = (("unsigned", 14), ("wrong_key", 14), ("junk_block", 5), ("borrowed_sig", 4),
                 ("real_mutated", 8), ("replay", 8), ("reflected", 4), ("mavlink1", 5),
                 ("sample", 4))
    RANDOM = (("random", 12), ("magic_random", 6), ("truncated", 6), ("multi", 5),
              ("packed", 0.02), ("huge_random", 0.05))

    def __init__(self, target: Target, rng: random.Random) -> None:
        self.t, self.rng = target, rng
        wrong = rng.randbytes(32)
        offsets = (0, -120_000_000, DAY_US, None)
        self.plain = [MavCodec(system_id=s, component_id=c) for s, c in target.impostor_ids]
        self.forgers = []
        for s, c in target.impostor_ids:
            for off in offsets:
                clock = ((lambda: (1 << 48) * 10 + 1_420_070_400_000_000) if off is None
                         else (lambda off=off: now_us() + off))
                self.forgers.append(MavCodec(system_id=s, component_id=c, now_us=clock,
                                             signing=SigningConfig(key=wrong,
                                                                   link_id=rng.randrange(256))))
        self.v1 = [mavlink1.MAVLink(None, srcSystem=s, srcComponent=c)
                   for s, c in target.impostor_ids]
        cats = self.STRUCTURE + self.RANDOM
        self._cats = [c for c, _ in cats]
        self._weights = [w for _, w in cats]
        self.sent: Counter[str] = Counter()
        self.datagrams = 0
        self.bytes = 0
        self.recent: deque[bytes] = deque(maxlen=256)
        """The last structure-aware frames made, for multi-frame datagrams."""

    def _frame(self, signing: str | None = None) -> bytes:
        rng, t = self.rng, self.t
        name = rng.choice(t.messages)
        if signing is None:
            signing = rng.choice(("unsigned", "wrong_key", "junk_block", "mavlink1"))
        if signing == "mavlink1":
            try:
                m1 = getattr(mavlink1, f"MAVLink_{name.lower()}_message")
                return bytes(m1(**plausible(name, rng, t.t_us)).pack(rng.choice(self.v1)))
            except Exception:     # noqa: BLE001 - not in MAVLink 1, or a field that does not fit
                signing = "unsigned"
        codec = rng.choice(self.forgers if signing == "wrong_key" else self.plain)
        frame = self._encode(codec, name, t.t_us, mutate=True)
        self.recent.append(frame)
        if signing == "junk_block":
            return _graft(frame, rng.randbytes(13))
        if signing == "borrowed_sig" and t.replay:
            real = rng.choice(t.replay)
            if real[2] & 0x01:
                return _graft(frame, real[-13:])
        return frame

    def _encode(self, codec: MavCodec, name: str, t_us: int, mutate: bool) -> bytes:
        """One frame of ``name`` (fields from :func:`fields`), packed with struct and framed
        by ``codec``; a value that does not fit its type is drawn again."""
        msg_id = MSG_IDS[name]
        for _ in range(5):
            try:
                return codec.encode_payload(msg_id, payload(name, fields(name, self.rng, t_us,
                                                                         mutate)))
            except (struct.error, OverflowError, TypeError, ValueError):
                continue
        return codec.encode_payload(msg_id, payload(name, fields(name, self.rng, t_us, False)))

    def _sample(self) -> bytes:
        """A whole telemetry sample (three frames) claiming a real or a new system id."""
        rng = self.rng
        codec = rng.choice(self.plain + self.forgers)
        t_us = self.t.t_us + rng.choice((0, 4000, 10**12))
        return b"".join(self._encode(codec, n, t_us, rng.random() < 0.3)
                        for n in ("ATTITUDE", "LOCAL_POSITION_NED", "ACTUATOR_CONTROL_TARGET"))

    def item(self, cat: str) -> bytes:
        rng, t = self.rng, self.t
        if cat in ("unsigned", "wrong_key", "junk_block", "borrowed_sig", "mavlink1"):
            return self._frame(cat)
        if cat == "real_mutated" and t.replay:
            b = bytearray(rng.choice(t.replay))
            where = rng.choice(("payload", "block", "header"))
            i = {"payload": lambda: rng.randrange(10, max(11, len(b) - 15)),
                 "block": lambda: rng.randrange(max(0, len(b) - 13), len(b)),
                 "header": lambda: rng.randrange(1, 10)}[where]()
            b[i] ^= rng.randrange(1, 256)
            fix_crc(b)
            return bytes(b)
        if cat == "replay" and t.replay:
            return rng.choice(t.replay)
        if cat == "reflected" and t.own:
            return rng.choice(t.own)
        if cat == "sample":
            return self._sample()
        if cat == "random":
            return rng.randbytes(rng.choice((rng.randrange(1, 64), rng.randrange(64, 600),
                                             rng.randrange(600, 2100))))
        if cat == "magic_random":
            return bytes((rng.choice((0xFD, 0xFE)),)) + rng.randbytes(rng.randrange(0, 300))
        if cat == "huge_random":
            return rng.randbytes(rng.randrange(8000, 65000))
        if cat == "truncated":
            f = self._frame()
            return f[:rng.randrange(1, len(f))]
        if cat == "multi":               # recent frames, replays and samples, 2-20 frames
            pools = [p for p in (self.recent, t.replay) if p]
            if not pools:
                return self._frame()
            return b"".join(rng.choice(rng.choice(pools)) for _ in range(rng.randint(2, 20)))
        if cat == "packed":
            codec = rng.choice(self.plain)
            f = codec.encode(codec.mav.param_request_list_encode(1, 1))
            return f * (65000 // len(f))
        return self._frame()      # a pool still empty

    #: The categories made from frames the processes handled lately (their tlogs' pools):
    #: made minutes ahead of the flood, a replay would be judged a stale stream, not a replay.
    LIVE = frozenset({"real_mutated", "replay", "reflected", "multi", "borrowed_sig"})

    def next(self) -> bytes:
        return self.make(self.rng.choices(self._cats, self._weights)[0])

    def next_ahead(self) -> bytes | str:
        """The next datagram, or the name of its category when it is one of :data:`LIVE`, to
        be made with :meth:`make` as it is sent."""
        cat = self.rng.choices(self._cats, self._weights)[0]
        return cat if cat in self.LIVE else self.make(cat)

    def make(self, cat: str) -> bytes:
        """One datagram of category ``cat``, counted."""
        data = self.item(cat)
        self.sent[cat] += 1
        self.datagrams += 1
        self.bytes += len(data)
        return data
