"""Which Gamma a gain set may run: the certificate's points, nothing between them."""

from __future__ import annotations

import math

import pytest

from ftc_common.model.gains import GainSet
from gcs_service.core.control import ControlRefused, certified_gammas, check_gamma, gamma_label


def test_the_shipped_synthesized_certificate_covers_gamma_1_and_10(synth: GainSet) -> None:
    assert certified_gammas(synth.certificate, 2) == [(1.0, 1.0), (10.0, 10.0)]
    assert certified_gammas(synth.certificate, 3) == []          # labels for another m


def test_gains_without_a_passed_certificate_cover_nothing(synth: GainSet, paper: GainSet) -> None:
    assert paper.certificate is None and certified_gammas(paper.certificate, 2) == []
    failed = {**synth.certificate, "passed": False}
    assert certified_gammas(failed, 2) == []


def test_a_gamma_whose_own_check_failed_is_not_covered(synth: GainSet) -> None:
    checks = {**synth.certificate["checks"], "sampled loop Gamma=diag(10, 10) stable": False}
    cert = {**synth.certificate, "checks": checks}
    assert certified_gammas(cert, 2) == [(1.0, 1.0)]


def test_check_gamma_accepts_certified_points_only() -> None:
    certified = [(1.0, 1.0), (10.0, 10.0)]
    assert check_gamma(10, certified, 2, "synth") == (10.0, 10.0)
    assert check_gamma([1.0], certified, 2, "synth") == (1.0, 1.0)
    assert check_gamma((10.000001, 10.0), certified, 2, "synth") == (10.0, 10.0)  # printed digits
    with pytest.raises(ControlRefused) as err:
        check_gamma((5.0, 5.0), certified, 2, "synth")
    assert str(err.value) == ("Gamma [5, 5]: not covered by the certificate of gain set 'synth' "
                              "(certified: diag(1, 1), diag(10, 10))")
    with pytest.raises(ControlRefused, match="must be finite"):
        check_gamma((math.nan, 10.0), certified, 2, "synth")
    with pytest.raises(ControlRefused, match="must be finite"):
        check_gamma(math.inf, certified, 2, "synth")
    with pytest.raises(ControlRefused, match="expected 1 or 2 values"):
        check_gamma((1.0, 1.0, 1.0), certified, 2, "synth")
    with pytest.raises(ControlRefused, match="'paper' has no passed certificate"):
        check_gamma(10, [], 2, "paper")


def test_labels_are_the_certificates() -> None:
    assert gamma_label((10.0, 10.0)) == "diag(10, 10)"
    assert gamma_label((1.0, 0.5)) == "diag(1, 0.5)"
