"""Every compiled (numba) function of the package, and the named layouts of its arrays.

The closed loop (`closed_loop`), the plant's right-hand side (`rhs_tuple`, `rhs`), one
RK4 step (`rk4_step`), the digital control laws (`controller_step`,
`controller_update`), the estimators' step map (`step_map`, `step_map_jacobian`) and
the sweep's block of scored runs (`sweep_block`, `run_metrics`, `pairwise_sum`) live
here together, so that numba's on-disk cache, which checks a compiled function
against its own file only, is exact: an edit of anything a kernel uses is an edit of
this file. The module imports nothing of the package.

Arrays crossing into compiled code are indexed by `IntEnum` layouts, never by bare
numbers: `PC` (plant coefficients, `ehvs_analysis.model.params.plant_coefficients`),
`CP` (packed controller parameters, `Controller.pack`), `CS` (controller state),
`Internal` (what a controller step reports besides u), `Row` (the output channels of
a run, in `ehvs_analysis.run.CHANNELS` order) and `Counter` (the loop's counters).
Adding a controller state is one member of `CS`.

The kernels run without LLVM fast-math (numba's default): with it (contraction into
FMA, reassociation, approximate functions) their last bits depended on the CPU they
were compiled for (AVX-512 or not), so a report rebuilt on another machine differed
from the committed one. Plain IEEE arithmetic gives the same bits on every x86-64 CPU
(tests/test_simulation.py builds for the generic target and compares).
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np
from numba import njit

__all__ = [
    "CP",
    "CS",
    "N_CPARAMS",
    "N_CSTATE",
    "N_INTERNALS",
    "N_ROWS",
    "OMEGA_LIMIT_RAD_S",
    "PC",
    "PRESSURE_LIMIT_FACTOR",
    "SWITCHING",
    "Counter",
    "Internal",
    "Kind",
    "Row",
    "RunMetric",
    "SegmentKind",
    "SegmentMetric",
    "closed_loop",
    "controller_step",
    "controller_update",
    "pairwise_sum",
    "rhs",
    "rhs_tuple",
    "rk4_step",
    "run_metrics",
    "step_map",
    "step_map_jacobian",
    "sweep_block",
]


class Kind(IntEnum):
    """Controller kinds in the compiled loop."""

    PID = 0
    DSC = 1
    ADSC = 2
    KFDSC = 3


class PC(IntEnum):
    """Plant coefficients: a1 = B/J, a2 = D_m/J, a4 = 2 beta D_m/V_0, a5 = 2 beta C_L/V_0,
    a6 = 2 beta C_d/(V_0 sqrt(rho)), a7 = 1/tau_sv, a8 = K_sv/tau_sv, J, P_s, u_max."""

    A1 = 0
    A2 = 1
    A4 = 2
    A5 = 3
    A6 = 4
    A7 = 5
    A8 = 6
    J = 7
    PS = 8
    UMAX = 9


N_PC = len(PC)
"""Length of a packed plant-coefficient array."""


class CP(IntEnum):
    """Packed controller parameters (unused entries stay 0)."""

    # DSC family
    K1 = 0
    K2 = 1
    K3 = 2
    TAU1 = 3
    TAU2 = 4
    SWITCHING = 5  # index into SWITCHING
    PHI1 = 6
    PHI2 = 7
    PHI3 = 8
    TORQUE_NOMINAL = 9
    RADICAND_FLOOR = 10
    # adaptive law
    GAMMA = 11
    GATE = 12
    TORQUE_MIN = 13
    TORQUE_MAX = 14
    SIGMA = 15
    TORQUE_INITIAL = 16
    # PID
    KP = 20
    KI = 21
    KD = 22
    TF = 23
    KAW = 24
    # in-loop Kalman filter of kf-dsc
    KF_TORQUE_WALK = 30
    KF_OMEGA_PROCESS = 31
    KF_OMEGA_MEAS = 32
    KF_PRESSURE_MEAS = 33
    KF_TORQUE_P0 = 34


N_CPARAMS = 40


class CS(IntEnum):
    """Mutable controller state (all zeros at the start of a run)."""

    ALPHA1 = 0
    ALPHA2 = 1
    AHAT = 2
    THAT = 3
    INIT = 4
    INTEG = 5
    DFILT = 6
    WPREV = 7
    KF_W = 8
    KF_T = 9
    KF_P00 = 10
    KF_P01 = 11
    KF_P11 = 12
    KF_PPREV = 13
    ALPHA1_TARGET = 14  # alpha_1d of the last step: the filter's target over the sample
    ALPHA2_TARGET = 15


N_CSTATE = len(CS)


class Internal(IntEnum):
    """What a controller step writes besides u_cmd."""

    X1 = 0
    X2 = 1
    X3 = 2
    ALPHA1 = 3
    ALPHA2 = 4
    V = 5
    THAT = 6
    AHAT = 7
    THAT_STD = 8
    FLOORED = 9


N_INTERNALS = len(Internal)


class Row(IntEnum):
    """Rows of the loop's output: the channels of a run (`ehvs_analysis.run.CHANNELS`)."""

    t_s = 0
    omega_rad_s = 1
    omega_ref_rad_s = 2
    p_load_pa = 3
    valve_area_m2 = 4
    u_v = 5
    u_cmd_v = 6
    torque_nm = 7
    torque_hat_nm = 8
    torque_hat_std_nm = 9
    x1 = 10
    x2 = 11
    x3 = 12
    alpha_1 = 13
    alpha_2 = 14
    lyapunov_v = 15
    omega_meas_rad_s = 16
    p_load_meas_pa = 17
    valve_area_hat_m2 = 18


class Counter(IntEnum):
    """The loop's event counters (`Run.counters` keys, lower-cased)."""

    PLANT_RADICAND_CLIPPED = 0
    CONTROLLER_RADICAND_FLOORED = 1
    SATURATED_SAMPLES = 2


SWITCHING = ("sign", "sat", "tanh")
"""The DSC's s(): the paper's sign(), or a boundary layer of width phi_i."""

OMEGA_LIMIT_RAD_S = 1e4
"""Largest speed magnitude (rad/s) a reference may ask for; beyond it a run is declared
diverged (the plant equations have no physical meaning there)."""

PRESSURE_LIMIT_FACTOR = 10.0
"""A load pressure beyond this many supply pressures declares a run diverged."""


# ---------------------------------------------------------------------------
# Plant


@njit(cache=True, inline="always", error_model="numpy")
def rhs_tuple(w, p, a, u, tl, c):  # pragma: no cover - compiled
    """d/dt (omega, p_L, A_sv) and 1 if the radicand was clipped, as a tuple (registers only)."""
    s = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    rad = c[PC.PS] - p * s
    clipped = 0
    if rad < 0.0:
        rad = 0.0
        clipped = 1
    dw = -c[PC.A1] * w + c[PC.A2] * p + tl / c[PC.J]
    dp = -c[PC.A4] * w - c[PC.A5] * p + c[PC.A6] * math.sqrt(rad) * a
    da = -c[PC.A7] * a + c[PC.A8] * u
    return dw, dp, da, clipped


@njit(cache=True, error_model="numpy")
def rhs(w, p, a, u, tl, c, out):  # pragma: no cover - compiled
    """Write d/dt (omega, p_L, A_sv) into ``out``; return 1 if the radicand was clipped."""
    dw, dp, da, clipped = rhs_tuple(w, p, a, u, tl, c)
    out[0] = dw
    out[1] = dp
    out[2] = da
    return clipped


@njit(cache=True, inline="always", error_model="numpy")
def rk4_step(w, p, a, u, tl, c, h):  # pragma: no cover - compiled
    """One classical RK4 step of length ``h`` with u and T_L held: the new (omega, p_L,
    A_sv) and how many of its four stages clipped the radicand."""
    d1w, d1p, d1a, c1 = rhs_tuple(w, p, a, u, tl, c)
    d2w, d2p, d2a, c2 = rhs_tuple(w + 0.5 * h * d1w, p + 0.5 * h * d1p, a + 0.5 * h * d1a, u, tl, c)
    d3w, d3p, d3a, c3 = rhs_tuple(w + 0.5 * h * d2w, p + 0.5 * h * d2p, a + 0.5 * h * d2a, u, tl, c)
    d4w, d4p, d4a, c4 = rhs_tuple(w + h * d3w, p + h * d3p, a + h * d3a, u, tl, c)
    w += h / 6.0 * (d1w + 2.0 * d2w + 2.0 * d3w + d4w)
    p += h / 6.0 * (d1p + 2.0 * d2p + 2.0 * d3p + d4p)
    a += h / 6.0 * (d1a + 2.0 * d2a + 2.0 * d3a + d4a)
    return w, p, a, c1 + c2 + c3 + c4


# ---------------------------------------------------------------------------
# Control laws


@njit(cache=True, inline="always", error_model="numpy")
def switch(x: float, phi: float, mode: float) -> float:  # pragma: no cover - compiled
    """s(x): sign (mode 0), saturation of x/phi (1) or tanh(x/phi) (2)."""
    if mode == 0.0:
        if x > 0.0:
            return 1.0
        if x < 0.0:
            return -1.0
        return 0.0
    if mode == 1.0:
        y = x / phi
        return 1.0 if y > 1.0 else (-1.0 if y < -1.0 else y)
    return math.tanh(x / phi)


@njit(cache=True, inline="always", error_model="numpy")
def controller_step(kind, cp, cm, cs, w, p, ref, ts, internals):  # pragma: no cover
    """One controller sample: return u_cmd (before saturation) and fill ``internals``.

    ``cm`` is the packed model (`PC` layout, of the controller's model), ``cs`` the
    mutable controller state (zeros before a run), ``w`` and ``p`` the measured speed
    and pressure, ``ref`` the speed reference. The caller applies the saturation and
    then calls `controller_update` with the held u.
    """
    a1, a2, a4, a5 = cm[PC.A1], cm[PC.A2], cm[PC.A4], cm[PC.A5]
    a6, a7, a8, jj, ps = cm[PC.A6], cm[PC.A7], cm[PC.A8], cm[PC.J], cm[PC.PS]
    nan = math.nan
    if kind == Kind.PID:
        e = ref - w
        if cs[CS.INIT] == 0.0:
            cs[CS.WPREV] = w
            cs[CS.INIT] = 1.0
        tf = cp[CP.TF]
        # Backward-Euler derivative filter on the measurement: no kick on reference steps.
        cs[CS.DFILT] = (tf * cs[CS.DFILT] - cp[CP.KD] * (w - cs[CS.WPREV])) / (tf + ts)
        cs[CS.WPREV] = w
        u = cp[CP.KP] * e + cs[CS.INTEG] + cs[CS.DFILT]
        internals[Internal.X1] = w - ref
        for i in (Internal.X2, Internal.X3, Internal.ALPHA1, Internal.ALPHA2, Internal.V,
                  Internal.THAT, Internal.AHAT, Internal.THAT_STD):
            internals[i] = nan
        internals[Internal.FLOORED] = 0.0
        return u

    # DSC family: the torque the law uses in a3.
    if cs[CS.INIT] == 0.0:
        cs[CS.THAT] = cp[CP.TORQUE_INITIAL]
        cs[CS.KF_T] = cp[CP.TORQUE_INITIAL]
        cs[CS.KF_W] = w
        cs[CS.KF_P00] = cp[CP.KF_OMEGA_MEAS] ** 2
        cs[CS.KF_P01] = 0.0
        cs[CS.KF_P11] = cp[CP.KF_TORQUE_P0] ** 2
    that_std = nan
    if kind == Kind.KFDSC:
        # Measurement update of the (omega, T_L) Kalman filter with the measured speed.
        r = max(cp[CP.KF_OMEGA_MEAS] ** 2, 1e-12)
        s = cs[CS.KF_P00] + r
        k0 = cs[CS.KF_P00] / s
        k1 = cs[CS.KF_P01] / s
        innov = w - cs[CS.KF_W]
        cs[CS.KF_W] += k0 * innov
        cs[CS.KF_T] += k1 * innov
        p00, p01, p11 = cs[CS.KF_P00], cs[CS.KF_P01], cs[CS.KF_P11]
        cs[CS.KF_P00] = (1.0 - k0) * p00
        cs[CS.KF_P01] = (1.0 - k0) * p01
        cs[CS.KF_P11] = p11 - k1 * p01
        cs[CS.THAT] = cs[CS.KF_T]
        that_std = math.sqrt(max(cs[CS.KF_P11], 0.0))
    that = cs[CS.THAT] if kind != Kind.DSC else cp[CP.TORQUE_NOMINAL]
    mode = cp[CP.SWITCHING]
    ahat = cs[CS.AHAT]

    x1 = w - ref
    alpha1d = (a1 * w - that / jj - cp[CP.K1] * switch(x1, cp[CP.PHI1], mode)) / a2
    if cs[CS.INIT] == 0.0:
        cs[CS.ALPHA1] = alpha1d
    dalpha1 = (alpha1d - cs[CS.ALPHA1]) / cp[CP.TAU1]
    x2 = p - cs[CS.ALPHA1]
    sgn = 1.0 if ahat > 0.0 else (-1.0 if ahat < 0.0 else 0.0)
    rad = ps - p * sgn
    floored = 0.0
    if rad < cp[CP.RADICAND_FLOOR]:
        rad = cp[CP.RADICAND_FLOOR]
        floored = 1.0
    alpha2d = (a4 * w + a5 * p + dalpha1 - cp[CP.K2] * switch(x2, cp[CP.PHI2], mode)) / (
        a6 * math.sqrt(rad)
    )
    if cs[CS.INIT] == 0.0:
        cs[CS.ALPHA2] = alpha2d
        cs[CS.INIT] = 1.0
    dalpha2 = (alpha2d - cs[CS.ALPHA2]) / cp[CP.TAU2]
    x3 = ahat - cs[CS.ALPHA2]
    u = (a7 * ahat + dalpha2 - cp[CP.K3] * switch(x3, cp[CP.PHI3], mode)) / a8

    internals[Internal.X1] = x1
    internals[Internal.X2] = x2
    internals[Internal.X3] = x3
    internals[Internal.ALPHA1] = cs[CS.ALPHA1]
    internals[Internal.ALPHA2] = cs[CS.ALPHA2]
    internals[Internal.V] = 0.5 * (x1 * x1 + x2 * x2 + x3 * x3)
    internals[Internal.THAT] = that
    internals[Internal.AHAT] = ahat
    internals[Internal.THAT_STD] = that_std
    internals[Internal.FLOORED] = floored
    # Filter targets for the update after the hold value is known.
    cs[CS.KF_PPREV] = p
    cs[CS.ALPHA1_TARGET] = alpha1d
    cs[CS.ALPHA2_TARGET] = alpha2d
    return u


@njit(cache=True, inline="always", error_model="numpy")
def controller_update(kind, cp, cm, cs, w, ref, u_cmd, u_held, ts):  # pragma: no cover
    """Advance the controller's states over one sample with the held voltage ``u_held``."""
    a1, a2, a7, a8, jj = cm[PC.A1], cm[PC.A2], cm[PC.A7], cm[PC.A8], cm[PC.J]
    if kind == Kind.PID:
        e = ref - w
        cs[CS.INTEG] += ts * (cp[CP.KI] * e + cp[CP.KAW] * (u_held - u_cmd))
        return
    # Filters (19), exact ZOH step towards their targets.
    cs[CS.ALPHA1] += (1.0 - math.exp(-ts / cp[CP.TAU1])) * (cs[CS.ALPHA1_TARGET] - cs[CS.ALPHA1])
    cs[CS.ALPHA2] += (1.0 - math.exp(-ts / cp[CP.TAU2])) * (cs[CS.ALPHA2_TARGET] - cs[CS.ALPHA2])
    # Valve-area observer: model (7) under the zero-order hold, exact.
    ea = math.exp(-a7 * ts)
    cs[CS.AHAT] = ea * cs[CS.AHAT] + (1.0 - ea) * (a8 / a7) * u_held
    if kind == Kind.ADSC:
        x1 = w - ref
        dth = 0.0
        if abs(x1) < cp[CP.GATE]:
            dth = cp[CP.GAMMA] * x1 / jj
        dth -= cp[CP.SIGMA] * (cs[CS.THAT] - cp[CP.TORQUE_INITIAL])
        th = cs[CS.THAT] + ts * dth
        th = min(max(th, cp[CP.TORQUE_MIN]), cp[CP.TORQUE_MAX])
        cs[CS.THAT] = th
    elif kind == Kind.KFDSC:
        # Time update of the (omega, T_L) filter with the measured pressure as input.
        f00 = 1.0 - a1 * ts
        f01 = ts / jj
        cs[CS.KF_W] = f00 * cs[CS.KF_W] + f01 * cs[CS.KF_T] + a2 * ts * cs[CS.KF_PPREV]
        p00, p01, p11 = cs[CS.KF_P00], cs[CS.KF_P01], cs[CS.KF_P11]
        qw = (a2 * ts * cp[CP.KF_PRESSURE_MEAS]) ** 2 + (cp[CP.KF_OMEGA_PROCESS] * ts) ** 2
        qt = cp[CP.KF_TORQUE_WALK] ** 2 * ts
        cs[CS.KF_P00] = f00 * f00 * p00 + 2.0 * f00 * f01 * p01 + f01 * f01 * p11 + qw
        cs[CS.KF_P01] = f00 * p01 + f01 * p11
        cs[CS.KF_P11] = p11 + qt


# ---------------------------------------------------------------------------
# The closed loop


@njit(cache=True, error_model="numpy")
def closed_loop(kind, cp, cm, c, x0, n, n_sub, ts, ref, tq_t, tq_v, noise_w, noise_p, out,
                counters):  # pragma: no cover - compiled
    """Run ``n`` samples; fill the `Row` rows of ``out`` and the `Counter` entries of
    ``counters``; return the index of the first bad sample, or -1.

    Each sample: measure (truth + noise), run the law, saturate and hold u, then
    integrate the plant over the sample by ``n_sub`` RK4 steps, the true torque taken
    at the start of each step (piecewise constant, ``tq_v[i]`` from ``tq_t[i]``).
    """
    h = ts / n_sub
    umax = c[PC.UMAX]
    plim = PRESSURE_LIMIT_FACTOR * c[PC.PS]
    cs = np.zeros(N_CSTATE)
    internals = np.zeros(N_INTERNALS)
    w, p, a = x0[0], x0[1], x0[2]
    itq = 0
    ntq = tq_t.shape[0]
    for k in range(n):
        t = k * ts
        if (not (math.isfinite(w) and math.isfinite(p) and math.isfinite(a))
                or abs(w) > OMEGA_LIMIT_RAD_S or abs(p) > plim):
            return k
        wm = w + noise_w[k]
        pm = p + noise_p[k]
        r = ref[k]
        u_cmd = controller_step(kind, cp, cm, cs, wm, pm, r, ts, internals)
        if not math.isfinite(u_cmd):
            return k
        u = min(max(u_cmd, -umax), umax)
        if u != u_cmd:
            counters[Counter.SATURATED_SAMPLES] += 1
        counters[Counter.CONTROLLER_RADICAND_FLOORED] += int(internals[Internal.FLOORED])
        out[Row.t_s, k] = t
        out[Row.omega_rad_s, k] = w
        out[Row.omega_ref_rad_s, k] = r
        out[Row.p_load_pa, k] = p
        out[Row.valve_area_m2, k] = a
        out[Row.u_v, k] = u
        out[Row.u_cmd_v, k] = u_cmd
        out[Row.omega_meas_rad_s, k] = wm
        out[Row.p_load_meas_pa, k] = pm
        out[Row.x1, k] = internals[Internal.X1]
        out[Row.x2, k] = internals[Internal.X2]
        out[Row.x3, k] = internals[Internal.X3]
        out[Row.alpha_1, k] = internals[Internal.ALPHA1]
        out[Row.alpha_2, k] = internals[Internal.ALPHA2]
        out[Row.lyapunov_v, k] = internals[Internal.V]
        out[Row.torque_hat_nm, k] = internals[Internal.THAT]
        out[Row.torque_hat_std_nm, k] = internals[Internal.THAT_STD]
        out[Row.valve_area_hat_m2, k] = internals[Internal.AHAT]
        controller_update(kind, cp, cm, cs, wm, r, u_cmd, u, ts)
        nclip = 0
        for j in range(n_sub):
            tj = t + j * h
            while itq + 1 < ntq and tq_t[itq + 1] <= tj + 1e-12:
                itq += 1
            tl = tq_v[itq]
            if j == 0:
                out[Row.torque_nm, k] = tl
            w, p, a, clips = rk4_step(w, p, a, u, tl, c, h)
            nclip += clips
        counters[Counter.PLANT_RADICAND_CLIPPED] += nclip
    return -1


# ---------------------------------------------------------------------------
# The estimators' step map (EKF, UKF)


@njit(cache=True, error_model="numpy")
def step_map(x, u, ts, n_sub, c, out):  # pragma: no cover - compiled
    """Scaled state (omega rad/s, p_L MPa, A_sv mm^2, T_L N m) after len(u) samples of
    ``ts``, u[i] held over sample i, each sample integrated by ``n_sub`` RK4 steps."""
    w, p, a, tl = x[0], x[1] * 1e6, x[2] * 1e-6, x[3]
    h = ts / n_sub
    for i in range(u.shape[0]):
        ui = u[i]
        for _ in range(n_sub):
            w, p, a, _clips = rk4_step(w, p, a, ui, tl, c, h)
    out[0] = w
    out[1] = p * 1e-6
    out[2] = a * 1e6
    out[3] = tl


@njit(cache=True, error_model="numpy")
def step_map_jacobian(x, u, ts, n_sub, c, dx, out, jac, work):  # pragma: no cover - compiled
    """`step_map` into ``out`` and its Jacobian by central differences into ``jac``."""
    step_map(x, u, ts, n_sub, c, out)
    xp = x.copy()
    for j in range(4):
        xp[j] = x[j] + dx[j]
        step_map(xp, u, ts, n_sub, c, work[2 * j])
        xp[j] = x[j] - dx[j]
        step_map(xp, u, ts, n_sub, c, work[2 * j + 1])
        xp[j] = x[j]
        for i in range(4):
            jac[i, j] = (work[2 * j, i] - work[2 * j + 1, i]) / (2.0 * dx[j])


# ---------------------------------------------------------------------------
# Sweeps: a block of runs scored in compiled code (ehvs_analysis.sweep.engine)


class RunMetric(IntEnum):
    """Per-run metrics of `run_metrics`, named as in `analysis.metrics.RunMetrics`."""

    SAMPLES = 0
    DURATION_S = 1
    IAE = 2
    ISE = 3
    ITAE = 4
    U_TOTAL_VARIATION_V = 5
    U_MAX_ABS_V = 6
    SATURATED_FRACTION = 7
    DV_DT_POSITIVE_FRACTION = 8
    FINAL_ERROR_RAD_S = 9
    FINAL_ERROR_PCT = 10


class SegmentMetric(IntEnum):
    """Per-segment metrics of `run_metrics`, named as in `analysis.metrics.SegmentMetrics`."""

    START_S = 0
    END_S = 1
    TARGET_RAD_S = 2
    STEP_RAD_S = 3
    TORQUE_NM = 4
    RISE_TIME_S = 5
    OVERSHOOT_PCT = 6
    SETTLING_TIME_S = 7
    STEADY_STATE_ERROR_RAD_S = 8
    PEAK_DEVIATION_RAD_S = 9
    RECOVERY_TIME_S = 10
    RECOVERY_10PCT_S = 11


class SegmentKind(IntEnum):
    """What opened a segment (NONE: a segment the run did not reach)."""

    NONE = 0
    REFERENCE = 1
    TORQUE = 2


N_ROWS = len(Row)
"""Rows of `closed_loop`'s output."""


@njit(cache=True, error_model="numpy")
def _block_sum(a, lo, n):  # pragma: no cover - compiled
    """numpy's leaf: eight running sums for n <= 128 (plain sum below 8)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    m = n - n % 8
    while i < m:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, error_model="numpy")
def pairwise_sum(a, lo, n):  # pragma: no cover - compiled
    """numpy's float64 ``add.reduce`` of ``a[lo:lo+n]``: pairwise, blocks of 8 (same bits).

    numpy recurses: above 128 values, sum(left) + sum(right) with the left part a
    multiple of 8 long. The recursion is unrolled here on explicit stacks (numba
    cannot cache a recursive function), adding in the same order.
    """
    task_lo = np.empty(128, dtype=np.int64)
    task_n = np.empty(128, dtype=np.int64)
    task_join = np.empty(128, dtype=np.bool_)
    vals = np.empty(128)
    nt = 1
    nv = 0
    task_lo[0], task_n[0], task_join[0] = lo, n, False
    while nt > 0:
        nt -= 1
        tl, tn, join = task_lo[nt], task_n[nt], task_join[nt]
        if join:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif tn <= 128:
            vals[nv] = _block_sum(a, tl, tn)
            nv += 1
        else:
            n2 = tn // 2
            n2 -= n2 % 8
            task_lo[nt], task_n[nt], task_join[nt] = tl, tn, True
            task_lo[nt + 1], task_n[nt + 1], task_join[nt + 1] = tl + n2, tn - n2, False
            task_lo[nt + 2], task_n[nt + 2], task_join[nt + 2] = tl, n2, False
            nt += 3
    return vals[0]


@njit(cache=True, error_model="numpy")
def _sum(a):  # pragma: no cover - compiled
    return 0.0 + pairwise_sum(a, 0, a.shape[0])


@njit(cache=True, error_model="numpy")
def _round_half_even(x):  # pragma: no cover - compiled
    """Python's ``round(x)`` for a float (ties to even)."""
    f = math.floor(x)
    d = x - f
    if d > 0.5 or (d == 0.5 and f % 2.0 != 0.0):
        f += 1.0
    return int(f)


@njit(cache=True, error_model="numpy")
def _segment_metrics(t, w, ref, tq, i0, i1, is_ref, y0, ts, band_frac, out):  # pragma: no cover - compiled
    """`ehvs_analysis.analysis.metrics._segment` on ``[i0, i1)`` into ``out`` (SEGMENT_METRICS order)."""
    nan = math.nan
    m = i1 - i0
    target = ref[i0]
    step = target - y0
    err = np.empty(m)
    for k in range(m):
        err[k] = w[i0 + k] - ref[i0 + k]
    rise = nan
    overshoot = nan
    tail = max(1, _round_half_even(0.1 * m))
    neg = np.empty(tail)
    for k in range(tail):
        neg[k] = -err[m - tail + k]
    sse = _sum(neg) / tail
    peak = nan
    if not is_ref:
        peak = -math.inf
        for k in range(m):
            a = abs(err[k])
            if a > peak or math.isnan(a):
                peak = a
    if is_ref and abs(step) > 0.0:
        i10 = -1
        i90 = -1
        for k in range(m):
            frac = (w[i0 + k] - y0) / step
            if i10 < 0 and frac >= 0.1:
                i10 = k
            if i90 < 0 and frac >= 0.9:
                i90 = k
        if i10 >= 0 and i90 >= 0:
            rise = t[i0 + i90] - t[i0 + i10]
        sgn = 1.0 if step > 0.0 else -1.0
        mx = -math.inf
        for k in range(m):
            d = (w[i0 + k] - target) * sgn
            if d > mx or math.isnan(d):
                mx = d
        overshoot = (mx if mx > 0.0 else 0.0) / abs(step) * 100.0
        band = band_frac * abs(step)
    else:
        band = band_frac * abs(target)
    last = -1
    for k in range(m):
        if abs(err[k]) > band:
            last = k
    if last < 0:
        t_in = 0.0
    elif last == m - 1:
        t_in = nan
    else:
        t_in = t[i0 + last + 1] - t[i0]
    rec10 = nan
    recovery = nan
    settling = t_in
    if not is_ref:
        recovery = t_in
        last10 = -1
        for k in range(m):
            if abs(err[k]) > 0.1 * peak:
                last10 = k
        if last10 >= 0 and last10 < m - 1:
            rec10 = t[i0 + last10 + 1] - t[i0]
    out[SegmentMetric.START_S] = t[i0]
    out[SegmentMetric.END_S] = t[i1 - 1] + ts
    out[SegmentMetric.TARGET_RAD_S] = target
    out[SegmentMetric.STEP_RAD_S] = step
    out[SegmentMetric.TORQUE_NM] = tq[i0]
    out[SegmentMetric.RISE_TIME_S] = rise
    out[SegmentMetric.OVERSHOOT_PCT] = overshoot
    out[SegmentMetric.SETTLING_TIME_S] = settling
    out[SegmentMetric.STEADY_STATE_ERROR_RAD_S] = sse
    out[SegmentMetric.PEAK_DEVIATION_RAD_S] = peak
    out[SegmentMetric.RECOVERY_TIME_S] = recovery
    out[SegmentMetric.RECOVERY_10PCT_S] = rec10


@njit(cache=True, error_model="numpy")
def run_metrics(t, w, ref, tq, u, ucmd, v, n, ts, umax, y0, seg_idx, seg_isref, nseg,
                band_frac, growth, mout, sout, skind):  # pragma: no cover - compiled
    """`ehvs_analysis.analysis.metrics.compute_metrics` of the first ``n`` samples into ``mout``, ``sout``, ``skind``."""
    nan = math.nan
    mout[:] = nan
    sout[:, :] = nan
    skind[:] = SegmentKind.NONE
    mout[RunMetric.SAMPLES] = n
    mout[RunMetric.DURATION_S] = n * ts
    if n < 2:
        return
    # Segment starts at or past the end are dropped; they are sorted, so from the end.
    nvalid = 0
    for j in range(nseg):
        if seg_idx[j] < n:
            nvalid = j + 1
    out_j = 0
    for j in range(nvalid):
        i0 = seg_idx[j]
        i1 = seg_idx[j + 1] if j + 1 < nvalid else n
        if i1 - i0 < 2:
            continue
        y = y0 if i0 == 0 else ref[i0 - 1]
        _segment_metrics(t, w, ref, tq, i0, i1, seg_isref[j], y, ts, band_frac, sout[out_j])
        skind[out_j] = SegmentKind.REFERENCE if seg_isref[j] else SegmentKind.TORQUE
        out_j += 1
    a = np.empty(n)
    for k in range(n):
        a[k] = abs(ref[k] - w[k])
    iae = _sum(a) * ts
    for k in range(n):
        e = ref[k] - w[k]
        a[k] = e * e
    ise = _sum(a) * ts
    for k in range(n):
        a[k] = t[k] * abs(ref[k] - w[k])
    itae = _sum(a) * ts
    for k in range(n - 1):
        a[k] = abs(u[k + 1] - u[k])
    tv = _sum(a[: n - 1])
    umx = 0.0
    nsat = 0
    for k in range(n):
        umx = max(umx, abs(u[k]))
        if abs(ucmd[k]) > umax:
            nsat += 1
    vmax = -math.inf
    allnan = True
    for k in range(n):
        if not math.isnan(v[k]):
            allnan = False
            vmax = max(vmax, v[k])
    dvpos = nan
    if not allnan:
        thr = growth * vmax
        grow = 0
        for k in range(n - 1):
            if v[k + 1] - v[k] > thr:
                grow += 1
        dvpos = grow / (n - 1)
    final_ref = ref[n - 1]
    final_err = ref[n - 1] - w[n - 1]
    mout[RunMetric.DURATION_S] = (n - 1) * ts
    mout[RunMetric.IAE] = iae
    mout[RunMetric.ISE] = ise
    mout[RunMetric.ITAE] = itae
    mout[RunMetric.U_TOTAL_VARIATION_V] = tv
    mout[RunMetric.U_MAX_ABS_V] = umx
    mout[RunMetric.SATURATED_FRACTION] = nsat / n
    mout[RunMetric.DV_DT_POSITIVE_FRACTION] = dvpos
    mout[RunMetric.FINAL_ERROR_RAD_S] = final_err
    mout[RunMetric.FINAL_ERROR_PCT] = abs(final_err) / abs(final_ref) * 100.0 if final_ref != 0.0 else nan


@njit(cache=True, error_model="numpy")
def sweep_block(kinds, cps, cms, cs, x0s, ns, nsubs, tss, ref_t, ref_v, ref_len, tq_t, tq_v,
                tq_len, noise_w, noise_p, noise_row, seg_idx, seg_isref, seg_len, band_frac,
                growth, mout, sout, skind, bad, counters):  # pragma: no cover - compiled
    """`closed_loop` and `run_metrics` for each row ``i`` of a packed block of runs
    (`ehvs_analysis.sweep.engine.run_block` packs it), into one reused buffer."""
    m = kinds.shape[0]
    nmax = 0
    for i in range(m):
        nmax = max(nmax, ns[i])
    out = np.empty((N_ROWS, nmax))
    ref = np.empty(nmax)
    zeros = np.zeros(nmax)
    for i in range(m):
        n = ns[i]
        ts = tss[i]
        nr = ref_len[i]
        j = 0
        for k in range(n):  # Scenario.reference_at: searchsorted(times, t + 1e-12, "right") - 1
            tk = k * ts + 1e-12
            while j + 1 < nr and ref_t[i, j + 1] <= tk:
                j += 1
            ref[k] = ref_v[i, j]
        nw = zeros if noise_row[i] < 0 else noise_w[noise_row[i]]
        npr = zeros if noise_row[i] < 0 else noise_p[noise_row[i]]
        b = closed_loop(kinds[i], cps[i], cms[i], cs[i], x0s[i], n, nsubs[i], ts, ref[:n],
                  tq_t[i, : tq_len[i]], tq_v[i, : tq_len[i]], nw, npr, out, counters[i])
        bad[i] = b
        nn = n if b < 0 else b
        run_metrics(out[Row.t_s], out[Row.omega_rad_s], out[Row.omega_ref_rad_s],
                    out[Row.torque_nm], out[Row.u_v], out[Row.u_cmd_v], out[Row.lyapunov_v], nn, ts,
                    cs[i, PC.UMAX], x0s[i, 0], seg_idx[i], seg_isref[i], seg_len[i], band_frac,
                    growth, mout[i], sout[i], skind[i])
