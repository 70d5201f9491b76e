"""The search space of each controller family: which gains are tuned, within which bounds.

Each bound spans about two decades around today's default (log-scaled: the optimizer
works on log10 of the gain, so that a factor of two weighs the same at either end), wide
enough that no front point found so far sits on a bound by accident of the range, and
narrow enough for a front within the 10-minute budget. Gains not listed keep their
defaults; why each family leaves out what it does:

* ``pid``: kp, ki, kd and the derivative filter tf_s. kd's lower bound 1e-6 V s^2/rad is
  a PI in effect (its corner kp/kd lies above the 31 kHz Nyquist frequency), so the front
  covers both forms; anti-windup keeps its default (tracking time kp/ki).
* ``dsc``: the speed-layer gain and width (k1, phi_1), the pressure-layer gain and width
  (k2, phi_2) and the two filter time constants (tau_1, tau_2). The valve-area loop
  (k3, phi_3) acts on the controller's own valve observer, which is exact and noise-free,
  and is left at its default to keep the search at six dimensions.
* ``adaptive-dsc``: the DSC's six and the adaptation gain and gate (gamma, gate).
* ``kf-dsc``: the DSC's six and the in-loop Kalman filter's torque random walk and
  assumed speed noise (its two tuning knobs; the others are physical).

Values are rounded to `GAIN_DIGITS` significant digits before they are evaluated, so
a gain written to JSON is exactly the gain that was evaluated.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError

__all__ = ["FAMILIES", "GAIN_DIGITS", "GainBound", "decode", "encode", "family_space"]

GAIN_DIGITS = 4
"""Significant digits of an evaluated gain."""


@dataclass(frozen=True)
class GainBound:
    """One tuned gain: its ``--set`` name, bounds (in its SI unit) and scale.

    Attributes
    ----------
    name : str
        The ``--set`` name, e.g. ``"dsc.k1_rad_s2"``.
    low, high : float
        Bounds, in the gain's unit (the unit is in the name).
    log : bool
        Whether the optimizer searches log10 of the gain.
    """

    name: str
    low: float
    high: float
    log: bool = True

    def __post_init__(self) -> None:
        if not (0.0 < self.low < self.high if self.log else self.low < self.high):
            raise ParameterError(f"bounds of {self.name}: {self.low:g} to {self.high:g}; allowed: "
                                 "low < high (and low > 0 on a log scale)")

    @property
    def x_bounds(self) -> tuple[float, float]:
        """Bounds of the optimizer's variable (log10 of the gain if ``log``)."""
        if self.log:
            return math.log10(self.low), math.log10(self.high)
        return self.low, self.high


_DSC = (
    GainBound("dsc.k1_rad_s2", 100.0, 1e4),
    GainBound("dsc.phi_1_rad_s", 0.05, 5.0),
    GainBound("dsc.k2_pa_s", 1e8, 1e10),
    GainBound("dsc.phi_2_pa", 5e4, 5e6),
    GainBound("dsc.tau_1_s", 3e-4, 1e-2),
    GainBound("dsc.tau_2_s", 1e-4, 3e-3),
)

FAMILIES: dict[str, tuple[GainBound, ...]] = {
    "pid": (
        GainBound("pid.kp", 0.02, 2.0),
        GainBound("pid.ki", 0.5, 200.0),
        GainBound("pid.kd", 1e-6, 1e-2),
        GainBound("pid.tf_s", 5e-5, 5e-3),
    ),
    "dsc": _DSC,
    "adaptive-dsc": (
        *_DSC,
        GainBound("adaptive.gamma", 0.01, 10.0),
        GainBound("adaptive.gate_rad_s", 0.2, 5.0),
    ),
    "kf-dsc": (
        *_DSC,
        GainBound("kalman.torque_walk_std_nm_sqrt_s", 0.01, 10.0),
        GainBound("kalman.omega_meas_std_rad_s", 0.01, 1.0),
    ),
}
"""Tuned gains and bounds of each controller family."""


def family_space(family: str) -> tuple[GainBound, ...]:
    """The bounds of a family; `ParameterError` naming the allowed ones for another name."""
    try:
        return FAMILIES[family]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown family {family!r}; allowed: {', '.join(FAMILIES)}") from None


def decode(family: str, x: Sequence[float]) -> dict[str, float]:
    """Gains (``--set`` names) of an optimizer variable vector, rounded to `GAIN_DIGITS`.

    A value is clipped into its bounds after rounding, so it never leaves them.
    """
    space = family_space(family)
    out = {}
    for b, xi in zip(space, np.asarray(x, dtype=float), strict=True):
        v = 10.0 ** float(xi) if b.log else float(xi)
        v = float(f"{v:.{GAIN_DIGITS}g}")
        out[b.name] = min(max(v, b.low), b.high)
    return out


def encode(family: str, gains: Mapping[str, float]) -> np.ndarray:
    """The optimizer variable vector of a family's gains (every tuned gain must be given)."""
    space = family_space(family)
    missing = [b.name for b in space if b.name not in gains]
    if missing:
        raise ParameterError(f"gains of {family} lack {', '.join(missing)}")
    return np.array([math.log10(gains[b.name]) if b.log else gains[b.name] for b in space])
