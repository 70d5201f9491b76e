"""The closed loop: digital controller, zero-order hold, RK4 plant, in one compiled loop.

`simulate` is the only entry point. The loop (`_loop`, numba, cached on disk)
samples the plant every ``sample_time_s``, adds the measurement noise, runs the
controller law, saturates and holds u, and integrates the plant over the sample by
fixed-step RK4 with ``substeps`` steps. The true torque is piecewise constant and
evaluated at the start of each RK4 step (exact when its step times fall on the
RK4 grid, as in every paper case).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .controllers import (
    I_AHAT,
    I_ALPHA1,
    I_ALPHA2,
    I_FLOORED,
    I_THAT,
    I_THAT_STD,
    I_V,
    I_X1,
    I_X2,
    I_X3,
    KIND_PID,
    N_CSTATE,
    N_INTERNALS,
    Controller,
    _controller_step,
    _controller_update,
    resolve_controller,
)
from .errors import ParameterError, require_type
from .model.params import PlantParams, plant_coefficients
from .model.plant import _rhs_tuple
from .model.scenarios import OMEGA_LIMIT_RAD_S, Scenario, resolve_scenario
from .run import (
    CHANNELS,
    Run,
    RunConfig,
    SimSettings,
)

__all__ = ["simulate"]


_NAMES = tuple(CHANNELS)
_ROW = {name: i for i, name in enumerate(_NAMES)}
(R_T, R_W, R_REF, R_P, R_A, R_U, R_UCMD, R_TQ, R_THAT, R_THSTD, R_X1, R_X2, R_X3, R_AL1, R_AL2,
 R_V, R_WM, R_PM, R_AHAT) = (_ROW[n] for n in _NAMES)

# Plausibility bounds: beyond these the run is declared diverged (and the plant
# equations have no physical meaning anyway).
PRESSURE_LIMIT_FACTOR = 10.0


@njit(cache=True, error_model="numpy")  # no fast-math: see plant.py
def _loop(kind, cp, cm, c, x0, n, n_sub, ts, ref, tq_t, tq_v, noise_w, noise_p, out, counters):  # pragma: no cover
    """Run ``n`` samples; fill ``out`` rows; return the index of the first bad sample or -1."""
    h = ts / n_sub
    umax = c[9]
    plim = PRESSURE_LIMIT_FACTOR * c[8]
    cs = np.zeros(N_CSTATE)
    internals = np.zeros(N_INTERNALS)
    w, p, a = x0[0], x0[1], x0[2]
    itq = 0
    ntq = tq_t.shape[0]
    for k in range(n):
        t = k * ts
        if not (math.isfinite(w) and math.isfinite(p) and math.isfinite(a)) or abs(w) > OMEGA_LIMIT_RAD_S or abs(p) > plim:
            return k
        wm = w + noise_w[k]
        pm = p + noise_p[k]
        r = ref[k]
        u_cmd = _controller_step(kind, cp, cm, cs, wm, pm, r, ts, internals)
        if not math.isfinite(u_cmd):
            return k
        u = min(max(u_cmd, -umax), umax)
        if u != u_cmd:
            counters[2] += 1
        counters[1] += int(internals[I_FLOORED])
        out[R_T, k] = t
        out[R_W, k] = w
        out[R_REF, k] = r
        out[R_P, k] = p
        out[R_A, k] = a
        out[R_U, k] = u
        out[R_UCMD, k] = u_cmd
        out[R_WM, k] = wm
        out[R_PM, k] = pm
        out[R_X1, k] = internals[I_X1]
        out[R_X2, k] = internals[I_X2]
        out[R_X3, k] = internals[I_X3]
        out[R_AL1, k] = internals[I_ALPHA1]
        out[R_AL2, k] = internals[I_ALPHA2]
        out[R_V, k] = internals[I_V]
        out[R_THAT, k] = internals[I_THAT]
        out[R_THSTD, k] = internals[I_THAT_STD]
        out[R_AHAT, k] = internals[I_AHAT]
        _controller_update(kind, cp, cm, cs, wm, r, u_cmd, u, ts)
        nclip = 0
        for j in range(n_sub):
            tj = t + j * h
            while itq + 1 < ntq and tq_t[itq + 1] <= tj + 1e-12:
                itq += 1
            tl = tq_v[itq]
            if j == 0:
                out[R_TQ, k] = tl
            d1w, d1p, d1a, c1 = _rhs_tuple(w, p, a, u, tl, c)
            d2w, d2p, d2a, c2 = _rhs_tuple(w + 0.5 * h * d1w, p + 0.5 * h * d1p, a + 0.5 * h * d1a, u, tl, c)
            d3w, d3p, d3a, c3 = _rhs_tuple(w + 0.5 * h * d2w, p + 0.5 * h * d2p, a + 0.5 * h * d2a, u, tl, c)
            d4w, d4p, d4a, c4 = _rhs_tuple(w + h * d3w, p + h * d3p, a + h * d3a, u, tl, c)
            w += h / 6.0 * (d1w + 2.0 * d2w + 2.0 * d3w + d4w)
            p += h / 6.0 * (d1p + 2.0 * d2p + 2.0 * d3p + d4p)
            a += h / 6.0 * (d1a + 2.0 * d2a + 2.0 * d3a + d4a)
            nclip += c1 + c2 + c3 + c4
        counters[0] += nclip
    return -1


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
        The true plant (default: Table 1 and MODEL.md's assumed values).
    settings : SimSettings, optional
        Sample time and RK4 step (default 10 kHz, 10 us).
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
    out = np.full((len(_NAMES), n), np.nan)
    counters = np.zeros(3, dtype=np.int64)
    tq_t = np.array([s[0] for s in sc.torque_steps])
    tq_v = np.array([s[1] for s in sc.torque_steps])
    bad = _loop(
        ctrl.kind, ctrl.pack(), cm, c, np.array(sc.initial_state, dtype=float), n,
        st.substeps, st.sample_time_s, sc.reference_at(t), tq_t, tq_v, noise_w, noise_p,
        out, counters,
    )
    status, failure = "ok", ""
    if bad >= 0:
        status = "failed"
        failure = (
            f"state left finite values or plausibility bounds (|omega| <= {OMEGA_LIMIT_RAD_S:g} "
            f"rad/s, |p_L| <= {PRESSURE_LIMIT_FACTOR:g} P_s) at t = {bad * st.sample_time_s:.6g} s"
        )
        out = out[:, :bad]
    channels = {name: np.ascontiguousarray(out[i]) for i, name in enumerate(_NAMES)}
    if ctrl.kind == KIND_PID:
        channels["torque_hat_nm"][:] = np.nan
    return Run(
        channels=channels,
        config=config,
        status=status,
        failure=failure,
        counters={
            "plant_radicand_clipped": int(counters[0]),
            "controller_radicand_floored": int(counters[1]),
            "saturated_samples": int(counters[2]),
        },
    )
