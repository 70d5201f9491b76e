"""The margins product's types and the constants they are computed with (`margins` is the
study; `margins_data` computes the numbers, `margins_section` writes them)."""


from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ...analysis.break_points import (
    MultiloopDiskMargin,
)
from ...analysis.linearization import (
    linearize,
)
from ...analysis.margins import FrequencyGrid, Margins
from ...analysis.pidtune import (
    DERIVATIVE_FILTER_FACTOR,
    ZERO_RATIO,
    tune_pid,
)
from ...controllers import PidGains
from ...model.params import PlantParams
from ...model.scenarios import SCENARIOS, Scenario
from ..products import omit_none

__all__ = ["BODE_POINTS", "MarginsStudy"]

NOMINAL_SPEED_RAD_S = 40.0
NOMINAL_TORQUE_NM = -0.7
SAMPLE_TIME_S = 1e-4
SPEEDS_RAD_S = (10.0, 20.0, 40.0, 60.0, 80.0)
TORQUES_NM = (-1.4, -0.7, 0.0)
BODE_POINTS = 300
BODE_MIN_RAD_S = 0.1
PID_PHASE_MARGIN_DEG = 60.0
# Reference steps of the small-signal check: inside every boundary layer of the DSC
# family (its x2 error peaks at about 1.3e6 Pa per rad/s of step, against phi_2 = 1e5 Pa).
SMALL_STEP_RAD_S = {"pid": 0.5, "dsc": 0.02, "adaptive-dsc": 0.02, "kf-dsc": 0.02}
SMALL_STEP_AT_S = 1.0
SMALL_STEP_WINDOW_S = 0.5
SETTLING_BAND = 0.02


CONVENTIONS = (
    "Loops are digital (10 kHz): the plant discretized exactly for the zero-order hold and "
    "the controller's compiled per-sample law differentiated about its steady state, so the "
    "sample-and-hold delay is exact (no Pade). Each loop is cut at one break point at a "
    "time: the plant input (after the controller's output stage) or a sensor (speed, "
    "pressure), the others closed; the DSC's valve-area observer and the PID's anti-windup "
    "see the controller's own output and stay inside the controller. DSC switching is "
    "linearized by its boundary-layer slope 1/phi (sign() has none). States are scaled "
    "(p_L in MPa, A_sv in mm^2). Margins: negative feedback, return difference 1 + L; "
    "gain margin at the negative-real-axis crossing whose |L| is closest to 1 (w = 0 "
    "included when L(0) is negative, as python-control), phase margin at the gain crossover "
    "closest to -1; every crossing is listed; delay margin PM/wc (exact for whole-sample "
    "delays); disk margin: python-control disk_margins, skew 0."
)
PID_RULE = (
    "Digital PI/PID of the simulation (forward-Euler integral, backward-Euler filtered "
    "derivative on the measurement) tuned on the zero-order-hold plant at 40 rad/s, -0.7 N m. "
    "Given a crossover wc, the gains solve C G = exp(j(PM - 180 deg)) at wc exactly; a PID "
    f"puts its zeros together (Ti = {ZERO_RATIO:g} Td) and its derivative filter pole at "
    f"{DERIVATIVE_FILTER_FACTOR:g} wc. The crossover maximizes the integral gain ki along the "
    "designs with exactly the target phase margin, with >= 6 dB gain margin and a stable "
    "loop (MIGO, Astrom and Hagglund 2006): 1/ki is the integrated error after a step load, "
    "and a higher crossover spends the phase margin on the plant's lag until ki -> 0."
)


# ---------------------------------------------------------------------------
# The product's types (``reports/data/margins.json``): frozen, keyword-only, SI units in
# the field names; `products.json_form` is the JSON form, `products.read` reads it back.
# A margin that is infinite or a crossing that is absent is None in the JSON and NaN here.


@dataclass(frozen=True, kw_only=True)
class OperatingPoint:
    """The nominal point the loops are designed and linearized at (rad/s, N m, s)."""

    omega_rad_s: float
    torque_nm: float
    sample_time_s: float


@dataclass(frozen=True, kw_only=True)
class Equilibrium:
    """The plant's steady state at the nominal point: load pressure (MPa), valve area
    (mm^2), valve voltage (V)."""

    p_load_mpa: float
    valve_area_mm2: float
    u_v: float


@dataclass(frozen=True, kw_only=True)
class PlantSummary:
    """The linearized plant at the nominal point (`plant_summary`)."""

    equilibrium: Equilibrium
    poles_rad_s: tuple[float, ...]
    dc_gain_rad_s_per_v: float
    hydraulic_natural_frequency_rad_s: float


@dataclass(frozen=True, kw_only=True)
class BreakPointMargin(Margins):
    """A loop's margins cut at one break point, and the open-loop poles outside the unit
    circle there (a conditionally stable loop has some)."""

    open_loop_unstable_poles: int = 0

    @classmethod
    def of(cls, margins: Margins, open_loop_unstable_poles: int) -> BreakPointMargin:
        """``margins`` with the count of open-loop unstable poles beside them."""
        return cls(**{f.name: getattr(margins, f.name) for f in dataclasses.fields(margins)},
                   open_loop_unstable_poles=open_loop_unstable_poles)


@dataclass(frozen=True, kw_only=True)
class NominalLoop:
    """One controller's loop at the nominal point (`nominal_loops`): the margins at its
    worst break point (named), at every break point, at both sensors at once (None with
    one sensor), the delay margin in samples, the closed-loop poles ([Re, Im] in rad/s,
    s-plane) and the loop's state names."""

    margins: Margins
    break_point: str
    break_points: dict[str, BreakPointMargin]
    multiloop_disk_margin: MultiloopDiskMargin | None
    delay_margin_samples: float
    closed_loop_poles_rad_s: tuple[tuple[float, float], ...]
    states: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class MarginRow:
    """One loop at one operating point, gains fixed (`margin_table`): the margins at its
    worst break point there, the plant-input phase margin, the multi-loop disk alpha
    (None for the PID), the reference that holds the point."""

    controller: str
    omega_rad_s: float
    torque_nm: float
    reference_rad_s: float
    break_point: str
    gain_margin_db: float
    phase_crossover_rad_s: float
    phase_margin_deg: float
    crossover_rad_s: float
    delay_margin_s: float
    disk_margin_alpha: float
    plant_input_phase_margin_deg: float
    multiloop_disk_margin_alpha: float | None
    closed_loop_stable: bool


@dataclass(frozen=True, kw_only=True)
class MarginTable:
    """The margins over speeds (rad/s) x torques (N m), one row per loop and point."""

    speeds_rad_s: tuple[float, ...]
    torques_nm: tuple[float, ...]
    rows: tuple[MarginRow, ...]


@dataclass(frozen=True, kw_only=True)
class PidCase:
    """A PID design rerun on the nonlinear plant in one paper case: final error (% of
    the reference), the largest overshoot (%) and settling time (s) of its reference
    segments, the peak deviation after the torque step (rad/s; NaN with none)."""

    status: str
    final_error_pct: float
    overshoot_pct: float
    settling_time_s: float
    peak_deviation_rad_s: float
    saturated_fraction: float


@dataclass(frozen=True, kw_only=True)
class PidDesignGains:
    """A design's gains: kp V/(rad/s), ki V/rad, kd V s^2/rad, the derivative filter's
    time constant tf_s (None for a PI)."""

    kp: float
    ki: float
    kd: float
    tf_s: float | None


@dataclass(frozen=True, kw_only=True)
class PidDefaultGains:
    """The ``pid`` controller's default gains (`PidGains`), as the design's units."""

    kp: float
    ki: float
    kd: float


@dataclass(frozen=True, kw_only=True)
class PidDesign:
    """One tuned form (PI or PID): gains, integral time (s), margins, high-frequency
    (noise) gain V/(rad/s), and the paper cases by name."""

    gains: PidDesignGains
    integral_time_s: float
    margins: Margins
    noise_gain_v_per_rad_s: float
    paper_cases: dict[str, PidCase]


@dataclass(frozen=True, kw_only=True)
class PidTuning:
    """The PID tuning at the nominal point (`pid_tuning_study`): the rule, the target
    phase margin (deg), the designs by form, and which one is the default."""

    rule: str
    phase_margin_target_deg: float
    designs: dict[str, PidDesign]
    default_form: str
    default_gains: PidDefaultGains


@dataclass(frozen=True, kw_only=True)
class LinearAndNonlinear:
    """One figure of the small-step check, of the linear prediction and the nonlinear loop."""

    linear: float
    nonlinear: float


@dataclass(frozen=True, kw_only=True)
class SmallStep:
    """One loop's small-signal check (`small_step_check`): the step (rad/s), the largest
    difference between the responses (% of the step), overshoot (%) and 2 % settling time
    (s) of each, and the peak |x2|/phi_2 of the DSC family (None for the PID, and then
    absent from the JSON)."""

    step_rad_s: float
    max_difference_pct_of_step: float
    overshoot_pct: LinearAndNonlinear
    settling_time_s: LinearAndNonlinear
    peak_x2_over_phi2: float | None = field(default=None, metadata=omit_none())


@dataclass(frozen=True, kw_only=True)
class LoopResponse:
    """One loop's frequency response at its worst break point, on the common grid, and
    the crossings to mark (rad/s, dB, deg)."""

    break_point: str
    magnitude_db: tuple[float, ...]
    phase_deg: tuple[float, ...]
    real: tuple[float, ...]
    imag: tuple[float, ...]
    crossover_rad_s: float
    phase_margin_deg: float
    phase_crossover_rad_s: float
    gain_margin_db: float


@dataclass(frozen=True, kw_only=True)
class FrequencyResponse:
    """Bode and Nyquist data of every loop (`frequency_response_data`)."""

    grid: FrequencyGrid
    omega_rad_s: tuple[float, ...]
    loops: dict[str, LoopResponse]


@dataclass(frozen=True, kw_only=True)
class MarginsStudy:
    """The margins product (``reports/data/margins.json``, `margins.compute`)."""

    conventions: str
    operating_point: OperatingPoint
    plant: PlantSummary
    loops: dict[str, NominalLoop]
    operating_points: MarginTable
    pid_tuning: PidTuning
    small_step: dict[str, SmallStep]
    frequency_response: FrequencyResponse


def pid_designs(params: PlantParams) -> dict[str, PidGains]:
    """The PI and PID designs at the nominal point (`tune_pid`), by form."""
    plant = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, sample_time_s=SAMPLE_TIME_S)
    return {form: tune_pid(plant, form=form, phase_margin_deg=PID_PHASE_MARGIN_DEG)
            for form in ("PI", "PID")}


def pid_run_path(form: str, case: str) -> str:
    return f"studies/pid-tuning/{form.lower()}/{case}.mcap"


def small_step_paths(name: str) -> tuple[str, str]:
    return (f"studies/small-step/{name}/base.mcap", f"studies/small-step/{name}/step.mcap")


def small_step_scenarios(name: str) -> tuple[Scenario, Scenario]:
    base = dataclasses.replace(SCENARIOS["constant"], name="small-step-base",
                               duration_s=SMALL_STEP_AT_S + SMALL_STEP_WINDOW_S)
    step = dataclasses.replace(
        base, name="small-step",
        reference_steps=((0.0, NOMINAL_SPEED_RAD_S),
                         (SMALL_STEP_AT_S, NOMINAL_SPEED_RAD_S + SMALL_STEP_RAD_S[name])))
    return base, step
