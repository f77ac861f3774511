"""Offline simulation: the vehicle's dynamics and the service's core wired together without sockets.

Two engines compute the same :class:`SimResult`:

* ``engine="reference"`` steps the live processes' functions one sample at a time:
  ``VehicleDynamics.advance``, ``FtcCore.step``, ``ResidualDetector.step`` and ``limit_step``.
* ``engine="fast"`` (default, :mod:`gcs_service.sim.batch`) fuses one interval of that loop into
  one matrix per value of the parameter fault (probed from the same step functions), applies
  the limits in between, and evaluates faults, noise, outputs and the detector per chunk.

Invariants
----------
* Both engines run the same model: the vehicle's plant under its autopilot, the core, the
  vehicle's amplitude and slew limits on u_add and the residual detector; they agree to
  rounding (tests hold the fast engine to the reference to 1e-9, alarms identical).
* Batch mode runs N scenarios at once with state arrays of shape (N, .) (reference) or
  (., N) (fast). A scenario gives the same numbers alone or inside a batch (its noise comes
  from its own seeded generator, drawn in the same chunks of ``CHUNK`` samples).
* The per-step loops write into preallocated buffers; faults, disturbance and noise are
  evaluated per chunk.
* ``record`` selects the traces kept: a field not recorded is None in the result (both
  engines); the recorded ones do not depend on the selection. ``t_s`` and ``r`` are always
  set. ``f`` and ``f3`` of the fast engine may be read-only broadcast views (scenarios that
  share one fault list share its trace).
* ``workers`` (fast engine) splits the scenario axis into contiguous parts run in parallel
  processes: this one and workers forked for the others (Linux), writing into result arrays
  in anonymous shared memory (private memory for one process), which come back as ordinary
  writable arrays. The results are
  identical to one process's (each scenario's arithmetic is the same); by default as many
  processes as usable cores for a large batch, one for a small one, inside a worker process,
  or without ``os.fork``.
* No I/O (the fast engine's workers only report through a pipe each): results come back as
  arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Collection, Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, FtcSettings, Plant, Rates, Scenario
from ftc_common.model.faults import FaultSchedule, disturbance
from ftc_common.model.gains import GainSet
from ftc_common.model.discrete import reference
from ftc_common.model.closed_loop import VehicleDynamics
from ftc_common.model.guard import limit_step

from gcs_service.sim.batch import BatchSpec, shared_array, simulate_fast, workers_for
from gcs_service.core.detector import DetectorSamples
from gcs_service.core.ftc import FtcCore

FloatArray = NDArray[np.float64]

#: Time steps evaluated at once for faults, disturbance and noise.
CHUNK = 512

#: The traces a :class:`SimResult` can hold, in its field order; ``record`` picks among them.
FIELDS = ("y", "u_add", "u_mean", "e_y", "statistic", "alarm", "f", "f3")

#: The traces the campaign metrics (RMS error, peak u_add, detection) use.
METRIC_FIELDS = ("y", "u_add", "statistic", "alarm")


@dataclass(frozen=True, slots=True)
class SimResult:
    """Traces of N scenarios over T samples (time axis first).

    ``t_s`` and ``r`` are always set; each trace is None when it was not in ``record``.
    """

    t_s: FloatArray                 # (T,)
    r: FloatArray                   # (N, p)
    y: FloatArray | None            # (T, N, p) measured outputs
    u_add: FloatArray | None        # (T, N, m) correction applied over the interval after each
    #                                 sample
    u_mean: FloatArray | None       # (T, N, m) mean applied input reported with each sample
    e_y: FloatArray | None          # (T, N, p) residual
    statistic: FloatArray | None    # (T, N) detector statistic
    alarm: NDArray[np.bool_] | None  # (T, N) detector state after each sample
    f: FloatArray | None            # (T, N, m) actuator fault at the sample times
    f3: FloatArray | None           # (T, N) parameter fault at the sample times

    @property
    def error(self) -> FloatArray:
        """Tracking error e = r - y, (T, N, p)."""
        if self.y is None:
            raise ValueError("y was not recorded")
        return self.r[None] - self.y


def rms_error(res: SimResult, t0_s: float, t1_s: float) -> FloatArray:
    """RMS of e = r - y over the samples in [t0, t1] and the outputs, per scenario (N,)."""
    sel = (res.t_s >= t0_s) & (res.t_s <= t1_s)
    e = res.error[sel]
    return np.sqrt(np.mean(e**2, axis=(0, 2)))


def simulate(plant: Plant, gains: GainSet, rates: Rates, scenarios: Sequence[Scenario],
             ftc: FtcSettings, *, gamma: float | FloatArray | None = None, enabled: bool = True,
             detector: DetectorSettings | None = None, disturbance_phase: FloatArray | None = None,
             engine: str = "fast", record: Collection[str] | None = None,
             workers: int | None = None) -> SimResult:
    """Run N scenarios of equal duration through the closed loop, in lockstep.

    Parameters
    ----------
    gamma : Gamma of (39); default ``ftc.gamma`` (per input).
    enabled : False runs the observer and detector but applies no correction ("no FTC").
    detector : settings of the residual detector; None skips it (statistic stays 0).
    disturbance_phase : (N, k) extra phase of each disturbance term per scenario.
    engine : "fast" (fused per-step map, the default) or "reference" (the live step functions).
    record : the traces to keep, among :data:`FIELDS`; None (default) keeps all of them. The
        others are None in the result (e.g. :data:`METRIC_FIELDS` for campaign metrics).
    workers : processes of the fast engine, each on a contiguous part of the scenario axis:
        this one, and a worker forked for each other part, all writing into result arrays in
        anonymous shared memory. The results do not depend on it. None (default) chooses
        (:func:`gcs_service.sim.batch.workers_for`): the usable cores, but one process for a small
        batch (below 2.5e5 scenario-samples N * T, or fewer than 128 scenarios), inside a
        worker process already (the engine's or a ``multiprocessing`` child's), and without
        ``os.fork`` (not Linux), where any value means one process. Below 1 is a ValueError.
        The reference engine ignores it.
    """
    if engine not in ("fast", "reference"):
        raise ValueError(f"unknown engine {engine!r} (expected 'fast' or 'reference')")
    keep = frozenset(FIELDS if record is None else record)
    unknown = keep - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown field(s) to record {sorted(unknown)} (expected some of "
                         f"{FIELDS})")
    N = len(scenarios)
    dt = rates.dt_s
    durations = {s.duration_s for s in scenarios}
    if len(durations) != 1:
        raise ValueError("batch scenarios must share one duration")
    T = int(round(durations.pop() / dt)) + 1
    m, p = plant.m, plant.p
    t = np.arange(T) * dt
    refs: dict[bytes, FloatArray] = {}                 # reference() once per distinct u_ref
    rows = []
    for s in scenarios:
        key = np.asarray(s.u_ref, float).tobytes()
        if key not in refs:
            refs[key] = reference(plant, s.u_ref)
        rows.append(refs[key])
    r = np.stack(rows)
    dist_terms = scenarios[0].disturbance
    if any(s.disturbance != dist_terms for s in scenarios):
        raise ValueError("batch scenarios must share one disturbance model "
                         "(vary it with disturbance_phase)")
    gamma_ = ftc.gamma if gamma is None else gamma
    if engine == "fast":
        return _simulate_fast(plant, gains, rates, scenarios, ftc, gamma_, enabled, detector,
                              disturbance_phase, T, t, r, keep, workers_for(N, T, workers))
    x0 = np.stack([s.x0 for s in scenarios])
    veh = VehicleDynamics(plant, gains.Kx, gains.Kr, r, rates, gains.autopilot, x0)
    core = FtcCore(plant, gains, gamma_, dt, ftc.u_add_limit,
                   enabled=enabled, batch=N)
    det = None
    if detector is not None:
        det = DetectorSamples.of(detector, dt, p).detector(batch=N)
    schedule = FaultSchedule([s.faults for s in scenarios], m)
    rngs = [np.random.default_rng(s.seed) for s in scenarios]
    noise_std = np.stack([s.sensor_noise_std for s in scenarios])     # (N, p)
    noisy = bool(np.any(noise_std > 0))
    limit = ftc.u_add_limit
    max_step = ftc.u_add_rate_limit_per_s * dt

    out_y = np.empty((T, N, p))
    out_u = np.zeros((T, N, m))
    out_um = np.empty((T, N, m))
    out_e = np.empty((T, N, p))
    out_s = np.zeros((T, N))
    out_a = np.zeros((T, N), dtype=bool)
    f_s, f3_s = schedule.evaluate(t)

    n_sub = veh.n_sub
    d = plant.D.shape[1]
    applied = np.zeros((N, m))
    for c0 in range(0, T, CHUNK):
        c1 = min(T, c0 + CHUNK)
        # Faults and disturbance of the intervals ending at samples c0..c1-1 (interval k runs
        # from t[k-1] to t[k]); interval 0 does not exist and is never used.
        ks = np.arange(c0, c1)
        starts = (ks - 1) * dt
        sub_t = starts[:, None] + (np.arange(n_sub) + 0.5) * (dt / n_sub)      # (C, n_sub)
        f_sub, _ = schedule.evaluate(sub_t.ravel())                            # (C*n_sub, N, m)
        w_sub = disturbance(dist_terms, sub_t.ravel(), disturbance_phase)  # (M,) or (M, N)
        w_sub = np.broadcast_to(w_sub.reshape(sub_t.size, -1, 1), (sub_t.size, N, d))
        fw = np.concatenate([f_sub.reshape(c1 - c0, n_sub, N, m),
                             w_sub.reshape(c1 - c0, n_sub, N, d)], axis=3)
        fw = np.ascontiguousarray(fw.transpose(0, 2, 1, 3).reshape(c1 - c0, N, n_sub * (m + d)))
        _, f3_mid = schedule.evaluate(starts + 0.5 * dt)                       # (C, N)
        if noisy:
            noise = np.stack([g.standard_normal((c1 - c0, p)) for g in rngs], axis=1) * noise_std
        for i, k in enumerate(ks):
            if k > 0:
                applied = limit_step(applied, core.u_add, limit, max_step)
                out_u[k - 1] = applied
                veh.advance(applied, fw[i], f3_mid[i])
            y = veh.output()
            if noisy:
                y = y + noise[i]
            out_y[k] = y
            out_um[k] = veh.u_mean
            if k == 0:
                core.reset(0.0, y)
            else:
                core.step(k * dt, y, veh.u_mean)
            out_e[k] = core.e_y
            if det is not None:
                out_s[k] = det.step(core.e_y)
                out_a[k] = det.alarm
    out_u[T - 1] = limit_step(applied, core.u_add, limit, max_step)
    full = dict(y=out_y, u_add=out_u, u_mean=out_um, e_y=out_e, statistic=out_s, alarm=out_a,
                f=f_s, f3=f3_s)
    return SimResult(t_s=t, r=r, **{k: (v if k in keep else None) for k, v in full.items()})


def _simulate_fast(plant: Plant, gains: GainSet, rates: Rates, scenarios: Sequence[Scenario],
                   ftc: FtcSettings, gamma: float | FloatArray, enabled: bool,
                   detector: DetectorSettings | None, disturbance_phase: FloatArray | None,
                   T: int, t: FloatArray, r: FloatArray, keep: frozenset[str], workers: int
                   ) -> SimResult:
    N = len(scenarios)
    m, p = plant.m, plant.p
    # The traces live in anonymous memory (zero-filled), shared when worker processes write
    # into it; without a detector, statistic and alarm stay zero.
    shapes = {"y": ((T, N, p), float), "u_add": ((T, N, m), float),
              "u_mean": ((T, N, m), float), "e_y": ((T, N, p), float),
              "statistic": ((T, N), float), "alarm": ((T, N), bool)}
    out = {name: shared_array(shape, dtype, shared=workers > 1)
           for name, (shape, dtype) in shapes.items() if name in keep}
    schedule = FaultSchedule([s.faults for s in scenarios], m)
    spec = BatchSpec(plant, gains, rates, gamma, ftc.u_add_limit, ftc.u_add_rate_limit_per_s,
                     enabled, detector, T, CHUNK)
    simulate_fast(spec, scenarios, disturbance_phase, r,
                  {k: v for k, v in out.items() if k not in ("statistic", "alarm")
                   or detector is not None}, workers=workers, schedule=schedule)
    f_s = f3_s = None
    if "f" in keep or "f3" in keep:
        # One trace per distinct fault list, spread to its scenarios without copies when
        # they all share it.
        fg, f3g = schedule.evaluate_groups(t)
        if schedule.n_groups == 1:
            f_s, f3_s = np.broadcast_to(fg, (T, N, m)), np.broadcast_to(f3g, (T, N))
        else:
            f_s, f3_s = np.take(fg, schedule.group, axis=1), np.take(f3g, schedule.group, axis=1)
    return SimResult(t_s=t, r=r, y=out.get("y"), u_add=out.get("u_add"),
                     u_mean=out.get("u_mean"), e_y=out.get("e_y"),
                     statistic=out.get("statistic"), alarm=out.get("alarm"),
                     f=f_s if "f" in keep else None, f3=f3_s if "f3" in keep else None)
