"""The numerical core loads no networking at run time: no zenoh, pymavlink or asyncio (STYLE.md 1).

The static rule (no layer of the core *imports* socket, asyncio, subprocess, zenoh or pymavlink,
directly or through the project's modules) is import-linter's, in tests/unit/test_layers.py. This
module checks what a fresh interpreter actually loads when it imports the core.

Why ``socket`` is not asserted on ``sys.modules`` directly: scipy itself pulls it in
(scipy.linalg -> scipy._lib.array_api_compat -> numpy.testing -> importlib.metadata ->
email.utils -> socket), so any module using scipy has ``socket`` in ``sys.modules``.
``test_third_party_socket_import_is_what_we_think`` pins that fact down; when it stops being
true the stronger direct assertion is made instead. The set of project modules loaded must not
include any adapter (udp, MAVLink codec, Zenoh bus, ...).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CORE = [
    "gcs_service.design.synthesis", "gcs_service.design.certify", "gcs_service.design.calibration",
    "gcs_service.core.ftc", "gcs_service.core.detector", "gcs_service.core.channel",
    "gcs_service.sim.simulate", "gcs_service.sim.batch",
    "ftc_common.model.closed_loop", "ftc_common.model.guard", "ftc_common.model.discrete",
    "ftc_common.model.faults", "ftc_common.model.gains", "ftc_common.config",
]
NETWORK = {"socket", "_socket", "zenoh", "pymavlink", "asyncio", "ssl", "selectors",
           "socketserver", "http", "urllib.request"}
ADAPTERS = {"ftc_common.io.udp", "ftc_common.mavlink.codec", "ftc_common.mavlink.signing",
            "ftc_common.mavlink.telemetry", "ftc_common.mavlink.tlog", "gcs_service.bus.zenoh_bus",
            "gcs_service.bus.monitor", "gcs_service.bus.alarm_log", "gcs_service.service.app",
            "gcs_service.cli"}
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
