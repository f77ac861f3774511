"""Where the configuration set is, how a path written inside a file is read, and where output
may go.

Invariants
----------
* The configuration set (vehicle file, gain sets, campaigns, Zenoh examples) ships inside the
  installed package as ``ftc_common/config_data`` (the repository's ``config/``; a source
  checkout or an editable install reads ``config/`` itself). It is found through the package,
  never through the working directory. ``FTC_GCS_CONFIG_DIR`` names another set, such as the
  copy ``gcs-service init DIR`` writes.
* A relative path written inside a file is relative to the directory of that file. For one
  release, a path that exists only relative to the working directory is still taken, with one
  warning line that says how to write it.
* Output checks (:func:`check_output_file`, :func:`check_output_dir`, :func:`refuse_installed`)
  run before any work; they create nothing.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path

from .errors import ConfigError

log = logging.getLogger(__name__)

#: Environment variable naming the configuration directory used when no path is given.
CONFIG_DIR_ENV = "FTC_GCS_CONFIG_DIR"

#: Name of the configuration set inside the installed ``ftc_common`` package.
PACKAGED_CONFIG = "config_data"

#: The files of a configuration set that the commands read when given no path.
VEHICLE_FILE = "vtol.toml"
GAIN_FILES = ("gains/paper.toml", "gains/synth.toml")
SYNTH_GAINS = "gains/synth.toml"

_PACKAGES = ("ftc_common", "gcs_service", "sim_vehicle")


def _package_dir() -> Path:
    return Path(str(resources.files("ftc_common")))


def shipped_config_dir() -> Path:
    """The configuration set that came with the package.

    In an installed wheel it is ``ftc_common/config_data``; in a source checkout (an editable
    install, or the checkout on ``PYTHONPATH``) it is the checkout's ``config/``.
    """
    package = _package_dir()
    packaged = package / PACKAGED_CONFIG
    if (packaged / VEHICLE_FILE).is_file():
        return packaged
    return package.parent / "config"


def installed_package_dirs() -> tuple[Path, ...]:
    """The directories of the installed packages, which no command writes into; empty when
    the code runs from a source checkout (where ``config/`` is the working copy)."""
    package = _package_dir()
    if not (package / PACKAGED_CONFIG).is_dir():
        return ()
    return tuple((package.parent / name).resolve() for name in _PACKAGES)


def config_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The configuration directory: ``$FTC_GCS_CONFIG_DIR`` if set, else the shipped set."""
    env = os.environ if environ is None else environ
    chosen = env.get(CONFIG_DIR_ENV)
    return Path(chosen) if chosen else shipped_config_dir()


def check_config_dir(environ: Mapping[str, str] | None = None) -> None:
    """ConfigError (one line) if ``$FTC_GCS_CONFIG_DIR`` is set but not a directory."""
    env = os.environ if environ is None else environ
    chosen = env.get(CONFIG_DIR_ENV)
    if chosen and not Path(chosen).is_dir():
        raise ConfigError(f"{CONFIG_DIR_ENV}={chosen}: not a directory (write one with "
                          "`gcs-service init DIR`)")


def default_config() -> str:
    """The vehicle file read when ``--config`` is not given."""
    return str(config_dir() / VEHICLE_FILE)


def default_gains() -> list[str]:
    """The gain sets read when ``--gains`` is not given (paper, synth)."""
    base = config_dir()
    return [str(base / name) for name in GAIN_FILES]


def default_synth_gains() -> str:
    """The synthesized gain set read when one gain file is expected and none is given."""
    return str(config_dir() / SYNTH_GAINS)


def resolve_in_file(value: str, source: str | os.PathLike[str], key: str) -> str:
    """A path written in the file ``source`` under ``key``, as a path usable from here.

    Absolute paths (and ``~``) are taken as they are. A relative path is relative to the
    directory of ``source``. If nothing exists there but the path exists relative to the
    working directory, that is taken, with one warning: the form that stops working in the
    next release.
    """
    path = Path(value).expanduser()
    if path.is_absolute():
        return str(path)
    # Normalised, so that "campaigns/../vtol.toml" reads (and fingerprints) as "vtol.toml".
    beside = os.path.normpath(Path(source).parent / path)
    if os.path.exists(beside) or not path.exists():
        return beside
    log.warning("%s: key '%s': '%s' is read relative to the working directory; paths in a "
                "file are relative to the file (write '%s'), and the old reading goes in the "
                "next release", source, key, value,
                os.path.relpath(path.resolve(), Path(source).resolve().parent))
    return str(path)


def refuse_installed(path: str | os.PathLike[str], option: str) -> None:
    """ConfigError if ``path`` lies inside the installed package: its configuration set is
    read-only, and an editable copy is what ``gcs-service init`` writes."""
    target = Path(path).resolve()
    for root in installed_package_dirs():
        if target == root or root in target.parents:
            raise ConfigError(f"{option} {path}: inside the installed package ({root}); "
                              "write an editable copy with `gcs-service init DIR` and use "
                              "the files in DIR")


def _first_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists() or candidate.is_symlink():
            return candidate
    return Path(".")


def _check_parent(path: Path, option: str) -> None:
    anchor = _first_existing(path.parent if str(path.parent) else Path("."))
    if not anchor.is_dir():
        raise ConfigError(f"{option} {path}: {anchor} is not a directory")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: {anchor} is not writable")


def check_output_file(path: str | os.PathLike[str], option: str) -> None:
    """ConfigError (one line naming ``option``) unless ``path`` can be written as a file:
    not a directory, and every existing ancestor a writable directory."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a directory, expected a file")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"{option} {p}: is not writable")
    _check_parent(p, option)


def check_output_dir(path: str | os.PathLike[str], option: str) -> None:
    """ConfigError (one line naming ``option``) unless ``path`` is, or can be made, a
    writable directory."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise ConfigError(f"{option} {p}: exists and is not a directory")
        if not os.access(p, os.W_OK | os.X_OK):
            raise ConfigError(f"{option} {p}: is not writable")
        return
    _check_parent(p, option)
