"""The control laws against what they are specified to do, from their equations.

Each expected value below is derived from the paper's equations and the gains'
definitions (docs/model.md, the gains' docstrings), not from the package's code: an
analytic rate or steady state, an exact discretization identity, a Riccati solution.
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from ehvs_analysis import (
    SCENARIOS,
    AdaptationGains,
    AdaptiveDsc,
    Dsc,
    DscGains,
    KalmanNoise,
    KfDsc,
    Pid,
    PidGains,
    PlantParams,
    RunConfig,
    SimSettings,
    simulate,
)
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.overrides import apply_overrides
from ehvs_analysis.report.products import rounded

P = PlantParams()
J = P.inertia_kg_m2
TS = 1e-4


def _adaptation_rate(gamma: float, k1: float, phi1: float) -> float:
    """Inside the speed layer omega' = -k1 x1/phi1 + (T_L - That)/J = 0 gives
    x1 = phi1 (T_L - That)/(J k1); with That' = gamma x1/J the estimate converges at
    r = gamma phi1/(J^2 k1) (1/s)."""
    return gamma * phi1 / (J**2 * k1)


@pytest.mark.parametrize("gamma", [0.3, 0.6])
def test_adaptation_converges_at_the_analytic_rate(gamma):
    g = DscGains()
    run = simulate("torque-step", AdaptiveDsc(adaptive=AdaptationGains(gamma=gamma)))
    t, err = run["t_s"], np.abs(run["torque_hat_nm"] - (-1.4))
    win = (t >= 1.1) & (t <= 1.3)  # after the step's transient, before round-off
    rate = -np.polyfit(t[win], np.log(err[win]), 1)[0]
    # 5 %: the analysis drops a1 = B/J and the pressure loop's lag, which slow the
    # first-order picture by 1.5 % at gamma = 0.3 and 3 % at 0.6 (measured); a law off
    # by a factor (the gain doubled, a J missing) is far outside.
    assert rate == pytest.approx(_adaptation_rate(gamma, g.k1_rad_s2, g.phi_1_rad_s), rel=0.05)


@pytest.mark.parametrize("sigma", [5.0, 19.46])
def test_sigma_modification_settles_at_the_analytic_bias(sigma):
    """Steady state of That' = gamma x1/J - sigma (That - T0) with the layer's x1:
    r (T_L - That) = sigma (That - T0), so That = (r T_L + sigma T0)/(r + sigma)."""
    g = DscGains()
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=3.0)
    run = simulate(sc, AdaptiveDsc(adaptive=AdaptationGains(sigma_1_s=sigma)))
    r = _adaptation_rate(0.3, g.k1_rad_s2, g.phi_1_rad_s)
    t0, tl = g.torque_nominal_nm, -1.4
    # 1e-9: the steady state is exact for a controller designed on the true plant; what
    # is left of the transient after 2 s is exp(-(r + sigma) 2 s) < 1e-21.
    assert run["torque_hat_nm"][-1] == pytest.approx((r * tl + sigma * t0) / (r + sigma), rel=1e-9)


def test_gate_freezes_the_estimate_outside_and_euler_steps_inside():
    """Eq (40) by forward Euler, only while |x1| < gate: That[k+1] - That[k] is
    ts gamma x1[k]/J inside the gate and exactly 0 outside."""
    gains = AdaptationGains()
    run = simulate("reference-change", AdaptiveDsc(adaptive=gains))
    x1, d = run["x1"][:-1], np.diff(run["torque_hat_nm"])
    outside = np.abs(x1) >= gains.gate_rad_s
    assert outside.sum() > 100 and (~outside).sum() > 100  # both happen in this case
    assert np.all(d[outside] == 0.0)
    np.testing.assert_allclose(d[~outside], TS * gains.gamma * x1[~outside] / J,
                               rtol=1e-9, atol=1e-15)  # round-off of That + increment


def test_anti_windup_limits_the_overshoot_of_a_saturating_pid():
    # An aggressive PI that saturates at start-up; with back-calculation the integrator
    # stops charging while u is clipped. Without it (tracking time 1000 s) the integral
    # winds up: measured 15 % against 76 % overshoot.
    aggressive = PidGains(kp=2.0, ki=200.0)
    with_aw = simulate("constant", Pid(pid=aggressive))
    without = simulate("constant", Pid(pid=dataclasses.replace(aggressive, tracking_time_s=1e3)))
    assert with_aw.counters["saturated_samples"] > 10
    os_with = compute_metrics(with_aw).segments[0].overshoot_pct
    os_without = compute_metrics(without).segments[0].overshoot_pct
    assert os_with < 0.5 * os_without


def test_dsc_defaults_perform_as_documented():
    # DscGains' docstring: 2.1 % overshoot and 0.056 s settling on `constant`, the
    # steady error phi_1 dT/(J k1) = 0.154 rad/s after the unknown torque step.
    m = compute_metrics(simulate("constant", "dsc")).segments[0]
    assert m.overshoot_pct == pytest.approx(2.1, abs=0.05)
    assert m.settling_time_s == pytest.approx(0.056, abs=0.001)
    g = DscGains()
    seg = compute_metrics(simulate("torque-step", "dsc")).segments[-1]
    assert seg.steady_state_error_rad_s == pytest.approx(
        g.phi_1_rad_s * 0.7 / (J * g.k1_rad_s2), rel=0.03)


def test_committed_report_metrics_equal_what_the_code_computes():
    """reports/ must equal what `nox -s report` regenerates: the paper runs' metrics in
    reports/data/metrics.json are what simulate + compute_metrics give now (so a change of
    a default or of a law that is not followed by a report rebuild fails here)."""
    committed = json.loads(
        (Path(__file__).parents[1] / "reports" / "data" / "metrics.json").read_text())
    assert len(committed) == 12
    for rel, expected in committed.items():
        scenario, controller = rel.removesuffix(".mcap").split("/")
        got = json.loads(json.dumps(rounded(compute_metrics(simulate(scenario, controller))
                                            .to_dict())))
        assert got == expected, rel


def test_kf_dsc_covariance_converges_to_the_riccati_solution():
    """The in-loop (omega, T_L) filter is linear and time-invariant: its covariance does
    not depend on the data and converges to the discrete algebraic Riccati solution of
    the model in KalmanNoise' docstring (F = [[1 - a1 ts, ts/J], [0, 1]], H = [1, 0],
    Q = diag((a2 ts sigma_p)^2 + (q_w ts)^2, q_T^2 ts), R = sigma_w^2)."""
    k = KalmanNoise()
    a1 = P.viscous_damping_nm_s_rad / J
    a2 = P.displacement_m3_rad / J
    f = np.array([[1.0 - a1 * TS, TS / J], [0.0, 1.0]])
    h = np.array([[1.0, 0.0]])
    q = np.diag([(a2 * TS * k.pressure_meas_std_pa) ** 2 + (k.omega_process_std_rad_s2 * TS) ** 2,
                 k.torque_walk_std_nm_sqrt_s**2 * TS])
    r = np.array([[k.omega_meas_std_rad_s**2]])
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
    post = prior - prior @ h.T @ np.linalg.inv(h @ prior @ h.T + r) @ h @ prior
    run = simulate("constant", KfDsc())
    # 1e-6: the filter has run 20000 steps from P0; its slowest covariance mode decays
    # far faster than that (checked: the last 1000 samples agree to 1e-12).
    assert run["torque_hat_std_nm"][-1] == pytest.approx(np.sqrt(post[1, 1]), rel=1e-6)


def test_set_on_controller_sections_reaches_the_controller():
    cfg = RunConfig(scenario=SCENARIOS["constant"], controller=AdaptiveDsc(), params=P,
                    settings=SimSettings())
    out = apply_overrides(cfg, ["dsc.k1_rad_s2=500", "adaptive.gamma=0.2",
                                "model.inertia_kg_m2=4e-3", "plant.supply_pressure_pa=12e6",
                                "sim.sample_time_s=2e-4", "scenario.seed=7"])
    assert out.controller.dsc.k1_rad_s2 == 500.0
    assert out.controller.adaptive.gamma == 0.2
    # `model` starts from the true plant (with its own overrides applied), then changes.
    assert out.controller.model.inertia_kg_m2 == 4e-3
    assert out.controller.model.supply_pressure_pa == 12e6
    assert out.params.supply_pressure_pa == 12e6 and out.params.inertia_kg_m2 == J
    assert out.settings.sample_time_s == 2e-4 and out.scenario.seed == 7
    pid = apply_overrides(dataclasses.replace(cfg, controller=Pid()), ["pid.kp=0.3"])
    assert pid.controller.pid.kp == 0.3
    # ... and changes the run.
    base = compute_metrics(simulate(config=cfg)).iae
    assert compute_metrics(simulate(config=apply_overrides(cfg, ["dsc.k1_rad_s2=500"]))).iae != base


def test_radicand_counters_count():
    # The paper runs never clip or floor; a floor above P_s - p_L floors every sample,
    # and a start with p_L above P_s (A_sv > 0) clips the plant's radicand.
    for c in ("pid", "dsc", "adaptive-dsc"):
        run = simulate("torque-step", c)
        assert run.counters["plant_radicand_clipped"] == 0
        assert run.counters["controller_radicand_floored"] == 0
        assert run.counters["saturated_samples"] == 0
    short = dataclasses.replace(SCENARIOS["constant"], duration_s=0.05)
    floored = simulate(short, Dsc(dsc=DscGains(radicand_floor_pa=9.9e6)))
    assert floored.counters["controller_radicand_floored"] > 0.9 * len(floored)
    over = dataclasses.replace(short, initial_state=(0.0, 12e6, 1e-7))
    assert simulate(over, "dsc").counters["plant_radicand_clipped"] > 0
