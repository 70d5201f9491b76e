"""The paper's three test cases (section IV) as data, exactly as docs/model.md fixes them.

A scenario is a frozen dataclass; change a field with ``dataclasses.replace`` or
from the CLI with ``--set scenario.FIELD=VALUE``. Reference and torque profiles are
piecewise constant: ``((time_s, value), ...)``, each value holding from its time on
(the CLI form is ``0:40,1.0:60``). The torque profile is the *true* load; no
controller sees it (they know only their nominal torque).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .._kernels import OMEGA_LIMIT_RAD_S
from ..errors import ParameterError
from .params import Range

__all__ = ["SCENARIOS", "Scenario", "parse_steps", "resolve_scenario"]

Steps = tuple[tuple[float, float], ...]


def parse_steps(text: str, field: str = "steps") -> Steps:
    """Parse the CLI form ``"0:40,1.0:60"`` into ``((0.0, 40.0), (1.0, 60.0))``."""
    steps = []
    for part in str(text).split(","):
        bits = part.strip().split(":")
        try:
            if len(bits) != 2:
                raise ValueError
            steps.append((float(bits[0]), float(bits[1])))
        except ValueError:
            raise ParameterError(
                f"scenario.{field} = {text!r} is not a step profile; allowed: "
                "TIME:VALUE pairs separated by commas, e.g. 0:40,1.0:60"
            ) from None
    return tuple(steps)


TORQUE_LIMIT_NM = 1e4
"""Largest torque magnitude (N m) of a profile; the motor's own D P_s is 7.5 N m."""


def _check_steps(name: str, steps: Any, duration: float, limit: float, unit: str) -> Steps:
    if isinstance(steps, str):
        steps = parse_steps(steps, name)
    try:
        out = tuple((float(t), float(v)) for t, v in steps)
    except (TypeError, ValueError):
        raise ParameterError(
            f"scenario.{name} = {steps!r} is not a step profile; allowed: "
            "((time_s, value), ...) starting at time 0"
        ) from None
    if not out or out[0][0] != 0.0:
        raise ParameterError(
            f"scenario.{name} must start at time 0; got {out!r}; allowed: ((0.0, v0), (t1, v1), ...)"
        )
    times = [t for t, _ in out]
    if any(b <= a for a, b in itertools.pairwise(times)):
        raise ParameterError(f"scenario.{name} times {times} must increase strictly")
    for t, v in out:
        if not (math.isfinite(t) and math.isfinite(v)) or t > duration:
            raise ParameterError(
                f"scenario.{name} step ({t:g}, {v:g}) is not finite or after duration_s = "
                f"{duration:g}; allowed: finite values at times in [0, duration_s]"
            )
        if abs(v) > limit:
            raise ParameterError(
                f"scenario.{name} step ({t:g}, {v:g}) is out of range; allowed: values within "
                f"+-{limit:g} {unit}"
            )
    return out


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One closed-loop test case.

    Attributes
    ----------
    name : str
        Identifier (file names and entity paths use it).
    reference_steps : tuple of (time_s, omega_rad_s)
        Speed reference, piecewise constant.
    torque_steps : tuple of (time_s, torque_nm)
        True external torque, piecewise constant (negative resists rotation).
    duration_s : float
        Simulated time.
    initial_state : tuple of float
        ``(omega_rad_s, p_load_pa, valve_area_m2)`` at t = 0; the paper starts from rest.
    omega_noise_std_rad_s : float
        Standard deviation of white noise on the measured speed.
    pressure_noise_std_pa : float
        Standard deviation of white noise on the measured load pressure.
    seed : int
        Seed of ``numpy.random.default_rng`` for the measurement noise.
    """

    name: str
    reference_steps: Steps = ((0.0, 40.0),)
    torque_steps: Steps = ((0.0, -0.7),)
    duration_s: float = 2.0
    initial_state: tuple[float, float, float] = (0.0, 0.0, 0.0)
    omega_noise_std_rad_s: float = 0.0
    pressure_noise_std_pa: float = 0.0
    seed: int = 0

    RANGES: ClassVar[dict[str, Range]] = {
        "duration_s": Range(0.0, math.inf, high_inclusive=False),
        "omega_noise_std_rad_s": Range(0.0, 1e3, low_inclusive=True),
        "pressure_noise_std_pa": Range(0.0, 1e8, low_inclusive=True),
    }
    """The allowed range of the numeric fields (how long a run may be is `RunConfig`'s
    limit on its sample count; the seed is an integer >= 0)."""

    def __post_init__(self) -> None:
        if (not isinstance(self.name, str) or not self.name or self.name.startswith(".")
                or any(c in "/\\" or c.isspace() or not c.isprintable() for c in self.name)):
            raise ParameterError(
                f"scenario.name = {self.name!r}; allowed: a non-empty word, not starting with "
                "'.', without / \\ or white space (it names files and entity paths)"
            )
        # Finite and positive; how long a run may be is one limit, on its sample count,
        # checked where the sample time is known (RunConfig: 1000 s at 10 kHz).
        set_ = object.__setattr__
        r = self.RANGES
        set_(self, "duration_s", r["duration_s"].check("scenario", "duration_s", self.duration_s))
        set_(self, "reference_steps", _check_steps(
            "reference_steps", self.reference_steps, self.duration_s, OMEGA_LIMIT_RAD_S, "rad/s"))
        set_(self, "torque_steps", _check_steps(
            "torque_steps", self.torque_steps, self.duration_s, TORQUE_LIMIT_NM, "N m"))
        init = self.initial_state
        if isinstance(init, str):
            init = init.split(",")
        try:
            init = tuple(float(v) for v in init)
        except (TypeError, ValueError):
            init = ()
        if len(init) != 3 or not all(math.isfinite(v) for v in init):
            raise ParameterError(
                f"scenario.initial_state = {self.initial_state!r}; allowed: three finite numbers "
                "(omega_rad_s, p_load_pa, valve_area_m2)"
            )
        set_(self, "initial_state", init)
        for name in ("omega_noise_std_rad_s", "pressure_noise_std_pa"):
            set_(self, name, r[name].check("scenario", name, getattr(self, name)))
        seed = self.seed
        if isinstance(seed, float) and seed.is_integer():
            seed = int(seed)
        if isinstance(seed, str) and seed.strip().isdigit():
            seed = int(seed)
        if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
            raise ParameterError(f"scenario.seed = {self.seed!r}; allowed: an integer >= 0")
        set_(self, "seed", int(seed))

    def reference_at(self, t_s: np.ndarray) -> np.ndarray:
        """Speed reference at the times ``t_s`` (rad/s)."""
        return _profile_at(self.reference_steps, t_s)

    def torque_at(self, t_s: np.ndarray) -> np.ndarray:
        """True external torque at the times ``t_s`` (N m)."""
        return _profile_at(self.torque_steps, t_s)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists for tuples)."""
        d = dataclasses.asdict(self)
        d["reference_steps"] = [list(s) for s in self.reference_steps]
        d["torque_steps"] = [list(s) for s in self.torque_steps]
        d["initial_state"] = list(self.initial_state)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Scenario:
        """Inverse of `to_dict`."""
        return cls(**d)


def _profile_at(steps: Steps, t_s: np.ndarray) -> np.ndarray:
    times = np.array([t for t, _ in steps])
    values = np.array([v for _, v in steps])
    idx = np.searchsorted(times, np.asarray(t_s, dtype=float) + 1e-12, side="right") - 1
    return values[np.clip(idx, 0, None)]


SCENARIOS: dict[str, Scenario] = {
    "constant": Scenario(name="constant"),
    "reference-change": Scenario(
        name="reference-change",
        reference_steps=((0.0, 40.0), (1.0, 60.0), (2.0, 30.0)),
        duration_s=3.0,
    ),
    "torque-step": Scenario(
        name="torque-step",
        torque_steps=((0.0, -0.7), (1.0, -1.4)),
    ),
}
"""The paper's cases 1-3 (docs/model.md table), from rest, T_L = -0.7 N m unless said."""


def resolve_scenario(scenario: str | Scenario) -> Scenario:
    """Return the scenario object for a name or pass an object through."""
    if isinstance(scenario, Scenario):
        return scenario
    try:
        return SCENARIOS[scenario]
    except (KeyError, TypeError):
        raise ParameterError(
            f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}"
        ) from None
