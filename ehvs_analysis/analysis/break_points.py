"""Margins of a digital loop at every break point, and its multi-loop disk margin.

A loop has as many break points as signals on which the controller and the plant meet.
The controllers here meet the servo at three: the valve voltage (the plant input) and
the two sensors, speed and load pressure (the DSC family reads both, the PID only the
speed). Each break point gives a different SISO loop transfer, with a margin of its
own: a controller can keep 60 deg at the plant input and much less at a sensor.

One loop at a time
------------------
The loop is cut at one signal and every other connection stays closed:

* ``plant-input``: between the controller's output stage and the valve
  (`linearization.loop_transfer`);
* ``omega-sensor``: between the speed the plant has and the speed the controller reads,
  the pressure sensor connected;
* ``pressure-sensor``: the same at the pressure sensor, the speed sensor connected.

Each is a discrete state-space model in the scaled units of `linearization` (speed in
rad/s, pressure in MPa), in python-control's negative-feedback convention: closing the
cut with unity gain gives ``v = -L v``, return difference ``1 + L``. A gain margin
at a sensor is the factor by which that sensor's gain may change; a phase margin the
phase lag it may add. The controller's valve-area observer is fed by the voltage it
applied, so it stays inside the controller at every break point. All three loops
close to the same closed loop (the same poles); only the point of view differs.

Both sensors at once
--------------------
The multi-loop disk margin (Blight, Dailey and Gangsaas 1994; Seiler, Packard and
Gahinet 2020, "An introduction to disk margins") is the largest alpha such that the
loop stays stable for *simultaneous, independent* gain and phase variations
``f_i = (1 + delta_i/2)/(1 - delta_i/2)``, ``|delta_i| < alpha``, at both sensors
(skew 0, the balanced disk of `margins.DiskMargin`). With ``L`` the 2x2 loop at the
sensors and ``S = (I + L)^-1``, it is ``alpha = 1 / max_w mu(S - I/2)``, mu the
structured singular value for a diagonal complex perturbation.

Method: for two complex scalar blocks mu equals its D-scaled upper bound,
``mu(M) = min_{d > 0} sigma_max(diag(1, d) M diag(1, 1/d))`` (Packard and Doyle 1993,
the cases 2S + F <= 3), so the D-scaled bound, minimized over d at each grid frequency
(in closed form for 2x2, `_mu_upper`), is mu itself and the alpha here is exact on the
grid. The unscaled bound
``1 / max_w sigma_max(S - I/2)`` is also given, labelled conservative: it allows full
(coupled) perturbations, so it can only be smaller.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import control as ct
import numpy as np

from ..errors import ParameterError
from ..io.json_safe import json_safe
from ..model.params import PlantParams
from .linearization import MEASURED_OUTPUTS, PLANT_STATES, linearize, linearize_controller
from .margins import FrequencyGrid, Margins, default_grid, resolve_grid, stability_margins

__all__ = [
    "BREAK_POINTS",
    "BreakPointMargins",
    "MultiloopDiskMargin",
    "break_point_loop",
    "break_point_margins",
    "break_points_of",
    "multiloop_disk_margin",
    "sensor_loop",
]

BREAK_POINTS = ("plant-input", "omega-sensor", "pressure-sensor")
_SENSOR = {"omega-sensor": 0, "pressure-sensor": 1}
METHOD = ("mu of S - I/2 for a diagonal complex perturbation at both sensors (skew 0), "
          "by D-scaling, which is exact for two scalar blocks; alpha = 1/max over the grid")
SINGULAR_VALUE_LABEL = ("conservative: 1/max sigma_max(S - I/2), a lower bound on alpha "
                        "(it allows coupled perturbations)")


@dataclass(frozen=True)
class MultiloopDiskMargin:
    """Balanced disk margin for simultaneous independent perturbations at several loops.

    Attributes
    ----------
    alpha : float
        1/max over the grid of mu(S - I/2) (module docstring); every simultaneous set
        of sensor factors f_i with |delta_i| < alpha leaves the loop stable.
    gain_margin_db, phase_margin_deg : float
        The gain range [1/g, g] (g in dB) and phase range (+-deg) that disk guarantees
        in every loop at once.
    frequency_rad_s : float
        Grid frequency of the peak of mu.
    alpha_singular_value_bound : float
        1/max sigma_max(S - I/2): conservative (never above ``alpha``).
    loops : tuple of str
        The break points perturbed together.
    method, singular_value_bound : str
        How alpha was computed; what the singular-value bound is.
    closed_loop_stable : bool
        Whether the nominal closed loop is stable (alpha is 0 if not).
    """

    alpha: float
    gain_margin_db: float
    phase_margin_deg: float
    frequency_rad_s: float
    alpha_singular_value_bound: float
    loops: tuple[str, ...]
    closed_loop_stable: bool
    method: str = METHOD
    singular_value_bound: str = SINGULAR_VALUE_LABEL

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; an infinite margin becomes None."""
        return json_safe(asdict(self))


@dataclass(frozen=True)
class BreakPointMargins:
    """A loop's margins at each of its break points, and at its sensors together.

    Attributes
    ----------
    controller : str
        The controller's name.
    margins : dict of str to Margins
        By break point (`BREAK_POINTS` order; the PID has no pressure sensor).
    worst : str
        The break point with the smallest disk margin alpha.
    multiloop : MultiloopDiskMargin or None
        Both sensors perturbed at once; None with a single sensor.
    open_loop_unstable_poles : dict of str to int
        By break point, the loop transfer's poles outside the unit circle: with the
        cut open, the rest of the loop can be unstable (the DSC's speed loop without
        its pressure feedback), and the closed loop is then stable only because the
        Nyquist curve encircles -1 that many times: such a loop also has a *lower*
        gain margin, a gain loss that destabilizes it (negative in dB).
    """

    controller: str
    margins: dict[str, Margins]
    worst: str
    multiloop: MultiloopDiskMargin | None
    open_loop_unstable_poles: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        """``break_points`` (each `Margins.to_dict` and its ``open_loop_unstable_poles``),
        ``worst_break_point``, ``multiloop_disk_margin`` (None with one sensor)."""
        return {
            "break_points": {k: {**m.to_dict(),
                                 "open_loop_unstable_poles": self.open_loop_unstable_poles[k]}
                             for k, m in self.margins.items()},
            "worst_break_point": self.worst,
            "multiloop_disk_margin": None if self.multiloop is None else self.multiloop.to_dict(),
        }


def _parts(controller, omega_rad_s, torque_nm, params, sample_time_s):
    lin = linearize_controller(controller, omega_rad_s, torque_nm, params, sample_time_s)
    plant = linearize(omega_rad_s, torque_nm, params, outputs="measured",
                      sample_time_s=lin.sample_time_s)
    ac, bc, cc, dc = lin.system.A, lin.system.B, lin.system.C, lin.system.D
    by, bu, dy = bc[:, :2], bc[:, 3:4], dc[:, :2]
    # The controller as seen from its sensors: its observer fed by its own output.
    k_a, k_b = ac + bu @ cc, by + bu @ dy
    return lin, plant, (k_a, k_b, cc, dy)


def break_points_of(controller, omega_rad_s: float = 40.0, torque_nm: float = -0.7,
                    params: PlantParams | None = None,
                    sample_time_s: float = 1e-4) -> tuple[str, ...]:
    """The break points a controller has: the plant input and each sensor it reads."""
    return _points(_parts(controller, omega_rad_s, torque_nm, params, sample_time_s))


def _points(parts) -> tuple[str, ...]:
    _, _, (_, k_b, _, dy) = parts
    used = [bp for bp, i in _SENSOR.items() if np.any(k_b[:, i]) or np.any(dy[:, i])]
    return ("plant-input", *used)


def sensor_loop(controller, omega_rad_s: float = 40.0, torque_nm: float = -0.7,
                params: PlantParams | None = None, sample_time_s: float = 1e-4) -> ct.StateSpace:
    """The 2x2 loop transfer at both sensors (speed rad/s, pressure MPa), both cut.

    Input: the measurements the controller reads; output: minus the plant's speed and
    pressure (negative-feedback convention, return difference ``I + L``).
    """
    params = params if params is not None else PlantParams()
    return _sensor_loop(_parts(controller, omega_rad_s, torque_nm, params, sample_time_s))


def _sensor_loop(parts) -> ct.StateSpace:
    lin, plant, (k_a, k_b, cc, dy) = parts
    ap, bp, cp_ = plant.A, plant.B, plant.C
    n_c = k_a.shape[0]
    a = np.block([[ap, bp @ cc], [np.zeros((n_c, ap.shape[0])), k_a]])
    b = np.vstack([bp @ dy, k_b])
    c = -np.hstack([cp_, np.zeros((2, n_c))])
    return ct.ss(a, b, c, np.zeros((2, 2)), lin.sample_time_s,
                 inputs=[f"{s}_meas" for s in MEASURED_OUTPUTS],
                 outputs=[f"minus_{s}" for s in MEASURED_OUTPUTS],
                 states=[*PLANT_STATES, *lin.system.state_labels], name=f"sensors_{lin.name}")


def break_point_loop(controller, break_point: str = "plant-input", omega_rad_s: float = 40.0,
                     torque_nm: float = -0.7, params: PlantParams | None = None,
                     sample_time_s: float = 1e-4) -> ct.StateSpace:
    """SISO loop transfer cut at one break point, every other connection closed.

    Parameters
    ----------
    controller : str or Controller
        A controller name (default gains) or object.
    break_point : {"plant-input", "omega-sensor", "pressure-sensor"}
        Where the loop is cut (module docstring).
    omega_rad_s, torque_nm, params, sample_time_s
        As `linearization.loop_transfer`.

    Returns
    -------
    control.StateSpace
        Discrete SISO loop, negative-feedback convention (return difference 1 + L).

    Raises
    ------
    ParameterError
        An unknown break point, a sensor the controller does not read, or see
        `linearization.linearize_controller`.
    """
    if break_point not in BREAK_POINTS:
        raise ParameterError(f"break_point = {break_point!r}; allowed: "
                             + ", ".join(repr(b) for b in BREAK_POINTS))
    params = params if params is not None else PlantParams()
    return _loop(_parts(controller, omega_rad_s, torque_nm, params, sample_time_s), break_point)


def _loop(parts, break_point: str) -> ct.StateSpace:
    lin, plant, (k_a, k_b, cc, dy) = parts
    ap, bp, cp_ = plant.A, plant.B, plant.C
    n_p, n_c = ap.shape[0], k_a.shape[0]
    states = [*PLANT_STATES, *lin.system.state_labels]
    if break_point == "plant-input":
        a = np.block([[ap, np.zeros((n_p, n_c))], [k_b @ cp_, k_a]])
        b = np.vstack([bp, np.zeros((n_c, 1))])
        c = -np.hstack([dy @ cp_, cc])
        return ct.ss(a, b, c, np.zeros((1, 1)), lin.sample_time_s, inputs=["u_v"],
                     outputs=["minus_u_cmd_v"], states=states, name=f"loop_{lin.name}")
    i = _SENSOR[break_point]
    if break_point not in _points(parts):
        raise ParameterError(f"{lin.name} does not read the {break_point.split('-')[0]} "
                             f"sensor; allowed: {', '.join(_points(parts))}")
    keep = np.eye(2)
    keep[i, i] = 0.0  # the other sensor stays connected
    e = np.zeros((2, 1))
    e[i, 0] = 1.0
    a = np.block([[ap + bp @ dy @ keep @ cp_, bp @ cc], [k_b @ keep @ cp_, k_a]])
    b = np.vstack([bp @ dy @ e, k_b @ e])
    c = -np.hstack([cp_[i:i + 1], np.zeros((1, n_c))])
    name = MEASURED_OUTPUTS[i]
    return ct.ss(a, b, c, np.zeros((1, 1)), lin.sample_time_s, inputs=[f"{name}_meas"],
                 outputs=[f"minus_{name}"], states=states,
                 name=f"loop_{lin.name}_{break_point}")


def multiloop_disk_margin(loop: ct.LTI, omega_grid: np.ndarray | FrequencyGrid | None = None,
                          *, loops: tuple[str, ...] = ()) -> MultiloopDiskMargin:
    """Balanced multi-loop disk margin of a square MIMO loop transfer (module docstring).

    Parameters
    ----------
    loop : control.StateSpace
        Square loop transfer L, continuous or discrete, negative-feedback convention.
    omega_grid : array_like or FrequencyGrid, optional
        Frequencies (rad/s); default: `margins.default_grid` of the loop's first
        channel (its poles are the whole system's).
    loops : tuple of str
        Names of the channels, for the record.

    Returns
    -------
    MultiloopDiskMargin
    """
    if not isinstance(loop, ct.LTI) or loop.ninputs != loop.noutputs or loop.ninputs < 1:
        raise ParameterError("loop must be a square python-control LTI system "
                             "(as many inputs as outputs)")
    sys = loop if isinstance(loop, ct.StateSpace) else ct.ss(loop)
    dt = None if not sys.dt else float(sys.dt)
    if omega_grid is None:
        siso = ct.ss(sys.A, sys.B[:, :1], sys.C[:1], sys.D[:1, :1], sys.dt)
        omega_grid = default_grid(siso)
    _, w = resolve_grid(ct.ss(sys.A, sys.B[:, :1], sys.C[:1], sys.D[:1, :1], sys.dt),
                        omega_grid, dt)
    n = sys.ninputs
    eye = np.eye(n)
    # S = (I + L)^-1 from its own realization (finite where L has a pole on the grid).
    inv = np.linalg.inv(eye + sys.D)
    sens = ct.ss(sys.A - sys.B @ inv @ sys.C, sys.B @ inv, -inv @ sys.C, inv, sys.dt)
    m = _mimo_response(sens, w) - 0.5 * eye[None]
    sv = np.linalg.svd(m, compute_uv=False)[:, 0]
    mu = _mu_upper(m)
    k = int(np.argmax(mu))
    stable = _mimo_closed_loop_stable(sys, dt)
    alpha = 1.0 / mu[k] if stable else 0.0
    alpha_sv = 1.0 / float(np.max(sv)) if stable else 0.0
    gm, pm = _disk_gain_phase(alpha)
    return MultiloopDiskMargin(
        alpha=float(alpha), gain_margin_db=gm, phase_margin_deg=pm,
        frequency_rad_s=float(w[k]), alpha_singular_value_bound=float(alpha_sv),
        loops=tuple(loops), closed_loop_stable=stable,
    )


def break_point_margins(controller, omega_rad_s: float = 40.0, torque_nm: float = -0.7,
                        params: PlantParams | None = None,
                        sample_time_s: float = 1e-4) -> BreakPointMargins:
    """`margins.stability_margins` at every break point the controller has, the worst
    (smallest disk alpha) named, and the multi-loop disk margin at both sensors."""
    params = params if params is not None else PlantParams()
    parts = _parts(controller, omega_rad_s, torque_nm, params, sample_time_s)
    points = _points(parts)
    grid = default_grid(_loop(parts, "plant-input"))
    out, unstable = {}, {}
    for bp in points:
        loop = _loop(parts, bp)
        out[bp] = stability_margins(loop, omega_grid=grid)
        # Outside the unit circle by more than round-off (the PI's integrator sits on it).
        unstable[bp] = int(np.sum(np.abs(np.linalg.eigvals(loop.A)) > 1.0 + 1e-9))
    # Ties (the PID's single-sensor loop is the same at its input and at its sensor)
    # go to the earlier break point.
    least = min(out[bp].disk_margin.alpha for bp in points)
    worst = next(bp for bp in points if out[bp].disk_margin.alpha <= least * (1 + 1e-9))
    sensors = tuple(bp for bp in points if bp in _SENSOR)
    multi = None
    if len(sensors) == 2:
        multi = multiloop_disk_margin(_sensor_loop(parts), grid, loops=sensors)
    name = controller if isinstance(controller, str) else controller.name
    return BreakPointMargins(controller=name, margins=out, worst=worst, multiloop=multi,
                             open_loop_unstable_poles=unstable)


# ---------------------------------------------------------------------------


def _mimo_response(sys: ct.StateSpace, w: np.ndarray) -> np.ndarray:
    """L(jw) or L(e^{jw dt}) for every frequency: shape (len(w), outputs, inputs)."""
    s = np.exp(1j * w * sys.dt) if sys.dt else 1j * w
    a, b, c, d = sys.A, sys.B, sys.C, sys.D
    if a.size == 0:
        return np.broadcast_to(d.astype(complex), (w.size, *d.shape)).copy()
    mat = s[:, None, None] * np.eye(a.shape[0])[None] - a[None]
    x = np.linalg.solve(mat, np.broadcast_to(b.astype(complex), (w.size, *b.shape)))
    return c[None] @ x + d[None]


def _mu_upper(m: np.ndarray) -> np.ndarray:
    """min over positive diagonal D of sigma_max(D M D^-1), for a stack of 2x2 matrices
    (shape (k, 2, 2)): mu itself for two scalar blocks (module docstring).

    For 2x2, sigma_max^2 = (F + sqrt(F^2 - 4 |det M|^2))/2 with F the squared Frobenius
    norm; det is unchanged by the scaling, so the optimum minimizes F:
    d^2 = |m01|/|m10|, F = |m00|^2 + |m11|^2 + 2 |m01| |m10|.
    """
    if m.shape[1:] == (1, 1):
        return np.abs(m[:, 0, 0])
    if m.shape[1:] != (2, 2):
        raise ParameterError(f"the multi-loop disk margin is implemented for 2 loops; got "
                             f"{m.shape[1]}")
    f = (np.abs(m[:, 0, 0]) ** 2 + np.abs(m[:, 1, 1]) ** 2
         + 2.0 * np.abs(m[:, 0, 1]) * np.abs(m[:, 1, 0]))
    det2 = np.abs(m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]) ** 2
    return np.sqrt((f + np.sqrt(np.maximum(f * f - 4.0 * det2, 0.0))) / 2.0)


def _disk_gain_phase(alpha: float) -> tuple[float, float]:
    """Gain (dB) and phase (deg) ranges of the skew-0 disk of size alpha."""
    pm = math.degrees(2.0 * math.atan(alpha / 2.0))
    if alpha >= 2.0:
        return math.inf, pm
    return 20.0 * math.log10((1.0 + alpha / 2.0) / (1.0 - alpha / 2.0)), pm


def _mimo_closed_loop_stable(sys: ct.StateSpace, dt: float | None) -> bool:
    n = sys.ninputs
    lhs = np.eye(n) + sys.D
    acl = sys.A - sys.B @ np.linalg.solve(lhs, sys.C)
    poles = np.linalg.eigvals(acl) if acl.size else np.array([])
    return bool(np.all(np.abs(poles) < 1)) if dt else bool(np.all(poles.real < 0))
