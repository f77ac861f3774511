"""The asyncio service's side of a hot-standby group: it carries out what
:class:`~gcs_service.service.standby.HotStandby` decides, with the service's bus and the
group's tokens (:class:`~gcs_service.bus.standby.StandbyLink`).

Invariants
----------
* Everything that touches the protocol, the group or the bus runs on the event loop's thread:
  liveliness events and mirrored alarms arrive on Zenoh's threads and are handed over with
  ``call_soon_threadsafe``; those that arrive before the loop runs (the liveliness history is
  delivered as soon as the subscriber is declared) are kept and run first when it starts.
* The only blocking call, the history query that fills a gap in the mirrored alarms, runs on
  a worker thread; its result is recorded back on the loop.
* A standby publishes nothing for a vehicle it does not own and answers no operator request
  for it (it applies them: they survive a takeover).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any

from gcs_service.core.ownership import (
    Action,
    Claim,
    DeclareCandidate,
    OwnershipSettings,
    Release,
)
from gcs_service.service.standby import HotStandby
from gcs_service.service.protocol import SamplesAnswered

__all__ = ["StandbyAdapter"]

log = logging.getLogger(__name__)


class StandbyAdapter:
    """Hot standby for one :class:`~gcs_service.service.app.Service`.

    Parameters
    ----------
    service : the service (its ``protocol`` and ``bus``; ``_publish_alarm``).
    settings : this instance's name and discovery wait.
    """

    def __init__(self, service: Any, settings: OwnershipSettings) -> None:
        self.service = service
        self.hs = HotStandby(service.protocol, settings)
        self.link: Any = None
        """The group's tokens and alarm mirror (``StandbyLink``), set once the bus is open."""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._early: list[tuple[Any, tuple[Any, ...]]] = []
        self._lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------------

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        """The loop runs: hand Zenoh's events to it from now on, and run those kept."""
        with self._lock:
            self._loop = loop
            early, self._early = self._early, []
        for callback, args in early:
            callback(*args)

    def detach(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        with self._lock:
            self._loop = None

    # -- the hot path ----------------------------------------------------------------------------

    def filter(self, events: list[Any]) -> list[Any]:
        """Meet new vehicles; keep the events of the vehicles this instance owns."""
        hs = self.hs
        kept = []
        for ev in events:
            if type(ev) is SamplesAnswered:    # a batch: the rows of the vehicles it owns
                for vehicle in ev.vehicles:
                    if not hs.knows(vehicle):
                        self.do(hs.meet(vehicle, time.monotonic()))
                rows = [j for j, vehicle in enumerate(ev.vehicles) if hs.publishes(vehicle)]
                if len(rows) == len(ev.vehicles):
                    kept.append(ev)
                elif rows:
                    kept.append(SamplesAnswered(
                        tuple(ev.vehicles[j] for j in rows), ev.t_s[rows], ev.u_add[rows],
                        ev.e_y[rows], ev.statistic[rows], ev.y[rows], ev.u_mean[rows],
                        ev.u_add_applied[rows]))
                continue
            vehicle = getattr(ev, "vehicle", None)
            if vehicle is None:
                continue
            if not hs.knows(vehicle):
                self.do(hs.meet(vehicle, time.monotonic()))
            if hs.publishes(vehicle):
                kept.append(ev)
        return kept

    def answers(self, vehicle: str) -> bool:
        """Whether this instance answers operator requests for ``vehicle`` (it owns it)."""
        return self.hs.publishes(vehicle)

    # -- decisions -------------------------------------------------------------------------------

    def do(self, actions: list[Action]) -> None:
        """Carry out the group's decisions: tokens, corrections on or off, takeover alarms."""
        hs, link, bus = self.hs, self.link, self.service.bus
        for action in actions:
            if isinstance(action, DeclareCandidate):
                if link is not None:
                    link.declare_candidate(action.vehicle)
                continue
            raised: set[str] = set()
            if isinstance(action, Claim):
                if bus is not None:
                    raised = bus.raised_alarms(action.vehicle)
                if link is not None:
                    link.declare_owner(action.vehicle)
                log.warning("hot standby: %s now corrects %s", hs.name, action.vehicle)
            elif isinstance(action, Release):
                if link is not None:
                    link.undeclare_owner(action.vehicle)
                log.warning("hot standby: %s released %s: %s", hs.name, action.vehicle,
                            action.reason)
            for ev in hs.apply(action, raised):
                if bus is not None:
                    self.service._publish_alarm(action.vehicle, ev.as_dict())
        self._schedule()

    def _schedule(self) -> None:
        """Tick the group when its next discovery wait ends."""
        loop = self._loop
        if loop is None:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        deadline = self.hs.next_deadline()
        if deadline is not None:
            self._timer = loop.call_later(max(0.0, deadline - time.monotonic()), self._tick)

    def _tick(self) -> None:
        self._timer = None
        self.do(self.hs.tick(time.monotonic()))

    # -- from Zenoh's threads --------------------------------------------------------------------

    def _to_loop(self, callback: Any, *args: Any) -> None:
        with self._lock:
            loop = self._loop
            if loop is None:
                self._early.append((callback, args))
                return
        loop.call_soon_threadsafe(callback, *args)

    def token(self, vehicle: str, kind: str, name: str, alive: bool) -> None:
        """A liveliness event (a Zenoh thread)."""
        self._to_loop(self.on_token, vehicle, kind, name, alive)

    def alarm(self, doc: dict[str, Any]) -> None:
        """An alarm document seen on the bus (a Zenoh thread)."""
        self._to_loop(self.on_mirror, doc)

    # -- on the loop -----------------------------------------------------------------------------

    def on_token(self, vehicle: str, kind: str, name: str, alive: bool) -> None:
        self.do(self.hs.token(vehicle, kind, name, alive, time.monotonic()))

    def on_mirror(self, doc: dict[str, Any]) -> None:
        """Record an alarm of the owner of a vehicle this instance does not own."""
        bus = self.service.bus
        if bus is None or self.hs.publishes(str(doc["vehicle"])):
            return                  # an owner's own alarms are already recorded
        try:
            missing = bus.mirror_alarm(doc)
        except OSError as exc:
            log.error("alarm log write failed: %s", exc)
            return
        loop = self._loop
        if missing > 0 and loop is not None:
            # Alarms were missed (a late start, a lost sample): fetch them from the group's
            # history on a worker thread (the loop goes on serving), then record them and
            # this one in order; what the history cannot fill stays a gap.
            vehicle = str(doc["vehicle"])
            fetch = loop.run_in_executor(None, bus.fetch_history, vehicle,
                                         bus.alarm_seq(vehicle))
            fetch.add_done_callback(lambda done: self._fill_gap(done, doc))

    def _fill_gap(self, done: Any, doc: dict[str, Any]) -> None:
        bus = self.service.bus
        if bus is None:
            return
        try:
            history = done.result()
        except Exception as exc:  # noqa: BLE001 - the query failed: record what we have
            log.warning("alarm history of %s: %s", doc.get("vehicle"), exc)
            history = []
        try:
            bus.mirror_alarms(history, doc)
        except OSError as exc:
            log.error("alarm log write failed: %s", exc)
