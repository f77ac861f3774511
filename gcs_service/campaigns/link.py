"""The link as a campaign dimension: round trip, uplink loss, telemetry rate and the predictor.

    python -m gcs_service.campaigns.link config/campaigns/link.toml --out DIR [--workers 2]

Every point of the grid runs the configuration's scenario through
:func:`gcs_service.sim.delayed.run_delayed`: the loop with the correction held back
d = ceil(round trip / T) intervals, which is what a lockstep run with SIM_CORR_DELAY_N = d does
(the vehicle holds each correction d samples of simulated time; tested in
``tests/unit/test_link_in_the_loop.py``), with or without the state predictor, and with a
seeded fraction of corrections lost on the way up (the vehicle keeps the one before).

What it does not reproduce of a real-time link, and so what the report does not claim:
jitter (the delay is the same for every correction) and downlink loss (every sample reaches
the service). The real-time figures with jitter and loss both ways are
``bench/bench_loss.py``'s (docs/reliability.md).

The report (``DIR/link.json``, ``DIR/link_ratio.png/.svg``) gives, per rate, round trip, loss
and predictor, the RMS per fault window and its ratio to the run without delay, the causal
floor of each round trip, and the certified delay margin of the gain set (marked on the plot;
"at least" when the margin held over the whole certified sweep).

Invariants: the grid is expanded and validated before anything runs; a point's result does not
depend on the number of workers (each run is its own seeded computation).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ftc_common.config import load_vehicle_config, read_toml
from ftc_common.errors import ConfigError, FtcError
from ftc_common.lifetime import die_with
from ftc_common.model.discrete import reference
from ftc_common.model.gains import load_gains
from ftc_common.paths import resolve_in_file
from gcs_service.sim.delayed import causal_floor, run_delayed
from gcs_service.core.control import gamma_label
from gcs_service.core.delay_schedule import certified_law, predicted_margin

__all__ = ["LinkCampaign", "load_link_campaign", "main", "run_link_campaign"]


@dataclass(frozen=True)
class RatePoint:
    config: str
    gains: str


@dataclass(frozen=True)
class LinkCampaign:
    name: str
    source: str
    rates: tuple[RatePoint, ...]
    round_trip_ms: tuple[float, ...]
    loss: tuple[float, ...]
    predictor: tuple[bool, ...]
    gamma: float
    seed: int
    duration_s: float | None = None
    """Only the first seconds of the scenario (None: all of it)."""


def load_link_campaign(path: str | Path) -> LinkCampaign:
    """Read and validate a link campaign file; one ConfigError line naming the key if bad."""
    path = str(path)
    doc = read_toml(path)
    camp = doc.get("campaign", {})
    link = doc.get("link")
    if not isinstance(link, dict):
        raise ConfigError(f"{path}: a link campaign needs a [link] table")
    rates = []
    for i, r in enumerate(link.get("rates", [])):
        try:
            rates.append(RatePoint(resolve_in_file(r["config"], path, f"link.rates[{i}].config"),
                                   resolve_in_file(r["gains"], path, f"link.rates[{i}].gains")))
        except (KeyError, TypeError):
            raise ConfigError(f"{path}: link.rates[{i}] needs config and gains") from None
    if not rates:
        raise ConfigError(f"{path}: link.rates: expected at least one [[link.rates]]")

    def floats(key: str, lo: float, hi: float) -> tuple[float, ...]:
        vals = link.get(key)
        if not isinstance(vals, list) or not vals or not all(
                isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi for v in vals):
            raise ConfigError(f"{path}: link.{key}: expected a list of numbers in [{lo:g}, {hi:g}]")
        return tuple(float(v) for v in vals)

    pred = link.get("predictor", [False, True])
    if not isinstance(pred, list) or not pred or not all(isinstance(p, bool) for p in pred):
        raise ConfigError(f"{path}: link.predictor: expected a list of true/false")
    return LinkCampaign(name=str(camp.get("name", Path(path).stem)), source=path,
                        rates=tuple(rates), round_trip_ms=floats("round_trip_ms", 0, 10_000),
                        loss=floats("loss", 0, 0.9), predictor=tuple(pred),
                        gamma=float(link.get("gamma", 10.0)), seed=int(link.get("seed", 0)),
                        duration_s=(float(link["duration_s"]) if "duration_s" in link
                                    else None))


Job = tuple[str, str, int, bool, float, float, bool, int, float | None]


def _one(job: Job) -> dict[str, Any]:
    config, gains_path, d, pred, loss, gamma, enabled, seed, end = job
    cfg = load_vehicle_config(config)
    gains = load_gains(gains_path, cfg.plant)
    t, y = run_delayed(cfg, gains, delay=d, predictor=pred, gamma=gamma, enabled=enabled,
                       loss_up=loss, seed=seed, t_end_s=end,
                       law=certified_law(gains.certificate, cfg.ftc.predictor_law))
    r = reference(cfg.plant, cfg.scenario.u_ref)
    return {"t": t, "e": r[None] - y}


def _rms(t: np.ndarray, e: np.ndarray, windows: list[tuple[str, float, float]]
         ) -> dict[str, float]:
    return {n: float(np.sqrt(np.mean(e[(t >= a) & (t <= b)] ** 2))) for n, a, b in windows}


def _margin(gains: Any, rate_hz: float, gamma: float, predictor: bool, law: str
            ) -> dict[str, Any] | None:
    """The certified margin of ``gamma`` at ``rate_hz``, with the predictor's ``law`` when
    ``predictor``; None when the certificate stores none at that rate."""
    label = gamma_label((gamma,) * gains.K.shape[0])     # Gamma = gamma I, one per input
    entry = ((gains.certificate or {}).get("gamma") or {}).get(label) or {}
    dm = predicted_margin(entry, law) if predictor else entry.get("delay_margin")
    cert_rate = (gains.certificate or {}).get("telemetry_rate_hz")
    if not isinstance(dm, dict) or cert_rate != rate_hz:
        return None
    return {"ms": dm["ms"], "samples": dm["samples"], "bounded": dm["bounded"]}


def run_link_campaign(camp: LinkCampaign, out: Path, workers: int = 2,
                      progress: Any = None) -> dict[str, Any]:
    """Run every point of ``camp``; write and return the report."""
    out.mkdir(parents=True, exist_ok=True)
    jobs: list[Job] = []
    end = camp.duration_s
    meta: list[dict[str, Any]] = []
    per_rate = []
    for rp in camp.rates:
        cfg = load_vehicle_config(rp.config)
        gains = load_gains(rp.gains, cfg.plant)
        rate = cfg.rates.telemetry_rate_hz
        dt_ms = 1e3 / rate
        stop = cfg.scenario.duration_s if end is None else min(end, cfg.scenario.duration_s)
        law = certified_law(gains.certificate, cfg.ftc.predictor_law)
        per_rate.append({"rate_hz": rate, "config": rp.config, "gains": rp.gains,
                         "predictor_law": law,
                         "windows": [(f.name, f.t0_s, min(f.t1_s, stop))
                                     for f in cfg.scenario.faults if f.t0_s < stop],
                         "margin": {p: _margin(gains, rate, camp.gamma, p, law)
                                    for p in (False, True)}})
        jobs.append((rp.config, rp.gains, 0, False, 0.0, camp.gamma, False, camp.seed, end))
        meta.append({"rate_hz": rate, "kind": "no FTC"})
        for rtt in camp.round_trip_ms:
            d = math.ceil(rtt / dt_ms - 1e-9)
            for loss in camp.loss:
                for p in camp.predictor:
                    if d == 0 and p:
                        continue              # the predictor is not used without delay
                    jobs.append((rp.config, rp.gains, d, p, loss, camp.gamma, True, camp.seed,
                                 end))
                    meta.append({"rate_hz": rate, "kind": "run", "round_trip_ms": rtt,
                                 "delay_samples": d, "loss": loss, "predictor": p})
    results: list[dict[str, Any]] = [{}] * len(jobs)
    with ProcessPoolExecutor(max_workers=max(1, workers), initializer=die_with,
                             initargs=(os.getpid(),)) as pool:
        for i, res in enumerate(pool.map(_one, jobs)):
            results[i] = res
            if progress is not None:
                progress(i + 1, len(jobs))
    rows = []
    for info in per_rate:
        rate, windows = info["rate_hz"], info["windows"]
        idx = [i for i, m in enumerate(meta) if m["rate_hz"] == rate]
        open_i = next(i for i in idx if meta[i]["kind"] == "no FTC")
        base_i = next(i for i in idx if meta[i].get("delay_samples") == 0
                      and meta[i].get("loss") == 0.0)
        t, e_base = results[base_i]["t"], results[base_i]["e"]
        base = _rms(t, e_base, windows)
        onsets = [a for _, a, _ in windows]
        for i in idx:
            m = meta[i]
            if m["kind"] != "run":
                continue
            rms = _rms(results[i]["t"], results[i]["e"], windows)
            floor_e = causal_floor(t, e_base, results[open_i]["e"], onsets,
                                   m["delay_samples"] / rate)
            floor = _rms(t, floor_e, windows)
            rows.append({**m, "rms": rms, "ratio": {k: rms[k] / base[k] for k in rms},
                         "floor_ratio": {k: floor[k] / base[k] for k in rms}})
            if m["delay_samples"] == 0 and False in camp.predictor:
                rows.append({**rows[-1], "predictor": True})   # the same run either way
    report = {"campaign": camp.name, "source": camp.source, "gamma": camp.gamma,
              "rates": [{k: v for k, v in r.items() if k != "windows"} | {
                  "windows": [w[0] for w in r["windows"]]} for r in per_rate],
              "rows": rows,
              "method": "offline lockstep equivalent: fixed delay of ceil(round trip / T) "
                        "intervals (SIM_CORR_DELAY_N), seeded uplink loss; no jitter, no "
                        "downlink loss"}
    (out / "link.json").write_text(json.dumps(report, indent=2, default=str))
    _plot(report, out)
    return report


def _plot(report: dict[str, Any], out: Path) -> None:
    from gcs_service.plotting import pyplot, save

    plt = pyplot()
    rates = report["rates"]
    fig, axes = plt.subplots(1, len(rates), figsize=(6.0 * len(rates), 4.2), squeeze=False,
                             layout="constrained")
    for ax, info in zip(axes[0], rates):
        rate = info["rate_hz"]
        for pred, style in ((False, "--"), (True, "-")):
            for loss in sorted({r["loss"] for r in report["rows"]}):
                pts = sorted((r["round_trip_ms"], max(r["ratio"].values()))
                             for r in report["rows"] if r["rate_hz"] == rate
                             and r["predictor"] == pred and r["loss"] == loss)
                if pts:
                    xs, ys = zip(*pts)
                    ax.plot(xs, ys, style, marker="o",
                            label=f"{'predictor' if pred else 'no predictor'}, loss {loss:.0%}")
        floor = sorted({(r["round_trip_ms"], max(r["floor_ratio"].values()))
                        for r in report["rows"] if r["rate_hz"] == rate and r["loss"] == 0.0})
        if floor:
            xs, ys = zip(*floor)
            ax.plot(xs, ys, ":", color="k", label="causal floor")
        margin = info["margin"].get(True) or info["margin"].get("True")
        if margin:
            ax.axvline(margin["ms"], color="tab:red", lw=1)
            ax.annotate(("" if margin["bounded"] else "≥ ") + f"certified margin {margin['ms']:.0f} ms",
                        (margin["ms"], 1.0), xytext=(-4, 4), textcoords="offset points",
                        ha="right", va="bottom", color="tab:red", fontsize=8)
        ax.set_yscale("log")
        ax.set_xlabel("round trip [ms]")
        ax.set_ylabel("RMS ratio to the run without delay, worst window [1]")
        law = info.get("predictor_law")
        ax.set_title(f"{rate:g} Hz, Gamma = {report['gamma']:g}"
                     + (f", predictor law {law}" if law else ""))
        ax.legend(fontsize=7)
    save(fig, out / "link_ratio")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run a link campaign (round trip, loss, rate, "
                                             "predictor) and write its report.")
    ap.add_argument("campaign", help="the campaign file, e.g. config/campaigns/link.toml")
    ap.add_argument("--out", type=Path, required=True, help="report directory")
    ap.add_argument("--workers", type=int, default=2, help="processes (default: 2)")
    args = ap.parse_args(argv)
    try:
        camp = load_link_campaign(args.campaign)
        from rich.progress import Progress

        with Progress() as bar:
            task = bar.add_task(f"link campaign {camp.name}", total=None)
            report = run_link_campaign(camp, args.out, args.workers,
                                       lambda i, n: bar.update(task, completed=i, total=n))
    except FtcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for r in report["rows"]:
        worst = max(r["ratio"], key=r["ratio"].get)
        print(f"{r['rate_hz']:>5g} Hz  rtt {r['round_trip_ms']:>5g} ms  loss {r['loss']:>4.0%}  "
              f"{'predictor' if r['predictor'] else 'plain    '}  worst {worst} "
              f"{r['ratio'][worst]:6.2f}  floor {r['floor_ratio'][worst]:5.2f}")
    print(f"wrote {args.out / 'link.json'} and {args.out / 'link_ratio.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
