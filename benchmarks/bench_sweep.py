"""Sweep throughput: 10,000 two-second runs on the local pool and on a 2-worker dask cluster.

The spec is the issue's: the torque-step case (2 s at 10 kHz, the default RK4 step),
5,000 Sobol plants over bulk modulus and inertia, each with PID and adaptive DSC =
10,000 runs, in blocks of 256 samples (512 runs, about half a second of one core's work,
the size the issue asks of a million-run sweep's blocks, a block a dask task; one pair of
sweeps at a spec's default block size, 64 samples, where a dask task runs 4 blocks
(`runner.blocks_per_task`), is printed too). Timed, side by side in one process:

* ``simulate``: one `simulate` + `compute_metrics` call per run in this process (the
  per-run cost of the Python API, the baseline);
* the engine in this process: `engine.run_block` on blocks of 64 configurations (the
  compiled per-run cost, no pool);
* the engine alone on the sweep's own blocks (packed as arrays, `engine.run_packed`: no
  row table, no Parquet, no file), CPU per run on one core: the compute below which the
  sweep time cannot go, scaled to 10,000 runs on every core;
* ``ehvs sweep`` on the local pool (all cores) and on a dask cluster of 2 single-thread
  worker processes on 127.0.0.1 (`executors.local_cluster`: its `LOCAL_CLUSTER_CONFIG`,
  then, for comparison, dask's default configuration), whole sweeps: the sweep
  time (`SweepResult.elapsed_s`, the ``N runs in X s`` of ``ehvs sweep``: the runs
  themselves, from the first block sent, every worker having compiled or loaded the engine
  before) and the wall time from the call to the Parquet file; the two tables are
  compared row for row. Their CPU per run is that of every process taking part over the
  call: this one (the client; on dask also the cluster's scheduler and nannies, which run
  in it) and the pool's workers, or the cluster's workers (their warm included).
  Then the Dask target's own figure: 3 rounds of a local-pool sweep and a dask sweep, each in a
  fresh process (``--sweep-way``), the order alternating from round to round, and the median
  of the rounds' ratios; one pair alone moved by 15 points from run to run on this shared
  virtual machine.

Then how a block's rows are configured, per row: a `RunConfig` per row
(`SweepSpec.config`, then `simulation.pack_runs`, as before) against the arrays of
`packing.pack_block`; and the start-up of a sweep in a fresh process, phase by phase
(imports, the draw with scipy.stats's import apart, the segment count, compiling the
engine from numba's cache, the pool's start, the client's block commits (checksum lines;
the workers write the blocks) and the final join). Last, a block's work as a worker does
it (`runner.block_rows`, the table, its Parquet bytes) in fresh processes side by side:
plain, under the environment dask's nanny gives its workers
(``MALLOC_TRIM_THRESHOLD_=65536``), and under it after `executors.steady_malloc`: CPU and
minor page faults per block; and an idle 2-worker local cluster's CPU, dask's defaults
against `LOCAL_CLUSTER_CONFIG`, in fresh processes side by side.

Machine-dependent: the numbers go to ``reports/benchmark.md`` (``nox -s benchmark``),
not into the deterministic report. Targets (issue 20): 10,000 two-second runs in <= 4 s
of sweep time on 2 cores; dask >= 90 % of the local pool's runs per second.

Usage: ``python benchmarks/bench_sweep.py [--samples 5000]`` (``--malloc`` or ``--idle``
alone: the block's page faults, the idle cluster)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.simulation import simulate
from ehvs_analysis.sweep.engine import run_block
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import DEFAULT_BLOCK_SIZE, parse_spec

SPEC = {
    "scenario": "torque-step", "controllers": ["pid", "adaptive-dsc"], "samples": 5000,
    "seed": 9173, "method": "sobol", "block_size": 256,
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


def _pid(_: object) -> int:
    return os.getpid()


def startup(samples: int) -> dict[str, float]:
    """The phases of a sweep's start in this (fresh) process, in s: run with ``--startup``."""
    from ehvs_analysis.sweep import runner
    from ehvs_analysis.sweep.executors import open_executor
    from ehvs_analysis.sweep.sampling import draw
    from ehvs_analysis.sweep.store import SweepStore

    def interpreter(code: str) -> float:  # best of 3, a fresh interpreter each
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True)
            best = min(best, time.perf_counter() - t0)
        return best

    bare = interpreter("pass")
    t = {"import (ehvs_analysis.cli and sweep.runner)":
         interpreter("import ehvs_analysis.cli, ehvs_analysis.sweep.runner") - bare}
    spec = parse_spec({**SPEC, "samples": samples}, "benchmark spec")
    t0 = time.perf_counter()
    from scipy.stats import qmc  # noqa: F401  (what a Sobol draw imports first)

    t["draw: importing scipy.stats (for qmc.Sobol)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    values = draw(spec)
    t["draw: the points and their distributions"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    runner._n_segments(spec, values)
    t["segment count"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    runner._warm(spec.controllers)  # what `run_sweep` has each worker do before its clock
    t["engine and the spec's laws from cache"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_executor() as ex:
        list(ex.map(_pid, range(ex.workers)))
    t["pool start and stop"] = time.perf_counter() - t0
    # The client's part of a commit is `record` (the workers encode and place the blocks,
    # inside the runs' time); `finish` joins the blocks after it.
    spent = {"record": 0.0, "finish": 0.0}
    for name in spent:
        def timed(self, *a, _f=getattr(SweepStore, name), _n=name):
            t1 = time.perf_counter()
            try:
                return _f(self, *a)
            finally:
                spent[_n] += time.perf_counter() - t1
        setattr(SweepStore, name, timed)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = runner.run_sweep(spec, Path(tmp) / "s", progress=None)
        wall = time.perf_counter() - t0
    t["block commits: the client's checksum lines (in the sweep time)"] = spent["record"]
    t["Parquet: joining the blocks"] = spent["finish"]
    t["sweep time (the runs)"] = res.elapsed_s
    t["run_sweep wall"] = wall
    return t


def idle_cluster(config: str, seconds: float = 10.0) -> dict[str, float]:
    """In this (fresh) process: a 2-worker cluster started as `executors.local_cluster` starts
    it, with ``config`` ("dask": dask's defaults; "ehvs": `LOCAL_CLUSTER_CONFIG`), left idle
    ``seconds`` after a second to settle: the CPU % of one core of this process (the
    scheduler and the nannies) and of each worker."""
    import psutil

    from ehvs_analysis.sweep import executors

    if config == "dask":
        executors.LOCAL_CLUSTER_CONFIG.clear()
    with executors.local_cluster(2):
        time.sleep(1.0)
        me = psutil.Process()
        procs = [me, *me.children(recursive=True)]  # the workers (and multiprocessing's helper)

        def cpu() -> list[float]:
            return [sum(p.cpu_times()[:2]) for p in procs]

        c0, t0 = cpu(), time.perf_counter()
        time.sleep(seconds)
        c1, dt = cpu(), time.perf_counter() - t0
    pct = [100 * (b - a) / dt for a, b in zip(c0, c1, strict=True)]
    return {"scheduler and nannies": pct[0],
            "workers": sorted(pct[1:], reverse=True)[:2]}


def _fresh(flag: str, way: str, *extra: str, env: dict[str, str] | None = None) -> dict:
    """``this script FLAG WAY EXTRA...`` in a fresh process: its last line, JSON."""
    out = subprocess.run([sys.executable, __file__, flag, way, *extra], env=env,
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _fresh_best(flag: str, ways: Iterable[str], score: Callable[[dict], float],
                env: Callable[[str], dict[str, str] | None] = lambda way: None,
                rounds: int = 2) -> dict[str, dict[str, Any]]:
    """``this script FLAG WAY`` (one JSON line) for each way in fresh processes, the ways
    interleaved; per way the answer of least ``score`` of ``rounds``."""
    best: dict[str, dict[str, Any]] = {}
    for _ in range(rounds):
        for way in ways:
            got = _fresh(flag, way, env=env(way))
            if way not in best or score(got) < score(best[way]):
                best[way] = got
    return best


def idle_costs() -> dict[str, dict[str, Any]]:
    """`idle_cluster` of each configuration in fresh processes, interleaved, the least total
    of 2 rounds per configuration."""
    best = _fresh_best("--idle-cluster", ("dask", "ehvs"),
                       lambda got: got["scheduler and nannies"] + sum(got["workers"]))
    for got in best.values():
        got["total"] = got["scheduler and nannies"] + sum(got["workers"])
    return best


def print_idle(costs: dict[str, dict[str, Any]]) -> None:
    print("an idle 2-worker local cluster (10 s; CPU % of one core; fresh processes, "
          "interleaved, best of 2):")
    names = {"dask": "dask's defaults", "ehvs": "local_cluster (LOCAL_CLUSTER_CONFIG)"}
    for config, got in costs.items():
        workers = " + ".join(f"{w:.2f}" for w in got["workers"])
        print(f"  {names[config]:<40}scheduler and nannies {got['scheduler and nannies']:5.2f}"
              f", workers {workers}; total {got['total']:5.2f}")


MALLOC_WAYS = {"plain process": ({}, False),
               "nanny's environment": ({"MALLOC_TRIM_THRESHOLD_": "65536"}, False),
               "nanny's environment, steady_malloc": ({"MALLOC_TRIM_THRESHOLD_": "65536"}, True)}


def block_costs(way: str, n_blocks: int = 8) -> dict[str, float]:
    """In this (fresh) process, ``MALLOC_WAYS[way]``'s environment set by the caller: CPU s
    and minor page faults per block of the spec, a block as a worker runs it, on a thread
    that is not the main one (as dask's task thread), best of 3 passes over ``n_blocks``."""
    import threading

    from ehvs_analysis.sweep import runner
    from ehvs_analysis.sweep.engine import warm_up
    from ehvs_analysis.sweep.executors import steady_malloc
    from ehvs_analysis.sweep.sampling import draw
    from ehvs_analysis.sweep.store import encode_block

    spec = parse_spec(SPEC, "benchmark spec")
    values = draw(spec)
    n_seg = runner._n_segments(spec, values)
    size = spec.block_size
    blocks = [(s, {k: v[s:s + size] for k, v in values.items()})
              for s in range(0, n_blocks * size, size)]
    warm_up(spec.controllers)  # not `runner._warm`, which would call steady_malloc
    if MALLOC_WAYS[way][1]:
        steady_malloc()
    got: dict[str, float] = {}

    def passes() -> None:
        for s, blk in blocks[:1]:  # the first block's allocations are every way's
            encode_block(runner._table(runner.block_rows(spec, s, blk, n_seg)))
        for _ in range(3):
            f0 = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
            c0 = time.thread_time()
            for s, blk in blocks:
                encode_block(runner._table(runner.block_rows(spec, s, blk, n_seg),
                                           runner._unapplied(spec)))
            cpu = (time.thread_time() - c0) / n_blocks
            faults = (resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - f0) / n_blocks
            if cpu < got.get("cpu_s", math.inf):
                got.update(cpu_s=cpu, faults=faults)
        got["runs"] = size * len(spec.controllers)

    thread = threading.Thread(target=passes)
    thread.start()
    thread.join()
    return got


def malloc_costs() -> dict[str, dict[str, float]]:
    """`block_costs` of each way in fresh processes, the ways interleaved, the least CPU of
    2 rounds per way."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    return _fresh_best("--malloc-way", MALLOC_WAYS, lambda got: got["cpu_s"],
                       lambda way: {**env, **MALLOC_WAYS[way][0]})


def print_malloc(costs: dict[str, dict[str, float]]) -> None:
    plain = costs["plain process"]["cpu_s"]
    runs = next(iter(costs.values()))["runs"]
    print(f"a block of {runs} runs as a worker runs it (rows, table, Parquet bytes; a thread "
          "that is not the main one; fresh processes, interleaved, best):")
    for way, got in costs.items():
        print(f"  {way:<40}{got['cpu_s'] * 1e3:>8.1f} ms CPU{got['faults']:>8.0f} minor "
              f"faults{got['cpu_s'] / plain:>7.2f}x")


def sweep_once(way: str, samples: int, block_size: int) -> dict[str, float]:
    """In this (fresh) process: one sweep of the spec (``block_size`` samples a block) on the
    local pool (``way`` "local") or on a fresh `executors.local_cluster` of 2 workers
    ("dask"); its sweep time."""
    from ehvs_analysis.sweep import executors

    spec = parse_spec({**SPEC, "samples": samples, "block_size": block_size}, "benchmark spec")
    with tempfile.TemporaryDirectory() as tmp:
        if way == "local":
            res = run_sweep(spec, Path(tmp) / "s", progress=None)
        else:
            with executors.local_cluster(2) as address:
                res = run_sweep(spec, Path(tmp) / "s", scheduler=address, progress=None)
    return {"sweep_s": res.elapsed_s}


def paired_rounds(samples: int, rounds: int = 3,
                  block_size: int = SPEC["block_size"]) -> list[dict[str, float]]:
    """``rounds`` pairs of sweeps, the local pool's and dask's, each in a fresh process, the
    order alternating (local then dask, dask then local, ...): a slow spell of the machine
    falls on one way of a pair as often as on the other."""
    out = []
    for r in range(rounds):
        got: dict[str, float] = {}
        for way in (("local", "dask") if r % 2 == 0 else ("dask", "local")):
            got[way] = _fresh("--sweep-way", way, "--samples", str(samples),
                              "--block-size", str(block_size))["sweep_s"]
        out.append(got)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=5000, help="plants (x 2 controllers)")
    ap.add_argument("--startup", action="store_true", help="time a sweep's start (JSON)")
    ap.add_argument("--malloc", action="store_true",
                    help="only a block's CPU and page faults under the nanny's environment")
    ap.add_argument("--malloc-way", choices=list(MALLOC_WAYS), help=argparse.SUPPRESS)
    ap.add_argument("--idle", action="store_true",
                    help="only an idle local cluster's CPU, dask's defaults and ehvs's")
    ap.add_argument("--idle-cluster", choices=("dask", "ehvs"), help=argparse.SUPPRESS)
    ap.add_argument("--sweep-way", choices=("local", "dask"), help=argparse.SUPPRESS)
    ap.add_argument("--block-size", type=int, default=SPEC["block_size"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sweep_way:
        print(json.dumps(sweep_once(args.sweep_way, args.samples, args.block_size)))
        return
    if args.startup:
        print(json.dumps(startup(args.samples)))
        return
    for way, measure in ((args.malloc_way, block_costs), (args.idle_cluster, idle_cluster)):
        if way:  # one way in this fresh process, for `_fresh_best`
            print(json.dumps(measure(way)))
            return
    for alone, part in ((args.malloc, lambda: print_malloc(malloc_costs())),
                        (args.idle, lambda: print_idle(idle_costs()))):
        if alone:
            part()
            return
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

    # The engine alone on the sweep's own blocks (packed as arrays, `run_packed`, nothing
    # else of a block): the compute the sweep time cannot go below, per run on one core.
    from ehvs_analysis.sweep.engine import run_packed
    from ehvs_analysis.sweep.packing import pack_block
    from ehvs_analysis.sweep.sampling import draw

    values = draw(spec)
    blocks = []
    for start in range(0, 4 * spec.block_size, spec.block_size):
        blk = {k: v[start:start + spec.block_size] for k, v in values.items()}
        blocks.append(pack_block(spec, blk, len(next(iter(blk.values())))).inputs)
    run_packed(*blocks[0])
    per_compute = math.inf
    for _ in range(3):  # best of 3 passes over 4 blocks: the least the machine's load added
        c0 = time.thread_time()
        for b in blocks:
            run_packed(*b)
        per_compute = min(per_compute, (time.thread_time() - c0)
                          / (len(blocks) * spec.block_size * len(spec.controllers)))

    def cluster_cpu() -> float:  # the live children: the cluster's nannies and workers
        import psutil

        total = 0.0
        for child in psutil.Process().children(recursive=True):
            try:
                c = child.cpu_times()
            except psutil.NoSuchProcess:
                continue
            total += c.user + c.system
        return total

    def cpu_all() -> float:  # this process and every child it has reaped (pool workers)
        me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), cpu_all()
        local = run_sweep(spec, Path(tmp) / "local", progress=None)
        wall_local, cpu_local = time.perf_counter() - t0, cpu_all() - c0
        x_local = local.elapsed_s
        from ehvs_analysis.sweep import executors

        dask_runs = {}
        for config in ("ehvs", "dask"):  # the local pool first: it forks only while no thread runs
            saved = dict(executors.LOCAL_CLUSTER_CONFIG)
            if config == "dask":
                executors.LOCAL_CLUSTER_CONFIG.clear()
            try:
                with executors.local_cluster(2) as address:
                    t0, c0 = time.perf_counter(), cpu_all() + cluster_cpu()
                    res = run_sweep(spec, Path(tmp) / config, scheduler=address, progress=None)
                    dask_runs[config] = (res, time.perf_counter() - t0,
                                         cpu_all() + cluster_cpu() - c0)
            finally:
                executors.LOCAL_CLUSTER_CONFIG.update(saved)
        dask, wall_dask, cpu_dask = dask_runs["ehvs"]
        x_dask = dask.elapsed_s
        x_default = dask_runs["dask"][0].elapsed_s
        same = _same(local.table, dask.table) and _same(local.table, dask_runs["dask"][0].table)
        n_rows = local.table.num_rows  # read while the folder exists

    # How the rows are configured: a RunConfig per row, or the block as arrays.
    from ehvs_analysis.simulation import pack_runs

    per_row = {}
    for size in sorted({min(spec.block_size, spec.samples), min(1024, spec.samples)}):
        blk = {k: v[:size] for k, v in values.items()}
        best_old = best_new = math.inf
        for _ in range(5):
            t0 = time.perf_counter()
            texts = [{v.key: v.text(blk[v.key][i]) for v in spec.vary} for i in range(size)]
            pack_runs([spec.config(c, tx) for tx in texts for c in spec.controllers])
            t1 = time.perf_counter()
            pack_block(spec, blk, size)
            best_old, best_new = min(best_old, t1 - t0), min(best_new, time.perf_counter() - t1)
        per_row[size] = (best_old, best_new, size * len(spec.controllers))
    child = subprocess.run([sys.executable, __file__, "--startup", "--samples", str(args.samples)],
                           capture_output=True, text=True, check=True)
    pairs = paired_rounds(args.samples)
    default_pair = paired_rounds(args.samples, 1, DEFAULT_BLOCK_SIZE)[0]
    phases = json.loads(child.stdout.strip().splitlines()[-1])

    runs = spec.runs
    print(f"sweep: {spec.scenario}, {spec.samples} plants x {len(spec.controllers)} controllers "
          f"= {runs} runs of 2 s at 10 kHz in blocks of {spec.block_size} samples "
          f"({spec.block_size * len(spec.controllers)} runs); {cores} cores; load average {load0:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after (other processes share the cores)")
    print(f"{'way':<38}{'wall s':>9}{'runs/s':>9}{'ms/run':>9}{'ratio':>7}{'CPU ms/run':>12}")
    rows = [("simulate + compute_metrics, 1 proc", per_simulate * runs, cpu_simulate),
            ("engine run_block, 1 proc", per_engine * runs, cpu_engine),
            (f"ehvs sweep, local pool, {cores} proc", wall_local, cpu_local / runs),
            ("ehvs sweep, dask, 2 workers", wall_dask, cpu_dask / runs)]
    for name, wall, cpu in rows:
        est = "  (x runs, est.)" if "1 proc" in name else ""
        print(f"{name:<38}{wall:>9.2f}{runs / wall:>9.0f}{wall / runs * 1e3:>9.3f}"
              f"{per_simulate * runs / wall:>7.2f}{cpu * 1e3:>12.3f}{est}")
    idle = cpu_local / cores
    scale = 10_000 / runs
    print(f"sweep time (the runs, `N runs in X s`): local pool {x_local:.2f} s, dask "
          f"{x_dask:.2f} s; for 10,000 runs {x_local * scale:.2f} s "
          f"({'within' if x_local * scale <= 4 else 'OVER'} the 4 s target); its "
          f"{cpu_local:.1f} CPU s over {cores} idle cores would be {idle:.1f} s of wall")
    floor = per_compute * 10_000 / cores
    print(f"the engine alone (run_packed on the sweep's packed blocks, CPU of one core, best of "
          f"3): {per_compute * 1e3:.3f} ms/run; 10,000 runs = {per_compute * 10_000:.2f} CPU s "
          f"= {floor:.2f} s on {cores} cores at perfect scaling ({floor / 4:.0%} of the 4 s "
          "target before anything else of a block)")
    print(f"dask runs/s = {x_local / x_dask:.0%} of the local pool's (target >= 90 %; the "
          f"cluster of executors.local_cluster); on a cluster of dask's default configuration "
          f"{x_default:.2f} s, {x_local / x_default:.0%}; dask rows "
          f"{'identical to' if same else 'DIFFER from'} the local pool's ({n_rows} rows, "
          "every column, to the bit)")
    print(f"dask against the local pool in fresh processes, {len(pairs)} rounds, the order "
          "alternating: sweep times local "
          + "/".join(f"{p['local']:.2f}" for p in pairs) + " s, dask "
          + "/".join(f"{p['dask']:.2f}" for p in pairs) + " s; dask runs/s = "
          + "/".join(f"{p['local'] / p['dask']:.0%}" for p in pairs)
          + f" of the local pool's, median "
          f"{statistics.median(p['local'] / p['dask'] for p in pairs):.0%}")
    print(f"the same at a spec's default block size ({DEFAULT_BLOCK_SIZE} samples, "
          f"{DEFAULT_BLOCK_SIZE * len(spec.controllers)} runs a block, one pair): local "
          f"{default_pair['local']:.2f} s, dask {default_pair['dask']:.2f} s, dask runs/s = "
          f"{default_pair['local'] / default_pair['dask']:.0%} of the local pool's")
    print(f"{'configuring a block':<38}{'rows':>6}{'RunConfig us/row':>18}{'arrays us/row':>15}"
          f"{'ratio':>7}")
    for size, (old, new, rows_) in per_row.items():
        print(f"{'  block of ' + str(size) + ' samples':<38}{rows_:>6}{old / rows_ * 1e6:>18.1f}"
              f"{new / rows_ * 1e6:>15.2f}{old / new:>7.1f}")
    print("start-up of a sweep in a fresh process (s):")
    for name, sec in phases.items():
        print(f"  {name:<48}{sec:>8.3f}")
    print_malloc(malloc_costs())
    print_idle(idle_costs())


if __name__ == "__main__":
    main()
