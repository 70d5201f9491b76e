"""Kalman filters for the load torque (filterpy): the reduced linear KF and the full-model EKF/UKF.

See the package docstring (`ehvs_analysis.estimation`) for the models and the noise.
These classes build each filter's matrices and step it through filterpy; `estimate_torque`
takes the matrices into the compiled loops of `ehvs_analysis._filter_kernels`, and
`reference_estimate` steps these filters, the reference those loops are tested against.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg
from filterpy.common import van_loan_discretization
from filterpy.kalman import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
)

from .._kernels import step_map, step_map_jacobian
from ..errors import (
    ParameterError,
)
from ..model.params import PlantParams, plant_coefficients
from .noise import RK4_MAX_STEP_S, SERVO_SCALE, FilterNoiseModel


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
        self.fd_step = np.array([1e-4, 1e-5, 1e-5, 1e-4])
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
        step_map(np.ascontiguousarray(x, dtype=float), self._u, self.sample_time_s, self.n_sub,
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
        step_map_jacobian(x, self._u, self.sample_time_s, self.n_sub, self.c, self.fd_step,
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
    """Discrete process noise integral_0^h e^(Fc s) Qc e^(Fc' s) ds (Van Loan, 1978), from
    filterpy's `van_loan_discretization` (diagonal Qc, so G = sqrt(Qc)), symmetrized."""
    _, q = van_loan_discretization(fc, np.sqrt(qc), h)
    return 0.5 * (q + q.T)
