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

from ftc_common.config import FaultSpec, Scenario
from gcs_service import plotting

FloatArray = NDArray[np.float64]

# Names and units in the figures (units in brackets, ``[1]`` dimensionless: gcs_service.plotting).
OUTPUT_NAMES = ("Vh", "Vv", "θ")
OUTPUT_UNITS = ("m/s", "m/s", "rad")
INPUT_NAMES = ("δc", "δl")
VIEW_LEAD_S = 2.0
"""Figs. 3-5 start this long before the first fault (see :func:`view_start_s`)."""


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


def variant_label(key: str) -> str:
    """The legend entry of a variant key: ``none`` -> "no FTC", ``gamma_10`` -> "Γ = 10"."""
    return "no FTC" if key == "none" else "Γ = " + key.removeprefix("gamma_")


def window_label(fault: FaultSpec) -> str:
    """What a fault window is called in the figures: its name and what it acts on."""
    on = "ΔA" if fault.kind == "parameter" else INPUT_NAMES[fault.actuator]
    return f"{fault.name}: {on}"


def view_start_s(scenario: Scenario) -> float:
    """Where the time axis of Figs. 3-5 starts: ``VIEW_LEAD_S`` before the first fault (0 s
    if there is none, or if it comes sooner).

    The run starts from x(0) = 0, far from the reference, and that start-up transient is an
    order of magnitude larger than any fault effect (with the paper's gains Vv rings at
    87 rad/s with 1.7 % damping): drawn in full, it sets the y range and flattens every fault
    to a line. The view opens shortly before the first fault instead, so the pre-fault steady
    state is there to compare against; in the paper scenario (first fault at 8 s) what is left
    of the transient at 6 s is below a sixth of the smallest fault effect for both gain sets.
    The y range is then fitted to the data inside the view.
    """
    onsets = [f.t0_s for f in scenario.faults]
    return max(0.0, min(onsets) - VIEW_LEAD_S) if onsets else 0.0


def _fit_view(ax: Any, series: Sequence[tuple[FloatArray, FloatArray]], t0: float,
              t1: float) -> None:
    """x from t0 to t1, y fitted to the samples of ``series`` inside [t0, t1], 6 % margin."""
    inside = [v[(t >= t0) & (t <= t1)] for t, v in series]
    vals = np.concatenate([v for v in inside if v.size] or [np.zeros(1)])
    lo, hi = float(vals.min()), float(vals.max())
    pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
    ax.set_xlim(t0, t1)
    ax.set_ylim(lo - pad, hi + pad)


def _shade_windows(axes: Sequence[Any], scenario: Scenario, t0: float, t1: float) -> None:
    """Shade every fault window on each axes and name it above the top one."""
    top = axes[0]
    for f in scenario.faults:
        a, b = f.t0_s, min(f.t1_s, scenario.duration_s)
        for ax in axes:
            ax.axvspan(a, b, color="0.9", zorder=0, gid=f"fault-window-{f.name}")
        lo, hi = max(a, t0), min(b, t1)
        if hi > lo:
            top.text((lo + hi) / 2, 1.02, window_label(f), transform=top.get_xaxis_transform(),
                     ha="center", va="bottom", fontsize=8)


def _time_label(t0: float) -> str:
    return "t [s]" if t0 <= 0 else f"t [s] (the start-up transient before {t0:g} s is not shown)"


def figure_disturbance(scenario: Scenario, w_t: FloatArray, w: FloatArray) -> Any:
    """Fig. 2: the disturbance w(t) over the whole run, fault windows shaded and named."""
    plt = plotting.pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2), layout="constrained")
    _shade_windows([ax], scenario, 0.0, scenario.duration_s)
    ax.plot(w_t, w, lw=1)
    ax.set_xlim(0.0, scenario.duration_s)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("w [1]")
    ax.grid(True, alpha=0.3)
    fig.suptitle("Fig. 2: disturbance w(t)")
    return fig


def figure_u_add(gain_set: str, scenario: Scenario, traces: Mapping[str, Trace]) -> Any:
    """Fig. 3: u_add of each FTC variant per input, from :func:`view_start_s`."""
    plt = plotting.pyplot()
    t0, t1 = view_start_s(scenario), scenario.duration_s
    gammas = [k for k in traces if k != "none"]
    fig, axes = plt.subplots(len(INPUT_NAMES), 1, figsize=(8, 5.5), sharex=True,
                             layout="constrained")
    axes = list(np.atleast_1d(axes))
    _shade_windows(axes, scenario, t0, t1)
    for i, ax in enumerate(axes):
        for k in gammas:
            ax.plot(traces[k].t_s, traces[k].u_add[:, i], lw=1, label=variant_label(k))
        _fit_view(ax, [(traces[k].t_s, traces[k].u_add[:, i]) for k in gammas], t0, t1)
        ax.set_ylabel(f"u_add({INPUT_NAMES[i]}) [1]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(_time_label(t0))
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center",
               ncols=max(len(gammas), 1), fontsize=8)
    fig.suptitle(f"Fig. 3: additive control u_add ({gain_set} gains)")
    return fig


def figure_outputs(what: str, gain_set: str, scenario: Scenario,
                   traces: Mapping[str, Trace]) -> Any:
    """Fig. 4 (``what="output"``: y and r) or Fig. 5 (``what="error"``: e = r - y) for every
    variant, per output, from :func:`view_start_s`."""
    plt = plotting.pyplot()
    t0, t1 = view_start_s(scenario), scenario.duration_s
    fig, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 7.5), sharex=True,
                             layout="constrained")
    axes = list(axes)
    _shade_windows(axes, scenario, t0, t1)
    r = next(iter(traces.values())).r
    for i, ax in enumerate(axes):
        series = []
        for k, tr in traces.items():
            val = tr.y[:, i] if what == "output" else tr.r[i] - tr.y[:, i]
            ax.plot(tr.t_s, val, lw=1, label=variant_label(k))
            series.append((tr.t_s, val))
        if what == "output":
            ax.axhline(r[i], color="k", ls="--", lw=0.8, label="r")
            series.append((np.array([t0, t1]), np.array([r[i], r[i]])))
        _fit_view(ax, series, t0, t1)
        name, unit = OUTPUT_NAMES[i], OUTPUT_UNITS[i]
        ax.set_ylabel(f"{name} [{unit}]" if what == "output" else f"e({name}) [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(_time_label(t0))
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=8)
    if what == "output":
        fig.suptitle(f"Fig. 4: outputs y with and without compensation ({gain_set} gains)")
    else:
        fig.suptitle(f"Fig. 5: tracking error e = r − y ({gain_set} gains)")
    return fig


def plot_figures(out_dir: Path, gain_set: str, scenario: Scenario, traces: Mapping[str, Trace],
                 w_t: FloatArray, w: FloatArray) -> list[Path]:
    """Figures 2-5 of the paper for one gain set, each as PNG and SVG; returns the files
    written. Fig. 2 does not depend on the gain set; it is redrawn with each, so that it always
    shows the scenario the other figures were drawn for."""
    files = plotting.save(figure_disturbance(scenario, w_t, w), out_dir / "fig2_disturbance")
    files += plotting.save(figure_u_add(gain_set, scenario, traces),
                           out_dir / f"fig3_u_add_{gain_set}")
    for fig_no, what in ((4, "output"), (5, "error")):
        files += plotting.save(figure_outputs(what, gain_set, scenario, traces),
                               out_dir / f"fig{fig_no}_{what}s_{gain_set}")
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
