"""When a run has converged: hypervolume on a fixed normalization, and a termination on it.

Hypervolume is computed on objectives normalized once, for every family and seed alike
(`NORMALIZATION`): log10 of each objective (each spans one to four decades across the
fronts), mapped so that the stored ``ideal`` goes to 0 and the stored ``nadir`` to 1, and
measured against the fixed reference point 1.1 in every objective (pymoo's exact
``HV`` indicator). Points beyond the reference add nothing, so the numbers of two runs,
two seeds or two algorithms are comparable, and none moves when another run finds more.

`HypervolumeTermination` ends a run when the hypervolume of everything it has found
(its feasible archive, `archive_hypervolume`) has grown by less than ``tol`` over the last
``period`` generations, or at the cap of generations `optimizer.tune` is given. It is a
function of the evaluations alone (no clock), so a resumed run stops where the first did;
pymoo's own ``RobustTermination`` on objective-space tolerance does the same on the
population instead of the archive, which forgets points the population lost to crowding.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .objectives import OBJECTIVES

__all__ = ["NORMALIZATION", "REFERENCE", "HypervolumeTermination", "Normalization",
           "archive_hypervolume", "feasible_objectives", "hypervolume", "nondominated_mask"]

REFERENCE = 1.1
"""Reference point of the hypervolume, in every normalized objective."""


@dataclass(frozen=True)
class Normalization:
    """Fixed ideal and nadir of each objective (in its unit) and whether it is log-scaled."""

    ideal: tuple[float, ...]
    nadir: tuple[float, ...]
    log: tuple[bool, ...]

    def __call__(self, f: np.ndarray) -> np.ndarray:
        """Objective vectors (rows, `OBJECTIVES` order) mapped to ideal 0 and nadir 1."""
        f = np.asarray(f, dtype=float).reshape(-1, len(self.ideal))
        lo, hi = np.array(self.ideal), np.array(self.nadir)
        lg = np.array(self.log)
        g = np.where(lg, np.log10(np.maximum(f, 1e-300)), f)
        lo = np.where(lg, np.log10(lo), lo)
        hi = np.where(lg, np.log10(hi), hi)
        return (g - lo) / (hi - lo)

    def to_dict(self) -> dict[str, Any]:
        """``{"ideal", "nadir", "log", "reference"}`` for tuning.json's ``convergence``."""
        return {"ideal": list(self.ideal), "nadir": list(self.nadir), "log": list(self.log),
                "reference": [REFERENCE] * len(self.ideal)}


NORMALIZATION = Normalization(
    ideal=(1.0, 0.1, 10.0, 0.5),
    nadir=(100.0, 10.0, 1e6, 1000.0),
    log=(True, True, True, True),
)
"""`OBJECTIVES` order: IAE 1 to 100 rad, torque dip 0.1 to 10 rad/s, TV(u) 10 V to 1 MV,
worst IAE 0.5 to 1000 rad, each log10; set once, wider than every front found so far."""


def hypervolume(f: np.ndarray, norm: Normalization = NORMALIZATION) -> float:
    """Exact hypervolume of objective vectors ``f`` (rows), normalized by ``norm``,
    against `REFERENCE` (0 for none inside the reference box)."""
    from pymoo.indicators.hv import HV

    g = norm(f)
    g = g[np.all(g < REFERENCE, axis=1)] if len(g) else g
    if len(g) == 0:
        return 0.0
    return float(HV(ref_point=np.full(g.shape[1], REFERENCE))(g))


def feasible_objectives(rows: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Objective vectors of the rows that meet every constraint (`OBJECTIVES` order)."""
    f = [[r["objectives"][k] for k in OBJECTIVES] for r in rows
         if all(v <= 0.0 for v in r["constraints"].values())]
    return np.array(f, dtype=float).reshape(-1, len(OBJECTIVES))


def archive_hypervolume(rows: Sequence[Mapping[str, Any]],
                        norm: Normalization = NORMALIZATION) -> float:
    """`hypervolume` of the feasible rows (dominated ones add nothing)."""
    f = feasible_objectives(rows)
    return hypervolume(f[nondominated_mask(f)], norm)


def nondominated_mask(f: np.ndarray) -> np.ndarray:
    """Which rows of ``f`` no other row dominates (all minimized; equal rows both kept)."""
    f = np.asarray(f, dtype=float)
    keep = np.ones(len(f), dtype=bool)
    for i in range(len(f)):
        if keep[i]:
            le = np.all(f[i] <= f, axis=1) & np.any(f[i] < f, axis=1)
            keep &= ~le
    return keep


@dataclass
class HypervolumeTermination:
    """``stop`` of `optimizer.tune`: True once the archive's hypervolume gained less than
    ``tol`` over the last ``period`` generations (at least ``min_generations`` run).

    ``history`` records ``[evaluations, hypervolume]`` after each generation (replayed ones
    too), evaluations counted from ``offset`` (the evaluations of earlier stages).
    """

    period: int = 5
    tol: float = 1e-3
    min_generations: int = 10
    offset: int = 0
    norm: Normalization = NORMALIZATION
    history: list[list[float]] = field(default_factory=list)
    _front: np.ndarray | None = field(default=None, repr=False)

    def __call__(self, gens: Sequence[Sequence[Mapping[str, Any]]]) -> bool:
        new = gens[len(self.history)] if len(gens) > len(self.history) else []
        f = feasible_objectives(new)
        if self._front is not None and len(self._front):
            f = np.vstack([self._front, f])
        self._front = f[nondominated_mask(f)]
        n = sum(len(g) for g in gens[:len(self.history) + 1])
        self.history.append([self.offset + n, hypervolume(self._front, self.norm)])
        g = len(self.history)
        if g < max(self.min_generations, self.period + 1):
            return False
        return self.history[-1][1] - self.history[-1 - self.period][1] < self.tol
