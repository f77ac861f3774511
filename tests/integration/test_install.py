"""The package as a user has it: built from a copy of the checkout, installed (not editable)
into a new virtual environment, and run from an empty directory.

The new environment gets no network and no copy of the dependencies: a ``.pth`` file lists
the site-packages of the interpreter running the tests, after the environment's own, and
pip builds without build isolation (the ``test`` extra has the build requirements). The
checkout is not importable from there: ``PYTHONPATH`` is dropped, and the test asserts that
the modules come from the new environment.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import venv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from support import ROOT

TIMEOUT_S = 300
_COPIED = ("pyproject.toml", "README.md", "config", "ftc_common", "gcs_service", "sim_vehicle")


@dataclass(frozen=True)
class Installed:
    bin: Path
    site_packages: Path
    env: dict[str, str]


def _run(cmd: list[str | Path], cwd: Path, env: dict[str, str]
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S, stdin=subprocess.DEVNULL, check=False)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    base = tmp_path_factory.mktemp("install")
    src = base / "src"
    src.mkdir()
    for name in _COPIED:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False, symlinks=os.name != "nt").create(env_dir)
    bin_dir = env_dir / ("Scripts" if os.name == "nt" else "bin")
    python = bin_dir / "python"
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    purelib = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                        base, env).stdout.strip())
    # The running interpreter's packages (dependencies, pip, setuptools), after the new ones.
    (purelib / "_running_interpreter.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    done = _run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                 "--no-index", "--no-cache-dir", "--ignore-installed", src], base, env)
    assert done.returncode == 0, done.stdout + done.stderr
    return Installed(bin=bin_dir, site_packages=purelib, env=env)


@pytest.fixture()
def empty(tmp_path: Path) -> Iterator[Path]:
    """The working directory of every command: empty, and checked empty at the end."""
    d = tmp_path / "empty"
    d.mkdir()
    yield d
    assert sorted(p.name for p in d.iterdir()) == []


def test_the_installed_modules_and_configuration_are_the_new_environment_s(
        installed: Installed, empty: Path) -> None:
    code = ("import json, ftc_common, gcs_service, sim_vehicle; from ftc_common import paths; "
            "print(json.dumps([m.__file__ for m in (ftc_common, gcs_service, sim_vehicle)] + "
            "[str(paths.shipped_config_dir()), [str(p) for p in paths.installed_package_dirs()]]))")
    done = _run([installed.bin / "python", "-c", code], empty, installed.env)
    assert done.returncode == 0, done.stderr
    *files, config, protected = json.loads(done.stdout)
    assert all(Path(f).is_relative_to(installed.site_packages) for f in files)
    assert Path(config) == installed.site_packages / "ftc_common" / "config_data"
    shipped = sorted(p.relative_to(ROOT / "config") for p in (ROOT / "config").rglob("*.toml"))
    assert sorted(p.relative_to(config) for p in Path(config).rglob("*.toml")) == shipped
    assert Path(protected[0]) == installed.site_packages / "ftc_common"
    for prog in ("gcs-service", "sim-vehicle"):
        done = _run([installed.bin / prog, "--version"], empty, installed.env)
        assert done.returncode == 0 and done.stdout.startswith(f"{prog} 0."), done.stderr


def test_reproduce_demo_and_a_campaign_run_from_an_empty_directory(
        installed: Installed, empty: Path, tmp_path: Path) -> None:
    gcs = installed.bin / "gcs-service"
    out = tmp_path / "out"
    done = _run([gcs, "reproduce", "--out", out / "reproduce", "--no-figures"], empty,
                installed.env)
    assert done.returncode == 0, done.stderr
    assert "figures" not in done.stdout and not list((out / "reproduce").glob("*.png"))
    metrics = json.loads((out / "reproduce" / "metrics.json").read_text())
    assert set(metrics["gain_sets"]) == {"paper", "synth"}
    # The live loop: the vehicle and the service find the configuration by themselves.
    done = _run([gcs, "demo", "--out", out / "demo", "--duration", "1", "--no-figures",
                 "--gains", installed.site_packages / "ftc_common/config_data/gains/synth.toml",
                 "--cpus", "none"], empty, installed.env)
    assert done.returncode == 0, done.stdout + done.stderr
    runs = json.loads((out / "demo" / "metrics.json").read_text())["gain_sets"]["synth"]["runs"]
    # 1 s at 250 Hz, t = 0 to 1 s with both ends, in each of the three variants.
    assert len(runs) == 3 and all(r["samples"] == 251 for r in runs.values()), runs
    done = _run([gcs, "campaign", "smoke", "--out", out / "smoke", "--limit", "1",
                 "--cpus", "none"], empty, installed.env)
    assert done.returncode == 0, done.stdout + done.stderr
    results = [json.loads(line) for line in (out / "smoke" / "results.jsonl").open()]
    assert [r["status"] for r in results] == ["ok"]
    assert (out / "smoke" / "report.md").is_file()


def test_commands_that_write_refuse_the_installed_package_and_init_gives_a_copy(
        installed: Installed, empty: Path, tmp_path: Path) -> None:
    gcs = installed.bin / "gcs-service"
    shipped = installed.site_packages / "ftc_common" / "config_data"
    before = {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()}
    for argv in (["synth", "--out", shipped / "gains" / "mine.toml"], ["calibrate", "--write"]):
        done = _run([gcs, *argv], empty, installed.env)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr
        assert "inside the installed package" in lines[0] and "gcs-service init DIR" in lines[0]
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before
    mine = tmp_path / "mine"
    done = _run([gcs, "init", mine], empty, installed.env)
    assert done.returncode == 0 and f"FTC_GCS_CONFIG_DIR={mine}" in done.stdout, done.stderr
    # Pointed at the copy, the commands read it (and may write it).
    env = {**installed.env, "FTC_GCS_CONFIG_DIR": str(mine)}
    # A short delay sweep: the margins are the unit tests' (test_delay_margin, test_predictor);
    # here what matters is which files the installed command reads.
    done = _run([gcs, "certify", "--json", "--delay-sweep-ms", "40"], empty, env)
    assert done.returncode == 0, done.stderr
    checked = [json.loads(line)["gains"] for line in done.stdout.splitlines()]
    assert checked == [str(mine / "gains" / "paper.toml"), str(mine / "gains" / "synth.toml")]
