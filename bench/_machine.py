"""What every benchmark prints first: the machine, the interpreter and the library versions."""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def describe(*dists: str) -> dict[str, str]:
    """The machine and the versions of ``dists`` (plus numpy), as a flat mapping."""
    info = {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "system": f"{platform.system()} {platform.release()}",
    }
    for dist in ("numpy", *dists):
        info[dist] = _version(dist)
    return info


def print_machine(*dists: str) -> dict[str, str]:
    info = describe(*dists)
    print("machine: " + ", ".join(f"{k} {v}" for k, v in info.items()), file=sys.stdout)
    return info
