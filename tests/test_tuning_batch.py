"""A population's evaluations in one compiled call equal the evaluations one by one, built
the way each was before (a configuration per run through `run_cases`)."""

import dataclasses

import numpy as np
import pytest

from ehvs_analysis.controllers import Dsc
from ehvs_analysis.model.params import PlantParams
from ehvs_analysis.simulation import pack_runs
from ehvs_analysis.tuning.budgets import ALPHA_FLOOR
from ehvs_analysis.tuning.objectives import (
    FAILED_VALUE,
    _packed_cases,
    assess,
    assess_batch,
    build_controller,
    disk_margin_check,
    evaluation_configs,
    plant_configs,
    plant_set,
    round_significant,
    run_cases,
    run_evaluations,
    score,
)
from ehvs_analysis.tuning.optimizer import _evaluate
from ehvs_analysis.tuning.plants import PlantsJob
from ehvs_analysis.tuning.space import decode, family_space

POPULATION_SEED = 20261218


def _population(family: str, n: int) -> list[tuple[str, dict[str, float]]]:
    """``n`` gain sets spread over the family's space (seeded), the defaults first."""
    rng = np.random.default_rng(POPULATION_SEED)
    space = family_space(family)
    items = [(family, {})]
    for _ in range(n - 1):
        x = [lo + (hi - lo) * rng.random() for lo, hi in (b.x_bounds for b in space)]
        items.append((family, decode(family, x)))
    return items


def _plants_job_one_by_one(plants, item):
    """`PlantsJob` as it was: the configurations of the evaluation through `run_cases`."""
    family, gains = item
    ctrl = build_controller(family, gains)
    results = run_cases(evaluation_configs(ctrl)[:4] + plant_configs(ctrl, plants))
    alpha, _ = disk_margin_check(ctrl)
    objectives, constraints = score(results, alpha)
    constraints["disk_margin"] = round_significant(ALPHA_FLOOR - alpha) if alpha > 0.0 else FAILED_VALUE
    return {"objectives": objectives, "constraints": constraints,
            "disk_margin": round_significant(alpha)}


@pytest.mark.parametrize("family", ["dsc", "pid", "adaptive-dsc", "kf-dsc"])
def test_a_population_batched_equals_plants_job_one_by_one(family):
    plants = plant_set()[:6] + plant_set()[-2:]
    items = _population(family, 6)
    want = [_plants_job_one_by_one(plants, it) for it in items]
    assert PlantsJob(plants).batch(items) == want, POPULATION_SEED
    assert [PlantsJob(plants)(it) for it in items[:2]] == want[:2]
    # The default evaluator too, and through tune's chunking (two chunks, as on 2 workers).
    got = assess_batch(items[:3])
    for it, a in zip(items[:3], got, strict=True):
        ctrl = build_controller(*it)
        results = run_cases(evaluation_configs(ctrl))
        objectives, constraints = score(results, disk_margin_check(ctrl)[0])
        assert (a.objectives, a.constraints) == (objectives, constraints), (POPULATION_SEED, it)
    assert assess(*items[1]) == got[1]

    class TwoWorkers:
        workers = 2

        def map(self, fn, parts):
            assert len(parts) == 2
            return map(fn, parts)

    assert _evaluate(TwoWorkers(), PlantsJob(plants), items) == want


def test_the_packed_cases_are_pack_runs_of_the_configurations_whatever_the_controller():
    plants = plant_set()[:3]
    runs, prof, segs, noise = _packed_cases(plants)
    own_model = Dsc(model=PlantParams(inertia_kg_m2=4e-3))  # DSC uses its model
    for ctrl in (build_controller("dsc", {"dsc.k1_rad_s2": 500.0}), own_model):
        want = pack_runs(evaluation_configs(ctrl)[:4] + plant_configs(ctrl, plants))
        assert np.array_equal(want[0].plant, runs.plant) and np.array_equal(want[1].tq_v, prof.tq_v)
        assert np.array_equal(want[2].index, segs.index) and np.array_equal(want[3].omega, noise.omega)
        same_model = np.all(want[0].model == runs.model, axis=1)
        assert same_model.tolist() == [ctrl.model is None] * 4 + [True] * 3
    # A controller with a model of its own: its four cases run on that model, as configured.
    got = run_evaluations([own_model, build_controller("dsc", {})], plants)
    for ctrl, results in zip((own_model, build_controller("dsc", {})), got, strict=True):
        want = run_cases(evaluation_configs(ctrl)[:4] + plant_configs(ctrl, plants))
        assert [_bits(r) for r in results] == [_bits(r) for r in want]
    assert [_bits(r) for r in got[0]] != [_bits(r) for r in got[1]]


def _bits(result):
    """A `CaseResult` as comparable values (NaN equal to NaN)."""
    return tuple(np.float64(v).tobytes() for v in dataclasses.astuple(result))
