"""The nonlinear servo: right-hand side (eqs 5-7 with the orifice law 2), Jacobian, equilibrium.

One equation set serves everything: `ehvs_analysis._kernels.rhs_tuple` is compiled by
numba and called by the simulation loop; `plant_rhs` is its public wrapper, used by the tests, the
reference solution and the linearization.

Corrections to the paper (docs/model.md): the pressure equation keeps the orifice law's
``sign(A_sv)`` (the paper's eq 6 drops it, which is wrong for a closing valve), and a
radicand ``P_s - p_L sign(A_sv)`` below zero is clipped to 0 and counted rather than
square-rooted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._kernels import PC, rhs
from ..errors import ParameterError
from .params import PlantParams, as_number, plant_coefficients
from .scenarios import OMEGA_LIMIT_RAD_S, TORQUE_LIMIT_NM

__all__ = ["Equilibrium", "equilibrium", "plant_jacobian", "plant_rhs"]

def plant_rhs(
    state: np.ndarray, u_v: float, torque_nm: float, params: PlantParams = PlantParams()
) -> np.ndarray:
    """Time derivative of the plant state.

    Parameters
    ----------
    state : array_like, shape (3,)
        ``(omega_rad_s, p_load_pa, valve_area_m2)``.
    u_v : float
        Valve voltage in V, applied as given (saturation is the controller's
        output stage, not part of the plant).
    torque_nm : float
        External torque T_L in N m, positive along the rotation (a resisting load
        is negative).
    params : PlantParams
        Physical parameters.

    Returns
    -------
    ndarray, shape (3,)
        ``(d omega/dt [rad/s^2], d p_L/dt [Pa/s], d A_sv/dt [m^2/s])``.
    """
    x = np.asarray(state, dtype=float)
    if x.shape != (3,):
        raise ParameterError(f"state has shape {x.shape}; allowed: (3,) = (omega, p_L, A_sv)")
    out = np.empty(3)
    rhs(x[0], x[1], x[2], as_number("u_v", u_v), as_number("torque_nm", torque_nm),
         plant_coefficients(params), out)
    return out


def plant_jacobian(
    state: np.ndarray, u_v: float, torque_nm: float, params: PlantParams = PlantParams()
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians of `plant_rhs` in SI units.

    Valid away from ``A_sv = 0`` (where sign() jumps) and where the radicand is
    positive.

    Returns
    -------
    A : ndarray, shape (3, 3)
        d f / d (omega, p_L, A_sv).
    B : ndarray, shape (3,)
        d f / d u_v.
    """
    c = plant_coefficients(params)
    _, p, a = np.asarray(state, dtype=float)
    s = float(np.sign(a))
    rad = c[PC.PS] - p * s
    if rad <= 0.0:
        raise ParameterError(
            f"p_L = {p:g} Pa leaves no valve pressure drop (P_s = {c[PC.PS]:g} Pa); "
            "allowed: |p_L| < P_s in the direction of flow"
        )
    sq = math.sqrt(rad)
    jac = np.array(
        [
            [-c[PC.A1], c[PC.A2], 0.0],
            [-c[PC.A4], -c[PC.A5] - c[PC.A6] * a * s / (2.0 * sq), c[PC.A6] * sq],
            [0.0, 0.0, -c[PC.A7]],
        ]
    )
    return jac, np.array([0.0, 0.0, c[PC.A8]])


@dataclass(frozen=True)
class Equilibrium:
    """Steady state of the servo at a speed and a torque (SI units)."""

    omega_rad_s: float
    torque_nm: float
    p_load_pa: float
    valve_area_m2: float
    u_v: float

    @property
    def state(self) -> np.ndarray:
        """``(omega_rad_s, p_load_pa, valve_area_m2)``."""
        return np.array([self.omega_rad_s, self.p_load_pa, self.valve_area_m2])


def equilibrium(
    omega_rad_s: float, torque_nm: float, params: PlantParams = PlantParams()
) -> Equilibrium:
    """Steady state holding ``omega_rad_s`` against ``torque_nm``.

    From eq (5) with d omega/dt = 0, p_L = (a1 omega - T_L/J)/a2; from eq (6) the
    valve area that passes the motor and leakage flow through the remaining
    pressure drop; from eq (7) the voltage that holds that area.

    Raises
    ------
    ParameterError
        If the supply pressure cannot hold the load (|p_L| >= P_s in the flow
        direction) or the voltage needed exceeds u_max.
    """
    c = plant_coefficients(params)
    w, tl = as_number("omega_rad_s", omega_rad_s), as_number("torque_nm", torque_nm)
    if not (math.isfinite(w) and math.isfinite(tl)):
        raise ParameterError(f"operating point ({w}, {tl}) is not finite; allowed: finite numbers")
    if abs(w) > OMEGA_LIMIT_RAD_S or abs(tl) > TORQUE_LIMIT_NM:
        raise ParameterError(f"operating point omega = {w:g} rad/s, T_L = {tl:g} N m; allowed: "
                             f"|omega| <= {OMEGA_LIMIT_RAD_S:g} rad/s, |T_L| <= "
                             f"{TORQUE_LIMIT_NM:g} N m")
    p = (c[PC.A1] * w - tl / c[PC.J]) / c[PC.A2]
    q = c[PC.A4] * w + c[PC.A5] * p
    s = float(np.sign(q))
    rad = c[PC.PS] - p * s
    if rad <= 0.0:
        raise ParameterError(
            f"omega = {w:g} rad/s against T_L = {tl:g} N m needs p_L = {p / 1e6:.4g} MPa, "
            f"which the supply pressure {c[PC.PS] / 1e6:g} MPa cannot hold; allowed: |p_L| < P_s"
        )
    area = q / (c[PC.A6] * math.sqrt(rad)) if q != 0.0 else 0.0
    u = c[PC.A7] * area / c[PC.A8]
    if abs(u) > c[PC.UMAX]:
        raise ParameterError(
            f"omega = {w:g} rad/s against T_L = {tl:g} N m needs u = {u:.4g} V; "
            f"allowed: |u| <= u_max = {c[PC.UMAX]:g} V"
        )
    return Equilibrium(w, tl, float(p), float(area), float(u))
