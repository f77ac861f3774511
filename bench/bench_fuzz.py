"""Fuzz both processes' UDP ports at the scale of the goal, in real time, paced: RELIABILITY.md
requirement 4 and the telemetry-gap targets of docs/reliability.md §4-5.

    python bench/bench_fuzz.py [--count 1000000] [--rate 5000] [--max-seconds 900] [--seed 1]
                               [--allow-unsigned-read] [--sched idle|normal] [--nice 10]
                               [--generate ahead|live]
                               [--progress-s 10] [--json PATH]
                               [--keep DIR]

A signed deployment on 127.0.0.1: ``sim-vehicle`` in real time (250 Hz) and ``gcs-service run``
correcting it, one key file; a signed client (a peer of the vehicle, its telemetry turned down)
that set fault profiles ready to arm (FLT1/2 bias 0.5, FLT3 gain 0.5: any forged
MAV_CMD_INJECT_FAILURE that landed would arm one). A fuzzer socket, which the service is
configured to listen to (so its datagrams reach the service's codec) but which never holds the
key, then sends each port ``--count`` datagrams at ``--rate`` datagrams/s, for at most
``--max-seconds``:

structure-aware   valid frames of every message the vehicle or the service handles (HEARTBEAT,
                  RADIO_STATUS, PARAM_SET, PARAM_REQUEST_LIST/READ, COMMAND_LONG/INT with
                  INJECT_FAILURE, SET/GET_MESSAGE_INTERVAL and others, SET_ACTUATOR_CONTROL_TARGET;
                  ATTITUDE, LOCAL_POSITION_NED, ACTUATOR_CONTROL_TARGET and whole telemetry
                  samples), 1-3 fields mutated to hostile values (NaN, inf, extremes, wrong
                  targets, far times, junk names), and a signing block that is absent, made
                  with a wrong key (now, 2 min back, a day ahead, the largest timestamp), junk,
                  borrowed from a real frame, or a real frame's with one byte changed; replays
                  of real frames, reflections of the target's own, MAVLink 1;
random            random bytes (1 B to 64 KB, some starting with a frame magic), truncated
                  frames, datagrams of 2-20 frames, 64 KB packed with one request.

By default (``--generate ahead``) the datagrams of the flood are made after the probe and before
the flood, so that the flood itself costs the fuzzer little more than a ``sendto`` per datagram:
the rate asked for is then reached whatever CPU the processes under test leave it. Replays,
reflections and the other datagrams made from frames the processes handled are still made as they
are sent, so that they are as fresh as in a live flood. ``--generate live`` makes each as it is
sent.

Before the flood, one 64 KB datagram of PARAM_REQUEST_LIST goes to the vehicle from the fuzzer
(a stranger) and one, signed, from the client (a peer): the amplification probe.

Reported per process:

exceptions escaped   "Traceback" in its stderr + codec internal_error + 1 if it died or did not
                     exit 0 on SIGTERM.
forged acted upon    frames its codec accepted (its tlog, re-verified here with hashlib) that
                     are neither authentic on a legitimate stream nor allowed unsigned; replays
                     among them; datagrams sent to the fuzzer (vehicle: any; service: any but
                     its HEARTBEAT, i.e. a correction of a forged sample); vehicle: parameters
                     differing from what the client set, u_add beyond 0.25 (an armed 0.5 bias
                     or a forged correction would show); service: channels for a sysid but 1.
telemetry gap        intervals between consecutive samples, sent (vehicle tlog) and received
                     (service tlog), in sample intervals (4 ms): p50, p99, p99.9, max, for the
                     baseline, the probe, the flood and the cool-down; and how late the service
                     recorded (had answered) each sample, in ms (its tlog stamp less the vehicle's).
memory growth        resident set size (MB) at the end of the flood minus just before it.
drops by reason      the vehicle's "drops:" report and the service's Zenoh status, read after a
                     stale-stream sentinel (a frame only the key holder can make, sent last).

The generators are in ``bench/fuzz_frames.py``, the tlog audit and the gap statistics in
``bench/fuzz_audit.py``. Progress every --progress-s. Exit status 1 if anything escaped, was acted upon, or a target was
missed (gap p99.9 > 2 or max > 5 intervals in the flood, > 2 in the probe; growth >= 5 MB).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import shutil
import socket
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "integration"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402
from fuzz_audit import (DT_S, TlogTail, applied_u_add_max, audit, gap_stats,  # noqa: E402
                        ids_of, read_all, sample_latency)
from fuzz_frames import (SERVICE_MESSAGES, VEHICLE_MESSAGES, Generator, Target,  # noqa: E402
                         now_us)
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402
from support import HostCanary  # noqa: E402
from test_signing_e2e import (SignedClient, make_key, parse_drops, start_service,  # noqa: E402
                              start_vehicle)

from ftc_common.mavlink.codec import MavCodec  # noqa: E402
from ftc_common.mavlink.signing import SigningConfig  # noqa: E402
from gcs_service.runs.live import stop_process  # noqa: E402
from gcs_service.runs.mavclient import _param_id  # noqa: E402

MB = 1 << 20
PROFILES = (("FLT1_TYPE", 1.0), ("FLT1_OFFSET", 0.5), ("FLT2_TYPE", 1.0), ("FLT2_OFFSET", 0.5),
            ("FLT3_GAIN", 0.5))
UADD_ACTED = 0.25                               # |u_add| beyond this: a bias or a forgery landed
GAP_TARGETS = {"probe": (2.0, 2.0), "flood": (2.0, 5.0)}   # phase: (p99.9, max) in intervals
GROWTH_TARGET_MB = 5.0
HOST_HELD_S = 0.012        # a canary missed 3 of its 4 ms ticks: the host held its CPU
MAX_BEHIND_S = 0.02        # behind its schedule by more than this, the fuzzer counts it ...
CATCH_UP = 1.25            # ... and catches up at no more than this many times the rate
VEHICLE_IDS, SERVICE_IDS, CLIENT_IDS = (1, 1), (255, 190), (254, 190)
VEHICLE_STREAM, SERVICE_STREAM, CLIENT_STREAM = (1, 1, 0), (255, 190, 1), (254, 190, 2)


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (s)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields_ = fh.read().rsplit(")", 1)[1].split()
        return (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


# -- the live deployment -------------------------------------------------------------------


class Fuzzer(asyncio.DatagramProtocol):
    """The fuzzer's socket: sends what it is given, counts what comes back, by sender."""

    def __init__(self) -> None:
        self.transport: asyncio.DatagramTransport | None = None
        self.received: Counter[tuple[int, str]] = Counter()
        self.codec = MavCodec(system_id=0, component_id=0)
        self.send_errors = 0

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        frames = self.codec.decode(data)
        for f in frames:
            self.received[(addr[1], f.name)] += 1
        if not frames:
            self.received[(addr[1], "?")] += 1

    def error_received(self, exc: Exception) -> None:
        self.send_errors += 1

    def send(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        try:
            self.transport.sendto(data, addr)
        except OSError:
            self.send_errors += 1


class StatusTap:
    """The service's Zenoh status documents and alarms (a loopback peer)."""

    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        from gcs_service.bus.zenoh_config import ZenohConfig

        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self.loop = asyncio.get_running_loop()
        self.status: dict[str, dict[str, Any]] = {}
        self.alarms: list[dict[str, Any]] = []
        self.session = zenoh.open(conf)
        self.subs = [self.session.declare_subscriber("ftc/*/status", self._on),
                     self.session.declare_subscriber("ftc/*/alarm", self._on)]

    def _on(self, sample: Any) -> None:          # a Zenoh thread
        key, payload = str(sample.key_expr), bytes(sample.payload.to_bytes())
        self.loop.call_soon_threadsafe(self._add, key, payload)

    def _add(self, key: str, payload: bytes) -> None:
        try:
            doc = json.loads(payload)
        except ValueError:
            return
        if key.endswith("/status"):
            self.status[key.split("/")[1]] = doc
        else:
            self.alarms.append(doc)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def stale_sentinel(key: bytes, sys_id: int, build: Callable[[Any], Any]) -> bytes:
    """A frame signed with the key on a new stream two minutes behind: ``stale_stream``."""
    codec = MavCodec(system_id=sys_id, component_id=1, signing=SigningConfig(key=key, link_id=9),
                     now_us=lambda: now_us() - 120_000_000)
    return codec.encode(build(codec.mav))


@dataclass
class Settings:
    count: int
    rate: float
    max_seconds: float
    seed: int
    allow_unsigned_read: bool
    progress_s: float
    nice: int = 10
    sched: str = "idle"
    generate: str = "ahead"
    baseline_s: float = 3.0
    probe_s: float = 2.0
    cooldown_s: float = 2.0


async def run(tmp: Path, st: Settings) -> dict[str, Any]:
    with HostCanary(tmp / "canary.txt") as canary:
        return await _run(tmp, st, canary)


async def _run(tmp: Path, st: Settings, canary: HostCanary) -> dict[str, Any]:
    rng = random.Random(st.seed)
    key, key_file = make_key(tmp, 5000 + st.seed)
    vtlog, stlog = tmp / "vehicle.tlog", tmp / "service.tlog"
    vargs = ["--key-file", str(key_file), "--tlog", str(vtlog)]
    if st.allow_unsigned_read:
        vargs.append("--allow-unsigned-read")
    loop = asyncio.get_running_loop()
    fuzz_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fuzz_sock.bind(("127.0.0.1", 0))
    fuzz_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * MB)
    _, fuzzer = await loop.create_datagram_endpoint(Fuzzer, sock=fuzz_sock)
    fport = fuzz_sock.getsockname()[1]
    vehicle, vport, vlog = await start_vehicle(tmp, "vehicle", *vargs)
    vaddr = ("127.0.0.1", vport)
    service: Any = None
    tap: StatusTap | None = None
    times: dict[str, float] = {}
    rss: dict[str, list[tuple[float, float]]] = {"vehicle": [], "service": []}
    result: dict[str, Any] = {}
    errors: list[str] = []
    try:
        service, sinfo, slog = await start_service(
            tmp, "service", [vport, fport], "--key-file", str(key_file), "--tlog", str(stlog),
            "--zenoh-listen", "tcp/127.0.0.1:0", "--zenoh-adminspace", "--gamma", "10")
        saddr = ("127.0.0.1", int(sinfo["port"]))
        tap = StatusTap(sinfo["zenoh"])
        async with SignedClient(vaddr, key=key) as cli:
            await cli.connect()
            for name, value in PROFILES:
                await cli.set_param(name, value)
            for msg_id, iv in ((mavlink2.MAVLINK_MSG_ID_ATTITUDE, -1),
                               (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1),
                               (mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET, 1_000_000)):
                await cli.set_message_interval(msg_id, iv)
            expected = {_param_id(f.msg): float(f.msg.param_value) for f in await cli.param_list()}
            await wait_for(lambda: tap.status.get("vehicle1", {}).get("samples", 0) > 250, 30.0,
                           "the service to correct the vehicle")
            # On one machine with the processes under test, this process stands for senders
            # elsewhere: the fuzzer, and the client whose 64 KB request the probe sends (its
            # replies are received and verified here). It takes the CPU they leave, from the
            # baseline on, so that every phase is measured alike. SCHED_IDLE says exactly that
            # (it runs only on a CPU nobody else wants, and a waking process preempts it at
            # once); "normal" with --nice only weighs it down, so it still delays them on a
            # busy CPU.
            if st.sched == "idle":
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            elif st.nice:
                os.nice(st.nice)
            # -- baseline ------------------------------------------------------------------
            times["baseline"] = time.time()
            await asyncio.sleep(st.baseline_s)
            # -- the amplification probe ----------------------------------------------------
            times["probe"] = time.time()
            stranger = MavCodec(system_id=200, component_id=1)
            frame = stranger.encode(stranger.mav.param_request_list_encode(1, 1))
            fuzzer.send(frame * (65507 // len(frame)), vaddr)
            peer_list = [cli.encode(cli.codec.mav.param_request_list_encode(1, 1))
                         for _ in range(65507 // 27)]
            cli.send_raw(b"".join(peer_list))
            await asyncio.sleep(st.probe_s)
            # -- the flood ------------------------------------------------------------------
            targets = {"vehicle": Target("vehicle", VEHICLE_MESSAGES,
                                         (CLIENT_IDS, SERVICE_IDS, (200, 1), (255, 1))),
                       "service": Target("service", SERVICE_MESSAGES,
                                         (VEHICLE_IDS, (9, 1), (3, 1), (1, 0)))}
            gens = {n: Generator(t, random.Random(rng.random())) for n, t in targets.items()}
            addr = {"vehicle": vaddr, "service": saddr}
            tails = {"vehicle": TlogTail(vtlog), "service": TlogTail(stlog)}
            rss["vehicle"].append((time.time(), rss_mb(vehicle.pid)))
            rss["service"].append((time.time(), rss_mb(service.pid)))
            stream: dict[str, list[bytes | str]] | None = None
            if st.generate == "ahead":
                stream = await _generate_ahead(gens, tails, targets, st)
            cpu0 = {"vehicle": cpu_s(vehicle.pid), "service": cpu_s(service.pid),
                    "bench": time.process_time()}
            times["flood"] = time.time()
            t0 = time.monotonic()
            period = 1.0 / st.rate if st.rate > 0 else 0.0
            i = behind = 0
            catching: tuple[float, int] | None = None  # (time, count) when it fell behind
            next_pool = next_progress = 0.0
            while i < st.count:
                elapsed = time.monotonic() - t0
                if elapsed > st.max_seconds:
                    errors.append(f"--max-seconds {st.max_seconds:g} reached after {i} "
                                  f"datagrams per port")
                    break
                if elapsed >= next_pool:
                    _refresh_pools(tails, targets)
                    next_pool = elapsed + 1.0
                if elapsed >= next_progress:
                    _progress(i, st, elapsed, vehicle.pid, service.pid, rss)
                    next_progress = elapsed + st.progress_s
                if stream is None:
                    for name in ("vehicle", "service"):
                        fuzzer.send(gens[name].next(), addr[name])
                else:
                    for name in ("vehicle", "service"):
                        item = stream[name][i]
                        fuzzer.send(item if isinstance(item, bytes) else gens[name].make(item),
                                    addr[name])
                i += 1
                if period:
                    # The schedule is absolute (datagram i at t0 + i / rate), so the rate
                    # asked for is the rate reached. Behind it (the fuzzer lacked CPU), the
                    # backlog is caught up at no more than CATCH_UP times the rate, not in
                    # one burst: the flood is never more intense than that.
                    now = time.monotonic()
                    ahead = t0 + i * period - now
                    if ahead < -MAX_BEHIND_S and catching is None:
                        catching = (now, i)
                        behind += 1
                    elif ahead >= 0.0:
                        catching = None
                    if catching is not None:
                        pace = catching[0] + (i - catching[1]) * period / CATCH_UP - now
                        if pace < -MAX_BEHIND_S:      # behind the catching-up pace too
                            catching, pace = (now, i), 0.0
                        ahead = max(ahead, pace)
                    if ahead > 0.001:
                        await asyncio.sleep(ahead)
                    elif i % 64 == 0:
                        await asyncio.sleep(0)
                elif i % 64 == 0:
                    await asyncio.sleep(0)
            times["flood_end"] = time.time()
            flood_s = time.monotonic() - t0
            cpu = {"vehicle": cpu_s(vehicle.pid) - cpu0["vehicle"],
                   "service": cpu_s(service.pid) - cpu0["service"],
                   "bench": time.process_time() - cpu0["bench"]}
            rss["vehicle"].append((time.time(), rss_mb(vehicle.pid)))
            rss["service"].append((time.time(), rss_mb(service.pid)))
            _progress(i, st, flood_s, vehicle.pid, service.pid, rss)
            await asyncio.sleep(st.cooldown_s)
            times["end"] = time.time()
            # -- final reads ----------------------------------------------------------------
            final = {_param_id(f.msg): float(f.msg.param_value) for f in await cli.param_list()}
            cli.send_raw(stale_sentinel(key, 77, lambda m: m.heartbeat_encode(6, 8, 0, 0, 4)))
            fuzzer.send(stale_sentinel(key, 77, lambda m: m.heartbeat_encode(6, 8, 0, 0, 4)),
                        saddr)
            report = await cli.wait_text(lambda t: t.startswith("drops: ")
                                         and parse_drops(t).get("stale_stream", 0) >= 1, 20.0)
            if report is None:
                errors.append("the vehicle's drop report never counted the sentinel")
            try:
                await wait_for(lambda: tap.status.get("vehicle1", {}).get(
                    "mavlink_drops", {}).get("stale_stream", 0) >= 1, 20.0, "the service status")
            except TimeoutError as exc:
                errors.append(str(exc))
            status = dict(tap.status)
            alive = {"vehicle": vehicle.returncode is None, "service": service.returncode is None}
    finally:
        if tap is not None:
            tap.close()
        rcs = {"service": await stop_process(service) if service is not None else -1,
               "vehicle": await stop_process(vehicle)}
        fuzz_sock.close()

    # -- analysis ------------------------------------------------------------------------------
    windows = {"baseline": (times["baseline"], times["probe"]),
               "probe": (times["probe"], times["probe"] + st.probe_s),
               "flood": (times["flood"], times["flood_end"]),
               "cooldown": (times["flood_end"], times["end"])}
    vrec, srec = read_all(vtlog), read_all(stlog)
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE
    v_sent = np.array([t * 1e-6 for t, r in vrec if ids_of(r) == (1, 1, att)])
    s_recv = np.array([t * 1e-6 for t, r in srec if ids_of(r) == (1, 1, att)])
    gaps = {"vehicle sent": gap_stats(v_sent, windows), "service received": gap_stats(s_recv, windows)}
    latency = sample_latency(vrec, srec, windows)
    host = host_stalls(canary, v_sent, windows)
    # With --allow-unsigned-read the vehicle's codec lets every unsigned frame through, and the
    # vehicle itself drops the unsigned writes: what it did is judged by the other checks.
    unsigned_ok = None if st.allow_unsigned_read else {"HEARTBEAT", "RADIO_STATUS"}
    va = audit(vrec, key, VEHICLE_IDS, {SERVICE_STREAM, CLIENT_STREAM}, unsigned_ok)
    sa = audit(srec, key, SERVICE_IDS, {VEHICLE_STREAM}, {"HEARTBEAT", "RADIO_STATUS"})
    uadd_max = applied_u_add_max(vrec, times["probe"], times["end"])
    vdrops = parse_drops(report) if report else {}
    sdoc = status.get("vehicle1", {})
    sdrops = {k: v for k, v in sdoc.get("mavlink_drops", {}).items() if v and k != "accepted"}
    to_fuzzer_v = sum(n for (port, _), n in fuzzer.received.items() if port == vport)
    to_fuzzer_s = sum(n for (port, name), n in fuzzer.received.items()
                      if port == saddr[1] and name != "HEARTBEAT")
    params = sorted(k for k in expected if final.get(k) != expected[k])
    growth = {n: (r[-1][1] - r[0][1]) if len(r) >= 2 else math.nan for n, r in rss.items()}

    def escaped(log: Path, drops: dict[str, int], name: str) -> int:
        tb = log.read_text(errors="replace").count("Traceback")
        return tb + drops.get("internal_error", 0) + int(not alive[name] or rcs[name] != 0)

    rows = {
        "sim-vehicle (signed)": {
            "datagrams": gens["vehicle"].datagrams, "bytes": gens["vehicle"].bytes,
            "by_category": dict(gens["vehicle"].sent),
            "escaped": escaped(vlog, vdrops, "vehicle"),
            "acted_upon": {"forged frames accepted": len(va.forged),
                           "replayed frames accepted": len(va.replayed),
                           "datagrams to the fuzzer": to_fuzzer_v,
                           "parameters changed": len(params),
                           f"u_add beyond {UADD_ACTED}": int(uadd_max > UADD_ACTED)},
            "accepted_unsigned": dict(va.allowed_unsigned), "drops": vdrops,
            "u_add_max": uadd_max, "changed_parameters": params,
            "forged_examples": (va.forged + va.replayed)[:5],
            "rss_mb": rss["vehicle"], "growth_mb": growth["vehicle"]},
        "gcs-service (signed)": {
            "datagrams": gens["service"].datagrams, "bytes": gens["service"].bytes,
            "by_category": dict(gens["service"].sent),
            "escaped": escaped(slog, sdoc.get("mavlink_drops", {}), "service"),
            "acted_upon": {"forged frames accepted": len(sa.forged),
                           "replayed frames accepted": len(sa.replayed),
                           "corrections to the fuzzer": to_fuzzer_s,
                           "forged channels": len([v for v in status if v != "vehicle1"])},
            "accepted_unsigned": dict(sa.allowed_unsigned), "drops": sdrops,
            "foreign": sdoc.get("foreign_datagrams"),
            "wrong_address": sdoc.get("wrong_address_samples"),
            "rejected": sdoc.get("rejected"), "corrections": sdoc.get("corrections"),
            "forged_examples": (sa.forged + sa.replayed)[:5],
            "rss_mb": rss["service"], "growth_mb": growth["service"]},
    }
    for r in rows.values():
        r["acted_upon_total"] = sum(r["acted_upon"].values())
    for key_, name in (("sim-vehicle (signed)", "vehicle"), ("gcs-service (signed)", "service")):
        rows[key_]["cpu_share_flood"] = cpu[name] / flood_s if flood_s > 0 else math.nan
    result.update(rows=rows, gaps=gaps, latency=latency, host=host, flood_s=flood_s, per_port=i,
                  bench_cpu_share_flood=cpu["bench"] / flood_s if flood_s > 0 else math.nan,
                  achieved_rate=i / flood_s if flood_s > 0 else math.nan,
                  fault_alarms=sum(1 for a in tap.alarms if a.get("kind") == "fault"
                                   and a.get("event") == "raise"),
                  send_errors=fuzzer.send_errors, fuzzer_fell_behind=behind, errors=errors)
    return result


def host_stalls(canary: HostCanary, sent: np.ndarray,
                windows: dict[str, tuple[float, float]]) -> dict[str, Any]:
    """What the host did, from the canaries (``tests/support.py``: one process pinned to each
    CPU, noting the clock every 4 ms): per window the longest gap of any canary (ms), and each
    gap in the samples the vehicle sent beyond the window's largest target (5 intervals in
    the flood, 2 in the probe) with the longest canary gap within it. ``held`` is true when a
    canary, too, was stopped for 12 ms or more and for all of that gap but 2 intervals: the
    host held that CPU, and the vehicle, queued on it, may have waited for it."""
    ticks = canary.ticks()
    longest = {name: 1e3 * canary.longest_gap_s(a, b, ticks) for name, (a, b) in windows.items()}
    gaps = np.diff(sent) / DT_S
    beyond = []
    for phase, (_, worst) in GAP_TARGETS.items():
        a, b = windows[phase]
        for j in np.nonzero((sent[1:] >= a) & (sent[1:] < b) & (gaps > worst))[0]:
            c = canary.longest_gap_s(sent[j], sent[j + 1], ticks)
            beyond.append({"phase": phase, "t_s": round(float(sent[j + 1] - a), 3),
                           "gap": round(float(gaps[j]), 2), "canary_ms": round(1e3 * c, 1),
                           "held": bool(c >= max(HOST_HELD_S, (gaps[j] - 2) * DT_S))})
    return {"canary_longest_ms": longest, "beyond_target": beyond}


async def _generate_ahead(gens: dict[str, Generator], tails: dict[str, TlogTail],
                          targets: dict[str, Target], st: Settings
                          ) -> dict[str, list[bytes | str]]:
    """The datagrams of the flood, made before it (``--generate ahead``), so that the flood
    costs the fuzzer about a ``sendto`` per datagram and its pace does not depend on the CPU
    the processes under test leave it. Those made from frames the processes handled
    (replays, reflections, real frames mutated or lending their signature:
    ``Generator.LIVE``, about a quarter) stay categories, made as they are sent from pools
    refreshed every second, so that a replay is as fresh as in a live flood. Made in slices,
    the event loop turning between them (the client's heartbeats keep it a peer). The times
    the other frames claim (sample times, a forger's "now") are those of the generation, up
    to its length (printed) before they are sent."""
    out: dict[str, list[bytes | str]] = {"vehicle": [], "service": []}
    t0 = time.monotonic()
    next_pool = next_progress = 0.0
    while len(out["vehicle"]) < st.count:
        elapsed = time.monotonic() - t0
        if elapsed >= next_pool:
            _refresh_pools(tails, targets)
            next_pool = elapsed + 1.0
        if elapsed >= next_progress:
            print(f"  generating: {len(out['vehicle']):>9}/{st.count} datagrams per port, "
                  f"{elapsed:6.1f} s", flush=True)
            next_progress = elapsed + st.progress_s
        for _ in range(min(500, st.count - len(out["vehicle"]))):
            out["vehicle"].append(gens["vehicle"].next_ahead())
            out["service"].append(gens["service"].next_ahead())
        await asyncio.sleep(0)
    print(f"  generated {st.count} datagrams per port in {time.monotonic() - t0:.1f} s",
          flush=True)
    return out


def _refresh_pools(tails: dict[str, TlogTail], targets: dict[str, Target]) -> None:
    """Fresh material from the tlogs: what each target processed (to replay to it) and what
    it sent itself (to reflect), and the vehicle's current sample time."""
    vt, stg = targets["vehicle"], targets["service"]
    for _t, raw in tails["vehicle"].poll():
        ids = ids_of(raw)
        if ids is None:
            continue
        if ids[:2] == VEHICLE_IDS:
            vt.own.append(raw)
            stg.replay.append(raw)                  # the service received it as well
            if ids[2] == mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET and len(raw) >= 18:
                t = int.from_bytes(raw[10:18], "little")
                vt.t_us = stg.t_us = t + 4000
        elif ids[:2] in (SERVICE_IDS, CLIENT_IDS):
            vt.replay.append(raw)
    for _t, raw in tails["service"].poll():
        ids = ids_of(raw)
        if ids is not None and ids[:2] == SERVICE_IDS:
            stg.own.append(raw)


def _progress(i: int, st: Settings, elapsed: float, vpid: int, spid: int,
              rss: dict[str, list[tuple[float, float]]]) -> None:
    rate = i / elapsed if elapsed > 0 else 0.0
    print(f"  t={elapsed:7.1f} s  {i:>9}/{st.count} datagrams per port  {rate:8.0f}/s per port"
          f"  RSS vehicle {rss_mb(vpid):6.1f} MB  service {rss_mb(spid):6.1f} MB", flush=True)


# -- report --------------------------------------------------------------------------------


def fmt_gap(g: dict[str, float]) -> str:
    if not g.get("n"):
        return "-"
    return f"{g['p50']:.2f} / {g['p99']:.2f} / {g['p99.9']:.2f} / {g['max']:.2f}"


def print_table(res: dict[str, Any]) -> None:
    rows = res["rows"]
    width = 44

    def line(label: str, cells: list[str]) -> None:
        print(f"{label:<28}" + "".join(f"{c:<{width}}" for c in cells))

    line("", list(rows))
    line("", ["-" * (width - 2)] * len(rows))
    line("datagrams fuzzed", [f"{r['datagrams']} ({r['bytes'] / 1e6:.1f} MB)" for r in rows.values()])
    line("exceptions escaped", [str(r["escaped"]) for r in rows.values()])
    line("forged acted upon", [str(r["acted_upon_total"]) for r in rows.values()])
    cells = [[f"  {k}={v}" for k, v in r["acted_upon"].items()] for r in rows.values()]
    for j in range(max(len(c) for c in cells)):
        line("", [c[j] if j < len(c) else "" for c in cells])
    def unsigned(counts: dict[str, int]) -> str:
        if len(counts) > 2:
            return f"{sum(counts.values())} frames of {len(counts)} messages"
        return ", ".join(f"{k}={v}" for k, v in sorted(counts.items())) or "0"

    line("accepted unsigned", [unsigned(r["accepted_unsigned"]) for r in rows.values()])
    line("CPU during the flood", [f"{100 * r['cpu_share_flood']:.0f} % of a core"
                                  for r in rows.values()])
    line("memory growth (MB)", [f"{r['growth_mb']:+.2f} (RSS {r['rss_mb'][0][1]:.1f} -> "
                                f"{r['rss_mb'][-1][1]:.1f})" for r in rows.values()])
    drops = [[f"{k}={v}" for k, v in sorted(r["drops"].items())] or ["none"]
             for r in rows.values()]
    for j in range(max(len(d) for d in drops)):
        line("drops by reason" if j == 0 else "", [d[j] if j < len(d) else "" for d in drops])
    print()
    print("telemetry gap in sample intervals (4 ms): p50 / p99 / p99.9 / max")
    gaps = res["gaps"]
    line("", list(gaps))
    for phase in ("baseline", "probe", "flood", "cooldown"):
        line(f"  {phase}", [fmt_gap(g[phase]) for g in gaps.values()])
    lat = res.get("latency")
    if lat:
        line("  latency, ms", ["", ""])
        for phase in ("baseline", "probe", "flood", "cooldown"):
            line(f"  {phase}", ["", fmt_gap(lat[phase])])
    host = res["host"]
    print("\nthe host (a canary process on each CPU noting the clock every 4 ms): the longest "
          "gap, ms: "
          + ", ".join(f"{k} {v:.1f}" for k, v in host["canary_longest_ms"].items()))
    beyond = host["beyond_target"]
    held = sum(b["held"] for b in beyond)
    print(f"gaps the vehicle left beyond the phase's largest target: {len(beyond)}, of them "
          f"{held} while the host held a CPU's canary too")
    for b in beyond[:10]:
        print(f"  {b['phase']} +{b['t_s']:.3f} s: {b['gap']:.2f} intervals; the canaries' "
              f"longest gap in it {b['canary_ms']:.1f} ms" + (" (the host)" if b["held"] else ""))


def check(res: dict[str, Any]) -> list[str]:
    problems = list(res["errors"])
    for name, r in res["rows"].items():
        if r["escaped"]:
            problems.append(f"{name}: {r['escaped']} escaped")
        if r["acted_upon_total"]:
            problems.append(f"{name}: {r['acted_upon_total']} acted upon")
        if not r["growth_mb"] < GROWTH_TARGET_MB:
            problems.append(f"{name}: memory grew {r['growth_mb']:.2f} MB")
    for where, g in res["gaps"].items():
        for phase, (p999, worst) in GAP_TARGETS.items():
            s = g[phase]
            if s.get("n") and (s["p99.9"] > p999 or s["max"] > worst):
                problems.append(f"{where} gap in the {phase}: p99.9 {s['p99.9']:.2f}, max "
                                f"{s['max']:.2f} intervals (target {p999:g} / {worst:g})")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=1_000_000, help="datagrams per port")
    ap.add_argument("--rate", type=float, default=5000.0,
                    help="datagrams per second per port (0: as fast as they are made)")
    ap.add_argument("--max-seconds", type=float, default=900.0,
                    help="the flood stops after this long even if --count is not reached")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--allow-unsigned-read", action="store_true",
                    help="start the vehicle with --allow-unsigned-read")
    ap.add_argument("--progress-s", type=float, default=10.0)
    ap.add_argument("--sched", choices=("idle", "normal"), default="idle",
                    help="the fuzzer's scheduling class for the flood: idle (SCHED_IDLE, the "
                         "default: it gets only the CPU the processes under test leave, as a "
                         "sender on another machine would) or normal (with --nice)")
    ap.add_argument("--nice", type=int, default=10,
                    help="with --sched normal: niceness the fuzzer adds to itself for the "
                         "flood (default 10; 0: none)")
    ap.add_argument("--generate", choices=("ahead", "live"), default="ahead",
                    help="ahead (the default): make every datagram of the flood before it, so "
                         "that the flood costs the fuzzer one sendto per datagram; live: make "
                         "each as it is sent (the pace then depends on the CPU left to the "
                         "fuzzer)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="keep logs and tlogs in this dir")
    args = ap.parse_args(argv)
    if args.count < 1 or args.rate < 0 or not args.max_seconds > 0 or not 0 <= args.nice <= 19:
        print("bench_fuzz: error: --count >= 1, --rate >= 0, --max-seconds > 0 and --nice "
              "0..19 expected", file=sys.stderr)
        return 2
    print_machine("pymavlink", "eclipse-zenoh")
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuzz_")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    st = Settings(args.count, args.rate, args.max_seconds, args.seed, args.allow_unsigned_read,
                  args.progress_s, args.nice, args.sched, args.generate)
    try:
        print(f"\nseed {args.seed}, --count {args.count} per port at --rate {args.rate:g}/s, "
              f"--max-seconds {args.max_seconds:g}, generated {args.generate}"
              + (", vehicle with --allow-unsigned-read" if args.allow_unsigned_read else ""),
              flush=True)
        t0 = time.perf_counter()
        res = asyncio.run(run(tmp, st))
        res.update(seed=args.seed, count=args.count, rate=args.rate, generate=args.generate,
                   allow_unsigned_read=args.allow_unsigned_read,
                   wall_s=time.perf_counter() - t0)
        print(f"\n{res['per_port']} datagrams per port in {res['flood_s']:.1f} s "
              f"({res['achieved_rate']:.0f}/s per port, the fuzzer using "
              f"{100 * res['bench_cpu_share_flood']:.0f} % of a core, "
              f"{res['fuzzer_fell_behind']} times more than {MAX_BEHIND_S * 1e3:.0f} ms behind "
              f"its schedule, caught up at up to {CATCH_UP:g} x the rate); whole run {res['wall_s']:.1f} s; fault alarms raised "
              f"{res['fault_alarms']}\n")
        print_table(res)
        problems = check(res)
        res["problems"] = problems
        print("\n" + ("PROBLEMS: " + "; ".join(problems) if problems else "all targets met"))
        if args.json is not None:
            args.json.write_text(json.dumps(res, indent=2, default=str))
        return 1 if problems else 0
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
