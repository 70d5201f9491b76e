"""Cost of the tuning study: one evaluation's runs, and evaluations per second, item by item and batched.

Side by side in one run: an evaluation's 20 closed-loop runs through the public
`simulate` + `compute_metrics` (one Python call each) and through the engine
(`run_cases`: a configuration per run, one compiled call); then whole evaluations
(runs, linearization, scores) two ways, in this process and on the local process pool
with 1 and 2 workers:

* item by item, as before: one job per evaluation, its 20 configurations built and
  packed one by one (`run_cases(evaluation_configs(ctrl))`);
* batched, what `tune` does now: a generation in one chunk per worker
  (`optimizer._evaluate`), each chunk's runs in one compiled call packed from the cases
  packed once (`objectives.assess_batch`, `run_evaluations`).

The two give equal objectives (checked here, and in tests/test_tuning_batch.py). The
family time at the report's settings (population x generations) follows from the
pool's rate; the budget (issue 14) is 10 minutes per family on 2 cores.

Usage: ``python benchmarks/bench_tuning.py [--evaluations 32] [--family dsc]``
"""

from __future__ import annotations

import argparse
import time

from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.report.tune import STUDY_SETTINGS
from ehvs_analysis.simulation import simulate
from ehvs_analysis.sweep.executors import open_executor
from ehvs_analysis.tuning import optimizer
from ehvs_analysis.tuning.objectives import (
    build_controller,
    disk_margin_check,
    evaluation_configs,
    run_cases,
    score,
)
from ehvs_analysis.tuning.space import decode, family_space


def _gains(family: str, n: int) -> list[dict[str, float]]:
    space = family_space(family)
    return [decode(family, [lo + (hi - lo) * ((i * 0.618) % 1.0) for lo, hi in
                            (b.x_bounds for b in space)]) for i in range(n)]


def one_by_one(item: tuple[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """An evaluation as it was made before batching: its configurations through `run_cases`."""
    from ehvs_analysis.sweep.engine import warm_up
    from ehvs_analysis.sweep.executors import warmed

    warmed(warm_up)
    ctrl = build_controller(*item)
    objectives, constraints = score(run_cases(evaluation_configs(ctrl)), disk_margin_check(ctrl)[0])
    return {"objectives": objectives, "constraints": constraints}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evaluations", type=int, default=32, help="a generation's population")
    ap.add_argument("--family", default="dsc")
    ap.add_argument("--repeat", type=int, default=3, help="timings per way (the best is kept)")
    args = ap.parse_args()
    fam, n = args.family, args.evaluations
    configs = evaluation_configs(build_controller(fam, {}))
    run_cases(configs)  # compile and warm
    [compute_metrics(simulate(config=c)) for c in configs]
    t_sim = t_block = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        [compute_metrics(simulate(config=c)) for c in configs]
        t1 = time.perf_counter()
        run_cases(configs)
        t_sim, t_block = min(t_sim, t1 - t0), min(t_block, time.perf_counter() - t1)
    print(f"one evaluation's {len(configs)} runs: simulate + compute_metrics {t_sim * 1e3:.0f} ms, "
          f"run_cases {t_block * 1e3:.0f} ms (ratio {t_sim / t_block:.2f})")
    items = [(fam, g) for g in _gains(fam, n)]
    old = [one_by_one(it) for it in items]
    assert optimizer._evaluate(optimizer._SerialExecutor(), optimizer._assess_job, items) == old
    st = STUDY_SETTINGS
    budget = len(st.seeds) * st.population * (st.stage_generations + st.max_generations)
    print(f"{n} evaluations of {fam} (best of {args.repeat}); a family at the study's cap "
          f"({len(st.seeds)} seeds x {st.population} x {st.stage_generations} + "
          f"{st.max_generations} generations = {budget} evaluations):")
    print(f"{'where':<26}{'item by item /s':>16}{'batched /s':>12}{'ratio':>7}{'family min':>12}")

    def rate(map_one, map_batched) -> tuple[float, float]:
        best = [float("inf"), float("inf")]
        for _ in range(args.repeat):
            for j, fn in enumerate((map_one, map_batched)):
                t0 = time.perf_counter()
                fn()
                best[j] = min(best[j], time.perf_counter() - t0)
        return n / best[0], n / best[1]

    serial = optimizer._SerialExecutor()
    rows = [("in process", *rate(lambda: [one_by_one(it) for it in items],
                                 lambda: optimizer._evaluate(serial, optimizer._assess_job, items)))]
    for workers in (1, 2):
        with open_executor(workers) as ex:
            list(ex.map(one_by_one, items[:workers]))  # start and warm the workers
            rows.append((f"local pool, {workers} worker{'s' * (workers > 1)}", *rate(
                lambda ex=ex: list(ex.map(one_by_one, items)),
                lambda ex=ex: optimizer._evaluate(ex, optimizer._assess_job, items))))
    for where, r_old, r_new in rows:
        print(f"{where:<26}{r_old:>16.2f}{r_new:>12.2f}{r_new / r_old:>7.2f}"
              f"{budget / r_new / 60:>12.1f}")


if __name__ == "__main__":
    main()
