"""The tuning study in the report: every family's Pareto front, today's defaults against it,
and the paper's claims judged on the fronts at matched effort and robustness.

Its inputs are ``reports/data/tuning.json`` (the fronts) and ``tuning_assessments.json``
beside it (today's defaults and the proposed points, assessed); ``nox -s tune`` writes both
(``python -m ehvs_analysis.report.tune``, `ehvs_analysis.report.tune`, with its settings).
Nothing here reruns the optimization or simulates: `compute` compares, `section` (with
`plot_fronts`) draws and writes.

Matched comparison: a *budget* bounds the valve effort (TV(u) under noise) and the
robustness (worst IAE over the plant set); within it, each family's best tracking (IAE)
and best disturbance rejection (torque dip) among its front points is what that family
can do for that effort and robustness. A family with no front point inside a budget
cannot be had for it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ...controllers import ALL_CONTROLLERS, DSC_FAMILY
from ...errors import EhvsError
from ...palette import CONTROLLER_COLORS
from ...tables import format_number, markdown_table
from ...tuning import OBJECTIVES, dominates
from ...tuning.objectives import PLANT_SET_SIZE
from ..figures import new_figure
from ..tune import ASSESSMENTS_NAME, STUDY_SEED, STUDY_SETTINGS
from .base import Page, Runs, Study

__all__ = ["STUDY", "BestPoint", "Budget", "BudgetFamily", "DefaultPoint", "FamilyStanding",
           "Proposal", "TuningClaim", "TuningSettings", "TuningStudy", "plot_fronts",
           "read_assessments", "read_tuning", "tuning_study"]

LABELS = {"iae_rad": "IAE, paper cases (rad)", "torque_dip_rad_s": "torque dip (rad/s)",
          "tv_u_noise_v": "TV(u) under noise (V)", "worst_iae_rad": "worst IAE, plant set (rad)"}
SHORT = {"iae_rad": "IAE", "torque_dip_rad_s": "dip", "tv_u_noise_v": "TV(u)",
         "worst_iae_rad": "worst IAE"}
MATCH = 1.1
"""A budget's caps are today's values times this: matched to within 10 %."""


# ---------------------------------------------------------------------------
# The product's types (``reports/data/tuning_study.json``): frozen, keyword-only. Objectives,
# constraints and gains stay keyed by their names (`OBJECTIVES`, `CONSTRAINTS`, the gains'
# ``--set`` names), as in tuning.json; each objective's unit is in its name.


@dataclass(frozen=True, kw_only=True)
class DefaultPoint:
    """Today's default gains of a family, assessed: objectives, constraints (feasible:
    every one <= 0), and its disk margin alpha."""

    objectives: dict[str, float]
    constraints: dict[str, float]
    feasible: bool
    disk_margin: float


@dataclass(frozen=True, kw_only=True)
class Proposal:
    """A front point proposed in place of today's default (it dominates it): its gains,
    objectives, each objective's change against today's (%), constraints, disk margin."""

    gains: dict[str, float]
    objectives: dict[str, float]
    change_pct: dict[str, float]
    constraints: dict[str, float]
    disk_margin: float


@dataclass(frozen=True, kw_only=True)
class FamilyStanding:
    """One family's front against its default: the front's size, the default, how many
    front points dominate it, the proposal (None: none dominates), and each objective's
    [min, max] on the front (None with an empty front)."""

    front_size: int
    defaults: DefaultPoint
    dominated_by: int
    proposal: Proposal | None
    ranges: dict[str, tuple[float, ...] | None]


@dataclass(frozen=True, kw_only=True)
class BestPoint:
    """A family's best front point within a budget for one objective: that objective's
    value, the point's gains and objectives."""

    value: float
    gains: dict[str, float]
    objectives: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class BudgetFamily:
    """One family within one budget: its front points inside it, its best IAE and best
    torque dip there, its best worst IAE under the effort cap alone (None: no point)."""

    points: int
    best_iae: BestPoint | None
    best_dip: BestPoint | None
    best_worst_iae_effort_only: BestPoint | None


@dataclass(frozen=True, kw_only=True)
class Budget:
    """A budget of the matched comparison: its caps on TV(u) under noise (V) and on the
    worst IAE over the plant set (rad), and each family within it."""

    label: str
    tv_u_noise_v: float
    worst_iae_rad: float
    families: dict[str, BudgetFamily]


@dataclass(frozen=True, kw_only=True)
class TuningClaim:
    """One of the paper's claims at one budget: the metric (a `BudgetFamily` field), the
    family expected worse and better, the verdict, their values' ratio (None: no point, or
    a zero denominator) and the values (None: no point of that family)."""

    claim: str
    budget: str
    metric: str
    worse: str
    better: str
    verdict: str
    ratio: float | None
    values: tuple[float | None, ...]


@dataclass(frozen=True, kw_only=True)
class TuningSettings:
    """How the fronts were searched: population and generations per family, the seed,
    the size of the plant set."""

    population_generations: dict[str, tuple[int, ...]]
    seed: int
    plant_set_size: int


@dataclass(frozen=True, kw_only=True)
class TuningStudy:
    """The tuning-study product (``reports/data/tuning_study.json``, `tuning_study`):
    the families by name, the set coverage between their fronts (row family over column
    family; None for an empty front), the budgets, the claims, the search settings."""

    families: dict[str, FamilyStanding]
    coverage: dict[str, dict[str, float | None]]
    budgets: tuple[Budget, ...]
    claims: tuple[TuningClaim, ...]
    settings: TuningSettings


def read_tuning(data_dir: str | Path) -> dict[str, Any]:
    """``data_dir/tuning.json``; `EhvsError` saying how to make it if it is missing."""
    path = Path(data_dir) / "tuning.json"
    try:
        doc = json.loads(path.read_text())
        doc["families"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EhvsError(f"{path} is missing or not a tuning.json ({type(exc).__name__}); run "
                        "the tuning study first: nox -s tune") from None
    return doc


def _objs(p: dict[str, Any]) -> np.ndarray:
    return np.array([p["objectives"][k] for k in OBJECTIVES])


def _families(tuning: dict[str, Any]) -> list[str]:
    return [f for f in ALL_CONTROLLERS if f in tuning["families"]]


def _within(front: list[dict[str, Any]], effort: float | None, worst: float | None
            ) -> list[dict[str, Any]]:
    return [p for p in front
            if (effort is None or p["objectives"]["tv_u_noise_v"] <= effort)
            and (worst is None or p["objectives"]["worst_iae_rad"] <= worst)]


def _best(points: list[dict[str, Any]], key: str) -> BestPoint | None:
    if not points:
        return None
    p = min(points, key=lambda q: (q["objectives"][key], tuple(_objs(q))))
    return BestPoint(value=p["objectives"][key], gains=p["gains"], objectives=p["objectives"])


def read_assessments(data_dir: str | Path) -> dict[str, Any]:
    """``data_dir/tuning_assessments.json`` (written by ``nox -s tune`` beside tuning.json)."""
    path = Path(data_dir) / ASSESSMENTS_NAME
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise EhvsError(f"{path} is missing or unreadable ({type(exc).__name__}); run the "
                        "tuning study first: nox -s tune") from None


def tuning_study(tuning: dict[str, Any], assessments: dict[str, Any]) -> TuningStudy:
    """Defaults against the fronts, proposals, coverage and the matched comparisons (from the
    two files alone: nothing is simulated here)."""
    names = _families(tuning)
    fams = tuning["families"]
    families: dict[str, FamilyStanding] = {}
    coverage: dict[str, dict[str, float | None]] = {}
    budgets: list[Budget] = []
    defaults: dict[str, dict[str, Any]] = {}
    for name in names:
        front = fams[name]["front"]
        a = assessments[name]
        d = a["defaults"]
        defaults[name] = d["objectives"]
        proposal = None
        if a["proposal"] is not None:
            p = a["proposal"]
            proposal = Proposal(
                gains=p["gains"], objectives=p["objectives"],
                change_pct={k: 100.0 * (p["objectives"][k] - d["objectives"][k])
                            / d["objectives"][k] for k in OBJECTIVES},
                constraints=p["constraints"], disk_margin=p["disk_margin"],
            )
        f = np.array([_objs(p) for p in front]) if front else np.zeros((0, len(OBJECTIVES)))
        families[name] = FamilyStanding(
            front_size=len(front),
            defaults=DefaultPoint(objectives=d["objectives"], constraints=d["constraints"],
                                  feasible=all(v <= 0.0 for v in d["constraints"].values()),
                                  disk_margin=d["disk_margin"]),
            dominated_by=a["dominated_by"],
            proposal=proposal,
            ranges={k: (float(f[:, i].min()), float(f[:, i].max())) if len(f) else None
                    for i, k in enumerate(OBJECTIVES)},
        )
    for a in names:
        coverage[a] = {}
        for b in names:
            if a == b:
                continue
            fb = fams[b]["front"]
            hit = sum(any(dominates(_objs(p), _objs(q)) for p in fams[a]["front"]) for q in fb)
            coverage[a][b] = hit / len(fb) if fb else None
    robust = MATCH * max(defaults[n]["worst_iae_rad"] for n in names)
    efforts = []
    if "pid" in defaults:
        efforts.append(("today's PI effort + 10 %", MATCH * defaults["pid"]["tv_u_noise_v"]))
    dscs = [n for n in DSC_FAMILY if n in names]
    if "pid" in names and dscs:
        # The least effort at which both the PID's and the DSC's fronts have a point as
        # robust as the budget asks.
        reach = [min((p["objectives"]["tv_u_noise_v"] for p in _within(fams[n]["front"], None,
                                                                         robust)), default=None)
                 for n in ("pid", dscs[0])]
        if all(r is not None for r in reach):
            efforts.append(("the least effort at which PID and DSC both have a point",
                            max(reach)))
    if "dsc" in defaults:
        efforts.append(("today's DSC effort + 10 %", MATCH * defaults["dsc"]["tv_u_noise_v"]))
    for label, effort in efforts:
        within: dict[str, BudgetFamily] = {}
        for n in names:
            pts = _within(fams[n]["front"], effort, robust)
            within[n] = BudgetFamily(points=len(pts), best_iae=_best(pts, "iae_rad"),
                                     best_dip=_best(pts, "torque_dip_rad_s"),
                                     best_worst_iae_effort_only=_best(
                                         _within(fams[n]["front"], effort, None), "worst_iae_rad"))
        budgets.append(Budget(label=label, tv_u_noise_v=effort, worst_iae_rad=robust,
                              families=within))
    return TuningStudy(
        families=families, coverage=coverage, budgets=tuple(budgets),
        claims=_claims(budgets, names),
        settings=TuningSettings(
            population_generations={n: tuple(STUDY_SETTINGS[n]) for n in names},
            seed=STUDY_SEED, plant_set_size=PLANT_SET_SIZE),
    )


def compute(runs: Runs, done: Mapping[str, Any]) -> TuningStudy:
    """The tuning study from its two inputs in ``reports/data`` (`tuning_study`)."""
    return tuning_study(read_tuning(runs.data_dir), read_assessments(runs.data_dir))


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("inf")


def _claims(budgets: list[Budget], names: list[str]) -> tuple[TuningClaim, ...]:
    """The paper's claims at each budget where the families compared both have points."""
    claims = []
    specs = [
        ("DSC tracks faster than PID (lower IAE)", "best_iae", "pid", "dsc"),
        ("after the torque step PID deviates more than DSC (larger dip)", "best_dip", "pid", "dsc"),
        ("after the torque step PID deviates more than adaptive DSC", "best_dip", "pid",
         "adaptive-dsc"),
        ("the adaptive law takes the load change in (adaptive DSC's worst IAE over the plant "
         "set below DSC's, at the same effort)", "best_worst_iae_effort_only", "dsc",
         "adaptive-dsc"),
    ]
    for text, key, worse, better in specs:
        if worse not in names or better not in names:
            continue
        for b in budgets:
            bw, bb = getattr(b.families[worse], key), getattr(b.families[better], key)
            ratio: float | None
            if bw is None or bb is None:
                verdict, ratio = ("no point of "
                                  + " or ".join(n for n, v in ((worse, bw), (better, bb)) if v is None)
                                  + " within the budget"), None
            else:
                ratio = _ratio(bw.value, bb.value)
                verdict = "holds" if bb.value < bw.value else "does not hold"
            claims.append(TuningClaim(claim=text, budget=b.label, metric=key,
                                      worse=worse, better=better, verdict=verdict,
                                      ratio=ratio,
                                      values=(None if bw is None else bw.value,
                                              None if bb is None else bb.value)))
    return tuple(claims)


# ---------------------------------------------------------------------------
# Write stage


def plot_fronts(tuning: dict[str, Any], study: TuningStudy) -> Figure:
    """Pairwise projections of every family's front, defaults (stars) and proposals (rings)."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    names = _families(tuning)
    keys = list(OBJECTIVES)
    pairs = [(keys[i], keys[j]) for i in range(len(keys)) for j in range(i + 1, len(keys))]
    fig, axes = new_figure(2, 3, figsize=(13, 8))
    for ax, (kx, ky) in zip(axes.ravel(), pairs, strict=True):
        for n in names:
            front = tuning["families"][n]["front"]
            c = CONTROLLER_COLORS.get(n, "#444444")
            ax.scatter([p["objectives"][kx] for p in front], [p["objectives"][ky] for p in front],
                       s=14, color=c, alpha=0.75, label=f"{n} front" if (kx, ky) == pairs[0] else None)
            d = study.families[n].defaults.objectives
            ax.scatter([d[kx]], [d[ky]], marker="*", s=170, color=c, edgecolor="black",
                       linewidth=0.8, zorder=5,
                       label=f"{n} today's default" if (kx, ky) == pairs[0] else None)
            prop = study.families[n].proposal
            if prop is not None:
                ax.scatter([prop.objectives[kx]], [prop.objectives[ky]], marker="o", s=110,
                           facecolor="none", edgecolor=c, linewidth=1.8, zorder=6)
        for axis, scale, key in ((ax.xaxis, ax.set_xscale, kx), (ax.yaxis, ax.set_yscale, ky)):
            scale("log")
            vals = [p["objectives"][key] for n in names for p in tuning["families"][n]["front"]]
            wide = bool(vals) and math.log10(max(vals) / min(vals)) > 2.5
            axis.set_major_locator(LogLocator(base=10.0, subs=(1.0,) if wide else (1.0, 2.0, 5.0)))
            axis.set_major_formatter(FormatStrFormatter("%g"))
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(LABELS[kx])
        ax.set_ylabel(LABELS[ky])
        ax.grid(True, which="both", alpha=0.3)
    fig.legend(loc="upper center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Pareto fronts, pairwise (every objective minimized; log axes). Rings: a front "
                 "point proposed in place of today's default", y=0.93, fontsize=10)
    fig.subplots_adjust(top=0.85, wspace=0.3, hspace=0.3)
    return fig


def _gains_text(gains: dict[str, float]) -> str:
    return ", ".join(f"`{k}={v:.4g}`" for k, v in sorted(gains.items()))


def _times(a: float, b: float) -> str:
    """'N times lower' wording for a < b."""
    return f"{b / a:.2g} times" if a > 0 else "infinitely"


def _matched_sentences(study: TuningStudy, names: list[str]) -> str:
    """The matched comparison of PID and DSC in words, one sentence per budget."""
    out = []
    for b in study.budgets:
        fam = b.families
        if "pid" not in fam or "dsc" not in fam:
            continue
        p, d = fam["pid"], fam["dsc"]
        head = (f"At TV(u) <= {format_number(b.tv_u_noise_v, '.3g')} V ({b.label}) and worst IAE <= "
                f"{format_number(b.worst_iae_rad, '.3g')} rad")
        if p.best_iae is None or d.best_iae is None:
            missing = [n for n, r in (("PID", p), ("DSC", d)) if r.best_iae is None]
            who = "neither PID nor DSC has a" if len(missing) == 2 else f"{missing[0]} has no"
            out.append(f"{head}, {who} front point: that family cannot be had for that effort "
                       "and robustness together.")
            continue
        pi, di = p.best_iae.value, d.best_iae.value
        pd, dd = p.best_dip.value, d.best_dip.value
        iae = (f"PID's best IAE is {format_number(pi, '.3g')} rad against DSC's {format_number(di, '.3g')} (PID "
               f"{_times(pi, di)} lower)" if pi < di else
               f"DSC's best IAE is {format_number(di, '.3g')} rad against PID's {format_number(pi, '.3g')} (DSC {_times(di, pi)} "
               "lower)")
        dip = (f"DSC's best torque dip is {format_number(dd, '.3g')} rad/s against PID's {format_number(pd, '.3g')} (DSC "
               f"{_times(dd, pd)} smaller)" if dd < pd else
               f"PID's best torque dip is {format_number(pd, '.3g')} rad/s against DSC's {format_number(dd, '.3g')} (PID "
               f"{_times(pd, dd)} smaller)")
        out.append(f"{head}, {iae}, and {dip}.")
    return " ".join(out)


def section(study: TuningStudy, page: Page) -> str:
    """The report's section on the tuning study: the fronts (tuning.json, as ``nox -s tune``
    writes it) and the study (`TuningStudy`, read back from tuning_study.json)."""
    tuning = read_tuning(page.data_dir)
    names = _families(tuning)
    fig = page.figure(plot_fronts(tuning, study), "tuning-fronts.png")
    parts = [
        *_search_lines(tuning, study, names, fig),
        *_default_lines(study.families, names),
        *_matched_lines(study, names),
        *_coverage_lines(study.coverage, names),
    ]
    return "\n".join(parts)


def _search_lines(tuning: dict[str, Any], study: TuningStudy, names: list[str],
                  fig: str) -> list[str]:
    """The section's heading, the objectives, constraints and bounds searched, the fronts'
    figure and their sizes and spans."""
    fams = study.families
    pg = study.settings.population_generations
    bound_rows = []
    for n in names:
        for g, (lo, hi) in tuning["families"][n]["bounds"].items():
            bound_rows.append([n, f"`{g}`", format_number(lo, ".4g"), format_number(hi, ".4g")])
    size_rows = [[n, fams[n].front_size, f"{pg[n][0]} x {pg[n][1]}"]
                 + [f"{format_number(fams[n].ranges[k][0], '.3g')} to {format_number(fams[n].ranges[k][1], '.3g')}"
                    for k in OBJECTIVES] for n in names]
    return [
        f"## {STUDY.title}",
        "",
        "Every comparison above pits a PI tuned by a rule against a DSC tuned by hand. Here "
        "each family is tuned by the same optimizer (pymoo's NSGA-II, seed "
        f"{study.settings.seed}) on the same four objectives, all minimized "
        "(`ehvs_analysis.tuning.evaluate`): **IAE** summed over the three paper cases "
        "(noise-free, nominal plant); the **torque dip**, the peak |omega - ref| after the "
        "torque step; the valve effort **TV(u)** over `torque-step` with realistic noise "
        "(0.1 rad/s, 50 kPa, seed 1); and the **worst IAE** of `torque-step` over a fixed "
        f"set of {study.settings.plant_set_size} plants drawn once (scrambled Sobol) from "
        "docs/model.md's plausible ranges (bulk modulus and valve gain 0.7-1.3x, inertia "
        "0.8-1.2x, leakage 0.5-2x, valve time constant 0.7-1.5 ms, supply 7-14 MPa, load "
        "after the step -0.2 to -2.0 N m), the controllers keeping the nominal model. "
        "Constraints: every run stays finite and the loop linearized at 40 rad/s is stable; "
        f"every paper case ends within 0.5 % of its reference; no run is saturated for more "
        "than 5 % of its samples. Gains searched on a log scale within these bounds (the "
        "others keep their defaults; `ehvs_analysis.tuning.space` says why):",
        "",
        markdown_table(["family", "gain", "low", "high"], bound_rows),
        "",
        f"![Pareto fronts]({fig})",
        "",
        "Front sizes (feasible, mutually non-dominated points among all evaluations of the "
        "run, the most crowded dropped beyond 48; population x generations) and the span of "
        f"each objective on the front. A front from {pg[names[0]][0] * pg[names[0]][1]} "
        "evaluations approximates what a family "
        "can do: a verdict below that a family loses may change with a longer search; one it "
        "wins stands, since the winning point exists.",
        "",
        markdown_table(["family", "points", "population x generations"]
               + [LABELS[k] for k in OBJECTIVES], size_rows),
        "",
    ]


def _default_lines(fams: dict[str, FamilyStanding], names: list[str]) -> list[str]:
    """Today's defaults against their fronts: a table, and per family the proposed point
    that dominates its default, if any."""
    default_rows = []
    for n in names:
        d = fams[n].defaults
        default_rows.append([n] + [format_number(d.objectives[k], '.3g') for k in OBJECTIVES]
                            + [format_number(d.disk_margin, '.3g'), "yes" if d.feasible else "**no**",
                               fams[n].dominated_by])
    parts = [
        "### Today's defaults against their fronts",
        "",
        markdown_table(["family"] + [LABELS[k] for k in OBJECTIVES]
               + ["disk margin alpha", "feasible", "front points dominating it"], default_rows),
        "",
    ]
    for n in names:
        prop = fams[n].proposal
        if prop is None:
            parts.append(f"- **{n}**: no front point dominates today's default; it lies on or "
                         "beyond the front's trade-off, and stays.")
            continue
        ch = ", ".join(f"{SHORT[k]} {prop.change_pct[k]:+.0f} %" for k in OBJECTIVES)
        parts.append(
            f"- **{n}**: {fams[n].dominated_by} front points dominate today's default. "
            f"Proposed (not switched): {_gains_text(prop.gains)}. It changes {ch}; disk "
            f"margin {format_number(prop.disk_margin, '.3g')} (today {format_number(fams[n].defaults.disk_margin, '.3g')}).")
    return parts


def _matched_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """The paper's claims at matched effort and robustness: each budget's best points per
    family, the claims' verdicts, and the comparison in words."""
    parts = ["", "### The paper's claims on the fronts, at matched effort and robustness", "",
             "A budget caps TV(u) under noise and the worst IAE over the plant set (at "
             f"{format_number(study.budgets[0].worst_iae_rad, '.3g') if study.budgets else '–'} rad, "
             "the least robust of today's defaults + 10 %); within it, each family's best IAE "
             "and best torque dip among its front points (two points, possibly different). "
             "The paper's claims are read as the best each family can do within the same "
             "budget; IAE stands for speed (the paper's settling and overshoot are not "
             "objectives here).", ""]
    brows = []
    for b in study.budgets:
        for n in names:
            r = b.families[n]
            brows.append([b.label, format_number(b.tv_u_noise_v, '.3g'), n, r.points,
                          format_number(r.best_iae.value, '.3g') if r.best_iae else "none",
                          format_number(r.best_dip.value, '.3g') if r.best_dip else "none",
                          format_number(r.best_worst_iae_effort_only.value, '.3g')
                          if r.best_worst_iae_effort_only else "none"])
    parts += [markdown_table(["budget", "TV(u) at most (V)", "family", "front points within",
                      "best IAE (rad)", "best dip (rad/s)", "best worst IAE, effort cap only (rad)"],
                     brows), ""]
    crow = []
    for c in study.claims:
        ratio = "–" if c.ratio is None else f"{c.ratio:.3g}"
        vals = " vs ".join(format_number(v, '.3g') for v in c.values)
        crow.append([c.claim, c.budget, f"{c.worse} vs {c.better}: {vals}", ratio, c.verdict])
    parts += [markdown_table(["claim", "budget", "values (first vs second)", "ratio (first / second)",
                      "verdict"], crow), ""]
    parts += [_matched_sentences(study, names), ""]
    return parts


def _coverage_lines(cov: dict[str, dict[str, float | None]], names: list[str]) -> list[str]:
    """Set coverage between the families' fronts, as a table."""
    cov_rows = [[a] + [("–" if a == b else f"{100 * cov[a][b]:.0f} %") for b in names]
                for a in names]
    return ["Set coverage: the share of each column family's front that some point of the "
            "row family's front dominates.", "",
            markdown_table(["front of", *names], cov_rows), ""]


STUDY = Study(name="tuning_study", title="Tuning every family on the same objectives: Pareto fronts",
              product=TuningStudy, compute=compute, section=section,
              inputs=("tuning", "tuning_assessments"))
