"""Which address each vehicle's system id is bound to, without I/O.

A system id is only a header byte: with one key shared by a fleet, any vehicle can sign a frame
claiming another's. One datagram from vehicle 2's address, claiming sysid 1 with a far-future
time, once made the service reject vehicle 1's own samples as out of order. So each sysid is
bound to one address, and samples of that sysid from anywhere else are dropped and counted.

Invariants
----------
* Pure: addresses are opaque hashable values, time is the service's local clock (s), passed in.
* A *pinned* sysid (configured with its address) is bound to that address for good.
* Any other sysid is bound to the address of its first accepted sample (the first
  authenticated one, when signing is on). The binding is released when that address has sent
  no sample of it for ``timeout_s`` (the telemetry timeout), and moves at once to the sender of
  a sample *proven* to come from that vehicle: one whose frames verified with the vehicle's own
  key (a per-vehicle key, which no other vehicle holds).
* A sample that the binding refuses changes nothing but the ``refused`` count of its sysid.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass

__all__ = ["SysidBindings"]


@dataclass(slots=True)
class _Binding:
    address: Hashable
    pinned: bool
    last_s: float


class SysidBindings:
    """The sysid -> address bindings of one ground station.

    Parameters
    ----------
    pinned : sysids bound to their configured address for good.
    timeout_s : a learned binding whose address sent no sample for this long is released.
    """

    def __init__(self, pinned: Mapping[int, Hashable], timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._bound: dict[int, _Binding] = {
            int(s): _Binding(a, True, -float("inf")) for s, a in pinned.items()}
        self.refused: dict[int, int] = {}
        """Samples dropped because they came from another address, by sysid."""
        self.moves = 0
        """Learned bindings moved by a proven sample (or rebound after a release)."""

    def address(self, sys_id: int) -> Hashable | None:
        """The address ``sys_id`` is bound to, or None."""
        b = self._bound.get(sys_id)
        return None if b is None else b.address

    def sysids_at(self, address: Hashable) -> list[int]:
        """The sysids bound to ``address``."""
        return [s for s, b in self._bound.items() if b.address == address]

    def pinned(self, sys_id: int) -> bool:
        b = self._bound.get(sys_id)
        return b is not None and b.pinned

    def accept(self, sys_id: int, address: Hashable, now_s: float, *, proven: bool = False
               ) -> bool:
        """Whether a sample of ``sys_id`` from ``address`` at ``now_s`` may be used; binds,
        refreshes or moves the binding as the module docstring says."""
        b = self._bound.get(sys_id)
        if b is None:
            self._bound[sys_id] = _Binding(address, False, now_s)
            return True
        if b.address == address:
            b.last_s = now_s
            return True
        if not b.pinned and (proven or now_s - b.last_s > self.timeout_s):
            b.address, b.last_s = address, now_s
            self.moves += 1
            return True
        self.refused[sys_id] = self.refused.get(sys_id, 0) + 1
        return False

    def release_stale(self, now_s: float) -> list[int]:
        """Release the learned bindings silent for longer than the timeout; their sysids."""
        gone = [s for s, b in self._bound.items()
                if not b.pinned and now_s - b.last_s > self.timeout_s]
        for s in gone:
            del self._bound[s]
        return gone

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())
