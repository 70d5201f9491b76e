"""A sweep's rows are drawn from the distributions the spec names, with the spec's seed,
and a spec that names something not allowed is refused in one line.

The draws are checked against scipy.stats' own distributions: a Latin hypercube puts
exactly one point in each of the n strata of every axis, so the i-th smallest draw of a
key lies between the distribution's quantiles at i/n and (i+1)/n (its ``ppf``); the
random method's draws pass a Kolmogorov-Smirnov test against its ``cdf`` (fixed seed).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ehvs_analysis.errors import SpecError
from ehvs_analysis.sweep.sampling import draw
from ehvs_analysis.sweep.spec import parse_spec

N = 1000
SEED = 20261217

VARY = {
    "plant.bulk_modulus_pa": {"dist": "uniform", "low": 2.45e8, "high": 4.55e8},
    "pid.ki": {"dist": "loguniform", "low": 0.5, "high": 50.0},
    "plant.inertia_kg_m2": {"dist": "normal", "mean": 3.4e-3, "std": 0.5e-3, "low": 2.9e-3,
                            "high": 4.6e-3},
    "pid.kp": {"dist": "lognormal", "median": 0.1725, "sigma": 0.3},
    "plant.valve_gain_m2_v": {"dist": "lognormal", "median": 4.23e-7, "sigma": 0.4,
                              "low": 3.0e-7, "high": 7.0e-7},
    "plant.viscous_damping_nm_s_rad": {"dist": "normal", "mean": 1.25e-6, "std": 0.2e-6},
}


def _frozen(v: dict):
    """The scipy.stats distribution a [vary] table means."""
    lo, hi = v.get("low"), v.get("high")
    if v["dist"] == "uniform":
        return stats.uniform(loc=lo, scale=hi - lo)
    if v["dist"] == "loguniform":
        return stats.loguniform(lo, hi)
    if v["dist"] == "normal":
        if lo is None:
            return stats.norm(loc=v["mean"], scale=v["std"])
        a, b = (lo - v["mean"]) / v["std"], (hi - v["mean"]) / v["std"]
        return stats.truncnorm(a, b, loc=v["mean"], scale=v["std"])
    if lo is None:
        return stats.lognorm(s=v["sigma"], scale=v["median"])
    m = math.log(v["median"])
    a, b = (math.log(lo) - m) / v["sigma"], (math.log(hi) - m) / v["sigma"]
    return _ExpOf(stats.truncnorm(a, b, loc=m, scale=v["sigma"]))


class _ExpOf:
    """exp(X) of a continuous X: its cdf and ppf (a truncated lognormal)."""

    def __init__(self, x):
        self.x = x

    def cdf(self, y):
        return self.x.cdf(np.log(y))

    def ppf(self, q):
        return np.exp(self.x.ppf(q))


def _spec(method: str, seed: int = SEED, vary: dict | None = None, samples: int = N):
    return parse_spec({"scenario": "torque-step", "controllers": ["pid"], "samples": samples,
                       "seed": seed, "method": method, "vary": VARY if vary is None else vary})


@pytest.fixture(scope="module")
def lhs():
    return draw(_spec("lhs"))


@pytest.mark.parametrize("key", list(VARY))
def test_lhs_draws_sit_in_their_strata_of_the_distribution(lhs, key):
    x = np.sort(lhs[key])
    dist = _frozen(VARY[key])
    q = np.arange(N + 1) / N
    edges = dist.ppf(q)
    tol = 1e-9 * np.max(np.abs(x))
    assert np.all(x >= edges[:-1] - tol), key
    assert np.all(x <= edges[1:] + tol), key
    # and the median is the distribution's median, to the width of the middle strata
    mid = dist.ppf(0.5)
    assert abs(np.median(x) - mid) <= (edges[N // 2 + 1] - edges[N // 2 - 1]), key


@pytest.mark.parametrize("key", list(VARY))
def test_random_draws_follow_the_distribution(key):
    x = draw(_spec("random", seed=SEED + 1, samples=4000))[key]
    dist = _frozen(VARY[key])
    p = stats.kstest(x, dist.cdf).pvalue
    assert p > 1e-4, (key, p, SEED + 1)


def test_truncated_draws_stay_inside_their_bounds(lhs):
    for key, v in VARY.items():
        if "low" in v:
            assert lhs[key].min() >= v["low"] and lhs[key].max() <= v["high"], key


def test_lognormal_median_is_the_median_not_its_log():
    x = draw(_spec("lhs", vary={"pid.kp": VARY["pid.kp"]}))["pid.kp"]
    assert np.median(x) == pytest.approx(0.1725, rel=0.01)
    assert np.median(np.log(x)) == pytest.approx(math.log(0.1725), abs=0.01)
    assert np.std(np.log(x)) == pytest.approx(0.3, rel=0.02)


def test_integer_uniform_and_weighted_choice_frequencies():
    vary = {"scenario.seed": {"dist": "uniform", "low": 0, "high": 9},
            "plant.valve_time_constant_s": {"dist": "choice", "values": [1e-3, 7e-4, 1.5e-3],
                                            "weights": [0.5, 0.3, 0.2]}}
    v = draw(_spec("lhs", vary=vary))
    seeds = v["scenario.seed"]
    assert seeds.dtype == np.int64
    # One point per stratum of 1/N: each of the 10 integers takes N/10 of them, +-1.
    counts = np.bincount(seeds, minlength=10)
    assert len(counts) == 10 and np.all(np.abs(counts - N / 10) <= 1), counts
    tau = v["plant.valve_time_constant_s"]
    for value, w in ((1e-3, 0.5), (7e-4, 0.3), (1.5e-3, 0.2)):
        assert abs(np.sum(tau == value) - w * N) <= 1, value


@pytest.mark.parametrize("method", ["lhs", "sobol", "random"])
def test_one_seed_gives_the_same_rows_and_two_seeds_other_rows(method):
    a, b = draw(_spec(method, samples=64)), draw(_spec(method, samples=64))
    c = draw(_spec(method, seed=SEED + 7, samples=64))
    for key in VARY:
        assert np.array_equal(a[key], b[key]), (method, key)
        assert not np.any(a[key] == c[key]), (method, key)


# --- Each check of sweep/spec.py: a one-line SpecError naming the key and what is allowed ---

BASE = {"scenario": "torque-step", "controllers": ["pid"], "samples": 4, "seed": 1,
        "method": "random"}
STEP = "0:-0.7,1.0:{}"  # a number placed in a field's text (negative torques are valid)


def _vary(key: str, **table) -> dict:
    return {**BASE, "vary": {key: table}}


BAD = [
    # loguniform needs low > 0 (a key where negative and zero values are valid runs)
    (_vary("scenario.torque_steps", dist="loguniform", low=-2.0, high=-0.2, format=STEP),
     r'\[vary."scenario.torque_steps"\] low = -2; allowed: low > 0 for a loguniform', "loguniform-low-negative"),
    (_vary("pid.kd", dist="loguniform", low=0.0, high=1e-3),
     r'\[vary."pid.kd"\] low = 0; allowed: low > 0 for a loguniform', "loguniform-low-zero"),
    # lognormal: median > 0, sigma > 0, low > 0
    (_vary("pid.kp", dist="lognormal", median=-0.1725, sigma=0.3),
     r'\[vary."pid.kp"\] median = -0.1725; allowed: a finite number > 0', "lognormal-median-negative"),
    (_vary("pid.kp", dist="lognormal", median=0.0, sigma=0.3),
     r'\[vary."pid.kp"\] median = 0.0; allowed: a finite number > 0', "lognormal-median-zero"),
    (_vary("pid.kp", dist="lognormal", median=0.17, sigma=0.0),
     r'\[vary."pid.kp"\] sigma = 0.0; allowed: a finite number > 0', "lognormal-sigma-zero"),
    (_vary("pid.kd", dist="lognormal", median=1e-3, sigma=0.3, low=0.0, high=1.0),
     r'\[vary."pid.kd"\] low = 0; allowed: low > 0 for a lognormal', "lognormal-low-zero"),
    (_vary("pid.kp", dist="normal", mean=0.17, std=-1.0),
     r'\[vary."pid.kp"\] std = -1.0; allowed: a finite number > 0', "normal-std-negative"),
    (_vary("pid.kp", dist="uniform", low=0.1, high=math.nan),
     r'\[vary."pid.kp"\] high = nan; allowed: a finite number', "high-nan"),
    (_vary("pid.kp", dist="uniform", low="0.1", high=0.2),
     r"\[vary.\"pid.kp\"\] low = '0.1'; allowed: a finite number", "low-a-string"),
    (_vary("pid.kp", dist="uniform", low=0.2, high=0.2),
     r'low = 0.2 is not below high = 0.2; allowed: low < high', "low-equal-high"),
    (_vary("pid.kp", dist="normal", mean=0.17, std=0.01, low=0.5, high=0.6),
     r'\[vary."pid.kp"\]: low/high keep no probability of the normal', "normal-truncated-to-nothing"),
    (_vary("pid.kp", dist="lognormal", median=0.17, sigma=0.01, low=0.5, high=0.6),
     r'\[vary."pid.kp"\]: low/high keep no probability of the lognormal', "lognormal-truncated-to-nothing"),
    (_vary("scenario.seed", dist="normal", mean=5.0, std=1.0),
     r'scenario.seed is an integer; allowed: dist = "uniform"', "integer-key-normal"),
    (_vary("scenario.seed", dist="uniform", low=0.5, high=9),
     r'\[vary."scenario.seed"\] low = 0.5; allowed: an integer', "integer-key-fractional-low"),
    (_vary("pid.kp", dist="uniform", low=0.1, high=0.2, levels=3),
     r'levels goes with method = "grid"', "levels-without-grid"),
    (_vary("pid.kp", dist="uniform", low=0.1, high=0.2, format="{}:{}"),
     r'format = .*allowed: a text with one \{\}', "format-two-braces"),
    (_vary("pid.kp", dist="choice", values=[0.1, 0.2], format="{}"),
     r'format goes with a numeric dist', "format-with-choice"),
    (_vary("pid.kp", dist="choice", values=[]),
     r'\[vary."pid.kp"\] values = \[\]; allowed: a non-empty list', "choice-no-values"),
    (_vary("scenario.seed", dist="choice", values=[1, 2.5]),
     r'values = \[1, 2.5\]; allowed: integers', "integer-choice-fraction"),
    (_vary("pid.kp", dist="choice", values=[0.1, 0.2], weights=[1.0]),
     r'weights = \[1.0\]; allowed: 2 numbers >= 0, not all 0', "weights-wrong-length"),
    (_vary("pid.kp", dist="choice", values=[0.1, 0.2], weights=[1.0, -1.0]),
     r'weights = .*allowed: 2 numbers >= 0', "weights-negative"),
    (_vary("pid.kp", dist="choice", values=[0.1, 0.2], weights=[0, 0]),
     r'weights = .*not all 0', "weights-all-zero"),
    ({**BASE, "vary": {"pid.kp": 0.1}}, r'\[vary."pid.kp"\] is a float; allowed: a table', "vary-not-a-table"),
    ({**BASE, "set": {"pid.kp": True}}, r'\[set\] "pid.kp" = True; allowed: a number or a string', "set-value-bool"),
    ({**BASE, "set": [1]}, r'set is a list; allowed: a table \[set\]', "set-not-a-table"),
    ({**BASE, "vary": {"scenario.name": {"dist": "choice", "values": ["x"]}}},
     r'"scenario.name": the scenario name names the run', "scenario-name-key"),
    ({**BASE, "seed": -1}, r'seed = -1; allowed: an integer >= 0', "seed-negative"),
    ({**BASE, "seed": 1.5}, r'seed = 1.5; allowed: an integer', "seed-fraction"),
    ({**BASE, "samples": True}, r'samples = True; allowed: an integer > 0', "samples-bool"),
    ({**BASE, "samples": 10**9}, r'samples = 1000000000; allowed: at most', "samples-too-many"),
    ({**BASE, "block_size": 0}, r'block_size = 0; allowed: an integer > 0', "block-size-zero"),
    ({**BASE, "block_size": 10**6}, r'block_size = 1000000; allowed: at most', "block-size-too-large"),
    ({k: v for k, v in BASE.items() if k != "seed"}, r"'seed' is missing; required", "seed-missing"),
    ({**BASE, "controllers": ["pid", "pid"]}, r'controllers = .*allowed: a list of distinct', "controllers-repeated"),
    ({**BASE, "method": "grid", "samples": 4,
      "vary": {"pid.kp": {"dist": "uniform", "low": 0.1, "high": 0.2, "levels": 3}}},
     r'samples = 4 but the grid has 3 points', "grid-samples-not-product"),
    ({**BASE, "method": "grid", "samples": 3,
      "vary": {"pid.kp": {"dist": "normal", "mean": 0.17, "std": 0.01, "levels": 3}}},
     r'a grid over a normal needs low and high', "grid-normal-no-bounds"),
    ({**BASE, "method": "grid", "samples": 3,
      "vary": {"pid.kp": {"dist": "choice", "values": [0.1, 0.2], "levels": 3}}},
     r"levels = 3: a choice's grid has its 2 values", "grid-choice-levels"),
    ({**BASE, "vary": {"pid.kp": {"dist": "uniform", "low": 0.1, "high": 0.2}},
      "set": {"pid.kp": 0.1}}, r'"pid.kp" is both in \[set\] and \[vary\]', "key-in-set-and-vary"),
]


@pytest.mark.parametrize(("data", "match"), [b[:2] for b in BAD], ids=[b[2] for b in BAD])
def test_each_spec_check_is_one_line(data, match):
    with pytest.raises(SpecError, match=match) as info:
        parse_spec(data)
    assert "\n" not in str(info.value)


def test_the_checked_specs_are_valid_one_step_away():
    """Each refused spec's nearest good neighbour passes: the checks refuse the bad value,
    not the table (a check that refused everything would pass the test above)."""
    good = [
        _vary("scenario.torque_steps", dist="loguniform", low=0.2, high=2.0, format=STEP),
        _vary("pid.kd", dist="loguniform", low=1e-6, high=1e-3),
        _vary("pid.kp", dist="lognormal", median=0.1725, sigma=0.3),
        _vary("pid.kd", dist="lognormal", median=1e-3, sigma=0.3, low=1e-5, high=1.0),
        _vary("pid.kp", dist="normal", mean=0.17, std=0.01, low=0.15, high=0.2),
        _vary("scenario.seed", dist="uniform", low=0, high=9),
        _vary("pid.kp", dist="choice", values=[0.1, 0.2], weights=[0, 1]),
        {**BASE, "method": "grid", "samples": 3,
         "vary": {"pid.kp": {"dist": "uniform", "low": 0.1, "high": 0.2, "levels": 3}}},
    ]
    for data in good:
        assert parse_spec(data).samples == data["samples"]


def test_an_integer_key_may_be_a_choice():
    """A choice of integers for an integer key (it has no low/high: reading them was a
    KeyError traceback); its draws are those integers, as integers."""
    spec = parse_spec(_vary("scenario.seed", dist="choice", values=[1, 2]))
    drawn = draw(spec)["scenario.seed"]
    assert drawn.dtype == np.int64
    assert set(drawn.tolist()) == {1, 2}


def test_an_integer_key_refuses_a_choice_of_fractions():
    with pytest.raises(SpecError, match=r"allowed: integers \(scenario.seed is one\)"):
        parse_spec(_vary("scenario.seed", dist="choice", values=[1, 2.5]))
