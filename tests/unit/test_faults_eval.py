"""FaultSchedule's grouped evaluation equals a straightforward fault-by-fault implementation."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.config import FaultSpec
from ftc_common.model.faults import FaultSchedule, fault_value
from tolerance import assert_close

M = 2


def term_scale(fault_lists: list[list[FaultSpec]]) -> float:
    """The largest sum of term magnitudes (|offset| + |amplitude| per fault) any one value adds
    up: the grouped and the naive sums round in other orders, exact to ulps of this."""
    return max([sum(abs(f.offset) + abs(f.amplitude) for f in faults) for faults in fault_lists]
               + [1.0])


def naive_value(f: FaultSpec, t: float) -> float:
    """The documented formula of one fault at one time (FaultSpec's docstring)."""
    if not (f.t0_s <= t < f.t1_s):
        return 0.0
    if f.kind == "sinusoid":
        return f.offset + f.amplitude * math.sin(f.omega_rad_s * t)
    if f.kind == "ramp":
        return f.offset * min(max((t - f.t0_s) / f.ramp_s, 0.0), 1.0)
    if f.kind == "intermittent":
        on = math.fmod(t - f.t0_s, f.period_s) < f.duty * f.period_s
        return f.offset if on else 0.0
    return f.offset                                   # bias, step, parameter


def naive(fault_lists: list[list[FaultSpec]], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T, N = t.shape[0], len(fault_lists)
    f = np.zeros((T, N, M))
    f3 = np.zeros((T, N))
    for i, faults in enumerate(fault_lists):
        for k in range(T):
            tk = float(t[k]) if t.ndim == 1 else float(t[k, i])
            for spec in faults:
                v = naive_value(spec, tk)
                if spec.kind == "parameter":
                    f3[k, i] += v
                else:
                    f[k, i, spec.actuator] += v
    return f, f3


times = st.floats(min_value=0.0, max_value=8.0, allow_nan=False)
values = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)


@st.composite
def fault_specs(draw: st.DrawFn) -> FaultSpec:
    kind = draw(st.sampled_from(["bias", "step", "sinusoid", "ramp", "intermittent", "parameter"]))
    t0 = draw(times)
    t1 = draw(st.one_of(st.just(math.inf), st.floats(min_value=t0, max_value=10.0)))
    return FaultSpec(name=kind, kind=kind, actuator=-1 if kind == "parameter" else draw(
                         st.integers(0, M - 1)),
                     offset=draw(values), amplitude=draw(values),
                     omega_rad_s=draw(st.floats(0.0, 10.0)), t0_s=t0, t1_s=t1,
                     ramp_s=draw(st.floats(0.1, 3.0)), period_s=draw(st.floats(0.2, 2.0)),
                     duty=draw(st.floats(0.0, 1.0)))


# A small pool so that scenarios share faults and whole fault lists (the grouped path).
fault_lists = st.lists(fault_specs(), min_size=1, max_size=4).flatmap(
    lambda pool: st.lists(st.lists(st.sampled_from(pool), max_size=4), min_size=1, max_size=6))


@settings(max_examples=150, deadline=None)
@given(lists=fault_lists, ts=st.lists(st.floats(-1.0, 11.0, allow_nan=False), min_size=1,
                                      max_size=12))
def test_grouped_evaluation_equals_fault_by_fault(lists: list[list[FaultSpec]],
                                                  ts: list[float]) -> None:
    t = np.array(ts)
    sched = FaultSchedule(lists, M)
    scale = term_scale(lists)
    f, f3 = sched.evaluate(t)
    ef, ef3 = naive(lists, t)
    assert_close(f, ef, rel=1e-12, scale=scale)
    assert_close(f3, ef3, rel=1e-12, scale=scale)
    # Per-scenario times take the other path; the same values.
    tt = np.stack([t + 0.1 * i for i in range(len(lists))], axis=1)
    f, f3 = sched.evaluate(tt)
    ef, ef3 = naive(lists, tt)
    assert_close(f, ef, rel=1e-12, scale=scale)
    assert_close(f3, ef3, rel=1e-12, scale=scale)
    # Groups: the distinct lists, each evaluated once.
    fg, f3g = sched.evaluate_groups(t)
    np.testing.assert_array_equal(fg[:, sched.group], sched.evaluate(t)[0])
    np.testing.assert_array_equal(f3g[:, sched.group], sched.evaluate(t)[1])


def _spec(kind: str, actuator: int = 0, **kw: float) -> FaultSpec:
    base = dict(name=kind, kind=kind, actuator=-1 if kind == "parameter" else actuator,
                offset=0.0, amplitude=0.0, omega_rad_s=0.0, t0_s=0.0, t1_s=math.inf)
    base.update(kw)
    return FaultSpec(**base)  # type: ignore[arg-type]


def test_each_kind_and_overlaps_on_one_actuator() -> None:
    specs = [_spec("bias", 0, offset=0.5, t0_s=1.0, t1_s=3.0),
             _spec("step", 0, offset=-0.2, t0_s=2.0),
             _spec("sinusoid", 0, offset=0.1, amplitude=0.3, omega_rad_s=2.0, t0_s=0.5, t1_s=4.0),
             _spec("ramp", 1, offset=1.0, ramp_s=2.0, t0_s=1.0),
             _spec("intermittent", 1, offset=0.7, period_s=1.0, duty=0.25, t0_s=0.0),
             _spec("parameter", offset=0.3, t0_s=2.0, t1_s=3.0),
             _spec("parameter", offset=-0.1, t0_s=2.5)]
    lists = [specs, specs[:2], [], specs, specs[3:]]
    t = np.linspace(-0.5, 5.0, 223)
    scale = term_scale(lists)
    f, f3 = FaultSchedule(lists, M).evaluate(t)
    ef, ef3 = naive(lists, t)
    assert_close(f, ef, rel=1e-12, scale=scale)
    assert_close(f3, ef3, rel=1e-12, scale=scale)
    # Overlap on actuator 0 at t = 2.5: bias + step + sinusoid (terms of magnitude 1.1 in all).
    k = int(np.argmin(np.abs(t - 2.5)))
    tk = t[k]
    assert_close(f[k, 0, 0], 0.4 + 0.3 * np.sin(2.0 * tk), rel=1e-12, scale=1.1)
    for s in specs:
        assert_close(fault_value(s, t), [naive_value(s, float(x)) for x in t], rel=1e-12,
                     scale=term_scale([[s]]))
