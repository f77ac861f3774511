"""The predictor's slope law (gcs_service.core.predictor, docs/mathematics.md): what it
extrapolates, where it refuses to, its weight, what it buys over the held law, and how a
certificate names the law its margin holds for (gcs_service.core.delay_schedule)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tolerance import assert_close, magnitude

from ftc_common.config import VehicleConfig
from ftc_common.errors import ConfigError
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from gcs_service.core.delay_schedule import certified_law, delay_margins, predicted_margin
from gcs_service.core.predictor import DelayPredictor, predictor_model, slope_intervals
from gcs_service.sim.delayed import run_delayed


def ramp_predictor(cfg: VehicleConfig, synth: GainSet) -> tuple[DelayPredictor, int]:
    model = predictor_model(cfg.plant, synth, cfg.rates, law="slope")
    return DelayPredictor(model, cfg.rates.dt_s), round(cfg.rates.dt_s * 1e6)


def test_the_window_and_horizon_are_40_and_100_ms() -> None:
    assert slope_intervals(1 / 250) == (10, 25)
    assert slope_intervals(1 / 50) == (2, 5)
    assert slope_intervals(1.0) == (1, 0)            # N >= 1 whatever the rate


def test_the_slope_is_the_estimate_s_slope_per_interval(cfg: VehicleConfig, synth: GainSet
                                                        ) -> None:
    """The first sample follows no predecessor, so the first slope is taken at sample N + 1,
    over samples 1 .. N + 1."""
    p, dt_us = ramp_predictor(cfg, synth)
    N = p.model.slope[0]
    a, b = np.array([0.3, -0.1]), np.array([2e-3, -5e-4])
    for k in range(N + 1):
        p.step(k * dt_us, a + k * b, 5)
        assert np.array_equal(p.v, np.zeros(2)), k
    p.step((N + 1) * dt_us, a + (N + 1) * b, 5)
    assert_close(p.v, b, rel=1e-12, scale=magnitude(a + N * b))


def test_no_slope_is_taken_from_a_sample_after_a_gap_or_a_missing_one(cfg: VehicleConfig,
                                                                       synth: GainSet) -> None:
    """The estimate of the sample after a gap is that of bridged samples, and a missing sample
    has none: neither is ever an end of the slope, which keeps its last value instead."""
    p, dt_us = ramp_predictor(cfg, synth)
    N = p.model.slope[0]
    a, b, b2 = np.array([0.3, -0.1]), np.array([2e-3, -5e-4]), np.array([-1e-3, 4e-3])
    for k in range(N + 3):
        p.step(k * dt_us, a + k * b, 5)
    assert_close(p.v, b, rel=1e-12, scale=1.0)
    k0 = N + 6                                     # samples N+3 .. N+5 are missing

    def u(k: int) -> np.ndarray:
        return a + (N + 2) * b + (k - N - 2) * b2

    p.step(k0 * dt_us, u(k0), 5)                   # after the gap: not an end
    assert_close(p.v, b, rel=1e-12, scale=1.0)
    for j in range(1, N + 2):
        before = p.v.copy()
        p.step((k0 + j) * dt_us, u(k0 + j), 5)
        if N - 3 <= j <= N:                        # the window's far end is missing or k0
            assert np.array_equal(p.v, before), j
        else:
            assert not np.array_equal(p.v, before), j
    assert_close(p.v, b2, rel=1e-12, scale=1.0)    # over k0+1 .. k0+N+1: the new ramp


def test_the_slope_weight_is_the_documented_sum(cfg: VehicleConfig, synth: GainSet) -> None:
    """W_d = min(d, J) I + K_c sum_{j<d} min(j, J) Phi^{d-1-j} Gamma_u, here at d = 3 and a
    horizon J = 2 written out, and the held law weighs the slope zero."""
    model = predictor_model(cfg.plant, synth, cfg.rates, law="slope")
    Phi, Gu, Kc = model.Phi, model.Gu, model.Kc
    short = type(model)(Phi, Gu, Kc, (model.slope[0], 2))
    want = 2 * np.eye(model.m) + Kc @ (0 * Phi @ Phi @ Gu + 1 * Phi @ Gu + 2 * Gu)
    got = short.slope_weight(3)
    assert_close(got, want, rel=1e-12, scale=magnitude(want))
    held = predictor_model(cfg.plant, synth, cfg.rates, law="held")
    assert held.slope is None and not held.slope_weight(3).any()


def test_a_bad_law_or_slope_is_one_clear_error(cfg: VehicleConfig, synth: GainSet) -> None:
    with pytest.raises(ValueError, match="predictor law 'ramp': expected one of slope, held"):
        predictor_model(cfg.plant, synth, cfg.rates, law="ramp")
    model = predictor_model(cfg.plant, synth, cfg.rates)
    with pytest.raises(ValueError, match="N must be >= 1"):
        type(model)(model.Phi, model.Gu, model.Kc, (0, 3))


def test_the_configuration_names_the_law(tmp_path: Path, cfg: VehicleConfig) -> None:
    from ftc_common.config import load_vehicle_config
    from support import VTOL

    assert cfg.ftc.predictor_law == "slope"
    bad = tmp_path / "bad.toml"
    bad.write_text(f'extends = "{VTOL}"\n[ftc]\npredictor_law = "ramp"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="predictor_law") as err:
        load_vehicle_config(bad)
    assert "\n" not in str(err.value) and "one of slope, held" in str(err.value)


def test_the_slope_law_beats_the_held_law_at_a_100_ms_round_trip(cfg: VehicleConfig,
                                                                 synth: GainSet) -> None:
    """The paper scenario offline, 25 intervals of correction delay, Gamma = 10, the vehicle's
    limits: the f2 window's (8-20 s) RMS error with the slope law is below 0.9 of the held
    law's (measured 1.24 against 1.50 of the run without delay, bench_extrapolation.py)."""
    sc = cfg.scenario
    f2 = next(f for f in sc.faults if f.name == "f2")
    r = reference(cfg.plant, sc.u_ref)
    rms = {}
    for law in ("held", "slope"):
        t, y = run_delayed(cfg, synth, delay=25, predictor=True, t_end_s=f2.t1_s, law=law)
        e = r[None] - y
        sel = (t >= f2.t0_s) & (t <= f2.t1_s)
        rms[law] = float(np.sqrt(np.mean(e[sel] ** 2)))
    assert rms["slope"] < 0.9 * rms["held"], rms


def certificate(entry: dict[str, Any]) -> dict[str, Any]:
    return {"telemetry_rate_hz": 250.0, "gamma": {"diag(10, 10)": entry}}


def margin(samples: int, law: str | None) -> dict[str, Any]:
    return {"samples": samples, "bounded": False, **({} if law is None else {"law": law})}


def test_a_certificate_from_before_the_slope_law_certifies_the_held_one() -> None:
    old = certificate({"delay_margin": margin(75, None),
                       "delay_margin_predicted": margin(40, None)})
    entry = old["gamma"]["diag(10, 10)"]
    assert predicted_margin(entry, "held")["samples"] == 40
    assert predicted_margin(entry, "slope") is None
    assert certified_law(old, "slope") == "held"      # it runs what it is certified for
    assert certified_law(old, "held") == "held"
    g = [(10.0, 10.0)]
    assert delay_margins(old, g, 1 / 250, law="held").margin((10.0, 10.0), True) == 40
    assert delay_margins(old, g, 1 / 250, law="slope").margin((10.0, 10.0), True) == 0


def test_each_law_reads_its_own_margin() -> None:
    new = certificate({"delay_margin": margin(75, None),
                       "delay_margin_predicted": margin(30, "slope"),
                       "delay_margin_predicted_held": margin(50, "held")})
    g = [(10.0, 10.0)]
    assert certified_law(new, "slope") == "slope"
    assert delay_margins(new, g, 1 / 250, law="slope").margin((10.0, 10.0), True) == 30
    assert delay_margins(new, g, 1 / 250, law="held").margin((10.0, 10.0), True) == 50
    assert delay_margins(new, g, 1 / 250, law="slope").margin((10.0, 10.0), False) == 75
    # No margin at all (the paper's gains): the law asked for, certified for no delay.
    assert certified_law({}, "slope") == "slope"


def test_the_service_runs_the_law_its_gain_set_is_certified_for(cfg: VehicleConfig,
                                                               synth: GainSet) -> None:
    from gcs_service.service.protocol import GcsProtocol, GcsSettings

    assert GcsProtocol(cfg, synth, GcsSettings()).predictor_law == "slope"
    assert GcsProtocol(cfg, synth, GcsSettings(predictor_law="held")).predictor_law == "held"
    held_cfg = dataclasses.replace(cfg, ftc=dataclasses.replace(cfg.ftc, predictor_law="held"))
    assert GcsProtocol(held_cfg, synth, GcsSettings()).predictor_law == "held"
    # The shipped certificate as written before the slope law: its predicted margin was the
    # held law's, without a law named.
    cert = {**synth.certificate, "gamma": {
        label: {**{key: value for key, value in entry.items()
                   if not key.startswith("delay_margin_predicted")},
                "delay_margin_predicted": {key: value for key, value in
                                           entry["delay_margin_predicted_held"].items()
                                           if key != "law"}}
        for label, entry in synth.certificate["gamma"].items()}}
    old = dataclasses.replace(synth, certificate=cert)
    assert GcsProtocol(cfg, old, GcsSettings()).predictor_law == "held"


def test_the_reported_correction_in_force_drives_the_displacement(cfg: VehicleConfig,
                                                                  synth: GainSet) -> None:
    """The deficit of the interval that ended at the sample is that of the correction the
    vehicle reports in force over it (the service's copy, by the sample it answers), not
    the one the delay d puts there; NONE_IN_FORCE is zero, and an index the ring no longer
    holds (or a newer one than the last) falls back to d."""
    from gcs_service.core.predictor import NONE_IN_FORCE

    model = predictor_model(cfg.plant, synth, cfg.rates, law="held")
    dt_us = round(cfg.rates.dt_s * 1e6)
    d = 3
    rng = np.random.default_rng(5)
    u = rng.standard_normal((12, model.m))

    def run(last: int | None) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """(dx before the sample at 10, dx after it, the corrections sent for 0 .. 9)."""
        p = DelayPredictor(model, cfg.rates.dt_s, max_delay=8)
        sent = [p.step(k * dt_us, u[k], d) for k in range(10)]
        before = p.dx.copy()
        p.step(10 * dt_us, u[10], d, last)
        return before, p.dx, sent

    before, placed_by_d, sent = run(None)
    for in_force, c in ((8, None), (5, None), (NONE_IN_FORCE, np.zeros(model.m))):
        b, got, sent = run(in_force)
        c_in = sent[in_force] if c is None else c
        want = model.Phi @ b + model.Gu @ (c_in - u[9])
        assert_close(got, want, rel=1e-12, scale=magnitude(want))
    # The delay's placement: sample 10 - 1 - d = 6; the same when the report is unusable.
    want = model.Phi @ before + model.Gu @ (sent[6] - u[9])
    assert_close(placed_by_d, want, rel=1e-12, scale=magnitude(want))
    for unusable in (10, 11, 1):              # not older than the sample; out of the ring
        np.testing.assert_array_equal(run(unusable)[1], placed_by_d)


def test_the_service_says_when_it_runs_another_law_than_the_configured_one(
        cfg: VehicleConfig, synth: GainSet) -> None:
    from gcs_service.service.app import law_notice
    from gcs_service.service.protocol import GcsProtocol, GcsSettings

    proto = GcsProtocol(cfg, synth, GcsSettings())
    assert law_notice(proto) is None
    cert = {**synth.certificate, "gamma": {
        label: {"delay_margin_predicted": {**entry["delay_margin_predicted_held"], "law": "held"}}
        for label, entry in synth.certificate["gamma"].items()}}
    held_only = dataclasses.replace(synth, certificate=cert)
    proto = GcsProtocol(cfg, held_only, GcsSettings())
    line = law_notice(proto)
    assert line is not None and "\n" not in line
    assert "certified for the held predictor law only" in line and "not the slope law" in line
    assert law_notice(GcsProtocol(cfg, held_only, GcsSettings(predictor=False))) is None
    # The channel's status names the law it runs.
    ch = proto._make_channel(1, cfg.ftc.gamma, True)
    assert ch.status()["predictor_law"] == "held"


def test_the_service_warns_of_the_slope_law_without_the_reorder_hold(
        cfg: VehicleConfig, synth: GainSet) -> None:
    from gcs_service.service.app import reorder_notice
    from gcs_service.service.protocol import GcsProtocol, GcsSettings

    assert reorder_notice(GcsProtocol(cfg, synth, GcsSettings())) is None   # the default hold
    proto = GcsProtocol(cfg, synth, GcsSettings(reorder_hold_s=0.0))
    assert proto.predictor_law == "slope"
    line = reorder_notice(proto)
    assert line is not None and "\n" not in line and "--reorder-hold-ms 0" in line
    held = GcsProtocol(cfg, synth, GcsSettings(reorder_hold_s=0.0, predictor_law="held"))
    assert reorder_notice(held) is None
    off = GcsProtocol(cfg, synth, GcsSettings(reorder_hold_s=0.0, predictor=False))
    assert reorder_notice(off) is None
