"""`Run`: the channels of one closed-loop simulation and the configuration that made it.

A run is the unit everything downstream consumes. Its channels are float64 arrays
at the controller rate; ``u_v[k]`` is the value held over ``[t_s[k], t_s[k+1])``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ._kernels import Row
from .controllers import Controller, controller_from_dict
from .errors import DivergenceError, ParameterError, require_type
from .model.params import PlantParams, Range
from .model.scenarios import Scenario

__all__ = ["CHANNELS", "SPEED_ERROR_BUDGET_RAD_S", "Run", "RunConfig", "SimSettings",
           "substeps_of"]

CHANNELS: dict[str, str] = {
    "t_s": "simulation time at the controller sample (s)",
    "omega_rad_s": "true shaft speed (rad/s)",
    "omega_ref_rad_s": "speed reference (rad/s)",
    "p_load_pa": "true load pressure p_C1 - p_C2 (Pa)",
    "valve_area_m2": "true valve opening area (m^2)",
    "u_v": "valve voltage held over [t_k, t_k+1), after saturation (V)",
    "u_cmd_v": "controller's voltage before saturation (V)",
    "torque_nm": "true external torque (N m)",
    "torque_hat_nm": "torque the controller uses: nominal (DSC), estimate (adaptive, KF), NaN (PID)",
    "torque_hat_std_nm": "standard deviation of the in-loop Kalman torque estimate (kf-dsc), else NaN",
    "x1": "speed error omega_meas - omega_ref (rad/s)",
    "x2": "pressure error p_meas - alpha_1 (Pa); NaN for PID",
    "x3": "valve-area error A_hat - alpha_2 (m^2); NaN for PID",
    "alpha_1": "filtered virtual control: desired load pressure (Pa); NaN for PID",
    "alpha_2": "filtered virtual control: desired valve area (m^2); NaN for PID",
    "lyapunov_v": "V = (x1^2 + x2^2 + x3^2)/2, SI units; NaN for PID",
    "omega_meas_rad_s": "measured speed the controller saw, noise included (rad/s)",
    "p_load_meas_pa": "measured load pressure the controller saw, noise included (Pa)",
    "valve_area_hat_m2": "controller's valve-area reconstruction (m^2); NaN for PID",
}
"""Channel names of a `Run` and what each holds, in the order of the loop's `Row` layout."""
if tuple(CHANNELS) != tuple(Row.__members__):  # pragma: no cover - a layout edit gone wrong
    raise ImportError("run.CHANNELS and _kernels.Row name different channels or orders")


@dataclass(frozen=True, kw_only=True)
class SimSettings:
    """Numerical settings of a simulation.

    Attributes
    ----------
    sample_time_s : float
        Controller sample time (zero-order hold in between). Default 100 us (10 kHz).
    max_substep_s : float
        Largest RK4 step of the plant between samples; the step used is
        ``sample_time_s / ceil(sample_time_s / max_substep_s)``. Default 100 us: one
        RK4 step per 10 kHz sample, the largest step that keeps the speed within
        `SPEED_ERROR_BUDGET_RAD_S` of a Radau reference (scipy, rtol 1e-10) on every
        paper case and controller. Measured max |omega - omega_Radau| (rad/s), all
        12 cases x controllers, at 100 / 50 / 25 / 10 us: 2.4e-5 / 2.2e-6 / 2.1e-6 /
        1.9e-7 (worst: reference-change with PID at 100 us; DSC family at most 1.1e-5);
        at the corner of the plausible plant set (beta 1.3x, J 0.8x, tau_sv 0.7 ms, P_s
        14 MPa) 2.8e-6. One step per sample costs about a quarter of ten (3.3 vs 13 ms
        per 2 s case) and is what makes sweeps of thousands of runs cheap.
    """

    sample_time_s: float = 1e-4
    max_substep_s: float = 1e-4

    RANGES: ClassVar[dict[str, Range]] = {"sample_time_s": Range(1e-7, 1.0),
                                          "max_substep_s": Range(1e-9, 1.0)}
    """The allowed range of each field."""

    def __post_init__(self) -> None:
        for name, r in self.RANGES.items():
            object.__setattr__(self, name, r.check("sim", name, getattr(self, name)))

    @property
    def substeps(self) -> int:
        """RK4 steps per controller sample."""
        return int(substeps_of(self.sample_time_s, self.max_substep_s))

    @property
    def substep_s(self) -> float:
        """The RK4 step actually used (s)."""
        return self.sample_time_s / self.substeps


def substeps_of(sample_time_s: Any, max_substep_s: Any) -> Any:
    """`SimSettings.substeps` of the settings given, elementwise for arrays (int64)."""
    steps = np.ceil(np.asarray(sample_time_s) / max_substep_s - 1e-9).astype(np.int64)
    return np.maximum(steps, 1)


SPEED_ERROR_BUDGET_RAD_S = 1e-4
"""Accuracy budget of the default integration step: the largest |omega - omega_Radau|
(rad/s) allowed on any paper case and controller. 1e-4 rad/s is 2.5e-6 of 40 rad/s,
1/2000 of the 0.5 % tracking band and 1/500 of the speed sensor noise the noise study
assumes (0.05 rad/s): below anything a verdict of the report rests on."""


MAX_SAMPLES = 10_000_000
"""Most sample intervals a run may have, ``scenario.duration_s / sim.sample_time_s``: the one
limit on a run's length (1000 s at 10 kHz, 1.5 GB of float64 channels; a run holds one
sample more than it has intervals, the one at t = 0)."""
MAX_SUBSTEPS = 1_000_000_000
"""Most RK4 steps a run may take (about a minute of compiled loop)."""


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """Everything that determines a run: scenario, controller, plant, numerical settings."""

    scenario: Scenario
    controller: Controller
    params: PlantParams = PlantParams()
    settings: SimSettings = SimSettings()

    def __post_init__(self) -> None:
        for name, cls in (("scenario", Scenario), ("controller", Controller),
                          ("params", PlantParams), ("settings", SimSettings)):
            require_type(f"RunConfig.{name}", getattr(self, name), cls)
        sc, ts = self.scenario, self.settings.sample_time_s

        def on_grid(t: float) -> bool:  # a whole number of samples, to round-off
            k = t / ts
            return abs(k - round(k)) <= 1e-6 * max(1.0, k)

        steps = round(sc.duration_s / ts)
        if steps > MAX_SAMPLES:  # before the grid test: 1e9 s is on no float grid
            raise ParameterError(
                f"scenario.duration_s = {sc.duration_s:g} s is {steps:.3g} samples of "
                f"sim.sample_time_s = {ts:g} s; allowed: at most {MAX_SAMPLES:.0e} samples, "
                f"duration_s <= {MAX_SAMPLES * ts:g} s at this sample time")
        if not on_grid(sc.duration_s) or steps < 2:
            raise ParameterError(
                f"scenario.duration_s = {sc.duration_s:g} s is not a whole number (>= 2) of "
                f"samples of sim.sample_time_s = {ts:g} s; allowed: a multiple of the sample time")
        if steps * self.settings.substeps > MAX_SUBSTEPS:
            raise ParameterError(
                f"{steps * self.settings.substeps:.3g} RK4 steps (sim.max_substep_s = "
                f"{self.settings.max_substep_s:g} s over {sc.duration_s:g} s); allowed: at most "
                f"{MAX_SUBSTEPS:.0e}")
        for name in ("reference_steps", "torque_steps"):
            for t, _ in getattr(sc, name)[1:]:
                if not on_grid(t) or t >= sc.duration_s:
                    raise ParameterError(
                        f"scenario.{name} time {t:g} s is not a sample time before the end; "
                        f"allowed: multiples of sim.sample_time_s = {ts:g} s in (0, "
                        f"duration_s = {sc.duration_s:g} s)")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form; `from_dict` inverts it exactly (floats round-trip through repr)."""
        return {
            "scenario": self.scenario.to_dict(),
            "controller": self.controller.to_dict(),
            "params": self.params.to_dict(),
            "settings": dataclasses.asdict(self.settings),
        }

    def to_json(self) -> str:
        """Canonical JSON (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunConfig:
        """Rebuild a configuration written by `to_dict`."""
        try:
            return cls(
                scenario=Scenario.from_dict(dict(d["scenario"])),
                controller=controller_from_dict(dict(d["controller"])),
                params=PlantParams(**d["params"]),
                settings=SimSettings(**d["settings"]),
            )
        except (KeyError, TypeError) as exc:
            raise ParameterError(f"run configuration is incomplete or malformed: {exc}") from None


class ChannelAccess:
    """``obj["omega_rad_s"]``, ``in``, iteration over names and ``len`` (samples) for
    classes holding a ``channels`` dict of equal-length arrays with ``t_s`` among them."""

    channels: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.channels[name]
        except KeyError:
            raise KeyError(f"no channel {name!r}; allowed: {', '.join(self.channels)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.channels

    def __iter__(self) -> Iterator[str]:
        return iter(self.channels)

    def __len__(self) -> int:
        return len(self.channels["t_s"])


@dataclass(eq=False)
class Run(ChannelAccess):
    """Channels of one simulation, with its configuration and outcome.

    Attributes
    ----------
    channels : dict of str to ndarray
        float64 arrays of equal length, names in `CHANNELS`; ``run["omega_rad_s"]``.
    config : RunConfig
        What made the run (reproduce it with ``simulate(config=...)``).
    status : {"ok", "failed"}
        "failed" when the state left finite values or its plausibility bounds.
    failure : str
        Why it failed (empty when ok), naming the time.
    counters : dict of str to int
        ``plant_radicand_clipped`` (RK4 stage evaluations, four per substep, where
        P_s - p_L sign(A_sv) < 0),
        ``controller_radicand_floored`` (samples where eq 29's radicand was floored),
        ``saturated_samples`` (samples with |u_cmd| > u_max).
    metadata : dict
        Free-form provenance (versions, commit), filled by writers and readers.
    sample_counts : dict of str to ndarray
        Per-sample counts that are no channel, from `simulate` (not written to run
        files): ``plant_radicand_clipped`` (RK4 stages of the sample's integration
        that clipped the radicand). `compute_metrics` reads them.
    """

    channels: dict[str, np.ndarray]
    config: RunConfig
    status: str = "ok"
    failure: str = ""
    counters: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    sample_counts: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def scenario(self) -> Scenario:
        """The scenario of the run."""
        return self.config.scenario

    @property
    def controller(self) -> Controller:
        """The controller of the run."""
        return self.config.controller

    @property
    def name(self) -> str:
        """``"SCENARIO/CONTROLLER"``."""
        return f"{self.config.scenario.name}/{self.config.controller.name}"

    def check(self) -> Run:
        """Return self, or raise `DivergenceError` if the run failed."""
        if self.status != "ok":
            raise DivergenceError(f"{self.name}: {self.failure}")
        return self

    def data_hash(self, mantissa_bits: int | None = None) -> str:
        """SHA-256 of the channels' bytes (names sorted): equal data, equal hash.

        With ``mantissa_bits`` (e.g. 26, about 8 significant digits) each value is
        first rounded to that many mantissa bits, so that last-bit differences between
        CPUs (fused multiply-add, vector widths) do not change the hash.
        """
        h = hashlib.sha256()
        for name in sorted(self.channels):
            x = np.ascontiguousarray(self.channels[name], dtype="<f8")
            if mantissa_bits is not None:
                m, e = np.frexp(x)
                x = np.ldexp(np.round(m * 2.0**mantissa_bits), e - mantissa_bits)
                x = np.where(x == 0.0, 0.0, x)  # fold -0.0 into 0.0
            h.update(name.encode())
            h.update(x.astype("<f8").tobytes())
        return h.hexdigest()

