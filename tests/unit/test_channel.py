"""VehicleChannel and SampleAssembler without sockets (RELIABILITY.md requirement 3).

The harness :class:`Pair` runs the vehicle's plant (``ftc_common.model.closed_loop.VehicleDynamics``,
with the configured disturbance and an optional bias fault) and one ``VehicleChannel`` in
lockstep, in memory: sample k -> ``on_sample`` -> correction applied over (t_k, t_k+1]. The
service's local clock ``now_s`` is passed in explicitly, so staleness is exact.

"State" below means everything the channel carries from one sample to the next: the core's
memory ``[x^, De, y_prev, ey_prev]``, its u_add and e_y buffers and time, and the detector's
ring, sum and statistic. A rejected sample must leave all of it bit-identical.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.config import load_vehicle_config
from ftc_common.model.faults import disturbance
from ftc_common.model.gains import load_gains
from ftc_common.mavlink.codec import Frame, MavCodec
from ftc_common.model.discrete import reference
from gcs_service.core.detector import detector_for
from gcs_service.core.channel import AlarmEvent, StepOutcome, TelemetrySample, VehicleChannel
from gcs_service.core.control import ControlRefused
from gcs_service.core.ftc import FtcCore
from gcs_service.service.mavlink_adapter import (GCS_COMPID, GCS_SYSID, VEHICLE_COMPID, SampleAssembler,
                                         encode_correction)
from ftc_common.model.closed_loop import VehicleDynamics
from tolerance import assert_close, magnitude
from support import f32, telemetry_frames

ROOT = Path(__file__).resolve().parents[2]
CFG = load_vehicle_config(ROOT / "config" / "vtol.toml")
GAINS = load_gains(ROOT / "config" / "gains" / "synth.toml", CFG.plant)
DETECTOR = detector_for(CFG, GAINS)
DT = CFG.rates.dt_s
RATE = CFG.rates.telemetry_rate_hz
TIMEOUT_S = 0.5


def t_us_of(k: int) -> int:
    return int(round(k * 1_000_000 / RATE))


def new_channel(sys_id: int = 1, **kw: object) -> VehicleChannel:
    return VehicleChannel(sys_id, CFG.plant, GAINS, DETECTOR, CFG.ftc.gamma, DT,
                          CFG.ftc.u_add_limit, telemetry_timeout_s=TIMEOUT_S, **kw)


@dataclass(frozen=True)
class Bias:
    actuator: int
    value: float
    t0_s: float
    t1_s: float = np.inf


class Pair:
    """Plant under its nominal autopilot + the service's channel, stepped in lockstep."""

    def __init__(self, sys_id: int = 1, fault: Bias | None = None, channel: VehicleChannel | None = None
                 ) -> None:
        P = CFG.plant
        self.dyn = VehicleDynamics(P, GAINS.Kx, GAINS.Kr, reference(P, CFG.scenario.u_ref),
                                   CFG.rates, GAINS.autopilot, CFG.scenario.x0[None])
        self.ch = channel or new_channel(sys_id)
        self.sys_id = sys_id
        self.fault = fault
        self.k = 0
        self.u_add = np.zeros(P.m)          # what the vehicle holds over the next interval
        self.applied = np.zeros(P.m)        # u_add applied over the interval ending at t_k
        self._m, self._d = P.m, P.D.shape[1]

    @property
    def t_s(self) -> float:
        return self.k * DT

    def sample(self) -> TelemetrySample:
        return TelemetrySample(sys_id=self.sys_id, t_us=t_us_of(self.k),
                               y=self.dyn.output()[0].copy(), u_mean=self.dyn.u_mean[0].copy(),
                               u_add_applied=self.applied.copy())

    def advance(self) -> None:
        dyn, m, d = self.dyn, self._m, self._d
        tau = dyn.substep_times(self.t_s)
        fw = np.zeros((dyn.n_sub, m + d))
        if self.fault is not None:
            on = (tau >= self.fault.t0_s) & (tau < self.fault.t1_s)
            fw[on, self.fault.actuator] = self.fault.value
        fw[:, m:] = disturbance(CFG.scenario.disturbance, tau).reshape(-1, 1)
        dyn.advance(self.u_add[None], fw.reshape(1, -1), np.zeros(1))
        self.applied = self.u_add.copy()
        self.k += 1

    def deliver(self, sample: TelemetrySample | None = None, now_s: float | None = None
                ) -> StepOutcome | None:
        """Hand the current (or a given) sample to the channel; hold the correction it returns."""
        s = self.sample() if sample is None else sample
        out = self.ch.on_sample(s, self.t_s if now_s is None else now_s)
        if out is not None and out.correction is not None:
            self.u_add = np.asarray(out.correction.u_add, float)
        return out

    def run(self, until_s: float, *, deliver: bool = True) -> list[AlarmEvent]:
        """Step to ``until_s``; every sample delivered (or, with ``deliver=False``, none)."""
        events: list[AlarmEvent] = []
        while self.k < round(until_s / DT):
            if deliver:
                out = self.deliver()
                if out is not None:
                    events += out.events
            self.advance()
        return events


def state(ch: VehicleChannel) -> bytes:
    """Everything a rejected sample must not touch, as bytes."""
    core, det = ch.core, ch.detector
    parts = [core.memory, core.u_add, core.e_y, np.array([np.nan if core.t_s is None else core.t_s]),
             det._ring, det._sum, det.statistic, det.alarm, det._above, det._below,
             np.array([det._k, ch._last_t_us or -1, ch.counters.samples,
                       ch.counters.corrections, ch.counters.resets, ch.counters.gaps_bridged])]
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts)


def rejected(ch: VehicleChannel) -> dict[str, int]:
    return dict(ch.counters.rejected)


# -- link supervision ---------------------------------------------------------------------------

def test_stale_telemetry_raises_one_link_alarm_and_stops_corrections() -> None:
    pair = Pair()
    assert pair.run(1.0) == []                      # no alarm while telemetry flows
    ch = pair.ch
    last_rx = ch.last_rx_s
    corrections = ch.counters.corrections
    assert ch.on_tick(last_rx + TIMEOUT_S) == []    # exactly at the timeout: not yet stale
    events = ch.on_tick(last_rx + TIMEOUT_S + 0.01)
    assert len(events) == 1
    [ev] = events
    assert (ev.event, ev.kind) == ("raise", "link")
    assert ev.t_s == pytest.approx((pair.k - 1) * DT)           # time of the newest sample
    assert ev.statistic == pytest.approx(TIMEOUT_S + 0.01)      # its age on the local clock
    assert ev.threshold == TIMEOUT_S
    assert ch.link_alarm and not ch.link_up
    for dt in (0.5, 1.0, 5.0, 60.0):                # one alarm, not one per tick
        assert ch.on_tick(last_rx + dt + TIMEOUT_S) == []
    # Without telemetry the channel produces no correction at all (the vehicle's watchdog then
    # returns it to the nominal autopilot).
    assert ch.counters.corrections == corrections


def test_returning_telemetry_clears_the_link_alarm_and_reinitialises_the_observer() -> None:
    pair = Pair(fault=Bias(1, 0.5, 0.5))
    pair.run(3.0)
    ch = pair.ch
    assert np.abs(pair.u_add[1] + 0.5) < 0.05       # compensating (10 % of the 0.5 bias)
    resets = ch.counters.resets
    ch.on_tick(ch.last_rx_s + 1.0)
    assert ch.link_alarm
    pair.run(4.0, deliver=False)                    # 1 s without telemetry reaching the service
    s = pair.sample()
    out = pair.deliver(now_s=10.0)
    assert out is not None
    assert [(e.event, e.kind) for e in out.events] == [("clear", "link")]
    assert out.events[0].t_s == pytest.approx(4.0)
    assert not ch.link_alarm and ch.link_up
    assert ch.counters.resets == resets + 1
    # Re-initialised from the new sample: x^ is the least-squares solution of C x^ = y, De = 0,
    # hence e_y = 0 and the first correction is exactly zero, not the stale state's value.
    Cp = np.linalg.pinv(CFG.plant.C)
    assert_close(ch.core.x_hat[0], Cp @ s.y, rel=1e-12, scale=magnitude(np.abs(Cp) @ np.abs(s.y)))
    assert np.all(ch.core.delta_e == 0.0)
    assert out.u_add.tolist() == [0.0, 0.0]
    assert ch.status()["warming_up"]
    # ... and it converges again to the compensation.
    pair.run(7.0)
    assert np.abs(pair.u_add[1] + 0.5) < 0.05


def test_link_loss_during_a_fault_alarm_also_clears_the_fault_alarm() -> None:
    pair = Pair(fault=Bias(0, 0.8, 2.5))
    events = pair.run(4.0)
    assert [(e.event, e.kind) for e in events] == [("raise", "fault")]
    assert 2.5 < events[0].t_s < 2.5 + 0.2
    ev = pair.ch.on_tick(pair.ch.last_rx_s + 1.0)
    assert [(e.event, e.kind) for e in ev] == [("raise", "link"), ("clear", "fault")]
    assert not pair.ch.fault_alarm


@pytest.mark.parametrize("skipped", [6, 12, 20])
def test_a_raise_inside_a_bridged_gap_is_reported(skipped: int) -> None:
    """The fault's first detectable samples are lost: the detector crosses its threshold on
    a step that bridges the gap, and the alarm must still go out with the next sample."""
    pair = Pair(fault=Bias(0, 0.8, 2.5))
    assert pair.run(2.5) == []                      # warm-up over, no alarm
    for _ in range(skipped):                        # lost across the onset
        pair.advance()
    out = pair.deliver()
    assert out is not None and pair.ch.counters.gaps_bridged == 1
    events = list(out.events) + pair.run(4.0)
    assert [(e.event, e.kind) for e in events][:1] == [("raise", "fault")], events
    assert pair.ch.fault_alarm and bool(pair.ch.detector.alarm[0])


# -- rejected samples ---------------------------------------------------------------------------

def _bad_variants(s: TelemetrySample) -> Iterator[tuple[str, TelemetrySample]]:
    def with_(y: np.ndarray | None = None, u: np.ndarray | None = None) -> TelemetrySample:
        return TelemetrySample(s.sys_id, s.t_us, s.y.copy() if y is None else y,
                               s.u_mean.copy() if u is None else u, s.u_add_applied.copy())

    for i in range(3):
        for bad in (np.nan, np.inf, -np.inf, 2e3, -1e30):
            y = s.y.copy()
            y[i] = bad
            yield f"y[{i}]={bad}", with_(y=y)
    for i in range(2):
        for bad in (np.nan, np.inf, 5e3):
            u = s.u_mean.copy()
            u[i] = bad
            yield f"u_mean[{i}]={bad}", with_(u=u)


def test_non_finite_or_out_of_range_samples_are_rejected_without_touching_the_state() -> None:
    """Each bad sample answers the same time as the good one that follows (a corrupted copy):
    the channel that saw the bad ones ends bit-identical to one that never did."""
    ref, pair = Pair(fault=Bias(1, 0.5, 1.0)), Pair(fault=Bias(1, 0.5, 1.0))
    ref.run(1.5)
    pair.run(1.5)
    count = 0
    for _ in range(20):
        good = pair.sample()
        for label, bad in _bad_variants(good):
            before = state(pair.ch)
            assert pair.ch.on_sample(bad, pair.t_s) is None, label
            assert state(pair.ch) == before, label
            count += 1
        assert rejected(pair.ch) == {"non_finite_or_range": count, "out_of_order": 0,
                                     "time_jump": 0}
        a, b = ref.deliver(), pair.deliver()
        assert a is not None and b is not None
        assert b.u_add.tobytes() == a.u_add.tobytes()           # the next good one steps normally
        assert state(pair.ch) == state(ref.ch)
        ref.advance()
        pair.advance()
    assert pair.ch.core.memory.tobytes() == ref.ch.core.memory.tobytes()
    assert pair.ch.counters.samples == ref.ch.counters.samples


def test_rejected_first_sample_leaves_the_link_down() -> None:
    pair = Pair()
    s = pair.sample()
    bad = TelemetrySample(1, s.t_us, np.array([np.nan, 0.0, 0.0]), s.u_mean, s.u_add_applied)
    assert pair.ch.on_sample(bad, 0.0) is None
    assert not pair.ch.link_up and pair.ch.counters.samples == 0
    assert pair.ch.counters.rejected["non_finite_or_range"] == 1
    out = pair.deliver()
    assert out is not None and pair.ch.link_up and pair.ch.counters.resets == 1


def test_out_of_order_and_duplicate_sample_times_are_rejected() -> None:
    pair = Pair(fault=Bias(0, 0.3, 0.5))
    old = []
    for _ in range(round(1.0 / DT)):
        old.append(pair.sample())
        pair.deliver()
        pair.advance()
    ch = pair.ch
    before = state(ch)
    assert ch.on_sample(old[-1], 2.0) is None                # duplicate of the newest
    assert ch.on_sample(old[-2], 2.0) is None                # one interval back
    assert ch.on_sample(old[0], 2.0) is None                 # far back
    assert state(ch) == before
    assert rejected(ch) == {"non_finite_or_range": 0, "out_of_order": 3, "time_jump": 0}
    assert ch.last_rx_s == pytest.approx(old[-1].t_us * 1e-6)  # rejected samples are not "alive"
    assert pair.deliver() is not None


def at(s: TelemetrySample, t_us: int) -> TelemetrySample:
    """``s`` claiming another sample time."""
    return TelemetrySample(s.sys_id, t_us, s.y, s.u_mean, s.u_add_applied)


FAR_US = 10**12                                  # 11.6 days ahead: a forged far-future time


def test_a_far_future_sample_cannot_lock_out_the_real_stream() -> None:
    """One sample claiming a far-future time (as one forged datagram did) is held back, not
    stepped: the real stream goes on as if it had never come, bit for bit."""
    ref, pair = Pair(fault=Bias(1, 0.5, 0.5)), Pair(fault=Bias(1, 0.5, 0.5))
    ref.run(1.0)
    pair.run(1.0)
    ch = pair.ch
    before = state(ch)
    for lead in (FAR_US, 2 * FAR_US):             # two, not continuing one another
        assert ch.on_sample(at(pair.sample(), pair.sample().t_us + lead), pair.t_s) is None
    assert state(ch) == before
    assert rejected(ch) == {"non_finite_or_range": 0, "out_of_order": 0, "time_jump": 2}
    ref.run(2.0)
    pair.run(2.0)
    assert ch.counters.resets == 1 and np.array_equal(pair.u_add, ref.u_add)
    assert np.array_equal(ch.core.memory, ref.ch.core.memory)
    # Just beyond the bridged gap but within max_jump_s (0.5 s): a gap, reset at once.
    for _ in range(ch.max_gap + 5):
        pair.advance()
    assert pair.deliver() is not None and ch.counters.resets == 2


def test_a_stream_that_took_over_is_left_when_the_real_one_goes_on() -> None:
    """Three forged samples continuing one another far ahead do move the stream (as a
    restarted vehicle would); the real stream takes it back with its third sample."""
    pair = Pair()
    pair.run(1.0)
    ch = pair.ch
    s = pair.sample()
    forged = [at(s, s.t_us + FAR_US + i * 4000) for i in range(3)]
    assert ch.on_sample(forged[0], pair.t_s) is None
    assert ch.on_sample(forged[1], pair.t_s) is None
    out = ch.on_sample(forged[2], pair.t_s)
    assert out is not None and ch.counters.resets == 2
    lost = 0
    while pair.deliver() is None:                 # the real samples, one interval apart
        lost += 1
        pair.advance()
    assert lost == ch.jump_confirm - 1 == 2
    assert ch.counters.resets == 3 and ch._last_t_us == pair.sample().t_us
    assert rejected(ch) == {"non_finite_or_range": 0, "out_of_order": 2, "time_jump": 2}


def test_a_vehicle_restarted_while_the_link_is_up_is_followed_after_three_samples() -> None:
    pair = Pair()
    pair.run(2.0)
    ch = pair.ch
    restarted = Pair()                            # t back at 0, no link timeout in between
    outs = []
    for _ in range(4):
        outs.append(ch.on_sample(restarted.sample(), pair.t_s))
        restarted.advance()
    assert outs[:2] == [None, None] and outs[2] is not None and outs[3] is not None
    assert ch.counters.resets == 2 and ch.link_up


# -- gaps -----------------------------------------------------------------------------------------

def test_short_gaps_are_bridged_and_long_gaps_reset() -> None:
    ref, pair = Pair(fault=Bias(1, 0.5, 0.5)), Pair(fault=Bias(1, 0.5, 0.5))
    ref.run(3.0)
    pair.run(3.0)
    ch = pair.ch
    assert (ch.counters.resets, ch.counters.gaps_bridged) == (1, 0)
    # Lose 3 samples (4 intervals between the two delivered), five times over.
    for _ in range(5):
        for _ in range(3):
            pair.advance()
        out = pair.deliver()
        assert out is not None and out.t_s == pytest.approx(pair.t_s)
        pair.advance()
        pair.run(pair.t_s + 0.2)
    assert (ch.counters.resets, ch.counters.gaps_bridged) == (1, 5)
    ref.run(pair.t_s)
    # Bridged (y interpolated, input held), the observer stays on track: same correction as
    # the lossless loop to within 2 % of the 0.5 fault, and the same state estimate to 0.01.
    assert np.abs(pair.u_add - ref.u_add).max() < 0.01
    assert np.abs(ch.core.x_hat - ref.ch.core.x_hat).max() < 0.01
    # Exactly max_gap intervals are still bridged ...
    for _ in range(ch.max_gap - 1):
        pair.advance()
    assert pair.deliver() is not None
    assert (ch.counters.resets, ch.counters.gaps_bridged) == (1, 6)
    pair.advance()
    # ... one more interval re-initialises the observer.
    for _ in range(ch.max_gap):
        pair.advance()
    out = pair.deliver()
    assert out is not None
    assert (ch.counters.resets, ch.counters.gaps_bridged) == (2, 6)
    assert out.u_add.tolist() == [0.0, 0.0] and ch.link_up and out.events == ()


def test_out_of_range_sample_after_a_gap_leaves_the_state_untouched() -> None:
    pair = Pair()
    pair.run(1.0)
    pair.advance()
    pair.advance()                                  # two samples lost: gap of 3 intervals
    s = pair.sample()
    bad = TelemetrySample(1, s.t_us, np.array([1500.0, s.y[1], s.y[2]]), s.u_mean,
                          s.u_add_applied)
    before = state(pair.ch)
    assert pair.ch.on_sample(bad, pair.t_s) is None
    assert pair.ch.counters.rejected["non_finite_or_range"] == 1
    assert state(pair.ch) == before


def test_good_samples_after_a_rejected_gap_sample_step_normally() -> None:
    pair = Pair()
    pair.run(1.0)
    pair.advance()
    pair.advance()
    s = pair.sample()
    pair.ch.on_sample(TelemetrySample(1, s.t_us, np.array([1500.0, s.y[1], s.y[2]]), s.u_mean,
                                      s.u_add_applied), pair.t_s)
    pair.advance()
    lost = 0
    for _ in range(40):
        lost += pair.deliver() is None
        pair.advance()
    assert (lost, pair.ch.counters.resets) == (0, 1)


def test_non_finite_sample_after_a_gap_leaves_the_state_untouched() -> None:
    pair = Pair()
    pair.run(1.0)
    pair.advance()
    pair.advance()
    s = pair.sample()
    for y, u in ((np.array([np.nan, 0.0, 0.0]), s.u_mean), (s.y, np.array([0.0, np.inf]))):
        before = state(pair.ch)
        assert pair.ch.on_sample(TelemetrySample(1, s.t_us, y, u, s.u_add_applied),
                                 pair.t_s) is None
        assert state(pair.ch) == before
    assert pair.ch.counters.rejected["non_finite_or_range"] == 2
    assert pair.deliver() is not None and pair.ch.counters.gaps_bridged == 1


# -- independence of channels --------------------------------------------------------------------

def test_two_channels_fed_different_faults_keep_independent_state_and_alarms() -> None:
    a, b = Pair(sys_id=1, fault=Bias(0, 0.8, 2.5)), Pair(sys_id=2, fault=Bias(1, -0.4, 3.5, 4.5))
    solo_b = Pair(sys_id=2, fault=Bias(1, -0.4, 3.5, 4.5))
    ev_a: list[AlarmEvent] = []
    ev_b: list[AlarmEvent] = []
    while a.t_s < 9.0 - DT / 2:                       # interleaved, as one service would
        for pair, evs in ((a, ev_a), (b, ev_b)):
            out = pair.deliver()
            assert out is not None and out.correction is not None
            assert out.correction.sys_id == pair.sys_id
            evs += out.events
            pair.advance()
    solo_b.run(9.0)
    assert [(e.event, e.kind) for e in ev_a] == [("raise", "fault")]
    assert 2.5 < ev_a[0].t_s < 2.7
    assert [(e.event, e.kind) for e in ev_b] == [("raise", "fault"), ("clear", "fault")]
    # b's alarm clears once the statistic has decayed after the fault ended at 4.5 s.
    assert 3.5 < ev_b[0].t_s < 3.7 and 4.5 < ev_b[1].t_s < 9.0
    assert a.u_add[0] == pytest.approx(-0.8, abs=0.05) and abs(a.u_add[1]) < 0.05
    # Interleaving changed nothing in b: bit-identical to b alone.
    assert state(b.ch) == state(solo_b.ch)
    # Vehicle 1 goes silent while 2 keeps talking: only 1 gets a link alarm.
    b.run(9.8)
    now = b.t_s
    ev1, ev2 = a.ch.on_tick(now), b.ch.on_tick(now)
    assert [(e.event, e.kind) for e in ev1] == [("raise", "link"), ("clear", "fault")]
    assert ev2 == [] and b.ch.link_up and not a.ch.link_up


# -- operator control ---------------------------------------------------------------------------

def test_ftc_off_zeroes_corrections_at_once_and_on_again_resumes_the_same_law() -> None:
    """Off, the channel answers every sample with a zero correction while its observer and
    filter run on; on again, its corrections are those of a channel that never stopped."""
    pair = Pair(fault=Bias(1, 0.5, 0.5))
    off = new_channel()
    seen: list[tuple[StepOutcome, StepOutcome]] = []
    while pair.k < round(3.0 / DT):
        if pair.k == round(1.0 / DT):
            off.set_ftc_enabled(False)
            assert off.core.u_add.tolist() == [[0.0, 0.0]] and not off.status()["ftc_enabled"]
        if pair.k == round(2.0 / DT):
            off.set_ftc_enabled(True)
        s = pair.sample()
        a, b = pair.deliver(s), off.on_sample(s, pair.t_s)
        assert a is not None and b is not None
        seen.append((a, b))
        pair.advance()
    for k, (a, b) in enumerate(seen):
        np.testing.assert_array_equal(a.e_y, b.e_y)
        assert b.correction is not None
        if round(1.0 / DT) <= k < round(2.0 / DT):
            assert b.correction.u_add == (0.0, 0.0)
        else:
            assert b.correction.u_add == a.correction.u_add
    assert np.abs(seen[round(1.0 / DT) - 1][0].u_add[1] + 0.5) < 0.05   # it was compensating
    with pytest.raises(ControlRefused, match="expected true or false"):
        off.set_ftc_enabled("off")  # type: ignore[arg-type]


def test_set_gamma_keeps_the_state_and_steps_as_a_core_built_with_that_gamma() -> None:
    pair = Pair(fault=Bias(1, 0.5, 0.5))
    pair.run(1.0)
    ch = pair.ch
    assert ch.gamma == (10.0, 10.0)
    fresh = FtcCore(CFG.plant, GAINS, np.array([1.0, 1.0]), DT, CFG.ftc.u_add_limit)
    fresh._s[:] = ch.core._s
    fresh.t_s = ch.core.t_s
    memory = ch.core.memory.copy()
    assert ch.set_gamma(1.0) == (1.0, 1.0)
    np.testing.assert_array_equal(ch.core.memory, memory)          # the state is kept
    np.testing.assert_array_equal(ch.core._W, fresh._W)            # the law is Gamma = 1's
    s = pair.sample()
    out = pair.deliver(s)
    fresh.step(s.t_us * 1e-6, s.y, s.u_mean)
    assert out is not None
    np.testing.assert_array_equal(out.u_add, fresh.u_add[0])
    assert ch.status()["gamma"] == [1.0, 1.0]


def test_an_uncertified_gamma_is_refused_and_changes_nothing() -> None:
    pair = Pair()
    pair.run(0.5)
    ch = pair.ch
    before, W = state(ch), ch.core._W.copy()
    for bad in ((5.0, 5.0), (float("nan"), 10.0), (1.0, 10.0)):
        with pytest.raises(ControlRefused, match=r"^Gamma \["):
            ch.set_gamma(bad)
    assert state(ch) == before and np.array_equal(ch.core._W, W) and ch.gamma == (10.0, 10.0)


def test_an_acknowledgement_needs_a_raised_alarm_and_ends_with_it() -> None:
    pair = Pair(fault=Bias(0, 0.8, 2.5))
    pair.run(1.0)
    ch = pair.ch
    with pytest.raises(ControlRefused, match="no raised alarm on vehicle 1"):
        ch.acknowledge()
    assert [(e.event, e.kind) for e in pair.run(4.0)] == [("raise", "fault")]
    with pytest.raises(ControlRefused, match="no raised link alarm"):
        ch.acknowledge("link")
    with pytest.raises(ControlRefused, match="kind must be"):
        ch.acknowledge("smoke")
    assert ch.acknowledge() == ("fault",)
    assert ch.status()["acknowledged"] == ["fault"]
    events = ch.on_tick(ch.last_rx_s + 1.0)             # link lost: the fault alarm ends too
    assert [(e.event, e.kind) for e in events] == [("raise", "link"), ("clear", "fault")]
    assert ch.status()["acknowledged"] == []
    assert ch.acknowledge("link") == ("link",)


def test_a_confirmed_link_alarm_clears_with_the_first_sample() -> None:
    pair = Pair()
    pair.ch.confirm_link_alarm()
    out = pair.deliver()
    assert out is not None and [(e.event, e.kind) for e in out.events] == [("clear", "link")]


# -- SampleAssembler ------------------------------------------------------------------------------

@pytest.fixture
def codecs() -> Iterator[tuple[MavCodec, MavCodec]]:
    veh = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    gcs = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID)
    yield veh, gcs
    veh.close()
    gcs.close()


def decoded(gcs: MavCodec, raw: list[bytes]) -> list[Frame]:
    frames = gcs.decode(b"".join(raw))
    assert len(frames) == len(raw)
    return frames


Y = np.array([1.25, -0.5, 0.03])
U = np.array([0.7, 0.9])
UA = np.array([-0.1, 0.2])


def test_assembler_bounds_incomplete_samples(codecs: tuple[MavCodec, MavCodec]) -> None:
    veh, gcs = codecs
    asm = SampleAssembler()
    for k in range(40):                                # ATTITUDE only: never complete
        [att] = decoded(gcs, telemetry_frames(veh, t_us_of(k), Y, U, UA)[:1])
        assert asm.feed(att) is None
        assert len(asm._pending) <= asm.max_pending
    assert len(asm._pending) == asm.max_pending == 16
    assert asm.counters.incomplete_dropped == 40 - 16
    # The oldest were evicted: completing one of them now does not yield a sample.
    frames = decoded(gcs, telemetry_frames(veh, t_us_of(0), Y, U, UA))
    assert [asm.feed(f) for f in frames[1:]] == [None, None]
    # A complete new sample still assembles.
    out = [asm.feed(f) for f in decoded(gcs, telemetry_frames(veh, t_us_of(100), Y, U, UA))]
    assert out[:2] == [None, None] and out[2] is not None and asm.counters.samples == 1
    assert len(asm._pending) <= asm.max_pending


def test_assembler_does_not_combine_mismatched_times_or_vehicles(
        codecs: tuple[MavCodec, MavCodec]) -> None:
    veh, gcs = codecs
    other = MavCodec(system_id=2, component_id=VEHICLE_COMPID)
    asm = SampleAssembler()
    att, pos, _ = decoded(gcs, telemetry_frames(veh, t_us_of(1), Y, U, UA))
    _, _, act_later = decoded(gcs, telemetry_frames(veh, t_us_of(2), Y, U, UA))
    _, _, act_other = decoded(gcs, telemetry_frames(other, t_us_of(1), Y, U, UA))
    assert act_other.sys_id == 2
    for f in (att, pos, act_later, act_other):
        assert asm.feed(f) is None
    assert asm.counters.samples == 0 and len(asm._pending) == 3
    # The matching third part (any order of arrival) completes exactly that sample.
    _, _, act = decoded(gcs, telemetry_frames(veh, t_us_of(1), Y, U, UA))
    s = asm.feed(act)
    assert s is not None and (s.sys_id, s.t_us) == (1, t_us_of(1))
    other.close()


@pytest.mark.parametrize("field", ["pitch", "vx", "vz", "c0", "c1", "c2", "c3"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_assembler_drops_samples_with_a_non_finite_used_field(
        codecs: tuple[MavCodec, MavCodec], field: str, bad: float) -> None:
    veh, gcs = codecs
    asm = SampleAssembler()
    frames = decoded(gcs, telemetry_frames(veh, t_us_of(3), Y, U, UA, **{field: bad}))
    assert [asm.feed(f) for f in frames] == [None, None, None]
    assert (asm.counters.non_finite, asm.counters.samples) == (1, 0)
    assert len(asm._pending) == 0                      # consumed, not left pending
    good = [asm.feed(f) for f in decoded(gcs, telemetry_frames(veh, t_us_of(4), Y, U, UA))]
    assert good[2] is not None and asm.counters.samples == 1


def test_assembler_ignores_non_finite_fields_the_service_does_not_use(
        codecs: tuple[MavCodec, MavCodec]) -> None:
    """Documented: only the converted fields are checked (roll, yawspeed, controls[7] unused)."""
    veh, gcs = codecs
    asm = SampleAssembler()
    raw = telemetry_frames(veh, t_us_of(5), Y, U, UA, roll=np.nan, yawspeed=np.inf, c7=np.nan)
    s = [asm.feed(f) for f in decoded(gcs, raw)][2]
    assert s is not None and np.all(np.isfinite(s.y)) and asm.counters.non_finite == 0


def test_float32_extremes_pass_the_assembler_and_are_rejected_by_the_channel(
        codecs: tuple[MavCodec, MavCodec]) -> None:
    veh, gcs = codecs
    asm = SampleAssembler()
    s = [asm.feed(f) for f in decoded(gcs, telemetry_frames(veh, t_us_of(0), Y, U, UA,
                                                              vx=3e38, vz=3e38))][2]
    assert s is not None and s.y[0] == pytest.approx(3e38, rel=1e-6)
    ch = new_channel()
    assert ch.on_sample(s, 0.0) is None
    assert ch.counters.rejected["non_finite_or_range"] == 1 and not ch.link_up


# -- an in-memory MAVLink pair --------------------------------------------------------------------

def test_mavlink_pair_round_trip_fields_units_and_time_echo(
        codecs: tuple[MavCodec, MavCodec]) -> None:
    """Vehicle telemetry encoded per docs/mavlink.md, decoded by the service's codec, assembled,
    stepped, answered with encode_correction and decoded by the vehicle's codec; a bias of 0.5
    on delta_l from t = 1 s is compensated through the wire as it is in memory."""
    veh, gcs = codecs
    asm = SampleAssembler()
    pair = Pair(fault=Bias(1, 0.5, 1.0))
    mem = Pair(fault=Bias(1, 0.5, 1.0))              # the same loop without MAVLink
    echoed = 0
    while pair.t_s < 4.0 - DT / 2:
        s = pair.sample()
        q = float(pair.dyn.x[0, 2])
        frames = decoded(gcs, telemetry_frames(veh, s.t_us, s.y, s.u_mean, s.u_add_applied, q=q))
        assert [(f.name, f.sys_id, f.comp_id) for f in frames] == [
            ("ATTITUDE", 1, 1), ("LOCAL_POSITION_NED", 1, 1), ("ACTUATOR_CONTROL_TARGET", 1, 1)]
        att, pos, act = (f.msg for f in frames)
        assert att.time_boot_ms == pos.time_boot_ms == s.t_us // 1000
        assert act.time_usec == s.t_us
        assert att.pitchspeed == f32(q)                  # q: true state, rad/s
        got = [asm.feed(f) for f in frames]
        assert got[:2] == [None, None]
        wire = got[2]
        assert wire is not None and wire.sys_id == 1 and wire.t_us == s.t_us
        # y = [Vh, Vv, theta] in m/s, m/s (positive down, no sign change) and rad; float32 on
        # the wire, so equal to the float32 rounding of the vehicle's values.
        assert wire.y.tolist() == [f32(v) for v in s.y]
        assert wire.u_mean.tolist() == [f32(v) for v in s.u_mean]
        assert wire.u_add_applied.tolist() == [f32(v) for v in s.u_add_applied]
        out = pair.ch.on_sample(wire, pair.t_s)
        assert out is not None and out.correction is not None
        data = encode_correction(gcs, out.correction)
        [cf] = veh.decode(data)
        c = cf.msg
        assert (cf.name, cf.sys_id, cf.comp_id) == ("SET_ACTUATOR_CONTROL_TARGET", GCS_SYSID,
                                                   GCS_COMPID)
        assert (c.time_usec, c.group_mlx) == (s.t_us, 0)          # echoes the sample time
        assert (c.target_system, c.target_component) == (1, VEHICLE_COMPID)
        assert list(c.controls[:2]) == [f32(u) for u in out.correction.u_add]
        assert list(c.controls[2:]) == [0.0] * 6
        assert np.all(np.abs(c.controls[:2]) <= CFG.ftc.u_add_limit)
        echoed += 1
        pair.u_add = np.array(c.controls[:2], dtype=float)        # what the vehicle receives
        mem.deliver()
        pair.advance()
        mem.advance()
    assert echoed == round(4.0 / DT)
    assert asm.counters.samples == echoed and asm.counters.non_finite == 0
    assert gcs.counters.dropped == 0 and veh.counters.dropped == 0
    # Compensation through the wire: u_add on delta_l -> -0.5, and float32 rounding on the wire
    # moves it by less than 1e-4 from the in-memory loop.
    assert pair.u_add[1] == pytest.approx(-0.5, abs=0.05)
    assert np.abs(pair.u_add - mem.u_add).max() < 1e-4


def _samples_equal(a: list[TelemetrySample], b: list[TelemetrySample]) -> bool:
    return len(a) == len(b) and all(
        (x.sys_id, x.t_us) == (y.sys_id, y.t_us) and np.array_equal(x.y, y.y)
        and np.array_equal(x.u_mean, y.u_mean) and np.array_equal(x.u_add_applied, y.u_add_applied)
        for x, y in zip(a, b))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5), st.integers(1, 2), st.sampled_from([
    (0, 1, 2), (0, 1, 2), (0, 1, 2), (2, 1, 0), (0, 2), (1,), (0, 1, 2, 0), ()]),
    st.booleans()), max_size=30))
def test_a_datagram_assembles_as_its_frames_fed_one_by_one(datagrams) -> None:
    """Whole samples, partial ones, reordered, duplicated, two vehicles, non-finite values:
    ``feed_datagram`` gives the samples and counters of ``feed`` frame by frame."""
    codecs = {1: MavCodec(system_id=1, component_id=VEHICLE_COMPID),
              2: MavCodec(system_id=2, component_id=VEHICLE_COMPID)}
    gcs = MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID)
    whole, single = SampleAssembler(max_pending=4), SampleAssembler(max_pending=4)
    for k, sys_id, parts, bad in datagrams:
        raw = telemetry_frames(codecs[sys_id], t_us_of(k), Y, U, UA,
                               **({"vx": np.nan} if bad else {}))
        frames = decoded(gcs, [raw[i] for i in parts])
        by_datagram = whole.feed_datagram(frames)
        by_frame = [s for s in map(single.feed, frames) if s is not None]
        assert _samples_equal(by_datagram, by_frame)
        assert whole.counters == single.counters
        assert list(whole._pending) == list(single._pending)


def test_without_a_telemetry_timeout_no_sample_is_far() -> None:
    """The offline replay runs a channel with an infinite timeout: every forward jump is a
    gap, as before there was a far-sample rule."""
    ch = VehicleChannel(1, CFG.plant, GAINS, DETECTOR, CFG.ftc.gamma, DT, CFG.ftc.u_add_limit,
                        telemetry_timeout_s=np.inf)
    pair = Pair(channel=ch)
    pair.run(0.5)
    s = pair.sample()
    assert ch.on_sample(at(s, s.t_us + FAR_US), pair.t_s) is not None
    assert ch.counters.resets == 2 and ch.counters.rejected["time_jump"] == 0


def test_the_watchdog_alarm_clears_once_after_a_second_below_the_bound() -> None:
    """The delay watch against the vehicle's SIM_WDOG_MS (100 ms): a delay of 60 ms with one
    stale correction now and then, then delays jittering across 80 ms, raise the link alarm
    once, not at every crossing; it clears one second (WATCHDOG_HOLD_S) after the last
    approach, with the delay and the bound in the event."""
    from gcs_service.core.channel import WATCHDOG_HOLD_S

    ch = new_channel()
    ch.watchdog_ms = 100.0
    events = []
    stale = 0
    k = 0

    def step(age_ms: float, stale_now: int) -> None:
        nonlocal k
        ch.link.on_sample(t_us_of(k), 1, age_ms, stale_now, stale_now)
        events.extend(ch._watch_link(k * DT, stale_now))
        k += 1

    for j in range(250):                       # 60 ms, a stale correction every 50 samples
        stale += j % 50 == 0
        step(60.0, stale)
    for j in range(250):                       # 76 to 84 ms: across 0.8 x 100 ms
        step(76.0 + 8.0 * (j % 2), stale)
    assert [(e.event, e.reason) for e in events] == [("raise", "delay_near_watchdog")]
    # Well below: the window's largest delay falls under 80 ms once the window has passed,
    # and the alarm clears a hold after that.
    while len(events) == 1 and k < 2000:
        step(20.0, stale)
    clear = events[-1]
    assert (clear.event, clear.kind, clear.reason) == ("clear", "link", "delay_near_watchdog")
    last_near = 499 * DT
    assert clear.t_s - last_near >= WATCHDOG_HOLD_S
    # The hold, plus the estimate's memory: its window and the block being filled.
    memory_s = ch.link.window * (1 + 1 / ch.link.BLOCKS) * DT
    assert clear.t_s - last_near <= WATCHDOG_HOLD_S + memory_s + DT
    assert clear.threshold == 0.1 and clear.statistic is not None and clear.statistic < 0.08
    assert ch.watchdog_alarm is None
