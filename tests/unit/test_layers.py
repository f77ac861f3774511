"""The layers of docs/architecture.md hold: import-linter checks the contracts in pyproject.toml.

The contracts forbid the numerical core, gain design, the plant model and the vehicle's core
any networking or process module, keep the vehicle and the ground station independent, and
keep the offline simulator and gain design out of the live service, and Ray out of everything
but the Ray campaign engine. A second check proves the
linter sees the real import graph: a contract that the code is known to break is reported
broken.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LINT = Path(sys.executable).with_name("lint-imports")   # import-linter's console script


def lint(config: Path) -> tuple[int, str]:
    # Run from the project's root, where the root packages are found.
    proc = subprocess.run([str(LINT), "--config", str(config), "--no-cache"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    return proc.returncode, proc.stdout + proc.stderr


def test_every_layer_contract_is_kept() -> None:
    code, text = lint(ROOT / "pyproject.toml")
    assert code == 0, text
    assert "7 kept, 0 broken" in text, text


def test_a_broken_contract_is_reported(tmp_path: Path) -> None:
    """The service does import the core: forbidding it must fail, naming the import."""
    config = tmp_path / "broken.toml"
    config.write_text("""
[tool.importlinter]
root_packages = ["ftc_common", "sim_vehicle", "gcs_service"]

[[tool.importlinter.contracts]]
name = "deliberately wrong"
type = "forbidden"
source_modules = ["gcs_service.service"]
forbidden_modules = ["gcs_service.core"]
""")
    code, text = lint(config)
    assert code == 1, text
    assert "BROKEN" in text and "gcs_service.service.app -> gcs_service.core" in text, text
