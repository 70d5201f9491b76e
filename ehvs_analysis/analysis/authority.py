"""The DSC family's steady-state authority: can the pressure layer's capped correction hold
the reference on a plant it was not designed on?

Outside its boundary layer the DSC's pressure-surface correction k2 s(x2/phi_2) is capped
at k2 (Pa/s). When the speed lags far behind the reference, x1 and x2 leave their
layers (the pressure target alpha_1 rises by k1 J / D_m, about 3.6 MPa, far beyond
phi_2 = 0.5 MPa), so the valve-area target is the nominal model's flow inverse at its cap:

    A_m = (D_m' w + C_L' p + k2 V_0' / (2 beta')) / (C_d' sqrt((P_s' - p) / rho'))

(primes: the controller's model; p the measured load pressure). In steady state the
valve-area error x3 is 0 and the controller's valve observer holds A_m = K_sv' u, so the
true valve opens K_sv u = (K_sv / K_sv') A_m, and the orifice of the true plant delivers

    Q_deliverable = C_d (K_sv / K_sv') A_m sqrt((P_s - p) / rho)

at the pressure p = (B w - T_L) / D_m that holds speed w against the torque T_L. The
motor and the leak need Q_needed = D_m w + C_L p. When Q_deliverable < Q_needed at the
reference speed, the controller cannot hold the reference however long it waits: the
motor slows until the two meet, at a lower or reversed speed (a stall). The valve voltage
the cap asks for is u = A_m / K_sv' (capped at u_max); the one the plant needs is
Q_needed / (C_d K_sv sqrt((P_s - p) / rho)).

A weak valve (K_sv < K_sv'), high leakage (C_L > C_L'), a low supply and a large load
all lower the ratio; bulk modulus, inertia and the valve's time constant do not enter
(they shape the transient, not the steady state). The adaptive law moves alpha_1, not
this bottleneck. Raising k2 widens the cap.

`stall_test` evaluates the test for one plant or for numpy arrays of plants (a sweep's
columns) at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ..controllers import Controller
from ..errors import ParameterError, require_type
from ..model.params import PlantParams

__all__ = ["AuthorityTest", "plant_arrays", "stall_test"]


@dataclass(frozen=True)
class AuthorityTest:
    """The steady-state authority test at one operating point (arrays for many plants).

    Attributes
    ----------
    pressure_pa : load pressure that holds the speed against the torque.
    needed_flow_m3_s : flow the motor and the leakage need there.
    deliverable_flow_m3_s : flow the true valve passes with the DSC's correction at its cap.
    ratio : deliverable / needed (below 1: the reference cannot be held).
    u_at_cap_v : valve voltage the capped law commands (limited to u_max).
    u_needed_v : valve voltage the plant needs at that point.
    stalls : ratio < 1 (or the supply cannot reach the pressure).
    """

    pressure_pa: Any
    needed_flow_m3_s: Any
    deliverable_flow_m3_s: Any
    ratio: Any
    u_at_cap_v: Any
    u_needed_v: Any
    stalls: Any


def plant_arrays(plant: PlantParams | None = None, **columns: Any) -> dict[str, np.ndarray]:
    """The fields of ``plant`` (default: Table 1) as arrays, with ``columns`` (field name ->
    array, e.g. a sweep's ``plant.*`` columns without the prefix) in place of theirs."""
    base = plant if plant is not None else PlantParams()
    require_type("plant", base, PlantParams)
    names = {f.name for f in fields(PlantParams)}
    bad = sorted(set(columns) - names)
    if bad:
        raise ParameterError(f"plant field {bad[0]!r}; allowed: {', '.join(sorted(names))}")
    return {n: np.asarray(columns.get(n, getattr(base, n)), dtype=float) for n in names}


def stall_test(plant: PlantParams | dict[str, Any], controller: Controller, *,
               omega_rad_s: float = 40.0, torque_nm: Any = -0.7,
               k2_pa_s: float | None = None) -> AuthorityTest:
    """The steady-state authority test (module docstring) of a DSC-family ``controller``.

    Parameters
    ----------
    plant : PlantParams, or dict of field -> array (`plant_arrays`)
        The true plant(s).
    controller : Controller
        A DSC-family controller; its ``model`` (None: the true plant) and its k2.
    omega_rad_s : float
        The speed to hold (the reference).
    torque_nm : float or array
        The external torque there (negative: a resisting load).
    k2_pa_s : float, optional
        The cap to test instead of the controller's own k2.
    """
    require_type("controller", controller, Controller)
    gains = getattr(controller, "dsc", None)
    if gains is None:
        raise ParameterError(f"controller {controller.name!r} has no pressure layer; allowed: "
                             "dsc, adaptive-dsc, kf-dsc")
    p = plant_arrays(plant) if isinstance(plant, PlantParams) else {
        k: np.asarray(v, dtype=float) for k, v in plant.items()}
    model = controller.model if controller.model is not None else None
    m = plant_arrays(model) if model is not None else p
    k2 = gains.k2_pa_s if k2_pa_s is None else float(k2_pa_s)
    if not (math.isfinite(k2) and k2 >= 0.0):
        raise ParameterError(f"k2_pa_s = {k2_pa_s!r}; allowed: a finite number >= 0")
    w = float(omega_rad_s)
    tl = np.asarray(torque_nm, dtype=float)
    pl = (p["viscous_damping_nm_s_rad"] * w - tl) / p["displacement_m3_rad"]
    needed = p["displacement_m3_rad"] * w + p["leakage_m5_n_s"] * pl
    # The model's flow inverse at the cap, the measured pressure in its radicand (floored).
    rad_m = np.maximum(m["supply_pressure_pa"] - pl * np.sign(w), gains.radicand_floor_pa)
    flow_m = (m["displacement_m3_rad"] * w + m["leakage_m5_n_s"] * pl
              + k2 * m["chamber_volume_m3"] / (2.0 * m["bulk_modulus_pa"]))
    area_m = flow_m / (m["discharge_coefficient"] * np.sqrt(rad_m / m["oil_density_kg_m3"]))
    u_cap = np.minimum(area_m / m["valve_gain_m2_v"], p["max_voltage_v"])
    rad = np.maximum(p["supply_pressure_pa"] - pl, 0.0)
    orifice = p["discharge_coefficient"] * np.sqrt(rad / p["oil_density_kg_m3"])
    deliverable = orifice * p["valve_gain_m2_v"] * u_cap
    with np.errstate(divide="ignore", invalid="ignore"):
        u_needed = np.where(rad > 0, needed / (orifice * p["valve_gain_m2_v"]), math.inf)
        ratio = deliverable / needed
    out = [pl, needed, deliverable, ratio, u_cap, u_needed, ratio < 1.0]
    if all(np.ndim(x) == 0 for x in out):
        out = [float(x) for x in out[:-1]] + [bool(out[-1])]
    return AuthorityTest(*out)
