"""The live loop on a bad link, in memory: the sans-I/O vehicle and ``GcsProtocol`` joined by
the project's seeded link emulator (``ftc_common.io.netem``) on a simulated clock. The tests
are ``tests/unit/test_lossy_link.py``; ``tests/integration/test_packet_loss.py`` uses the
lossless run as its reference.

The scenario below is the one ``tests/integration/test_packet_loss.py`` runs through the
processes; both modules take it from here.

The model of real time: sample k is sent at t_k = k dt; a datagram arrives ``delay +/-
jitter`` later unless the emulator drops it (the same ``Netem`` object, and so the same
draws for a seed, as the processes use, with a simulated event loop in place of asyncio's);
the vehicle judges a correction at its arrival time and holds what it accepted before t_{k+1}
over the next interval, as ``sim_vehicle/process.py`` does between ticks. Processing takes no
time here, which is what the processes approach on an idle host.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import VehicleConfig
from ftc_common.io.netem import Netem, NetemSpec
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import AlarmChanged, GcsProtocol, GcsSettings, StatusReport
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

VEHICLE = ("127.0.0.1", 14560)
DURATION_S = 12.0
FAULT = (1, 0.5, 4.0)            # delta_l, bias 0.5, onset t = 4 s (until the end)
WDOG_AT_S = 2.0                  # SIM_WDOG_MS raised from 20 ms to WDOG_MS here
WDOG_MS = 150.0
AGE_MAX_MS = 100.0
"""The oldest correction in force the lossy link alone leaves (``test_lossy_link.py`` holds
it); ``test_packet_loss.py`` takes an older one in a real-time run for the host's doing."""
LOSSY = "loss=0.1,delay=20ms,jitter=10ms"   # the --netem of both programs, less the seed
VEHICLE_SEED, SERVICE_SEED = 11, 12


def lossy(seed: int) -> NetemSpec:
    """The lossy link's emulator for one direction, as ``--netem`` parses it."""
    return NetemSpec.parse(f"{LOSSY},seed={seed}")


class SimLoop:
    """The one method of an asyncio loop that ``Netem.send`` uses, on a simulated clock."""

    def __init__(self) -> None:
        self.now = 0.0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()

    def call_later(self, delay: float, callback: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (self.now + delay, next(self._seq), callback))

    def run_until(self, t: float) -> None:
        """Run every callback due before ``t``, in time order (ties in scheduling order)."""
        while self._queue and self._queue[0][0] < t:
            when, _, callback = heapq.heappop(self._queue)
            self.now = when
            callback()
        self.now = t


@dataclass
class Run:
    t: np.ndarray
    y: np.ndarray
    u_applied: np.ndarray
    vehicle_drops: dict[str, int]
    corrections_received: int
    reordered: int
    """Corrections received whose sample time is not newer than one received before them."""
    before_wdog: dict[str, int]
    status: dict[str, Any]
    alarms: list[tuple[str, str, float]]
    netem: dict[str, int] = field(default_factory=dict)
    accepted_at_s: list[float] = field(default_factory=list)
    """The simulated time at which each correction the vehicle accepted was judged."""
    age_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per sample, the age of the correction in force the vehicle reports (controls[4];
    negative: none)."""

    def longest_gap_s(self, t0_s: float, t1_s: float) -> float:
        """The longest stretch of [t0_s, t1_s] with no accepted correction."""
        return longest_gap_s(self.accepted_at_s, t0_s, t1_s)

    def rms(self, cfg: VehicleConfig, t0: float, t1: float) -> float:
        r = reference(cfg.plant, cfg.scenario.u_ref)
        sel = (self.t >= t0) & (self.t <= t1)
        return float(np.sqrt(np.mean((r[None] - self.y[sel]) ** 2)))


def longest_gap_s(times_s: Sequence[float], t0_s: float, t1_s: float) -> float:
    """The longest stretch of [t0_s, t1_s] that none of ``times_s`` falls in (s)."""
    at = [t0_s] + [a for a in times_s if t0_s < a < t1_s] + [t1_s]
    return float(np.diff(at).max())


def run_link(cfg: VehicleConfig, gains: GainSet, spec_v: NetemSpec | None,
             spec_s: NetemSpec | None, *, fault: tuple[int, float, float] | None = FAULT,
             duration_s: float = DURATION_S, wdog: tuple[float, float] = (WDOG_AT_S, WDOG_MS),
             gamma: tuple[float, ...] | None = (10.0, 10.0), predictor: bool = True,
             enabled: bool = True, reorder_hold_s: float | None = None,
             predictor_law: str | None = None) -> Run:
    """The scenario of ``test_packet_loss.py`` on the simulated link; ``None``: lossless.

    ``fault`` None arms the configuration's ``[[scenario.faults]]`` instead of the bias;
    ``wdog`` = (t, ms): SIM_WDOG_MS is raised to ms at simulated time t (an operator's
    PARAM_SET, not lost); ``gamma`` None: the configuration's Gamma and the certified schedule;
    ``enabled`` False: the service monitors only (the run without compensation);
    ``reorder_hold_s``: the service's hold for reordered samples (None: its default);
    ``predictor_law``: the service's predictor law (None: the configuration's)."""
    loop = SimLoop()
    v = Vehicle(cfg, gains, VehicleSettings(duration_s=duration_s,
                                            scenario_faults=fault is None))
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    hold = {} if reorder_hold_s is None else {"reorder_hold_s": reorder_hold_s}
    proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), gamma=gamma,
                                                predictor=predictor, enabled=enabled,
                                                predictor_law=predictor_law, **hold),
                        codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID))
    client = MavCodec(system_id=254, component_id=190)
    net_v = Netem(spec_v) if spec_v is not None else None
    net_s = Netem(spec_s) if spec_s is not None else None
    events: list[Any] = []
    got = {"n": 0, "reordered": 0, "max": -1}
    before = {"received": 0, "stale": 0, "accepted": 0}
    wdog_raised = [False]
    accepted_at: list[float] = []

    def send(net: Netem | None, deliver: Callable[[], None]) -> None:
        if net is None:
            deliver()
        else:
            net.send(loop, deliver)  # type: ignore[arg-type]

    def to_vehicle(data: bytes) -> None:
        for frame in vcodec.decode(data):
            if frame.name == "SET_ACTUATOR_CONTROL_TARGET":
                t_us = int(frame.msg.time_usec)
                got["n"] += 1
                got["reordered"] += t_us <= got["max"]
                got["max"] = max(got["max"], t_us)
                drops = dict(v.guard.drops)
                accepted = v.guard.accepted
            now = max(v.t_s, loop.now)
            v.handle(frame, now, VEHICLE)
            if frame.name == "SET_ACTUATOR_CONTROL_TARGET" and v.guard.accepted > accepted:
                accepted_at.append(now)
            if frame.name == "SET_ACTUATOR_CONTROL_TARGET" and not wdog_raised[0]:
                before["received"] += 1
                before["stale"] += v.guard.drops["stale"] - drops["stale"]
                before["accepted"] += v.guard.accepted - accepted

    def flush_service() -> None:
        for data, _to in proto.datagrams_to_send():      # one vehicle: None is it too
            send(net_s, lambda data=data: to_vehicle(data))
        events.extend(proto.events())

    armed: set[float] = set()

    def hold_ended() -> None:
        proto.release_due(loop.now)
        flush_service()
        arm()

    def arm() -> None:
        # The adapter's timer: wake at the end of the first hold (GcsProtocol.next_deadline).
        when = proto.next_deadline()
        if when is not None and when not in armed:
            armed.add(when)
            loop.call_later(max(0.0, when - loop.now), hold_ended)

    def to_service(data: bytes) -> None:
        proto.receive_datagram(data, VEHICLE, loop.now)
        flush_service()
        arm()

    p = v.params
    if fault is not None:
        axis, value, t0 = fault
        for name, val in ((f"FLT{axis + 1}_TYPE", 1.0), (f"FLT{axis + 1}_OFFSET", value),
                          (f"FLT{axis + 1}_START", t0), (f"FLT{axis + 1}_STOP", -1.0)):
            assert p.set(name, val) is None
        result, text = v.inject_failure(mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG,
                                        axis + 1, now_s=0.0)
        assert result == mav.MAV_RESULT_ACCEPTED, text
    assert p.set("SIM_RUN", 1.0) is None
    wdog_at_s, wdog_ms = wdog

    ts, ys, us, ages = [], [], [], []
    next_tick = 0.5                   # the service's 1 Hz timer, out of phase with samples
    while True:
        t_k = v.t_s
        while next_tick <= t_k:
            loop.run_until(next_tick)
            proto.handle_timer(next_tick)
            flush_service()
            next_tick += 1.0
        loop.run_until(t_k)
        if not wdog_raised[0] and t_k >= wdog_at_s:
            # The operator's PARAM_SET, as MavClient sends it (no loss: it is not under test).
            msg = client.mav.param_set_encode(1, VEHICLE_COMPID, b"SIM_WDOG_MS", wdog_ms,
                                              mav.MAV_PARAM_TYPE_REAL32)
            [frame] = vcodec.decode(client.encode(msg))
            v.handle(frame, t_k, ("127.0.0.1", 40000))
            wdog_raised[0] = True
        ts.append(t_k)
        ys.append(v.y.copy())
        us.append(v.applied.copy())
        ages.append(v.applied_age_ms)
        data = b"".join(vcodec.encode_payloads(v.sample_payloads()))
        send(net_v, lambda data=data: to_service(data))
        if not v.stepping:
            break
        loop.run_until(t_k + v.dt_s)
        v.advance()
    end = ts[-1] + 2.0                # the link alarm of the end, on the service's timer
    while next_tick <= end:
        loop.run_until(next_tick)
        proto.handle_timer(next_tick)
        flush_service()
        next_tick += 1.0
    status = [e.document for e in events if type(e) is StatusReport][-1]
    alarms = [(e.alarm.event, e.alarm.kind, e.alarm.t_s) for e in events
              if type(e) is AlarmChanged]
    return Run(t=np.array(ts), y=np.array(ys), u_applied=np.array(us), age_ms=np.array(ages),
               vehicle_drops={k: n for k, n in v.drop_counts().items() if n},
               corrections_received=got["n"], reordered=got["reordered"], before_wdog=before,
               status=status, alarms=alarms, accepted_at_s=accepted_at,
               netem={f"{side}_{k}": getattr(n, k) for side, n in (("vehicle", net_v),
                                                                 ("service", net_s))
                      if n is not None for k in ("dropped", "delayed")})


