"""Wall time of one sampled closed loop simulated three ways, with their agreement.

The loop: the ``constant`` paper case (40 rad/s from rest, T_L = -0.7 N m) under the
default DSC at 10 kHz with zero-order hold. All three ways run the *same* controller
law (the package's compiled ``controller_step``/``controller_update``) at the same
samples; they differ in how the plant is integrated between samples:

1. ehvs-analysis: ``simulate()`` - compiled loop, fixed-step RK4, one 100 us step per
   sample (the default `SimSettings`).
2. scipy: ``solve_ivp`` over each sample interval (RK45, per-state atol).
3. python-control: an ``nlsys`` of the plant and ``input_output_response`` over each
   sample interval (it calls solve_ivp; same tolerances).

Accuracy is matched by giving the baselines tolerances at least as tight as the RK4
error and checking every result against a Radau reference (rtol 1e-10, per-state
atol). The baselines are timed on a window (default 0.3 s of the 2 s case), several
times (``--baseline-repeat``), each round interleaved with the package's full case so
that all see the same load; the medians are compared per simulated second, the
package's from its full 2 s case (a 0.3 s window would carry `simulate`'s fixed cost,
packing and allocation, into a per-second figure).

Beside them, the floors of the same 2 s case (`minimal_loops`: the plant RK4 and the DSC
law written out, nothing logged, no per-call arrays): one plant, and `VECTOR` identical
plants in lockstep (per plant), timed in the package's rounds; both end at
`simulate`'s last speed to the bit (checked).

Usage: ``python benchmarks/bench_closed_loop.py [--window-s 0.3] [--repeat 20]
[--baseline-repeat 3]``
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import control as ct
import minimal_loops
import numpy as np
from scipy.integrate import solve_ivp

from ehvs_analysis import (
    SCENARIOS,
    PlantParams,
    Run,
    simulate,
)
from ehvs_analysis._kernels import N_CSTATE, N_INTERNALS, controller_step, controller_update
from ehvs_analysis.model.params import plant_coefficients
from ehvs_analysis.model.plant import plant_rhs
from ehvs_analysis.simulation import pack_runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference_loop import reference_run

ATOL = np.array([1e-8, 1e-2, 1e-15])  # rad/s, Pa, m^2: far below each state's scale
RTOL = 1e-8


def sampled_loop(run: Run, n: int, integrate) -> np.ndarray:
    """Run the package's controller law at each sample, the plant by ``integrate``."""
    cfg = run.config
    ctrl, sc, ts = cfg.controller, cfg.scenario, cfg.settings.sample_time_s
    cp, cm = ctrl.pack(), plant_coefficients(cfg.params)
    umax = cfg.params.max_voltage_v
    cs, internals = np.zeros(N_CSTATE), np.zeros(N_INTERNALS)
    x = np.array(sc.initial_state, dtype=float)
    ref = sc.reference_at(np.arange(n) * ts)
    tq = sc.torque_at(np.arange(n) * ts)
    omega = np.empty(n)
    for k in range(n):
        omega[k] = x[0]
        u_cmd = controller_step(int(ctrl.kind), cp, cm, cs, x[0], x[1], ref[k], ts, internals)
        u = min(max(u_cmd, -umax), umax)
        controller_update(int(ctrl.kind), cp, cm, cs, x[0], ref[k], u_cmd, u, ts)
        x = integrate(k * ts, ts, x, u, float(tq[k]))
    return omega


def scipy_step(params: PlantParams):
    def f(t, x, u, tl):
        return plant_rhs(x, u, tl, params)

    def integrate(t0, ts, x, u, tl):
        sol = solve_ivp(f, (t0, t0 + ts), x, method="RK45", args=(u, tl), rtol=RTOL, atol=ATOL)
        return sol.y[:, -1]

    return integrate


def control_step(params: PlantParams):
    def updfcn(t, x, u, p):
        return plant_rhs(x, u[0], u[1], params)

    plant = ct.nlsys(updfcn, None, inputs=["u_v", "torque_nm"], states=3, outputs=3,
                     name="servo")

    def integrate(t0, ts, x, u, tl):
        resp = ct.input_output_response(
            plant, [t0, t0 + ts], np.array([[u, u], [tl, tl]]), x, return_states=True,
            solve_ivp_kwargs={"method": "RK45", "rtol": RTOL, "atol": ATOL},
        )
        return resp.states[:, -1]

    return integrate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window-s", type=float, default=0.3)
    ap.add_argument("--repeat", type=int, default=20, help="rounds of the package's runs")
    ap.add_argument("--baseline-repeat", type=int, default=3, help="rounds of the baselines")
    args = ap.parse_args()
    sc = SCENARIOS["constant"]
    simulate(sc, "dsc")  # warm-up: load the cached compiled loop
    run = simulate(sc, "dsc")
    full_s = (len(run) - 1) * run.config.settings.sample_time_s
    ts = run.config.settings.sample_time_s
    n = round(args.window_s / ts) + 1
    window = (n - 1) * ts
    integrators = {"scipy": scipy_step(run.config.params),
                   "python-control": control_step(run.config.params)}
    times: dict[str, list[float]] = {"ehvs-analysis": [], "scipy": [], "python-control": []}
    omega: dict[str, np.ndarray] = {}
    lanes = minimal_loops.VECTOR
    packed = pack_runs([run.config] * (2 * lanes))
    floors_exact = minimal_loops.check([run.config] * (2 * lanes), packed, [run] * (2 * lanes))
    p = packed[0]
    rk, ref, tl, cp = minimal_loops.inputs(run.config, packed)
    floors = {
        "scalar floor": lambda: minimal_loops.scalar_dsc(cp, p.model[0], p.plant[0], p.x0[0],
                                                         len(run), rk, ref, tl),
        "lockstep floor": lambda: minimal_loops.lockstep_dsc(cp, p.model[:lanes],
                                                             p.plant[:lanes], p.x0[:lanes],
                                                             len(run), rk, ref, tl),
    }
    floor_times: dict[str, list[float]] = {k: [] for k in floors}

    def time_full() -> None:
        t0 = time.perf_counter()
        simulate(sc, "dsc")
        times["ehvs-analysis"].append(time.perf_counter() - t0)
        for name, fn in floors.items():
            t0 = time.perf_counter()
            fn()
            floor_times[name].append(time.perf_counter() - t0)

    for r in range(max(args.repeat, args.baseline_repeat)):
        time_full()
        if r < args.baseline_repeat:
            for name, integrate in integrators.items():
                t0 = time.perf_counter()
                omega[name] = sampled_loop(run, n, integrate)
                times[name].append(time.perf_counter() - t0)
                time_full()
    w_ref = reference_run(run, until_s=window, method="Radau")

    ours = run["omega_rad_s"][:n]
    err = {name: float(np.max(np.abs(w - w_ref))) for name, w in
           (("ehvs-analysis", ours), ("scipy", omega["scipy"]),
            ("python-control", omega["python-control"]))}
    print(f"closed loop: constant / dsc, 10 kHz ZOH, window {window:g} s ({n} samples); "
          f"max |omega - Radau| in rad/s:")
    for name, e in err.items():
        print(f"  {name:<15} {e:.2e}")
    agree = max(np.max(np.abs(ours - omega["scipy"])),
                np.max(np.abs(ours - omega["python-control"])))
    print(f"  the three agree to {agree:.2e} rad/s")
    if not math.isfinite(agree) or agree > 1e-3:
        raise SystemExit("the three simulations disagree by more than 1e-3 rad/s")
    med = {k: float(np.median(v)) for k, v in times.items()}
    simulated = {"ehvs-analysis": full_s, "scipy": window, "python-control": window}
    per_s = {k: med[k] / simulated[k] for k in med}
    print(f"\nehvs-analysis full case ({full_s:g} s, {len(run)} samples): "
          f"{med['ehvs-analysis'] * 1e3:.2f} ms median, {min(times['ehvs-analysis']) * 1e3:.2f} "
          f"ms best of {len(times['ehvs-analysis'])}")
    print(f"{'way':<16}{'simulated s':>12}{'rounds':>8}{'median s':>11}{'per sim s':>12}"
          f"{'ratio':>10}")
    for name in times:
        print(f"{name:<16}{simulated[name]:>12.3g}{len(times[name]):>8}{med[name]:>11.4g}"
              f"{per_s[name]:>12.4g}{per_s[name] / per_s['ehvs-analysis']:>9.0f}x")
    sim = med["ehvs-analysis"]
    scalar = float(np.median(floor_times["scalar floor"]))
    lock = float(np.median(floor_times["lockstep floor"])) / lanes
    print(f"\nthe floors of the full case, medians of {len(times['ehvs-analysis'])} rounds "
          f"(ns per sample; simulate logs 21 rows):")
    for name, t in (("simulate", sim), ("scalar floor (minimal loop)", scalar),
                    (f"lockstep floor, per plant of {lanes}", lock)):
        print(f"  {name:<34}{t / len(run) * 1e9:>8.1f} ns  {t / scalar:>6.2f}x the scalar floor")
    print(f"  the floors end at simulate's last speed, to the bit: "
          f"{'yes' if floors_exact else 'NO'}")


if __name__ == "__main__":
    main()
