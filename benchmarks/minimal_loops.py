"""The floors the engine is measured against: the plant's RK4 and the DSC law, written out.

Nothing but the closed loop: no logging, no metrics, no counters, no state or coefficients
in arrays passed from call to call (each loop reads its coefficients once into locals),
the reference and torque read from one array each. Two ways:

* `scalar_dsc`: one plant, its state in local variables;
* `lockstep_dsc`: ``VECTOR`` plants in lockstep (the sample loop outside, the plants
  inside), the per-plant state in one local array of fixed shape, the layout LLVM
  vectorizes (the issue's "same loop in lockstep");
* `lockstep_dsc_pair`: ``2 * VECTOR`` plants the same way, two independent vectors of
  ``VECTOR`` worked side by side in one pass of the sample (LLVM's interleave count 2),
  so that one vector's divisions and square roots run while the other waits on its
  own: the test of whether the sample's dependency chain leaves the divider idle.

`compile_floors` compiles the lockstep loops as the engine's loop is compiled
(`_kernels.lanes_in_one_vector`: LLVM's vector width forced to ``VECTOR`` doubles;
left to itself LLVM picks 4 on this AVX-512 machine), so that engine and floor are
compared at the same width; it must run before their first call.

Both do the engine's floating-point operations in the engine's order (DSC with ``sat``
switching, one RK4 step per sample, no noise), so each plant's speed trajectory equals
`simulate`'s to the bit; `check` says whether it does. The lane speed-up of the machine
is ``scalar / lockstep`` per plant-sample; the engine's target is within 1.5x of the
lockstep floor.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ehvs_analysis._kernels import VECTOR, lanes_in_one_vector


@njit(forceinline=True, error_model="numpy")
def _rhs(w, p, a, u, tl, a1, a2, a4, a5, a6, a7, a8, jj, ps):
    s = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    rad = ps - p * s
    rad = 0.0 if rad < 0.0 else rad
    return (-a1 * w + a2 * p + tl / jj, -a4 * w - a5 * p + a6 * math.sqrt(rad) * a,
            -a7 * a + a8 * u)


@njit(forceinline=True, error_model="numpy")
def _rk4(w, p, a, u, tl, h, a1, a2, a4, a5, a6, a7, a8, jj, ps):
    d1w, d1p, d1a = _rhs(w, p, a, u, tl, a1, a2, a4, a5, a6, a7, a8, jj, ps)
    d2w, d2p, d2a = _rhs(w + 0.5 * h * d1w, p + 0.5 * h * d1p, a + 0.5 * h * d1a, u, tl,
                         a1, a2, a4, a5, a6, a7, a8, jj, ps)
    d3w, d3p, d3a = _rhs(w + 0.5 * h * d2w, p + 0.5 * h * d2p, a + 0.5 * h * d2a, u, tl,
                         a1, a2, a4, a5, a6, a7, a8, jj, ps)
    d4w, d4p, d4a = _rhs(w + h * d3w, p + h * d3p, a + h * d3a, u, tl,
                         a1, a2, a4, a5, a6, a7, a8, jj, ps)
    return (w + h / 6.0 * (d1w + 2.0 * d2w + 2.0 * d3w + d4w),
            p + h / 6.0 * (d1p + 2.0 * d2p + 2.0 * d3p + d4p),
            a + h / 6.0 * (d1a + 2.0 * d2a + 2.0 * d3a + d4a))


@njit(forceinline=True, error_model="numpy")
def _sat(x, phi):
    y = x / phi
    return 1.0 if y > 1.0 else (-1.0 if y < -1.0 else y)


@njit(forceinline=True, error_model="numpy")
def _law(w, p, r, ahat, al1, al2, first, k1, k2, k3, tau1, tau2, phi1, phi2, phi3, tnom, floor,
         a1, a2, a4, a5, a6, a7, a8, jj, ps):
    """DSC (sat switching, the nominal torque): u_cmd and the filter targets."""
    x1 = w - r
    alpha1d = (a1 * w - tnom / jj - k1 * _sat(x1, phi1)) / a2
    al1 = alpha1d if first else al1
    dalpha1 = (alpha1d - al1) / tau1
    x2 = p - al1
    sgn = 1.0 if ahat > 0.0 else (-1.0 if ahat < 0.0 else 0.0)
    rad = ps - p * sgn
    rad = floor if rad < floor else rad
    alpha2d = (a4 * w + a5 * p + dalpha1 - k2 * _sat(x2, phi2)) / (a6 * math.sqrt(rad))
    al2 = alpha2d if first else al2
    dalpha2 = (alpha2d - al2) / tau2
    x3 = ahat - al2
    u = (a7 * ahat + dalpha2 - k3 * _sat(x3, phi3)) / a8
    return u, al1, al2, alpha1d, alpha2d


@njit(error_model="numpy")
def scalar_dsc(cp, cm, c, x0, n, ts, ref, tl):
    """One plant, ``n`` samples; the final speed."""
    k1, k2, k3, tau1, tau2 = cp[0], cp[1], cp[2], cp[3], cp[4]
    phi1, phi2, phi3, tnom, floor = cp[6], cp[7], cp[8], cp[9], cp[10]
    m1, m2, m4, m5, m6, m7, m8, mj, mps = cm[0], cm[1], cm[2], cm[3], cm[4], cm[5], cm[6], \
        cm[7], cm[8]
    a1, a2, a4, a5, a6, a7, a8, jj, ps, umax = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], \
        c[8], c[9]
    g1 = 1.0 - math.exp(-ts / tau1)
    g2 = 1.0 - math.exp(-ts / tau2)
    ea = math.exp(-m7 * ts)
    eb = (1.0 - ea) * (m8 / m7)
    w, p, a = x0[0], x0[1], x0[2]
    al1 = al2 = ahat = 0.0
    for k in range(n):
        u_cmd, al1, al2, t1, t2 = _law(w, p, ref[k], ahat, al1, al2, k == 0, k1, k2, k3, tau1,
                                       tau2, phi1, phi2, phi3, tnom, floor, m1, m2, m4, m5, m6,
                                       m7, m8, mj, mps)
        u = min(max(u_cmd, -umax), umax)
        al1 = al1 + g1 * (t1 - al1)
        al2 = al2 + g2 * (t2 - al2)
        ahat = ea * ahat + eb * u
        w, p, a = _rk4(w, p, a, u, tl[k], ts, a1, a2, a4, a5, a6, a7, a8, jj, ps)
    return w


# rows of the lockstep loop's one local array
_W, _P, _A, _AH, _AL1, _AL2, _G1, _G2, _EA, _EB = range(10)
_CP0 = 10  # 11 controller parameters
_CM0 = _CP0 + 11  # 9 model coefficients
_C0 = _CM0 + 9  # 10 plant coefficients
_ROWS = _C0 + 10


def _lockstep(lanes: int):
    """The lockstep loop over ``lanes`` plants (a constant of the compiled loop)."""

    @njit(error_model="numpy")
    def lockstep(cp, cm, c, x0, n, ts, ref, tl):
        """``lanes`` plants (rows of ``cm``, ``c``, ``x0``) in lockstep, ``n`` samples; the
        final speeds."""
        S = np.zeros((_ROWS, lanes))
        for ln in range(lanes):
            for i in range(11):
                S[_CP0 + i, ln] = cp[i]
            for i in range(9):
                S[_CM0 + i, ln] = cm[ln, i]
            for i in range(10):
                S[_C0 + i, ln] = c[ln, i]
            S[_W, ln], S[_P, ln], S[_A, ln] = x0[ln, 0], x0[ln, 1], x0[ln, 2]
            S[_G1, ln] = 1.0 - math.exp(-ts / cp[3])
            S[_G2, ln] = 1.0 - math.exp(-ts / cp[4])
            ea = math.exp(-cm[ln, 5] * ts)
            S[_EA, ln] = ea
            S[_EB, ln] = (1.0 - ea) * (cm[ln, 6] / cm[ln, 5])
        q, m, pc = _CP0, _CM0, _C0
        for k in range(n):
            r, torque, first = ref[k], tl[k], k == 0
            for ln in range(lanes):
                ahat = S[_AH, ln]
                w, p = S[_W, ln], S[_P, ln]
                u_cmd, al1, al2, t1, t2 = _law(
                    w, p, r, ahat, S[_AL1, ln], S[_AL2, ln], first, S[q, ln], S[q + 1, ln],
                    S[q + 2, ln], S[q + 3, ln], S[q + 4, ln], S[q + 6, ln], S[q + 7, ln],
                    S[q + 8, ln], S[q + 9, ln], S[q + 10, ln], S[m, ln], S[m + 1, ln],
                    S[m + 2, ln], S[m + 3, ln], S[m + 4, ln], S[m + 5, ln], S[m + 6, ln],
                    S[m + 7, ln], S[m + 8, ln])
                umax = S[pc + 9, ln]
                u = min(max(u_cmd, -umax), umax)
                S[_AL1, ln] = al1 + S[_G1, ln] * (t1 - al1)
                S[_AL2, ln] = al2 + S[_G2, ln] * (t2 - al2)
                S[_AH, ln] = S[_EA, ln] * ahat + S[_EB, ln] * u
                w, p, a = _rk4(w, p, S[_A, ln], u, torque, ts, S[pc, ln], S[pc + 1, ln],
                               S[pc + 2, ln], S[pc + 3, ln], S[pc + 4, ln], S[pc + 5, ln],
                               S[pc + 6, ln], S[pc + 7, ln], S[pc + 8, ln])
                S[_W, ln], S[_P, ln], S[_A, ln] = w, p, a
        return S[_W].copy()

    return lockstep


lockstep_dsc = _lockstep(VECTOR)
lockstep_dsc_pair = _lockstep(2 * VECTOR)


def compile_floors(cp, cm, c, x0, n, ts, ref, tl) -> None:
    """Compile the lockstep loops for these arguments' types (those of `scalar_dsc`, with
    ``2 * VECTOR`` rows of ``cm``, ``c``, ``x0``) at the engine's vector width, the pair with
    its two vectors interleaved; a loop compiled already is left as it is."""
    for fn, lanes, interleave in ((lockstep_dsc, VECTOR, 1), (lockstep_dsc_pair, 2 * VECTOR, 2)):
        if fn.overloads:
            continue
        args = (cp, cm[:lanes], c[:lanes], x0[:lanes], n, ts, ref, tl)
        with lanes_in_one_vector(interleave):
            fn.compile(tuple(fn.typeof_pyval(a) for a in args))


def check(configs, packed, runs) -> bool:
    """Whether both loops end every plant of ``configs`` (packed) at `simulate`'s last speed,
    to the bit (``runs``: their `simulate` results)."""
    rk, ref, tl, cp = inputs(configs[0], packed)
    n = int(packed[0].n[0]) - 1  # the last logged speed is after n - 1 steps
    last = np.array([r["omega_rad_s"][-1] for r in runs[:VECTOR]])
    last2 = np.array([r["omega_rad_s"][-1] for r in runs[:2 * VECTOR]])
    scalar = np.array([scalar_dsc(cp, packed[0].model[i], packed[0].plant[i], packed[0].x0[i],
                                  n, rk, ref, tl) for i in range(VECTOR)])
    compile_floors(cp, packed[0].model, packed[0].plant, packed[0].x0, n, rk, ref, tl)
    lock = lockstep_dsc(cp, packed[0].model[:VECTOR], packed[0].plant[:VECTOR],
                        packed[0].x0[:VECTOR], n, rk, ref, tl)
    pair = lockstep_dsc_pair(cp, packed[0].model[:2 * VECTOR], packed[0].plant[:2 * VECTOR],
                             packed[0].x0[:2 * VECTOR], n, rk, ref, tl)
    return bool(np.array_equal(scalar.view(np.int64), last.view(np.int64))
                and np.array_equal(lock.view(np.int64), last.view(np.int64))
                and np.array_equal(pair.view(np.int64), last2.view(np.int64)))


def inputs(cfg, packed):
    """(sample time, reference per sample, torque per sample, the packed DSC parameters)."""
    n = int(packed[0].n[0])
    ts = cfg.settings.sample_time_s
    t = np.arange(n) * ts
    sc = cfg.scenario
    return ts, sc.reference_at(t), sc.torque_at(t), np.ascontiguousarray(packed[0].param[0])
