"""gcs_service.core.binding: each sysid bound to one address, time passed in."""

from __future__ import annotations

from gcs_service.core.binding import SysidBindings

A, B, C = ("10.0.0.1", 14560), ("10.0.0.2", 14560), ("10.0.0.3", 14560)


def test_first_address_binds_and_others_are_refused_and_counted() -> None:
    b = SysidBindings({}, timeout_s=0.5)
    assert b.accept(1, A, 0.0) and b.address(1) == A
    assert not b.accept(1, B, 0.1) and not b.accept(1, B, 0.2)
    assert b.accept(1, A, 0.4)                     # refreshed by its own address
    assert not b.accept(1, B, 0.8)                 # 0.4 s after A's last: still bound
    assert b.refused == {1: 3} and b.refused_total == 3 and b.sysids_at(A) == [1]


def test_a_learned_binding_is_released_by_silence_or_moved_by_proof() -> None:
    b = SysidBindings({}, timeout_s=0.5)
    b.accept(1, A, 0.0)
    assert b.accept(1, B, 0.6)                     # A silent for 0.6 s > 0.5 s
    assert b.address(1) == B and b.moves == 1
    assert b.accept(1, C, 0.7, proven=True)        # signed with the vehicle's own key
    assert b.address(1) == C and b.moves == 2
    assert b.release_stale(1.0) == [] and b.release_stale(1.3) == [1]
    assert b.address(1) is None


def test_a_pinned_sysid_never_moves() -> None:
    b = SysidBindings({1: A}, timeout_s=0.5)
    assert b.pinned(1) and not b.pinned(2)
    assert not b.accept(1, B, 0.0) and not b.accept(1, B, 1e6, proven=True)
    assert b.release_stale(1e9) == [] and b.address(1) == A
    assert b.accept(1, A, 1e9) and b.refused == {1: 2}
