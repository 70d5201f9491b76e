"""The robustness objective on a plant set that grows toward the tails, as robust tuning does.

The fixed 16-plant set of `objectives.plant_set` misses small regions of the plausible set
(docs/model.md, last section), such as the one where DSC stalls (a weak valve, high
leakage, low supply and a large load). `PlantsJob` evaluates a family's gains with the
robustness objective taken over any plant set, and adds the disk-margin floor
(`budgets.ALPHA_FLOOR`) as a fourth constraint. `grow_plants` searches a candidate pool
(by default the report's robustness sweep, `sweep_plants`) for the plants where the
current front does worst and returns the set with them added; the multi-seed driver
(`fronts`) calls it between stages.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.params import PlantParams
from .budgets import ALPHA_FLOOR
from .objectives import (
    CONSTRAINTS,
    FAILED_VALUE,
    PlantCase,
    build_controller,
    disk_margin_check,
    plant_configs,
    round_significant,
    run_cases,
    run_evaluations,
    score,
)

__all__ = ["GROWN_CONSTRAINTS", "ROBUSTNESS_SPEC", "PlantsJob", "grow_plants", "plant_iae",
           "plants_fingerprint", "plants_from_json", "plants_to_json", "sweep_plants"]

GROWN_CONSTRAINTS = (*CONSTRAINTS, "disk_margin")
"""`objectives.CONSTRAINTS` and ``disk_margin`` = `budgets.ALPHA_FLOOR` - alpha (feasible <= 0)."""
ROBUSTNESS_SPEC = Path("reports/data/robustness-sweep.toml")
"""The report's robustness sweep (1,024 plausible plants): the default candidate pool."""


@dataclass(frozen=True)
class PlantsJob:
    """Executor job: ``(family, gains)`` to ``{"objectives", "constraints"}`` with the
    robustness objective over ``plants`` and the constraints `GROWN_CONSTRAINTS`.

    The other objectives are those of `objectives.assess` (the same runs); picklable.
    ``linear=False`` leaves the linearized loop's check (a quarter of an evaluation) out:
    the objectives are then the job's own wherever the loop is stable, and the constraints
    lack ``disk_margin`` and the stability constraint's linear part (`refine` screens its
    candidates so and checks the few that could count with the whole job).
    """

    plants: tuple[PlantCase, ...]
    linear: bool = True

    def __call__(self, item: tuple[str, Mapping[str, float]]) -> dict[str, Any]:
        return self.batch([item])[0]

    def batch(self, items: Sequence[tuple[str, Mapping[str, float]]]) -> list[dict[str, Any]]:
        """The results of several items, their runs in one compiled call
        (`objectives.run_evaluations`); each equals the job's result for its item alone."""
        ctrls = [build_controller(family, gains) for family, gains in items]
        out = []
        for ctrl, results in zip(ctrls, run_evaluations(ctrls, self.plants), strict=True):
            if not self.linear:
                objectives, constraints = score(results, math.inf)
                out.append({"objectives": objectives, "constraints": constraints})
                continue
            alpha, _ = disk_margin_check(ctrl)
            objectives, constraints = score(results, alpha)
            constraints["disk_margin"] = (round_significant(ALPHA_FLOOR - alpha) if alpha > 0.0
                                          else FAILED_VALUE)
            out.append({"objectives": objectives, "constraints": constraints,
                        "disk_margin": round_significant(alpha)})
        return out


def plants_to_json(plants: Sequence[PlantCase]) -> list[dict[str, Any]]:
    """Each plant as ``{"params": {...}, "load_after_step_nm": ...}``."""
    return [{"params": c.params.to_dict(), "load_after_step_nm": c.load_after_step_nm}
            for c in plants]


def plants_from_json(rows: Sequence[Mapping[str, Any]]) -> tuple[PlantCase, ...]:
    """The inverse of `plants_to_json`."""
    return tuple(PlantCase(params=PlantParams(**r["params"]),
                           load_after_step_nm=float(r["load_after_step_nm"])) for r in rows)


def plants_fingerprint(plants: Sequence[PlantCase]) -> str:
    """SHA-256 (16 hex digits) of a plant set, for a checkpoint's header."""
    text = json.dumps(plants_to_json(plants), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sweep_plants(spec_path: str | Path = ROBUSTNESS_SPEC) -> tuple[PlantCase, ...]:
    """The plants of a sweep spec that varies ``plant.*`` fields and the load after the step
    (``scenario.torque_steps`` with a format ``0:-0.7,1.0:{}``), in the sweep's row order."""
    from ..sweep.sampling import draw
    from ..sweep.spec import load_spec

    spec = load_spec(spec_path)
    values = draw(spec)
    n = spec.samples
    nominal = PlantParams().to_dict()
    out = []
    for i in range(n):
        fields = dict(nominal)
        load = -0.7
        for key, col in values.items():
            section, _, name = key.partition(".")
            if section == "plant":
                fields[name] = float(col[i])
            elif key == "scenario.torque_steps":
                load = float(col[i])
        out.append(PlantCase(params=PlantParams(**fields), load_after_step_nm=load))
    return tuple(out)


def _iae_job(item: tuple[str, Mapping[str, float], tuple[PlantCase, ...]]) -> list[float]:
    family, gains, plants = item
    results = run_cases(plant_configs(build_controller(family, gains), plants))
    return [r.iae_rad if r.ok else FAILED_VALUE for r in results]


def plant_iae(family: str, gains_list: Sequence[Mapping[str, float]],
              plants: Sequence[PlantCase], executor: Any = None, chunk: int = 64) -> np.ndarray:
    """The ``torque-step`` IAE (rad) of each gain set (rows) on each plant (columns);
    `objectives.FAILED_VALUE` for a failed run. Jobs of ``chunk`` plants on ``executor``."""
    plants = tuple(plants)
    items = [(family, dict(g), plants[j:j + chunk]) for g in gains_list
             for j in range(0, len(plants), chunk)]
    rows = list(executor.map(_iae_job, items)) if executor is not None else list(map(_iae_job, items))
    per = -(-len(plants) // chunk) if plants else 0
    return np.array([[v for row in rows[i * per:(i + 1) * per] for v in row]
                     for i in range(len(gains_list))])


def representatives(objectives: np.ndarray, k: int) -> list[int]:
    """Up to ``k`` indices of front points spread over the front: each objective's best,
    then the farthest (in log10 objectives, normalized by their span) from those chosen."""
    f = np.log10(np.maximum(np.asarray(objectives, dtype=float), 1e-300))
    if len(f) == 0:
        return []
    span = np.ptp(f, axis=0)
    f = (f - f.min(axis=0)) / np.where(span > 0, span, 1.0)
    chosen: list[int] = []
    for j in range(f.shape[1]):
        i = int(np.argmin(f[:, j]))
        if i not in chosen:
            chosen.append(i)
    while len(chosen) < min(k, len(f)):
        d = np.min(np.linalg.norm(f[:, None, :] - f[None, chosen, :], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen[:k]


def grow_plants(family: str, front_gains: Sequence[Mapping[str, float]], front_objectives: np.ndarray,
                plants: Sequence[PlantCase], candidates: Sequence[PlantCase], *, add: int = 8,
                points: int = 8, executor: Any = None) -> tuple[tuple[PlantCase, ...], dict[str, Any]]:
    """The plant set with the candidates where the current front does worst added.

    ``points`` representative front points (`representatives`) run the ``torque-step``
    case on every candidate; for each point in turn its worst candidate not yet taken is
    added (round robin), until ``add`` plants are added, so each region of the front
    brings the plant that hurts it most. Returns the grown set and a record
    ``{"candidates", "points", "added": [{"candidate", "iae_rad"}, ...]}``.
    """
    reps = representatives(front_objectives, points)
    iae = plant_iae(family, [front_gains[i] for i in reps], candidates, executor)
    taken: list[int] = []
    added = []
    order = [list(np.argsort(-row, kind="stable")) for row in iae]
    while len(taken) < min(add, len(candidates)) and reps:
        for r, row in enumerate(order):
            j = next((int(c) for c in row if int(c) not in taken), None)
            if j is None or len(taken) >= add:
                continue
            taken.append(j)
            added.append({"candidate": j, "iae_rad": float(iae[r, j])})
    grown = (*plants, *(candidates[j] for j in taken))
    return grown, {"candidates": len(candidates), "points": len(reps), "added": added}
