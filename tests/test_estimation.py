"""Torque estimation (issue 5): Kalman filters against the truth, consistency, files and CLI."""

import dataclasses
import json
import math

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose
from scipy.integrate import quad_vec, solve_ivp
from scipy.signal import cont2discrete

from ehvs_analysis import (
    SCENARIOS,
    AdaptiveDsc,
    DscGains,
    PlantParams,
    Run,
    Scenario,
    SimSettings,
    simulate,
)
from ehvs_analysis import _filter_kernels as fk
from ehvs_analysis._kernels import PC, step_map, step_map_jacobian
from ehvs_analysis.cli import main
from ehvs_analysis.errors import EhvsError, ParameterError, RunFileError
from ehvs_analysis.estimation.compare import compare_estimates
from ehvs_analysis.estimation.consistency import (
    _integrated_autocorrelation,
    nees_sequence,
    nees_summary,
)
from ehvs_analysis.estimation.estimate import (
    _step_mean_pressure,
    controller_estimate,
    estimate_torque,
    reference_estimate,
)
from ehvs_analysis.estimation.files import estimates_path, load_estimates, write_estimates
from ehvs_analysis.estimation.filters import TorqueKalmanFilter, _robust_cholesky
from ehvs_analysis.estimation.noise import SERVO_SCALE, EstimationInputError, FilterNoiseModel
from ehvs_analysis.io.mcap_protobuf import ProtobufMcapWriter
from ehvs_analysis.io.runfile import load_run, write_run
from ehvs_analysis.model.params import plant_coefficients
from ehvs_analysis.model.plant import equilibrium, plant_jacobian, plant_rhs
from ehvs_analysis.report.figures import save_png
from ehvs_analysis.report.products import json_form, rounded
from ehvs_analysis.report.studies.estimation import plot_estimates
from ehvs_analysis.report.studies.noise_study import noise_study, plot_noise_study
from ehvs_analysis.report.studies.noise_study import runs as noise_study_runs

STEP_T = 1.0  # the torque-step case's change, -0.7 -> -1.4 N m


def _torque_step(w: float, p: float, seed: int) -> Scenario:
    return dataclasses.replace(SCENARIOS["torque-step"], omega_noise_std_rad_s=w,
                               pressure_noise_std_pa=p, seed=seed)


@pytest.fixture(scope="module")
def noiseless_run():
    return simulate("torque-step", "adaptive-dsc")


@pytest.fixture(scope="module")
def noisy_run():
    return simulate(_torque_step(0.1, 5e4, 1), "adaptive-dsc")


@pytest.fixture(scope="module")
def noiseless_estimates(noiseless_run):
    return {f: estimate_torque(noiseless_run, f) for f in ("kf", "ekf")}


@pytest.fixture(scope="module")
def noisy_estimates(noisy_run):
    return {f: estimate_torque(noisy_run, f) for f in ("kf", "ekf")}


def _steady(est, run, t0, t1):
    """Error of the estimate against the truth over [t0, t1)."""
    t = est["t_s"]
    sel = (t >= t0) & (t < t1)
    return est["torque_hat_nm"][sel] - run["torque_nm"][est.sample_index][sel]


# --- the filters' construction, against independent numbers ---------------------------------


@pytest.mark.parametrize("samples_per_step", [1, 5])
def test_reduced_kf_covariance_converges_to_the_riccati_solution(samples_per_step):
    # Independent route: ZOH by scipy.signal, Q by quadrature of e^(Fs) Qc e^(F's), DARE.
    # At D samples per filter step the pressure input is the mean of D measurements,
    # whose noise variance is sigma_p^2 / D.
    d = samples_per_step
    params = PlantParams()
    a1 = params.viscous_damping_nm_s_rad / params.inertia_kg_m2
    a2 = params.displacement_m3_rad / params.inertia_kg_m2
    jj = params.inertia_kg_m2
    h, sw, sp = 1e-4 * d, 0.05, 2e4
    noise = FilterNoiseModel(omega_meas_std_rad_s=sw, pressure_meas_std_pa=sp)
    fc = np.array([[-a1, 1.0 / jj], [0.0, 0.0]])
    phi, gam, *_ = cont2discrete((fc, np.array([[a2], [0.0]]), np.eye(2), np.zeros((2, 1))), h)
    qc = np.diag([noise.omega_model_std_rad_s_sqrt_s**2, noise.torque_walk_std_nm_sqrt_s**2])
    q = quad_vec(lambda s: scipy.linalg.expm(fc * s) @ qc @ scipy.linalg.expm(fc * s).T, 0, h,
                 epsabs=1e-30, epsrel=1e-12)[0]
    q += gam @ gam.T * sp**2 / d
    hm, r = np.array([[1.0, 0.0]]), np.array([[sw**2]])
    prior = scipy.linalg.solve_discrete_are(phi.T, hm.T, q, r)
    post = prior - prior @ hm.T @ np.linalg.inv(hm @ prior @ hm.T + r) @ hm @ prior

    kf = TorqueKalmanFilter(params, noise, h, d, 40.0)
    assert_allclose(kf.kf.F, phi, rtol=1e-12)
    assert_allclose(kf.kf.B, gam, rtol=1e-9)
    for _ in range(5000):  # the covariance does not depend on the data
        kf.predict(1e6)
        kf.update(40.0)
    assert_allclose(kf.covariance, post, rtol=1e-6)


def test_step_map_matches_radau_on_the_plant_equations():
    # The EKF/UKF process model: RK4 per sample, u held, in scaled units (MPa, mm^2).
    params = PlantParams()
    c = plant_coefficients(params)
    ts = 1e-4
    u = np.array([1.2, 1.5, 1.0, 0.8, 1.4])
    x0 = np.array([30.0, 0.8e6, 5e-7])
    torque = -0.9
    out = np.empty(4)
    step_map(np.array([x0[0], x0[1] / 1e6, x0[2] * 1e6, torque]), u, ts, 1, c, out)
    x = x0.copy()
    for uk in u:
        sol = solve_ivp(lambda _t, s, uk=uk: plant_rhs(s, uk, torque, params), (0.0, ts), x,
                        method="Radau", rtol=1e-11, atol=[1e-10, 1e-4, 1e-18])
        x = sol.y[:, -1]
    # Scaled units: 1e-9 rad/s, 1e-3 Pa, 1e-15 m^2; RK4 at h lambda <= 0.1 is far tighter.
    assert_allclose(out[:3], x / SERVO_SCALE[:3], rtol=1e-9, atol=1e-9)
    assert out[3] == torque


def test_step_map_jacobian_matches_the_analytic_one_at_equilibrium():
    # At an equilibrium the trajectory stays put, so the step map's Jacobian is
    # expm(A h) of the analytic plant Jacobian augmented with the torque column.
    params = PlantParams()
    c = plant_coefficients(params)
    eq = equilibrium(40.0, -0.7, params)
    a, _ = plant_jacobian(eq.state, eq.u_v, eq.torque_nm, params)
    aug = np.zeros((4, 4))
    aug[:3, :3] = a
    aug[0, 3] = 1.0 / params.inertia_kg_m2
    s = SERVO_SCALE
    scaled = aug * s[None, :] / s[:, None]
    d, ts = 5, 1e-4
    x = eq.state / s[:3]
    out, jac, work = np.empty(4), np.empty((4, 4)), np.empty((9, 4))
    step_map_jacobian(np.array([*x, eq.torque_nm]), np.full(d, eq.u_v), ts, 1, c,
                       np.array([1e-4, 1e-5, 1e-5, 1e-4]), out, jac, work)
    assert_allclose(out, [*x, eq.torque_nm], rtol=1e-7)  # it is an equilibrium
    # RK4 truncation (lambda h = 0.1 for the valve pole: ~1e-7) and central differences.
    assert_allclose(jac, scipy.linalg.expm(scaled * d * ts), atol=1e-6, rtol=1e-6)


def test_integrated_autocorrelation_of_an_ar1_sequence():
    # AR(1) with coefficient rho: tau = (1 + rho) / (1 - rho) = 9 for rho = 0.8.
    rng = np.random.default_rng(3)
    x = np.empty(200_000)
    x[0] = 0.0
    e = rng.standard_normal(x.size)
    for k in range(1, x.size):
        x[k] = 0.8 * x[k - 1] + e[k]
    assert _integrated_autocorrelation(x) == pytest.approx(9.0, rel=0.1)
    assert _integrated_autocorrelation(rng.standard_normal(10_000)) == pytest.approx(1.0, abs=0.1)


# --- the compiled filters, against filterpy and the plant ------------------------------------


def _plant_grid():
    """States (omega, p_L, A_sv), voltages and torques over both flow directions, a closed
    valve and radicands P_s - p_L sign(A_sv) below zero (clipped)."""
    ps = PlantParams().supply_pressure_pa
    for w in (-120.0, 0.0, 37.5):
        for p in (-1.3 * ps, -0.4 * ps, 0.0, 0.7 * ps, 1.2 * ps):
            for a in (-3e-6, 0.0, 6e-7):
                for u, tl in ((-2.5, 0.4), (1.7, -1.4)):
                    yield np.array([w, p, a]), u, tl


def test_filter_kernels_plant_is_the_plant():
    # `_filter_kernels` holds its own copy of the right-hand side (numba's cache checks
    # one file): it must equal the plant's, bit for bit, on every branch.
    for params in (PlantParams(), PlantParams(supply_pressure_pa=7e6, inertia_kg_m2=0.02)):
        c = plant_coefficients(params)
        assert (fk._A1, fk._A2, fk._A4, fk._A5, fk._A6, fk._A7, fk._A8, fk._J, fk._PS) == (
            PC.A1, PC.A2, PC.A4, PC.A5, PC.A6, PC.A7, PC.A8, PC.J, PC.PS)
        clipped = 0
        for x, u, tl in _plant_grid():
            dw, dp, da, clip = fk.rhs_tuple(x[0], x[1], x[2], u, tl, c)
            np.testing.assert_array_equal([dw, dp, da], plant_rhs(x, u, tl, params))
            clipped += clip
        assert clipped > 0
    # ... and so its step map (states in lockstep) and Jacobian equal the plant's
    # (`_kernels`), bit for bit.
    rng = np.random.default_rng(7)
    c = plant_coefficients(PlantParams())
    dx = np.array([1e-4, 1e-5, 1e-5, 1e-4])
    for n_sub in (1, 3):
        xs = np.column_stack([rng.uniform(-80, 80, 17), rng.uniform(-12, 12, 17),
                              rng.uniform(-4, 4, 17), rng.uniform(-2, 2, 17)])
        u = rng.uniform(-3, 3, size=5)
        lanes = np.empty((17, 4))
        fk.step_map_lanes(xs, u, 1e-4, n_sub, c, lanes)
        for x, got in zip(xs, lanes, strict=True):
            want = np.empty(4)
            step_map(x, u, 1e-4, n_sub, c, want)
            np.testing.assert_array_equal(got, want)
        for x in xs:
            got = [np.empty(4), np.empty((4, 4)), np.empty((9, 4))]
            want = [np.empty(4), np.empty((4, 4)), np.empty((9, 4))]
            fk.step_map_jacobian(x, u, 1e-4, n_sub, c, dx, *got)
            step_map_jacobian(x, u, 1e-4, n_sub, c, dx, *want)
            for g, w in zip(got[:2], want[:2], strict=True):  # the map and its Jacobian
                np.testing.assert_array_equal(g, w)


def test_compiled_cholesky_is_the_robust_cholesky():
    # The UKF's square root: filterpy's upper factor (rows = the lower factor's columns),
    # symmetrized first, eigenvalues floored when P lost definiteness.
    rng = np.random.default_rng(11)
    a = rng.standard_normal((4, 4))
    pd = a @ a.T + 0.1 * np.eye(4)
    _, v = np.linalg.eigh(pd)
    indefinite = (v * np.array([-1e-9, 0.3, 1.0, 2.0])) @ v.T
    asym = pd + 1e-9 * rng.standard_normal((4, 4))
    for p in (pd, asym):
        low = np.empty((4, 4))
        assert fk.cholesky_upper_rows(p, low)
        assert_allclose(low.T, _robust_cholesky(p), rtol=1e-12, atol=1e-14)
    # Floored: the last pivot is the square root of round-off; the products agree.
    low, ref = np.empty((4, 4)), _robust_cholesky(indefinite)
    assert fk.cholesky_upper_rows(indefinite, low)
    assert_allclose(low @ low.T, ref.T @ ref, rtol=0, atol=1e-14 * np.max(np.abs(indefinite)))
    assert_allclose(low[:3, :3], ref.T[:3, :3], rtol=1e-9)
    assert not fk.cholesky_upper_rows(np.full((4, 4), np.nan), np.empty((4, 4)))


@pytest.fixture(scope="module")
def noisy_paper_runs(noisy_run):
    runs = {"torque-step": noisy_run}
    for name in ("constant", "reference-change"):
        sc = dataclasses.replace(SCENARIOS[name], omega_noise_std_rad_s=0.1,
                                 pressure_noise_std_pa=5e4, seed=1)
        runs[name] = simulate(sc, "adaptive-dsc")
    return runs


def _max_relative(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference of each channel (axis 0 is time) relative to the channel's
    largest magnitude in ``b``: the worst channel."""
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    return float(np.max(np.max(np.abs(a - b), axis=0) / np.max(np.abs(b), axis=0)))


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["constant", "reference-change", "torque-step"])
def test_compiled_filters_equal_filterpy(noisy_paper_runs, scenario):
    # The compiled loops against filterpy's step per sample on the paper's scenarios with
    # realistic noise: every state, covariance entry and the NIS, each relative to its
    # largest magnitude over the run. The EKF is the loosest (about 7e-10 on the speed -
    # pressure covariance): its central-difference Jacobian turns the last-bit
    # differences of the state (summation order) into 1e-10 of the Jacobian.
    run = noisy_paper_runs[scenario]
    for name in ("kf", "ekf", "ukf"):
        got, want = estimate_torque(run, name), reference_estimate(run, name)
        assert got.rate_hz == want.rate_hz
        np.testing.assert_array_equal(got.sample_index, want.sample_index)
        assert _max_relative(got.states, want.states) < 1e-9, name
        assert _max_relative(got.covariances, want.covariances) < 1e-9, name
        assert np.isnan(got["nis"][0]) and np.isnan(want["nis"][0])
        assert _max_relative(got["nis"][1:], want["nis"][1:]) < 1e-9, name
        assert _max_relative(got["torque_std_nm"], want["torque_std_nm"]) < 1e-9, name


# --- accuracy against the truth ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["kf", "ekf"])
def test_noiseless_estimate_equals_true_torque(noiseless_run, noiseless_estimates, name):
    est = noiseless_estimates[name]
    # Same model as the plant, no noise: only round-off and the RK4 difference remain
    # (the KF holds the sampled pressure over 100 us: 1e-6 N m is far above both).
    t = est["t_s"]
    for t0, t1 in ((0.5, 1.0), (1.3, 2.0)):
        assert np.max(np.abs(_steady(est, noiseless_run, t0, t1))) < 1e-6
        sel = (t >= t0) & (t < t1)
        assert_allclose(est["omega_hat_rad_s"][sel],
                        noiseless_run["omega_rad_s"][est.sample_index][sel], atol=1e-6)
    rep = compare_estimates(noiseless_run, {name: est}, include_controller=False).report(name)
    # It takes the 0.7 N m step in within 10 ms; the 5 % band is entered and kept.
    assert rep.segments[1].settle_time_s < 0.01


def test_ekf_also_estimates_pressure_and_valve_area(noiseless_run, noiseless_estimates):
    est = noiseless_estimates["ekf"]
    t = est["t_s"]
    for t0, t1 in ((0.5, 1.0), (1.3, 2.0)):
        sel = (t >= t0) & (t < t1)
        idx = est.sample_index[sel]
        # 1 Pa of ~1 MPa; 1e-13 m^2 of ~6e-7 m^2 (the valve model is exact).
        assert_allclose(est["p_load_hat_pa"][sel], noiseless_run["p_load_pa"][idx], atol=1.0)
        assert_allclose(est["valve_area_hat_m2"][sel], noiseless_run["valve_area_m2"][idx],
                        atol=1e-13)


@pytest.mark.parametrize("name", ["kf", "ekf"])
def test_noisy_estimate_is_unbiased_and_quiet(noisy_run, noisy_estimates, name):
    est = noisy_estimates[name]
    for t0, t1 in ((0.5, 1.0), (1.3, 2.0)):
        err = _steady(est, noisy_run, t0, t1)
        # Torque-equivalent pressure noise D_m sigma_p = 0.0375 N m per sample, speed
        # noise J sigma_w / h = 3.4 N m per sample: the filter averages them down to
        # about 0.005 N m (0.35 % of 1.4); the bias must be far below that std.
        assert np.std(err) < 0.01
        assert abs(np.mean(err)) < 0.003
        # The filter's own std is an upper bound here (the truth does not random-walk).
        assert np.sqrt(np.mean(err**2)) < np.mean(est["torque_std_nm"][(est["t_s"] >= t0)
                                                                       & (est["t_s"] < t1)])


@pytest.mark.parametrize(("w", "p", "seed"), [
    (0.05, 2e4, 0), (0.1, 5e4, 1), pytest.param(0.1, 5e4, 2, marks=pytest.mark.slow),
    pytest.param(0.1, 5e4, 3, marks=pytest.mark.slow),
])
def test_must_show_kalman_within_5pct_of_new_torque_within_0_3_s(w, p, seed):
    # Issue 5 must-show: realistic noise, both estimators within 5 % of -1.4 N m within
    # 0.3 s of the step (enter and stay to the end of the run).
    run = simulate(_torque_step(w, p, seed), "adaptive-dsc")
    for name in ("kf", "ekf"):
        est = estimate_torque(run, name)
        after = est["t_s"] >= STEP_T + 0.3
        assert np.all(np.abs(est["torque_hat_nm"][after] + 1.4) <= 0.05 * 1.4), name
        seg = compare_estimates(run, {name: est}, include_controller=False).report(name).segments[1]
        assert seg.start_s == pytest.approx(STEP_T)
        assert seg.settle_time_s <= 0.3, name


def test_step_mean_pressure_is_exact_for_a_ramp():
    pm = 1e5 + 3e4 * np.arange(21.0)  # linear in the sample index
    idx = np.arange(0, 21, 5)
    trap = _step_mean_pressure(pm, idx, trapezoid=True)
    hold = _step_mean_pressure(pm, idx, trapezoid=False)
    exact = 1e5 + 3e4 * (idx[:-1] + 2.5)  # mean of the ramp over each step
    assert_allclose(trap, exact, rtol=1e-14)
    assert_allclose(exact - hold, 3e4 / 2, rtol=1e-12)  # the hold lags half a sample


def test_slow_controller_rate_trapezoid_input_and_rk4_substeps():
    # A 2 kHz controller whose loop ripples within a sample (DSC filters of the
    # prototype, tau_1 = 2 ms, tau_2 = 1 ms: p_L swings 3 MPa): holding the sampled
    # pressure (a half-sample lag) costs the KF 0.06 N m RMS; the trapezoidal input
    # removes most of it. The EKF integrates the model (RK4 substeps of 100 us)
    # and stays within 1e-3 N m.
    ctrl = AdaptiveDsc(dsc=DscGains(tau_1_s=2e-3, tau_2_s=1e-3, phi_1_rad_s=0.3))
    run = simulate("torque-step", ctrl, settings=SimSettings(sample_time_s=5e-4))
    assert np.ptp(run["p_load_pa"][2000:4000]) > 1e6
    rms = {}
    for key, name, kw in (("hold", "kf", {"pressure_input": "hold"}), ("trap", "kf", {}),
                          ("ekf", "ekf", {})):
        est = estimate_torque(run, name, **kw)
        assert est.rate_hz == pytest.approx(2000.0)
        rms[key] = float(np.sqrt(np.mean(_steady(est, run, 0.5, 1.0) ** 2)))
    assert rms["hold"] > 0.03
    assert rms["trap"] < 0.2 * rms["hold"]
    assert rms["ekf"] < 1e-3


def test_ukf_agrees_with_ekf_at_the_same_rate(noisy_run, noisy_estimates):
    ekf = estimate_torque(noisy_run, "ekf", rate_hz=1000.0)
    ukf = estimate_torque(noisy_run, "ukf", rate_hz=1000.0)
    assert ukf.rate_hz == pytest.approx(1000.0) and len(ukf) == len(ekf) == 2001
    late = ekf["t_s"] > 0.2
    # Near-linear at these small covariances: the two differ far below their std (~0.006).
    assert np.max(np.abs(ukf["torque_hat_nm"][late] - ekf["torque_hat_nm"][late])) < 1e-3


def test_decimated_kf_uses_the_step_mean_pressure(noisy_run):
    est = estimate_torque(noisy_run, "kf", rate_hz=2000.0)
    assert est.rate_hz == pytest.approx(2000.0)
    assert_allclose(np.diff(est["t_s"]), 5e-4, rtol=1e-9)
    assert np.std(_steady(est, noisy_run, 1.3, 2.0)) < 0.01


# --- consistency ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_walk_run():
    # A torque that really is a random walk of the filters' default intensity
    # (0.1 N m/sqrt(s)), stepped every 1 ms: here the covariance must be honest.
    rng = np.random.default_rng(5)
    dt, sigma = 1e-3, FilterNoiseModel().torque_walk_std_nm_sqrt_s
    tq = -0.7 + np.concatenate([[0.0], np.cumsum(rng.standard_normal(1999) * sigma * math.sqrt(dt))])
    sc = Scenario(name="random-walk", torque_steps=tuple((round(k * dt, 6), float(v))
                                                         for k, v in enumerate(tq)),
                  omega_noise_std_rad_s=0.05, pressure_noise_std_pa=2e4, seed=1)
    return simulate(sc, "adaptive-dsc")


@pytest.mark.parametrize("name", ["kf", "ekf"])
def test_nees_is_honest_when_the_torque_is_a_random_walk(random_walk_run, name):
    noise = FilterNoiseModel(initial_torque_nm=-0.7, initial_torque_std_nm=0.05)
    est = estimate_torque(random_walk_run, name, noise=noise)
    nees = nees_summary(random_walk_run, est)
    # Mean torque NEES inside its 95 % chi-square interval (N_eff from the autocorrelation).
    assert nees["torque"].consistent, nees["torque"]
    assert nees["torque"].fraction_below_95 == pytest.approx(0.95, abs=0.03)
    # NIS (no truth needed): mean equal to the measurement dimension within 5 %.
    assert np.nanmean(est["nis"]) == pytest.approx(1.0 if name == "kf" else 2.0, rel=0.05)
    if name == "kf":
        assert nees["state"].consistent, nees["state"]
    else:
        # Each measured state and the torque on its own: honest (the torque's 95 %
        # interval above is [0.86, 1.15]; 0.8-1.25 allows for the shorter correlation).
        late = est["t_s"] > 0.1
        for state in ("omega_rad_s", "p_load_pa", "torque_nm"):
            assert 0.8 < np.mean(nees_sequence(random_walk_run, est, (state,))[late]) < 1.25, state
        # A_sv is pinned by the exact valve model (its error, ~1e-7 mm^2, is RK4
        # round-off, far below the 1e-9 m^2/sqrt(s) model-error allowance): NEES ~ 0,
        # so the 4-state NEES is below its 4 dof - reported as pessimistic.
        assert np.mean(nees_sequence(random_walk_run, est, ("valve_area_m2",))[late]) < 0.01
        assert nees["state"].verdict == "pessimistic"


def test_nees_on_the_torque_step_says_what_it_should(noisy_run, noisy_estimates):
    for est in noisy_estimates.values():
        nees = nees_summary(noisy_run, est)
        # The 0.7 N m step is a ~100 sigma event for a random walk: overconfident there.
        assert nees["torque"].verdict == "overconfident"
        # Away from the changes the truth is constant while the model lets it drift:
        # the covariance over-covers (NEES below 1) but stays within a factor of 10.
        assert 0.1 < nees["torque_steady"].mean < 1.0
        st = nees["state_steady"]
        assert 0.1 * st.dof < st.mean < st.upper_95
        # The whole run's verdict comes from the 0.3 s after the step: the review's
        # count (issue 11) puts 97 to 99.6 % of all samples inside the single-sample
        # 95 % band (chi-square 1 dof: 3.84), and outside that window the mean is not
        # overconfident.
        assert 0.97 <= nees["torque"].fraction_below_95 <= 0.996
        after, outside = nees["torque_after_step"], nees["torque_outside_step"]
        assert after.samples + outside.samples == nees["torque"].samples
        assert after.verdict == "overconfident" and after.mean > nees["torque"].mean
        assert outside.verdict != "overconfident" and outside.mean < 1.0


# --- the comparison ---------------------------------------------------------------------------


def test_comparison_includes_the_adaptive_law(noisy_run, noisy_estimates):
    cmp = compare_estimates(noisy_run, noisy_estimates)
    names = [e.estimator for e in cmp.estimators]
    assert names == ["kf", "ekf", "adaptive-law"]
    law = cmp.report("adaptive-law")
    assert law.nees == {}  # the adaptive law has no covariance
    seg = law.segments[1]
    assert seg.kind == "torque" and seg.torque_nm == pytest.approx(-1.4)
    # The law learns the step in about 0.12 s; the Kalman filters much faster.
    assert 0.05 < seg.settle_time_s < 0.3
    assert cmp.report("kf").segments[1].settle_time_s < seg.settle_time_s
    # JSON-ready
    json.dumps(cmp.to_dict(), allow_nan=False)


def test_controller_estimates_by_controller():
    short = Scenario(name="short", duration_s=0.2)
    kf = simulate(short, "kf-dsc")
    est = controller_estimate(kf)
    assert est.estimator == "kf-dsc-loop" and np.all(np.isfinite(est["torque_std_nm"]))
    assert "torque" in nees_summary(kf, est)
    pid = simulate(short, "pid")
    assert controller_estimate(pid) is None


def test_segment_scores_on_a_constructed_estimate(noiseless_run):
    # Hand-made estimate: truth + 0.01 N m, plus 0.2 N m for the first 50 ms after the step.
    t = noiseless_run["t_s"]
    tq = noiseless_run["torque_nm"]
    that = tq + 0.01 + np.where((t >= 1.0) & (t < 1.05), 0.2, 0.0)
    own = controller_estimate(noiseless_run)
    fake = dataclasses.replace(own, channels={**own.channels, "torque_hat_nm": that},
                               estimator="fake")
    rep = compare_estimates(noiseless_run, {"fake": fake}, include_controller=False).report("fake")
    s0, s1 = rep.segments
    assert s0.rmse_nm == pytest.approx(0.01) and s0.bias_nm == pytest.approx(0.01)
    assert s0.settle_time_s == 0.0  # 0.01 < 5 % of 0.7
    assert s1.peak_error_nm == pytest.approx(0.21)
    assert s1.settle_time_s == pytest.approx(0.05, abs=1e-9)
    assert s1.rmse_nm == pytest.approx(math.sqrt(0.05 * 0.21**2 + 0.95 * 0.01**2), rel=1e-3)
    assert s1.steady_std_nm == pytest.approx(0.0, abs=1e-12)


# --- bad input --------------------------------------------------------------------------------


def _without(run: Run, name: str) -> Run:
    return dataclasses.replace(run, channels={k: v for k, v in run.channels.items() if k != name})


def test_missing_channel_is_a_one_line_error(noiseless_run):
    with pytest.raises(EstimationInputError, match=r"lacks channel.*omega_meas_rad_s") as exc:
        estimate_torque(_without(noiseless_run, "omega_meas_rad_s"), "kf")
    assert "\n" not in str(exc.value) and isinstance(exc.value, EhvsError)
    # The KF does not need the voltage; the EKF does.
    estimate_torque(_without(noiseless_run, "u_v"), "kf", rate_hz=1000.0)
    with pytest.raises(EstimationInputError, match="u_v"):
        estimate_torque(_without(noiseless_run, "u_v"), "ekf")


def test_nan_in_a_channel_is_a_one_line_error(noiseless_run):
    p = noiseless_run["p_load_meas_pa"].copy()
    p[1234] = np.nan
    bad = dataclasses.replace(noiseless_run, channels={**noiseless_run.channels, "p_load_meas_pa": p})
    with pytest.raises(EstimationInputError, match=r"p_load_meas_pa holds 1 NaN.*sample 1234") as exc:
        estimate_torque(bad, "ekf")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"filter": "pf"}, "allowed: kf, ekf, ukf"),
    ({"filter": "kf", "rate_hz": 1e6}, r"estimator\.rate_hz"),
    ({"filter": "kf", "rate_hz": -5.0}, r"estimator\.rate_hz"),
])
def test_bad_settings_are_parameter_errors(noiseless_run, kwargs, needle):
    with pytest.raises(ParameterError, match=needle):
        estimate_torque(noiseless_run, **kwargs)


def test_noise_model_validation_and_resolution(noisy_run):
    with pytest.raises(ParameterError, match=r"estimator\.torque_walk_std_nm_sqrt_s"):
        FilterNoiseModel(torque_walk_std_nm_sqrt_s=0.0)
    n = FilterNoiseModel().resolved(noisy_run)
    assert n.omega_meas_std_rad_s == 0.1 and n.pressure_meas_std_pa == 5e4
    # A noiseless run still gets R > 0: the resolution floor.
    z = FilterNoiseModel().resolved(simulate(dataclasses.replace(SCENARIOS["constant"],
                                                                 duration_s=0.01), "dsc"))
    assert z.omega_r_std_rad_s == 1e-3 and z.pressure_r_std_pa == 1e3


# --- files and CLI ----------------------------------------------------------------------------


def test_estimates_file_round_trip(tmp_path, noisy_run, noisy_estimates):
    path = write_estimates(noisy_estimates, tmp_path / "x.estimates.mcap", source="x.mcap")
    back = load_estimates(path)
    assert list(back) == ["kf", "ekf"]
    for name, est in noisy_estimates.items():
        b = back[name]
        for ch in ("t_s", "torque_hat_nm", "torque_std_nm"):
            assert np.array_equal(b[ch], est[ch])
        assert np.array_equal(b.sample_index, est.sample_index)
        assert b.rate_hz == est.rate_hz and b.run_name == noisy_run.name
        assert b.noise == est.noise
        # The torque NEES can be recomputed from the file alone.
        assert nees_summary(noisy_run, b)["torque"].mean == pytest.approx(
            nees_summary(noisy_run, est)["torque"].mean, rel=1e-12)
    assert estimates_path("runs/torque-step/kf-dsc.mcap").as_posix() == \
        "runs/torque-step/kf-dsc.estimates.mcap"


def test_a_run_file_is_not_an_estimates_file(tmp_path, noiseless_run):
    path = write_run(noiseless_run, tmp_path / "run.mcap")
    with pytest.raises(RunFileError, match="no /estimates/"):
        load_estimates(path)


def test_cli_estimate_table_json_and_file(tmp_path, capsys):
    short = Scenario(name="short", torque_steps=((0.0, -0.7), (0.25, -1.4)), duration_s=0.6,
                     omega_noise_std_rad_s=0.1, pressure_noise_std_pa=5e4, seed=1)
    path = write_run(simulate(short, "adaptive-dsc"), tmp_path / "torque-step" / "adaptive-dsc.mcap")
    assert main(["estimate", str(path), "--filter", "kf"]) == 0
    out = capsys.readouterr().out
    assert "adaptive-law" in out and "kf" in out and "NEES" in out and "wrote" in out
    est_file = tmp_path / "torque-step" / "adaptive-dsc.estimates.mcap"
    back = load_estimates(est_file)
    assert list(back) == ["kf"]
    assert main(["estimate", str(path), "--filter", "kf", "--json", "--no-write"]) == 0
    captured = capsys.readouterr()
    d = json.loads(captured.out)
    assert [e["estimator"] for e in d["estimators"]] == ["kf", "adaptive-law"]
    assert d["estimators"][0]["segments"][1]["settle_time_s"] < 0.3


def test_cli_estimate_bad_input_exits_2_with_one_line(tmp_path, capsys, noiseless_run):
    w = noiseless_run["omega_meas_rad_s"].copy()
    w[10] = np.nan
    bad = dataclasses.replace(noiseless_run, channels={**noiseless_run.channels,
                                                       "omega_meas_rad_s": w})
    path = write_run(bad, tmp_path / "nan.mcap")
    assert main(["estimate", str(path), "--filter", "kf"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "omega_meas_rad_s" in err[0] and "NaN" in err[0]
    # An MCAP without the measurement topic is not a run file.
    other = tmp_path / "other.mcap"
    with ProtobufMcapWriter(other) as wr:
        wr.add_topic("/servo/state", "ServoState", ["omega_rad_s"])
        wr.write_samples(np.arange(3) * 1e-4, {"/servo/state": {"omega_rad_s": np.zeros(3)}})
    assert main(["estimate", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an ehvs run file" in err[0]
    assert not (tmp_path / "nan.estimates.mcap").exists()


# --- report data products ---------------------------------------------------------------------


def test_noise_study_scenarios_span_noiseless_to_realistic():
    scs = [r.config.scenario for r in noise_study_runs()]
    levels = [(s.omega_noise_std_rad_s, s.pressure_noise_std_pa) for s in scs]
    assert levels[0] == (0.0, 0.0) and levels[-1] == (0.1, 5e4)
    assert len({s.name for s in scs}) == len(scs) == 4
    assert all(s.torque_steps == SCENARIOS["torque-step"].torque_steps for s in scs)


@pytest.fixture(scope="module")
def short_study_files(tmp_path_factory):
    # Shortened torque-step (change at 0.4 s) at two noise levels, as run files.
    d = tmp_path_factory.mktemp("study")
    paths = []
    for w, p in ((0.0, 0.0), (0.1, 5e4)):
        sc = Scenario(name=f"short-w{w:g}", torque_steps=((0.0, -0.7), (0.4, -1.4)),
                      duration_s=0.8, omega_noise_std_rad_s=w, pressure_noise_std_pa=p, seed=1)
        paths.append(write_run(simulate(sc, "adaptive-dsc"), d / f"{sc.name}.mcap"))
    return paths


@pytest.fixture(scope="module")
def short_study(short_study_files):
    runs = [load_run(p) for p in short_study_files[::-1]]
    return rounded(json_form(noise_study(runs, filters=("kf",))))


def test_noise_study_data_from_run_files(short_study):
    d = short_study
    json.dumps(d, allow_nan=False)
    assert [lv["omega_std_rad_s"] for lv in d["levels"]] == [0.0, 0.1]  # sorted by noise
    assert d["step_time_s"] == 0.4
    clean, noisy = (lv["estimators"] for lv in d["levels"])
    assert set(clean) == {"kf", "adaptive-law"}
    # Round-off is rounded away: the noiseless bias is exactly 0.0, not 1e-13.
    assert clean["kf"]["segments"]["0.4"]["bias_nm"] == 0.0
    assert noisy["kf"]["segments"]["0.4"]["settle_time_s"] < 0.3
    assert noisy["kf"]["nees"]["torque"]["verdict"] == "overconfident"


@pytest.mark.slow
def test_study_figures_are_deterministic_pngs(tmp_path, short_study, short_study_files):
    from ehvs_analysis.io.json_safe import from_json
    from ehvs_analysis.report.studies.noise_study import NoiseStudy

    study = from_json(NoiseStudy, short_study)
    a = save_png(plot_noise_study(study), tmp_path / "a.png")
    b = save_png(plot_noise_study(study), tmp_path / "b.png")
    assert a.read_bytes() == b.read_bytes() and a.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run = load_run(short_study_files[1])
    png = save_png(plot_estimates(run, {"kf": estimate_torque(run, "kf")}), tmp_path / "est.png")
    assert png.stat().st_size > 10_000
    assert not list(tmp_path.glob(".*.partial"))
