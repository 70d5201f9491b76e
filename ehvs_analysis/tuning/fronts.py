"""Fronts that hold: several seeds per family, each run to convergence, on a growing plant set.

`tune_family` runs `optimizer.tune` for every seed of `FrontSettings.seeds` in stages:

1. Stage 0 runs ``stage_generations`` generations on `objectives.plant_set` (16 plants).
2. Between stages, `plants.grow_plants` takes the union of the seeds' fronts, runs
   representative points on the candidate pool (the report's robustness sweep, 1,024
   plausible plants) and adds the plants where they do worst: the robustness objective
   sees the tails.
3. Every later stage starts each seed from its own previous front (filled up with a Latin
   hypercube) on the grown set; the last stage runs until `convergence.HypervolumeTermination`
   says it has converged, or to ``max_generations``.

`run_fronts` then checks the front for cheap improvements (`refine`, `_refine`): a sweep
perturbs every front point and draws random gains; a candidate that beats a front point by
more than 1 % in every objective joins the front, and is polished (pattern moves along the
step that found it, polls around it) while that keeps finding; once nothing is left to
polish, a verification round perturbs the whole front again with fresh seeds, until
``refine_clean`` in a row find none (``refine_rounds`` whole-front rounds at most; the record
lists every round and its ``kind``, and ``clean`` says whether the check ended so). Every evaluation meets the disk-margin floor (`budgets.ALPHA_FLOOR`, a constraint of
`plants.PlantsJob`). The family's front is the non-dominated union of the seeds' last-stage
archives, kept whole up to ``front_points`` (200) and otherwise the ``front_points`` spread
picks of `plants.representatives` (``front_found`` says how many the union had). Each seed's hypervolume against evaluations (fixed normalization,
`convergence.NORMALIZATION`) is recorded; the front is then re-evaluated out of sample
(`validation.validate`) and the verdict curves drawn (`verdicts`).

Resuming: each stage of each seed checkpoints after every generation (``CHECKPOINTS/FAMILY/
stage{S}-seed{SEED}.json``), and each grown plant set is written once (``plants-stage{S}.json``);
a stopped run started again replays them and goes on, ending where one uninterrupted run would.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EhvsError, ParameterError
from .convergence import (
    NORMALIZATION,
    HypervolumeTermination,
    archive_hypervolume,
    nondominated_mask,
)
from .objectives import OBJECTIVES, PlantCase, plant_set
from .optimizer import ALGORITHMS, Front, FrontPoint, check_settings, initial_population, tune
from .plants import (
    GROWN_CONSTRAINTS,
    PlantsJob,
    grow_plants,
    plants_fingerprint,
    plants_from_json,
    plants_to_json,
    representatives,
    sweep_plants,
)
from .space import FAMILIES, encode, family_space

__all__ = ["ALGORITHM_OF", "MIN_PLANTS", "MIN_SEEDS", "FrontSettings", "check_document", "compare_algorithms", "main",
           "tune_family", "union_front", "write_fronts_json"]

ALGORITHM_OF = {"pid": "nsga2", "dsc": "smsemoa", "adaptive-dsc": "smsemoa", "kf-dsc": "smsemoa"}
"""Each family's algorithm when `FrontSettings.algorithm` is None: the better by measured
hypervolume at the same budget (`compare_algorithms`, the optimizer's docstring) on pid
and dsc; adaptive-dsc and kf-dsc, whose spaces hold dsc's six gains, take dsc's (not
measured on their own)."""
MIN_SEEDS = 5
"""Seeds per family the committed study must have."""
MIN_PLANTS = 1000
"""Held-out plants the committed study's validation must have."""


@dataclass(frozen=True)
class FrontSettings:
    """How each family is tuned (the defaults are the report's study)."""

    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    population: int = 32
    max_generations: int = 60
    algorithm: str | None = None
    stages: int = 2
    stage_generations: int = 10
    grow_add: int = 8
    grow_points: int = 8
    period: int = 5
    tol: float = 2e-3
    min_generations: int = 10
    validation_plants: int = 1024
    front_points: int = 200
    refine_perturbations: int = 1
    refine_random: int = 40
    refine_rounds: int = 1
    refine_polish: int = 8
    refine_clean: int = 1
    """Whole-front rounds in a row that must find nothing for the check to be clean."""

    def check(self) -> None:
        """`ParameterError` naming the first bad setting."""
        for name in ("population", "max_generations", "stages", "stage_generations", "grow_add",
                     "grow_points", "period", "min_generations", "validation_plants",
                     "refine_perturbations", "refine_random", "refine_rounds", "refine_polish", "refine_clean",
                     "front_points"):
            v = getattr(self, name)
            low = 4 if name == "population" else (
                0 if name in ("validation_plants", "refine_perturbations", "refine_random") else 1)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ParameterError(f"{name} {v!r}; allowed: an integer >= {low}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ParameterError(f"seeds {list(self.seeds)!r}; allowed: distinct integers >= 0")
        if self.algorithm is not None and self.algorithm not in ALGORITHMS:
            raise ParameterError(f"algorithm {self.algorithm!r}; allowed: {', '.join(ALGORITHMS)}")
        if not self.tol >= 0.0:
            raise ParameterError(f"tol {self.tol!r}; allowed: a number >= 0")


def _points_objectives(points: Sequence[FrontPoint]) -> np.ndarray:
    return np.array([[p.objectives[k] for k in OBJECTIVES] for p in points]).reshape(-1, len(OBJECTIVES))


def union_front(fronts: Mapping[int, Sequence[FrontPoint]]) -> tuple[list[FrontPoint], list[list[int]]]:
    """The non-dominated union of the seeds' fronts, each point once, sorted by objectives,
    with the seeds that found each point."""
    seen: dict[tuple, tuple[FrontPoint, list[int]]] = {}
    for seed, pts in fronts.items():
        for p in pts:
            key = tuple(sorted(p.gains.items()))
            if key in seen:
                seen[key][1].append(seed)
            else:
                seen[key] = (p, [seed])
    cand = list(seen.values())
    f = _points_objectives([c[0] for c in cand])
    keep = np.flatnonzero(nondominated_mask(f)) if len(cand) else []
    out = sorted((cand[i] for i in keep), key=lambda c: (
        tuple(c[0].objectives[k] for k in OBJECTIVES), tuple(sorted(c[0].gains.items()))))
    return [c[0] for c in out], [sorted(c[1]) for c in out]


def _seeded_sampling(family: str, points: Sequence[FrontPoint], population: int, seed: int) -> np.ndarray:
    """A later stage's first generation: the seed's previous front (spread picks if larger
    than the population), then Latin-hypercube points."""
    idx = representatives(_points_objectives(points), population) if len(points) > population \
        else list(range(len(points)))
    x = [encode(family, points[i].gains) for i in idx]
    fill = initial_population(family, population, seed)[1:1 + population - len(x)]
    return np.vstack([*x, fill]) if x else fill


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise EhvsError(f"{path} is unreadable ({exc}); allowed: a file this study wrote, or "
                        "delete it to start afresh") from None


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _grown(family: str, stage: int, union: Sequence[FrontPoint], plants: tuple[PlantCase, ...],
           candidates: Sequence[PlantCase], settings: FrontSettings, executor: Any,
           ckdir: Path | None) -> tuple[tuple[PlantCase, ...], dict[str, Any]]:
    """The plant set of ``stage`` (> 0), from its file when an earlier run wrote it."""
    path = ckdir / f"plants-stage{stage}.json" if ckdir is not None else None
    if path is not None and path.exists():
        data = _read_json(path)
        if data.get("from") == plants_fingerprint(plants):
            return plants_from_json(data["plants"]), data["record"]
    grown, record = grow_plants(family, [p.gains for p in union], _points_objectives(union), plants,
                                candidates, add=settings.grow_add, points=settings.grow_points,
                                executor=executor)
    if path is not None:
        _write_json(path, {"from": plants_fingerprint(plants), "plants": plants_to_json(grown),
                           "record": record})
    return grown, record


def tune_family(family: str, settings: FrontSettings = FrontSettings(), *, executor: Any = None,
                checkpoints: str | Path | None = None, candidates: Sequence[PlantCase] | None = None,
                progress: Any = None, log: Any = None) -> dict[str, Any]:
    """Tune one family over every seed (module docstring); its tuning.json entry.

    Returns
    -------
    dict
        ``bounds``, ``objectives``, ``front`` (every union point: ``gains``, ``objectives``),
        ``front_seeds`` (the seeds that found each point), ``front_found`` (the union's
        size before the ``front_points`` cap), ``seeds``, ``convergence``
        (``ideal``, ``nadir``, ``log``, ``reference``, ``seeds``: ``{SEED: [[evaluations,
        hypervolume], ...]}`` of the last stage, evaluations counted from the run's start),
        ``hypervolume`` (of the union), ``evaluations`` (per seed), ``generations`` (per
        seed and stage), ``stopped`` (per seed: ``"converged"`` or ``"cap"``), ``plants``
        (the final set and how it grew), ``seed_fronts`` (each seed's last-stage front,
        objectives only, for the seed bands), ``algorithm`` and ``settings``.
    """
    settings.check()
    space = family_space(family)
    algorithm = settings.algorithm or ALGORITHM_OF[family]
    check_settings(family, settings.max_generations, settings.population, settings.seeds[0])
    ckdir = Path(checkpoints) / family if checkpoints is not None else None
    plants = plant_set()
    grow_records = []
    evaluations = dict.fromkeys(settings.seeds, 0)
    generations: dict[int, list[int]] = {s: [] for s in settings.seeds}
    prev: dict[int, list[FrontPoint]] = {}
    history: dict[int, list[list[float]]] = {}
    stopped: dict[int, str] = {}
    for stage in range(settings.stages):
        last = stage == settings.stages - 1
        if stage > 0:
            start = time.perf_counter()
            union, _ = union_front(prev)
            pool = candidates if candidates is not None else sweep_plants()
            plants, record = _grown(family, stage, union, plants, pool, settings, executor, ckdir)
            grow_records.append(record)
            if log is not None:
                log(f"{family} stage {stage}: {len(record['added'])} plants added from "
                    f"{record['candidates']} candidates x {record['points']} front points in "
                    f"{time.perf_counter() - start:.0f} s")
        job = PlantsJob(plants)
        extra = {"plants": plants_fingerprint(plants), "stage": stage}
        for seed in settings.seeds:
            term = HypervolumeTermination(period=settings.period, tol=settings.tol,
                                          min_generations=settings.min_generations,
                                          offset=evaluations[seed])
            cap = settings.max_generations if last else settings.stage_generations
            sampling = None if stage == 0 else _seeded_sampling(family, prev[seed], settings.population, seed)
            ck = ckdir / f"stage{stage}-seed{seed}.json" if ckdir is not None else None
            start = time.perf_counter()
            front: Front = tune(family, generations=cap, population=settings.population, seed=seed,
                                executor=executor, checkpoint=ck, progress=progress,
                                max_points=10**9, algorithm=algorithm,
                                stop=term if last else None, evaluator=job,
                                constraints=GROWN_CONSTRAINTS, sampling=sampling, header_extra=extra)
            evaluations[seed] += front.evaluations
            generations[seed].append(front.generations)
            prev[seed] = front.points
            if last:
                history[seed] = term.history
                stopped[seed] = "cap" if front.generations >= cap else "converged"
            if log is not None:
                log(f"{family} stage {stage} seed {seed}: {front.generations} generations, "
                    f"{len(front.points)} front points, {front.evaluations} evaluations in "
                    f"{time.perf_counter() - start:.0f} s")
    union, origin = union_front(prev)
    found = len(union)
    if found > settings.front_points:  # spread picks, in the union's order
        keep = sorted(representatives(_points_objectives(union), settings.front_points))
        union, origin = [union[i] for i in keep], [origin[i] for i in keep]
    rows = [{"objectives": p.objectives, "constraints": {}} for p in union]
    return {
        "bounds": {b.name: [b.low, b.high] for b in space},
        "objectives": list(OBJECTIVES),
        "front": [p.to_dict() for p in union],
        "front_seeds": origin,
        "front_found": found,
        "seeds": list(settings.seeds),
        "algorithm": algorithm,
        "convergence": {**NORMALIZATION.to_dict(),
                        "seeds": {str(s): history[s] for s in settings.seeds}},
        "hypervolume": archive_hypervolume(rows),
        "evaluations": {str(s): evaluations[s] for s in settings.seeds},
        "generations": {str(s): generations[s] for s in settings.seeds},
        "stopped": {str(s): stopped[s] for s in settings.seeds},
        "plants": {"tuned_on": len(plants), "grown": grow_records,
                   "set": plants_to_json(plants)},
        "seed_fronts": {str(s): [p.objectives for p in prev[s]] for s in settings.seeds},
        "settings": _settings_json(settings),
    }


def compare_algorithms(family: str, algorithms: Sequence[str], seeds: Sequence[int], *, population: int,
                       generations: int, executor: Any = None) -> dict[str, dict[str, float]]:
    """Hypervolume (`convergence.NORMALIZATION`) of each algorithm's archive after the same
    budget (``population`` x ``generations`` evaluations, the 16-plant set, the margin floor)
    for each seed: ``{ALGORITHM: {SEED: hypervolume}}``."""
    job = PlantsJob(plant_set())
    out: dict[str, dict[str, float]] = {}
    for alg in algorithms:
        out[alg] = {}
        for seed in seeds:
            term = HypervolumeTermination(period=generations + 1, min_generations=generations + 1)
            tune(family, generations=generations, population=population, seed=seed, executor=executor,
                 max_points=10**9, algorithm=alg, stop=term, evaluator=job,
                 constraints=GROWN_CONSTRAINTS, header_extra={"plants": plants_fingerprint(plant_set())})
            out[alg][str(seed)] = term.history[-1][1]
    return out


def check_document(doc: Mapping[str, Any], *, min_seeds: int = MIN_SEEDS,
                   min_plants: int = MIN_PLANTS) -> list[str]:
    """What is wrong with a tuning.json written by `write_fronts_json` (empty when nothing):
    the issue's shape, at least ``min_seeds`` seeds and ``min_plants`` held-out plants per
    family, one validation entry per front point, no front point dominating another."""
    problems = []
    fams = doc.get("families") if isinstance(doc, Mapping) else None
    if not isinstance(fams, Mapping) or not fams:
        return ["no 'families'"]
    for name, e in fams.items():
        where = f"families.{name}"
        missing = [k for k in ("bounds", "objectives", "front", "seeds", "convergence", "validation")
                   if k not in e]
        if missing:
            problems.append(f"{where} lacks {', '.join(missing)}")
            continue
        if e["objectives"] != list(OBJECTIVES):
            problems.append(f"{where}.objectives is {e['objectives']}, not {list(OBJECTIVES)}")
        front = e["front"]
        if not front or any(set(p) != {"gains", "objectives"} or set(p["objectives"]) != set(OBJECTIVES)
                            or set(p["gains"]) != set(e["bounds"]) for p in front):
            problems.append(f"{where}.front: each point needs gains (the bounds' names) and objectives")
            continue
        seeds = e["seeds"]
        if len(seeds) < min_seeds:
            problems.append(f"{where}.seeds: {len(seeds)} seeds, fewer than {min_seeds}")
        conv = e["convergence"]
        m = len(OBJECTIVES)
        for k in ("ideal", "nadir", "reference"):
            if not (isinstance(conv.get(k), list) and len(conv[k]) == m):
                problems.append(f"{where}.convergence.{k}: a list of {m} numbers")
        hist = conv.get("seeds", {})
        if sorted(hist) != sorted(str(s) for s in seeds):
            problems.append(f"{where}.convergence.seeds: keys {sorted(hist)}, not the seeds")
        for s, h in hist.items():
            ok = bool(h) and all(len(r) == 2 for r in h) and all(
                b[0] > a[0] and b[1] >= a[1] - 1e-12 for a, b in itertools.pairwise(h))
            if not ok:
                problems.append(f"{where}.convergence.seeds.{s}: [[evaluations, hypervolume], ...] "
                                "with evaluations rising and hypervolume not falling")
        val = e["validation"]
        if val.get("plants", 0) < min_plants:
            problems.append(f"{where}.validation.plants: {val.get('plants')}, fewer than {min_plants}")
        if len(val.get("front", [])) != len(front):
            problems.append(f"{where}.validation.front: {len(val.get('front', []))} entries for "
                            f"{len(front)} front points")
        f = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in front])
        if not np.all(nondominated_mask(f)):
            problems.append(f"{where}.front: a point dominates another")
    return problems


def write_fronts_json(path: str | Path, doc: Mapping[str, Any], *, min_seeds: int = MIN_SEEDS,
                      min_plants: int = MIN_PLANTS) -> Path:
    """Write ``doc`` (``{"families": {...}, ...}``) to ``path`` (temporary name, then renamed)
    after `check_document`; `EhvsError` listing the problems instead of a wrong file."""
    problems = check_document(doc, min_seeds=min_seeds, min_plants=min_plants)
    if problems:
        raise EhvsError(f"not writing {path}: {'; '.join(problems)}")
    path = Path(path)
    _write_json(path, doc)
    return path


def _stored(path: Path, key: str) -> Any:
    """What an earlier run wrote to ``path`` for the front whose JSON is ``key`` (None: nothing)."""
    data = _read_json(path) if path.exists() else None
    return data["result"] if isinstance(data, dict) and data.get("front_of") == key else None


def _cached(path: Path, front: Any, compute: Any) -> Any:
    """``compute()``, or what an earlier run wrote to ``path`` for the same front."""
    key = json.dumps(front, sort_keys=True)
    stored = _stored(path, key)
    if stored is not None:
        return stored
    result = compute()
    _write_json(path, {"front_of": key, "result": result})
    return result


def _refine(family: str, entry: Mapping[str, Any], settings: FrontSettings, executor: Any, *,
            previous: Mapping[str, Any] | None = None, save: Any = None) -> dict[str, Any]:
    """`refine.cheap_improvements` of a family's union front, with the job it was tuned with,
    in rounds of three kinds (each round's ``kind``); every find joins the front:

    - ``sweep`` (the first round) and ``verify``: ``settings.refine_perturbations``
      perturbations of every front point and ``settings.refine_random`` random gain sets;
    - ``polish``, while some find is not polished: `refine.polish` of the finds only (a
      pattern move along the step that found each, or a poll around it).

    A ``verify`` round comes once no find is left to polish, with a seed no round used
    before; the check is ``clean`` when the last ``settings.refine_clean`` rounds are
    whole-front rounds that found nothing (a clean round is then followed by another verify
    round). It stops there or after ``settings.refine_rounds`` whole-front rounds (then not
    clean). ``found`` holds every round's finds.

    Round ``r`` draws with seed ``r``; the record keeps the finds still being polished
    (``active``), so a stopped check given its record as ``previous`` (same perturbations
    and random draws) goes on to the record one uninterrupted check gives; ``save`` gets the
    record after every round."""
    from .refine import MARGIN, cheap_improvements, polish

    job = PlantsJob(plants_from_json(entry["plants"]["set"]))
    front = [dict(p) for p in entry["front"]]
    found: list[dict[str, Any]] = []
    rounds: list[dict[str, Any]] = []
    active: list[dict[str, Any]] = []
    if (previous is not None and previous.get("scheme") == "pattern"
            and previous.get("perturbations") == settings.refine_perturbations
            and previous.get("random") == settings.refine_random
            and previous.get("polish") == settings.refine_polish
            and _whole_rounds(previous["rounds"]) <= settings.refine_rounds):
        rounds = [dict(r) for r in previous["rounds"]]
        found = [dict(f) for f in previous["found"]]
        active = [dict(a) for a in previous["active"]]
        for r in rounds:
            new = [f for f in found if f["round"] == r["seed"]]
            if new:
                front = _merged(front, new)

    def clean() -> bool:
        last = rounds[-settings.refine_clean:]
        return (len(last) == settings.refine_clean
                and all(x["kind"] != "polish" and x["found"] == 0 for x in last))

    def record() -> dict[str, Any]:
        return {"scheme": "pattern", "perturbations": settings.refine_perturbations,
                "random": settings.refine_random, "polish": settings.refine_polish,
                "candidates": sum(x["candidates"] for x in rounds), "margin": MARGIN,
                "clean_rounds": settings.refine_clean,
                "found": list(found), "rounds": list(rounds), "active": list(active), "clean": clean()}

    while not clean():
        r = len(rounds)
        streak = next((i for i, x in enumerate(reversed(rounds)) if x["kind"] != "polish"), len(rounds))
        if active and streak < settings.refine_polish:
            kind = "polish"
            new, active, n = polish(family, active, front, job,
                                    perturbations=max(1, settings.refine_perturbations),
                                    seed=r, executor=executor)
        elif _whole_rounds(rounds) < settings.refine_rounds:
            kind = "verify" if rounds else "sweep"
            new = cheap_improvements(family, front, job, perturbations=settings.refine_perturbations,
                                     random=settings.refine_random, seed=r, executor=executor)
            n = settings.refine_perturbations * len(front) + settings.refine_random
            active = [{"gains": f["gains"], "objectives": f["objectives"],
                       "step": step, "base": step}
                      for f in new for step in [_step(family, front, f)]]
        else:
            break
        rounds.append({"seed": r, "kind": kind, "front": len(front), "candidates": n,
                       "found": len(new)})
        found += [{**f, "round": r} for f in new]
        if new:
            front = _merged(front, new)
        if save is not None:
            save(record())
    return record()


def _whole_rounds(rounds: Sequence[Mapping[str, Any]]) -> int:
    """How many of ``rounds`` perturbed the whole front (``sweep`` and ``verify``)."""
    return sum(r["kind"] != "polish" for r in rounds)


def _step(family: str, front: Sequence[Mapping[str, Any]], find: Mapping[str, Any]) -> list[float] | None:
    """The step from a perturbed find's parent to the find (None for a random draw: a poll)."""
    if find.get("parent") is None:
        return None
    from .refine import step_between

    return step_between(family, front[find["parent"]]["gains"], find["gains"])


def _refinement(path: Path, family: str, entry: Mapping[str, Any], settings: FrontSettings,
                executor: Any) -> dict[str, Any]:
    """`_refine`, continued from what an earlier run wrote to ``path`` for the same front."""
    key = json.dumps(entry["front"], sort_keys=True)
    return _refine(family, entry, settings, executor, previous=_stored(path, key),
                   save=lambda rec: _write_json(path, {"front_of": key, "result": rec}))


def _merged(front: Sequence[Mapping[str, Any]], found: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The non-dominated union of front points and refinement finds (``gains``, ``objectives``)."""
    pts = {-1: [FrontPoint(gains=f["gains"], objectives=f["objectives"]) for f in found]}
    for i, p in enumerate(front):
        pts[i] = [FrontPoint(gains=p["gains"], objectives=p["objectives"])]
    union, _ = union_front(pts)
    return [p.to_dict() for p in union]


def _merge_refinement(entry: dict[str, Any]) -> None:
    """Add the refinement's finds to the union front (they are feasible: the check's rule)."""
    found = entry["refinement"]["found"]
    if not found:
        return
    seeds = dict(zip((json.dumps(p["gains"], sort_keys=True) for p in entry["front"]),
                     entry["front_seeds"], strict=True))
    entry["front"] = _merged(entry["front"], found)
    entry["front_seeds"] = [seeds.get(json.dumps(dict(sorted(p["gains"].items())), sort_keys=True), [])
                            for p in entry["front"]]
    entry["hypervolume"] = archive_hypervolume([{"objectives": p["objectives"], "constraints": {}}
                                                for p in entry["front"]])


def run_fronts(out: str | Path, *, families: Sequence[str] | None = None,
               settings: FrontSettings = FrontSettings(), workers: int | None = None,
               scheduler: str | None = None, checkpoints: str | Path = "runs/fronts",
               min_seeds: int = MIN_SEEDS, min_plants: int = MIN_PLANTS) -> Path:
    """Every family (`tune_family`), checked for cheap improvements (`refine`, its finds
    merged into the front), validated (`validation.validate`) and judged (`verdicts`),
    written to ``out``; families an existing ``out`` holds and ``families`` does not name
    stay in it (`_kept_families`) and are judged with the others. The refinement and the validation are cached beside the checkpoints."""
    from ..sweep.executors import open_executor
    from .validation import validate
    from .verdicts import verdict_document

    settings.check()
    names = list(families) if families else list(FAMILIES)
    for name in names:
        family_space(name)
    kept = _kept_families(Path(out), names, settings)
    doc: dict[str, Any] = {"families": {}}
    with open_executor(workers, scheduler) as ex:
        for name in names:
            start = time.perf_counter()
            entry = tune_family(name, settings, executor=ex, checkpoints=checkpoints,
                                log=lambda s: print(s, file=sys.stderr))
            ckdir = Path(checkpoints) / name
            if settings.refine_perturbations or settings.refine_random:
                entry["refinement"] = _refinement(ckdir / "refinement.json", name, entry, settings, ex)
                _merge_refinement(entry)
            vstart = time.perf_counter()
            entry["validation"] = _cached(
                ckdir / f"validation-{settings.validation_plants}.json", entry["front"],
                lambda e=entry, n=name: validate(n, e["front"], n=settings.validation_plants, executor=ex))
            print(f"{name}: {len(entry['front'])} front points validated on "
                  f"{settings.validation_plants} plants in {time.perf_counter() - vstart:.0f} s",
                  file=sys.stderr)
            doc["families"][name] = entry
            print(f"{name}: {len(entry['front'])} front points, hypervolume "
                  f"{entry['hypervolume']:.4f}, {sum(entry['evaluations'].values())} evaluations, "
                  f"{time.perf_counter() - start:.0f} s on {ex.description}", file=sys.stderr)
    doc["families"] = {n: doc["families"].get(n) or kept[n] for n in FAMILIES
                       if n in doc["families"] or n in kept}
    doc.update(verdict_document(doc))
    return write_fronts_json(out, doc, min_seeds=min_seeds, min_plants=min_plants)


def _settings_json(settings: FrontSettings) -> dict[str, Any]:
    """``settings`` as a family's entry stores them (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()}


def _kept_families(out: Path, names: Sequence[str], settings: FrontSettings) -> dict[str, Any]:
    """The families an existing ``out`` holds that this run does not tune: they stay in the
    file (a run of some families does not lose the others). `ParameterError` before any work
    if one was tuned with other settings (their verdicts could not be compared)."""
    if not out.exists():
        return {}
    old = _read_json(out)
    fams = old.get("families") if isinstance(old, dict) else None
    if not isinstance(fams, dict):
        return {}
    want = _settings_json(settings)
    others = {n: e for n, e in fams.items() if n not in names and n in FAMILIES}
    differ = [n for n, e in others.items() if not isinstance(e, dict) or e.get("settings") != want]
    if differ:
        raise ParameterError(f"{out} holds {', '.join(differ)} tuned with other settings; allowed: "
                             "every family tuned in one run (no --families), or another --out")
    return others


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ehvs_analysis.tuning.fronts [--out FILE] [--families F ...] [--seeds S ...]
    [--population N] [--max-generations N] [--stages N] [--stage-generations N]
    [--algorithm A] [--validation-plants N] [--workers N] [--scheduler ADDRESS]
    [--checkpoints DIR]``."""
    d = FrontSettings()
    ap = argparse.ArgumentParser(prog="python -m ehvs_analysis.tuning.fronts",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/data/tuning.json"))
    ap.add_argument("--families", nargs="+", choices=list(FAMILIES), default=None)
    ap.add_argument("--seeds", nargs="+", type=int, default=list(d.seeds))
    for name in ("population", "max_generations", "stages", "stage_generations", "validation_plants"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))
    ap.add_argument("--algorithm", default=None, help="default: ALGORITHM_OF, per family")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    ap.add_argument("--checkpoints", type=Path, default=Path("runs/fronts"))
    ap.add_argument("--small", action="store_true",
                    help="a trial run: allow fewer seeds and held-out plants than the study's")
    args = ap.parse_args(argv)
    from .. import interrupt

    settings = FrontSettings(seeds=tuple(args.seeds), population=args.population,
                             max_generations=args.max_generations, algorithm=args.algorithm,
                             stages=args.stages, stage_generations=args.stage_generations,
                             validation_plants=args.validation_plants)
    try:
        with interrupt.handling():
            path = run_fronts(args.out, families=args.families, settings=settings,
                              workers=args.workers, scheduler=args.scheduler,
                              checkpoints=args.checkpoints,
                              min_seeds=1 if args.small else MIN_SEEDS,
                              min_plants=0 if args.small else MIN_PLANTS)
    except EhvsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print("stopped; the checkpoints keep every finished generation: run again to continue",
              file=sys.stderr)
        return interrupt.exit_status(exc)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
