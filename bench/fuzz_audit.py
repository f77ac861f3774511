"""What the fuzz bench reads back: the processes' tlogs, judged without their codecs.

* :func:`audit` re-verifies every frame a process's codec accepted (its tlog) with hashlib and
  a table of legitimate streams, and finds replays among them;
* :func:`gap_stats` gives the telemetry gaps in sample intervals per phase;
* :func:`applied_u_add_max` reads the u_add the vehicle reported applying.
"""

from __future__ import annotations

import hashlib
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.mavlink.tlog import frame_length

DT_S = 0.004                                    # 250 Hz in config/vtol.toml


class TlogTail:
    """New records of a .tlog that a process is still writing (a partial tail waits)."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset = path, 0

    def poll(self) -> list[tuple[int, bytes]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        out, pos = [], 0
        while len(data) - pos >= 11:
            try:
                n = frame_length(data[pos + 8:pos + 11])
            except Exception:     # noqa: BLE001 - cannot happen in a tlog this project wrote
                break
            if len(data) - pos < 8 + n:
                break
            out.append((struct.unpack_from(">Q", data, pos)[0], data[pos + 8:pos + 8 + n]))
            pos += 8 + n
        self.offset += pos
        return out


def read_all(path: Path) -> list[tuple[int, bytes]]:
    return TlogTail(path).poll()


def ids_of(raw: bytes) -> tuple[int, int, int] | None:
    """(sysid, compid, msgid) of a MAVLink 2 frame."""
    if len(raw) < 12 or raw[0] != 0xFD:
        return None
    return raw[5], raw[6], raw[7] | (raw[8] << 8) | (raw[9] << 16)


def signing_ts(raw: bytes) -> int:
    return int.from_bytes(raw[-12:-6], "little")


@dataclass
class Audit:
    """Frames a process's codec accepted (its tlog), judged independently of the codec."""

    accepted: Counter[str] = field(default_factory=Counter)
    allowed_unsigned: Counter[str] = field(default_factory=Counter)
    forged: list[str] = field(default_factory=list)
    replayed: list[str] = field(default_factory=list)


def audit(records: list[tuple[int, bytes]], key: bytes, own: tuple[int, int],
          legit: set[tuple[int, int, int]], unsigned_ok: set[str] | None) -> Audit:
    """``unsigned_ok``: the messages that may be accepted unsigned (None: all)."""
    out = Audit()
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    last: dict[tuple[int, int, int], int] = {}
    for _t, raw in records:
        ids = ids_of(raw)
        if ids is not None and ids[:2] == own:
            continue                                  # sent by the process itself
        msgs = [m for m in parser.parse_buffer(raw) or [] if m.get_type() != "BAD_DATA"]
        if not msgs:
            out.forged.append(f"undecodable {raw[:12].hex()}")
            continue
        m = msgs[0]
        name = m.get_type()
        out.accepted[name] += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        if not (raw[0] == 0xFD and raw[2] & 0x01):
            if unsigned_ok is None or name in unsigned_ok:
                out.allowed_unsigned[name] += 1
            else:
                out.forged.append(f"unsigned {name} from {src}")
            continue
        stream = (*src, raw[-13])
        if stream not in legit or hashlib.sha256(key + raw[:-6]).digest()[:6] != raw[-6:]:
            out.forged.append(f"{name} from {stream}: not authentic")
            continue
        ts = signing_ts(raw)
        if stream in last and ts <= last[stream]:
            out.replayed.append(f"{name} from {stream} at {ts} <= {last[stream]}")
        last[stream] = ts
    return out


def applied_u_add_max(records: list[tuple[int, bytes]], t0_s: float, t1_s: float) -> float:
    """The largest |u_add| the vehicle reported applying (ACTUATOR_CONTROL_TARGET
    controls[2:4]) in samples it sent between wall-clock times ``t0_s`` and ``t1_s``: from the
    probe on, after the service's start-up transient."""
    parser = mavlink2.MAVLink(None)
    act = mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
    worst = 0.0
    for t_us, raw in records:
        if ids_of(raw) != (1, 1, act) or not t0_s <= t_us * 1e-6 < t1_s:
            continue
        msg = parser.decode(bytearray(raw))
        worst = max(worst, abs(msg.controls[2]), abs(msg.controls[3]))
    return worst


def sample_latency(v_records: list[tuple[int, bytes]], s_records: list[tuple[int, bytes]],
                   windows: dict[str, tuple[float, float]]) -> dict[str, dict[str, float]]:
    """How late the service recorded each of the vehicle's samples, in ms: the service's tlog
    stamp of an ATTITUDE frame minus the vehicle's stamp of the same frame (matched by its
    time_boot_ms; both tlogs are stamped with the same host's wall clock), per window (by the
    vehicle's stamp). The service records a sample's frames when it has answered the
    datagrams read with it, so this is the time from send to answered."""
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE

    def stamps(records: list[tuple[int, bytes]]) -> dict[bytes, int]:
        out: dict[bytes, int] = {}
        for t_us, raw in records:
            if ids_of(raw) == (1, 1, att):
                out.setdefault(bytes(raw[10:14]), t_us)   # time_boot_ms, the first field
        return out

    sent, got = stamps(v_records), stamps(s_records)
    pairs = np.array([(sent[k] * 1e-6, (t - sent[k]) * 1e-3) for k, t in got.items()
                      if k in sent]).reshape(-1, 2)
    out: dict[str, dict[str, float]] = {}
    for name, (a, b) in windows.items():
        lat = pairs[(pairs[:, 0] >= a) & (pairs[:, 0] < b), 1]
        if len(lat) == 0:
            out[name] = {"n": 0}
            continue
        out[name] = {"n": len(lat), "p50": float(np.percentile(lat, 50)),
                     "p99": float(np.percentile(lat, 99)),
                     "p99.9": float(np.percentile(lat, 99.9)), "max": float(lat.max())}
    return out


def gap_stats(times_s: np.ndarray, windows: dict[str, tuple[float, float]]
              ) -> dict[str, dict[str, float]]:
    """Gaps between consecutive sample times, in sample intervals, per window (a gap belongs
    to the window its second sample falls in)."""
    out = {}
    gaps = np.diff(times_s) / DT_S
    ends = times_s[1:]
    for name, (a, b) in windows.items():
        g = gaps[(ends >= a) & (ends < b)]
        if len(g) == 0:
            out[name] = {"n": 0}
            continue
        out[name] = {"n": len(g), "p50": float(np.percentile(g, 50)),
                     "p99": float(np.percentile(g, 99)), "p99.9": float(np.percentile(g, 99.9)),
                     "max": float(g.max())}
    return out
