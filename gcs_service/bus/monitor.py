"""Live view of the service's Zenoh documents: ``gcs-service monitor``.

Invariants
----------
- :func:`apply_event` is pure: it returns a new :class:`MonitorState` and never mutates its
  input, so the state machine is tested without a terminal or a session.
- Zenoh callbacks only enqueue ``(key, payload bytes)``; decoding, state updates and rendering
  happen on the caller's thread. A full queue drops the sample and counts it.
- A document is accepted only when its ``schema`` matches the key's last chunk and its
  ``vehicle`` matches the key's vehicle chunk; anything else is counted in ``rejected``.
- Alarm ``seq`` per vehicle only moves forward: a gap counts missed alarms (they can be fetched
  from ``<prefix>/<vehicle>/alarm/history``), an old or repeated seq is ignored.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import re
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from ftc_common.errors import ConfigError
from gcs_service.bus.zenoh_bus import ZenohConfig
from gcs_service.bus.zenoh_config import read_zenoh_table

log = logging.getLogger(__name__)

_KINDS = ("alarm", "status", "u_add")
_QUEUE_SIZE = 10_000  # samples buffered between zenoh's threads and the display
_VEHICLE = re.compile(r"[A-Za-z0-9_.-]+")
_POLL_S = 0.25  # longest wait for a sample before checking the deadline again


@dataclass(frozen=True, slots=True)
class VehicleView:
    """What the monitor knows about one vehicle.

    ``link`` is "ok", "lost" (link alarm raised) or the status document's ``link`` value;
    ``alarm`` is "FAULT", "clear" or "-" (none seen). Times are the service's sample times (s).
    """

    link: str = "?"
    alarm: str = "-"
    last_alarm_t_s: float | None = None
    statistic: float | None = None
    threshold: float | None = None
    u_add: tuple[float | None, ...] = ()
    drops: int | None = None
    router_connected: bool | None = None
    last_seq: int = 0
    missed_alarms: int = 0


@dataclass(frozen=True, slots=True)
class MonitorState:
    """All vehicles seen, plus documents rejected as malformed or mismatched."""

    vehicles: Mapping[str, VehicleView] = field(default_factory=dict)
    rejected: int = 0
    dropped: int = 0


def apply_event(state: MonitorState, key: str, doc: Any) -> MonitorState:
    """Return the state after one received document (``doc`` None: undecodable payload)."""
    chunks = key.split("/")
    if len(chunks) < 3 or not isinstance(doc, dict):
        return replace(state, rejected=state.rejected + 1)
    vehicle, kind = chunks[-2], chunks[-1]
    if kind not in _KINDS or doc.get("schema") != f"ftc.{kind}/1" or doc.get("vehicle") != vehicle:
        return replace(state, rejected=state.rejected + 1)
    view = state.vehicles.get(vehicle, VehicleView())
    if kind == "alarm":
        new = _apply_alarm(view, doc)
    elif kind == "status":
        new = _apply_status(view, doc)
    else:
        values = doc.get("values")
        if not isinstance(values, list):
            return replace(state, rejected=state.rejected + 1)
        new = replace(view, u_add=tuple(_number(v) for v in values))
    if new is None:
        return replace(state, rejected=state.rejected + 1)
    return replace(state, vehicles={**state.vehicles, vehicle: new})


def _apply_alarm(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView | None:
    event, kind, seq = doc.get("event"), doc.get("kind"), doc.get("seq")
    if event not in ("raise", "clear") or kind not in ("fault", "link") or type(seq) is not int:
        return None
    if seq <= view.last_seq:
        return view  # a duplicate or a replayed old alarm: the current state is newer
    missed = view.missed_alarms + (seq - view.last_seq - 1 if view.last_seq else 0)
    view = replace(view, last_seq=seq, missed_alarms=missed,
                   last_alarm_t_s=_number(doc.get("t_s")))
    if kind == "link":
        return replace(view, link="lost" if event == "raise" else "ok")
    return replace(view, alarm="FAULT" if event == "raise" else "clear",
                   statistic=_number(doc.get("statistic")),
                   threshold=_number(doc.get("threshold")))


def _apply_status(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView:
    link = doc.get("link")
    drops = doc.get("drops")
    if isinstance(drops, dict):  # counted by reason
        drops = sum(v for v in drops.values() if type(v) is int)
    zenoh_info = doc.get("zenoh")
    router = zenoh_info.get("router_connected") if isinstance(zenoh_info, dict) else None
    return replace(view,
                   link=link if isinstance(link, str) else view.link,
                   drops=drops if type(drops) is int else view.drops,
                   router_connected=router if isinstance(router, bool) else view.router_connected)


def _number(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else None


def render_table(state: MonitorState) -> Table:
    """Rich table of ``state``: one row per vehicle, sorted by name."""
    table = Table(title="FTC ground station", caption=f"rejected {state.rejected}, "
                                                      f"dropped {state.dropped}")
    for column in ("vehicle", "link", "alarm", "last alarm t [s]", "statistic / threshold",
                   "u_add", "drops", "missed alarms"):
        table.add_column(column)

    def fmt(x: float | None) -> str:
        return "-" if x is None else f"{x:.4g}"

    for name in sorted(state.vehicles):
        v = state.vehicles[name]
        link = v.link if v.router_connected is not False else f"{v.link} (no router)"
        alarm = f"[bold red]{v.alarm}[/]" if v.alarm == "FAULT" else v.alarm
        table.add_row(name, link, alarm, fmt(v.last_alarm_t_s),
                      f"{fmt(v.statistic)} / {fmt(v.threshold)}",
                      " ".join(fmt(u) for u in v.u_add) or "-",
                      "-" if v.drops is None else str(v.drops), str(v.missed_alarms))
    return table


def run_monitor(cfg: ZenohConfig, *, vehicles: str = "*", duration_s: float | None = None,
                console: Console | None = None, json_lines: bool = False,
                max_documents: int | None = None) -> int:
    """Subscribe to alarms, status and u_add and show them until ``duration_s`` (s) elapses.

    Parameters
    ----------
    cfg : ZenohConfig
        Session of the monitor (usually a peer or client with ``connect`` set).
    vehicles : str
        Vehicle chunk of the subscribed keys: a name or ``*``.
    duration_s : float, optional
        Stop after this long; None runs until interrupted.
    console : rich.console.Console, optional
        Where to draw (default: stdout).
    json_lines : bool
        Print each received document as one JSON line instead of the table.
    max_documents : int, optional
        Stop after this many documents have been received.

    Returns
    -------
    int
        0 on a normal end, 1 when the session cannot be opened, 2 on bad configuration.
    """
    console = console or Console()
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=_QUEUE_SIZE)
    dropped = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            dropped[0] += 1

    try:
        session = zenoh.open(cfg.to_zenoh_config())
    except ConfigError as exc:
        console.print(f"monitor: {exc}", markup=False)
        return 2
    except zenoh.ZError as exc:
        console.print(f"monitor: cannot open zenoh session: {exc}", markup=False)
        return 1
    deadline = None if duration_s is None else time.monotonic() + duration_s
    state, received = MonitorState(), 0
    with session:
        subscribers = [session.declare_subscriber(f"{cfg.key_prefix}/{vehicles}/{kind}",
                                                  on_sample) for kind in _KINDS]
        live = None if json_lines else Live(render_table(state), console=console,
                                            refresh_per_second=4)
        try:
            if live is not None:
                live.start()
            while max_documents is None or received < max_documents:
                timeout = _POLL_S if deadline is None else min(_POLL_S, deadline - time.monotonic())
                if timeout <= 0:
                    break
                try:
                    key, payload = inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                received += 1
                doc = _decode(payload)
                if json_lines:
                    if doc is not None:
                        console.file.write(json.dumps(doc, separators=(",", ":")) + "\n")
                        console.file.flush()
                    continue
                state = replace(apply_event(state, key, doc), dropped=dropped[0])
                live.update(render_table(state))  # type: ignore[union-attr]
        except KeyboardInterrupt:
            pass
        finally:
            if live is not None:
                live.stop()
            for sub in subscribers:
                sub.undeclare()
    return 0


def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except ValueError:  # UnicodeDecodeError included
        return None


def main_monitor(argv: Sequence[str] | None = None) -> int:
    """Parse ``gcs-service monitor`` arguments and run the monitor."""
    parser = argparse.ArgumentParser(prog="gcs-service monitor",
                                     description="Live view of FTC alarms, status and u_add.")
    parser.add_argument("--config", help="TOML file whose [zenoh] table configures the session")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--mode", choices=("peer", "client"), help="session mode (default peer)")
    parser.add_argument("--vehicle", default="*", help="vehicle name (default: all)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--count", type=int, metavar="N", help="stop after N documents")
    parser.add_argument("--json", action="store_true", help="print one JSON line per document")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        table, source = read_zenoh_table(args.config)
        # A monitor only reaches out: it listens nowhere unless its config file says so.
        table.setdefault("listen", [])
        if args.connect:
            table["connect"] = args.connect
        if args.mode:
            table["mode"] = args.mode
        cfg = ZenohConfig.from_mapping(table, source=source)
        if args.vehicle != "*" and not _VEHICLE.fullmatch(args.vehicle):
            raise ConfigError(f"--vehicle {args.vehicle!r}: expected '*' or [A-Za-z0-9_.-]+")
    except (OSError, tomllib.TOMLDecodeError, ConfigError) as exc:
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 2
    return run_monitor(cfg, vehicles=args.vehicle, duration_s=args.duration,
                       json_lines=args.json, max_documents=args.count)
