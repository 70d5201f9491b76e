"""Every compiled (numba) function of the package, and the named layouts of its arrays.

The closed loop (`closed_loop`), the plant's right-hand side (`rhs_tuple`, `rhs`), one
RK4 step (`rk4_step`), the digital control laws (`controller_step`,
`controller_update`) and the estimators' step map (`step_map`, `step_map_jacobian`)
live here together, so that numba's on-disk cache, which checks a compiled function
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
    "OMEGA_LIMIT_RAD_S",
    "PC",
    "PRESSURE_LIMIT_FACTOR",
    "SWITCHING",
    "Counter",
    "Internal",
    "Kind",
    "Row",
    "closed_loop",
    "controller_step",
    "controller_update",
    "rhs",
    "rhs_tuple",
    "rk4_step",
    "step_map",
    "step_map_jacobian",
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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
