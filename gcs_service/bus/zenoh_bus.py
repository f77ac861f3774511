"""Zenoh adapter of the ground-station service: alarms, corrections, residuals and status out.

Invariants
----------
- One session per bus. Publishers are declared once per vehicle, on its first use; the
  per-sample path formats one JSON text and calls ``Publisher.put`` on it, nothing more.
- Every document is UTF-8 JSON sent with ``encoding=application/json`` and carries
  ``schema`` (``ftc.<kind>/1``), ``vehicle``, ``t_s`` and ``units``.
- An alarm is appended to the :class:`~gcs_service.bus.alarm_log.AlarmLog` (fsync'd) *before* it is
  put on Zenoh: ``put`` raises nothing when the router is gone, so the log and the
  ``<prefix>/<vehicle>/alarm/history`` queryable are what guarantee that no alarm is lost.
- Alarm ``seq`` grows by one per vehicle; with an AlarmLog it continues across restarts.
- The password is read from its file only while the ``zenoh.Config`` is built. It is kept in no
  attribute and written to no message or log line. ``str(zenoh.Config)`` *does* show it, so a
  built config is never logged.
- Defaults are secure: peer mode, listening on 127.0.0.1 only, multicast and gossip scouting
  off, admin space off, no credentials.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from ftc_common.errors import ConfigError, FtcError
from gcs_service.bus.alarm_log import AlarmLog
from gcs_service.bus.zenoh_config import ZenohConfig

__all__ = ["ZenohBus", "ZenohBusError", "ZenohConfig", "StreamChannels", "session_locators"]

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")  # one key-expression chunk without wildcards or '$'
_RESERVED_VEHICLES = frozenset({"service"})  # ``<prefix>/service/*`` holds liveliness tokens
_ALARM_EVENTS = ("raise", "clear")
_ALARM_KINDS = ("fault", "link")
# A fault statistic is a chi-square value (dimensionless); a link statistic is the age of the
# newest sample against the staleness timeout, both in seconds.
_ALARM_UNITS = {
    "fault": {"t_s": "s", "statistic": "1", "threshold": "1"},
    "link": {"t_s": "s", "statistic": "s", "threshold": "s"},
}
_MEMORY_HISTORY = 1024  # alarms kept for the history queryable when no AlarmLog is given


class ZenohBusError(FtcError, ConnectionError):
    """A Zenoh session that cannot be opened (router unreachable, credentials refused)."""


@dataclass(frozen=True, slots=True)
class StreamChannels:
    """Names and units of the components of a published vector (``u_add``, ``residual``)."""

    names: tuple[str, ...]
    units: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.units):
            raise ConfigError(f"stream channels {self.names}: one unit per name, got {self.units}")


# The plant's inputs are [δc, δl] and its outputs three of [Vh, Vv, q, θ]; the service passes its
# own layout when it knows the output matrix C. Unit "1": normalised, dimensionless.
U_ADD_CHANNELS = StreamChannels(("delta_c", "delta_l"), ("1", "1"))
RESIDUAL_CHANNELS = StreamChannels(("e_y0", "e_y1", "e_y2"), ("1", "1", "1"))

GainsProvider = Callable[[str], "Mapping[str, Any] | None"]


def session_locators(session: zenoh.Session, mode: str) -> list[str]:
    """Locators a session listens on, read from its own admin space (``adminspace = true``).

    zenoh-python 1.10 has no ``SessionInfo`` call for them; ``@/<zid>/<mode>`` reports the
    ports the OS picked for port-0 endpoints. Local queries bypass the ACL.
    """
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/{mode}", timeout=2.0):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_bytes())["locators"])
    return []


def _num(x: float) -> str:
    """JSON number, or null: non-finite floats are not JSON."""
    x = float(x)
    return repr(x) if math.isfinite(x) else "null"


def _nums(values: Iterable[float]) -> str:
    return "[" + ",".join(_num(v) for v in values) + "]"


def _dumps(doc: Mapping[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False,
                      default=_jsonable).encode()


def _jsonable(obj: Any) -> Any:
    """numpy arrays and scalars (gains documents) become lists and numbers."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


@dataclass(slots=True)
class _Vehicle:
    """Per-vehicle publishers and counters; only the publishing thread mutates it."""

    alarm: zenoh.Publisher
    u_add: zenoh.Publisher
    residual: zenoh.Publisher
    status: zenoh.Publisher
    u_head: str  # the constant start of every u_add document, built once
    r_head: str
    seq: int = 0
    u_count: int = 0
    r_count: int = 0
    last_t_s: float | None = None


class ZenohBus:
    """One Zenoh session publishing the service's documents.

    Parameters
    ----------
    cfg : ZenohConfig
        Session settings.
    service_name : str
        Last chunk of the liveliness token ``<prefix>/service/<service_name>``.
    gains_provider : callable, optional
        ``gains_provider(vehicle) -> dict | None``: the gains document in use, answered on
        ``<prefix>/<vehicle>/gains``. None (or ``KeyError``) means "no gains for that vehicle".
    alarm_log : AlarmLog, optional
        Durable log every alarm is written to before it is put on Zenoh.
    vehicles : iterable of str
        Vehicles to declare at open; others are declared on their first publication.
    u_add_channels, residual_channels : StreamChannels
        Names and units of the published vectors.
    """

    def __init__(self, cfg: ZenohConfig, *, service_name: str = "gcs",
                 gains_provider: GainsProvider | None = None, alarm_log: AlarmLog | None = None,
                 vehicles: Iterable[str] = (), u_add_channels: StreamChannels = U_ADD_CHANNELS,
                 residual_channels: StreamChannels = RESIDUAL_CHANNELS) -> None:
        if not _CHUNK.fullmatch(service_name):
            raise ConfigError(f"service name {service_name!r}: expected [A-Za-z0-9_.-]+")
        self._cfg = cfg
        self._prefix = cfg.key_prefix
        self._service_name = service_name
        self._gains_provider = gains_provider
        self._alarm_log = alarm_log
        self._initial_vehicles = tuple(vehicles)
        self._u_channels = u_add_channels
        self._r_channels = residual_channels
        self._vehicles: dict[str, _Vehicle] = {}
        self._declare_lock = threading.Lock()
        self._history: deque[dict[str, Any]] = deque(maxlen=_MEMORY_HISTORY)
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []  # token and queryables, undeclared in reverse order

    # -- lifecycle -------------------------------------------------------------------------------

    @classmethod
    def open(cls, cfg: ZenohConfig, **kwargs: Any) -> ZenohBus:
        """Create and open a bus; keyword arguments are those of the constructor."""
        bus = cls(cfg, **kwargs)
        bus._open()
        return bus

    def __enter__(self) -> ZenohBus:
        if self._session is None:
            self._open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _open(self) -> None:
        zcfg = self._cfg.to_zenoh_config()
        try:
            session = zenoh.open(zcfg)
        except zenoh.ZError as exc:  # unreachable router, refused credentials or certificate
            raise ZenohBusError(f"cannot open zenoh session (mode={self._cfg.mode}, "
                                f"connect={list(self._cfg.connect)}): {exc}") from None
        self._session = session
        p = self._prefix
        try:
            self._entities = [
                session.liveliness().declare_token(f"{p}/service/{self._service_name}"),
                session.declare_queryable(f"{p}/*/gains", self._on_gains_query),
                session.declare_queryable(f"{p}/*/alarm/history", self._on_history_query),
            ]
            for vehicle in self._initial_vehicles:
                self._declare_vehicle(vehicle)
        except BaseException:  # e.g. a bad vehicle name: do not leak an open session
            self.close()
            raise

    def close(self) -> None:
        """Undeclare everything and close the session; calling it again does nothing."""
        session, self._session = self._session, None
        if session is None:
            return
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities = []
        for v in self._vehicles.values():
            for pub in (v.alarm, v.u_add, v.residual, v.status):
                pub.undeclare()
        self._vehicles = {}
        session.close()

    @property
    def session(self) -> zenoh.Session:
        """The open session (raises ZenohBusError when closed)."""
        if self._session is None:
            raise ZenohBusError("zenoh bus is not open")
        return self._session

    # -- publication -----------------------------------------------------------------------------

    def _declare_vehicle(self, vehicle: str) -> _Vehicle:
        with self._declare_lock:
            found = self._vehicles.get(vehicle)
            if found is not None:
                return found
            if not _CHUNK.fullmatch(vehicle) or vehicle in _RESERVED_VEHICLES:
                raise ConfigError(f"vehicle name {vehicle!r}: expected [A-Za-z0-9_.-]+, "
                                  f"not one of {sorted(_RESERVED_VEHICLES)}")
            s, base = self.session, f"{self._prefix}/{vehicle}"
            # Alarms get their own priority queue, so a backlog of streams cannot delay or drop
            # them; DROP rather than BLOCK because a stalled subscriber must never stall the
            # control loop (the log and the history queryable cover the loss).
            alarm = s.declare_publisher(f"{base}/alarm", encoding=JSON,
                                        priority=zenoh.Priority.INTERACTIVE_HIGH,
                                        congestion_control=zenoh.CongestionControl.DROP)
            streams = {k: s.declare_publisher(f"{base}/{k}", encoding=JSON,
                                              congestion_control=zenoh.CongestionControl.DROP)
                       for k in ("u_add", "residual", "status")}
            u_head = self._stream_head("u_add", vehicle, self._u_channels, {})
            r_head = self._stream_head("residual", vehicle, self._r_channels, {"statistic": "1"})
            seq = self._alarm_log.last_seq(vehicle) if self._alarm_log is not None else 0
            entry = _Vehicle(alarm, streams["u_add"], streams["residual"], streams["status"],
                             u_head, r_head, seq=seq)
            self._vehicles[vehicle] = entry
            return entry

    @staticmethod
    def _stream_head(kind: str, vehicle: str, ch: StreamChannels, extra: dict[str, str]) -> str:
        head = {"schema": f"ftc.{kind}/1", "vehicle": vehicle, "channels": list(ch.names),
                "units": {"t_s": "s", "values": list(ch.units), **extra}}
        return json.dumps(head, separators=(",", ":"))[:-1] + ',"t_s":'

    def _vehicle(self, vehicle: str) -> _Vehicle:
        return self._vehicles.get(vehicle) or self._declare_vehicle(vehicle)

    def publish_u_add(self, vehicle: str, t_s: float, values: Sequence[float]) -> bool:
        """Publish the additive correction of sample ``t_s`` (s); True unless decimated."""
        v = self._vehicle(vehicle)
        n, v.u_count, v.last_t_s = v.u_count, v.u_count + 1, t_s
        if n % self._cfg.decimation:
            return False
        if len(values) != len(self._u_channels.names):
            raise ValueError(f"u_add: {len(values)} values for channels {self._u_channels.names}")
        v.u_add.put(f'{v.u_head}{_num(t_s)},"values":{_nums(values)}}}')
        return True

    def publish_residual(self, vehicle: str, t_s: float, values: Sequence[float],
                         statistic: float) -> bool:
        """Publish the output residual e_y and the detector statistic; True unless decimated."""
        v = self._vehicle(vehicle)
        n, v.r_count, v.last_t_s = v.r_count, v.r_count + 1, t_s
        if n % self._cfg.decimation:
            return False
        if len(values) != len(self._r_channels.names):
            raise ValueError(f"residual: {len(values)} values for {self._r_channels.names}")
        v.residual.put(f'{v.r_head}{_num(t_s)},"values":{_nums(values)},'
                       f'"statistic":{_num(statistic)}}}')
        return True

    def publish_alarm(self, vehicle: str, event: Mapping[str, Any]) -> dict[str, Any]:
        """Log durably, then publish, one alarm; return the document sent (with its ``seq``).

        ``event`` holds ``event`` ("raise" | "clear"), ``kind`` ("fault" | "link"), ``t_s`` (s),
        ``statistic``, ``threshold`` and optionally ``channels`` and further fields.
        """
        if event.get("event") not in _ALARM_EVENTS or event.get("kind") not in _ALARM_KINDS:
            raise ValueError(f"alarm: event must be one of {_ALARM_EVENTS} and kind one of "
                             f"{_ALARM_KINDS}, got {event.get('event')!r}/{event.get('kind')!r}")
        t_s = event.get("t_s")
        if not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise ValueError(f"alarm: t_s must be a finite number of seconds, got {t_s!r}")
        v = self._vehicle(vehicle)
        v.seq += 1
        v.last_t_s = float(t_s)
        doc: dict[str, Any] = {
            "schema": "ftc.alarm/1", "vehicle": vehicle, "event": event["event"],
            "kind": event["kind"], "t_s": float(t_s),
            "statistic": _finite_or_none(event.get("statistic")),
            "threshold": _finite_or_none(event.get("threshold")),
            "channels": list(event.get("channels", ())), "seq": v.seq,
            "units": dict(event.get("units", _ALARM_UNITS[event["kind"]])),
        }
        doc.update({k: val for k, val in event.items() if k not in doc})
        payload = _dumps(doc)  # fails (ValueError) before anything is logged or sent
        log_error: OSError | None = None
        if self._alarm_log is not None:
            try:
                self._alarm_log.append(doc)
            except OSError as exc:  # still publish: an unseen alarm is worse than an unlogged one
                log.error("alarm log %s: %s", self._alarm_log.path, exc)
                log_error = exc
        else:
            self._history.append(doc)
        v.alarm.put(payload)
        if log_error is not None:
            raise log_error
        return doc

    def publish_status(self, vehicle: str, status: Mapping[str, Any]) -> dict[str, Any]:
        """Publish a status document; ``status`` must hold ``t_s`` (s). Adds a ``zenoh`` block."""
        t_s = status.get("t_s")
        if not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise ValueError(f"status: t_s must be a finite number of seconds, got {t_s!r}")
        v = self._vehicle(vehicle)
        info = self.session.info
        doc: dict[str, Any] = {"schema": "ftc.status/1", "vehicle": vehicle, "t_s": float(t_s)}
        doc.update({k: val for k, val in status.items() if k not in doc and k != "units"})
        doc["zenoh"] = {"mode": self._cfg.mode, "router_connected": bool(info.routers_zid()),
                        "routers": len(info.routers_zid()), "peers": len(info.peers_zid())}
        doc["units"] = {"t_s": "s", **dict(status.get("units", {}))}
        v.status.put(_dumps(doc))
        return doc

    # -- supervision -----------------------------------------------------------------------------

    def router_connected(self) -> bool:
        """True while at least one router is connected; in client mode, False means link lost."""
        return bool(self.session.info.routers_zid())

    def local_endpoints(self) -> list[str]:
        """Endpoints this session listens on, with the ports actually bound.

        Raises ConfigError for a port-0 endpoint when the admin space is off: zenoh-python
        offers no other way to learn the port it picked.
        """
        if self._cfg.adminspace:
            return session_locators(self.session, self._cfg.mode)
        if any(e.rsplit(":", 1)[-1] == "0" for e in self._cfg.listen):
            raise ConfigError(f"{self._cfg.source}: key 'zenoh.adminspace': must be true to "
                              f"report the port picked for {list(self._cfg.listen)}; "
                              "or set an explicit port")
        return list(self._cfg.listen)

    def wait_for_subscriber(self, vehicle: str, kind: str, timeout_s: float) -> bool:
        """Block until ``<prefix>/<vehicle>/<kind>`` has a subscriber, or ``timeout_s`` (s)."""
        pub = getattr(self._vehicle(vehicle), kind)
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        try:
            # The stub says bool; 1.10.2 returns a MatchingStatus object.
            status = pub.matching_status
            return bool(getattr(status, "matching", status)) or matched.wait(timeout_s)
        finally:
            listener.undeclare()

    # -- queryables (run on zenoh's threads: never raise, always finalise the query) -------------

    def _queried_vehicles(self, query: zenoh.Query, suffix: str) -> list[str]:
        chunks = str(query.key_expr).split("/")
        with self._declare_lock:  # the publishing thread may be adding a vehicle
            names = set(self._vehicles)
        depth = len(self._prefix.split("/"))
        if len(chunks) > depth and _CHUNK.fullmatch(chunks[depth]):
            names.add(chunks[depth])  # a concrete name: answer even before its first sample
        return sorted(n for n in names if n not in _RESERVED_VEHICLES and
                      query.key_expr.intersects(f"{self._prefix}/{n}/{suffix}"))

    def _on_gains_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                for vehicle in self._queried_vehicles(query, "gains"):
                    try:
                        gains = self._gains_provider(vehicle) if self._gains_provider else None
                    except KeyError:
                        gains = None
                    if gains is None:
                        continue
                    doc = {"schema": gains.get("schema", "ftc.gains/1"), "vehicle": vehicle,
                           "t_s": gains.get("t_s", self._last_t_s(vehicle)),
                           "units": gains.get("units", {"t_s": "s"})}
                    doc.update({k: val for k, val in gains.items() if k not in doc})
                    query.reply(f"{self._prefix}/{vehicle}/gains", _dumps(doc), encoding=JSON)
            except Exception as exc:  # an exception must not escape into zenoh's thread
                log.exception("gains query %s failed", query.selector)
                query.reply_err(f"gains query failed: {type(exc).__name__}")

    def _on_history_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                raw = query.parameters.get("since_seq")
                try:
                    since = int(raw) if raw is not None else 0
                except ValueError:
                    query.reply_err(f"since_seq must be an integer, got {raw!r}")
                    return
                for vehicle in self._queried_vehicles(query, "alarm/history"):
                    if self._alarm_log is not None:
                        alarms = list(self._alarm_log.replay(since_seq=since, vehicle=vehicle))
                    else:
                        alarms = [d for d in list(self._history)
                                  if d["vehicle"] == vehicle and d["seq"] > since]
                    # One document per vehicle: replies on one key are consolidated to the last.
                    doc = {"schema": "ftc.alarm_history/1", "vehicle": vehicle,
                           "t_s": self._last_t_s(vehicle), "since_seq": since,
                           "alarms": alarms, "units": {"t_s": "s"}}
                    query.reply(f"{self._prefix}/{vehicle}/alarm/history", _dumps(doc),
                                encoding=JSON)
            except Exception as exc:
                log.exception("history query %s failed", query.selector)
                query.reply_err(f"history query failed: {type(exc).__name__}")

    def _last_t_s(self, vehicle: str) -> float | None:
        entry = self._vehicles.get(vehicle)
        return entry.last_t_s if entry is not None else None


def _finite_or_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
