"""Digital speed controllers: DSC (section III.B), adaptive DSC (III.C), PID, and KF-DSC.

Gains are frozen keyword-only dataclasses in SI units; controllers are frozen
dataclasses that bundle gains. The compiled per-sample law is `ehvs_analysis._kernels.controller_step`
(numba), called by the simulation loop and usable on its own (the linear analysis
differentiates it). Every controller sees only the sampled measurements of
omega and p_L (noise included) and the reference, never the true state or torque.

What the paper leaves open, and what is done here (docs/model.md stands over the paper):

* The valve area A_sv, which eqs (29) and (33) need, is not measured. The
  controller reconstructs it with an internal copy of the valve model (7) driven by
  the voltage it applied (saturation included), discretized exactly for the
  zero-order hold. The valve is linear and the controller knows its own output, so
  this open-loop observer is exact when the model is and starts from A_sv = 0 (rest).
* The first-order filters (19) give the virtual-control derivatives,
  d alpha_i/dt = (alpha_id - alpha_i)/tau_i, so nothing is differentiated. Between
  samples they are stepped by their exact zero-order-hold solution (Euler at the
  sample time is the same to first order and was the prototype's choice).
* s() is sign() in the paper; ``switching="sat"`` (default) and ``"tanh"`` give a
  boundary layer of width phi_i, since sign() makes u chatter.
* The radicand P_s - p_L sign(A_sv) of eq (29) is floored at ``radicand_floor_pa``
  and the samples where that happened are counted.
* The reference is piecewise constant, so d omega_d/dt = 0 between steps.
* Adaptive law (40), d That/dt = gamma x1 / J, integrated by Euler at the sample
  time. The paper adapts on every error, which winds the estimate up during the
  start-up transient; the default remedy here is gating: adapt only while
  |x1| < ``gate_rad_s``. Optional projection onto [torque_min_nm, torque_max_nm] and
  sigma-modification (a leak of rate ``sigma_1_s`` towards the initial estimate).
* PID: parallel form on the speed error, derivative on the measurement (no kick on
  reference steps) through a first-order filter tf_s, back-calculation anti-windup
  on the valve saturation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ._kernels import CP, N_CPARAMS, SWITCHING, Kind
from .errors import ParameterError, require_type
from .model.params import PlantParams, Range

__all__ = [
    "ALL_CONTROLLERS",
    "CONTROLLERS",
    "DSC_FAMILY",
    "PAPER_CONTROLLERS",
    "PAPER_DSC",
    "AdaptationGains",
    "AdaptiveDsc",
    "Controller",
    "Dsc",
    "DscGains",
    "KalmanNoise",
    "KfDsc",
    "Pid",
    "PidGains",
    "resolve_controller",
]



@dataclass(frozen=True, kw_only=True)
class DscGains:
    """Gains of the dynamic surface controller, eqs (25), (29), (33), SI units.

    The defaults track all three paper cases at 10 kHz (2.1 % overshoot and 0.056 s
    settling on ``constant``). They were tuned from the first prototype (docs/model.md)
    in measured steps, which the report's section on the controllers gives with numbers.

    Attributes
    ----------
    k1_rad_s2 : float
        k1 of eq (25), speed-error gain (rad/s^2).
    k2_pa_s : float
        k2 of eq (29), pressure-error gain (Pa/s).
    k3_m2_s : float
        k3 of eq (33), valve-area-error gain (m^2/s).
    tau_1_s, tau_2_s : float
        Time constants of the filters (19) on alpha_1d and alpha_2d.
    switching : {"sign", "sat", "tanh"}
        s() in eqs (25)-(33): the paper's sign(), or sat(x/phi) / tanh(x/phi).
    phi_1_rad_s, phi_2_pa, phi_3_m2 : float
        Boundary-layer widths of s() for x1, x2, x3 (unused with sign()).
    torque_nominal_nm : float
        The torque the non-adaptive controller assumes in a3 = T_L/J.
    radicand_floor_pa : float
        Floor of P_s - p_L sign(A_sv) in eq (29), so alpha_2d never divides by
        nearly nothing.
    """

    k1_rad_s2: float = 800.0
    k2_pa_s: float = 1e9
    k3_m2_s: float = 2e-3
    tau_1_s: float = 3e-3
    tau_2_s: float = 0.3e-3
    switching: str = "sat"
    phi_1_rad_s: float = 0.6
    phi_2_pa: float = 5e5
    phi_3_m2: float = 2e-7
    torque_nominal_nm: float = -0.7
    radicand_floor_pa: float = 1e5

    RANGES: ClassVar[dict[str, Range]] = {
        "k1_rad_s2": Range(0.0, 1e8), "k2_pa_s": Range(0.0, 1e15), "k3_m2_s": Range(0.0, 1e2),
        "tau_1_s": Range(0.0, 10.0), "tau_2_s": Range(0.0, 10.0),
        "phi_1_rad_s": Range(0.0, 1e4), "phi_2_pa": Range(0.0, 1e9), "phi_3_m2": Range(0.0, 1.0),
        "torque_nominal_nm": Range(-1e4, 1e4), "radicand_floor_pa": Range(0.0, 1e9),
    }
    """The allowed range of each numeric field (checked here and by the sweep's array checks)."""

    def __post_init__(self) -> None:
        for name, r in self.RANGES.items():
            object.__setattr__(self, name, r.check("dsc", name, getattr(self, name)))
        if self.switching not in SWITCHING:
            raise ParameterError(
                f"dsc.switching = {self.switching!r}; allowed: {', '.join(SWITCHING)}"
            )


@dataclass(frozen=True, kw_only=True)
class AdaptationGains:
    """The adaptive torque law (40) and its safeguards.

    Attributes
    ----------
    gamma : float
        Adaptation gain in d That/dt = gamma x1 / J (units N m kg m^2 / rad). Inside
        the boundary layer x1 = phi_1 (T_L - That)/(J k1), so the estimate converges
        at the rate gamma phi_1/(J^2 k1): 19 1/s with the defaults (after 0.12 s the
        estimate is within 5 % of the new torque, i.e. 10 % of a 0.7 N m step is left).
    gate_rad_s : float
        Adapt only while |x1| < gate_rad_s; ``inf`` adapts on every error (the
        paper's law, which winds the estimate up while the speed error is large
        during start-up and reference steps). 1 rad/s lies above the boundary-layer
        error a torque change leaves (0.15 rad/s per 0.7 N m) and below the
        transients' errors.
    torque_min_nm, torque_max_nm : float
        Projection bounds of the estimate (``-inf``/``inf``: no projection).
    sigma_1_s : float
        Sigma-modification leak: d That/dt gets ``- sigma_1_s (That - initial_torque_nm)``;
        0 disables it. It bounds drift under noise at the cost of a steady bias.
    initial_torque_nm : float or None
        That(0); None takes the DSC gains' nominal torque.
    """

    gamma: float = 0.3
    gate_rad_s: float = 1.0
    torque_min_nm: float = -math.inf
    torque_max_nm: float = math.inf
    sigma_1_s: float = 0.0
    initial_torque_nm: float | None = None

    RANGES: ClassVar[dict[str, Range]] = {
        "gamma": Range(0.0, 1e6, low_inclusive=True), "gate_rad_s": Range(0.0, math.inf),
        "sigma_1_s": Range(0.0, 1e6, low_inclusive=True),
        "initial_torque_nm": Range(-1e4, 1e4),
    }
    """The allowed range of the fields checked one by one (``initial_torque_nm`` when not
    None); the projection bounds are checked together (``torque_min_nm < torque_max_nm``)."""

    def __post_init__(self) -> None:
        o, r = "adaptive", self.RANGES
        object.__setattr__(self, "gamma", r["gamma"].check(o, "gamma", self.gamma))
        object.__setattr__(self, "gate_rad_s", r["gate_rad_s"].check(o, "gate_rad_s", self.gate_rad_s))
        for name in ("torque_min_nm", "torque_max_nm"):
            raw = getattr(self, name)
            try:
                if isinstance(raw, bool | str | bytes):  # float() would take True and "1e3"
                    raise TypeError
                v = float(raw)
            except (TypeError, ValueError):
                raise ParameterError(f"adaptive.{name} = {raw!r:.40} is a {type(raw).__name__}; "
                                     "allowed: a number or +-inf") from None
            if math.isnan(v):
                raise ParameterError(f"adaptive.{name} = nan; allowed: a number or +-inf")
            object.__setattr__(self, name, v)
        if self.torque_min_nm >= self.torque_max_nm:
            raise ParameterError(
                f"adaptive.torque_min_nm = {self.torque_min_nm:g} must be below "
                f"adaptive.torque_max_nm = {self.torque_max_nm:g}"
            )
        object.__setattr__(self, "sigma_1_s", r["sigma_1_s"].check(o, "sigma_1_s", self.sigma_1_s))
        if self.initial_torque_nm is not None:
            object.__setattr__(self, "initial_torque_nm", r["initial_torque_nm"].check(
                o, "initial_torque_nm", self.initial_torque_nm))


@dataclass(frozen=True, kw_only=True)
class PidGains:
    """Parallel PID on the speed error (V per rad/s), derivative on the measurement.

    ``u = kp e + I - kd s/(tf_s s + 1) omega_meas``, the integrator I in volts, with
    back-calculation anti-windup ``dI/dt = ki e + (u_sat - u_cmd)/tracking_time_s``
    (`anti_windup_gain_1_s` = 1/T_t): ``tracking_time_s`` is the time constant of the
    integrator's reset.

    The defaults are `ehvs_analysis.tune_pid`'s PI for 60 deg phase margin at the nominal
    point (40 rad/s, -0.7 N m, 10 kHz ZOH plant), the crossover that maximizes ki; the
    report's PID-tuning section compares it with the PID form.

    Attributes
    ----------
    kp : float
        Proportional gain, V/(rad/s).
    ki : float
        Integral gain, V/rad.
    kd : float
        Derivative gain, V s^2/rad.
    tf_s : float
        Derivative filter time constant (s); must be > 0 when kd > 0.
    tracking_time_s : float or None
        Anti-windup tracking time constant; None uses the integral time kp/ki.
    """

    kp: float = 0.1725
    ki: float = 4.31
    kd: float = 0.0
    tf_s: float = 1e-3
    tracking_time_s: float | None = None

    RANGES: ClassVar[dict[str, Range]] = {
        "kp": Range(0.0, 1e6, low_inclusive=True), "ki": Range(0.0, 1e8, low_inclusive=True),
        "kd": Range(0.0, 1e6, low_inclusive=True), "tf_s": Range(0.0, 10.0),
        "tracking_time_s": Range(0.0, 1e3),
    }
    """The allowed range of each numeric field (``tracking_time_s`` when not None); besides,
    kp, ki and kd must not all be 0 (`all_zero`)."""

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "tf_s"):
            object.__setattr__(self, name, self.RANGES[name].check("pid", name, getattr(self, name)))
        if all_zero(self.kp, self.ki, self.kd):
            raise ParameterError("pid gains are all zero; allowed: at least one of kp, ki, kd > 0")
        if self.tracking_time_s is not None:
            object.__setattr__(self, "tracking_time_s", self.RANGES["tracking_time_s"].check(
                "pid", "tracking_time_s", self.tracking_time_s))

    @property
    def anti_windup_gain_1_s(self) -> float:
        """Back-calculation gain 1/T_t (1/s) applied to (u_sat - u_cmd)."""
        return float(anti_windup_gain(self.kp, self.ki, self.tracking_time_s))


def all_zero(kp: Any, ki: Any, kd: Any) -> Any:
    """Whether the PID gains are all 0 (refused), elementwise for arrays."""
    return (kp == 0.0) & (ki == 0.0) & (kd == 0.0)


def anti_windup_gain(kp: Any, ki: Any, tracking_time_s: Any) -> Any:
    """`PidGains.anti_windup_gain_1_s` of the gains given, elementwise for arrays: 1/T_t with
    a tracking time, else ki/kp when both are > 0, else 0."""
    if tracking_time_s is not None:
        return 1.0 / np.asarray(tracking_time_s, dtype=float)
    kp, ki = np.asarray(kp, dtype=float), np.asarray(ki, dtype=float)
    both = (ki > 0.0) & (kp > 0.0)
    return np.where(both, ki / np.where(both, kp, 1.0), 0.0)


@dataclass(frozen=True, kw_only=True)
class KalmanNoise:
    """Noise levels the in-loop torque Kalman filter of `KfDsc` assumes (its Q and R).

    The filter's model is eq (5) with the *measured* pressure as input and the
    torque as a random walk: states (omega, T_L), measurement omega.

    Attributes
    ----------
    torque_walk_std_nm_sqrt_s : float
        Random-walk intensity of T_L in N m/sqrt(s) (Q_T = this^2 Ts: the torque's
        variance grows by this^2 per second), the same quantity and default (0.1) as the
        offline filters' `FilterNoiseModel.torque_walk_std_nm_sqrt_s`; docs/model.md
        says how the default was chosen.
    omega_process_std_rad_s2 : float
        Model error of d omega/dt (unmodelled friction, pressure varying within a sample).
    omega_meas_std_rad_s : float
        Speed sensor noise assumed by the filter (R = this^2; the design value, not
        the scenario's).
    pressure_meas_std_pa : float
        Pressure sensor noise assumed by the filter, entering as input noise.
    torque_initial_std_nm : float
        Initial standard deviation of the torque estimate.
    """

    torque_walk_std_nm_sqrt_s: float = 0.1
    omega_process_std_rad_s2: float = 20.0
    omega_meas_std_rad_s: float = 0.05
    pressure_meas_std_pa: float = 2e4
    torque_initial_std_nm: float = 1.0

    RANGES: ClassVar[dict[str, Range]] = dict.fromkeys(
        ("torque_walk_std_nm_sqrt_s", "omega_process_std_rad_s2", "omega_meas_std_rad_s",
         "pressure_meas_std_pa", "torque_initial_std_nm"), Range(0.0, 1e9))
    """The allowed range of each field."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, self.RANGES[f.name].check("kalman", f.name,
                                                                     getattr(self, f.name)))


SECTION_TYPES: dict[str, type] = {"dsc": DscGains, "adaptive": AdaptationGains,
                                  "pid": PidGains, "kalman": KalmanNoise, "model": PlantParams}
"""The class of each gains section a controller may have."""


@dataclass(frozen=True, kw_only=True)
class Controller:
    """Base of the controllers: a name and the model parameters they were designed on.

    ``model`` is the plant the controller believes in; None means the true plant
    of the simulation (a perfect model). The robustness study sets it apart.
    """

    name: ClassVar[str] = ""
    kind: ClassVar[Kind] = -1
    model: PlantParams | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "model" and v is None:
                continue
            require_type(f"{self.name}.{f.name}", v, SECTION_TYPES[f.name],
                         hint=" or None (the true plant)" if f.name == "model" else "")

    def pack(self) -> np.ndarray:
        """Packed parameter vector for the compiled loop (the `CP` layout)."""
        return self.pack_into(self, np.zeros(N_CPARAMS))

    @staticmethod
    def pack_into(sections: Any, cp: np.ndarray) -> np.ndarray:
        """Write the `CP` layout of ``sections`` into ``cp`` (shape ``(N_CPARAMS, ...)``) and
        return it. ``sections`` is a controller of this class, or any object with its gains
        sections as attributes whose numeric fields may be arrays of one length (the sweep
        packs a block's gains as columns with the very assignments of one controller)."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form: the name and each gains section."""
        d: dict[str, Any] = {"name": self.name}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            d[f.name] = None if v is None else dataclasses.asdict(v)
        return d


def _pack_dsc(g: DscGains, out: np.ndarray) -> None:
    out[CP.K1], out[CP.K2], out[CP.K3] = g.k1_rad_s2, g.k2_pa_s, g.k3_m2_s
    out[CP.TAU1], out[CP.TAU2] = g.tau_1_s, g.tau_2_s
    out[CP.SWITCHING] = SWITCHING.index(g.switching)
    out[CP.PHI1], out[CP.PHI2], out[CP.PHI3] = g.phi_1_rad_s, g.phi_2_pa, g.phi_3_m2
    out[CP.TORQUE_NOMINAL] = g.torque_nominal_nm
    out[CP.RADICAND_FLOOR] = g.radicand_floor_pa
    out[CP.TORQUE_INITIAL] = g.torque_nominal_nm


@dataclass(frozen=True, kw_only=True)
class Dsc(Controller):
    """Dynamic surface control with the nominal torque in a3 (section III.B)."""

    name: ClassVar[str] = "dsc"
    kind: ClassVar[Kind] = Kind.DSC
    dsc: DscGains = DscGains()

    @staticmethod
    def pack_into(sections: Any, cp: np.ndarray) -> np.ndarray:
        _pack_dsc(sections.dsc, cp)
        return cp


@dataclass(frozen=True, kw_only=True)
class AdaptiveDsc(Controller):
    """DSC with the adaptive external-torque law (40) (section III.C)."""

    name: ClassVar[str] = "adaptive-dsc"
    kind: ClassVar[Kind] = Kind.ADSC
    dsc: DscGains = DscGains()
    adaptive: AdaptationGains = AdaptationGains()

    @staticmethod
    def pack_into(sections: Any, cp: np.ndarray) -> np.ndarray:
        _pack_dsc(sections.dsc, cp)
        a = sections.adaptive
        cp[CP.GAMMA], cp[CP.GATE] = a.gamma, a.gate_rad_s
        cp[CP.TORQUE_MIN], cp[CP.TORQUE_MAX], cp[CP.SIGMA] = a.torque_min_nm, a.torque_max_nm, a.sigma_1_s
        cp[CP.TORQUE_INITIAL] = (sections.dsc.torque_nominal_nm if a.initial_torque_nm is None
                                 else a.initial_torque_nm)
        return cp


@dataclass(frozen=True, kw_only=True)
class KfDsc(Controller):
    """DSC using an in-loop Kalman estimate of the torque in place of the adaptive law.

    Beyond the paper. The filter (see `KalmanNoise`) runs at the controller rate
    on omega_meas with p_meas as input; its torque estimate enters a3.
    """

    name: ClassVar[str] = "kf-dsc"
    kind: ClassVar[Kind] = Kind.KFDSC
    dsc: DscGains = DscGains()
    kalman: KalmanNoise = KalmanNoise()

    @staticmethod
    def pack_into(sections: Any, cp: np.ndarray) -> np.ndarray:
        _pack_dsc(sections.dsc, cp)
        k = sections.kalman
        cp[CP.KF_TORQUE_WALK], cp[CP.KF_OMEGA_PROCESS] = k.torque_walk_std_nm_sqrt_s, k.omega_process_std_rad_s2
        cp[CP.KF_OMEGA_MEAS], cp[CP.KF_PRESSURE_MEAS] = k.omega_meas_std_rad_s, k.pressure_meas_std_pa
        cp[CP.KF_TORQUE_P0] = k.torque_initial_std_nm
        return cp


@dataclass(frozen=True, kw_only=True)
class Pid(Controller):
    """The PID baseline (the paper gives no gains; see `PidGains`)."""

    name: ClassVar[str] = "pid"
    kind: ClassVar[Kind] = Kind.PID
    pid: PidGains = PidGains()

    @staticmethod
    def pack_into(sections: Any, cp: np.ndarray) -> np.ndarray:
        g = sections.pid
        cp[CP.KP], cp[CP.KI], cp[CP.KD], cp[CP.TF] = g.kp, g.ki, g.kd, g.tf_s
        cp[CP.KAW] = anti_windup_gain(g.kp, g.ki, g.tracking_time_s)
        return cp


CONTROLLERS: dict[str, type[Controller]] = {
    "pid": Pid,
    "dsc": Dsc,
    "adaptive-dsc": AdaptiveDsc,
    "kf-dsc": KfDsc,
}
"""Controller classes by name (the CLI's ``--controller`` values): every controller family."""

ALL_CONTROLLERS: tuple[str, ...] = tuple(CONTROLLERS)
"""Every controller family's name, in one order (``--controller all``; the report's tables)."""
PAPER_CONTROLLERS: tuple[str, ...] = ("pid", "dsc", "adaptive-dsc")
"""The paper's three controllers: its PID, DSC and adaptive DSC (``--controller paper``);
kf-dsc is beyond the paper."""
DSC_FAMILY: tuple[str, ...] = ("dsc", "adaptive-dsc", "kf-dsc")
"""The controllers built on the DSC law (they have a Lyapunov function V)."""
PAPER_DSC: tuple[str, ...] = tuple(c for c in PAPER_CONTROLLERS if c in DSC_FAMILY)
"""The paper's two DSC controllers, DSC and adaptive DSC: what its claims set against PID."""


def resolve_controller(controller: str | Controller) -> Controller:
    """Return a controller object for a name (default gains) or pass an object through."""
    if isinstance(controller, Controller):
        return controller
    try:
        return CONTROLLERS[controller]()
    except (KeyError, TypeError):
        raise ParameterError(
            f"unknown controller {controller!r}; allowed: {', '.join(CONTROLLERS)}"
        ) from None


def controller_from_dict(d: dict[str, Any]) -> Controller:
    """Inverse of `Controller.to_dict`."""
    cls = CONTROLLERS[d["name"]]
    kwargs = {}
    for f in dataclasses.fields(cls):
        v = d.get(f.name)
        if v is not None:
            if f.name == "kalman" and "torque_rate_std_nm_s" in v:  # the name before 0.2
                v = dict(v)
                v["torque_walk_std_nm_sqrt_s"] = v.pop("torque_rate_std_nm_s")
            kwargs[f.name] = SECTION_TYPES[f.name](**v)
    return cls(**kwargs)
