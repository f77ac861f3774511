"""The closed loop with the correction held back d telemetry intervals, with or without the state
predictor: the offline reference of what a lockstep run with SIM_CORR_DELAY_N = d does.

Each interval, as the live loop: the vehicle applies the correction in force through its guard
(``limit_step``: clamp, slew), the plant advances (faults and disturbance at the substep
midpoints, f3 at the interval midpoint, as ``gcs_service.sim.simulate``), the service's core
steps on the sample, and the correction it sends (the law's, or the predictor's for the delay)
joins a queue that releases it d intervals later. A lost correction (``loss_up``, seeded)
leaves the one before in force, as the vehicle's guard does.

Invariants
----------
* No I/O. Delay 0 without loss is the reference engine of ``gcs_service.sim.simulate``.
* The predictor is used only for d > 0, as the service does.

``causal_floor`` is the bound no corrector can beat: the run without delay everywhere, except
over the first round trip after each fault onset, where it is the run without compensation.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import VehicleConfig
from ftc_common.model.closed_loop import VehicleDynamics
from ftc_common.model.discrete import reference
from ftc_common.model.faults import FaultSchedule, disturbance
from ftc_common.model.gains import GainSet
from ftc_common.model.guard import limit_step
from gcs_service.core.ftc import FtcCore, gamma_matrix
from gcs_service.core.predictor import DelayPredictor, predictor_model

FloatArray = NDArray[np.float64]

__all__ = ["DelayedRuns", "causal_floor", "delayed_scenario", "run_delayed"]


def run_delayed(cfg: VehicleConfig, gains: GainSet, *, delay: int, predictor: bool,
                gamma: float = 10.0, enabled: bool = True, t_end_s: float | None = None,
                loss_up: float = 0.0, seed: int = 0, law: str | None = None
                ) -> tuple[FloatArray, FloatArray]:
    """(t (T,), y (T, p)) of the configuration's scenario with a correction delay of ``delay``
    intervals; ``enabled`` False runs without compensation; ``law`` the predictor's (None: the
    configuration's ``ftc.predictor_law``)."""
    P, rates, sc = cfg.plant, cfg.rates, cfg.scenario
    dt = rates.dt_s
    T = round((sc.duration_s if t_end_s is None else t_end_s) / dt) + 1
    r = reference(P, sc.u_ref)
    veh = VehicleDynamics(P, gains.Kx, gains.Kr, r[None], rates, gains.autopilot, sc.x0[None])
    core = FtcCore(P, gains, gamma_matrix(gamma, P.m), dt, cfg.ftc.u_add_limit,
                   enabled=enabled)
    pred = (DelayPredictor(predictor_model(P, gains, rates,
                                           law=law or cfg.ftc.predictor_law), dt, cfg.ftc.u_add_limit,
                           max_delay=max(delay, 1))
            if predictor and delay > 0 and enabled else None)
    sched = FaultSchedule([sc.faults], P.m)
    rng = np.random.default_rng(seed)
    lim, max_step = cfg.ftc.u_add_limit, cfg.ftc.u_add_rate_limit_per_s * dt
    n_sub = veh.n_sub
    t = np.arange(T) * dt
    ys = np.empty((T, P.p))
    queue: deque[FloatArray] = deque(np.zeros(P.m) for _ in range(delay))
    in_force = np.zeros(P.m)
    applied = np.zeros(P.m)
    dt_us = round(dt * 1e6)
    for k in range(T):
        if k > 0:
            applied = limit_step(applied, in_force, lim, max_step)
            start = (k - 1) * dt
            sub = start + (np.arange(n_sub) + 0.5) * (dt / n_sub)
            f, _ = sched.evaluate(sub)
            w = disturbance(sc.disturbance, sub).reshape(n_sub, -1)
            fw = np.concatenate([f[:, 0, :], w], axis=1).reshape(1, -1)
            _, f3 = sched.evaluate(np.array([start + 0.5 * dt]))
            veh.advance(applied[None], fw, f3[:, 0])
        y = veh.output()
        ys[k] = y[0]
        if k == 0:
            core.reset(0.0, y)
        else:
            core.step(k * dt, y, veh.u_mean)
        c = core.u_add[0].copy()
        if pred is not None:
            c = pred.step(k * dt_us, c, delay)
        sent = None if (loss_up > 0 and rng.random() < loss_up) else c
        queue.append(sent)  # type: ignore[arg-type]
        nxt = queue.popleft()
        if nxt is not None:
            in_force = nxt
    return t, ys


def causal_floor(t: FloatArray, e_base: FloatArray, e_open: FloatArray, onsets: Sequence[float],
                 round_trip_s: float) -> FloatArray:
    """The error trace of the causal floor: ``e_base`` (the run without delay) everywhere but
    over [onset, onset + round trip) of each onset, where it is ``e_open`` (no compensation)."""
    e = np.array(e_base, dtype=float, copy=True)
    for t0 in onsets:
        sel = (t >= t0) & (t < t0 + round_trip_s)
        e[sel] = e_open[sel]
    return e


@dataclass
class DelayedRuns:
    """RMS per fault window of several (delay, predictor) runs of one scenario."""

    windows: list[tuple[str, float, float]]
    rms_by_run: dict[tuple[int, bool], dict[str, float]] = field(default_factory=dict)

    def rms(self, window: str, delay: int, predictor: bool) -> float:
        return self.rms_by_run[(delay, predictor)][window]


def _rms(t: FloatArray, e: FloatArray, windows: list[tuple[str, float, float]]
         ) -> dict[str, float]:
    out = {}
    for name, t0, t1 in windows:
        sel = (t >= t0) & (t <= t1)
        if sel.any():
            out[name] = float(np.sqrt(np.mean(e[sel] ** 2)))
    return out


def delayed_scenario(cfg: VehicleConfig, gains: GainSet, *, delays: Sequence[int],
                     predictor: Sequence[bool], gamma: float = 10.0,
                     t_end_s: float | None = None) -> DelayedRuns:
    """Every (delay, predictor) of the configuration's scenario (the predictor is not run at
    delay 0, which is the loop without delay either way)."""
    sc = cfg.scenario
    end = sc.duration_s if t_end_s is None else t_end_s
    windows = [(f.name, f.t0_s, min(f.t1_s, sc.duration_s)) for f in sc.faults if f.t0_s < end]
    r = reference(cfg.plant, sc.u_ref)
    out = DelayedRuns(windows)
    for d in delays:
        for p in predictor:
            if d == 0 and p:
                out.rms_by_run[(0, True)] = out.rms_by_run.get((0, False)) or {}
                continue
            t, y = run_delayed(cfg, gains, delay=d, predictor=p, gamma=gamma, t_end_s=end)
            out.rms_by_run[(d, p)] = _rms(t, r[None] - y, windows)
    if (0, True) in out.rms_by_run and not out.rms_by_run[(0, True)]:
        out.rms_by_run[(0, True)] = out.rms_by_run[(0, False)]
    return out
