"""A cold numba cache under several dask workers at once: one compiles, the others load.

Starts a dask scheduler and ``--workers`` worker processes (nannies included) on 127.0.0.1
with an empty ``NUMBA_CACHE_DIR``, runs a small sweep on them, and asks each worker how
its block loops were obtained (numba's dispatcher statistics of the spec's two laws'
loops: a cache miss is a compile, a hit a load). Under the host's compile lock (`ehvs_analysis.sweep.executors.warmed`)
exactly one worker compiles; the rows are compared with the local pool's. Prints the
wall time, the compiles and loads, and whether the rows agree.

Usage: ``python benchmarks/bench_cold_cache.py [--workers 3]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

SPEC = """
scenario = "constant"
controllers = ["pid", "dsc"]
samples = 48
seed = 4
method = "random"
block_size = 4
[set]
"scenario.duration_s" = 0.2
[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 2.45e8
high = 4.55e8
"""


def _kernel_stats() -> tuple[int, int]:  # runs on a worker
    """Compiles and cache loads of the spec's block loops (PID's and DSC's) in this worker."""
    from ehvs_analysis._kernels import Kind, engine_kernel

    loops = [engine_kernel(k, False).stats for k in (Kind.PID, Kind.DSC)]
    return (sum(sum(s.cache_misses.values()) for s in loops),
            sum(sum(s.cache_hits.values()) for s in loops))


def main() -> None:
    from dask_processes import DaskProcesses
    from test_sweep import same_rows

    from ehvs_analysis.sweep.runner import run_sweep
    from ehvs_analysis.sweep.spec import parse_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=3)
    args = ap.parse_args()
    spec = parse_spec(tomllib.loads(SPEC))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = {"NUMBA_CACHE_DIR": str(tmp / "numba-cache")}
        with DaskProcesses(tmp / "cluster", args.workers, env=env) as cluster:
            t0 = time.perf_counter()
            res = run_sweep(spec, tmp / "dask", scheduler=cluster.address, progress=None)
            wall = time.perf_counter() - t0
            with cluster.client() as c:
                stats = c.run(_kernel_stats)
        local = run_sweep(spec, tmp / "local", workers=2, progress=None)
        compiles = sum(m for m, _ in stats.values())
        loads = sum(h for _, h in stats.values())
        print(f"{args.workers} dask workers on an empty NUMBA_CACHE_DIR: sweep of {res.runs} "
              f"runs in {wall:.1f} s; the two block loops compiled {compiles} times, loaded "
              f"from the cache {loads} times; rows equal the local pool's: "
              f"{same_rows(res.table, local.table)}")


if __name__ == "__main__":
    main()
