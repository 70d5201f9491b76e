"""The closed loop: digital controller, zero-order hold, RK4 plant, in one compiled loop.

`simulate` runs one configuration; `pack_runs` turns configurations into the arrays
the compiled engine reads (the one RunConfig-to-kernel packing: `simulate` and the
sweep's `run_block` both use it). The loop (`ehvs_analysis._kernels.engine_one`, the
one-lane case of the lockstep engine, numba, cached on disk) samples the plant every
``sample_time_s``, adds the measurement noise, runs the controller law, saturates
and holds u, and integrates the plant over the sample by fixed-step RK4 with
``substeps`` steps. The true torque is piecewise constant and evaluated at the start
of each RK4 step (exact when its step times fall on the RK4 grid, as in every paper
case).
"""

from __future__ import annotations

import numpy as np

from ._kernels import (
    GROWTH_RESOLUTION,
    N_CPARAMS,
    N_ROWS,
    N_RUN_METRICS,
    N_SEGMENT_METRICS,
    OMEGA_LIMIT_RAD_S,
    PC,
    PRESSURE_LIMIT_FACTOR,
    SETTLING_BAND,
    Counter,
    Kind,
    Noise,
    Profiles,
    Row,
    RunInputs,
    Scores,
    SegmentStarts,
    engine_one,
)
from .controllers import Controller, resolve_controller
from .errors import ParameterError, require_type
from .model.params import PlantParams, plant_coefficients
from .model.scenarios import Scenario, resolve_scenario
from .run import Run, RunConfig, SimSettings
from .segments import segment_starts

__all__ = ["new_scores", "pack_runs", "samples_of", "simulate"]


_ROWS = tuple((r.name, int(r)) for r in Row)
_COUNTERS = tuple((c.name.lower(), int(c)) for c in Counter)
"""`Row` and `Counter` names and indices, read once (an enum member's name is a slow
property, and a run reads 22 of them)."""


def divergence_failure(bad: int, sample_time_s: float) -> str:
    """A diverged run's ``failure`` text: the bounds it left and when (sample ``bad``)."""
    return (f"state left finite values or plausibility bounds (|omega| <= {OMEGA_LIMIT_RAD_S:g} "
            f"rad/s, |p_L| <= {PRESSURE_LIMIT_FACTOR:g} P_s) at t = {bad * sample_time_s:.6g} s")


def measurement_noise(scenario: Scenario, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The noise sequences (omega, p_L) a run of ``n`` samples sees; seeded, reproducible.

    Speed noise is drawn first, then pressure noise, from
    ``np.random.default_rng(scenario.seed)``.
    """
    return noise_of(scenario.seed, scenario.omega_noise_std_rad_s, scenario.pressure_noise_std_pa, n)


def noise_of(seed: int, omega_std: float, pressure_std: float, n: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """`measurement_noise` of a scenario with this seed and these standard deviations."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal(n) * omega_std, rng.standard_normal(n) * pressure_std


def samples_of(config: RunConfig) -> int:
    """Samples of a run: ``round(duration / sample time) + 1`` (t = 0 included)."""
    return round(config.scenario.duration_s / config.settings.sample_time_s) + 1


def _steps(rows: list[tuple[tuple[float, float], ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = len(rows)
    width = max((len(r) for r in rows), default=1)
    t, v = np.zeros((m, max(width, 2))), np.zeros((m, max(width, 2)))
    length = np.array([len(r) for r in rows], dtype=np.int64)
    for i, r in enumerate(rows):
        t[i, : len(r)] = [s[0] for s in r]
        v[i, : len(r)] = [s[1] for s in r]
    return t, v, length


def pack_runs(configs: list[RunConfig], samples: np.ndarray | None = None,
              ) -> tuple[RunInputs, Profiles, SegmentStarts, Noise]:
    """The arrays the engine reads for ``configs`` (validated configurations).

    ``samples`` overrides each run's sample count (a failed run is scored again over
    the samples before its failure). Returns the runs, their step profiles, their
    segment starts (`segments.segment_starts`, in samples) and their measurement noise.
    """
    m = len(configs)
    kind = np.array([int(c.controller.kind) for c in configs], dtype=np.int64)
    param = np.zeros((m, N_CPARAMS))
    plant = np.empty((m, len(PC)))
    model = np.empty((m, len(PC)))
    for i, c in enumerate(configs):
        p = c.controller.pack()
        param[i, : len(p)] = p
        plant[i] = plant_coefficients(c.params)
        model[i] = plant_coefficients(c.controller.model) if c.controller.model is not None \
            else plant[i]
    x0 = np.array([c.scenario.initial_state for c in configs], dtype=float).reshape(m, 3)
    ts = np.array([c.settings.sample_time_s for c in configs], dtype=float)
    n = (np.array([samples_of(c) for c in configs], dtype=np.int64) if samples is None
         else np.asarray(samples, dtype=np.int64))
    runs = RunInputs(kind=kind, param=param, model=model, plant=plant, x0=x0, n=n,
                     substeps=np.array([c.settings.substeps for c in configs], dtype=np.int64),
                     ts=ts)
    prof = Profiles(*_steps([c.scenario.reference_steps for c in configs]),
                    *_steps([c.scenario.torque_steps for c in configs]))
    starts = [segment_starts(c.scenario) for c in configs]
    width = max(1, max((len(s) for s in starts), default=1))
    idx = np.zeros((m, width), dtype=np.int64)
    isref = np.zeros((m, width), dtype=np.bool_)
    for i, (st, c) in enumerate(zip(starts, configs, strict=True)):
        t_s = c.settings.sample_time_s
        idx[i, : len(st)] = [round(s / t_s) for s, _ in st]
        isref[i, : len(st)] = [k == "reference" for _, k in st]
    segs = SegmentStarts(index=idx, is_ref=isref,
                         count=np.array([len(s) for s in starts], dtype=np.int64))
    noisy = [i for i, c in enumerate(configs)
             if c.scenario.omega_noise_std_rad_s > 0.0 or c.scenario.pressure_noise_std_pa > 0.0]
    row = np.full(m, -1, dtype=np.int64)
    width = int(n[noisy].max()) if noisy else 1
    nw, npr = np.zeros((max(1, len(noisy)), width)), np.zeros((max(1, len(noisy)), width))
    for j, i in enumerate(noisy):
        row[i] = j
        a, b = measurement_noise(configs[i].scenario, int(n[i]))
        nw[j, : len(a)] = a
        npr[j, : len(b)] = b
    return runs, prof, segs, Noise(row=row, omega=nw, pressure=npr)


def new_scores(m: int, n_segments: int) -> Scores:
    """Score arrays for ``m`` runs of at most ``n_segments`` segments: NaN metrics, no
    segments, no failure."""
    k = max(1, n_segments)
    return Scores(metrics=np.full((m, N_RUN_METRICS), np.nan),
                  segments=np.full((m, k, N_SEGMENT_METRICS), np.nan),
                  segment_kind=np.zeros((m, k), dtype=np.int64), bad=np.full(m, -1, dtype=np.int64),
                  counters=np.zeros((m, len(Counter)), dtype=np.int64))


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
    packed = pack_runs([config])
    n = int(packed[0].n[0])
    scores = new_scores(1, int(packed[2].count[0]))
    out = np.empty((N_ROWS + 2, n))  # every row of every sample run is written
    engine_one(*packed, SETTLING_BAND, GROWTH_RESOLUTION, scores, out)
    bad = int(scores.bad[0])
    status, failure = "ok", ""
    if bad >= 0:
        # Again up to the failure: the counters (and metrics) of the samples before it.
        status = "failed"
        failure = divergence_failure(bad, config.settings.sample_time_s)
        packed = pack_runs([config], np.array([bad]))
        out = np.empty((N_ROWS + 2, bad))
        engine_one(*packed, SETTLING_BAND, GROWTH_RESOLUTION, scores, out)
    channels = {name: out[r] for name, r in _ROWS}  # rows of a C array: contiguous views
    if config.controller.kind == Kind.PID:
        channels["torque_hat_nm"][:] = np.nan
    return Run(
        channels=channels,
        config=config,
        status=status,
        failure=failure,
        counters={name: int(scores.counters[0, c]) for name, c in _COUNTERS},
        sample_counts={"plant_radicand_clipped": np.ascontiguousarray(out[N_ROWS])},
    )
