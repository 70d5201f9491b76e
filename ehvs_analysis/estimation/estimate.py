"""`estimate_torque`: run a filter over a run's measurements; the in-loop estimates of a run.

The filters run as compiled loops over the whole run (`ehvs_analysis._filter_kernels`);
`reference_estimate` runs the same filters through filterpy's Python step per sample,
the reference the compiled loops are tested and timed against.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import numpy as np

from .._filter_kernels import ekf_run, kf_run, ukf_run
from ..errors import (
    ParameterError,
    require_type,
)
from ..model.params import PlantParams, check_range
from ..run import Run
from .files import TorqueEstimate
from .filters import ServoKalmanFilter, TorqueKalmanFilter
from .noise import (
    DEFAULT_RATE_HZ,
    ESTIMATE_CHANNEL,
    FILTERS,
    MEASURED_CHANNELS,
    REDUCED_STATES,
    SERVO_SCALE,
    SERVO_STATES,
    EstimationInputError,
    FilterNoiseModel,
)


def check_run(run: Run, names: tuple[str, ...]) -> None:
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


def _rate(hz: float) -> float:
    """A rate from a sample time, to 10 significant digits: 1 / 1e-4 s measured from the
    run's time stamps is 10000.0000000011 Hz; the rate is 10000 Hz."""
    return float(f"{hz:.10g}")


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
    return _estimate(run, filter, rate_hz, noise, model, pressure_input, compiled=True)


def reference_estimate(run: Run, filter: str = "kf", **options: Any) -> TorqueEstimate:
    """`estimate_torque` with filterpy's Python step per sample instead of the compiled loop.

    The same filters (`TorqueKalmanFilter`, `ServoKalmanFilter`) driven one step at a time:
    the reference that tests/test_estimation.py compares the compiled filters with
    (estimates, covariances and NIS to 1e-9 relative) and that
    benchmarks/bench_filters.py times them against. The keyword options, result and
    errors are `estimate_torque`'s.
    """
    bound = inspect.signature(estimate_torque).bind(run, filter, **options)
    bound.apply_defaults()
    a = bound.arguments
    return _estimate(a["run"], a["filter"], a["rate_hz"], a["noise"], a["model"],
                     a["pressure_input"], compiled=False)


def _estimate(run: Run, filter: str, rate_hz: float | None, noise: FilterNoiseModel | None,
              model: PlantParams | None, pressure_input: str, *, compiled: bool,
              ) -> TorqueEstimate:
    if filter not in FILTERS:
        raise ParameterError(f"filter = {filter!r}; allowed: {', '.join(FILTERS)}")
    if pressure_input not in ("trapezoid", "hold"):
        raise ParameterError(f"pressure_input = {pressure_input!r}; allowed: trapezoid, hold")
    needed = MEASURED_CHANNELS[:3] if filter == "kf" else MEASURED_CHANNELS
    check_run(run, needed)
    ts = _sample_time(run)
    fs = 1.0 / ts
    d = _samples_per_step(filter, rate_hz, fs)
    noise = (noise or FilterNoiseModel()).resolved(run)
    plant = _model_of(run, model)
    t = np.asarray(run["t_s"], dtype=float)
    idx = np.arange(0, len(t), d)
    if filter == "kf":
        names, scale = REDUCED_STATES, np.ones(2)
        states, covs, nis = _run_reduced_kf(run, plant, noise, ts, d, idx,
                                            trapezoid=pressure_input == "trapezoid",
                                            compiled=compiled)
    else:
        names, scale = SERVO_STATES, SERVO_SCALE.copy()
        states, covs, nis = _run_servo_filter(run, plant, noise, ts, d, idx, filter,
                                              compiled=compiled)
    return TorqueEstimate(
        channels=_estimate_channels(t[idx], names, scale, states, covs, nis), estimator=filter,
        rate_hz=_rate(fs / d), sample_index=idx,
        state_names=names, state_scale=scale, states=states, covariances=covs,
        noise=noise, run_name=run.name,
    )


def _samples_per_step(filter: str, rate_hz: float | None, fs: float) -> int:
    """Run samples per filter step: the filter's rate (Hz; default by filter, at most the
    run's rate ``fs``) rounded to a whole number of samples."""
    if rate_hz is None:
        default = DEFAULT_RATE_HZ[filter]
        rate = fs if default is None else min(default, fs)
    else:
        rate = rate_hz
    check_range("estimator", "rate_hz", rate, 0.0, fs * (1.0 + 1e-9))
    return max(1, round(fs / float(rate)))


def _run_reduced_kf(run: Run, plant: PlantParams, noise: FilterNoiseModel, ts: float, d: int,
                    idx: np.ndarray, *, trapezoid: bool, compiled: bool,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reduced linear KF over the run's samples ``idx`` (every ``d``-th, ``ts`` apart):
    states, covariances and NIS per step (NaN at the first); compiled (`kf_run`, fed
    the matrices of `TorqueKalmanFilter`) or filterpy's step per sample."""
    wm = np.asarray(run["omega_meas_rad_s"], dtype=float)
    pm = np.asarray(run["p_load_meas_pa"], dtype=float)
    m = len(idx)
    states = np.empty((m, 2))
    covs = np.empty((m, 2, 2))
    nis = np.full(m, np.nan)
    kf = TorqueKalmanFilter(plant, noise, d * ts, d, wm[0])
    pbar = _step_mean_pressure(pm, idx, trapezoid=trapezoid)
    if compiled:
        f = kf.kf
        kf_run(_f64(f.F), _f64(f.B[:, 0]), _f64(f.Q), float(f.R[0, 0]), _f64(f.x[:, 0]),
               _f64(f.P), _f64(pbar), _f64(wm[idx]), states, covs, nis)
        return states, covs, nis
    states[0], covs[0] = kf.state, kf.covariance
    for j in range(1, m):
        kf.predict(float(pbar[j - 1]))
        nis[j] = kf.update(float(wm[idx[j]]))
        states[j], covs[j] = kf.state, kf.covariance
    return states, covs, nis


def _run_servo_filter(run: Run, plant: PlantParams, noise: FilterNoiseModel, ts: float, d: int,
                      idx: np.ndarray, filter: str, *, compiled: bool,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The EKF or UKF on the full servo model over the run's samples ``idx`` (every
    ``d``-th, ``ts`` apart), fed the voltages between them: states (scaled), covariances
    and NIS per step (NaN at the first); compiled (`ekf_run`, `ukf_run`, fed the
    matrices of `ServoKalmanFilter`) or filterpy's step per sample."""
    wm = np.asarray(run["omega_meas_rad_s"], dtype=float)
    pm = np.asarray(run["p_load_meas_pa"], dtype=float)
    u = np.ascontiguousarray(run["u_v"], dtype=float)
    m = len(idx)
    states = np.empty((m, 4))
    covs = np.empty((m, 4, 4))
    nis = np.full(m, np.nan)
    sf = ServoKalmanFilter(plant, noise, ts, d, filter, (float(wm[0]), float(pm[0])))
    if compiled:
        f = sf.filter
        args = (_f64(np.ravel(f.x)), _f64(f.P), _f64(sf.qc), _f64(f.R), u,
                np.ascontiguousarray(idx, dtype=np.int64), _f64(wm[idx]),
                _f64(pm[idx] / SERVO_SCALE[1]), sf.sample_time_s, sf.n_sub, sf.step_s,
                _f64(sf.c), _f64(sf.fd_step))
        if filter == "ekf":
            ekf_run(*args, states, covs, nis)
        else:
            pts = f.points_fn
            done = ukf_run(*args, _f64(f.Wm), _f64(f.Wc), pts.alpha**2 * (pts.n + pts.kappa),
                              states, covs, nis)
            if done < m:  # as scipy.linalg.cholesky in filterpy's sigma points
                raise np.linalg.LinAlgError(
                    f"run {run.name}: the UKF's covariance is not positive definite at step "
                    f"{done}, even with its eigenvalues floored")
        return states, covs, nis
    states[0], covs[0] = sf.state, sf.covariance
    for j in range(1, m):
        k0, k1 = idx[j - 1], idx[j]
        sf.predict(u[k0:k1])
        nis[j] = sf.update(float(wm[k1]), float(pm[k1]))
        states[j], covs[j] = sf.state, sf.covariance
    return states, covs, nis


def _f64(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float64 copy-if-needed, as the compiled filters take arrays."""
    return np.ascontiguousarray(a, dtype=float)


def _estimate_channels(t: np.ndarray, names: tuple[str, ...], scale: np.ndarray,
                       states: np.ndarray, covs: np.ndarray, nis: np.ndarray,
                       ) -> dict[str, np.ndarray]:
    """The estimate file's channels at the filter's times ``t``: torque, its standard
    deviation, the other states in their channel units, and NIS."""
    it = names.index("torque_nm")
    channels = {
        "t_s": t.copy(),
        "torque_hat_nm": states[:, it].copy(),
        "torque_std_nm": np.sqrt(np.maximum(covs[:, it, it], 0.0)),
    }
    for i, name in enumerate(names):
        if name in ESTIMATE_CHANNEL:
            channels[ESTIMATE_CHANNEL[name]] = states[:, i] * scale[i]
    channels["nis"] = nis
    return channels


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
        estimator=name, rate_hz=_rate(1.0 / _sample_time(run)), sample_index=np.arange(len(t)),
        state_names=("torque_nm",) if has_std else (), state_scale=np.ones(1),
        states=that[:, None].copy() if has_std else None,
        covariances=(std**2)[:, None, None].copy() if has_std else None,
        run_name=run.name,
    )


