"""The fuzz bench's generators (bench/fuzz_frames.py) make what they claim, and its gap
statistics (bench/fuzz_audit.py) count in sample intervals: seeded, no process.

A fuzz that silently stopped producing some message, or a signing block, would still report
"0 acted upon"; these checks keep the bench honest.
"""

from __future__ import annotations

import math
import random
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import fuzz_audit  # noqa: E402
import fuzz_frames as bf  # noqa: E402

from ftc_common.mavlink.codec import MavCodec  # noqa: E402


@pytest.mark.parametrize(("name", "messages"), [("vehicle", bf.VEHICLE_MESSAGES),
                                                 ("service", bf.SERVICE_MESSAGES)])
def test_every_handled_message_comes_valid_mutated_and_with_every_signing_block(
        name: str, messages: tuple[str, ...]) -> None:
    target = bf.Target(name, messages, ((254, 190), (1, 1), (200, 1)))
    real = MavCodec(system_id=255, component_id=190,
                    signing=bf.SigningConfig(key=bytes(range(32)), link_id=1))
    for _ in range(20):                          # a pool to replay, borrow from and reflect
        frame = real.encode(real.mav.heartbeat_encode(6, 8, 0, 0, 4))
        target.replay.append(frame)
        target.own.append(frame)
    gen = bf.Generator(target, random.Random(7))
    rx = MavCodec(system_id=2, component_id=2)   # no signing: every well-formed frame parses
    names: Counter[str] = Counter()
    signed = 0
    for _ in range(3000):
        for frame in rx.decode(gen.next()):
            names[frame.name] += 1
            signed += frame.raw[0] == 0xFD and bool(frame.raw[2] & 0x01)
    assert set(messages) <= set(names), set(messages) - set(names)
    assert signed > 300
    assert {c for c, _ in gen.STRUCTURE + gen.RANDOM if gen.sent[c] == 0} <= {"packed",
                                                                             "huge_random"}
    assert rx.counters.crc + rx.counters.bad_data + rx.counters.truncated > 500
    assert gen.datagrams == 3000 and gen.bytes > 3000 * 50


def test_hostile_values_fit_their_types_or_are_drawn_again() -> None:
    rng = random.Random(3)
    cls = bf._cls("SET_ACTUATOR_CONTROL_TARGET")
    values = [bf._hostile_value(rng, "float", 8) for _ in range(200)]
    assert all(len(v) == 8 for v in values)
    assert any(math.isnan(v) for vs in values for v in vs)     # NaN among them
    ints = {bf._hostile_value(rng, "uint8_t", 0) for _ in range(500)}
    assert min(ints) == 0 and max(ints) == 255
    assert len(bf.payload("SET_ACTUATOR_CONTROL_TARGET", bf.plausible(
        "SET_ACTUATOR_CONTROL_TARGET", rng, 4000))) == cls.unpacker.size


def test_gap_statistics_are_in_sample_intervals() -> None:
    import numpy as np

    t = np.concatenate([np.arange(100) * 0.004, [0.396 + 0.012], 0.408 + np.arange(1, 50) * 0.004])
    stats = fuzz_audit.gap_stats(t, {"all": (0.0, 10.0), "none": (20.0, 30.0)})
    assert stats["all"]["max"] == pytest.approx(3.0) and stats["all"]["p50"] == pytest.approx(1.0)
    assert stats["none"] == {"n": 0}


def test_sample_latency_matches_the_same_sample_in_both_tlogs() -> None:
    """Latency is the service's stamp of an ATTITUDE less the vehicle's stamp of the same one
    (by its time_boot_ms), in ms, per window of the vehicle's stamp; other frames and samples
    the service never recorded are left out."""
    codec = MavCodec(system_id=1, component_id=1)
    other = MavCodec(system_id=2, component_id=1)

    def att(ms: int, c: MavCodec = codec) -> bytes:
        return c.encode(c.mav.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    sent = [(1_000_000 + 4000 * k, att(4 * k)) for k in range(10)]
    delays_ms = [0.5, 0.5, 9.0, 0.5, 0.5, 2.0, 0.5, 0.5, 0.5, 0.5]
    got = [(t + round(d * 1000), raw) for (t, raw), d in zip(sent, delays_ms) if t != 1_012_000]
    got.append((1_020_000, att(20, other)))          # another system's: not matched
    lat = fuzz_audit.sample_latency(sent, got, {"first": (1.0, 1.0199), "rest": (1.0199, 2.0)})
    assert lat["first"]["n"] == 4 and lat["first"]["max"] == pytest.approx(9.0)   # 3 not recorded
    assert lat["rest"]["n"] == 5 and lat["rest"]["max"] == pytest.approx(2.0)
    assert lat["rest"]["p50"] == pytest.approx(0.5)


def test_a_flood_made_ahead_leaves_only_the_live_categories_for_the_send() -> None:
    """``--generate ahead``: what is made ahead is bytes, what needs the processes' latest
    frames (replays, reflections, ...) stays its category; made at once, the same seed gives
    the same categories in the same order as a flood made live."""
    def generator() -> bf.Generator:
        target = bf.Target("vehicle", bf.VEHICLE_MESSAGES, ((254, 190), (200, 1)))
        real = MavCodec(system_id=255, component_id=190,
                        signing=bf.SigningConfig(key=bytes(range(32)), link_id=1))
        for _ in range(20):
            frame = real.encode(real.mav.heartbeat_encode(6, 8, 0, 0, 4))
            target.replay.append(frame)
            target.own.append(frame)
        return bf.Generator(target, random.Random(11))

    live, ahead = generator(), generator()
    deferred: Counter[str] = Counter()
    for _ in range(2000):
        live.next()
        item = ahead.next_ahead()
        if isinstance(item, str):
            deferred[item] += 1
            assert item in bf.Generator.LIVE
            assert isinstance(ahead.make(item), bytes)
    assert ahead.sent == live.sent and ahead.datagrams == live.datagrams == 2000
    assert set(deferred) == bf.Generator.LIVE
    assert sum(deferred.values()) == sum(live.sent[c] for c in bf.Generator.LIVE)


def test_a_gap_beyond_the_target_is_laid_to_the_host_only_where_a_canary_stopped_too(
        tmp_path: Path) -> None:
    """The canary of CPU 1 stops for 84 ms around t = 5 s (that of CPU 0 keeps its 4 ms
    ticks); the vehicle leaves a 64 ms gap within that stop, and a 32 ms one at t = 7 s,
    when both canaries ran on time."""
    import bench_fuzz
    from support import HostCanary

    canary = HostCanary(tmp_path / "canary.txt", cpus=[0, 1])
    ticks = np.arange(0.0, 10.0, 0.004)
    held = ticks[(ticks < 4.978) | (ticks >= 5.058)]
    for cpu, t in ((0, ticks), (1, held)):
        canary.files[cpu].write_text("".join(f"{float(x)!r}\n" for x in t))
    sent = np.arange(1.0, 9.0, 0.004)
    sent = sent[((sent < 4.99) | (sent > 5.05)) & ((sent < 6.99) | (sent > 7.02))]
    got = bench_fuzz.host_stalls(canary, sent, {"probe": (1.0, 2.0), "flood": (2.0, 9.0)})
    assert got["canary_longest_ms"]["probe"] == pytest.approx(4.0, rel=1e-3)
    assert got["canary_longest_ms"]["flood"] == pytest.approx(84.0, rel=1e-3)
    [host, own] = got["beyond_target"]
    assert (host["phase"], host["held"], own["held"]) == ("flood", True, False)
    assert host["gap"] == pytest.approx(16.0, abs=0.01) and host["canary_ms"] == pytest.approx(64.0, abs=0.1)
    assert own["gap"] == pytest.approx(8.0, abs=0.01) and own["canary_ms"] == pytest.approx(4.0, abs=0.1)
    assert math.isnan(canary.longest_gap_s(9.5, 11.0))      # after the canaries' last tick


def test_the_canaries_run_one_on_each_cpu(tmp_path: Path) -> None:
    """Each canary is pinned to its CPU once the block starts, and has noted the clock by
    the time its process is gone."""
    import os

    from support import HostCanary

    cpus = sorted(os.sched_getaffinity(0))
    with HostCanary(tmp_path / "canary.txt") as canary:
        assert sorted(canary.files) == cpus
        assert [os.sched_getaffinity(p.pid) for p in canary._procs] == [{c} for c in cpus]
    assert all(len(t) >= 1 for t in canary.ticks().values())
