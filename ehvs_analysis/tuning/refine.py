"""No cheap improvement left: local perturbations of front points and random in-bounds gains.

`cheap_improvements` evaluates two kinds of candidates with the front's own evaluator:
each front point's gains perturbed in log-gain space (normal steps of ``sigma`` decades,
clipped into the bounds) and gain sets drawn uniformly (in the optimizer's variables)
inside the bounds. It returns every feasible candidate that beats a front point by more
than ``margin`` in every objective (`dominates_by`); an empty list is the check that the
front is locally and globally not improvable that cheaply.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .objectives import OBJECTIVES
from .space import decode, encode, family_space

__all__ = ["MARGIN", "candidates", "cheap_improvements", "dominates_by"]

MARGIN = 0.01
"""A candidate counts when it is better than a front point by more than 1 % in every objective."""


def dominates_by(a: Sequence[float], b: Sequence[float], margin: float = MARGIN) -> bool:
    """Whether ``a`` is below ``(1 - margin) b`` in every objective (all positive, minimized)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all(a < (1.0 - margin) * b))


def candidates(family: str, front_gains: Sequence[Mapping[str, float]], *, perturbations: int,
               random: int, sigma: float = 0.05, seed: int = 0) -> list[tuple[str, dict[str, float]]]:
    """``perturbations`` perturbed copies of each front point, then ``random`` in-bounds
    draws, as ``(kind, gains)`` with kind ``"perturbed"`` or ``"random"`` (seeded)."""
    rng = np.random.default_rng(seed)
    space = family_space(family)
    lo = np.array([b.x_bounds[0] for b in space])
    hi = np.array([b.x_bounds[1] for b in space])
    out = []
    for g in front_gains:
        x = encode(family, g)
        for _ in range(perturbations):
            out.append(("perturbed", decode(family, np.clip(x + rng.normal(0.0, sigma, len(x)), lo, hi))))
    for _ in range(random):
        out.append(("random", decode(family, lo + rng.random(len(lo)) * (hi - lo))))
    return out


def cheap_improvements(family: str, front: Sequence[Mapping[str, Any]], evaluator: Callable[[Any], Any],
                       *, perturbations: int = 2, random: int = 40, sigma: float = 0.05,
                       seed: int = 0, margin: float = MARGIN, executor: Any = None) -> list[dict[str, Any]]:
    """Feasible candidates (`candidates`) that beat a front point by ``margin`` in every
    objective, as ``{"kind", "gains", "objectives", "beats": [front indices]}``.

    ``front`` holds ``{"gains", "objectives"}`` points; ``evaluator`` is the job the front
    was found with (`optimizer.tune`'s), mapping ``(family, gains)`` to
    ``{"objectives", "constraints"}``.
    """
    cands = candidates(family, [p["gains"] for p in front], perturbations=perturbations,
                       random=random, sigma=sigma, seed=seed)
    items = [(family, g) for _, g in cands]
    results = list(executor.map(evaluator, items)) if executor is not None else [evaluator(i) for i in items]
    ff = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in front]).reshape(-1, len(OBJECTIVES))
    found = []
    for (kind, g), r in zip(cands, results, strict=True):
        if not all(v <= 0.0 for v in r["constraints"].values()):
            continue
        f = np.array([r["objectives"][k] for k in OBJECTIVES])
        beats = [i for i in range(len(ff)) if dominates_by(f, ff[i], margin)]
        if beats:
            found.append({"kind": kind, "gains": g, "objectives": dict(r["objectives"]),
                          "beats": beats})
    return found
