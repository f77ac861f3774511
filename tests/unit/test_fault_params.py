"""The FLTn fault-parameter contract, round trip: what the ground station writes for a fault
is what the vehicle arms (ftc_common.mavlink.fault_params is the one table both use)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2  # type: ignore[import-untyped]

from ftc_common.config import FaultSpec
from ftc_common.mavlink import fault_params as fp
from gcs_service.runs.injection import injection_for
from sim_vehicle.core.params import ParamTable, actuator_fault, default_params, parameter_fault

KINDS = ["bias", "step", "sinusoid", "ramp", "intermittent", "parameter"]


def table() -> ParamTable:
    return ParamTable(default_params(rate_hz=250.0, lockstep=True, hold=True, duration_s=60.0,
                                     seed=0, noise_std=(0.0, 0.0, 0.0), u_add_limit=(3.0, 3.0),
                                     u_add_rate_limit_per_s=(200.0, 200.0)))


@st.composite
def faults(draw: st.DrawFn) -> FaultSpec:
    kind = draw(st.sampled_from(KINDS))
    t0 = draw(st.floats(0.0, 100.0))
    t1 = draw(st.one_of(st.just(math.inf), st.floats(t0 + 0.01, 200.0)))
    mag = st.floats(-5.0, 5.0)
    offset = draw(st.floats(-0.9, 5.0) if kind == "parameter" else mag)
    if offset == 0.0:
        offset = 0.5                          # a zero profile is refused by design
    return FaultSpec(name=kind, kind=kind, actuator=-1 if kind == "parameter" else
                     draw(st.integers(0, 1)), offset=offset, amplitude=draw(mag),
                     omega_rad_s=draw(mag), t0_s=t0, t1_s=t1,
                     ramp_s=draw(st.floats(0.01, 10.0)), period_s=draw(st.floats(0.01, 10.0)),
                     duty=draw(st.floats(0.0, 1.0)))


@settings(max_examples=120, deadline=None, derandomize=True)
@given(spec=faults())
def test_what_the_station_writes_is_what_the_vehicle_arms(spec: FaultSpec) -> None:
    inj = injection_for(spec)
    params = table()
    for name, value in inj.params:
        assert params.set(name, value) is None, (name, value)
    unit, ftype, instance = inj.command
    if unit == mavlink2.FAILURE_UNIT_SYSTEM_MOTOR:
        assert spec.kind == "parameter" and instance == 1
        armed = parameter_fault(params, now_s=0.0)
    else:
        assert unit == mavlink2.FAILURE_UNIT_SYSTEM_SERVO
        assert instance == fp.slot_of(spec.kind, spec.actuator)
        armed = actuator_fault(params, int(instance) - 1, now_s=0.0,
                               intermittent=ftype == mavlink2.FAILURE_TYPE_INTERMITTENT)
    # Every parameter travels as float32 (a relative 6e-8), onsets and ends are read at
    # microsecond resolution (docs/mavlink.md); a step arms as the bias it is from its onset.
    def same(got: float, sent: float, abs_s: float = 0.0) -> bool:
        return got == pytest.approx(sent, rel=2 ** -23, abs=abs_s)

    want_kind = "bias" if spec.kind == "step" else spec.kind
    assert armed.kind == want_kind and armed.actuator == spec.actuator
    assert same(armed.offset, spec.offset) and same(armed.t0_s, spec.t0_s, 1e-6)
    assert (math.isinf(armed.t1_s) if math.isinf(spec.t1_s) else same(armed.t1_s, spec.t1_s, 1e-6))
    if spec.kind == "sinusoid":
        assert same(armed.amplitude, spec.amplitude) and same(armed.omega_rad_s, spec.omega_rad_s)
    if spec.kind == "ramp":
        assert same(armed.ramp_s, spec.ramp_s)
    if spec.kind == "intermittent":
        assert same(armed.period_s, spec.period_s) and same(armed.duty, spec.duty)


def test_the_type_codes_are_one_table() -> None:
    assert fp.KIND_OF_TYPE == {1: "bias", 2: "sinusoid", 3: "ramp", 4: "intermittent"}
    assert all(fp.KIND_OF_TYPE[code] == kind for kind, code in fp.TYPE_CODES.items())
    assert fp.PROFILE_TYPE["step"] == fp.TYPE_CODES["bias"]
    assert [fp.slot_of("bias", 0), fp.slot_of("ramp", 1), fp.slot_of("parameter", -1)] == [1, 2, 3]
    # The vehicle's parameter table offers exactly these codes.
    params = table()
    assert params.set("FLT1_TYPE", float(max(fp.KIND_OF_TYPE))) is None
    assert params.set("FLT1_TYPE", float(max(fp.KIND_OF_TYPE) + 1)) is not None
    assert np.isfinite(params["FLT1_TYPE"])
