"""Float comparisons that mean the same on every CPU, BLAS kernel and numpy release.

A computed value carries rounding error in proportion to the magnitudes that went into it, not
to its own size: a trace that passes through zero is exact only to a few ulps of the trace's
largest value, and a sum of terms of order 10^3 only to ulps of 10^3. So every tolerance here
is relative to a stated magnitude:

* ``assert_close(actual, desired, rel=...)``: elementwise, |actual - desired| <= rel * S, where
  S is the largest magnitude of ``desired`` over the whole array (the trace's scale), or the
  ``scale`` the caller names;
* ``assert_alarms_agree``: boolean decisions taken on a statistic are compared exactly only
  where the statistic is clear of every decision level by more than the statistic's own
  tolerance, and that margin is asserted, not assumed.

The factors the tests use (1e-10 of the scale for two engines that multiply in different
orders, 1e-12 for the same arithmetic on other shapes) sit two or more decades above the
largest differences measured with OpenBLAS's Sandybridge, Haswell, SkylakeX and Zen kernels
(``OPENBLAS_CORETYPE``) on the same inputs, and many decades below any difference that would
mean a wrong result. Where a test claims bit-identity, it compares with
``np.testing.assert_array_equal`` and says why the arithmetic is the same.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def magnitude(*arrays: Any) -> float:
    """The largest absolute finite value over ``arrays`` (0.0 if there is none)."""
    best = 0.0
    for a in arrays:
        v = np.abs(np.asarray(a, dtype=float))
        v = v[np.isfinite(v)]
        if v.size:
            best = max(best, float(v.max()))
    return best


def assert_close(actual: Any, desired: Any, *, rel: float, scale: float | None = None,
                 err_msg: str = "") -> None:
    """Assert |actual - desired| <= rel * scale elementwise (non-finite values must match).

    Parameters
    ----------
    actual, desired : arrays of the same shape (or scalars).
    rel : the tolerance as a fraction of ``scale``.
    scale : the magnitude the values are computed from; by default the largest finite
        magnitude of ``desired``. A scale of 0 demands equality.
    """
    desired_a = np.asarray(desired, dtype=float)
    s = magnitude(desired_a) if scale is None else float(scale)
    np.testing.assert_allclose(np.asarray(actual, dtype=float), desired_a, rtol=0.0,
                               atol=rel * s,
                               err_msg=f"{err_msg} (tolerance {rel:g} x scale {s:.4g})".strip())


def assert_alarms_agree(alarm_a: Any, alarm_b: Any, statistic: Any, levels: Any, *,
                        rel: float, err_msg: str = "") -> None:
    """Two engines' alarms are equal, and no statistic sample lies within the statistic's
    tolerance (``rel`` times its scale) of a decision level, so that equality is not an
    accident of one CPU's rounding.

    Parameters
    ----------
    alarm_a, alarm_b : boolean arrays of the same shape.
    statistic : the statistic the alarms were decided on (same shape).
    levels : the decision levels (the raise threshold and the clear level).
    rel : the tolerance the statistic itself was compared with.
    """
    np.testing.assert_array_equal(alarm_a, alarm_b, err_msg=err_msg)
    stat = np.asarray(statistic, dtype=float)
    tol = rel * magnitude(stat)
    for level in np.atleast_1d(np.asarray(levels, dtype=float)):
        if level <= 0.0:
            continue                   # a disabled detector decides nothing
        closest = float(np.abs(stat - level).min(initial=np.inf))
        assert closest > tol, (f"{err_msg}: a statistic sample lies {closest:.3g} from the "
                               f"level {level:.6g}, within its tolerance {tol:.3g}")
