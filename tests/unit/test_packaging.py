"""The package list and the package data in pyproject.toml against the tree: a new
subpackage, or a new kind of file in config/, cannot be left out of the wheel unnoticed.
(tests/integration/test_install.py installs the wheel and runs it.)"""

from __future__ import annotations

import fnmatch
import tomllib

from support import CONFIG_DIR, ROOT

SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_is_listed() -> None:
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for root in ("ftc_common", "gcs_service", "sim_vehicle")
             for p in (ROOT / root).rglob("__init__.py")}
    assert set(SETUPTOOLS["packages"]) == found | {"ftc_common.config_data"}
    assert all(name in SETUPTOOLS["packages"] for name in SETUPTOOLS["package-data"])


def test_the_configuration_set_is_package_data() -> None:
    assert SETUPTOOLS["package-dir"] == {"ftc_common.config_data": "config"}
    patterns = SETUPTOOLS["package-data"]["ftc_common.config_data"]
    files = [p.relative_to(CONFIG_DIR).as_posix() for p in CONFIG_DIR.rglob("*") if p.is_file()]
    assert "vtol.toml" in files and "gains/synth.toml" in files
    missed = [f for f in files
              if not any(fnmatch.fnmatch(f, pat) and f.count("/") == pat.count("/")
                         for pat in patterns)]
    assert missed == []
