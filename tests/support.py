"""Helpers the tests share: float32 rounding, CRC repair for valid-CRC fuzzing, telemetry
datagrams built exactly as the vehicle sends them (docs/mavlink.md, section 3), and a canary
process that tells a stall of the host from one of the process under test.

Fixtures (the configuration, the gain sets) are in ``conftest.py``; this module holds plain
functions, importable from any test directory (``tests/`` is on ``sys.path`` through its
``conftest.py``).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]
from pymavlink.generator.mavcrc import x25crc  # type: ignore[import-untyped]

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "config"
VTOL = CONFIG_DIR / "vtol.toml"
GAINS_DIR = CONFIG_DIR / "gains"


def inject_bias(vehicle: Any, actuator: int, offset: float, t0_s: float) -> None:
    """Arm a bias of ``offset`` on ``actuator`` (0: delta_c) from ``t0_s`` on a vehicle core
    (``sim_vehicle.core.vehicle.Vehicle``), through its parameters and MAV_CMD_INJECT_FAILURE
    as a GCS would; both must be accepted."""
    p = vehicle.params
    for name, value in ((f"FLT{actuator + 1}_TYPE", 1.0),
                        (f"FLT{actuator + 1}_OFFSET", offset),
                        (f"FLT{actuator + 1}_START", t0_s)):
        assert p.set(name, value) is None
    result, text = vehicle.inject_failure(mavlink2.FAILURE_UNIT_SYSTEM_SERVO,
                                          mavlink2.FAILURE_TYPE_WRONG, actuator + 1,
                                          now_s=vehicle.t_s)
    assert result == mavlink2.MAV_RESULT_ACCEPTED, text


def f32(x: float) -> float:
    """``x`` rounded to float32, as a MAVLink float field carries it."""
    return float(np.float32(x))


def fix_crc(frame: bytearray) -> None:
    """Recompute the CRC of a MAVLink 1 or 2 frame after a mutation (valid-CRC fuzzing).

    A frame whose (mutated) length no longer fits, or whose magic is gone, is left as it is."""
    if len(frame) < 8 or frame[0] not in (0xFD, 0xFE):
        return
    hdr = 10 if frame[0] == 0xFD else 6
    if len(frame) < hdr:
        return
    msg_id = int.from_bytes(frame[7:10], "little") if hdr == 10 else frame[5]
    end = hdr + frame[1]
    if end + 2 > len(frame):
        return
    # One table for both versions: a message's CRC extra is the same in MAVLink 1 and 2.
    cls = mavlink2.mavlink_map.get(msg_id)
    crc = x25crc(bytes(frame[1:end]) + bytes([cls.crc_extra if cls else 0]))
    frame[end:end + 2] = struct.pack("<H", crc.crc)


def telemetry_frames(codec: Any, t_us: int, y: Any, u_mean: Any, u_applied: Any,
                     q: float = 0.0, **over: float) -> list[bytes]:
    """The vehicle's three telemetry frames of one sample, exactly as docs/mavlink.md, §3.

    ``over`` replaces single fields (``roll``, ``pitch``, ``vx``, ``c0`` .. ``c3``, ``c7``...)."""
    ms = t_us // 1000
    vh, vv, theta = (float(v) for v in y)
    f = {"roll": 0.0, "pitch": theta, "yaw": 0.0, "rollspeed": 0.0, "pitchspeed": q,
         "yawspeed": 0.0, "vx": vh, "vz": vv, "c0": float(u_mean[0]), "c1": float(u_mean[1]),
         "c2": float(u_applied[0]), "c3": float(u_applied[1]), "c7": 0.0, **over}
    mav = codec.mav
    return [
        codec.encode(mav.attitude_encode(ms, f["roll"], f["pitch"], f["yaw"], f["rollspeed"],
                                         f["pitchspeed"], f["yawspeed"])),
        codec.encode(mav.local_position_ned_encode(ms, 0.0, 0.0, 0.0, f["vx"], 0.0, f["vz"])),
        codec.encode(mav.actuator_control_target_encode(
            t_us, 0, [f["c0"], f["c1"], f["c2"], f["c3"], 0.0, 0.0, 0.0, f["c7"]])),
    ]


def telemetry_at_rest(codec: Any, k: int) -> bytes:
    """One telemetry datagram for sample k (t = 4 ms k) as the vehicle sends it, at rest."""
    zeros = np.zeros(2)
    return b"".join(telemetry_frames(codec, 4000 * k, np.zeros(3), zeros, zeros))


def process_gone(pid: int) -> bool:
    """Whether process ``pid`` has ended: no such process, or only its zombie left (Linux
    ``/proc``; ``os.kill(pid, 0)`` would still find a zombie)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state in ("Z", "X")


_CANARY = """import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[2])})
with open(sys.argv[1], "w", buffering=1) as out:
    out.write(f"{time.time()!r}\\n")
    print("pinned", flush=True)
    while True:
        time.sleep(0.004)
        out.write(f"{time.time()!r}\\n")
"""


class HostCanary:
    """Processes of its own, one pinned to each CPU this process may use, that note the wall
    clock every 4 ms (``<path stem>.cpu<N><suffix>``), for as long as the ``with`` block runs.
    Where one missed its own ticks at the moment a process under test left a gap, the host
    held that CPU, and the process under test may have been waiting for it: a CPU the host
    holds keeps the tasks queued on it until the scheduler moves them, tens of ms later.
    One canary alone sees only the stalls of the CPU it happens to run on."""

    def __init__(self, path: Path, cpus: Iterable[int] | None = None) -> None:
        path = Path(path)
        chosen = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
        self.files = {c: path.with_name(f"{path.stem}.cpu{c}{path.suffix}") for c in chosen}
        self._procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> HostCanary:
        for cpu, file in self.files.items():
            self._procs.append(subprocess.Popen([sys.executable, "-c", _CANARY, str(file),
                                                 str(cpu)], stdout=subprocess.PIPE))
        for proc in self._procs:       # each is pinned and has noted the clock once
            assert proc.stdout is not None
            if proc.stdout.readline() != b"pinned\n":
                self.__exit__()
                raise RuntimeError("a canary process did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self._procs:
            proc.kill()
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        self._procs = []

    def ticks(self) -> dict[int, np.ndarray]:
        """Per CPU, the wall-clock times (s) noted so far."""
        out = {}
        for cpu, file in self.files.items():
            text = file.read_text() if file.exists() else ""
            whole = text[:text.rfind("\n") + 1]  # a line still being written is left out
            out[cpu] = np.array([float(x) for x in whole.split()])
        return out

    def longest_gap_s(self, t0: float, t1: float,
                      ticks: dict[int, np.ndarray] | None = None) -> float:
        """The longest time (s) within [t0, t1] that a CPU's canary went without a tick, the
        ends counting as ticks; NaN if no canary noted anything around that span."""
        gaps = []
        for t in (self.ticks() if ticks is None else ticks).values():
            if len(t) and t[0] <= t0 and t[-1] >= t1:
                inner = np.concatenate(([t0], t[(t > t0) & (t < t1)], [t1]))
                gaps.append(float(np.diff(inner).max()))
        return max(gaps) if gaps else float("nan")
