"""How a run is cut and when a signal has settled: one rule for metrics, estimation and report.

A run's segments begin at every change of its scenario (a reference step or a torque
step); `segment_starts` lists them with their kind. `settle_time` is the time from a
start until a condition ("inside the band") holds for good.
"""

from __future__ import annotations

import math

import numpy as np

from .model.scenarios import Scenario

__all__ = ["segment_starts", "settle_time"]


def segment_starts(scenario: Scenario) -> list[tuple[float, str]]:
    """(time in s, "reference" or "torque") of every change of ``scenario``, in time order;
    a time at which both change counts as a reference change."""
    ref_times = {float(s[0]) for s in scenario.reference_steps}
    times = sorted(ref_times | {float(s[0]) for s in scenario.torque_steps})
    return [(t, "reference" if t in ref_times else "torque") for t in times]


def settle_time(t: np.ndarray, inside: np.ndarray, start: float | None = None) -> float:
    """Time from ``start`` (default ``t[0]``) to the sample after the last one outside the
    band, i.e. from which ``inside`` holds for good: 0 if it always holds, NaN if it does
    not hold at the last sample. ``t`` (s) and the boolean ``inside`` have one entry per
    sample."""
    outside = np.flatnonzero(~np.asarray(inside, dtype=bool))
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(inside) - 1:
        return math.nan
    return float(t[outside[-1] + 1] - (t[0] if start is None else start))
