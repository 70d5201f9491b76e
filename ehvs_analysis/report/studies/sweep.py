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
one `STUDY`; its section and figures are written by `sweep_section`, and its failure modes
are a study of their own (`sweep_failures`). Every share carries its Wilson 95 % interval
(`Share`); the Sobol indices come from the committed ``sobol.json`` (``nox -s
sensitivity``), so the report stays within its time on a fresh clone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ...sweep.worst import worst_rows
from ...tables import format_number
from .base import Runs, Study
from .sweep_product import (
    CONTROLLERS,
    LIMITS,
    PARAM_LABELS,
    SPEC_TOML,
    SWEEP_DIR,
    TITLE,
    WORST_K,
    Quantiles,
    RankCorrelation,
    SobolIndex,
    StatusCounts,
    SweepClaim,
    SweepLimit,
    SweepRange,
    SweepRuns,
    SweepStudy,
    WorstPlant,
    by_controller,
    columns,
    robustness_spec,
    share,
    shares,
)
from .sweep_section import section

__all__ = ["STUDY", "compute", "runs"]


def runs() -> list[SweepRuns]:
    """The sweep (one entry: its folder)."""
    return [SweepRuns()]


def _correlation(rows: dict[str, np.ndarray], params: list[str]) -> dict[str, RankCorrelation]:
    """Spearman and partial rank correlation of each parameter with the IAE (finished runs)."""
    from ...sweep.sensitivity import partial_rank_correlation, spearman

    ok = rows["status"] == "ok"
    x = np.column_stack([rows[p][ok].astype(float) for p in params])
    y = rows["iae"][ok].astype(float)
    return {p: RankCorrelation(spearman=float(r), prcc=float(q))
            for p, r, q in zip(params, spearman(x, y), partial_rank_correlation(x, y),
                               strict=True)}


def _sobol(data_dir: Path) -> dict[str, dict[str, dict[str, SobolIndex]]]:
    """The committed Sobol indices (``sobol.json``), typed."""
    import json

    from ...io.json_safe import from_json

    raw = json.loads((Path(data_dir) / "sobol.json").read_text())
    return {c: {o: {p: from_json(SobolIndex, ix) for p, ix in outs.items()}
                for o, outs in raw[c].items()} for c in CONTROLLERS}


def _quantiles(x: np.ndarray) -> Quantiles:
    x = x[np.isfinite(x)]
    if not x.size:
        return Quantiles()
    q = np.quantile(x, [0.05, 0.5, 0.95])
    return Quantiles(p5=float(q[0]), median=float(q[1]), p95=float(q[2]), max=float(x.max()))


def compute(runs: Runs, done: Mapping[str, Any]) -> SweepStudy:
    """Shares meeting the specification, rank correlations and Sobol indices, worst cases
    and the claims per plant."""
    spec = robustness_spec()
    table = runs[SWEEP_DIR]
    cols = columns(table)
    per = by_controller(cols)
    params = [p for p in PARAM_LABELS if p in cols]
    n = spec.samples
    fractions, influence, correlation, quantiles, status = {}, {}, {}, {}, {}
    for c, rows in per.items():
        fractions[c] = shares(rows)
        correlation[c] = _correlation(rows, params)
        influence[c] = {p: abs(r.spearman) for p, r in correlation[c].items()}
        quantiles[c] = {k: _quantiles(rows[k].astype(float)) for k in LIMITS}
        status[c] = StatusCounts(**{s: int(np.sum(rows["status"] == s))
                                    for s in ("ok", "failed", "invalid")})
    worst = {}
    for c, rs in worst_rows(table, WORST_K).items():
        worst[c] = tuple(WorstPlant(sample=r["sample"], status=r["status"],
                                    outcome=r["outcome"], outcome_cause=r["outcome_cause"],
                                    iae=r["iae"], final_error_pct=r["final_error_pct"],
                                    params={p: r[p] for p in params}) for r in rs)
    return SweepStudy(
        samples=n, runs=table.num_rows, method=spec.method, seed=spec.seed,
        spec_sha256=spec.hash,
        ranges={v.key: SweepRange(dist=v.dist, low=v.low, high=v.high) for v in spec.vary},
        limits={k: SweepLimit(text=t, limit=lim) for k, (t, lim) in LIMITS.items()},
        status=status, fractions=fractions, influence=influence,
        quantiles=quantiles, worst=worst, claims=_claims(per), correlation=correlation,
        sobol=_sobol(runs.data_dir),
    )


def _claims(per: dict[str, dict[str, np.ndarray]]) -> tuple[SweepClaim, ...]:
    """The paper's claims that the torque-step case can judge, as fractions of the plants."""
    p, d, a = per["pid"], per["dsc"], per["adaptive-dsc"]
    ok = (p["status"] == "ok") & (d["status"] == "ok") & (a["status"] == "ok")

    def f(name: str, r: dict[str, np.ndarray]) -> np.ndarray:
        return np.nan_to_num(r[name].astype(float), nan=math.inf)

    tracks = ok & (f("final_error_pct", p) < 0.5) & (f("final_error_pct", d) < 0.5) & (
        f("final_error_pct", a) < 0.5)
    settles, rises = ok, ok
    for r in (d, a):
        settles = settles & (f("seg0.settling_time_s", r) < f("seg0.settling_time_s", p))
        rises = rises & (f("seg0.rise_time_s", r) < f("seg0.rise_time_s", p))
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
        ("DSC responds faster than PID: it settles sooner.",
         "start-up 2 % settling of DSC and adaptive DSC both below PID's", settles),
        ("DSC responds faster than PID: it rises sooner.",
         "start-up 10-90 % rise of DSC and adaptive DSC both below PID's", rises),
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
    os_pid = f("seg0.overshoot_pct", p)[ok]
    rise_note = (None if rises.any() else
                 f"decided by the rule: PID's start-up overshoots "
                 f"({format_number(float(np.min(os_pid)), '.3g')}-"
                 f"{format_number(float(np.max(os_pid)), '.3g')} %) and so always rises "
                 "first; a claim that needs rise and settling together would be 0 % whatever "
                 "the settling does, so the two are judged apart")
    notes = {"DSC responds faster than PID: it rises sooner.": rise_note}
    return tuple(SweepClaim(claim=c, rule=r, fraction=share(x), note=notes.get(c))
                 for c, r, x in claims)


STUDY = Study(name="sweep", title=TITLE,
              product=SweepStudy, runs=runs, compute=compute, section=section,
              files={"robustness-sweep.toml": SPEC_TOML},
              # committed by `nox -s sensitivity` (Sobol indices)
              inputs=("sobol",))
