"""The Foxglove layout shipped as ``config/foxglove/ftc.json``: the paper's Fig. 3-5 live, for
one vehicle, with the alarms as markers.

    python -m gcs_service.viz.layout config/foxglove/ftc.json [VEHICLE]   # write it again

Panels, top to bottom: Fig. 3 (u_add of delta_c and delta_l, as computed and as the vehicle
applied it), Fig. 4 (each output y with its reference r), Fig. 5 (each tracking error e),
then the detector statistic against its threshold, and a State Transitions panel of the fault
and link alarms (raise/clear), the injected faults and the link: the markers, on the same
time axis (every panel is synced, every message stamped in the vehicle's time).
``tests/unit/test_foxglove_layout.py`` holds the shipped file equal to :func:`layout` and
every path in it to a field of its channel's schema.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

OUTPUTS = ("Vh", "Vv", "theta")
INPUTS = ("delta_c", "delta_l")


def _path(value: str, label: str) -> dict[str, Any]:
    return {
        "value": value,
        "enabled": True,
        "timestampMethod": "receiveTime",
        "label": label,
    }


def _plot(title: str, paths: list[dict[str, Any]], y_label: str) -> dict[str, Any]:
    return {
        "title": title,
        "paths": paths,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
        "yAxisLabel": y_label,
    }


def _split(direction: str, items: list[Any]) -> Any:
    """Nested two-way splits of equal size (the layout tree Foxglove stores)."""
    if len(items) == 1:
        return items[0]
    half = len(items) // 2
    return {
        "direction": direction,
        "first": _split(direction, items[:half]),
        "second": _split(direction, items[half:]),
        "splitPercentage": 100.0 * half / len(items),
    }


def layout(vehicle: str = "vehicle1") -> dict[str, Any]:
    v = f"/{vehicle}"
    panels: dict[str, dict[str, Any]] = {
        "Plot!fig3": _plot(
            "Fig. 3: additive control u_add [1]",
            [
                *(
                    _path(f"{v}/u_add.values[{i}]", f"u_add {n}")
                    for i, n in enumerate(INPUTS)
                ),
                *(
                    _path(f"{v}/u_applied.u_add[{i}]", f"applied {n}")
                    for i, n in enumerate(INPUTS)
                ),
            ],
            "u_add [1]",
        ),
        "Plot!fig4": _plot(
            "Fig. 4: outputs y and reference r [m/s, m/s, rad]",
            [
                p
                for i, n in enumerate(OUTPUTS)
                for p in (
                    _path(f"{v}/output.y[{i}]", f"y {n}"),
                    _path(f"{v}/output.r[{i}]", f"r {n}"),
                )
            ],
            "y, r",
        ),
        "Plot!fig5": _plot(
            "Fig. 5: tracking error e = r - y [m/s, m/s, rad]",
            [_path(f"{v}/error.values[{i}]", f"e {n}") for i, n in enumerate(OUTPUTS)],
            "e",
        ),
        "Plot!detector": _plot(
            "Residual statistic and threshold [1]",
            [
                _path(f"{v}/residual.statistic", "statistic"),
                _path(f"{v}/residual.threshold", "threshold"),
            ],
            "chi-square [1]",
        ),
        "StateTransitions!alarms": {
            "title": "Alarms (markers), faults and link",
            "paths": [
                _path(f"{v}/alarm.event", "alarm (raise/clear)"),
                _path(f"{v}/alarm.kind", "alarm kind"),
                _path(f"{v}/fault.active[0]", "fault delta_c"),
                _path(f"{v}/fault.active[1]", "fault delta_l"),
                _path(f"{v}/fault.active[2]", "fault f3"),
                _path(f"{v}/status.link_up", "link up"),
            ],
            "isSynced": True,
        },
    }
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1, "messageOrder": "receiveTime"},
        "layout": _split("column", list(panels)),
    }


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not 1 <= len(args) <= 2:
        print(
            "usage: python -m gcs_service.viz.layout FILE.json [VEHICLE]",
            file=sys.stderr,
        )
        return 2
    text = json.dumps(layout(*args[1:]), indent=2) + "\n"
    Path(args[0]).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
