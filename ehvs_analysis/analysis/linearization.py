"""Small-signal models of the servo and of its digital loops about an operating point.

Scaling
-------
Every model here is in scaled units, because the SI model spans thirteen decades
(p_L ~ 1e6 Pa, A_sv ~ 1e-7 m^2, a6 ~ 6e11) and python-control then loses it (with
slycot, its state-space to transfer-function conversion returns 0/1 and the margins
come out infinite without an error; docs/model.md, numerical traps). The plant state is

    x = (omega [rad/s], p_L [MPa], A_sv [mm^2]) = T x_SI,  T = diag(1, 1e-6, 1e6),

so ``A = T A_SI T^-1`` and ``B = T B_SI`` (`STATE_SCALE` holds the SI size of one
unit of each state). The input stays u_v in V, the speed output omega in rad/s. The
Jacobian is the analytic one (`plant.plant_jacobian`), not a finite difference
(python-control's ``linearize`` uses an absolute step of 1e-6, wrong for p_L).

Digital loops
-------------
The controllers run at a sample time Ts and hold u in between (zero-order hold). The
loop models are therefore *discrete-time*: the plant is discretized exactly for the
hold (``ZOH``, matrix exponential), and the controller is the small-signal model of
the very law the simulation runs, obtained by differentiating the compiled per-sample
functions ``_kernels.controller_step`` + ``controller_update`` (central differences in scaled
units, about the controller's own steady state). The sample-and-hold delay is then
exact, not a Pade approximation. The measurement at sample k is taken at t_k and u_k is
applied at once (no computation delay), as in `simulation.simulate`.

Boundary layers: sat(x/phi) is linear with slope 1/phi inside its layer, and tanh(x/phi)
has slope 1/phi at 0; every equilibrium in the studied range lies inside the layers, so
the linear model is valid there. sign() is discontinuous at the sliding surface and
has no linearization: asking for one raises `ParameterError`.

Where the loop is broken: at the plant input, between the controller's output stage
(after the saturation) and the valve. The controller's internal copy of the valve
model (the A_sv observer of the DSC family) and the PID's anti-windup are fed by the
voltage the controller itself applied, so they stay inside the controller: a gain or
phase error of the valve does not reach them, just as in the hardware. The loop
transfer ``L`` follows python-control's negative-feedback convention: the closed loop
is ``u = -L u``, so its return difference is ``1 + L``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import control as ct
import numpy as np

from .._kernels import CS, N_CSTATE, N_INTERNALS, Kind, controller_step, controller_update
from ..controllers import Controller, resolve_controller
from ..errors import ParameterError
from ..model.params import PlantParams, check_range, plant_coefficients
from ..model.plant import Equilibrium, equilibrium, plant_jacobian

__all__ = [
    "STATE_SCALE",
    "LinearController",
    "closed_loop_reference",
    "linearize",
    "linearize_controller",
    "loop_transfer",
]

STATE_SCALE = np.array([1.0, 1e6, 1e-6])
"""SI size of one scaled unit of (omega, p_L, A_sv): 1 rad/s, 1 MPa = 1e6 Pa, 1 mm^2 = 1e-6 m^2."""

PLANT_STATES = ("omega_rad_s", "p_load_mpa", "valve_area_mm2")
MEASURED_OUTPUTS = ("omega_rad_s", "p_load_mpa")
CONTROLLER_INPUTS = ("omega_meas_rad_s", "p_meas_mpa", "omega_ref_rad_s", "u_applied_v")

# Controller states linearized for each kind: (index in the state vector, scaled name,
# SI name, SI size of one scaled unit). Other entries of the state vector are either scratch values
# rewritten from the inputs every sample, or (Kalman covariance) independent of the
# signals and frozen at their converged value.
_DSC_STATES = (
    (CS.ALPHA1, "alpha_1_mpa", "alpha_1_pa", 1e6),
    (CS.ALPHA2, "alpha_2_mm2", "alpha_2_m2", 1e-6),
    (CS.AHAT, "valve_area_hat_mm2", "valve_area_hat_m2", 1e-6),
)
_STATES = {
    Kind.PID: (
        (CS.INTEG, "integral_v", "integral_v", 1.0),
        (CS.DFILT, "derivative_v", "derivative_v", 1.0),
        (CS.WPREV, "omega_prev_rad_s", "omega_prev_rad_s", 1.0),
    ),
    Kind.DSC: _DSC_STATES,
    Kind.ADSC: (*_DSC_STATES, (CS.THAT, "torque_hat_nm", "torque_hat_nm", 1.0)),
    Kind.KFDSC: (*_DSC_STATES, (CS.KF_W, "kf_omega_rad_s", "kf_omega_rad_s", 1.0),
               (CS.KF_T, "kf_torque_nm", "kf_torque_nm", 1.0)),
}
# Input SI sizes of one scaled unit: omega, p (MPa), reference, applied u.
_INPUT_SCALE = np.array([1.0, 1e6, 1.0, 1.0])
# Central-difference step in scaled units: far inside every boundary layer (the
# narrowest default is 0.2 MPa / 0.2 mm^2) and far above round-off of O(1) values.
_FD_STEP = 1e-5


def linearize(
    omega_rad_s: float,
    torque_nm: float,
    params: PlantParams | None = None,
    *,
    outputs: str = "omega",
    sample_time_s: float | None = None,
) -> ct.StateSpace:
    """Linearize the plant about its equilibrium at a speed and a torque.

    Parameters
    ----------
    omega_rad_s : float
        Equilibrium speed (rad/s).
    torque_nm : float
        External torque held there (N m, negative resists rotation).
    params : PlantParams, optional
        Physical parameters (default: `PlantParams()`).
    outputs : {"omega", "measured"}
        ``"omega"``: the SISO model u_v [V] -> omega [rad/s]. ``"measured"``: both
        measured outputs, omega [rad/s] and p_L [MPa].
    sample_time_s : float, optional
        If given, the model is discretized exactly for a zero-order hold at this
        sample time (s).

    Returns
    -------
    control.StateSpace
        Deviation model about the equilibrium, states (omega [rad/s], p_L [MPa],
        A_sv [mm^2]) (see the module docstring for the scaling), input u_v [V].

    Raises
    ------
    ParameterError
        If the supply pressure cannot hold the operating point, the voltage exceeds
        u_max, or ``outputs`` is unknown.
    """
    params = params if params is not None else PlantParams()
    a, b = _plant_scaled(omega_rad_s, torque_nm, params)
    if outputs == "omega":
        c, names = np.array([[1.0, 0.0, 0.0]]), ("omega_rad_s",)
    elif outputs == "measured":
        c, names = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), MEASURED_OUTPUTS
    else:
        raise ParameterError(f"outputs = {outputs!r}; allowed: 'omega', 'measured'")
    sys = ct.ss(a, b[:, None], c, np.zeros((len(names), 1)),
                inputs=["u_v"], outputs=list(names), states=list(PLANT_STATES),
                name="plant")
    if sample_time_s is None:
        return sys
    ts = _sample_time(sample_time_s)
    return _zoh(sys, ts, "plant")


@dataclass(frozen=True)
class LinearController:
    """Small-signal model of a digital controller about its steady state.

    Attributes
    ----------
    name : str
        The controller's name (``"pid"``, ``"dsc"``, ...).
    system : control.StateSpace
        Discrete-time model (sample time ``sample_time_s``), inputs
        (omega_meas [rad/s], p_meas [MPa], omega_ref [rad/s], u_applied [V]) and
        output u_cmd [V]; states as in ``state_names``, scaled like the plant's
        (MPa, mm^2). ``u_applied`` is the voltage the controller applied (its own
        output, fed to its valve observer and anti-windup).
    reference_rad_s : float
        The reference that holds the operating point. It differs from the speed where
        the controller's torque or model is wrong and it has no integral action (the
        non-adaptive DSC at a torque other than its nominal one: a steady error).
    state_si : dict of str to float
        Steady state of the controller's internal states in SI units (Pa, m^2, N m, V).
    sample_time_s : float
        Sample time (s).
    """

    name: str
    system: ct.StateSpace
    reference_rad_s: float
    state_si: dict[str, float] = field(default_factory=dict)
    sample_time_s: float = 1e-4


def linearize_controller(
    controller: str | Controller,
    omega_rad_s: float = 40.0,
    torque_nm: float = -0.7,
    params: PlantParams | None = None,
    sample_time_s: float = 1e-4,
) -> LinearController:
    """Linearize a controller's per-sample law about the closed loop's steady state.

    The steady state is the one where the plant sits at its equilibrium
    (``omega_rad_s``, ``torque_nm``): the controller's states are stationary and its
    command equals the equilibrium voltage. It is found by Newton's method on the
    compiled law; the reference that holds it is part of the solution. The Kalman
    covariance of ``kf-dsc`` evolves independently of the signals and is frozen at its
    converged (steady-state Riccati) value.

    Parameters
    ----------
    controller : str or Controller
        A controller name (default gains) or object.
    omega_rad_s, torque_nm : float
        Operating point: speed (rad/s) and true external torque (N m).
    params : PlantParams, optional
        The true plant (default: `PlantParams()`). The controller's design model is ``controller.model`` if set,
        else this plant.
    sample_time_s : float
        Controller sample time (s).

    Returns
    -------
    LinearController

    Raises
    ------
    ParameterError
        For a sign() switching law (no linearization), an unreachable operating point,
        or when the controller has no steady state there (e.g. a boundary layer
        saturated by a large torque mismatch).
    """
    params = params if params is not None else PlantParams()
    ctrl = resolve_controller(controller)
    ts = _sample_time(sample_time_s)
    _check_linearizable(ctrl)
    eq = equilibrium(omega_rad_s, torque_nm, params)
    kind = int(ctrl.kind)
    cp = ctrl.pack()
    cm = plant_coefficients(ctrl.model if ctrl.model is not None else params)
    states = _linearized_states(ctrl, kind)
    idx = np.array([s[0] for s in states], dtype=np.int64)
    scale = np.array([s[3] for s in states])
    law = _scaled_law(ctrl, kind, cp, cm, ts, idx, scale)
    w_eq, p_eq = eq.omega_rad_s, eq.p_load_pa / STATE_SCALE[1]
    x0 = _state_guess(eq, torque_nm, idx) / scale
    xc, ref = _steady_state(ctrl.name, law, x0, w_eq, p_eq, eq.u_v)
    a, b, c, d = _law_jacobians(law, xc, np.array([w_eq, p_eq, ref, eq.u_v]))
    names = [s[1] for s in states]
    system = ct.ss(a, b, c, d, ts, inputs=list(CONTROLLER_INPUTS), outputs=["u_cmd_v"],
                   states=names, name=ctrl.name)
    return LinearController(
        name=ctrl.name,
        system=system,
        reference_rad_s=float(ref),
        state_si={s[2]: float(v) for s, v in zip(states, xc * scale, strict=True)},
        sample_time_s=ts,
    )


def loop_transfer(
    controller: str | Controller,
    omega_rad_s: float = 40.0,
    torque_nm: float = -0.7,
    params: PlantParams | None = None,
    sample_time_s: float = 1e-4,
) -> ct.StateSpace:
    """Discrete loop transfer of a digital controller and the servo, broken at the plant input.

    Parameters
    ----------
    controller : str or Controller
        A controller name (default gains) or object.
    omega_rad_s, torque_nm : float
        Operating point: speed (rad/s) and true torque (N m).
    params : PlantParams, optional
        The true plant (default: `PlantParams()`).
    sample_time_s : float
        Controller sample time (s); the plant is discretized exactly for its
        zero-order hold.

    Returns
    -------
    control.StateSpace
        SISO, discrete (dt = ``sample_time_s``), input: the voltage entering the valve
        [V]; output: minus the controller's command [V] (negative-feedback convention,
        return difference ``1 + L``). States: the plant's (rad/s, MPa, mm^2) then the
        controller's (see `LinearController`).

    Raises
    ------
    ParameterError
        See `linearize_controller`.
    """
    lin = linearize_controller(controller, omega_rad_s, torque_nm, params, sample_time_s)
    plant = linearize(omega_rad_s, torque_nm, params, outputs="measured",
                      sample_time_s=lin.sample_time_s)
    a, b, c = _series(plant, lin)
    return ct.ss(a, b, c, np.zeros((1, 1)), lin.sample_time_s, inputs=["u_v"],
                 outputs=["minus_u_cmd_v"], states=[*PLANT_STATES, *lin.system.state_labels],
                 name=f"loop_{lin.name}")


def closed_loop_reference(
    controller: str | Controller,
    omega_rad_s: float = 40.0,
    torque_nm: float = -0.7,
    params: PlantParams | None = None,
    sample_time_s: float = 1e-4,
) -> ct.StateSpace:
    """Discrete closed-loop small-signal model from the speed reference to the speed.

    Same linearization as `loop_transfer`, loop closed. Its step response predicts the
    nonlinear loop's response to a small reference step at the operating point.

    Returns
    -------
    control.StateSpace
        SISO, discrete, input omega_ref [rad/s] (deviation), output omega [rad/s]
        (deviation); poles are the closed loop's.
    """
    lin = linearize_controller(controller, omega_rad_s, torque_nm, params, sample_time_s)
    plant = linearize(omega_rad_s, torque_nm, params, outputs="measured",
                      sample_time_s=lin.sample_time_s)
    ap, bp, cp_ = plant.A, plant.B, plant.C
    ac, bc, cc, dc = lin.system.A, lin.system.B, lin.system.C, lin.system.D
    by, br, bu = bc[:, :2], bc[:, 2:3], bc[:, 3:4]
    dy, dr = dc[:, :2], dc[:, 2:3]
    # u = cc xc + dy y + dr r; the observer sees the same u.
    a = np.block([
        [ap + bp @ dy @ cp_, bp @ cc],
        [(by + bu @ dy) @ cp_, ac + bu @ cc],
    ])
    b = np.vstack([bp @ dr, br + bu @ dr])
    c = np.hstack([cp_[:1], np.zeros((1, ac.shape[0]))])
    return ct.ss(a, b, c, np.zeros((1, 1)), lin.sample_time_s, inputs=["omega_ref_rad_s"],
                 outputs=["omega_rad_s"], states=[*PLANT_STATES, *lin.system.state_labels],
                 name=f"closed_loop_{lin.name}")


# ---------------------------------------------------------------------------


def _plant_scaled(omega_rad_s: float, torque_nm: float,
                  params: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    eq = equilibrium(omega_rad_s, torque_nm, params)
    a_si, b_si = plant_jacobian(eq.state, eq.u_v, eq.torque_nm, params)
    t = 1.0 / STATE_SCALE
    return (t[:, None] * a_si) * STATE_SCALE[None, :], t * b_si


def _sample_time(sample_time_s: float) -> float:
    check_range("linear", "sample_time_s", sample_time_s, 1e-7, 1.0)
    return float(sample_time_s)


def _zoh(sys: ct.StateSpace, ts: float, name: str) -> ct.StateSpace:
    """Exact zero-order-hold discretization (python-control's `sample_system`, "zoh")."""
    return ct.sample_system(sys, ts, "zoh", name=name)


def _series(plant: ct.StateSpace, lin: LinearController):
    """Matrices of L = -K P broken at the plant input, K with its u_applied path closed."""
    ap, bp, cp_ = plant.A, plant.B, plant.C
    ac, bc, cc, dc = lin.system.A, lin.system.B, lin.system.C, lin.system.D
    by, bu = bc[:, :2], bc[:, 3:4]
    dy = dc[:, :2]
    n_c = ac.shape[0]
    a = np.block([
        [ap, np.zeros((3, n_c))],
        [(by + bu @ dy) @ cp_, ac + bu @ cc],
    ])
    b = np.vstack([bp, np.zeros((n_c, 1))])
    c = -np.hstack([dy @ cp_, cc])
    return a, b, c


def _check_linearizable(ctrl: Controller) -> None:
    """A sign() switching law is discontinuous at the sliding surface: no linearization."""
    dsc = getattr(ctrl, "dsc", None)
    if dsc is not None and dsc.switching == "sign":
        raise ParameterError(
            f"{ctrl.name}: dsc.switching = 'sign' has no linearization (sign() is discontinuous "
            "at the sliding surface); allowed: 'sat' or 'tanh', whose slope 1/phi inside the "
            "boundary layer is linearized"
        )


def _linearized_states(ctrl: Controller, kind: int) -> tuple[tuple[int, str, str, float], ...]:
    """The controller states to linearize (`_STATES`); a PID keeps its integrator only
    with ki > 0 and its derivative filter only with kd > 0."""
    states = _STATES[kind]
    if kind == Kind.PID:
        g = ctrl.pid
        keep = [CS.INTEG] if g.ki > 0.0 else []
        if g.kd > 0.0:
            keep += [CS.DFILT, CS.WPREV]
        states = tuple(s for s in states if s[0] in keep)
    return states


def _scaled_law(ctrl: Controller, kind: int, cp: np.ndarray, cm: np.ndarray, ts: float,
                idx: np.ndarray, scale: np.ndarray):
    """The compiled per-sample law as a function of the linearized states ``idx`` (in
    units of ``scale``) and the scaled inputs; the other state entries held at their
    initialized values (the kf-dsc covariance at its steady-state value)."""
    base = np.zeros(N_CSTATE)
    base[CS.INIT] = 1.0
    if kind == Kind.KFDSC:
        base[[CS.KF_P00, CS.KF_P01, CS.KF_P11]] = _kalman_covariance(ctrl, cp, cm, ts)

    def law(xc: np.ndarray, inputs: np.ndarray) -> tuple[float, np.ndarray]:
        """(u_cmd, next state) from scaled state and scaled inputs (w, p, ref, u_applied)."""
        cs = base.copy()
        cs[idx] = xc * scale
        w, p, ref, u_held = inputs * _INPUT_SCALE
        u = controller_step(kind, cp, cm, cs, w, p, ref, ts, np.zeros(N_INTERNALS))
        controller_update(kind, cp, cm, cs, w, ref, u, u_held, ts)
        return float(u), cs[idx] / scale

    return law


def _state_guess(eq: Equilibrium, torque_nm: float, idx: np.ndarray) -> np.ndarray:
    """Newton's starting point for the controller states ``idx`` (SI): each at the value
    it holds when the plant sits at ``eq`` under ``torque_nm``."""
    guess = {
        CS.ALPHA1: eq.p_load_pa, CS.ALPHA2: eq.valve_area_m2, CS.AHAT: eq.valve_area_m2,
        CS.THAT: torque_nm, CS.KF_W: eq.omega_rad_s, CS.KF_T: torque_nm,
        CS.INTEG: eq.u_v, CS.DFILT: 0.0, CS.WPREV: eq.omega_rad_s,
    }
    return np.array([guess[i] for i in idx])


def _law_jacobians(law, xc: np.ndarray, inputs0: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """State-space matrices (A, B, C, D) of ``law`` about state ``xc`` and inputs
    ``inputs0``, by central differences of step `_FD_STEP` (scaled units)."""
    n = len(xc)
    a = np.empty((n, n))
    b = np.empty((n, 4))
    c = np.empty((1, n))
    d = np.empty((1, 4))
    for j in range(n):
        dx = np.zeros(n)
        dx[j] = _FD_STEP
        up, xp = law(xc + dx, inputs0)
        um, xm = law(xc - dx, inputs0)
        a[:, j] = (xp - xm) / (2 * _FD_STEP)
        c[0, j] = (up - um) / (2 * _FD_STEP)
    for j in range(4):
        dv = np.zeros(4)
        dv[j] = _FD_STEP
        up, xp = law(xc, inputs0 + dv)
        um, xm = law(xc, inputs0 - dv)
        b[:, j] = (xp - xm) / (2 * _FD_STEP)
        d[0, j] = (up - um) / (2 * _FD_STEP)
    # u_applied only enters the state update (after the output is formed): no algebraic loop.
    d[0, 3] = 0.0
    return a, b, c, d


def _steady_state(name, law, x0, w, p, u_eq, *, max_iter: int = 30):
    """Newton's method for (controller state, reference) with a stationary state and u = u_eq."""
    z = np.append(x0, w)
    n = x0.size

    def residual(z: np.ndarray) -> np.ndarray:
        u, xn = law(z[:n], np.array([w, p, z[n], u_eq]))
        return np.append(xn - z[:n], u - u_eq)

    r = residual(z)
    for _ in range(max_iter):
        if np.max(np.abs(r)) < 1e-13:
            break
        jac = np.empty((n + 1, n + 1))
        for j in range(n + 1):
            dz = np.zeros(n + 1)
            dz[j] = _FD_STEP
            jac[:, j] = (residual(z + dz) - residual(z - dz)) / (2 * _FD_STEP)
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        z = z + step
        r = residual(z)
    if not (np.all(np.isfinite(r)) and np.max(np.abs(r)) < 1e-9):
        raise ParameterError(
            f"{name} has no steady state at this operating point (residual {np.max(np.abs(r)):.3g}); "
            "allowed: operating points whose torque mismatch keeps the errors inside the boundary layers"
        )
    return z[:n], float(z[n])


def _kalman_covariance(ctrl: Controller, cp: np.ndarray, cm: np.ndarray, ts: float) -> np.ndarray:
    """Converged prior covariance (P00, P01, P11) of the kf-dsc filter (signal independent)."""
    cs = np.zeros(N_CSTATE)
    internals = np.zeros(N_INTERNALS)
    w, p = 40.0, 1e6
    controller_step(int(ctrl.kind), cp, cm, cs, w, p, w, ts, internals)
    controller_update(int(ctrl.kind), cp, cm, cs, w, w, 0.0, 0.0, ts)
    prev = cs[[CS.KF_P00, CS.KF_P01, CS.KF_P11]].copy()
    for _ in range(200_000):
        controller_step(int(ctrl.kind), cp, cm, cs, w, p, w, ts, internals)
        controller_update(int(ctrl.kind), cp, cm, cs, w, w, 0.0, 0.0, ts)
        now = cs[[CS.KF_P00, CS.KF_P01, CS.KF_P11]]
        if np.all(np.abs(now - prev) <= 1e-13 * np.abs(now) + 1e-300):
            return now.copy()
        prev = now.copy()
    raise ParameterError("kf-dsc covariance did not converge; allowed: positive noise intensities")

