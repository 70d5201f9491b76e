"""Margins of loops that are unstable in closed loop: negative gain and phase margins.

The other margin tests use stable loops with positive margins, which an unwrapped or
absolute-valued phase also passes. Here the expected values come from the analytic
crossings (numpy roots), not from the code under test or python-control.
"""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
from numpy.testing import assert_allclose

from ehvs_analysis.analysis.margins import stability_margins


def _third_order(k: float) -> tuple[float, float, float, float]:
    """L = k / (s (s+1) (s+2)): (GM dB, phase crossover, PM deg, gain crossover), analytic.

    Phase -180 deg where w^2 = 2, |L| = k / 6 there; |L| = 1 where
    w^2 (w^2 + 1) (w^2 + 4) = k^2, a cubic in w^2.
    """
    x = max(r.real for r in np.roots([1.0, 5.0, 4.0, -k * k])  # x^3 + 5x^2 + 4x = k^2
            if abs(r.imag) < 1e-12 and r.real > 0)
    wc = math.sqrt(x)
    pm = 180.0 - 90.0 - math.degrees(math.atan(wc)) - math.degrees(math.atan(wc / 2.0))
    return 20 * math.log10(6.0 / k), math.sqrt(2.0), pm, wc


@pytest.mark.parametrize("k", [2.0, 10.0, 30.0])
def test_third_order_loop_margins_with_either_sign(k):
    gm_db, w180, pm, wc = _third_order(k)
    m = stability_margins(ct.tf([k], [1.0, 3.0, 2.0, 0.0]))
    assert_allclose(m.gain_margin_db, gm_db, rtol=1e-7, atol=1e-9)
    assert_allclose(m.phase_crossover_rad_s, w180, rtol=1e-7)
    assert_allclose(m.phase_margin_deg, pm, rtol=1e-6, atol=1e-6)
    assert_allclose(m.crossover_rad_s, wc, rtol=1e-7)
    # k = 6 is the stability limit: above it both margins are negative and the loop unstable
    assert (m.gain_margin_db < 0) == (m.phase_margin_deg < 0) == (k > 6.0)
    assert m.closed_loop_stable == (k < 6.0)


def test_a_discrete_loop_with_negative_phase_margin():
    # L(z) = k T / (z - 1) * 1/z : an integrator with one sample of delay. Gain crossover
    # where |L| = 1: k T / |e^{jwT} - 1| = 1 -> w = (2/T) asin(k T / 2); phase there
    # -90 deg - wT/2 - wT (the integrator's half-sample lag and the delay).
    T, k = 1e-3, 1500.0  # k T = 1.5: past the limit k T = 1
    loop = ct.tf([k * T], [1.0, -1.0, 0.0], T)
    wc = (2.0 / T) * math.asin(k * T / 2.0)
    pm = 180.0 - 90.0 - math.degrees(wc * T / 2.0) - math.degrees(wc * T)
    m = stability_margins(loop)
    assert pm < 0
    assert_allclose(m.crossover_rad_s, wc, rtol=1e-7)
    assert_allclose(m.phase_margin_deg, pm, rtol=1e-6)
    assert not m.closed_loop_stable
    # closed-loop poles outside the unit circle agree
    assert np.max(np.abs(ct.feedback(loop, 1).poles())) > 1.0
