"""The one segmenter and the one time-within-band rule, on closed-form cases."""

import math

import numpy as np

from ehvs_analysis import SCENARIOS
from ehvs_analysis.segments import segment_starts, settle_time


def test_segments_start_at_every_change_with_its_kind():
    assert segment_starts(SCENARIOS["reference-change"]) == [
        (0.0, "reference"), (1.0, "reference"), (2.0, "reference")]
    assert segment_starts(SCENARIOS["torque-step"]) == [(0.0, "reference"), (1.0, "torque")]


def test_settle_time_of_an_exponential():
    # e(t) = exp(-t / tau) enters a band of 2 % at tau ln 50 and stays: the first sample after.
    tau, ts = 0.1, 1e-4
    t = np.arange(0.0, 1.0, ts)
    inside = np.exp(-t / tau) <= 0.02
    exact = tau * math.log(50.0)
    assert exact <= settle_time(t, inside) < exact + ts
    assert math.isclose(settle_time(t + 2.0, inside, 2.0), settle_time(t, inside), abs_tol=1e-12)


def test_settle_time_edge_cases():
    t = np.arange(5.0)
    assert settle_time(t, np.ones(5, bool)) == 0.0                      # never outside
    assert math.isnan(settle_time(t, np.array([1, 1, 1, 1, 0], bool)))  # outside at the end
    assert settle_time(t, np.array([0, 1, 0, 1, 1], bool)) == 3.0       # the last excursion counts
