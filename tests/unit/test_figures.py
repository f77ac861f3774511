"""Figs. 2-5 of the paper scenario (``gcs_service.paper.figures``), drawn from the offline runs
with the paper's gains: files, labels and units, named fault windows, the view past the
start-up transient, and text that is neither clipped nor overlapping."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from figure_checks import (
    assert_axes_labelled,
    assert_inside_figure,
    assert_no_overlaps,
    assert_symbols,
    drawn_texts,
)

from ftc_common.config import VehicleConfig
from ftc_common.model.faults import disturbance
from ftc_common.model.gains import GainSet
from gcs_service import plotting
from gcs_service.paper import figures
from gcs_service.paper.reproduce import run_variants


@pytest.fixture(scope="module")
def traces(cfg: VehicleConfig, paper: GainSet) -> dict[str, figures.Trace]:
    """No FTC, Γ = 1 and Γ = 10 on the paper scenario, the paper's (continuous) autopilot."""
    return run_variants(cfg, paper)[0]


def _w(cfg: VehicleConfig) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, cfg.scenario.duration_s, 0.01)
    return t, disturbance(cfg.scenario.disturbance, t)


@pytest.fixture(scope="module")
def figs(cfg: VehicleConfig, traces: dict[str, figures.Trace]):
    """The four figures for the paper's gains, drawn once (closed after the module)."""
    out = {"fig2": figures.figure_disturbance(cfg.scenario, *_w(cfg)),
           "fig3": figures.figure_u_add("paper", cfg.scenario, traces),
           "fig4": figures.figure_outputs("output", "paper", cfg.scenario, traces),
           "fig5": figures.figure_outputs("error", "paper", cfg.scenario, traces)}
    yield out
    plt = plotting.pyplot()
    for fig in out.values():
        plt.close(fig)


def test_every_figure_is_written_as_png_and_svg(cfg, traces, tmp_path):
    files = figures.plot_figures(tmp_path, "paper", cfg.scenario, traces, *_w(cfg))
    stems = ["fig2_disturbance", "fig3_u_add_paper", "fig4_outputs_paper", "fig5_errors_paper"]
    assert sorted(p.name for p in files) == sorted(f"{s}.{e}" for s in stems
                                                   for e in ("png", "svg"))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in files)
    for p in files:
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        else:
            assert ET.parse(p).getroot().tag == "{http://www.w3.org/2000/svg}svg"


def test_svg_is_the_same_file_when_redrawn(cfg, tmp_path):
    """No date, and element ids that do not change: a redrawn figure does not churn."""
    a = plotting.save(figures.figure_disturbance(cfg.scenario, *_w(cfg)), tmp_path / "a")
    b = plotting.save(figures.figure_disturbance(cfg.scenario, *_w(cfg)), tmp_path / "b")
    assert a[1].read_bytes() == b[1].read_bytes()


def test_axes_carry_units_and_symbols(figs):
    for fig in figs.values():
        assert_axes_labelled(fig)
        assert_symbols(drawn_texts(fig))
    assert [ax.get_ylabel() for ax in figs["fig3"].axes] == ["u_add(δc) [1]", "u_add(δl) [1]"]
    assert [ax.get_ylabel() for ax in figs["fig4"].axes] == ["Vh [m/s]", "Vv [m/s]", "θ [rad]"]
    assert [ax.get_ylabel() for ax in figs["fig5"].axes] == ["e(Vh) [m/s]", "e(Vv) [m/s]",
                                                            "e(θ) [rad]"]
    legend = [t.get_text() for t in figs["fig4"].legends[0].get_texts()]
    assert legend == ["no FTC", "Γ = 1", "Γ = 10", "r"]


def test_fault_windows_are_shaded_and_named(cfg, figs):
    for fig in figs.values():
        for ax in fig.axes:
            assert {p.get_gid() for p in ax.patches} == {"fault-window-f1", "fault-window-f2", "fault-window-f3"}
        names = {t.get_text() for t in fig.axes[0].texts}
        assert names == {"f1: δc", "f2: δl", "f3: ΔA"}
        for t in fig.axes[0].texts:                   # each name over its own window
            f = next(f for f in cfg.scenario.faults if t.get_text().startswith(f.name))
            assert f.t0_s < t.get_position()[0] < f.t1_s


def test_the_view_starts_past_the_transient_and_fits_the_faults(cfg, figs):
    """The x axis of Figs. 3-5 starts 2 s before the first fault; each panel's y range is the
    fault effects', which the start-up transient would dwarf: the transient spans several
    times the range shown, the data inside the fault windows most of it."""
    t0 = figures.view_start_s(cfg.scenario)
    assert t0 == 6.0
    windows = [(f.t0_s, f.t1_s) for f in cfg.scenario.faults]
    for name in ("fig4", "fig5"):
        for ax in figs[name].axes:
            assert ax.get_xlim() == (t0, cfg.scenario.duration_s)
            lo, hi = ax.get_ylim()
            shown = hi - lo
            lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]
            t = np.concatenate([ln.get_xdata() for ln in lines])
            v = np.concatenate([ln.get_ydata() for ln in lines])
            inside = np.zeros(t.shape, bool)
            for a, b in windows:
                inside |= (t >= a) & (t <= b)
            assert np.ptp(v[inside]) >= 0.5 * shown, (name, ax.get_ylabel())
            assert np.ptp(v[t < t0]) >= 3 * shown, (name, ax.get_ylabel())
            assert lo <= v[t >= t0].min() and v[t >= t0].max() <= hi
    assert "transient" in figs["fig4"].axes[-1].get_xlabel()
    assert figs["fig2"].axes[0].get_xlim() == (0.0, cfg.scenario.duration_s)


def test_no_text_is_clipped_or_overlaps(figs):
    for fig in figs.values():
        texts = drawn_texts(fig)
        assert_inside_figure(fig, texts)
        assert_no_overlaps(texts)


def test_view_of_a_scenario_without_faults_is_the_whole_run(cfg):
    from dataclasses import replace
    assert figures.view_start_s(replace(cfg.scenario, faults=())) == 0.0
    early = replace(cfg.scenario.faults[0], t0_s=1.0)
    assert figures.view_start_s(replace(cfg.scenario, faults=(early,))) == 0.0
