"""Stability margins of a SISO loop transfer, continuous or discrete, from its frequency response.

The loop is evaluated directly: ``L(jw) = C (jw I - A)^-1 B + D`` (state space, by a
linear solve per frequency) or ``num(jw)/den(jw)`` (transfer function), with
``z = exp(j w dt)`` in place of ``jw`` for a discrete loop. Nothing is converted
between representations, so the result does not depend on whether slycot is
installed (with slycot, python-control turns a badly scaled state-space model into
a 0/1 transfer function and reports infinite margins; docs/model.md, numerical traps).
Crossings are bracketed on a dense logarithmic grid and refined by Brent's method
on the exact response, so their accuracy does not depend on the grid spacing; a
crossing narrower than two grid points can be missed, which is why the grid is
returned with the result.

Definitions (python-control's negative-feedback convention, return difference 1 + L)
------------------------------------------------------------------------------------
* gain crossover: |L| = 1. Phase margin: 180 deg + arg L there, wrapped to
  (-180, 180]; with several crossovers, the one closest to 0 (as python-control).
* phase crossover: L crosses the negative real axis. Gain margin: -20 log10 |L| there,
  in dB; with several, the one whose |L| is closest to 1 (as python-control). w = 0
  counts as a phase crossover when the static gain L(0) is finite and negative, as in
  python-control: for an open-loop unstable loop such as 2/(s - 1) the gain margin is
  then negative (-6.02 dB: the loop needs a gain above 0.5). For a discrete loop the
  Nyquist frequency pi/dt counts as a phase crossover if L is negative there.
* every crossing: `Margins` lists all gain crossovers with their phase margins and all
  phase crossovers with their gain margins, sorted by frequency (python-control's
  ``returnall``); the scalar fields are the worst of each, as above.
* delay margin: the smallest extra delay at the plant input that destabilizes the
  loop, min over gain crossovers of (phase margin mod 360, in rad) / crossover.
  For a discrete loop an added delay of k samples multiplies L by exp(-j w k dt)
  exactly, so this is exact for whole-sample delays (k dt < delay margin is
  tolerated) and the usual small-delay approximation in between. 0 if the closed
  loop is unstable.
* disk margin: python-control's `disk_margins` with skew 0 (balanced sensitivity),
  on the same grid: alpha = min over w of 1/|S - 1/2| = min 2|1 + L|/|1 - L|, and
  the simultaneous gain and phase variations it guarantees. The curve alpha(w) is
  evaluated as python-control does, with one batched linear solve instead of one per
  frequency (20x faster, the same numbers to the bit: tests/test_linear.py checks);
  python-control's `disk_margins` then gives the margins at the worst frequency.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import control as ct
import numpy as np
from scipy.optimize import brentq

from ..errors import ParameterError

__all__ = ["DiskMargin", "FrequencyGrid", "Margins", "default_grid", "loop_response",
           "resolve_grid", "stability_margins"]

POINTS_PER_DECADE = 200


@dataclass(frozen=True)
class FrequencyGrid:
    """A logarithmic frequency grid (rad/s).

    Attributes
    ----------
    min_rad_s, max_rad_s : float
        End points (for a discrete loop ``max_rad_s`` is at most the Nyquist frequency).
    points : int
        Number of points, logarithmically spaced.
    """

    min_rad_s: float
    max_rad_s: float
    points: int

    def values(self) -> np.ndarray:
        """The grid itself (rad/s)."""
        return np.logspace(math.log10(self.min_rad_s), math.log10(self.max_rad_s), self.points)


@dataclass(frozen=True)
class DiskMargin:
    """Balanced (skew 0) disk margin of a loop, from python-control's `disk_margins`.

    Attributes
    ----------
    alpha : float
        Disk margin alpha = min over the grid of 1/|S - 1/2|; the loop tolerates any
        simultaneous gain and phase perturbation inside the disk it defines.
    gain_margin_db : float
        Disk-based gain margin: gains in [1/g, g] with g in dB as given (symmetric).
    phase_margin_deg : float
        Disk-based phase margin (deg), simultaneous with the gain margin.
    frequency_rad_s : float
        Grid frequency where the minimum occurs.
    """

    alpha: float
    gain_margin_db: float
    phase_margin_deg: float
    frequency_rad_s: float


@dataclass(frozen=True)
class Margins:
    """Classical and disk stability margins of a SISO loop transfer L.

    Attributes
    ----------
    gain_margin_db : float
        -20 log10 |L| at the phase crossover (dB); ``inf`` if L never crosses the
        negative real axis.
    phase_crossover_rad_s : float
        Frequency of that crossing (rad/s); NaN if none.
    phase_margin_deg : float
        180 + arg L at the gain crossover (deg); ``inf`` if |L| never crosses 1.
    crossover_rad_s : float
        Gain crossover frequency (rad/s); NaN if none.
    delay_margin_s : float
        Smallest destabilizing extra delay (s); ``inf`` without a gain crossover, 0
        if the closed loop is unstable.
    disk_margin : DiskMargin
        Balanced disk margin (python-control `disk_margins`).
    closed_loop_stable : bool
        Whether the loop closed with unity negative feedback is stable (eigenvalues).
    sample_time_s : float or None
        The loop's sample time (s); None for a continuous loop.
    grid_rad_s : FrequencyGrid
        The grid on which crossings were bracketed and the disk margin evaluated.
    gain_margins_db, phase_crossovers_rad_s : tuple of float
        Every phase crossover (w = 0 included when L(0) is finite and negative) and
        the gain margin there, by increasing frequency (python-control's
        ``returnall``); ``gain_margin_db`` is the one closest to 0 dB.
    phase_margins_deg, crossovers_rad_s : tuple of float
        Every gain crossover and the phase margin there, by increasing frequency;
        ``phase_margin_deg`` is the one closest to 0.
    """

    gain_margin_db: float
    phase_crossover_rad_s: float
    phase_margin_deg: float
    crossover_rad_s: float
    delay_margin_s: float
    disk_margin: DiskMargin
    closed_loop_stable: bool
    sample_time_s: float | None
    grid_rad_s: FrequencyGrid
    gain_margins_db: tuple[float, ...] = ()
    phase_crossovers_rad_s: tuple[float, ...] = ()
    phase_margins_deg: tuple[float, ...] = ()
    crossovers_rad_s: tuple[float, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; an infinite margin or an absent frequency becomes None."""
        return _finite_or_none(asdict(self))


def _finite_or_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def loop_response(loop: ct.LTI, omega_rad_s: np.ndarray) -> np.ndarray:
    """Complex frequency response of a SISO LTI system at ``omega_rad_s``.

    Evaluated directly from the state-space matrices (one linear solve per
    frequency) or the transfer function's polynomials; ``z = exp(j w dt)`` for a
    discrete system.
    """
    check_siso(loop)
    w = np.asarray(omega_rad_s, dtype=float)
    dt = _dt(loop)
    s = np.exp(1j * w * dt) if dt is not None else 1j * w
    if isinstance(loop, ct.TransferFunction):
        num, den = np.asarray(loop.num[0][0], float), np.asarray(loop.den[0][0], float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.polyval(num, s) / np.polyval(den, s)
    sys = loop if isinstance(loop, ct.StateSpace) else ct.ss(loop)
    a, b, c, d = sys.A, sys.B, sys.C, sys.D
    n = a.shape[0]
    if n == 0:
        return np.full(s.shape, complex(d[0, 0]))
    m = s.reshape(-1)[:, None, None] * np.eye(n)[None] - a[None]
    x = np.linalg.solve(m, np.broadcast_to(b.astype(complex), (m.shape[0], n, 1)))
    return (c @ x)[:, 0, 0].reshape(s.shape) + d[0, 0]


def default_grid(loop: ct.LTI, points_per_decade: int = POINTS_PER_DECADE) -> FrequencyGrid:
    """Grid from two decades below the slowest to two above the fastest pole or zero.

    For a discrete loop the grid ends just below the Nyquist frequency pi/dt and the
    characteristic frequencies are those of the equivalent continuous roots
    ``log(z)/dt``.
    """
    check_siso(loop)
    dt = _dt(loop)
    roots = np.concatenate([np.atleast_1d(loop.poles()), np.atleast_1d(_zeros(loop))])
    if dt is not None:
        roots = roots[np.abs(roots) > 0]
        roots = np.log(roots.astype(complex)) / dt
    mags = np.abs(roots[np.isfinite(roots)])
    # Integrators (and roots within round-off of the origin) set no frequency scale.
    mags = mags[mags > 1e-6 * max(float(mags.max(initial=0.0)), 1e-300)]
    if mags.size == 0:
        lo, hi = 1e-2, 1e2
    else:
        lo = 10.0 ** (math.floor(math.log10(mags.min())) - 2)
        hi = 10.0 ** (math.ceil(math.log10(mags.max())) + 2)
    if dt is not None:
        hi = _nyquist(dt)
        lo = min(lo, hi / 1e3)
    decades = math.log10(hi / lo)
    return FrequencyGrid(float(lo), float(hi), max(500, math.ceil(decades * points_per_decade) + 1))


def stability_margins(loop: ct.LTI, *, omega_grid: np.ndarray | FrequencyGrid | None = None,
                      with_disk: bool = True) -> Margins:
    """Gain, phase, delay and disk margins of a SISO loop transfer.

    Parameters
    ----------
    loop : control.StateSpace or control.TransferFunction
        Loop transfer L (negative feedback, return difference 1 + L), continuous or
        discrete, in well-scaled units (see `linearization`).
    omega_grid : array_like or FrequencyGrid, optional
        Increasing positive frequencies (rad/s) to bracket the crossings on; for a
        discrete loop none may exceed the Nyquist frequency. Default:
        `default_grid`.
    with_disk : bool
        Compute the disk margin (the costly part); if False, ``disk_margin`` holds NaN.

    Returns
    -------
    Margins

    Raises
    ------
    ParameterError
        If the loop is not SISO or the grid is not increasing and positive (or
        exceeds the Nyquist frequency of a discrete loop).
    """
    check_siso(loop)
    dt = _dt(loop)
    grid, w = resolve_grid(loop, omega_grid, dt)
    return _margins(loop, dt, grid, w, with_disk=with_disk)


def _margins(loop: ct.LTI, dt: float | None, grid: FrequencyGrid, w: np.ndarray, *,
             with_disk: bool) -> Margins:
    """`stability_margins` on a resolved grid; without the disk margin (NaN) if not asked."""
    resp = loop_response(loop, w)
    mag = np.abs(resp)

    def one(x: float) -> complex:
        return complex(loop_response(loop, np.array([x]))[0])

    # Gain crossovers: |L| = 1.
    lm = np.log(mag)
    wcs = []
    for i in np.flatnonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0):
        wcs.append(brentq(lambda x: math.log(abs(one(x))), w[i], w[i + 1], xtol=1e-14 * w[i],
                          rtol=1e-13))
    wcs += [float(w[i]) for i in np.flatnonzero(lm == 0.0)]
    # Phase crossovers: Im L = 0 with Re L < 0.
    im = resp.imag
    w180 = []
    for i in np.flatnonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0):
        x = brentq(lambda x: one(x).imag, w[i], w[i + 1], xtol=1e-14 * w[i], rtol=1e-13)
        if one(x).real < 0:
            w180.append(x)
    w180 += [float(w[i]) for i in np.flatnonzero((im == 0.0) & (resp.real < 0))
             if 0 < i < len(w) - 1]
    # w = 0: a phase crossover if the static gain is finite and negative (python-control).
    static = _static_gain(loop, dt)
    if math.isfinite(static) and static < 0.0:
        w180.insert(0, 0.0)
    if dt is not None and w[-1] >= _nyquist(dt) * (1 - 1e-9):
        end = one(math.pi / dt)
        if end.real < 0 and (not w180 or w180[-1] < w[-2]):
            w180.append(math.pi / dt)

    stable = _closed_loop_stable(loop, dt)
    if wcs:
        pms = np.array([_wrap180(math.degrees(np.angle(one(x))) + 180.0) for x in wcs])
        k = int(np.argmin(np.abs(pms)))
        pm, wc = float(pms[k]), float(wcs[k])
        if stable:
            dm = min(math.radians(p % 360.0) / x for p, x in zip(pms, wcs, strict=True))
        else:
            dm = 0.0
    else:
        pm, wc, dm = math.inf, math.nan, math.inf if stable else 0.0
    if w180:
        gms = np.array([-20.0 * math.log10(abs(static if x == 0.0 else one(x))) for x in w180])
        k = int(np.argmin(np.abs(gms)))
        gm, wpc = float(gms[k]), float(w180[k])
    else:
        gms = np.array([])
        gm, wpc = math.inf, math.nan
    order_c = np.argsort(wcs, kind="stable") if wcs else np.array([], dtype=int)
    order_p = np.argsort(w180, kind="stable") if w180 else np.array([], dtype=int)

    nan = math.nan
    disk = _disk_margin(loop, w) if with_disk else DiskMargin(nan, nan, nan, nan)
    return Margins(
        gain_margin_db=gm,
        phase_crossover_rad_s=wpc,
        phase_margin_deg=pm,
        crossover_rad_s=wc,
        delay_margin_s=float(dm),
        disk_margin=disk,
        closed_loop_stable=stable,
        sample_time_s=dt,
        grid_rad_s=grid,
        gain_margins_db=tuple(float(gms[i]) for i in order_p),
        phase_crossovers_rad_s=tuple(float(w180[i]) for i in order_p),
        phase_margins_deg=tuple(float(pms[i]) for i in order_c) if wcs else (),
        crossovers_rad_s=tuple(float(wcs[i]) for i in order_c),
    )


# ---------------------------------------------------------------------------


def check_siso(system: Any, name: str = "loop") -> None:
    """Refuse (`ParameterError`, naming ``name``) anything but a SISO python-control system."""
    if not isinstance(system, ct.LTI):
        raise ParameterError(
            f"{name} is a {type(system).__name__}; allowed: a python-control StateSpace or "
            "TransferFunction"
        )
    if system.ninputs != 1 or system.noutputs != 1:
        raise ParameterError(
            f"{name} has {system.ninputs} inputs and {system.noutputs} outputs; allowed: SISO "
            "(1 and 1)"
        )


def _dt(loop: ct.LTI) -> float | None:
    dt = loop.dt
    if dt is None or dt is False or dt == 0:
        return None
    if dt is True:
        raise ParameterError("loop is discrete with unspecified sample time; allowed: dt > 0 seconds")
    return float(dt)


def _nyquist(dt: float) -> float:
    # The largest float whose product with dt stays at or below pi, so that
    # python-control's Nyquist check (w dt > pi) does not fire on the last point.
    w = math.pi / dt
    while w * dt > math.pi:
        w = math.nextafter(w, 0.0)
    return w


def resolve_grid(loop: ct.LTI, omega_grid: Any, dt: float | None) -> tuple[FrequencyGrid, np.ndarray]:
    """The grid a loop's margins are computed on, and its frequencies (rad/s).

    ``omega_grid`` as in `stability_margins` (None: `default_grid`); for a discrete
    loop (sample time ``dt`` s, None if continuous) the frequencies are checked
    against and clipped to the Nyquist frequency. Raises `ParameterError` for a grid
    that is not increasing, positive and finite, or that exceeds pi/dt.
    """
    if omega_grid is None:
        grid = default_grid(loop)
        w = grid.values()
    elif isinstance(omega_grid, FrequencyGrid):
        grid, w = omega_grid, omega_grid.values()
    else:
        w = np.asarray(omega_grid, dtype=float).reshape(-1)
        if w.size < 2 or not np.all(np.isfinite(w)) or w[0] <= 0 or np.any(np.diff(w) <= 0):
            raise ParameterError(
                "omega_grid must hold at least two increasing positive finite frequencies (rad/s)"
            )
        grid = FrequencyGrid(float(w[0]), float(w[-1]), int(w.size))
    if dt is not None:
        if w[-1] * dt > math.pi * (1 + 1e-12):
            raise ParameterError(
                f"omega_grid reaches {w[-1]:g} rad/s, above the Nyquist frequency "
                f"{math.pi / dt:g} rad/s of the discrete loop; allowed: frequencies <= pi/dt"
            )
        w = np.minimum(w, _nyquist(dt))
    return grid, w


def _wrap180(x: float) -> float:
    y = math.fmod(x + 180.0, 360.0)
    if y <= 0.0:
        y += 360.0
    return y - 180.0


def _zeros(loop: ct.LTI) -> np.ndarray:
    if isinstance(loop, ct.TransferFunction):
        return np.roots(np.asarray(loop.num[0][0], float))
    sys = loop if isinstance(loop, ct.StateSpace) else ct.ss(loop)
    n = sys.A.shape[0]
    if n == 0:
        return np.array([])
    # Invariant zeros: generalized eigenvalues of the Rosenbrock pencil.
    from scipy.linalg import eigvals

    big = np.block([[sys.A, sys.B], [sys.C, sys.D]])
    e = np.zeros_like(big)
    e[:n, :n] = np.eye(n)
    with np.errstate(all="ignore"):
        z = eigvals(big, e)
    return z[np.isfinite(z)]


def _static_gain(loop: ct.LTI, dt: float | None) -> float:
    """L at w = 0 (s = 0, or z = 1 for a discrete loop); inf with a pole there."""
    s0 = 1.0 if dt is not None else 0.0
    if isinstance(loop, ct.TransferFunction):
        num, den = np.asarray(loop.num[0][0], float), np.asarray(loop.den[0][0], float)
        d0 = float(np.polyval(den, s0))
        n0 = float(np.polyval(num, s0))
        roots = np.roots(den)
        if (abs(d0) <= 1e-12 * float(np.sum(np.abs(den)))
                or np.min(np.abs(roots - s0), initial=math.inf)
                <= 1e-8 * max(1.0, float(np.max(np.abs(roots), initial=0.0)))):
            return math.inf  # a pole at w = 0: an integrator
        return n0 / d0
    sys = loop if isinstance(loop, ct.StateSpace) else ct.ss(loop)
    a, b, c, d = sys.A, sys.B, sys.C, sys.D
    if a.size == 0:
        return float(d[0, 0])
    m = s0 * np.eye(a.shape[0]) - a
    eig = np.linalg.eigvals(a)
    if np.min(np.abs(eig - s0)) <= 1e-8 * max(1.0, float(np.max(np.abs(eig)))):
        return math.inf  # a pole at w = 0: an integrator
    return float((c @ np.linalg.solve(m, b))[0, 0] + d[0, 0])


def _closed_loop_stable(loop: ct.LTI, dt: float | None) -> bool:
    if isinstance(loop, ct.TransferFunction):
        num, den = np.asarray(loop.num[0][0], float), np.asarray(loop.den[0][0], float)
        size = max(num.size, den.size)
        char = np.pad(den, (size - den.size, 0)) + np.pad(num, (size - num.size, 0))
        poles = np.roots(char)
    else:
        sys = loop if isinstance(loop, ct.StateSpace) else ct.ss(loop)
        d = float(sys.D[0, 0])
        if abs(1.0 + d) < 1e-12:
            return False
        poles = np.linalg.eigvals(sys.A - sys.B @ sys.C / (1.0 + d)) if sys.A.size else np.array([])
    if dt is None:
        return bool(np.all(poles.real < 0))
    return bool(np.all(np.abs(poles) < 1))


def disk_alpha(loop: ct.LTI, w: np.ndarray) -> np.ndarray:
    """``ct.disk_margins(loop, w, skew=0.0, returnall=True)[0]``, bit for bit, faster.

    python-control builds the balanced sensitivity S - 1/2 as a state-space system and
    evaluates it with one ``solve(s I - A, B)`` per frequency (slycot absent); here the
    same system and the same solves, as one batched call. Where that call would not be
    the same computation (a pole on the grid, a state space of order <= 1, a frequency
    above Nyquist) python-control's own function is called.
    """
    eye = ct.ss([], [], [], np.eye(1))
    st = eye.feedback(loop) + 0.5 * (0.0 - 1) * eye  # as disk_margins builds it
    w = np.asarray(w, dtype=float)
    discrete = st.isdtime(strict=True)
    if st.nstates <= 1 or np.any(np.diff(w) < 0) or (discrete and np.any(w * st.dt > np.pi)):
        return ct.disk_margins(loop, w, skew=0.0, returnall=True)[0]
    s = np.exp(1j * w * st.dt) if discrete else 1j * w
    m = s[:, None, None] * np.eye(st.nstates)[None] - st.A[None]
    try:
        x = np.linalg.solve(m, np.broadcast_to(st.B.astype(complex), (len(s), *st.B.shape)))
    except np.linalg.LinAlgError:
        return ct.disk_margins(loop, w, skew=0.0, returnall=True)[0]
    return 1.0 / np.abs((st.C @ x + st.D)[:, 0, 0])


def _disk_margin(loop: ct.LTI, w: np.ndarray) -> DiskMargin:
    alpha = disk_alpha(loop, w)
    k = int(np.argmin(alpha))
    at, dgm, dpm = ct.disk_margins(loop, w[k:k + 1], skew=0.0, returnall=True)
    return DiskMargin(
        alpha=float(at[0]),
        gain_margin_db=float(dgm[0]),
        phase_margin_deg=float(dpm[0]),
        frequency_rad_s=float(w[k]),
    )
