"""Which Gamma the certificate allows at a measured correction delay, and what to tell the
operator when none does. No I/O.

The certificate of a gain set holds, per Gamma, the largest round-trip delay for which the
sampled loop with the delayed correction is stable (``delay_margin``;
``delay_margin_predicted`` with the state predictor's slope law, its ``law`` "slope"; and
``delay_margin_predicted_held`` with the held law; ``gcs-service certify --write`` stores
them). A certificate written before the slope law existed has ``delay_margin_predicted``
without a ``law``: that one is the held law's. A margin that is not ``bounded`` held over the
whole sweep: it is certified up to the sweep's limit and no further.

Invariants
----------
* Only certified points are used: a Gamma without a stored margin, or with margins certified
  at another telemetry rate, is certified for no delay but 0 (its sampled-loop certificate),
  and nothing beyond a margin is ever accepted.
* The schedule picks, among the certified Gammas no larger (entry by entry) than the one
  configured, the largest whose margin covers the delay; None when there is none.
* The margins with the predictor are those of the law it runs, never another law's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from gcs_service.core.control import gamma_label

__all__ = ["DelayMargins", "certified_law", "delay_margins", "predicted_margin"]


@dataclass(frozen=True, slots=True)
class DelayMargins:
    """Certified delay margins (telemetry intervals) of each certified Gamma."""

    plain: dict[tuple[float, ...], int]
    """Without the predictor."""
    predicted: dict[tuple[float, ...], int]
    """With the predictor."""
    dt_s: float

    def margin(self, gamma: Sequence[float], predictor: bool) -> int:
        """The margin of ``gamma`` in intervals (0 when the certificate stores none)."""
        table = self.predicted if predictor else self.plain
        return table.get(tuple(gamma), 0)

    def schedule(self, configured: Sequence[float], delay: int, predictor: bool
                 ) -> tuple[float, ...] | None:
        """The largest certified Gamma <= ``configured`` whose margin covers ``delay``."""
        table = self.predicted if predictor else self.plain
        ok = [g for g, d in table.items()
              if d >= delay and all(a <= b * (1 + 1e-9) for a, b in zip(g, configured))]
        return max(ok, key=lambda g: (sum(g), g)) if ok else None

    def largest(self, predictor: bool) -> int:
        """The largest certified delay over every Gamma (intervals)."""
        table = self.predicted if predictor else self.plain
        return max(table.values(), default=0)

    def describe(self, gamma: Sequence[float], predictor: bool) -> str:
        d = self.margin(gamma, predictor)
        return (f"{d * self.dt_s * 1e3:.0f} ms ({d} samples) for Gamma {gamma_label(gamma)} "
                f"{'with' if predictor else 'without'} the predictor")


def predicted_margin(entry: Mapping[str, Any], law: str) -> Mapping[str, Any] | None:
    """The stored margin with the predictor's ``law`` in one Gamma's entry of a
    certificate, or None."""
    dm = entry.get("delay_margin_predicted")
    if law == "slope":
        return dm if isinstance(dm, Mapping) and dm.get("law") == "slope" else None
    held = entry.get("delay_margin_predicted_held")
    if isinstance(held, Mapping):
        return held
    return dm if isinstance(dm, Mapping) and dm.get("law", "held") == "held" else None


def certified_law(certificate: Mapping[str, Any] | None, wanted: str) -> str:
    """The predictor law to run: ``wanted``, unless it is the slope law and the certificate
    holds margins for the held law only (a certificate from before the slope law): then the
    held one, for which it is certified."""
    if wanted != "slope":
        return wanted
    entries = [e for e in ((certificate or {}).get("gamma") or {}).values()
               if isinstance(e, Mapping)]
    if any(predicted_margin(e, "slope") for e in entries):
        return "slope"
    return "held" if any(predicted_margin(e, "held") for e in entries) else "slope"


def delay_margins(certificate: Mapping[str, Any] | None, certified: Sequence[tuple[float, ...]],
                  dt_s: float, law: str = "slope") -> DelayMargins:
    """The stored margins of the ``certified`` Gammas (:func:`~gcs_service.core.control.
    certified_gammas`), read from the certificate; with the predictor, those of ``law``."""
    per_gamma = (certificate or {}).get("gamma") or {}
    rate = (certificate or {}).get("telemetry_rate_hz")
    # Margins count intervals of the rate they were certified at; at another rate they say
    # nothing (the sampled loop is another one), and none is used.
    same_rate = isinstance(rate, int | float) and abs(rate * dt_s - 1.0) < 1e-9
    plain: dict[tuple[float, ...], int] = {}
    pred: dict[tuple[float, ...], int] = {}
    for g in certified:
        entry = per_gamma.get(gamma_label(g))
        plain[g] = pred[g] = 0
        if not isinstance(entry, Mapping) or not same_rate:
            continue
        for dm, table in ((entry.get("delay_margin"), plain),
                          (predicted_margin(entry, law), pred)):
            if isinstance(dm, Mapping) and isinstance(dm.get("samples"), int) and \
                    dm["samples"] >= 0:
                table[g] = int(dm["samples"])
    return DelayMargins(plain, pred, dt_s)
