"""The torque estimators compiled against filterpy's step per sample, side by side (issue 20).

One 2 s run, ``torque-step`` under ``adaptive-dsc`` with realistic noise (0.1 rad/s,
50 kPa, seed 1: 20001 samples at 10 kHz); each filter at its default rate (KF 10 kHz,
EKF 2 kHz, UKF 1 kHz). ``estimate_torque`` (the compiled loop over the run) and
``reference_estimate`` (the same filters through filterpy, one Python step per filter
step) are timed as whole calls, setup included, alternating within every repeat so
that both see the same machine load; the first call of each is not timed (numba's
cache load). Printed: best and median wall time of each, its CPU time (the process's,
less sensitive to other processes on a shared machine), their ratio (median over
median, and the median of the per-repeat ratios), the <= 50 ms target (median wall
and CPU time: on a busy machine the wall time is the CPU time times the load), and how
far the compiled
estimates are from filterpy's: the largest difference of any state, covariance entry
or NIS, relative to that channel's largest magnitude over the run.

Usage: ``python benchmarks/bench_filters.py [--repeat 5]``
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from bench_estimation import noisy_run_and_repeats  # beside this script

from ehvs_analysis.estimation.estimate import estimate_torque, reference_estimate

TARGET_S = 0.05
"""Issue 20's budget for one filter over a 2 s run."""


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    """Worst channel's largest difference over its largest magnitude (axis 0: time)."""
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    return float(np.max(np.max(np.abs(a - b), axis=0) / np.max(np.abs(b), axis=0)))


def main() -> None:
    run, repeat = noisy_run_and_repeats(__doc__)
    filters = ("kf", "ekf", "ukf")
    ways = {"compiled": estimate_torque, "filterpy": reference_estimate}
    last = {(f, w): fn(run, f) for f in filters for w, fn in ways.items()}  # warm-up
    times: dict[tuple[str, str], list[float]] = {key: [] for key in last}
    cpu: dict[tuple[str, str], list[float]] = {key: [] for key in last}
    for _ in range(repeat):
        for f in filters:
            for w, fn in ways.items():
                c0, t0 = time.process_time(), time.perf_counter()
                last[f, w] = fn(run, f)
                times[f, w].append(time.perf_counter() - t0)
                cpu[f, w].append(time.process_time() - c0)
    print(f"run {run.name}: {len(run)} samples, {run.config.scenario.duration_s:g} s; whole "
          f"estimate calls, compiled and filterpy alternating, {repeat} repeats; best (median)")
    for f in filters:
        c, r = times[f, "compiled"], times[f, "filterpy"]
        est, ref = last[f, "compiled"], last[f, "filterpy"]
        ratios = [b / a for a, b in zip(c, r, strict=True)]
        print(f"{f:4} at {est.rate_hz:5.0f} Hz ({len(est) - 1} steps): compiled "
              f"{min(c) * 1e3:6.1f} ({statistics.median(c) * 1e3:6.1f}) ms, filterpy "
              f"{min(r) * 1e3:7.1f} ({statistics.median(r) * 1e3:7.1f}) ms; filterpy / compiled "
              f"{statistics.median(r) / statistics.median(c):5.0f}x (per repeat "
              f"{statistics.median(ratios):.0f}x)")
        cc, cr = statistics.median(cpu[f, "compiled"]), statistics.median(cpu[f, "filterpy"])
        verdict = {True: "within", False: "OVER"}
        print(f"     CPU time, median: compiled {cc * 1e3:.1f} ms, filterpy {cr * 1e3:.1f} ms; "
              f"the {TARGET_S * 1e3:.0f} ms target: wall "
              f"{verdict[statistics.median(c) <= TARGET_S]}, CPU {verdict[cc <= TARGET_S]}")
        print(f"     compiled vs filterpy, worst channel relative to its largest value: states "
              f"{_relative(est.states, ref.states):.1e}, covariances "
              f"{_relative(est.covariances, ref.covariances):.1e}, NIS "
              f"{_relative(est['nis'][1:], ref['nis'][1:]):.1e}; torque "
              f"{np.max(np.abs(est['torque_hat_nm'] - ref['torque_hat_nm'])):.1e} N m")


if __name__ == "__main__":
    main()
