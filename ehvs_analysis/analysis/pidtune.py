"""PI/PID tuning for a target phase margin at a loop crossover (pidtune-style).

Controller forms, exactly those the digital PID runs (`controllers`):

* continuous plant: ``C(s) = kp + ki/s + kd s/(tf_s s + 1)``;
* discrete plant with sample time Ts: ``C(z) = kp + ki Ts/(z - 1) + kd (1 - 1/z)/(tf_s + Ts - tf_s/z)``,
  the forward-Euler integral and the backward-Euler filtered derivative of
  ``_kernels.controller_step``/``controller_update``. Tuning the zero-order-hold model of the
  plant (`linearization.linearize` with ``sample_time_s``) with this form therefore
  gives the margins the digital loop actually has, sample-and-hold delay included.

The derivative acts on the measurement in the controller (no kick on reference
steps); the loop broken at the plant input is the same either way.

Given a crossover wc the gains solve ``C(wc) G(wc) = exp(j (PM - 180 deg))`` exactly:

* PI: two real unknowns, one complex equation, a 2x2 linear solve.
* PID: the zeros of the ideal part are placed together (Ti = 4 Td, i.e.
  ``ki = kp^2/(4 kd)``), and the derivative filter pole a decade above the crossover
  (``tf_s = 1/(10 wc)``), leaving Td to set the phase (smallest Td that reaches it,
  the least derivative action: least noise gain) and kp the magnitude.

When the target phase margin cannot be reached at the asked crossover with positive
gains, the best design there is returned instead, as MATLAB's pidtune does, with a
`PhaseMarginNotMetWarning` that says the margin reached: the target is moved to 1 deg
inside the range the form can reach at wc (a PI's phase lies strictly between that of
its integral term and 0, reached only as ki -> 0 or kp -> 0), and solved exactly. For
1/(s+1)^3 at 1 rad/s (plant phase -135 deg, so a PI reaches at most 45 deg) this gives
kp = 2.83, ki = 0.0494, PM = 44 deg, MATLAB's Kp = 2.83, Ki = 0.0495, PM = 44.0 deg.

Without a crossover, it is chosen by maximizing the integral gain ki along the curve
of designs that have exactly the target phase margin, subject to a gain margin of at
least ``min_gain_margin_db`` (6 dB) and a stable closed loop. This is the MIGO idea of
Astrom and Hagglund (Advanced PID Control, 2006, ch. 7): for a step load disturbance
the integrated error is 1/ki, so maximizing ki is the best low-frequency disturbance
rejection the robustness constraint allows. It trades bandwidth against robustness on
both ends of the curve: a low crossover is slow; pushing the crossover up makes the
plant's own phase lag use up the margin, so the PI's lag (its integral action) must
vanish, ki -> 0, and the loop becomes a P controller with a slow integral tail.
"""

from __future__ import annotations

import math
import warnings

import control as ct
import numpy as np
from scipy.optimize import brentq, minimize_scalar

from ..controllers import PidGains
from ..errors import ParameterError
from ..model.params import check_range
from .margins import (
    Margins,
    check_siso,
    default_grid,
    loop_response,
    stability_margins,
)

__all__ = ["DERIVATIVE_FILTER_FACTOR", "REACH_MARGIN_DEG", "ZERO_RATIO", "PhaseMarginNotMetWarning",
           "pid_controller", "pid_loop", "tune_pid"]

DERIVATIVE_FILTER_FACTOR = 10.0
"""PID derivative filter pole = this times the crossover: tf_s = 1/(10 wc)."""
ZERO_RATIO = 4.0
"""PID integral time over derivative time, Ti = 4 Td: the ideal PID's zeros coincide."""
MIN_GAIN_MARGIN_DB = 6.0
FORMS = ("PI", "PID")
REACH_MARGIN_DEG = 1.0
"""How far inside the reachable phase range the best design is put when the target is
out of reach at the asked crossover (deg): the range's ends need a zero gain."""


class PhaseMarginNotMetWarning(UserWarning):
    """`tune_pid` could not reach the target phase margin at the asked crossover and
    returned the best design there; the message gives the phase margin reached."""


def pid_controller(gains: PidGains, sample_time_s: float | None = None) -> ct.StateSpace:
    """The PID as an LTI system from -omega (the error at zero reference) to u.

    Parameters
    ----------
    gains : PidGains
        kp [V/(rad/s)], ki [V/rad], kd [V s^2/rad], tf_s [s].
    sample_time_s : float, optional
        None: the continuous form; else the digital form the controller runs
        (module docstring).

    Returns
    -------
    control.StateSpace
        Input: speed error [rad/s]; output: u [V].
    """
    kp, ki, kd, tf = gains.kp, gains.ki, gains.kd, gains.tf_s
    if sample_time_s is None:
        a = np.diag([0.0, -1.0 / tf])
        b = np.array([[1.0], [1.0]])
        c = np.array([[ki, -kd / tf**2]])
        d = np.array([[kp + kd / tf]])
        return ct.ss(a, b, c, d, name="pid")
    ts = float(sample_time_s)
    # Integral: I+ = I + ts ki e, output I. Derivative: D = (tf D_prev + kd (e - e_prev))/(tf + ts),
    # states (I, D_prev, e_prev).
    g = tf / (tf + ts)
    h = kd / (tf + ts)
    a = np.array([[1.0, 0.0, 0.0], [0.0, g, -h], [0.0, 0.0, 0.0]])
    b = np.array([[ts * ki], [h], [1.0]])
    c = np.array([[1.0, g, -h]])
    d = np.array([[kp + h]])
    return ct.ss(a, b, c, d, ts, name="pid")


def pid_loop(plant: ct.LTI, gains: PidGains) -> ct.StateSpace:
    """Loop transfer C G at the plant input (the digital form if the plant is discrete)."""
    return ct.series(ct.ss(plant), pid_controller(gains, _dt(plant)))


def tune_pid(
    plant: ct.LTI,
    *,
    form: str = "PI",
    phase_margin_deg: float = 60.0,
    crossover_rad_s: float | None = None,
    min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
) -> PidGains:
    """Tune a PI or PID for a phase margin, at a given or an automatically chosen crossover.

    Parameters
    ----------
    plant : control.StateSpace or control.TransferFunction
        SISO plant u -> y, proper, continuous or discrete (then the digital PID form
        is tuned, see the module docstring), in well-scaled units.
    form : {"PI", "PID"}
        Controller structure.
    phase_margin_deg : float
        Target phase margin (deg), in (0, 90).
    crossover_rad_s : float, optional
        Gain crossover (rad/s). None: choose it by the maximum-ki rule of the module
        docstring.
    min_gain_margin_db : float
        Smallest acceptable gain margin (dB) for the automatic crossover.

    Returns
    -------
    PidGains
        kp, ki, kd, tf_s (tf_s is 1/(10 wc) for a PID; for a PI the controllers'
        default, unused since kd = 0).

    Warns
    -----
    PhaseMarginNotMetWarning
        The target phase margin is out of the form's reach at the given crossover; the
        best design there is returned (module docstring) and the message says the phase
        margin it has.

    Raises
    ------
    ParameterError
        Unknown form, phase margin out of range, a non-proper or non-SISO plant, a
        crossover where no positive phase margin can be reached with positive gains, no
        crossover meeting the constraints, or a tuned loop that is unstable.
    """
    if form not in FORMS:
        raise ParameterError(f"form = {form!r}; allowed: 'PI', 'PID'")
    try:
        pm = float(phase_margin_deg)
    except (TypeError, ValueError):
        pm = math.nan
    if not (0.0 < pm < 90.0):
        raise ParameterError(
            f"phase_margin_deg = {phase_margin_deg!r} is out of range; allowed: (0, 90) deg"
        )
    check_range("tune_pid", "min_gain_margin_db", min_gain_margin_db, 0.0, 60.0,
                low_inclusive=True)
    _check_plant(plant)
    dt = _dt(plant)
    if crossover_rad_s is not None:
        wc = float(crossover_rad_s)
        nyq = math.pi / dt if dt is not None else math.inf
        if not (math.isfinite(wc) and 0.0 < wc < nyq):
            raise ParameterError(
                f"crossover_rad_s = {crossover_rad_s!r}; allowed: 0 < wc < {nyq:g} rad/s"
            )
        reached = _reachable_margin(plant, form, pm, wc)
        target = pm if reached is None else reached
        try:
            gains = _solve(plant, form, target, wc) if target > 0.0 else None
        except ParameterError as exc:  # a gain beyond PidGains' range
            raise ParameterError(
                f"a {target:g} deg phase margin at {wc:g} rad/s needs {form} gains beyond their "
                f"range ({exc}); allowed: a lower crossover") from None
        if gains is not None and reached is not None:
            warnings.warn(
                f"a {pm:g} deg phase margin is out of a {form}'s reach at {wc:g} rad/s (the "
                f"plant's phase there is {_plant_phase_deg(plant, wc):.4g} deg); returned the "
                f"best design there: phase margin {reached:.4g} deg (kp = {gains.kp:.4g}, "
                f"ki = {gains.ki:.4g}" + (f", kd = {gains.kd:.4g}" if gains.kd else "") + ")",
                PhaseMarginNotMetWarning, stacklevel=2)
        if gains is None:
            raise ParameterError(
                f"a {pm:g} deg phase margin at {wc:g} rad/s needs a negative gain with a {form} "
                "(the plant's phase there leaves no room); allowed: a crossover where the plant's "
                + (f"phase is between {pm - 180:g} and {pm - 90:g} deg" if form == "PI" else
                   f"phase is within the PID's reach (inside {pm - 270:g} to {pm - 90:g} deg)")
            )
        _check_stable(plant, gains, target, wc)
        return gains
    return _auto(plant, form, pm, float(min_gain_margin_db))


# ---------------------------------------------------------------------------


def _dt(plant: ct.LTI) -> float | None:
    dt = plant.dt
    if dt is None or dt is False or dt == 0:
        return None
    if dt is True:
        raise ParameterError("plant is discrete with unspecified sample time; allowed: dt > 0 s")
    return float(dt)


def _check_plant(plant: ct.LTI) -> None:
    check_siso(plant, "plant")
    if isinstance(plant, ct.TransferFunction):
        num = np.trim_zeros(np.asarray(plant.num[0][0], float), "f")
        den = np.trim_zeros(np.asarray(plant.den[0][0], float), "f")
        if num.size > den.size:
            raise ParameterError(
                f"plant is not proper (numerator degree {num.size - 1} > denominator degree "
                f"{den.size - 1}); allowed: a proper transfer function"
            )


def _integral_response(w: float, dt: float | None) -> complex:
    if dt is None:
        return 1.0 / (1j * w)
    return dt / (np.exp(1j * w * dt) - 1.0)


def _derivative_response(w: float, dt: float | None, tf: float) -> complex:
    if dt is None:
        s = 1j * w
        return s / (tf * s + 1.0)
    zi = np.exp(-1j * w * dt)
    return (1.0 - zi) / (tf + dt - tf * zi)


def _solve(plant: ct.LTI, form: str, pm: float, wc: float) -> PidGains | None:
    """Gains with |C G| = 1 and 180 + arg C G = pm at wc; None if a gain would be <= 0."""
    dt = _dt(plant)
    g = complex(loop_response(plant, np.array([wc]))[0])
    if not np.isfinite(g) or abs(g) == 0.0:
        return None
    target = np.exp(1j * math.radians(pm - 180.0)) / g
    hi = _integral_response(wc, dt)
    if form == "PI":
        ki = target.imag / hi.imag
        kp = target.real - ki * hi.real
        if not (kp > 0.0 and ki > 0.0):
            return None
        return PidGains(kp=float(kp), ki=float(ki), kd=0.0)
    tf = 1.0 / (DERIVATIVE_FILTER_FACTOR * wc)
    want = math.atan2(target.imag, target.real)

    def shape(td: np.ndarray | float) -> np.ndarray | complex:
        return 1.0 + hi / (ZERO_RATIO * td) + td * _derivative_response(wc, dt, tf)

    def phase_error(td: float) -> float:
        return float(_wrap(np.angle(shape(td)) - want))

    tds = np.logspace(-4, 3, 701) / wc
    err = _wrap(np.angle(shape(tds)) - want)
    for i in range(len(tds) - 1):
        if err[i] < 0.0 <= err[i + 1] and abs(err[i + 1] - err[i]) < math.pi:
            td = brentq(phase_error, tds[i], tds[i + 1], xtol=1e-15 * tds[i], rtol=1e-13)
            kp = abs(target) / abs(shape(td))
            return PidGains(kp=float(kp), ki=float(kp / (ZERO_RATIO * td)), kd=float(kp * td),
                            tf_s=float(tf))
    return None


def _plant_phase_deg(plant: ct.LTI, wc: float) -> float:
    """arg G(j wc) in deg, unwrapped along frequency from 1e-6 wc (where it is taken in
    (-180, 180]): the phase the loop really has, turns included."""
    w = np.geomspace(1e-6 * wc, wc, 2000)
    ph = np.unwrap(np.angle(loop_response(plant, w)))
    return float(np.degrees(ph[-1] - ph[0] + np.angle(np.exp(1j * ph[0]))))


def _reachable_margin(plant: ct.LTI, form: str, pm: float, wc: float) -> float | None:
    """None if ``pm`` is reachable at ``wc`` with positive gains; else the best phase
    margin there, `REACH_MARGIN_DEG` inside the reachable range (may be <= 0).

    The controller's phase at wc spans an open interval: for a PI from the integral
    term's phase (kp -> 0) to 0 (ki -> 0); for the PID form of `_solve` the range of its
    phase over the derivative time. The phase margin is 180 deg + arg G + arg C.
    """
    dt = _dt(plant)
    g = complex(loop_response(plant, np.array([wc]))[0])
    if not np.isfinite(g) or abs(g) == 0.0:
        return None
    hi = _integral_response(wc, dt)
    if form == "PI":
        lo_c, hi_c = float(np.angle(hi)), 0.0
    else:
        tf = 1.0 / (DERIVATIVE_FILTER_FACTOR * wc)
        tds = np.logspace(-4, 3, 701) / wc
        ang = np.unwrap(np.angle(1.0 + hi / (ZERO_RATIO * tds)
                                 + tds * _derivative_response(wc, dt, tf)))
        lo_c, hi_c = float(np.min(ang)), float(np.max(ang))
    # The controller phase needed, against the plant's unwrapped phase: a loop whose
    # phase has turned past -180 deg once more cannot be helped by a PI's lag or lead.
    want = math.radians(pm - 180.0 - _plant_phase_deg(plant, wc))
    if lo_c < want < hi_c:
        return None
    edge = math.radians(REACH_MARGIN_DEG)
    best = min(max(want, lo_c + edge), hi_c - edge)
    return pm + math.degrees(best - want)


def _wrap(x: np.ndarray | float) -> np.ndarray | float:
    return (x + math.pi) % (2 * math.pi) - math.pi


def _loop_margins(plant: ct.LTI, gains: PidGains) -> Margins:
    """Classical margins only (the disk margin is the costly part and not needed here)."""
    loop = pid_loop(plant, gains)
    return stability_margins(loop, omega_grid=default_grid(loop, points_per_decade=50),
                             with_disk=False)


def _check_stable(plant: ct.LTI, gains: PidGains, pm: float, wc: float) -> None:
    m = _loop_margins(plant, gains)
    if not m.closed_loop_stable:
        raise ParameterError(
            f"the {pm:g} deg design at {wc:g} rad/s (kp = {gains.kp:.4g}, ki = {gains.ki:.4g}) "
            "gives an unstable closed loop (another crossover or an unstable plant); allowed: "
            "another crossover or phase margin"
        )


def _auto(plant: ct.LTI, form: str, pm: float, min_gm_db: float) -> PidGains:
    dt = _dt(plant)
    poles = np.atleast_1d(plant.poles()).astype(complex)
    if dt is not None:
        poles = np.log(poles[np.abs(poles) > 0]) / dt
    mags = np.abs(poles)
    mags = mags[mags > 1e-9]
    lo = (mags.min() if mags.size else 1.0) / 100.0
    hi = (mags.max() if mags.size else 1.0) * 100.0
    if dt is not None:
        hi = min(hi, 0.2 * math.pi / dt)
    grid = np.logspace(math.log10(lo), math.log10(hi), 121)

    def feasible(wc: float) -> PidGains | None:
        gains = _solve(plant, form, pm, wc)
        if gains is None:
            return None
        m = _loop_margins(plant, gains)
        if not m.closed_loop_stable or m.gain_margin_db < min_gm_db:
            return None
        if abs(m.phase_margin_deg - pm) > 1e-6 or abs(m.crossover_rad_s - wc) > 1e-6 * wc:
            return None  # another crossover is the critical one
        return gains

    found = [(wc, feasible(wc)) for wc in grid]
    ok = [(wc, g) for wc, g in found if g is not None]
    if not ok:
        raise ParameterError(
            f"no crossover in [{lo:.3g}, {hi:.3g}] rad/s gives a {form} with {pm:g} deg phase "
            f"margin, >= {min_gm_db:g} dB gain margin and a stable loop; allowed: a smaller "
            "phase margin or gain margin requirement"
        )
    k = max(range(len(ok)), key=lambda i: ok[i][1].ki)
    wk = ok[k][0]
    i = int(np.searchsorted(grid, wk))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]

    def neg_ki(logw: float) -> float:
        g = feasible(10.0**logw)
        return -g.ki if g is not None else 0.0

    res = minimize_scalar(neg_ki, bounds=(math.log10(a), math.log10(b)), method="bounded",
                          options={"xatol": 1e-7})
    best = feasible(10.0**res.x)
    if best is None or best.ki < ok[k][1].ki:
        best = ok[k][1]
    return best
