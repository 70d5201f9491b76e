"""Physical parameters of the electro-hydraulic velocity servo.

Values come from the paper's Table 1; the ones the paper does not give are marked
*assumed* and documented in ``docs/model.md`` (supply pressure, oil density,
valve voltage limit). The field names are a public interface: the CLI's
``--set plant.FIELD=VALUE`` uses them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .._kernels import N_PC, PC
from ..errors import ParameterError, require_type

__all__ = ["PLANT_RANGES", "PlantParams", "Range", "check_range", "coefficients_into",
           "in_range", "plant_coefficients"]


def in_range(value: Any, low: float, high: float, *, low_inclusive: bool = False,
             high_inclusive: bool = True) -> Any:
    """Whether ``low < value <= high`` (bounds as flagged), elementwise for an array; NaN is
    never in range. The one comparison `check_range` and the sweep's array checks make."""
    ok_low = value >= low if low_inclusive else value > low
    ok_high = value <= high if high_inclusive else value < high
    return ok_low & ok_high  # NaN fails both comparisons


def check_range(
    owner: str,
    name: str,
    value: float,
    low: float,
    high: float,
    *,
    low_inclusive: bool = False,
    high_inclusive: bool = True,
) -> None:
    """Raise `ParameterError` unless ``low < value <= high`` (bounds as flagged).

    The message names the owner, the field, the value and the allowed range, on
    one line.
    """
    if isinstance(value, bool | str | bytes):  # float() would take True and "1e-3"
        raise ParameterError(
            f"{owner}.{name} = {_short(value)} is a {type(value).__name__}; allowed: a number in "
            f"{_range_text(low, high, low_inclusive, high_inclusive)}"
        )
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(
            f"{owner}.{name} = {_short(value)} is not a number; allowed: a number in "
            f"{_range_text(low, high, low_inclusive, high_inclusive)}"
        ) from None
    if not in_range(v, low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive):
        raise ParameterError(
            f"{owner}.{name} = {_short(value)} is out of range; allowed: "
            f"{_range_text(low, high, low_inclusive, high_inclusive)}"
        )


class Range(NamedTuple):
    """A field's allowed interval, ``low < value <= high`` by default (`check_range`)."""

    low: float
    high: float
    low_inclusive: bool = False
    high_inclusive: bool = True

    def check(self, owner: str, name: str, value: Any) -> float:
        """``float(value)`` if in range, else `ParameterError` naming ``owner.name``."""
        check_range(owner, name, value, self.low, self.high, low_inclusive=self.low_inclusive,
                    high_inclusive=self.high_inclusive)
        return float(value)

    def holds(self, values: np.ndarray) -> np.ndarray:
        """Elementwise: which ``values`` are in range (`in_range`)."""
        return in_range(values, self.low, self.high, low_inclusive=self.low_inclusive,
                        high_inclusive=self.high_inclusive)


def as_number(name: str, value: Any) -> float:
    """``float(value)`` for a real number, else `ParameterError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ParameterError(f"{name} = {_short(value)} is a {type(value).__name__}; "
                             "allowed: a number")
    try:
        return float(value)
    except OverflowError:
        raise ParameterError(f"{name} = {_short(value)} is too large for a float") from None


def _short(value: Any) -> str:
    r = repr(value)
    return r if len(r) <= 40 else r[:37] + "..."


def _range_text(low: float, high: float, low_inc: bool, high_inc: bool) -> str:
    low, high = low + 0.0, high + 0.0  # -0.0 prints as 0
    return f"{'[' if low_inc else '('}{low:g}, {high:g}{']' if high_inc else ')'}"


# Open-closed bounds (damping and leakage may be 0): wide enough for any real servo drive,
# narrow enough to catch unit mistakes (bar for Pa, cm^3 for m^3).
PLANT_RANGES: dict[str, Range] = {
    "inertia_kg_m2": Range(0.0, 1e3),
    "displacement_m3_rad": Range(0.0, 1e-2),
    "viscous_damping_nm_s_rad": Range(-0.0, 1e3, low_inclusive=True),
    "leakage_m5_n_s": Range(-0.0, 1e-6, low_inclusive=True),
    "bulk_modulus_pa": Range(1e6, 1e11),
    "chamber_volume_m3": Range(0.0, 1.0),
    "discharge_coefficient": Range(0.0, 1.0),
    "valve_gain_m2_v": Range(0.0, 1e-2),
    "valve_time_constant_s": Range(0.0, 10.0),
    "supply_pressure_pa": Range(1e4, 1e9),
    "oil_density_kg_m3": Range(100.0, 5000.0),
    "max_voltage_v": Range(0.0, 1e3),
}
"""Each field's allowed range (`PlantParams` checks them; so do the sweep's array checks)."""


@dataclass(frozen=True, kw_only=True)
class PlantParams:
    """Physical parameters of the servo, SI units (the unit is in each name).

    Attributes
    ----------
    inertia_kg_m2 : float
        J, rotor plus load inertia (Table 1; the paper's J_t, J_i and J are one).
    displacement_m3_rad : float
        D_m, motor volumetric displacement (Table 1).
    viscous_damping_nm_s_rad : float
        B, viscous friction coefficient (Table 1).
    leakage_m5_n_s : float
        C_L, total leakage coefficient (Table 1).
    bulk_modulus_pa : float
        beta, effective oil bulk modulus (Table 1).
    chamber_volume_m3 : float
        V_0, oil volume under compression in one chamber (Table 1).
    discharge_coefficient : float
        C_d, orifice discharge coefficient (Table 1).
    valve_gain_m2_v : float
        K_sv, servo-valve gain from voltage to opening area (Table 1).
    valve_time_constant_s : float
        tau_sv, servo-valve first-order time constant (Table 1).
    supply_pressure_pa : float
        P_s, *assumed* 10 MPa (typical 7-21 MPa; not in the paper).
    oil_density_kg_m3 : float
        rho, *assumed* 850 kg/m^3 (mineral oil; not in the paper).
    max_voltage_v : float
        u_max, *assumed* +-10 V valve input (standard servo-valve input).
    """

    inertia_kg_m2: float = 3.4e-3
    displacement_m3_rad: float = 0.75e-6
    viscous_damping_nm_s_rad: float = 1.25e-6
    leakage_m5_n_s: float = 9.5e-12
    bulk_modulus_pa: float = 0.35e9
    chamber_volume_m3: float = 2.75e-5
    discharge_coefficient: float = 0.65
    valve_gain_m2_v: float = 4.23e-7
    valve_time_constant_s: float = 1e-3
    supply_pressure_pa: float = 10e6
    oil_density_kg_m3: float = 850.0
    max_voltage_v: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name,
                               PLANT_RANGES[f.name].check("plant", f.name, getattr(self, f.name)))

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as a plain dict (JSON-ready)."""
        return dataclasses.asdict(self)

    @property
    def a(self) -> dict[str, float]:
        """The paper's lumped coefficients a1, a2, a4 ... a8 (SI units)."""
        c = plant_coefficients(self)
        return {k: float(c[i]) for i, k in enumerate(("a1", "a2", "a4", "a5", "a6", "a7", "a8"))}


def plant_coefficients(params: PlantParams) -> np.ndarray:
    """Pack the parameters for the compiled kernels.

    Returns
    -------
    ndarray, shape (10,)
        ``[a1, a2, a4, a5, a6, a7, a8, J, P_s, u_max]`` (the `PC` layout) with
        a1 = B/J, a2 = D_m/J, a4 = 2 beta D_m/V_0, a5 = 2 beta C_L/V_0,
        a6 = 2 beta C_d/(V_0 sqrt(rho)), a7 = 1/tau_sv, a8 = K_sv/tau_sv.
    """
    require_type("params", params, PlantParams)
    return coefficients_into(params, np.empty(N_PC))


def coefficients_into(p: Any, c: np.ndarray) -> np.ndarray:
    """`plant_coefficients` of ``p`` (a `PlantParams`, or any object with its field names as
    attributes, arrays of one length included) written into ``c``, shape ``(N_PC, ...)``:
    the sweep packs a block's plants as columns with the very operations of one plant."""
    k = 2.0 * p.bulk_modulus_pa / p.chamber_volume_m3
    c[PC.A1] = p.viscous_damping_nm_s_rad / p.inertia_kg_m2
    c[PC.A2] = p.displacement_m3_rad / p.inertia_kg_m2
    c[PC.A4] = k * p.displacement_m3_rad
    c[PC.A5] = k * p.leakage_m5_n_s
    c[PC.A6] = k * p.discharge_coefficient / np.sqrt(p.oil_density_kg_m3)
    c[PC.A7] = 1.0 / p.valve_time_constant_s
    c[PC.A8] = p.valve_gain_m2_v / p.valve_time_constant_s
    c[PC.J] = p.inertia_kg_m2
    c[PC.PS] = p.supply_pressure_pa
    c[PC.UMAX] = p.max_voltage_v
    return c
