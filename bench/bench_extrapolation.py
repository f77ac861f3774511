"""The state predictor's laws against each other: the estimate held, or extrapolated along its slope.

    python bench/bench_extrapolation.py [--draws 10]

The shipped predictor (``gcs_service.core.predictor``, law "slope") extrapolates the law's
estimate u^_k along its slope v_k = (u^_k - u^_{k-N}) / N, at most J intervals ahead (N = 10,
J = 25: 40 ms and 100 ms at 250 Hz), in the correction and in the displacement's prediction:
c_k = u^_k + min(d, J) v_k - K_c (dx_{k+d|k} - R_d v_k), R_d = sum_j min(j, J)
Phi^{d-1-j} Gamma_u. It is measured here against

* the held law (``--predictor-law held``): v = 0, the estimate held over the delay;
* the slope in the correction alone: c_k = u^_k + min(d, J) v_k - K_c dx_{k+d|k}.

A slope is taken only between two samples that each followed their predecessor (the sample
after a telemetry gap carries the estimate of bridged samples), the last one otherwise.

It prints (1) the paper scenario offline (``gcs_service.sim.delayed``, a constant delay of
12, 25, 50 and 75 intervals, synthesized gains, Gamma = 10): the f1 / f2 / f3 RMS ratio to the
run without delay for each law; (2) offline, the held law run as if the delay were d + l
intervals when it is d (a lead: the displacement's bookkeeping and its prediction both use
d + l), l = 0, 1, 2, 5; (3) the loop in memory on the seeded netem model of
``tests/link_sim.py`` on the lossy link of ``tests/unit/test_lossy_link.py`` (10 % loss,
20 +/- 10 ms each way) and at 50 +/- 5 ms each way (the protocol and the sans-I/O vehicle, a
0.5 bias on delta_l at 4 s): the RMS error over the fault, the range of the applied correction
in the half second after the onset and the largest |u_add + f| from 2 s after it; (4) the
weight of the slope in the correction, min(d, J), against its weight through K_c in the
displacement, the largest singular value of K_c R_d; (5) the paper scenario in memory
(``bench/bench_loss.py --in-memory``) at 50 +/- 5 ms each way over ``--draws`` seed pairs
(default 10), for each law.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from _machine import print_machine  # noqa: E402

import gcs_service.core.channel as channel_mod  # noqa: E402
import gcs_service.sim.delayed as delayed_mod  # noqa: E402
from ftc_common.config import load_vehicle_config  # noqa: E402
from ftc_common.io.netem import NetemSpec  # noqa: E402
from ftc_common.model.discrete import reference  # noqa: E402
from ftc_common.model.gains import load_gains  # noqa: E402
from gcs_service.core.predictor import (DelayPredictor, PredictorModel,  # noqa: E402
                                        predictor_model)

LAWS = ("held", "correction", "displacement")
"""The held law, the slope in the correction alone, and in the displacement too (shipped)."""
LEADS = (0, 1, 2, 5)
"""Leads of the held law measured offline."""


class CorrectionOnly(PredictorModel):
    """The slope law's model with the slope in the correction alone: W_d = min(d, J) I."""

    def slope_weight(self, d: int) -> np.ndarray:
        assert self.slope is not None
        return min(d, self.slope[1]) * np.eye(self.m)


class CorrectionPredictor(DelayPredictor):
    """The shipped predictor on a slope model whose slope enters the correction alone."""

    def __init__(self, model: PredictorModel, dt_s: float, u_add_limit: Any = None,
                 max_delay: int = 2500) -> None:
        super().__init__(CorrectionOnly(model.Phi, model.Gu, model.Kc, model.slope), dt_s,
                         u_add_limit, max_delay)


def leading(lead: int) -> type[DelayPredictor]:
    """The predictor, told a delay ``lead`` intervals longer than the one measured."""

    class Leading(DelayPredictor):
        def __init__(self, model: PredictorModel, dt_s: float, u_add_limit: Any = None,
                     max_delay: int = 2500) -> None:
            super().__init__(model, dt_s, u_add_limit, max_delay + lead)

        def step(self, t_us: int, u_hat: Any, d: int) -> np.ndarray:
            return super().step(t_us, u_hat, d + lead if d else 0)

    return Leading


@contextmanager
def law_in_force(law: str) -> Iterator[str]:
    """The offline loop and the service's channels build the predictor of ``law``; yields the
    predictor law (``--predictor-law``) its model is built with."""
    cls = (CorrectionPredictor if law == "correction" else
           leading(int(law[4:])) if law.startswith("lead") else DelayPredictor)
    modules = (delayed_mod, channel_mod)
    saved = [getattr(m, "DelayPredictor") for m in modules]
    for m in modules:
        setattr(m, "DelayPredictor", cls)
    try:
        yield "held" if law == "held" or law.startswith("lead") else "slope"
    finally:
        for m, old in zip(modules, saved):
            setattr(m, "DelayPredictor", old)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=10,
                    help="seed pairs of the in-memory paper scenario (0: skip it)")
    draws = ap.parse_args(argv).draws
    from link_sim import DURATION_S, FAULT, LOSSY, SERVICE_SEED, VEHICLE_SEED, run_link

    print_machine("pymavlink")
    cfg = load_vehicle_config(ROOT / "config" / "vtol.toml")
    gains = load_gains(ROOT / "config" / "gains" / "synth.toml", cfg.plant)
    r = reference(cfg.plant, cfg.scenario.u_ref)
    sc = cfg.scenario
    windows = [(f.name, f.t0_s, min(f.t1_s, sc.duration_s)) for f in sc.faults]

    def rms(t: np.ndarray, y: np.ndarray) -> dict[str, float]:
        e = r[None] - y
        return {n: float(np.sqrt(np.mean(e[(t >= a) & (t <= b)] ** 2))) for n, a, b in windows}

    N, J = predictor_model(cfg.plant, gains, cfg.rates).slope or (0, 0)
    t, y0 = delayed_mod.run_delayed(cfg, gains, delay=0, predictor=False)
    base = rms(t, y0)
    print(f"\noffline, the paper scenario: f1 / f2 / f3 RMS ratio to the run without delay "
          f"(N = {N}, J = {J})")
    print(f"{'round trip':>12} " + " ".join(f"{law:>24}" for law in LAWS))
    for d in (12, 25, 50, 75):
        cells = []
        for law in LAWS:
            with law_in_force(law) as mlaw:
                _, y = delayed_mod.run_delayed(cfg, gains, delay=d, predictor=True, law=mlaw)
            got = rms(t, y)
            cells.append(" / ".join(f"{got[n] / base[n]:.3f}" for n, _, _ in windows))
        print(f"{d * cfg.rates.dt_s * 1e3:9.0f} ms " + " ".join(f"{c:>24}" for c in cells))

    print("\noffline, held, run as if the delay were d + l intervals when it is d (a lead): "
          "f1 / f2 / f3 ratio")
    print(f"{'round trip':>12} " + " ".join(f"{f'l = {lead}':>24}" for lead in LEADS))
    for d in (25, 50):
        cells = []
        for lead in LEADS:
            with law_in_force(f"lead{lead}") as mlaw:
                _, y = delayed_mod.run_delayed(cfg, gains, delay=d, predictor=True, law=mlaw)
            got = rms(t, y)
            cells.append(" / ".join(f"{got[n] / base[n]:.3f}" for n, _, _ in windows))
        print(f"{d * cfg.rates.dt_s * 1e3:9.0f} ms " + " ".join(f"{c:>24}" for c in cells))

    lossless = run_link(cfg, gains, None, None)
    base_rms = lossless.rms(cfg, FAULT[2], DURATION_S)
    print(f"\nin memory (tests/link_sim.py): RMS over the fault ({base_rms:.4f} lossless), the "
          f"applied correction on delta_l {FAULT[2]:g} to {FAULT[2] + 0.5:g} s, and the largest "
          f"|u_add + f| from {FAULT[2] + 2:g} s on")
    for spec in (LOSSY, "loss=0,delay=50ms,jitter=5ms"):
        print(f"  {spec} each way")
        for law in LAWS:
            with law_in_force(law) as mlaw:
                run = run_link(cfg, gains, NetemSpec.parse(f"{spec},seed={VEHICLE_SEED}"),
                               NetemSpec.parse(f"{spec},seed={SERVICE_SEED}"),
                               predictor_law=mlaw)
            sel = (run.t >= FAULT[2]) & (run.t < FAULT[2] + 0.5)
            u = run.u_applied[sel, FAULT[0]]
            late = np.abs(run.u_applied[run.t >= FAULT[2] + 2.0, FAULT[0]] + FAULT[1]).max()
            got = run.rms(cfg, FAULT[2], DURATION_S)
            print(f"    {law:>12}: RMS {got:.4f} ({got / base_rms:.2f}x), applied "
                  f"{u.min():+.2f} to {u.max():+.2f} (fault {FAULT[1]:g}), then |u_add + f| "
                  f"<= {late:.4f}")

    model = predictor_model(cfg.plant, gains, cfg.rates)
    d = 24
    kcr = model.slope_weight(d) - min(d, J) * np.eye(model.m)
    print(f"\nthe slope's weight at d = {d}: {min(d, J)} in the correction, "
          f"{np.linalg.svd(kcr, compute_uv=False)[0]:.0f} through K_c "
          f"in the displacement (largest singular value of K_c R_d)")

    if draws:
        from concurrent.futures import ProcessPoolExecutor

        from bench_loss import _memory_run, _rms

        spec = "loss=0,delay=50ms,jitter=5ms"
        print(f"\nthe paper scenario in memory (bench_loss.py --in-memory), {spec} each way, "
              f"{draws} seed pairs: f1 / f2 / f3 ratio to the lossless run, median (range), "
              f"and the draws whose every window is within the cap of 1.5")
        job = (str(ROOT / "config" / "vtol.toml"), str(ROOT / "config" / "gains" / "synth.toml"))
        t_b, e_b, _ = _memory_run((*job, None, 0, True, True, 1000.0, None, None, None))
        e_base = _rms(t_b, e_b, windows)
        for law in LAWS:
            with law_in_force(law) as mlaw, ProcessPoolExecutor(max_workers=2) as pool:
                runs = list(pool.map(_memory_run, [(*job, spec, i, True, True, 1000.0, None,
                                                    None, mlaw) for i in range(draws)]))
            ratios = np.array([[got[n] / e_base[n] for n, _, _ in windows]
                               for got in (_rms(t, e, windows) for t, e, _ in runs)])
            med = np.median(ratios, axis=0)
            print(f"  {law:>12}: " + " / ".join(
                f"{med[j]:.3f} ({ratios[:, j].min():.2f}-{ratios[:, j].max():.2f})"
                for j in range(len(windows)))
                + f", {int((ratios.max(axis=1) <= 1.5).sum())} of {draws} within 1.5")
    return 0


if __name__ == "__main__":
    sys.exit(main())
