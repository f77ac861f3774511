"""Instructions per sample of the service's per-sample path, counted by valgrind (callgrind).

    python bench/bench_instructions.py [--tree PATH ...] [--variants core,channel,...]
                                       [--samples 200,600] [--json PATH]

A timing on a shared or drifting machine cannot tell 5 % apart (docs/performance.md). The number
of instructions a fixed piece of work executes does not depend on the machine's load, so this
bench counts them: each variant runs in its own process under ``valgrind --tool=callgrind``
twice, for two sample counts N1 < N2, with the same inputs prepared for N2 in both; the
difference of the two totals divided by N2 - N1 is the instruction count per sample, with
start-up, imports and input preparation cancelled out.

Variants (the same work as ``bench/bench_core_step.py``):

* ``core``: ``FtcCore.step``;
* ``channel``: ``VehicleChannel.on_sample`` (checks, core, detector, alarms, correction);
* ``lockstep``: one lockstep round trip of the paper scenario with the vehicle and the
  service on one event loop in one process, over real UDP sockets on 127.0.0.1, no Zenoh
  (``_one_process_lockstep`` of the tree's own ``bench/bench_live.py``): the Python work of
  the live loop, both sides, per sample;
* ``path_<codec>_<signing>``: decode the telemetry datagram + assemble + ``on_sample`` +
  encode the correction, with ``<codec>`` one of ``fast`` (the fast path), ``pymavlink``
  (pymavlink alone), ``decode`` (fast decoder, pymavlink encoder), ``encode`` (pymavlink
  decoder, fast encoder), and ``<signing>`` ``unsigned`` or ``signed``;
* ``protocol_<codec>_<signing>``: the service's own per-sample path, one datagram per wake-up
  through ``GcsProtocol.receive_datagrams`` and ``datagrams_to_send`` (the raw decode and
  the batched step with the fast path; pymavlink's parser and the message path without),
  on trees that have it.

``--tree`` may name several checkouts (worktrees of other commits) to compare them on the same
counts; their module layout before and after the layer restructure are both understood. A
variant a tree cannot run (no ``fast=`` switch) is reported as such.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
T0_US = 1_700_000_000_000_000
VARIANTS = ("core", "channel", "lockstep",
            "path_fast_unsigned", "path_pymavlink_unsigned", "path_decode_unsigned",
            "path_encode_unsigned",
            "path_fast_signed", "path_pymavlink_signed", "path_decode_signed", "path_encode_signed",
            "protocol_fast_unsigned", "protocol_pymavlink_unsigned",
            "protocol_fast_signed", "protocol_pymavlink_signed")
_COLLECTED = re.compile(r"Collected\s*:\s*(\d+)")


def _imports() -> dict[str, Any]:
    """The names the variants need, from either module layout."""
    try:  # after the layer restructure
        from ftc_common.config import load_vehicle_config
        from ftc_common.mavlink.codec import MavCodec
        from ftc_common.mavlink.signing import SigningConfig
        from ftc_common.mavlink.telemetry import telemetry_messages
        from ftc_common.model.closed_loop import VehicleDynamics
        from ftc_common.model.discrete import reference
        from ftc_common.model.faults import disturbance
        from ftc_common.model.gains import load_gains
        from gcs_service.core.channel import TelemetrySample, VehicleChannel
        from gcs_service.core.detector import detector_for
        from gcs_service.core.ftc import FtcCore
        from gcs_service.service import mavlink_adapter as adapter
    except ImportError:  # the flat layout before it
        from ftc_common.faults import disturbance  # type: ignore[no-redef]
        from ftc_common.gains import load_gains  # type: ignore[no-redef]
        from ftc_common.mavlink_codec import MavCodec  # type: ignore[no-redef]
        from ftc_common.signing import SigningConfig  # type: ignore[no-redef]
        from ftc_common.telemetry import telemetry_messages  # type: ignore[no-redef]
        from gcs_service.calibration import detector_for  # type: ignore[no-redef]
        from gcs_service.channel import TelemetrySample, VehicleChannel  # type: ignore[no-redef]
        from gcs_service.ftc import FtcCore  # type: ignore[no-redef]
        from sim_vehicle.dynamics import VehicleDynamics  # type: ignore[no-redef]

        from ftc_common.config import load_vehicle_config  # type: ignore[no-redef]
        from ftc_common.model import reference  # type: ignore[no-redef]
        from gcs_service import mavlink_adapter as adapter  # type: ignore[no-redef]
    return {"load_vehicle_config": load_vehicle_config, "disturbance": disturbance,
            "load_gains": load_gains, "MavCodec": MavCodec, "reference": reference,
            "SigningConfig": SigningConfig, "telemetry_messages": telemetry_messages,
            "adapter": adapter, "detector_for": detector_for, "TelemetrySample": TelemetrySample,
            "VehicleChannel": VehicleChannel, "FtcCore": FtcCore,
            "VehicleDynamics": VehicleDynamics}


def _settle() -> None:
    """As both processes do once started: what exists now lives as long as the process, so it
    leaves the cyclic collector, and no full collection over a start-up-sized heap (whose size
    differs between trees) falls into one count and not the other."""
    gc.collect()
    gc.freeze()


def _child(tree: Path, variant: str, count: int, prepare: int) -> int:
    """Run ``count`` samples of one variant, with inputs prepared for ``prepare`` samples."""
    sys.path.insert(0, str(tree))
    if variant == "lockstep":
        import asyncio
        import importlib.util

        spec = importlib.util.spec_from_file_location("tree_bench_live",
                                                      tree / "bench" / "bench_live.py")
        assert spec is not None and spec.loader is not None
        sys.path.insert(0, str(tree / "bench"))
        live = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(live)
        rate = 250.0  # the paper scenario's telemetry rate (config/vtol.toml)
        asyncio.run(live._one_process_lockstep(count / rate))
        return 0
    import numpy as np

    names = _imports()
    cfg = names["load_vehicle_config"](tree / "config" / "vtol.toml")
    gains = names["load_gains"](tree / "config" / "gains" / "synth.toml", cfg.plant)
    det_cfg = names["detector_for"](cfg, gains)
    P, dt = cfg.plant, cfg.rates.dt_s
    dt_us = round(dt * 1e6)
    dyn = names["VehicleDynamics"](P, gains.Kx, gains.Kr, names["reference"](P, cfg.scenario.u_ref),
                                   cfg.rates, gains.autopilot, cfg.scenario.x0[None])
    m, d = P.m, P.D.shape[1]
    n = prepare + 1
    ys, us, qs = np.empty((n, P.p)), np.empty((n, m)), np.empty(n)
    for k in range(n):
        ys[k], us[k], qs[k] = dyn.output()[0], dyn.u_mean[0], dyn.x[0, 2]
        tau = dyn.substep_times(k * dt)
        fw = np.zeros((dyn.n_sub, m + d))
        fw[:, m:] = names["disturbance"](cfg.scenario.disturbance, tau).reshape(-1, 1)
        dyn.advance(np.zeros((1, m)), fw.reshape(1, -1), np.zeros(1))
    MavCodec, SigningConfig, adapter = names["MavCodec"], names["SigningConfig"], names["adapter"]

    if variant == "core":
        core = names["FtcCore"](P, gains, 10.0, dt, cfg.ftc.u_add_limit)
        core.reset(0.0, ys[0])
        _settle()
        for k in range(count):
            core.step((k + 1) * dt, ys[k + 1], us[k + 1])
        return 0
    if variant == "channel":
        ch = names["VehicleChannel"](1, P, gains, det_cfg, 10.0, dt, cfg.ftc.u_add_limit)
        samples = [names["TelemetrySample"](1, (k + 1) * dt_us, ys[k + 1], us[k + 1], np.zeros(2))
                   for k in range(prepare)]
        _settle()
        for k in range(count):
            ch.on_sample(samples[k], k * dt)
        return 0

    kind, codec_kind, signing_kind = variant.split("_")
    signing = SigningConfig(key=KEY) if signing_kind == "signed" else None
    veh = MavCodec(system_id=1, component_id=adapter.VEHICLE_COMPID, signing=signing,
                   now_us=lambda: T0_US)
    datagrams = [b"".join(veh.encode(msg) for msg in names["telemetry_messages"](
        (k + 1) * dt_us, ys[k + 1], us[k + 1], (0.0, 0.0), qs[k + 1])) for k in range(prepare)]
    if kind == "protocol":
        try:
            from gcs_service.service.protocol import GcsProtocol, GcsSettings
            GcsProtocol.receive_datagrams  # noqa: B018
        except (ImportError, AttributeError):
            return 3
        vaddr = ("127.0.0.1", 14555)
        codec = MavCodec(system_id=adapter.GCS_SYSID, component_id=adapter.GCS_COMPID,
                         signing=signing, now_us=lambda: T0_US, fast=codec_kind == "fast")
        proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(vaddr,), gamma=(10.0, 10.0)),
                            codec=codec)
        sent = 0
        _settle()
        for k in range(count):
            proto.receive_datagrams([(datagrams[k], vaddr)], k * dt)
            sent += len(proto.datagrams_to_send())
            proto.events()
        return 0 if sent == count else 1
    fast_decode = codec_kind in ("fast", "decode")
    fast_encode = codec_kind in ("fast", "encode")

    def codec(fast: bool) -> Any:
        kw = {} if codec_kind == "fast" else {"fast": fast}
        return MavCodec(system_id=adapter.GCS_SYSID, component_id=adapter.GCS_COMPID,
                        signing=signing, now_us=lambda: T0_US, **kw)

    try:
        dec = codec(fast_decode)
        enc = dec if fast_encode == fast_decode else codec(fast_encode)
    except TypeError:
        return 3  # this tree has no fast= switch

    def pymavlink_correction(c: Any, corr: Any) -> bytes:
        controls = [*corr.u_add, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:8]
        return c.encode(c.mav.set_actuator_control_target_encode(
            corr.t_us, 0, corr.sys_id, adapter.VEHICLE_COMPID, controls))

    encode = adapter.encode_correction if fast_encode else pymavlink_correction
    asm = adapter.SampleAssembler()
    ch = names["VehicleChannel"](1, P, gains, det_cfg, 10.0, dt, cfg.ftc.u_add_limit)
    _settle()
    for k in range(count):
        for frame in dec.decode(datagrams[k]):
            sample = asm.feed(frame)
            if sample is not None:
                out = ch.on_sample(sample, k * dt)
                if out is not None and out.correction is not None:
                    encode(enc, out.correction)
    if ch.counters.corrections != count:
        print(f"bench_instructions: {variant} answered {ch.counters.corrections} of {count}",
              file=sys.stderr)
        return 1
    return 0


def _count(tree: Path, variant: str, count: int, prepare: int) -> int | None:
    """Instructions of one child process under callgrind (None: the tree lacks the variant)."""
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
           sys.executable, str(Path(__file__).resolve()), "--child", variant,
           "--tree", str(tree), "--count", str(count), "--prepare", str(prepare)]
    env = {**os.environ, "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1",
           "PYTHONPATH": str(tree)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode == 3:
        return None
    found = _COLLECTED.findall(proc.stderr)
    if proc.returncode != 0 or not found:
        tail = proc.stderr.strip().splitlines()[-3:]
        raise SystemExit(f"bench_instructions: {variant} on {tree} failed: {' | '.join(tail)}")
    return int(found[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, action="append", default=None,
                    help="a checkout to measure (repeatable; default: this one)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--samples", default="200,600", help="the two sample counts N1,N2")
    ap.add_argument("--repeats", type=int, default=1,
                    help="count each pair this many times (the median is reported)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--prepare", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    trees = [t.resolve() for t in (args.tree or [ROOT])]
    if args.child:
        return _child(trees[0], args.child, args.count, args.prepare)
    n1, n2 = (int(v) for v in args.samples.split(","))
    if not 0 < n1 < n2:
        raise SystemExit("bench_instructions: --samples needs 0 < N1 < N2")
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"bench_instructions: unknown variant(s) {', '.join(unknown)}")
    result: dict[str, dict[str, float | None]] = {}
    for tree in trees:
        result[str(tree)] = {}
        for v in variants:
            per: list[float] = []
            for _ in range(args.repeats):
                a, b = _count(tree, v, n1, n2), _count(tree, v, n2, n2)
                if a is None or b is None:
                    break
                per.append((b - a) / (n2 - n1))
            result[str(tree)][v] = statistics.median(per) if per else None
            shown = f"{result[str(tree)][v]:12.0f}" if per else f"{'(n/a)':>12}"
            print(f"{tree.name:<16}{v:<26}{shown} instructions/sample", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"samples": [n1, n2], "python": sys.version.split()[0],
                                         "per_sample": result}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
