"""The tuning study's section of the report: how the fronts were searched and converged, the
cheap-improvement check, out of sample, the paper's claims as verdicts along the TV(u) caps,
today's defaults and the proposals. Every sentence about the fronts names what it rests on
(seeds, evaluations, plants, the cap)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ...tables import format_number, markdown_table
from ...tuning import OBJECTIVES
from ...tuning.refine import SIGMA
from .base import Page
from .tuning_figures import (
    LABELS,
    plot_convergence,
    plot_fronts,
    plot_out_of_sample,
    plot_verdict_curves,
)
from .tuning_inputs import families_of, read_tuning
from .tuning_product import (
    TITLE,
    Curve,
    FamilyStanding,
    HeldOutCheck,
    TuningStudy,
)

__all__ = ["section"]

SHORT = {"iae_rad": "IAE", "torque_dip_rad_s": "dip", "tv_u_noise_v": "TV(u)",
         "worst_iae_rad": "worst IAE"}
_MEASURE_WORDS = {"iae_rad": "best IAE over the paper cases",
                  "torque_dip_rad_s": "best torque dip",
                  "settling_s": "best settling time of the start-up",
                  "held_out_worst_iae_rad": "best held-out worst IAE"}


def _g(x: Any, spec: str = ".3g") -> str:
    return format_number(x, spec)


def _n(k: int) -> str:
    """An integer with thousands separators."""
    return f"{k:,}"


def _cap(v: float) -> str:
    return f"{v:,.0f}" if v >= 1 else f"{v:g}"


def _seeds_text(seeds: Sequence[int]) -> str:
    return ", ".join(str(s) for s in seeds)


def _basis(fam: FamilyStanding) -> str:
    """What a family's front rests on, in words."""
    s = fam.search
    return (f"{len(s.seeds)} seeds, {_n(s.evaluations)} evaluations, tuned on {s.tuned_on} "
            "plants")


def section(study: TuningStudy, page: Page) -> str:
    """The report's section on the tuning study, from the study (`TuningStudy`, read back
    from tuning_study.json) and, for the figures, tuning.json."""
    tuning = read_tuning(page.data_dir)
    names = families_of(tuning)
    figs = {
        "fronts": page.figure(plot_fronts(tuning, study), "tuning-fronts.png"),
        "convergence": page.figure(plot_convergence(tuning), "tuning-convergence.png"),
        "verdicts": page.figure(plot_verdict_curves(study), "tuning-verdicts.png"),
        "held_out": page.figure(plot_out_of_sample(tuning, study.budgets.fail_pct),
                                "tuning-held-out.png"),
    }
    parts = [
        *_objective_lines(tuning, study, names),
        *_search_lines(tuning, study, names, figs),
        *_refinement_lines(study, names),
        *_recheck_lines(study, names),
        *_held_out_lines(study, names, figs["held_out"]),
        *_verdict_lines(study, names, figs["verdicts"]),
        *_default_lines(study, names),
        *_coverage_lines(study, names),
    ]
    return "\n".join(parts)


def _objective_lines(tuning: dict[str, Any], study: TuningStudy, names: list[str]) -> list[str]:
    """The heading, the objectives and constraints, the bounds searched."""
    first = study.families[names[0]].search
    start = first.tuned_on - first.plants_added
    bound_rows = [[n, f"`{g}`", _g(lo, ".4g"), _g(hi, ".4g")]
                  for n in names for g, (lo, hi) in tuning["families"][n]["bounds"].items()]
    return [
        f"## {TITLE}",
        "",
        "Every comparison above pits a PI tuned by a rule against a DSC tuned by hand. Here "
        "each family is tuned by the same search on the same four objectives, all minimized "
        "(`ehvs_analysis.tuning`): **IAE** summed over the three paper cases (noise-free, "
        "nominal plant; it includes the torque-step response and DSC's boundary-layer "
        "offset, so it is not a measure of speed: the paper's measure, the settling time, "
        "is reported beside it from the held-out runs); the **torque dip**, the peak "
        "|omega - ref| after the torque step; the valve effort **TV(u)** over `torque-step` "
        "with realistic noise (0.1 rad/s, 50 kPa, noise seed 1); and the **worst IAE** of "
        f"`torque-step` over the tuning plants: {start} plants drawn once (scrambled Sobol) "
        "from docs/model.md's plausible ranges (bulk modulus and valve gain 0.7-1.3x, inertia "
        "0.8-1.2x, leakage 0.5-2x, valve time constant 0.7-1.5 ms, supply 7-14 MPa, load "
        "after the step -0.2 to -2.0 N m), grown during the search by the plants of the "
        f"report's robustness sweep ({_n(first.candidates)} candidates) where the front does "
        "worst, the controllers keeping the nominal model. Constraints: every run stays finite and the loop linearized at "
        "40 rad/s is stable; every paper case ends within 0.5 % of its reference; no run is "
        "saturated for more than 5 % of its samples; the balanced disk margin is at least "
        f"alpha = {_g(study.budgets.alpha_floor)} (the budget's floor, below). Gains searched "
        "on a log scale within these bounds (the others keep their defaults; "
        "`ehvs_analysis.tuning.space` says why):",
        "",
        markdown_table(["family", "gain", "low", "high"], bound_rows),
        "",
    ]


def _algorithm_sentence(study: TuningStudy, names: list[str]) -> str:
    trials = []
    for t in study.algorithm_trials:
        ranked = sorted(t.mean_hypervolume.items(), key=lambda kv: -kv[1])
        trials.append(f"on {t.family}, {ranked[0][0]} {_g(ranked[0][1])} against "
                      + ", ".join(f"{a} {_g(v)}" for a, v in ranked[1:]))
    t0 = study.algorithm_trials[0]
    used = ", ".join(f"{n} {study.families[n].search.algorithm}" for n in names)
    untried = [n for n in names if n not in {t.family for t in study.algorithm_trials}]
    rest = (f" ({', '.join(untried)} not measured on their own: their gains hold DSC's six, "
            "and they take DSC's choice)") if untried else ""
    return ("The algorithm is chosen by measured hypervolume, not assumed: each candidate's "
            f"archive after the same budget ({t0.population} individuals x {t0.generations} "
            f"generations, seeds {_seeds_text(t0.seeds)}, `ehvs_analysis.tuning.fronts."
            f"compare_algorithms`), mean over the seeds: {'; '.join(trials)}. Four objectives "
            f"are thus not simply NSGA-II's range. The fronts here ran: {used}{rest}.")


def _seed_words(study: TuningStudy, names: list[str]) -> str:
    seeds = {study.families[n].search.seeds for n in names}
    if len(seeds) == 1:
        (one,) = seeds
        return f"the same {len(one)} seeds ({_seeds_text(one)})"
    return "its own seeds (below)"


def _kept(cap: int | None) -> str:
    if cap is None:
        return "kept whole"
    return (f"kept whole up to {cap} points (beyond, {cap} spread picks: each objective's best, "
            "then the farthest from those chosen; the table above says of how many)")


def _search_lines(tuning: dict[str, Any], study: TuningStudy, names: list[str],
                  figs: dict[str, str]) -> list[str]:
    """How the fronts were searched and converged, and the union fronts."""
    st = study.settings
    conv = tuning["families"][names[0]]["convergence"]
    rows = []
    for n in names:
        s = study.families[n].search
        hv = list(s.seed_hypervolume.values())
        rows.append([n, s.algorithm, _seeds_text(s.seeds), _n(s.evaluations),
                     _n(s.evaluations_per_seed[0]) if len(set(s.evaluations_per_seed)) == 1
                     else f"{_n(s.evaluations_per_seed[0])} to {_n(s.evaluations_per_seed[1])}",
                     f"{s.converged} of {len(s.seeds)}", f"{_g(min(hv))} to {_g(max(hv))}",
                     _g(s.hypervolume), s.front_size if s.front_found == s.front_size
                     else f"{s.front_size} of {_n(s.front_found)}",
                     f"{s.tuned_on - s.plants_added} + {s.plants_added}"])
    range_rows = [[n, study.families[n].search.front_size]
                  + [f"{_g(study.families[n].search.ranges[k][0])} to "
                     f"{_g(study.families[n].search.ranges[k][1])}" for k in OBJECTIVES]
                  for n in names]
    ideal = ", ".join(_g(v) for v in conv["ideal"])
    nadir = ", ".join(_g(v) for v in conv["nadir"])
    return [
        "### How the fronts were searched, and whether they converged",
        "",
        f"Each family is searched from {_seed_words(study, names)}, {st.population} individuals a "
        f"generation, in {st.stages} stages: "
        + ("the first runs " if st.stages == 2 else "each but the last runs ")
        + f"{st.stage_generations} generations; between stages the union of the seeds' fronts runs on the candidate "
        f"plants and the {st.grow_add} where it does worst join the tuning plants; each "
        "later stage starts every seed from its own front, and the last runs until the "
        f"hypervolume of the seed's archive gains less than {_g(st.tol)} over {st.period} "
        f"generations (at least {st.min_generations}), or to the cap of "
        f"{st.max_generations} generations. " + _algorithm_sentence(study, names),
        "",
        f"![Convergence over seeds]({figs['convergence']})",
        "",
        "Hypervolume is taken on one fixed normalization stored in tuning.json, the same for "
        "every family, seed and algorithm: log10 of each objective, mapped from the ideal "
        f"({ideal}) to 0 and the nadir ({nadir}) to 1 (`OBJECTIVES` order), against the "
        f"reference point {_g(conv['reference'][0])} in every objective. Per family: seeds, "
        "evaluations (all seeds, then one seed's), seeds stopped by the convergence rule "
        "(the others at the cap), each seed's last hypervolume, the union front's, its "
        "points and the tuning plants (the first set + those added):",
        "",
        markdown_table(["family", "algorithm", "seeds", "evaluations", "per seed",
                        "converged", "seed hypervolume", "union hypervolume", "union points",
                        "tuning plants"], rows),
        "",
        f"![Union fronts]({figs['fronts']})",
        "",
        "The union front of a family is every point no other point of any seed's last-stage "
        f"archive dominates, {_kept(st.front_points)}, with the refinement's finds; its points "
        "and each objective's span on it:",
        "",
        markdown_table(["family", "points"] + [LABELS[k] for k in OBJECTIVES], range_rows),
        "",
    ]


def _refinement_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """The cheap-improvement check, one line per family."""
    lines = ["### No cheap improvement left", ""]
    for n in names:
        fam = study.families[n]
        r = fam.refinement
        if r is None:
            lines.append(f"- **{n}**: not checked (tuning.json has no refinement record).")
            continue
        each = "a perturbation" if r.perturbations == 1 else f"{r.perturbations} perturbations"
        if r.kinds:
            lines.append(_polished_line(n, fam, r, each))
            continue
        head = (f"- **{n}** ({_basis(fam)}): {_n(r.candidates)} candidates, {each} of each "
                f"front point in log-gain space and {r.random} gain "
                "sets drawn at random inside the bounds, run on the tuning plants")
        if len(r.rounds) > 1:
            head += (f", in {len(r.rounds)} rounds (each perturbing the front grown by the "
                     f"earlier rounds' finds; finds per round: {', '.join(map(str, r.rounds))})")
        head += ":"
        if r.found == 0:
            lines.append(f"{head} none beats a front point by more than "
                         f"{_g(100 * r.margin)} % in every objective.")
        else:
            last = ""
            if r.rounds:
                last = (" The last round found none." if r.rounds[-1] == 0 else
                        f" The last round still found {r.rounds[-1]}: the check does not pass.")
            lines.append(f"{head} {r.found} beat a front point by more than "
                         f"{_g(100 * r.margin)} % in every objective; they were merged into "
                         f"the front before it was validated ({r.merged} of them are on it, "
                         f"the others dominated by the merged front).{last}")
    return [*lines, ""]


def _polished_line(n: str, fam: Any, r: Any, each: str) -> str:
    """The check of a record in sweep, polish and verify rounds (`tuning.fronts._refine`)."""
    whole = [(k, f) for k, f in zip(r.kinds, r.rounds, strict=True) if k != "polish"]
    polished = [f for k, f in zip(r.kinds, r.rounds, strict=True) if k == "polish"]
    text = (f"- **{n}** ({_basis(fam)}): {_n(r.candidates)} candidates in {len(r.rounds)} rounds, "
            f"run on the tuning plants. A sweep ({each} of each front point in log-gain space and "
            f"{r.random} gain sets drawn at random inside the bounds) found {whole[0][1]}")
    if polished:
        text += (f"; {len(polished)} polish rounds, each trying for every find not yet polished a "
                 "pattern move along the step that found it (doubled while it keeps beating) or a "
                 f"poll of {each} around it, found {sum(polished)} more")
    if len(whole) > 1:
        text += (f"; {len(whole) - 1} verification rounds, once no find was left to polish, "
                 f"perturbed the whole front again with fresh seeds and found "
                 f"{', '.join(str(f) for _, f in whole[1:])}")
    text += (f". In all, {r.found} beat a front point by more than {_g(100 * r.margin)} % in every "
             f"objective; they were merged into the front before it was validated ({r.merged} of "
             "them are on it, the others dominated by the merged front).")
    last = "The last round" if r.clean_rounds == 1 else f"The last {r.clean_rounds} rounds"
    if r.clean:
        text += f" {last} over the whole front found none: the check passes on its own rounds"
        return text + (" (the re-check below tries fresh seeds)." if fam.recheck is not None else ".")
    if r.clean_rounds > 1:
        return text + (f" It asks {r.clean_rounds} whole-front rounds in a row to find none; the "
                       f"last {r.clean_rounds} found {', '.join(str(f) for _, f in whole[-r.clean_rounds:])}"
                       ": the check does not pass.")
    return text + (f" The last round over the whole front still found {whole[-1][1]}: the check "
                   "does not pass.")


def _recheck_cell(row: Any) -> str:
    bound = "–" if row.rate_upper_95 is None else f"{_g(100 * row.rate_upper_95, '.2g')} %"
    return f"{row.found} of {_n(row.candidates)} ({row.beaten}; {bound})"


def _recheck_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """The re-check with fresh seeds (`ehvs_analysis.tuning.refine.recheck`): a table and what
    it says about the check above."""
    checked = [n for n in names if study.families[n].recheck is not None]
    if not checked:
        return []
    first = study.families[checked[0]].recheck
    sigmas = [row.sigma for row in first.rows if row.kind == "perturbed"]
    rand = next((row for row in first.rows if row.kind == "random"), None)
    each = "a perturbation" if first.perturbations == 1 else f"{first.perturbations} perturbations"
    seeds = ", ".join(str(row.seed) for row in first.rows)
    own_step = " (the refinement's step)"
    head = ["family", "front points",
            *(f"{_g(sg)} decade{own_step if sg == SIGMA else ''}" for sg in sigmas)]
    if rand is not None:
        head.append(f"{_n(rand.candidates)} random in bounds")
    rows = []
    for n in checked:
        rc = study.families[n].recheck
        rows.append([n, str(rc.front), *(_recheck_cell(row) for row in rc.rows)])
    lines = [
        "### The check again, with fresh seeds", "",
        f"The stored fronts (the refinement's finds merged) perturbed again with seeds no refinement "
        f"round used ({seeds}; `tuning_recheck.json`): {each} of every point at each step size "
        f"(decades of each gain), and gain sets drawn at random inside the bounds, on the tuning "
        f"plants. Each cell: the candidates that beat a front point by more than "
        f"{_g(100 * first.margin)} % in every objective, of those tried; in brackets the front "
        "points so beaten and a one-sided 95 % upper bound on one candidate's chance of it "
        "(Clopper-Pearson):", "",
        markdown_table(head, rows), "",
    ]
    own = [(n, row) for n in checked for row in study.families[n].recheck.rows
           if row.kind == "perturbed" and row.sigma == max(sigmas)]
    beaten = [(n, row) for n, row in own if row.found]
    small = [(n, row) for n in checked for row in study.families[n].recheck.rows
             if row.kind == "perturbed" and row.sigma == min(sigmas)]
    randoms = [row.found for n in checked for row in study.families[n].recheck.rows
               if row.kind == "random"]
    if beaten:
        fams = ", ".join(f"{n} {row.beaten} of {study.families[n].recheck.front}" for n, row in beaten)
        lines.append(
            f"At the step of {_g(max(sigmas))} decade, fresh seeds still beat front points "
            f"({fams}): a clean round above says that its own draws found nothing, not that "
            f"nothing is left; the fronts are not converged to {_g(100 * first.margin)} % in "
            f"every objective. At {_g(min(sigmas))} decade they beat "
            f"{', '.join(f'{n} {row.beaten}' for n, row in small)} points"
            + (f"; random gain sets beat {sum(randoms)}." if randoms else "."))
    else:
        lines.append(f"No fresh perturbation at {_g(max(sigmas))} decade beats a front point: the "
                     "check holds beyond its own rounds" + (
                         f"; random gain sets beat {sum(randoms)}." if randoms else "."))
    lines += ["", "What rests on it: the seeded verdicts below compare each seed's own front, which "
              "neither the refinement's finds nor the re-check's enter; finds like these move the "
              "union lines, the verdicts judged on the union (the held-out measures) and whether a "
              "family has a point within a cap at all."]
    return [*lines, ""]


def _moves(t: tuple[float, ...]) -> str:
    if any(math.isnan(v) for v in t):
        return "–"
    return f"{_g(t[1])} ({_g(t[0])} to {_g(t[2])})"


def _held_out_lines(study: TuningStudy, names: list[str], fig: str) -> list[str]:
    """How each objective moves from tuned to held-out, and which designs fail there."""
    st = study.settings
    rows = []
    for n in names:
        o = study.families[n].out_of_sample
        rows.append([n, study.families[n].search.front_size]
                    + [_moves(o.moves[k]) for k in OBJECTIVES]
                    + [f"{_g(o.tv_spread_pct[0], '.2g')} % (at most "
                       f"{_g(o.tv_spread_pct[1], '.2g')} %)",
                       o.failing_points, o.most_failed, o.unbounded])
    out = [
        "### Out of sample",
        "",
        f"Every point of each union front is run again on {_n(st.held_out_plants)} held-out "
        f"plants (drawn afresh from the same plausible ranges, seed {st.held_out_seed}, a set "
        f"the search never drew from) and on {len(st.noise_seeds)} fresh noise seeds "
        f"({_seeds_text(st.noise_seeds)}; the search used seed 1), "
        "`ehvs_analysis.tuning.validation`. Each column is held-out over tuned, median over "
        "the front points (least to most): the paper cases are noise-free on the nominal "
        "plant, so IAE and dip must repeat; TV(u) is the mean over the fresh noise seeds, "
        "its spread (standard deviation over mean) beside it; the worst IAE moves from the "
        f"tuning plants to the {_n(st.held_out_plants)} held-out ones. A held-out run fails "
        f"when its final error exceeds {_g(study.budgets.fail_pct)} % of the reference or it "
        "leaves its bounds:",
        "",
        markdown_table(["family", "points"] + [f"{SHORT[k]} held-out / tuned" for k in OBJECTIVES]
                       + ["TV(u) spread over noise seeds", "points with a failed plant",
                          "most failed plants of a point", "points without a finite worst IAE"],
                       rows),
        "",
        f"![Out of sample]({fig})",
        "",
    ]
    outcome_rows = [[n, o, study.families[n].out_of_sample.outcome_points[o],
                     _n(study.families[n].out_of_sample.outcome_runs[o])]
                    for n in names if study.families[n].out_of_sample.outcome_points
                    for o in study.families[n].out_of_sample.outcome_points
                    if study.families[n].out_of_sample.outcome_runs[o] > 0]
    if outcome_rows:
        out += ["Outcomes of the held-out runs (the sweep's outcome names): per family and "
                "outcome, the front points with at least one held-out plant of it, and the "
                "plant runs of it over the whole front (outcomes no run had left out):", "",
                markdown_table(["family", "outcome", "front points", "plant runs"],
                               outcome_rows), ""]
    return out


def _runs_of(verdicts: Sequence[str], caps: Sequence[float]) -> list[tuple[str, str]]:
    """Consecutive caps with the same verdict: (verdict, "A V" or "A to B V")."""
    out: list[tuple[str, str]] = []
    i = 0
    while i < len(verdicts):
        j = i
        while j + 1 < len(verdicts) and verdicts[j + 1] == verdicts[i]:
            j += 1
        where = _cap(caps[i]) if i == j else f"{_cap(caps[i])} to {_cap(caps[j])}"
        out.append((verdicts[i], f"{where} V"))
        i = j + 1
    return out


def _claim_sentence(study: TuningStudy, c: Any) -> str:
    caps = study.budgets.tv_caps_v
    fw, fb = study.families[c.worse], study.families[c.better]
    st = study.settings
    if c.seeded:
        basis = (f"{_MEASURE_WORDS[c.measure]} on each seed's own front and the union: "
                 f"{c.worse} {_basis(fw)}; {c.better} {_basis(fb)}; TV(u) as tuned")
    else:
        basis = (f"{_MEASURE_WORDS[c.measure]} on the union front as validated on "
                 f"{_n(st.held_out_plants)} held-out plants, TV(u) the mean over "
                 f"{len(st.noise_seeds)} fresh noise seeds; the held-out runs are of the union "
                 "front, so this verdict is not checked seed by seed")
    runs = "; ".join(f"{v} at {w}" for v, w in _runs_of(c.verdicts, caps))
    return f"- *{c.claim}* ({basis}): {runs}."


def _verdict_lines(study: TuningStudy, names: list[str], fig: str) -> list[str]:
    """The budgets, stated once; the verdict curves; the paper's claims along the caps."""
    b = study.budgets
    caps = ", ".join(_cap(v) for v in b.tv_caps_v)
    head = ["claim", "measure"] + [f"TV(u) <= {_cap(v)} V" for v in b.tv_caps_v]
    rows = [[c.claim, c.measure + ("" if c.seeded else " (union)"), *c.verdicts]
            for c in study.claims]
    return [
        "### The paper's claims as curves over stated budgets",
        "",
        "The budgets are engineering numbers stated once (`ehvs_analysis.tuning.budgets`), "
        "not derived from today's defaults or from the fronts: TV(u) caps of "
        f"{caps} V, half decades across the range the fronts span (a smooth command to one "
        f"chattering between its stops at every sample); the disk-margin floor alpha >= "
        f"{_g(b.alpha_floor)}, a constraint of the search, so every front point meets it; a "
        f"held-out run fails above {_g(b.fail_pct)} % final error. At each cap, a family's "
        "best value of a measure is the least among its front points whose TV(u) is within "
        "the cap. A claim holds at a cap only where the expected-better family's worst seed "
        "beats the other family's best seed (for the held-out measures, which exist for the "
        "union front alone, where its union value is better: marked *on the union*); where "
        "the seeds' bands overlap the seeds disagree; where a family has no point within the "
        "cap, it is not found in its evaluations (all its seeds'), which says nothing about "
        "whether more search would find one.",
        "",
        f"![Verdict curves]({fig})",
        "",
        markdown_table(head, rows),
        "",
        *[_claim_sentence(study, c) for c in study.claims],
        "",
        *_curve_lines(study, names),
    ]


def _curve_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """The verdict curves' numbers: each family's union best per measure and cap, with the
    seeds' range where the measure has seed fronts."""
    caps = study.budgets.tv_caps_v
    rows = []
    for m in _MEASURE_WORDS:
        for n in names:
            cur: Curve = study.families[n].curves[m]
            cells = []
            for k in range(len(caps)):
                u = _g(cur.union[k])
                if cur.low is not None and cur.high is not None and cur.low[k] is not None:
                    u += f" ({_g(cur.low[k])} to {_g(cur.high[k])})"
                cells.append(u)
            rows.append([m, n, *cells])
    merged = any(study.families[n].refinement is not None and study.families[n].refinement.found
                 for n in names)
    note = (" The union can be better than every seed: it holds the refinement's finds, which "
            "no seed's front has." if merged else "")
    return ["The curves' numbers (union front; in brackets the seeds' own fronts, least to "
            "most; – where no point is within the cap)." + note, "",
            markdown_table(["measure", "family"] + [f"<= {_cap(v)} V" for v in caps], rows), ""]


def _check_cells(h: HeldOutCheck | None) -> list[str]:
    if h is None:
        return ["not checked"] + [""] * 5
    return [_g(h.worst_iae_rad), _g(h.q95_iae_rad), _g(h.failed_plants, ".0f"),
            f"{_g(h.tv_u_noise_v)} ± {_g(h.tv_u_noise_std_v, '.2g')}", _g(h.settling_s),
            _g(h.disk_margin)]


def _gains_text(gains: dict[str, float]) -> str:
    return ", ".join(f"`{k}={v:.4g}`" for k, v in sorted(gains.items()))


def _default_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """Today's defaults against the union fronts, the proposals, and their held-out check."""
    st = study.settings
    rows = []
    for n in names:
        f = study.families[n]
        d = f.defaults
        rows.append([n] + [_g(d.objectives[k]) for k in OBJECTIVES]
                    + [_g(d.disk_margin), "yes" if d.feasible else "**no**",
                       f"{f.dominated_by} of {f.search.front_size}"])
    parts = [
        "### Today's defaults against the union fronts, and the proposals",
        "",
        "Today's defaults as assessed beside tuning.json, and how many union-front points "
        "dominate them on the four objectives:",
        "",
        markdown_table(["family"] + [LABELS[k] for k in list(OBJECTIVES)[:-1]]
                       + ["worst IAE, as assessed (rad)", "disk margin alpha", "feasible",
                          "union points dominating it"], rows),
        "",
    ]
    checks = []
    for n in names:
        f = study.families[n]
        prop = f.proposal
        checks.append([n, "today's default", *_check_cells(f.defaults.held_out)])
        if prop is None:
            parts.append(f"- **{n}** ({_basis(f)}): no point is proposed in place of today's "
                         "default, which stays.")
            continue
        checks.append([n, "proposed" if prop.proposed else "candidate, not proposed",
                       *_check_cells(prop.held_out)])
        ch = ", ".join(f"{SHORT[k]} {prop.change_pct[k]:+.0f} %" for k in OBJECTIVES)
        check = f" Held-out check: {prop.held_out_check}." if prop.held_out_check else ""
        point = (f"{_gains_text(prop.gains)}, alpha {_g(prop.disk_margin)} (today "
                 f"{_g(f.defaults.disk_margin)}, the floor {_g(study.budgets.alpha_floor)}); "
                 f"against today's default it changes {ch}")
        if prop.proposed:
            parts.append(f"- **{n}** ({_basis(f)}): proposed (not switched) {point}.{check}")
        else:
            parts.append(f"- **{n}** ({_basis(f)}): nothing is proposed, since the front point "
                         f"dominating today's default by most does not hold out of sample "
                         f"({point}).{check}")
    parts += ["", f"The held-out check of today's defaults and of the candidates, on the "
              f"{_n(st.held_out_plants)} held-out plants and {len(st.noise_seeds)} fresh noise "
              "seeds, before anything is proposed (a candidate is proposed only if it fails no "
              "more held-out plants than today's default and its held-out worst IAE is no "
              "larger):", "",
              markdown_table(["family", "gains", "held-out worst IAE (rad)", "95th percentile "
                              "IAE (rad)", "failed plants", "TV(u) mean ± sd (V)",
                              "settling (s)", "disk margin alpha"], checks), ""]
    return parts


def _coverage_lines(study: TuningStudy, names: list[str]) -> list[str]:
    """Set coverage between the families' union fronts, as a table."""
    cov = study.coverage
    rows = [[a] + [("–" if a == b or cov[a][b] is None else f"{100 * cov[a][b]:.0f} %")
                   for b in names] for a in names]
    basis = "; ".join(f"{n} {_basis(study.families[n])}" for n in names)
    return ["Set coverage between the union fronts (" + basis + "): the share of each column "
            "family's front that some point of the row family's front dominates on the four "
            "objectives as tuned (each family on its own tuning plants).", "",
            markdown_table(["front of", *names], rows), ""]
