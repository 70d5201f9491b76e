"""A pymoo algorithm over a family's gains, evaluated on an executor, seeded and resumable.

Why pymoo's population methods: four objectives and three constraints with expensive,
noise-free, non-differentiable evaluations (each is 20 closed-loop simulations and a
linearization) call for a population method that returns a whole front at once and
handles constraints without penalty weights (Deb's feasibility-first tournament), and
pymoo is their maintained, documented implementation with an ask-and-tell interface, so
the evaluations can run on any executor (a local process pool or a Dask cluster) while
the algorithm stays in this process. `tune` runs NSGA-II by default (``ehvs tune`` and
the single-seed study); ``algorithm=`` chooses another of `ALGORITHMS`.

Which one is better on these four objectives was measured, not assumed (`fronts.
compare_algorithms`: hypervolume of each run's feasible archive on the fixed normalization
of `convergence`, the 16-plant set and the disk-margin floor, population 16 for 10
generations, seeds 1, 2, 3). On ``dsc`` (six gains) SMS-EMOA reached 0.312, 0.459 and
0.371 where NSGA-II reached 0.306, 0.377 and 0.340 (mean 0.381 against 0.341, better on
every seed); on ``pid`` (four gains) NSGA-II reached 0.577, 0.554 and 0.566 where SMS-EMOA
reached 0.581, 0.526 and 0.506 (mean 0.566 against 0.538, better on two seeds of three).
Four objectives are thus not simply NSGA-II's range: the multi-seed study (`fronts`)
keeps the better of the two per family (`fronts.ALGORITHM_OF`), and measures it again at
its own budget.

Determinism: the algorithm draws from its own generator seeded with ``seed``; an
evaluation is a pure function of its gains (`objectives.assess`); so the same seed,
population and generations give the same front on any executor and with any number of
workers.

Resuming: after each generation the checkpoint (JSON, written to a temporary name and
renamed) holds every evaluation so far. A run started on an existing checkpoint replays
it: the algorithm is seeded afresh and each recorded generation is told its recorded
results instead of being evaluated again; since the algorithm is deterministic it asks
for exactly the recorded gains (checked, point by point), and then goes on. A stopped
run continued this way, or a finished one extended to more generations, ends exactly
where one uninterrupted run would.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..errors import EhvsError, ParameterError
from .objectives import CONSTRAINTS, OBJECTIVES, assess_batch, evaluation_fingerprint
from .space import GainBound, decode, encode, family_space

__all__ = [
    "ALGORITHMS",
    "DEFAULT_SEED",
    "Front",
    "FrontPoint",
    "check_checkpoint",
    "check_settings",
    "checkpoint_matches",
    "code_fingerprint",
    "dominates",
    "front_of",
    "initial_population",
    "non_dominated",
    "tune",
    "tuning_document",
    "write_tuning_json",
]

DEFAULT_SEED = 14
"""Seed of the optimizer unless one is given."""
CHECKPOINT_FORMAT = 1
MAX_FRONT_POINTS = 48
"""Most points a front keeps (the least crowded, `front_of`): a dense enough front for the
report's matched comparisons, few enough to re-evaluate every point in the tests."""


class MapExecutor(Protocol):
    """What `tune` needs of an executor: an ordered ``map``."""

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]: ...


@dataclass(frozen=True)
class FrontPoint:
    """One non-dominated, feasible set of gains and its objectives."""

    gains: dict[str, float]
    objectives: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """``{"gains": {...}, "objectives": {...}}``, keys sorted."""
        return {"gains": dict(sorted(self.gains.items())),
                "objectives": {k: self.objectives[k] for k in OBJECTIVES}}


@dataclass(frozen=True)
class Front:
    """A family's Pareto front and how it was found.

    Attributes
    ----------
    family : str
        The controller family.
    bounds : tuple of GainBound
        The search space (`space.FAMILIES`).
    points : list of FrontPoint
        Feasible, mutually non-dominated points among every evaluation of the run, at
        most `MAX_FRONT_POINTS` (`front_of`), sorted by the objectives.
    generations : int
        Generations run: the cap, or where the run's ``stop`` ended it.
    population, seed : int
        The optimizer's settings.
    evaluations : int
        Evaluations made (replayed ones included).
    feasible_evaluations : int
        How many of them met every constraint.
    """

    family: str
    bounds: tuple[GainBound, ...]
    points: list[FrontPoint]
    generations: int
    population: int
    seed: int
    evaluations: int
    feasible_evaluations: int
    replayed_generations: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The family's entry of ``tuning.json``: bounds, objective names, front."""
        return {
            "bounds": {b.name: [b.low, b.high] for b in self.bounds},
            "objectives": list(OBJECTIVES),
            "front": [p.to_dict() for p in self.points],
        }


def dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether objective vector ``a`` Pareto-dominates ``b`` (all minimized)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all(a <= b) and np.any(a < b))


def non_dominated(f: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``f`` that no other row dominates (ties kept once)."""
    f = np.asarray(f, dtype=float)
    keep = []
    seen: set[tuple[float, ...]] = set()
    for i in range(len(f)):
        if any(dominates(f[j], f[i]) for j in range(len(f)) if j != i):
            continue
        key = tuple(f[i])
        if key in seen:
            continue
        seen.add(key)
        keep.append(i)
    return np.array(keep, dtype=np.int64)


class _AssessJob:
    """Executor job: one evaluation (``(family, gains)`` to ``{"objectives", "constraints"}``,
    plain data), or with `batch` several, their runs in one compiled call."""

    def __call__(self, item: tuple[str, dict[str, float]]) -> dict[str, Any]:
        return self.batch([item])[0]

    @staticmethod
    def batch(items: Sequence[tuple[str, dict[str, float]]]) -> list[dict[str, Any]]:
        from ..sweep.engine import warm_up
        from ..sweep.executors import warmed

        warmed(warm_up)  # a cold numba cache: one worker of the host compiles, the others wait
        return [{"objectives": a.objectives, "constraints": a.constraints}
                for a in assess_batch(items)]


_assess_job = _AssessJob()
"""The default evaluator of `tune` (`objectives.assess` on the fixed plant set)."""


@dataclass(frozen=True)
class _Chunk:
    """Executor job: a chunk of a generation's items through ``job.batch`` (picklable)."""

    job: Any

    def __call__(self, items: list[Any]) -> list[Any]:
        return self.job.batch(items)


def _evaluate(executor: MapExecutor, job: Callable[[Any], Any], items: list[Any]) -> list[Any]:
    """``job`` of each item, in order. On an executor that says how many ``workers`` it
    has (`open_executor`'s, and this process), a job with a ``batch`` method (`PlantsJob`,
    the default) gets the items in one chunk per worker, so that each worker runs its
    share of the generation in one compiled call; the results are the same as item by
    item (each run's bits are its own). Other executors get the items one by one."""
    if not (hasattr(job, "batch") and hasattr(executor, "workers")):
        return list(executor.map(job, items))
    chunks = max(1, min(len(items), int(executor.workers)))
    size = -(-len(items) // chunks)
    parts = [items[i:i + size] for i in range(0, len(items), size)]
    return [r for part in executor.map(_Chunk(job), parts) for r in part]


class _SerialExecutor:
    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        return map(fn, items)


def _problem(space: Sequence[GainBound], n_constraints: int = len(CONSTRAINTS)):
    from pymoo.core.problem import Problem

    lo, hi = zip(*(b.x_bounds for b in space), strict=True)
    return Problem(n_var=len(space), n_obj=len(OBJECTIVES), n_ieq_constr=n_constraints,
                   xl=np.array(lo), xu=np.array(hi))


def initial_population(family: str, population: int, seed: int) -> np.ndarray:
    """The first generation: today's defaults (clipped into the bounds), then a Latin
    hypercube (scipy.stats.qmc, seeded) over the rest of the space.

    Starting from the defaults makes sure the search visits them, so that a front point
    near them is found when one improves on them.
    """
    from scipy.stats import qmc

    from .objectives import build_controller

    space = family_space(family)
    ctrl = build_controller(family, {})
    default = {}
    for b in space:
        section, name = b.name.split(".", 1)
        default[b.name] = min(max(float(getattr(getattr(ctrl, section), name)), b.low), b.high)
    lo = np.array([b.x_bounds[0] for b in space])
    hi = np.array([b.x_bounds[1] for b in space])
    rest = qmc.LatinHypercube(d=len(space), seed=seed).random(population - 1)
    return np.vstack([encode(family, default), lo + rest * (hi - lo)])


ALGORITHMS = ("nsga2", "nsga3", "smsemoa", "agemoea")
"""The pymoo algorithms `tune` can run (``algorithm=``): NSGA-II (Deb 2002), NSGA-III
(reference directions, Das-Dennis), SMS-EMOA (hypervolume contribution) and AGE-MOEA
(estimated front geometry)."""


def _algorithm(family: str, space: Sequence[GainBound], population: int, seed: int,
               algorithm: str = "nsga2", sampling: np.ndarray | None = None,
               n_constraints: int = len(CONSTRAINTS)):
    from pymoo.core.termination import NoTermination

    x0 = initial_population(family, population, seed) if sampling is None else sampling
    common = {"pop_size": population, "sampling": x0, "eliminate_duplicates": True, "seed": seed}
    if algorithm == "nsga2":
        from pymoo.algorithms.moo.nsga2 import NSGA2

        algo = NSGA2(**common)
    elif algorithm == "nsga3":
        from pymoo.algorithms.moo.nsga3 import NSGA3
        from pymoo.util.ref_dirs import get_reference_directions

        # The finest Das-Dennis lattice with at most one direction per individual.
        parts = 1
        while math.comb(parts + 1 + len(OBJECTIVES) - 1, len(OBJECTIVES) - 1) <= population:
            parts += 1
        algo = NSGA3(ref_dirs=get_reference_directions("das-dennis", len(OBJECTIVES),
                                                       n_partitions=parts), **common)
    elif algorithm == "smsemoa":
        from pymoo.algorithms.moo.sms import SMSEMOA

        algo = SMSEMOA(n_offsprings=population, **common)
    elif algorithm == "agemoea":
        from pymoo.algorithms.moo.age import AGEMOEA

        algo = AGEMOEA(**common)
    else:
        raise ParameterError(f"algorithm {algorithm!r}; allowed: {', '.join(ALGORITHMS)}")
    algo.setup(_problem(space, n_constraints), termination=NoTermination())
    return algo


def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the library's sources (the report application excluded):
    a checkpoint written by other code is not replayed, since its results could differ."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root).as_posix()
        if rel.startswith("report/"):
            continue
        h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _header(family: str, space: Sequence[GainBound], population: int, seed: int) -> dict[str, Any]:
    from importlib.metadata import version

    __version__ = version("ehvs-analysis")
    return {"code": code_fingerprint(), "format": CHECKPOINT_FORMAT, "family": family, "population": population,
            "seed": seed, "bounds": {b.name: [b.low, b.high, b.log] for b in space},
            "objectives": list(OBJECTIVES), "constraints": list(CONSTRAINTS),
            "package_version": __version__, "evaluation": evaluation_fingerprint()}


def checkpoint_matches(path: str | Path, family: str, population: int, seed: int) -> bool:
    """Whether the checkpoint at ``path`` was written with these settings and this code."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("header") == _header(
        family, family_space(family), population, seed)


def _read_checkpoint(path: Path, header: dict[str, Any]) -> list[list[dict[str, Any]]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        what = "truncated" if isinstance(exc, ValueError) else "unreadable"
        raise EhvsError(f"checkpoint {path} is {what} ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''}); allowed: a checkpoint "
                        "written by ehvs tune, or --fresh to start afresh") from None
    if not isinstance(data, dict) or data.get("header") != header:
        raise EhvsError(f"checkpoint {path} was written for other settings (family, population, "
                        "seed, bounds, version, evaluation or code); allowed: the same settings, "
                        "or --fresh to start afresh")
    gens = data.get("generations")
    if not (isinstance(gens, list) and all(
            isinstance(g, list) and all(isinstance(r, dict) and {"gains", "objectives",
                                                                 "constraints"} <= r.keys()
                                        for r in g) for g in gens)):
        raise EhvsError(f"checkpoint {path} has no readable generations; allowed: a checkpoint "
                        "written by ehvs tune, or --fresh to start afresh")
    return gens


def check_checkpoint(path: str | Path, family: str, population: int, seed: int,
                     header: Mapping[str, Any] | None = None) -> int:
    """Refuse a checkpoint that cannot be replayed, before anything is evaluated.

    Returns the generations it holds (0 when ``path`` does not exist). Raises `EhvsError`
    (one line) for a folder, a path under a file, a truncated or unreadable file, or one
    written for other settings or code.
    """
    from ..io.atomic import check_output_file

    path = check_output_file(path, "--checkpoint")
    if not path.exists():
        return 0
    if header is None:
        header = _header(family, family_space(family), population, seed)
    return len(_read_checkpoint(path, dict(header)))


def _write_checkpoint(path: Path, header: dict[str, Any], gens: list[list[dict[str, Any]]]) -> None:
    from ..io.atomic import atomic_output

    with atomic_output(path) as f:
        f.write(json.dumps({"header": header, "generations": gens}, sort_keys=True).encode())


def check_settings(family: str, generations: int, population: int,
                   seed: int) -> tuple[GainBound, ...]:
    """Raise `ParameterError` for a bad family or setting; return the family's bounds."""
    space = family_space(family)
    for name, v, low in (("generations", generations, 1), ("population", population, 4),
                         ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ParameterError(f"--{name} {v!r}; allowed: an integer >= {low}")
    return space


def tune(
    family: str,
    *,
    generations: int,
    population: int,
    seed: int = DEFAULT_SEED,
    executor: MapExecutor | None = None,
    checkpoint: str | Path | None = None,
    progress: Callable[[int], None] | None = None,
    max_points: int = MAX_FRONT_POINTS,
    algorithm: str = "nsga2",
    stop: Callable[[list[list[dict[str, Any]]]], bool] | None = None,
    evaluator: Callable[[tuple[str, dict[str, float]]], dict[str, Any]] | None = None,
    constraints: Sequence[str] = tuple(CONSTRAINTS),
    sampling: np.ndarray | None = None,
    header_extra: Mapping[str, Any] | None = None,
) -> Front:
    """Run NSGA-II (or ``algorithm``) on a family's gains and return its Pareto front.

    Parameters
    ----------
    family : str
        A name of `space.FAMILIES`.
    generations : int
        Generations, the initial population included (>= 1).
    population : int
        Individuals per generation (>= 4).
    seed : int
        The optimizer's seed.
    executor : object with ``map(fn, items)``, optional
        Where evaluations run (a local pool or a Dask client from
        `ehvs_analysis.sweep.executors.open_executor`); default: in this process.
    checkpoint : path, optional
        JSON file holding every evaluation so far, rewritten after each generation;
        an existing one is replayed and continued (module docstring).
    progress : callable, optional
        Called with the number of evaluations finished (or replayed) after each batch.
    max_points : int
        Most points of the front (see `front_of`).
    algorithm : str
        One of `ALGORITHMS` (default NSGA-II).
    stop : callable, optional
        Termination: called after each generation (replayed ones too) with every
        generation's rows so far (``{"gains", "objectives", "constraints"}``); the run
        ends when it returns True, or after ``generations`` (the cap). It must be a
        function of the rows alone, so that a resumed run stops where the first would.
    evaluator : callable, optional
        Executor job mapping ``(family, gains)`` to ``{"objectives", "constraints"}``
        (picklable; default: `objectives.assess` on the fixed plant set), with the
        constraints named by ``constraints``. One with a ``batch(items)`` method
        returning the results of a list of items (`plants.PlantsJob`, the default) gets
        each generation in one chunk per worker of an executor with ``workers``
        (`_evaluate`).
    constraints : sequence of str
        The constraint names the evaluator returns (default `CONSTRAINTS`).
    sampling : array, optional
        The first generation's variable vectors (default `initial_population`).
    header_extra : mapping, optional
        More settings the checkpoint must match (a custom evaluator's plant set...).

    Returns
    -------
    Front
    """
    space = check_settings(family, generations, population, seed)
    executor = executor if executor is not None else _SerialExecutor()
    job = evaluator if evaluator is not None else _assess_job
    constraints = tuple(constraints)
    header = _header(family, space, population, seed)
    if algorithm != "nsga2" or header_extra or constraints != tuple(CONSTRAINTS):
        header = {**header, "algorithm": algorithm, "constraints": list(constraints),
                  **dict(header_extra or {})}
    path = Path(checkpoint) if checkpoint is not None else None
    if path is not None:
        check_checkpoint(path, family, population, seed, header)
    logged = _read_checkpoint(path, header) if path is not None and path.exists() else []
    algo = _algorithm(family, space, population, seed, algorithm, sampling, len(constraints))
    gens: list[list[dict[str, Any]]] = []
    n_eval = n_feasible = 0
    replayed = 0
    for g in range(max(generations, 0)):
        pop = algo.ask()
        gains = [decode(family, x) for x in pop.get("X")]
        pop.set("X", np.array([encode(family, gs) for gs in gains]))
        if g < len(logged):
            rows = logged[g]
            if [r["gains"] for r in rows] != gains:
                raise EhvsError(f"checkpoint {path} does not replay (generation {g + 1} differs: "
                                "written by other code); allowed: delete it to start afresh")
            replayed += 1
        else:
            results = _evaluate(executor, job, [(family, gs) for gs in gains])
            rows = [{"gains": gs, **r} for gs, r in zip(gains, results, strict=True)]
        f = np.array([[r["objectives"][k] for k in OBJECTIVES] for r in rows])
        c = np.array([[r["constraints"][k] for k in constraints] for r in rows])
        pop.set("F", f, "G", c)
        algo.tell(infills=pop)
        gens.append(rows)
        n_eval += len(rows)
        n_feasible += int(np.sum(np.all(c <= 0.0, axis=1)))
        if path is not None and g >= len(logged):
            _write_checkpoint(path, header, gens)
        if progress is not None:
            progress(len(rows))
        if stop is not None and stop(gens):
            break
    ran = len(gens)
    points = front_of([r for rows in gens for r in rows], max_points)
    if path is not None and len(logged) > ran:
        gens += logged[ran:]  # keep what a longer run found, for a later extension
        _write_checkpoint(path, header, gens)
    return Front(family=family, bounds=space, points=points, generations=ran,
                 population=population, seed=seed, evaluations=n_eval,
                 feasible_evaluations=n_feasible, replayed_generations=replayed)


def front_of(rows: Sequence[Mapping[str, Any]], max_points: int) -> list[FrontPoint]:
    """The front of a set of evaluations: feasible, non-dominated, at most ``max_points``.

    Every evaluation of the run counts (an archive), not only the final population, so a
    point the population lost to crowding is not lost to the front. Beyond
    ``max_points``, the most crowded point (smallest NSGA-II crowding distance over the
    log10 of the objectives, which span decades, normalized by their span on the front)
    is removed, one at a time with the distances recomputed, which keeps the extremes and
    a spread even per decade. Sorted by the objectives, in order.
    """
    unique: dict[tuple[tuple[str, float], ...], Mapping[str, Any]] = {}
    for r in rows:
        if all(v <= 0.0 for v in r["constraints"].values()):
            unique.setdefault(tuple(sorted(r["gains"].items())), r)
    cand = list(unique.values())
    f = np.array([[r["objectives"][k] for k in OBJECTIVES] for r in cand]).reshape(-1, len(OBJECTIVES))
    keep = list(non_dominated(f)) if len(cand) else []
    logf = np.log10(np.maximum(f, 1e-300))
    while len(keep) > max_points:
        d = _crowding(logf[keep])
        keep.pop(int(np.flatnonzero(d == d.min())[-1]))
    points = [FrontPoint(gains=dict(cand[i]["gains"]),
                         objectives={k: float(cand[i]["objectives"][k]) for k in OBJECTIVES})
              for i in keep]
    points.sort(key=lambda p: (tuple(p.objectives[k] for k in OBJECTIVES),
                               tuple(sorted(p.gains.items()))))
    return points


def _crowding(f: np.ndarray) -> np.ndarray:
    """NSGA-II crowding distance of each row of ``f`` (inf at each objective's extremes)."""
    n, m = f.shape
    d = np.zeros(n)
    for j in range(m):
        order = np.argsort(f[:, j], kind="stable")
        span = f[order[-1], j] - f[order[0], j]
        d[order[0]] = d[order[-1]] = np.inf
        if span > 0 and n > 2:
            d[order[1:-1]] += (f[order[2:], j] - f[order[:-2], j]) / span
    return d


def tuning_document(fronts: Mapping[str, Front]) -> dict[str, Any]:
    """``{"families": {FAMILY: {"bounds", "objectives", "front"}}}``, the shape of tuning.json."""
    return {"families": {name: fronts[name].to_dict() for name in fronts}}


def write_tuning_json(path: str | Path, fronts: Mapping[str, Front]) -> Path:
    """Write `tuning_document` to ``path`` (temporary name, then renamed); return the path."""
    from ..io.atomic import atomic_output

    path = Path(path)
    with atomic_output(path) as f:
        f.write((json.dumps(tuning_document(fronts), indent=1, sort_keys=True,
                            allow_nan=False) + "\n").encode())
    return path
