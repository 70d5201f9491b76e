"""The sweep client's memory: a 100,000-run sweep against a 10,000-run one.

The client (the process that calls `run_sweep`) draws every row's values up front (a few
floats per sample), then holds one block of rows at a time: each block is committed as it
comes back, and `results.parquet` is written block by block. So its peak memory must not
grow with the number of runs beyond the drawn values. Each size runs in a fresh process
(``ru_maxrss`` is a high-water mark), on the local pool (the workers' memory is theirs),
with runs of 2 ms (20 samples at 10 kHz) so that the count, not the run, dominates.

Printed per size: runs, blocks, wall time, the client's peak RSS and its peak above the
same process's RSS after import and warm-up (the part the sweep itself adds).

Usage: ``python benchmarks/bench_sweep_memory.py [--sizes 10000 100000] [--workers 2]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = r"""
import json, resource, sys, tempfile, time
from pathlib import Path
from ehvs_analysis.sweep.engine import warm_up
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import parse_spec

runs, workers, folder = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
text = f'''
scenario = "constant"
controllers = ["pid"]
samples = {runs}
seed = 11
method = "random"
block_size = 1000
[set]
"scenario.duration_s" = 0.002
[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 2.45e8
high = 4.55e8
[vary."pid.kp"]
dist = "uniform"
low = 0.12
high = 0.22
'''
warm_up()
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
import tomllib
res = run_sweep(parse_spec(tomllib.loads(text)), folder / "out", workers=workers, progress=None)
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"runs": res.runs, "blocks": -(-runs // 1000), "wall_s": wall,
                  "peak_mb": peak / 1024, "added_mb": (peak - base) / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    print(f"{'runs':>8} {'blocks':>7} {'wall s':>8} {'client peak MB':>15} {'added MB':>9}")
    for n in args.sizes:
        with tempfile.TemporaryDirectory() as tmp:
            r = subprocess.run([sys.executable, "-c", CHILD, str(n), str(args.workers), tmp],
                               capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit(f"the {n}-run sweep failed:\n{r.stderr[-3000:]}")
            out = r.stdout
        r = json.loads(out)
        print(f"{r['runs']:>8} {r['blocks']:>7} {r['wall_s']:>8.1f} {r['peak_mb']:>15.1f} "
              f"{r['added_mb']:>9.1f}")


if __name__ == "__main__":
    main()
