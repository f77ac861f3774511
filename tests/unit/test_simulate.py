"""Offline simulation: a batch equals its scenarios run one by one; the paper scenario's order."""

from __future__ import annotations

import dataclasses
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from ftc_common.config import FaultSpec, Scenario, VehicleConfig
from ftc_common.model.gains import GainSet
from gcs_service.paper import figures as report
from gcs_service.core.detector import detector_for
from gcs_service.paper.reproduce import reproduce
from gcs_service.sim.simulate import SimResult, rms_error, simulate
from tolerance import assert_alarms_agree, assert_close, magnitude

ROOT = Path(__file__).resolve().parents[2]


def fault(kind: str, actuator: int = 0, **kw: float) -> FaultSpec:
    base = dict(name=kind, kind=kind, actuator=-1 if kind == "parameter" else actuator,
                offset=0.0, amplitude=0.0, omega_rad_s=0.0, t0_s=0.0, t1_s=np.inf)
    base.update(kw)
    return FaultSpec(**base)  # type: ignore[arg-type]


def six_scenarios(cfg: VehicleConfig, duration_s: float) -> list[Scenario]:
    base = dataclasses.replace(cfg.scenario, duration_s=duration_s)
    noise = np.full(3, 0.002)
    return [
        dataclasses.replace(base, faults=(), seed=0),
        dataclasses.replace(base, faults=(fault("bias", 0, offset=0.5, t0_s=1.0),),
                            sensor_noise_std=noise, seed=11),
        dataclasses.replace(base, faults=(fault("sinusoid", 1, offset=0.3, amplitude=0.1,
                                                omega_rad_s=2.0, t0_s=1.5, t1_s=4.0),),
                            sensor_noise_std=5 * noise, seed=12),
        dataclasses.replace(base, faults=(fault("parameter", offset=0.3, t0_s=2.0, t1_s=4.0),),
                            sensor_noise_std=noise, seed=13),
        dataclasses.replace(base, faults=(fault("ramp", 1, offset=-0.4, ramp_s=1.0, t0_s=0.5),
                                          fault("intermittent", 0, offset=0.2, period_s=0.5,
                                                duty=0.5, t0_s=2.5)),
                            x0=np.array([0.1, -0.2, 0.05, 0.02]), sensor_noise_std=noise, seed=14),
        dataclasses.replace(base, faults=(fault("parameter", offset=-0.2, t0_s=1.0, t1_s=3.0),
                                          fault("bias", 1, offset=-0.3, t0_s=3.5)),
                            u_ref=np.array([0.5, -1.0]), seed=15),
    ]


FIELDS = ("y", "u_add", "u_mean", "e_y", "statistic", "f", "f3")

#: One scenario alone and the same scenario inside a batch run the same maps with other column
#: counts, so BLAS may block the products differently: they agree to rounding, relative to the
#: largest magnitude of the field over the batch (measured: below 1e-13 of it).
BATCH_REL = 1e-11


def assert_column_matches(one: SimResult, batch: SimResult, i: int, det_levels: tuple[float, ...]
                          ) -> None:
    """Scenario ``one`` (run alone) equals column ``i`` of ``batch``, to BATCH_REL of the
    batch's scale per field; its alarms exactly, with the statistic clear of the levels."""
    np.testing.assert_array_equal(one.t_s, batch.t_s)
    for name in FIELDS:
        a, b = getattr(one, name)[:, 0], getattr(batch, name)[:, i]
        assert_close(a, b, rel=BATCH_REL, scale=magnitude(getattr(batch, name)),
                     err_msg=f"{name} of #{i}")
    assert_alarms_agree(one.alarm[:, 0], batch.alarm[:, i], batch.statistic[:, i], det_levels,
                        rel=BATCH_REL, err_msg=f"alarm #{i}")


def levels(det) -> tuple[float, ...]:  # type: ignore[no-untyped-def]
    """The detector's decision levels: its threshold and its clear level."""
    return (det.threshold, det.clear_ratio * det.threshold)


@pytest.mark.parametrize("which,duration_s", [("synth", 6.0), ("paper", 5.0)])
def test_batch_equals_one_by_one(cfg: VehicleConfig, gain_sets: dict[str, GainSet], which: str,
                                 duration_s: float) -> None:
    gains = gain_sets[which]
    det = detector_for(cfg, gains)
    scen = six_scenarios(cfg, duration_s)
    phases = np.random.default_rng(5).uniform(0, 2 * np.pi, size=(6, len(cfg.scenario.disturbance)))
    batch = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det,
                     disturbance_phase=phases)
    T = int(round(duration_s / cfg.rates.dt_s)) + 1
    assert batch.y.shape == (T, 6, 3) and batch.alarm.shape == (T, 6)
    for i, s in enumerate(scen):
        one = simulate(cfg.plant, gains, cfg.rates, [s], cfg.ftc, detector=det,
                       disturbance_phase=phases[i:i + 1])
        # r = G u_ref is one small product per scenario, the same one in both runs.
        assert_close(one.r[0], batch.r[i], rel=1e-12, scale=magnitude(batch.r))
        assert_column_matches(one, batch, i, levels(det))
    # The scenarios really differ (faults, noise, phases), so the comparison means something.
    for i in range(1, 6):
        assert np.abs(batch.y[:, i] - batch.y[:, 0]).max() > 1e-3
    assert batch.alarm[:, 1].any() and not batch.alarm[:, 0].any()


def test_noise_comes_from_the_scenario_seed(cfg: VehicleConfig,
                                            gain_sets: dict[str, GainSet]) -> None:
    base = dataclasses.replace(cfg.scenario, duration_s=1.0, faults=(), disturbance=(),
                               sensor_noise_std=np.array([0.01, 0.0, 0.02]))
    a = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [base], cfg.ftc)
    b = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [base], cfg.ftc)
    c = simulate(cfg.plant, gain_sets["synth"], cfg.rates,
                 [dataclasses.replace(base, seed=base.seed + 1)], cfg.ftc)
    clean = simulate(cfg.plant, gain_sets["synth"], cfg.rates,
                     [dataclasses.replace(base, sensor_noise_std=np.zeros(3))], cfg.ftc)
    np.testing.assert_array_equal(a.y, b.y)
    assert np.abs(a.y - c.y).max() > 1e-3
    dev = (a.y - clean.y)[:, 0]
    # The deviation is the noise plus the loop's reaction to it; output 1 has no noise of its own.
    assert 0.005 < dev[:, 0].std() < 0.02 and 0.01 < dev[:, 2].std() < 0.04


def test_rms_error_definition(cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    s = dataclasses.replace(cfg.scenario, duration_s=2.0, faults=())
    res: SimResult = simulate(cfg.plant, gain_sets["synth"], cfg.rates, [s], cfg.ftc)
    sel = (res.t_s >= 0.5) & (res.t_s <= 1.5)
    e = res.r[0][None] - res.y[sel, 0]
    assert rms_error(res, 0.5, 1.5)[0] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    tr = report.Trace(res.t_s, res.r[0], res.y[:, 0], res.u_add[:, 0])
    assert tr.rms(0.5, 1.5) == pytest.approx(rms_error(res, 0.5, 1.5)[0], rel=1e-12)


def test_paper_scenario_order_and_metrics_schema(cfg: VehicleConfig,
                                                 gain_sets: dict[str, GainSet],
                                                 tmp_path: Path) -> None:
    """The full 60 s paper scenario, both gain sets: Gamma = 10 < Gamma = 1 < no FTC."""
    assert cfg.scenario.duration_s == 60.0
    console = Console(file=io.StringIO(), width=200)
    metrics = reproduce(cfg, gain_sets, tmp_path, figures=False, console=console)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    assert not list(tmp_path.glob("*.png"))
    assert on_disk["scenario"] == "paper"
    assert on_disk["telemetry_rate_hz"] == 250
    assert set(on_disk["gain_sets"]) == {"paper", "synth"}
    for name, gs in on_disk["gain_sets"].items():
        windows = {w["name"]: w for w in gs["windows"]}
        assert set(windows) == {"f1", "f2", "f3"}
        expected_t = {"f1": (45.0, 60.0), "f2": (8.0, 20.0), "f3": (30.0, 40.0)}
        for wname, w in windows.items():
            assert set(w) == {"name", "t0_s", "t1_s", "rms_error"}
            assert (w["t0_s"], w["t1_s"]) == expected_t[wname]
            assert set(w["rms_error"]) == {"none", "gamma_1", "gamma_10"}
            assert all(isinstance(v, float) and np.isfinite(v) for v in w["rms_error"].values())
        for wname in ("f1", "f2"):
            e = windows[wname]["rms_error"]
            assert e["gamma_10"] < e["gamma_1"] < e["none"], (name, wname, e)
            assert e["gamma_10"] < 0.5 * e["none"], (name, wname, e)
        assert gs["autopilot"] == gain_sets[name].autopilot
        assert all(v <= 3.0 for v in gs["peak_abs_u_add"].values())
    assert report.order_holds(on_disk)
    # order_holds really checks: swap two entries and it must say no.
    broken = json.loads(json.dumps(on_disk))
    e = broken["gain_sets"]["synth"]["windows"][0]["rms_error"]
    e["gamma_10"], e["none"] = e["none"], e["gamma_10"]
    assert not report.order_holds(broken)
    assert "f2" in console.file.getvalue()  # type: ignore[attr-defined]


# -- the fast engine against the reference engine -------------------------------------------

COMPARED = ("y", "u_add", "u_mean", "e_y", "statistic")

#: The fast engine multiplies fused maps, the reference engine steps the observer, the filter
#: and the plant one by one: the same quantities, rounded in another order. They agree to this
#: fraction of each field's largest magnitude over the batch. Measured on the mixed batches
#: with OpenBLAS's Sandybridge, Haswell, SkylakeX and Zen kernels: at most 2.8e-13 (u_add) and
#: 2.2e-13 (the statistic, of order 5e3); an error in a map would show at 1e-3 and above.
ENGINE_REL = 1e-10


def assert_engines_agree(fast: SimResult, ref: SimResult,
                         det_levels: tuple[float, ...] = ()) -> None:
    np.testing.assert_array_equal(fast.t_s, ref.t_s)
    np.testing.assert_array_equal(fast.r, ref.r)
    for name in COMPARED:
        a, b = getattr(fast, name), getattr(ref, name)
        assert a.shape == b.shape, name
        assert_close(a, b, rel=ENGINE_REL, err_msg=f"{name}: fast against reference")
    # The alarms are decisions on the statistic: equal, and with no sample within the
    # statistic's tolerance of a level, which is what makes them equal on every CPU.
    assert_alarms_agree(fast.alarm, ref.alarm, ref.statistic, det_levels, rel=ENGINE_REL,
                        err_msg="alarm: fast against reference")
    # The fault values come from the same elementwise function of the same times in both
    # engines: identical on any CPU.
    np.testing.assert_array_equal(fast.f, ref.f)
    np.testing.assert_array_equal(fast.f3, ref.f3)


def both(cfg: VehicleConfig, gains: GainSet, scen: list[Scenario], ftc=None, **kw):  # type: ignore[no-untyped-def]
    ftc = cfg.ftc if ftc is None else ftc
    fast = simulate(cfg.plant, gains, cfg.rates, scen, ftc, engine="fast", **kw)
    ref = simulate(cfg.plant, gains, cfg.rates, scen, ftc, engine="reference", **kw)
    return fast, ref


def test_fast_engine_matches_reference_on_the_paper_scenario(
        cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    """The config's 60 s scenario (f1, f2 on the actuators, the parameter fault f3), Gamma = 10,
    with and without sensor noise, the calibrated detector."""
    gains = gain_sets["synth"]
    det = detector_for(cfg, gains)
    scen = [cfg.scenario,
            dataclasses.replace(cfg.scenario, sensor_noise_std=np.full(3, 0.002), seed=3)]
    fast, ref = both(cfg, gains, scen, gamma=10.0, detector=det)
    assert_engines_agree(fast, ref, levels(det))
    assert np.any(fast.f3 != 0.0) and np.any(fast.f != 0.0) and fast.alarm.any()


@pytest.mark.parametrize("which", ["synth", "paper"])
def test_fast_engine_matches_reference_mixed_batch(cfg: VehicleConfig,
                                                   gain_sets: dict[str, GainSet],
                                                   which: str) -> None:
    """Noise, every fault kind, per-scenario x0, u_ref and phases, and f3 differing between
    scenarios at the same time (0.3, 0 and -0.2 over 2 s < t < 3 s); both autopilots."""
    gains = gain_sets[which]
    det = detector_for(cfg, gains)
    scen = six_scenarios(cfg, 4.0)
    # Reorder so that the parameter-fault scenarios are not adjacent in the caller's order.
    scen = [scen[3], scen[0], scen[5], scen[1], scen[4], scen[2]]
    phases = np.random.default_rng(7).uniform(0, 2 * np.pi, size=(6, len(cfg.scenario.disturbance)))
    fast, ref = both(cfg, gains, scen, detector=det, disturbance_phase=phases)
    f3_at = fast.f3[int(round(2.5 / cfg.rates.dt_s))]
    assert len(set(f3_at.tolist())) == 3
    assert_engines_agree(fast, ref, levels(det))
    fast, ref = both(cfg, gains, scen, detector=det, enabled=False)
    assert_engines_agree(fast, ref, levels(det))
    assert np.all(fast.u_add == 0.0)


def test_fast_engine_matches_reference_when_the_limits_bind(
        cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    gains = gain_sets["synth"]
    ftc = dataclasses.replace(cfg.ftc, u_add_limit=np.array([0.4, 0.3]),
                              u_add_rate_limit_per_s=np.array([5.0, 2.0]))
    base = dataclasses.replace(cfg.scenario, duration_s=3.0, sensor_noise_std=np.full(3, 0.001))
    scen = [dataclasses.replace(base, faults=(fault("bias", 0, offset=2.0, t0_s=0.5),), seed=1),
            dataclasses.replace(base, faults=(fault("bias", 1, offset=-1.5, t0_s=0.2),
                                              fault("parameter", offset=0.2, t0_s=1.0)), seed=2)]
    det = detector_for(cfg, gains)
    fast, ref = both(cfg, gains, scen, ftc, detector=det)
    assert_engines_agree(fast, ref, levels(det))
    dt = cfg.rates.dt_s
    # The clip returns the limit itself; a slew step is a difference of two values of order
    # the limit, exact to a few ulps of it.
    assert np.abs(fast.u_add[:, :, 0]).max() == 0.4                      # amplitude binds
    assert np.abs(fast.u_add[:, :, 1]).max() == 0.3
    slew = np.abs(np.diff(fast.u_add, axis=0)).max(axis=(0, 1))
    assert_close(slew, [5.0 * dt, 2.0 * dt], rel=1e-12, scale=0.4)        # slew binds


def test_fast_engine_noise_spans_chunks(cfg: VehicleConfig, gain_sets: dict[str, GainSet]
                                        ) -> None:
    """Longer than one noise chunk, with enough scenarios to draw noise in the worker thread."""
    from gcs_service.sim import batch
    from gcs_service.sim.simulate import CHUNK
    gains = gain_sets["synth"]
    dur = 1.2 * CHUNK * cfg.rates.dt_s
    base = dataclasses.replace(cfg.scenario, duration_s=dur, faults=(
        fault("sinusoid", 0, offset=0.2, amplitude=0.1, omega_rad_s=3.0, t0_s=0.5),))
    N = batch._THREAD_MIN // CHUNK + 1
    scen = [dataclasses.replace(base, sensor_noise_std=np.full(3, 0.002 * (1 + i % 3)), seed=i)
            for i in range(N)]
    det = detector_for(cfg, gains)
    fast, ref = both(cfg, gains, scen, detector=det)
    assert_engines_agree(fast, ref, levels(det))
    one = simulate(cfg.plant, gains, cfg.rates, scen[5:6], cfg.ftc)
    assert_close(one.y[:, 0], fast.y[:, 5], rel=BATCH_REL, scale=magnitude(fast.y))


def test_fast_step_loop_allocates_nothing(cfg: VehicleConfig, gain_sets: dict[str, GainSet]
                                          ) -> None:
    """The per-step loop writes into preallocated buffers: its peak traced memory stays far
    below one (2, N) temporary."""
    import tracemalloc

    from gcs_service.sim import batch
    N, D, S, m, O, steps = 20000, 21, 14, 2, 8, 16
    rng = np.random.default_rng(0)
    mem = rng.standard_normal((O + D, steps + 1, N))
    rep, rec = mem[:O], mem[O:]                      # reported rows, then the record
    ia = slice(S - m, S)
    rec[ia, 0] = np.clip(rec[ia, 0], -1.0, 1.0)      # the applied u_add is within the limit
    views = [(rec[:D, i], mem[:O + S, i], rec[ia, i][None], rec[ia, i])
             for i in range(steps + 1)]
    Wo = rng.standard_normal((steps + 1, 2, O, D))
    W = np.concatenate([Wo, rng.standard_normal((steps + 1, 2, S, D)) * 0.1], axis=2)
    uniform = np.ones(steps, dtype=bool)
    uniform[5] = False
    calls = ([(0, 0, N)], [(0, 0, N // 2), (1, N // 2, N)])
    ms = np.full((m, 1), 0.1)
    pm = np.stack([-ms, ms])
    lo, hi = np.full((m, 1), -1.0), np.full((m, 1), 1.0)
    bnd = np.empty((2, m, N))
    batch.step_loop(W, views, uniform, calls, 1, 2, True, pm, lo, hi, bnd)   # warm up
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        batch.step_loop(W, views, uniform, calls, 1, steps + 1, True, pm, lo, hi, bnd)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # numpy before 2.0 buffers broadcast strided operands in its iterator: a fixed
    # np.getbufsize() elements per operand (3 here), whatever N. One (2, m, N) temporary is
    # 2 * m * N * 8 bytes (640 kB), so a per-step temporary still fails this.
    allowance = 2 * m * N * 8 / 10 + 3 * np.getbufsize() * 8
    assert peak - before < allowance, (peak - before, allowance)
    # And the loop did the work: u_add within the limits and slewed by at most max_step.
    a = rec[ia]
    assert np.all(np.abs(a) <= 1.0) and np.all(np.abs(np.diff(a, axis=1)) <= 0.1 + 1e-15)
    # One (O, D) @ (D, N) product against the same product: a sum of D = 21 terms of order
    # 1 to 5, exact to a few ulps of the sum of their magnitudes.
    want = Wo[3, 0] @ rec[:D, 2]
    assert_close(rep[:, 3], want, rel=1e-12, scale=magnitude(np.abs(Wo[3, 0]) @ np.abs(rec[:D, 2])))


def test_unknown_engine_is_refused(cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    with pytest.raises(ValueError, match="engine"):
        simulate(cfg.plant, gain_sets["synth"], cfg.rates, [cfg.scenario], cfg.ftc,
                 engine="turbo")


# -- worker processes and record= ---------------------------------------------------------------

ALL_FIELDS = ("y", "u_add", "u_mean", "e_y", "statistic", "alarm", "f", "f3")


def many_scenarios(cfg: VehicleConfig, k: int, duration_s: float) -> list[Scenario]:
    """The six scenarios k times over (distinct seeds): several parameter-fault blocks."""
    return [dataclasses.replace(s, seed=100 + i)
            for i, s in enumerate(six_scenarios(cfg, duration_s) * k)]


@pytest.mark.parametrize("which", ["synth", "paper"])
def test_workers_give_identical_results(cfg: VehicleConfig, gain_sets: dict[str, GainSet],
                                        which: str) -> None:
    from gcs_service.sim import batch
    gains = gain_sets[which]
    det = detector_for(cfg, gains)
    scen = many_scenarios(cfg, 40, 3.0)                 # 240 scenarios, blocks 160 / 40 / 40
    # Not adjacent in the caller's order: the split is in sorted order (and the columns of a
    # part are scattered over the caller's).
    scen = scen[1::2] + scen[::2]
    phases = np.random.default_rng(3).uniform(0, 2 * np.pi,
                                              size=(len(scen), len(cfg.scenario.disturbance)))
    perm, bounds = batch._order(scen)
    assert len(bounds) == 3 and batch._split_points(bounds, len(scen), 2)
    kw = dict(detector=det, disturbance_phase=phases)
    one = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, workers=1, **kw)
    # Bit-identity holds on every CPU because each column meets the same arithmetic: a part
    # starts on a multiple of batch.TILE within its block, so every step product covers the
    # same whole tiles and tail in one process as in several, the same kernel on the same
    # operands; noise is drawn per scenario seed. Only the process running a column differs.
    for workers in (2, 3):
        par = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, workers=workers, **kw)
        for name in ALL_FIELDS:
            np.testing.assert_array_equal(getattr(par, name), getattr(one, name),
                                          err_msg=f"{name}, workers={workers}")
    assert one.alarm.any()
    # And the split batch still agrees with one scenario run alone.
    for i in (0, 3, len(scen) - 1):
        alone = simulate(cfg.plant, gains, cfg.rates, scen[i:i + 1], cfg.ftc, workers=1,
                         detector=det, disturbance_phase=phases[i:i + 1])
        assert_column_matches(alone, one, i, levels(det))


def test_split_points_keep_tiles(cfg: VehicleConfig) -> None:
    from gcs_service.sim import batch
    t = batch.TILE
    assert batch._split_points([(0, 1000)], 1000, 2) == [8 * t]          # nearest 500
    assert batch._split_points([(0, 1000)], 1000, 1) == []
    assert batch._split_points([(0, 10)], 10, 2) == []                     # too small
    # A cut is a multiple of TILE at a block's start or inside a block starting at one.
    assert batch._split_points([(0, 30), (30, 3 * t + 5), (3 * t + 5, 6 * t)], 6 * t, 2) == []
    assert batch._split_points([(0, 30), (30, 2 * t), (2 * t, 7 * t)], 7 * t, 2) == [3 * t]
    assert batch._split_points([(0, 30), (30, 4 * t), (4 * t, 5 * t)], 5 * t, 2) == [4 * t]


def blow_up(s: Scenario, t0_s: float) -> Scenario:
    """The scenario with an actuator bias from t0 that drives y beyond the core's range."""
    return dataclasses.replace(s, faults=(*s.faults, fault("bias", 0, offset=1e12, t0_s=t0_s)))


@pytest.mark.parametrize("where", ["child", "parent", "child first", "parent first"])
def test_workers_report_the_earliest_link_error(cfg: VehicleConfig,
                                                gain_sets: dict[str, GainSet],
                                                where: str) -> None:
    """The error of the earliest block, whichever process's part raised it: the same
    exception as one process raises."""
    from ftc_common.errors import LinkError
    from gcs_service.sim import batch
    base = dataclasses.replace(cfg.scenario, duration_s=2.0, faults=())
    scen = [dataclasses.replace(base, seed=i) for i in range(4 * batch.TILE)]
    assert batch._split_points(batch._order(scen)[1], len(scen), 2) == [2 * batch.TILE]
    parent, child = 5, 3 * batch.TILE + 7                   # one scenario in each part
    if where == "child":
        scen[child] = dataclasses.replace(scen[child], x0=np.full(4, 1e12))  # first sample
    elif where == "parent":
        scen[parent] = dataclasses.replace(scen[parent], x0=np.full(4, 1e12))
    elif where == "child first":
        scen[child], scen[parent] = blow_up(scen[child], 0.4), blow_up(scen[parent], 1.2)
    else:
        scen[child], scen[parent] = blow_up(scen[child], 1.2), blow_up(scen[parent], 0.4)
    msgs = []
    for workers in (1, 2):
        with pytest.raises(LinkError) as err:
            simulate(cfg.plant, gain_sets["synth"], cfg.rates, scen, cfg.ftc, workers=workers)
        msgs.append(str(err.value))
    assert msgs[0] == msgs[1]
    if where.endswith("first"):
        # The block of t = 0.4 s (not the one of 1.2 s).
        k = int(round(0.4 / cfg.rates.dt_s))
        c0, c1 = [int(x) for x in re.findall(r"samples (\d+) and (\d+)", msgs[0])[0]]
        assert c0 <= k + 2 * batch.SUB and c1 < int(round(1.2 / cfg.rates.dt_s)), msgs[0]


@pytest.mark.parametrize("engine", ["fast", "reference"])
def test_record_subsets_equal_the_full_run(cfg: VehicleConfig, gain_sets: dict[str, GainSet],
                                           engine: str) -> None:
    from gcs_service.sim.simulate import METRIC_FIELDS
    gains = gain_sets["synth"]
    det = detector_for(cfg, gains)
    scen = six_scenarios(cfg, 2.0)
    full = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det, engine=engine)
    for record in (METRIC_FIELDS, ("y",), ("f", "f3"), ("e_y", "alarm"), ()):
        part = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, detector=det, engine=engine,
                        record=record)
        np.testing.assert_array_equal(part.t_s, full.t_s)
        np.testing.assert_array_equal(part.r, full.r)
        for name in ALL_FIELDS:
            if name in record:
                np.testing.assert_array_equal(getattr(part, name), getattr(full, name),
                                              err_msg=f"{name} in {record}")
            else:
                assert getattr(part, name) is None, (name, record)
    no_y = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, engine=engine, record=("u_add",))
    with pytest.raises(ValueError, match="y was not recorded"):
        _ = no_y.error
    nodet = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, engine=engine,
                     record=("statistic", "alarm"))
    assert not nodet.statistic.any() and not nodet.alarm.any()
    with pytest.raises(ValueError, match="record"):
        simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, engine=engine, record=("x",))
