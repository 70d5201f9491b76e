"""No cheap improvement left: local perturbations of front points and random in-bounds gains.

`cheap_improvements` evaluates two kinds of candidates with the front's own evaluator:
each front point's gains perturbed in log-gain space (normal steps of ``sigma`` decades,
clipped into the bounds) and gain sets drawn uniformly (in the optimizer's variables)
inside the bounds. It returns every feasible candidate that beats a front point by more
than ``margin`` in every objective (`dominates_by`); an empty list is the check that the
front is locally and globally not improvable that cheaply. Each perturbed find names the
front point it was drawn from (``parent``), so a caller can go on along the step that
found it.

`polish` is that going on (`ehvs_analysis.tuning.fronts` runs it between checks): a point
found by a step ``d`` from its parent tries a pattern move (Hooke-Jeeves) ``x + d``, doubling
``d`` while each move beats the last point, or a front point, by the margin in every
objective; where a line ends it tries ``d`` once more, then polls ``perturbations`` fresh
perturbations around the last point, and a poll that succeeds starts a new line along its
own step. A point whose poll finds nothing is done.

`recheck` is the check a reviewer would run afterwards: fresh seeds that no refinement round
used, perturbations at several step sizes (``RECHECK_SIGMAS`` decades) and random gain sets,
each counted with the share of front points beaten and a one-sided 95 % upper bound on the
chance that one candidate beats a front point (Clopper-Pearson).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .objectives import OBJECTIVES
from .space import decode, encode, family_space

__all__ = ["MARGIN", "RECHECK_SEED", "RECHECK_SIGMAS", "SIGMA", "candidates", "cheap_improvements", "dominates_by", "polish",
           "recheck", "step_between"]

MARGIN = 0.01
"""A candidate counts when it is better than a front point by more than 1 % in every objective."""


SIGMA = 0.05
"""The refinement's perturbation step: decades of each gain (the default of `candidates`,
`cheap_improvements` and `polish`)."""
RECHECK_SIGMAS = (0.01, 0.02, SIGMA)
"""`recheck`'s step sizes in decades of each gain: a fifth, two fifths and all of the
refinement's own step (`SIGMA`)."""
RECHECK_SEED = 7001
"""`recheck`'s first seed (one more per step size, then the random draw): the refinement's
rounds draw with their round index as seed, far below it."""


def dominates_by(a: Sequence[float], b: Sequence[float], margin: float = MARGIN) -> bool:
    """Whether ``a`` is below ``(1 - margin) b`` in every objective (all positive, minimized)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all(a < (1.0 - margin) * b))


def _bounds(family: str) -> tuple[np.ndarray, np.ndarray]:
    space = family_space(family)
    return np.array([b.x_bounds[0] for b in space]), np.array([b.x_bounds[1] for b in space])


def _perturbed(family: str, x: np.ndarray, rng: np.random.Generator, sigma: float,
               lo: np.ndarray, hi: np.ndarray) -> dict[str, float]:
    """The gains at ``x`` (optimizer variables) moved by a normal step of ``sigma``, clipped."""
    return decode(family, np.clip(x + rng.normal(0.0, sigma, len(x)), lo, hi))


def step_between(family: str, start: Mapping[str, float], end: Mapping[str, float]) -> list[float]:
    """The step from the gains ``start`` to ``end`` in the optimizer's variables."""
    return (encode(family, end) - encode(family, start)).tolist()


def _objective_rows(front: Sequence[Mapping[str, Any]]) -> np.ndarray:
    return np.array([_vector(p["objectives"]) for p in front]).reshape(-1, len(OBJECTIVES))


def _beaten(f: np.ndarray, ff: np.ndarray, margin: float) -> list[int]:
    """The rows of ``ff`` that ``f`` beats by ``margin`` in every objective."""
    return [i for i in range(len(ff)) if dominates_by(f, ff[i], margin)]


def _drawn(family: str, front_gains: Sequence[Mapping[str, float]], *, perturbations: int,
           random: int, sigma: float, seed: int) -> list[tuple[str, dict[str, float], int | None]]:
    """`candidates`, each with the index of the front point it perturbs (None: random)."""
    rng = np.random.default_rng(seed)
    lo, hi = _bounds(family)
    out: list[tuple[str, dict[str, float], int | None]] = []
    for i, g in enumerate(front_gains):
        x = encode(family, g)
        for _ in range(perturbations):
            out.append(("perturbed", _perturbed(family, x, rng, sigma, lo, hi), i))
    for _ in range(random):
        out.append(("random", decode(family, lo + rng.random(len(lo)) * (hi - lo)), None))
    return out


def candidates(family: str, front_gains: Sequence[Mapping[str, float]], *, perturbations: int,
               random: int, sigma: float = SIGMA, seed: int = 0) -> list[tuple[str, dict[str, float]]]:
    """``perturbations`` perturbed copies of each front point, then ``random`` in-bounds
    draws, as ``(kind, gains)`` with kind ``"perturbed"`` or ``"random"`` (seeded)."""
    return [(kind, g) for kind, g, _ in _drawn(family, front_gains, perturbations=perturbations,
                                                random=random, sigma=sigma, seed=seed)]


def _evaluated(family: str, gains: Sequence[Mapping[str, float]], evaluator: Callable[[Any], Any],
               executor: Any, wanted: Callable[[int, dict[str, float]], bool] | None = None
               ) -> list[dict[str, float] | None]:
    """Each candidate's objectives, None where it breaks a constraint.

    ``wanted(k, objectives)``: whether candidate ``k`` with those objectives would count;
    None is then also given where it would not. An evaluator that can leave its linear check
    out (`plants.PlantsJob`'s ``linear``) first runs every candidate without it, then the
    wanted and otherwise feasible ones with it: the same objectives wherever they count (the
    check only makes a candidate infeasible or every objective `FAILED_VALUE`, and neither
    counts), a quarter less work."""
    items = [(family, g) for g in gains]

    def run(job: Callable[[Any], Any], its: list[Any]) -> list[Any]:
        return list(executor.map(job, its)) if executor is not None else [job(i) for i in its]

    def feasible(r: Mapping[str, Any]) -> dict[str, float] | None:
        return dict(r["objectives"]) if all(v <= 0.0 for v in r["constraints"].values()) else None

    if wanted is None or not getattr(evaluator, "linear", False):
        out = [feasible(r) for r in run(evaluator, items)]
        return out if wanted is None else [o if o is not None and wanted(k, o) else None
                                           for k, o in enumerate(out)]
    quick = [feasible(r) for r in run(dataclasses.replace(evaluator, linear=False), items)]
    again = [k for k, o in enumerate(quick) if o is not None and wanted(k, o)]
    out: list[dict[str, float] | None] = [None] * len(items)
    for k, r in zip(again, run(evaluator, [items[k] for k in again]), strict=True):
        out[k] = feasible(r)
    return out


def _vector(objectives: Mapping[str, float]) -> np.ndarray:
    return np.array([objectives[k] for k in OBJECTIVES], dtype=float)


def cheap_improvements(family: str, front: Sequence[Mapping[str, Any]], evaluator: Callable[[Any], Any],
                       *, perturbations: int = 2, random: int = 40, sigma: float = SIGMA,
                       seed: int = 0, margin: float = MARGIN, executor: Any = None) -> list[dict[str, Any]]:
    """Feasible candidates (`candidates`) that beat a front point by ``margin`` in every
    objective, as ``{"kind", "gains", "objectives", "beats": [front indices]}``.

    ``front`` holds ``{"gains", "objectives"}`` points; ``evaluator`` is the job the front
    was found with (`optimizer.tune`'s), mapping ``(family, gains)`` to
    ``{"objectives", "constraints"}``.
    """
    cands = _drawn(family, [p["gains"] for p in front], perturbations=perturbations,
                   random=random, sigma=sigma, seed=seed)
    ff = _objective_rows(front)
    results = _evaluated(family, [g for _, g, _ in cands], evaluator, executor,
                         wanted=lambda k, obj: bool(_beaten(_vector(obj), ff, margin)))
    found = []
    for (kind, g, parent), obj in zip(cands, results, strict=True):
        if obj is None:
            continue
        f = _vector(obj)
        beats = _beaten(f, ff, margin)
        if beats:
            found.append({"kind": kind, "gains": g, "objectives": obj, "beats": beats,
                          "parent": parent})
    return found


def polish(family: str, items: Sequence[Mapping[str, Any]], front: Sequence[Mapping[str, Any]],
           evaluator: Callable[[Any], Any], *, perturbations: int = 2, sigma: float = SIGMA,
           seed: int = 0, margin: float = MARGIN,
           executor: Any = None) -> tuple[list[dict[str, Any]], list[dict[str, Any]], int]:
    """One step of the pattern search of every item (module docstring).

    An item is ``{"gains", "objectives", "step", "base"}``: ``step`` the next pattern move in
    the optimizer's variables (None: poll), ``base`` the step its line started with. A move
    or poll succeeds when it beats its item, or a point of ``front``, by ``margin`` in every
    objective (of several polls, the one with the least worst ratio to the item). Returns
    ``(finds, items, candidates)``: the successes (``{"kind": "pattern" | "poll", "gains",
    "objectives", "beats": [front indices]}``), the items of the next step (a point whose poll
    found nothing drops out) and how many candidates ran.
    """
    rng = np.random.default_rng(seed)
    lo, hi = _bounds(family)
    cands: list[tuple[int, str, dict[str, float]]] = []
    for j, it in enumerate(items):
        x = encode(family, it["gains"])
        if it["step"] is not None:
            cands.append((j, "pattern", decode(family, np.clip(x + np.asarray(it["step"]), lo, hi))))
        else:
            cands += [(j, "poll", _perturbed(family, x, rng, sigma, lo, hi)) for _ in range(perturbations)]
    ff = _objective_rows(front)

    def counts(k: int, obj: dict[str, float]) -> bool:
        f = _vector(obj)
        return bool(_beaten(f, ff, margin)) or float(np.max(f / _vector(items[cands[k][0]]["objectives"]))) < 1.0 - margin

    results = _evaluated(family, [g for _, _, g in cands], evaluator, executor, wanted=counts)
    best: dict[int, tuple[float, str, dict[str, float], dict[str, float], list[int]]] = {}
    for (j, kind, g), obj in zip(cands, results, strict=True):
        if obj is None:
            continue
        f = _vector(obj)
        worst = float(np.max(f / _vector(items[j]["objectives"])))
        beats = _beaten(f, ff, margin)
        if (beats or worst < 1.0 - margin) and (j not in best or worst < best[j][0]):
            best[j] = (worst, kind, g, obj, beats)
    finds, nxt = [], []
    for j, it in enumerate(items):
        if j in best:
            _, kind, g, obj, beats = best[j]
            finds.append({"kind": kind, "gains": g, "objectives": obj, "beats": beats})
            if kind == "pattern":
                step, base = [2.0 * v for v in it["step"]], it["base"]
            else:
                step = base = step_between(family, it["gains"], g)
            nxt.append({"gains": g, "objectives": obj, "step": step, "base": base})
        elif it["step"] is not None:  # the line ends: back to its first step, then a poll
            again = it["base"] if it["step"] != it["base"] else None
            nxt.append({**it, "step": again, "base": again})
    return finds, nxt, len(cands)


def _upper_95(k: int, n: int) -> float | None:
    """One-sided 95 % Clopper-Pearson upper bound of a rate of ``k`` in ``n`` (None for n = 0)."""
    if n == 0:
        return None
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(0.95, k + 1, n - k))


def recheck(family: str, front: Sequence[Mapping[str, Any]], evaluator: Callable[[Any], Any], *,
            sigmas: Sequence[float] = RECHECK_SIGMAS, perturbations: int = 2, random: int = 200,
            seed: int = RECHECK_SEED, margin: float = MARGIN, executor: Any = None) -> dict[str, Any]:
    """The front checked again with fresh seeds (module docstring).

    For each step size ``sigmas[k]`` (seed ``seed + k``), ``perturbations`` perturbations of
    every front point; then ``random`` gain sets drawn inside the bounds (seed
    ``seed + len(sigmas)``). Each row: ``{"kind": "perturbed" | "random", "sigma", "seed",
    "candidates", "found", "beaten", "rate_upper_95", "finds"}`` with ``found`` the candidates
    that beat a front point by ``margin`` in every objective, ``beaten`` how many front points
    some find beats, ``rate_upper_95`` the bound on ``found / candidates`` and ``finds`` as
    `cheap_improvements` gives them.
    """
    rows = []
    draws = [("perturbed", s, seed + k, perturbations, 0) for k, s in enumerate(sigmas)]
    draws.append(("random", None, seed + len(sigmas), 0, random))
    for kind, sigma, s, per, rnd in draws:
        n = per * len(front) + rnd
        if n == 0:
            continue
        finds = cheap_improvements(family, front, evaluator, perturbations=per, random=rnd,
                                   sigma=SIGMA if sigma is None else sigma, seed=s, margin=margin,
                                   executor=executor)
        rows.append({"kind": kind, "sigma": sigma, "seed": s, "candidates": n, "found": len(finds),
                     "beaten": len({i for f in finds for i in f["beats"]}),
                     "rate_upper_95": _upper_95(len(finds), n), "finds": finds})
    return {"margin": margin, "perturbations": perturbations, "front": len(front), "rows": rows}
