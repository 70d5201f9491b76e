"""Shares of plants with their uncertainty: binomial 95 % intervals, as ``{"value", "lo", "hi"}``.

A fraction k/n from a sweep is an estimate of the share of the plausible set (as drawn)
where something holds; `fraction` gives it with a two-sided interval:

* ``wilson`` (default): the score interval, centre (p + z^2/2n)/(1 + z^2/n), half-width
  z/(1 + z^2/n) sqrt(p(1 - p)/n + z^2/4n^2). Close to nominal coverage even near 0 and 1,
  where the normal (Wald) interval collapses to a point.
* ``clopper-pearson``: the exact interval from the beta quantiles,
  B(a/2; k, n - k + 1) and B(1 - a/2; k + 1, n - k); at least nominal coverage, wider.

With a quasi-random (Sobol) design the interval is conservative: the design spreads the
plants more evenly than independent draws would.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import ParameterError

__all__ = ["CONFIDENCE", "INTERVALS", "clopper_pearson", "fraction", "wilson"]

CONFIDENCE = 0.95
INTERVALS = ("wilson", "clopper-pearson")


def _check(k: int, n: int, confidence: float) -> None:
    ok = all(isinstance(x, int | np.integer) and not isinstance(x, bool) for x in (k, n))
    if not ok or n < 1 or not 0 <= k <= n:
        raise ParameterError(f"fraction {k!r} of {n!r}; allowed: integers 0 <= k <= n, n >= 1")
    if not 0.0 < confidence < 1.0:
        raise ParameterError(f"confidence = {confidence!r}; allowed: a number in (0, 1)")


def wilson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of k successes in n."""
    from scipy.special import ndtri

    _check(k, n, confidence)
    z = float(ndtri(0.5 + confidence / 2.0))
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Clopper-Pearson (exact) interval (lo, hi) of k successes in n."""
    from scipy.special import betaincinv

    _check(k, n, confidence)
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a / 2.0))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1.0 - a / 2.0))
    return lo, hi


def fraction(holds: Any, n: int | None = None, *, method: str = "wilson",
             confidence: float = CONFIDENCE) -> dict[str, float]:
    """``{"value": k/n, "lo": ..., "hi": ...}`` for a boolean array ``holds`` (n = its length),
    or for a count ``holds`` = k of ``n``."""
    if method not in INTERVALS:
        raise ParameterError(f"method = {method!r}; allowed: {', '.join(INTERVALS)}")
    if n is None:
        arr = np.asarray(holds, dtype=bool).ravel()
        k, n = int(arr.sum()), int(arr.size)
    else:
        k = holds
    lo, hi = (wilson if method == "wilson" else clopper_pearson)(k, n, confidence)
    return {"value": k / n, "lo": lo, "hi": hi}
