"""The numerical core imports no networking: no socket, zenoh, pymavlink or asyncio (STYLE.md 1).

Why ``socket`` is not asserted on ``sys.modules`` directly: scipy itself pulls it in
(scipy.linalg -> scipy._lib.array_api_compat -> numpy.testing -> importlib.metadata ->
email.utils -> socket), so any module using scipy has ``socket`` in ``sys.modules``.
``test_third_party_socket_import_is_what_we_think`` pins that fact down; when it stops being
true the stronger direct assertion is made instead. In both cases every *project* module the
core loads is checked with ``ast`` for imports of networking modules, and the set of project
modules loaded must not include any adapter (udp, MAVLink codec, Zenoh bus, ...).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CORE = [
    "gcs_service.design.synthesis", "gcs_service.core.ftc", "gcs_service.core.detector", "gcs_service.sim.simulate",
    "gcs_service.sim.batch",
    "gcs_service.design.certify", "gcs_service.design.calibration", "ftc_common.model.closed_loop",
    "ftc_common.model.guard", "ftc_common.model.discrete", "ftc_common.model.faults", "ftc_common.config",
]
NETWORK = {"socket", "_socket", "zenoh", "pymavlink", "asyncio", "ssl", "selectors",
           "socketserver", "http", "urllib.request"}
ADAPTERS = {"ftc_common.io.udp", "ftc_common.mavlink.codec", "ftc_common.mavlink.signing",
            "ftc_common.mavlink.telemetry", "ftc_common.mavlink.tlog", "gcs_service.bus.zenoh_bus", "gcs_service.bus.monitor",
            "gcs_service.bus.alarm_log", "gcs_service.cli"}
PROJECT = ("ftc_common", "gcs_service", "sim_vehicle")

PROBE = """
import json, sys
for name in {modules!r}:
    __import__(name)
print(json.dumps({{
    "present": sorted(k for k in {watch!r} if k in sys.modules),
    "project": sorted(k for k in sys.modules if k.split(".")[0] in {project!r}),
    "files": {{k: getattr(m, "__file__", None) for k, m in sys.modules.items()
              if k.split(".")[0] in {project!r}}},
}}))
"""


def probe(modules: list[str]) -> dict:
    code = PROBE.format(modules=modules, watch=sorted(NETWORK), project=PROJECT)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def core() -> dict:
    return probe(CORE)


@pytest.fixture(scope="module")
def deps() -> dict:
    return probe(["numpy", "scipy.linalg", "cvxpy"])


def test_core_pulls_in_no_zenoh_mavlink_or_asyncio(core: dict) -> None:
    # (selectors comes with socket itself, see the module docstring.)
    for name in ("zenoh", "pymavlink", "asyncio", "ssl", "socketserver"):
        assert name not in core["present"], (name, core["present"])


def test_third_party_socket_import_is_what_we_think(core: dict, deps: dict) -> None:
    if "socket" not in deps["present"]:
        # The dependencies stopped importing socket: then the core must not either.
        assert "socket" not in core["present"], core["present"]
    else:
        assert not deps["project"]          # the probe of the dependencies is clean of us


def test_core_loads_no_adapter_module(core: dict) -> None:
    loaded = set(core["project"])
    assert set(CORE) <= loaded
    assert not loaded & ADAPTERS, loaded & ADAPTERS


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(
                node.func, "id", None)) in ("import_module", "__import__"):
            names.update(a.value for a in node.args if isinstance(a, ast.Constant)
                         and isinstance(a.value, str))
    return names


def test_no_project_module_of_the_core_imports_networking(core: dict) -> None:
    files = {k: Path(v) for k, v in core["files"].items() if v}
    assert len(files) >= len(CORE)
    for mod, path in sorted(files.items()):
        assert path.resolve().is_relative_to(ROOT), (mod, path)   # the editable checkout
        bad = {n for n in _imports(path)
               if n in NETWORK or n.split(".")[0] in NETWORK}
        assert not bad, f"{mod} ({path}) imports {sorted(bad)}"


def test_ast_scan_would_see_a_socket_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import os\nfrom socket import socket\nimport importlib\n"
                 "importlib.import_module('zenoh')\n")
    found = _imports(f)
    assert "socket" in found and "zenoh" in found
