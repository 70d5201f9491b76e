"""The nonlinear servo: right-hand side (eqs 5-7 with the orifice law 2), Jacobian, equilibrium.

One equation set serves everything: `_rhs` is compiled by numba and called by the
simulation loop; `plant_rhs` is its public wrapper, used by the tests, the
reference solution and the linearization.

Corrections to the paper (MODEL.md): the pressure equation keeps the orifice law's
``sign(A_sv)`` (the paper's eq 6 drops it, which is wrong for a closing valve), and a
radicand ``P_s - p_L sign(A_sv)`` below zero is clipped to 0 and counted rather than
square-rooted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import ParameterError
from .params import PlantParams, as_number, plant_coefficients
from .scenarios import OMEGA_LIMIT_RAD_S, TORQUE_LIMIT_NM

__all__ = ["Equilibrium", "equilibrium", "plant_jacobian", "plant_rhs"]

# The compiled kernels here and in simulation.py run without LLVM fast-math (numba's
# default): with it (contraction into FMA, reassociation, approximate functions) their
# last bits depended on the CPU they were compiled for (AVX-512 or not), so a report
# rebuilt on another machine differed from the committed one. Plain IEEE arithmetic
# gives the same bits on every x86-64 CPU (tests/test_simulation.py builds for the
# generic target and compares).

# Index of each coefficient in the packed array of `plant_coefficients`.
A1, A2, A4, A5, A6, A7, A8, J, PS, UMAX = range(10)


@njit(cache=True, inline="always", error_model="numpy")
def _sign(x: float) -> float:
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(cache=True, inline="always", error_model="numpy")
def _rhs_tuple(w, p, a, u, tl, c):  # pragma: no cover - compiled
    """d/dt (omega, p_L, A_sv) and 1 if the radicand was clipped, as a tuple (registers only)."""
    s = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    rad = c[PS] - p * s
    clipped = 0
    if rad < 0.0:
        rad = 0.0
        clipped = 1
    dw = -c[A1] * w + c[A2] * p + tl / c[J]
    dp = -c[A4] * w - c[A5] * p + c[A6] * math.sqrt(rad) * a
    da = -c[A7] * a + c[A8] * u
    return dw, dp, da, clipped


@njit(cache=True, error_model="numpy")
def _rhs(w, p, a, u, tl, c, out):  # pragma: no cover - compiled
    """Write d/dt (omega, p_L, A_sv) into ``out``; return 1 if the radicand was clipped."""
    dw, dp, da, clipped = _rhs_tuple(w, p, a, u, tl, c)
    out[0] = dw
    out[1] = dp
    out[2] = da
    return clipped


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
    _rhs(x[0], x[1], x[2], as_number("u_v", u_v), as_number("torque_nm", torque_nm),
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
    rad = c[PS] - p * s
    if rad <= 0.0:
        raise ParameterError(
            f"p_L = {p:g} Pa leaves no valve pressure drop (P_s = {c[PS]:g} Pa); "
            "allowed: |p_L| < P_s in the direction of flow"
        )
    sq = math.sqrt(rad)
    jac = np.array(
        [
            [-c[A1], c[A2], 0.0],
            [-c[A4], -c[A5] - c[A6] * a * s / (2.0 * sq), c[A6] * sq],
            [0.0, 0.0, -c[A7]],
        ]
    )
    return jac, np.array([0.0, 0.0, c[A8]])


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
    p = (c[A1] * w - tl / c[J]) / c[A2]
    q = c[A4] * w + c[A5] * p
    s = float(np.sign(q))
    rad = c[PS] - p * s
    if rad <= 0.0:
        raise ParameterError(
            f"omega = {w:g} rad/s against T_L = {tl:g} N m needs p_L = {p / 1e6:.4g} MPa, "
            f"which the supply pressure {c[PS] / 1e6:g} MPa cannot hold; allowed: |p_L| < P_s"
        )
    area = q / (c[A6] * math.sqrt(rad)) if q != 0.0 else 0.0
    u = c[A7] * area / c[A8]
    if abs(u) > c[UMAX]:
        raise ParameterError(
            f"omega = {w:g} rad/s against T_L = {tl:g} N m needs u = {u:.4g} V; "
            f"allowed: |u| <= u_max = {c[UMAX]:g} V"
        )
    return Equilibrium(w, tl, float(p), float(area), float(u))
