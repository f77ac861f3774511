"""Live-loop benchmarks: lockstep speed, real-time latency, vehicles per service.

    python bench/bench_live.py [--quick] [--json PATH] [--only lockstep,latency,vehicles]

* lockstep: wall time of the paper scenario (60 s, synthesized gains, Gamma = 10) in lockstep,
  as a multiple of real time, median of --runs runs: the whole job (processes started, faults
  armed, run, recording read back) and the stepping alone (from the PARAM_SET SIM_RUN = 1 to
  the last sample, from the vehicle's tlog, recorded by the wall clock), with the pair on two
  CPUs busy-polling
  (``--cpus auto``, the ``demo`` default), on one CPU, and unpinned, alternately; and, in the
  same run, the mean round trip
  of a bare asyncio UDP echo between two Python processes, unpinned and pinned to one CPU,
  and of a busy-polling echo on two CPUs (the floors), and the same work on one event loop
  in one process.
* latency: real-time mode; from the vehicle's tlog, the time from sending sample k to
  receiving the correction that echoes it (p50, p99), against a bare pymavlink UDP echo of
  the same datagram measured in the same run (the floor that Python, UDP and pymavlink set).
* vehicles: N real-time vehicles at 250 Hz against one service. A sample is dropped when no
  correction for it arrives within the vehicle's watchdog (SIM_WDOG_MS, 20 ms), after which
  the vehicle would not apply it; the largest N with no dropped sample, the largest N with
  none dropped after the first second (all N vehicles start in the same instant), and how
  many samples were answered before the next one was sent.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.mavlink.tlog import frame_ids, read_tlog  # noqa: E402
from gcs_service.runs.live import (LiveSpec, start_process, stop_process, run_live_async, service_command,  # noqa: E402
                               vehicle_command)
from gcs_service.runs.mavclient import MavClient  # noqa: E402

CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")
WATCHDOG_MS = 20.0  # SIM_WDOG_MS default: 5 telemetry intervals at 250 Hz
STARTUP_US = 1_000_000  # "sustained": samples from the first second of a run are left out


def _stepping_s(tlog: Path, sysid: int = 1) -> float:
    """Wall time from the PARAM_SET that starts the run (SIM_RUN, the last one the vehicle
    received) to the vehicle's last telemetry sample, from the vehicle's tlog."""
    param_set, act = 23, 140
    start = last = None
    for t_us, frame in read_tlog(tlog):
        ids = frame_ids(frame)
        if ids is None:
            continue
        if ids[1] == param_set:
            start = t_us
        elif ids == (sysid, act):
            last = t_us
    if start is None or last is None or last <= start:
        raise RuntimeError(f"{tlog}: no run found (PARAM_SET then telemetry)")
    return (last - start) * 1e-6


def asyncio_echo_us(count: int, size: int = 150, cpu: int | None = None) -> float:
    """Mean round trip of one datagram between two Python processes, each on an asyncio
    event loop with a datagram protocol that only answers: the least a lockstep round trip
    between two such processes costs, before any MAVLink or simulation work. With ``cpu``,
    both processes are pinned to it (as a pinned lockstep pair), this one only meanwhile."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))

    class Echo(asyncio.DatagramProtocol):
        def __init__(self, done: asyncio.Future[None] | None) -> None:
            self.done, self.n = done, 0

        def connection_made(self, transport: Any) -> None:
            self.t = transport

        def datagram_received(self, data: bytes, addr: Any) -> None:
            self.n += 1
            if self.done is None or self.n < count:
                self.t.sendto(data, addr)
            elif not self.done.done():
                self.done.set_result(None)

    saved = os.sched_getaffinity(0) if cpu is not None else None
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})             # inherited by the answering side
    pid = os.fork()
    if pid == 0:                                   # the answering side
        try:
            async def answer() -> None:
                loop = asyncio.get_running_loop()
                await loop.create_datagram_endpoint(lambda: Echo(None), sock=b)
                await asyncio.sleep(3600)
            asyncio.run(answer())
        finally:
            os._exit(0)

    async def ask() -> float:
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        t, _ = await loop.create_datagram_endpoint(lambda: Echo(done), sock=a)
        t0 = time.perf_counter()
        t.sendto(bytes(size), b.getsockname())
        await asyncio.wait_for(done, 60.0)
        return (time.perf_counter() - t0) / count * 1e6

    try:
        return asyncio.run(ask())
    finally:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        if saved is not None:
            os.sched_setaffinity(0, saved)


def spin_echo_us(count: int, cpus: tuple[int, int], size: int = 150) -> float:
    """Mean round trip of one datagram between two Python processes pinned to two CPUs, each
    reading its non-blocking socket in a loop (no event loop): the floor of a busy-polling
    lockstep pair."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))
    a.setblocking(False)
    b.setblocking(False)
    saved = os.sched_getaffinity(0)
    pid = os.fork()
    if pid == 0:                                   # the answering side
        try:
            os.sched_setaffinity(0, {cpus[1]})
            for _ in range(count):
                while True:
                    try:
                        data, addr = b.recvfrom(2048)
                        break
                    except BlockingIOError:
                        pass
                b.sendto(data, addr)
        finally:
            os._exit(0)
    try:
        os.sched_setaffinity(0, {cpus[0]})
        msg, dst = bytes(size), b.getsockname()
        t0 = time.perf_counter()
        for _ in range(count):
            a.sendto(msg, dst)
            while True:
                try:
                    a.recv(2048)
                    break
                except BlockingIOError:
                    pass
        return (time.perf_counter() - t0) / count * 1e6
    finally:
        os.sched_setaffinity(0, saved)
        os.kill(pid, 9)        # done already after a full run; spinning forever after an error
        os.waitpid(pid, 0)
        a.close()
        b.close()


async def _one_process_lockstep(duration_s: float) -> float:
    """Seconds per sample of a lockstep run with the vehicle and the service on one event
    loop in this process, over the same UDP sockets (no Zenoh, no tlogs): the Python work of
    a round trip without a second process."""
    from ftc_common.model.gains import load_gains
    from gcs_service.service.app import Service, ServiceOptions
    from sim_vehicle.process import ProcessOptions, serve

    cfg = load_vehicle_config(CONFIG)
    gains = load_gains(SYNTH, cfg.plant)
    loop = asyncio.get_running_loop()
    addr: asyncio.Future[tuple[str, int]] = loop.create_future()
    vehicle = asyncio.ensure_future(serve(
        ProcessOptions(config_path=Path(CONFIG), gains_path=Path(SYNTH),
                       listen="udpin://127.0.0.1:0", lockstep=True, hold=True,
                       exit_at_end=True, scenario=True),
        announce=addr.set_result))
    va = await addr
    svc = Service(ServiceOptions(listen=("127.0.0.1", 0), vehicles=(va,), gamma=(10.0, 10.0)),
                  cfg, gains)
    svc.warm_up()
    stop = asyncio.Event()
    service = asyncio.ensure_future(svc.run(stop))
    try:
        async with MavClient(va) as cli:
            await cli.connect()
            await cli.set_param("SIM_DURATION", duration_s)
            for msg_id in (30, 32, 140):
                await cli.set_message_interval(msg_id, -1)
            # Until the vehicle has answered the service's first heartbeat (it is a peer
            # then); each PARAM_SET is a round trip, so this waits without sleeping.
            while svc.link is None or svc.link.counters.received == 0:
                await cli.set_param("SIM_DURATION", duration_s)
            t0 = time.perf_counter()
            await cli.set_param("SIM_RUN", 1.0)
            await vehicle
            wall = time.perf_counter() - t0
    finally:
        stop.set()
        await service
    return wall / (duration_s * cfg.rates.telemetry_rate_hz)


def bench_lockstep(runs: int, out: Path, duration_s: float) -> dict[str, Any]:
    """The paper scenario in lockstep, ``runs`` times in each placement, alternating: on two
    CPUs busy-polling (the ``demo`` default, ``--cpus auto``), both on one CPU, and left to
    the scheduler."""
    import dataclasses

    from gcs_service.runs.live import lockstep_cpus

    cfg = load_vehicle_config(CONFIG)
    scen = dataclasses.replace(cfg.scenario, duration_s=duration_s)
    samples = duration_s * cfg.rates.telemetry_rate_hz
    auto = lockstep_cpus("auto")
    modes: dict[str, tuple[int, ...] | None] = {}
    if auto is not None and len(auto) == 2:
        modes["two_cpus"] = auto
    if auto is not None:
        modes["one_cpu"] = auto[:1]
    modes["unpinned"] = None
    walls: dict[str, list[float]] = {m: [] for m in modes}
    steps: dict[str, list[float]] = {m: [] for m in modes}
    extra: dict[str, Any] = {}
    for i in range(runs):
        for mode, cpus in modes.items():
            run_dir = out / f"lockstep{i}_{mode}"
            # Wall-clock tlogs: the stepping time is read off them (a lockstep run is
            # otherwise recorded in simulated time).
            res = asyncio.run(run_live_async(LiveSpec(config=CONFIG, gains=SYNTH, scenario=scen,
                                                      out_dir=str(run_dir), gamma=10.0,
                                                      cpus=cpus, tlog_clock="wall")))
            walls[mode].append(res.wall_s)
            steps[mode].append(_stepping_s(run_dir / "vehicle.tlog"))
            extra[mode] = {"cpus": res.extra["cpus"], "busy_poll_us": res.extra["busy_poll_us"]}
    echo = [asyncio_echo_us(20_000) for _ in range(3)]
    echo_pinned = ([asyncio_echo_us(20_000, cpu=auto[0]) for _ in range(3)]
                   if auto is not None else [])
    spin = ([spin_echo_us(20_000, modes["two_cpus"]) for _ in range(3)]  # type: ignore[arg-type]
            if "two_cpus" in modes else [])
    one = [asyncio.run(_one_process_lockstep(20.0)) * 1e6 for _ in range(3)]
    res_: dict[str, Any] = {"duration_s": duration_s, "runs": runs, "modes": list(modes),
                            "spin_echo_us": spin,
                            "spin_echo_us_median": statistics.median(spin) if spin else None,
                            "asyncio_echo_us": echo,
                            "asyncio_echo_us_median": statistics.median(echo),
                            "asyncio_echo_pinned_us": echo_pinned,
                            "asyncio_echo_pinned_us_median":
                                statistics.median(echo_pinned) if echo_pinned else None,
                            "one_process_us": one,
                            "one_process_us_median": statistics.median(one)}
    for mode in modes:
        med, med_step = statistics.median(walls[mode]), statistics.median(steps[mode])
        res_[mode] = {**extra[mode], "wall_s": walls[mode], "wall_s_median": med,
                      "real_time_factor_median": duration_s / med,
                      "stepping_s": steps[mode], "stepping_s_median": med_step,
                      "stepping_real_time_factor_median": duration_s / med_step,
                      "per_sample_us": med_step / samples * 1e6}
    return res_


def _sample_times(tlog: Path, sysid: int) -> tuple[dict[int, int], dict[int, int]]:
    """Wall µs at which each sample was sent, and at which its correction came back."""
    from pymavlink.dialects.v20 import common as m2

    mav = m2.MAVLink(None)
    mav.robust_parsing = True
    sent: dict[int, int] = {}
    back: dict[int, int] = {}
    for t_us, frame in read_tlog(tlog):
        for msg in mav.parse_buffer(frame) or []:
            if msg.get_type() == "ACTUATOR_CONTROL_TARGET" and msg.get_srcSystem() == sysid:
                sent.setdefault(msg.time_usec, t_us)
            elif msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                back.setdefault(msg.time_usec, t_us)
    return sent, back


async def _realtime_fleet(n: int, duration_s: float, out: Path) -> list[tuple[dict, dict]]:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.tlog"):
        old.unlink()  # tlogs are appended to: a recording of an earlier run would be read too
    vehicles = []
    try:
        for i in range(n):
            cmd = vehicle_command(CONFIG, SYNTH, "--exit-at-end", "--sysid", str(i + 1),
                                  "--tlog", str(out / f"v{i + 1}.tlog"))
            vehicles.append(await start_process(cmd, out / f"v{i + 1}.log", 30.0))
        svc_cmd = service_command(CONFIG, SYNTH, [int(info["port"]) for _, info in vehicles],
                                  "--no-zenoh", "--gamma", "10")
        svc, _ = await start_process(svc_cmd, out / "service.log", 60.0)
        try:
            clients = []
            for i, (_, info) in enumerate(vehicles):
                cli = MavClient(("127.0.0.1", int(info["port"])), target_system=i + 1)
                await cli.__aenter__()
                clients.append(cli)
                await cli.connect()
                await cli.set_param("SIM_DURATION", duration_s)
            # The service heartbeats every vehicle as soon as it is listening (before it
            # printed its port), so each vehicle already knows it: start them together.
            await asyncio.gather(*(c.set_param("SIM_RUN", 1.0) for c in clients))
            for c in clients:
                c.passive = True
            await asyncio.wait_for(asyncio.gather(*(p.wait() for p, _ in vehicles)),
                                   duration_s * 3 + 30)
            for c in clients:
                await c.__aexit__(None, None, None)
        finally:
            await stop_process(svc)
    finally:
        for p, _ in vehicles:
            await stop_process(p)
    return [_sample_times(out / f"v{i + 1}.tlog", i + 1) for i in range(n)]


def _served(sent: dict[int, int], back: dict[int, int], watchdog_ms: float = WATCHDOG_MS,
            from_us: int = 0) -> tuple[int, int, int, list[float]]:
    """(on time, answered, total, latencies ms) over the samples from ``from_us`` on: a sample
    is on time when its correction arrived before the next sample was sent, answered when it
    arrived within the vehicle's correction watchdog (the vehicle applies it); any other
    sample is dropped."""
    keys = [k for k in sorted(sent) if k >= from_us]
    on_time = answered = 0
    lat = []
    for a, b in zip(keys, keys[1:]):
        if a in back:
            ms = (back[a] - sent[a]) / 1e3
            lat.append(ms)
            on_time += back[a] < sent[b]
            answered += ms <= watchdog_ms
    return on_time, answered, len(keys) - 1, lat


def bare_pymavlink_echo(count: int) -> list[float]:
    """RTT (ms) of the same 3-message datagram answered by a pymavlink echo over UDP."""
    import threading

    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as m2

    srv = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = srv.port.getsockname()[1]
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            msg = srv.recv_match(type="ACTUATOR_CONTROL_TARGET", blocking=True, timeout=0.2)
            if msg is not None:
                srv.mav.set_actuator_control_target_send(msg.time_usec, 0, 1, 1, [0.1] * 8)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(1.0)
    parser = m2.MAVLink(None)
    rtts = []
    for k in range(count):
        t_us = k * 4000
        dg = (mav.attitude_encode(t_us // 1000, 0, 0.1, 0, 0, 0.2, 0).pack(mav)
              + mav.local_position_ned_encode(t_us // 1000, 0, 0, 0, 0.1, 0, 0.2).pack(mav)
              + mav.actuator_control_target_encode(t_us, 0, [0.1] * 8).pack(mav))
        t0 = time.perf_counter()
        sock.sendto(dg, ("127.0.0.1", port))
        while True:
            data, _ = sock.recvfrom(4096)
            msgs = parser.parse_buffer(data) or []
            if any(m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and m.time_usec == t_us
                   for m in msgs):
                break
        rtts.append((time.perf_counter() - t0) * 1e3)
    stop.set()
    th.join()
    srv.close()
    return rtts


def bench_latency(duration_s: float, out: Path, echo_count: int) -> dict[str, Any]:
    (sent, back), = asyncio.run(_realtime_fleet(1, duration_s, out / "latency"))
    on_time, answered, total, lat = _served(sent, back)
    echo = bare_pymavlink_echo(echo_count)
    return {"samples": total, "served_within_interval": on_time, "answered": answered,
            "latency_ms_p50": float(np.percentile(lat, 50)),
            "latency_ms_p99": float(np.percentile(lat, 99)),
            "pymavlink_echo_ms_p50": float(np.percentile(echo, 50)),
            "pymavlink_echo_ms_p99": float(np.percentile(echo, 99))}


def bench_vehicles(counts: list[int], duration_s: float, out: Path) -> dict[str, Any]:
    rows = []
    best = best_steady = 0
    for n in counts:
        d = out / f"fleet{n}"
        d.mkdir(parents=True, exist_ok=True)
        res = asyncio.run(_realtime_fleet(n, duration_s, d))
        on_time = answered = total = steady_dropped = 0
        lat: list[float] = []
        for sent, back in res:
            o, a, t, l_ = _served(sent, back)
            on_time, answered, total, lat = on_time + o, answered + a, total + t, lat + l_
            _, a1, t1, _ = _served(sent, back, from_us=STARTUP_US)
            steady_dropped += t1 - a1
        rows.append({"vehicles": n, "samples": total, "on_time": on_time, "answered": answered,
                     "dropped": total - answered, "dropped_after_first_second": steady_dropped,
                     "latency_ms_p99": float(np.percentile(lat, 99)) if lat else None})
        if answered == total:
            best = n
        if steady_dropped == 0:
            best_steady = n
        else:
            break
    return {"rows": rows, "max_vehicles_all_served": best,
            "max_vehicles_sustained": best_steady, "duration_s": duration_s}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--only", default="lockstep,latency,vehicles")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_live"))
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(","))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _machine import print_machine

    res: dict[str, Any] = {"machine": print_machine("pymavlink", "eclipse-zenoh")}
    if "lockstep" in only:
        res["lockstep"] = bench_lockstep(1 if a.quick else a.runs, a.out,
                                         10.0 if a.quick else 60.0)
        r = res["lockstep"]
        for mode in r["modes"]:
            m = r[mode]
            where = {"two_cpus": "vehicle and service on CPUs {c[0]} and {c[1]}, busy-polling",
                     "one_cpu": "both on CPU {c[0]}",
                     "unpinned": "left to the scheduler"}[mode].format(c=m["cpus"])
            print(f"lockstep, {where}: {r['duration_s']:g} s simulated in "
                  f"{m['wall_s_median']:.2f} s of wall time from start to report (median of "
                  f"{r['runs']}) = {m['real_time_factor_median']:.1f}x real time; the stepping "
                  f"alone (SIM_RUN to the last sample) {m['stepping_s_median']:.2f} s = "
                  f"{m['stepping_real_time_factor_median']:.1f}x, {m['per_sample_us']:.0f} us "
                  f"per sample round trip")
        pinned_echo = ("" if r["asyncio_echo_pinned_us_median"] is None else
                       f", {r['asyncio_echo_pinned_us_median']:.0f} us pinned to one CPU")
        if r["spin_echo_us_median"] is not None:
            pinned_echo += (f"; busy-polling echo on two CPUs, no event loop "
                            f"{r['spin_echo_us_median']:.1f} us")
        print(f"lockstep floors, same run: bare asyncio UDP echo between two processes "
              f"{r['asyncio_echo_us_median']:.0f} us per round trip unpinned{pinned_echo}; vehicle and "
              f"service on one event loop in one process: {r['one_process_us_median']:.0f} us "
              f"per sample")
    if "latency" in only:
        res["latency"] = bench_latency(5.0 if a.quick else 20.0, a.out,
                                       500 if a.quick else 5000)
        r = res["latency"]
        print(f"latency (real time): p50 {r['latency_ms_p50']:.3f} ms, p99 "
              f"{r['latency_ms_p99']:.3f} ms; bare pymavlink echo p50 "
              f"{r['pymavlink_echo_ms_p50']:.3f} ms, p99 {r['pymavlink_echo_ms_p99']:.3f} ms; "
              f"{r['served_within_interval']}/{r['samples']} answered before the next sample, "
              f"{r['answered']}/{r['samples']} within the watchdog")
    if "vehicles" in only:
        res["vehicles"] = bench_vehicles([1, 2] if a.quick else [1, 2, 3, 4, 6, 8, 10, 12],
                                         4.0 if a.quick else 20.0, a.out)
        for row in res["vehicles"]["rows"]:
            print(f"vehicles {row['vehicles']:2d}: {row['samples']} samples, "
                  f"{row['answered']} answered within the {WATCHDOG_MS:g} ms watchdog "
                  f"({row['dropped']} dropped, {row['dropped_after_first_second']} after the "
                  f"first second), {row['on_time']} before the next sample, "
                  f"p99 latency {row['latency_ms_p99']:.2f} ms")
        print(f"most vehicles with no dropped sample: "
              f"{res['vehicles']['max_vehicles_all_served']}; with none dropped after the "
              f"first second: {res['vehicles']['max_vehicles_sustained']}")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
