"""Sobol indices (against the Ishigami function's known values and scipy), rank correlations,
the pick-freeze design of a sweep spec, and binomial intervals (against scipy)."""

import math

import numpy as np
import pytest

from ehvs_analysis.analysis.fractions import clopper_pearson, fraction, wilson
from ehvs_analysis.errors import ParameterError, SpecError
from ehvs_analysis.sweep.sampling import draw, saltelli_points
from ehvs_analysis.sweep.sensitivity import (
    convergence,
    partial_rank_correlation,
    pick_freeze,
    sobol_indices,
    sobol_table,
    spearman,
)
from ehvs_analysis.sweep.spec import parse_spec

SEED = 20260


def _ishigami(x, a=7.0, b=0.1):
    return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])


def _ishigami_indices(a=7.0, b=0.1):
    """The analytic first- and total-order indices (Ishigami and Homma 1990)."""
    v1 = 0.5 * (1 + b * math.pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = b**2 * math.pi**8 * (1 / 18 - 1 / 50)
    v = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v


def test_saltelli_points_are_pick_freeze_blocks():
    d, n = 3, 64
    x = saltelli_points(d, n, SEED)
    assert x.shape == ((d + 2) * n, d)
    a, b = x[:n], x[n:2 * n]
    assert not np.allclose(a, b)
    for i in range(d):
        ab = x[(2 + i) * n:(3 + i) * n]
        assert np.array_equal(ab[:, i], b[:, i])
        assert np.array_equal(np.delete(ab, i, axis=1), np.delete(a, i, axis=1))
    assert np.array_equal(x, saltelli_points(d, n, SEED))
    assert not np.array_equal(x, saltelli_points(d, n, SEED + 1))


def test_sobol_indices_of_the_ishigami_function():
    d, n = 3, 8192
    x = -math.pi + 2 * math.pi * saltelli_points(d, n, SEED)
    r = sobol_indices(_ishigami(x), d, bootstrap=200, seed=SEED)
    s1, st = _ishigami_indices()
    np.testing.assert_allclose(r["first"], s1, atol=0.03)
    np.testing.assert_allclose(r["total"], st, atol=0.03)
    # The 95 % intervals hold the true values, and are narrow at this N.
    for k, truth in (("first", s1), ("total", st)):
        assert np.all(r[f"{k}_lo"] - 0.01 <= truth) and np.all(truth <= r[f"{k}_hi"] + 0.01)
        assert np.all(r[f"{k}_hi"] - r[f"{k}_lo"] < 0.15)


def test_sobol_indices_agree_with_scipy_on_the_same_runs():
    from scipy.stats import sobol_indices as scipy_sobol

    d, n = 3, 1024
    y = _ishigami(-math.pi + 2 * math.pi * saltelli_points(d, n, SEED))
    fa, fb, fab = pick_freeze(y, d)
    ref = scipy_sobol(func={"f_A": fa[None, :], "f_B": fb[None, :], "f_AB": fab[:, None, :]},
                      n=n)
    ours = sobol_indices(y, d, bootstrap=10)
    np.testing.assert_allclose(ours["first"], np.ravel(ref.first_order), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ours["total"], np.ravel(ref.total_order), rtol=1e-10, atol=1e-12)


def test_an_output_without_variance_has_no_indices_and_the_table_shape():
    d, n = 2, 16
    y = np.zeros((d + 2) * n)
    r = sobol_indices(y, d, bootstrap=10)
    assert np.all(np.isnan(r["first"])) and np.all(np.isnan(r["total_hi"]))
    x = saltelli_points(d, 16 * n, SEED)
    table = sobol_table({"flat": np.zeros(len(x)), "lin": x[:, 0] + 0.1 * x[:, 1]},
                        ["p.a", "p.b"], bootstrap=20)
    assert table["flat"]["p.a"]["first"] == {"value": None, "lo": None, "hi": None}
    assert set(table["lin"]["p.b"]) == {"first", "total"}
    assert set(table["lin"]["p.b"]["total"]) == {"value", "lo", "hi"}
    # Additive: S = ST = (1, 0.01) / 1.01.
    assert table["lin"]["p.a"]["total"]["value"] == pytest.approx(1 / 1.01, abs=0.05)
    assert table["lin"]["p.b"]["first"]["value"] == pytest.approx(0.01 / 1.01, abs=0.01)
    conv = convergence(x[:, 0], d, [4, 16], bootstrap=10)
    assert [c["n"] for c in conv] == [4, 16] and [c["runs"] for c in conv] == [16, 64]
    with pytest.raises(ParameterError, match=r"allowed: \(d \+ 2\) N"):
        pick_freeze(np.zeros(7), 2)
    with pytest.raises(ParameterError, match="finite values"):
        sobol_indices(np.r_[np.nan, np.zeros(15)], 2)


def test_rank_correlations_against_scipy_and_the_partial_correlation_formula():
    from scipy.stats import rankdata, spearmanr

    rng = np.random.default_rng(SEED)
    x = rng.random((500, 3))
    y = np.exp(3 * x[:, 0]) + x[:, 1] + 0.05 * rng.standard_normal(500)
    rho = spearman(x, y)
    np.testing.assert_allclose(rho, [spearmanr(x[:, i], y).statistic for i in range(3)],
                               rtol=1e-12)
    prcc = partial_rank_correlation(x, y)
    # With three columns: the partial correlation of ranks from the pairwise ones, applied
    # twice (control for one, then the other), here for x0 given x1 and x2.
    r = np.corrcoef(np.column_stack([rankdata(x, axis=0), rankdata(y)]).T)

    def partial(c, i, j, k):
        return (c[i, j] - c[i, k] * c[j, k]) / math.sqrt((1 - c[i, k] ** 2) * (1 - c[j, k] ** 2))

    c2 = np.eye(4)
    for i in (0, 1, 3):
        for j in (0, 1, 3):
            if i != j:
                c2[i, j] = partial(r, i, j, 2)
    assert prcc[0] == pytest.approx(partial(c2, 0, 3, 1), rel=1e-9)
    assert prcc[0] > 0.95 and abs(prcc[2]) < 0.15


def test_a_saltelli_spec_draws_the_design_through_the_distributions():
    data = {"scenario": "torque-step", "controllers": ["pid"], "seed": 3, "method": "saltelli",
            "samples": 4 * 8,
            "vary": {"plant.inertia_kg_m2": {"dist": "uniform", "low": 3e-3, "high": 4e-3},
                     "plant.leakage_m5_n_s": {"dist": "loguniform", "low": 5e-12,
                                              "high": 2e-11}}}
    spec = parse_spec(data)
    v = draw(spec)
    u = saltelli_points(2, 8, 3)
    np.testing.assert_allclose(v["plant.inertia_kg_m2"], 3e-3 + u[:, 0] * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(
        v["plant.leakage_m5_n_s"],
        np.exp(math.log(5e-12) + u[:, 1] * (math.log(2e-11) - math.log(5e-12))), rtol=1e-12)
    for samples in (30, 4):
        with pytest.raises(SpecError, match=r"allowed: \(d \+ 2\) N = 4 N rows, N >= 2"):
            parse_spec(data | {"samples": samples})
    with pytest.raises(SpecError, match="at least one"):
        parse_spec(data | {"vary": {}, "samples": 8})


@pytest.mark.parametrize(("k", "n"), [(0, 10), (1, 10), (14, 1024), (232, 1024), (1024, 1024),
                                      (3, 7), (50, 100)])
def test_binomial_intervals_against_scipy(k, n):
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def test_fraction_shape_and_the_issues_example():
    # 14 failures in 1,024 plants: 0.8 % to 2.3 % at 95 %.
    f = fraction(14, 1024)
    assert set(f) == {"value", "lo", "hi"}
    assert (round(100 * f["lo"], 1), round(100 * f["hi"], 1)) == (0.8, 2.3)
    g = fraction(np.r_[np.ones(14, bool), np.zeros(1010, bool)], method="clopper-pearson")
    assert g["value"] == f["value"] and g["lo"] < f["lo"]
    for bad in ((5, 4), (-1, 4), (1, 0), (1.5, 4)):
        with pytest.raises(ParameterError, match="allowed: integers 0 <= k <= n"):
            fraction(*bad)
    with pytest.raises(ParameterError, match="allowed: wilson, clopper-pearson"):
        fraction(1, 4, method="wald")
