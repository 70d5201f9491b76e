"""The torque estimators' Kalman filters as compiled (numba) loops over a whole run.

`kf_run` (the reduced linear KF), `ekf_run` and `ukf_run` (the EKF and UKF on the full
servo model) each advance one filter over every step of a run in one call and write
the posterior states, covariances and NIS per step. They perform, operation for
operation, the steps of filterpy's ``KalmanFilter``, ``ExtendedKalmanFilter`` and
``UnscentedKalmanFilter`` as `ehvs_analysis.estimation.filters` drives them (Joseph-form
covariance updates, Merwe scaled sigma points redrawn after the prediction, the
symmetrizations and the Cholesky fallback of `_robust_cholesky`); those filterpy
classes stay the reference: tests/test_estimation.py runs both over the paper's
scenarios with noise and requires estimates, covariances and NIS equal to 1e-9
relative. The filters' matrices (the KF's exact discretization, Q_c, R, the prior, the
sigma-point weights) are built once per run by the same classes and passed in, so
there is one definition of the filters' models.

The plant equations. The EKF's Jacobian and the UKF's sigma points both go through
`step_map_lanes`, the RK4 step map of the plant's right-hand side `rhs_tuple` (eqs 5-7
with the orifice law) for several states at once. This module holds its own copy of
`_kernels`' `rhs_tuple` and `rk4_step`, expression for expression, and of its step map
(`step_map`, `step_map_jacobian`; here the states advance in lockstep, the same
operations per state), on purpose: numba checks a cached function against its own
source file only, so a kernel that called into `_kernels.py` would keep a stale
compiled plant after an edit there; a module that imports nothing of the package is
exact. How the copy stays equal to the plant: tests/test_estimation.py compares
`rhs_tuple` with `ehvs_analysis.model.plant.plant_rhs` (the plant's public right-hand
side) on a grid of states covering both flow directions, a closed valve and a clipped
radicand, and `step_map_lanes` / `step_map_jacobian` with `_kernels`' step map and
Jacobian, all to the bit; and the filterpy reference drives the plant's own
`_kernels.step_map`, so the 1e-9 agreement of the whole filters checks the copy once
more. An edit of the plant equations in `_kernels.py` fails those tests until it is
made here too.

Like `_kernels`, no fast-math (plain IEEE arithmetic: the same bits on every x86-64
CPU) and ``error_model="numpy"``. State vectors of the servo filters are in scaled
units (omega rad/s, p_L MPa, A_sv mm^2, T_L N m); the plant coefficients ``c`` are the
packed array of `ehvs_analysis.model.params.plant_coefficients` (order a1, a2, a4, a5,
a6, a7, a8, J, P_s, u_max).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "cholesky_upper_rows",
    "ekf_run",
    "kf_run",
    "rhs_tuple",
    "rk4_step",
    "step_map_jacobian",
    "step_map_lanes",
    "ukf_run",
]

# Indices into the packed plant coefficients (`_kernels.PC`; checked by the tests).
_A1, _A2, _A4, _A5, _A6, _A7, _A8, _J, _PS = 0, 1, 2, 3, 4, 5, 6, 7, 8


# ---------------------------------------------------------------------------
# The plant (a copy of `_kernels.rhs_tuple` / `rk4_step` / `step_map`: see above)


@njit(cache=True, inline="always", error_model="numpy")
def rhs_tuple(w, p, a, u, tl, c):  # pragma: no cover - compiled
    """d/dt (omega, p_L, A_sv) and 1 if the radicand was clipped (eqs 5-7, SI units)."""
    s = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    rad = c[_PS] - p * s
    clipped = 0
    if rad < 0.0:
        rad = 0.0
        clipped = 1
    dw = -c[_A1] * w + c[_A2] * p + tl / c[_J]
    dp = -c[_A4] * w - c[_A5] * p + c[_A6] * math.sqrt(rad) * a
    da = -c[_A7] * a + c[_A8] * u
    return dw, dp, da, clipped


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


@njit(cache=True, error_model="numpy")
def step_map_lanes(xs, u, ts, n_sub, c, outs):  # pragma: no cover - compiled
    """The step map of every row of ``xs`` into the rows of ``outs``: the scaled state
    (omega rad/s, p_L MPa, A_sv mm^2, T_L N m) after len(u) samples of ``ts``, u[i] held
    over sample i, each sample integrated by ``n_sub`` RK4 steps (`_kernels.step_map`).
    The rows advance in lockstep (samples outside, rows inside, the states in one local
    array): the same operations per row as one at a time, so the same bits, with the
    rows' independent square roots and divisions overlapping (3-4 times faster)."""
    n = xs.shape[0]
    st = np.empty((4, n))
    for k in range(n):
        st[0, k] = xs[k, 0]
        st[1, k] = xs[k, 1] * 1e6
        st[2, k] = xs[k, 2] * 1e-6
        st[3, k] = xs[k, 3]
    h = ts / n_sub
    for i in range(u.shape[0]):
        ui = u[i]
        for _ in range(n_sub):
            for k in range(n):
                w, p, a, _clips = rk4_step(st[0, k], st[1, k], st[2, k], ui, st[3, k], c, h)
                st[0, k] = w
                st[1, k] = p
                st[2, k] = a
    for k in range(n):
        outs[k, 0] = st[0, k]
        outs[k, 1] = st[1, k] * 1e-6
        outs[k, 2] = st[2, k] * 1e6
        outs[k, 3] = st[3, k]


@njit(cache=True, inline="always", error_model="numpy")
def _perturbed(x, dx, xs):  # pragma: no cover - compiled
    """Rows 2j and 2j + 1 of ``xs``: x with component j moved by +dx[j] and -dx[j]."""
    for j in range(4):
        for i in range(4):
            xs[2 * j, i] = x[i]
            xs[2 * j + 1, i] = x[i]
        xs[2 * j, j] = x[j] + dx[j]
        xs[2 * j + 1, j] = x[j] - dx[j]


@njit(cache=True, inline="always", error_model="numpy")
def _central_differences(outs, dx, jac):  # pragma: no cover - compiled
    """The Jacobian from the maps of `_perturbed`'s rows."""
    for j in range(4):
        for i in range(4):
            jac[i, j] = (outs[2 * j, i] - outs[2 * j + 1, i]) / (2.0 * dx[j])


@njit(cache=True, error_model="numpy")
def step_map_jacobian(x, u, ts, n_sub, c, dx, out, jac, work):  # pragma: no cover - compiled
    """The step map of ``x`` into ``out`` and its Jacobian by central differences into
    ``jac`` (``work``: 9 x 4, the perturbed maps and the map itself, as rows of one
    lockstep), as `_kernels.step_map_jacobian`."""
    xs = np.empty((9, 4))
    _perturbed(x, dx, xs)
    xs[8] = x
    step_map_lanes(xs, u, ts, n_sub, c, work)
    out[:] = work[8]
    _central_differences(work, dx, jac)


# ---------------------------------------------------------------------------
# Small dense algebra (fixed sizes, no BLAS call per step)


@njit(cache=True, inline="always", error_model="numpy")
def _matmul(a, b, out):  # pragma: no cover - compiled
    """out = a @ b."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[k, j]
            out[i, j] = s


@njit(cache=True, inline="always", error_model="numpy")
def _symmetrize(p):  # pragma: no cover - compiled
    """p = (p + p.T) / 2, as ``0.5 * (p + p.T)``."""
    n = p.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = v
            p[j, i] = v


@njit(cache=True, inline="always", error_model="numpy")
def _inv2(s, out):  # pragma: no cover - compiled
    """out = inv(s) of a 2 x 2 matrix."""
    det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    out[0, 0] = s[1, 1] / det
    out[0, 1] = -s[0, 1] / det
    out[1, 0] = -s[1, 0] / det
    out[1, 1] = s[0, 0] / det


@njit(cache=True, inline="always", error_model="numpy")
def _nis2(y0, y1, s):  # pragma: no cover - compiled
    """y^T S^-1 y for a 2-vector y and a 2 x 2 S (``y @ solve(S, y)``)."""
    det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    a0 = (s[1, 1] * y0 - s[0, 1] * y1) / det
    a1 = (s[0, 0] * y1 - s[1, 0] * y0) / det
    return y0 * a0 + y1 * a1


@njit(cache=True, error_model="numpy")
def _cholesky_lower(p, out):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``p`` into ``out``; False if a pivot is not positive
    (LAPACK potrf's test: not > 0, NaN included)."""
    n = p.shape[0]
    for j in range(n):
        d = p[j, j]
        for k in range(j):
            d -= out[j, k] * out[j, k]
        if not d > 0.0:
            return False
        ljj = math.sqrt(d)
        out[j, j] = ljj
        for i in range(j + 1, n):
            s = p[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            out[i, j] = s / ljj
        for i in range(j):
            out[i, j] = 0.0
    return True


@njit(cache=True, error_model="numpy")
def cholesky_upper_rows(p, low):  # pragma: no cover - compiled
    """`estimation.filters._robust_cholesky` of ``p``: ``low`` holds the lower factor L
    (so the rows of filterpy's upper factor are L's columns). ``p`` is symmetrized first;
    if it lost definiteness its eigenvalues are floored at a jitter of 1e-12 times its
    largest diagonal magnitude. Return False if even that factorization fails (or ``p``
    holds NaN/inf)."""
    n = p.shape[0]
    q = 0.5 * (p + p.T)
    if _cholesky_lower(q, low):
        return True
    if not np.all(np.isfinite(q)):
        return False
    big = 0.0
    for i in range(n):
        big = max(big, abs(q[i, i]))
    jitter = 1e-12 * max(big, 1e-12)
    w, v = np.linalg.eigh(q)
    r = (v * np.maximum(w, jitter)) @ v.T
    return _cholesky_lower(0.5 * (r + r.T), low)


# ---------------------------------------------------------------------------
# The filters over a run


@njit(cache=True, inline="always", error_model="numpy")
def _start(x0, p0, states, covs, nis):  # pragma: no cover - compiled
    """Row 0 of a run's output is the prior (NIS NaN); return working copies of it."""
    states[0] = x0
    covs[0] = p0
    nis[0] = np.nan
    return x0.copy(), p0.copy()


@njit(cache=True, error_model="numpy")
def kf_run(phi, gam, q, r, x0, p0, pbar, z, states, covs, nis):  # pragma: no cover - compiled
    """The reduced linear KF (filterpy ``KalmanFilter``, H = [1, 0]) over a run.

    Step j >= 1 predicts with the held input ``pbar[j - 1]`` (x = Phi x + Gamma u,
    P = Phi P Phi' + Q) and updates with ``z[j]`` (Joseph form); ``states[j]``,
    ``covs[j]`` the posterior, ``nis[j]`` = y^2 / S. Row 0 is the prior, NIS NaN.
    """
    x, p = _start(x0, p0, states, covs, nis)
    fp = np.empty((2, 2))
    ikh = np.empty((2, 2))
    t = np.empty((2, 2))
    for j in range(1, z.shape[0]):
        u = pbar[j - 1]
        x0n = phi[0, 0] * x[0] + phi[0, 1] * x[1] + gam[0] * u
        x1n = phi[1, 0] * x[0] + phi[1, 1] * x[1] + gam[1] * u
        x[0], x[1] = x0n, x1n
        _matmul(phi, p, fp)
        _matmul(fp, phi.T, p)
        for a in range(2):
            for b in range(2):
                p[a, b] += q[a, b]
        y = z[j] - x[0]
        s = p[0, 0] + r
        si = 1.0 / s
        k0 = p[0, 0] * si
        k1 = p[1, 0] * si
        x[0] += k0 * y
        x[1] += k1 * y
        ikh[0, 0], ikh[0, 1] = 1.0 - k0, 0.0
        ikh[1, 0], ikh[1, 1] = -k1, 1.0
        _matmul(ikh, p, t)
        _matmul(t, ikh.T, p)
        p[0, 0] += k0 * r * k0
        p[0, 1] += k0 * r * k1
        p[1, 0] += k1 * r * k0
        p[1, 1] += k1 * r * k1
        states[j, 0], states[j, 1] = x[0], x[1]
        covs[j] = p
        nis[j] = y * y / s


@njit(cache=True, inline="always", error_model="numpy")
def _servo_q(phi, qc, h, q, t):  # pragma: no cover - compiled
    """Q = (Phi Qc Phi' + Qc) h / 2, symmetrized (`ServoKalmanFilter.predict`)."""
    _matmul(phi, qc, t)
    _matmul(t, phi.T, q)
    for a in range(4):
        for b in range(4):
            q[a, b] = 0.5 * h * (q[a, b] + qc[a, b])
    _symmetrize(q)


@njit(cache=True, inline="always", error_model="numpy")
def _gain_and_state(pxz, s, si, k, x, y0, y1):  # pragma: no cover - compiled
    """K = Pxz S^-1 into ``k`` (S^-1 into ``si``) and x += K y, for the 2 measurements."""
    _inv2(s, si)
    for a in range(x.shape[0]):
        for b in range(2):
            k[a, b] = pxz[a, 0] * si[0, b] + pxz[a, 1] * si[1, b]
    for a in range(x.shape[0]):
        x[a] += k[a, 0] * y0 + k[a, 1] * y1


@njit(cache=True, inline="always", error_model="numpy")
def _store(j, x, p, y0, y1, s, states, covs, nis):  # pragma: no cover - compiled
    """P symmetrized; row j of the output: posterior and NIS."""
    _symmetrize(p)
    states[j] = x
    covs[j] = p
    nis[j] = _nis2(y0, y1, s)


@njit(cache=True, error_model="numpy")
def ekf_run(x0, p0, qc, r, u, idx, zw, zp, ts, n_sub, h, c, dx,
            states, covs, nis):  # pragma: no cover - compiled
    """The EKF on the servo model (`ServoKalmanFilter`, method "ekf") over a run.

    Step j >= 1 maps the state through the step map over the voltages ``u[idx[j-1]:idx[j]]``
    with Phi its central-difference Jacobian (steps ``dx``), P = Phi P Phi' + Q (Q from
    Phi and Qc over the filter step ``h``), then
    updates with the measured speed ``zw[j]`` and scaled pressure ``zp[j]`` (H = [I 0],
    Joseph form); P is symmetrized after both. ``states``, ``covs`` and ``nis`` as in
    `kf_run`. Returns the number of rows written (all of them).
    """
    x, p = _start(x0, p0, states, covs, nis)
    xn, work = np.empty(4), np.empty((9, 4))
    phi, q, t, ikh = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4))
    k, s, si = np.empty((4, 2)), np.empty((2, 2)), np.empty((2, 2))
    for j in range(1, idx.shape[0]):
        step_map_jacobian(x, u[idx[j - 1]:idx[j]], ts, n_sub, c, dx, xn, phi, work)
        _servo_q(phi, qc, h, q, t)
        x[:] = xn
        _matmul(phi, p, t)
        _matmul(t, phi.T, p)
        for a in range(4):
            for b in range(4):
                p[a, b] += q[a, b]
        _symmetrize(p)
        # update, H = [[1, 0, 0, 0], [0, 1, 0, 0]]: P H' = P[:, :2], S = P[:2, :2] + R
        for a in range(2):
            for b in range(2):
                s[a, b] = p[a, b] + r[a, b]
        y0 = zw[j] - x[0]
        y1 = zp[j] - x[1]
        _gain_and_state(p, s, si, k, x, y0, y1)  # P H' = P[:, :2]
        for a in range(4):
            for b in range(4):
                ikh[a, b] = (1.0 if a == b else 0.0) - (k[a, b] if b < 2 else 0.0)
        _matmul(ikh, p, t)
        _matmul(t, ikh.T, p)
        for a in range(4):
            for b in range(4):
                kr0 = k[a, 0] * r[0, 0] + k[a, 1] * r[1, 0]
                kr1 = k[a, 0] * r[0, 1] + k[a, 1] * r[1, 1]
                p[a, b] += kr0 * k[b, 0] + kr1 * k[b, 1]
        _store(j, x, p, y0, y1, s, states, covs, nis)
    return idx.shape[0]


@njit(cache=True, error_model="numpy")
def _sigma_points(x, p, scale, low, sig):  # pragma: no cover - compiled
    """Merwe scaled sigma points of (x, P) into ``sig`` (2n + 1 rows): x, then x + and
    x - the rows of the upper Cholesky factor of ``scale`` P (scale = n + lambda)."""
    ok = cholesky_upper_rows(scale * p, low)
    n = x.shape[0]
    for b in range(n):
        sig[0, b] = x[b]
    for kk in range(n):
        for b in range(n):
            sig[kk + 1, b] = x[b] + low[b, kk]
            sig[n + kk + 1, b] = x[b] - low[b, kk]
    return ok


@njit(cache=True, error_model="numpy")
def ukf_run(x0, p0, qc, r, u, idx, zw, zp, ts, n_sub, h, c, dx, wm, wc, scale,
            states, covs, nis):  # pragma: no cover - compiled
    """The UKF on the servo model (`ServoKalmanFilter`, method "ukf") over a run.

    Step j >= 1: Q from the Jacobian of the step map at the posterior (as the EKF); the
    sigma points of (x, P) through the step map (one lockstep with the Jacobian's rows); mean and covariance (weights ``wm``,
    ``wc``) plus Q; the sigma points redrawn from that prior (filterpy's predict); then
    the update with H = [I 0]: S, the cross covariance, K = Pxz S^-1, P = P - K S K'.
    P is symmetrized after both. Returns the number of rows written: fewer than
    ``len(idx)`` if a covariance could not be factored even after flooring.
    """
    n = 4
    m = 2 * n + 1
    x, p = _start(x0, p0, states, covs, nis)
    lanes = np.empty((8 + m, 4))  # the Jacobian's 8 perturbed states, then the sigma points
    lanes_out = np.empty((8 + m, 4))
    sigf = np.empty((m, 4))
    yv = np.empty((m, 4))
    phi, q, t, low = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4))
    pxz, k, s, si = np.empty((4, 2)), np.empty((4, 2)), np.empty((2, 2)), np.empty((2, 2))
    for j in range(1, idx.shape[0]):
        _perturbed(x, dx, lanes)
        if not _sigma_points(x, p, scale, low, lanes[8:]):
            return j
        step_map_lanes(lanes, u[idx[j - 1]:idx[j]], ts, n_sub, c, lanes_out)
        _central_differences(lanes_out, dx, phi)
        _servo_q(phi, qc, h, q, t)
        sigf[:] = lanes_out[8:]
        for b in range(n):
            acc = 0.0
            for i in range(m):
                acc += wm[i] * sigf[i, b]
            x[b] = acc
        for i in range(m):
            for b in range(n):
                yv[i, b] = sigf[i, b] - x[b]
        for a in range(n):
            for b in range(n):
                acc = 0.0
                for i in range(m):
                    acc += yv[i, a] * (wc[i] * yv[i, b])
                p[a, b] = acc + q[a, b]
        if not _sigma_points(x, p, scale, low, sigf):
            return j
        _symmetrize(p)
        # update: the measurement sigmas are the first two components of sigf
        z0 = 0.0
        z1 = 0.0
        for i in range(m):
            z0 += wm[i] * sigf[i, 0]
            z1 += wm[i] * sigf[i, 1]
        for a in range(2):
            for b in range(2):
                s[a, b] = 0.0
        for a in range(n):
            pxz[a, 0] = 0.0
            pxz[a, 1] = 0.0
        for i in range(m):
            d0 = sigf[i, 0] - z0
            d1 = sigf[i, 1] - z1
            s[0, 0] += d0 * (wc[i] * d0)
            s[0, 1] += d0 * (wc[i] * d1)
            s[1, 0] += d1 * (wc[i] * d0)
            s[1, 1] += d1 * (wc[i] * d1)
            for a in range(n):
                dxa = sigf[i, a] - x[a]
                pxz[a, 0] += wc[i] * (dxa * d0)
                pxz[a, 1] += wc[i] * (dxa * d1)
        for a in range(2):
            for b in range(2):
                s[a, b] += r[a, b]
        y0 = zw[j] - z0
        y1 = zp[j] - z1
        _gain_and_state(pxz, s, si, k, x, y0, y1)
        for a in range(n):
            for b in range(n):
                ks0 = k[a, 0] * s[0, 0] + k[a, 1] * s[1, 0]
                ks1 = k[a, 0] * s[0, 1] + k[a, 1] * s[1, 1]
                p[a, b] -= ks0 * k[b, 0] + ks1 * k[b, 1]
        _store(j, x, p, y0, y1, s, states, covs, nis)
    return idx.shape[0]
