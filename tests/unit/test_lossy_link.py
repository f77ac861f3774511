"""The live loop on a bad link, in memory: the sans-I/O vehicle and ``GcsProtocol`` joined by
the project's seeded link emulator (``ftc_common.io.netem``) on a simulated clock.

This replaces the comparisons of ``tests/integration/test_packet_loss.py`` that need two runs
of the same scenario, lossless and lossy (``test_rms_error_in_the_fault_window_is_within_a_
factor_of_the_lossless_run``, the envelope in ``test_loop_stays_stable_and_bounded_under_loss``,
the lossless halves of ``test_default_watchdog_rejects_a_40_ms_round_trip`` and
``test_service_bridges_gaps_and_rejects_reordered_telemetry``), and holds every other
assertion of that module a second time with exact counts instead of counts replayed from a
tlog. The process test keeps one real-time lossy run: real sockets, a wall clock, the
``--netem`` option of both programs.

The model of real time is described in ``tests/link_sim.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from ftc_common.config import VehicleConfig
from ftc_common.model.gains import GainSet
from link_sim import (AGE_MAX_MS, DURATION_S, FAULT, SERVICE_SEED, VEHICLE_SEED, WDOG_AT_S,
                      Run, lossy, run_link)


@pytest.fixture(scope="module")
def runs(cfg: VehicleConfig, synth: GainSet) -> dict[str, Run]:
    lossy_v, lossy_s = lossy(VEHICLE_SEED), lossy(SERVICE_SEED)
    return {"lossless": run_link(cfg, synth, None, None),
            "lossy": run_link(cfg, synth, lossy_v, lossy_s)}


N_SAMPLES = round(DURATION_S * 250) + 1


def test_the_emulated_link_is_what_it_claims(runs: dict[str, Run]) -> None:
    n = runs["lossy"].netem
    sent_v = N_SAMPLES + 0                              # one datagram per sample
    assert 0.07 * sent_v <= n["vehicle_dropped"] <= 0.13 * sent_v, n
    assert n["vehicle_delayed"] == sent_v - n["vehicle_dropped"]
    assert runs["lossless"].netem == {}
    assert [len(r.t) for r in runs.values()] == [N_SAMPLES, N_SAMPLES]


def test_the_same_seeds_give_the_same_run(cfg: VehicleConfig, synth: GainSet,
                                          runs: dict[str, Run]) -> None:
    again = run_link(cfg, synth, lossy(VEHICLE_SEED), lossy(SERVICE_SEED))
    first = runs["lossy"]
    assert np.array_equal(again.y, first.y) and np.array_equal(again.u_applied, first.u_applied)
    assert again.vehicle_drops == first.vehicle_drops and again.alarms == first.alarms


def test_the_link_alone_leaves_no_long_stretch_without_a_correction(runs: dict[str, Run]) -> None:
    """What ``tests/integration/test_packet_loss.py`` takes for a host stall (0.1 s without an
    accepted correction after the onset) is twice what this link makes in memory (37 ms)."""
    assert runs["lossy"].longest_gap_s(FAULT[2], FAULT[2] + 2.0) < 0.05
    assert runs["lossless"].longest_gap_s(FAULT[2], FAULT[2] + 2.0) <= 0.0041   # every sample


def test_loop_stays_stable_and_bounded_under_loss(runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        assert np.all(np.isfinite(run.y)) and np.all(np.isfinite(run.u_applied)), name
        assert np.abs(run.y).max() < 10.0, name
        assert np.abs(run.u_applied).max() <= 3.0, name          # UADD_LIM_C/L
    lossy, lossless = runs["lossy"], runs["lossless"]
    # Same envelope: the output peak under loss is within 10 % of the lossless one.
    assert np.abs(lossy.y).max() <= 1.1 * np.abs(lossless.y).max()


def test_compensation_survives_loss(runs: dict[str, Run]) -> None:
    """As in the process test: 2 s after the onset, |u_add + 0.5| <= 5 % of the fault on
    average and 10 % at worst, on both links."""
    for name, run in runs.items():
        sel = run.t >= FAULT[2] + 2.0
        err = np.abs(run.u_applied[sel, FAULT[0]] + FAULT[1])
        assert err.mean() <= 0.025 and err.max() <= 0.05, (name, err.mean(), err.max())
        assert np.abs(run.u_applied[sel, 1 - FAULT[0]]).max() < 0.05, name


def test_rms_error_in_the_fault_window_is_within_a_factor_of_the_lossless_run(
        cfg: VehicleConfig, runs: dict[str, Run]) -> None:
    """The same factors as the process test held (2.5 over the fault window, 1.5 once the
    fault is compensated). The lossy run may do better than the lossless one: with a delay
    the predictor removes the displacement after the onset at the rate of Phi - Gamma_u K_c,
    the lossless loop at the autopilot's (docs/mathematics.md); here 0.0105 against 0.0135."""
    lossless = runs["lossless"].rms(cfg, FAULT[2], DURATION_S)
    lossy = runs["lossy"].rms(cfg, FAULT[2], DURATION_S)
    assert lossy <= 2.5 * lossless, (lossy, lossless)
    assert abs(lossy - lossless) > 1e-3 * lossless       # the link did change the run
    assert (runs["lossy"].rms(cfg, 8.0, DURATION_S)
            <= 1.5 * runs["lossless"].rms(cfg, 8.0, DURATION_S))


def test_vehicle_drops_out_of_order_and_stale_corrections(runs: dict[str, Run]) -> None:
    run = runs["lossy"]
    drops = run.vehicle_drops
    assert drops.get("out_of_order", 0) > 0 and drops.get("stale", 0) > 0, drops
    assert set(drops) <= {"out_of_order", "stale"}, drops          # nothing else went wrong
    assert 0 < drops["out_of_order"] <= run.reordered
    # Loss: about 10 % of the corrections sent never arrived.
    answered = run.status["corrections"]
    assert 0.8 * answered <= run.corrections_received <= 0.97 * answered, (
        run.corrections_received, answered)
    # Lossless, every correction is fresh and in order (the round trip takes no time here).
    assert runs["lossless"].vehicle_drops == {}
    assert runs["lossless"].corrections_received == runs["lossless"].status["corrections"]


def test_default_watchdog_rejects_a_40_ms_round_trip(runs: dict[str, Run]) -> None:
    """Before SIM_WDOG_MS is raised every correction on the lossy link is older than the
    default 20 ms (each way takes 10 to 30 ms), so none is applied; lossless, they are applied
    from the start."""
    run = runs["lossy"]
    phase1 = (run.t > 0.05) & (run.t < WDOG_AT_S)
    assert phase1.sum() > 400
    assert np.all(run.u_applied[phase1] == 0.0)
    before = run.before_wdog
    assert before["received"] >= 50 and before["accepted"] == 0, before
    assert before["stale"] >= 0.9 * before["received"], before
    base = runs["lossless"]
    sel = (base.t > 0.5) & (base.t < WDOG_AT_S)
    assert np.abs(base.u_applied[sel]).max() > 0.0
    assert base.before_wdog["accepted"] == base.before_wdog["received"] > 400


def test_service_bridges_gaps_and_rejects_reordered_telemetry(runs: dict[str, Run]) -> None:
    st = runs["lossy"].status
    assert st["gaps_bridged"] > 50, st                        # lost samples bridged ...
    assert st["resets"] <= 2, st                              # ... not re-initialised
    assert st["rejected"]["out_of_order"] > 50, st            # overtaken samples dropped
    assert st["rejected"]["non_finite_or_range"] == 0
    base = runs["lossless"].status
    assert base["rejected"]["out_of_order"] == 0 and base["resets"] == 1
    assert base["samples"] == N_SAMPLES and base["gaps_bridged"] == 0


def test_loss_raises_no_false_link_alarm_and_the_fault_is_still_detected(
        runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        link = [a for a in run.alarms if a[1] == "link"]
        # The only link alarm is the end of the scenario (telemetry stops at t = 12 s).
        assert [(e, k) for e, k, _ in link] == [("raise", "link")], (name, run.alarms)
        lost_tail_s = 0.0 if name == "lossless" else 0.05
        assert DURATION_S - lost_tail_s - 1e-9 <= link[0][2] <= DURATION_S + 1e-9, (name, link)
        fault = [a for a in run.alarms if a[1] == "fault"]
        assert fault and fault[0][0] == "raise", (name, run.alarms)
        assert FAULT[2] < fault[0][2] < FAULT[2] + 0.2, (name, run.alarms)


def test_a_draw_with_gaps_at_the_onset_keeps_the_correction_near_the_fault(
        cfg: VehicleConfig, synth: GainSet) -> None:
    """On this seed pair the link loses several samples in a row just after the onset. When
    the predictor advanced its displacement over one interval per received sample, whatever
    the gap, the correction on delta_l jumped between +2.3 and the -3 limit there for a fault
    of 0.5; advanced over every missing interval it stays within 0.6."""
    run = run_link(cfg, synth, lossy(128), lossy(129))
    sel = (run.t >= FAULT[2]) & (run.t < FAULT[2] + 1.0)
    assert np.abs(run.u_applied[sel]).max() <= 2 * FAULT[1], np.abs(run.u_applied[sel]).max()


@pytest.mark.parametrize("seeds", [(VEHICLE_SEED, SERVICE_SEED), (128, 129)])
def test_the_link_alone_keeps_corrections_in_force_younger_than_age_max(
        cfg: VehicleConfig, synth: GainSet, runs: dict[str, Run],
        seeds: tuple[int, int]) -> None:
    """What ``tests/integration/test_packet_loss.py`` takes for the host's doing (a correction
    in force older than AGE_MAX_MS after the watchdog is raised) this link does not make."""
    run = (runs["lossy"] if seeds == (VEHICLE_SEED, SERVICE_SEED)
           else run_link(cfg, synth, lossy(seeds[0]), lossy(seeds[1])))
    after = run.age_ms[run.t > WDOG_AT_S + 0.5]
    assert (after >= 0).any()                            # corrections are in force
    assert after.max() <= AGE_MAX_MS, after.max()
