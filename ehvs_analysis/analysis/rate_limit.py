"""The lowest controller rate at which the DSC's linearized loop is stable, and why.

The DSC reconstructs the valve area from the voltage it applied, with its own exact
discretization of the valve model (7): ``Ahat+ = e Ahat + (1 - e) (a8/a7) u``,
``e = exp(-a7 Ts)``. Its law (33) sets ``u = (a7 Ahat + dalpha2 - k3 x3/phi3)/a8``
with ``x3 = Ahat - alpha2`` inside the boundary layer. Substituted, the observer's
state is multiplied at every sample by

    q(Ts) = 1 - (1 - exp(-a7 Ts)) k3 / (a7 phi3),

a loop that never leaves the controller. It is stable while ``q > -1``; it crosses -1
where ``1 - exp(-a7 Ts) = 2 a7 phi3 / k3``, i.e. at the rate

    f_min = -a7 / ln(1 - 2 a7 phi3 / k3)      (no limit if 2 a7 phi3 >= k3).

So the rate limit is set by one ratio, k3/phi3 (the slope of the valve-area layer)
against the valve's own a7, not by the DSC as a whole: a wider layer phi3 runs slower.
`linear_rate_limit_hz` finds the limit on the whole linearized closed loop (plant,
filters, both layers) by bisection on its spectral radius, to compare.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..controllers import CONTROLLERS, Controller, resolve_controller
from ..errors import ParameterError
from ..model.params import PlantParams
from .linearization import closed_loop_reference

__all__ = [
    "RETUNED_PHI3_M2",
    "linear_rate_limit_hz",
    "observer_factor",
    "observer_rate_limit_hz",
    "rate_limit_study",
    "with_phi3",
]

RETUNED_PHI3_M2 = 5e-7
"""A valve-area layer 2.5 times wider than the default 2e-7 m^2: q(0.5 ms) = -0.57, so
the same gains otherwise run at 2 kHz."""


def _dsc_of(controller: str | Controller):
    ctrl = resolve_controller(controller)
    dsc = getattr(ctrl, "dsc", None)
    if dsc is None:
        raise ParameterError(f"{ctrl.name} has no valve-area observer; allowed: a DSC-family "
                             "controller (dsc, adaptive-dsc, kf-dsc)")
    return ctrl, dsc


def observer_factor(controller: str | Controller, sample_time_s: float,
                    params: PlantParams | None = None) -> float:
    """q(Ts) = 1 - (1 - exp(-a7 Ts)) k3/(a7 phi3) of the module docstring."""
    ctrl, dsc = _dsc_of(controller)
    a7 = (ctrl.model or params or PlantParams()).a["a7"]
    return 1.0 - (1.0 - math.exp(-a7 * sample_time_s)) * dsc.k3_m2_s / (a7 * dsc.phi_3_m2)


def observer_rate_limit_hz(controller: str | Controller,
                           params: PlantParams | None = None) -> float:
    """The rate where q = -1 (Hz); 0 if q > -1 at every rate."""
    ctrl, dsc = _dsc_of(controller)
    a7 = (ctrl.model or params or PlantParams()).a["a7"]
    r = 2.0 * a7 * dsc.phi_3_m2 / dsc.k3_m2_s
    if r >= 1.0:
        return 0.0
    return -a7 / math.log(1.0 - r)


def _spectral_radius(controller, rate_hz: float, params: PlantParams) -> float:
    cl = closed_loop_reference(controller, 40.0, -0.7, params, 1.0 / rate_hz)
    return float(np.max(np.abs(np.linalg.eigvals(cl.A))))


def linear_rate_limit_hz(controller: str | Controller, params: PlantParams | None = None, *,
                         low_hz: float = 500.0, high_hz: float = 10_000.0,
                         rtol: float = 1e-4) -> float:
    """Lowest rate (Hz) at which the linearized closed loop at 40 rad/s, -0.7 N m is stable.

    Bisection (in log rate) between ``low_hz`` (unstable) and ``high_hz`` (stable) on
    the largest closed-loop pole magnitude; ``rtol`` is the relative width it stops at.

    Raises
    ------
    ParameterError
        If the loop is not unstable at ``low_hz`` and stable at ``high_hz``.
    """
    params = params if params is not None else PlantParams()
    lo, hi = float(low_hz), float(high_hz)
    if not (_spectral_radius(controller, lo, params) > 1.0 > _spectral_radius(controller, hi,
                                                                              params)):
        raise ParameterError(f"the loop is not unstable at {lo:g} Hz and stable at {hi:g} Hz; "
                             "allowed: a bracket around the limit")
    while hi / lo - 1.0 > rtol:
        mid = math.sqrt(lo * hi)
        if _spectral_radius(controller, mid, params) < 1.0:
            hi = mid
        else:
            lo = mid
    return math.sqrt(lo * hi)


def with_phi3(name: str, phi_3_m2: float) -> Controller:
    """The named DSC-family controller with its valve-area layer set to ``phi_3_m2``."""
    ctrl = CONTROLLERS[name]()
    return dataclasses.replace(ctrl, dsc=dataclasses.replace(ctrl.dsc, phi_3_m2=phi_3_m2))


def rate_limit_study(rates_hz: tuple[float, ...],
                     params: PlantParams | None = None) -> dict[str, Any]:
    """The DSC's rate limit with its default and the retuned valve-area layer.

    Returns
    -------
    dict
        Per layer (``default``, ``retuned``): phi_3, k3, the closed-form limit, the
        linearized closed loop's limit, and q(Ts) at each rate of ``rates_hz``.
    """
    params = params if params is not None else PlantParams()
    out = {}
    for label, ctrl in (("default", CONTROLLERS["dsc"]()),
                        ("retuned", with_phi3("dsc", RETUNED_PHI3_M2))):
        out[label] = {
            "phi_3_m2": ctrl.dsc.phi_3_m2,
            "k3_m2_s": ctrl.dsc.k3_m2_s,
            "observer_limit_hz": observer_rate_limit_hz(ctrl, params),
            "linear_limit_hz": linear_rate_limit_hz(ctrl, params, low_hz=200.0),
            "observer_factor": {f"{r:g}": observer_factor(ctrl, 1.0 / r, params)
                                for r in rates_hz},
        }
    return out
