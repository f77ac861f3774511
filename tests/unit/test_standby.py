"""Hot standby in lockstep, in memory: the sans-I/O vehicle, two or three ``GcsProtocol``
instances each in a :class:`~gcs_service.service.standby.HotStandby`, and a liveliness network
whose delivery the test controls (who sees whose tokens, and when).

The loop per sample k: liveliness events due are delivered; the vehicle's sample goes to every
live instance; the corrections they queue are counted per instance and handed to the vehicle,
which then advances. The clock of every instance is the sample time. No sockets, no sleeps;
seeded randomness only.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.mavlink.codec import MavCodec
from gcs_service.core.ownership import (
    CANDIDATE,
    OWNER,
    Claim,
    DeclareCandidate,
    OwnershipSettings,
    Release,
)
from gcs_service.service.mavlink_adapter import GCS_COMPID, VEHICLE_COMPID
from gcs_service.service.protocol import AlarmChanged, GcsProtocol, GcsSettings
from gcs_service.service.standby import HotStandby
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

VEHICLE = ("127.0.0.1", 14560)
NAME = "vehicle1"
DISCOVERY_S = 0.2
FAULT = (1, 0.5, 2.5)             # delta_l, bias 0.5, onset 2.5 s (until the end)


@dataclass
class Instance:
    name: str
    sysid: int
    proto: GcsProtocol
    hs: HotStandby
    alive: bool = True
    corrections: dict[int, float] = field(default_factory=dict)
    """Sample time (µs) -> the delta_l correction this instance sent for it."""


class Net:
    """Liveliness between instances: tokens, partitions and per-receiver delivery delays."""

    def __init__(self, rng: np.random.Generator | None = None, max_delay_s: float = 0.0) -> None:
        self.tokens: set[tuple[str, str, str]] = set()    # (vehicle, kind, name)
        self.instances: dict[str, Instance] = {}
        self.side: dict[str, int] = {}                     # partition side of each instance
        self.rng, self.max_delay_s = rng, max_delay_s
        self._queue: list[tuple[float, int, str, tuple[str, str, str, bool]]] = []
        self._seq = itertools.count()

    def visible(self, a: str, b: str) -> bool:
        return self.side.get(a, 0) == self.side.get(b, 0)

    def _send(self, to: str, event: tuple[str, str, str, bool], now: float) -> None:
        delay = 0.0 if self.rng is None else float(self.rng.uniform(0.0, self.max_delay_s))
        heapq.heappush(self._queue, (now + delay, next(self._seq), to, event))

    def publish(self, token: tuple[str, str, str], alive: bool, now: float) -> None:
        (self.tokens.add if alive else self.tokens.discard)(token)
        for name, inst in self.instances.items():
            if inst.alive and self.visible(name, token[2]):
                self._send(name, (*token, alive), now)

    def join(self, inst: Instance, now: float) -> None:
        """A (re)started instance: it learns every visible token (liveliness history)."""
        self.instances[inst.name] = inst
        for token in sorted(self.tokens):
            if self.visible(inst.name, token[2]):
                self._send(inst.name, (*token, True), now)

    def kill(self, name: str, now: float) -> None:
        self.instances[name].alive = False
        for token in sorted(t for t in self.tokens if t[2] == name):
            self.publish(token, False, now)

    def partition(self, sides: dict[str, int], now: float) -> None:
        """Change who sees whom; tokens across the cut vanish, those across a healed cut
        reappear, as liveliness reports them."""
        before = dict(self.side)
        self.side = dict(sides)
        for name, inst in self.instances.items():
            if not inst.alive:
                continue
            for token in sorted(self.tokens):
                was = before.get(name, 0) == before.get(token[2], 0)
                now_v = self.visible(name, token[2])
                if was != now_v:
                    self._send(name, (*token, now_v), now)

    def deliver(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, to, (vehicle, kind, name, alive) = heapq.heappop(self._queue)
            inst = self.instances[to]
            if inst.alive:
                act(self, inst, inst.hs.token(vehicle, kind, name, alive, now), now)


def act(net: Net, inst: Instance, actions: list[Any], now: float,
        stream: list[dict[str, Any]] | None = None) -> None:
    """What the service adapter does with the group's decisions."""
    for action in actions:
        if isinstance(action, DeclareCandidate):
            net.publish((action.vehicle, CANDIDATE, inst.name), True, now)
        elif isinstance(action, Claim):
            net.publish((action.vehicle, OWNER, inst.name), True, now)
            raised = raised_in(STREAM)
            for ev in inst.hs.apply(action, raised):
                STREAM.append({"by": inst.name, **ev.as_dict()})
        elif isinstance(action, Release):
            net.publish((action.vehicle, OWNER, inst.name), False, now)
            inst.hs.apply(action)


STREAM: list[dict[str, Any]] = []   # the published alarm stream of the current run


def raised_in(stream: list[dict[str, Any]]) -> set[str]:
    state: dict[str, bool] = {}
    for doc in stream:
        state[doc["kind"]] = doc["event"] == "raise"
    return {k for k, on in state.items() if on}


def new_instance(cfg: Any, gains: Any, name: str, sysid: int) -> Instance:
    proto = GcsProtocol(cfg, gains, GcsSettings(vehicles=(VEHICLE,), gamma=(10.0, 10.0),
                                                sys_id=sysid),
                        codec=MavCodec(system_id=sysid, component_id=GCS_COMPID))
    hs = HotStandby(proto, OwnershipSettings(name, discovery_s=DISCOVERY_S))
    return Instance(name, sysid, proto, hs)


@dataclass
class Run:
    per_sample: list[list[str]]       # who sent a correction for each sample
    holder: list[tuple[int, int] | None]
    applied_from: list[str | None]
    t: np.ndarray
    y: np.ndarray
    vehicle: Vehicle


def run(cfg: Any, gains: Any, net: Net, names: list[str], duration_s: float,
        script: dict[int, Any]) -> Run:
    """Step the vehicle for ``duration_s``; ``script[k](net, now)`` runs before sample k."""
    STREAM.clear()
    v = Vehicle(cfg, gains, VehicleSettings(duration_s=duration_s))
    axis, value, t0 = FAULT
    for p, val in ((f"FLT{axis + 1}_TYPE", 1.0), (f"FLT{axis + 1}_OFFSET", value),
                   (f"FLT{axis + 1}_START", t0), (f"FLT{axis + 1}_STOP", -1.0)):
        assert v.params.set(p, val) is None
    assert v.inject_failure(mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_WRONG, axis + 1,
                            now_s=0.0)[0] == mav.MAV_RESULT_ACCEPTED
    vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    by_sysid = {}
    for i, name in enumerate(names):
        inst = new_instance(cfg, gains, name, 255 - i)
        net.join(inst, 0.0)
        by_sysid[inst.sysid] = name
    per_sample, holder, applied_from, ts, ys = [], [], [], [], []
    k = 0
    while v.stepping:
        now = v.t_s
        if k in script:
            script[k](net, now)
        net.deliver(now)
        data = b"".join(vcodec.encode_payloads(v.sample_payloads()))
        senders, frames = [], []
        for inst in list(net.instances.values()):
            if not inst.alive:
                continue
            inst.proto.receive_datagram(data, VEHICLE, now)
            for ev in inst.proto.events():
                if not inst.hs.knows(NAME):
                    act(net, inst, inst.hs.meet(NAME, now), now)
                if type(ev) is AlarmChanged and inst.hs.publishes(NAME):
                    STREAM.append({"by": inst.name, **ev.alarm.as_dict()})
            sent = [f for d, _ in inst.proto.datagrams_to_send() for f in vcodec.decode(d)
                    if f.name == "SET_ACTUATOR_CONTROL_TARGET"]
            if sent:
                senders.append(inst.name)
                inst.corrections[v.t_us] = float(sent[-1].msg.controls[1])
            frames += sent
        # The ownership timers (discovery waits), as the adapter's call_later does.
        for inst in net.instances.values():
            if inst.alive:
                act(net, inst, inst.hs.tick(now), now)
        before = v.guard.accepted
        source = None
        for f in frames:
            v.handle(f, now, VEHICLE)
            if v.guard.accepted > before and source is None:
                source = by_sysid[f.sys_id]
            before = v.guard.accepted
        per_sample.append(senders)
        holder.append(v.gcs_in_control)
        applied_from.append(source)
        ts.append(now)
        ys.append(v.y.copy())
        v.advance()
        k += 1
    return Run(per_sample, holder, applied_from, np.array(ts), np.array(ys), v)


def test_kill_of_the_owner_the_standby_corrects_from_the_next_sample(cfg: Any,
                                                                     synth: Any) -> None:
    dt = cfg.rates.dt_s
    kill_k = round(4.0 / dt)
    net = Net()
    r = run(cfg, synth, net, ["gcs-a", "gcs-b"], 6.0,
            {kill_k: lambda net, now: net.kill("gcs-a", now)})
    first = next(k for k, s in enumerate(r.per_sample) if s)
    assert first * dt >= DISCOVERY_S - dt            # nobody corrects during discovery
    assert all(r.per_sample[k] == ["gcs-a"] for k in range(first, kill_k))
    # Liveliness delivered at once: the standby corrects the very sample after the kill.
    assert all(r.per_sample[k] == ["gcs-b"] for k in range(kill_k, len(r.per_sample)))
    # The vehicle switches when gcs-a's last correction goes stale (SIM_WDOG_MS), not before.
    wdog_s = r.vehicle.params["SIM_WDOG_MS"] * 1e-3
    switch = next(k for k, h in enumerate(r.holder) if h == (254, GCS_COMPID))
    last_a = r.t[kill_k - 1]
    assert r.t[switch] - last_a > wdog_s >= r.t[switch - 1] - last_a
    assert (switch - kill_k) * dt <= wdog_s                  # resumed within SIM_WDOG_MS
    assert r.vehicle.control_switches == 1
    # The fault was raised by the owner before the kill; the standby, whose detector was
    # warm and had raised it too, continues the stream without a takeover alarm.
    assert [(d["by"], d["kind"], d["event"]) for d in STREAM] == [("gcs-a", "fault", "raise")]
    # Its observer was warm: the RMS after the takeover equals a run without the kill.
    ref = run(cfg, synth, Net(), ["gcs-a", "gcs-b"], 6.0, {})
    after = r.t >= 4.0 + 0.5
    err = np.sqrt(np.mean((r.y[after] - ref.y[after]) ** 2))
    scale = np.sqrt(np.mean(ref.y[after] ** 2))
    assert err <= 0.05 * scale


def test_split_brain_impossible_with_random_deaths_restarts_and_delays(cfg: Any,
                                                                       synth: Any) -> None:
    """Three instances; seeded kills and restarts; every liveliness event delivered to each
    receiver after its own random delay below the discovery wait. In no sample do two
    instances correct the vehicle, and the vehicle is never left without a corrector for
    longer than a takeover needs while one instance is alive."""
    dt = cfg.rates.dt_s
    rng = np.random.default_rng(7)
    net = Net(rng, max_delay_s=0.5 * DISCOVERY_S)
    names = ["gcs-a", "gcs-b", "gcs-c"]
    script: dict[int, Any] = {}
    down: set[str] = set()
    sysid_of = {n: 255 - i for i, n in enumerate(names)}
    events_rng = np.random.default_rng(8)
    for k in range(round(1.0 / dt), round(11.0 / dt), round(0.7 / dt)):
        name = names[int(events_rng.integers(len(names)))]
        if name in down:
            down.discard(name)

            def restart(net: Net, now: float, name: str = name) -> None:
                inst = new_instance(cfg, synth, name, sysid_of[name])
                net.join(inst, now)
            script[k] = restart
        elif len(down) < 2:
            down.add(name)
            script[k] = lambda net, now, name=name: net.kill(name, now)
    r = run(cfg, synth, net, names, 12.0, script)
    assert max(len(s) for s in r.per_sample) == 1
    assert len({s[0] for s in r.per_sample if s}) >= 2            # ownership did move
    # Without a corrector: the discovery at start, and after a death the delivery delay.
    longest = max((len(list(g)) for empty, g in itertools.groupby(r.per_sample, key=lambda s: not s)
                   if empty), default=0)
    assert longest * dt <= DISCOVERY_S + net.max_delay_s + 2 * dt


def test_under_a_partition_the_vehicle_rule_decides(cfg: Any, synth: Any) -> None:
    dt = cfg.rates.dt_s
    cut_k, heal_k = round(3.0 / dt), round(4.5 / dt)
    net = Net()
    r = run(cfg, synth, net, ["gcs-a", "gcs-b"], 6.0, {
        cut_k: lambda net, now: net.partition({"gcs-a": 0, "gcs-b": 1}, now),
        heal_k: lambda net, now: net.partition({}, now)})
    both = [k for k, s in enumerate(r.per_sample) if len(s) == 2]
    # Each side believes it owns: both correct while cut (liveliness cannot help) ...
    assert both and min(both) == cut_k and max(both) < heal_k + 2
    # ... but the vehicle keeps taking gcs-a's alone (it never went silent), and drops the
    # others, counted; after the heal gcs-b (the higher name) releases.
    assert all(h == (255, GCS_COMPID) for h in r.holder[cut_k:])
    assert all(r.applied_from[k] == "gcs-a" for k in both)
    assert r.vehicle.drops["not_in_control"] == len(both)
    assert all(s == ["gcs-a"] for s in r.per_sample[heal_k + 2:])
