"""Sweep throughput: 10,000 two-second runs on the local pool and on a 2-worker dask cluster.

The spec is the issue's: the torque-step case (2 s at 10 kHz, the default RK4 step),
5,000 Sobol plants over bulk modulus and inertia, each with PID and adaptive DSC =
10,000 runs. Timed, side by side in one process:

* ``simulate``: one `simulate` + `compute_metrics` call per run in this process (the
  per-run cost of the Python API, the baseline);
* the engine in this process: `engine.run_block` on blocks of 64 configurations (the
  compiled per-run cost, no pool);
* ``ehvs sweep`` on the local pool (all cores) and on a dask cluster of 2 single-thread
  worker processes on 127.0.0.1 (`distributed.LocalCluster`), whole sweeps, wall time
  from the call to the Parquet file; the two tables are compared row for row.

Machine-dependent: the numbers go to ``reports/benchmark.md`` (``nox -s benchmark``),
not into the deterministic report. Target (issue): 10,000 runs within 20 s on 2 cores.

Usage: ``python benchmarks/bench_sweep.py [--samples 5000]``
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.simulation import simulate
from ehvs_analysis.sweep.engine import run_block
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import parse_spec

SPEC = {
    "scenario": "torque-step", "controllers": ["pid", "adaptive-dsc"], "samples": 5000,
    "seed": 9173, "method": "sobol",
    "set": {"scenario.torque_steps": "0:-0.7,1.0:-1.2"},
    "vary": {
        "plant.bulk_modulus_pa": {"dist": "uniform", "low": 2.45e8, "high": 4.55e8},
        "plant.inertia_kg_m2": {"dist": "normal", "mean": 3.4e-3, "std": 0.34e-3,
                                "low": 2.72e-3, "high": 4.08e-3},
    },
}


def _same(a: pa.Table, b: pa.Table) -> bool:
    if a.column_names != b.column_names or a.num_rows != b.num_rows:
        return False
    for name in a.column_names:
        x, y = a.column(name), b.column(name)
        if pa.types.is_floating(x.type):
            if not np.array_equal(x.to_numpy().view(np.int64), y.to_numpy().view(np.int64)):
                return False
        elif x.to_pylist() != y.to_pylist():
            return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=5000, help="plants (x 2 controllers)")
    args = ap.parse_args()
    spec = parse_spec({**SPEC, "samples": args.samples}, "benchmark spec")
    configs = [spec.config(c) for c in spec.controllers]
    cores = len(os.sched_getaffinity(0))

    load0 = os.getloadavg()[0]
    n_single = 40
    for c in configs:  # every controller's loop compiled (or loaded) before the clock
        compute_metrics(simulate(config=c))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_single):
        compute_metrics(simulate(config=configs[i % 2]))
    per_simulate = (time.perf_counter() - t0) / n_single
    cpu_simulate = (time.process_time() - c0) / n_single

    block = [configs[i % 2] for i in range(64)]
    run_block(block[:2], 2)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(3):
        run_block(block, 2)
    per_engine = (time.perf_counter() - t0) / (3 * len(block))
    cpu_engine = (time.process_time() - c0) / (3 * len(block))

    def cpu_all() -> float:  # this process and every child it has reaped (pool workers)
        me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), cpu_all()
        local = run_sweep(spec, Path(tmp) / "local", progress=None)
        wall_local, cpu_local = time.perf_counter() - t0, cpu_all() - c0
        from distributed import LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address="127.0.0.1:0") as cluster:
            t0 = time.perf_counter()
            dask = run_sweep(spec, Path(tmp) / "dask", scheduler=cluster.scheduler_address,
                             progress=None)
            wall_dask = time.perf_counter() - t0
        same = _same(local.table, dask.table)
        n_rows = local.table.num_rows  # read while the folder exists

    runs = spec.runs
    print(f"sweep: {spec.scenario}, {spec.samples} plants x {len(spec.controllers)} controllers "
          f"= {runs} runs of 2 s at 10 kHz; {cores} cores; load average {load0:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after (other processes share the cores)")
    print(f"{'way':<38}{'wall s':>9}{'runs/s':>9}{'ms/run':>9}{'ratio':>7}{'CPU ms/run':>12}")
    rows = [("simulate + compute_metrics, 1 proc", per_simulate * runs, cpu_simulate),
            ("engine run_block, 1 proc", per_engine * runs, cpu_engine),
            (f"ehvs sweep, local pool, {cores} proc", wall_local, cpu_local / runs),
            ("ehvs sweep, dask, 2 workers", wall_dask, math.nan)]
    for name, wall, cpu in rows:
        est = "  (x runs, est.)" if "1 proc" in name else ""
        print(f"{name:<38}{wall:>9.2f}{runs / wall:>9.0f}{wall / runs * 1e3:>9.3f}"
              f"{per_simulate * runs / wall:>7.2f}{cpu * 1e3:>12.3f}{est}")
    idle = cpu_local / cores
    print(f"local pool: {wall_local:.1f} s wall ({'within' if wall_local <= 20 else 'OVER'} the "
          f"20 s target); its {cpu_local:.1f} CPU s over {cores} idle cores would be {idle:.1f} s")
    print(f"dask rows {'identical to' if same else 'DIFFER from'} the local pool's "
          f"({n_rows} rows, every column, to the bit)")


if __name__ == "__main__":
    main()
