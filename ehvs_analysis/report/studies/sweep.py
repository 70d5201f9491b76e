"""The robustness sweep of the report: each paper controller over Table 1's uncertainty.

`SPEC_TOML` is the sweep (the same file ``ehvs sweep`` takes; the analyze stage writes
a copy to ``reports/data/robustness-sweep.toml``): the torque-step case, 1,024 plants
drawn by a scrambled Sobol sequence over the plausible plant set of docs/model.md, each run
with PID, DSC and adaptive DSC, whose design model stays nominal (``model.*`` pinned
to Table 1's values: the point is how each design copes with a plant it was not
designed on). The simulate stage runs it into ``runs/sweeps/robustness/``; the
analyze stage reduces it to ``reports/data/sweep.json``; the write stage draws the
figures from the Parquet file and that summary.

It is the template of a study (`ehvs_analysis.report.studies`): one module, one product,
one `STUDY`.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ...controllers import PAPER_CONTROLLERS
from ...palette import CONTROLLER_COLORS
from ...sweep.spec import SweepSpec, parse_spec
from ...sweep.store import read_results
from ...sweep.worst import worst_rows
from ...tables import format_number, markdown_table
from ..figures import new_figure
from ..products import omit_none
from .base import Page, Runs, Study

__all__ = ["LIMITS", "SPEC_TOML", "STUDY", "SWEEP_DIR", "Quantiles", "StatusCounts", "SweepClaim",
           "SweepLimit", "SweepRange", "SweepRuns", "SweepStudy", "WorstPlant", "robustness_spec"]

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
    iae: float
    final_error_pct: float
    params: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class SweepClaim:
    """One of the paper's claims judged on the sweep: the fraction of plants where it holds."""

    claim: str
    rule: str
    fraction: float


@dataclass(frozen=True, kw_only=True)
class SweepStudy:
    """The sweep product (``reports/data/sweep.json``, `compute`). ``fractions``,
    ``influence`` and ``quantiles`` are per controller, keyed by the sweep's column names
    (the `LIMITS` metrics, ``all``; the varied parameters)."""

    samples: int
    runs: int
    method: str
    seed: int
    spec_sha256: str
    ranges: dict[str, SweepRange]
    limits: dict[str, SweepLimit]
    status: dict[str, StatusCounts]
    fractions: dict[str, dict[str, float]]
    influence: dict[str, dict[str, float]]
    quantiles: dict[str, dict[str, Quantiles]]
    worst: dict[str, tuple[WorstPlant, ...]]
    claims: tuple[SweepClaim, ...]


def robustness_spec() -> SweepSpec:
    """`SPEC_TOML`, validated."""
    return parse_spec(tomllib.loads(SPEC_TOML), "robustness sweep")


@dataclass(frozen=True)
class SweepRuns:
    """The sweep as a study's run entry: its folder under ``runs/``, written by ``ehvs
    sweep``'s engine (resumed, or found complete), read back as its results table."""

    relpath: str = SWEEP_DIR

    def write(self, runs_dir: Path) -> Path:
        """Run (or continue, or find complete) the sweep; return results.parquet."""
        import sys

        from ...sweep.runner import run_sweep

        return run_sweep(robustness_spec(), Path(runs_dir) / self.relpath, force=True,
                         progress=sys.stderr).path

    def load(self, runs_dir: Path) -> pa.Table:
        """The results table; `EhvsError` if it is not the report's sweep."""
        table = read_results(Path(runs_dir) / self.relpath)
        if table.schema.metadata.get(b"ehvs.spec_sha256", b"").decode() != robustness_spec().hash:
            from ...errors import EhvsError

            raise EhvsError(f"{runs_dir}/{self.relpath} is not the report's sweep; run the "
                            "simulate stage (nox -s simulate)")
        return table


def runs() -> list[SweepRuns]:
    """The sweep (one entry: its folder)."""
    return [SweepRuns()]


def _columns(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name)
        out[name] = (col.to_numpy(zero_copy_only=False) if pa.types.is_floating(col.type)
                     or pa.types.is_integer(col.type) else np.array(col.to_pylist(), dtype=object))
    return out


def _by_controller(cols: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Per controller, each column ordered by sample (so plants line up across controllers)."""
    out = {}
    for c in CONTROLLERS:
        idx = np.nonzero(cols["controller"] == c)[0]
        idx = idx[np.argsort(cols["sample"][idx], kind="stable")]
        out[c] = {k: v[idx] for k, v in cols.items()}
    return out


def _meets(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    ok = rows["status"] == "ok"
    return {k: ok & (np.nan_to_num(rows[k].astype(float), nan=math.inf) <= lim)
            if k != "final_error_pct" else ok & (np.nan_to_num(rows[k].astype(float),
                                                               nan=math.inf) < lim)
            for k, (_, lim) in LIMITS.items()}


def _influence(rows: dict[str, np.ndarray], params: list[str]) -> dict[str, float]:
    """|Spearman rank correlation| of each parameter with the run's IAE (runs that finished)."""
    from scipy.stats import spearmanr

    ok = rows["status"] == "ok"
    out = {}
    for p in params:
        rho = spearmanr(rows[p][ok].astype(float), rows["iae"][ok].astype(float)).statistic
        out[p] = abs(float(rho)) if math.isfinite(rho) else 0.0
    return out


def _quantiles(x: np.ndarray) -> Quantiles:
    x = x[np.isfinite(x)]
    if not x.size:
        return Quantiles()
    q = np.quantile(x, [0.05, 0.5, 0.95])
    return Quantiles(p5=float(q[0]), median=float(q[1]), p95=float(q[2]), max=float(x.max()))


def compute(runs: Runs, done: Mapping[str, Any]) -> SweepStudy:
    """Fractions meeting the specification, influence, worst cases and the claims per
    plant."""
    spec = robustness_spec()
    table = runs[SWEEP_DIR]
    cols = _columns(table)
    per = _by_controller(cols)
    params = [p for p in PARAM_LABELS if p in cols]
    n = spec.samples
    fractions, influence, quantiles, status = {}, {}, {}, {}
    for c, rows in per.items():
        meets = _meets(rows)
        fractions[c] = {k: float(v.mean()) for k, v in meets.items()}
        fractions[c]["all"] = float(np.logical_and.reduce(list(meets.values())).mean())
        influence[c] = _influence(rows, params)
        quantiles[c] = {k: _quantiles(rows[k].astype(float)) for k in LIMITS}
        status[c] = StatusCounts(**{s: int(np.sum(rows["status"] == s))
                                    for s in ("ok", "failed", "invalid")})
    worst = {}
    for c, rs in worst_rows(table, WORST_K).items():
        worst[c] = tuple(WorstPlant(sample=r["sample"], status=r["status"], iae=r["iae"],
                                    final_error_pct=r["final_error_pct"],
                                    params={p: r[p] for p in params}) for r in rs)
    return SweepStudy(
        samples=n, runs=table.num_rows, method=spec.method, seed=spec.seed,
        spec_sha256=spec.hash,
        ranges={v.key: SweepRange(dist=v.dist, low=v.low, high=v.high) for v in spec.vary},
        limits={k: SweepLimit(text=t, limit=lim) for k, (t, lim) in LIMITS.items()},
        status=status, fractions=fractions, influence=influence,
        quantiles=quantiles, worst=worst, claims=_claims(per),
    )


def _claims(per: dict[str, dict[str, np.ndarray]]) -> tuple[SweepClaim, ...]:
    """The paper's claims that the torque-step case can judge, as fractions of the plants."""
    p, d, a = per["pid"], per["dsc"], per["adaptive-dsc"]
    ok = (p["status"] == "ok") & (d["status"] == "ok") & (a["status"] == "ok")

    def f(name: str, r: dict[str, np.ndarray]) -> np.ndarray:
        return np.nan_to_num(r[name].astype(float), nan=math.inf)

    tracks = ok & (f("final_error_pct", p) < 0.5) & (f("final_error_pct", d) < 0.5) & (
        f("final_error_pct", a) < 0.5)
    faster = ok
    for r in (d, a):
        faster = faster & (f("seg0.settling_time_s", r) < f("seg0.settling_time_s", p)) & (
            f("seg0.rise_time_s", r) < f("seg0.rise_time_s", p))
    overshoot = ok & (f("seg0.overshoot_pct", d) <= f("seg0.overshoot_pct", p) / 3) & (
        f("seg0.overshoot_pct", a) <= f("seg0.overshoot_pct", p) / 3)
    recover = ok & (f("seg1.recovery_10pct_s", p) <= 0.5) & (f("seg1.recovery_10pct_s", a) <= 0.5)
    deviates = ok & (f("seg1.peak_deviation_rad_s", p) > f("seg1.peak_deviation_rad_s", a))
    learns = ok & (np.abs(a["seg1.steady_state_error_rad_s"].astype(float))
                   < 0.1 * np.abs(d["seg1.steady_state_error_rad_s"].astype(float)))
    lyap = ok & (d["dv_dt_positive_fraction"] == 0.0) & (a["dv_dt_positive_fraction"] == 0.0)
    claims = [
        ("Every controller tracks the reference.",
         "final |error| < 0.5 % for PID, DSC and adaptive DSC", tracks),
        ("DSC responds faster than PID.",
         "start-up 2 % settling and 10-90 % rise of DSC and adaptive DSC both below PID's",
         faster),
        ("DSC has markedly less overshoot than PID.",
         "start-up overshoot of DSC and adaptive DSC at most a third of PID's", overshoot),
        ("After the unknown torque step, both adaptive DSC and PID recover quickly.",
         "back within 10 % of the peak deviation for good within 0.5 s, both", recover),
        ("After the torque step PID deviates more than adaptive DSC.",
         "peak |omega - ref| after the step, PID above adaptive DSC", deviates),
        ("The adaptive law takes the torque change in.",
         "steady speed error after the step: adaptive DSC's below a tenth of DSC's", learns),
        ("dV/dt <= 0 along the closed loop (eqs 35-36).",
         "the sampled V never grows, for DSC and adaptive DSC", lyap),
    ]
    return tuple(SweepClaim(claim=c, rule=r, fraction=float(np.mean(x))) for c, r, x in claims)


# ---------------------------------------------------------------------------
# The write stage: figures from the Parquet file, text from reports/data/sweep.json

def _plot_distributions(per: dict[str, dict[str, np.ndarray]]) -> Any:
    fig, axes = new_figure(2, 2, figsize=(9, 6.5))
    for ax, (key, (text, lim)) in zip(axes.ravel(), LIMITS.items(), strict=True):
        data = {c: rows[key].astype(float)[rows["status"] == "ok"] for c, rows in per.items()}
        allv = np.concatenate([v[np.isfinite(v)] for v in data.values()])
        lo, hi = float(np.min(allv)), float(np.max(allv))
        log = key == "final_error_pct"
        if log:
            lo = max(lo, 1e-12)
            bins = np.geomspace(lo, max(hi, lo * 10), 40)
            ax.set_xscale("log")
        else:
            # The few plants far out (a lost loop) go into the last bin, so that the bulk
            # and the limit stay readable.
            hi = min(hi, max(3.0 * lim, float(np.quantile(allv, 0.99))))
            bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 40)
            ax.set_xlim(lo, hi)
        for c, v in data.items():
            ax.hist(np.clip(v[np.isfinite(v)], bins[0], bins[-1]), bins=bins, histtype="step",
                    color=CONTROLLER_COLORS[c], label=c)
        ax.axvline(lim, color="k", ls="--", lw=1)
        ax.set_title(text, fontsize=9)
        ax.set_ylabel("plants")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def _plot_map(per: dict[str, dict[str, np.ndarray]], influence: dict[str, dict[str, float]],
              ) -> tuple[Any, dict[str, list[str]]]:
    from matplotlib.colors import LogNorm

    fig, axes = new_figure(1, 3, figsize=(12, 4), layout="constrained")
    top = {}
    iae = np.concatenate([r["iae"].astype(float) for r in per.values()])
    iae = iae[np.isfinite(iae) & (iae > 0)]
    norm = LogNorm(vmin=float(iae.min()), vmax=float(iae.max()))
    sc = None
    for ax, (c, rows) in zip(axes, per.items(), strict=True):
        best = sorted(influence[c], key=lambda p: (-influence[c][p], p))[:2]
        top[c] = best
        ok = rows["status"] == "ok"
        sc = ax.scatter(rows[best[0]][ok].astype(float), rows[best[1]][ok].astype(float),
                        c=rows["iae"][ok].astype(float), s=6, norm=norm, cmap="viridis")
        bad = ~ok
        if np.any(bad):
            ax.scatter(rows[best[0]][bad].astype(float), rows[best[1]][bad].astype(float),
                       marker="x", color="r", s=12, label="failed")
        ax.set_xlabel(PARAM_LABELS[best[0]], fontsize=8)
        ax.set_ylabel(PARAM_LABELS[best[1]], fontsize=8)
        ax.set_title(c, fontsize=10)
    fig.colorbar(sc, ax=list(axes), shrink=0.9, label="IAE (rad); x: diverged")
    return fig, top


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def section(data: SweepStudy, page: Page) -> str:
    """The report's robustness-sweep section from the sweep product (`SweepStudy`, read
    back from ``sweep.json``) and, for the figures, the results table."""
    per = _by_controller(_columns(page.runs(runs())[SWEEP_DIR]))
    dist = page.figure(_plot_distributions(per), "sweep-distributions.png")
    fig, top = _plot_map(per, data.influence)
    fmap = page.figure(fig, "sweep-map.png")
    ranges = []
    for key, r in data.ranges.items():
        label = PARAM_LABELS.get(key, PARAM_LABELS.get(f"{key}:value", key))
        ranges.append(f"{label} {r.dist} {format_number(r.low, '.3g')} to {format_number(r.high, '.3g')}")
    limits = list(LIMITS)
    rows = [[c, *(_pct(data.fractions[c][k]) for k in limits), _pct(data.fractions[c]["all"]),
             f"{data.status[c].failed}"] for c in CONTROLLERS]
    heads = ["controller", *(LIMITS[k][0] for k in limits), "all four", "failed runs"]
    infl = [[PARAM_LABELS[p], *(format_number(data.influence[c][p], ".2f") for c in CONTROLLERS)]
            for p in PARAM_LABELS if p in data.influence["pid"]]
    worst = []
    for c in CONTROLLERS:
        for w in data.worst[c]:
            pr = w.params
            worst.append([c, w.sample, w.status, format_number(w.iae, ".3g"),
                          format_number(w.final_error_pct, ".3g"),
                          format_number(pr["scenario.torque_steps:value"], ".3g"),
                          format_number(pr["plant.supply_pressure_pa"] / 1e6, ".3g"),
                          format_number(pr["plant.bulk_modulus_pa"] / 1e9, ".3g"),
                          format_number(pr["plant.inertia_kg_m2"] * 1e3, ".3g"),
                          format_number(pr["plant.valve_gain_m2_v"] * 1e7, ".3g")])
    claims = [[c.claim, c.rule, _pct(c.fraction)] for c in data.claims]
    return "\n".join([
        f"## {STUDY.title}",
        "",
        f"`ehvs sweep` over {data.samples} plants (scrambled Sobol, seed {data.seed}) of "
        "the plausible plant set (docs/model.md), each run with PID, DSC and adaptive DSC on "
        f"the torque-step case ({data.runs} runs); the controllers keep their nominal design "
        "model. Ranges "
        f"(independent): {'; '.join(ranges)}. The spec is "
        "`reports/data/robustness-sweep.toml`; `ehvs sweep reports/data/robustness-sweep.toml "
        "--out DIR` gives the same rows.",
        "",
        "Fraction of the plants where each controller meets each part of the specification "
        "(final |error| in % of the reference; 2 % settling of the start-up step; peak "
        "|omega - ref| after the torque step, 1 rad/s being 2.5 % of 40 rad/s):",
        "",
        markdown_table(heads, rows),
        "",
        f"![distributions]({dist})",
        "",
        "Influence: |Spearman rank correlation| of each parameter with the run's IAE. The map "
        "shows each controller's IAE over its two most influential parameters "
        f"({'; '.join(f'{c}: ' + ', '.join(PARAM_LABELS[p] for p in top[c]) for c in CONTROLLERS)}).",
        "",
        markdown_table(["parameter", *CONTROLLERS], infl),
        "",
        f"![map]({fmap})",
        "",
        "The worst plants per controller (diverged first, then the largest IAE; "
        "`ehvs sweep ... --worst K` writes their runs):",
        "",
        markdown_table(["controller", "sample", "status", "IAE rad", "final err %", "T_L after N m",
                "P_s MPa", "beta GPa", "J 1e-3 kg m^2", "K_sv 1e-7 m^2/V"], worst),
        "",
        "The paper's claims that the torque-step case can judge, each as the fraction of the "
        "plants where it holds (all three controllers on the same plant):",
        "",
        markdown_table(["claim", "rule", "holds on"], claims),
        "",
    ])


STUDY = Study(name="sweep", title="Robustness over the plausible plants (sweep)",
              product=SweepStudy, runs=runs, compute=compute, section=section,
              files={"robustness-sweep.toml": SPEC_TOML},
              # committed by `nox -s sensitivity` (Sobol indices, outcomes, remedies)
              inputs=("sobol", "sensitivity"))
