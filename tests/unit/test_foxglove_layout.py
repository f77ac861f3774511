"""The shipped Foxglove layout (``config/foxglove/ftc.json``): what ``gcs_service.viz.layout``
writes, shipped as package data, and every message path in it names a channel the live view
and the recordings have and a field of that channel's schema (an index within its channels)."""

from __future__ import annotations

import fnmatch
import json
import re
import tomllib
from pathlib import Path

from gcs_service.viz.channels import KINDS, schema_of
from gcs_service.viz.layout import layout

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "config" / "foxglove" / "ftc.json"
_PATH = re.compile(
    r"^/(?P<vehicle>[A-Za-z0-9_.-]+)/(?P<kind>\w+)\.(?P<field>\w+)(\[(?P<i>\d+)\])?$"
)


def test_the_shipped_layout_is_the_generated_one_and_is_package_data() -> None:
    assert json.loads(SHIPPED.read_text()) == layout(), (
        "stale: python -m gcs_service.viz.layout config/foxglove/ftc.json"
    )
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"
    ]["ftc_common.config_data"]
    assert any(fnmatch.fnmatch("foxglove/ftc.json", g) for g in globs)


def test_every_path_of_the_layout_is_a_field_of_its_channel() -> None:
    doc = layout()
    panels = doc["configById"]
    assert {"Plot!fig3", "Plot!fig4", "Plot!fig5", "StateTransitions!alarms"} <= set(
        panels
    )
    lengths = {"output": 3, "error": 3, "u_add": 2, "u_applied": 2, "fault": 3}
    seen = set()
    for panel in panels.values():
        for path in panel["paths"]:
            m = _PATH.match(path["value"])
            assert m is not None, path
            kind, field = m["kind"], m["field"]
            assert m["vehicle"] == "vehicle1" and kind in KINDS, path
            assert field in schema_of(kind)["properties"], path
            if m["i"] is not None:
                assert int(m["i"]) < lengths[kind], path
            assert path["timestampMethod"] == "receiveTime"  # the vehicle's time
            seen.add(kind)
    assert {"output", "error", "u_add", "alarm", "residual", "fault"} <= seen

    # Every panel is in the layout tree once.
    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(panels)
