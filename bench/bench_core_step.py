"""Per-sample cost of the service: the core step alone, and the whole path a sample takes.

    python bench/bench_core_step.py [--samples 5000] [--runs 9] [--json PATH]

Figures (median over --runs runs of the mean time per sample within a run, CPU time of this
process, so that another process on the machine does not inflate them):

* ``FtcCore.step``: observer (7), Delta-e filter and u_add (39), one fused product;
* ``ResidualDetector.step``: the windowed chi-square statistic with hysteresis;
* ``VehicleChannel.on_sample``: checks, gap handling, core, detector, alarms, correction;
* the service's whole per-sample path without the socket: ``MavCodec.decode`` of the
  vehicle's telemetry datagram (ATTITUDE + LOCAL_POSITION_NED + ACTUATOR_CONTROL_TARGET),
  ``SampleAssembler.feed``, ``on_sample`` and ``encode_correction``, unsigned and MAVLink 2
  signed (the signing overhead is the difference).

The telemetry is the paper scenario's plant under its autopilot (synthesized gains), sampled
at the telemetry rate, encoded by a vehicle-side codec beforehand; signed datagrams all carry
fresh timestamps, so every decode verifies an HMAC and passes the replay window.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import print_machine  # noqa: E402

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.faults import disturbance  # noqa: E402
from ftc_common.model.gains import load_gains  # noqa: E402
from ftc_common.mavlink.codec import MavCodec  # noqa: E402
from ftc_common.model.discrete import reference  # noqa: E402
from ftc_common.mavlink.signing import SigningConfig  # noqa: E402
from ftc_common.mavlink.telemetry import telemetry_messages  # noqa: E402
from gcs_service.core.detector import detector_for  # noqa: E402
from gcs_service.core.channel import Correction, TelemetrySample, VehicleChannel  # noqa: E402
from gcs_service.core.detector import ResidualDetector  # noqa: E402
from gcs_service.core.ftc import FtcCore  # noqa: E402
from gcs_service.service.mavlink_adapter import (GCS_COMPID, GCS_SYSID, VEHICLE_COMPID,  # noqa: E402
                                         SampleAssembler, encode_correction)
from ftc_common.model.closed_loop import VehicleDynamics  # noqa: E402

KEY = bytes(range(32))
T0_US = 1_700_000_000_000_000
_clock = time.process_time


def _trajectory(cfg: Any, gains: Any, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    P = cfg.plant
    dyn = VehicleDynamics(P, gains.Kx, gains.Kr, reference(P, cfg.scenario.u_ref), cfg.rates,
                          gains.autopilot, cfg.scenario.x0[None])
    m, d = P.m, P.D.shape[1]
    ys, us, qs = np.empty((n, P.p)), np.empty((n, m)), np.empty(n)
    for k in range(n):
        ys[k], us[k], qs[k] = dyn.output()[0], dyn.u_mean[0], dyn.x[0, 2]
        tau = dyn.substep_times(k * cfg.rates.dt_s)
        fw = np.zeros((dyn.n_sub, m + d))
        fw[:, m:] = disturbance(cfg.scenario.disturbance, tau).reshape(-1, 1)
        dyn.advance(np.zeros((1, m)), fw.reshape(1, -1), np.zeros(1))
    return ys, us, qs


def _datagrams(ys: np.ndarray, us: np.ndarray, qs: np.ndarray, dt_us: int,
               signing: SigningConfig | None) -> list[bytes]:
    veh = MavCodec(system_id=1, component_id=VEHICLE_COMPID, signing=signing, now_us=lambda: T0_US)
    msgs = (telemetry_messages((k + 1) * dt_us, ys[k], us[k], (0.0, 0.0), qs[k]) for k in range(len(ys)))
    return [b"".join(veh.encode(m) for m in sample) for sample in msgs]


def _per_call_us(fn: Callable[[int], None], n: int) -> float:
    t0 = _clock()
    fn(n)
    return (_clock() - t0) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    machine = print_machine("pymavlink")
    cfg = load_vehicle_config(ROOT / "config" / "vtol.toml")
    gains = load_gains(ROOT / "config" / "gains" / "synth.toml", cfg.plant)
    det_cfg = detector_for(cfg, gains)
    dt = cfg.rates.dt_s
    dt_us = round(dt * 1e6)
    n = args.samples
    ys, us, qs = _trajectory(cfg, gains, n + 1)
    plain = _datagrams(ys[1:], us[1:], qs[1:], dt_us, None)
    signed = _datagrams(ys[1:], us[1:], qs[1:], dt_us, SigningConfig(key=KEY))

    def core_step(count: int) -> None:
        core = FtcCore(cfg.plant, gains, 10.0, dt, cfg.ftc.u_add_limit)
        core.reset(0.0, ys[0])
        for k in range(count):
            core.step((k + 1) * dt, ys[k + 1], us[k + 1])

    def detector_step(count: int) -> None:
        core = FtcCore(cfg.plant, gains, 10.0, dt, cfg.ftc.u_add_limit)
        core.reset(0.0, ys[0])
        e = []
        for k in range(count):
            core.step((k + 1) * dt, ys[k + 1], us[k + 1])
            e.append(core.e_y.copy())
        sig = det_cfg.sigma_inv if det_cfg.sigma_inv is not None else np.eye(cfg.plant.p)
        det = ResidualDetector(sig, int(round(det_cfg.window_s / dt)), det_cfg.threshold,
                               clear_ratio=det_cfg.clear_ratio)
        t0 = _clock()
        for k in range(count):
            det.step(e[k])
        timed["detector"] = (_clock() - t0) / count * 1e6

    def channel(count: int) -> None:
        ch = VehicleChannel(1, cfg.plant, gains, det_cfg, 10.0, dt, cfg.ftc.u_add_limit)
        samples = [TelemetrySample(1, (k + 1) * dt_us, ys[k + 1], us[k + 1], np.zeros(2))
                   for k in range(count)]
        t0 = _clock()
        for k, s in enumerate(samples):
            ch.on_sample(s, k * dt)
        timed["channel"] = (_clock() - t0) / count * 1e6

    def pymavlink_correction(codec: MavCodec, corr: Any) -> bytes:
        """The same frame built as a pymavlink message and packed by pymavlink."""
        controls = [*corr.u_add, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:8]
        return codec.encode(codec.mav.set_actuator_control_target_encode(
            corr.t_us, 0, corr.sys_id, VEHICLE_COMPID, controls))

    def service_path(datagrams: list[bytes], signing: SigningConfig | None,
                     fast: bool = True, fast_encode: bool | None = None) -> Callable[[int], None]:
        """The whole path; ``fast`` decides the decoder, ``fast_encode`` (default: the same) the
        encoder, so that each part of the fast path can be measured on its own."""
        fast_encode = fast if fast_encode is None else fast_encode
        encode = encode_correction if fast_encode else pymavlink_correction

        def run(count: int) -> None:
            codec = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, signing=signing,
                             now_us=lambda: T0_US, fast=fast)
            if fast_encode != fast:  # a second codec, with its own signing state, to encode
                enc_codec = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID,
                                     signing=signing, now_us=lambda: T0_US, fast=fast_encode)
            else:
                enc_codec = codec
            asm = SampleAssembler()
            ch = VehicleChannel(1, cfg.plant, gains, det_cfg, 10.0, dt, cfg.ftc.u_add_limit)
            for k in range(count):
                for frame in codec.decode(datagrams[k]):
                    sample = asm.feed(frame)
                    if sample is not None:
                        out = ch.on_sample(sample, k * dt)
                        if out is not None and out.correction is not None:
                            encode(enc_codec, out.correction)
            assert ch.counters.corrections == count, "the bench lost samples"
        return run

    from gcs_service.service.protocol import GcsProtocol, GcsSettings

    vaddr = ("127.0.0.1", 14555)

    def protocol_path(datagrams: list[bytes], signing: SigningConfig | None,
                      fast: bool = True) -> Callable[[int], None]:
        """The service's own per-sample path: ``GcsProtocol.receive_datagrams`` (the raw decode
        and the batched step, or with ``fast=False`` pymavlink's parser and the message path)
        and ``datagrams_to_send``, one sample per wake-up, as a single vehicle is served."""
        def run(count: int) -> None:
            codec = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, signing=signing,
                             now_us=lambda: T0_US, fast=fast)
            proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(vaddr,), gamma=(10.0, 10.0)),
                                codec=codec)
            sent = 0
            for k in range(count):
                proto.receive_datagrams([(datagrams[k], vaddr)], k * dt)
                sent += len(proto.datagrams_to_send())
                proto.events()
            assert sent == count, "the bench lost samples"
        return run

    # The pymavlink path frames the same bytes (checked here, unsigned and signed).
    for sg in (None, SigningConfig(key=KEY)):
        a = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, signing=sg, now_us=lambda: T0_US)
        b = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID, signing=sg, now_us=lambda: T0_US,
                     fast=False)
        corr = Correction(sys_id=1, t_us=123456, u_add=(0.1, -0.2))
        assert encode_correction(a, corr) == pymavlink_correction(b, corr), "encoders differ"

    rows: dict[str, list[float]] = {k: [] for k in
                                    ("core", "detector", "channel", "service_unsigned", "service_signed",
                                     "pymavlink_unsigned", "pymavlink_signed",
                                     "decode_only_unsigned", "decode_only_signed",
                                     "encode_only_unsigned", "encode_only_signed",
                                     "protocol_unsigned", "protocol_signed",
                                     "protocol_pymavlink_unsigned", "protocol_pymavlink_signed")}
    timed: dict[str, float] = {}
    for run in range(args.runs):
        rows["core"].append(_per_call_us(core_step, n))
        detector_step(n)
        rows["detector"].append(timed["detector"])
        channel(n)
        rows["channel"].append(timed["channel"])
        rows["service_unsigned"].append(_per_call_us(service_path(plain, None), n))
        rows["service_signed"].append(_per_call_us(service_path(signed, SigningConfig(key=KEY)), n))
        rows["pymavlink_unsigned"].append(_per_call_us(service_path(plain, None, fast=False), n))
        rows["pymavlink_signed"].append(_per_call_us(
            service_path(signed, SigningConfig(key=KEY), fast=False), n))
        for sg, dgs, cfg_sg in (("unsigned", plain, None), ("signed", signed, SigningConfig(key=KEY))):
            rows[f"decode_only_{sg}"].append(_per_call_us(
                service_path(dgs, cfg_sg, fast=True, fast_encode=False), n))
            rows[f"encode_only_{sg}"].append(_per_call_us(
                service_path(dgs, cfg_sg, fast=False, fast_encode=True), n))
        for sg, dgs, cfg_sg in (("unsigned", plain, None), ("signed", signed, SigningConfig(key=KEY))):
            rows[f"protocol_{sg}"].append(_per_call_us(protocol_path(dgs, cfg_sg), n))
            rows[f"protocol_pymavlink_{sg}"].append(_per_call_us(
                protocol_path(dgs, cfg_sg, fast=False), n))
        print(f"run {run + 1}/{args.runs} done", file=sys.stderr)
    med = {k: statistics.median(v) for k, v in rows.items()}
    labels = {
        "core": "FtcCore.step (observer + filter + u_add)",
        "detector": "ResidualDetector.step",
        "channel": "VehicleChannel.on_sample (core + detector + checks)",
        "service_unsigned": "decode + assemble + on_sample + encode, unsigned",
        "service_signed": "decode + assemble + on_sample + encode, signed",
        "pymavlink_unsigned": "the same through pymavlink alone, unsigned",
        "pymavlink_signed": "the same through pymavlink alone, signed",
        "decode_only_unsigned": "fast decoder, pymavlink encoder, unsigned",
        "decode_only_signed": "fast decoder, pymavlink encoder, signed",
        "encode_only_unsigned": "pymavlink decoder, fast encoder, unsigned",
        "encode_only_signed": "pymavlink decoder, fast encoder, signed",
        "protocol_unsigned": "GcsProtocol.receive_datagrams + datagrams_to_send, unsigned",
        "protocol_signed": "the same, signed",
        "protocol_pymavlink_unsigned": "the same with pymavlink's parser, unsigned",
        "protocol_pymavlink_signed": "the same with pymavlink's parser, signed",
    }
    print(f"\nper-sample cost, median of {args.runs} runs x {n} samples (CPU µs)")
    for k, label in labels.items():
        print(f"  {label:<58}{med[k]:8.1f}")
    overhead = med["service_signed"] - med["service_unsigned"]
    print(f"  {'signing overhead (signed - unsigned)':<58}{overhead:8.1f}"
          f"  ({overhead / med['service_unsigned'] * 100:.0f} %)")
    from pymavlink.dialects.v20 import common as _dialect
    crc = getattr(_dialect, "x25crc", None)
    crc_impl = getattr(crc, "__name__", "?")
    ratios = {sg: med[f"pymavlink_{sg}"] / med[f"service_{sg}"] for sg in ("unsigned", "signed")}
    print(f"  fast path saves {ratios['unsigned']:.2f}x unsigned, {ratios['signed']:.2f}x signed "
          f"on the whole per-sample path (pymavlink's CRC: {crc_impl})")
    parts = {f"{part}_{sg}": med[f"pymavlink_{sg}"] / med[f"{part}_only_{sg}"]
             for part in ("decode", "encode") for sg in ("unsigned", "signed")}
    print(f"  its decoder alone saves {parts['decode_unsigned']:.2f}x / {parts['decode_signed']:.2f}x, "
          f"its encoder alone {parts['encode_unsigned']:.2f}x / {parts['encode_signed']:.2f}x "
          f"(unsigned / signed)")
    proto_ratio = {sg: med[f"protocol_pymavlink_{sg}"] / med[f"protocol_{sg}"]
                   for sg in ("unsigned", "signed")}
    print(f"  on the service's protocol path the fast decoding saves "
          f"{proto_ratio['unsigned']:.2f}x unsigned, {proto_ratio['signed']:.2f}x signed")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "runs": args.runs, "samples": n,
                                         "median_us": med, "all_us": rows,
                                         "signing_overhead_us": overhead,
                                         "fast_path_ratio": ratios, "fast_part_ratio": parts,
                                         "protocol_ratio": proto_ratio,
                                         "pymavlink_crc": crc_impl},
                                        indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
