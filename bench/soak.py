"""Soak: vehicle and service in real time for an hour or more; drift in memory and latency.

    python bench/soak.py [--hours 1.0] [--fault-every-s 300] [--out DIR] [--json PATH]

Real ``sim-vehicle`` (real-time mode, 250 Hz) and ``gcs-service run`` processes on 127.0.0.1,
the service publishing on Zenoh (loopback). Every ``--fault-every-s`` seconds of simulated time
a 20 s bias of 0.5 on delta_l is armed over MAVLink (PARAM_SET + MAV_CMD_INJECT_FAILURE), so
the detector raises and clears alarms all through the soak. Once a minute the script records:

* the resident memory (VmRSS) of both processes;
* from the vehicle's tlog (read incrementally): the latency from each telemetry sample sent to
  the correction that echoes it received, p50 and p99, and samples left unanswered;
* fault and link alarms received on Zenoh.

At the end it prints a table per 10 minutes and the drift: the last 10 minutes against the
first 10 minutes after a 2-minute warm-up, for RSS (MB) and p99 latency (ms). ``--out`` keeps
the tlogs and logs; the JSON holds every minute.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from ftc_common.mavlink.tlog import frame_length  # noqa: E402
from gcs_service.runs.live import start_process, stop_process, service_command, vehicle_command  # noqa: E402
from gcs_service.runs.mavclient import MavClient  # noqa: E402
from gcs_service.bus.zenoh_config import ZenohConfig  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
_TS = struct.Struct(">Q")
_U64 = struct.Struct("<Q")
ACT, SET_ACT = 140, 139  # ACTUATOR_CONTROL_TARGET (vehicle -> all), SET_ACTUATOR_CONTROL_TARGET


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class TlogTail:
    """Reads a growing tlog; pairs samples sent with the corrections that echo them."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._buf = b""
        self._fh: Any = None
        self.sent: dict[int, int] = {}     # sample time_usec -> wall µs sent (pending)
        self.latencies_ms: list[float] = []
        self.unanswered = 0

    def poll(self) -> None:
        if self._fh is None:
            if not self.path.exists():
                return
            self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        self._buf += self._fh.read()
        buf, i = self._buf, 0
        while len(buf) - i >= 11:
            n = frame_length(buf[i + 8:i + 11])
            if len(buf) - i < 8 + n:
                break
            wall_us = _TS.unpack_from(buf, i)[0]
            f = i + 8
            if buf[f] == 0xFD:
                msg_id = buf[f + 7] | buf[f + 8] << 8 | buf[f + 9] << 16
                if msg_id in (ACT, SET_ACT) and buf[f + 1] >= 8:
                    t = _U64.unpack_from(buf, f + 10)[0]
                    if msg_id == ACT and buf[f + 5] == 1:
                        self.sent[t] = wall_us
                    elif msg_id == SET_ACT:
                        sent = self.sent.pop(t, None)
                        if sent is not None:
                            self.latencies_ms.append((wall_us - sent) / 1e3)
            i += 8 + n
        self._buf = buf[i:]
        # A sample whose correction has not come within 1 s never will (the watchdog is 20 ms).
        newest = max(self.sent.values(), default=0)
        for t in [t for t, w in self.sent.items() if newest - w > 1_000_000]:
            del self.sent[t]
            self.unanswered += 1

    def take(self) -> tuple[list[float], int]:
        lat, un = self.latencies_ms, self.unanswered
        self.latencies_ms, self.unanswered = [], 0
        return lat, un

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class AlarmCounter:
    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        # A loopback-only peer that connects to the given endpoints and listens nowhere.
        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("ftc/*/alarm", self._on)

    def _on(self, sample: Any) -> None:
        doc = json.loads(sample.payload.to_bytes())
        key = f"{doc.get('kind')}_{doc.get('event')}"
        with self._lock:
            self.counts[key] = self.counts.get(key, 0) + 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


async def soak(hours: float, fault_every_s: float, out: Path) -> dict[str, Any]:
    duration_s = hours * 3600 + 120
    vcmd = vehicle_command(CONFIG, SYNTH, "--exit-at-end", "--tlog", str(out / "vehicle.tlog"))
    vehicle, vinfo = await start_process(vcmd, out / "vehicle.log", 30.0)
    port = int(vinfo["port"])
    scmd = service_command(CONFIG, SYNTH, [port], "--gamma", "10",
                           "--zenoh-listen", "tcp/127.0.0.1:0", "--zenoh-adminspace",
                           "--alarm-log", str(out / "alarms.jsonl"))
    service, sinfo = await start_process(scmd, out / "service.log", 60.0)
    alarms = AlarmCounter(sinfo["zenoh"])
    tail = TlogTail(out / "vehicle.tlog")
    minutes: list[dict[str, Any]] = []
    faults = 0
    try:
        async with MavClient(("127.0.0.1", port)) as cli:
            await cli.connect()
            await cli.set_param("SIM_DURATION", duration_s)
            await cli.set_param("SIM_RUN", 1.0)
            cli.passive = True
            t0 = time.monotonic()
            next_fault, next_minute = fault_every_s / 5, 60.0
            while time.monotonic() - t0 < hours * 3600:
                await asyncio.sleep(1.0)      # pacing of the measurement loop, not synchronisation
                now = time.monotonic() - t0
                tail.poll()
                if now >= next_fault:
                    p = "FLT2_"
                    cli.passive = False        # decode again while arming the fault
                    tel = await cli.wait_for(lambda f: f.name == "ACTUATOR_CONTROL_TARGET", 5.0)
                    if tel is None:
                        raise RuntimeError("soak: the vehicle stopped sending telemetry")
                    start = tel.msg.time_usec * 1e-6 + 5.0
                    for name, v in ((p + "TYPE", 1.0), (p + "OFFSET", 0.5), (p + "START", start),
                                    (p + "STOP", start + 20.0)):
                        await cli.set_param(name, v)
                    await cli.command_long(mavlink2.MAV_CMD_INJECT_FAILURE,
                                           mavlink2.FAILURE_UNIT_SYSTEM_SERVO,
                                           mavlink2.FAILURE_TYPE_WRONG, 2)
                    cli.passive = True
                    faults += 1
                    next_fault += fault_every_s
                if now >= next_minute:
                    lat, unanswered = tail.take()
                    row = {"minute": int(round(now / 60)), "rss_vehicle_mb": rss_mb(vehicle.pid),
                           "rss_service_mb": rss_mb(service.pid), "samples": len(lat),
                           "unanswered": unanswered, "p50_ms": _pct(lat, 0.5),
                           "p99_ms": _pct(lat, 0.99), "faults_armed": faults,
                           "alarms": alarms.snapshot()}
                    minutes.append(row)
                    print(json.dumps(row), file=sys.stderr)
                    next_minute += 60.0
    finally:
        alarms.close()
        tail.close()
        await stop_process(service)
        await stop_process(vehicle)
    return {"minutes": minutes, "faults_armed": faults, "alarms": alarms.snapshot()}


def summarize(res: dict[str, Any]) -> dict[str, Any]:
    rows = res["minutes"]
    warm = [r for r in rows if r["minute"] > 2]
    first, last = warm[:10], warm[-10:]

    def mean(rs: list[dict[str, Any]], k: str) -> float:
        return statistics.fmean(r[k] for r in rs)

    out = {}
    for k in ("rss_vehicle_mb", "rss_service_mb", "p99_ms", "p50_ms"):
        out[k] = {"first10": mean(first, k), "last10": mean(last, k),
                  "drift": mean(last, k) - mean(first, k)}
    out["unanswered"] = sum(r["unanswered"] for r in rows)
    out["samples"] = sum(r["samples"] for r in rows)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--fault-every-s", type=float, default=300.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.hours * 60 < 14:
        ap.error("--hours must cover at least 14 minutes (2 warm-up, 2 x 10 compared)")
    machine = print_machine("pymavlink", "eclipse-zenoh")
    out = args.out or Path(tempfile.mkdtemp(prefix="soak_"))
    out.mkdir(parents=True, exist_ok=True)
    res = asyncio.run(soak(args.hours, args.fault_every_s, out))
    s = summarize(res)
    print(f"\nsoak: {args.hours:g} h real time, {s['samples']} samples answered, "
          f"{s['unanswered']} unanswered; faults armed {res['faults_armed']}, alarms {res['alarms']}")
    print(f"{'minutes':>8}{'RSS veh MB':>12}{'RSS svc MB':>12}{'p50 ms':>9}{'p99 ms':>9}{'unanswered':>12}")
    rows = res["minutes"]
    for i in range(0, len(rows), 10):
        chunk = rows[i:i + 10]
        print(f"{chunk[0]['minute']:>4}-{chunk[-1]['minute']:<3}"
              f"{statistics.fmean(r['rss_vehicle_mb'] for r in chunk):>12.1f}"
              f"{statistics.fmean(r['rss_service_mb'] for r in chunk):>12.1f}"
              f"{statistics.fmean(r['p50_ms'] for r in chunk):>9.3f}"
              f"{statistics.fmean(r['p99_ms'] for r in chunk):>9.3f}"
              f"{sum(r['unanswered'] for r in chunk):>12d}")
    print("drift (last 10 min - first 10 min after warm-up): "
          + ", ".join(f"{k} {v['drift']:+.3f}" for k, v in s.items() if isinstance(v, dict)))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "hours": args.hours,
                                         "summary": s, **res}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
