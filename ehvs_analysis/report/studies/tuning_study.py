"""The tuning study in the report: every family's union front over several seeds, how it
converged, what no cheap search improves on, how it holds out of sample, and the paper's
claims as verdict curves over the stated TV(u) caps.

Its inputs are ``reports/data/tuning.json`` (`ehvs_analysis.tuning.fronts.run_fronts`: per
family the seeds, the union front, convergence, the grown plant set, the refinement check,
the held-out validation; the budgets and verdict curves at the top) and
``tuning_assessments.json`` beside it (today's defaults and the proposed points, assessed,
with their held-out checks) and ``tuning_recheck.json`` (each front checked again for cheap
improvements with fresh seeds); ``nox -s tune`` writes all three. Everything the study says about
the search is read from the document itself (its ``settings``, ``seeds``, ``algorithm``,
``evaluations``). Nothing here reruns the optimization or simulates: `compute` summarizes,
`tuning_section.section` (with `tuning_figures`) draws and writes.
"""

from __future__ import annotations

import json
import re
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ...errors import EhvsError
from ...tuning import OBJECTIVES, dominates
from .base import Runs, Study
from .tuning_inputs import (
    RECHECK_NAME,
    families_of,
    front_key,
    outcomes_of,
    read_assessments,
    read_recheck,
    read_tuning,
)
from .tuning_product import (
    ALGORITHM_TRIAL,
    TITLE,
    Budgets,
    ClaimCurve,
    Curve,
    DefaultPoint,
    FamilyStanding,
    HeldOutCheck,
    OutOfSample,
    Proposal,
    Recheck,
    RecheckRow,
    Refinement,
    Search,
    TuningSettings,
    TuningStudy,
)
from .tuning_section import section

__all__ = ["PAPER_CLAIMS", "STUDY", "tuning_study"]

PAPER_CLAIMS = (
    ("DSC tracks better than PID (lower IAE over the paper cases)", "iae_rad", "pid", "dsc"),
    ("DSC settles faster than PID (the paper's measure: settling of the start-up, 2 % band)",
     "settling_s", "pid", "dsc"),
    ("after the torque step PID deviates more than DSC (larger dip)", "torque_dip_rad_s",
     "pid", "dsc"),
    ("after the torque step PID deviates more than adaptive DSC", "torque_dip_rad_s", "pid",
     "adaptive-dsc"),
    ("the adaptive law takes the load change in (adaptive DSC's held-out worst IAE below "
     "DSC's)", "held_out_worst_iae_rad", "dsc", "adaptive-dsc"),
)
"""The paper's claims on the fronts: (claim, verdict-curve measure, family expected worse,
family expected better)."""

_SEEDED = {"better": "holds", "worse": "does not hold"}
_UNION = {"better": "holds on the union", "worse": "does not hold on the union",
          "seeds disagree": "equal on the union"}
"""A stored verdict in words: the expected-better family better (for every seed where the
measure has seed fronts), the other, a tie of the union values (the stored verdict's
"seeds disagree" where there are no seeds)."""
_HELD_OUT = ("worst_iae_rad", "q95_iae_rad", "failed_plants", "tv_u_noise_v", "tv_u_noise_std_v",
             "settling_s", "disk_margin")


def _objs(p: Mapping[str, Any]) -> np.ndarray:
    return np.array([p["objectives"][k] for k in OBJECTIVES])


def _spread(values: Sequence[float]) -> tuple[float, ...]:
    """(min, median, max), NaN for none."""
    if not values:
        return (float("nan"),) * 3
    return (min(values), statistics.median(values), max(values))


def _search(e: Mapping[str, Any]) -> Search:
    front = e["front"]
    f = np.array([_objs(p) for p in front])
    per_seed = [int(e["evaluations"][str(s)]) for s in e["seeds"]]
    grown = e["plants"].get("grown", [])
    return Search(
        seeds=tuple(e["seeds"]), algorithm=e["algorithm"], evaluations=sum(per_seed),
        evaluations_per_seed=(min(per_seed), max(per_seed)),
        converged=sum(1 for v in e["stopped"].values() if v == "converged"),
        seed_hypervolume={s: h[-1][1] for s, h in e["convergence"]["seeds"].items()},
        hypervolume=e["hypervolume"], front_size=len(front),
        front_found=max(len(front), e.get("front_found", 0)), tuned_on=e["plants"]["tuned_on"],
        plants_added=sum(len(r["added"]) for r in grown),
        candidates=max((r["candidates"] for r in grown), default=0),
        ranges={k: (float(f[:, i].min()), float(f[:, i].max())) for i, k in enumerate(OBJECTIVES)},
    )


def _refinement(e: Mapping[str, Any]) -> Refinement | None:
    r = e.get("refinement")
    if r is None:
        return None
    on_front = {json.dumps(p["gains"], sort_keys=True) for p in e["front"]}
    return Refinement(candidates=r["candidates"], perturbations=r["perturbations"],
                      random=r["random"], margin=r["margin"], found=len(r["found"]),
                      merged=sum(json.dumps(c["gains"], sort_keys=True) in on_front
                                 for c in r["found"]),
                      rounds=tuple(x["found"] for x in r.get("rounds", ())),
                      kinds=tuple(x["kind"] for x in r.get("rounds", ()) if "kind" in x),
                      clean=bool(r.get("clean", False)), clean_rounds=int(r.get("clean_rounds", 1)))


def _recheck(e: Mapping[str, Any], r: Mapping[str, Any] | None, name: str) -> Recheck | None:
    """A family's re-check; `EhvsError` if it checked another front than tuning.json's."""
    if r is None:
        return None
    if r["front_of"] != front_key(e["front"]):
        raise EhvsError(f"{RECHECK_NAME} checked another {name} front than tuning.json holds; "
                        "allowed: the re-check of the same fronts: nox -s tune -- --recheck-only")
    rows = tuple(RecheckRow(kind=x["kind"], sigma=x["sigma"], seed=x["seed"],
                            candidates=x["candidates"], found=x["found"], beaten=x["beaten"],
                            rate_upper_95=x["rate_upper_95"]) for x in r["rows"])
    return Recheck(front=r["front"], perturbations=r["perturbations"], margin=r["margin"], rows=rows)


def _out_of_sample(e: Mapping[str, Any]) -> OutOfSample:
    held = [v["objectives"] for v in e["validation"]["front"]]
    tuned = [p["objectives"] for p in e["front"]]
    moves = {}
    for k in OBJECTIVES:
        ratios = [h[k] / t[k] for h, t in zip(held, tuned, strict=True)
                  if h.get(k) is not None and t[k] > 0]
        moves[k] = _spread(ratios)
    spread = [100.0 * h["tv_u_noise_std_v"] / h["tv_u_noise_v"] for h in held
              if h.get("tv_u_noise_v") and h.get("tv_u_noise_std_v") is not None]
    failed = [int(h["failed_plants"]) for h in held if h.get("failed_plants") is not None]
    counts = [outcomes_of(v) for v in e["validation"]["front"]]
    points = runs = None
    if any(c is not None for c in counts):
        names = sorted({o for c in counts if c for o in c})
        points = {o: sum(1 for c in counts if c and c.get(o, 0) > 0) for o in names}
        runs = {o: sum(c.get(o, 0) for c in counts if c) for o in names}
    return OutOfSample(
        moves=moves, tv_spread_pct=_spread(spread)[1:],
        unbounded=sum(1 for h in held if h.get("worst_iae_rad") is None),
        failing_points=sum(1 for n in failed if n > 0), most_failed=max(failed, default=0),
        outcome_points=points, outcome_runs=runs)


def _curves(curves: Mapping[str, Any]) -> dict[str, Curve]:
    out = {}
    for m, c in curves.items():
        low = high = None
        if c.get("seeds"):
            cols = list(zip(*c["seeds"].values(), strict=True))
            low = tuple(min((v for v in col if v is not None), default=None) for col in cols)
            high = tuple(max((v for v in col if v is not None), default=None) for col in cols)
        out[m] = Curve(union=tuple(c["union"]), low=low, high=high)
    return out


def _held_out(v: Mapping[str, Any] | None) -> HeldOutCheck | None:
    if v is None:
        return None
    v = v.get("objectives", v)
    return HeldOutCheck(**{k: v.get(k) for k in _HELD_OUT})


def _standing(a: Mapping[str, Any]) -> tuple[DefaultPoint, int, Proposal | None]:
    d = a["defaults"]
    defaults = DefaultPoint(objectives=d["objectives"], constraints=d["constraints"],
                            feasible=all(v <= 0.0 for v in d["constraints"].values()),
                            disk_margin=d["disk_margin"], held_out=_held_out(a.get("defaults_held_out")))
    proposal = None
    if a.get("proposal") is not None:
        p = a["proposal"]
        proposal = Proposal(
            gains=p["gains"], objectives=p["objectives"],
            change_pct={k: 100.0 * (p["objectives"][k] - d["objectives"][k]) / d["objectives"][k]
                        for k in OBJECTIVES},
            constraints=p["constraints"], disk_margin=p["disk_margin"],
            held_out=_held_out(a.get("proposal_held_out")),
            # An assessments file without the held-out rule proposes what dominates.
            proposed=bool(a.get("proposed", True)), held_out_check=a.get("held_out_check", ""))
    return defaults, int(a["dominated_by"]), proposal


def _not_found(stored: str) -> str:
    """`verdicts.claim`'s "not found in N evaluations: A, M evaluations: B" in short: "not
    found in N evaluations: A", "not found in N evaluations each: A, B" or "not found in N
    evaluations (A), M evaluations (B)"."""
    found = [(f"{int(n):,}", f) for n, f in re.findall(r"(\d+) evaluations: ([\w-]+)", stored)]
    if len({n for n, _ in found}) == 1:
        each = " each" if len(found) > 1 else ""
        return f"not found in {found[0][0]} evaluations{each}: " + ", ".join(f for _, f in found)
    return "not found in " + ", ".join(f"{n} evaluations ({f})" for n, f in found)


def _claims(tuning: Mapping[str, Any], names: Sequence[str]) -> tuple[ClaimCurve, ...]:
    """The paper's claims (`PAPER_CLAIMS`) read from the document's verdict curves' claims."""
    stored = {(c["measure"], tuple(c["families"])): c["better"] for c in tuning["verdicts"]["claims"]}
    curves = tuning["verdicts"]["curves"]
    out = []
    for text, measure, worse, better in PAPER_CLAIMS:
        if worse not in names or better not in names:
            continue
        flip = (measure, (worse, better)) not in stored
        raw = stored[(measure, (better, worse) if flip else (worse, better))]
        seeded = bool(curves[worse][measure].get("seeds")) and bool(curves[better][measure].get("seeds"))
        words = _SEEDED if seeded else _UNION
        verdicts = tuple(words["better"] if v == better else words["worse"] if v == worse
                         else _not_found(v) if v.startswith("not found") else words.get(v, v)
                         for v in raw)
        out.append(ClaimCurve(claim=text, measure=measure, worse=worse, better=better,
                              seeded=seeded, verdicts=verdicts))
    return tuple(out)


def _settings(tuning: Mapping[str, Any], names: Sequence[str]) -> TuningSettings:
    fams = tuning["families"]
    s = fams[names[0]]["settings"]
    v = fams[names[0]]["validation"]
    if any(fams[n]["settings"] != s for n in names):
        raise EhvsError("tuning.json's families were tuned with different settings; allowed: "
                        "one nox -s tune run for every family")
    return TuningSettings(population=s["population"], max_generations=s["max_generations"],
                          stages=s["stages"], stage_generations=s["stage_generations"],
                          period=s["period"], tol=s["tol"], min_generations=s["min_generations"],
                          grow_add=s["grow_add"], front_points=s.get("front_points"),
                          held_out_plants=v["plants"],
                          held_out_seed=v["seed"], noise_seeds=tuple(v["noise_seeds"]))


def tuning_study(tuning: Mapping[str, Any], assessments: Mapping[str, Any],
                 recheck: Mapping[str, Any] | None = None) -> TuningStudy:
    """The study from the three files alone (nothing is simulated here)."""
    names = families_of(tuning)
    fams = tuning["families"]
    curves = tuning["verdicts"]["curves"]
    families = {}
    for n in names:
        defaults, dominated_by, proposal = _standing(assessments[n])
        families[n] = FamilyStanding(search=_search(fams[n]), refinement=_refinement(fams[n]),
                                     out_of_sample=_out_of_sample(fams[n]), defaults=defaults,
                                     dominated_by=dominated_by, proposal=proposal,
                                     curves=_curves(curves[n]),
                                     recheck=_recheck(fams[n], (recheck or {}).get(n), n))
    coverage: dict[str, dict[str, float | None]] = {}
    for a in names:
        coverage[a] = {}
        for b in names:
            if a != b:
                fb = fams[b]["front"]
                hit = sum(any(dominates(_objs(p), _objs(q)) for p in fams[a]["front"]) for q in fb)
                coverage[a][b] = hit / len(fb) if fb else None
    b = tuning["budgets"]
    return TuningStudy(
        families=families, coverage=coverage,
        budgets=Budgets(tv_caps_v=tuple(b["tv_caps_v"]), alpha_floor=b["alpha_floor"],
                        fail_pct=b["fail_pct"]),
        claims=_claims(tuning, names), settings=_settings(tuning, names),
        algorithm_trials=ALGORITHM_TRIAL)


def compute(runs: Runs, done: Mapping[str, Any]) -> TuningStudy:
    """The tuning study from its three inputs in ``reports/data`` (`tuning_study`)."""
    return tuning_study(read_tuning(runs.data_dir), read_assessments(runs.data_dir),
                        read_recheck(runs.data_dir))


STUDY = Study(name="tuning_study", title=TITLE,
              product=TuningStudy, compute=compute, section=section,
              inputs=("tuning", "tuning_assessments", "tuning_recheck"))
