"""Batch simulation throughput: simulate()'s fast engine, its reference engine, python-control.

Scenario: the paper scenario of config/vtol.toml (f1, f2 on the actuators, the parameter fault
f3), gains config/gains/synth.toml, Gamma = 10, the calibrated detector, sensor noise on, one
seed per scenario. Throughput is scenario-samples per second: N * samples / wall time.

The fast engine is timed recording every trace of SimResult (the default) and recording only
what the campaign metrics use (``record=METRIC_FIELDS``: y, u_add, statistic, alarm), each in
one process (``workers=1``) and with the workers of ``--workers`` (default: simulate()'s
automatic choice, the usable cores for a batch this size), the two alternating run by run so
that their ratio is measured on the same machine state. All keep at least the outputs y that
python-control returns; the table says what each row records and how many processes ran it.

The python-control alternative is the same linear closed loop (plant under the autopilot,
observer, Delta-e filter, u_add; no limits, no detector) as a discrete state-space system per
value of f3, run with ``control.forced_response`` scenario by scenario and segment by segment
(f3 changes the system at 30 s and 40 s); its inputs are the noise, faults, disturbance and
reference of each scenario. Its matrices are the fast engine's fused map, so on a scenario
where the limits do not bind its outputs agree with ours to rounding.

    python bench/bench_batch.py --scenarios 1000 --duration 60 --runs 5 --json out.json
    python bench/bench_batch.py --workers 2
    python bench/bench_batch.py --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import print_machine  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.model.faults import FaultSchedule, disturbance  # noqa: E402
from ftc_common.model.gains import load_gains  # noqa: E402
from ftc_common.model.discrete import reference  # noqa: E402
from gcs_service.sim import batch  # noqa: E402
from gcs_service.core.detector import detector_for  # noqa: E402
from gcs_service.core.ftc import FtcCore  # noqa: E402
from gcs_service.sim.simulate import CHUNK, FIELDS, METRIC_FIELDS, simulate  # noqa: E402
from ftc_common.model.closed_loop import substeps  # noqa: E402

GAMMA = 10.0
NOISE_STD = 0.002


def scenarios(cfg, n: int, duration_s: float, noise: float = NOISE_STD):  # type: ignore[no-untyped-def]
    return [dataclasses.replace(cfg.scenario, duration_s=duration_s, seed=1000 + i,
                                sensor_noise_std=np.full(cfg.plant.p, noise))
            for i in range(n)]


class ControlLoop:
    """The linear closed loop of one scenario as python-control systems, one per f3 value.

    State z_k = [x, x^, De, u_add] after sample k; input u_k = [v_k, v_{k+1}, f and w at the
    substeps of interval k+1, Kr r]; outputs [y_k, e_y_k].
    """

    def __init__(self, cfg, gains) -> None:  # type: ignore[no-untyped-def]
        import control
        self.control = control
        self.cfg, self.gains = cfg, gains
        P = cfg.plant
        self.n, self.m, self.p = P.n, P.m, P.p
        self.n_sub = substeps(cfg.rates, gains.autopilot)
        self.lay = batch.Layout(P.n, P.m, P.p, self.n_sub, P.D.shape[1])
        self.core = FtcCore(P, gains, GAMMA, cfg.rates.dt_s, None, batch=self.lay.n_probe,
                            y_abs_max=np.inf)
        self.systems: dict[float, object] = {}

    def system(self, f3: float):  # type: ignore[no-untyped-def]
        sysd = self.systems.get(f3)
        if sysd is None:
            lay, S, p = self.lay, self.lay.n_state, self.p
            M = batch.fused_map(self.cfg.plant, self.gains, self.cfg.rates, self.core, f3, lay)
            Mt = M.T                                          # column form
            A = Mt[:S, :S]
            B = Mt[:S, S:]                                    # [vprev, v, f, w, uref] -> z_k
            # y_k = C x_k + v_k and e_y_k = y_k - C x^_k, with v_k the input's first block.
            C = np.zeros((2 * p, S))
            D = np.zeros((2 * p, B.shape[1]))
            Cp = self.cfg.plant.C
            C[:p, :self.n] = Cp
            C[p:, :self.n] = Cp
            C[p:, self.n:2 * self.n] = -Cp
            D[:p, :p] = np.eye(p)
            D[p:, :p] = np.eye(p)
            sysd = self.control.ss(A, B, C, D, self.cfg.rates.dt_s)
            self.systems[f3] = sysd
        return sysd

    def inputs(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
        """Input sequence (n_in, T), f3 of each interval (T,), initial state."""
        cfg, dt, n_sub, m, p = self.cfg, self.cfg.rates.dt_s, self.n_sub, self.m, self.p
        T = int(round(s.duration_s / dt)) + 1
        rng = np.random.default_rng(s.seed)
        v = np.concatenate([rng.standard_normal((min(CHUNK, T - c0), p))
                            for c0 in range(0, T, CHUNK)]) * s.sensor_noise_std      # (T, p)
        sched = FaultSchedule([s.faults], m)
        k = np.arange(1, T + 1)                    # u_k feeds interval k+1
        sub_t = ((k - 1)[:, None] * dt + (np.arange(n_sub) + 0.5) * dt / n_sub).ravel()
        f, _ = sched.evaluate(sub_t)
        w = disturbance(s.disturbance, sub_t)
        _, f3 = sched.evaluate((k - 0.5) * dt)
        r = reference(cfg.plant, s.u_ref)
        uref = np.broadcast_to(self.gains.Kr @ r, (T, m))
        v_next = np.vstack([v[1:], np.zeros((1, p))])
        U = np.hstack([v, v_next, f[:, 0, :].reshape(T, n_sub * m), w.reshape(T, n_sub), uref]).T
        # Initial state: FtcCore.reset on y0, u_add = -Gamma K e_y0 unclamped.
        Cp = cfg.plant.C
        y0 = Cp @ s.x0 + v[0]
        xh = np.linalg.pinv(Cp) @ y0
        a0 = -(self.core.Gamma @ self.gains.K) @ (y0 - Cp @ xh)
        z0 = np.concatenate([s.x0, xh, np.zeros(self.n), a0])
        return U, f3[:, 0], z0

    def run(self, U: np.ndarray, f3: np.ndarray, z0: np.ndarray) -> np.ndarray:
        """forced_response over the segments of constant f3; outputs (2p, T)."""
        T = U.shape[1]
        out = np.empty((2 * self.p, T))
        cuts = np.flatnonzero(np.diff(f3) != 0) + 1
        edges = [0, *cuts.tolist(), T]
        z = z0
        for a, b in zip(edges[:-1], edges[1:]):
            # Samples a..b-1 with the system of intervals a+1..b (f3 of u_a .. u_{b-1}).
            sysd = self.system(float(f3[a]))
            n = b - a
            res = self.control.forced_response(
                sysd, timepts=np.arange(n + 1) * self.cfg.rates.dt_s,
                inputs=np.hstack([U[:, a:b], U[:, b - 1:b]]), initial_state=z,
                return_states=True)
            out[:, a:b] = res.outputs[:, :n]
            z = res.states[:, n]
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per scenario")
    ap.add_argument("--runs", type=int, default=5,
                    help="runs of the fast engine per recorded set (median)")
    ap.add_argument("--workers", type=int, default=None,
                    help="processes of the fast engine (default: simulate()'s automatic "
                         "choice); it is also timed with one")
    ap.add_argument("--reference-runs", type=int, default=1)
    ap.add_argument("--control-scenarios", type=int, default=50,
                    help="scenarios timed with python-control (extrapolated per scenario)")
    ap.add_argument("--control-runs", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    args = ap.parse_args()
    if args.quick:
        args.scenarios, args.duration, args.runs = 100, 10.0, 2
        args.control_scenarios, args.control_runs = 5, 1

    machine = print_machine("control", "scipy")
    cfg = load_vehicle_config(ROOT / "config" / "vtol.toml")
    gains = load_gains(ROOT / "config" / "gains" / "synth.toml", cfg.plant)
    det = detector_for(cfg, gains)
    scen = scenarios(cfg, args.scenarios, args.duration)
    N = len(scen)
    T = int(round(args.duration / cfg.rates.dt_s)) + 1
    samples = N * T
    workers = batch.workers_for(N, T, args.workers)
    print(f"scenario: paper (f1, f2, f3), gains synth, Gamma {GAMMA:g}, detector threshold "
          f"{det.threshold:.3g}, noise std {NOISE_STD}; N = {N}, T = {T} samples "
          f"({args.duration:g} s at {cfg.rates.telemetry_rate_hz:g} Hz)")
    print(f"fast engine: {workers} worker process(es) "
          f"({'--workers' if args.workers is not None else 'automatic'}; "
          f"{batch.usable_cores()} usable cores), and 1 for comparison")

    def timed(engine: str, record=None,  # type: ignore[no-untyped-def]
              n_workers=None) -> tuple[float, object]:
        kw = {} if engine == "reference" else {"workers": n_workers}
        t0 = time.perf_counter()
        res = simulate(cfg.plant, gains, cfg.rates, scen, cfg.ftc, gamma=GAMMA, detector=det,
                       engine=engine, record=record, **kw)
        return time.perf_counter() - t0, res

    walls: dict[str, list[float]] = {"fast_1": [], "fast": [], "fast_metrics_1": [],
                                     "fast_metrics": [], "reference": [], "control": []}
    res = None
    for key, record in (("fast", None), ("fast_metrics", METRIC_FIELDS)):
        for _ in range(args.runs):
            for k_, n_workers in ((key + "_1", 1), (key, workers)):
                res = None
                w, res = timed("fast", record, n_workers)
                walls[k_].append(w)
                print(f"  fast engine, record {'all' if record is None else '+'.join(record)}, "
                      f"{n_workers} process(es): {w:.3f} s", flush=True)
    for _ in range(args.reference_runs):
        res = None
        w, res = timed("reference")
        walls["reference"].append(w)
        print(f"  reference engine: {w:.3f} s", flush=True)
    del res

    loop = ControlLoop(cfg, gains)
    k = min(args.control_scenarios, N)
    prepared = [loop.inputs(s) for s in scen[:k]]
    loop.run(*prepared[0])                                    # build the systems once
    for _ in range(args.control_runs):
        t0 = time.perf_counter()
        for U, f3, z0 in prepared:
            loop.run(U, f3, z0)
        w = (time.perf_counter() - t0) / k * N              # extrapolated to N scenarios
        walls["control"].append(w)
        print(f"  python-control forced_response: {w / N * 1e3:.1f} ms per scenario", flush=True)

    # Agreement: a noise-free and a noisy scenario, limits checked not to bind.
    checks = []
    for noise in (0.0, NOISE_STD):
        s = scenarios(cfg, 1, args.duration, noise)[0]
        ours = simulate(cfg.plant, gains, cfg.rates, [s], cfg.ftc, gamma=GAMMA, detector=det)
        ms = cfg.ftc.u_add_rate_limit_per_s * cfg.rates.dt_s
        binds = bool(np.any(np.abs(ours.u_add) >= cfg.ftc.u_add_limit * (1 - 1e-12)) or
                     np.any(np.abs(np.diff(ours.u_add, axis=0)) >= ms * (1 - 1e-12)))
        yo = loop.run(*loop.inputs(s))
        dy = float(np.abs(yo[:3].T - ours.y[:, 0]).max())
        de = float(np.abs(yo[3:].T - ours.e_y[:, 0]).max())
        checks.append({"noise_std": noise, "limits_bind": binds, "max_abs_diff_y": dy,
                       "max_abs_diff_e_y": de})
        print(f"  check vs python-control (noise {noise}): limits bind: {binds}; "
              f"max |dy| = {dy:.2e}, max |de_y| = {de:.2e}")

    med = {k_: statistics.median(v) for k_, v in walls.items() if v}
    rate = {k_: samples / v for k_, v in med.items()}
    print()
    fast = "simulate(engine='fast')"
    labels = {"fast_1": fast, "fast": fast, "fast_metrics_1": fast, "fast_metrics": fast,
              "reference": "simulate(engine='reference')",
              "control": "python-control forced_response"}
    procs = {"fast_1": 1, "fast": workers, "fast_metrics_1": 1, "fast_metrics": workers,
             "reference": 1, "control": 1}
    every, metric = "all: " + ", ".join(FIELDS), ", ".join(METRIC_FIELDS)
    records = {"fast_1": every, "fast": every, "fast_metrics_1": metric, "fast_metrics": metric,
               "reference": every, "control": "outputs y, e_y (states returned, not kept)"}
    print(f"{'engine':<32}{'processes':>10}{'scenario-samples/s':>20}{'vs python-control':>19}"
          "  records")
    for k_ in ("fast_1", "fast", "fast_metrics_1", "fast_metrics", "reference", "control"):
        if k_ in rate:
            print(f"{labels[k_]:<32}{procs[k_]:>10}{rate[k_]:>20.3e}"
                  f"{rate[k_] / rate['control']:>18.1f}x  {records[k_]}")
    speedup = {k_: rate[k_] / rate[k_ + "_1"] for k_ in ("fast", "fast_metrics")
               if k_ in rate and k_ + "_1" in rate}
    if speedup:
        print(f"{workers} processes vs 1: " + ", ".join(
            f"{v:.2f}x ({'all traces' if k_ == 'fast' else 'metric traces'})"
            for k_, v in speedup.items()))
    print(f"(medians: {args.runs} runs per fast row, {args.reference_runs} reference, "
          f"{args.control_runs} python-control; python-control timed on {k} scenarios and "
          f"extrapolated to {N}; python-control runs no limits and no detector)")

    if args.json is not None:
        args.json.write_text(json.dumps({
            "machine": machine, "scenarios": N, "samples_per_scenario": T,
            "duration_s": args.duration, "gamma": GAMMA, "noise_std": NOISE_STD,
            "walls_s": walls, "median_wall_s": med, "scenario_samples_per_s": rate,
            "records": records, "workers": workers, "workers_arg": args.workers,
            "processes": procs, "speedup_vs_one_process": speedup,
            "ratio_vs_control": {k_: rate[k_] / rate["control"] for k_ in rate},
            "control_scenarios_timed": k, "checks": checks,
        }, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
