"""Cost of the tuning study: one evaluation three ways, and evaluations per second on a pool.

Side by side in one run: an evaluation's 20 closed-loop runs through the public
`simulate` + `compute_metrics` (one Python call each) and through the batched engine
(`run_block`, one compiled call, what `evaluate` uses), then `evaluate` whole (runs and
linearization) serially and on the local process pool with 1 and 2 workers. The family
time at the report's settings (32 x 25 = 800 evaluations) follows from the pool's rate;
the budget (issue 14) is 10 minutes per family on 2 cores.

Usage: ``python benchmarks/bench_tuning.py [--evaluations 16] [--family dsc]``
"""

from __future__ import annotations

import argparse
import time

from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.report.tune import STUDY_SETTINGS
from ehvs_analysis.simulation import simulate
from ehvs_analysis.sweep.executors import open_executor
from ehvs_analysis.tuning import optimizer
from ehvs_analysis.tuning.objectives import build_controller, evaluation_configs, run_cases
from ehvs_analysis.tuning.space import decode, family_space


def _gains(family: str, n: int) -> list[dict[str, float]]:
    space = family_space(family)
    return [decode(family, [lo + (hi - lo) * ((i * 0.618) % 1.0) for lo, hi in
                            (b.x_bounds for b in space)]) for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evaluations", type=int, default=16)
    ap.add_argument("--family", default="dsc")
    args = ap.parse_args()
    fam, n = args.family, args.evaluations
    configs = evaluation_configs(build_controller(fam, {}))
    run_cases(configs)  # compile and warm
    [compute_metrics(simulate(config=c)) for c in configs]
    t0 = time.perf_counter()
    for _ in range(3):
        [compute_metrics(simulate(config=c)) for c in configs]
    t_sim = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    for _ in range(3):
        run_cases(configs)
    t_block = (time.perf_counter() - t0) / 3
    print(f"one evaluation's {len(configs)} runs: simulate + compute_metrics {t_sim * 1e3:.0f} ms, "
          f"run_block {t_block * 1e3:.0f} ms (ratio {t_sim / t_block:.2f})")
    items = [(fam, g) for g in _gains(fam, n)]
    t0 = time.perf_counter()
    for it in items:
        optimizer._assess_job(it)
    t_serial = (time.perf_counter() - t0) / n
    print(f"evaluate, in process: {t_serial * 1e3:.0f} ms per evaluation "
          f"({1 / t_serial:.2f} evaluations/s)")
    pop, gens = STUDY_SETTINGS[fam]
    for workers in (1, 2):
        with open_executor(workers) as ex:
            list(ex.map(optimizer._assess_job, items[:workers]))  # start and warm the workers
            t0 = time.perf_counter()
            list(ex.map(optimizer._assess_job, items))
            rate = n / (time.perf_counter() - t0)
        print(f"local pool, {workers} worker{'s' * (workers > 1)}: {rate:.2f} evaluations/s "
              f"(ratio to in-process {rate * t_serial:.2f}); a family at {pop} x {gens}: "
              f"{pop * gens / rate / 60:.1f} min")


if __name__ == "__main__":
    main()
