"""Fixtures the tests share: the shipped vehicle configuration and its two gain sets.

Loaded once per session from ``config/``; tests that need another configuration build it from
these with ``dataclasses.replace``. Plain helpers are in ``support.py`` and the float
tolerances in ``tolerance.py``.

Every test, and every process it starts, has its own user state directory (where the service
keeps its default alarm logs), so no test writes into the real home, and none reads a
configuration directory named by the environment.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))   # support, tolerance, from any subdir

from ftc_common.config import VehicleConfig, load_vehicle_config  # noqa: E402
from ftc_common.model.gains import GainSet, load_gains  # noqa: E402
from support import GAINS_DIR, VTOL  # noqa: E402


@pytest.fixture(autouse=True)
def _isolated_user_dirs(tmp_path_factory: pytest.TempPathFactory,
                        monkeypatch: pytest.MonkeyPatch) -> None:
    # platformdirs' user_state_dir on Linux; subprocesses inherit the environment.
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))
    monkeypatch.delenv("FTC_GCS_CONFIG_DIR", raising=False)


@pytest.fixture(scope="session")
def cfg() -> VehicleConfig:
    """``config/vtol.toml``: the plant, rates, FTC settings and the paper scenario."""
    return load_vehicle_config(VTOL)


@pytest.fixture(scope="session")
def gain_sets(cfg: VehicleConfig) -> dict[str, GainSet]:
    """The shipped gain sets by name: ``paper`` (continuous autopilot) and ``synth``."""
    return {n: load_gains(GAINS_DIR / f"{n}.toml", cfg.plant) for n in ("paper", "synth")}


@pytest.fixture(scope="session")
def paper(gain_sets: dict[str, GainSet]) -> GainSet:
    return gain_sets["paper"]


@pytest.fixture(scope="session")
def synth(gain_sets: dict[str, GainSet]) -> GainSet:
    """``config/gains/synth.toml`` as shipped (with its certificate and calibration)."""
    return gain_sets["synth"]
