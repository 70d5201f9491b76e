"""Load-torque estimation from a run's measurements: Kalman filters against the adaptive law.

Two estimators, both fed only what the controller saw: the measured speed ``omega_meas_rad_s``, the measured load pressure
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
    the variance that the sum of many steps' inputs really has. filterpy's
    ``KalmanFilter`` step. Runs at the run's rate by default (10 kHz).

``"ekf"`` / ``"ukf"`` - `ServoKalmanFilter`, nonlinear, on the full servo model
    States (omega, p_L, A_sv, T_L) in scaled units (rad/s, MPa, mm^2, N m), so the
    covariance is well conditioned (in SI the scales differ by 1e13). The process
    model is the plant's compiled right-hand side (eqs 5-7 with the orifice law; the
    copy in `ehvs_analysis._filter_kernels` is tested equal to `_kernels.rhs_tuple`),
    integrated by RK4 (steps <= 100 us) over every
    controller sample of the filter step with that sample's held voltage, so the
    input is exact. The torque is a random walk. Measurements: omega and p_L. The
    EKF linearizes the
    step map by central differences in the scaled units (the same equations, no
    second Jacobian to keep in sync); the UKF (Merwe scaled sigma points, alpha = 1,
    beta = 2, kappa = 0) propagates each sigma point through the same map.
    filterpy's ``ExtendedKalmanFilter`` / ``UnscentedKalmanFilter`` steps. Default
    rate 2 kHz (EKF) and 1 kHz (UKF): the measurements in between are not used.

How they run: `estimate_torque` runs each filter as one compiled (numba) loop over the
whole run (`ehvs_analysis._filter_kernels`; for a 2 s run about 20 ms of CPU for
the KF, most of it the discretization's matrix exponentials, 14 ms for the EKF and
14 ms for the UKF, 70-160 times faster than filterpy's Python step per sample:
``benchmarks/bench_filters.py``). The filter classes build the
matrices (discretization, Q_c, R, prior, sigma-point weights) for both and drive
filterpy (>= 2.0) one step at a time in `reference_estimate`, the reference the
compiled loops are tested against (states, covariances and NIS within 1e-9 of each
channel's largest magnitude on the paper's scenarios with noise) and timed against.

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
Segments as in `ehvs_analysis.analysis.metrics`: each reference or torque change opens one.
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

import importlib
from typing import TYPE_CHECKING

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

_HOME = {
    "FILTERS": "noise", "EstimationInputError": "noise", "FilterNoiseModel": "noise",
    "TorqueKalmanFilter": "filters", "ServoKalmanFilter": "filters",
    "TorqueEstimate": "files", "estimates_path": "files", "write_estimates": "files",
    "load_estimates": "files",
    "estimate_torque": "estimate", "controller_estimate": "estimate",
    "NeesSummary": "consistency", "nees_sequence": "consistency", "nees_summary": "consistency",
    "EstimationComparison": "compare", "EstimatorReport": "compare",
    "SegmentEstimateMetrics": "compare", "compare_estimates": "compare",
    "format_comparison_table": "compare",
}
"""Where each public name lives: imported on first use, so that reading an estimates file
(`files`) does not import filterpy."""

if TYPE_CHECKING:
    from .compare import (
        EstimationComparison,
        EstimatorReport,
        SegmentEstimateMetrics,
        compare_estimates,
        format_comparison_table,
    )
    from .consistency import NeesSummary, nees_sequence, nees_summary
    from .estimate import controller_estimate, estimate_torque
    from .files import TorqueEstimate, estimates_path, load_estimates, write_estimates
    from .filters import ServoKalmanFilter, TorqueKalmanFilter
    from .noise import FILTERS, EstimationInputError, FilterNoiseModel


def __getattr__(name: str):  # PEP 562
    if name in _HOME:
        return getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
