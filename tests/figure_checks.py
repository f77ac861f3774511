"""Checks on drawn matplotlib figures: units in labels, text inside the figure, no overlaps.

"Drawn" is taken literally: the texts are those whose ``draw`` ran in the last
``fig.canvas.draw()`` (tick labels outside the view, hidden labels and empty strings never
draw), measured with the renderer that drew them.
"""

from __future__ import annotations

import itertools
import re
from typing import Any

from matplotlib.text import Text
from matplotlib.ticker import FixedFormatter, FuncFormatter

UNIT = re.compile(r"\[[^\[\]]+\]")                      # "t [s]", "w [1]"
OLD_UNIT = re.compile(r"\((?:m/s|s|ms|rad|rad/s|1/h)\)")  # the convention not used
SPELLED_OUT = re.compile(r"gamma|delta|theta", re.IGNORECASE)


def drawn_texts(fig: Any) -> list[tuple[Text, Any]]:
    """(text, window extent) of every non-empty text that draws in ``fig``."""
    drawn: list[Text] = []
    original = Text.draw

    def record(self: Text, renderer: Any) -> None:
        original(self, renderer)
        if self.get_visible() and self.get_text().strip():
            drawn.append(self)

    Text.draw = record                                   # type: ignore[method-assign]
    try:
        fig.canvas.draw()
    finally:
        Text.draw = original                             # type: ignore[method-assign]
    renderer = fig.canvas.get_renderer()
    return [(t, t.get_window_extent(renderer)) for t in drawn]


def assert_inside_figure(fig: Any, texts: list[tuple[Text, Any]]) -> None:
    box = fig.bbox
    for t, e in texts:
        assert (e.x0 >= box.x0 - 0.5 and e.x1 <= box.x1 + 0.5
                and e.y0 >= box.y0 - 0.5 and e.y1 <= box.y1 + 0.5), \
            f"{t.get_text()!r} at {e.extents} is clipped by the figure {box.extents}"


def assert_no_overlaps(texts: list[tuple[Text, Any]]) -> None:
    for (a, ea), (b, eb) in itertools.combinations(texts, 2):
        w = min(ea.x1, eb.x1) - max(ea.x0, eb.x0)
        h = min(ea.y1, eb.y1) - max(ea.y0, eb.y0)
        assert w <= 0 or h <= 0, f"{a.get_text()!r} and {b.get_text()!r} overlap"


def assert_axes_labelled(fig: Any) -> None:
    """Every axes has a y label with a unit in brackets (unless its y axis names categories,
    which have none), and an x label with a unit, or shares its x axis with one that has."""
    for ax in fig.axes:
        y, x = ax.get_ylabel(), ax.get_xlabel()
        # Tick labels given as text (set_yticks(ticks, labels)): categories, not a scale.
        categorical = isinstance(ax.yaxis.get_major_formatter(), (FixedFormatter, FuncFormatter))
        if not categorical:
            assert UNIT.search(y), f"y label {y!r} has no [unit]"
        shared = [o.get_xlabel() for o in ax.get_shared_x_axes().get_siblings(ax)]
        assert any(UNIT.search(s) for s in [x, *shared]), f"x label {x!r} has no [unit]"
        for label in (x, y):
            assert not OLD_UNIT.search(label), f"{label!r}: units go in brackets"


def assert_symbols(texts: list[tuple[Text, Any]]) -> None:
    """Γ, δc, δl and θ are written as symbols, never spelled out."""
    for t, _ in texts:
        assert not SPELLED_OUT.search(t.get_text()), f"{t.get_text()!r} spells out a symbol"
