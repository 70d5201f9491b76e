"""Metrics on constructed signals whose answers are known in closed form.

Times are checked to one sample (the metrics pick samples, 1e-4 s); the integrals
against the exact sums of the sampled analytic signal (the metrics' rectangle rule),
to round-off.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from ehvs_analysis import (
    SCENARIOS,
    Dsc,
    PlantParams,
    Run,
    RunConfig,
    SimSettings,
)
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.run import CHANNELS

TS = 1e-4
REF = 40.0


def _run(omega, *, ref=None, torque_steps=((0.0, -0.7),), u=None, u_cmd=None, v=None,
         reference_steps=((0.0, REF),)) -> Run:
    n = len(omega)
    t = np.arange(n) * TS
    sc = dataclasses.replace(SCENARIOS["constant"], duration_s=(n - 1) * TS,
                             reference_steps=reference_steps, torque_steps=torque_steps)
    ch = {name: np.zeros(n) for name in CHANNELS}
    ch.update(t_s=t, omega_rad_s=np.asarray(omega, float),
              omega_ref_rad_s=np.full(n, REF) if ref is None else ref,
              torque_nm=sc.torque_at(t), lyapunov_v=np.full(n, np.nan) if v is None else v)
    if u is not None:
        ch["u_v"] = u
        ch["u_cmd_v"] = u if u_cmd is None else u_cmd
    cfg = RunConfig(scenario=sc, controller=Dsc(), params=PlantParams(), settings=SimSettings())
    return Run(channels=ch, config=cfg)


def test_first_order_response():
    tau, n = 0.02, 10001
    t = np.arange(n) * TS
    m = compute_metrics(_run(REF * (1.0 - np.exp(-t / tau))))
    s = m.segments[0]
    assert s.rise_time_s == pytest.approx(tau * math.log(9.0), abs=TS)
    assert s.settling_time_s == pytest.approx(tau * math.log(1.0 / 0.02), abs=TS)
    assert s.overshoot_pct == 0.0
    q = math.exp(-TS / tau)
    # e_k = REF q^k: the rectangle sums in closed form.
    assert m.iae == pytest.approx(REF * TS * (1 - q**n) / (1 - q), rel=1e-12)
    assert m.ise == pytest.approx(REF**2 * TS * (1 - q ** (2 * n)) / (1 - q**2), rel=1e-12)
    k_sum = q * (1 - n * q ** (n - 1) + (n - 1) * q**n) / (1 - q) ** 2  # sum k q^k, k < n
    assert m.itae == pytest.approx(REF * TS**2 * k_sum, rel=1e-9)
    assert m.final_error_rad_s == pytest.approx(REF * q ** (n - 1), rel=1e-9)
    tail = REF * np.exp(-t[-1000:] / tau)  # last 10 % of the segment
    assert s.steady_state_error_rad_s == pytest.approx(tail.mean(), rel=1e-9)


@pytest.mark.parametrize("zeta", [0.3, 0.5, 0.7])
def test_second_order_overshoot(zeta):
    wn, n = 200.0, 5001
    t = np.arange(n) * TS
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    s = compute_metrics(_run(REF * y)).segments[0]
    # The sampled peak is within (wd ts)^2/2 ~ 2e-4 of the true one, relatively.
    assert s.overshoot_pct == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)),
                                            rel=1e-3)
    # 2 % settling: the last time the envelope-modulated error leaves the band.
    outside = t[np.abs(1 - y) > 0.02]
    assert s.settling_time_s == pytest.approx(outside[-1] + TS, abs=1e-12)


def test_torque_segment_peak_and_recovery():
    # A dip of depth A at t1 + tau: omega = REF - A (dt/tau) exp(1 - dt/tau) after t1.
    a, tau, t1, n = 3.0, 0.01, 0.5, 10001
    t = np.arange(n) * TS
    dt = np.clip(t - t1, 0.0, None)
    w = REF - a * (dt / tau) * np.exp(1 - dt / tau)
    s = compute_metrics(_run(w, torque_steps=((0.0, -0.7), (t1, -1.4)))).segments[-1]
    assert s.kind == "torque" and s.start_s == pytest.approx(t1)
    assert s.peak_deviation_rad_s == pytest.approx(a, rel=1e-6)  # the peak is on a sample
    back = brentq(lambda x: a * (x / tau) * math.exp(1 - x / tau) - 0.02 * REF, tau, 100 * tau)
    assert s.recovery_time_s == pytest.approx(back, abs=TS)
    back10 = brentq(lambda x: (x / tau) * math.exp(1 - x / tau) - 0.1, tau, 100 * tau)
    assert s.recovery_10pct_s == pytest.approx(back10, abs=TS)


def test_a_later_steps_settling_band_is_two_percent_of_its_step_not_its_target():
    """A step from 20 to 40 rad/s at 0.5 s, the speed first-order behind it: the 2 % band is
    0.4 rad/s (of the 20 rad/s step; 2 % of the 40 rad/s target would be 0.8), and the
    settling time is the sample after the last one outside it, counted from the step."""
    tau, t1, n = 0.02, 0.5, 10001
    t = np.arange(n) * TS
    i1 = round(t1 / TS)
    ref = np.where(np.arange(n) >= i1, REF, REF / 2)
    w = np.where(t >= t[i1], REF - REF / 2 * np.exp(-(t - t[i1]) / tau), REF / 2)
    s = compute_metrics(_run(w, ref=ref, reference_steps=((0.0, REF / 2), (t1, REF)))).segments[-1]
    assert s.kind == "reference" and s.step_rad_s == REF / 2 and s.start_s == pytest.approx(t1)
    outside = np.flatnonzero((np.arange(n) >= i1) & (np.abs(w - ref) > 0.02 * REF / 2))
    assert s.settling_time_s == pytest.approx(t[outside[-1] + 1] - t[i1], abs=1e-12)
    assert s.settling_time_s == pytest.approx(tau * math.log(50.0), abs=TS)


def test_torque_recovery_to_ten_percent_is_the_sample_after_the_last_one_beyond():
    """The sample-exact rule behind the closed form above: the first sample after which
    |omega - ref| stays within 10 % of the segment's peak, counted from the step."""
    a, tau, t1, n = 3.0, 0.01, 0.5, 10001
    t = np.arange(n) * TS
    dt = np.clip(t - t1, 0.0, None)
    w = REF - a * (dt / tau) * np.exp(1 - dt / tau)
    s = compute_metrics(_run(w, torque_steps=((0.0, -0.7), (t1, -1.4)))).segments[-1]
    i1 = round(t1 / TS)
    err = np.abs(w[i1:] - REF)
    last = np.flatnonzero(err > 0.1 * err.max())[-1]
    assert s.recovery_10pct_s == pytest.approx(t[i1 + last + 1] - t[i1], abs=1e-12)


def test_chattering_saturation_and_lyapunov_growth():
    n = 1001
    u = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-1 V each sample: TV = 2 (n - 1)
    u_cmd = u.copy()
    u_cmd[:100] = 12.0  # 100 samples beyond u_max = 10 V
    v = np.linspace(1.0, 0.0, n)
    v[[10, 20, 30]] = v[[9, 19, 29]] + 0.5  # V grows at exactly three samples
    m = compute_metrics(_run(np.full(n, REF), u=u, u_cmd=u_cmd, v=v))
    assert m.u_total_variation_v == 2.0 * (n - 1)
    assert m.u_max_abs_v == 1.0
    assert m.saturated_fraction == pytest.approx(100 / n)
    assert m.dv_dt_positive_fraction == pytest.approx(3 / (n - 1))
    assert m.iae == 0.0 and m.final_error_pct == 0.0
