"""Which ground-station instance corrects which vehicle (hot standby), without I/O.

Every instance of a standby group takes part for every vehicle it hears from. It holds a
*candidate* token for the vehicle, and an *owner* token while it owns it. The tokens are
Zenoh liveliness tokens in deployment (:mod:`gcs_service.bus.standby`); here they are only
names seen alive or gone, fed in as events with the time, so that tests can drive several
instances in lockstep with the liveliness they choose.

The rule, per vehicle (``me`` is this instance's name; names order as strings):

1. An instance does nothing for ``discovery_s`` after it met the vehicle: it first learns the
   tokens already there (Zenoh delivers the current ones as soon as the sessions are joined).
2. An owner keeps the vehicle until it dies, or until it sees another owner with a lower name
   (two owners can only come from a partition, or from views that disagreed): the higher one
   releases. An owner is never pre-empted by a candidate, whatever its name: a restarted
   instance comes back as a standby, and the vehicle is not handed over for nothing.
3. With no other owner alive, the instance with the lowest name among the live candidates
   claims the vehicle; the others stay standbys. So when an owner dies, exactly one standby
   takes over, the same one in every instance's view.

Invariants
----------
* Pure: no clock, no Zenoh; time is passed in (s, any monotonic clock).
* :meth:`Ownership.owns` is true only between a :class:`Claim` and the next :class:`Release`
  that this object returned; the adapter declares and undeclares the owner token on them.
* If every instance sees the same tokens, at most one of them owns a vehicle at any time, and
  that stays true when the tokens of an instance vanish (it died): only the lowest-named live
  candidate claims. A network partition breaks the premise; then the vehicle's own rule
  (one ground station at a time, ``docs/mavlink.md``) decides which corrections fly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ftc_common.errors import ConfigError

__all__ = [
    "CANDIDATE",
    "OWNER",
    "Action",
    "Claim",
    "DeclareCandidate",
    "Ownership",
    "OwnershipSettings",
    "Release",
    "StandbyGroup",
]

CANDIDATE = "candidate"
OWNER = "owner"
_KINDS = (CANDIDATE, OWNER)


@dataclass(frozen=True, slots=True)
class OwnershipSettings:
    """How an instance takes part in a standby group."""

    name: str
    """This instance's name (``--name``): its tokens' last chunk and its tie-break rank."""
    discovery_s: float = 0.5
    """After meeting a vehicle, wait this long (s) before claiming it: time to learn the tokens
    already there. Must exceed the time liveliness takes to reach every instance."""

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("ownership: the instance needs a name")
        if not (math.isfinite(self.discovery_s) and self.discovery_s >= 0):
            raise ConfigError(
                f"ownership: discovery_s must be finite and >= 0, "
                f"got {self.discovery_s!r}"
            )


@dataclass(frozen=True, slots=True)
class DeclareCandidate:
    """Declare this instance's candidate token for ``vehicle`` (once, when it is met)."""

    vehicle: str


@dataclass(frozen=True, slots=True)
class Claim:
    """This instance now owns ``vehicle``: declare the owner token, correct it."""

    vehicle: str


@dataclass(frozen=True, slots=True)
class Release:
    """This instance no longer owns ``vehicle``: stop correcting it, undeclare the owner token."""

    vehicle: str
    reason: str


Action = DeclareCandidate | Claim | Release


@dataclass(slots=True)
class _Tokens:
    candidates: set[str] = field(default_factory=set)
    owners: set[str] = field(default_factory=set)


class Ownership:
    """One vehicle's ownership as this instance sees it."""

    def __init__(
        self, vehicle: str, settings: OwnershipSettings, tokens: _Tokens, now: float
    ) -> None:
        self.vehicle = vehicle
        self.settings = settings
        self._tokens = tokens
        self._met_at: float | None = now
        self._owner = False
        self.claims = 0
        self.releases = 0

    @property
    def owns(self) -> bool:
        return self._owner

    @property
    def discovering(self) -> bool:
        """Still inside the discovery wait (neither owner nor standby yet)."""
        return self._met_at is not None

    def decide(self, now: float) -> Claim | Release | None:
        """What this instance must do now, given the tokens it has seen."""
        me = self.settings.name
        if self._met_at is not None:
            if now - self._met_at < self.settings.discovery_s:
                return None
            self._met_at = None  # discovery is over for good
        others = {o for o in self._tokens.owners if o != me}
        if self._owner:
            lower = sorted(o for o in others if o < me)
            if lower:
                self._owner = False
                self.releases += 1
                return Release(self.vehicle, f"{lower[0]} owns it too and ranks first")
            return None
        if others:
            return None  # owned by someone else: standby
        live = self._tokens.candidates | {me}
        if min(live) == me:
            self._owner = True
            self.claims += 1
            return Claim(self.vehicle)
        return None


class StandbyGroup:
    """This instance's view of a standby group: the tokens seen, one :class:`Ownership` per
    vehicle met. Feed it liveliness events and time; act on the actions it returns.

    Tokens may be seen for vehicles not met yet (Zenoh delivers every current token at once);
    they are kept, so that a vehicle met later is judged with them.
    """

    def __init__(self, settings: OwnershipSettings) -> None:
        self.settings = settings
        self._tokens: dict[str, _Tokens] = {}
        self.vehicles: dict[str, Ownership] = {}

    def _of(self, vehicle: str) -> _Tokens:
        t = self._tokens.get(vehicle)
        if t is None:
            t = self._tokens[vehicle] = _Tokens()
        return t

    def owns(self, vehicle: str) -> bool:
        o = self.vehicles.get(vehicle)
        return o is not None and o.owns

    def owned(self) -> list[str]:
        return sorted(v for v, o in self.vehicles.items() if o.owns)

    def meet(self, vehicle: str, now: float) -> list[Action]:
        """The vehicle was heard from: take part for it (idempotent)."""
        if vehicle in self.vehicles:
            return []
        self.vehicles[vehicle] = Ownership(
            vehicle, self.settings, self._of(vehicle), now
        )
        out: list[Action] = [DeclareCandidate(vehicle)]
        out += self.tick(now)
        return out

    def token(
        self, vehicle: str, kind: str, name: str, alive: bool, now: float
    ) -> list[Action]:
        """A liveliness event: ``name``'s token of ``kind`` (candidate or owner) for
        ``vehicle`` appeared (``alive``) or vanished."""
        if kind not in _KINDS:
            raise ValueError(
                f"ownership token kind must be one of {_KINDS}, got {kind!r}"
            )
        t = self._of(vehicle)
        names = t.candidates if kind == CANDIDATE else t.owners
        if alive:
            names.add(name)
        else:
            names.discard(name)
        o = self.vehicles.get(vehicle)
        if o is None:
            return []
        action = o.decide(now)
        return [] if action is None else [action]

    def tick(self, now: float) -> list[Action]:
        """Time passed (ends discovery waits)."""
        out: list[Action] = []
        for o in self.vehicles.values():
            action = o.decide(now)
            if action is not None:
                out.append(action)
        return out

    def next_deadline(self) -> float | None:
        """The earliest time (s) a discovery wait ends, None if none is running: when the
        adapter must call :meth:`tick` next."""
        ends = [
            o._met_at + self.settings.discovery_s
            for o in self.vehicles.values()
            if o._met_at is not None
        ]
        return min(ends) if ends else None
