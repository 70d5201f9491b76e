"""The robustness sweep's spec, product types and row helpers (`sweep`'s, shared with
`sweep_section` and `sweep_failures`)."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ...controllers import PAPER_CONTROLLERS
from ...sweep.spec import SweepSpec, parse_spec
from ...sweep.store import read_results
from ..products import omit_none

__all__ = ["CONTROLLERS", "LIMITS", "PARAM_LABELS", "SPEC_TOML", "SWEEP_DIR", "TITLE", "WORST_K",
           "Quantiles", "RankCorrelation", "Share", "SobolIndex", "StatusCounts", "SweepClaim",
           "SweepLimit", "SweepRange", "SweepRuns", "SweepStudy", "WorstPlant", "by_controller",
           "columns", "meets", "robustness_spec", "share", "shares"]

TITLE = "Robustness over the plausible plants (sweep)"
"""The sweep section's heading."""
SWEEP_DIR = "sweeps/robustness"
"""The sweep's folder under ``runs/``."""

SPEC_TOML = """\
# The report's robustness sweep: the plausible plant set of docs/model.md ("Table 1's uncertainty").
scenario = "torque-step"
controllers = ["pid", "dsc", "adaptive-dsc"]
samples = 1024
seed = 2024
method = "sobol"

[set]
# The controllers' design model stays at Table 1 (nominal) while the plant varies.
"model.bulk_modulus_pa" = 0.35e9
"model.valve_gain_m2_v" = 4.23e-7
"model.inertia_kg_m2" = 3.4e-3
"model.leakage_m5_n_s" = 9.5e-12
"model.valve_time_constant_s" = 1e-3
"model.supply_pressure_pa" = 10e6

[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 0.245e9
high = 0.455e9

[vary."plant.valve_gain_m2_v"]
dist = "uniform"
low = 2.961e-7
high = 5.499e-7

[vary."plant.inertia_kg_m2"]
dist = "uniform"
low = 2.72e-3
high = 4.08e-3

[vary."plant.leakage_m5_n_s"]
dist = "loguniform"
low = 4.75e-12
high = 1.9e-11

[vary."plant.valve_time_constant_s"]
dist = "uniform"
low = 0.7e-3
high = 1.5e-3

[vary."plant.supply_pressure_pa"]
dist = "uniform"
low = 7e6
high = 14e6

[vary."scenario.torque_steps"]
dist = "uniform"
low = -2.0
high = -0.2
format = "0:-0.7,1.0:{}"
"""

LIMITS = {
    "final_error_pct": ("tracks: final error < 0.5 %", 0.5),
    "seg0.overshoot_pct": ("start-up overshoot <= 10 %", 10.0),
    "seg0.settling_time_s": ("start-up settling <= 0.15 s", 0.15),
    "seg1.peak_deviation_rad_s": ("peak deviation after the step <= 1 rad/s", 1.0),
}
"""The specification a plant is judged by: column -> (text, upper limit). Final error in %
of the reference; settling to 2 % of the start-up step; the peak deviation is the largest
|omega - ref| after the torque step (1 rad/s = 2.5 % of 40 rad/s)."""

CONTROLLERS = PAPER_CONTROLLERS
PARAM_LABELS = {
    "plant.bulk_modulus_pa": "bulk modulus (Pa)",
    "plant.valve_gain_m2_v": "valve gain (m^2/V)",
    "plant.inertia_kg_m2": "inertia (kg m^2)",
    "plant.leakage_m5_n_s": "leakage (m^5/(N s))",
    "plant.valve_time_constant_s": "valve time constant (s)",
    "plant.supply_pressure_pa": "supply pressure (Pa)",
    "scenario.torque_steps:value": "load torque after the step (N m)",
}
WORST_K = 3


@dataclass(frozen=True, kw_only=True)
class SweepRange:
    """One varied parameter: its distribution and range (the parameter's SI unit)."""

    dist: str
    low: float
    high: float


@dataclass(frozen=True, kw_only=True)
class SweepLimit:
    """One part of the specification: its words and its limit (the metric's unit)."""

    text: str
    limit: float


@dataclass(frozen=True, kw_only=True)
class Share:
    """A share of the plants with its Wilson 95 % interval (`analysis.fractions.fraction`):
    an estimate for the plausible set as drawn (independent, uniform or log-uniform)."""

    value: float
    lo: float
    hi: float


def share(holds: Any, n: int | None = None) -> Share:
    """`Share` of a boolean array (or of a count ``holds`` in ``n``)."""
    from ...analysis.fractions import fraction

    return Share(**fraction(holds, n))


@dataclass(frozen=True, kw_only=True)
class SobolIndex:
    """First- and total-order Sobol index of one parameter on one output, each with its
    bootstrap 95 % interval (NaN where the output has no variance)."""

    first: Share
    total: Share


@dataclass(frozen=True, kw_only=True)
class RankCorrelation:
    """Rank correlations of one parameter with a controller's IAE over the finished runs:
    Spearman's and the partial rank correlation (PRCC, the other parameters' ranks
    regressed out). Monotone association, not a share of the variance."""

    spearman: float
    prcc: float


@dataclass(frozen=True, kw_only=True)
class StatusCounts:
    """One controller's runs by status."""

    ok: int
    failed: int
    invalid: int


@dataclass(frozen=True, kw_only=True)
class Quantiles:
    """5 %, 50 %, 95 % quantiles and the largest value of one metric over the finished
    runs (its unit); all None (and an empty object in the JSON) with no finite value."""

    p5: float | None = field(default=None, metadata=omit_none())
    median: float | None = field(default=None, metadata=omit_none())
    p95: float | None = field(default=None, metadata=omit_none())
    max: float | None = field(default=None, metadata=omit_none())


@dataclass(frozen=True, kw_only=True)
class WorstPlant:
    """One of a controller's worst plants: its sample, status, IAE (rad), final error (%
    of the reference) and the varied parameters (by column name, SI units)."""

    sample: int
    status: str
    outcome: str
    outcome_cause: str
    iae: float
    final_error_pct: float
    params: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class SweepClaim:
    """One of the paper's claims judged on the sweep: the share of plants where it holds
    (Wilson 95 %); ``note`` where the rule, not the data, decides it."""

    claim: str
    rule: str
    fraction: Share
    note: str | None = field(default=None, metadata=omit_none())


@dataclass(frozen=True, kw_only=True)
class SweepStudy:
    """The sweep product (``reports/data/sweep.json``, `compute`). ``fractions``,
    ``influence``, ``correlation``, ``quantiles`` and ``sobol`` are per controller, keyed by
    the sweep's column names (the `LIMITS` metrics, ``all``, ``all_but_overshoot``; the
    varied parameters). ``influence`` is |Spearman| of IAE (its old key; the report calls
    it Spearman). ``sobol`` is ``{CONTROLLER: {OUTPUT: {PARAMETER: SobolIndex}}}`` for
    OUTPUT ``iae``, ``log_iae`` and ``failure``, read from the committed ``sobol.json``
    (``nox -s sensitivity``: a pick-freeze design over the same ranges)."""

    samples: int
    runs: int
    method: str
    seed: int
    spec_sha256: str
    ranges: dict[str, SweepRange]
    limits: dict[str, SweepLimit]
    status: dict[str, StatusCounts]
    fractions: dict[str, dict[str, Share]]
    influence: dict[str, dict[str, float]]
    quantiles: dict[str, dict[str, Quantiles]]
    worst: dict[str, tuple[WorstPlant, ...]]
    claims: tuple[SweepClaim, ...]
    correlation: dict[str, dict[str, RankCorrelation]]
    sobol: dict[str, dict[str, dict[str, SobolIndex]]]


def robustness_spec() -> SweepSpec:
    """`SPEC_TOML`, validated."""
    return parse_spec(tomllib.loads(SPEC_TOML), "robustness sweep")


@dataclass(frozen=True)
class SweepRuns:
    """A sweep as a study's run entry: its folder under ``runs/``, written by ``ehvs
    sweep``'s engine (resumed, or found complete), read back as its results table;
    ``spec`` makes its spec (default: the report's sweep)."""

    relpath: str = SWEEP_DIR
    spec: Callable[[], SweepSpec] = robustness_spec

    def write(self, runs_dir: Path) -> Path:
        """Run (or continue, or find complete) the sweep; return results.parquet."""
        import sys

        from ...sweep.runner import run_sweep

        return run_sweep(self.spec(), Path(runs_dir) / self.relpath, force=True,
                         progress=sys.stderr).path

    def load(self, runs_dir: Path) -> pa.Table:
        """The results table; `EhvsError` if it is not this entry's sweep."""
        table = read_results(Path(runs_dir) / self.relpath)
        if table.schema.metadata.get(b"ehvs.spec_sha256", b"").decode() != self.spec().hash:
            from ...errors import EhvsError

            raise EhvsError(f"{runs_dir}/{self.relpath} is not the report's sweep; run the "
                            "simulate stage (nox -s simulate)")
        return table


def columns(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name)
        out[name] = (col.to_numpy(zero_copy_only=False) if pa.types.is_floating(col.type)
                     or pa.types.is_integer(col.type) else np.array(col.to_pylist(), dtype=object))
    return out


def by_controller(cols: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Per controller, each column ordered by sample (so plants line up across controllers)."""
    out = {}
    for c in CONTROLLERS:
        idx = np.nonzero(cols["controller"] == c)[0]
        idx = idx[np.argsort(cols["sample"][idx], kind="stable")]
        out[c] = {k: v[idx] for k, v in cols.items()}
    return out


def meets(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per `LIMITS` metric, the plants (of one controller's rows) that meet it, and ``all``
    and ``all_but_overshoot`` (every part but the overshoot rule)."""
    ok = rows["status"] == "ok"
    return {k: ok & (np.nan_to_num(rows[k].astype(float), nan=math.inf) <= lim)
            if k != "final_error_pct" else ok & (np.nan_to_num(rows[k].astype(float),
                                                               nan=math.inf) < lim)
            for k, (_, lim) in LIMITS.items()}


def shares(rows: dict[str, np.ndarray]) -> dict[str, Share]:
    m = meets(rows)
    m["all"] = np.logical_and.reduce([m[k] for k in LIMITS])
    m["all_but_overshoot"] = np.logical_and.reduce([m[k] for k in LIMITS
                                                    if k != "seg0.overshoot_pct"])
    return {k: share(v) for k, v in m.items()}
