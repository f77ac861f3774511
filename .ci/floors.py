"""Print pip constraints that pin every dependency to its declared floor.

    python .ci/floors.py [EXTRA ...] > floors.txt
    pip install -c floors.txt '.[test]'

Reads ``pyproject.toml``: the core dependencies and the named extras (default: ``test``). A
requirement ``name>=X`` becomes ``name==X``; one without a floor is an error, because a floor
that is not declared cannot be tested. This is the same set as ``uv pip install
--resolution lowest-direct``, with the pip that CI already has.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*(.*?)\s*(;.*)?$")


def floor_of(requirement: str) -> tuple[str, str]:
    """(name, floor version) of ``name[extras]>=X[,<Y]``; ValueError without a floor."""
    m = _REQ.match(requirement)
    if not m:
        raise ValueError(f"cannot read the requirement {requirement!r}")
    name, spec = m.group(1), m.group(3)
    floors = [v.strip() for op, v in re.findall(r"(>=|==|~=)\s*([^,\s]+)", spec)]
    if not floors:
        raise ValueError(f"{requirement!r} declares no floor (>=, == or ~=)")
    return name, floors[0]


def constraints(pyproject: dict, extras: list[str]) -> list[str]:
    project = pyproject["project"]
    reqs = list(project.get("dependencies", []))
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            raise ValueError(f"pyproject.toml has no extra {extra!r} (has: {', '.join(optional)})")
        reqs += optional[extra]
    return [f"{name}=={version}" for name, version in map(floor_of, reqs)]


def main(argv: list[str] | None = None) -> int:
    extras = (sys.argv[1:] if argv is None else argv) or ["test"]
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    try:
        print("\n".join(constraints(data, extras)))
    except ValueError as exc:
        print(f"floors: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
