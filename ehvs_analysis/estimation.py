"""Load-torque estimation from a run's measurements: Kalman filters against the adaptive law.

Two estimators, both built on filterpy (>= 2.0), both fed only what the controller
saw: the measured speed ``omega_meas_rad_s``, the measured load pressure
``p_load_meas_pa`` and the held valve voltage ``u_v`` (``t_s`` gives the sample
time). The true channels (``torque_nm``, ``omega_rad_s``, ``p_load_pa``,
``valve_area_m2``) serve only to score them (`compare_estimates`, `nees_summary`).

``"kf"`` - `TorqueKalmanFilter`, linear, on the reduced model
    Eq (5) with the *measured* pressure as a known input and the torque as a random
    walk::

        d omega/dt = -a1 omega + a2 p_meas + T_L / J + w_omega
        d T_L/dt   = w_T
        z          = omega_meas = omega + v_omega

    Discretized exactly for an input held over the step (Van Loan); the input is
    the trapezoidal mean of the measured pressures from the step's start to its end
    (pressure taken as piecewise linear, so the half-sample lag of a hold is gone).
    The pressure sensor's noise enters through the input, so it becomes process
    noise on omega: ``(a2 sigma_p h)^2 / D`` per step of length h covering D samples,
    the variance that the sum of many steps' inputs really has. filterpy
    ``KalmanFilter``. Runs at the run's rate by default (10 kHz).

``"ekf"`` / ``"ukf"`` - `ServoKalmanFilter`, nonlinear, on the full servo model
    States (omega, p_L, A_sv, T_L) in scaled units (rad/s, MPa, mm^2, N m), so the
    covariance is well conditioned (in SI the scales differ by 1e13). The process
    model is the plant's own compiled right-hand side (`ehvs_analysis.plant._rhs`,
    eqs 5-7 with the orifice law), integrated by RK4 (steps <= 100 us) over every
    controller sample of the filter step with that sample's held voltage, so the
    input is exact. The torque is a random walk. Measurements: omega and p_L. The
    EKF linearizes the
    step map by central differences in the scaled units (the same equations, no
    second Jacobian to keep in sync); the UKF (Merwe scaled sigma points, alpha = 1,
    beta = 2, kappa = 0) propagates each sigma point through the same map.
    filterpy ``ExtendedKalmanFilter`` / ``UnscentedKalmanFilter``. Default rate
    2 kHz (EKF) and 1 kHz (UKF): the measurements in between are not used.

Noise model (`FilterNoiseModel`)
--------------------------------
R follows from the sensor noise: the run's scenario values
(``omega_noise_std_rad_s``, ``pressure_noise_std_pa``) unless given, floored at a
sensor resolution (1e-3 rad/s, 1 kPa) so R stays positive on a noiseless run.
Q follows from continuous white-noise intensities: the torque's random walk
``torque_walk_std_nm_sqrt_s`` (sigma_T^2 t is the variance a torque drifts by in t
seconds; a change of dT expected over a time tau corresponds to about
dT/sqrt(tau)) and small model-error intensities on each plant state.
Q_d = integral over the step of Phi Q_c Phi^T: Van Loan for the KF; the
trapezoid (Phi Q_c Phi^T + Q_c) h/2 with the step's linearization for EKF/UKF.
Default torque walk 0.1 N m/sqrt(s): at realistic noise (0.1 rad/s, 50 kPa) the
KF then takes the torque-step case's 0.7 N m step into the 5 % band in about
20 ms, with a steady standard deviation of about 0.004 N m (0.3 % of 1.4 N m);
0.3 halved the settle time but tripled that noise, enough to leave the 5 % band of
0.7 N m now and then. The filters' model is the controller's design model when it
has one (``controller.model``), else the run's plant: what the engineer believes.

Initial covariance: omega and p_L start at their first measurement with the sensor
standard deviation; A_sv at 0 with 1 mm^2 (about a quarter of the valve's full
opening, K_sv u_max = 4.2 mm^2); T_L at ``initial_torque_nm`` (0: the estimator
knows nothing) with ``initial_torque_std_nm`` (1 N m).

Consistency
-----------
NEES e^T P^-1 e of the posterior against the truth, for the torque alone (1 dof)
and for the whole state (2 dof KF, 4 dof EKF/UKF). Its time mean is compared with
the two-sided 95 % chi-square interval of a mean of N_eff independent samples,
chi2(N_eff n)/N_eff, where N_eff = N / tau and tau is the integrated
autocorrelation time of the NEES sequence (consecutive errors are correlated, so N
itself would give a far too narrow interval). A torque step is not a random walk:
right after a change the filter is overconfident by design, so the mean is also
reported outside the ``transient_s`` after each change ("steady"). There the
truth is constant while the model lets it drift, so the torque NEES is below 1
(about 0.2: the covariance over-covers); on a run whose torque really is a
random walk of the assumed intensity it is honest (0.94-1.03, inside the
interval; see the tests). The EKF's A_sv is pinned by the exact valve model, so its
4-state NEES has about 3 effective dof. On a noiseless run R is the resolution
floor and the NEES is ~0. NIS (the normalized innovation, which needs no truth) is
stored per step.

Estimates files (`write_estimates`, `load_estimates`): beside the run,
``NAME.estimates.mcap``, topic ``/estimates/FILTER`` with ``t_s``,
``torque_hat_nm``, ``torque_std_nm`` and ``run_sample_index``, log time = t in ns.

Per-segment comparison (`compare_estimates`)
--------------------------------------------
Segments as in `ehvs_analysis.metrics`: each reference or torque change opens one.
Per segment and estimator, with error e = estimate - true torque:

* ``rmse_nm``, ``peak_error_nm``: RMS and max |e| over the whole segment;
* ``settle_time_s``: from the segment's start until |e| enters and stays within 5 %
  of |true torque| (0 if never outside, NaN if outside at the segment's end);
* ``bias_nm``, ``steady_std_nm``: mean of e and standard deviation of the estimate
  over the last 25 % of the segment.

The adaptive law's estimate (``run["torque_hat_nm"]`` of an ``adaptive-dsc`` run)
and the in-loop Kalman estimate of a ``kf-dsc`` run are scored alongside.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from filterpy.kalman import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
)
from numba import njit
from scipy.stats import chi2

from .errors import EhvsError, ParameterError, RunFileError, require_type
from .params import PlantParams, check_range, plant_coefficients
from .plant import _rhs
from .run import ChannelAccess, Run

__all__ = [
    "FILTERS",
    "EstimationComparison",
    "EstimationInputError",
    "EstimatorReport",
    "FilterNoiseModel",
    "NeesSummary",
    "SegmentEstimateMetrics",
    "ServoKalmanFilter",
    "TorqueEstimate",
    "TorqueKalmanFilter",
    "compare_estimates",
    "controller_estimate",
    "estimate_torque",
    "estimates_path",
    "format_comparison_table",
    "load_estimates",
    "nees_sequence",
    "nees_summary",
    "write_estimates",
]

FILTERS = ("kf", "ekf", "ukf")
"""Names accepted by `estimate_torque`."""

DEFAULT_RATE_HZ = {"kf": None, "ekf": 2000.0, "ukf": 1000.0}
"""Default filter rate per filter; None is the run's own rate."""

SETTLE_BAND = 0.05
"""Band of the settle time: fraction of the true torque."""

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


class TorqueKalmanFilter:
    """Linear Kalman filter on the reduced model (omega, T_L), pressure as input.

    ``x = (omega [rad/s], T_L [N m])``; see the module docstring for the model,
    Q and R. Wraps ``filterpy.kalman.KalmanFilter`` (available as ``.kf``).

    Parameters
    ----------
    model : PlantParams
        The plant the filter believes in (a1, a2, J of eq 5).
    noise : FilterNoiseModel
        Resolved noise levels (sensor standard deviations not None).
    step_s : float
        Filter step h (s).
    samples_per_step : int
        Measured pressures averaged into the input of one step (h / sample time).
    omega0_rad_s : float
        First speed measurement (the prior's mean for omega).
    """

    def __init__(self, model: PlantParams, noise: FilterNoiseModel, step_s: float,
                 samples_per_step: int, omega0_rad_s: float) -> None:
        c = plant_coefficients(model)
        a1, a2, jj = c[0], c[1], c[7]
        h = float(step_s)
        fc = np.array([[-a1, 1.0 / jj], [0.0, 0.0]])
        # Exact ZOH discretization of state and input (augmented matrix exponential).
        m = np.zeros((3, 3))
        m[:2, :2] = fc
        m[0, 2] = a2
        em = scipy.linalg.expm(m * h)
        phi, gam = em[:2, :2], em[:2, 2:3]
        qc = np.diag([noise.omega_model_std_rad_s_sqrt_s**2, noise.torque_walk_std_nm_sqrt_s**2])
        q = _van_loan_q(fc, qc, h)
        # The input is a mean of the step's measured pressures: their noise is process
        # noise. sigma^2/D is the per-step variance of the held mean and, summed over
        # many steps, of the trapezoidal one (its shared end samples correlate steps).
        q += gam @ gam.T * noise.pressure_r_std_pa**2 / samples_per_step
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F, kf.B, kf.Q = phi, gam, q
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[noise.omega_r_std_rad_s**2]])
        kf.x = np.array([[float(omega0_rad_s)], [noise.initial_torque_nm]])
        kf.P = np.diag([noise.omega_r_std_rad_s**2, noise.initial_torque_std_nm**2])
        self.kf = kf
        self.step_s = h

    def predict(self, pressure_pa: float) -> None:
        """Time update over one step with the step's mean measured pressure (Pa), held."""
        self.kf.predict(u=np.array([[pressure_pa]]))

    def update(self, omega_meas_rad_s: float) -> float:
        """Measurement update with the measured speed; return the NIS (1 dof)."""
        self.kf.update(np.array([[omega_meas_rad_s]]))
        return float(self.kf.y[0, 0] ** 2 / self.kf.S[0, 0])

    @property
    def state(self) -> np.ndarray:
        """Posterior ``(omega [rad/s], T_L [N m])``."""
        return self.kf.x[:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Posterior covariance, 2 x 2, units of `state`."""
        return self.kf.P.copy()


class _StepMapEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the state prediction replaced by the nonlinear step map.

    filterpy's documented extension point: `predict_x` is overridden; ``F`` is set
    to the step map's Jacobian before each ``predict``.
    """

    x_next: np.ndarray

    def predict_x(self, u: Any = 0) -> None:
        self.x = self.x_next.reshape(-1, 1)


class ServoKalmanFilter:
    """EKF or UKF over (omega, p_L, A_sv, T_L), the servo's states plus the torque.

    The state is kept in scaled units (rad/s, MPa, mm^2, N m; `SERVO_SCALE` maps to
    SI). See the module docstring for the model, Q, R and the initial covariance.

    Parameters
    ----------
    model : PlantParams
        The plant the filter believes in.
    noise : FilterNoiseModel
        Resolved noise levels.
    sample_time_s : float
        The run's sample time (the held voltage changes at this rate).
    samples_per_step : int
        Samples per filter step (the filter step is their product).
    method : {"ekf", "ukf"}
        Extended (central-difference Jacobian of the step map) or unscented.
    z0 : (float, float)
        First measurements (omega [rad/s], p_L [Pa]): the prior's means.
    """

    def __init__(self, model: PlantParams, noise: FilterNoiseModel, sample_time_s: float,
                 samples_per_step: int, method: str, z0: tuple[float, float]) -> None:
        if method not in ("ekf", "ukf"):
            raise ParameterError(f"method = {method!r}; allowed: ekf, ukf")
        self.method = method
        self.c = plant_coefficients(model)
        self.sample_time_s = float(sample_time_s)
        self.samples_per_step = int(samples_per_step)
        self.step_s = self.sample_time_s * self.samples_per_step
        # RK4 steps per sample: at most RK4_MAX_STEP_S (the valve pole's h lambda <= 0.1).
        self.n_sub = max(1, math.ceil(self.sample_time_s / RK4_MAX_STEP_S - 1e-9))
        s = SERVO_SCALE
        self.qc = np.diag([
            noise.omega_model_std_rad_s_sqrt_s**2,
            (noise.pressure_model_std_pa_sqrt_s / s[1]) ** 2,
            (noise.valve_model_std_m2_sqrt_s / s[2]) ** 2,
            noise.torque_walk_std_nm_sqrt_s**2,
        ])
        r = np.diag([noise.omega_r_std_rad_s**2, (noise.pressure_r_std_pa / s[1]) ** 2])
        x0 = np.array([z0[0], z0[1] / s[1], 0.0, noise.initial_torque_nm])
        p0 = np.diag([
            noise.omega_r_std_rad_s**2,
            (noise.pressure_r_std_pa / s[1]) ** 2,
            (noise.initial_valve_area_std_m2 / s[2]) ** 2,
            noise.initial_torque_std_nm**2,
        ])
        self._h = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
        self._fd_step = np.array([1e-4, 1e-5, 1e-5, 1e-4])
        self._next = np.empty(4)
        self._jac = np.empty((4, 4))
        self._work = np.empty((9, 4))
        self._u = np.zeros(self.samples_per_step)
        if method == "ekf":
            f = _StepMapEkf(dim_x=4, dim_z=2)
            f.x = x0.reshape(-1, 1)
        else:
            points = MerweScaledSigmaPoints(4, alpha=1.0, beta=2.0, kappa=0.0,
                                            sqrt_method=_robust_cholesky)
            f = UnscentedKalmanFilter(dim_x=4, dim_z=2, dt=self.step_s, hx=_servo_hx,
                                      fx=self._ukf_fx, points=points,
                                      sqrt_fn=_robust_cholesky)
            f.x = x0.copy()
        f.P, f.R = p0, r
        self.filter = f

    def _ukf_fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        out = np.empty(4)
        _step_map(np.ascontiguousarray(x, dtype=float), self._u, self.sample_time_s, self.n_sub,
                  self.c, out)
        return out

    def predict(self, u_held_v: np.ndarray) -> None:
        """Time update over one filter step.

        Parameters
        ----------
        u_held_v : ndarray, shape (samples_per_step,)
            The voltage held over each controller sample of the step (V).
        """
        self._u = np.ascontiguousarray(u_held_v, dtype=float)
        f = self.filter
        x = np.ascontiguousarray(np.ravel(f.x), dtype=float)
        _step_map_jacobian(x, self._u, self.sample_time_s, self.n_sub, self.c, self._fd_step,
                           self._next, self._jac, self._work)
        phi = self._jac
        q = 0.5 * self.step_s * (phi @ self.qc @ phi.T + self.qc)
        f.Q = 0.5 * (q + q.T)
        if self.method == "ekf":
            f.F = phi.copy()
            f.x_next = self._next.copy()
            f.predict()
        else:
            f.predict()
        f.P = 0.5 * (f.P + f.P.T)

    def update(self, omega_meas_rad_s: float, p_meas_pa: float) -> float:
        """Measurement update with speed (rad/s) and pressure (Pa); return the NIS (2 dof)."""
        z = np.array([omega_meas_rad_s, p_meas_pa / SERVO_SCALE[1]])
        f = self.filter
        if self.method == "ekf":
            f.update(z.reshape(-1, 1), HJacobian=_servo_hjac, Hx=_servo_hx_col)
        else:
            f.update(z)
        f.P = 0.5 * (f.P + f.P.T)
        y = np.ravel(f.y)
        return float(y @ np.linalg.solve(f.S, y))

    @property
    def state(self) -> np.ndarray:
        """Posterior state, scaled units (rad/s, MPa, mm^2, N m)."""
        return np.ravel(self.filter.x).copy()

    @property
    def covariance(self) -> np.ndarray:
        """Posterior covariance, 4 x 4, scaled units."""
        return np.array(self.filter.P, dtype=float)


def _servo_hx(x: np.ndarray) -> np.ndarray:
    return np.array([x[0], x[1]])


def _servo_hx_col(x: np.ndarray) -> np.ndarray:
    return x[:2].reshape(-1, 1)


def _servo_hjac(x: np.ndarray) -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def _robust_cholesky(p: np.ndarray) -> np.ndarray:
    """Upper Cholesky factor (filterpy's convention); adds jitter if P lost definiteness."""
    p = 0.5 * (p + p.T)
    try:
        return scipy.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        jitter = 1e-12 * max(float(np.max(np.abs(np.diag(p)))), 1e-12)
        w, v = np.linalg.eigh(p)
        p = (v * np.maximum(w, jitter)) @ v.T
        return scipy.linalg.cholesky(0.5 * (p + p.T))


def _van_loan_q(fc: np.ndarray, qc: np.ndarray, h: float) -> np.ndarray:
    """Discrete process noise integral_0^h e^(Fc s) Qc e^(Fc' s) ds (Van Loan, 1978)."""
    n = fc.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -fc
    m[:n, n:] = qc
    m[n:, n:] = fc.T
    em = scipy.linalg.expm(m * h)
    phi = em[n:, n:].T
    q = phi @ em[:n, n:]
    return 0.5 * (q + q.T)


@njit(cache=True)
def _step_map(x, u, ts, n_sub, c, out):  # pragma: no cover - compiled
    """Scaled state after len(u) samples of ``ts``, u[i] held over sample i.

    Each sample is integrated by ``n_sub`` RK4 steps of ``ts / n_sub``.
    """
    w, p, a, tl = x[0], x[1] * 1e6, x[2] * 1e-6, x[3]
    h = ts / n_sub
    k1 = np.empty(3)
    k2 = np.empty(3)
    k3 = np.empty(3)
    k4 = np.empty(3)
    for i in range(u.shape[0]):
        ui = u[i]
        for _ in range(n_sub):
            _rhs(w, p, a, ui, tl, c, k1)
            _rhs(w + 0.5 * h * k1[0], p + 0.5 * h * k1[1], a + 0.5 * h * k1[2], ui, tl, c, k2)
            _rhs(w + 0.5 * h * k2[0], p + 0.5 * h * k2[1], a + 0.5 * h * k2[2], ui, tl, c, k3)
            _rhs(w + h * k3[0], p + h * k3[1], a + h * k3[2], ui, tl, c, k4)
            w += h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
            p += h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            a += h / 6.0 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
    out[0] = w
    out[1] = p * 1e-6
    out[2] = a * 1e6
    out[3] = tl


@njit(cache=True)
def _step_map_jacobian(x, u, ts, n_sub, c, dx, out, jac, work):  # pragma: no cover - compiled
    """`_step_map` into ``out`` and its Jacobian by central differences into ``jac``."""
    _step_map(x, u, ts, n_sub, c, out)
    xp = x.copy()
    for j in range(4):
        xp[j] = x[j] + dx[j]
        _step_map(xp, u, ts, n_sub, c, work[2 * j])
        xp[j] = x[j] - dx[j]
        _step_map(xp, u, ts, n_sub, c, work[2 * j + 1])
        xp[j] = x[j]
        for i in range(4):
            jac[i, j] = (work[2 * j, i] - work[2 * j + 1, i]) / (2.0 * dx[j])


# ---------------------------------------------------------------------------
# Estimates


@dataclass(eq=False)
class TorqueEstimate(ChannelAccess):
    """An estimator's output on a run: channels at the filter rate.

    Attributes
    ----------
    channels : dict of str to ndarray
        ``t_s`` (s), ``torque_hat_nm`` and ``torque_std_nm`` (N m), ``omega_hat_rad_s``;
        EKF/UKF also ``p_load_hat_pa`` and ``valve_area_hat_m2``; ``nis`` (normalized
        innovation squared, NaN at the first sample). ``est["torque_hat_nm"]``.
    estimator : str
        ``"kf"``, ``"ekf"``, ``"ukf"``, or the in-loop estimate of the controller
        (``"adaptive-law"``, ``"kf-dsc-loop"``).
    rate_hz : float
        Filter rate.
    sample_index : ndarray of int
        Index of each estimate's sample in the run's channels.
    state_names : tuple of str
        Run channel names of the filter's states (the truth they are scored on).
    state_scale : ndarray
        SI value of one filter unit of each state.
    states, covariances : ndarray or None
        Posterior states (n, dim) and covariances (n, dim, dim) in filter units.
    noise : FilterNoiseModel or None
        The resolved noise model the filter used.
    run_name : str
        ``"SCENARIO/CONTROLLER"`` of the run it was computed from.
    """

    channels: dict[str, np.ndarray]
    estimator: str
    rate_hz: float
    sample_index: np.ndarray
    state_names: tuple[str, ...] = ()
    state_scale: np.ndarray = field(default_factory=lambda: np.ones(0))
    states: np.ndarray | None = None
    covariances: np.ndarray | None = None
    noise: FilterNoiseModel | None = None
    run_name: str = ""



def _check_run(run: Run, names: tuple[str, ...]) -> None:
    require_type("run", run, Run, error=EstimationInputError, hint=" (from simulate or load_run)")
    missing = [n for n in names if n not in run]
    if missing:
        raise EstimationInputError(
            f"run {run.name} lacks channel(s) {', '.join(missing)}; an estimator needs "
            f"{', '.join(names)}"
        )
    n = len(run["t_s"])
    for name in names:
        v = np.asarray(run[name])
        if v.shape != (n,):
            raise EstimationInputError(
                f"run {run.name}: channel {name} has shape {v.shape}; allowed: ({n},) like t_s"
            )
        bad = np.nonzero(~np.isfinite(v))[0]
        if bad.size:
            t = run["t_s"][bad[0]] if np.isfinite(run["t_s"][bad[0]]) else math.nan
            raise EstimationInputError(
                f"run {run.name}: channel {name} holds {bad.size} NaN/inf value(s), the first "
                f"at sample {bad[0]} (t = {t:.6g} s); allowed: finite values"
            )
    if n < 3:
        raise EstimationInputError(
            f"run {run.name} has {n} sample(s); allowed: at least 3 to estimate from"
        )


def _sample_time(run: Run) -> float:
    t = np.asarray(run["t_s"], dtype=float)
    dt = np.diff(t)
    ts = float(np.median(dt))
    if not (ts > 0.0) or np.max(np.abs(dt - ts)) > 1e-6 * ts + 1e-12:
        raise EstimationInputError(
            f"run {run.name}: t_s is not uniformly sampled (steps from {dt.min():.6g} to "
            f"{dt.max():.6g} s); allowed: a constant sample time"
        )
    return ts


def _model_of(run: Run, model: PlantParams | None) -> PlantParams:
    if model is not None:
        return model
    ctrl_model = getattr(run.config.controller, "model", None)
    return ctrl_model if ctrl_model is not None else run.config.params


def estimate_torque(
    run: Run,
    filter: str = "kf",
    *,
    rate_hz: float | None = None,
    noise: FilterNoiseModel | None = None,
    model: PlantParams | None = None,
    pressure_input: str = "trapezoid",
) -> TorqueEstimate:
    """Estimate the load torque of a run from its measurements.

    Parameters
    ----------
    run : Run
        A simulated or loaded run; uses ``t_s``, ``omega_meas_rad_s``,
        ``p_load_meas_pa`` and (EKF/UKF) ``u_v`` only.
    filter : {"kf", "ekf", "ukf"}
        The reduced linear KF, or the EKF / UKF on the full servo model (see the
        module docstring).
    rate_hz : float, optional
        Filter rate (Hz), at most the run's; rounded to a whole number of run samples
        per step. Default: the run's rate (KF), 2 kHz (EKF), 1 kHz (UKF), or the run's
        rate if lower.
    noise : FilterNoiseModel, optional
        Noise levels; sensor standard deviations left None come from the run's
        scenario.
    model : PlantParams, optional
        The plant the filter believes in; default the controller's design model if it
        has one, else the run's plant.
    pressure_input : {"trapezoid", "hold"}
        KF only: the pressure input over a step is the trapezoidal mean of the
        measured pressures from the step's start to its end (the pressure taken as
        piecewise linear: error O(h^2)), or the mean of those before its end (held:
        O(h), a lag of half a sample).

    Returns
    -------
    TorqueEstimate
        Channels ``t_s``, ``torque_hat_nm``, ``torque_std_nm`` and the state estimates.

    Raises
    ------
    EstimationInputError
        If a needed channel is missing or holds NaN/inf, or t_s is not uniform.
    ParameterError
        If ``filter`` or ``rate_hz`` is not allowed.
    """
    if filter not in FILTERS:
        raise ParameterError(f"filter = {filter!r}; allowed: {', '.join(FILTERS)}")
    if pressure_input not in ("trapezoid", "hold"):
        raise ParameterError(f"pressure_input = {pressure_input!r}; allowed: trapezoid, hold")
    needed = MEASURED_CHANNELS[:3] if filter == "kf" else MEASURED_CHANNELS
    _check_run(run, needed)
    ts = _sample_time(run)
    fs = 1.0 / ts
    if rate_hz is None:
        default = DEFAULT_RATE_HZ[filter]
        rate = fs if default is None else min(default, fs)
    else:
        rate = rate_hz
    check_range("estimator", "rate_hz", rate, 0.0, fs * (1.0 + 1e-9))
    d = max(1, round(fs / float(rate)))
    noise = (noise or FilterNoiseModel()).resolved(run)
    plant = _model_of(run, model)
    t = np.asarray(run["t_s"], dtype=float)
    wm = np.asarray(run["omega_meas_rad_s"], dtype=float)
    pm = np.asarray(run["p_load_meas_pa"], dtype=float)
    idx = np.arange(0, len(t), d)
    m = len(idx)
    if filter == "kf":
        dim, names, scale = 2, REDUCED_STATES, np.ones(2)
    else:
        dim, names, scale = 4, SERVO_STATES, SERVO_SCALE.copy()
    states = np.empty((m, dim))
    covs = np.empty((m, dim, dim))
    nis = np.full(m, np.nan)
    if filter == "kf":
        kf = TorqueKalmanFilter(plant, noise, d * ts, d, wm[0])
        pbar = _step_mean_pressure(pm, idx, trapezoid=pressure_input == "trapezoid")
        states[0], covs[0] = kf.state, kf.covariance
        for j in range(1, m):
            k0, k1 = idx[j - 1], idx[j]
            kf.predict(float(pbar[j - 1]))
            nis[j] = kf.update(float(wm[k1]))
            states[j], covs[j] = kf.state, kf.covariance
    else:
        u = np.ascontiguousarray(run["u_v"], dtype=float)
        sf = ServoKalmanFilter(plant, noise, ts, d, filter, (float(wm[0]), float(pm[0])))
        states[0], covs[0] = sf.state, sf.covariance
        for j in range(1, m):
            k0, k1 = idx[j - 1], idx[j]
            sf.predict(u[k0:k1])
            nis[j] = sf.update(float(wm[k1]), float(pm[k1]))
            states[j], covs[j] = sf.state, sf.covariance
    it = names.index("torque_nm")
    channels = {
        "t_s": t[idx].copy(),
        "torque_hat_nm": states[:, it].copy(),
        "torque_std_nm": np.sqrt(np.maximum(covs[:, it, it], 0.0)),
    }
    for i, name in enumerate(names):
        if name in ESTIMATE_CHANNEL:
            channels[ESTIMATE_CHANNEL[name]] = states[:, i] * scale[i]
    channels["nis"] = nis
    return TorqueEstimate(
        channels=channels, estimator=filter, rate_hz=fs / d, sample_index=idx,
        state_names=names, state_scale=scale, states=states, covariances=covs,
        noise=noise, run_name=run.name,
    )


def _step_mean_pressure(pm: np.ndarray, idx: np.ndarray, *, trapezoid: bool) -> np.ndarray:
    """Mean measured pressure over each filter step [idx[j], idx[j+1]] (Pa)."""
    c = np.concatenate([[0.0], np.cumsum(pm)])
    k0, k1 = idx[:-1], idx[1:]
    d = (k1 - k0).astype(float)
    held = (c[k1] - c[k0]) / d  # samples k0 .. k1-1
    if not trapezoid:
        return held
    return held + (pm[k1] - pm[k0]) / (2.0 * d)  # ends weighted 1/2


IN_LOOP_ESTIMATORS = {"adaptive-dsc": "adaptive-law", "kf-dsc": "kf-dsc-loop"}
"""Controllers whose ``torque_hat_nm`` is an estimate, and the estimator name it gets."""


def controller_estimate(run: Run) -> TorqueEstimate | None:
    """The controller's own torque estimate as a `TorqueEstimate`, or None.

    ``adaptive-dsc`` (the adaptive law 40, no standard deviation: NaN) and ``kf-dsc``
    (its in-loop Kalman filter, with ``torque_hat_std_nm``). PID and plain DSC hold no
    estimate (NaN, or the fixed nominal torque) and give None.
    """
    name = IN_LOOP_ESTIMATORS.get(run.config.controller.name)
    if name is None or "torque_hat_nm" not in run:
        return None
    t = np.asarray(run["t_s"], dtype=float)
    that = np.asarray(run["torque_hat_nm"], dtype=float)
    std = (np.asarray(run["torque_hat_std_nm"], dtype=float) if "torque_hat_std_nm" in run
           else np.full(len(t), np.nan))
    has_std = bool(np.all(np.isfinite(std)))
    return TorqueEstimate(
        channels={"t_s": t.copy(), "torque_hat_nm": that.copy(), "torque_std_nm": std.copy()},
        estimator=name, rate_hz=1.0 / _sample_time(run), sample_index=np.arange(len(t)),
        state_names=("torque_nm",) if has_std else (), state_scale=np.ones(1),
        states=that[:, None].copy() if has_std else None,
        covariances=(std**2)[:, None, None].copy() if has_std else None,
        run_name=run.name,
    )


# ---------------------------------------------------------------------------
# Consistency


@dataclass(frozen=True)
class NeesSummary:
    """Time-mean NEES over a window, against its 95 % chi-square interval.

    Attributes
    ----------
    states : tuple of str
        The states in the error vector (run channel names).
    dof : int
        Their number: the expected NEES of an honest filter.
    window : str
        ``"all"`` (whole run) or ``"steady"`` (outside the transient after changes).
    samples : int
        Estimates in the window.
    effective_samples : float
        samples / integrated autocorrelation time of the NEES sequence.
    mean : float
        Time mean of the NEES.
    lower_95, upper_95 : float
        Two-sided 95 % interval of that mean for an honest filter,
        chi2.ppf(0.025 / 0.975, N_eff dof) / N_eff.
    fraction_below_95 : float
        Fraction of samples whose NEES is below chi2.ppf(0.95, dof) (0.95 if honest).
    """

    states: tuple[str, ...]
    dof: int
    window: str
    samples: int
    effective_samples: float
    mean: float
    lower_95: float
    upper_95: float
    fraction_below_95: float

    @property
    def consistent(self) -> bool:
        """Whether the mean lies inside its 95 % interval."""
        return bool(self.lower_95 <= self.mean <= self.upper_95)

    @property
    def verdict(self) -> str:
        """``"honest"``, ``"overconfident"`` (mean above) or ``"pessimistic"`` (below)."""
        if self.mean > self.upper_95:
            return "overconfident"
        if self.mean < self.lower_95:
            return "pessimistic"
        return "honest"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        d = _clean(asdict(self))
        d["verdict"] = self.verdict
        return d


def _integrated_autocorrelation(x: np.ndarray) -> float:
    """1 + 2 sum of the autocorrelation up to its first non-positive lag (>= 1)."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = len(x)
    var = float(np.dot(x, x))
    if n < 4 or var <= 0.0:
        return 1.0
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    acf = np.fft.irfft(f * np.conj(f), nfft)[:n] / var
    neg = np.nonzero(acf[1:] <= 0.0)[0]
    stop = int(neg[0]) + 1 if neg.size else n
    return max(1.0, 1.0 + 2.0 * float(np.sum(acf[1:stop])))


def _nees_window(nees: np.ndarray, states: tuple[str, ...], window: str) -> NeesSummary | None:
    nees = nees[np.isfinite(nees)]
    if nees.size < 2:
        return None
    dof = len(states)
    tau = _integrated_autocorrelation(nees)
    neff = nees.size / tau
    return NeesSummary(
        states=states, dof=dof, window=window, samples=int(nees.size),
        effective_samples=float(neff), mean=float(np.mean(nees)),
        lower_95=float(chi2.ppf(0.025, neff * dof) / neff),
        upper_95=float(chi2.ppf(0.975, neff * dof) / neff),
        fraction_below_95=float(np.mean(nees <= chi2.ppf(0.95, dof))),
    )


def _change_times(run: Run) -> list[float]:
    sc = run.config.scenario
    return sorted({float(s[0]) for s in sc.reference_steps} | {float(s[0]) for s in sc.torque_steps})


def nees_sequence(run: Run, est: TorqueEstimate, states: tuple[str, ...]) -> np.ndarray:
    """Per-sample NEES of ``states`` (a subset of ``est.state_names``) against the run's truth."""
    if est.states is None or est.covariances is None:
        return np.full(len(est), np.nan)
    missing = [s for s in states if s not in run]
    if missing:
        raise EstimationInputError(
            f"run {run.name} lacks the truth channel(s) {', '.join(missing)} to score against"
        )
    sel = [est.state_names.index(s) for s in states]
    truth = np.column_stack([np.asarray(run[s], dtype=float)[est.sample_index] / est.state_scale[i]
                             for s, i in zip(states, sel, strict=True)])
    err = est.states[:, sel] - truth
    cov = est.covariances[:, sel][:, :, sel]
    out = np.full(len(err), np.nan)
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    if np.any(ok):
        sol = np.linalg.solve(cov[ok], err[ok][:, :, None])[:, :, 0]
        out[ok] = np.sum(err[ok] * sol, axis=1)
    return out


def nees_summary(
    run: Run, est: TorqueEstimate, *, transient_s: float = 0.3
) -> dict[str, NeesSummary]:
    """NEES of the torque and of the full state, over the run and outside transients.

    Parameters
    ----------
    run : Run
        The run the estimate came from (its truth channels).
    est : TorqueEstimate
        An estimate with states and covariances.
    transient_s : float
        Window after t = 0 and after each reference or torque change left out of the
        ``"steady"`` means (s).

    Returns
    -------
    dict
        Keys ``torque``, ``torque_steady``, ``state``, ``state_steady`` (only those
        that apply: an estimate without covariance gives an empty dict; the adaptive
        law has none).
    """
    out: dict[str, NeesSummary] = {}
    if est.states is None or "torque_nm" not in est.state_names:
        return out
    t = est["t_s"]
    steady = np.ones(len(t), dtype=bool)
    for tc in _change_times(run):
        steady &= ~((t >= tc - 1e-12) & (t < tc + transient_s))
    groups = {"torque": ("torque_nm",)}
    if len(est.state_names) > 1:
        groups["state"] = est.state_names
    for key, states in groups.items():
        seq = nees_sequence(run, est, states)
        for suffix, mask, window in (("", np.ones(len(t), dtype=bool), "all"),
                                     ("_steady", steady, "steady")):
            s = _nees_window(seq[mask], states, window)
            if s is not None:
                out[key + suffix] = s
    return out


# ---------------------------------------------------------------------------
# Comparison


@dataclass(frozen=True)
class SegmentEstimateMetrics:
    """Scores of one estimator on one segment (N m, s); definitions in the module docstring."""

    estimator: str
    start_s: float
    end_s: float
    kind: str
    torque_nm: float
    rmse_nm: float
    bias_nm: float
    peak_error_nm: float
    settle_time_s: float
    steady_std_nm: float


@dataclass(frozen=True)
class EstimatorReport:
    """One estimator on one run: its segments and its consistency."""

    estimator: str
    rate_hz: float
    segments: list[SegmentEstimateMetrics]
    nees: dict[str, NeesSummary]
    nis_mean: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        return {
            "estimator": self.estimator,
            "rate_hz": self.rate_hz,
            "segments": [_clean(asdict(s)) for s in self.segments],
            "nees": {k: v.to_dict() for k, v in self.nees.items()},
            "nis_mean": _clean(self.nis_mean),
        }


@dataclass(frozen=True)
class EstimationComparison:
    """Every estimator scored on one run, side by side."""

    run_name: str
    estimators: list[EstimatorReport]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        return {"run": self.run_name, "estimators": [e.to_dict() for e in self.estimators]}

    def report(self, estimator: str) -> EstimatorReport:
        """The report of one estimator by name."""
        for e in self.estimators:
            if e.estimator == estimator:
                return e
        raise KeyError(
            f"no estimator {estimator!r}; allowed: {', '.join(e.estimator for e in self.estimators)}"
        )


def _clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _segment_bounds(run: Run, t: np.ndarray) -> list[tuple[float, float, str]]:
    """(start, end, kind) of each segment, as `ehvs_analysis.metrics` cuts them."""
    sc = run.config.scenario
    ref_times = {float(s[0]) for s in sc.reference_steps}
    starts = [s for s in _change_times(run) if s <= t[-1]]
    ts = float(t[1] - t[0]) if len(t) > 1 else 0.0
    ends = [*starts[1:], float(t[-1]) + ts]
    return [(a, b, "reference" if a in ref_times else "torque") for a, b in
            zip(starts, ends, strict=True)]


def _score_segment(est_name: str, t: np.ndarray, that: np.ndarray, truth: np.ndarray,
                   start: float, end: float, kind: str) -> SegmentEstimateMetrics | None:
    sel = np.nonzero((t >= start - 1e-12) & (t < end - 1e-12))[0]
    if sel.size < 2:
        return None
    tt, e, tq = t[sel], that[sel] - truth[sel], truth[sel]
    ok = np.isfinite(e)
    nan = math.nan
    if not np.any(ok):
        return SegmentEstimateMetrics(est_name, start, end, kind, float(tq[0]), nan, nan, nan, nan,
                                      nan)
    tail = max(2, math.ceil(STEADY_FRACTION * sel.size))
    band = SETTLE_BAND * np.abs(tq)
    outside = np.nonzero(~(np.abs(e) <= band))[0]
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == sel.size - 1:
        settle = nan
    else:
        settle = float(tt[outside[-1] + 1] - start)
    return SegmentEstimateMetrics(
        estimator=est_name, start_s=float(start), end_s=float(end), kind=kind,
        torque_nm=float(tq[-1]),
        rmse_nm=float(np.sqrt(np.nanmean(e**2))),
        bias_nm=float(np.nanmean(e[-tail:])),
        peak_error_nm=float(np.nanmax(np.abs(e))),
        settle_time_s=settle,
        steady_std_nm=float(np.nanstd(that[sel][-tail:])),
    )


def compare_estimates(
    run: Run,
    estimates: Mapping[str, TorqueEstimate] | None = None,
    *,
    include_controller: bool = True,
    transient_s: float = 0.3,
) -> EstimationComparison:
    """Score estimators against the run's true torque, per segment, side by side.

    Parameters
    ----------
    run : Run
        The run (truth: ``torque_nm``; NEES also ``omega_rad_s``, ``p_load_pa``,
        ``valve_area_m2``).
    estimates : mapping of name to TorqueEstimate, optional
        Default: the KF and the EKF with default settings.
    include_controller : bool
        Also score the controller's own estimate (adaptive law, kf-dsc's filter).
    transient_s : float
        Passed to `nees_summary`.

    Returns
    -------
    EstimationComparison
    """
    _check_run(run, ("t_s", "torque_nm"))
    if estimates is None:
        estimates = {f: estimate_torque(run, f) for f in ("kf", "ekf")}
    items = dict(estimates)
    if include_controller:
        own = controller_estimate(run)
        if own is not None:
            items[own.estimator] = own
    truth_all = np.asarray(run["torque_nm"], dtype=float)
    reports = []
    for name, est in items.items():
        t = est["t_s"]
        truth = truth_all[est.sample_index]
        segs = [s for s in (_score_segment(name, t, est["torque_hat_nm"], truth, a, b, k)
                            for a, b, k in _segment_bounds(run, np.asarray(run["t_s"])))
                if s is not None]
        nis = est["nis"] if "nis" in est else np.full(1, np.nan)
        nis_mean = float(np.nanmean(nis)) if np.any(np.isfinite(nis)) else math.nan
        reports.append(EstimatorReport(
            estimator=name, rate_hz=float(est.rate_hz), segments=segs,
            nees=nees_summary(run, est, transient_s=transient_s), nis_mean=nis_mean,
        ))
    return EstimationComparison(run_name=run.name, estimators=reports)


def _fmt(v: float, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_comparison_table(comparison: EstimationComparison) -> str:
    """Fixed-width text: per segment, each estimator's scores; then NEES per estimator."""
    head = (f"{'segment':>13} {'true T':>7} {'estimator':<13}{'RMSE':>8}{'bias':>9}{'peak':>8}"
            f"{'settle s':>9}{'ss std':>9}")
    lines = [f"torque estimates of {comparison.run_name} (N m; settle = within 5 % of the truth)",
             head, "-" * len(head)]
    starts = sorted({s.start_s for e in comparison.estimators for s in e.segments})
    for start in starts:
        for e in comparison.estimators:
            for s in e.segments:
                if s.start_s != start:
                    continue
                lines.append(
                    f"{s.start_s:>6.3f}-{s.end_s:<6.3f} {s.torque_nm:>7.3f} {e.estimator:<13}"
                    f"{_fmt(s.rmse_nm, '8.4f'):>8}{_fmt(s.bias_nm, '+9.4f'):>9}"
                    f"{_fmt(s.peak_error_nm, '8.3f'):>8}{_fmt(s.settle_time_s, '9.4f'):>9}"
                    f"{_fmt(s.steady_std_nm, '9.5f'):>9}"
                )
    lines.append("")
    head2 = (f"{'estimator':<13}{'rate Hz':>8} {'NEES of':<8}{'window':<8}{'mean':>10}"
             f"{'95 % interval':>20}{'<chi2_95':>9}  verdict")
    lines += [head2, "-" * len(head2)]
    for e in comparison.estimators:
        if not e.nees:
            lines.append(f"{e.estimator:<13}{e.rate_hz:>8.0f} (no covariance: no NEES)")
        for key, s in e.nees.items():
            what = "torque" if key.startswith("torque") else f"{s.dof} st."
            lines.append(
                f"{e.estimator:<13}{e.rate_hz:>8.0f} {what:<8}{s.window:<8}{s.mean:>10.3g}"
                f"{f'[{s.lower_95:.3g}, {s.upper_95:.3g}]':>20}{s.fraction_below_95:>9.3f}"
                f"  {s.verdict}"
            )
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Estimates files

ESTIMATES_TOPIC_PREFIX = "/estimates/"
"""Topic of each estimator in an estimates file: ``/estimates/kf``, ``/estimates/ekf``, ..."""

ESTIMATES_MESSAGE = "TorqueEstimate"
ESTIMATES_FIELDS = ("torque_hat_nm", "torque_std_nm", "run_sample_index")
ESTIMATES_METADATA_NAME = "ehvs.estimates"
ESTIMATES_ATTACHMENT_NAME = "estimates.json"


def estimates_path(run_file: str | os.PathLike[str]) -> Path:
    """The estimates file beside a run file: ``DIR/NAME.mcap`` -> ``DIR/NAME.estimates.mcap``."""
    p = Path(run_file)
    return p.with_name(f"{p.stem}.estimates.mcap" if p.suffix == ".mcap" else f"{p.name}.estimates.mcap")


def write_estimates(estimates: Mapping[str, TorqueEstimate], path: str | os.PathLike[str], *,
                    source: str = "", source_sha256: str = "") -> Path:
    """Write estimate traces to an MCAP file of protobuf messages, atomically.

    One topic per estimator, ``/estimates/NAME``, message ``ehvs.TorqueEstimate``
    with fields ``t_s`` (s), ``torque_hat_nm``, ``torque_std_nm`` (N m) and
    ``run_sample_index`` (the sample of the run it belongs to); ``log_time`` is the
    simulation time in ns, as in the run file, so a replay can overlay the two. A
    metadata record ``ehvs.estimates`` names the source run and each estimator's
    rate; the attachment ``estimates.json`` holds each estimator's noise model.

    Parameters
    ----------
    estimates : mapping of name to TorqueEstimate
        Names become topic suffixes (identifier characters and ``-``).
    path : path-like
        Output file (see `estimates_path`).
    source : str
        The run file the estimates came from (recorded in the metadata).
    source_sha256 : str
        That run's ``data_hash()``, so a replay can tell estimates of another
        version of the run (rewritten since) from its own.

    Returns
    -------
    Path
    """
    from .runfile import ProtobufMcapWriter

    path = Path(path)
    meta = {"format": "ehvs-estimates/1", "source": str(source),
            "source_sha256": str(source_sha256)}
    config = {}
    for name, est in estimates.items():
        meta[f"run.{name}"] = est.run_name
        meta[f"rate_hz.{name}"] = repr(float(est.rate_hz))
        meta[f"estimator.{name}"] = est.estimator
        config[name] = {"estimator": est.estimator, "rate_hz": float(est.rate_hz),
                        "run": est.run_name,
                        "noise": est.noise.to_dict() if est.noise is not None else None}
    try:
        with ProtobufMcapWriter(path, package="ehvs") as w:
            w.add_metadata(ESTIMATES_METADATA_NAME, meta)
            w.add_attachment(ESTIMATES_ATTACHMENT_NAME,
                             json.dumps(config, sort_keys=True).encode(), "application/json")
            w.add_message_type(ESTIMATES_MESSAGE, ESTIMATES_FIELDS)
            for name in estimates:
                w.add_topic(ESTIMATES_TOPIC_PREFIX + name, ESTIMATES_MESSAGE)
            for name, est in estimates.items():
                w.write_samples(est["t_s"], {ESTIMATES_TOPIC_PREFIX + name: {
                    "torque_hat_nm": est["torque_hat_nm"], "torque_std_nm": est["torque_std_nm"],
                    "run_sample_index": est.sample_index.astype(float)}})
    except OSError as exc:
        raise RunFileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def load_estimates(path: str | os.PathLike[str]) -> dict[str, TorqueEstimate]:
    """Read an estimates file written by `write_estimates`.

    Returns
    -------
    dict of str to TorqueEstimate
        Per estimator: channels ``t_s``, ``torque_hat_nm``, ``torque_std_nm``; the
        torque's mean and variance as ``states``/``covariances`` (so the torque NEES
        can be computed again; the other states are not stored).

    Raises
    ------
    RunFileError
        Not an MCAP file, truncated, or without ``/estimates/*`` topics.
    """
    from .runfile import read_protobuf_mcap

    contents = read_protobuf_mcap(path)
    meta = contents.metadata.get(ESTIMATES_METADATA_NAME, {})
    config = json.loads(contents.attachments.get(ESTIMATES_ATTACHMENT_NAME, b"{}") or b"{}")
    out: dict[str, TorqueEstimate] = {}
    for topic, fields in contents.topics.items():
        if not topic.startswith(ESTIMATES_TOPIC_PREFIX):
            continue
        name = topic.removeprefix(ESTIMATES_TOPIC_PREFIX)
        lacking = [f for f in ("t_s", *ESTIMATES_FIELDS) if f not in fields]
        if lacking:
            raise RunFileError(f"{path}: topic {topic} lacks fields {', '.join(lacking)}; "
                               "not an ehvs estimates file")
        that = np.ascontiguousarray(fields["torque_hat_nm"])
        std = np.ascontiguousarray(fields["torque_std_nm"])
        cfg = config.get(name, {})
        noise = FilterNoiseModel(**cfg["noise"]) if cfg.get("noise") else None
        out[name] = TorqueEstimate(
            channels={"t_s": np.ascontiguousarray(fields["t_s"]), "torque_hat_nm": that,
                      "torque_std_nm": std},
            estimator=meta.get(f"estimator.{name}", name),
            rate_hz=float(meta.get(f"rate_hz.{name}", "nan")),
            sample_index=np.rint(fields["run_sample_index"]).astype(np.int64),
            state_names=("torque_nm",), state_scale=np.ones(1),
            states=that[:, None].copy(), covariances=(std**2)[:, None, None].copy(),
            noise=noise, run_name=meta.get(f"run.{name}", ""),
        )
    if not out:
        found = ", ".join(contents.topics) or "none"
        raise RunFileError(f"{path}: no {ESTIMATES_TOPIC_PREFIX}* topics (found: {found}); "
                           "not an ehvs estimates file")
    return out
