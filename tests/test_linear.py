"""Linear analysis: linearization, digital loop transfers, margins, PID tuning.

Reference numbers: docs/model.md's linearization at 40 rad/s, -0.7 N m; MATLAB's documented
pidtune result for 1/(s+1)^3; an independent brute-force frequency sweep for the
margins; whole-sample delays inserted into the loop for the delay margin; the
nonlinear simulation for the small-signal models.
"""


from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import control as ct
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import cont2discrete

from ehvs_analysis import (
    SCENARIOS,
    Dsc,
    DscGains,
    ParameterError,
    Pid,
    PidGains,
    PlantParams,
    simulate,
)
from ehvs_analysis.analysis.linearization import (
    STATE_SCALE,
    closed_loop_reference,
    linearize,
    linearize_controller,
    loop_transfer,
)
from ehvs_analysis.analysis.margins import stability_margins
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.analysis.pidtune import pid_loop, tune_pid
from ehvs_analysis.cli import main
from ehvs_analysis.model.plant import equilibrium, plant_rhs

P = PlantParams()
TS = 1e-4
LOOPS = ("pid", "dsc", "adaptive-dsc", "kf-dsc")


@pytest.fixture(scope="module")
def loops():
    return {name: loop_transfer(name, 40.0, -0.7, P, TS) for name in LOOPS}


@pytest.fixture(scope="module")
def nominal_plant():
    return linearize(40.0, -0.7, P, sample_time_s=TS)


# ---------------------------------------------------------------------------
# Plant linearization


def test_linearization_matches_model_md():
    # docs/model.md: poles -14.965, -281.41, -1000 rad/s; DC gain 37.86 (rad/s)/V;
    # sqrt(a2 a4) = 64.9 rad/s (all given to the digits compared here).
    g = linearize(40.0, -0.7, P)
    assert_allclose(np.sort(g.poles().real), [-1000.0, -281.41, -14.965], rtol=5e-5)
    assert_allclose(np.abs(g.poles().imag), 0.0, atol=1e-9)
    assert_allclose(float(np.real(g.dcgain())), 37.86, atol=0.005)
    a = P.a
    assert_allclose(math.sqrt(a["a2"] * a["a4"]), 64.9, atol=0.05)
    eq = equilibrium(40.0, -0.7, P)
    assert_allclose(eq.p_load_pa / 1e6, 0.93340, atol=5e-6)
    assert_allclose(eq.valve_area_m2, 5.7897e-7, rtol=1e-4)
    assert_allclose(eq.u_v, 1.36873, atol=5e-6)


def test_scaled_states_are_order_one():
    # The point of the scaling: entries of A and B within a few decades of each other
    # (in SI they span 1e-4 .. 1e15).
    g = linearize(40.0, -0.7, P)
    nz = np.abs(np.concatenate([g.A.ravel(), g.B.ravel()]))
    nz = nz[nz > 0]
    assert nz.max() / nz.min() < 1e7  # a1 = 3.7e-4 is the smallest, a7 = 1e3 the largest
    assert g.state_labels == ["omega_rad_s", "p_load_mpa", "valve_area_mm2"]
    assert_allclose(g.B[2, 0], P.valve_gain_m2_v / P.valve_time_constant_s / 1e-6)


@pytest.mark.parametrize(("omega", "torque"), [(40.0, -0.7), (10.0, 0.0), (80.0, -1.4)])
def test_analytic_jacobian_matches_scaled_finite_difference(omega, torque):
    g = linearize(omega, torque, P)
    eq = equilibrium(omega, torque, P)
    x0 = eq.state / STATE_SCALE
    h = 1e-6  # in scaled units: 1e-6 rad/s, 1 Pa, 1e-12 m^2

    def f(x, u):
        return plant_rhs(x * STATE_SCALE, u, torque, P) / STATE_SCALE

    fd_a = np.empty((3, 3))
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = h
        fd_a[:, j] = (f(x0 + dx, eq.u_v) - f(x0 - dx, eq.u_v)) / (2 * h)
    fd_b = (f(x0, eq.u_v + h) - f(x0, eq.u_v - h)) / (2 * h)
    # Central differences of O(1) entries with h = 1e-6: error ~ eps * |f| / h ~ 1e-7.
    assert_allclose(g.A, fd_a, rtol=1e-6, atol=1e-6)
    assert_allclose(g.B[:, 0], fd_b, rtol=1e-6, atol=1e-6)


def test_zoh_discretization_matches_scipy(nominal_plant):
    g = linearize(40.0, -0.7, P)
    ad, bd, _, _, _ = cont2discrete((g.A, g.B, g.C, g.D), TS, method="zoh")
    assert nominal_plant.dt == pytest.approx(TS)
    assert_allclose(nominal_plant.A, ad, rtol=1e-12, atol=1e-14)
    assert_allclose(nominal_plant.B, bd, rtol=1e-12, atol=1e-14)


def test_unreachable_operating_point_is_an_error():
    with pytest.raises(ParameterError, match="supply pressure"):
        linearize(40.0, -30.0, P)
    with pytest.raises(ParameterError, match="supply pressure"):
        loop_transfer("pid", 40.0, -30.0, P)
    with pytest.raises(ParameterError, match="u_max"):
        linearize(2000.0, -0.7, P)
    with pytest.raises(ParameterError, match="outputs"):
        linearize(40.0, -0.7, P, outputs="pressure")


# ---------------------------------------------------------------------------
# Controllers and loops


def test_sign_switching_has_no_linearization():
    c = Dsc(dsc=DscGains(switching="sign"))
    with pytest.raises(ParameterError, match=r"sign.*no linearization.*'sat' or 'tanh'"):
        loop_transfer(c)


def test_disk_alpha_is_python_controls_to_the_bit(loops):
    """The batched evaluation of alpha(w) gives python-control's disk_margins curve exactly
    (every report loop was checked so); the worst-point margins are python-control's."""
    from ehvs_analysis.analysis.margins import default_grid, disk_alpha

    cases = [*loops.values(), loop_transfer("dsc"), ct.tf([2.0], [1.0, -1.0]),
             ct.tf([1.0], [1.0, 2.0, 1.0]) * ct.tf([4.0], [0.1, 1.0]), ct.tf([3.0], [1.0, 1.0])]
    for loop in cases:
        w = default_grid(loop).values()
        if loop.isdtime(strict=True):
            w = w[w * loop.dt <= np.pi]
        ref, dgm, dpm = ct.disk_margins(loop, w, skew=0.0, returnall=True)
        np.testing.assert_array_equal(disk_alpha(loop, w), ref)
        m = stability_margins(loop, omega_grid=w).disk_margin
        k = int(np.argmin(ref))
        assert (m.alpha, m.gain_margin_db, m.phase_margin_deg, m.frequency_rad_s) == \
            (ref[k], dgm[k], dpm[k], w[k])


def test_tanh_layer_linearizes_like_sat():
    # sat and tanh have the same slope 1/phi at the equilibrium (x = 0).
    a = stability_margins(loop_transfer(Dsc(dsc=DscGains(switching="tanh"))))
    b = stability_margins(loop_transfer("dsc"))
    assert_allclose(a.phase_margin_deg, b.phase_margin_deg, rtol=1e-6)


def test_dsc_steady_state_keeps_the_boundary_layer_error():
    # Non-adaptive DSC, true torque -1.4 against its nominal -0.7: inside the layer
    # k1 x1/phi_1 = (T_L - T_nom)/J, so omega - ref = phi_1 (T_L - T_nom)/(J k1).
    g = DscGains()
    lin = linearize_controller("dsc", 40.0, -1.4, P, TS)
    expected = g.phi_1_rad_s * (-1.4 - g.torque_nominal_nm) / (P.inertia_kg_m2 * g.k1_rad_s2)
    assert_allclose(40.0 - lin.reference_rad_s, expected, rtol=1e-9)
    # And the nonlinear run settles there (torque-step case, after the step).
    run = simulate("torque-step", "dsc")
    assert_allclose(run["omega_rad_s"][-1] - 40.0, expected, rtol=1e-6)
    # The adaptive law learns the torque: no error.
    lin = linearize_controller("adaptive-dsc", 40.0, -1.4, P, TS)
    assert_allclose(lin.reference_rad_s, 40.0, atol=1e-9)
    assert_allclose(lin.state_si["torque_hat_nm"], -1.4, atol=1e-9)


def test_saturated_boundary_layer_has_no_steady_state():
    # A torque mismatch beyond J k1 cannot be held inside the speed layer.
    g = DscGains()
    torque = g.torque_nominal_nm - 1.2 * P.inertia_kg_m2 * g.k1_rad_s2
    with pytest.raises(ParameterError, match="no steady state"):
        linearize_controller("dsc", 40.0, torque, P, TS)


def test_compiled_pid_loop_equals_analytic_digital_pid(nominal_plant):
    # Two derivations of the same loop: finite differences of the compiled law, and
    # the digital PID's transfer function written out (pidtune.pid_controller).
    gains = PidGains(kp=0.5, ki=20.0, kd=2e-3, tf_s=5e-4)
    w = np.logspace(-1, math.log10(math.pi / TS) - 1e-6, 400)
    a = ct.frequency_response(loop_transfer(Pid(pid=gains)), w).complex
    b = ct.frequency_response(pid_loop(nominal_plant, gains), w).complex
    assert_allclose(a, b, rtol=1e-6)


def test_loops_are_discrete_siso_and_stable(loops):
    for name, lp in loops.items():
        assert lp.dt == pytest.approx(TS), name
        assert (lp.ninputs, lp.noutputs) == (1, 1)
        assert np.all(np.abs(ct.feedback(lp, 1).poles()) < 1), name


# ---------------------------------------------------------------------------
# Margins


def _dense_response(loop, w):
    """L(e^{jw dt}) by a linear solve per frequency (independent of margins.py)."""
    a, b, c, d = loop.A, loop.B[:, 0], loop.C[0], loop.D[0, 0]
    z = np.exp(1j * w * loop.dt) if loop.dt else 1j * w
    out = np.empty(w.size, dtype=complex)
    eye = np.eye(a.shape[0])
    for k in range(0, w.size, 2000):
        zz = z[k:k + 2000]
        rhs = np.broadcast_to(b[:, None], (zz.size, b.size, 1))
        x = np.linalg.solve(zz[:, None, None] * eye - a, rhs)[:, :, 0]
        out[k:k + 2000] = x @ c + d
    return out


def _brute_force(loop, w_min, w_max, n=200_000):
    """Margins from linear interpolation on a very dense grid."""
    w = np.logspace(math.log10(w_min), math.log10(w_max), n)
    resp = _dense_response(loop, w)
    lw = np.log(w)
    mag = 20 * np.log10(np.abs(resp))
    i = np.flatnonzero(np.diff(np.sign(mag)) != 0)
    wc = np.exp(lw[i] - mag[i] * (lw[i + 1] - lw[i]) / (mag[i + 1] - mag[i]))
    pm = 180.0 + np.degrees(np.angle(resp[i]))
    k = np.argmin(np.abs(pm))
    im = resp.imag
    j = np.flatnonzero((np.diff(np.sign(im)) != 0) & (resp.real[:-1] < 0))
    w180 = np.exp(lw[j] - im[j] * (lw[j + 1] - lw[j]) / (im[j + 1] - im[j]))
    gm = -mag[j]
    q = np.argmin(np.abs(gm))
    alpha = np.min(2 * np.abs(1 + resp) / np.abs(1 - resp))
    return {"wc": wc[k], "pm": pm[k], "w180": w180[q], "gm": gm[q], "alpha": alpha}


@pytest.mark.parametrize("name", LOOPS)
def test_margins_match_brute_force_sweep(loops, name):
    lp = loops[name]
    m = stability_margins(lp)
    ref = _brute_force(lp, 0.1, math.pi / TS * (1 - 1e-9))
    assert m.closed_loop_stable
    assert math.isfinite(m.gain_margin_db) and math.isfinite(m.phase_margin_deg)
    assert abs(m.gain_margin_db - ref["gm"]) < 0.1
    assert abs(m.phase_margin_deg - ref["pm"]) < 0.1
    assert m.crossover_rad_s == pytest.approx(ref["wc"], rel=5e-3)
    assert m.phase_crossover_rad_s == pytest.approx(ref["w180"], rel=5e-3)
    # The disk margin is evaluated on the (coarser) default grid: a minimum on a grid
    # is never below the dense one's, and close to it.
    assert ref["alpha"] - 1e-9 <= m.disk_margin.alpha <= ref["alpha"] * 1.005
    assert m.delay_margin_s == pytest.approx(math.radians(m.phase_margin_deg) / m.crossover_rad_s)


def _with_delay(loop, k):
    """loop * z^-k: a k-sample delay at the plant input."""
    if k == 0:
        return loop
    shift = ct.ss(np.eye(k, k, -1), np.eye(k, 1), np.eye(1, k, k - 1), [[0.0]], loop.dt)
    return ct.series(shift, loop)


@pytest.mark.parametrize("name", ["pid", "dsc", "kf-dsc"])
def test_delay_margin_in_whole_samples(loops, name):
    # The loop tolerates floor(DM/Ts) extra samples of delay and not one more.
    lp = loops[name]
    k = math.floor(stability_margins(lp).delay_margin_s / TS)

    def stable(loop):
        return np.max(np.abs(ct.feedback(loop, 1).poles())) < 1.0

    assert stable(_with_delay(lp, k))
    assert not stable(_with_delay(lp, k + 1))


def test_margins_of_a_textbook_loop():
    # L = 2/(s (s+1) (s+2)): phase crossover at sqrt(2) rad/s where |L| = 2/6, GM = 3.
    loop = ct.tf([2.0], [1.0, 3.0, 2.0, 0.0])
    m = stability_margins(loop)
    assert_allclose(m.phase_crossover_rad_s, math.sqrt(2.0), rtol=1e-9)
    assert_allclose(m.gain_margin_db, 20 * math.log10(3.0), rtol=1e-9)
    _, pm, _, _, wc, _ = ct.stability_margins(loop)
    assert_allclose(m.phase_margin_deg, pm, rtol=1e-9)
    assert_allclose(m.crossover_rad_s, wc, rtol=1e-9)
    # The same loop as a state space gives the same margins.
    m2 = stability_margins(ct.ss(loop))
    assert_allclose(m2.phase_margin_deg, m.phase_margin_deg, rtol=1e-9)


def test_margins_do_not_depend_on_representation(loops):
    # The scaled state-space loop and its transfer function agree (the slycot trap is a
    # badly scaled model turned into a 0/1 transfer function with infinite margins).
    lp = loops["pid"]
    a, b = stability_margins(lp), stability_margins(ct.tf(lp))
    assert_allclose([a.gain_margin_db, a.phase_margin_deg], [b.gain_margin_db, b.phase_margin_deg],
                    rtol=1e-6)


def test_margins_to_dict_is_json_ready(loops):
    d = stability_margins(loops["adaptive-dsc"]).to_dict()
    text = json.dumps(d, allow_nan=False)
    assert set(json.loads(text)) >= {"gain_margin_db", "phase_crossover_rad_s", "phase_margin_deg",
                                     "crossover_rad_s", "delay_margin_s", "disk_margin",
                                     "grid_rad_s"}
    assert stability_margins(ct.tf([0.1], [1.0, 1.0])).to_dict()["gain_margin_db"] is None


def test_margins_bad_input():
    with pytest.raises(ParameterError, match="SISO"):
        stability_margins(ct.ss(np.eye(2) * -1, np.eye(2), np.eye(2), np.zeros((2, 2))))
    with pytest.raises(ParameterError, match="Nyquist"):
        stability_margins(ct.tf([1.0], [1.0, -0.5], TS), omega_grid=np.logspace(0, 5, 50))
    with pytest.raises(ParameterError, match="increasing"):
        stability_margins(ct.tf([1.0], [1.0, 1.0]), omega_grid=[3.0, 1.0])
    with pytest.raises(ParameterError, match="StateSpace or TransferFunction"):
        stability_margins([1, 2, 3])


# ---------------------------------------------------------------------------
# PID tuning


def test_pidtune_matches_matlab_documented_example():
    # MATLAB pidtune: G = 1/(s+1)^3, PI, crossover 0.52 rad/s, 60 deg: Kp = 1.14, Ki = 0.454.
    g = ct.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    gains = tune_pid(g, form="PI", phase_margin_deg=60.0, crossover_rad_s=0.52)
    assert gains.kp == pytest.approx(1.14, rel=0.01)
    assert gains.ki == pytest.approx(0.454, rel=0.01)
    assert gains.kd == 0.0
    m = stability_margins(pid_loop(g, gains))
    assert_allclose([m.phase_margin_deg, m.crossover_rad_s], [60.0, 0.52], rtol=1e-9)


def test_automatic_crossover_maximizes_ki():
    # The documented rule, checked on its own terms: exact phase margin, >= 6 dB gain
    # margin, and no nearby crossover with a larger ki.
    g = ct.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    gains = tune_pid(g, form="PI")
    m = stability_margins(pid_loop(g, gains))
    assert_allclose(m.phase_margin_deg, 60.0, atol=1e-6)
    assert m.gain_margin_db >= 6.0
    for factor in (0.95, 1.05):
        other = tune_pid(g, form="PI", crossover_rad_s=m.crossover_rad_s * factor)
        assert other.ki < gains.ki
    # For this plant it lands beside MATLAB's own choice (0.52 rad/s).
    assert m.crossover_rad_s == pytest.approx(0.52, rel=0.02)


@pytest.mark.parametrize("discrete", [False, True])
def test_pid_form_hits_margin_with_documented_split(discrete):
    g = linearize(40.0, -0.7, P, sample_time_s=TS if discrete else None)
    wc = 300.0
    gains = tune_pid(g, form="PID", crossover_rad_s=wc)
    m = stability_margins(pid_loop(g, gains))
    assert_allclose([m.phase_margin_deg, m.crossover_rad_s], [60.0, wc], rtol=1e-8)
    assert_allclose(gains.tf_s, 1.0 / (10.0 * wc))
    assert_allclose(gains.ki, gains.kp**2 / (4.0 * gains.kd), rtol=1e-9)  # Ti = 4 Td


def test_servo_pid_defaults_are_the_tuned_gains(nominal_plant):
    gains = tune_pid(nominal_plant, form="PI", phase_margin_deg=60.0)
    d = PidGains()
    # Defaults are the tuned values rounded to 4 significant digits.
    assert gains.kp == pytest.approx(d.kp, rel=5e-4)
    assert gains.ki == pytest.approx(d.ki, rel=5e-4)
    assert d.kd == 0.0
    m = stability_margins(loop_transfer("pid"))
    assert m.phase_margin_deg == pytest.approx(60.0, abs=0.1)
    assert m.gain_margin_db >= 6.0


def test_pidtune_bad_input(nominal_plant):
    g = ct.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    for pm in (0.0, 90.0, 120.0, float("nan")):
        with pytest.raises(ParameterError, match="phase_margin_deg"):
            tune_pid(g, phase_margin_deg=pm)
    with pytest.raises(ParameterError, match="not proper"):
        tune_pid(ct.tf([1.0, 1.0, 1.0], [1.0, 1.0]))
    with pytest.raises(ParameterError, match="form"):
        tune_pid(g, form="PD")
    with pytest.raises(ParameterError, match="negative gain"):
        tune_pid(g, crossover_rad_s=5.0)  # plant phase -237 deg: past the PI's reach
    with pytest.raises(ParameterError, match="crossover_rad_s"):
        tune_pid(nominal_plant, crossover_rad_s=1e6)  # above Nyquist
    with pytest.raises(ParameterError, match="SISO"):
        tune_pid(ct.ss(-np.eye(2), np.eye(2), np.eye(2), np.zeros((2, 2))))


def test_pidtune_rejects_an_unstable_design():
    # A lightly damped resonance above the crossover: the design meets the margin at
    # 1 rad/s but |L| > 1 at -180 deg near 10 rad/s, so the closed loop is unstable.
    g = ct.tf([1.0], [1.0, 1.0]) * ct.tf([100.0], [1.0, 0.2, 100.0])
    with pytest.raises(ParameterError, match="unstable"):
        tune_pid(g, crossover_rad_s=1.0)


# ---------------------------------------------------------------------------
# Against the nonlinear simulation


def _small_step(controller, step, window_s=0.5):
    base = dataclasses.replace(SCENARIOS["constant"], name="base", duration_s=1.0 + window_s)
    stepped = dataclasses.replace(base, name="step",
                                  reference_steps=((0.0, 40.0), (1.0, 40.0 + step)))
    k0 = 10_000
    nl = (simulate(stepped, controller)["omega_rad_s"] - simulate(base, controller)["omega_rad_s"])
    nl = nl[k0:] / step
    cl = closed_loop_reference(controller, 40.0, -0.7, P, TS)
    _, y = ct.step_response(cl, T=np.arange(nl.size) * TS)
    return nl, np.squeeze(np.asarray(y))


def _overshoot_and_settling(y):
    out = np.flatnonzero(np.abs(y - 1.0) > 0.02)
    return (np.max(y) - 1.0) * 100.0, (out[-1] + 1) * TS


@pytest.mark.parametrize(("name", "step"), [("pid", 0.5), ("dsc", 0.02), ("adaptive-dsc", 0.02),
                                            ("kf-dsc", 0.02)])
def test_small_step_matches_linear_closed_loop(name, step):
    # DSC steps are small enough to stay inside the boundary layers (x2 peaks at about
    # 1.3e6 Pa per rad/s of step, phi_2 = 1e5 Pa).
    nl, lin = _small_step(name, step)
    assert np.max(np.abs(nl - lin)) < 0.01  # 1 % of the step
    os_nl, ts_nl = _overshoot_and_settling(nl)
    os_lin, ts_lin = _overshoot_and_settling(lin)
    assert os_nl == pytest.approx(os_lin, rel=0.03)
    assert ts_nl == pytest.approx(ts_lin, rel=0.03)


def test_tuned_pid_tracks_the_paper_cases():
    for case in SCENARIOS:
        m = compute_metrics(simulate(case, "pid"))
        assert m.status == "ok"
        assert abs(m.final_error_pct) < 0.5, case


# ---------------------------------------------------------------------------
# CLI


def test_cli_margins_and_tune_pid(capsys):
    assert main(["margins", "--controller", "pid", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["controller"] == "pid"
    assert obj["margins"]["phase_margin_deg"] == pytest.approx(60.0, abs=0.1)
    assert main(["tune-pid", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["kp"] == pytest.approx(PidGains().kp, rel=5e-4)
    assert obj["margins"]["phase_margin_deg"] == pytest.approx(60.0, abs=1e-6)
    assert main(["tune-pid", "--crossover", "50"]) == 0
    assert "kp =" in capsys.readouterr().out
    # A given crossover is met exactly, with the target phase margin there.
    assert main(["tune-pid", "--crossover", "50", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["margins"]["crossover_rad_s"] == pytest.approx(50.0, rel=1e-9)
    assert obj["margins"]["phase_margin_deg"] == pytest.approx(60.0, abs=1e-6)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["margins", "--torque", "-30"], "supply pressure"),
     (["tune-pid", "--phase-margin", "95"], "phase_margin_deg"),
     (["tune-pid", "--crossover", "5000"], "negative gain"),
     (["margins", "--speed", "2000"], "u_max")],
)
def test_cli_bad_input_is_one_line(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert err.count("\n") == 1


# ---------------------------------------------------------------------------
# Report data


def test_margins_data_covers_every_point_and_plots_deterministically(tmp_path):
    # The committed reports/data/margins.json is what the margins study computes from the
    # linear-analysis runs, byte for byte and in a separate process (the pipeline test of
    # tests/test_report.py checks it); here its shape, and the figures the report draws.
    from ehvs_analysis.io.json_safe import from_json
    from ehvs_analysis.report.figures import save_png
    from ehvs_analysis.report.studies import Page, margins, margins_section

    path = Path(__file__).parents[1] / "reports" / "data" / "margins.json"
    data = from_json(margins.MarginsStudy, json.loads(path.read_text()))
    rows = data.operating_points.rows
    assert len(rows) == len(LOOPS) * 5 * 3
    assert all(r.closed_loop_stable for r in rows)
    assert len(data.frequency_response.omega_rad_s) == margins.BODE_POINTS
    page = Page(runs_dir=tmp_path, data_dir=tmp_path, out_dir=tmp_path, products={})
    section = margins.STUDY.section(data, page)
    assert "figures/bode.png" in section
    for name in ("bode.png", "nyquist.png", "margin-map.png"):
        png = (tmp_path / "figures" / name).read_bytes()
        assert png.startswith(b"\x89PNG")
        assert b"Software" not in png and b"tIME" not in png
    first = (tmp_path / "figures" / "bode.png").read_bytes()
    save_png(margins_section.plot_bode(data), tmp_path / "bode.png")
    assert (tmp_path / "bode.png").read_bytes() == first


def test_zoh_and_step_response_agree_with_independent_computations():
    """The library calls (python-control's sample_system and step_response, filterpy's
    Van Loan) give the numbers of independent formulas: scipy's cont2discrete, the
    discrete recursion, and the closed-form Van Loan integral of a double integrator."""
    from ehvs_analysis.analysis.linearization import _zoh
    from ehvs_analysis.estimation.filters import _van_loan_q
    from ehvs_analysis.report.studies.margins_data import _discrete_step

    plant = linearize(40.0, -0.7)
    d = _zoh(plant, 1e-4, "p")
    a, b, *_ = cont2discrete((plant.A, plant.B, plant.C, plant.D), 1e-4, method="zoh")
    assert_allclose(d.A, a, rtol=0, atol=1e-13)
    assert_allclose(d.B, b, rtol=1e-12, atol=0)
    y = _discrete_step(d, 50)
    x, ref = np.zeros(3), np.empty(50)
    for k in range(50):
        ref[k] = (d.C @ x + d.D[:, 0])[0]
        x = d.A @ x + d.B[:, 0]
    assert_allclose(y, ref, rtol=1e-12, atol=1e-15)
    # Double integrator with white noise q on the acceleration: Q = q [[h^3/3, h^2/2], [h^2/2, h]].
    h, q = 0.01, 2.0
    qd = _van_loan_q(np.array([[0.0, 1.0], [0.0, 0.0]]), np.diag([0.0, q]), h)
    assert_allclose(qd, q * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]]), rtol=1e-12)

# --- Margins of loops that are unstable in closed loop: negative gain and phase margins. ---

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
