"""A run read back from its MCAP recording alone: the arrays the demo's figures and metrics and
the campaign's scores are computed from.

Invariant: what is read is what the service received and decided (y, the applied input, its
u_add, its alarms, the vehicle's fault state); nothing comes from the tlogs or ``trace.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftc_common.errors import ConfigError
from gcs_service.viz.record import read_documents

FloatArray = NDArray[np.float64]
WINDOW_NAMES = ("f1", "f2", "f3")
"""The paper's names of the fault slots delta_c, delta_l and the parameter fault."""


@dataclass
class RecordedRun:
    """One vehicle of one recording, as arrays (time axis first)."""

    t_s: FloatArray
    y: FloatArray
    r: FloatArray
    u_mean: FloatArray
    u_add: FloatArray
    """The u_add the vehicle applied over (t_k, t_k+1], at sample k (as ``demo`` plots it)."""
    alarms: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)

    def windows(
        self, duration_s: float | None = None
    ) -> list[tuple[str, float, float]]:
        """(name, t0, t1) of every fault the vehicle reported armed, t1 cut at the run's end
        (the last sample when ``duration_s`` is None), in onset order."""
        end = float(self.t_s[-1]) if duration_s is None else duration_s
        seen: dict[tuple[int, float], float] = {}
        for doc in self.faults:
            for i, (t0, t1) in enumerate(zip(doc["t0_s"], doc["t1_s"])):
                if t0 is not None:
                    seen[(i, t0)] = end if t1 is None else min(t1, end)
        return sorted(
            ((WINDOW_NAMES[i], t0, t1) for (i, t0), t1 in seen.items()),
            key=lambda w: (w[1], w[0]),
        )

    def rms(self, t0_s: float, t1_s: float) -> float:
        """RMS of e = r - y over the samples in [t0, t1] and the outputs (as the demo)."""
        sel = (self.t_s >= t0_s) & (self.t_s <= t1_s)
        e = self.r[None, :] - self.y[sel]
        return float(np.sqrt(np.mean(e**2)))


def read_run(path: str | Path, vehicle: str = "vehicle1") -> RecordedRun:
    """The run of ``vehicle`` in the recording ``path``.

    Raises
    ------
    ConfigError
        If the recording has no sample of that vehicle.
    """
    docs = read_documents(path)
    out = docs.get(f"/{vehicle}/output", [])
    applied = docs.get(f"/{vehicle}/u_applied", [])
    if not out or len(out) != len(applied):
        raise ConfigError(
            f"{path}: no samples of {vehicle!r} recorded "
            f"(topics: {', '.join(sorted(docs)) or 'none'})"
        )
    t = np.array([d["t_s"] for d in out], float)
    y = np.array([d["y"] for d in out], float)
    r = np.array(out[0]["r"], float)
    u_mean = np.array([d["values"] for d in applied], float)
    ua = np.array([d["u_add"] for d in applied], float)
    # u_add applied over (t_k, t_k+1] is reported with sample k+1 (as gcs_service.runs.live).
    u_add = np.vstack([ua[1:], ua[-1:]])
    return RecordedRun(
        t,
        y,
        r,
        u_mean,
        u_add,
        docs.get(f"/{vehicle}/alarm", []),
        docs.get(f"/{vehicle}/fault", []),
    )


def demo_metrics(runs: dict[str, RecordedRun]) -> dict[str, Any]:
    """The metrics ``demo`` writes for one gain set (``gcs_service.paper.figures.metrics_for``),
    from its recorded variants ("none", "gamma_1", ...) alone: the windows are the faults the
    vehicle reported."""
    first = next(iter(runs.values()))
    end = float(first.t_s[-1])
    windows = [
        {
            "name": name,
            "t0_s": t0,
            "t1_s": t1,
            "rms_error": {k: run.rms(t0, t1) for k, run in runs.items()},
        }
        for name, t0, t1 in first.windows()
    ]
    return {
        "windows": windows,
        "rms_error_whole_run": {k: run.rms(0.0, end) for k, run in runs.items()},
        "peak_abs_u_add": {
            k: float(np.abs(run.u_add).max()) for k, run in runs.items()
        },
    }
