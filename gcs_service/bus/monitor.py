"""Live view of the service's Zenoh documents, and operator control: ``gcs-service monitor``.

Invariants
----------
- :func:`apply_event`, :func:`apply_liveliness` and :func:`on_key` are pure: they return a new
  :class:`MonitorState` and never mutate their input; time is passed in. The state machine and
  the keys are tested without a terminal or a session.
- Zenoh callbacks and the keyboard thread only enqueue; decoding, state updates, queries and
  rendering happen on the caller's thread. A full queue drops the sample and counts it.
- A document is accepted only when its ``schema`` is ``ftc.<kind>/1`` for the key's last chunk
  and its ``vehicle`` matches the key's vehicle chunk; anything else is counted in ``rejected``.
- Alarm ``seq`` per vehicle only moves forward: a gap counts missed alarms (they can be fetched
  from ``<prefix>/<vehicle>/alarm/history``), an old or repeated seq is ignored.
- A vehicle's row says "stale" when nothing came from it for ``stale_after_s``, and "service
  gone" when the liveliness token of the service that published its status disappeared.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import re
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from ftc_common.errors import ConfigError
from gcs_service.bus.zenoh_bus import (ZenohBusError, ZenohConfig, connection_warning,
                                       get_when_served, open_session)
from gcs_service.bus.zenoh_config import read_zenoh_table

log = logging.getLogger(__name__)

_KINDS = ("alarm", "status", "u_add", "residual", "operator")
_QUEUE_SIZE = 10_000  # samples buffered between zenoh's threads and the display
_VEHICLE = re.compile(r"[A-Za-z0-9_.-]+")
_POLL_S = 0.25  # longest wait for a sample before checking the deadline again
_CONNECTION_CHECK_S = 1.0
STALE_AFTER_S = 3.0  # three status periods
KEY_HELP = "keys: j/k select  f FTC on/off  g next certified Gamma  a acknowledge  q quit"


@dataclass(frozen=True, slots=True)
class VehicleView:
    """What the monitor knows about one vehicle.

    ``link`` is "ok", "lost" (link alarm raised) or "?" (not known); ``alarm`` is "FAULT",
    "clear" or "-" (none seen). Times ``*_t_s`` are the service's sample times (s);
    ``last_seen_s`` is the monitor's own clock when the last document came.
    """

    link: str = "?"
    alarm: str = "-"
    acknowledged: tuple[str, ...] = ()
    last_alarm_t_s: float | None = None
    statistic: float | None = None
    threshold: float | None = None
    u_add: tuple[float | None, ...] = ()
    u_channels: tuple[str, ...] = ()
    u_units: tuple[str, ...] = ()
    drops: int | None = None
    router_connected: bool | None = None
    ftc_enabled: bool | None = None
    gamma: tuple[float, ...] | None = None
    certified_gamma: tuple[tuple[float, ...], ...] | None = None
    service: str | None = None
    last_seen_s: float | None = None
    last_seq: int = 0
    missed_alarms: int = 0
    delay: str | None = None
    """The loop as the status reports it: delay, jitter, loss, refusals, margin, predictor."""
    monitor_only: str | None = None


@dataclass(frozen=True, slots=True)
class MonitorState:
    """All vehicles seen, the services alive, and what the caption says."""

    vehicles: Mapping[str, VehicleView] = field(default_factory=dict)
    services: frozenset[str] | None = None
    """Names of the services whose liveliness token is up; None before the first answer."""
    rejected: int = 0
    dropped: int = 0
    warning: str | None = None
    message: str | None = None
    """The last operator reply, or what a key could not do."""
    selected: str | None = None


@dataclass(frozen=True, slots=True)
class Command:
    """One operator request to send: a query on ``<prefix>/<vehicle>/control/<action>``."""

    vehicle: str
    action: str
    parameters: Mapping[str, str]

    def selector(self, prefix: str) -> str:
        params = ";".join(f"{k}={v}" for k, v in self.parameters.items())
        return f"{prefix}/{self.vehicle}/control/{self.action}" + (f"?{params}" if params else "")


# -- the state machine --------------------------------------------------------------------------

def apply_event(state: MonitorState, key: str, doc: Any, now_s: float | None = None
                ) -> MonitorState:
    """Return the state after one received document (``doc`` None: undecodable payload);
    ``now_s`` is the monitor's clock (s), for the age of the vehicle's data."""
    chunks = key.split("/")
    if len(chunks) < 3 or not isinstance(doc, dict):
        return replace(state, rejected=state.rejected + 1)
    vehicle, kind = chunks[-2], chunks[-1]
    if kind not in (*_KINDS, "gains") or doc.get("schema") != f"ftc.{kind}/1" \
            or doc.get("vehicle") != vehicle:
        return replace(state, rejected=state.rejected + 1)
    view = state.vehicles.get(vehicle, VehicleView())
    message = state.message
    new: VehicleView | None
    if kind == "alarm":
        new = _apply_alarm(view, doc)
    elif kind == "status":
        new = _apply_status(view, doc)
    elif kind == "u_add":
        new = _apply_u_add(view, doc)
    elif kind == "residual":
        stat = doc.get("statistic")
        new = replace(view, statistic=_number(stat)) if "statistic" in doc else None
    elif kind == "operator":
        new, message = _apply_operator(view, doc, vehicle)
    else:
        new = _apply_gains(view, doc)
    if new is None:
        return replace(state, rejected=state.rejected + 1)
    if now_s is not None and kind != "gains":
        new = replace(new, last_seen_s=now_s)
    selected = state.selected if state.selected is not None else vehicle
    return replace(state, vehicles={**state.vehicles, vehicle: new}, message=message,
                   selected=selected)


def apply_liveliness(state: MonitorState, key: str, alive: bool) -> MonitorState:
    """Return the state after a liveliness token ``<prefix>/service/<name>`` came or went."""
    name = key.rsplit("/", 1)[-1]
    services = set(state.services or ())
    if alive:
        services.add(name)
    else:
        services.discard(name)
    return replace(state, services=frozenset(services))


def _apply_alarm(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView | None:
    event, kind, seq = doc.get("event"), doc.get("kind"), doc.get("seq")
    if event not in ("raise", "clear") or kind not in ("fault", "link") or type(seq) is not int:
        return None
    if seq <= view.last_seq:
        return view  # a duplicate or a replayed old alarm: the current state is newer
    missed = view.missed_alarms + (seq - view.last_seq - 1 if view.last_seq else 0)
    view = replace(view, last_seq=seq, missed_alarms=missed,
                   last_alarm_t_s=_number(doc.get("t_s")),
                   acknowledged=tuple(k for k in view.acknowledged if k != kind))
    if kind == "link" and doc.get("reason") in ("delay_beyond_margin", "delay_near_watchdog"):
        # Telemetry still arrives: the link is slow, not lost; the detail says how slow.
        detail = doc.get("detail")
        return replace(view, link=("delay: " + str(detail)) if event == "raise" else "ok")
    if kind == "link":
        return replace(view, link="lost" if event == "raise" else "ok")
    threshold = _number(doc.get("threshold"))
    return replace(view, alarm="FAULT" if event == "raise" else "clear",
                   statistic=_number(doc.get("statistic")) if event == "raise" else
                   view.statistic, threshold=view.threshold if threshold is None else threshold)


def _apply_status(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView:
    link = view.link
    if doc.get("link_up") is True:
        link = "ok"
    elif doc.get("link_alarm") is True:
        link = "lost"
    alarm = view.alarm
    if doc.get("fault_alarm") is True:
        alarm = "FAULT"
    elif doc.get("fault_alarm") is False and alarm == "FAULT":
        alarm = "clear"
    drops = doc.get("mavlink_drops")
    if isinstance(drops, dict):  # by outcome; "accepted" is not a drop
        drops = sum(v for k, v in drops.items() if type(v) is int and k != "accepted")
    zenoh_info = doc.get("zenoh") if isinstance(doc.get("zenoh"), dict) else {}
    router = zenoh_info.get("router_connected")
    service = zenoh_info.get("service")
    threshold = _number(doc.get("threshold"))
    held = doc.get("monitor_only")
    return replace(view, link=link, alarm=alarm, delay=_delay_text(doc),
                   monitor_only=held if isinstance(held, str) else None,
                   drops=drops if type(drops) is int else view.drops,
                   router_connected=router if isinstance(router, bool) else view.router_connected,
                   service=service if isinstance(service, str) else view.service,
                   threshold=threshold if threshold else view.threshold,
                   **_control_state(view, doc))


def _delay_text(doc: Mapping[str, Any]) -> str | None:
    """"100 ms ±1.2 (max 104, margin 300) pred slope, loss 1%/0%, refused 3 (stale 0)": the
    loop delay of a status document (with the predictor's law when it names one), None when it
    reports none."""
    if "delay_ms" not in doc:
        return None
    delay, jitter, dmax = (_number(doc.get(k)) for k in ("delay_ms", "jitter_ms", "delay_max_ms"))
    margin = _number(doc.get("delay_margin_ms"))
    text = "-" if delay is None else f"{delay:.0f} ms ±{jitter or 0.0:.1f}"
    if dmax is not None:
        text += f" (max {dmax:.0f}, margin {_fmt(margin)})"
    if doc.get("predicting") is True:
        law = doc.get("predictor_law")
        text += f" pred {law}" if law in ("slope", "held") else " pred"
    down, up = _number(doc.get("loss_down")), _number(doc.get("loss_up"))
    if down is not None or up is not None:
        text += (f", loss {'-' if down is None else f'{down:.0%}'}"
                 f"/{'-' if up is None else f'{up:.0%}'}")
    rejected, stale = doc.get("vehicle_rejected"), doc.get("vehicle_stale")
    if type(rejected) is int and rejected:
        text += f", refused {rejected} (stale {stale})"
    return text


def _control_state(view: VehicleView, doc: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(doc.get("ftc_enabled"), bool):
        out["ftc_enabled"] = doc["ftc_enabled"]
    gamma = doc.get("gamma")
    if isinstance(gamma, list) and all(_number(g) is not None for g in gamma):
        out["gamma"] = tuple(float(g) for g in gamma)
    acked = doc.get("acknowledged")
    if isinstance(acked, list) and doc.get("schema") == "ftc.status/1":
        out["acknowledged"] = tuple(str(k) for k in acked)
    return out


def _apply_u_add(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView | None:
    values = doc.get("values")
    if not isinstance(values, list):
        return None
    names = doc.get("channels")
    units = doc.get("units", {}).get("values") if isinstance(doc.get("units"), dict) else None
    return replace(view, u_add=tuple(_number(v) for v in values),
                   u_channels=tuple(map(str, names)) if isinstance(names, list) else (),
                   u_units=tuple(map(str, units)) if isinstance(units, list) else ())


def _apply_operator(view: VehicleView, doc: Mapping[str, Any], vehicle: str
                    ) -> tuple[VehicleView | None, str | None]:
    action, accepted = doc.get("action"), doc.get("accepted")
    if not isinstance(action, str) or not isinstance(accepted, bool):
        return None, None
    if not accepted:
        return view, f"{vehicle}: {action} refused: {doc.get('reason')}"
    new = replace(view, **_control_state(view, doc))
    acked = doc.get("acknowledged")
    if isinstance(acked, list) and acked:
        new = replace(new, acknowledged=tuple(sorted(set(new.acknowledged) | set(map(str, acked)))))
    what = {"ftc": f"FTC {'on' if new.ftc_enabled else 'off'}",
            "gamma": f"Gamma {_gamma_text(new.gamma)}",
            "ack": f"acknowledged {', '.join(map(str, acked or ()))}"}.get(action, action)
    pending = " (from its first sample)" if doc.get("pending") else ""
    return new, f"{vehicle}: {what}{pending}"


def _apply_gains(view: VehicleView, doc: Mapping[str, Any]) -> VehicleView | None:
    certified = doc.get("certified_gamma")
    if not isinstance(certified, list):
        return None
    try:
        points = tuple(tuple(float(g) for g in point) for point in certified)
    except (TypeError, ValueError):
        return None
    return replace(view, certified_gamma=points)


def _number(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else None


# -- keys ---------------------------------------------------------------------------------------

def on_key(state: MonitorState, key: str) -> tuple[MonitorState, Command | None]:
    """The state after one key press, and the operator request it asks to send, if any."""
    names = sorted(state.vehicles)
    if key in ("j", "k", "down", "up"):
        if not names:
            return state, None
        at = names.index(state.selected) if state.selected in names else 0
        step = 1 if key in ("j", "down") else -1
        return replace(state, selected=names[(at + step) % len(names)]), None
    if key.isdigit() and key != "0":
        if int(key) <= len(names):
            return replace(state, selected=names[int(key) - 1]), None
        return state, None
    if key not in ("f", "g", "a"):
        return state, None
    vehicle = state.selected if state.selected in names else None
    if vehicle is None:
        return replace(state, message="no vehicle to act on yet"), None
    view = state.vehicles[vehicle]
    if key == "a":
        return state, Command(vehicle, "ack", {})
    if key == "f":
        if view.ftc_enabled is None:
            return replace(state, message=f"{vehicle}: FTC state not known yet"), None
        return state, Command(vehicle, "ftc", {"enabled": "false" if view.ftc_enabled
                                               else "true"})
    points = view.certified_gamma
    if not points:
        return replace(state, message=f"{vehicle}: no certified Gamma known"
                                      + ("" if points is None else " (none certified)")), None
    now = points.index(view.gamma) if view.gamma in points else -1
    target = points[(now + 1) % len(points)]
    return state, Command(vehicle, "gamma", {"value": ",".join(f"{g:g}" for g in target)})


_ARROWS = {"\x1b[A": "up", "\x1b[B": "down"}


def read_keys(stream: Any, sink: Callable[[str], None], stop: threading.Event) -> None:
    """Read single key presses (arrows as "up"/"down") from a terminal until ``stop``."""
    fd = stream.fileno()
    while not stop.is_set():
        ch = os.read(fd, 1).decode(errors="replace")
        if not ch:
            return
        if ch == "\x1b":
            ch += os.read(fd, 2).decode(errors="replace")
        sink(_ARROWS.get(ch, ch))


@contextmanager
def _cbreak(stream: Any) -> Iterator[None]:
    import termios
    import tty

    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


# -- the table ----------------------------------------------------------------------------------

def vehicle_state(view: VehicleView, services: frozenset[str] | None, now_s: float | None,
                  stale_after_s: float = STALE_AFTER_S) -> str:
    """"live", "stale" (no document for ``stale_after_s``) or "service gone"."""
    if view.service is not None and services is not None and view.service not in services:
        return "service gone"
    if now_s is not None and view.last_seen_s is not None and \
            now_s - view.last_seen_s > stale_after_s:
        return "stale"
    return "live"


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def _gamma_text(gamma: tuple[float, ...] | None) -> str:
    return "-" if gamma is None else "diag(" + ", ".join(f"{g:g}" for g in gamma) + ")"


def _u_add_text(v: VehicleView) -> str:
    if not v.u_add:
        return "-"
    parts = []
    for i, u in enumerate(v.u_add):
        name = v.u_channels[i] if i < len(v.u_channels) else f"u{i}"
        unit = v.u_units[i] if i < len(v.u_units) else "?"
        parts.append(f"{name} {_fmt(u)} [{unit}]")
    return "  ".join(parts)


def render_table(state: MonitorState, now_s: float | None = None, *,
                 stale_after_s: float = STALE_AFTER_S, interactive: bool = False) -> Table:
    """Rich table of ``state`` at the monitor's time ``now_s``: one row per vehicle, by name.

    Every cell is plain text (``rich.text.Text``): units such as ``[s]`` are not markup.
    """
    caption = [f"rejected {state.rejected}, dropped {state.dropped}"]
    if state.services is not None and not state.services:
        caption.append("no service alive")
    if state.warning:
        caption.append(f"warning: {state.warning}")
    if state.message:
        caption.append(state.message)
    if interactive:
        caption.append(KEY_HELP)
    table = Table(title="FTC ground station", caption=Text("\n".join(caption)))
    for column in ("vehicle", "state", "age [s]", "link", "alarm", "last alarm t [s]",
                   "statistic / threshold [1]", "u_add", "FTC", "delay / loss [down/up]",
                   "drops", "missed alarms"):
        table.add_column(Text(column))
    for name in sorted(state.vehicles):
        v = state.vehicles[name]
        link = v.link if v.router_connected is not False else f"{v.link} (no router)"
        alarm = Text(v.alarm, style="bold red" if v.alarm == "FAULT" else "")
        if v.acknowledged:
            alarm.append(f" (ack {', '.join(v.acknowledged)})")
        where = vehicle_state(v, state.services, now_s, stale_after_s)
        age = "-" if now_s is None or v.last_seen_s is None else f"{now_s - v.last_seen_s:.1f}"
        ftc = "-" if v.ftc_enabled is None else \
            f"{'on' if v.ftc_enabled else 'off'} {_gamma_text(v.gamma)}"
        if v.monitor_only:
            ftc += " (monitor only: delay beyond margin)"
        marker = "> " if interactive and name == state.selected else ""
        table.add_row(Text(marker + name),
                      Text(where, style="" if where == "live" else "bold yellow"),
                      Text(age), Text(link), alarm, Text(_fmt(v.last_alarm_t_s)),
                      Text(f"{_fmt(v.statistic)} / {_fmt(v.threshold)}"), Text(_u_add_text(v)),
                      Text(ftc), Text(v.delay or "-"),
                      Text("-" if v.drops is None else str(v.drops)),
                      Text(str(v.missed_alarms)))
    return table


# -- the session ----------------------------------------------------------------------------------

def run_monitor(cfg: ZenohConfig, *, vehicles: str = "*", duration_s: float | None = None,
                console: Console | None = None, json_lines: bool = False,
                max_documents: int | None = None, stale_after_s: float = STALE_AFTER_S,
                keys: queue.Queue[str] | None = None,
                on_state: Callable[[MonitorState], None] | None = None) -> int:
    """Subscribe to the service's documents and show them until ``duration_s`` (s) elapses.

    Parameters
    ----------
    cfg : ZenohConfig
        Session of the monitor (usually a peer or client with ``connect`` set).
    vehicles : str
        Vehicle chunk of the subscribed keys: a name or ``*``.
    duration_s : float, optional
        Stop after this long; None runs until interrupted (or ``q``).
    console : rich.console.Console, optional
        Where to draw (default: stdout).
    json_lines : bool
        Print each received document as one JSON line instead of the table.
    max_documents : int, optional
        Stop after this many documents have been received.
    stale_after_s : float
        A vehicle with no document for this long (s) is shown "stale".
    keys : queue.Queue of str, optional
        Key presses (see :func:`on_key`); by default read from the terminal when both stdin
        and the console are one.
    on_state : callable, optional
        Called with every new state, on the caller's thread (tests, embedding).

    Returns
    -------
    int
        0 on a normal end, 1 when the session cannot be opened.
    """
    console = console or Console()
    inbox: queue.Queue[tuple[str, str, Any]] = queue.Queue(maxsize=_QUEUE_SIZE)
    dropped = [0]

    def put(item: tuple[str, str, Any]) -> None:
        try:
            inbox.put_nowait(item)
        except queue.Full:
            dropped[0] += 1

    def on_sample(sample: zenoh.Sample) -> None:
        put(("doc", str(sample.key_expr), sample.payload.to_bytes()))

    def on_token(sample: zenoh.Sample) -> None:
        put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            put(("reply", str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        elif reply.err is not None:
            put(("reply", "", reply.err.payload.to_bytes()))

    try:
        session = open_session(cfg)
    except (ConfigError, ZenohBusError) as exc:
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 1
    interactive = keys is not None or (not json_lines and console.is_terminal
                                       and sys.stdin.isatty())
    deadline = None if duration_s is None else time.monotonic() + duration_s
    prefix = cfg.key_prefix
    state, received = MonitorState(), 0
    warning = connection_warning(session, cfg)
    if warning is not None:
        print(f"gcs-service monitor: warning: {warning}", file=sys.stderr)
        state = replace(state, warning=warning)
    asked_gains: set[str] = set()
    stop_keys = threading.Event()
    with session:
        entities = [session.declare_subscriber(f"{prefix}/{vehicles}/{kind}", on_sample)
                    for kind in _KINDS]
        entities.append(session.liveliness().declare_subscriber(f"{prefix}/service/*",
                                                                on_token, history=True))
        live = None if json_lines else Live(render_table(state, interactive=interactive),
                                            console=console, refresh_per_second=4)
        key_source = keys
        terminal = None
        if key_source is None and interactive:
            key_source = queue.Queue()
            terminal = _cbreak(sys.stdin)
            terminal.__enter__()
            threading.Thread(target=read_keys, args=(sys.stdin, key_source.put, stop_keys),
                             daemon=True).start()
        next_check = time.monotonic() + _CONNECTION_CHECK_S
        try:
            if live is not None:
                live.start()
            while max_documents is None or received < max_documents:
                now = time.monotonic()
                timeout = _POLL_S if deadline is None else min(_POLL_S, deadline - now)
                if timeout <= 0:
                    break
                old = state
                quit_ = False
                while key_source is not None and not key_source.empty():
                    pressed = key_source.get_nowait()
                    if pressed == "q":
                        quit_ = True
                        break
                    state, command = on_key(state, pressed)
                    if command is not None:
                        session.get(command.selector(prefix), on_reply, timeout=5.0)
                if quit_:
                    break
                try:
                    what, key, payload = inbox.get(timeout=timeout)
                except queue.Empty:
                    what = ""
                now = time.monotonic()
                if what == "alive":
                    state = apply_liveliness(state, key, bool(payload))
                elif what == "reply":
                    doc = _decode(payload)
                    if isinstance(doc, dict) and doc.get("schema") == "ftc.gains/1":
                        state = apply_event(state, f"{prefix}/{doc.get('vehicle')}/gains", doc)
                    elif isinstance(doc, dict) and doc.get("schema") == "ftc.operator/1":
                        state = apply_event(state, f"{prefix}/{doc.get('vehicle')}/operator",
                                            doc, now)
                        if json_lines:
                            _print_json(console, doc)
                    else:
                        state = replace(state, message=f"reply: {_text(payload)}")
                elif what == "doc":
                    received += 1
                    doc = _decode(payload)
                    if json_lines and doc is not None:
                        _print_json(console, doc)
                    state = apply_event(state, key, doc, now)
                for name in state.vehicles.keys() - asked_gains:
                    asked_gains.add(name)     # certified Gamma values, for the g key
                    session.get(f"{prefix}/{name}/gains", on_reply, timeout=5.0)
                if now >= next_check:
                    next_check = now + _CONNECTION_CHECK_S
                    state = _check_connection(state, session, cfg, json_lines)
                state = replace(state, dropped=dropped[0])
                if state is not old and on_state is not None:
                    on_state(state)
                if live is not None:
                    live.update(render_table(state, now, stale_after_s=stale_after_s,
                                             interactive=interactive))
        except KeyboardInterrupt:
            pass
        finally:
            stop_keys.set()
            if terminal is not None:
                terminal.__exit__(None, None, None)
            if live is not None:
                live.stop()
            for entity in entities:
                entity.undeclare()
    return 0


def _check_connection(state: MonitorState, session: zenoh.Session, cfg: ZenohConfig,
                      json_lines: bool) -> MonitorState:
    connected = bool(session.info.peers_zid() or session.info.routers_zid())
    if connected or not cfg.connect:
        return replace(state, warning=None) if state.warning else state
    if state.warning is None:
        warning = connection_warning(session, cfg)
        if json_lines and warning:
            print(f"gcs-service monitor: warning: {warning}", file=sys.stderr)
        return replace(state, warning=warning)
    return state


def _print_json(console: Console, doc: Any) -> None:
    console.file.write(json.dumps(doc, separators=(",", ":")) + "\n")
    console.file.flush()


def _text(payload: bytes) -> str:
    return payload.decode(errors="replace")


def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except ValueError:  # UnicodeDecodeError included
        return None


# -- one request from the command line ------------------------------------------------------------

def send_command(cfg: ZenohConfig, command: Command, *, timeout_s: float = 5.0,
                 out: Any = None) -> int:
    """Send one operator request, print the answer (one JSON line); 0 if accepted, 1 if
    refused, unanswered or the session cannot be opened."""
    out = out or sys.stdout
    try:
        session = open_session(cfg)
    except (ConfigError, ZenohBusError) as exc:
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 1
    with session:
        warning = connection_warning(session, cfg)
        if warning is not None:
            print(f"gcs-service monitor: warning: {warning}", file=sys.stderr)
        # Just connected, the session may not know the service's queryable yet; a request
        # sent before it does would reach nobody. Wait for it within the same timeout.
        answers = [(r.ok, r.err) for r in get_when_served(
            session, command.selector(cfg.key_prefix), timeout_s)]
    for ok, err in answers:
        sample = ok if ok is not None else err
        doc = _decode(sample.payload.to_bytes())
        if isinstance(doc, dict):
            out.write(json.dumps(doc, separators=(",", ":")) + "\n")
            if doc.get("accepted") is True:
                return 0
            print(f"gcs-service monitor: {command.action} on {command.vehicle} refused: "
                  f"{doc.get('reason')}", file=sys.stderr)
        else:
            print(f"gcs-service monitor: {_text(sample.payload.to_bytes())}", file=sys.stderr)
        return 1
    print(f"gcs-service monitor: no answer from {command.selector(cfg.key_prefix)} within "
          f"{timeout_s:g} s (no service for that vehicle, operator control off, or not "
          "allowed by the ACL)", file=sys.stderr)
    return 1


def build_parser() -> argparse.ArgumentParser:
    """The ``gcs-service monitor`` command line."""
    from ftc_common.cli_support import HelpFormatter

    parser = argparse.ArgumentParser(
        prog="gcs-service monitor", formatter_class=HelpFormatter,
        description="Live view of FTC alarms, status, residual statistic and u_add on Zenoh; "
                    "with --set-ftc, --set-gamma or --ack, one operator request instead.",
        epilog=f"In a terminal: {KEY_HELP}.")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="TOML file whose [zenoh] table configures the session (default: "
                             "none)")
    parser.add_argument("--config", dest="legacy_config", metavar="FILE",
                        help=argparse.SUPPRESS)
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                             "default: none)")
    parser.add_argument("--mode", choices=("peer", "client"),
                        help="session mode (default: peer, or the --zenoh-config file's)")
    parser.add_argument("--vehicle", default="*", help="vehicle name (default: all)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until q or Ctrl-C)")
    parser.add_argument("--count", type=int, metavar="N", help="stop after N documents (default: no limit)")
    parser.add_argument("--json", action="store_true", help="print one JSON line per document (default: the live table)")
    parser.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                        metavar="HOST:PORT",
                        help="serve the documents to Foxglove over its WebSocket protocol "
                             "instead of the table (default when given: 127.0.0.1:8765; port "
                             "0: the OS picks; needs the [viz] extra)")
    parser.add_argument("--stale-after", type=float, default=STALE_AFTER_S, metavar="S",
                        help="show a vehicle stale after S seconds without a document")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--set-ftc", choices=("on", "off"),
                        help="turn FTC on or off for --vehicle, print the answer, exit "
                             "(default: no request, the live view)")
    action.add_argument("--set-gamma", metavar="G",
                        help="set Gamma for --vehicle (one value, or one per input: 10,10); "
                             "only values the gain set's certificate covers are accepted "
                             "(default: no request)")
    action.add_argument("--ack", nargs="?", const="", choices=("", "fault", "link"),
                        metavar="KIND", help="acknowledge the raised alarms of --vehicle "
                                             "(or only KIND: fault, link; default: no "
                                             "request)")
    return parser


def main_monitor(argv: Sequence[str] | None = None) -> int:
    """Parse ``gcs-service monitor`` arguments and run the monitor (or send one request)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    config_file = args.zenoh_config
    if args.legacy_config is not None:
        print("gcs-service monitor: --config is deprecated, use --zenoh-config "
              "(--config will be removed in the next release)", file=sys.stderr)
        config_file = config_file or args.legacy_config
    command = None
    try:
        table, source = read_zenoh_table(config_file)
        # A monitor only reaches out: it listens nowhere unless its config file says so.
        table.setdefault("listen", [])
        if args.connect:
            table["connect"] = args.connect
        if args.mode:
            table["mode"] = args.mode
        cfg = ZenohConfig.from_mapping(table, source=source)
        if args.vehicle != "*" and not _VEHICLE.fullmatch(args.vehicle):
            raise ConfigError(f"--vehicle {args.vehicle!r}: expected '*' or [A-Za-z0-9_.-]+")
        if args.stale_after <= 0:
            raise ConfigError(f"--stale-after {args.stale_after:g}: expected seconds > 0")
        command = _command_of(args)
        foxglove = None
        if args.foxglove is not None:
            from gcs_service.viz import require
            from gcs_service.viz.address import parse_address

            require("foxglove", "--foxglove")
            foxglove = parse_address(args.foxglove)
    except (OSError, tomllib.TOMLDecodeError, ConfigError) as exc:
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 2
    if command is not None:
        return send_command(cfg, command)
    if foxglove is not None:
        from ftc_common.io.endpoint import print_listening
        from gcs_service.viz.bridge import run_bridge

        return run_bridge(cfg, foxglove, vehicles=args.vehicle, duration_s=args.duration,
                          ready=lambda url: print_listening(
                              sys.stdout, (foxglove[0], int(url.rsplit(":", 1)[1])),
                              foxglove=url))
    return run_monitor(cfg, vehicles=args.vehicle, duration_s=args.duration,
                       json_lines=args.json, max_documents=args.count,
                       stale_after_s=args.stale_after)


def _command_of(args: argparse.Namespace) -> Command | None:
    if args.set_ftc is None and args.set_gamma is None and args.ack is None:
        return None
    if args.vehicle == "*":
        raise ConfigError("--set-ftc, --set-gamma and --ack need one --vehicle NAME")
    if args.set_ftc is not None:
        return Command(args.vehicle, "ftc", {"enabled": "true" if args.set_ftc == "on"
                                             else "false"})
    if args.set_gamma is not None:
        try:
            values = [float(v) for v in args.set_gamma.split(",")]
        except ValueError:
            raise ConfigError(f"--set-gamma {args.set_gamma!r}: expected numbers separated by "
                              "commas") from None
        return Command(args.vehicle, "gamma", {"value": ",".join(f"{v:g}" for v in values)})
    return Command(args.vehicle, "ack", {"kind": args.ack} if args.ack else {})
