"""Campaign engines compared: live runs per minute with the local pool and with Ray.

    python bench/bench_engines.py [--repeats 2] [--campaign config/campaigns/sweep.toml]
                                  [--limit 12] [--nodes 1,2] [--json PATH]
    python bench/bench_engines.py --ray-overhead 5

Each repeat runs the real command into a fresh directory (nothing resumed), alternately:

* ``local``: ``gcs-service campaign FILE --jobs 2`` (the pool, each worker's runs pinned to a
  CPU of its own, ``--cpus auto``);
* ``ray``: ``--engine ray --run-cpus 1`` with a local Ray the command starts and stops
  (two tasks at a time on two CPUs, each pinned to a free CPU of the node);
* ``ray-N`` for each N of ``--nodes``: a Ray cluster of N nodes on this machine, started
  here (``ray start --head`` and N - 1 ``ray start --address``, each ``--num-cpus 1``), the
  command joining it with ``--address`` and ``--run-cpus 1`` (vehicle and service sharing
  one CPU).

The figure is the median over repeats of runs per minute of wall time, start-up (Ray's
included) and report writing included; every other repeat runs the configurations in the
opposite order, and the Ray/local ratio is also given as the median over repeats of the
ratio within one repeat (whose runs are adjacent in time, so that the host's drift over
minutes cancels); the records of every configuration are compared
apart from timings (lockstep is deterministic).

Ctrl-C stops the command being timed the way Ctrl-C stops a campaign (its runs, and a Ray it
started, end with it) and the clusters started here, and leaves nothing running.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine

TIMINGS = ("wall_s", "finished_unix_s", "cpus")

#: The benchmark's own throw-away cluster (this machine, started and stopped here) runs without
#: Ray's token authentication, which its nodes and the command would otherwise have to share.
CLUSTER_ENV = {**os.environ, "RAY_AUTH_MODE": "disabled"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray_node(*args: str) -> subprocess.Popen[bytes]:
    """``ray start ARGS --block`` in a session of its own: the node lives as long as it."""
    return subprocess.Popen([str(Path(sys.executable).with_name("ray")), "start", *args,
                             "--block", "--disable-usage-stats"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=CLUSTER_ENV)


def _wait_for_cpus(address: str, cpus: int, timeout_s: float = 120.0) -> None:
    code = ("import ray, sys, time\n"
            f"ray.init(address={address!r}, log_to_driver=False)\n"
            f"end = time.monotonic() + {timeout_s}\n"
            f"while ray.cluster_resources().get('CPU', 0) < {cpus}:\n"
            "    if time.monotonic() > end: sys.exit('the cluster did not come up')\n"
            "    time.sleep(0.5)\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=timeout_s + 60,
                   env=CLUSTER_ENV)


def _cluster(nodes: int) -> tuple[str, list[subprocess.Popen[bytes]]]:
    """A head and ``nodes`` - 1 workers on this machine, one CPU each; stop with _stop."""
    port = _free_port()
    address = f"127.0.0.1:{port}"
    procs = [_ray_node("--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                       "--num-cpus", "1", "--include-dashboard", "false")]
    try:
        _wait_for_cpus(address, 1)
        for _ in range(nodes - 1):
            procs.append(_ray_node("--address", address, "--node-ip-address", "127.0.0.1",
                                   "--num-cpus", "1"))
        _wait_for_cpus(address, nodes)
    except BaseException:
        _stop(procs)
        raise
    return address, procs


def _stop(procs: list[subprocess.Popen[bytes]], first: int = signal.SIGTERM) -> None:
    """Stop the processes this benchmark started (nodes: workers first), each with its
    session (by id): ``first``, then SIGKILL after 60 s."""
    for proc in reversed(procs):
        try:
            os.killpg(proc.pid, first)
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:
            pass


def _once(campaign: Path, limit: int, extra: list[str]
          ) -> tuple[float, list[dict[str, Any]]]:
    out = Path(tempfile.mkdtemp(prefix="bench_engines_"))
    try:
        cmd = [sys.executable, "-m", "gcs_service.cli", "campaign", str(campaign),
               "--out", str(out), "--limit", str(limit), *extra]
        t0 = time.perf_counter()
        # In a session of its own, so that an interrupted benchmark stops the command and
        # everything it started (its runs, its Ray) instead of leaving them running.
        proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, start_new_session=True,
                                env=CLUSTER_ENV if "--address" in extra else None)
        try:
            code = proc.wait()
        except BaseException:
            _stop([proc], first=signal.SIGINT)      # the campaign's own Ctrl-C path
            raise
        wall = time.perf_counter() - t0
        if code:
            raise subprocess.CalledProcessError(code, cmd)
        recs = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
        bad = [r["run"] for r in recs if r["status"] != "ok"]
        if bad:
            raise SystemExit(f"bench_engines: runs failed in {out}: {bad}")
        return wall, recs
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _ray_overhead(times: int) -> int:
    """What the engine's own local Ray costs a command: ``ray.init`` as the engine calls it,
    and ``ray.shutdown``, each in a fresh process."""
    code = ("import time, ray\n"
            "from gcs_service.campaigns.engines import start_local_ray\n"
            "t0 = time.perf_counter()\n"
            "start_local_ray(ray)\n"
            "t1 = time.perf_counter()\n"
            "ray.shutdown()\n"
            "print(t1 - t0, time.perf_counter() - t1)\n")
    got = []
    for _ in range(times):
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                             text=True, cwd=ROOT, env=CLUSTER_ENV).stdout.split()
        got.append((float(out[-2]), float(out[-1])))
    init, stop = zip(*got)
    print(f"local ray.init: median {statistics.median(init):.2f} s ({min(init):.2f} to "
          f"{max(init):.2f}); ray.shutdown: median {statistics.median(stop):.2f} s "
          f"({min(stop):.2f} to {max(stop):.2f}); {times} processes")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--campaign", type=Path, default=ROOT / "config" / "campaigns" / "sweep.toml")
    ap.add_argument("--limit", type=int, default=12, help="live runs per invocation")
    ap.add_argument("--nodes", default="", help="Ray cluster sizes to measure, e.g. 1,2")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--ray-overhead", type=int, default=0, metavar="N",
                    help="only time a local ray.init and ray.shutdown, N times")
    args = ap.parse_args(argv)
    if args.ray_overhead:
        return _ray_overhead(args.ray_overhead)
    machine = print_machine("ray", "pymavlink", "eclipse-zenoh")
    configs: dict[str, list[str]] = {"local": ["--jobs", "2"],
                                     "ray": ["--engine", "ray", "--run-cpus", "1"]}
    nodes = [int(n) for n in args.nodes.split(",") if n]
    walls: dict[str, list[float]] = {name: [] for name in configs}
    walls.update({f"ray-{n}": [] for n in nodes})
    results: dict[str, list[dict[str, Any]]] = {}
    steps: list[tuple[str, list[str] | int]] = [*configs.items(), *((f"ray-{n}", n)
                                                                    for n in nodes)]
    for rep in range(args.repeats):
        # Every other repeat in the opposite order, so that a host that speeds up or slows
        # down over a repeat favours no configuration in the medians.
        for name, how in (steps if rep % 2 == 0 else steps[::-1]):
            if isinstance(how, list):
                wall, recs = _once(args.campaign, args.limit, how)
                label = name
            else:
                address, procs = _cluster(how)
                try:
                    wall, recs = _once(args.campaign, args.limit,
                                       ["--engine", "ray", "--address", address,
                                        "--run-cpus", "1"])
                finally:
                    _stop(procs)
                label = f"{name} (nodes of 1 CPU)"
            walls[name].append(wall)
            results[name] = recs
            print(f"repeat {rep + 1}/{args.repeats}, {label}: {len(recs)} runs in {wall:.1f} s",
                  flush=True)

    def untimed(recs: list[dict[str, Any]]) -> dict[str, Any]:
        return {r["run"]: {k: v for k, v in r.items() if k not in TIMINGS} for r in recs}

    ref = untimed(results["local"])
    same = {name: untimed(recs) == ref for name, recs in results.items()}
    rate = {name: 60.0 * args.limit / statistics.median(w) for name, w in walls.items()}
    print("\n| engine | runs per minute (median) | records equal to local's |\n|---|---|---|")
    for name in walls:
        print(f"| {name} | {rate[name]:.1f} | {same[name]} |")
    # The host's speed drifts over minutes; the runs of one repeat are adjacent in time, so
    # the ratio within each repeat cancels what drifts slower than a repeat.
    paired = {name: statistics.median(a / b for a, b in zip(walls["local"], w))
              for name, w in walls.items()}
    print(f"\nray / local: {rate['ray'] / rate['local']:.3f} (ratio of the medians); "
          f"{paired['ray']:.3f} (median over repeats of the ratio within a repeat: "
          + ", ".join(f"{a / b:.3f}" for a, b in zip(walls["local"], walls["ray"])) + ")")
    if len(nodes) >= 2:
        print(f"ray-{nodes[-1]} / ray-{nodes[0]}: {rate[f'ray-{nodes[-1]}'] / rate[f'ray-{nodes[0]}']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "walls_s": walls,
                                         "runs_per_min": rate, "paired_vs_local": paired,
                                         "same_records": same,
                                         "limit": args.limit}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
