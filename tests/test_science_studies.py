"""The report's gamma sweep of the paper's ungated law and the sample-rate study, against
the numbers of an independent re-run (issue 11) and the closed forms given there:
learning time constant J^2 k1/(gamma phi_1); with phi_3 = 5e-7 m^2 the DSC at 2 kHz has
TV(u) about 42 V, 2.4 % overshoot and 0.057 s settling."""

import pytest

from ehvs_analysis import PlantParams, simulate
from ehvs_analysis.analysis.rate_limit import RETUNED_PHI3_M2
from ehvs_analysis.report.studies import (
    gamma_sweep_runs,
    gamma_sweep_study,
    sample_rate_runs,
    sample_rate_study,
)

# gamma -> (start-up overshoot %, final error %) of the independent re-run; None: not given.
REVIEW = {0.3: (57.6, None), 0.03: (55.0, None), 0.01: (9.9, 0.04), 0.003: (3.8, None)}


@pytest.fixture(scope="module")
def sweep():
    return gamma_sweep_study({sr.relpath: simulate(config=sr.config) for sr in gamma_sweep_runs()})


def test_ungated_law_over_gamma_matches_the_independent_rerun(sweep):
    rows = {r["gamma"]: r for r in sweep["rows"]}
    assert set(rows) == set(REVIEW)
    for g, (os_pct, final) in REVIEW.items():
        assert rows[g]["startup_overshoot_pct"] == pytest.approx(os_pct, abs=0.6), g
        if final is not None:
            assert rows[g]["final_error_pct"] == pytest.approx(final, abs=0.02), g
    p = PlantParams()
    for g, tau in ((0.01, 1.5), (0.003, 5.0)):
        assert rows[g]["learning_time_constant_s"] == pytest.approx(tau, rel=0.05)
        assert rows[g]["learning_time_constant_s"] == pytest.approx(
            p.inertia_kg_m2 ** 2 * 800.0 / (g * 0.6), rel=1e-12)


def test_retuned_layer_runs_at_2_khz_and_1_khz_is_judged_on_a_window():
    runs = {sr.relpath: simulate(config=sr.config) for sr in sample_rate_runs()
            if "phi3" in sr.relpath or sr.relpath.startswith("studies/sample-rate/1000hz/dsc")}
    data = sample_rate_study(runs)
    retuned = next(r for r in data["rows"]
                   if r["controller"] == "dsc" and r["phi_3_m2"] == RETUNED_PHI3_M2)
    assert retuned["rate_hz"] == 2000
    assert retuned["u_total_variation_v"] == pytest.approx(42.0, rel=0.03)
    assert retuned["startup_overshoot_pct"] == pytest.approx(2.4, abs=0.1)
    assert retuned["startup_settling_s"] == pytest.approx(0.057, abs=0.001)
    assert retuned["window_max_error_pct"] < 0.5
    slow = next(r for r in data["rows"] if r["rate_hz"] == 1000)
    # A limit cycle: the window's worst sample is far outside the rule whatever the last one.
    assert slow["window_max_error_pct"] > 2 * slow["window_mean_error_pct"]
    assert slow["window_max_error_pct"] > 0.5
    assert data["linear"]["default"]["linear_limit_hz"] == pytest.approx(4480.0, rel=0.005)
