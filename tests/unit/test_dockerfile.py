"""The Dockerfile, checked statically (no container engine runs where the tests do): a slim
Python base, a non-root user, the ports it exposes equal to the documented ones and to the
commands' defaults, and an entry point that is one of the package's console scripts."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, with continuation lines joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _documented_ports() -> set[str]:
    table = (ROOT / "docs" / "container.md").read_text().split("## Ports", 1)[1]
    return {f"{port}/{proto}" for port, proto in re.findall(r"^\| (\d+) \| (udp|tcp) \|", table, re.M)}


def test_the_base_is_a_slim_python_3_11() -> None:
    froms = [args for word, args in _instructions() if word == "FROM"]
    assert froms == ["python:3.11-slim"]


def test_it_runs_as_a_user_that_is_not_root() -> None:
    users = [args for word, args in _instructions() if word == "USER"]
    assert users, "no USER: the container would run as root"
    assert users[-1] not in ("root", "0") and not users[-1].startswith(("root:", "0:"))
    # The user is created before it is switched to.
    run = " ".join(args for word, args in _instructions() if word == "RUN")
    assert re.search(rf"useradd\b[^&]*\b{re.escape(users[-1])}\b", run)


def test_the_exposed_ports_are_the_documented_ones_and_the_defaults() -> None:
    exposed = set(" ".join(a for w, a in _instructions() if w == "EXPOSE").split())
    assert exposed == _documented_ports()
    import argparse

    from gcs_service.service.app import DEFAULT_LISTEN_PORT, add_arguments
    from gcs_service.viz.address import DEFAULT_PORT
    from sim_vehicle.cli import _build_parser as vehicle_parser

    defaults = {f"{DEFAULT_LISTEN_PORT}/udp", f"{DEFAULT_PORT}/tcp"}
    listen = vehicle_parser().get_default("listen")
    defaults.add(f"{listen.rsplit(':', 1)[1]}/udp")
    run = argparse.ArgumentParser()
    add_arguments(run)
    zenoh_help = next(a.help for a in run._actions if "--zenoh-listen" in a.option_strings)
    defaults.add(re.search(r"tcp/127\.0\.0\.1:(\d+)", zenoh_help).group(1) + "/tcp")  # type: ignore[union-attr]
    assert exposed == defaults


def test_the_entry_point_is_a_console_script_of_the_package() -> None:
    entry = [args for word, args in _instructions() if word == "ENTRYPOINT"]
    assert len(entry) == 1
    argv = __import__("json").loads(entry[0])     # the exec form: no shell in between
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert argv[0] in scripts


def test_the_image_installs_the_package_and_copies_no_checkout_state() -> None:
    runs = " ".join(a for w, a in _instructions() if w == "RUN")
    assert "pip install" in runs
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".git", ".venv", "build"} <= set(ignored)
