"""Metrics, tables and figures of a paper-scenario run (offline or live): one schema for both.

``metrics.json``::

    {"scenario": "paper", "telemetry_rate_hz": 250, "source": "offline" | "live",
     "gain_sets": {"paper": {"windows": [{"name": "f2", "t0_s": 8, "t1_s": 20,
                                          "rms_error": {"none": x, "gamma_1": x, "gamma_10": x}},
                                         ...],
                             "peak_abs_u_add": {...}, "detection": {...}},
                   "synth": {...}}}

The RMS of a window is sqrt(mean(e_i^2)) over its samples and the three outputs of e = r - y.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import Scenario

FloatArray = NDArray[np.float64]

OUTPUT_LABELS = ("Vh (m/s)", "Vv (m/s)", "theta (rad)")
INPUT_LABELS = ("delta_c", "delta_l")


@dataclass(frozen=True, slots=True)
class Trace:
    """One run of one scenario: the arrays a report needs (time axis first)."""

    t_s: FloatArray
    r: FloatArray        # (p,)
    y: FloatArray        # (T, p)
    u_add: FloatArray    # (T, m)
    alarm: NDArray[np.bool_] | None = None

    def rms(self, t0_s: float, t1_s: float) -> float:
        sel = (self.t_s >= t0_s) & (self.t_s <= t1_s)
        e = self.r[None] - self.y[sel]
        return float(np.sqrt(np.mean(e**2)))


def variant_key(gamma: float | None) -> str:
    return "none" if gamma is None else f"gamma_{gamma:g}"


def fault_windows(scenario: Scenario) -> list[tuple[str, float, float]]:
    return [(f.name, f.t0_s, min(f.t1_s, scenario.duration_s)) for f in scenario.faults]


def metrics_for(scenario: Scenario, traces: Mapping[str, Trace]) -> dict[str, Any]:
    """Windows of RMS error and peak |u_add| for each variant ("none", "gamma_1", ...)."""
    windows = []
    for name, t0, t1 in fault_windows(scenario):
        windows.append({"name": name, "t0_s": t0, "t1_s": t1,
                        "rms_error": {k: tr.rms(t0, t1) for k, tr in traces.items()}})
    out: dict[str, Any] = {
        "windows": windows,
        "rms_error_whole_run": {k: tr.rms(0.0, scenario.duration_s) for k, tr in traces.items()},
        "peak_abs_u_add": {k: float(np.abs(tr.u_add).max()) for k, tr in traces.items()},
    }
    return out


def write_json(path: Path, doc: Mapping[str, Any]) -> None:
    """Write JSON durably: temp file, fsync, rename."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w") as fh:
        json.dump(doc, fh, indent=2, sort_keys=False)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def print_table(metrics: Mapping[str, Any], title: str, console: Any = None) -> None:
    """The windows as a rich table: one row per gain set and window, one column per variant."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    table = Table(title=title)
    table.add_column("gain set")
    table.add_column("window")
    table.add_column("t (s)")
    variants: list[str] = []
    for gs in metrics["gain_sets"].values():
        for w in gs["windows"]:
            for k in w["rms_error"]:
                if k not in variants:
                    variants.append(k)
    for v in variants:
        table.add_column(f"RMS {v}", justify="right")
    for name, gs in metrics["gain_sets"].items():
        for w in gs["windows"]:
            row = [name, w["name"], f"{w['t0_s']:g}-{w['t1_s']:g}"]
            row += [f"{w['rms_error'][v]:.5f}" if v in w["rms_error"] else "-" for v in variants]
            table.add_row(*row)
    console.print(table)


def plot_figures(out_dir: Path, gain_set: str, scenario: Scenario, traces: Mapping[str, Trace],
                 w_t: FloatArray, w: FloatArray) -> list[Path]:
    """Figures 2-5 of the paper for one gain set; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    windows = fault_windows(scenario)

    def shade(ax: Any) -> None:
        for _, t0, t1 in windows:
            ax.axvspan(t0, t1, color="0.9", zorder=0)

    if not (out_dir / "fig2_disturbance.png").exists():
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.plot(w_t, w, lw=1)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("w(t)")
        ax.set_title("Fig. 2: disturbance")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        files.append(out_dir / "fig2_disturbance.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    gammas = [k for k in traces if k != "none"]
    fig, axes = plt.subplots(len(INPUT_LABELS), 1, figsize=(8, 5), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        shade(ax)
        for k in gammas:
            ax.plot(traces[k].t_s, traces[k].u_add[:, i], lw=1, label=k.replace("_", " = "))
        ax.set_ylabel(f"u_add {INPUT_LABELS[i]}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"Fig. 3: additive control u_add ({gain_set} gains)")
    fig.tight_layout()
    files.append(out_dir / f"fig3_u_add_{gain_set}.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    for fig_no, what in ((4, "output"), (5, "error")):
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for i, ax in enumerate(axes):
            shade(ax)
            for k, tr in traces.items():
                val = tr.y[:, i] if what == "output" else tr.r[i] - tr.y[:, i]
                ax.plot(tr.t_s, val, lw=1, label="no FTC" if k == "none" else k.replace("_", " = "))
            if what == "output":
                ax.axhline(next(iter(traces.values())).r[i], color="k", ls="--", lw=0.8, label="r")
            ax.set_ylabel(("y: " if what == "output" else "e: ") + OUTPUT_LABELS[i])
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="best", fontsize=8)
        axes[-1].set_xlabel("t (s)")
        title = "outputs with and without compensation" if what == "output" else "error e = r - y"
        fig.suptitle(f"Fig. {fig_no}: {title} ({gain_set} gains)")
        fig.tight_layout()
        files.append(out_dir / f"fig{fig_no}_{what}s_{gain_set}.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


def order_holds(metrics: Mapping[str, Any], windows: Sequence[str] = ("f1", "f2")) -> bool:
    """Gamma = 10 < Gamma = 1 < no FTC in the given windows, for every gain set."""
    for gs in metrics["gain_sets"].values():
        for w in gs["windows"]:
            if w["name"] in windows:
                e = w["rms_error"]
                if not e["gamma_10"] < e["gamma_1"] < e["none"]:
                    return False
    return True
