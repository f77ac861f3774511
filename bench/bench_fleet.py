"""How many vehicles one service holds: a light load generator against ``gcs-service run``.

    python bench/bench_fleet.py [--sizes 1,10,20,40,60,80,100] [--rate 250] [--duration 5]
                                [--zenoh both|on|off] [--json PATH] [--idle 5] [--repeats 3]

* The generator is this process: one UDP socket per vehicle, every datagram (ATTITUDE,
  LOCAL_POSITION_NED, ACTUATOR_CONTROL_TARGET of one sample, MAVLink 2, sysid i) encoded
  before the run starts, sent at the rate with the vehicles' phases spread over the interval;
  no encoding or decoding per sample (a correction is matched by the time_usec at its fixed
  offset). It selects on all sockets between sends.
* For each fleet size it reports the fraction of samples answered within 20 ms (the vehicle's
  watchdog, SIM_WDOG_MS), p50 and p99 of the latency from sending a sample to receiving its
  correction (a sample never answered counts as infinitely late), and the service's CPU time
  per sample (user + system of its process over the run, from /proc, divided by the samples
  sent); with Zenoh publishing on (an embedded peer on 127.0.0.1, the default decimation)
  and off (``--no-zenoh``).
* In the same run, the same datagrams against a bare Python drain-and-echo (a socket drained
  and each datagram sent back: the floor that Python and UDP set), with the same figures.
* ``--idle S``: the service's CPU share with a vehicle configured and none sending, and with
  one vehicle at 250 Hz, over S seconds each.
* ``--in-memory``: the protocol alone, no sockets: its CPU per sample one datagram at a time
  against one batched call per round, for each size.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import print_machine
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.telemetry import telemetry_payloads

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
# The service must run at the telemetry's rate: 50 Hz samples against the 250 Hz
# configuration would each be a gap of four intervals to bridge.
RATE_FILES = {
    250.0: (CONFIG, SYNTH),
    50.0: (
        str(ROOT / "config" / "vtol_50hz.toml"),
        str(ROOT / "config" / "gains" / "discrete_50hz.toml"),
    ),
}
SERVICE_ARGS: list[str] = []
"""Further arguments of every ``gcs-service run`` started (``--batch-window-us``)."""
RATE = {
    "hz": 250.0
}  # the rate of the runs being made (main sets it), for start_service
DEADLINE_S = 0.020  # SIM_WDOG_MS: later than this, the vehicle would not apply it
CORRECTION_ID = 139  # SET_ACTUATOR_CONTROL_TARGET
TICKS = os.sysconf("SC_CLK_TCK")

ECHO = """
import select, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
s.setblocking(False)
print(s.getsockname()[1], flush=True)
recv, send = s.recvfrom, s.sendto
while True:
    select.select([s], [], [])
    while True:
        try:
            d, a = recv(2048)
        except BlockingIOError:
            break
        send(d, a)
"""


def cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` (s)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def encode_fleet(n: int, rate_hz: float, samples: int) -> list[list[bytes]]:
    """Every datagram of the run, vehicle by vehicle: sample k at t = k / rate."""
    dt_us = round(1e6 / rate_hz)
    out = []
    for i in range(n):
        codec = MavCodec(system_id=i + 1, component_id=1)
        seq = []
        for k in range(1, samples + 1):
            t = k * dt_us * 1e-6
            y = [0.01 * math.sin(t + i), 0.01 * math.cos(t), 0.001 * math.sin(3 * t)]
            seq.append(
                b"".join(
                    codec.encode_payloads(
                        telemetry_payloads(k * dt_us, y, [0.0, 0.0], [0.0, 0.0], 0.0)
                    )
                )
            )
        out.append(seq)
    return out


def start_service(
    ports: list[int], zenoh: bool, tmp: Path, name: str
) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        "-m",
        "gcs_service.cli",
        "run",
        "--config",
        RATE_FILES[RATE["hz"]][0],
        "--gains",
        RATE_FILES[RATE["hz"]][1],
        "--listen",
        "udpin://127.0.0.1:0",
    ]
    for i, port in enumerate(ports):
        cmd += ["--vehicle", f"{i + 1}=udpout://127.0.0.1:{port}"]
    cmd += SERVICE_ARGS
    if zenoh:
        cmd += [
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            "--alarm-log",
            str(tmp / f"{name}.jsonl"),
            "--name",
            name,
        ]
    else:
        cmd += ["--no-zenoh"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(
        tmp / f"{name}.stderr", "ab"
    ) as err:  # the service's log, kept for a look
        return subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env
        )


def start_echo() -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", ECHO], stdout=subprocess.PIPE, text=True
    )


def listening_port(proc: subprocess.Popen[str], echo: bool) -> int:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        raise SystemExit("bench_fleet: the process under test ended before listening")
    return int(line) if echo else int(json.loads(line)["port"])


def drive(
    socks: list[socket.socket],
    target: tuple[str, int],
    data: list[list[bytes]],
    rate_hz: float,
    pid: int,
    echo: bool,
) -> dict[str, Any]:
    """Send every datagram on time, collect the answers; the figures of one run."""
    n, samples = len(socks), len(data[0])
    dt = 1.0 / rate_hz
    sent_at = np.full((n, samples), np.nan)
    got_at = np.full((n, samples), np.nan)
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)
    dt_us = round(dt * 1e6)
    # Sample k of vehicle i is due at t0 + k dt + i dt / n.
    order = [(k, i) for k in range(samples) for i in range(n)]
    due = [k * dt + i * dt / n for k, i in order]
    clock = time.perf_counter
    cpu0 = cpu_s(pid)
    t0 = clock() + 0.05
    j, total = 0, len(order)
    end = t0 + samples * dt + 0.25  # the last answers have 250 ms to come

    def receive(timeout: float) -> None:
        for key, _ in sel.select(timeout):
            i, s = key.data, key.fileobj
            while True:
                try:
                    d = s.recv(2048)  # type: ignore[union-attr]
                except BlockingIOError:
                    break
                now = clock()
                if echo:
                    if d[7] != 30:
                        continue
                    k = int.from_bytes(d[10:14], "little") * 1000 // dt_us - 1
                else:
                    if d[7] != CORRECTION_ID or len(d) < 18:
                        continue  # a heartbeat
                    k = int.from_bytes(d[10:18], "little") // dt_us - 1
                if 0 <= k < samples and got_at[i, k] != got_at[i, k]:
                    got_at[i, k] = now

    while True:
        now = clock()
        while j < total and t0 + due[j] <= now:
            k, i = order[j]
            socks[i].sendto(data[i][k], target)
            sent_at[i, k] = clock()
            j += 1
        if j >= total and now >= end:
            break
        nxt = t0 + due[j] if j < total else end
        receive(max(0.0, nxt - clock()))
    cpu = cpu_s(pid) - cpu0
    lat = got_at - sent_at
    lat = np.where(np.isnan(lat), np.inf, lat)
    flat = lat.ravel()
    sel.close()
    return {
        "vehicles": n,
        "rate_hz": rate_hz,
        "samples": int(flat.size),
        "within_20ms": float(np.mean(flat <= DEADLINE_S)),
        "answered": float(np.mean(np.isfinite(flat))),
        "p50_ms": _percentile_ms(flat, 50),
        "p99_ms": _percentile_ms(flat, 99),
        "cpu_us_per_sample": cpu / flat.size * 1e6,
        # A process that falls behind answers fewer samples than were sent: its cost per
        # sample it did answer is this one.
        "cpu_us_per_answered": cpu / max(1, int(np.isfinite(flat).sum())) * 1e6,
        "cpu_share": cpu / (samples * dt),
        # Where in the run the late samples are: a start-up transient, or spread over it.
        "by_second": [{"second": int(a * dt), "late": int(np.sum(lat[:, a:b] > DEADLINE_S)),
                       "p99_ms": _percentile_ms(lat[:, a:b].ravel(), 99)}
                      for a, b in ((a, min(samples, a + round(1 / dt)))
                                   for a in range(0, samples, round(1 / dt)))],
    }


def _percentile_ms(latency_s: np.ndarray, q: float) -> float:
    """The q-th percentile in ms, a sample never answered counting as infinitely late."""
    ordered = np.sort(latency_s)
    return float(
        ordered[min(len(ordered) - 1, int(np.ceil(q / 100 * len(ordered))) - 1)] * 1e3
    )


def run_size(
    n: int,
    rate_hz: float,
    duration_s: float,
    zenoh_modes: list[bool],
    tmp: Path,
    data: list[list[bytes]],
) -> list[dict[str, Any]]:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    rows = []
    try:
        for target in [
            "echo",
            *(("service zenoh" if z else "service") for z in zenoh_modes),
        ]:
            echo = target == "echo"
            proc = (
                start_echo()
                if echo
                else start_service(
                    ports, target.endswith("zenoh"), tmp, f"bench{n}-{int(rate_hz)}"
                )
            )
            try:
                port = listening_port(proc, echo)
                if not echo:
                    time.sleep(
                        0.5
                    )  # let its heartbeats and Zenoh session settle; not a sync
                row = drive(socks, ("127.0.0.1", port), data, rate_hz, proc.pid, echo)
            finally:
                proc.terminate()
                proc.wait(10)
            row["target"] = target
            rows.append(row)
            print(
                f"  {target:14s} {n:4d} x {rate_hz:g} Hz: within 20 ms "
                f"{row['within_20ms'] * 100:7.3f} %, p50 {row['p50_ms']:7.2f} ms, "
                f"p99 {row['p99_ms']:8.2f} ms, answered {row['answered'] * 100:5.1f} %, CPU "
                f"{row['cpu_us_per_sample']:6.1f} us per sample sent, "
                f"{row['cpu_us_per_answered']:6.1f} per sample answered "
                f"({row['cpu_share'] * 100:5.1f} % of a core)",
                flush=True,
            )
            if row["within_20ms"] < 1.0:
                print("  " + " " * 14 + " by second of the run, late beyond 20 ms / p99 (ms): "
                      + ", ".join(f"{b['late']} / {b['p99_ms']:.1f}" for b in row["by_second"]),
                      flush=True)
            for s in socks:  # drain what is left of this run
                s.setblocking(False)
                try:
                    while s.recv(2048):
                        pass
                except BlockingIOError:
                    pass
    finally:
        for s in socks:
            s.close()
    return rows


def idle(seconds: float, tmp: Path, zenoh: bool) -> dict[str, float]:
    """CPU share of a service with a vehicle configured and silent, then with one at 250 Hz."""
    RATE["hz"] = 250.0  # the one vehicle is a 250 Hz one
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    proc = start_service([s.getsockname()[1]], zenoh, tmp, "benchidle")
    try:
        listening_port(proc, False)
        time.sleep(1.0)
        c0, t0 = cpu_s(proc.pid), time.monotonic()
        time.sleep(seconds)  # measuring an idle process: nothing to wait on
        share_idle = (cpu_s(proc.pid) - c0) / (time.monotonic() - t0)
    finally:
        proc.terminate()
        proc.wait(10)
    data = encode_fleet(1, 250.0, int(seconds * 250))
    rows = run_size_one(s, data, tmp, zenoh)
    s.close()
    return {
        "idle_share": share_idle,
        "one_vehicle_share": rows["cpu_share"],
        "one_vehicle_within_20ms": rows["within_20ms"],
    }


def run_size_one(
    s: socket.socket, data: list[list[bytes]], tmp: Path, zenoh: bool
) -> dict[str, Any]:
    proc = start_service([s.getsockname()[1]], zenoh, tmp, "benchone")
    try:
        port = listening_port(proc, False)
        time.sleep(0.5)
        return drive([s], ("127.0.0.1", port), data, 250.0, proc.pid, False)
    finally:
        proc.terminate()
        proc.wait(10)


def in_memory(
    sizes: list[int], rate_hz: float, rounds: int = 400, repeats: int = 8
) -> list[dict[str, Any]]:
    """The protocol alone, without sockets: process CPU per sample of ``receive_datagram``
    (one datagram at a time), ``receive_datagrams`` (one call per round of every vehicle's
    sample), and ``receive_datagrams`` with pymavlink's parser (``MavCodec(fast=False)``: no
    raw decode, so no batch either), alternating, ``repeats`` runs of ``rounds`` rounds each."""
    from ftc_common.config import load_vehicle_config
    from ftc_common.mavlink.codec import MavCodec as Codec
    from ftc_common.model.gains import load_gains
    from gcs_service.service.mavlink_adapter import GCS_COMPID
    from gcs_service.service.protocol import GcsProtocol, GcsSettings

    cfg = load_vehicle_config(CONFIG)
    gains = load_gains(SYNTH, cfg.plant)
    out = []
    for n in sizes:
        data = encode_fleet(n, rate_hz, rounds * repeats)
        addrs = [("127.0.0.1", 20000 + i) for i in range(n)]
        settings = GcsSettings(
            vehicles=tuple(addrs), bindings={i + 1: a for i, a in enumerate(addrs)}
        )
        protos: dict[Any, GcsProtocol] = {
            True: GcsProtocol(cfg, gains, settings),
            False: GcsProtocol(cfg, gains, settings),
            "pymavlink": GcsProtocol(cfg, gains, settings, codec=Codec(
                system_id=settings.sys_id, component_id=GCS_COMPID, fast=False)),
        }
        times: dict[Any, list[float]] = {True: [], False: [], "pymavlink": []}
        for r in range(repeats):
            for batched, proto in protos.items():
                c0 = time.process_time()
                for k in range(r * rounds, (r + 1) * rounds):
                    now = k / rate_hz
                    if batched:
                        proto.receive_datagrams(
                            [(data[i][k], addrs[i]) for i in range(n)], now
                        )
                    else:
                        for i in range(n):
                            proto.receive_datagram(data[i][k], addrs[i], now)
                    proto.datagrams_to_send()
                    proto.events()
                times[batched].append((time.process_time() - c0) / (rounds * n) * 1e6)
        row = {
            "vehicles": n,
            "per_datagram_us": times[False],
            "batched_us": times[True],
            "pymavlink_us": times["pymavlink"],
        }
        med = {k: float(np.median(v)) for k, v in times.items()}
        print(
            f"  in memory {n:4d} vehicles: receive_datagram min "
            f"{min(times[False]):6.1f} median {med[False]:6.1f} us, "
            f"receive_datagrams min {min(times[True]):6.1f} median "
            f"{med[True]:6.1f} us, with pymavlink's parser median {med['pymavlink']:6.1f} us "
            f"per sample: the fast path saves {med['pymavlink'] / med[True]:.2f}x",
            flush=True,
        )
        out.append(row)
    return out


def medians(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The median of each figure over the repeats of every (size, target); printed too."""
    keys = ("within_20ms", "p50_ms", "p99_ms", "cpu_us_per_sample", "cpu_share")
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["vehicles"], r["target"]), []).append(r)
    out = []
    print(f"medians of {max(len(g) for g in groups.values())} runs:")
    for (n, target), g in groups.items():
        m = {k: float(np.median([r[k] for r in g])) for k in keys}
        out.append({"vehicles": n, "target": target, "runs": len(g), **m})
        each = ", ".join(f"{r['within_20ms'] * 100:.3f}" for r in g)
        print(
            f"  {target:14s} {n:4d} vehicles: within 20 ms {m['within_20ms'] * 100:7.3f} % "
            f"(runs: {each}), p50 "
            f"{m['p50_ms']:.2f} ms, p99 {m['p99_ms']:.2f} ms, CPU "
            f"{m['cpu_us_per_sample']:.1f} us per sample",
            flush=True,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="1,10,20,40,60,80,100")
    p.add_argument("--rate", type=float, default=250.0)
    p.add_argument(
        "--duration", type=float, default=5.0, help="seconds of traffic per run"
    )
    p.add_argument("--zenoh", choices=("both", "on", "off"), default="both")
    p.add_argument(
        "--idle",
        type=float,
        default=0.0,
        help="also measure the idle and one-vehicle CPU share over this many s",
    )
    p.add_argument(
        "--in-memory",
        action="store_true",
        help="only the protocol's CPU per sample without sockets, per datagram "
        "against batched, for each size",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="run every size this many times (the echo and the service in turn each time) "
        "and end with the median of each figure",
    )
    p.add_argument(
        "--batch-window-us",
        type=float,
        default=None,
        metavar="US",
        help="the service's --batch-window-us (default: the service's own default)",
    )
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.batch_window_us is not None:
        SERVICE_ARGS[:] = ["--batch-window-us", f"{a.batch_window_us:g}"]
    if a.repeats < 1:
        p.error(f"--repeats: expected at least 1, got {a.repeats}")
    info = print_machine("pymavlink", "eclipse-zenoh")
    print(
        f"load: {os.getloadavg()[0]:.2f} (1-min average) at {time.strftime('%H:%M:%S', time.gmtime())} UTC"
    )
    modes = {"both": [False, True], "on": [True], "off": [False]}[a.zenoh]
    sizes = [int(x) for x in a.sizes.split(",")]
    if a.rate not in RATE_FILES:
        p.error(
            f"--rate: {a.rate:g} Hz has no configuration here; one of "
            f"{', '.join(f'{r:g}' for r in RATE_FILES)}"
        )
    RATE["hz"] = a.rate
    results: dict[str, Any] = {
        "machine": info,
        "rate_hz": a.rate,
        "duration_s": a.duration,
        "runs": [],
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "service_args": list(SERVICE_ARGS),
    }
    if a.in_memory:
        results["in_memory"] = in_memory(sizes, a.rate)
        if a.json is not None:
            a.json.write_text(json.dumps(results, indent=1))
        return 0
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        samples = int(a.duration * a.rate)
        for n in sizes:
            data = encode_fleet(n, a.rate, samples)
            for _ in range(a.repeats):
                results["runs"] += run_size(n, a.rate, a.duration, modes, tmp, data)
        if a.repeats > 1:
            results["medians"] = medians(results["runs"])
        if a.idle > 0:
            for z in modes:
                r = idle(a.idle, tmp, z)
                results[f"idle{'_zenoh' if z else ''}"] = r
                print(
                    f"  idle ({'zenoh' if z else 'no zenoh'}): {r['idle_share'] * 100:.2f} % "
                    f"of a core; one vehicle at 250 Hz: {r['one_vehicle_share'] * 100:.2f} %"
                )
    results["load_after"] = os.getloadavg()[0]
    print(f"load: {results['load_after']:.2f} (1-min average) at the end")
    if a.json is not None:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
