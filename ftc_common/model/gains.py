"""Gain sets (L, Kx, Kr, K) and their certificates, read from and written to TOML.

Invariants
----------
* A loaded gain set has the shapes the plant implies and finite entries.
* A synthesized gain set is only written together with the certificate it passed; the
  certificate is stored verbatim under ``[certificate]`` so anyone can re-check it.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import Plant, TableReader, read_toml
from ftc_common.errors import ConfigError

FloatArray = NDArray[np.float64]

AUTOPILOT_MODES = ("continuous", "discrete")


@dataclass(frozen=True, slots=True)
class GainSet:
    """Observer gain L (7)-(8), state feedback Kx (12), feedforward Kr (17), additive gain K (36)."""

    name: str
    L: FloatArray
    Kx: FloatArray
    Kr: FloatArray
    K: FloatArray
    autopilot: str = "discrete"
    """How the vehicle runs u = Kx x + Kr r: "discrete" at the autopilot rate, or "continuous"."""
    certificate: Mapping[str, Any] | None = field(default=None, compare=False)
    detector: Mapping[str, Any] | None = field(default=None, compare=False)
    """The residual detector calibrated for this observer gain L ([detector] table), if any."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "autopilot": self.autopilot,
            "L": self.L.tolist(),
            "Kx": self.Kx.tolist(),
            "Kr": self.Kr.tolist(),
            "K": self.K.tolist(),
            "certificate": dict(self.certificate) if self.certificate else None,
            "detector": dict(self.detector) if self.detector else None,
        }


def gains_from_mapping(data: Mapping[str, Any], plant: Plant, source: str) -> GainSet:
    r = TableReader(data, source).table("gains")
    n, m, p = plant.n, plant.m, plant.p
    cert = data.get("certificate")
    if cert is not None and not isinstance(cert, Mapping):
        raise ConfigError(f"{source}: key 'certificate': expected a table")
    return GainSet(
        name=r.string("name", Path(source).stem),
        L=r.matrix("L", (n, p)),
        Kx=r.matrix("Kx", (m, n)),
        Kr=r.matrix("Kr", (m, p)),
        K=r.matrix("K", (m, p)),
        autopilot=r.string("autopilot", "discrete", choices=AUTOPILOT_MODES),
        certificate=cert,
        detector=_detector_table(data, source),
    )


def _detector_table(data: Mapping[str, Any], source: str) -> Mapping[str, Any] | None:
    det = data.get("detector")
    if det is None:
        return None
    if not isinstance(det, Mapping):
        raise ConfigError(f"{source}: key 'detector': expected a table")
    return det


def load_gains(path: str | Path, plant: Plant) -> GainSet:
    return gains_from_mapping(read_toml(path), plant, str(path))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, np.ndarray):
        return _toml_value(value.tolist())
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: str) -> str:
    bare = key.replace("_", "").replace("-", "")
    return key if bare.isascii() and bare.isalnum() else json.dumps(key)


def _toml_table(name: str, table: Mapping[str, Any]) -> list[str]:
    lines = [f"[{name}]"]
    subtables = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            subtables.append((f"{name}.{_toml_key(key)}", value))
        elif value is not None:
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    out = lines + [""]
    for sub_name, sub in subtables:
        out += _toml_table(sub_name, sub)
    return out


def write_gains(path: str | Path, gains: GainSet, header: str = "") -> None:
    """Write a gain set and its certificate atomically (temp file, then rename)."""
    path = Path(path)
    body = {k: v for k, v in gains.as_dict().items() if k not in ("certificate", "detector")}
    lines = [f"# {line}" for line in header.splitlines()] + [""] if header else []
    lines += _toml_table("gains", body)
    if gains.detector:
        lines += _toml_table("detector", gains.detector)
    if gains.certificate:
        lines += _toml_table("certificate", gains.certificate)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write("\n".join(lines))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
