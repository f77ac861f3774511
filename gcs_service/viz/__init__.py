"""Viewing and recording a run: MCAP files, CSV export and the Foxglove WebSocket server.

This layer is the only one that imports the optional extra ``[viz]`` (``mcap``,
``foxglove-sdk``), and only in its submodules: importing this package costs nothing, and the
service imports it only when ``--record`` or ``--foxglove`` asks for it. import-linter holds
every other layer to not importing ``mcap`` or ``foxglove`` (``pyproject.toml``), and
``tests/unit/test_viz_imports.py`` that the core's import path does not pull them in.
"""

from __future__ import annotations

import importlib.util

from ftc_common.errors import ConfigError

EXTRA_HINT = "pip install 'ftc-gcs[viz]'"


def require(module: str, option: str) -> None:
    """Raise ConfigError, in one line naming ``option``, if ``module`` is not installed."""
    if importlib.util.find_spec(module) is None:
        raise ConfigError(
            f"{option} needs the optional package {module!r} of the [viz] "
            f"extra: {EXTRA_HINT}"
        )


def available(module: str) -> bool:
    """``module`` (``mcap`` or ``foxglove``) is installed."""
    return importlib.util.find_spec(module) is not None
