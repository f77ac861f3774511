"""``gcs-service``: the ground station's command line.

Each subcommand parses its arguments, then calls a typed function. Errors the user can fix
(configuration, infeasible LMIs, links) end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Sequence

from ftc_common.errors import FtcError

DEFAULT_CONFIG = "config/vtol.toml"
DEFAULT_GAINS = ("config/gains/paper.toml", "config/gains/synth.toml")

log = logging.getLogger("gcs_service")


def _cmd_synth(args: argparse.Namespace) -> int:
    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import write_gains

    from gcs_service.design.certify import synthesize

    cfg = load_vehicle_config(args.config)
    gains, times = synthesize(cfg, solver=args.solver, name=args.name)
    header = (f"Synthesized by `gcs-service synth --config {args.config} --out {args.out}` "
              f"with {args.solver}.\nThe [certificate] below was checked after solving; "
              "`gcs-service certify` re-checks it.")
    write_gains(args.out, gains, header)
    cert = gains.certificate or {}
    print(f"wrote {args.out}: certificate passed ({len(cert.get('checks', {}))} checks), "
          + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in times.items()))
    return 0


def _cmd_certify(args: argparse.Namespace) -> int:
    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import load_gains

    from gcs_service.design.certify import certify

    cfg = load_vehicle_config(args.config)
    status = 0
    for path in args.gains:
        gains = load_gains(path, cfg.plant)
        cert = certify(gains, cfg)
        failed = [k for k, ok in cert["checks"].items() if not ok]
        if args.json:
            print(json.dumps({"gains": path, **cert}))
        else:
            print(f"{path}: {'PASSED' if not failed else 'FAILED: ' + ', '.join(failed)}")
            for label, g in cert["gamma"].items():
                print(f"  Gamma={label}: sampled-loop spectral radius {g['rho_sampled_loop']:.6f}")
            for channel, g in cert.get("gain_to_error", {}).items():
                bound = (f", certified bound {g['lmi_bound']:.4g}" if "lmi_bound" in g else "")
                print(f"  {channel} -> e: peak gain {g['peak']:.4g} at {g['at_rad_s']:.3g} rad/s, "
                      f"DC {g['dc']:.4g}{bound}")
        status = status or (1 if failed else 0)
    return status


def _load_gain_sets(cfg_plant: object, paths: Sequence[str]) -> dict[str, object]:
    from ftc_common.model.gains import load_gains

    out: dict[str, object] = {}
    for path in paths:
        g = load_gains(path, cfg_plant)  # type: ignore[arg-type]
        out[g.name] = g
    return out


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from ftc_common.config import load_vehicle_config

    from gcs_service.paper.reproduce import reproduce

    cfg = load_vehicle_config(args.config)
    gain_sets = _load_gain_sets(cfg.plant, args.gains)
    out = Path(args.out)
    reproduce(cfg, gain_sets, out, figures=not args.no_figures)  # type: ignore[arg-type]
    print(f"wrote {out / 'metrics.json'} and figures")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import load_gains, write_gains

    from gcs_service.design.calibration import calibrate

    cfg = load_vehicle_config(args.config)
    gains = load_gains(args.gains, cfg.plant)
    with Progress(transient=True) as bar:
        task = bar.add_task("fault-free runs", total=args.runs or cfg.detector.calibration_runs)
        cal, table = calibrate(cfg, gains, runs=args.runs, duration_s=args.duration,
                               progress=lambda done, total: bar.update(task, completed=done))
    info = table["calibration"]
    print(f"threshold {cal.threshold:.4g} for {info['target_false_alarm_per_h']:g} false alarms/h "
          f"from {info['fault_free_hours']:.2f} h of fault-free runs "
          f"({info['runs']} x {info['duration_s']:g} s, seed {info['seed']})")
    if args.write:
        header = f"Detector calibrated by `gcs-service calibrate --gains {args.gains} --write`."
        write_gains(args.gains, dataclasses.replace(gains, detector=table), header)
        print(f"wrote [detector] into {args.gains}")
    return 0


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help="vehicle configuration (TOML)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gcs-service", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="synthesize and certify a gain set from the LMIs")
    _add_config(p)
    p.add_argument("--out", required=True, help="gain file to write (TOML)")
    p.add_argument("--solver", default="CLARABEL", help="cvxpy solver (default CLARABEL)")
    p.add_argument("--name", default="synth", help="name of the gain set")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("certify", help="re-check gain sets against the configuration")
    _add_config(p)
    p.add_argument("--gains", nargs="+", default=list(DEFAULT_GAINS))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_certify)

    p = sub.add_parser("reproduce", help="the paper scenario offline: metrics, figures, table")
    _add_config(p)
    p.add_argument("--gains", nargs="+", default=list(DEFAULT_GAINS))
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("calibrate", help="set the detector threshold from fault-free runs")
    _add_config(p)
    p.add_argument("--gains", default=DEFAULT_GAINS[1])
    p.add_argument("--runs", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="seconds per run")
    p.add_argument("--write", action="store_true", help="store the result in the gain file")
    p.set_defaults(func=_cmd_calibrate)

    from gcs_service.campaigns import runner as campaign
    from gcs_service.runs import demo
    from gcs_service.service import app as service

    p = sub.add_parser("run", help="run the service: MAVLink telemetry in, corrections out, "
                                   "alarms on Zenoh")
    service.add_arguments(p)
    p.set_defaults(func=service.command)

    p = sub.add_parser("demo", help="the paper scenario live: vehicle and service processes, "
                                    "MAVLink and Zenoh")
    demo.add_arguments(p)
    p.set_defaults(func=demo.command)

    p = sub.add_parser("campaign", help="scripted MAVLink fault campaign: score, report, resume")
    campaign.add_arguments(p)
    p.set_defaults(func=campaign.command)

    p = sub.add_parser("monitor", add_help=False,
                       help="live view of alarms, status and u_add on Zenoh, and operator "
                            "control (--help for options)")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_cmd_monitor)
    return parser


def _cmd_monitor(args: argparse.Namespace) -> int:
    from gcs_service.bus.monitor import main_monitor

    return main_monitor(args.rest)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["monitor"]:
        # The monitor owns its whole argument list (argparse would claim its --help).
        from gcs_service.bus.monitor import main_monitor

        return main_monitor(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except FtcError as exc:
        print(f"gcs-service: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gcs-service: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
