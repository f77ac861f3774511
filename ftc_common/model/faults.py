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

from ftc_common.config import FaultSpec, Sinusoid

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

    _FIELDS = ("code", "offset", "amplitude", "omega", "t0", "t1", "ramp", "period", "duty")

    def keys(self) -> list[tuple[float, ...]]:
        """Per row, the parameters its value depends on (not its scenario or channel)."""
        return list(zip(*(getattr(self, name).tolist() for name in self._FIELDS)))

    def take(self, rows: NDArray[np.intp]) -> "_FaultTable":
        return _FaultTable(*(getattr(self, name)[rows] for name in self.__slots__))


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
    """Actuator faults f(t) (N x m) and parameter faults f3(t) (N) of N scenarios.

    Scenarios are grouped by their fault lists: each distinct fault is evaluated once per call
    and each distinct list once, then copied out to its scenarios.
    """

    def __init__(self, fault_lists: Sequence[Sequence[FaultSpec]], m: int) -> None:
        self.n_scenarios = len(fault_lists)
        self.m = m
        self._tab = _FaultTable.of(fault_lists)
        self._is_param = self._tab.channel < 0
        # Per-scenario times: the fault sums of each (scenario, channel) target, in list order.
        target = np.where(self._is_param, -1, self._tab.scenario * m + self._tab.channel)
        self._act_sum = _Summation.of(target[~self._is_param], np.flatnonzero(~self._is_param))
        self._par_sum = _Summation.of(self._tab.scenario[self._is_param],
                                      np.flatnonzero(self._is_param))
        # Shared times: distinct faults and distinct fault lists.
        keys: dict[tuple[float, ...], int] = {}
        uniq_row: list[int] = []
        row_key = np.empty(self._tab.scenario.size, dtype=np.intp)
        for j, key in enumerate(self._tab.keys()):
            u = keys.setdefault(key, len(keys))
            if u == len(uniq_row):
                uniq_row.append(j)
            row_key[j] = u
        self._uniq = self._tab.take(np.array(uniq_row, dtype=np.intp))
        groups: dict[tuple[tuple[int, int], ...], int] = {}
        self.group = np.empty(self.n_scenarios, dtype=np.intp)
        """Index of each scenario's fault list among the distinct lists (N,)."""
        first = np.searchsorted(self._tab.scenario, np.arange(self.n_scenarios + 1))
        members: list[tuple[tuple[int, int], ...]] = []
        for i in range(self.n_scenarios):
            sig = tuple((int(self._tab.channel[j]), int(row_key[j])) for j in range(first[i], first[i + 1]))
            g = groups.setdefault(sig, len(groups))
            if g == len(members):
                members.append(sig)
            self.group[i] = g
        self.n_groups = len(members)
        rows = [(g, ch, u) for g, sig in enumerate(members) for ch, u in sig]
        g_ = np.array([r[0] for r in rows], dtype=np.intp)
        ch_ = np.array([r[1] for r in rows], dtype=np.intp)
        u_ = np.array([r[2] for r in rows], dtype=np.intp)
        act = ch_ >= 0
        self._g_act_sum = _Summation.of(g_[act] * m + ch_[act], u_[act])
        self._g_par_sum = _Summation.of(g_[~act], u_[~act])
        self._identity = bool(np.array_equal(self.group, np.arange(self.n_scenarios)))

    def evaluate_groups(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Faults of each distinct fault list at times ``t`` (T,): (T, G, m) and (T, G)."""
        t = np.asarray(t, float)
        T = t.shape[0]
        f = np.zeros((T, self.n_groups * self.m))
        f3 = np.zeros((T, self.n_groups))
        if self._uniq.scenario.size:
            vals = _values(self._uniq, t[:, None])
            self._g_act_sum.into(f, vals)
            self._g_par_sum.into(f3, vals)
        return f.reshape(T, self.n_groups, self.m), f3

    def evaluate(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Faults at times ``t`` of shape (T,) (same for every scenario) or (T, N).

        Returns ``f`` of shape (T, N, m) and ``f3`` of shape (T, N).
        """
        t = np.asarray(t, float)
        T = t.shape[0]
        if t.ndim == 1:
            fg, f3g = self.evaluate_groups(t)
            if self._identity:
                return fg, f3g
            if self.n_groups == 1:
                f = np.empty((T, self.n_scenarios, self.m))
                f3 = np.empty((T, self.n_scenarios))
                f[:] = fg
                f3[:] = f3g
                return f, f3
            return np.take(fg, self.group, axis=1), np.take(f3g, self.group, axis=1)
        f = np.zeros((T, self.n_scenarios * self.m))
        f3 = np.zeros((T, self.n_scenarios))
        if self._tab.scenario.size == 0:
            return f.reshape(T, self.n_scenarios, self.m), f3
        vals = _values(self._tab, t[:, self._tab.scenario])    # (T, n_faults)
        self._act_sum.into(f, vals)
        self._par_sum.into(f3, vals)
        return f.reshape(T, self.n_scenarios, self.m), f3


@dataclass(frozen=True, slots=True)
class _Summation:
    """Adds value columns into target columns, duplicates in their given order."""

    source: NDArray[np.intp]   # value columns, sorted by target (stable)
    starts: NDArray[np.intp]   # first position of each target's run in ``source``
    targets: NDArray[np.intp]  # distinct targets
    simple: bool               # no target receives two values

    @staticmethod
    def of(target: NDArray[np.intp], source: NDArray[np.intp]) -> "_Summation":
        order = np.argsort(target, kind="stable")
        tgt = target[order]
        starts = np.flatnonzero(np.r_[True, tgt[1:] != tgt[:-1]]) if tgt.size else tgt
        return _Summation(source=source[order], starts=starts, targets=tgt[starts],
                          simple=bool(starts.size == tgt.size))

    def into(self, out: FloatArray, vals: FloatArray) -> None:
        """``out[:, target] = sum of vals[:, source]`` over each target's sources (out is zero)."""
        if self.source.size == 0:
            return
        cols = vals[:, self.source]
        out[:, self.targets] = cols if self.simple else np.add.reduceat(cols, self.starts, axis=1)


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
