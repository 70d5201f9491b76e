"""The closed loop: digital controller, zero-order hold, RK4 plant, in one compiled loop.

`simulate` is the only entry point. The loop (`ehvs_analysis._kernels.closed_loop`,
numba, cached on disk) samples the plant every ``sample_time_s``, adds the measurement
noise, runs the controller law, saturates and holds u, and integrates the plant over
the sample by fixed-step RK4 with ``substeps`` steps. The true torque is piecewise constant and
evaluated at the start of each RK4 step (exact when its step times fall on the
RK4 grid, as in every paper case).
"""

from __future__ import annotations

import numpy as np

from ._kernels import OMEGA_LIMIT_RAD_S, PRESSURE_LIMIT_FACTOR, Counter, Kind, Row, closed_loop
from .controllers import Controller, resolve_controller
from .errors import ParameterError, require_type
from .model.params import PlantParams, plant_coefficients
from .model.scenarios import Scenario, resolve_scenario
from .run import Run, RunConfig, SimSettings

__all__ = ["simulate"]


def divergence_failure(bad: int, sample_time_s: float) -> str:
    """A diverged run's ``failure`` text: the bounds it left and when (sample ``bad``)."""
    return (f"state left finite values or plausibility bounds (|omega| <= {OMEGA_LIMIT_RAD_S:g} "
            f"rad/s, |p_L| <= {PRESSURE_LIMIT_FACTOR:g} P_s) at t = {bad * sample_time_s:.6g} s")


def measurement_noise(scenario: Scenario, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The noise sequences (omega, p_L) a run of ``n`` samples sees; seeded, reproducible.

    Speed noise is drawn first, then pressure noise, from
    ``np.random.default_rng(scenario.seed)``.
    """
    rng = np.random.default_rng(scenario.seed)
    nw = rng.standard_normal(n) * scenario.omega_noise_std_rad_s
    npr = rng.standard_normal(n) * scenario.pressure_noise_std_pa
    return nw, npr


def simulate(
    scenario: str | Scenario | None = None,
    controller: str | Controller | None = None,
    *,
    params: PlantParams | None = None,
    settings: SimSettings | None = None,
    config: RunConfig | None = None,
) -> Run:
    """Simulate one closed-loop run.

    Parameters
    ----------
    scenario : str or Scenario
        A name of `SCENARIOS` or a scenario object.
    controller : str or Controller
        ``"pid"``, ``"dsc"``, ``"adaptive-dsc"``, ``"kf-dsc"`` (default gains) or a
        controller object.
    params : PlantParams, optional
        The true plant (default: Table 1 and docs/model.md's assumed values).
    settings : SimSettings, optional
        Sample time and RK4 step (default 10 kHz, one 100 us RK4 step per sample).
    config : RunConfig, optional
        A complete configuration instead of the four above (as stored in a run
        file); reproduces that run bit for bit.

    Returns
    -------
    Run
        Channels at the controller rate. A run that leaves finite values (or
        ``|omega| > 1e4 rad/s``, ``|p_L| > 10 P_s``) is returned truncated before
        that sample, with ``status="failed"`` and the time in ``failure``; call
        ``run.check()`` to raise instead.
    """
    if config is None:
        if scenario is None or controller is None:
            raise ParameterError("simulate needs a scenario and a controller, or config=")
        config = RunConfig(
            scenario=resolve_scenario(scenario),
            controller=resolve_controller(controller),
            params=params if params is not None else PlantParams(),
            settings=settings if settings is not None else SimSettings(),
        )
    else:
        require_type("config", config, RunConfig)
    sc, ctrl, st = config.scenario, config.controller, config.settings
    n = round(sc.duration_s / st.sample_time_s) + 1
    t = np.arange(n) * st.sample_time_s
    c = plant_coefficients(config.params)
    cm = plant_coefficients(ctrl.model) if ctrl.model is not None else c
    noise_w, noise_p = measurement_noise(sc, n)
    out = np.full((len(Row), n), np.nan)
    counters = np.zeros(len(Counter), dtype=np.int64)
    tq_t = np.array([s[0] for s in sc.torque_steps])
    tq_v = np.array([s[1] for s in sc.torque_steps])
    bad = closed_loop(
        int(ctrl.kind), ctrl.pack(), cm, c, np.array(sc.initial_state, dtype=float), n,
        st.substeps, st.sample_time_s, sc.reference_at(t), tq_t, tq_v, noise_w, noise_p,
        out, counters,
    )
    status, failure = "ok", ""
    if bad >= 0:
        status = "failed"
        failure = divergence_failure(bad, st.sample_time_s)
        out = out[:, :bad]
    channels = {r.name: np.ascontiguousarray(out[r]) for r in Row}
    if ctrl.kind == Kind.PID:
        channels["torque_hat_nm"][:] = np.nan
    return Run(
        channels=channels,
        config=config,
        status=status,
        failure=failure,
        counters={c.name.lower(): int(counters[c]) for c in Counter},
    )
