"""Zenoh adapter of a hot-standby group: the ownership tokens and the alarm mirror.

Keys (``<prefix>`` is ``zenoh.key_prefix``, ``<name>`` the instance's ``--name``):

* ``<prefix>/<vehicle>/gcs/candidate/<name>``: liveliness token, held by every instance of
  the group that hears the vehicle;
* ``<prefix>/<vehicle>/gcs/owner/<name>``: liveliness token, held by the instance that
  corrects it.

Invariants
----------
* Thin: it declares and undeclares tokens when told, and translates what it receives into
  calls of ``on_token(vehicle, kind, name, alive)`` and ``on_alarm(doc)``; the decisions are
  :class:`gcs_service.core.ownership.StandbyGroup`'s and the service's. The callbacks run on
  Zenoh's threads; the service hands them to its event loop.
* A token vanishes when its session ends: at once when the process dies (its TCP links are
  closed by the kernel), after the Zenoh lease when it is silent but alive (stopped, hung or cut
  off). Nothing here polls.
* Received alarm documents that are not valid JSON objects with a vehicle and an integer
  ``seq`` are ignored, with a counter.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from typing import Any, Self

import zenoh

from gcs_service.bus.zenoh_bus import ZenohBus
from gcs_service.core.ownership import CANDIDATE, OWNER

__all__ = ["StandbyLink"]

log = logging.getLogger(__name__)

_KINDS = (CANDIDATE, OWNER)

TokenHandler = Callable[[str, str, str, bool], None]
AlarmHandler = Callable[[dict[str, Any]], None]


class StandbyLink:
    """The group's tokens and alarm mirror on an open :class:`ZenohBus`'s session.

    Parameters
    ----------
    bus : the open bus (its session, prefix and instance name are used).
    on_token : ``on_token(vehicle, kind, name, alive)`` for every token seen appearing or
        vanishing, the current ones included (liveliness history).
    on_alarm : ``on_alarm(doc)`` for every alarm document on ``<prefix>/*/alarm``, this
        instance's own included (the service tells them apart by ``seq``).
    """

    def __init__(
        self, bus: ZenohBus, on_token: TokenHandler, on_alarm: AlarmHandler
    ) -> None:
        self.bus = bus
        self.name = bus.service_name
        self._prefix = bus.key_prefix
        self._on_token = on_token
        self._on_alarm = on_alarm
        self._lock = threading.Lock()
        self._candidates: dict[str, Any] = {}
        self._owners: dict[str, Any] = {}
        self._subs: list[Any] = []
        self.ignored = 0
        """Received tokens or alarm documents that could not be read."""

    def __enter__(self) -> Self:
        s = self.bus.session
        p = self._prefix
        self._subs = [
            s.declare_subscriber(f"{p}/*/alarm", self._alarm),
            s.liveliness().declare_subscriber(
                f"{p}/*/gcs/*/*", self._token, history=True
            ),
        ]
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the subscribers and every token held (idempotent)."""
        subs, self._subs = self._subs, []
        for sub in reversed(subs):
            sub.undeclare()
        with self._lock:
            tokens = [*self._owners.values(), *self._candidates.values()]
            self._owners, self._candidates = {}, {}
        for token in tokens:
            token.undeclare()

    def _key(self, vehicle: str, kind: str) -> str:
        return f"{self._prefix}/{vehicle}/gcs/{kind}/{self.name}"

    def declare_candidate(self, vehicle: str) -> None:
        with self._lock:
            if vehicle not in self._candidates:
                self._candidates[vehicle] = self.bus.session.liveliness().declare_token(
                    self._key(vehicle, "candidate")
                )

    def declare_owner(self, vehicle: str) -> None:
        with self._lock:
            if vehicle not in self._owners:
                self._owners[vehicle] = self.bus.session.liveliness().declare_token(
                    self._key(vehicle, "owner")
                )

    def undeclare_owner(self, vehicle: str) -> None:
        with self._lock:
            token = self._owners.pop(vehicle, None)
        if token is not None:
            token.undeclare()

    # -- callbacks (zenoh's threads: never raise) -------------------------------------------------

    def _token(self, sample: zenoh.Sample) -> None:
        try:
            chunks = str(sample.key_expr).split("/")
            depth = len(self._prefix.split("/"))
            if len(chunks) != depth + 4 or chunks[depth + 2] not in _KINDS:
                self.ignored += 1
                return
            vehicle, kind, name = chunks[depth], chunks[depth + 2], chunks[depth + 3]
            self._on_token(vehicle, kind, name, sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # an exception must not escape into zenoh's thread
            log.exception("standby token %s", sample.key_expr)

    def _alarm(self, sample: zenoh.Sample) -> None:
        try:
            doc = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.ignored += 1
            return
        seq = doc.get("seq") if isinstance(doc, dict) else None
        if (
            not isinstance(seq, int)
            or isinstance(seq, bool)
            or not isinstance(doc.get("vehicle"), str)
        ):
            self.ignored += 1
            return
        try:
            self._on_alarm(doc)
        except Exception:  # likewise
            log.exception("standby alarm mirror %s", sample.key_expr)
