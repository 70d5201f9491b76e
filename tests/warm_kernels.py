"""Compile every compiled loop the suite runs into numba's on-disk cache (or read it back),
split over two processes: ``python tests/warm_kernels.py PART FOLDER`` (PART 0 or 1).

Run by `conftest.pytest_configure` in the xdist controller before the workers start, so
that on a cold cache (a fresh clone) the workers load the loops instead of each compiling
them. Each law has two loops, a block's (`run_block`) and a logged run's (`simulate`);
compiled one after the other the loops take about 60 CPU seconds on this machine at
8f22fba (31 s of wall in the two parts on a cold cache; 150 CPU-s, 80 and 73 in the parts,
on a day the machine ran the same code about 1.8x slower): the first law's loops the most
(they compile the per-sample helpers every law shares), then the first tanh-switching
loop (the helpers of that family), a few seconds each for the other laws, and the three
filters (a module of their own). Part 0 compiles
the PID loop, then the tanh family; part 1 meanwhile the filters (on a run made up of
measured channels: no loop of the engine is needed for it), then, once part 0 has written
a family's helpers into the cache (a mark file appears in FOLDER), loops of that family,
which read the helpers back instead of compiling them a second time, and what the
analyses call directly (the metrics pass, the law linearized, the reference filters).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

WAIT_S = 900.0
"""At most this long part 1 waits for a mark of part 0 (then compiles what it has to)."""


def _scenario():
    from ehvs_analysis import SCENARIOS

    return dataclasses.replace(SCENARIOS["constant"], duration_s=0.01, omega_noise_std_rad_s=1e-3,
                               pressure_noise_std_pa=1e3)


def _loops(controllers) -> None:
    """Each law's block loop (`run_block`) and its logged one-lane loop (`simulate`)."""
    from ehvs_analysis import RunConfig, SimSettings, simulate
    from ehvs_analysis.sweep.engine import run_block

    configs = [RunConfig(scenario=_scenario(), controller=c, settings=SimSettings())
               for c in controllers]
    run_block(configs, 1)
    for cfg in configs:
        simulate(config=cfg)


def _laws(tanh: bool) -> list:
    """Every law (PID first), or the tanh-switching ones."""
    from ehvs_analysis.controllers import CONTROLLERS, DscGains

    if not tanh:
        return [cls() for cls in CONTROLLERS.values()]
    return [cls(dsc=DscGains(switching="tanh")) for cls in CONTROLLERS.values()
            if "dsc" in {f.name for f in dataclasses.fields(cls)}]


def _filters() -> None:
    """The three filters' loops, on a run of the channels they read (float64 arrays, as
    a simulated run's: the same compiled signatures)."""
    import numpy as np

    from ehvs_analysis import RunConfig, SimSettings
    from ehvs_analysis.controllers import AdaptiveDsc
    from ehvs_analysis.estimation import estimate_torque
    from ehvs_analysis.run import Run

    cfg = RunConfig(scenario=_scenario(), controller=AdaptiveDsc(), settings=SimSettings())
    n = round(cfg.scenario.duration_s / cfg.settings.sample_time_s) + 1
    run = Run(channels={"t_s": np.arange(n) * cfg.settings.sample_time_s,
                        "omega_meas_rad_s": np.full(n, 40.0),
                        "p_load_meas_pa": np.full(n, 1e6), "u_v": np.full(n, 1.0)}, config=cfg)
    for name in ("kf", "ekf", "ukf"):
        estimate_torque(run, name)


def _analysis() -> None:
    """What the analyses call directly: the metrics pass over a run's channels, the law
    linearized (the per-sample controller functions), the plant's right-hand side (and the
    filters' copy of it), the filterpy reference filters' step map and its Jacobian."""
    import numpy as np

    from ehvs_analysis import PlantParams, simulate
    from ehvs_analysis import _filter_kernels as fk
    from ehvs_analysis.analysis.linearization import linearize_controller
    from ehvs_analysis.analysis.metrics import compute_metrics
    from ehvs_analysis.estimation.estimate import reference_estimate
    from ehvs_analysis.model.params import plant_coefficients
    from ehvs_analysis.model.plant import plant_rhs

    run = simulate(_scenario(), "adaptive-dsc")
    compute_metrics(run)
    linearize_controller("dsc")
    x = np.array([40.0, 1e6, 1e-7])
    plant_rhs(x, 1.0, -0.7)
    fk.rhs_tuple(x[0], x[1], x[2], 1.0, -0.7, plant_coefficients(PlantParams()))
    for name in ("ekf", "ukf"):
        reference_estimate(run, name)


def _wait(mark: Path) -> None:
    deadline = time.monotonic() + WAIT_S
    while not mark.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def warm(part: int, folder: Path) -> None:
    """Part ``part`` of the loops (see the module's docstring). Part 0 touches its marks
    in ``folder`` once a family's first loop is in the cache, or failed (part 1 then goes
    on, and compiles what it needs)."""
    laws, tanh = _laws(tanh=False), _laws(tanh=True)
    if part == 0:
        try:
            _loops(laws[:1])
            (folder / "shared").touch()
            _loops(tanh[:1])
        finally:  # failed: part 1 does not wait
            (folder / "shared").touch()
            (folder / "tanh").touch()
        _loops(tanh[1:-1])
        return
    _filters()
    _wait(folder / "shared")
    _loops(laws[1:])
    _analysis()
    _wait(folder / "tanh")
    _loops(tanh[-1:])


if __name__ == "__main__":
    warm(int(sys.argv[1]), Path(sys.argv[2]))
