"""Margins at every break point, the multi-loop disk margin, the w = 0 phase crossing,
pidtune's best design out of reach, and the DSC's sample-rate limit.

Reference numbers: python-control (its own stability_margins and interconnect on the
same linearized parts, its margin_test.py examples, its documented MIMO disk-margin
example), an independent small-signal model of the sampled loop (issue 11: speed
sensor PM 23 deg at 643 rad/s, GM 10.7 dB, alpha 0.39; pressure sensor GM -5.6 dB,
alpha 0.50), MATLAB's pidtune (PI on 1/(s+1)^3 at 1 rad/s: Kp 2.83, Ki 0.0495, PM
44.0 deg), closed forms (20 log10 of a static gain; the observer factor's root).
"""

import json
import math
import warnings

import control as ct
import numpy as np
import pytest

from ehvs_analysis import ParameterError, PidGains, PlantParams
from ehvs_analysis.analysis.break_points import (
    break_point_loop,
    break_point_margins,
    multiloop_disk_margin,
    sensor_loop,
)
from ehvs_analysis.analysis.linearization import linearize, linearize_controller
from ehvs_analysis.analysis.margins import default_grid, loop_response, stability_margins
from ehvs_analysis.analysis.pidtune import PhaseMarginNotMetWarning, pid_loop, tune_pid
from ehvs_analysis.analysis.rate_limit import (
    RETUNED_PHI3_M2,
    linear_rate_limit_hz,
    observer_factor,
    with_phi3,
)
from ehvs_analysis.cli import main

TS = 1e-4
s = ct.tf("s")


@pytest.fixture(scope="module")
def dsc_points():
    return break_point_margins("dsc")


# ---------------------------------------------------------------------------
# stability_margins: the phase crossing at w = 0


def test_unstable_first_order_loop_has_a_lower_gain_margin():
    # L = 2/(s - 1): L(0) = -2, so a gain of 1/2 destabilizes: 20 log10(1/2) = -6.02 dB.
    loop = ct.tf([2.0], [1.0, -1.0])
    m = stability_margins(loop)
    assert m.closed_loop_stable
    assert m.gain_margin_db == pytest.approx(20 * math.log10(0.5), abs=1e-9)
    assert m.phase_crossover_rad_s == 0.0
    gm, pm, _, _, wc, _ = ct.stability_margins(loop)
    assert 20 * math.log10(gm) == pytest.approx(m.gain_margin_db, abs=1e-9)
    assert (m.phase_margin_deg, m.crossover_rad_s) == pytest.approx((pm, wc), rel=1e-9)
    # Its zero-order-hold discretization has the same static gain: the same -6.02 dB.
    md = stability_margins(ct.c2d(loop, 0.1))
    assert md.gain_margin_db == pytest.approx(20 * math.log10(0.5), abs=1e-9)
    assert md.phase_crossover_rad_s == 0.0


def test_every_crossing_of_python_controls_example21():
    # margin_test.py, example21 at K = 1: GM 0.01 (-40 dB) at w = 0; returnall lists
    # five phase crossings and one gain crossover.
    sys = (0.002 * (s + 0.02) * (s + 0.05) * (s + 5) * (s + 10)
           / ((s - 0.0005) * (s + 0.0001) * (s + 0.01) * (s + 0.2) * (s + 1) * (s + 100) ** 2))
    gm, pm, _, wpc, wc, _ = ct.stability_margins(sys, returnall=True)
    np.testing.assert_allclose(wpc, [0, 0.0243, 0.4385, 6.8640, 84.9323], rtol=2e-3)  # the file's
    for loop in (sys, ct.ss(sys)):
        m = stability_margins(loop)
        assert m.gain_margin_db == pytest.approx(-40.0, abs=1e-6)
        assert m.phase_crossover_rad_s == 0.0
        np.testing.assert_allclose(m.phase_crossovers_rad_s, wpc, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(10 ** (np.array(m.gain_margins_db) / 20), gm, rtol=1e-6)
        np.testing.assert_allclose(m.phase_margins_deg, pm, rtol=1e-6)
        np.testing.assert_allclose(m.crossovers_rad_s, wc, rtol=1e-6)


def test_an_integrator_is_no_phase_crossing_at_zero():
    m = stability_margins(ct.tf([2.0], [1.0, 3.0, 2.0, 0.0]))
    assert m.phase_crossovers_rad_s == pytest.approx((math.sqrt(2.0),))
    pid = stability_margins(break_point_loop("pid"))
    assert len(pid.phase_crossovers_rad_s) == 1 and pid.phase_crossovers_rad_s[0] > 0


# ---------------------------------------------------------------------------
# tune_pid out of reach


def test_pidtune_returns_matlabs_best_design_with_a_warning():
    g = ct.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    with pytest.warns(PhaseMarginNotMetWarning, match=r"phase margin 44 deg"):
        gains = tune_pid(g, form="PI", crossover_rad_s=1.0)
    assert gains.kp == pytest.approx(2.83, abs=0.005)
    assert gains.ki == pytest.approx(0.0495, rel=0.005)  # ours 0.04936: 0.3 % below the published 3 digits
    _, pm, _, _, wc, _ = ct.stability_margins(ct.tf([gains.kp, gains.ki], [1.0, 0.0]) * g)
    assert pm == pytest.approx(44.0, abs=0.05)
    assert wc == pytest.approx(1.0, rel=1e-6)


def test_cli_tune_pid_prints_the_warning_and_exits_0(capsys):
    assert main(["tune-pid", "--crossover", "300", "--json"]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith("warning: a 60 deg phase margin is out of a PI's reach")
    assert cap.err.count("\n") == 1
    out = json.loads(cap.out)
    # python-control's margins of the returned design: the one the warning names.
    plant = linearize(40.0, -0.7, sample_time_s=TS)
    loop = pid_loop(plant, PidGains(kp=out["kp"], ki=out["ki"], kd=0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # python-control's "falling back to frd"
        _, pm, _, _, wc, _ = ct.stability_margins(ct.tf(loop))
    reached = float(cap.err.split("phase margin ")[2].split(" deg")[0])
    assert pm == pytest.approx(reached, abs=5e-3)
    assert wc == pytest.approx(300.0, rel=1e-6)
    assert out["margins"]["phase_margin_deg"] == pytest.approx(pm, abs=1e-6)


def test_pidtune_still_refuses_what_no_positive_gain_reaches():
    g = ct.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    with pytest.raises(ParameterError, match="negative gain"):
        tune_pid(g, crossover_rad_s=5.0)  # plant phase -237 deg: no positive margin at all


# ---------------------------------------------------------------------------
# Break points


def test_sensor_loop_equals_python_control_interconnect():
    # The omega-sensor loop built by python-control from the same linearized parts.
    lin = linearize_controller("dsc")
    plant = linearize(40.0, -0.7, outputs="measured", sample_time_s=TS)
    ref = ct.interconnect(
        [plant, lin.system],
        connections=[["plant.u_v", "dsc.u_cmd_v"], ["dsc.u_applied_v", "dsc.u_cmd_v"],
                     ["dsc.p_meas_mpa", "plant.p_load_mpa"]],
        inplist=["dsc.omega_meas_rad_s"], outlist=["-plant.omega_rad_s"], check_unused=False)
    w = np.array([10.0, 300.0, 643.0, 3000.0, 20000.0])
    z = np.exp(1j * w * TS)
    expected = np.array([complex(np.squeeze(ref(zk))) for zk in z])
    np.testing.assert_allclose(loop_response(break_point_loop("dsc", "omega-sensor"), w),
                               expected, rtol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # python-control's "falling back to frd"
        gm, pm, _, _, wc, _ = ct.stability_margins(ct.ss(ref.A, ref.B, ref.C, ref.D, TS))
    m = stability_margins(break_point_loop("dsc", "omega-sensor"))
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.01)
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.01)
    assert m.crossover_rad_s == pytest.approx(wc, rel=1e-4)


def test_dsc_margins_at_each_sensor_match_the_independent_model(dsc_points):
    bp = dsc_points.margins
    pi = bp["plant-input"]
    assert (pi.phase_margin_deg, pi.gain_margin_db, pi.disk_margin.alpha) == pytest.approx(
        (60.25, 23.19, 0.727), abs=0.01)
    om = bp["omega-sensor"]
    assert om.phase_margin_deg == pytest.approx(23.0, abs=0.5)
    assert om.crossover_rad_s == pytest.approx(643.0, rel=0.005)
    assert om.gain_margin_db == pytest.approx(10.7, abs=0.1)
    assert om.disk_margin.alpha == pytest.approx(0.39, abs=0.005)
    pr = bp["pressure-sensor"]
    assert pr.closed_loop_stable
    assert pr.gain_margin_db == pytest.approx(-5.6, abs=0.1)  # a loss of 5.6 dB destabilizes
    assert pr.disk_margin.alpha == pytest.approx(0.50, abs=0.01)
    assert dsc_points.open_loop_unstable_poles["pressure-sensor"] > 0  # conditionally stable
    assert dsc_points.worst == "omega-sensor"


def test_pid_has_one_sensor_and_the_same_loop_there():
    r = break_point_margins("pid")
    assert tuple(r.margins) == ("plant-input", "omega-sensor")
    assert r.multiloop is None
    a, b = r.margins["plant-input"], r.margins["omega-sensor"]
    assert b.phase_margin_deg == pytest.approx(60.0, abs=0.1)
    assert b.phase_margin_deg == pytest.approx(a.phase_margin_deg, abs=1e-6)
    with pytest.raises(ParameterError, match="does not read the pressure"):
        break_point_loop("pid", "pressure-sensor")
    with pytest.raises(ParameterError, match="break_point"):
        break_point_loop("dsc", "valve")


def test_every_break_point_has_the_same_return_difference():
    # det(I + L_sensors) = 1 + L_input (Sylvester) and, with the pressure sensor closed,
    # 1 + L_omega = det(I + L_sensors)/(1 + L_pp): three constructions, one loop.
    w = np.array([5.0, 200.0, 700.0, 5000.0])
    z = np.exp(1j * w * TS)
    mimo = sensor_loop("dsc")
    d = np.array([np.linalg.det(np.eye(2) + mimo(zk)) for zk in z])
    lpp = np.array([mimo(zk)[1, 1] for zk in z])
    np.testing.assert_allclose(1 + loop_response(break_point_loop("dsc"), w), d, rtol=1e-8)
    np.testing.assert_allclose(1 + loop_response(break_point_loop("dsc", "omega-sensor"), w),
                               d / (1 + lpp), rtol=1e-8)


# ---------------------------------------------------------------------------
# Multi-loop disk margin


def test_multiloop_disk_margin_of_python_controls_mimo_example():
    # python-control's documented example (margin_test.py): alpha 0.3754, 3.3 dB, 21.26 deg.
    plant = ct.ss([[0, 10], [-10, 0]], np.eye(2), [[1, 10], [-10, 1]], 0)
    k = ct.ss([], [], [], [[1, -2], [0, 1]])
    m = multiloop_disk_margin(plant * k, np.logspace(-3, 3, 1000))
    assert m.alpha == pytest.approx(0.3754, rel=0.005)
    assert m.gain_margin_db == pytest.approx(3.3, abs=0.05)
    assert m.phase_margin_deg == pytest.approx(21.26, abs=0.15)
    assert m.alpha_singular_value_bound < m.alpha


def test_multiloop_disk_margin_is_mu_and_a_perturbation_of_that_size_destabilizes(dsc_points):
    ml = dsc_points.multiloop
    assert ml.loops == ("omega-sensor", "pressure-sensor")
    # Conservative bound below, and the joint margin below every one-loop margin.
    assert ml.alpha_singular_value_bound <= ml.alpha
    assert ml.alpha < min(m.disk_margin.alpha for m in dsc_points.margins.values())
    mimo = sensor_loop("dsc")
    wk = ml.frequency_rad_s
    lz = mimo(np.exp(1j * wk * TS))
    mm = np.linalg.inv(np.eye(2) + lz) - 0.5 * np.eye(2)
    # mu lower bound by brute force over the relative phase: max rho(M diag(1, e^{j th})).
    th = np.linspace(0.0, 2 * math.pi, 20001)
    rho = [np.max(np.abs(np.linalg.eigvals(mm @ np.diag([1.0, np.exp(1j * t)])))) for t in th]
    k = int(np.argmax(rho))
    assert 1.0 / rho[k] == pytest.approx(ml.alpha, rel=1e-6)
    # The perturbation that attains it: delta = -x_i/(y_i) scaled so |delta_i| = alpha.
    q = np.diag([1.0, np.exp(1j * th[k])])
    vals = np.linalg.eigvals(mm @ q)
    lam = vals[np.argmax(np.abs(vals))]
    delta = np.diag(q) / lam  # det(I - M Delta) = 0 with Delta = Q/lambda
    assert np.abs(delta) == pytest.approx([ml.alpha, ml.alpha], rel=1e-6)
    f = np.diag((1 + delta / 2) / (1 - delta / 2))
    # det(I - M Delta) = 0 <=> det(I + L F) = 0: a closed-loop pole on the unit circle.
    assert abs(np.linalg.det(np.eye(2) + lz @ f)) < 1e-6 * abs(np.linalg.det(np.eye(2) + lz))


# ---------------------------------------------------------------------------
# Sample rate


def test_rate_limit_is_the_observer_ratio():
    a7 = PlantParams().a["a7"]
    k3, phi3 = 2e-3, 2e-7
    closed = -a7 / math.log(1 - 2 * a7 * phi3 / k3)
    assert closed == pytest.approx(4481.4, rel=1e-4)
    assert linear_rate_limit_hz("dsc") == pytest.approx(closed, rel=0.005)
    assert observer_factor("dsc", 1 / 5000) == pytest.approx(-0.81, abs=0.005)
    assert observer_factor("dsc", 1 / 2000) == pytest.approx(-2.93, abs=0.005)
    retuned = with_phi3("dsc", RETUNED_PHI3_M2)
    assert observer_factor(retuned, 1 / 2000) > -1.0
    assert linear_rate_limit_hz(retuned, low_hz=200.0) < 2000.0


def test_cli_margins_json_has_every_break_point(capsys):
    assert main(["margins", "--json"]) == 0
    objs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    by = {o["controller"]: o for o in objs}
    assert set(by["pid"]["break_points"]) == {"plant-input", "omega-sensor"}
    for name in ("dsc", "adaptive-dsc", "kf-dsc"):
        o = by[name]
        assert set(o["break_points"]) == {"plant-input", "omega-sensor", "pressure-sensor"}
        assert o["margins"] == {k: v for k, v in o["break_points"]["plant-input"].items()
                                if k != "open_loop_unstable_poles"}
        for m in o["break_points"].values():
            assert {"gain_margin_db", "phase_margin_deg", "delay_margin_s", "crossover_rad_s",
                    "disk_margin", "gain_margins_db", "phase_margins_deg"} <= set(m)
            assert "alpha" in m["disk_margin"]
        assert o["worst_break_point"] == "omega-sensor"
        assert 0 < o["multiloop_disk_margin"]["alpha"] < 0.3
        assert "conservative" in o["multiloop_disk_margin"]["singular_value_bound"]


def test_default_grid_is_shared(dsc_points):
    g = default_grid(break_point_loop("dsc"))
    assert all(m.grid_rad_s == g for m in dsc_points.margins.values())
