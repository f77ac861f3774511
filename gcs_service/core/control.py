"""Operator control of one vehicle's FTC, without I/O: which Gamma a gain set may run.

Invariants
----------
* A Gamma is accepted only if the gain set's certificate covers it: the certificate passed as
  a whole, and it holds "filter Gamma=<label> Hurwitz" and "sampled loop Gamma=<label> stable"
  for that very Gamma. A certificate is a finite list of points: stability at Gamma = 1 and at
  Gamma = 10 says nothing about Gamma = 5, so nothing between certified points is accepted.
* A refusal is a :class:`ControlRefused` whose message says what was asked, why it is refused
  and what would be accepted, on one line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from ftc_common.errors import FtcError

__all__ = ["ControlRefused", "certified_gammas", "check_gamma", "gamma_label"]

_LABEL = re.compile(r"diag\(([^()]*)\)")
_REL = 1e-6  # certificate labels print each diagonal entry with 6 significant digits


class ControlRefused(FtcError, ValueError):
    """An operator request that is not carried out; the message says why, on one line."""


def gamma_label(gamma: Sequence[float]) -> str:
    """The certificate's label of Gamma = diag(gamma), e.g. ``diag(10, 10)``."""
    return "diag(" + ", ".join(f"{g:g}" for g in gamma) + ")"


def certified_gammas(certificate: Mapping[str, Any] | None, m: int) -> list[tuple[float, ...]]:
    """The Gamma diagonals a certificate covers, in its order; empty if it covers none.

    Parameters
    ----------
    certificate : the ``[certificate]`` table of a gain file (``GainSet.certificate``).
    m : number of inputs; a label with another number of entries is ignored.
    """
    if not certificate or certificate.get("passed") is not True:
        return []
    checks = certificate.get("checks")
    per_gamma = certificate.get("gamma")
    if not isinstance(checks, Mapping) or not isinstance(per_gamma, Mapping):
        return []
    out = []
    for label in per_gamma:
        match = _LABEL.fullmatch(str(label))
        if match is None:
            continue
        try:
            diag = tuple(float(v) for v in match.group(1).split(","))
        except ValueError:
            continue
        if len(diag) != m:
            continue
        if checks.get(f"filter Gamma={label} Hurwitz") is True and \
                checks.get(f"sampled loop Gamma={label} stable") is True:
            out.append(diag)
    return out


def check_gamma(gamma: Sequence[float] | float, certified: Sequence[Sequence[float]], m: int,
                gain_set: str) -> tuple[float, ...]:
    """Return the per-input Gamma asked for, or raise :class:`ControlRefused`.

    ``gamma`` is one value for every input or one per input; it must be finite and equal,
    entry by entry to the certificate's printed precision, to one of ``certified``.
    """
    values = (float(gamma),) * m if isinstance(gamma, int | float) else tuple(map(float, gamma))
    if len(values) == 1:
        values = values * m
    shown = ", ".join(f"{g:g}" for g in values)
    if len(values) != m:
        raise ControlRefused(f"Gamma [{shown}]: expected 1 or {m} values")
    if not all(math.isfinite(g) for g in values):
        raise ControlRefused(f"Gamma [{shown}]: values must be finite")
    for diag in certified:
        if all(abs(g - c) <= _REL * max(abs(c), 1.0) for g, c in zip(values, diag)):
            return tuple(float(c) for c in diag)
    if not certified:
        raise ControlRefused(f"Gamma [{shown}]: gain set {gain_set!r} has no passed certificate "
                             "covering any Gamma")
    allowed = ", ".join(gamma_label(d) for d in certified)
    raise ControlRefused(f"Gamma [{shown}]: not covered by the certificate of gain set "
                         f"{gain_set!r} (certified: {allowed})")
