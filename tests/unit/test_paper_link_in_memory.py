"""The paper scenario on the in-memory link (``tests/link_sim.py`` with the configuration's
faults), which ``bench/bench_loss.py --in-memory`` runs over many seeds: without netem it
gives the lossless run of the offline loop, with a constant delay and no jitter the delayed
loop's (``gcs_service.sim.delayed``) at that delay in whole intervals, and two seeds of a
jittery link give two different runs, each repeatable.

The first 21 s (the f2 window, 8-20 s, and what precedes it) keep the module short."""

from __future__ import annotations

import numpy as np
import pytest

from ftc_common.config import VehicleConfig
from ftc_common.io.netem import NetemSpec
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from gcs_service.sim.delayed import run_delayed
from link_sim import run_link

T_END_S = 21.0
WINDOWS = ((8.0, 20.0), (0.0, T_END_S))        # the f2 window, and the whole run


def _rms(cfg: VehicleConfig, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    e = reference(cfg.plant, cfg.scenario.u_ref)[None] - y
    return np.array([np.sqrt(np.mean(e[(t >= a) & (t <= b)] ** 2)) for a, b in WINDOWS])


def _in_memory(cfg: VehicleConfig, gains: GainSet, spec: str | None, seed: int = 1
               ) -> np.ndarray:
    specs = (None, None) if spec is None else (NetemSpec.parse(f"{spec},seed={seed}"),
                                               NetemSpec.parse(f"{spec},seed={seed + 1}"))
    run = run_link(cfg, gains, *specs, fault=None, duration_s=T_END_S, wdog=(0.0, 1000.0),
                   gamma=None)
    return _rms(cfg, run.t, run.y)


def _offline(cfg: VehicleConfig, gains: GainSet, delay: int) -> np.ndarray:
    t, y = run_delayed(cfg, gains, delay=delay, predictor=delay > 0, t_end_s=T_END_S)
    return _rms(cfg, t, y)


@pytest.fixture(scope="module")
def lossless(cfg: VehicleConfig, synth: GainSet) -> tuple[np.ndarray, np.ndarray]:
    """(in memory, offline) without delay."""
    return _in_memory(cfg, synth, None), _offline(cfg, synth, 0)


def test_without_netem_it_is_the_offline_lossless_run(
        lossless: tuple[np.ndarray, np.ndarray]) -> None:
    # The in-memory loop carries y and u_add as MAVLink float32; the offline one float64.
    np.testing.assert_allclose(lossless[0], lossless[1], rtol=1e-3)


@pytest.mark.parametrize(("one_way_ms", "intervals"), [(49, 24), (51, 25)])
def test_a_constant_delay_is_the_offline_delayed_loop(
        cfg: VehicleConfig, synth: GainSet, lossless: tuple[np.ndarray, np.ndarray],
        one_way_ms: int, intervals: int) -> None:
    """The vehicle steps an interval at its end with the correction accepted by then, so a
    correction of sample k that arrives within (t_{k+d}, t_{k+d+1}) is in force over that
    interval: a round trip of 98 ms is a delay of 24 intervals at 250 Hz, 102 ms one of 25
    (100 ms itself sits on the boundary, and jitter splits it between the two)."""
    got = _in_memory(cfg, synth, f"loss=0,delay={one_way_ms}ms,jitter=0ms") / lossless[0]
    offline = _offline(cfg, synth, intervals) / lossless[1]
    np.testing.assert_allclose(got, offline, rtol=1e-3)
    assert got[0] > 1.2                          # the delay costs: this is not the lossless run


def test_seeds_draw_different_links_and_each_repeats(cfg: VehicleConfig,
                                                     synth: GainSet) -> None:
    spec = "loss=0,delay=50ms,jitter=5ms"
    a, b = _in_memory(cfg, synth, spec, seed=1), _in_memory(cfg, synth, spec, seed=3)
    assert not np.allclose(a, b, rtol=1e-3)
    np.testing.assert_array_equal(_in_memory(cfg, synth, spec, seed=1), a)


def test_the_vehicle_s_report_places_the_corrections_the_jitter_moved(
        cfg: VehicleConfig, synth: GainSet, lossless: tuple[np.ndarray, np.ndarray],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The worst draw of 10 at 50 +/- 5 ms each way without the report (seed pair 19/20,
    ``bench_loss.py --in-memory --seeds 10``): the first corrections after the f2 onset came
    into force later than the measured delay puts them, the predictor's displacement did not
    see it, and the autopilot alone removed what it left. Placed by the vehicle's report
    (controls[4]) the f2 window is within its cap of 1.5 (measured 1.443); ignoring the
    report, it is not (1.620)."""
    from gcs_service.core.channel import VehicleChannel

    spec = "loss=0,delay=50ms,jitter=5ms"
    placed = _in_memory(cfg, synth, spec, seed=19)[0] / lossless[0][0]
    monkeypatch.setattr(VehicleChannel, "_in_force", lambda self, age_ms: None)
    assumed = _in_memory(cfg, synth, spec, seed=19)[0] / lossless[0][0]
    assert placed < 1.5 < assumed, (placed, assumed)
    assert placed < 0.93 * assumed
