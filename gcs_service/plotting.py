"""What the paper figures and the campaign plots share: the Agg backend, saving each figure as
PNG and SVG, and labels for points that overlap nothing.

Invariants: matplotlib is imported only when a figure is drawn (the commands that draw none do
not pay for it); figures use the constrained layout engine, which keeps every label, title and
legend inside the figure; the SVG files carry no date and stable element ids, so a figure
redrawn from the same data is the same file.

Axis labels follow one convention: the quantity, then its unit in brackets (``t [s]``,
``Vh [m/s]``), ``[1]`` for a dimensionless quantity, as in the units of the Zenoh documents.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

FORMATS = ("png", "svg")
DPI = 110

# Candidate label positions around a point, in points: (dx, dy, ha, va), nearest first.
_AROUND = ((6, 2, "left", "bottom"), (6, -2, "left", "top"), (-6, 2, "right", "bottom"),
           (-6, -2, "right", "top"), (0, 8, "center", "bottom"), (0, -8, "center", "top"))


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, stem: Path) -> list[Path]:
    """Write ``fig`` as ``stem.png`` and ``stem.svg``, close it, and return both paths."""
    import matplotlib

    plt = pyplot()
    paths = []
    with matplotlib.rc_context({"svg.hashsalt": "ftc-gcs"}):
        for ext in FORMATS:
            path = stem.parent / f"{stem.name}.{ext}"
            meta = {"Date": None} if ext == "svg" else None
            fig.savefig(path, dpi=DPI, metadata=meta)
            paths.append(path)
    plt.close(fig)
    return paths


def _overlap(a: Any, b: Any, pad_px: float) -> float:
    """Area (px²) shared by two boxes each grown by ``pad_px``; 0 if they are apart."""
    w = min(a.x1, b.x1) - max(a.x0, b.x0) + 2 * pad_px
    h = min(a.y1, b.y1) - max(a.y0, b.y0) + 2 * pad_px
    return max(w, 0.0) * max(h, 0.0)


def _line_boxes(ax: Any, step_px: float = 3.0) -> list[Any]:
    """Small boxes along every line of ``ax`` and around each of its markers (display
    coordinates), for labels to keep clear of."""
    import numpy as np
    from matplotlib.transforms import Bbox

    boxes = []
    for line in ax.get_lines():
        xy = line.get_transform().transform(np.column_stack([line.get_xdata(),
                                                             line.get_ydata()]))
        xy = xy[np.isfinite(xy).all(axis=1)]
        if line.get_marker() not in ("None", "", " ", None):
            half = line.get_markersize() * ax.figure.dpi / 72 / 2
            boxes += [Bbox.from_extents(x - half, y - half, x + half, y + half) for x, y in xy]
        if line.get_linestyle() in ("None", "", " "):
            continue
        for a, b in itertools.pairwise(xy):
            n = max(int(np.hypot(*(b - a)) / step_px), 1)
            for f in np.linspace(0.0, 1.0, n + 1):
                x, y = a + f * (b - a)
                boxes.append(Bbox.from_extents(x - 1, y - 1, x + 1, y + 1))
    return boxes


def label_points(ax: Any, xy: Sequence[tuple[float, float]], texts: Sequence[str], *,
                 fontsize: float = 7, marker_px: float = 6.0) -> list[Any]:
    """Label each point of ``xy`` with its text where the label overlaps no other label, no
    marker or line of the axes, no text already in the figure, and stays inside the axes.

    The candidates are tried nearest first: the six positions of ``_AROUND``, then the same
    directions two, three and four times as far. Where none is free, the position with the
    least overlap is taken (another label counts a hundred times a line). Points that are not
    finite get no label. The labels are kept out of the layout engine, so placing them does
    not move the axes they were measured against.
    """
    import numpy as np
    from matplotlib.transforms import Bbox

    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    pts = [(x, y) for x, y in xy]
    finite = [bool(np.isfinite(x) and np.isfinite(y)) for x, y in pts]
    px = [ax.transData.transform((x, y)) if ok else None for (x, y), ok in zip(pts, finite)]
    half = marker_px / 2
    drawn = _line_boxes(ax)
    drawn += [Bbox.from_extents(p[0] - half, p[1] - half, p[0] + half, p[1] + half)
              for p in px if p is not None]
    taken = [t.get_window_extent(renderer) for t in fig.findobj(match=_is_drawn_text)]
    candidates = [(dx * ring, dy * ring, ha, va) for ring in (1, 2, 3, 4)
                  for dx, dy, ha, va in _AROUND]
    labels = []
    for (x, y), ok, text in zip(pts, finite, texts):
        if not ok:
            continue
        best: tuple[float, Any] | None = None
        for dx, dy, ha, va in candidates:
            ann = ax.annotate(text, (x, y), xytext=(dx, dy), textcoords="offset points",
                              ha=ha, va=va, fontsize=fontsize)
            ann.set_in_layout(False)
            box = ann.get_window_extent(renderer)
            outside = (box.x0 < frame.x0 or box.x1 > frame.x1
                       or box.y0 < frame.y0 or box.y1 > frame.y1)
            cost = (100 * sum(_overlap(box, other, 1.0) for other in taken)
                    + sum(_overlap(box, other, 1.0) for other in drawn)
                    + (1e9 if outside else 0))
            if best is not None and cost >= best[0]:
                ann.remove()
                continue
            if best is not None:
                best[1].remove()
            best = (cost, ann)
            if cost == 0:
                break
        assert best is not None
        taken.append(best[1].get_window_extent(renderer))
        labels.append(best[1])
    return labels


def _is_drawn_text(artist: Any) -> bool:
    from matplotlib.text import Text

    return (isinstance(artist, Text) and artist.get_visible() and bool(artist.get_text())
            and artist.get_figure() is not None and _in_view(artist))


def _in_view(text: Any) -> bool:
    """False for the labels of ticks outside their axis's view (kept, but not drawn)."""
    axes = text.axes
    if axes is None:
        return True
    for axis in (axes.xaxis, axes.yaxis):
        lo, hi = sorted(axis.get_view_interval())
        for tick in axis.get_major_ticks() + axis.get_minor_ticks():
            if text is tick.label1 or text is tick.label2:
                return bool(lo <= tick.get_loc() <= hi)
    return True
