"""Hot standby, the service's side, without I/O: which vehicles a :class:`GcsProtocol` may
correct, and the alarms that make the published stream consistent when it takes one over.

    hs = HotStandby(proto, OwnershipSettings("gcs-a"))
    actions = hs.meet("vehicle1", now)            # first sample of a vehicle
    actions = hs.token("vehicle1", "owner", "gcs-b", False, now)   # liveliness
    for action in actions:
        events = hs.apply(action, raised={"fault"})   # after the adapter's token work
    hs.publishes("vehicle1")                      # publish its documents?

Invariants
----------
* Every channel steps on every sample, owned or not (the observer and the detector stay warm);
  only the correction is withheld: ``GcsProtocol.may_correct`` is this object's set of owned
  sysids.
* A standby publishes nothing for the vehicle; its alarms are the owner's, mirrored by the
  adapter (``ZenohBus.mirror_alarm``), so the ``seq`` numbering goes on without a gap.
* On a claim, :meth:`HotStandby.apply` returns the alarm events (``reason: "takeover"``) that
  bring the published state, as recorded from the owner (``raised``), to this instance's own
  channel state: a fault the owner had raised and this detector has not is cleared, and so
  on. Readers of the stream therefore end in the true state, as after a restart.
"""

from __future__ import annotations

from collections.abc import Iterable

from gcs_service.core.channel import AlarmEvent, VehicleChannel
from gcs_service.core.ownership import (
    Action,
    Claim,
    OwnershipSettings,
    Release,
    StandbyGroup,
)
from gcs_service.service.protocol import GcsProtocol

__all__ = ["HotStandby"]


class HotStandby:
    """One service instance's membership of a standby group."""

    def __init__(self, proto: GcsProtocol, settings: OwnershipSettings) -> None:
        self.proto = proto
        self.group = StandbyGroup(settings)
        self.owned_sysids: set[int] = set()
        proto.may_correct = self.owned_sysids.__contains__
        self.takeovers = 0

    @property
    def name(self) -> str:
        return self.group.settings.name

    def knows(self, vehicle: str) -> bool:
        return vehicle in self.group.vehicles

    def publishes(self, vehicle: str) -> bool:
        """Whether this instance publishes the vehicle's documents (it owns it)."""
        return self.group.owns(vehicle)

    def meet(self, vehicle: str, now: float) -> list[Action]:
        return self.group.meet(vehicle, now)

    def token(
        self, vehicle: str, kind: str, name: str, alive: bool, now: float
    ) -> list[Action]:
        return self.group.token(vehicle, kind, name, alive, now)

    def tick(self, now: float) -> list[Action]:
        return self.group.tick(now)

    def next_deadline(self) -> float | None:
        return self.group.next_deadline()

    def apply(self, action: Action, raised: Iterable[str] = ()) -> list[AlarmEvent]:
        """Start or stop correcting as ``action`` says; on a claim, the takeover alarms.

        Parameters
        ----------
        action : what :meth:`meet`, :meth:`token` or :meth:`tick` returned.
        raised : on a claim, the kinds of the vehicle's alarms raised and not cleared in the
            stream so far (what was recorded from the previous owner).
        """
        found = self._channel(action.vehicle)
        if isinstance(action, Release):
            if found is not None:
                self.owned_sysids.discard(found[0])
            return []
        if not isinstance(action, Claim):
            return []
        if found is None:  # met by name only: corrections start with its channel
            return []
        sys_id, ch = found
        self.owned_sysids.add(sys_id)
        self.takeovers += 1
        return takeover_alarms(ch, set(raised))

    def _channel(self, vehicle: str) -> tuple[int, VehicleChannel] | None:
        proto = self.proto
        for sys_id, ch in proto.channels.items():
            if proto.vehicle_name(sys_id) == vehicle:
                return sys_id, ch
        return None


def takeover_alarms(ch: VehicleChannel, raised: set[str]) -> list[AlarmEvent]:
    """The events that take the stream from ``raised`` (kinds raised so far) to the channel's
    own alarm state, each with ``reason: "takeover"``."""
    t_s = ch.last_t_s or 0.0
    out: list[AlarmEvent] = []
    for kind, mine, threshold in (
        ("fault", ch.fault_alarm, ch.threshold),
        ("link", ch.link_alarm, ch.telemetry_timeout_s),
    ):
        theirs = kind in raised
        if theirs and not mine:
            out.append(
                AlarmEvent("clear", kind, t_s, None, threshold, reason="takeover")
            )
        elif mine and not theirs:
            out.append(
                AlarmEvent("raise", kind, t_s, None, threshold, reason="takeover")
            )
    return out
