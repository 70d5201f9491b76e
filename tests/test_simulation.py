"""The closed loop: accuracy against LSODA and Radau, the paper's cases, noise, saturation, divergence."""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose
from reference_loop import METHODS, reference_run

from ehvs_analysis import (
    SCENARIOS,
    AdaptationGains,
    AdaptiveDsc,
    Dsc,
    DscGains,
    ParameterError,
    Pid,
    PidGains,
    PlantParams,
    SimSettings,
    simulate,
)
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.errors import DivergenceError
from ehvs_analysis.model.plant import equilibrium
from ehvs_analysis.run import CHANNELS, SPEED_ERROR_BUDGET_RAD_S

PAPER = ("pid", "dsc", "adaptive-dsc")


@pytest.fixture(scope="module")
def paper_runs():
    return {(s, c): simulate(s, c) for s in SCENARIOS for c in (*PAPER, "kf-dsc")}


FINE = SimSettings(max_substep_s=1e-5)
"""Ten RK4 steps per sample: the sensitivity check (a plant coefficient off by 1e-5 relative
already fails 1e-6), since the default step's budget alone is loose enough to hide it."""


def _reference_errors(run, until_s=None, method="LSODA"):
    """Max |omega - omega_ref| of ``run`` (default step) and of the same run at `FINE`, the
    reference integrated by ``method``; the reference itself is returned last."""
    omega_ref = reference_run(run, until_s, method)
    fine = simulate(config=dataclasses.replace(run.config, settings=FINE))
    n = len(omega_ref)
    return (np.max(np.abs(omega_ref - run["omega_rad_s"][:n])),
            np.max(np.abs(omega_ref - fine["omega_rad_s"][:n])), omega_ref)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("scenario", "controller"),
    [("reference-change", "pid"), ("constant", "adaptive-dsc"), ("torque-step", "kf-dsc"),
     ("torque-step", "dsc")],
)
def test_rk4_matches_the_reference_on_paper_cases(paper_runs, scenario, controller):
    # The default step (one 100 us RK4 step per 10 kHz sample) is chosen by the budget
    # SPEED_ERROR_BUDGET_RAD_S = 1e-4 rad/s on every paper case and controller. Measured
    # over all 12: at most 2.4e-5 (reference-change, PID: the worst, tested here), 1.1e-5
    # (adaptive DSC), 5.5e-6 (kf-dsc), 3.1e-6 (DSC). At 10 us: at most 1.9e-7. Four whole
    # cases (one of 3 s), each controller once, against the compiled LSODA reference (about
    # 10 s in all; Radau would take 2 min): the windows below check LSODA against Radau.
    default, fine, _ = _reference_errors(paper_runs[(scenario, controller)])
    assert default <= SPEED_ERROR_BUDGET_RAD_S
    assert fine <= 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_rk4_matches_the_reference_short_window(paper_runs, method):
    # First 0.15 s (the start-up transient), against both references.
    default, fine, _ = _reference_errors(paper_runs[("constant", "adaptive-dsc")], 0.15, method)
    assert default <= SPEED_ERROR_BUDGET_RAD_S
    assert fine <= 1e-6


@pytest.mark.parametrize("controller", ["adaptive-dsc", "pid"])
def test_rk4_matches_radau_and_lsoda_across_steps(controller):
    # With a reference step and a torque step inside the window, so that the loop's step
    # timing (which sample a change takes effect in) is checked too: the reference loop
    # evaluates the profiles itself. A step one sample late is 0.02 rad/s. The two
    # references agree to 1e-7 rad/s (measured 2e-8), a tenth of the tightest check above.
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.12,
                             reference_steps=((0.0, 40.0), (0.08, 45.0)),
                             torque_steps=((0.0, -0.7), (0.05, -1.4)))
    run = simulate(sc, controller)
    refs = []
    for method in METHODS:
        default, fine, omega_ref = _reference_errors(run, method=method)
        assert default <= SPEED_ERROR_BUDGET_RAD_S
        assert fine <= 1e-6
        refs.append(omega_ref)
    assert np.max(np.abs(refs[0] - refs[1])) <= 1e-7


def test_channels_are_float64_at_controller_rate(paper_runs):
    run = paper_runs[("reference-change", "adaptive-dsc")]
    assert set(run) == set(CHANNELS)
    assert len(run) == 30001
    for name in CHANNELS:
        assert run[name].dtype == np.float64 and run[name].shape == (30001,)
    assert_allclose(np.diff(run["t_s"]), 1e-4, rtol=1e-9)
    assert run["omega_ref_rad_s"][10000] == pytest.approx(60.0)
    assert run["omega_ref_rad_s"][9999] == pytest.approx(40.0)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", [*PAPER, "kf-dsc"])
def test_every_controller_tracks_every_case(paper_runs, scenario, controller):
    # Issue 2 must-show: final error < 0.5 % of the reference, no saturation needed.
    run = paper_runs[(scenario, controller)]
    m = compute_metrics(run)
    assert run.status == "ok"
    assert m.final_error_pct < 0.5
    assert run.counters["saturated_samples"] == 0


def test_dsc_keeps_boundary_layer_error_after_unknown_torque_step(paper_runs):
    # Inside the layer the speed loop is k1/phi_1 x1 = dT/J: the error is phi_1 dT / (J k1).
    for phi in (0.6, 2.0):  # the default and the first prototype's (docs/model.md) width
        g = DscGains(phi_1_rad_s=phi)
        run = simulate("torque-step", Dsc(dsc=g))
        seg = compute_metrics(run).segments[-1]
        expected = phi * 0.7 / (3.4e-3 * g.k1_rad_s2)
        # 3 %: a1 = B/J adds a 0.0004 % slope and the pressure layer a small x2 offset.
        assert seg.steady_state_error_rad_s == pytest.approx(expected, rel=0.03)


def test_adaptive_law_learns_torque_and_removes_error(paper_runs):
    run = paper_runs[("torque-step", "adaptive-dsc")]
    assert run["torque_hat_nm"][-1] == pytest.approx(-1.4, abs=0.01)
    seg = compute_metrics(run).segments[-1]
    assert abs(seg.steady_state_error_rad_s) < 0.01


def test_adaptive_no_worse_than_dsc_on_constant(paper_runs):
    m_a = compute_metrics(paper_runs[("constant", "adaptive-dsc")]).segments[0]
    m_d = compute_metrics(paper_runs[("constant", "dsc")]).segments[0]
    # The gate holds That at its initial value while |x1| >= 1 rad/s, i.e. for nearly all
    # of the start-up; what it adapts in the last 1 rad/s moves the response by little:
    # measured 2.148 against 2.126 % overshoot and 0.0563 against 0.0562 s.
    assert m_a.overshoot_pct == pytest.approx(m_d.overshoot_pct, abs=0.05)
    assert m_a.settling_time_s == pytest.approx(m_d.settling_time_s, abs=2e-4)


def test_ungated_paper_law_winds_up_at_start():
    # Regression guard for the remedy: adapting on every error winds the estimate up.
    ungated = AdaptiveDsc(adaptive=AdaptationGains(gate_rad_s=float("inf")))
    m = compute_metrics(simulate("constant", ungated)).segments[0]
    gated = compute_metrics(simulate("constant", "adaptive-dsc")).segments[0]
    assert m.overshoot_pct > 10.0 * max(gated.overshoot_pct, 0.1)


def test_projection_bounds_the_estimate():
    c = AdaptiveDsc(adaptive=AdaptationGains(gate_rad_s=float("inf"), torque_min_nm=-1.0,
                                             torque_max_nm=0.0))
    run = simulate("torque-step", c)
    assert run["torque_hat_nm"].min() >= -1.0 - 1e-12
    assert run["torque_hat_nm"].max() <= 1e-12


def test_torque_hat_channel_per_controller(paper_runs):
    assert np.all(np.isnan(paper_runs[("constant", "pid")]["torque_hat_nm"]))
    assert np.all(paper_runs[("torque-step", "dsc")]["torque_hat_nm"] == -0.7)
    assert np.all(np.isnan(paper_runs[("constant", "pid")]["lyapunov_v"]))


def test_steady_state_matches_equilibrium(paper_runs):
    run = paper_runs[("constant", "adaptive-dsc")]
    eq = equilibrium(40.0, -0.7)
    assert_allclose(run["p_load_pa"][-1], eq.p_load_pa, rtol=1e-4)
    assert_allclose(run["valve_area_m2"][-1], eq.valve_area_m2, rtol=1e-4)
    assert_allclose(run["u_v"][-1], eq.u_v, rtol=1e-4)


def test_valve_observer_reconstructs_true_area(paper_runs):
    # Exact ZOH discretization of the same linear valve against RK4's: at the default
    # step (h/tau_sv = 0.1) they differ by RK4's truncation, (h/tau)^5/120 = 8e-8 of a
    # change per step over about tau/h steps (measured 4.5e-7 of the peak area); at ten
    # steps per sample by round-off only.
    run = paper_runs[("reference-change", "dsc")]
    peak = np.max(np.abs(run["valve_area_m2"]))
    assert_allclose(run["valve_area_hat_m2"], run["valve_area_m2"], rtol=0, atol=1e-6 * peak)
    fine = simulate(config=dataclasses.replace(run.config, settings=FINE))
    assert_allclose(fine["valve_area_hat_m2"], fine["valve_area_m2"], rtol=0, atol=1e-13)


def test_noise_is_seeded_and_has_the_stated_std():
    sc = dataclasses.replace(SCENARIOS["constant"], omega_noise_std_rad_s=0.1,
                             pressure_noise_std_pa=5e4, seed=7)
    a, b = simulate(sc, "pid"), simulate(sc, "pid")
    assert a.data_hash() == b.data_hash()
    c = simulate(dataclasses.replace(sc, seed=8), "pid")
    assert a.data_hash() != c.data_hash()
    nw = a["omega_meas_rad_s"] - a["omega_rad_s"]
    npr = a["p_load_meas_pa"] - a["p_load_pa"]
    # 20001 samples: the sample std is within 3 % of the true one with overwhelming probability.
    assert np.std(nw) == pytest.approx(0.1, rel=0.03)
    assert np.std(npr) == pytest.approx(5e4, rel=0.03)


def test_saturation_and_held_value():
    # A PID with a huge gain saturates during start-up; u_v is u_cmd clipped to +-u_max.
    run = simulate("constant", Pid(pid=PidGains(kp=5.0, ki=0.0)))
    assert np.max(np.abs(run["u_v"])) <= 10.0
    assert np.max(np.abs(run["u_cmd_v"])) > 10.0
    assert_allclose(run["u_v"], np.clip(run["u_cmd_v"], -10, 10), rtol=0, atol=0)
    assert run.counters["saturated_samples"] == int(np.sum(np.abs(run["u_cmd_v"]) > 10.0))


def test_sign_switching_chatters_and_boundary_layer_does_not():
    sign = compute_metrics(simulate("constant", Dsc(dsc=DscGains(switching="sign"))))
    sat = compute_metrics(simulate("constant", "dsc"))
    tanh = compute_metrics(simulate("constant", Dsc(dsc=DscGains(switching="tanh"))))
    assert sign.u_total_variation_v > 1000.0 * sat.u_total_variation_v
    assert tanh.u_total_variation_v < 10.0 * sat.u_total_variation_v


def test_divergence_is_reported_with_time():
    # RK4 with h * a7 = 10 > 2.785 is unstable: the run must stop and say when.
    run = simulate("constant", "dsc", settings=SimSettings(sample_time_s=1e-2, max_substep_s=1e-2))
    assert run.status == "failed"
    assert "t = " in run.failure
    assert len(run) < 201
    assert np.all(np.isfinite(run["omega_rad_s"]))
    with pytest.raises(DivergenceError, match="t = "):
        run.check()


def test_controller_model_mismatch_is_used():
    wrong = PlantParams(supply_pressure_pa=12e6)  # 20 % off; 40 % saturates the x2 layer
    run = simulate("torque-step", AdaptiveDsc(model=wrong))
    assert run.status == "ok"
    assert compute_metrics(run).final_error_pct < 0.5


def test_deterministic(paper_runs):
    assert simulate("torque-step", "adaptive-dsc").data_hash() == paper_runs[
        ("torque-step", "adaptive-dsc")].data_hash()


_HASH_SCRIPT = """
from ehvs_analysis import simulate
for c in ("pid", "dsc", "adaptive-dsc", "kf-dsc"):
    print(c, simulate("torque-step", c).data_hash())
print("constant-dsc", simulate("constant", "dsc").data_hash())
"""


def _index_entries(index) -> tuple[object, list[str]]:
    """A numba cache index's source stamp (what numba computed from its source file when it
    wrote the index) and, for each of its compiled versions, the CPU it was compiled for."""
    import pickle

    with open(index, "rb") as f:
        pickle.load(f)  # numba's version
        stamp, overloads = pickle.loads(f.read())
    return stamp, [key[1][1] for key in overloads]  # key: (signature, (triple, cpu, features), ...)


@pytest.mark.slow(cost_s=65)  # every loop compiled afresh, for a generic CPU: it runs first
def test_bits_do_not_depend_on_the_cpu_target_and_an_edit_recompiles_the_loop(paper_runs,
                                                                              tmp_path):
    """Two properties of the compiled loops, checked on one fresh compilation (the costly
    part; one instead of two):

    - The committed report is rebuilt on other machines: the compiled loop must give the
      same bits whatever CPU numba compiles it for (no fast-math: FMA contraction and
      reassociation made AVX-512 and generic x86-64 builds differ in the last bits).
    - An edit of the kernels (as an upgrade brings) must not leave a stale simulation loop
      in the cache: the loop's index is rewritten on the next run, without the entry
      compiled before the edit.

    In a copy of the package that starts with the package's own numba cache, where there is
    one (the first run then loads the loop ``simulate('constant', 'dsc')`` runs, as an
    installed package does, else it compiles it): a first run on this CPU, an edit of
    ``_kernels.py``, then the four laws and that loop again with numba compiling for a
    generic x86-64 CPU (every entry of the cache is stale after the edit; none is for that
    CPU anyway)."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import ehvs_analysis
    from ehvs_analysis import _kernels

    src = tmp_path / "ehvs_analysis"
    shutil.copytree(os.path.dirname(ehvs_analysis.__file__), src,  # keeps the mtimes
                    ignore=shutil.ignore_patterns("__pycache__"))
    (src / "__pycache__").mkdir()
    # The package's numba cache (beside the sources): the loop simulate('constant', 'dsc')
    # runs (its callees are linked into it) and what else that run calls, read back.
    cached = Path(_kernels.__file__).parent / "__pycache__"
    for p in cached.glob("*.nb[ic]") if cached.is_dir() else ():
        shutil.copy2(p, src / "__pycache__" / p.name)
    loop = _kernels.engine_kernel(_kernels.Kind.DSC, False, logged=True)
    name = loop.py_func.__name__
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_CPU_NAME")}
    env["PYTHONPATH"] = str(tmp_path)

    def run(script: str, **extra: str) -> str:
        return subprocess.run([sys.executable, "-c", script], env={**env, **extra}, cwd=tmp_path,
                              check=True, capture_output=True, text=True).stdout

    first = run("from ehvs_analysis import simulate; "
                "print(simulate('constant', 'dsc').data_hash())").strip()
    # numba names an index by the function and its first line: a cache that outlived
    # edits which moved the function holds older indexes beside it
    (index,) = (src / "__pycache__").glob(f"_kernels.{name}-{loop.py_func.__code__.co_firstlineno}.*nbi")
    before = index.read_bytes()
    stamp, cpus = _index_entries(index)
    assert cpus and "generic" not in cpus
    with open(src / "_kernels.py", "a") as f:
        f.write("\n# an edit\n")
    out = run(_HASH_SCRIPT, NUMBA_CPU_NAME="generic").split()
    hashes = dict(zip(out[::2], out[1::2], strict=True))
    assert hashes.pop("constant-dsc") == first
    host = {c: paper_runs[("torque-step", c)].data_hash() for c in hashes}
    assert hashes == host
    assert index.read_bytes() != before  # re-stamped, i.e. compiled afresh
    # the entry compiled before the edit dropped, not kept beside the new one
    after, cpus = _index_entries(index)
    assert after != stamp and cpus == ["generic"]


def test_bad_names_raise():
    with pytest.raises(ParameterError, match="allowed: constant"):
        simulate("nope", "dsc")
    with pytest.raises(ParameterError, match="allowed: pid"):
        simulate("constant", "lqr")
    with pytest.raises(ParameterError, match=r"dsc\.switching"):
        DscGains(switching="relay")
    with pytest.raises(ParameterError, match="start at time 0"):
        dataclasses.replace(SCENARIOS["constant"], reference_steps=((0.5, 40.0),))


def test_every_compiled_function_lives_in_the_kernels_module():
    """numba checks a cached function only against its own file: with every compiled
    function in `_kernels.py` or `_filter_kernels.py` (the estimators' filters), each
    importing nothing of the package, that rule is exact."""
    import pathlib

    import ehvs_analysis

    pkg = pathlib.Path(ehvs_analysis.__file__).parent
    jitted = {p.relative_to(pkg).as_posix() for p in pkg.rglob("*.py")
              if "from numba" in p.read_text() or "import numba" in p.read_text()}
    assert jitted == {"_kernels.py", "_filter_kernels.py"}
    for name in jitted:
        text = (pkg / name).read_text()
        assert "from ." not in text and "from ehvs_analysis" not in text, name
        assert "import ehvs_analysis" not in text, name
