"""The optional extra ``[viz]`` (``mcap``, ``foxglove-sdk``) stays out of the core's import
path: the programs, the service, the runs and the campaigns import and build their command
lines without it, and the linter sees the extra where it is imported (``gcs_service.viz``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LINT = Path(sys.executable).with_name("lint-imports")

PROBE = """
import json, sys
import gcs_service.cli as cli, sim_vehicle.cli, sim_vehicle.process
import gcs_service.service.app, gcs_service.runs.demo, gcs_service.runs.live
import gcs_service.runs.sitl, gcs_service.campaigns.runner, gcs_service.bus.monitor
import gcs_service.viz, gcs_service.viz.address
cli.build_parser()
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("mcap", "foxglove"))))
"""


def test_the_core_import_path_needs_no_viz_extra() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", PROBE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == []


def test_the_linter_sees_where_the_extra_is_imported(tmp_path: Path) -> None:
    config = tmp_path / "viz.toml"
    config.write_text("""
[tool.importlinter]
root_packages = ["ftc_common", "sim_vehicle", "gcs_service"]
include_external_packages = true

[[tool.importlinter.contracts]]
name = "deliberately wrong"
type = "forbidden"
source_modules = ["gcs_service.viz"]
forbidden_modules = ["mcap", "foxglove"]
""")
    proc = subprocess.run(
        [str(LINT), "--config", str(config), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text
    assert (
        "gcs_service.viz.record -> mcap" in text
        and "gcs_service.viz.live -> foxglove" in text
    )
