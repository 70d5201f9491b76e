"""Out of sample: every front point re-evaluated on held-out plants and fresh noise seeds.

The tuning saw its plant set (`plants`) and one noise realization (seed 1). `validate`
runs each front point on `VALIDATION_PLANTS` plants drawn afresh from docs/model.md's
plausible set (`objectives.plausible_plants`, seed `VALIDATION_SEED`, a set the tuning
never drew from) and on `NOISE_SEEDS`, and reports per point:

``iae_rad``, ``torque_dip_rad_s``
    The nominal objectives again (the paper cases are noise-free: they must repeat).
``settling_s``
    The paper's measure: settling time of the ``constant`` case's start-up (2 % band), s.
``tv_u_noise_v``, ``tv_u_noise_std_v``, ``tv_u_noise_max_v``
    TV(u) of the noisy ``torque-step`` case: mean, sample standard deviation and largest
    over the fresh noise seeds (V).
``worst_iae_rad``, ``q95_iae_rad``, ``median_iae_rad``
    The largest, 95th percentile and median ``torque-step`` IAE over the held-out plants.
``failed_plants``
    Held-out plants whose run fails (final error above `budgets.FAIL_PCT` % of the
    reference, or the run left its bounds).
``disk_margin``
    Balanced disk margin alpha at the operating point.

and, beside the objectives, ``outcomes``: how many held-out plants' runs end in each of
`analysis.outcomes.OUTCOMES` (``tracks``, ``offset``, ``limit-cycle``, ``stall``,
``diverged``, ``invalid``), the sweep's classification of the same engine columns.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..analysis.outcomes import OUTCOMES, classify_columns
from ..model.params import PlantParams
from ..model.scenarios import SCENARIOS
from ..run import RunConfig, SimSettings
from .budgets import FAIL_PCT
from .objectives import (
    NOISE_OMEGA_RAD_S,
    NOISE_PRESSURE_PA,
    PAPER_CASES,
    PlantCase,
    build_controller,
    cases_of,
    disk_margin_check,
    plant_configs,
    plausible_plants,
    round_significant,
)

__all__ = ["NOISE_SEEDS", "VALIDATION_PLANTS", "VALIDATION_SEED", "held_out_plants", "validate",
           "validate_point"]

VALIDATION_PLANTS = 1024
"""Held-out plants per front point."""
VALIDATION_SEED = 2027
"""Seed of the held-out plant draw (the tuning's set is seed 14, the report's sweep 2024)."""
NOISE_SEEDS = (11, 12, 13, 14, 15)
"""Fresh noise seeds of the TV(u) re-evaluation (the tuning used seed 1)."""


def held_out_plants(n: int = VALIDATION_PLANTS, seed: int = VALIDATION_SEED) -> tuple[PlantCase, ...]:
    """The held-out plant set (`objectives.plausible_plants`)."""
    return plausible_plants(n, seed)


def _point_job(item: tuple[str, Mapping[str, float], tuple[PlantCase, ...], tuple[int, ...]]
               ) -> dict[str, Any]:
    from ..sweep.engine import run_block

    family, gains, plants, seeds = item
    ctrl = build_controller(family, gains)
    nominal, settings = PlantParams(), SimSettings()
    step = SCENARIOS["torque-step"]
    paper = [RunConfig(scenario=SCENARIOS[c], controller=ctrl, params=nominal, settings=settings)
             for c in PAPER_CASES]
    noisy = [RunConfig(scenario=dataclasses.replace(
        step, name=f"torque-step-noise{s}", omega_noise_std_rad_s=NOISE_OMEGA_RAD_S,
        pressure_noise_std_pa=NOISE_PRESSURE_PA, seed=s), controller=ctrl, params=nominal,
        settings=settings) for s in seeds]
    on_plants = plant_configs(ctrl, plants)
    # One compiled call for every run of the point (each lane its own run: the same bits as
    # separate calls); the constant case's settling time is its first segment's.
    block = run_block(paper + noisy + on_plants, 3)
    res = cases_of(block)
    k = len(paper) + len(noisy)
    settle = block.segments["seg0.settling_time_s"][0]
    p, nz, pl = res[:3], res[3:k], res[k:]
    nan = math.nan
    tv = np.array([r.tv_u_v if r.ok else nan for r in nz])
    iae = np.array([r.iae_rad if r.ok else math.inf for r in pl])
    failed = sum(1 for r in pl if not r.ok or not r.final_error_pct <= FAIL_PCT)
    alpha, _ = disk_margin_check(ctrl)
    out = {
        "iae_rad": sum(r.iae_rad for r in p) if all(r.ok for r in p) else nan,
        "torque_dip_rad_s": p[2].torque_dip_rad_s if p[2].ok else nan,
        "settling_s": float(settle),
        "tv_u_noise_v": float(np.mean(tv)),
        "tv_u_noise_std_v": float(np.std(tv, ddof=1)) if len(tv) > 1 else 0.0,
        "tv_u_noise_max_v": float(np.max(tv)),
        "worst_iae_rad": float(np.max(iae)) if len(iae) else nan,
        "q95_iae_rad": float(np.quantile(iae, 0.95)) if len(iae) else nan,
        "median_iae_rad": float(np.median(iae)) if len(iae) else nan,
        "failed_plants": float(failed),
        "disk_margin": float(alpha),
    }
    # JSON has no NaN or inf: a measure that does not exist (no settling, a failed run) is None.
    objectives = {k: (round_significant(v) if math.isfinite(v) else None) for k, v in out.items()}
    named = classify_columns({"status": np.array(block.status[k:], dtype=object),
                              **{name: col[k:] for name, col in block.metrics.items()}})
    counts = {k: int(np.count_nonzero(named["outcome"] == k)) for k in OUTCOMES}
    return {"objectives": objectives, "outcomes": counts}


def validate_point(family: str, gains: Mapping[str, float], plants: Sequence[PlantCase],
                   seeds: Sequence[int] = NOISE_SEEDS) -> dict[str, Any]:
    """``{"objectives": {...}, "outcomes": {...}}``: the held-out measures and outcome
    counts (module docstring) of one set of gains."""
    return _point_job((family, dict(gains), tuple(plants), tuple(seeds)))


def validate(family: str, front: Sequence[Mapping[str, Any]], *, n: int = VALIDATION_PLANTS,
             seed: int = VALIDATION_SEED, noise_seeds: Sequence[int] = NOISE_SEEDS,
             executor: Any = None) -> dict[str, Any]:
    """``{"plants": n, "seed", "noise_seeds", "front": [{"objectives": {...}, "outcomes":
    {...}}, ...]}``: every front point (``{"gains", ...}``), in the front's order, on ``n``
    held-out plants."""
    plants = held_out_plants(n, seed)
    items = [(family, dict(p["gains"]), plants, tuple(noise_seeds)) for p in front]
    rows = list(executor.map(_point_job, items)) if executor is not None else [_point_job(i) for i in items]
    return {"plants": n, "seed": seed, "noise_seeds": list(noise_seeds),
            "front": rows}
