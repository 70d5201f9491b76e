"""The estimators' states, names and noise model (`FilterNoiseModel`), without filterpy."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from ..errors import (
    EhvsError,
)
from ..model.params import check_range
from ..run import Run

FILTERS = ("kf", "ekf", "ukf")
"""Names accepted by `estimate_torque`."""

DEFAULT_RATE_HZ = {"kf": None, "ekf": 2000.0, "ukf": 1000.0}
"""Default filter rate per filter; None is the run's own rate."""

SETTLE_BAND = 0.05
"""Band of the settle time: fraction of the true torque."""

TRANSIENT_S = 0.3
"""The window after each torque step (s) whose NEES is kept apart: the unmodelled step's
transient, which no filter tuned for a constant torque follows."""

STEADY_FRACTION = 0.25
"""Last fraction of a segment over which bias and steady-state std are taken."""

# Scale of each EKF/UKF state: SI value = filter value * scale.
SERVO_STATES = ("omega_rad_s", "p_load_pa", "valve_area_m2", "torque_nm")
SERVO_SCALE = np.array([1.0, 1e6, 1e-6, 1.0])
SERVO_UNITS = ("rad/s", "MPa", "mm^2", "N m")
REDUCED_STATES = ("omega_rad_s", "torque_nm")

ESTIMATE_CHANNEL = {"omega_rad_s": "omega_hat_rad_s", "p_load_pa": "p_load_hat_pa",
                    "valve_area_m2": "valve_area_hat_m2"}
"""Channel of a `TorqueEstimate` that holds the estimate of each state (SI)."""

RK4_MAX_STEP_S = 1e-4
"""Largest RK4 step of the EKF/UKF process model (s): one step per 10 kHz sample."""

MEASURED_CHANNELS = ("t_s", "omega_meas_rad_s", "p_load_meas_pa", "u_v")
"""Run channels the estimators read (the KF does not need ``u_v``)."""


class EstimationInputError(EhvsError):
    """A run lacks a channel an estimator needs, or holds NaN/inf in it."""


@dataclass(frozen=True, kw_only=True)
class FilterNoiseModel:
    """Noise levels from which the filters' Q and R follow (SI units).

    Attributes
    ----------
    omega_meas_std_rad_s, pressure_meas_std_pa : float or None
        Standard deviation of the speed and pressure sensors' white noise. None
        takes the run's scenario value (``omega_noise_std_rad_s``,
        ``pressure_noise_std_pa``).
    omega_resolution_rad_s, pressure_resolution_pa : float
        Floors of those standard deviations (a sensor's resolution), so that R > 0
        on a noiseless run: R = max(std, resolution)^2.
    torque_walk_std_nm_sqrt_s : float
        Random-walk intensity of the torque, N m/sqrt(s): the torque's variance grows
        by ``torque_walk_std^2 * t`` in t seconds. A change of dT expected over a time
        tau corresponds to about dT/sqrt(tau). The default, 0.3, is a drift of
        0.3 N m in 1 s; with realistic noise it lets the KF take a 0.7 N m step in
        within about 0.1 s while the torque estimate's noise stays below 1 % of
        1.4 N m.
    omega_model_std_rad_s_sqrt_s : float
        Model error of d omega/dt as white noise, (rad/s)/sqrt(s): unmodelled
        friction and, for the KF, the pressure varying within a sample.
    pressure_model_std_pa_sqrt_s : float
        Model error of d p_L/dt (EKF/UKF), Pa/sqrt(s).
    valve_model_std_m2_sqrt_s : float
        Model error of d A_sv/dt (EKF/UKF), m^2/sqrt(s).
    initial_torque_nm, initial_torque_std_nm : float
        Prior of the torque at the first sample (mean and standard deviation).
    initial_valve_area_std_m2 : float
        Prior standard deviation of A_sv (mean 0) at the first sample (EKF/UKF).
    """

    omega_meas_std_rad_s: float | None = None
    pressure_meas_std_pa: float | None = None
    omega_resolution_rad_s: float = 1e-3
    pressure_resolution_pa: float = 1e3
    torque_walk_std_nm_sqrt_s: float = 0.1
    omega_model_std_rad_s_sqrt_s: float = 0.05
    pressure_model_std_pa_sqrt_s: float = 2e3
    valve_model_std_m2_sqrt_s: float = 1e-9
    initial_torque_nm: float = 0.0
    initial_torque_std_nm: float = 1.0
    initial_valve_area_std_m2: float = 1e-6

    def __post_init__(self) -> None:
        o = "estimator"
        for name in ("omega_meas_std_rad_s", "pressure_meas_std_pa"):
            v = getattr(self, name)
            if v is not None:
                check_range(o, name, v, 0.0, 1e9, low_inclusive=True)
                object.__setattr__(self, name, float(v))
        for name, low, high in (
            ("omega_resolution_rad_s", 0.0, 1e3), ("pressure_resolution_pa", 0.0, 1e8),
            ("torque_walk_std_nm_sqrt_s", 0.0, 1e6), ("initial_torque_std_nm", 0.0, 1e6),
            ("initial_valve_area_std_m2", 0.0, 1.0),
        ):
            check_range(o, name, getattr(self, name), low, high)
            object.__setattr__(self, name, float(getattr(self, name)))
        for name, high in (("omega_model_std_rad_s_sqrt_s", 1e6),
                           ("pressure_model_std_pa_sqrt_s", 1e12),
                           ("valve_model_std_m2_sqrt_s", 1.0)):
            check_range(o, name, getattr(self, name), 0.0, high, low_inclusive=True)
            object.__setattr__(self, name, float(getattr(self, name)))
        check_range(o, "initial_torque_nm", self.initial_torque_nm, -1e4, 1e4)
        object.__setattr__(self, "initial_torque_nm", float(self.initial_torque_nm))

    def resolved(self, run: Run | None = None) -> FilterNoiseModel:
        """A copy with the sensor standard deviations filled from the run's scenario."""
        w, p = self.omega_meas_std_rad_s, self.pressure_meas_std_pa
        if run is not None:
            sc = run.config.scenario
            w = sc.omega_noise_std_rad_s if w is None else w
            p = sc.pressure_noise_std_pa if p is None else p
        return replace(self, omega_meas_std_rad_s=w or 0.0, pressure_meas_std_pa=p or 0.0)

    @property
    def omega_r_std_rad_s(self) -> float:
        """Speed-measurement standard deviation the filter uses, floored (rad/s)."""
        return max(self.omega_meas_std_rad_s or 0.0, self.omega_resolution_rad_s)

    @property
    def pressure_r_std_pa(self) -> float:
        """Pressure-measurement standard deviation the filter uses, floored (Pa)."""
        return max(self.pressure_meas_std_pa or 0.0, self.pressure_resolution_pa)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return asdict(self)


# ---------------------------------------------------------------------------
# Filters


