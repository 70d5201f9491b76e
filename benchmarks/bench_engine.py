"""The lockstep engine per run against the engine it replaced and the scalar floor.

Side by side in one process, repeated and interleaved (each round times every way
once, in turn, every other round in the reverse order; medians and best of the rounds), on 2 s DSC runs of the torque-step
case (20,001 samples, one RK4 step per 100 us sample), 64 plants over the bulk
modulus:

* the lockstep engine: `sweep.engine.run_packed` on the 64 packed runs (`_kernels.LANES`
  lanes in lockstep, two vectors of `_kernels.VECTOR` interleaved, metrics as running
  sums), and `run_block` whole (packing included);
* today's engine: the `run_block` of the commit before the lockstep engine (its
  `_kernels.sweep_block`, read out of git history: one run after the other, each
  logging 19 rows and scoring them afterwards);
* the floors (`minimal_loops`): the same plant RK4 and DSC law written out, nothing
  logged, scored or counted, no per-call arrays: one plant at a time (the scalar floor),
  `VECTOR` plants in lockstep (the lockstep floor; scalar / lockstep is the lane
  speed-up), and ``2 * VECTOR`` plants as two vectors interleaved in one pass (a second
  independent dependency chain hides the divisions' latency: the engine's way). The lockstep
  loops are compiled at the engine's forced vector width (`minimal_loops.compile_floors`).
  All end each plant at `simulate`'s last speed to the bit (checked);
* `simulate` of one 2 s paper run (constant / dsc, logged, as the CLI runs it), and its
  parts: the set-up (`pack_runs`, the score arrays), the compiled loop alone
  (`engine_one` into a reused log), the rest (the channel views, the `Run`).

The targets (issue 20): the engine per run within 1.5x of the lockstep floor (the scalar
floor divided by the lane speed-up; the faster of the two lockstep floors), and at least 5x faster than today's run_block;
`simulate` of the 2 s paper run within 2 ms. ``--json PATH`` writes the figures.

It also checks the generated code: DSC's loop of `engine_block` compiled afresh (numba shows no
assembly of cached code) in a child process with an empty cache, counting packed
``vdivpd``/``vsqrtpd`` on ymm/zmm registers against scalar ``vdivsd``/``vsqrtsd``.

Figures: ns per sample per plant, and ratios. Usage:
``python benchmarks/bench_engine.py [--rounds 7] [--baseline-commit aa52ac1] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import minimal_loops
import numpy as np

from ehvs_analysis import SCENARIOS, simulate
from ehvs_analysis._kernels import (
    GROWTH_RESOLUTION,
    LANES,
    N_ROWS,
    SETTLING_BAND,
    VECTOR,
    engine_one,
)
from ehvs_analysis.controllers import CONTROLLERS
from ehvs_analysis.overrides import apply_overrides
from ehvs_analysis.run import RunConfig
from ehvs_analysis.simulation import new_scores, pack_runs
from ehvs_analysis.sweep.engine import run_block, run_packed

ROOT = Path(__file__).resolve().parents[1]


def load_baseline(commit: str, where: Path):
    """The kernels module of ``commit`` (self-contained: it imports nothing of the package)."""
    src = subprocess.run(["git", "show", f"{commit}:ehvs_analysis/_kernels.py"], cwd=ROOT,
                         check=True, capture_output=True, text=True).stdout
    path = where / "baseline_kernels.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("baseline_kernels", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["baseline_kernels"] = mod
    spec.loader.exec_module(mod)
    return mod


def baseline_block(old, packed):
    """That commit's ``sweep_block`` on the packed runs (its 27 arrays)."""
    runs, prof, segs, noise = packed
    m = len(runs.n)
    mout = np.empty((m, len(old.RunMetric)))
    kseg = segs.index.shape[1]
    sout = np.empty((m, kseg, len(old.SegmentMetric)))
    skind = np.empty((m, kseg), dtype=np.int64)
    bad = np.empty(m, dtype=np.int64)
    counters = np.zeros((m, 3), dtype=np.int64)

    def call():
        old.sweep_block(runs.kind, runs.param, runs.model, runs.plant, runs.x0, runs.n,
                        runs.substeps, runs.ts, prof.ref_t, prof.ref_v, prof.ref_len, prof.tq_t,
                        prof.tq_v, prof.tq_len, noise.omega, noise.pressure, noise.row, segs.index,
                        segs.is_ref, segs.count, 0.02, 1e-9, mout, sout, skind, bad, counters)
        return mout

    return call


_ASM = """
import re
from ehvs_analysis._kernels import Kind, engine_kernel
from ehvs_analysis.run import RunConfig
from ehvs_analysis.model.scenarios import SCENARIOS
from ehvs_analysis.controllers import CONTROLLERS
from ehvs_analysis.sweep.engine import run_block
run_block([RunConfig(scenario=SCENARIOS["torque-step"], controller=CONTROLLERS["dsc"]())], 2)
asm = "\\n".join(engine_kernel(Kind.DSC, False).inspect_asm().values())
for op in ("vdivpd", "vsqrtpd"):
    for reg in ("xmm", "ymm", "zmm"):
        print(op, reg, len(re.findall(op + r"\\s+[^\\n]*%" + reg, asm)))
print("vdivsd", "-", len(re.findall(r"vdivsd", asm)))
print("vsqrtsd", "-", len(re.findall(r"vsqrtsd", asm)))
"""


def packed_instructions() -> dict[tuple[str, str], int]:
    """Counts of packed and scalar divisions and square roots in DSC's loop (fresh)."""
    import os

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        out = subprocess.run([sys.executable, "-c", _ASM], env=env, check=True,
                             capture_output=True, text=True).stdout.split()
    return {(out[i], out[i + 1]): int(out[i + 2]) for i in range(0, len(out), 3)}


def configs(n: int) -> list[RunConfig]:
    base = RunConfig(scenario=SCENARIOS["torque-step"], controller=CONTROLLERS["dsc"]())
    beta = np.linspace(2.45e8, 4.55e8, n)
    return [apply_overrides(base, [f"plant.bulk_modulus_pa={float(b)!r}"]) for b in beta]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--baseline-commit", default="aa52ac1")
    ap.add_argument("--plants", type=int, default=64)
    ap.add_argument("--no-asm", action="store_true", help="skip the generated-code check")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here too")
    args = ap.parse_args()
    plants = args.plants - args.plants % (2 * VECTOR)  # the pair floor's groups
    cfgs = configs(plants)
    packed = pack_runs(cfgs)
    runs = packed[0]
    n = int(runs.n[0])
    paper = RunConfig(scenario=SCENARIOS["constant"], controller=CONTROLLERS["dsc"]())
    floors_exact = minimal_loops.check(cfgs, packed,
                                       [simulate(config=c) for c in cfgs[:2 * VECTOR]])
    ts, ref, tl, cp = minimal_loops.inputs(cfgs[0], packed)

    def scalar_floor():
        return [minimal_loops.scalar_dsc(cp, runs.model[i], runs.plant[i], runs.x0[i], n, ts,
                                         ref, tl) for i in range(plants)]

    def lockstep_floor():
        return [minimal_loops.lockstep_dsc(cp, runs.model[g:g + VECTOR], runs.plant[g:g + VECTOR],
                                           runs.x0[g:g + VECTOR], n, ts, ref, tl)
                for g in range(0, plants, VECTOR)]

    def pair_floor():
        return [minimal_loops.lockstep_dsc_pair(cp, runs.model[g:g + 2 * VECTOR],
                                                runs.plant[g:g + 2 * VECTOR],
                                                runs.x0[g:g + 2 * VECTOR], n, ts, ref, tl)
                for g in range(0, plants, 2 * VECTOR)]

    paper_packed = pack_runs([paper])
    paper_log = np.empty((N_ROWS + 2, int(paper_packed[0].n[0])))

    def sim_setup():
        return pack_runs([paper]), new_scores(1, int(paper_packed[2].count[0]))

    def sim_loop():
        engine_one(*paper_packed, SETTLING_BAND, GROWTH_RESOLUTION,
                   new_scores(1, int(paper_packed[2].count[0])), paper_log)

    with tempfile.TemporaryDirectory() as tmp:
        old = load_baseline(args.baseline_commit, Path(tmp))
        block_old = baseline_block(old, packed)
        new = run_packed(*packed)
        got_old = block_old()
        same = np.array_equal(new.metrics[:, : got_old.shape[1]][:, [0, 1, 6, 7, 9]],
                              got_old[:, [0, 1, 6, 7, 9]], equal_nan=True)
        scalar_floor()
        lockstep_floor()
        pair_floor()
        simulate(config=paper)
        old_name = f"today's run_block ({args.baseline_commit})"
        ways = {
            "lockstep engine (run_packed)": lambda: run_packed(*packed),
            "lockstep engine (run_block, packing incl.)": lambda: run_block(cfgs, 2),
            old_name: block_old,
            "scalar floor (minimal loop, one plant)": scalar_floor,
            f"lockstep floor (minimal loop, {VECTOR} plants)": lockstep_floor,
            f"lockstep floor ({2 * VECTOR} plants, 2 vectors)": pair_floor,
        }
        times: dict[str, list[float]] = {k: [] for k in ways}
        sim_times = []
        parts: dict[str, list[float]] = {"set-up": [], "loop": []}
        for rnd in range(args.rounds):
            # every other round in the reverse order: on a shared machine a way's place in
            # the round moved its time by 5-10 % (the first ran slowest)
            order = list(ways.items())
            for name, fn in order if rnd % 2 == 0 else order[::-1]:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
            for _ in range(3):
                t0 = time.perf_counter()
                simulate(config=paper)
                sim_times.append(time.perf_counter() - t0)
                for name, fn in (("set-up", sim_setup), ("loop", sim_loop)):
                    t0 = time.perf_counter()
                    fn()
                    parts[name].append(time.perf_counter() - t0)
    pair_name = f"lockstep floor ({2 * VECTOR} plants, 2 vectors)"
    per = plants * n  # plant-samples of every way (the floors' groups divide the plants)
    med = {k: float(np.median(v)) / per * 1e9 for k, v in times.items()}
    best = {k: min(v) / per * 1e9 for k, v in times.items()}
    floor_ns = med["scalar floor (minimal loop, one plant)"]
    lock8_ns = med[f"lockstep floor (minimal loop, {VECTOR} plants)"]
    lock16_ns = med[pair_name]
    lock_ns = min(lock8_ns, lock16_ns)  # the faster lockstep floor: the lane speed-up
    old_ns = med[old_name]
    print(f"{plants} DSC runs of torque-step, 2 s, {n} samples each; lanes of {LANES} "
          f"({LANES // VECTOR} vectors of {VECTOR}); "
          f"{args.rounds} interleaved rounds; ns per sample per plant, median (best)")
    print(f"{'way':<46}{'ns':>8}{'best':>8}{'vs floor':>10}{'vs lockstep':>12}{'vs today':>10}")
    for k in ways:
        print(f"{k:<46}{med[k]:>8.1f}{best[k]:>8.1f}{med[k] / floor_ns:>9.2f}x"
              f"{med[k] / lock_ns:>11.2f}x{old_ns / med[k]:>9.2f}x")
    engine = med["lockstep engine (run_packed)"]
    ratio = (np.array(times[f"lockstep floor (minimal loop, {VECTOR} plants)"])
             / np.array(times[pair_name]))  # round by round (the same plants each)
    print(f"interleaving two vectors in the floor: {lock8_ns / lock16_ns:.2f}x the speed of one "
          f"(median of the rounds' ratios {np.median(ratio):.2f}x)")
    print(f"lane speed-up of the floor: {floor_ns / lock_ns:.2f}x; the engine per run: "
          f"{engine / lock_ns:.2f}x the lockstep floor (target <= 1.5x), "
          f"{old_ns / engine:.1f}x faster than today's run_block (target >= 5x)")
    print(f"the floors end every plant at simulate's last speed, to the bit: "
          f"{'yes' if floors_exact else 'NO'}")
    print(f"rows equal today's engine on the unchanged metrics (samples, duration, max |u|, "
          f"saturation, final error): {'yes' if same else 'NO'}")
    wide = None
    if not args.no_asm:
        counts = packed_instructions()
        wide = sum(v for (op, reg), v in counts.items() if reg in ("ymm", "zmm"))
        print("generated code of DSC's engine_block loop (fresh compile): " + ", ".join(
            f"{op} {reg} {v}" for (op, reg), v in counts.items()) + f"; packed on ymm/zmm: "
            f"{'yes' if wide else 'NO'}")
    sim = np.array(sim_times)
    print(f"simulate, one 2 s paper run (constant / dsc, {len(simulate(config=paper))} samples, "
          f"logged): {np.median(sim) * 1e3:.2f} ms median, {sim.min() * 1e3:.2f} ms best of "
          f"{len(sim)} (target <= 2 ms); the scalar floor's 2 s run: "
          f"{floor_ns * n * 1e-6:.2f} ms")
    setup_ms = float(np.median(parts["set-up"])) * 1e3
    loop_ms = float(np.median(parts["loop"])) * 1e3
    print(f"  of which: set-up (pack_runs, score arrays) {setup_ms:.3f} ms, the compiled loop "
          f"(engine_one, logging {N_ROWS + 2} rows) {loop_ms:.2f} ms ({loop_ms / (floor_ns * n * 1e-6):.2f}x "
          f"the scalar floor's run), the rest (channels, Run) "
          f"{np.median(sim) * 1e3 - setup_ms - loop_ms:.3f} ms (medians)")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "engine_ns": engine, "old_ns": old_ns, "floor_ns": floor_ns, "lockstep_ns": lock_ns,
            "lockstep8_ns": lock8_ns, "lockstep16_ns": lock16_ns,
            "simulate_setup_ms": setup_ms, "simulate_loop_ms": loop_ms,
            "engine_vs_lockstep": engine / lock_ns, "speedup_vs_old": old_ns / engine,
            "simulate_ms": float(np.median(sim)) * 1e3, "simulate_best_ms": float(sim.min()) * 1e3,
            "floors_exact": floors_exact, "packed": wide}, indent=2) + "\n")


if __name__ == "__main__":
    main()
