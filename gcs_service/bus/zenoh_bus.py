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
- A session that cannot be opened is one :class:`ZenohBusError` line naming the endpoints and
  the cause (nothing listens there, or it answered and refused the session), without zenoh's
  Rust source locations.
- Operator control (``<prefix>/<vehicle>/control/{ftc,gamma,ack}``) is translated here into a
  :class:`ControlRequest` and nothing more: the service decides. Every request with a concrete
  vehicle is answered (``ftc.operator/1``: a reply when accepted, an error reply when refused),
  appended to the alarm log and published on ``<prefix>/<vehicle>/operator``, in that order.
  The ACL decides who may send them: each action has its own key.
"""

from __future__ import annotations

import json
import logging
import math
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ftc_common.errors import ConfigError, FtcError
from gcs_service.bus import documents
from gcs_service.bus.alarm_log import AlarmLog, alarms_only
from gcs_service.bus.alarm_log import open_alarms as _open_alarms
from gcs_service.bus.zenoh_config import ZenohConfig, zenoh_text

__all__ = ["ControlRequest", "StreamChannels", "ZenohBus", "ZenohBusError", "ZenohConfig",
           "connection_warning", "get_when_served", "open_session", "query_alarm_history",
           "session_locators", "wait_for_queryable"]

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
SAMPLE_KEYS = ("output", "error", "u_applied", "fault")
"""The keys of :meth:`ZenohBus.publish_sample` and :meth:`ZenohBus.publish_fault`."""


class ZenohBusError(FtcError, ConnectionError):
    """A Zenoh session that cannot be opened (router unreachable, credentials refused)."""


# -- opening a session, and saying why it failed ------------------------------------------------

_PROBED = ("tcp", "tls", "ws")          # transports over TCP: a plain connect tells "reachable"
_PROBE_TIMEOUT_S = 1.0


def probe_endpoint(endpoint: str, timeout_s: float = _PROBE_TIMEOUT_S) -> str | None:
    """Why ``endpoint`` cannot be reached, or None when something accepts a TCP connection
    there (or when its transport cannot be probed this way)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in _PROBED:
        return None
    address = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, port_text = address.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        return f"no port in {endpoint!r}"
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except ConnectionRefusedError:
        return "connection refused (nothing listens there)"
    except TimeoutError:
        return f"no answer within {timeout_s:g} s"
    except socket.gaierror as exc:
        return f"unknown host {host!r} ({exc.strerror})"
    except OSError as exc:
        return exc.strerror or type(exc).__name__


def _credentials(cfg: ZenohConfig) -> str:
    parts = []
    if cfg.user is not None:
        parts.append(f"the user and password (zenoh.user = {cfg.user!r}, zenoh.password_file)")
    if cfg.tls_cert is not None or cfg.tls_root_ca is not None:
        parts.append("the TLS certificates (zenoh.tls_*)")
    if not parts:
        return "it may require a user and password or TLS, or not be a Zenoh node"
    return "check " + " and ".join(parts)


def explain_open_failure(cfg: ZenohConfig, exc: BaseException) -> str:
    """One line: which endpoints, and why the session could not be opened."""
    head = f"cannot open zenoh session (mode {cfg.mode})"
    if cfg.connect:
        causes = {e: probe_endpoint(e) for e in cfg.connect}
        down = [f"{e}: {c}" for e, c in causes.items() if c is not None]
        reached = [e for e, c in causes.items() if c is None and e.split("/", 1)[0] in _PROBED]
        if len(down) == len(causes):
            return f"{head}: unreachable: {'; '.join(down)}"
        if reached:
            return (f"{head}: {', '.join(reached)} answered but refused the session; "
                    f"{_credentials(cfg)}")
    where = ", ".join(cfg.connect) if cfg.connect else "listen " + ", ".join(cfg.listen)
    return f"{head} ({where}): {zenoh_text(exc)}"


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """``zenoh.open`` for ``cfg``; :class:`ZenohBusError` saying where and why on failure."""
    zcfg = cfg.to_zenoh_config()
    try:
        return zenoh.open(zcfg)
    except zenoh.ZError as exc:  # unreachable router, refused credentials or certificate
        raise ZenohBusError(explain_open_failure(cfg, exc)) from None


def connection_warning(session: zenoh.Session, cfg: ZenohConfig) -> str | None:
    """A one-line warning when ``cfg.connect`` names endpoints and none is connected (a peer
    opens even so, and keeps trying); None when connected or nothing to connect to."""
    if not cfg.connect or session.info.peers_zid() or session.info.routers_zid():
        return None
    causes = [f"{e}: {probe_endpoint(e) or 'reached, no session'}" for e in cfg.connect]
    return f"not connected to {'; '.join(causes)} (zenoh keeps trying)"


# -- operator control ---------------------------------------------------------------------------

CONTROL_ACTIONS = ("ftc", "gamma", "ack")
_CONTROL_PARAMS = {"ftc": ("enabled",), "gamma": ("value",), "ack": ("kind",)}
_TRUE, _FALSE = ("true", "on", "1"), ("false", "off", "0")


@dataclass(frozen=True, slots=True)
class ControlRequest:
    """One operator request, from a query on ``<prefix>/<vehicle>/control/<action>``.

    ``action`` "ftc" carries ``enabled``, "gamma" carries ``gamma`` (one value for every input,
    or one per input), "ack" carries ``kind`` ("fault", "link", or None: every raised alarm).
    Answer it once with :meth:`ZenohBus.answer_control`, from any thread.
    """

    vehicle: str
    action: str
    parameters: dict[str, str]
    """The selector's parameters as received, for the record."""
    enabled: bool | None = None
    gamma: tuple[float, ...] | None = None
    kind: str | None = None
    query: Any = field(default=None, repr=False, compare=False)


ControlHandler = Callable[[ControlRequest], None]


def parse_control(vehicle: str, action: str, parameters: Mapping[str, str]) -> ControlRequest:
    """Translate a control query's selector; ValueError (one line) if it cannot be read."""
    params = dict(parameters)
    unknown = sorted(set(params) - set(_CONTROL_PARAMS[action]))
    if unknown:
        raise ValueError(f"control/{action}: unknown parameter {unknown[0]!r}, expected "
                         f"{' or '.join(_CONTROL_PARAMS[action])}")
    if action == "ftc":
        text = params.get("enabled", "").strip().lower()
        if text not in _TRUE + _FALSE:
            raise ValueError(f"control/ftc: enabled must be true or false, got {text!r}")
        return ControlRequest(vehicle, action, params, enabled=text in _TRUE)
    if action == "gamma":
        text = params.get("value", "")
        try:
            gamma = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"control/gamma: value must be numbers separated by commas, "
                             f"got {text!r}") from None
        return ControlRequest(vehicle, action, params, gamma=gamma)
    return ControlRequest(vehicle, action, params, kind=params.get("kind") or None)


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


def _wait_matched(entity: Any, timeout_s: float) -> bool:
    """Block until a publisher's or querier's matching status is true, or ``timeout_s`` (s)."""
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda st: matched.set() if st.matching else None)
    try:
        status = entity.matching_status  # a MatchingStatus in 1.10.2; the stub says bool
        return bool(getattr(status, "matching", status)) or matched.wait(timeout_s)
    finally:
        listener.undeclare()


def wait_for_queryable(session: zenoh.Session, selector: str, timeout_s: float) -> bool:
    """Block until ``session`` knows a queryable on ``selector``'s key expression (its own, or
    one a router announced; parameters after ``?`` are ignored), or ``timeout_s`` (s); True if
    it does.

    A session that has just connected, or whose router has just come back, learns of the
    queryables beyond its router only after the transport is up: a ``get`` sent in that window
    reaches nobody and ends with no reply. A querier's matching status says when it would not.
    """
    querier = session.declare_querier(selector.split("?", 1)[0])
    try:
        return _wait_matched(querier, timeout_s)
    finally:
        querier.undeclare()


def get_when_served(session: zenoh.Session, selector: str, timeout_s: float,
                    **options: Any) -> list[Any]:
    """The replies to ``selector``, asked once a queryable for it is known
    (:func:`wait_for_queryable`), the wait and the query within ``timeout_s`` together;
    ``options`` go to ``Session.get``."""
    deadline = time.monotonic() + timeout_s
    wait_for_queryable(session, selector, timeout_s)
    return list(session.get(selector, timeout=max(0.1, deadline - time.monotonic()), **options))


def query_alarm_history(session: zenoh.Session, selector: str, timeout_s: float
                        ) -> list[list[dict[str, Any]]]:
    """Ask every history queryable on ``selector`` (``<prefix>/<vehicle or *>/alarm/history``,
    with ``?since_seq=N`` if wanted); one list of alarm documents per well-formed reply.

    Waits first (within ``timeout_s``) until a queryable is known, then asks with no
    consolidation: every instance of a group answers on the same key, and Zenoh's default
    would keep only one of their replies. A reply that is an error or not an
    ``ftc.alarm_history/1`` document is left out."""
    out: list[list[dict[str, Any]]] = []
    for reply in get_when_served(session, selector, timeout_s,
                                 consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        try:
            alarms = json.loads(reply.ok.payload.to_bytes()).get("alarms", [])
        except (ValueError, AttributeError):
            continue
        if isinstance(alarms, list):
            out.append([a for a in alarms if isinstance(a, dict)])
    return out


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
    operator: zenoh.Publisher
    u_head: str  # the constant start of every u_add document, built once
    r_head: str
    seq: int = 0
    u_count: int = 0
    r_count: int = 0
    last_t_s: float | None = None
    samples: dict[str, zenoh.Publisher] = field(default_factory=dict)
    """output, error, u_applied and fault (gcs_service.bus.documents)."""
    s_count: int = 0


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
        Durable log every alarm and operator action is written to before it is put on Zenoh.
    control_handler : callable, optional
        ``control_handler(request)``, called on a Zenoh thread for every operator request
        (:class:`ControlRequest`); it must answer with :meth:`answer_control`, at once or
        later from another thread. None: no control queryable is declared.
    vehicles : iterable of str
        Vehicles to declare at open; others are declared on their first publication.
    u_add_channels, residual_channels : StreamChannels
        Names and units of the published vectors.
    """

    def __init__(self, cfg: ZenohConfig, *, service_name: str = "gcs",
                 gains_provider: GainsProvider | None = None, alarm_log: AlarmLog | None = None,
                 vehicles: Iterable[str] = (), u_add_channels: StreamChannels = U_ADD_CHANNELS,
                 residual_channels: StreamChannels = RESIDUAL_CHANNELS,
                 control_handler: ControlHandler | None = None) -> None:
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
        self._control_handler = control_handler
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
        session = open_session(self._cfg)
        self._session = session
        p = self._prefix
        try:
            self._entities = [
                session.liveliness().declare_token(f"{p}/service/{self._service_name}"),
                session.declare_queryable(f"{p}/*/gains", self._on_gains_query),
                session.declare_queryable(f"{p}/*/alarm/history", self._on_history_query),
            ]
            if self._control_handler is not None:
                self._entities.append(session.declare_queryable(f"{p}/*/control/*",
                                                                self._on_control_query))
            warning = connection_warning(session, self._cfg)
            if warning is not None:
                log.warning("zenoh: %s", warning)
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
            for pub in (v.alarm, v.u_add, v.residual, v.status, v.operator, *v.samples.values()):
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
                       for k in ("u_add", "residual", "status", "operator")}
            u_head = self._stream_head("u_add", vehicle, self._u_channels, {})
            r_head = self._stream_head("residual", vehicle, self._r_channels, {"statistic": "1"})
            seq = self._alarm_log.last_seq(vehicle) if self._alarm_log is not None else 0
            entry = _Vehicle(alarm, streams["u_add"], streams["residual"], streams["status"],
                             streams["operator"], u_head, r_head, seq=seq)
            entry.samples = {k: s.declare_publisher(f"{base}/{k}", encoding=JSON,
                                                    congestion_control=zenoh.CongestionControl.DROP)
                             for k in SAMPLE_KEYS}
            self._vehicles[vehicle] = entry
            return entry

    def declare_vehicles(self, vehicles: Sequence[str]) -> None:
        """Declare the publishers of vehicles known in advance (a configured fleet) now,
        rather than at each one's first sample: a fleet whose vehicles all start within one
        interval would otherwise wait for every declaration at once."""
        for vehicle in vehicles:
            self._vehicle(vehicle)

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

    def publish_sample(self, vehicle: str, t_s: float, y: Sequence[float], r: Sequence[float],
                       u_mean: Sequence[float], u_add_applied: Sequence[float]) -> bool:
        """Publish ``ftc.output/1`` (y, r), ``ftc.error/1`` (e = r - y) and ``ftc.u_applied/1``
        of one sample, every ``decimation``-th sample; True unless decimated."""
        v = self._vehicle(vehicle)
        n, v.s_count = v.s_count, v.s_count + 1
        if n % self._cfg.decimation:
            return False
        pubs = v.samples
        pubs["output"].put(_dumps(documents.output_doc(vehicle, t_s, y, r)))
        pubs["error"].put(_dumps(documents.error_doc(vehicle, t_s, y, r)))
        pubs["u_applied"].put(_dumps(documents.u_applied_doc(vehicle, t_s, u_mean,
                                                             u_add_applied)))
        return True

    def publish_fault(self, vehicle: str, doc: Mapping[str, Any]) -> None:
        """Publish a ``ftc.fault/1`` document (every one: they come on change and at 1 Hz)."""
        self._vehicle(vehicle).samples["fault"].put(_dumps(doc))

    def publish_streams(self, vehicles: Sequence[str], t_s: Any, u_add: Any, e_y: Any,
                        statistic: Any) -> int:
        """:meth:`publish_u_add` and :meth:`publish_residual` for a batch of samples (row j is
        ``vehicles[j]``'s; arrays ``t_s`` (B,), ``u_add`` (B, m), ``e_y`` (B, p),
        ``statistic`` (B,)), at the configured decimation: only the rows published are
        converted to Python values. Returns how many rows were published."""
        dec = self._cfg.decimation
        published = 0
        for j, vehicle in enumerate(vehicles):
            v = self._vehicles.get(vehicle) or self._declare_vehicle(vehicle)
            n, r = v.u_count, v.r_count
            v.u_count, v.r_count = n + 1, r + 1
            t = float(t_s[j])
            v.last_t_s = t
            if n % dec and r % dec:
                continue
            if n % dec == 0:
                v.u_add.put(f'{v.u_head}{_num(t)},"values":{_nums(u_add[j].tolist())}}}')
            if r % dec == 0:
                v.residual.put(f'{v.r_head}{_num(t)},"values":{_nums(e_y[j].tolist())},'
                               f'"statistic":{_num(float(statistic[j]))}}}')
            published += 1
        return published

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
                        "routers": len(info.routers_zid()), "peers": len(info.peers_zid()),
                        "service": self._service_name}
        doc["units"] = {"t_s": "s", "zenoh": "1", **dict(status.get("units", {}))}
        v.status.put(_dumps(doc))
        return doc

    def open_alarms(self) -> list[dict[str, Any]]:
        """Alarms the alarm log holds as raised and not cleared (empty without a log): what a
        previous run left open when it stopped."""
        return self._alarm_log.open_alarms() if self._alarm_log is not None else []

    # -- hot standby: the owner's alarms, recorded as this instance's own -------------------------

    @property
    def service_name(self) -> str:
        return self._service_name

    @property
    def key_prefix(self) -> str:
        return self._prefix

    def alarm_seq(self, vehicle: str) -> int:
        """The last ``seq`` of ``vehicle``'s alarms, published or mirrored (0: none)."""
        entry = self._vehicles.get(vehicle)
        if entry is not None:
            return entry.seq
        return self._alarm_log.last_seq(vehicle) if self._alarm_log is not None else 0

    def mirror_alarm(self, doc: Mapping[str, Any], *, force: bool = False) -> int:
        """Record an alarm another instance published for a vehicle this one does not own, as
        if published here: it goes to the log (or the in-memory history) and the vehicle's
        ``seq`` moves to it, so that this instance's next alarm continues the numbering.

        Returns the number of alarms missing before it: 0 when it was recorded in order, -1
        when this ``seq`` is already recorded (this instance's own, or a repeat), N > 0 when N
        are missing: then nothing is recorded unless ``force`` (fetch them first,
        :meth:`fetch_history`, and mirror them in order).
        """
        v = self._vehicle(str(doc["vehicle"]))
        seq = int(doc["seq"])
        if seq <= v.seq:
            return -1
        missing = seq - v.seq - 1
        if missing and not force:
            return missing
        v.seq = seq
        t_s = doc.get("t_s")
        if isinstance(t_s, int | float) and math.isfinite(t_s):
            v.last_t_s = float(t_s)
        if self._alarm_log is not None:
            self._alarm_log.append(dict(doc))
        else:
            self._history.append(dict(doc))
        return missing

    def mirror_alarms(self, history: Iterable[Mapping[str, Any]], doc: Mapping[str, Any]
                      ) -> None:
        """Record the alarms fetched to fill a gap (:meth:`fetch_history`), in ``seq`` order,
        then ``doc`` itself even if a gap remains before it."""
        for old in sorted(history, key=lambda d: int(d.get("seq", 0))):
            if old.get("vehicle") == doc["vehicle"] and int(old.get("seq", 0)) < int(doc["seq"]):
                self.mirror_alarm(old, force=True)
        self.mirror_alarm(doc, force=True)

    def fetch_history(self, vehicle: str, since_seq: int, timeout_s: float = 2.0
                      ) -> list[dict[str, Any]]:
        """Ask the group's history queryables for ``vehicle``'s alarms after ``since_seq``
        (blocking, up to ``timeout_s``); the longest answer, oldest first.

        Every instance answers on the same key, and Zenoh's default consolidation would keep
        one of the replies, possibly this instance's own (empty) one: all are asked for."""
        selector = f"{self._prefix}/{vehicle}/alarm/history?since_seq={int(since_seq)}"
        return max(query_alarm_history(self.session, selector, timeout_s), key=len, default=[])

    def raised_alarms(self, vehicle: str) -> set[str]:
        """The kinds of ``vehicle``'s alarms raised and not cleared, as recorded here
        (published or mirrored)."""
        docs = self._alarm_log.replay(vehicle=vehicle) if self._alarm_log is not None else \
            [d for d in list(self._history) if d.get("vehicle") == vehicle]
        return {str(d.get("kind")) for d in _open_alarms(docs)}

    def drop_control(self, request: ControlRequest) -> None:
        """Finish an operator request without answering it (a standby applies it silently:
        the owner answers)."""
        if request.query is not None:
            request.query.drop()

    # -- operator control ------------------------------------------------------------------------

    def answer_control(self, request: ControlRequest, outcome: Mapping[str, Any]) -> dict[str, Any]:
        """Log, publish and answer one operator request; return the ``ftc.operator/1`` sent.

        ``outcome`` holds ``accepted`` (bool), ``reason`` (str or None), and the vehicle's state
        after it: ``ftc_enabled``, ``gamma``, ``acknowledged``, ``pending``, ``t_s``. Callable
        from any thread; the query is answered once, also when logging fails.
        """
        t_s = outcome.get("t_s")
        doc: dict[str, Any] = {
            "schema": "ftc.operator/1", "vehicle": request.vehicle,
            "t_s": t_s if isinstance(t_s, int | float) and math.isfinite(t_s) else None,
            "action": request.action, "parameters": dict(request.parameters),
            "accepted": bool(outcome.get("accepted")), "reason": outcome.get("reason"),
            "ftc_enabled": outcome.get("ftc_enabled"),
            "gamma": None if outcome.get("gamma") is None else list(outcome["gamma"]),
            "acknowledged": list(outcome.get("acknowledged", ())),
            "pending": bool(outcome.get("pending", False)),
            "units": {"t_s": "s", "gamma": "1"}}
        payload = _dumps(doc)
        try:
            if self._alarm_log is not None:
                try:
                    self._alarm_log.append(doc)
                except OSError as exc:   # still answer and publish: the action was taken
                    log.error("alarm log %s: %s", self._alarm_log.path, exc)
            log.info("operator %s on %s: %s", request.action, request.vehicle,
                     "accepted" if doc["accepted"] else f"refused: {doc['reason']}")
            self._vehicle(request.vehicle).operator.put(payload)
        finally:
            self._reply_control(request, payload, doc["accepted"])
        return doc

    def _reply_control(self, request: ControlRequest, payload: bytes, ok: bool) -> None:
        query = request.query
        if query is None:
            return
        try:
            key = f"{self._prefix}/{request.vehicle}/control/{request.action}"
            if ok:
                query.reply(key, payload, encoding=JSON)
            else:
                query.reply_err(payload, encoding=JSON)
        except Exception:  # noqa: BLE001 - the querier may be gone; the record stands
            log.warning("could not answer %s on %s", request.action, request.vehicle)
        finally:
            query.drop()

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
        return _wait_matched(getattr(self._vehicle(vehicle), kind), timeout_s)

    # -- queryables (run on zenoh's threads: never raise, always finalise the query) -------------

    def _queried_vehicles(self, query: zenoh.Query, suffix: str,
                          known: Iterable[str] = ()) -> list[str]:
        chunks = str(query.key_expr).split("/")
        with self._declare_lock:  # the publishing thread may be adding a vehicle
            names = set(self._vehicles) | set(known)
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
                # Every vehicle of the log, not only those published since this start.
                logged = self._alarm_log.vehicles() if self._alarm_log is not None else \
                    {d["vehicle"] for d in list(self._history)}
                for vehicle in self._queried_vehicles(query, "alarm/history", logged):
                    if self._alarm_log is not None:
                        alarms = alarms_only(self._alarm_log.replay(since_seq=since,
                                                                    vehicle=vehicle))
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

    def _on_control_query(self, query: zenoh.Query) -> None:
        # Not ``with query``: the answer may come later, from the service's thread.
        chunks = str(query.key_expr).split("/")
        depth = len(self._prefix.split("/"))
        vehicle, action = (chunks[depth], chunks[depth + 2]) if len(chunks) == depth + 3 \
            else ("", "")
        if not _CHUNK.fullmatch(vehicle) or vehicle in _RESERVED_VEHICLES or \
                action not in CONTROL_ACTIONS:
            try:
                query.reply_err(f"control: expected {self._prefix}/<vehicle>/control/<action> "
                                f"with one vehicle and an action of {', '.join(CONTROL_ACTIONS)}")
            finally:
                query.drop()
            return
        params = {str(k): str(v) for k, v in query.parameters}
        try:
            request = parse_control(vehicle, action, params)
        except ValueError as exc:
            self.answer_control(ControlRequest(vehicle, action, params, query=query),
                                {"accepted": False, "reason": str(exc)})
            return
        request = ControlRequest(request.vehicle, request.action, request.parameters,
                                 request.enabled, request.gamma, request.kind, query)
        try:
            assert self._control_handler is not None
            self._control_handler(request)
        except Exception as exc:  # an exception must not escape into zenoh's thread
            log.exception("control query %s failed", query.selector)
            self.answer_control(request, {"accepted": False,
                                          "reason": f"internal error: {type(exc).__name__}"})

    def _last_t_s(self, vehicle: str) -> float | None:
        entry = self._vehicles.get(vehicle)
        return entry.last_t_s if entry is not None else None


def _finite_or_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
