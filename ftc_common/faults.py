"""Fault profiles and the disturbance, evaluated on arrays of times.

Invariants
----------
* Pure and vectorized: each function maps times (any shape) to values; no clock, no state.
* Actuator faults add to the input through E (40); the parameter fault scales A: dA = A f3.
* A fault is active on the half-open window [t0, t1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from .config import FaultSpec, Sinusoid

FloatArray = NDArray[np.float64]

_KIND_CODE = {"bias": 0, "step": 0, "sinusoid": 1, "ramp": 2, "intermittent": 3, "parameter": 4}


def fault_value(spec: FaultSpec, t: FloatArray) -> FloatArray:
    """Value of one fault at times ``t`` (zero outside its window)."""
    return _values(_FaultTable.of([[spec]]), np.asarray(t, float)[..., None])[..., 0]


@dataclass(frozen=True, slots=True)
class _FaultTable:
    """Faults of many scenarios as flat parameter arrays, for vectorized evaluation."""

    scenario: NDArray[np.intp]
    channel: NDArray[np.intp]   # actuator index, or -1 for the parameter fault
    code: NDArray[np.intp]
    offset: FloatArray
    amplitude: FloatArray
    omega: FloatArray
    t0: FloatArray
    t1: FloatArray
    ramp: FloatArray
    period: FloatArray
    duty: FloatArray

    @staticmethod
    def of(fault_lists: Sequence[Sequence[FaultSpec]]) -> "_FaultTable":
        rows = [(i, f) for i, faults in enumerate(fault_lists) for f in faults]

        def col(get, dtype=float):  # type: ignore[no-untyped-def]
            return np.array([get(i, f) for i, f in rows], dtype=dtype)

        return _FaultTable(
            scenario=col(lambda i, f: i, np.intp),
            channel=col(lambda i, f: f.actuator, np.intp),
            code=col(lambda i, f: _KIND_CODE[f.kind], np.intp),
            offset=col(lambda i, f: f.offset), amplitude=col(lambda i, f: f.amplitude),
            omega=col(lambda i, f: f.omega_rad_s), t0=col(lambda i, f: f.t0_s),
            t1=col(lambda i, f: f.t1_s), ramp=col(lambda i, f: f.ramp_s),
            period=col(lambda i, f: f.period_s), duty=col(lambda i, f: f.duty),
        )


def _values(tab: _FaultTable, t: FloatArray) -> FloatArray:
    """Each fault's value; ``t`` broadcasts against the fault axis (last)."""
    active = (t >= tab.t0) & (t < tab.t1)
    since = t - tab.t0
    value = np.where(tab.code == 1, tab.offset + tab.amplitude * np.sin(tab.omega * t), tab.offset)
    value = np.where(tab.code == 2, tab.offset * np.clip(since / tab.ramp, 0.0, 1.0), value)
    on = np.mod(since, tab.period) < tab.duty * tab.period
    value = np.where((tab.code == 3) & ~on, 0.0, value)
    return np.where(active, value, 0.0)


class FaultSchedule:
    """Actuator faults f(t) (N x m) and parameter faults f3(t) (N) of N scenarios."""

    def __init__(self, fault_lists: Sequence[Sequence[FaultSpec]], m: int) -> None:
        self.n_scenarios = len(fault_lists)
        self.m = m
        self._tab = _FaultTable.of(fault_lists)
        self._is_param = self._tab.channel < 0

    def evaluate(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Faults at times ``t`` of shape (T,) (same for every scenario) or (T, N).

        Returns ``f`` of shape (T, N, m) and ``f3`` of shape (T, N).
        """
        t = np.asarray(t, float)
        T = t.shape[0]
        f = np.zeros((T, self.n_scenarios, self.m))
        f3 = np.zeros((T, self.n_scenarios))
        if self._tab.scenario.size == 0:
            return f, f3
        tt = t[:, None] if t.ndim == 1 else t[:, self._tab.scenario]
        vals = _values(self._tab, tt)                       # (T, n_faults)
        act = ~self._is_param
        if act.any():
            np.add.at(f, (slice(None), self._tab.scenario[act], self._tab.channel[act]),
                      vals[:, act])
        if self._is_param.any():
            np.add.at(f3, (slice(None), self._tab.scenario[self._is_param]),
                      vals[:, self._is_param])
        return f, f3


def disturbance(terms: Sequence[Sinusoid], t: FloatArray, phase_offsets: FloatArray | None = None
                ) -> FloatArray:
    """w(t) = sum_i a_i sin(omega_i t + phase_i + offset_i), shape (T,) or (T, N) with offsets (N, k)."""
    t = np.asarray(t, float)
    if not terms:
        return np.zeros(t.shape if phase_offsets is None else (t.shape[0], phase_offsets.shape[0]))
    a = np.array([s.amplitude for s in terms])
    w = np.array([s.omega_rad_s for s in terms])
    ph = np.array([s.phase_rad for s in terms])
    if phase_offsets is None:
        return np.sin(t[..., None] * w + ph) @ a
    return np.sin(t[:, None, None] * w + ph + phase_offsets[None]) @ a
