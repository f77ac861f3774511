"""``sim-vehicle``: the simulated VTOL as a MAVLink 2 process (console script).

Exit status: 0 on a clean stop (SIGINT, SIGTERM, end of scenario with ``--exit-at-end``), 2 for
bad options or configuration (one line on stderr), 1 for a runtime failure such as a port that
cannot be bound or signing that failed closed. Logging is configured here and nowhere else;
stdout carries only the ``{"event":"listening",...}`` line.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Sequence

from ftc_common import paths
from ftc_common.cli_support import HelpFormatter, add_common_options, configure_logging, log_level
from ftc_common.errors import ConfigError, FtcError
from ftc_common.lifetime import die_with_parent

from .process import ProcessOptions, run

__all__ = ["main", "parse_args"]

PROG = "sim-vehicle"


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=HelpFormatter,
        description="Simulated VTOL (plant (40) of Allous & Zanzouri under its nominal autopilot) "
                    "speaking MAVLink 2 over UDP. Contract: docs/mavlink.md.")
    add_common_options(p, PROG)
    p.add_argument("--config", type=Path, default=Path(paths.default_config()),
                   help=f"vehicle configuration; ${paths.CONFIG_DIR_ENV} changes the "
                        "default's directory")
    p.add_argument("--gains", type=Path, default=Path(paths.default_synth_gains()),
                   help="gain set; the autopilot uses Kx, Kr and its mode")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id, 1..255")
    p.add_argument("--listen", default="udpin://127.0.0.1:14560", metavar="URL",
                   help="udpin://host:port to bind; port 0 lets the OS pick")
    p.add_argument("--listen-fd", type=int, default=None, metavar="FD",
                   help="serve on the bound UDP socket inherited as file descriptor FD instead "
                        "of binding --listen (the parent binds it, on a port the OS picks, and "
                        "knows the port before this process has started; default: none)")
    p.add_argument("--peer", action="append", default=[], metavar="URL",
                   help="udpout://host:port to send to (repeatable; default: none, peers are "
                        "learnt from their heartbeats); others must authenticate")
    p.add_argument("--max-peers", type=int, default=16, metavar="N",
                   help="peers added by authentication (or, signing off, by their HEARTBEAT) "
                        "at most, besides --peer (default: 16)")
    p.add_argument("--peer-timeout-ms", type=float, default=5000.0, metavar="MS",
                   help="an added peer not heard from for MS is forgotten: no more telemetry "
                        "to it (default: 5000, five missed 1 Hz heartbeats)")
    p.add_argument("--fleet", type=int, default=None, metavar="N",
                   help="host N vehicles in this process, as multi-instance SITL: vehicle i "
                        "has sysid --sysid + i, listens on the --listen port + i (port 0: "
                        "each one the OS picks), draws noise from --seed + i; {sysid} in "
                        "--tlog, --key-file and --signing-ts-file names its own file "
                        "(default: one vehicle)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance one interval per answered sample (without it: real time)")
    p.add_argument("--lockstep-timeout-ms", type=float, default=1000.0, metavar="MS",
                   help="wall-clock wait for a correction before advancing without it")
    p.add_argument("--busy-poll-us", type=float, default=0.0, metavar="US",
                   help="lockstep: after sending a sample, poll for its correction for up to US "
                        "microseconds before sleeping (0: off); for a vehicle with a CPU to "
                        "itself")
    p.add_argument("--hold", action="store_true", help="start holding (SIM_RUN = 0) at t = 0")
    p.add_argument("--exit-at-end", action="store_true",
                   help="exit 0 when the simulated time reaches SIM_DURATION")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="SIM_DURATION at start in s, 0 = forever (default: 0, or the scenario's "
                        "duration with --scenario)")
    p.add_argument("--scenario", action="store_true",
                   help="arm the configuration's [[scenario.faults]] (e.g. the paper's (41)-(43))")
    p.add_argument("--seed", type=int, default=None,
                   help="sensor-noise seed (default: scenario.seed)")
    p.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                   help="MAVLink 2 signing key (64 hex characters or 32 raw bytes): signs "
                        "everything sent and requires signed commands, parameters, corrections "
                        "(default: none, unsigned)")
    p.add_argument("--signing-ts-file", type=Path, default=None, metavar="PATH",
                   help="persisted signing timestamp (default: <key-file>.ts)")
    p.add_argument("--allow-unsigned-read", action="store_true",
                   help="with --key-file, accept unsigned PARAM_REQUEST_LIST/READ; the replies "
                        "go only to peers, so give the reader with --peer")
    p.add_argument("--tlog", type=Path, default=None, metavar="PATH",
                   help="record every frame received and sent as a .tlog (default: no "
                        "recording)")
    p.add_argument("--tlog-clock", choices=("sim", "wall"), default=None,
                   help="stamp tlog records in simulated time (the wall time at start plus "
                        "the simulated time; the default with --lockstep) or by the wall "
                        "clock (the default in real time)")
    p.add_argument("--netem", default=None, metavar="SPEC",
                   help="emulate a bad link on what the vehicle sends, e.g. "
                        "loss=0.1,delay=20ms,jitter=10ms,seed=1 (default: none)")
    p.add_argument("--log-level", default=None, choices=_LEVELS,
                   help="deprecated, use -v/-q: stderr log level (default: WARNING)")
    return p


_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def parse_args(argv: Sequence[str] | None = None) -> tuple[ProcessOptions, str]:
    """Parse the command line into typed options and the log level's name."""
    return _options(_build_parser().parse_args(argv))


def _options(a: argparse.Namespace) -> tuple[ProcessOptions, str]:
    opts = ProcessOptions(
        config_path=a.config, gains_path=a.gains, sysid=a.sysid, listen=a.listen,
        listen_fd=a.listen_fd,
        peers=tuple(a.peer), lockstep=a.lockstep, lockstep_timeout_ms=a.lockstep_timeout_ms,
        busy_poll_us=a.busy_poll_us,
        hold=a.hold, exit_at_end=a.exit_at_end, duration_s=a.duration, scenario=a.scenario,
        seed=a.seed, key_file=a.key_file, signing_ts_file=a.signing_ts_file,
        allow_unsigned_read=a.allow_unsigned_read, tlog=a.tlog, tlog_clock=a.tlog_clock,
        netem=a.netem, max_peers=a.max_peers, peer_timeout_ms=a.peer_timeout_ms,
        fleet=a.fleet)
    level = a.log_level or logging.getLevelName(log_level(a))
    return opts, level


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt   # SIGTERM before the event loop owns the signals: stop cleanly


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; returns the exit status."""
    die_with_parent()
    try:
        paths.check_config_dir()
    except ConfigError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    args = _build_parser().parse_args(argv)
    opts, level = _options(args)
    configure_logging(PROG, logging.getLevelName(level))
    if args.log_level is not None:
        logging.getLogger(PROG).warning("--log-level is deprecated and goes in the next "
                                        "release; use -v (info), -vv (debug) or -q (errors)")
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        return run(opts)
    except ConfigError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except FtcError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
