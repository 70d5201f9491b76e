"""Wall time of the torque estimators on a 2 s run (issue 5 budget: <= 2 s each).

The run: ``torque-step`` under ``adaptive-dsc`` with realistic noise (0.1 rad/s,
50 kPa), 20001 samples at 10 kHz. Each filter runs at its default rate (KF 10 kHz,
EKF 2 kHz, UKF 1 kHz) and, for comparison, at the others. The first call of each
filter (numba compilation of the step map, cached on disk afterwards) is not timed.

Usage: ``python benchmarks/bench_estimation.py [--repeat 5]``
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

from ehvs_analysis import SCENARIOS, Run, simulate
from ehvs_analysis.estimation.compare import compare_estimates
from ehvs_analysis.estimation.estimate import estimate_torque


def noisy_run_and_repeats(doc: str) -> tuple[Run, int]:
    """The benchmarks' run (``torque-step``, adaptive DSC, 0.1 rad/s and 50 kPa of noise,
    seed 1) and ``--repeat`` from the command line (``doc``: the script's docstring)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    sc = dataclasses.replace(SCENARIOS["torque-step"], omega_noise_std_rad_s=0.1,
                             pressure_noise_std_pa=5e4, seed=1)
    return simulate(sc, "adaptive-dsc"), args.repeat


def main() -> None:
    run, repeat = noisy_run_and_repeats(__doc__)
    print(f"run {run.name}: {len(run)} samples, {run.config.scenario.duration_s:g} s; "
          f"best/median of {repeat}")
    for name, rate in (("kf", None), ("kf", 2000.0), ("ekf", None), ("ekf", 5000.0),
                       ("ukf", None), ("ukf", 2000.0)):
        est = estimate_torque(run, name, rate_hz=rate)  # warm-up (compilation)
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            est = estimate_torque(run, name, rate_hz=rate)
            times.append(time.perf_counter() - t0)
        seg = compare_estimates(run, {name: est}, include_controller=False).report(name).segments[-1]
        steps = len(est) - 1
        print(f"{name:4} at {est.rate_hz:6.0f} Hz: min {min(times):6.3f} s, median "
              f"{statistics.median(times):6.3f} s ({min(times) / steps * 1e6:5.1f} us/step); "
              f"after the step: RMSE {seg.rmse_nm:.4f} N m, settle {seg.settle_time_s:.4f} s, "
              f"std {seg.steady_std_nm:.4f} N m")


if __name__ == "__main__":
    main()
