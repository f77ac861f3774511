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
from typing import Any, Sequence

from ftc_common import paths
from ftc_common.cli_support import (HelpFormatter, add_common_options, add_verbosity,
                                    configure_logging, log_level)
from ftc_common.errors import ConfigError, FtcError
from ftc_common.lifetime import die_with_parent

PROG = "gcs-service"

log = logging.getLogger("gcs_service")


def _cmd_synth(args: argparse.Namespace) -> int:
    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import write_gains

    from gcs_service.design.certify import synthesize

    # Where the result goes is checked before the LMIs are solved.
    paths.refuse_installed(args.out, "--out")
    paths.check_output_file(args.out, "--out")
    cfg = load_vehicle_config(args.config)
    sweep = args.delay_sweep_ms / 1e3 if args.delay_sweep_ms > 0 else None
    gains, times = synthesize(cfg, solver=args.solver, name=args.name, delay_sweep_s=sweep)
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
        sweep = args.delay_sweep_ms / 1e3 if args.delay_sweep_ms > 0 else None
        cert = certify(gains, cfg, delay_sweep_s=sweep)
        failed = [k for k, ok in cert["checks"].items() if not ok]
        if args.write and not failed:
            _store_delay_margins(path, gains, cert)
        if args.json:
            print(json.dumps({"gains": path, **cert}))
        else:
            print(f"{path}: {'PASSED' if not failed else 'FAILED: ' + ', '.join(failed)}")
            for label, g in cert["gamma"].items():
                print(f"  Gamma={label}: sampled-loop spectral radius {g['rho_sampled_loop']:.6f}")
                for key, how in MARGINS:
                    dm = g.get(key)
                    if dm is None:
                        continue
                    covered = ", ".join(f"{f:g}" for f in dm["f3_covered"])
                    held = (f"{dm['samples']} samples = {dm['ms']:.0f} ms" if dm["bounded"] else
                            f">= {dm['ms']:.0f} ms ({dm['samples']} samples, the sweep's limit)")
                    print(f"    correction delay margin {how} {held}, for the "
                          f"nominal plant and f3 in {{{covered}}}")
            for channel, g in cert.get("gain_to_error", {}).items():
                bound = (f", certified bound {g['lmi_bound']:.4g}" if "lmi_bound" in g else "")
                print(f"  {channel} -> e: peak gain {g['peak']:.4g} at {g['at_rad_s']:.3g} rad/s, "
                      f"DC {g['dc']:.4g}{bound}")
        status = status or (1 if failed else 0)
    return status


MARGINS = (("delay_margin", "without the predictor"),
           ("delay_margin_predicted", "with the predictor (slope law)"),
           ("delay_margin_predicted_held", "with the predictor (held law)"))
"""The margins a certificate stores per Gamma, and how ``certify`` names them
(gcs_service.core.delay_schedule)."""
MARGIN_KEYS = tuple(key for key, _ in MARGINS)


def _store_delay_margins(path: str, gains: object, cert: dict[str, object]) -> None:
    """Write the delay margins of a passed certificate into the gain file's stored one (the
    service schedules Gamma from them); nothing else of the file changes."""
    import dataclasses

    from ftc_common.model.gains import GainSet, write_gains

    assert isinstance(gains, GainSet)
    stored = dict(gains.certificate or {})
    per_gamma = {k: dict(v) for k, v in dict(stored.get("gamma", {})).items()}
    for label, g in dict(cert["gamma"]).items():  # type: ignore[call-overload]
        for key in MARGIN_KEYS:
            if key in g and label in per_gamma:
                per_gamma[label][key] = g[key]
    if not any(k in g for g in per_gamma.values() for k in MARGIN_KEYS):
        print(f"  {path} stores no certificate per Gamma: no delay margins written")
        return
    stored["gamma"] = per_gamma
    head = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        head.append(line[2:] if line.startswith("# ") else line[1:])
    note = f"Delay margins written by `gcs-service certify --gains {path} --write`."
    header = "\n".join([h for h in head if not h.startswith("Delay margins written")] + [note])
    write_gains(path, dataclasses.replace(gains, certificate=stored), header)
    print(f"  wrote the delay margins into {path}")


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

    paths.check_output_dir(args.out, "--out")
    cfg = load_vehicle_config(args.config)
    gain_sets = _load_gain_sets(cfg.plant, args.gains)
    out = Path(args.out)
    reproduce(cfg, gain_sets, out, figures=not args.no_figures)  # type: ignore[arg-type]
    print(f"wrote {out / 'metrics.json'}" + ("" if args.no_figures else " and figures"))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import load_gains, write_gains

    from gcs_service.design.calibration import calibrate

    if args.write:      # checked before the runs, which take minutes
        paths.refuse_installed(args.gains, "--write: --gains")
        paths.check_output_file(args.gains, "--write: --gains")
    cfg = load_vehicle_config(args.config)
    gains = load_gains(args.gains, cfg.plant)
    _check_calibration_size(cfg, args.runs, args.duration)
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


def _check_calibration_size(cfg: object, runs: int | None, duration_s: float | None) -> None:
    """One line, before any run, for --runs/--duration that cannot give a threshold."""
    det = cfg.detector  # type: ignore[attr-defined]
    if runs is not None and runs < 1:
        raise ConfigError(f"--runs {runs}: expected an integer >= 1")
    duration = det.calibration_duration_s if duration_s is None else duration_s
    if not duration >= det.calibration_segment_s:     # also refuses NaN
        raise ConfigError(f"--duration {duration:g}: expected at least one detector segment, "
                          f"detector.calibration_segment_s = {det.calibration_segment_s:g} s "
                          f"in {cfg.source}")  # type: ignore[attr-defined]


CONFIG_SUFFIXES = (".toml", ".json5", ".json")
"""What ``init`` copies: the configuration, Zenoh's and the Foxglove layout."""


def _cmd_init(args: argparse.Namespace) -> int:
    import shutil

    src = paths.shipped_config_dir()
    dest = Path(args.dir)
    paths.refuse_installed(dest, "init")
    paths.check_output_dir(dest, "init")
    if dest.resolve() == src.resolve():
        raise ConfigError(f"init {dest}: is the configuration set itself; choose a new directory")
    files = sorted(f.relative_to(src) for f in src.rglob("*")
                   if f.is_file() and f.suffix in CONFIG_SUFFIXES)
    if not files:
        raise ConfigError(f"{src}: no configuration files found; reinstall ftc-gcs")
    clash = [f for f in files if (dest / f).exists()]
    if clash and not args.force:
        more = f" and {len(clash) - 1} more" if len(clash) > 1 else ""
        raise ConfigError(f"init {dest}: {dest / clash[0]} exists{more}; choose a new "
                          "directory, or --force to overwrite")
    for f in files:
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / f, dest / f)
    where = dest.resolve()
    print(f"wrote {len(files)} files into {dest}: {paths.VEHICLE_FILE}, gains/, campaigns/, "
          "zenoh/, foxglove/, autopilots/")
    print(f"use them by default:  export {paths.CONFIG_DIR_ENV}={where}")
    print(f"or name them:         --config {where / paths.VEHICLE_FILE} "
          f"--gains {where / paths.SYNTH_GAINS}")
    return 0


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=paths.default_config(),
                   help=f"vehicle configuration (TOML); ${paths.CONFIG_DIR_ENV} changes the "
                        "default's directory")


def _subparser(sub: Any, name: str, help_text: str, **kwargs: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text,
                                                formatter_class=HelpFormatter, **kwargs)
    add_verbosity(p, suppress=True)
    return p


def _add_delay_sweep(p: argparse.ArgumentParser) -> None:
    p.add_argument("--delay-sweep-ms", type=float, default=300.0, metavar="MS",
                   help="largest correction delay (round trip) for which each Gamma's delay "
                        "margin is computed, in ms (0: skip; default 300)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description=__doc__.splitlines()[0], formatter_class=HelpFormatter,
        epilog=f"Without --config/--gains, the commands read the configuration set in "
               f"{paths.config_dir()} (${paths.CONFIG_DIR_ENV}, or the one installed with "
               "the package); `gcs-service init DIR` writes an editable copy.")
    add_common_options(parser, PROG)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = _subparser(sub, "init", "write an editable copy of the configuration set into DIR")
    p.add_argument("dir", metavar="DIR", help="directory to write (created if missing)")
    p.add_argument("--force", action="store_true", help="overwrite files that exist in DIR")
    p.set_defaults(func=_cmd_init)

    p = _subparser(sub, "synth", "synthesize and certify a gain set from the LMIs")
    _add_config(p)
    p.add_argument("--out", required=True, help="gain file to write (TOML)")
    p.add_argument("--solver", default="CLARABEL", help="cvxpy solver")
    p.add_argument("--name", default="synth", help="name of the gain set")
    _add_delay_sweep(p)
    p.set_defaults(func=_cmd_synth)

    p = _subparser(sub, "certify", "re-check gain sets against the configuration")
    _add_config(p)
    p.add_argument("--gains", nargs="+", default=paths.default_gains(), help="gain files")
    p.add_argument("--json", action="store_true", help="one JSON document per gain set")
    p.add_argument("--write", action="store_true",
                   help="store the delay margins (with and without the predictor) in each "
                        "gain file whose certificate passed: the service schedules Gamma "
                        "from them")
    _add_delay_sweep(p)
    p.set_defaults(func=_cmd_certify)

    p = _subparser(sub, "reproduce", "the paper scenario offline: metrics, figures, table")
    _add_config(p)
    p.add_argument("--gains", nargs="+", default=paths.default_gains(), help="gain files")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-figures", action="store_true", help="metrics and table only")
    p.set_defaults(func=_cmd_reproduce)

    p = _subparser(sub, "calibrate", "set the detector threshold from fault-free runs")
    _add_config(p)
    p.add_argument("--gains", default=paths.default_synth_gains(), help="gain file")
    p.add_argument("--runs", type=int, default=None,
                   help="seeded fault-free runs (default: detector.calibration_runs)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds per run (default: detector.calibration_duration_s)")
    p.add_argument("--write", action="store_true",
                   help="store the result in the gain file (not in the installed package: "
                        "write a copy with `init` first)")
    p.set_defaults(func=_cmd_calibrate)

    from gcs_service.campaigns import runner as campaign
    from gcs_service.runs import demo
    from gcs_service.service import app as service

    p = _subparser(sub, "run", "run the service: MAVLink telemetry in, corrections out, "
                               "alarms on Zenoh")
    service.add_arguments(p)
    p.set_defaults(func=service.command)

    p = _subparser(sub, "demo", "the paper scenario live: vehicle and service processes, "
                                "MAVLink and Zenoh")
    demo.add_arguments(p)
    p.set_defaults(func=demo.command)

    p = _subparser(sub, "campaign", "scripted MAVLink fault campaign: score, report, resume")
    campaign.add_arguments(p)
    p.set_defaults(func=campaign.command)

    p = _subparser(sub, "export", "write a run's MCAP recording as CSV, one file per channel")
    p.add_argument("run", metavar="RUN", help="an .mcap recording, or a run directory holding "
                                              "run.mcap")
    p.add_argument("--csv", required=True, metavar="DIR",
                   help="directory to write (created if missing)")
    p.set_defaults(func=_cmd_export)

    from gcs_service.runs import sitl

    p = _subparser(sub, "sitl", "one command for a simulated session: vehicle(s), service, and "
                                "optionally the monitor or the Foxglove view")
    sitl.add_arguments(p)
    p.set_defaults(func=sitl.command)

    p = sub.add_parser("monitor", add_help=False,
                       help="live view of alarms, status and u_add on Zenoh, and operator "
                            "control (--help for options)")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_cmd_monitor)
    return parser


def _cmd_export(args: argparse.Namespace) -> int:
    from gcs_service.viz import require

    require("mcap", "export")
    from gcs_service.viz.export import export_csv

    written = export_csv(args.run, args.csv)
    print(f"wrote {len(written)} CSV files into {args.csv}: "
          + ", ".join(f"{name} ({n} rows)" for name, n in sorted(written.items())))
    return 0


def _cmd_monitor(args: argparse.Namespace) -> int:
    from gcs_service.bus.monitor import main_monitor

    return main_monitor(args.rest)


def main(argv: Sequence[str] | None = None) -> int:
    die_with_parent()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["monitor"]:
        # The monitor owns its whole argument list (argparse would claim its --help).
        from gcs_service.bus.monitor import main_monitor

        return main_monitor(argv[1:])
    try:
        paths.check_config_dir()
    except ConfigError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(PROG, log_level(args))
    try:
        return int(args.func(args))
    except FtcError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
