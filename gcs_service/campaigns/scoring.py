"""Scores of one run: detection, false alarms, tracking error, effort and recovery.

Invariant: pure functions of arrays and alarm documents; no I/O.

Definitions (also in docs/campaigns.md):

* detection delay of a fault: time from its onset t0 to the first fault-alarm raise in
  [t0, t1 + grace]; 0 if a fault alarm is already raised at t0; missed if there is none;
* false alarm: a fault-alarm raise after the warm-up that lies outside every fault window
  extended by ``settle_s`` (the residual's transient after a fault ends);
* RMS error of a window: sqrt(mean(e_i^2)) over its samples and the outputs, e = r - y;
* recovery time: the first time after t0 from which |e|_inf stays inside ``tolerance`` until
  the window ends; None if it never does.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import Scenario

FloatArray = NDArray[np.float64]


def _fault_events(alarms: Sequence[dict[str, Any]]) -> list[tuple[str, float]]:
    ev = [(a["event"], float(a["t_s"])) for a in alarms if a.get("kind") == "fault"]
    return sorted(ev, key=lambda e: e[1])


def _alarm_active_at(events: list[tuple[str, float]], t: float) -> bool:
    state = False
    for kind, te in events:
        if te >= t:
            break
        state = kind == "raise"
    return state


def detections(scenario: Scenario, events: Sequence[tuple[str, float]], *, grace_s: float,
               settle_s: float, warmup_s: float) -> tuple[list[float | None], list[float]]:
    """Detection delay of each fault (None: missed) and the false-alarm times, by the rules
    above, from time-sorted fault-alarm events ``(event, t_s)`` with event "raise"/"clear"."""
    events = list(events)
    raises = [te for kind, te in events if kind == "raise"]
    delays: list[float | None] = []
    explained: set[int] = set()
    for f in scenario.faults:
        t1 = min(f.t1_s, scenario.duration_s)
        delay = 0.0 if _alarm_active_at(events, f.t0_s) else None
        for i, te in enumerate(raises):
            if f.t0_s <= te <= t1 + grace_s:
                explained.add(i)
                if delay is None:
                    delay = te - f.t0_s
        for i, te in enumerate(raises):
            if f.t0_s <= te < t1 + settle_s:
                explained.add(i)
        delays.append(delay)
    false = [te for i, te in enumerate(raises) if i not in explained and te >= warmup_s]
    return delays, false


def score_run(scenario: Scenario, t_s: FloatArray, y: FloatArray, r: FloatArray,
              u_add: FloatArray, alarms: Sequence[dict[str, Any]], *, tolerance: float,
              grace_s: float, settle_s: float, warmup_s: float, fault_free_s: float
              ) -> dict[str, Any]:
    delays, false = detections(scenario, _fault_events(alarms), grace_s=grace_s,
                               settle_s=settle_s, warmup_s=warmup_s)
    e = r[None, :] - y
    e_inf = np.abs(e).max(axis=1) if len(e) else np.zeros(0)
    faults = []
    for f, delay in zip(scenario.faults, delays):
        t1 = min(f.t1_s, scenario.duration_s)
        sel = (t_s >= f.t0_s) & (t_s <= t1)
        rms = float(np.sqrt(np.mean(e[sel] ** 2))) if sel.any() else None
        recovery = None
        if sel.any():
            inside = e_inf[sel] <= tolerance
            # Last sample outside the band; recovered from the sample after it.
            outside = np.flatnonzero(~inside)
            if outside.size == 0:
                recovery = 0.0
            elif outside[-1] < inside.size - 1:
                recovery = float(t_s[sel][outside[-1] + 1] - f.t0_s)
        faults.append({"name": f.name, "kind": f.kind, "t0_s": f.t0_s, "t1_s": t1,
                       "detected": delay is not None, "delay_s": delay, "rms_error": rms,
                       "recovery_s": recovery})
    hours = fault_free_s / 3600.0
    return {
        "faults": faults,
        "missed": sum(1 for f in faults if not f["detected"]),
        "false_alarms": len(false),
        "false_alarm_times_s": false,
        "fault_free_s": fault_free_s,
        "false_alarm_rate_per_h": (len(false) / hours) if hours > 0 else None,
        "peak_abs_u_add": [float(v) for v in np.abs(u_add).max(axis=0)] if len(u_add) else [],
        "rms_error_whole_run": float(np.sqrt(np.mean(e**2))) if len(e) else None,
        "link_alarms": sum(1 for a in alarms if a.get("kind") == "link"
                           and a.get("event") == "raise"),
    }
