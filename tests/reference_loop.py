"""An independent reference of the sampled closed loop: the same controller law, the plant
integrated sample by sample by an implicit, variable-step solver with per-state tolerances:
ODEPACK's LSODA (scipy's ``odeint``, compiled: about 0.1 ms a sample) or scipy's Radau
(``solve_ivp``, in Python: about 1.5 ms a sample). The two agree to about 2e-8 rad/s, a fiftieth
of the tightest check made against them (tests/test_simulation.py checks that they agree).

Only the controller law is shared with the package (it is what is being simulated); the
plant equations, the integration and the loop bookkeeping are independent.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import odeint, solve_ivp

from ehvs_analysis import PlantParams, Run
from ehvs_analysis._kernels import N_CSTATE, N_INTERNALS, controller_step, controller_update
from ehvs_analysis.model.params import plant_coefficients

# Tolerances: A_sv is ~1e-7 m^2, so solve_ivp's default atol (1e-6) would not resolve it.
ATOL = np.array([1e-9, 1e-3, 1e-16])  # rad/s, Pa, m^2
RTOL = 1e-10


def plant_f(params: PlantParams):
    """The plant of docs/model.md written out again from the physical parameters."""
    p = params
    j = p.inertia_kg_m2
    k = 2.0 * p.bulk_modulus_pa / p.chamber_volume_m3

    def f(t, x, u, tl):
        w, pl, a = x
        rad = max(p.supply_pressure_pa - pl * np.sign(a), 0.0)
        q = p.discharge_coefficient * a * math.sqrt(rad / p.oil_density_kg_m3)
        return [
            (p.displacement_m3_rad * pl - p.viscous_damping_nm_s_rad * w + tl) / j,
            k * (q - p.displacement_m3_rad * w - p.leakage_m5_n_s * pl),
            (p.valve_gain_m2_v * u - a) / p.valve_time_constant_s,
        ]

    return f


METHODS = ("LSODA", "Radau")


def _step(f, x, t, ts, u, tl, method):
    """The plant state one sample later, the input held."""
    if method == "LSODA":
        return odeint(f, x, (t, t + ts), args=(u, tl), tfirst=True, rtol=RTOL, atol=ATOL,
                      mxstep=100_000)[-1]
    return solve_ivp(f, (t, t + ts), x, method="Radau", args=(u, tl), rtol=RTOL,
                     atol=ATOL).y[:, -1]


def reference_run(run: Run, until_s: float | None = None, method: str = "LSODA") -> np.ndarray:
    """Speed at each sample of ``run`` recomputed with ``method`` (one of `METHODS`);
    noise-free runs only."""
    if method not in METHODS:
        raise ValueError(f"method = {method!r}; allowed: {', '.join(METHODS)}")
    cfg = run.config
    ctrl, sc = cfg.controller, cfg.scenario
    ts = cfg.settings.sample_time_s
    f = plant_f(cfg.params)
    cp = ctrl.pack()
    cm = plant_coefficients(ctrl.model or cfg.params)
    umax = cfg.params.max_voltage_v
    cs = np.zeros(N_CSTATE)
    internals = np.zeros(N_INTERNALS)
    n = len(run) if until_s is None else round(until_s / ts) + 1
    x = np.array(sc.initial_state, dtype=float)
    omega = np.empty(n)
    for k in range(n):
        t = k * ts
        omega[k] = x[0]
        ref = float(sc.reference_at(np.array([t]))[0])
        u_cmd = controller_step(int(ctrl.kind), cp, cm, cs, x[0], x[1], ref, ts, internals)
        u = min(max(u_cmd, -umax), umax)
        controller_update(int(ctrl.kind), cp, cm, cs, x[0], ref, u_cmd, u, ts)
        tl = float(sc.torque_at(np.array([t]))[0])
        x = _step(f, x, t, ts, u, tl, method)
    return omega
