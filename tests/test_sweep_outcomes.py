"""A sweep's rows classified: from tail columns, or simulated again; the failure study's parts."""

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from ehvs_analysis.analysis.outcomes import TAIL_STATS, run_outcome
from ehvs_analysis.errors import EhvsError
from ehvs_analysis.simulation import simulate
from ehvs_analysis.sweep.failure_study import (
    half_range_spec,
    outcome_counts,
    saltelli_spec,
    sobol_outputs,
)
from ehvs_analysis.sweep.outcomes import resimulated_outcomes, row_configs, row_outcomes
from ehvs_analysis.sweep.spec import parse_spec

SPEC = {
    "scenario": "torque-step", "controllers": ["pid", "dsc"], "samples": 4, "seed": 11,
    "method": "random",
    "set": {"model.valve_time_constant_s": 1e-3},
    "vary": {"plant.valve_time_constant_s": {"dist": "uniform", "low": 0.7e-3, "high": 1.5e-3},
             "plant.leakage_m5_n_s": {"dist": "loguniform", "low": 4.75e-12, "high": 1.9e-11},
             "scenario.torque_steps": {"dist": "uniform", "low": -2.0, "high": -0.2,
                                       "format": "0:-0.7,1.0:{}"}},
}


def _table(spec):
    from ehvs_analysis.sweep.runner import block_rows
    from ehvs_analysis.sweep.sampling import draw

    values = draw(spec)
    cols = block_rows(spec, 0, values, 2)
    return pa.table({k: pa.array(v) for k, v in cols.items()})


@pytest.mark.slow(cost_s=6)
def test_resimulated_outcomes_are_each_runs_own_classification():
    spec = parse_spec(SPEC)
    table = _table(spec)
    got = resimulated_outcomes(spec, table, workers=1)
    configs = row_configs(spec, table)
    for i, cfg in enumerate(configs):
        oc, cause, stats = run_outcome(simulate(config=cfg))
        assert (got["outcome"][i], got["outcome_cause"][i]) == (oc, cause)
        for k in TAIL_STATS:
            assert got[k][i] == stats[k]
    # The table's own status agrees with the runs simulated again.
    assert list(table.column("status").to_pylist()) == ["ok"] * table.num_rows
    # tie: the controllers' model takes each row's plant time constant.
    tied = row_configs(spec, table, {"model.valve_time_constant_s": "plant.valve_time_constant_s"})
    for cfg, row in zip(tied, table.to_pylist(), strict=True):
        assert cfg.controller.model.valve_time_constant_s == row["plant.valve_time_constant_s"]
    with pytest.raises(EhvsError, match="not a varied key"):
        row_configs(spec, table, {"model.inertia_kg_m2": "plant.inertia_kg_m2"})


def test_row_outcomes_classify_tail_columns_without_simulating(monkeypatch):
    spec = parse_spec(SPEC)
    n = 4
    cols = {"controller": ["dsc"] * n, "status": ["ok", "ok", "failed", "invalid"],
            "samples": [20001, 20001, 900, 0], "duration_s": [2.0, 2.0, 0.0899, math.nan],
            "tail_mean_error_rad_s": [0.0, -30.0, 1.0, math.nan],
            "tail_min_error_rad_s": [0.0, -30.1, 0.0, math.nan],
            "tail_max_error_rad_s": [0.0, -29.9, 2.0, math.nan],
            "tail_reference_rad_s": [40.0, 40.0, 40.0, math.nan],
            "tail_reversals": [0, 0, 0, 0], "tail_saturated_samples": [0, 0, 0, 0],
            "tail_radicand_clipped_samples": [0, 0, 0, 0],
            "tail_authority_samples": [0, 2000, 0, 0]}
    import ehvs_analysis.sweep.outcomes as mod

    monkeypatch.setattr(mod, "simulate", lambda **kw: pytest.fail("simulated"))
    got = row_outcomes(spec, pa.table(cols))
    assert list(got["outcome"]) == ["tracks", "stall", "diverged", "invalid"]
    assert list(got["outcome_cause"]) == ["", "authority-cap", "", ""]


def test_the_derived_specs_of_the_failure_study():
    spec = parse_spec(SPEC)
    s = saltelli_spec(spec, 8)
    assert (s.method, s.samples, s.seed) == ("saltelli", 5 * 8, spec.seed)
    h = half_range_spec(spec)
    tau, leak, tq = h.vary
    assert (tau.low, tau.high) == pytest.approx((0.9e-3, 1.3e-3))
    assert math.sqrt(leak.low * leak.high) == pytest.approx(math.sqrt(4.75e-12 * 1.9e-11))
    assert leak.high / leak.low == pytest.approx(2.0)  # a quarter of 4x each side, in logs
    assert (tq.low, tq.high, tq.format) == (pytest.approx(-1.55), pytest.approx(-0.65),
                                            "0:-0.7,1.0:{}")


def test_sobol_outputs_and_outcome_counts():
    rows = {"status": np.array(["ok", "failed", "ok", "ok"], dtype=object),
            "iae": np.array([1.0, 0.5, 4.0, 2.0]),
            "outcome": np.array(["tracks", "diverged", "stall", "offset"], dtype=object),
            "outcome_cause": np.array(["", "", "authority-cap", ""], dtype=object)}
    y = sobol_outputs(rows)
    assert list(y["iae"]) == [1.0, 4.0, 4.0, 2.0]  # the diverged run counts as the worst
    assert list(y["log_iae"]) == pytest.approx(np.log([1.0, 4.0, 4.0, 2.0]))
    assert list(y["failure"]) == [0.0, 1.0, 1.0, 0.0]
    c = outcome_counts(rows)
    assert c["counts"] == {"tracks": 1, "offset": 1, "limit-cycle": 0, "stall": 1,
                           "diverged": 1, "invalid": 0}
    assert c["failure"]["value"] == 0.5 and c["causes"] == {"stall": {"authority-cap": 1}}


# --- The report's sweep: rows classified from the engine's columns against each run's trace ---

REPORT_SPEC = Path(__file__).parents[1] / "reports" / "data" / "robustness-sweep.toml"
DATA = Path(__file__).parents[1] / "reports" / "data"
# DSC-family failures and the plants the stall test names (issue 18), and others drawn with
# a fixed seed from the rest of the 1,024.
NAMED = (33, 53, 57, 149, 165, 207, 269, 511, 549, 621, 627, 810, 843, 891, 983, 1013)
PICK_SEED = 18


def _report_rows(samples):
    from ehvs_analysis.sweep.runner import block_rows
    from ehvs_analysis.sweep.sampling import draw
    from ehvs_analysis.sweep.spec import load_spec

    spec = load_spec(REPORT_SPEC)
    values = {k: v[list(samples)] for k, v in draw(spec).items()}
    cols = block_rows(spec, 0, values, 2)
    cols["sample"] = np.repeat(np.array(samples), len(spec.controllers))
    return spec, pa.table({k: pa.array(v) for k, v in cols.items()})


@pytest.mark.slow(cost_s=40)
def test_report_sweep_outcomes_match_an_independent_classification_of_the_same_rows():
    """The rows' outcome (engine columns, `classify_columns`) against `resimulated_outcomes`
    (each row's configuration simulated again, the tail statistics from its trace with
    numpy), and the per-plant outcomes the committed failure study reports."""
    rng = np.random.default_rng(PICK_SEED)
    others = rng.choice(np.setdiff1d(np.arange(1024), NAMED), 12, replace=False)
    samples = sorted({*NAMED, *map(int, others)})
    spec, table = _report_rows(samples)
    mine = {k: table.column(k).to_pylist() for k in ("sample", "controller", "outcome",
                                                     "outcome_cause")}
    indep = resimulated_outcomes(spec, table, workers=1)
    assert mine["outcome"] == list(indep["outcome"]), PICK_SEED
    assert mine["outcome_cause"] == list(indep["outcome_cause"]), PICK_SEED
    got = {(s, c): o for s, c, o in zip(mine["sample"], mine["controller"], mine["outcome"],
                                        strict=True)}
    # The counts the issue names, on its named plants: DSC stalls on nine, cycles on three.
    dsc = [got[(s, "dsc")] for s in NAMED]
    assert (dsc.count("stall"), dsc.count("limit-cycle")) == (9, 3)
    assert all(got[(s, "pid")] == "tracks" for s in samples)
    # The committed failure study lists the same outcome for every plant it names.
    import json

    study = json.loads((DATA / "sweep_failures.json").read_text())
    for c, m in study["stall"].items():
        for p in m["plants"]:
            if p["sample"] in samples:
                assert got[(p["sample"], c)] == p["outcome"], (c, p["sample"])


def test_the_committed_sweep_product_carries_intervals_and_sobol_indices():
    import json

    from ehvs_analysis.sweep.spec import load_spec

    spec = load_spec(REPORT_SPEC)
    data = json.loads((DATA / "sweep.json").read_text())
    cols = {f"{v.key}:value" if v.format else v.key for v in spec.vary}
    for c, shares in data["fractions"].items():
        for k, s in shares.items():
            assert set(s) == {"value", "lo", "hi"} and s["lo"] <= s["value"] <= s["hi"], (c, k)
    n = spec.samples
    s = data["fractions"]["dsc"]["final_error_pct"]
    from ehvs_analysis.analysis.fractions import wilson

    k = round(s["value"] * n)
    assert (s["lo"], s["hi"]) == pytest.approx(wilson(k, n), rel=1e-3)
    for c, outs in data["sobol"].items():
        assert "iae" in outs and set(outs["iae"]) == cols, c
        for ix in outs["iae"].values():
            assert set(ix) == {"first", "total"} and set(ix["total"]) == {"value", "lo", "hi"}
    assert all(set(cl["fraction"]) == {"value", "lo", "hi"} for cl in data["claims"])
    # The keys it had keep their place.
    assert {"samples", "runs", "method", "seed", "spec_sha256", "ranges", "limits", "status",
            "fractions", "influence", "quantiles", "worst", "claims"} <= set(data)


def test_the_report_calls_no_correlation_influence():
    text = (DATA.parent / "README.md").read_text()
    assert "influence" not in text.lower()
    sweep = text[text.index("## Robustness over the plausible plants"):]
    sweep = sweep[:sweep.index("\n## ", 5)]
    assert "Sobol total" in sweep and "Spearman" in sweep and "PRCC" in sweep
    failures = text[text.index("## Failure modes over the plausible plants"):]
    assert "### The stall" in failures and "### Remedies" in failures


def test_row_outcomes_take_a_sweeps_own_outcome_columns(monkeypatch):
    """A table that ``ehvs sweep`` wrote carries its rows' outcomes: they are returned as
    they are (not classified again, not simulated)."""
    import ehvs_analysis.sweep.outcomes as mod

    monkeypatch.setattr(mod, "classify_columns", lambda cols: pytest.fail("classified"))
    monkeypatch.setattr(mod, "simulate", lambda **kw: pytest.fail("simulated"))
    t = pa.table({"controller": ["dsc", "pid"], "status": ["ok", "ok"],
                  "outcome": ["stall", "tracks"], "outcome_cause": ["authority-cap", ""],
                  "tail_amplitude_rad_s": [0.1, 0.0], "tail_period_s": [math.nan, math.nan]})
    got = row_outcomes(parse_spec(SPEC), t)
    assert list(got["outcome"]) == ["stall", "tracks"]
    assert list(got["outcome_cause"]) == ["authority-cap", ""]
    assert got["tail_amplitude_rad_s"].tolist() == [0.1, 0.0]
