"""Every compiled (numba) function of the package, and the named layouts of its arrays.

The plant's equations (`plant_rhs`, `plant_rk4`, and `rhs_tuple`, `rhs`, `rk4_step` on
a packed coefficient array), the digital control laws (`law_step`, `law_update`, and
`controller_step`, `controller_update` on packed arrays), the metrics (`metrics_sample`
and its segment and tail bookkeeping, `trace_metrics` over a logged run), the engine
(`engine_block`: lanes of runs in lockstep; `engine_one`: one run, logged) and the
estimators' step map (`step_map`, `step_map_jacobian`) live here together, so that
numba's on-disk cache, which checks a compiled function against its own file only,
is exact: an edit of anything a kernel uses is an edit of this file. The module
imports nothing of the package.

Arrays crossing into compiled code are indexed by `IntEnum` layouts, never by bare
numbers: `PC` (plant coefficients, `ehvs_analysis.model.params.plant_coefficients`),
`CP` (packed controller parameters, `Controller.pack`), `CS` (controller state),
`Internal` (what a controller step reports besides u), `Row` (the output channels of
a run, in `ehvs_analysis.run.CHANNELS` order), `Counter` (the loop's counters),
`Slot` (the rows of the engine's lane array) and `RunMetric`/`SegmentMetric` (the
metrics). Adding a controller state is one member of `CS`.

The engine advances `LANES` runs together (two vectors of `VECTOR`): the sample loop
outside, a loop over the lanes inside, every lane's state, coefficients and running
sums in one local array of fixed shape, which is what lets LLVM emit packed
instructions (``vdivpd``, ``vsqrtpd``). Each lane does the very operations a lone run
does, in the same order, so a lane's bits do not depend on its neighbours; `engine_one`
(what `simulate` runs) is the same loop with one lane.

The loop keeps no trace but V's (the growth count needs its final peak): the metrics
are running sums, and the recovery to 10 % of a torque step's peak is found as the
samples come (`_metrics_run`); quotients that change only at events (T_L / J, h / 6,
DSC's T_nominal / J) are held per lane, off the divider.

The kernels run without LLVM fast-math (numba's default): with it (contraction into
FMA, reassociation, approximate functions) their last bits depended on the CPU they
were compiled for (AVX-512 or not), so a report rebuilt on another machine differed
from the committed one. Plain IEEE arithmetic gives the same bits on every x86-64 CPU,
packed or not (tests/test_simulation.py builds for the generic target and compares).
"""

from __future__ import annotations

import contextlib
import math
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = [
    "CP",
    "CS",
    "GROWTH_RESOLUTION",
    "LANES",
    "N_CPARAMS",
    "N_CSTATE",
    "N_INTERNALS",
    "N_ROWS",
    "N_RUN_METRICS",
    "N_SEGMENT_METRICS",
    "N_SLOTS",
    "OMEGA_LIMIT_RAD_S",
    "PC",
    "PRESSURE_LIMIT_FACTOR",
    "SETTLING_BAND",
    "SWITCHING",
    "TAIL_HYSTERESIS",
    "TAIL_WINDOW_S",
    "VECTOR",
    "Counter",
    "Internal",
    "Kind",
    "Noise",
    "Profiles",
    "Row",
    "RunInputs",
    "RunMetric",
    "Scores",
    "SegmentKind",
    "SegmentMetric",
    "SegmentStarts",
    "Slot",
    "authority",
    "controller_step",
    "controller_update",
    "engine_block",
    "engine_kernel",
    "engine_one",
    "lanes_in_one_vector",
    "law_step",
    "law_update",
    "metrics_sample",
    "plant_rhs",
    "plant_rk4",
    "rhs",
    "rhs_tuple",
    "rk4_step",
    "step_map",
    "step_map_jacobian",
    "switch",
    "trace_metrics",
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


_INNER = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}
"""Options of a compiled function that only other compiled functions call: numba builds no
Python (or C) entry for it, code a cold cache otherwise compiles (and caches) for each of
its signatures and nothing runs. The public functions (`__all__`) keep theirs."""


# ---------------------------------------------------------------------------
# Plant


@njit(cache=True, forceinline=True, error_model="numpy")
def plant_rhs(w, p, a, u, tl, a1, a2, a4, a5, a6, a7, a8, jj, ps):  # pragma: no cover - compiled
    """d/dt (omega, p_L, A_sv) and 1.0 if the radicand was clipped (the plant's equations, once)."""
    return plant_rhs_q(w, p, a, u, tl / jj, a1, a2, a4, a5, a6, a7, a8, ps)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def plant_rhs_q(w, p, a, u, tlj, a1, a2, a4, a5, a6, a7, a8, ps):  # pragma: no cover - compiled
    """`plant_rhs` with the torque term T_L / J given (``tlj``): the same operations."""
    s = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    rad = ps - p * s
    clipped = 1.0 if rad < 0.0 else 0.0
    rad = 0.0 if rad < 0.0 else rad
    dw = -a1 * w + a2 * p + tlj
    dp = -a4 * w - a5 * p + a6 * math.sqrt(rad) * a
    da = -a7 * a + a8 * u
    return dw, dp, da, clipped


@njit(cache=True, forceinline=True, error_model="numpy")
def plant_rk4(w, p, a, u, tl, h, a1, a2, a4, a5, a6, a7, a8, jj, ps):  # pragma: no cover
    """One classical RK4 step of length ``h`` with u and T_L held: the new (omega, p_L,
    A_sv) and how many of its four stages clipped the radicand (a float)."""
    return plant_rk4_q(w, p, a, u, tl / jj, h, h / 6.0, a1, a2, a4, a5, a6, a7, a8, ps)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def plant_rk4_q(w, p, a, u, tlj, h, h6, a1, a2, a4, a5, a6, a7, a8, ps):  # pragma: no cover
    """`plant_rk4` with its two quotients given, T_L / J (``tlj``) and h / 6 (``h6``): the
    same operations, the same bits. The engine's loops hold them per lane (`Slot.TLJ`,
    `Slot.H6`), so that a sample's divider is not spent on them (they change only at
    events)."""
    d1w, d1p, d1a, c1 = plant_rhs_q(w, p, a, u, tlj, a1, a2, a4, a5, a6, a7, a8, ps)
    d2w, d2p, d2a, c2 = plant_rhs_q(w + 0.5 * h * d1w, p + 0.5 * h * d1p, a + 0.5 * h * d1a, u,
                                    tlj, a1, a2, a4, a5, a6, a7, a8, ps)
    d3w, d3p, d3a, c3 = plant_rhs_q(w + 0.5 * h * d2w, p + 0.5 * h * d2p, a + 0.5 * h * d2a, u,
                                    tlj, a1, a2, a4, a5, a6, a7, a8, ps)
    d4w, d4p, d4a, c4 = plant_rhs_q(w + h * d3w, p + h * d3p, a + h * d3a, u, tlj,
                                    a1, a2, a4, a5, a6, a7, a8, ps)
    w += h6 * (d1w + 2.0 * d2w + 2.0 * d3w + d4w)
    p += h6 * (d1p + 2.0 * d2p + 2.0 * d3p + d4p)
    a += h6 * (d1a + 2.0 * d2a + 2.0 * d3a + d4a)
    return w, p, a, c1 + c2 + c3 + c4


@njit(cache=True, forceinline=True, error_model="numpy")
def rhs_tuple(w, p, a, u, tl, c):  # pragma: no cover - compiled
    """`plant_rhs` with the coefficients of a packed array ``c`` (`PC` layout)."""
    dw, dp, da, clipped = plant_rhs(w, p, a, u, tl, c[PC.A1], c[PC.A2], c[PC.A4], c[PC.A5],
                                    c[PC.A6], c[PC.A7], c[PC.A8], c[PC.J], c[PC.PS])
    return dw, dp, da, int(clipped)


@njit(cache=True, error_model="numpy")
def rhs(w, p, a, u, tl, c, out):  # pragma: no cover - compiled
    """Write d/dt (omega, p_L, A_sv) into ``out``; return 1 if the radicand was clipped."""
    dw, dp, da, clipped = rhs_tuple(w, p, a, u, tl, c)
    out[0] = dw
    out[1] = dp
    out[2] = da
    return clipped


@njit(cache=True, forceinline=True, error_model="numpy")
def rk4_step(w, p, a, u, tl, c, h):  # pragma: no cover - compiled
    """`plant_rk4` with the coefficients of a packed array ``c`` (`PC` layout)."""
    w, p, a, clips = plant_rk4(w, p, a, u, tl, h, c[PC.A1], c[PC.A2], c[PC.A4], c[PC.A5],
                               c[PC.A6], c[PC.A7], c[PC.A8], c[PC.J], c[PC.PS])
    return w, p, a, int(clips)


# ---------------------------------------------------------------------------
# Lanes: the engine's one local array
#
# Every per-run quantity the engine touches in its sample loop sits in one array
# ``S`` of shape (N_SLOTS, lanes): row ``r``, lane ``ln``. The blocks of rows are the
# true plant's coefficients (`PC` layout from `Slot.PLANT`), the controller's model
# (from `Slot.MODEL`), the packed controller parameters (`CP` from `Slot.PARAM`), the
# controller state (`CS` from `Slot.STATE`), then the named rows of `Slot`. A lane
# loop ``for ln in range(lanes)`` over rows of ``S`` is what LLVM turns into packed
# instructions (with the rows spread over several arrays it gave up: too many
# run-time alias checks).

VECTOR = 8
"""Doubles in one vector of the lane loops: one AVX-512 register (two AVX2 ones), LLVM's
vector width forced to it (`lanes_in_one_vector`)."""

LANES = 2 * VECTOR
"""Plants advanced together by `engine_block`: two vectors of `VECTOR` lanes worked side by
side in each pass of a sample (LLVM's interleave count 2), so that one vector's divisions
and square roots run while the other's wait on their operands. The sample is one long
dependency chain (the law, then four RK4 stages, each with divisions and a square root):
with one vector the divider idled on it, and two vectors ran a plant-sample in 0.78 of
the time (benchmarks/bench_engine.py; the floors there show the same 1.35x)."""


class Slot(IntEnum):
    """Rows of a lane array (see above); the blocks first, then one row per name."""

    PLANT = 0
    MODEL = PLANT + N_PC
    PARAM = MODEL + N_PC
    STATE = PARAM + N_CPARAMS
    # plant state and per-lane constants
    W = STATE + N_CSTATE
    P = W + 1
    A = W + 2
    W_START = W + 3  # omega at the start of the sample (the metrics' truth)
    X0W = W + 4
    TS = W + 5
    H = W + 6
    REF = W + 7
    TL = W + 8
    UMAX = W + 9
    PLIM = W + 10
    G1 = W + 11  # 1 - exp(-ts / tau_1)
    G2 = W + 12  # 1 - exp(-ts / tau_2)
    EA = W + 13  # exp(-a7 ts)
    EB = W + 14  # (1 - exp(-a7 ts)) a8 / a7
    KF_R = W + 15
    F00 = W + 16
    F01 = W + 17
    F00SQ = W + 18
    F01SQ = W + 19
    F0001 = W + 20
    A2TS = W + 21
    QW = W + 22
    QT = W + 23
    H6 = W + 24  # h / 6, the RK4 step's weight
    TLJ = W + 25  # T_L / J of the true plant, the torque held (`Slot.TL`)
    TNJ = W + 26  # T_nominal / J of the controller's model (DSC's a3 term)
    # this sample
    U = W + 27
    UCMD = W + 28
    V = W + 29
    AUTH = W + 30
    CLIPS = W + 31
    # run bookkeeping
    BAD = W + 32
    N = W + 33
    ENDED = W + 34
    NEXT_EVENT = W + 35
    NEXT_REF = W + 36
    REF_J = W + 37
    NEXT_TQ = W + 38
    TQ_J = W + 39
    SEG_J = W + 40
    SEG_OUT = W + 41
    # counters (Counter order)
    N_CLIPPED = W + 42
    N_FLOORED = W + 43
    N_SATURATED = W + 44
    # run metrics: running sums and extrema
    IAE = W + 45
    ISE = W + 46
    ITAE = W + 47
    TV = W + 48
    U_PREV = W + 49
    HAS_PREV = W + 50
    U_MAX = W + 51
    N_SAT = W + 52
    V_MAX = W + 53
    V_ANY = W + 54
    LAST_E = W + 55
    LAST_REF = W + 56
    # the open segment
    SEG_ON = W + 57
    SEG_I0 = W + 58
    SEG_I1 = W + 59
    SEG_ISREF = W + 60
    SEG_Y0 = W + 61
    SEG_TARGET = W + 62
    SEG_STEP = W + 63
    SEG_SGN = W + 64
    SEG_BAND = W + 65
    SEG_T10 = W + 66
    SEG_T90 = W + 67
    SEG_MX = W + 68
    SEG_TAIL_AT = W + 69
    SEG_TAIL_ON = W + 70
    SEG_SSE = W + 71
    SEG_PEAK = W + 72
    SEG_OUT_PREV = W + 73
    SEG_OUT_EVER = W + 74
    SEG_T_AFTER = W + 75
    SEG_TQ = W + 76
    SEG_LAST10 = W + 77  # the last sample whose |error| exceeds 10 % of the peak so far
    # the tail window
    TAIL_AT = W + 78
    TAIL_ON = W + 79
    TAIL_M = W + 80
    TAIL_COUNT = W + 81
    TAIL_SUM = W + 82
    TAIL_MIN = W + 83
    TAIL_MAX = W + 84
    TAIL_H = W + 85
    TAIL_DIR = W + 86
    TAIL_EXT = W + 87
    TAIL_REV = W + 88
    TAIL_SAT = W + 89
    TAIL_CLIP = W + 90
    TAIL_AUTH = W + 91
    # this sample's measurement noise (copied in from the noise buffers)
    NW = W + 92
    NP = W + 93


N_SLOTS = Slot.NP + 1

NEVER = 1 << 62
"""An event index no run reaches."""

TAIL_WINDOW_S = 0.2
"""Length of the tail window of the `RunMetric.TAIL_*` statistics."""
TAIL_HYSTERESIS = 1e-3
"""Reversal hysteresis of the tail window, a fraction of max(|reference|, 1 rad/s)."""
SETTLING_BAND = 0.02
"""Settling band of a segment, a fraction of its step (of its reference for a torque step)."""
GROWTH_RESOLUTION = 1e-9
"""Increments of a Lyapunov function below this fraction of its peak are round-off."""


# ---------------------------------------------------------------------------
# Control laws (one definition, on a lane of a lane array)


@njit(cache=True, forceinline=True, error_model="numpy")
def switch(x: float, phi: float, mode: float) -> float:  # pragma: no cover - compiled
    """s(x): sign (mode 0), saturation of x/phi (1) or tanh(x/phi) (2)."""
    if mode == 2.0:
        return math.tanh(x / phi)
    return _switch_linear(x, phi, mode)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _switch_linear(x, phi, mode):  # pragma: no cover - compiled
    """s(x) for sign (mode 0) and saturation (1), as selects (no branch, no call)."""
    y = x / phi
    sat = 1.0 if y > 1.0 else (-1.0 if y < -1.0 else y)
    sgn = 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)
    return sgn if mode == 0.0 else sat


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _switch_lane(x, phi, mode, tanh):  # pragma: no cover - compiled
    if tanh:
        return math.tanh(x / phi)
    return _switch_linear(x, phi, mode)


@njit(cache=True, forceinline=True, error_model="numpy")
def law_step(kind, tanh, S, ln, w, p, ref, ts, started):  # pragma: no cover - compiled
    """One controller sample of lane ``ln`` of ``S``: u_cmd (before saturation) and what
    the law reports, ``(u, x1, x2, x3, alpha1, alpha2, V, T_hat, A_hat, T_hat_std,
    floored, authority)``; ``w``, ``p`` are the measured speed and pressure.
    ``started``: a constant True where every lane has run a sample already (its state
    says so too: the first-sample selects then fold away), else False.

    ``authority`` is 1.0 when the pressure surface's switching term is at its cap
    (|s(x2/phi2)| == 1, the k2 correction saturated), 0.0 otherwise and for PID.
    """
    c = Slot.STATE
    q = Slot.PARAM
    nan = math.nan
    init = S[c + CS.INIT, ln]
    first = False if started else init == 0.0
    if kind == Kind.PID:
        e = ref - w
        wprev_s = S[c + CS.WPREV, ln]  # loads before the selects: no branch in the lanes
        wprev = w if first else wprev_s
        tf = S[q + CP.TF, ln]
        # Backward-Euler derivative filter on the measurement: no kick on reference steps.
        dfilt = (tf * S[c + CS.DFILT, ln] - S[q + CP.KD, ln] * (w - wprev)) / (tf + ts)
        S[c + CS.DFILT, ln] = dfilt
        S[c + CS.WPREV, ln] = w
        S[c + CS.INIT, ln] = 1.0
        u = S[q + CP.KP, ln] * e + S[c + CS.INTEG, ln] + dfilt
        return u, w - ref, nan, nan, nan, nan, nan, nan, nan, nan, 0.0, 0.0

    m = Slot.MODEL
    a1, a2, a4, a5 = S[m + PC.A1, ln], S[m + PC.A2, ln], S[m + PC.A4, ln], S[m + PC.A5, ln]
    a6, a7, a8 = S[m + PC.A6, ln], S[m + PC.A7, ln], S[m + PC.A8, ln]
    jj, ps = S[m + PC.J, ln], S[m + PC.PS, ln]
    mode = S[q + CP.SWITCHING, ln]
    # DSC family: the torque the law uses in a3 (first sample: the initial values).
    # Every load before the selects that use it (a load under a branch keeps LLVM from
    # turning the lane loop's branches into selects, and so from vectorizing it).
    tinit = S[q + CP.TORQUE_INITIAL, ln]
    that_s, kw_s, kt_s = S[c + CS.THAT, ln], S[c + CS.KF_W, ln], S[c + CS.KF_T, ln]
    p00_s, p01_s, p11_s = S[c + CS.KF_P00, ln], S[c + CS.KF_P01, ln], S[c + CS.KF_P11, ln]
    p00_0 = S[q + CP.KF_OMEGA_MEAS, ln] ** 2
    p11_0 = S[q + CP.KF_TORQUE_P0, ln] ** 2
    that = tinit if first else that_s
    that_std = nan
    kw = w if first else kw_s
    kt = tinit if first else kt_s
    p00 = p00_0 if first else p00_s
    p01 = 0.0 if first else p01_s
    p11 = p11_0 if first else p11_s
    if kind != Kind.KFDSC:  # the filter's start values, as every DSC-family state has them
        S[c + CS.KF_W, ln] = kw
        S[c + CS.KF_T, ln] = kt
        S[c + CS.KF_P00, ln] = p00
        S[c + CS.KF_P01, ln] = p01
        S[c + CS.KF_P11, ln] = p11
    else:
        # Measurement update of the (omega, T_L) Kalman filter with the measured speed.
        s = p00 + S[Slot.KF_R, ln]
        k0 = p00 / s
        k1 = p01 / s
        innov = w - kw
        kw += k0 * innov
        kt += k1 * innov
        S[c + CS.KF_W, ln] = kw
        S[c + CS.KF_T, ln] = kt
        S[c + CS.KF_P00, ln] = (1.0 - k0) * p00
        S[c + CS.KF_P01, ln] = (1.0 - k0) * p01
        p11 = p11 - k1 * p01
        S[c + CS.KF_P11, ln] = p11
        that = kt
        that_std = math.sqrt(max(p11, 0.0))
    S[c + CS.THAT, ln] = that
    if kind == Kind.DSC:
        that = S[q + CP.TORQUE_NOMINAL, ln]
    ahat = S[c + CS.AHAT, ln]

    al1_s, al2_s = S[c + CS.ALPHA1, ln], S[c + CS.ALPHA2, ln]
    x1 = w - ref
    tj = S[Slot.TNJ, ln] if kind == Kind.DSC else that / jj  # the same quotient for DSC
    alpha1d = (a1 * w - tj - S[q + CP.K1, ln] * _switch_lane(x1, S[q + CP.PHI1, ln], mode,
                                                             tanh)) / a2
    al1 = alpha1d if first else al1_s
    dalpha1 = (alpha1d - al1) / S[q + CP.TAU1, ln]
    x2 = p - al1
    sgn = 1.0 if ahat > 0.0 else (-1.0 if ahat < 0.0 else 0.0)
    rad = ps - p * sgn
    floor = S[q + CP.RADICAND_FLOOR, ln]
    floored = 1.0 if rad < floor else 0.0
    rad = floor if rad < floor else rad
    s2 = _switch_lane(x2, S[q + CP.PHI2, ln], mode, tanh)
    alpha2d = (a4 * w + a5 * p + dalpha1 - S[q + CP.K2, ln] * s2) / (a6 * math.sqrt(rad))
    al2 = alpha2d if first else al2_s
    S[c + CS.INIT, ln] = 1.0
    dalpha2 = (alpha2d - al2) / S[q + CP.TAU2, ln]
    x3 = ahat - al2
    u = (a7 * ahat + dalpha2 - S[q + CP.K3, ln] * _switch_lane(x3, S[q + CP.PHI3, ln], mode,
                                                              tanh)) / a8
    S[c + CS.ALPHA1, ln] = al1
    S[c + CS.ALPHA2, ln] = al2
    # Filter targets for the update after the hold value is known.
    S[c + CS.KF_PPREV, ln] = p
    S[c + CS.ALPHA1_TARGET, ln] = alpha1d
    S[c + CS.ALPHA2_TARGET, ln] = alpha2d
    auth = 1.0 if abs(s2) == 1.0 else 0.0
    v = 0.5 * (x1 * x1 + x2 * x2 + x3 * x3)
    return u, x1, x2, x3, al1, al2, v, that, ahat, that_std, floored, auth


@njit(cache=True, forceinline=True, error_model="numpy")
def law_update(kind, S, ln, w, ref, u_cmd, u_held, ts):  # pragma: no cover - compiled
    """Advance lane ``ln``'s controller states over one sample with the held voltage ``u_held``."""
    c = Slot.STATE
    q = Slot.PARAM
    if kind == Kind.PID:
        e = ref - w
        S[c + CS.INTEG, ln] += ts * (S[q + CP.KI, ln] * e + S[q + CP.KAW, ln] * (u_held - u_cmd))
        return
    # Filters (19), exact ZOH step towards their targets.
    al1 = S[c + CS.ALPHA1, ln]
    al2 = S[c + CS.ALPHA2, ln]
    S[c + CS.ALPHA1, ln] = al1 + S[Slot.G1, ln] * (S[c + CS.ALPHA1_TARGET, ln] - al1)
    S[c + CS.ALPHA2, ln] = al2 + S[Slot.G2, ln] * (S[c + CS.ALPHA2_TARGET, ln] - al2)
    # Valve-area observer: model (7) under the zero-order hold, exact.
    S[c + CS.AHAT, ln] = S[Slot.EA, ln] * S[c + CS.AHAT, ln] + S[Slot.EB, ln] * u_held
    if kind == Kind.ADSC:
        x1 = w - ref
        gate = abs(x1) < S[q + CP.GATE, ln]
        dgate = S[q + CP.GAMMA, ln] * x1 / S[Slot.MODEL + PC.J, ln]
        dth = dgate if gate else 0.0
        th0 = S[c + CS.THAT, ln]
        dth -= S[q + CP.SIGMA, ln] * (th0 - S[q + CP.TORQUE_INITIAL, ln])
        th = th0 + ts * dth
        S[c + CS.THAT, ln] = min(max(th, S[q + CP.TORQUE_MIN, ln]), S[q + CP.TORQUE_MAX, ln])
    elif kind == Kind.KFDSC:
        # Time update of the (omega, T_L) filter with the measured pressure as input.
        p00, p01, p11 = S[c + CS.KF_P00, ln], S[c + CS.KF_P01, ln], S[c + CS.KF_P11, ln]
        f00, f01 = S[Slot.F00, ln], S[Slot.F01, ln]
        S[c + CS.KF_W, ln] = (f00 * S[c + CS.KF_W, ln] + f01 * S[c + CS.KF_T, ln]
                             + S[Slot.A2TS, ln] * S[c + CS.KF_PPREV, ln])
        S[c + CS.KF_P00, ln] = (S[Slot.F00SQ, ln] * p00 + S[Slot.F0001, ln] * p01
                               + S[Slot.F01SQ, ln] * p11 + S[Slot.QW, ln])
        S[c + CS.KF_P01, ln] = f00 * p01 + f01 * p11
        S[c + CS.KF_P11, ln] = p11 + S[Slot.QT, ln]


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _law_constants(S, ln, ts):  # pragma: no cover - compiled
    """The per-run constants of the laws' updates (their calls to exp, out of the loop)."""
    q = Slot.PARAM
    m = Slot.MODEL
    a1, a2, a7, a8, jj = S[m + PC.A1, ln], S[m + PC.A2, ln], S[m + PC.A7, ln], S[m + PC.A8, ln], \
        S[m + PC.J, ln]
    S[Slot.G1, ln] = 1.0 - math.exp(-ts / S[q + CP.TAU1, ln])
    S[Slot.G2, ln] = 1.0 - math.exp(-ts / S[q + CP.TAU2, ln])
    ea = math.exp(-a7 * ts)
    S[Slot.EA, ln] = ea
    S[Slot.EB, ln] = (1.0 - ea) * (a8 / a7)
    S[Slot.KF_R, ln] = max(S[q + CP.KF_OMEGA_MEAS, ln] ** 2, 1e-12)
    f00 = 1.0 - a1 * ts
    f01 = ts / jj
    S[Slot.F00, ln] = f00
    S[Slot.F01, ln] = f01
    S[Slot.F00SQ, ln] = f00 * f00
    S[Slot.F01SQ, ln] = f01 * f01
    S[Slot.F0001, ln] = 2.0 * f00 * f01
    S[Slot.A2TS, ln] = a2 * ts
    S[Slot.QW, ln] = (a2 * ts * S[q + CP.KF_PRESSURE_MEAS, ln]) ** 2 + (
        S[q + CP.KF_OMEGA_PROCESS, ln] * ts) ** 2
    S[Slot.QT, ln] = S[q + CP.KF_TORQUE_WALK, ln] ** 2 * ts
    S[Slot.TNJ, ln] = S[q + CP.TORQUE_NOMINAL, ln] / jj


@njit(cache=True, error_model="numpy", **_INNER)
def _scalar_lane(cp, cm, cs, ts):  # pragma: no cover - compiled
    ln = np.int64(0)  # not a literal: the callees' one compiled signature (the lane loops')
    S = np.zeros((N_SLOTS, 1))
    for i in range(cp.shape[0]):
        S[Slot.PARAM + i, 0] = cp[i]
    for i in range(N_PC):
        S[Slot.MODEL + i, 0] = cm[i]
    for i in range(N_CSTATE):
        S[Slot.STATE + i, 0] = cs[i]
    _law_constants(S, ln, ts)
    return S


@njit(cache=True, error_model="numpy")
def controller_step(kind, cp, cm, cs, w, p, ref, ts, internals):  # pragma: no cover
    """`law_step` on one controller given as packed arrays: return u_cmd (before
    saturation), fill ``internals`` (`Internal` layout) and advance ``cs``.

    ``cm`` is the packed model (`PC` layout, of the controller's model), ``cs`` the
    mutable controller state (zeros before a run), ``w`` and ``p`` the measured speed
    and pressure, ``ref`` the speed reference. The caller applies the saturation and
    then calls `controller_update` with the held u.
    """
    S = _scalar_lane(cp, cm, cs, ts)
    ln = np.int64(0)  # not a literal (see `_scalar_lane`)
    u, x1, x2, x3, al1, al2, v, that, ahat, that_std, floored, _auth = law_step(
        kind, cp[CP.SWITCHING] == 2.0, S, ln, w, p, ref, ts, False)
    for i in range(N_CSTATE):
        cs[i] = S[Slot.STATE + i, 0]
    internals[Internal.X1] = x1
    internals[Internal.X2] = x2
    internals[Internal.X3] = x3
    internals[Internal.ALPHA1] = al1
    internals[Internal.ALPHA2] = al2
    internals[Internal.V] = v
    internals[Internal.THAT] = that
    internals[Internal.AHAT] = ahat
    internals[Internal.THAT_STD] = that_std
    internals[Internal.FLOORED] = floored
    return u


@njit(cache=True, error_model="numpy")
def controller_update(kind, cp, cm, cs, w, ref, u_cmd, u_held, ts):  # pragma: no cover
    """`law_update` on one controller given as packed arrays (advances ``cs``)."""
    S = _scalar_lane(cp, cm, cs, ts)
    ln = np.int64(0)  # not a literal (see `_scalar_lane`)
    law_update(kind, S, ln, w, ref, u_cmd, u_held, ts)
    for i in range(N_CSTATE):
        cs[i] = S[Slot.STATE + i, 0]


# ---------------------------------------------------------------------------
# Metrics: one definition, fed sample by sample (by the engine's loop, or by
# `trace_metrics` from a logged run)


class RunMetric(IntEnum):
    """Per-run metrics, named as in `analysis.metrics.RunMetrics`."""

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
    TAIL_MEAN_ERROR_RAD_S = 11
    TAIL_MIN_ERROR_RAD_S = 12
    TAIL_MAX_ERROR_RAD_S = 13
    TAIL_REFERENCE_RAD_S = 14
    TAIL_REVERSALS = 15
    TAIL_SATURATED_SAMPLES = 16
    TAIL_RADICAND_CLIPPED_SAMPLES = 17
    TAIL_AUTHORITY_SAMPLES = 18


class SegmentMetric(IntEnum):
    """Per-segment metrics, named as in `analysis.metrics.SegmentMetrics`."""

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
"""Rows of a logged run."""
N_RUN_METRICS = len(RunMetric)
N_SEGMENT_METRICS = len(SegmentMetric)


@njit(cache=True, error_model="numpy", **_INNER)
def _round_half_even(x):  # pragma: no cover - compiled
    """Python's ``round(x)`` for a float (ties to even)."""
    f = math.floor(x)
    d = x - f
    if d > 0.5 or (d == 0.5 and f % 2.0 != 0.0):
        f += 1.0
    return int(f)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _time(tarr, k, ts):  # pragma: no cover - compiled
    """The time of sample ``k``: ``tarr[k]`` of a logged run, else ``k * ts`` (the loop's)."""
    return tarr[k] if tarr.shape[0] > 0 else k * ts


@njit(cache=True, error_model="numpy", **_INNER)
def metrics_begin(S, ln, n, ts, last_ref):  # pragma: no cover - compiled
    """Reset lane ``ln``'s metric sums for a run of ``n`` samples whose reference ends at
    ``last_ref``; place its tail window."""
    nan = math.nan
    for r in range(Slot.IAE, N_SLOTS):
        S[r, ln] = 0.0
    S[Slot.V_MAX, ln] = -math.inf
    S[Slot.LAST_E, ln] = nan
    S[Slot.LAST_REF, ln] = nan
    S[Slot.N, ln] = n
    m = max(1, min(n, _round_half_even(TAIL_WINDOW_S / ts)))
    S[Slot.TAIL_M, ln] = m
    S[Slot.TAIL_AT, ln] = n - m
    S[Slot.TAIL_MIN, ln] = math.inf
    S[Slot.TAIL_MAX, ln] = -math.inf
    S[Slot.TAIL_H, ln] = TAIL_HYSTERESIS * max(abs(last_ref), 1.0)
    S[Slot.SEG_TAIL_AT, ln] = NEVER


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _metrics_run(S, ln, k, t, w, r, u, ucmd, v, started):  # pragma: no cover - compiled
    """The run's sums and the open segment's part of `metrics_sample` (sample ``k`` at
    time ``t``); returns (omega - omega_ref, u_max) for its tail window's part
    (`_metrics_tail`). ``started``: a constant True where every lane has a sample scored
    already."""
    # Every load before the selects that use it, `&`/`|` for `and`/`or`: no branch in
    # the lane loop (see `law_step`).
    e = r - w
    ae = abs(e)
    S[Slot.IAE, ln] += ae
    S[Slot.ISE, ln] += e * e
    S[Slot.ITAE, ln] += t * ae
    has_prev = True if started else S[Slot.HAS_PREV, ln] != 0.0
    dtv = abs(u - S[Slot.U_PREV, ln])
    S[Slot.TV, ln] += dtv if has_prev else 0.0
    S[Slot.U_PREV, ln] = u
    S[Slot.HAS_PREV, ln] = 1.0
    S[Slot.U_MAX, ln] = max(S[Slot.U_MAX, ln], abs(u))
    umax = S[Slot.UMAX, ln]
    S[Slot.N_SAT, ln] += 1.0 if abs(ucmd) > umax else 0.0
    vok = v == v
    vmax = S[Slot.V_MAX, ln]
    vany = S[Slot.V_ANY, ln]
    vmax_new = max(vmax, v)
    S[Slot.V_MAX, ln] = vmax_new if vok else vmax
    S[Slot.V_ANY, ln] = 1.0 if vok else vany
    S[Slot.LAST_E, ln] = e
    S[Slot.LAST_REF, ln] = r
    # the open segment
    err = w - r
    aerr = abs(err)
    on = S[Slot.SEG_ON, ln] != 0.0
    frac = (w - S[Slot.SEG_Y0, ln]) / S[Slot.SEG_STEP, ln]
    t10 = S[Slot.SEG_T10, ln]
    t90 = S[Slot.SEG_T90, ln]
    S[Slot.SEG_T10, ln] = t if (on & (t10 != t10) & (frac >= 0.1)) else t10
    S[Slot.SEG_T90, ln] = t if (on & (t90 != t90) & (frac >= 0.9)) else t90
    d = (w - S[Slot.SEG_TARGET, ln]) * S[Slot.SEG_SGN, ln]
    mx = S[Slot.SEG_MX, ln]
    S[Slot.SEG_MX, ln] = d if (on & ((d > mx) | (d != d))) else mx
    seg_tail = S[Slot.SEG_TAIL_ON, ln] != 0.0
    S[Slot.SEG_SSE, ln] += -err if (on & seg_tail) else 0.0
    pk = S[Slot.SEG_PEAK, ln]
    pk = aerr if (on & ((aerr > pk) | (aerr != aerr))) else pk
    S[Slot.SEG_PEAK, ln] = pk
    # The last sample beyond 10 % of the peak so far is the last beyond 10 % of the final
    # peak: the sample that set the final peak is beyond it, and from there on the two
    # thresholds are one (`segment_close`; a trace searched backwards once).
    last10 = S[Slot.SEG_LAST10, ln]
    S[Slot.SEG_LAST10, ln] = k if (on & (aerr > 0.1 * pk)) else last10
    out = on & (aerr > S[Slot.SEG_BAND, ln])
    out_prev = S[Slot.SEG_OUT_PREV, ln] != 0.0
    t_after = S[Slot.SEG_T_AFTER, ln]
    out_ever = S[Slot.SEG_OUT_EVER, ln]
    S[Slot.SEG_T_AFTER, ln] = t if out_prev else t_after
    S[Slot.SEG_OUT_PREV, ln] = 1.0 if out else 0.0
    S[Slot.SEG_OUT_EVER, ln] = 1.0 if out else out_ever
    return err, umax


@njit(cache=True, forceinline=True, error_model="numpy")
def metrics_sample(S, ln, k, t, w, r, u, ucmd, v, auth, clipped):  # pragma: no cover - compiled
    """Add sample ``k`` (time ``t``, true speed ``w``, reference ``r``, held and commanded
    voltage, Lyapunov value, authority and clipped flags) to lane ``ln``'s sums."""
    err, umax = _metrics_run(S, ln, k, t, w, r, u, ucmd, v, False)
    _metrics_tail(S, ln, err, ucmd, umax, auth, clipped)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _metrics_tail(S, ln, err, ucmd, umax, auth, clipped):  # pragma: no cover - compiled
    """The tail window's part of `metrics_sample` (``err`` = omega - omega_ref). Before
    the window opens (`Slot.TAIL_ON` 0) it leaves every row as it is: a loop whose lanes
    are all before their windows leaves it out (`_samples_one_step`)."""
    # the tail window: e_k = omega - omega_ref; reversals with hysteresis
    ton = S[Slot.TAIL_ON, ln] != 0.0
    first = S[Slot.TAIL_COUNT, ln] == 0.0
    S[Slot.TAIL_COUNT, ln] += 1.0 if ton else 0.0
    S[Slot.TAIL_SUM, ln] += err if ton else 0.0
    tmin = S[Slot.TAIL_MIN, ln]
    tmax = S[Slot.TAIL_MAX, ln]
    tmin_new = min(tmin, err)
    tmax_new = max(tmax, err)
    S[Slot.TAIL_MIN, ln] = tmin_new if ton else tmin
    S[Slot.TAIL_MAX, ln] = tmax_new if ton else tmax
    S[Slot.TAIL_SAT, ln] += 1.0 if (ton & (abs(ucmd) >= umax)) else 0.0
    S[Slot.TAIL_CLIP, ln] += 1.0 if (ton & (clipped != 0.0)) else 0.0
    S[Slot.TAIL_AUTH, ln] += 1.0 if (ton & (auth != 0.0)) else 0.0
    h = S[Slot.TAIL_H, ln]
    dirn = S[Slot.TAIL_DIR, ln]
    ext = S[Slot.TAIL_EXT, ln]
    up = err - ext > h
    down = ext - err > h
    # direction 0 (none yet): the first move beyond h sets it; +1: a new maximum
    # extends, a fall of more than h from it reverses; -1 the mirror image.
    rising = dirn > 0.0
    falling = dirn < 0.0
    extend = (rising & (err > ext)) | (falling & (err < ext))
    turn = (rising & down) | (falling & up)
    start = (dirn == 0.0) & (up | down)
    new_dir = (1.0 if up else -1.0) if (start | turn) else dirn
    new_ext = err if (first | extend | turn | start) else ext
    S[Slot.TAIL_DIR, ln] = new_dir if (ton & (not first)) else (0.0 if ton else dirn)
    S[Slot.TAIL_EXT, ln] = new_ext if ton else ext
    S[Slot.TAIL_REV, ln] += 1.0 if (ton & (not first) & turn) else 0.0


@njit(cache=True, error_model="numpy", **_INNER)
def segment_open(S, ln, i0, i1, t0, y0, target, torque, is_ref, band_frac):  # pragma: no cover
    """Open lane ``ln``'s segment of samples [i0, i1) (first sample at ``t0``)."""
    nan = math.nan
    step = target - y0
    S[Slot.SEG_ON, ln] = 1.0
    S[Slot.SEG_I0, ln] = i0
    S[Slot.SEG_I1, ln] = i1
    S[Slot.SEG_ISREF, ln] = 1.0 if is_ref else 0.0
    S[Slot.SEG_Y0, ln] = y0
    S[Slot.SEG_TARGET, ln] = target
    S[Slot.SEG_STEP, ln] = step
    S[Slot.SEG_SGN, ln] = 1.0 if step > 0.0 else -1.0
    S[Slot.SEG_BAND, ln] = band_frac * abs(step) if (is_ref and abs(step) > 0.0) \
        else band_frac * abs(target)
    S[Slot.SEG_T10, ln] = nan
    S[Slot.SEG_T90, ln] = nan
    S[Slot.SEG_MX, ln] = -math.inf
    tail = max(1, _round_half_even(0.1 * (i1 - i0)))
    S[Slot.SEG_TAIL_AT, ln] = i1 - tail
    S[Slot.SEG_TAIL_ON, ln] = 1.0 if i1 - tail <= i0 else 0.0
    S[Slot.SEG_SSE, ln] = 0.0
    S[Slot.SEG_PEAK, ln] = -math.inf
    S[Slot.SEG_OUT_PREV, ln] = 0.0
    S[Slot.SEG_OUT_EVER, ln] = 0.0
    S[Slot.SEG_T_AFTER, ln] = t0
    S[Slot.SEG_TQ, ln] = torque
    S[Slot.SEG_LAST10, ln] = -1.0


@njit(cache=True, error_model="numpy", **_INNER)
def segment_close(S, ln, tarr, ts, out):  # pragma: no cover - compiled
    """Write lane ``ln``'s open segment into ``out`` (`SegmentMetric` order) and close it."""
    nan = math.nan
    i0 = int(S[Slot.SEG_I0, ln])
    i1 = int(S[Slot.SEG_I1, ln])
    is_ref = S[Slot.SEG_ISREF, ln] != 0.0
    step = S[Slot.SEG_STEP, ln]
    t0 = _time(tarr, i0, ts)
    rise = nan
    overshoot = nan
    if is_ref and abs(step) > 0.0:
        if S[Slot.SEG_T10, ln] == S[Slot.SEG_T10, ln] and S[Slot.SEG_T90, ln] == S[Slot.SEG_T90, ln]:
            rise = S[Slot.SEG_T90, ln] - S[Slot.SEG_T10, ln]
        mx = S[Slot.SEG_MX, ln]
        overshoot = (mx if mx > 0.0 else 0.0) / abs(step) * 100.0
    if S[Slot.SEG_OUT_EVER, ln] == 0.0:
        t_in = 0.0
    elif S[Slot.SEG_OUT_PREV, ln] != 0.0:
        t_in = nan
    else:
        t_in = S[Slot.SEG_T_AFTER, ln] - t0
    peak = nan
    recovery = nan
    rec10 = nan
    if not is_ref:
        peak = S[Slot.SEG_PEAK, ln]
        recovery = t_in
        if peak > 0.0:
            # the last sample whose |error| exceeds 10 % of the peak (`_metrics_run`); an
            # infinite peak has none (nothing exceeds a tenth of it)
            last = int(S[Slot.SEG_LAST10, ln]) if peak < math.inf else -1
            if last < 0:
                rec10 = 0.0
            elif last < i1 - 1:
                rec10 = _time(tarr, last + 1, ts) - t0
    tail = max(1, _round_half_even(0.1 * (i1 - i0)))
    out[SegmentMetric.START_S] = t0
    out[SegmentMetric.END_S] = _time(tarr, i1 - 1, ts) + ts
    out[SegmentMetric.TARGET_RAD_S] = S[Slot.SEG_TARGET, ln]
    out[SegmentMetric.STEP_RAD_S] = step
    out[SegmentMetric.TORQUE_NM] = S[Slot.SEG_TQ, ln]
    out[SegmentMetric.RISE_TIME_S] = rise
    out[SegmentMetric.OVERSHOOT_PCT] = overshoot
    out[SegmentMetric.SETTLING_TIME_S] = t_in
    out[SegmentMetric.STEADY_STATE_ERROR_RAD_S] = S[Slot.SEG_SSE, ln] / tail
    out[SegmentMetric.PEAK_DEVIATION_RAD_S] = peak
    out[SegmentMetric.RECOVERY_TIME_S] = recovery
    out[SegmentMetric.RECOVERY_10PCT_S] = rec10
    S[Slot.SEG_ON, ln] = 0.0
    S[Slot.SEG_TAIL_ON, ln] = 0.0
    S[Slot.SEG_TAIL_AT, ln] = NEVER


@njit(cache=True, error_model="numpy", **_INNER)
def metrics_end(S, ln, vt, ts, growth, out):  # pragma: no cover - compiled
    """Lane ``ln``'s run metrics into ``out`` (`RunMetric` order); ``vt[k]`` is V of its
    sample k (the growth threshold is a fraction of its peak, known only now; the engine's
    V trace is lane-major, so that a lane's is one contiguous row)."""
    nan = math.nan
    n = int(S[Slot.N, ln])
    out[:] = nan
    out[RunMetric.SAMPLES] = n
    out[RunMetric.DURATION_S] = n * ts
    if n < 2:
        return
    dvpos = nan
    if S[Slot.V_ANY, ln] != 0.0:
        thr = growth * S[Slot.V_MAX, ln]
        grow = 0
        for k in range(n - 1):
            grow += 1 if vt[k + 1] - vt[k] > thr else 0
        dvpos = grow / (n - 1)
    final_ref = S[Slot.LAST_REF, ln]
    final_err = S[Slot.LAST_E, ln]
    out[RunMetric.DURATION_S] = (n - 1) * ts
    out[RunMetric.IAE] = S[Slot.IAE, ln] * ts
    out[RunMetric.ISE] = S[Slot.ISE, ln] * ts
    out[RunMetric.ITAE] = S[Slot.ITAE, ln] * ts
    out[RunMetric.U_TOTAL_VARIATION_V] = S[Slot.TV, ln]
    out[RunMetric.U_MAX_ABS_V] = S[Slot.U_MAX, ln]
    out[RunMetric.SATURATED_FRACTION] = S[Slot.N_SAT, ln] / n
    out[RunMetric.DV_DT_POSITIVE_FRACTION] = dvpos
    out[RunMetric.FINAL_ERROR_RAD_S] = final_err
    out[RunMetric.FINAL_ERROR_PCT] = (abs(final_err) / abs(final_ref) * 100.0
                                      if final_ref != 0.0 else nan)
    out[RunMetric.TAIL_MEAN_ERROR_RAD_S] = S[Slot.TAIL_SUM, ln] / S[Slot.TAIL_M, ln]
    out[RunMetric.TAIL_MIN_ERROR_RAD_S] = S[Slot.TAIL_MIN, ln]
    out[RunMetric.TAIL_MAX_ERROR_RAD_S] = S[Slot.TAIL_MAX, ln]
    out[RunMetric.TAIL_REFERENCE_RAD_S] = final_ref
    out[RunMetric.TAIL_REVERSALS] = S[Slot.TAIL_REV, ln]
    out[RunMetric.TAIL_SATURATED_SAMPLES] = S[Slot.TAIL_SAT, ln]
    out[RunMetric.TAIL_RADICAND_CLIPPED_SAMPLES] = S[Slot.TAIL_CLIP, ln]
    out[RunMetric.TAIL_AUTHORITY_SAMPLES] = S[Slot.TAIL_AUTH, ln]


@njit(cache=True, error_model="numpy", **_INNER)
def _segment_events(S, ln, k, seg_idx, seg_isref, nseg, y0, target, torque, tarr, ts, band_frac,
                    sout, skind):  # pragma: no cover - compiled
    """Lane ``ln`` at sample ``k``: close the open segment if it ends here, open those
    that start here (a segment of fewer than two samples is skipped), start the
    steady-state tail of the open one."""
    n = int(S[Slot.N, ln])
    j = int(S[Slot.SEG_J, ln])
    if S[Slot.SEG_ON, ln] != 0.0 and int(S[Slot.SEG_I1, ln]) == k:
        segment_close(S, ln, tarr, ts, sout[int(S[Slot.SEG_OUT, ln])])
        skind[int(S[Slot.SEG_OUT, ln])] = SegmentKind.REFERENCE if S[Slot.SEG_ISREF, ln] != 0.0 \
            else SegmentKind.TORQUE
        S[Slot.SEG_OUT, ln] += 1.0
    while j < nseg and seg_idx[j] == k and k < n:
        i1 = seg_idx[j + 1] if j + 1 < nseg and seg_idx[j + 1] < n else n
        if i1 - k >= 2:
            segment_open(S, ln, k, i1, _time(tarr, k, ts), y0, target, torque, seg_isref[j],
                         band_frac)
        j += 1
    S[Slot.SEG_J, ln] = j
    if S[Slot.SEG_ON, ln] != 0.0 and int(S[Slot.SEG_TAIL_AT, ln]) == k:
        S[Slot.SEG_TAIL_ON, ln] = 1.0
    if int(S[Slot.TAIL_AT, ln]) == k:
        S[Slot.TAIL_ON, ln] = 1.0


@njit(cache=True, error_model="numpy", **_INNER)
def _next_metric_event(S, ln, seg_idx, nseg, k):  # pragma: no cover - compiled
    """The next sample after ``k`` at which lane ``ln``'s metric bookkeeping changes."""
    nxt = int(S[Slot.N, ln])
    j = int(S[Slot.SEG_J, ln])
    if j < nseg and seg_idx[j] > k:
        nxt = min(nxt, seg_idx[j])
    if S[Slot.SEG_ON, ln] != 0.0:
        nxt = min(nxt, int(S[Slot.SEG_I1, ln]))
        ta = int(S[Slot.SEG_TAIL_AT, ln])
        if ta > k:
            nxt = min(nxt, ta)
    if int(S[Slot.TAIL_AT, ln]) > k:
        nxt = min(nxt, int(S[Slot.TAIL_AT, ln]))
    return nxt


@njit(cache=True, error_model="numpy")
def authority(kind, cp, x2, out):  # pragma: no cover - compiled
    """The law's authority flag (`law_step`) of each sample from its logged x2."""
    tanh = cp[CP.SWITCHING] == 2.0
    for k in range(x2.shape[0]):
        s2 = _switch_lane(x2[k], cp[CP.PHI2], cp[CP.SWITCHING], tanh)
        out[k] = 1.0 if (kind != Kind.PID and abs(s2) == 1.0) else 0.0


@njit(cache=True, error_model="numpy")
def trace_metrics(t, w, ref, tq, u, ucmd, v, auth, clipped, ts, umax, y0, seg_idx, seg_isref,
                  band_frac, growth, mout, sout, skind):  # pragma: no cover - compiled
    """The metrics of a logged run (`metrics_sample` over its samples) into ``mout``,
    ``sout``, ``skind``: what the engine computes in its loop, from the channels."""
    n = t.shape[0]
    nseg = seg_idx.shape[0]
    S = np.zeros((N_SLOTS, 1))
    sout[:, :] = math.nan
    skind[:] = SegmentKind.NONE
    S[Slot.UMAX, 0] = umax
    ln = np.int64(0)  # not a literal (see `_scalar_lane`)
    metrics_begin(S, ln, n, ts, ref[n - 1] if n > 0 else 0.0)
    if n >= 2:
        k = np.int64(0)  # not a literal: one compiled signature of the callees
        while k <= n:
            prev = y0 if k == 0 else ref[k - 1]
            if k < n:
                _segment_events(S, ln, k, seg_idx, seg_isref, nseg, prev, ref[k], tq[k], t, ts,
                                band_frac, sout, skind)
            else:
                _segment_events(S, ln, k, seg_idx, seg_isref, nseg, prev, 0.0, 0.0, t, ts,
                                band_frac, sout, skind)
                break
            k1 = _next_metric_event(S, ln, seg_idx, nseg, k)
            for kk in range(k, k1):
                metrics_sample(S, ln, kk, t[kk], w[kk], ref[kk], u[kk], ucmd[kk], v[kk],
                               auth[kk], clipped[kk])
            k = k1
    metrics_end(S, ln, v, ts, growth, mout)


# ---------------------------------------------------------------------------
# The engine: lanes of runs in lockstep


class RunInputs(NamedTuple):
    """A block's runs, packed (one row per run; `ehvs_analysis.sweep.engine.pack_runs`)."""

    kind: np.ndarray  # int64 (m,), `Kind`
    param: np.ndarray  # (m, N_CPARAMS), `CP` layout
    model: np.ndarray  # (m, N_PC), the controller's model, `PC` layout
    plant: np.ndarray  # (m, N_PC), the true plant, `PC` layout
    x0: np.ndarray  # (m, 3)
    n: np.ndarray  # int64 (m,), samples
    substeps: np.ndarray  # int64 (m,)
    ts: np.ndarray  # (m,), sample time


class Profiles(NamedTuple):
    """Step profiles of each run's scenario (rows padded; ``*_len`` entries valid)."""

    ref_t: np.ndarray
    ref_v: np.ndarray
    ref_len: np.ndarray
    tq_t: np.ndarray
    tq_v: np.ndarray
    tq_len: np.ndarray


class SegmentStarts(NamedTuple):
    """Each run's segment start samples (sorted) and whether a reference step opened them."""

    index: np.ndarray  # int64 (m, k)
    is_ref: np.ndarray  # bool (m, k)
    count: np.ndarray  # int64 (m,)


class Noise(NamedTuple):
    """Measurement noise: row ``row[i]`` of ``omega``/``pressure`` (-1: none) for run i."""

    row: np.ndarray
    omega: np.ndarray
    pressure: np.ndarray


class Scores(NamedTuple):
    """What the engine writes per run."""

    metrics: np.ndarray  # (m, N_RUN_METRICS)
    segments: np.ndarray  # (m, k, N_SEGMENT_METRICS)
    segment_kind: np.ndarray  # int64 (m, k)
    bad: np.ndarray  # int64 (m,): first bad sample, -1 if none
    counters: np.ndarray  # int64 (m, len(Counter))


@njit(cache=True, error_model="numpy", **_INNER)
def _first_sample(thr, ts, off, lo, hi):  # pragma: no cover - compiled
    """The first k in [lo, hi] with ``thr <= (k * ts + off) + 1e-12`` (the loop's test), or hi."""
    if not (thr <= (hi * ts + off) + 1e-12):
        return hi
    while lo < hi:
        mid = (lo + hi) // 2
        if thr <= (mid * ts + off) + 1e-12:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, error_model="numpy", **_INNER)
def _lane_setup(S, ln, i, runs, prof, band_frac):  # pragma: no cover - compiled
    """Load run ``i`` into lane ``ln`` of ``S`` (zero controller state, first reference)."""
    ts = runs.ts[i]
    for r in range(N_CPARAMS):
        S[Slot.PARAM + r, ln] = runs.param[i, r] if r < runs.param.shape[1] else 0.0
    for r in range(N_PC):
        S[Slot.PLANT + r, ln] = runs.plant[i, r]
        S[Slot.MODEL + r, ln] = runs.model[i, r]
    for r in range(N_CSTATE):
        S[Slot.STATE + r, ln] = 0.0
    _law_constants(S, ln, ts)
    S[Slot.W, ln] = runs.x0[i, 0]
    S[Slot.P, ln] = runs.x0[i, 1]
    S[Slot.A, ln] = runs.x0[i, 2]
    S[Slot.X0W, ln] = runs.x0[i, 0]
    S[Slot.TS, ln] = ts
    S[Slot.H, ln] = ts / runs.substeps[i]
    S[Slot.H6, ln] = S[Slot.H, ln] / 6.0
    S[Slot.UMAX, ln] = runs.plant[i, PC.UMAX]
    S[Slot.PLIM, ln] = PRESSURE_LIMIT_FACTOR * runs.plant[i, PC.PS]
    S[Slot.BAD, ln] = -1.0
    S[Slot.ENDED, ln] = 0.0
    S[Slot.N_CLIPPED, ln] = 0.0
    S[Slot.N_FLOORED, ln] = 0.0
    S[Slot.N_SATURATED, ln] = 0.0
    n = runs.n[i]
    # the reference at the last sample (the tail window's hysteresis scale)
    nr = prof.ref_len[i]
    jl = 0
    while jl + 1 < nr and prof.ref_t[i, jl + 1] <= (n - 1) * ts + 1e-12:
        jl += 1
    metrics_begin(S, ln, n, ts, prof.ref_v[i, jl])
    S[Slot.REF, ln] = prof.ref_v[i, 0]
    S[Slot.REF_J, ln] = 0.0
    S[Slot.NEXT_REF, ln] = _first_sample(prof.ref_t[i, 1], ts, 0.0, 0, NEVER) if nr > 1 else NEVER
    S[Slot.TQ_J, ln] = 0.0
    _hold_torque(S, ln, prof.tq_v[i, 0])
    S[Slot.SEG_J, ln] = 0.0
    S[Slot.SEG_OUT, ln] = 0.0


@njit(cache=True, error_model="numpy", **_INNER)
def _next_torque(S, ln, i, prof, runs, k):  # pragma: no cover - compiled
    """The first sample from ``k`` within which run i's next torque step takes effect."""
    j = int(S[Slot.TQ_J, ln])
    if j + 1 >= prof.tq_len[i]:
        return NEVER
    off = (runs.substeps[i] - 1) * S[Slot.H, ln]
    return _first_sample(prof.tq_t[i, j + 1], S[Slot.TS, ln], off, k, NEVER)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _hold_torque(S, ln, tl):  # pragma: no cover - compiled
    """Lane ``ln`` holds the load torque ``tl`` (`Slot.TL`) and its T_L / J (`Slot.TLJ`, the
    quotient `plant_rk4_q` takes; the lane's true-plant J is loaded before)."""
    S[Slot.TL, ln] = tl
    S[Slot.TLJ, ln] = tl / S[Slot.PLANT + PC.J, ln]


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _torque_at(S, ln, i, prof, tj):  # pragma: no cover - compiled
    """Advance lane ln's torque pointer to time ``tj`` (the loop's rule); the torque."""
    j = int(S[Slot.TQ_J, ln])
    while j + 1 < prof.tq_len[i] and prof.tq_t[i, j + 1] <= tj + 1e-12:
        j += 1
    S[Slot.TQ_J, ln] = j
    _hold_torque(S, ln, prof.tq_v[i, j])
    return prof.tq_v[i, j]


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _lane_control(S, ln, k, kind, tanh, started):  # pragma: no cover - compiled
    """Lane ``ln`` at sample ``k``: check its state (the first bad sample into `Slot.BAD`),
    measure it (the noise of `Slot.NW`, `Slot.NP`), run the law (`law_step`, ``started``
    as there) and hold the voltage, counting saturated and floored samples. Returns
    (ts, omega, p_L, A_sv, omega and p_L measured, the reference, the held u, what
    `law_step` returned)."""
    ts = S[Slot.TS, ln]
    w, p, a = S[Slot.W, ln], S[Slot.P, ln], S[Slot.A, ln]
    # `&` and `|`, not `and` and `or`: no short-circuit branch in the lane loop
    finite = math.isfinite(w) & math.isfinite(p) & math.isfinite(a)
    fail = (not finite) | (abs(w) > OMEGA_LIMIT_RAD_S) | (abs(p) > S[Slot.PLIM, ln])
    wm = w + S[Slot.NW, ln]
    pm = p + S[Slot.NP, ln]
    r = S[Slot.REF, ln]
    law = law_step(kind, tanh, S, ln, wm, pm, r, ts, started)
    u_cmd = law[0]
    fail = fail | (not math.isfinite(u_cmd))
    bad = S[Slot.BAD, ln]
    S[Slot.BAD, ln] = k if (fail & (bad < 0.0)) else bad
    umax = S[Slot.UMAX, ln]
    u = min(max(u_cmd, -umax), umax)
    S[Slot.N_SATURATED, ln] += 1.0 if u != u_cmd else 0.0
    S[Slot.N_FLOORED, ln] += law[10]
    return ts, w, p, a, wm, pm, r, u, law


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _log_sample(log, k, ts, w, r, p, a, u, wm, pm, law):  # pragma: no cover - compiled
    """Log sample ``k``'s channels (all but the torque and the clipped count, which the
    RK4 step knows): true and measured state, reference, voltages, what the law
    reported (`law_step`), the authority flag."""
    u_cmd, x1, x2, x3, al1, al2, v, that, ahat, that_std, _, auth = law
    log[Row.t_s, k] = k * ts
    log[Row.omega_rad_s, k] = w
    log[Row.omega_ref_rad_s, k] = r
    log[Row.p_load_pa, k] = p
    log[Row.valve_area_m2, k] = a
    log[Row.u_v, k] = u
    log[Row.u_cmd_v, k] = u_cmd
    log[Row.omega_meas_rad_s, k] = wm
    log[Row.p_load_meas_pa, k] = pm
    log[Row.x1, k] = x1
    log[Row.x2, k] = x2
    log[Row.x3, k] = x3
    log[Row.alpha_1, k] = al1
    log[Row.alpha_2, k] = al2
    log[Row.lyapunov_v, k] = v
    log[Row.torque_hat_nm, k] = that
    log[Row.torque_hat_std_nm, k] = that_std
    log[Row.valve_area_hat_m2, k] = ahat
    log[N_ROWS + 1, k] = auth


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _noise_in(S, nw, npr, k):  # pragma: no cover - compiled
    """Sample ``k``'s measurement noise into the noise rows of ``S``."""
    for ln in range(S.shape[1]):
        S[Slot.NW, ln] = nw[k, ln]
        S[Slot.NP, ln] = npr[k, ln]


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _samples(S, k0, k1, kind, tanh, nsub, general, rows, prof, nw, npr, vtr, log, log_on,
             stop, score):  # pragma: no cover - compiled
    """Advance every lane of ``S`` by samples ``k0`` to ``k1 - 1``: check, measure,
    control, hold, update, integrate, score. ``general``: look the torque up at every RK4
    step (samples in which a step takes effect); otherwise every lane's torque is
    `Slot.TL`. ``stop``: return at lane 0's first bad sample. Returns True if stopped.
    ``score``: add each sample to the running metrics (`metrics_sample`; a logged run
    is scored from its channels instead, so `engine_one` leaves them out).

    The sample loop is inside: a call per sample, passing a dozen arrays, cost more
    than the sample (their reference counts, taken and dropped at every call)."""
    lanes = S.shape[1]
    for k in range(k0, k1):
        # The lane loops touch ``S`` alone (other arrays in them cost LLVM a run-time
        # overlap check per array and row, and past its limit it does not vectorize): the
        # noise is copied in first, the V trace copied out last.
        _noise_in(S, nw, npr, k)
        for ln in range(lanes):
            ts, w, p, a, wm, pm, r, u, law = _lane_control(S, ln, k, kind, tanh, False)
            u_cmd, v, auth = law[0], law[6], law[11]
            S[Slot.W_START, ln] = w
            S[Slot.U, ln] = u
            S[Slot.UCMD, ln] = u_cmd
            S[Slot.V, ln] = v
            S[Slot.AUTH, ln] = auth
            S[Slot.CLIPS, ln] = 0.0
            if log_on:
                _log_sample(log, k, ts, w, r, p, a, u, wm, pm, law)
            law_update(kind, S, ln, wm, r, u_cmd, u, ts)
        c = Slot.PLANT
        for j in range(nsub):
            for ln in range(lanes):
                h = S[Slot.H, ln]
                if general:
                    tl = _torque_at(S, ln, rows[ln], prof, k * S[Slot.TS, ln] + j * h)
                else:
                    tl = S[Slot.TL, ln]
                if log_on and j == 0:
                    log[Row.torque_nm, k] = tl
                w, p, a, clips = plant_rk4(S[Slot.W, ln], S[Slot.P, ln], S[Slot.A, ln], S[Slot.U, ln], tl,
                                           h, S[c + PC.A1, ln], S[c + PC.A2, ln], S[c + PC.A4, ln],
                                           S[c + PC.A5, ln], S[c + PC.A6, ln], S[c + PC.A7, ln],
                                           S[c + PC.A8, ln], S[c + PC.J, ln], S[c + PC.PS, ln])
                S[Slot.W, ln] = w
                S[Slot.P, ln] = p
                S[Slot.A, ln] = a
                S[Slot.CLIPS, ln] += clips
        for ln in range(lanes):
            clips = S[Slot.CLIPS, ln]
            S[Slot.N_CLIPPED, ln] += clips
            w = S[Slot.W_START, ln]
            r = S[Slot.REF, ln]
            v = S[Slot.V, ln]
            if log_on:
                log[N_ROWS, k] = clips
            if score:
                metrics_sample(S, ln, k, k * S[Slot.TS, ln], w, r, S[Slot.U, ln],
                               S[Slot.UCMD, ln], v, S[Slot.AUTH, ln], clips)
        for ln in range(lanes):
            vtr[ln, k] = S[Slot.V, ln]
        if stop and S[Slot.BAD, 0] >= 0.0:
            return True
    return False


@njit(cache=True, error_model="numpy", **_INNER)
def _any_open(S, row):  # pragma: no cover - compiled
    """Whether row ``row`` of ``S`` is nonzero in some lane."""
    for ln in range(S.shape[1]):
        if S[row, ln] != 0.0:
            return True
    return False


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _samples_one_step(S, k0, k1, kind, tanh, nw, npr, vtr, tail, noisy):
    # pragma: no cover - compiled
    """`_samples` of the samples between events (the torque held, nothing logged, every
    sample scored) for one RK4 step a sample, in one lane loop: check, measure, control,
    hold, update, integrate and score a lane in turn, its values in registers between
    the stages instead of rows of ``S`` (the rows `_samples` passes from stage to stage,
    `Slot.U` to `Slot.CLIPS`, are written anew by each sample that reads them; V's is
    kept for the trace). The same operations on each lane as `_samples`,
    in the same order (the same bits). ``tail``: some lane's tail window is open; when
    none is, the window's bookkeeping (which would leave every row as it is) is left
    out.

    ``noisy``: some lane has measurement noise; otherwise the noise rows of ``S`` hold
    zeros throughout and nothing is copied. The noise of the next sample is copied in at
    the end of a sample: copied in at its start, its eight scalar stores were read at once
    by the lane loop's first vector load, which the core cannot forward from them (it waits
    for them to reach the cache)."""
    c = Slot.PLANT
    if noisy:
        _noise_in(S, nw, npr, k0)
    for k in range(k0, k1):
        for ln in range(LANES):
            ts, w, p, a, wm, _, r, u, law = _lane_control(S, ln, k, kind, tanh, True)
            u_cmd, v, auth = law[0], law[6], law[11]
            law_update(kind, S, ln, wm, r, u_cmd, u, ts)
            w1, p1, a1, c1 = plant_rk4_q(w, p, a, u, S[Slot.TLJ, ln], S[Slot.H, ln],
                                         S[Slot.H6, ln], S[c + PC.A1, ln], S[c + PC.A2, ln],
                                         S[c + PC.A4, ln], S[c + PC.A5, ln], S[c + PC.A6, ln],
                                         S[c + PC.A7, ln], S[c + PC.A8, ln], S[c + PC.PS, ln])
            S[Slot.W, ln] = w1
            S[Slot.P, ln] = p1
            S[Slot.A, ln] = a1
            clips = 0.0 + c1
            S[Slot.N_CLIPPED, ln] += clips
            e, um = _metrics_run(S, ln, k, k * ts, w, r, u, u_cmd, v, True)
            if tail:
                _metrics_tail(S, ln, e, u_cmd, um, auth, clips)
            S[Slot.V, ln] = v
        for ln in range(LANES):  # the trace out last (see `_samples`)
            vtr[ln, k] = S[Slot.V, ln]
        if noisy:
            _noise_in(S, nw, npr, k + 1)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _logged_one_step(S, k0, k1, kind, tanh, nw, npr, vtr, log):
    # pragma: no cover - compiled
    """`_samples` of a logged run's samples between events (one lane, the torque held,
    one RK4 step a sample, stopping at the first bad sample, nothing scored) as one
    straight pass a sample, the values in registers from stage to stage (as
    `_samples_one_step` has them): the same operations in the same order (the same
    bits). Returns True if stopped."""
    c = Slot.PLANT
    ln = np.int64(0)  # not a literal (see `_scalar_lane`)
    for k in range(k0, k1):
        _noise_in(S, nw, npr, k)
        ts, w, p, a, wm, pm, r, u, law = _lane_control(S, ln, k, kind, tanh, True)
        _log_sample(log, k, ts, w, r, p, a, u, wm, pm, law)
        u_cmd, v = law[0], law[6]
        law_update(kind, S, ln, wm, r, u_cmd, u, ts)
        tl = S[Slot.TL, 0]
        log[Row.torque_nm, k] = tl
        w1, p1, a1, c1 = plant_rk4_q(w, p, a, u, S[Slot.TLJ, 0], S[Slot.H, 0], S[Slot.H6, 0],
                                     S[c + PC.A1, 0], S[c + PC.A2, 0], S[c + PC.A4, 0],
                                     S[c + PC.A5, 0], S[c + PC.A6, 0], S[c + PC.A7, 0],
                                     S[c + PC.A8, 0], S[c + PC.PS, 0])
        S[Slot.W, 0] = w1
        S[Slot.P, 0] = p1
        S[Slot.A, 0] = a1
        clips = 0.0 + c1
        S[Slot.N_CLIPPED, 0] += clips
        log[N_ROWS, k] = clips
        vtr[0, k] = v
        if S[Slot.BAD, 0] >= 0.0:
            return True
    return False


@njit(cache=True, error_model="numpy", **_INNER)
def _lane_events(S, ln, k, i, prof, segs, band_frac, growth, vtr, scores):
    # pragma: no cover - compiled
    """Lane ``ln`` (run ``i``) at sample ``k``, before the sample runs: its end (metrics
    out), reference and torque steps, segments and windows."""
    if S[Slot.ENDED, ln] != 0.0:
        return
    ts = S[Slot.TS, ln]
    n = int(S[Slot.N, ln])
    prev_ref = S[Slot.X0W, ln] if k == 0 else S[Slot.REF, ln]
    if k == S[Slot.NEXT_REF, ln]:
        j = int(S[Slot.REF_J, ln])
        while j + 1 < prof.ref_len[i] and prof.ref_t[i, j + 1] <= k * ts + 1e-12:
            j += 1
        S[Slot.REF_J, ln] = j
        S[Slot.REF, ln] = prof.ref_v[i, j]
        S[Slot.NEXT_REF, ln] = (_first_sample(prof.ref_t[i, j + 1], ts, 0.0, k + 1, NEVER)
                               if j + 1 < prof.ref_len[i] else NEVER)
    torque = _torque_at(S, ln, i, prof, k * ts)
    _segment_events(S, ln, k, segs.index[i], segs.is_ref[i], segs.count[i], prev_ref,
                    S[Slot.REF, ln], torque, np.empty(0), ts, band_frac, scores.segments[i],
                    scores.segment_kind[i])
    if k >= n:
        metrics_end(S, ln, vtr[ln], ts, growth, scores.metrics[i])
        scores.counters[i, Counter.PLANT_RADICAND_CLIPPED] = int(S[Slot.N_CLIPPED, ln])
        scores.counters[i, Counter.CONTROLLER_RADICAND_FLOORED] = int(S[Slot.N_FLOORED, ln])
        scores.counters[i, Counter.SATURATED_SAMPLES] = int(S[Slot.N_SATURATED, ln])
        scores.bad[i] = int(S[Slot.BAD, ln])
        S[Slot.ENDED, ln] = 1.0
        S[Slot.NEXT_EVENT, ln] = NEVER
        return


@njit(cache=True, error_model="numpy", **_INNER)
def _sample_general(S, k, kind, tanh, nsub, rows, prof, nw, npr, vtr, log, log_on):
    # pragma: no cover - compiled
    """`_sample` with the torque looked up at every RK4 step, the law's kind a variable
    (one compiled copy: event samples, and every sample of `engine_one`)."""
    _samples(S, k, k + 1, kind, tanh, nsub, True, rows, prof, nw, npr, vtr, log, log_on,
             False, True)


@njit(cache=True, error_model="numpy", **_INNER)
def _events(S, k, rows, prof, segs, band_frac, growth, vtr, scores):
    # pragma: no cover - compiled
    """The events of every lane at sample ``k`` (`_lane_events`)."""
    for ln in range(S.shape[1]):
        if k == 0 or S[Slot.NEXT_EVENT, ln] == k:
            _lane_events(S, ln, k, rows[ln], prof, segs, band_frac, growth, vtr, scores)


@njit(cache=True, error_model="numpy", **_INNER)
def _next_events(S, k, nmax, rows, runs, prof, segs):  # pragma: no cover - compiled
    """After sample ``k``: every running lane's next event; the first of them (> k)."""
    k1 = nmax
    for ln in range(S.shape[1]):
        if S[Slot.ENDED, ln] == 0.0:
            i = rows[ln]
            nxt = min(_next_metric_event(S, ln, segs.index[i], segs.count[i], k),
                      int(S[Slot.NEXT_REF, ln]), _next_torque(S, ln, i, prof, runs, k + 1))
            S[Slot.NEXT_EVENT, ln] = nxt
            k1 = min(k1, nxt)
    return max(k + 1, k1)


@njit(cache=True, inline="always", error_model="numpy")
def _run_lanes(S, kind, tanh, rows, runs, prof, segs, nw, npr, noisy, band_frac, growth, vtr,
               scores, log):  # pragma: no cover - compiled
    """Run the lanes of ``S`` (runs ``rows``) to their ends: a sample in which some lane
    has an event (a step, a segment or window edge, its end) runs with the general
    torque look-up (`_sample_general`), the samples in between in the vectorized loop
    (`_sample` with the law's kind and switching family as constants).

    Inlined by numba into its one caller, `_block` (``inline="always"``: its body typed
    there), so that it is not also compiled alone: a compiled function of its own would be
    optimized and emitted, with everything it inlines, for nothing but to be inlined
    again."""
    lanes = S.shape[1]
    nsub = runs.substeps[rows[0]]
    nmax = 0
    for ln in range(lanes):
        nmax = max(nmax, int(S[Slot.N, ln]))
    k = np.int64(0)  # not a literal: one compiled signature of the callees
    while True:
        _events(S, k, rows, prof, segs, band_frac, growth, vtr, scores)
        if k >= nmax:
            break
        _sample_general(S, k, runs.kind[rows[0]], runs.param[rows[0], CP.SWITCHING] == 2.0, nsub,
                        rows, prof, nw, npr, vtr, log, log.shape[1] > 0)
        k1 = _next_events(S, k, nmax, rows, runs, prof, segs)
        if nsub != 1 or lanes != LANES:
            _samples(S, k + 1, k1, kind, tanh, nsub, False, rows, prof, nw, npr, vtr, log,
                     False, False, True)
        elif _any_open(S, Slot.TAIL_ON):
            _samples_one_step(S, k + 1, k1, kind, tanh, nw, npr, vtr, True, noisy)
        else:
            _samples_one_step(S, k + 1, k1, kind, tanh, nw, npr, vtr, False, noisy)
        k = k1


@njit(cache=True, error_model="numpy", **_INNER)
def _load_lanes(S, rows, runs, prof, noise, nw, npr, band_frac, dirty):
    # pragma: no cover - compiled
    """Load runs ``rows`` into the lanes and their noise into ``nw``, ``npr`` (sample-major);
    ``dirty``: the noise buffers hold another group's noise. Returns whether this group has
    noise (then the buffers hold it: the next call's ``dirty``)."""
    lanes = S.shape[1]
    noisy = False
    for ln in range(lanes):
        _lane_setup(S, ln, rows[ln], runs, prof, band_frac)
        noisy = noisy or noise.row[rows[ln]] >= 0
    if not (noisy or dirty):
        return False
    for ln in range(lanes):
        nr = noise.row[rows[ln]]
        for k in range(nw.shape[0]):
            nw[k, ln] = noise.omega[nr, k] if nr >= 0 and k < noise.omega.shape[1] else 0.0
            npr[k, ln] = noise.pressure[nr, k] if nr >= 0 and k < noise.pressure.shape[1] else 0.0
    return noisy


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _lane_array(lanes):  # pragma: no cover - compiled
    """A zeroed ``(N_SLOTS, lanes)`` array whose rows start on 64-byte boundaries: a vector's
    eight lanes of a row are one cache line, each of the lane loops' vector loads and stores one
    access (numba aligns its arrays to 32 bytes: every other one would straddle two lines)."""
    buf = np.zeros(N_SLOTS * lanes + 8)
    off = ((64 - buf.ctypes.data % 64) % 64) // 8
    return buf[off:off + N_SLOTS * lanes].reshape((N_SLOTS, lanes))


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _block(kind, tanh, groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    """`engine_block`'s loop over its groups, for one law ``kind`` and switching family
    (constants of the specialized entry points below: no branch on them in the lanes)."""
    nmax = 1
    for i in range(runs.n.shape[0]):
        nmax = max(nmax, runs.n[i] + 1)
    S = _lane_array(LANES)
    vtr = np.empty((LANES, nmax))
    nw = np.zeros((nmax, LANES))
    npr = np.zeros((nmax, LANES))
    log = np.empty((N_ROWS + 2, 0))  # nothing logged
    noisy = False  # the group's noise, and whether the buffers hold any
    for g in range(groups.shape[0]):
        rows = groups[g]
        noisy = _load_lanes(S, rows, runs, prof, noise, nw, npr, band_frac, noisy)
        _run_lanes(S, kind, tanh, rows, runs, prof, segs, nw, npr, noisy, band_frac, growth, vtr,
                   scores, log)


@njit(cache=True, forceinline=True, error_model="numpy", **_INNER)
def _one(kind, tanh, runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    """`engine_one`'s loop for one law ``kind`` and switching family (constants of the
    ``_one_*`` entry points below), as `_run_lanes` runs a group: a sample with an event (a step, a
    segment edge) with the torque looked up at every RK4 step, the samples in between with
    the lane's held torque; every sample logged, none scored."""
    n = runs.n[0]
    S = np.zeros((N_SLOTS, 1))
    vtr = np.empty((1, n + 1))
    nw = np.zeros((n + 1, 1))
    npr = np.zeros((n + 1, 1))
    rows = np.zeros(1, dtype=np.int64)
    scores.bad[0] = -1
    _load_lanes(S, rows, runs, prof, noise, nw, npr, band_frac, False)
    nsub = runs.substeps[0]
    k = np.int64(0)  # not a literal: one compiled signature of the callees
    while True:
        _events(S, k, rows, prof, segs, band_frac, growth, vtr, scores)
        if k >= n:
            break
        stopped = _samples(S, k, k + 1, kind, tanh, nsub, True, rows, prof, nw, npr, vtr,
                           log, True, True, False)
        k1 = _next_events(S, k, n, rows, runs, prof, segs)
        if not stopped and nsub == 1:
            stopped = _logged_one_step(S, k + 1, k1, kind, tanh, nw, npr, vtr, log)
        elif not stopped:
            stopped = _samples(S, k + 1, k1, kind, tanh, nsub, False, rows, prof, nw, npr, vtr,
                               log, True, True, False)
        if stopped:  # at the first bad sample
            scores.bad[0] = int(S[Slot.BAD, 0])
            break
        k = k1
    # Not scored here (`compute_metrics` scores the channels): no metric is left behind.
    scores.metrics[:, :] = math.nan
    scores.segments[:, :, :] = math.nan
    scores.segment_kind[:, :] = SegmentKind.NONE


# Two compiled entry points per law and switching family: a block's groups in lockstep
# (`engine_block`: ``_block_*``) and one run in one lane, logged (`engine_one`: ``_one_*``),
# both over the same per-sample code (`_run_lanes` and `_one` call the same helpers). numba
# compiles (or loads from its cache) only the ones a block or a run needs: a simulation
# compiles no block loop, a sweep no logged one (each a fraction of the size of one function
# holding all the loops).

@njit(cache=True, error_model="numpy", nogil=True)
def _block_pid(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.PID, False, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_dsc(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.DSC, False, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_adsc(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.ADSC, False, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_kfdsc(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.KFDSC, False, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_dsc_tanh(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.DSC, True, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_adsc_tanh(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.ADSC, True, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _block_kfdsc_tanh(groups, runs, prof, segs, noise, band_frac, growth, scores):
    # pragma: no cover - compiled
    _block(Kind.KFDSC, True, groups, runs, prof, segs, noise, band_frac, growth, scores)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_pid(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.PID, False, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_dsc(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.DSC, False, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_adsc(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.ADSC, False, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_kfdsc(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.KFDSC, False, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_dsc_tanh(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.DSC, True, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_adsc_tanh(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.ADSC, True, runs, prof, segs, noise, band_frac, growth, scores, log)


@njit(cache=True, error_model="numpy", nogil=True)
def _one_kfdsc_tanh(runs, prof, segs, noise, band_frac, growth, scores, log):
    # pragma: no cover - compiled
    _one(Kind.KFDSC, True, runs, prof, segs, noise, band_frac, growth, scores, log)


_ENTRIES = {  # (law, tanh switching): (its block loop, its logged one-lane loop)
    (Kind.PID, False): (_block_pid, _one_pid),
    (Kind.DSC, False): (_block_dsc, _one_dsc),
    (Kind.ADSC, False): (_block_adsc, _one_adsc),
    (Kind.KFDSC, False): (_block_kfdsc, _one_kfdsc),
    (Kind.DSC, True): (_block_dsc_tanh, _one_dsc_tanh),
    (Kind.ADSC, True): (_block_adsc_tanh, _one_adsc_tanh),
    (Kind.KFDSC, True): (_block_kfdsc_tanh, _one_kfdsc_tanh),
}


def engine_kernel(kind: int, tanh: bool, logged: bool = False):
    """The compiled loop `engine_block` runs the groups of law ``kind`` with tanh
    switching or not on (PID has one), or (``logged``) the one `engine_one` runs a run of
    it in; for inspecting its generated code."""
    return _ENTRIES[(Kind(kind), bool(tanh) and kind != Kind.PID)][int(bool(logged))]


@contextlib.contextmanager
def lanes_in_one_vector(interleave: int = 0):
    """Compile what runs in here with LLVM's loop vectorizer forced to `VECTOR` doubles a
    vector (``-force-vector-width``), then back to its own choice.

    Left to itself, LLVM vectorizes the lane loops 4 doubles wide on an AVX-512 machine
    (it prefers 256-bit registers there), so a sample is two passes over the loop's body;
    the body is longer than the core's reorder window and is one long dependency chain
    (law, then four RK4 stages, each with divisions and a square root), so the second
    pass waits for the first. With all lanes in one vector (one zmm register, or two ymm
    or four xmm ones worked side by side where there is no AVX-512) a sample is one
    pass, and a run takes about a fifth less time (benchmarks/bench_engine.py). The same
    IEEE operations per lane (no fast-math): the same bits.

    A forced width makes LLVM print a remark on stderr for each loop it then does not
    vectorize: the process's stderr goes to the null device meanwhile (only an entry
    point's compilation comes here, once a process: `_run_entry`).

    ``interleave``: LLVM's interleave count forced too (``-force-vector-interleave``; 0,
    the default, leaves it to LLVM): 2 works two vectors of `VECTOR` side by side in one
    pass over a loop of ``2 * VECTOR`` lanes, which is how the engine's `LANES` run
    (`_run_entry`; benchmarks/minimal_loops.py measures the same on the floors)."""
    import os
    import sys

    import llvmlite.binding as llvm

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
        llvm.set_option("ehvs", f"-force-vector-width={VECTOR}")
        llvm.set_option("ehvs", f"-force-vector-interleave={int(interleave)}")
        yield
    finally:
        llvm.set_option("ehvs", "-force-vector-width=0")  # 0: the vectorizer's own choice
        llvm.set_option("ehvs", "-force-vector-interleave=0")
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def _run_entry(kernel, *args):
    """Call an engine entry point; before its first call in a process, its compilation (or
    its reading back out of numba's cache: code read back is what it was compiled to) under
    `lanes_in_one_vector` (`LANES` as two interleaved vectors of `VECTOR`), so that the run
    itself is not muted."""
    if not kernel.overloads:  # compile (or read back) alone under the forced width, then run
        sig = tuple(kernel.typeof_pyval(a) for a in args)
        with lanes_in_one_vector(LANES // VECTOR):
            kernel.compile(sig)
    kernel(*args)


def engine_block(groups, runs, prof, segs, noise, band_frac, growth, scores):
    """Run and score a block: each row of ``groups`` names `LANES` runs (of one kind,
    switching family and substep count; a run may repeat to fill a group) that
    advance in lockstep. Writes the rows of ``scores`` its groups name (NaN-filled
    before: a segment a run does not reach stays NaN).

    The groups of each law and switching family go to that pair's compiled loop (PID
    has no switching family); a group's rows do not depend on which groups ran before.
    """
    if groups.shape[0] == 0:
        return
    first = groups[:, 0]
    kinds = runs.kind[first]
    tanh = (runs.param[first, CP.SWITCHING] == 2.0) & (kinds != Kind.PID)
    for kind, th in sorted(set(zip(kinds.tolist(), tanh.tolist(), strict=True))):
        sel = np.ascontiguousarray(groups[(kinds == kind) & (tanh == th)])
        _run_entry(engine_kernel(kind, th), sel, runs, prof, segs, noise, band_frac, growth,
                   scores)


def engine_one(runs, prof, segs, noise, band_frac, growth, scores, log):
    """`engine_block` for the one run of ``runs`` in one lane, logging its channels into
    ``log`` (shape ``(N_ROWS + 2, n)``: the `Row` rows; row N_ROWS: RK4 stages that
    clipped the radicand, row N_ROWS + 1: the authority flag). Stops at the run's first
    bad sample (``scores.bad``); fills ``scores.counters``, not its metrics (NaN: a logged
    run is scored from its channels, `compute_metrics`).

    The law and switching family are constants of the compiled loop it calls
    (`engine_kernel` with ``logged``), the same per-sample code as `engine_block`'s."""
    _run_entry(engine_kernel(int(runs.kind[0]), runs.param[0, CP.SWITCHING] == 2.0, True),
               runs, prof, segs, noise, band_frac, growth, scores, log)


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


