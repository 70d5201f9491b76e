"""The tuning study's product (``reports/data/tuning_study.json``): frozen, keyword-only
dataclasses, objectives and gains keyed by their names (as in tuning.json), each unit in
its name. `tuning_study` computes it; `tuning_section` writes it."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ALGORITHM_TRIAL", "TITLE", "AlgorithmTrial", "Budgets", "ClaimCurve", "Curve", "DefaultPoint",
           "FamilyStanding", "HeldOutCheck", "OutOfSample", "Proposal", "Refinement", "Search",
           "TuningSettings", "TuningStudy"]

TITLE = ("Tuning every family on the same objectives: fronts over seeds, held out, judged over "
         "stated budgets")


@dataclass(frozen=True, kw_only=True)
class AlgorithmTrial:
    """A measured choice of algorithm: mean hypervolume (fixed normalization) of each
    algorithm's archive at the same budget, over the seeds, on one family."""

    family: str
    population: int
    generations: int
    seeds: tuple[int, ...]
    mean_hypervolume: dict[str, float]


ALGORITHM_TRIAL = (
    AlgorithmTrial(family="dsc", population=16, generations=10, seeds=(1, 2, 3),
                   mean_hypervolume={"smsemoa": 0.381, "nsga2": 0.341}),
    AlgorithmTrial(family="pid", population=16, generations=10, seeds=(1, 2, 3),
                   mean_hypervolume={"nsga2": 0.566, "smsemoa": 0.538}),
)
"""`ehvs_analysis.tuning.fronts.compare_algorithms` as measured (the optimizer's docstring
has every seed's number): the basis of `fronts.ALGORITHM_OF`."""


@dataclass(frozen=True, kw_only=True)
class Budgets:
    """The engineering budgets the fronts are judged against (`ehvs_analysis.tuning.budgets`,
    as tuning.json records them): TV(u) caps (V), the disk-margin floor, the failure line."""

    tv_caps_v: tuple[float, ...]
    alpha_floor: float
    fail_pct: float


@dataclass(frozen=True, kw_only=True)
class TuningSettings:
    """How every family was searched (tuning.json's ``settings``, the same for each): the
    population, the generations' cap, the stages and their generations, the convergence
    rule (hypervolume gain below ``tol`` over ``period`` generations, at least
    ``min_generations``), the plants added per growth, the cap on a union front's points
    (None: none), and the held-out check's plants, plant seed and noise seeds."""

    population: int
    max_generations: int
    stages: int
    stage_generations: int
    period: int
    tol: float
    min_generations: int
    grow_add: int
    front_points: int | None
    held_out_plants: int
    held_out_seed: int
    noise_seeds: tuple[int, ...]


@dataclass(frozen=True, kw_only=True)
class Search:
    """One family's search: its seeds and algorithm, evaluations (all seeds, and the least
    and most of one seed), the seeds stopped by convergence (the others at the cap), each
    seed's last hypervolume and the union front's, the union front's size (kept, and found
    before the cap on its points), the plants it was tuned on (in all, added, from how many
    candidates), each objective's [min, max] on the front."""

    seeds: tuple[int, ...]
    algorithm: str
    evaluations: int
    evaluations_per_seed: tuple[int, ...]
    converged: int
    seed_hypervolume: dict[str, float]
    hypervolume: float
    front_size: int
    front_found: int
    tuned_on: int
    plants_added: int
    candidates: int
    ranges: dict[str, tuple[float, ...]]


@dataclass(frozen=True, kw_only=True)
class Refinement:
    """The cheap-improvement check of a front: candidates tried (perturbed front points and
    random in-bounds gains), the margin, how many beat a front point by it in every
    objective, and how many of those are on the stored front (merged)."""

    candidates: int
    perturbations: int
    random: int
    margin: float
    found: int
    merged: int
    rounds: tuple[int, ...] = ()
    """Finds per round (each round perturbs the front the earlier rounds' finds joined);
    empty for a one-round record."""
    kinds: tuple[str, ...] = ()
    """Each round's kind (``sweep``, ``polish``, ``verify``: `ehvs_analysis.tuning.fronts._refine`);
    empty for a record of rounds that all perturb the whole front."""
    clean: bool = False
    """Whether the last ``clean_rounds`` rounds over the whole front found nothing."""
    clean_rounds: int = 1
    """Whole-front rounds in a row the check asks to find nothing."""


@dataclass(frozen=True, kw_only=True)
class OutOfSample:
    """The union front re-evaluated on held-out plants and fresh noise seeds: for each
    objective the (min, median, max) over front points of held-out / tuned; TV(u)'s spread
    over the noise seeds (standard deviation / mean, %, median and max over the points);
    front points with a non-finite held-out worst IAE; points with a failed plant, the
    most failed plants of one point; per outcome (when recorded) the points with at least
    one held-out plant of it and the plant runs of it in all."""

    moves: dict[str, tuple[float, ...]]
    tv_spread_pct: tuple[float, ...]
    unbounded: int
    failing_points: int
    most_failed: int
    outcome_points: dict[str, int] | None
    outcome_runs: dict[str, int] | None


@dataclass(frozen=True, kw_only=True)
class Curve:
    """A verdict curve at the TV(u) caps: the union front's best, and the band over the
    seeds' own fronts (None: the measure has no seed fronts); None where no point is in."""

    union: tuple[float | None, ...]
    low: tuple[float | None, ...] | None
    high: tuple[float | None, ...] | None


@dataclass(frozen=True, kw_only=True)
class HeldOutCheck:
    """A gain set on the held-out plants (`ehvs_analysis.tuning.validation`): worst and 95th
    percentile IAE (rad), failed plants, TV(u) mean and spread over the noise seeds (V),
    settling (s), disk margin."""

    worst_iae_rad: float | None
    q95_iae_rad: float | None
    failed_plants: float | None
    tv_u_noise_v: float | None
    tv_u_noise_std_v: float | None
    settling_s: float | None
    disk_margin: float | None


@dataclass(frozen=True, kw_only=True)
class DefaultPoint:
    """Today's default gains of a family, assessed: objectives, constraints (feasible:
    every one <= 0), its disk margin alpha, and its held-out check (None: not in the file)."""

    objectives: dict[str, float]
    constraints: dict[str, float]
    feasible: bool
    disk_margin: float
    held_out: HeldOutCheck | None


@dataclass(frozen=True, kw_only=True)
class Proposal:
    """The front point that dominates today's default by most: its gains, objectives, each
    objective's change against today's (%), constraints, disk margin, held-out check,
    whether it is proposed (it holds out of sample) and the check in words."""

    gains: dict[str, float]
    objectives: dict[str, float]
    change_pct: dict[str, float]
    constraints: dict[str, float]
    disk_margin: float
    held_out: HeldOutCheck | None
    proposed: bool
    held_out_check: str


@dataclass(frozen=True, kw_only=True)
class RecheckRow:
    """One draw of the re-check (`ehvs_analysis.tuning.refine.recheck`): perturbations of
    every front point at one step size (``sigma`` decades) or random in-bounds gains (None)."""

    kind: str
    sigma: float | None
    seed: int
    candidates: int
    found: int
    """Candidates that beat a front point by the margin in every objective."""
    beaten: int
    """Front points some find beats."""
    rate_upper_95: float | None


@dataclass(frozen=True, kw_only=True)
class Recheck:
    """The front checked again for cheap improvements with fresh seeds (``tuning_recheck.json``)."""

    front: int
    perturbations: int
    margin: float
    rows: tuple[RecheckRow, ...]


@dataclass(frozen=True, kw_only=True)
class FamilyStanding:
    """One family: its search, the refinement check (None: not run), out of sample, today's
    default, the front points dominating it, the proposal (None: none), its verdict curves
    by measure."""

    search: Search
    refinement: Refinement | None
    out_of_sample: OutOfSample
    defaults: DefaultPoint
    dominated_by: int
    proposal: Proposal | None
    curves: dict[str, Curve]
    recheck: Recheck | None = None
    """The re-check with fresh seeds (None: tuning_recheck.json has no entry for it)."""


@dataclass(frozen=True, kw_only=True)
class ClaimCurve:
    """One of the paper's claims along the TV(u) caps: the measure, the family expected
    worse and better, whether the verdict checks every seed (else the union front alone:
    a held-out measure), and the verdict at each cap: ``holds``, ``does not hold``, ``seeds
    disagree`` (``holds on the union``, ``does not hold on the union``, ``equal on the
    union`` where not seeded) or ``not found in N evaluations: FAMILY``."""

    claim: str
    measure: str
    worse: str
    better: str
    seeded: bool
    verdicts: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class TuningStudy:
    """The tuning-study product: the families by name, the set coverage between their
    union fronts (row over column; None for an empty front), the budgets, the claims, the
    search settings, the measured algorithm choice."""

    families: dict[str, FamilyStanding]
    coverage: dict[str, dict[str, float | None]]
    budgets: Budgets
    claims: tuple[ClaimCurve, ...]
    settings: TuningSettings
    algorithm_trials: tuple[AlgorithmTrial, ...]
