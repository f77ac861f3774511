"""FtcCore: observer convergence, fault compensation u_add -> -f, rejected samples, limits, no
allocation per step. Driven by VehicleDynamics (in-memory, no sockets) or by ``simulate``."""

from __future__ import annotations

import dataclasses
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.config import FaultSpec, VehicleConfig, load_vehicle_config
from ftc_common.errors import LinkError
from ftc_common.model.gains import GainSet, load_gains
from ftc_common.model.discrete import reference
from gcs_service.core.detector import detector_for
from gcs_service.core.detector import DetectorSamples, ResidualDetector
from gcs_service.core.ftc import FtcCore
from gcs_service.sim.simulate import simulate
from ftc_common.model.closed_loop import VehicleDynamics

ROOT = Path(__file__).resolve().parents[2]

_CFG = load_vehicle_config(ROOT / "config" / "vtol.toml")
_GAINS = {name: load_gains(ROOT / "config" / "gains" / f"{name}.toml", _CFG.plant)
          for name in ("paper", "synth")}


@pytest.fixture(scope="session")
def cfg() -> VehicleConfig:
    return _CFG


@pytest.fixture(scope="session")
def gain_sets() -> dict[str, GainSet]:
    return _GAINS


def _detector(cfg: VehicleConfig, gains: GainSet) -> ResidualDetector:
    d = detector_for(cfg, gains)
    dt = cfg.rates.dt_s
    assert d.threshold > 0 and d.sigma_inv is not None
    return DetectorSamples.of(d, dt, cfg.plant.p).detector()


def run_fault_free(cfg: VehicleConfig, gains: GainSet, x0: np.ndarray, u_ref: np.ndarray,
                   duration_s: float, x_hat0: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicle + core in lockstep, no fault, no noise, no disturbance.

    Returns the observer error norm |x - x^| per sample, the detector statistic per sample and
    the detector threshold.
    """
    P, rates = cfg.plant, cfg.rates
    dt = rates.dt_s
    r = reference(P, u_ref)
    veh = VehicleDynamics(P, gains.Kx, gains.Kr, r, rates, gains.autopilot, x0[None])
    core = FtcCore(P, gains, cfg.ftc.gamma, dt, cfg.ftc.u_add_limit)
    det = _detector(cfg, gains)
    steps = int(round(duration_s / dt))
    fw = np.zeros((1, veh.n_sub * (P.m + P.D.shape[1])))
    f3 = np.zeros(1)
    err = np.empty(steps + 1)
    stat = np.empty(steps + 1)
    core.reset(0.0, veh.output(), None if x_hat0 is None else x_hat0[None])
    err[0] = np.linalg.norm(veh.x - core.x_hat)
    stat[0] = det.step(core.e_y)[0]
    for k in range(1, steps + 1):
        veh.advance(core.u_add, fw, f3)
        core.step(k * dt, veh.output(), veh.u_mean)
        err[k] = np.linalg.norm(veh.x - core.x_hat)
        stat[k] = det.step(core.e_y)[0]
    return err, stat, det.threshold


box = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec4 = st.lists(box, min_size=4, max_size=4).map(np.array)
vec2 = st.lists(box, min_size=2, max_size=2).map(np.array)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(which=st.sampled_from(["paper", "synth"]), x0=vec4, x_hat0=vec4, u_ref=vec2)
def test_observer_error_decays_without_faults(which: str, x0: np.ndarray, x_hat0: np.ndarray,
                                              u_ref: np.ndarray) -> None:
    err, _, _ = run_fault_free(_CFG, _GAINS[which], x0, u_ref, 15.0, x_hat0)
    assert err[0] == pytest.approx(np.linalg.norm(x0 - x_hat0))
    assert err[-1] < max(1e-3 * err[0], 1e-7), (err[0], err[-1])
    assert np.all(np.isfinite(err))


small = st.floats(-0.1, 0.1, allow_nan=False, allow_infinity=False)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(which=st.sampled_from(["paper", "synth"]),
       x0=st.lists(small, min_size=4, max_size=4).map(np.array), u_ref=vec2)
def test_detector_quiet_after_one_second_without_faults(which: str, x0: np.ndarray,
                                                        u_ref: np.ndarray) -> None:
    """Observer started from the first sample (x^ = C+ y): only the pitch-rate estimate is off.

    The box is |x0| <= 0.1; for |x0| = 1 see the start-up test below.
    """
    err, stat, h = run_fault_free(_CFG, _GAINS[which], x0, u_ref, 10.0)
    one_s = int(round(1.0 / _CFG.rates.dt_s))
    assert stat[one_s:].max() < h
    assert err[-1] < max(1e-3 * err[0], 1e-7)


def test_service_holds_start_up_alarm_until_the_observer_has_converged() -> None:
    """The observer starts with q^ = 0 (x^ = C+ y): a vehicle met with |q0| = 1 rad/s gives a
    residual transient whose statistic stays far above the threshold for seconds (about 95 h
    after 1 s with the synthesized gains). The service's channel holds fault alarms until the
    statistic has come down once (or a maximum warm-up), so no false alarm is raised."""
    from gcs_service.core.channel import TelemetrySample, VehicleChannel

    gains = _GAINS["synth"]
    P, rates = _CFG.plant, _CFG.rates
    dt = rates.dt_s
    x0 = np.array([0.0, 0.0, 1.0, 0.0])
    _, stat, h = run_fault_free(_CFG, gains, x0, np.ones(2), 3.0)
    assert stat[int(round(1.0 / dt))] > 10 * h          # the transient the channel must hold
    veh = VehicleDynamics(P, gains.Kx, gains.Kr, reference(P, np.ones(2)), rates,
                          gains.autopilot, x0[None])
    ch = VehicleChannel(1, P, gains, detector_for(_CFG, gains), _CFG.ftc.gamma, dt,
                        _CFG.ftc.u_add_limit)
    fw = np.zeros((1, veh.n_sub * (P.m + P.D.shape[1])))
    events = []
    for k in range(int(round(15.0 / dt)) + 1):
        if k:
            veh.advance(ch.core.u_add, fw, np.zeros(1))
        out = ch.on_sample(TelemetrySample(1, k * 4000, veh.output()[0], veh.u_mean[0],
                                           np.zeros(2)), now_s=k * dt)
        assert out is not None
        events += out.events
    assert [e for e in events if e.kind == "fault"] == []


# ----------------------------------------------------------------------------- compensation


def _bias(actuator: int, value: float, t0_s: float) -> FaultSpec:
    return FaultSpec(name=f"bias{actuator}", kind="bias", actuator=actuator, offset=value,
                     amplitude=0.0, omega_rad_s=0.0, t0_s=t0_s, t1_s=np.inf)


@pytest.mark.parametrize("which", ["paper", "synth"])
@pytest.mark.parametrize("f", [np.array([0.5, 0.0]), np.array([0.0, -0.3])])
def test_constant_fault_u_add_approaches_minus_f_faster_with_larger_gamma(which: str,
                                                                          f: np.ndarray) -> None:
    """u_add -> -f (docs/mathematics.md: K G0 = I), and closer 3 s after onset for Gamma = 10."""
    i = int(np.flatnonzero(f)[0])
    scen = dataclasses.replace(_CFG.scenario, duration_s=12.0, disturbance=(),
                               faults=(_bias(i, float(f[i]), 2.0),))
    gap = {}
    for gamma in (1.0, 10.0):
        res = simulate(_CFG.plant, _GAINS[which], _CFG.rates, [scen], _CFG.ftc, gamma=gamma)
        k3 = int(round(5.0 / _CFG.rates.dt_s))
        gap[gamma] = float(np.abs(res.u_add[k3, 0] + f).max())
        end = float(np.abs(res.u_add[-2, 0] + f).max())
        if gamma == 10.0:
            assert end < 1e-3 * max(1.0, abs(f[i])) + 3e-4 * abs(f[i])
    assert gap[10.0] < gap[1.0]


# ----------------------------------------------------------------------------- rejection


def _core_after_some_steps(cfg: VehicleConfig, gains: GainSet, steps: int = 50) -> FtcCore:
    core = FtcCore(cfg.plant, gains, 10.0, cfg.rates.dt_s, cfg.ftc.u_add_limit, y_abs_max=100.0)
    rng = np.random.default_rng(3)
    core.reset(0.0, rng.normal(size=3) * 0.1)
    for k in range(1, steps + 1):
        core.step(k * cfg.rates.dt_s, rng.normal(size=3) * 0.1, rng.normal(size=2) * 0.1)
    return core


@pytest.mark.parametrize("y,u,dt_mult", [
    (np.array([np.nan, 0, 0]), np.zeros(2), 1), (np.zeros(3), np.array([np.inf, 0]), 1),
    (np.array([0, -np.inf, 0]), np.zeros(2), 1), (np.zeros(3), np.zeros(2), 0),
    (np.zeros(3), np.zeros(2), -1), (np.array([1e3, 0, 0]), np.zeros(2), 1),
])
def test_rejected_sample_leaves_the_state_untouched(cfg: VehicleConfig,
                                                    gain_sets: dict[str, GainSet],
                                                    y: np.ndarray, u: np.ndarray,
                                                    dt_mult: int) -> None:
    core = _core_after_some_steps(cfg, gain_sets["synth"])
    mem, ua, t = core.memory.copy(), core.u_add.copy(), core.t_s
    assert t is not None
    with pytest.raises(LinkError):
        core.step(t + dt_mult * cfg.rates.dt_s, y, u)
    assert np.array_equal(core.memory, mem) and np.array_equal(core.u_add, ua) and core.t_s == t
    core.step(t + cfg.rates.dt_s, np.zeros(3), np.zeros(2))      # and it still steps
    assert core.t_s == pytest.approx(t + cfg.rates.dt_s)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seq=st.lists(st.tuples(st.lists(st.floats(-50, 50), min_size=3, max_size=3),
                              st.lists(st.floats(-50, 50), min_size=2, max_size=2)),
                    min_size=1, max_size=40))
def test_u_add_never_exceeds_its_limit(seq: list) -> None:
    core = FtcCore(_CFG.plant, _GAINS["synth"], 10.0, _CFG.rates.dt_s, _CFG.ftc.u_add_limit)
    core.reset(0.0, np.zeros(3))
    for k, (y, u) in enumerate(seq, start=1):
        out = core.step(k * _CFG.rates.dt_s, np.array(y), np.array(u))
        assert np.all(np.abs(out) <= _CFG.ftc.u_add_limit)


def test_step_allocates_nothing(cfg: VehicleConfig, gain_sets: dict[str, GainSet]) -> None:
    core = _core_after_some_steps(cfg, gain_sets["synth"])
    y, u = np.zeros((1, 3)), np.zeros((1, 2))
    t = core.t_s
    assert t is not None
    first = core.step(t + cfg.rates.dt_s, y, u)
    ids = {id(first)}
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for k in range(2, 1002):
            ret = core.step(t + k * cfg.rates.dt_s, y, u)
            if ret is not first:
                ids.add(-1)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert ids == {id(first)}
    assert after - before < 512, f"{after - before} bytes kept over 1000 steps"


@pytest.mark.parametrize("y,u", [(np.zeros(4), np.zeros(2)), (np.zeros(3), np.zeros(3))])
def test_wrong_sized_sample_raises_link_error(cfg: VehicleConfig, gain_sets: dict[str, GainSet],
                                              y: np.ndarray, u: np.ndarray) -> None:
    core = _core_after_some_steps(cfg, gain_sets["synth"])
    with pytest.raises(LinkError):
        core.step(core.t_s + cfg.rates.dt_s, y, u)  # type: ignore[operator]


def test_service_warm_up_touches_nothing_of_its_own_state(monkeypatch: pytest.MonkeyPatch) -> None:
    """Service.warm_up runs synthetic samples, corrections included, through throwaway
    objects only."""
    from pathlib import Path

    from ftc_common.config import load_vehicle_config
    from ftc_common.model.gains import load_gains
    from gcs_service.service import protocol as service_module
    from gcs_service.service.app import Service, ServiceOptions

    corrected = []
    real = service_module.encode_correction

    def counting(codec, corr):  # type: ignore[no-untyped-def]
        corrected.append(corr.t_us)
        return real(codec, corr)

    monkeypatch.setattr(service_module, "encode_correction", counting)

    root = Path(__file__).resolve().parents[2]
    cfg = load_vehicle_config(root / "config" / "vtol.toml")
    gains = load_gains(root / "config" / "gains" / "synth.toml", cfg.plant)
    svc = Service(ServiceOptions(listen=("127.0.0.1", 0), vehicles=(("127.0.0.1", 9),)), cfg, gains)
    before = (svc.codec.counters.as_dict(), svc.codec.mav.seq, svc.assembler.counters)
    svc.warm_up()
    assert corrected == [4000, 8000, 12000]           # every synthetic sample was answered
    assert svc.channels == {} and svc.address_of == {}
    assert (svc.codec.counters.as_dict(), svc.codec.mav.seq, svc.assembler.counters) == before
