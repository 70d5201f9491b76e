"""Linear-analysis data products for the report, and the figures drawn from them.

`margins_study` returns one JSON-ready dict (numbers rounded to 4 significant digits,
infinite margins and absent crossings as None, deterministic); every figure function
draws from that dict alone, so a report can be rebuilt from the JSON file:

* `plot_bode(data, path)`: Bode diagram of every loop, crossovers and margins marked;
* `plot_nyquist(data, path)`: Nyquist curves near -1 with the unit circle;
* `plot_margin_map(data, path)`: phase margin, gain margin and disk margin over the
  operating points (speeds 10-80 rad/s, torques -1.4 to 0 N m), gains fixed at their
  nominal design;
* `report_section(data, figdir)`: the report's markdown section (draws the three figures).

All loops are the digital ones at 10 kHz (discrete, exact zero-order hold), cut at each
break point in turn (`break_points`: the plant input and each sensor the controller
reads); the tables give every break point and the multi-loop disk margin at both
sensors, the figures and the margin map each loop's worst break point (smallest disk
margin alpha), named. Margins by `margins.stability_margins`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import control as ct
import numpy as np

from ..analysis.break_points import (
    BREAK_POINTS,
    MultiloopDiskMargin,
    break_point_loop,
    break_point_margins,
)
from ..analysis.linearization import (
    closed_loop_reference,
    linearize,
    linearize_controller,
    loop_transfer,
)
from ..analysis.margins import FrequencyGrid, Margins, loop_response, stability_margins
from ..analysis.pidtune import (
    DERIVATIVE_FILTER_FACTOR,
    ZERO_RATIO,
    pid_loop,
    tune_pid,
)
from ..controllers import CONTROLLERS, PidGains, resolve_controller
from ..model.params import PlantParams
from ..model.plant import equilibrium
from ..model.scenarios import SCENARIOS, Scenario
from ..palette import CONTROLLER_COLORS
from ..run import Run, RunConfig, SimSettings
from ..segments import settle_time
from ..tables import format_number as fmt
from ..tables import markdown_table
from .figures import new_figure, save_png
from .studies import StudyRun

__all__ = [
    "BODE_POINTS",
    "LOOP_CONTROLLERS",
    "NOMINAL_SPEED_RAD_S",
    "NOMINAL_TORQUE_NM",
    "SAMPLE_TIME_S",
    "SPEEDS_RAD_S",
    "TORQUES_NM",
    "BreakPointMargin",
    "Equilibrium",
    "FrequencyResponse",
    "LinearAndNonlinear",
    "LoopResponse",
    "MarginRow",
    "MarginTable",
    "MarginsStudy",
    "NominalLoop",
    "OperatingPoint",
    "PidCase",
    "PidDefaultGains",
    "PidDesign",
    "PidDesignGains",
    "PidTuning",
    "PlantSummary",
    "SmallStep",
    "frequency_response_data",
    "linear_runs",
    "margin_table",
    "margins_study",
    "nominal_loops",
    "pid_tuning_study",
    "plant_summary",
    "plot_bode",
    "plot_margin_map",
    "plot_nyquist",
    "report_section",
    "small_step_check",
]

NOMINAL_SPEED_RAD_S = 40.0
NOMINAL_TORQUE_NM = -0.7
SAMPLE_TIME_S = 1e-4
SPEEDS_RAD_S = (10.0, 20.0, 40.0, 60.0, 80.0)
TORQUES_NM = (-1.4, -0.7, 0.0)
LOOP_CONTROLLERS = tuple(CONTROLLERS)  # pid, dsc, adaptive-dsc, kf-dsc
BODE_POINTS = 300
BODE_MIN_RAD_S = 0.1
SIGNIFICANT_DIGITS = 4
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
# the field names; `MarginsStudy.to_dict` is the JSON form, `from_json` reads it back.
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
    peak_x2_over_phi2: float | None = None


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
    """The margins product (``reports/data/margins.json``, `margins_study`)."""

    conventions: str
    operating_point: OperatingPoint
    plant: PlantSummary
    loops: dict[str, NominalLoop]
    operating_points: MarginTable
    pid_tuning: PidTuning
    small_step: dict[str, SmallStep]
    frequency_response: FrequencyResponse

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form, numbers to 4 significant digits, as the analyze stage writes
        it: a loop's ``peak_x2_over_phi2`` left out when None."""
        d = _rounded(dataclasses.asdict(self))
        for s in d["small_step"].values():
            if s["peak_x2_over_phi2"] is None:
                del s["peak_x2_over_phi2"]
        return d


# ---------------------------------------------------------------------------
# Data


def margins_study(runs: Mapping[str, Run], params: PlantParams | None = None) -> dict[str, Any]:
    """Everything the report's linear-analysis section shows: a `MarginsStudy` in its
    JSON form (`MarginsStudy.to_dict`).

    ``runs`` are the nonlinear runs it compares with (`linear_runs`, read back from
    ``runs/``), by relative path.

    Keys: ``conventions`` (text), ``operating_point``, ``plant`` (`plant_summary`),
    ``loops`` (`nominal_loops`), ``operating_points`` (`margin_table`), ``pid_tuning``
    (`pid_tuning_study`), ``small_step`` (`small_step_check`), ``frequency_response``
    (`frequency_response_data`).
    """
    params = params if params is not None else PlantParams()
    return MarginsStudy(
        conventions=CONVENTIONS,
        operating_point=OperatingPoint(omega_rad_s=NOMINAL_SPEED_RAD_S,
                                       torque_nm=NOMINAL_TORQUE_NM,
                                       sample_time_s=SAMPLE_TIME_S),
        plant=plant_summary(params),
        loops=nominal_loops(params),
        operating_points=margin_table(params),
        pid_tuning=pid_tuning_study(runs, params),
        small_step=small_step_check(runs, params),
        frequency_response=frequency_response_data(params),
    ).to_dict()


def plant_summary(params: PlantParams | None = None) -> PlantSummary:
    """Equilibrium, poles, DC gain and hydraulic natural frequency at the nominal point."""
    params = params if params is not None else PlantParams()
    eq = equilibrium(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params)
    g = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params)
    a = params.a
    return PlantSummary(
        equilibrium=Equilibrium(p_load_mpa=eq.p_load_pa / 1e6,
                                valve_area_mm2=eq.valve_area_m2 / 1e-6, u_v=eq.u_v),
        poles_rad_s=tuple(sorted((float(p.real) for p in g.poles()), reverse=True)),
        dc_gain_rad_s_per_v=float(np.real(g.dcgain())),
        hydraulic_natural_frequency_rad_s=math.sqrt(a["a2"] * a["a4"]),
    )


def nominal_loops(params: PlantParams | None = None) -> dict[str, NominalLoop]:
    """Margins and closed-loop poles of every controller's loop at the nominal point.

    Per loop: ``margins`` at its worst break point (smallest disk margin alpha, named
    in ``break_point``), ``break_points`` (the margins at each: plant input and every
    sensor the controller reads, one loop cut at a time), ``multiloop_disk_margin``
    (both sensors perturbed at once; None with one sensor), the delay margin in samples,
    the closed-loop poles.
    """
    params = params if params is not None else PlantParams()
    out = {}
    for name in LOOP_CONTROLLERS:
        bp = break_point_margins(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                 SAMPLE_TIME_S)
        m = bp.margins[bp.worst]
        loop = loop_transfer(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, SAMPLE_TIME_S)
        cl = closed_loop_reference(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                   SAMPLE_TIME_S)
        s = np.log(cl.poles().astype(complex)) / SAMPLE_TIME_S
        s = s[np.lexsort((s.imag, np.abs(s)))]
        out[name] = NominalLoop(
            margins=m,
            break_point=bp.worst,
            break_points={k: BreakPointMargin.of(mk, bp.open_loop_unstable_poles[k])
                          for k, mk in bp.margins.items()},
            multiloop_disk_margin=bp.multiloop,
            delay_margin_samples=m.delay_margin_s / SAMPLE_TIME_S,
            closed_loop_poles_rad_s=tuple((float(p.real), float(p.imag)) for p in s),
            states=tuple(loop.state_labels),
        )
    return out


def margin_table(params: PlantParams | None = None) -> MarginTable:
    """Margins of every loop over speeds x torques, each controller's gains fixed.

    Returns
    -------
    MarginTable
        ``speeds_rad_s``, ``torques_nm`` and ``rows``: one row per (controller, speed,
        torque) with the margins at the loop's worst break point there (named in
        ``break_point``), the plant-input phase margin beside them, the multi-loop disk
        margin at both sensors (None for the PID), the reference that holds the point
        (the non-adaptive DSC keeps a boundary-layer error where the torque is not its
        nominal one) and whether the closed loop is stable.
    """
    params = params if params is not None else PlantParams()
    rows = []
    for name in LOOP_CONTROLLERS:
        for w in SPEEDS_RAD_S:
            for tq in TORQUES_NM:
                lin = linearize_controller(name, w, tq, params, SAMPLE_TIME_S)
                bp = break_point_margins(name, w, tq, params, SAMPLE_TIME_S)
                m = bp.margins[bp.worst]
                rows.append(MarginRow(
                    controller=name, omega_rad_s=w, torque_nm=tq,
                    reference_rad_s=lin.reference_rad_s,
                    break_point=bp.worst,
                    gain_margin_db=m.gain_margin_db,
                    phase_crossover_rad_s=m.phase_crossover_rad_s,
                    phase_margin_deg=m.phase_margin_deg,
                    crossover_rad_s=m.crossover_rad_s,
                    delay_margin_s=m.delay_margin_s,
                    disk_margin_alpha=m.disk_margin.alpha,
                    plant_input_phase_margin_deg=bp.margins["plant-input"].phase_margin_deg,
                    multiloop_disk_margin_alpha=(None if bp.multiloop is None
                                                 else bp.multiloop.alpha),
                    closed_loop_stable=m.closed_loop_stable,
                ))
    return MarginTable(speeds_rad_s=SPEEDS_RAD_S, torques_nm=TORQUES_NM, rows=tuple(rows))


def _pid_designs(params: PlantParams) -> dict[str, PidGains]:
    """The PI and PID designs at the nominal point (`tune_pid`), by form."""
    plant = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, sample_time_s=SAMPLE_TIME_S)
    return {form: tune_pid(plant, form=form, phase_margin_deg=PID_PHASE_MARGIN_DEG)
            for form in ("PI", "PID")}


def _pid_run_path(form: str, case: str) -> str:
    return f"studies/pid-tuning/{form.lower()}/{case}.mcap"


def _small_step_paths(name: str) -> tuple[str, str]:
    return (f"studies/small-step/{name}/base.mcap", f"studies/small-step/{name}/step.mcap")


def _small_step_scenarios(name: str) -> tuple[Scenario, Scenario]:
    base = dataclasses.replace(SCENARIOS["constant"], name="small-step-base",
                               duration_s=SMALL_STEP_AT_S + SMALL_STEP_WINDOW_S)
    step = dataclasses.replace(
        base, name="small-step",
        reference_steps=((0.0, NOMINAL_SPEED_RAD_S),
                         (SMALL_STEP_AT_S, NOMINAL_SPEED_RAD_S + SMALL_STEP_RAD_S[name])))
    return base, step


def linear_runs(params: PlantParams | None = None) -> list[StudyRun]:
    """The nonlinear runs the linear-analysis section compares with: each PID design
    (PI, PID) in the three paper cases, and each loop's small-step pair (without and
    with the step)."""
    from ..controllers import Pid

    params = params if params is not None else PlantParams()
    out = []
    for form, gains in _pid_designs(params).items():
        for case in SCENARIOS:
            out.append(StudyRun(_pid_run_path(form, case), RunConfig(
                scenario=SCENARIOS[case], controller=Pid(pid=gains), params=params,
                settings=SimSettings())))
    for name in LOOP_CONTROLLERS:
        ctrl = resolve_controller(name)
        for rel, sc in zip(_small_step_paths(name), _small_step_scenarios(name), strict=True):
            out.append(StudyRun(rel, RunConfig(scenario=sc, controller=ctrl, params=params,
                                               settings=SimSettings())))
    return out


def pid_tuning_study(runs: Mapping[str, Run], params: PlantParams | None = None) -> PidTuning:
    """The PID tuning at the nominal point: PI and PID designs, margins, paper cases.

    The PI design is the ``pid`` controller's default (`PidGains`); the PID design is
    shown beside it. Each design is rerun on the nonlinear plant in the three paper
    cases (`compute_metrics`): per case the final error (% of the reference), the
    largest overshoot (%) and settling time (s) over its reference segments, and the
    peak deviation after the torque step (rad/s).
    """
    from ..analysis.metrics import compute_metrics

    params = params if params is not None else PlantParams()
    plant = linearize(NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params, sample_time_s=SAMPLE_TIME_S)
    designs = {}
    for form, gains in _pid_designs(params).items():
        m = stability_margins(pid_loop(plant, gains))
        cases = {}
        for case in SCENARIOS:
            run = runs[_pid_run_path(form, case)]
            mt = compute_metrics(run)
            refs = [s for s in mt.segments if s.kind == "reference"]
            cases[case] = PidCase(
                status=run.status,
                final_error_pct=mt.final_error_pct,
                overshoot_pct=max(s.overshoot_pct for s in refs),
                settling_time_s=max(s.settling_time_s for s in refs),
                peak_deviation_rad_s=max((s.peak_deviation_rad_s for s in mt.segments
                                          if s.kind == "torque"), default=math.nan),
                saturated_fraction=mt.saturated_fraction,
            )
        designs[form] = PidDesign(
            gains=PidDesignGains(kp=gains.kp, ki=gains.ki, kd=gains.kd,
                                 tf_s=gains.tf_s if gains.kd > 0 else None),
            integral_time_s=gains.kp / gains.ki,
            margins=m,
            noise_gain_v_per_rad_s=gains.kp + (gains.kd / gains.tf_s if gains.kd else 0.0),
            paper_cases=cases,
        )
    d = PidGains()
    return PidTuning(
        rule=PID_RULE,
        phase_margin_target_deg=PID_PHASE_MARGIN_DEG,
        designs=designs,
        default_form="PI",
        default_gains=PidDefaultGains(kp=d.kp, ki=d.ki, kd=d.kd),
    )


def small_step_check(runs: Mapping[str, Run], params: PlantParams | None = None,
                     ) -> dict[str, SmallStep]:
    """Nonlinear loop against its linear prediction for a small reference step at 40 rad/s.

    Each controller runs ``constant`` (from rest) with the reference raised by a small
    step at 1.0 s, and once without the step; their difference (which removes what is
    left of the start-up) is compared with the step response of
    `linearization.closed_loop_reference` over the 0.5 s after the step.

    Returns
    -------
    dict of str to SmallStep
        Per controller: the step (rad/s), the largest difference between the two
        responses in % of the step, overshoot (%) and 2 % settling time (s) of each,
        and the peak |x2|/phi_2 of the DSC family (< 1: inside the boundary layer).
    """
    params = params if params is not None else PlantParams()
    k0 = round(SMALL_STEP_AT_S / SAMPLE_TIME_S)
    out = {}
    for name in LOOP_CONTROLLERS:
        step = SMALL_STEP_RAD_S[name]
        ctrl = resolve_controller(name)
        base, run = (runs[rel] for rel in _small_step_paths(name))
        nl = (run["omega_rad_s"] - base["omega_rad_s"])[k0:] / step
        cl = closed_loop_reference(ctrl, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                   SAMPLE_TIME_S)
        lin = _discrete_step(cl, nl.size)
        t = np.arange(nl.size) * SAMPLE_TIME_S
        dsc = getattr(ctrl, "dsc", None)
        out[name] = SmallStep(
            step_rad_s=step,
            max_difference_pct_of_step=float(np.max(np.abs(nl - lin)) * 100.0),
            overshoot_pct=LinearAndNonlinear(nonlinear=_overshoot(nl), linear=_overshoot(lin)),
            settling_time_s=LinearAndNonlinear(nonlinear=_settling(t, nl),
                                               linear=_settling(t, lin)),
            peak_x2_over_phi2=(None if dsc is None
                               else float(np.max(np.abs(run["x2"][k0:])) / dsc.phi_2_pa)),
        )
    return out


def frequency_response_data(params: PlantParams | None = None) -> FrequencyResponse:
    """Bode and Nyquist data of every nominal loop, at its worst break point, on a common grid.

    Returns
    -------
    FrequencyResponse
        ``grid`` (min, max, points: logarithmic from 0.1 rad/s to the Nyquist frequency
        pi/Ts), ``omega_rad_s`` and, per loop, ``break_point`` (the worst one, where the
        loop is cut), ``magnitude_db``, ``phase_deg`` (unwrapped,
        starting in (-360, 0]), ``real``, ``imag``, and the crossings to mark.
    """
    params = params if params is not None else PlantParams()
    w_max = math.pi / SAMPLE_TIME_S
    grid = FrequencyGrid(BODE_MIN_RAD_S, w_max, BODE_POINTS)
    w = np.minimum(grid.values(), np.nextafter(w_max, 0.0))
    loops = {}
    for name in LOOP_CONTROLLERS:
        worst = break_point_margins(name, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                    SAMPLE_TIME_S).worst
        loop = break_point_loop(name, worst, NOMINAL_SPEED_RAD_S, NOMINAL_TORQUE_NM, params,
                                SAMPLE_TIME_S)
        resp = loop_response(loop, w)
        phase = np.unwrap(np.angle(resp))
        phase -= 2 * math.pi * math.ceil(phase[0] / (2 * math.pi))
        m = stability_margins(loop)
        loops[name] = LoopResponse(
            break_point=worst,
            magnitude_db=_floats(20 * np.log10(np.abs(resp))),
            phase_deg=_floats(np.degrees(phase)),
            real=_floats(resp.real),
            imag=_floats(resp.imag),
            crossover_rad_s=m.crossover_rad_s,
            phase_margin_deg=m.phase_margin_deg,
            phase_crossover_rad_s=m.phase_crossover_rad_s,
            gain_margin_db=m.gain_margin_db,
        )
    return FrequencyResponse(grid=grid, omega_rad_s=_floats(w), loops=loops)


# ---------------------------------------------------------------------------
# Figures


def plot_bode(data: MarginsStudy, path: str | Path) -> Path:
    """Bode diagram of every loop from ``margins_study()`` data; margins marked. Returns the path."""
    fr = data.frequency_response
    w = np.array(fr.omega_rad_s)
    fig, (ax_m, ax_p) = new_figure(2, 1, sharex=True, figsize=(8, 6.5))
    for name, lp in fr.loops.items():
        col = CONTROLLER_COLORS.get(name, "k")
        mag, ph = np.array(lp.magnitude_db), np.array(lp.phase_deg)
        wc, pm = lp.crossover_rad_s, lp.phase_margin_deg
        w180, gm = lp.phase_crossover_rad_s, lp.gain_margin_db
        label = (f"{name} @ {lp.break_point}: PM {fmt(pm)} deg at "
                 f"{fmt(wc)} rad/s, GM {fmt(gm)} dB at {fmt(w180)} rad/s")
        ax_m.semilogx(w, mag, color=col, label=label)
        ax_p.semilogx(w, ph, color=col)
        if math.isfinite(wc) and math.isfinite(pm):
            # The phase-margin bar: from the -180 deg line (mod 360) up to arg L at wc.
            ph_c = float(np.interp(math.log(wc), np.log(w), ph))
            ax_p.plot([wc, wc], [ph_c - pm, ph_c], color=col, lw=3, alpha=0.6)
            ax_m.plot([wc], [0.0], "o", color=col, ms=4)
        if math.isfinite(w180) and math.isfinite(gm):
            ax_m.plot([w180, w180], [0.0, -gm], color=col, lw=3, alpha=0.6)
            ph_180 = float(np.interp(math.log(w180), np.log(w), ph))
            ax_p.plot([w180], [ph_180], "o", color=col, ms=4)
    ax_m.axhline(0.0, color="0.5", lw=0.8)
    for k in (-1, -3):
        ax_p.axhline(180.0 * k, color="0.5", lw=0.8)
    ax_p.set_ylim(-400, 20)
    ax_p.set_yticks(np.arange(-360, 1, 90))
    ax_m.set_ylabel("|L| (dB)")
    ax_p.set_ylabel("arg L (deg)")
    ax_p.set_xlabel("frequency (rad/s)")
    ax_m.set_ylim(-80, 80)
    ax_m.legend(loc="lower left", fontsize=7)
    ax_m.set_title("Loop transfer at each loop's worst break point, 40 rad/s, -0.7 N m, 10 kHz "
                   "digital loop (bars: margins)", fontsize=10)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_p.set_xlim(w[0], w[-1])
    return save_png(fig, path)


def plot_nyquist(data: MarginsStudy, path: str | Path) -> Path:
    """Nyquist curves of every loop near -1, unit circle and -1 marked. Returns the path."""
    fr = data.frequency_response
    fig, ax = new_figure(figsize=(6.5, 6))
    th = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.8, label="unit circle")
    for name, lp in fr.loops.items():
        col = CONTROLLER_COLORS.get(name, "k")
        re, im = np.array(lp.real), np.array(lp.imag)
        ax.plot(re, im, color=col, label=f"{name} @ {lp.break_point}")
        ax.plot(re, -im, color=col, ls=":", lw=0.8)
        loop = data.loops.get(name)
        pm = math.nan if loop is None else loop.margins.phase_margin_deg
        if math.isfinite(pm):
            ang = math.radians(pm - 180.0)
            ax.plot([math.cos(ang)], [math.sin(ang)], "o", color=col, ms=4)
        # Direction of increasing frequency, halfway along the visible part of the curve.
        vis = np.flatnonzero((re > -4.0) & (re < 1.5) & (np.abs(im) < 2.5))
        if vis.size > 2:
            k = vis[vis.size // 2]
            ax.annotate("", xy=(re[k + 1], im[k + 1]), xytext=(re[k], im[k]),
                        arrowprops={"arrowstyle": "->", "color": col, "lw": 1.2})
        alpha = math.nan if loop is None else loop.margins.disk_margin.alpha
        if math.isfinite(alpha) and name in ("pid", "dsc") and alpha < 2.0:
            # The disk margin's exclusion disk (skew 0): L must stay outside the disk on
            # [-b, -a] of the real axis, a = (1 - alpha/2)/(1 + alpha/2), b = 1/a.
            a = (1.0 - alpha / 2.0) / (1.0 + alpha / 2.0)
            c, r = -(a + 1.0 / a) / 2.0, (1.0 / a - a) / 2.0
            ax.plot(c + r * np.cos(th), r * np.sin(th), color=col, ls="--", lw=0.9,
                    label=f"{name}: disk margin alpha = {alpha:.3g}")
    ax.plot([-1], [0], "k+", ms=12, mew=2)
    ax.annotate("-1", (-1, 0), textcoords="offset points", xytext=(-14, 6))
    ax.set_xlim(-4.0, 1.5)
    ax.set_ylim(-2.5, 2.5)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.axvline(0, color="0.8", lw=0.6)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title("Nyquist at each loop's worst break point (solid: w > 0 with its direction, "
                 "dotted: w < 0;\ndots: gain crossover; dashed: the disk each loop keeps clear "
                 "of)", fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    return save_png(fig, path)


def plot_margin_map(data: MarginsStudy, path: str | Path) -> Path:
    """Phase, gain and disk margins across operating points, gains fixed. Returns the path."""
    table = data.operating_points
    rows = table.rows
    styles = dict(zip(table.torques_nm, ("-", "--", ":"), strict=False))
    fig, axes = new_figure(1, 3, figsize=(12, 4))
    keys = (("phase_margin_deg", "phase margin (deg)"), ("gain_margin_db", "gain margin (dB)"),
            ("disk_margin_alpha", "disk margin alpha"))
    for ax, (key, label) in zip(axes, keys, strict=True):
        for name in dict.fromkeys(r.controller for r in rows):
            for tq in table.torques_nm:
                sel = [r for r in rows if r.controller == name and r.torque_nm == tq]
                x = [r.omega_rad_s for r in sel]
                y = [getattr(r, key) for r in sel]
                ax.plot(x, y, styles.get(tq, "-"), color=CONTROLLER_COLORS.get(name, "k"), marker=".")
        ax.set_xlabel("speed (rad/s)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=CONTROLLER_COLORS.get(n, "k"), label=n)
               for n in dict.fromkeys(r.controller for r in rows)]
    handles += [Line2D([], [], color="0.3", ls=styles.get(tq, "-"), label=f"{tq:g} N m")
                for tq in table.torques_nm]
    axes[0].legend(handles=handles, fontsize=7, ncol=2, loc="best")
    points = sorted({f"{r.controller}: {r.break_point}" for r in rows if r.break_point})
    fig.suptitle("Margins across operating points at each loop's worst break point (gains fixed "
                 "at the 40 rad/s, -0.7 N m design)\n" + "; ".join(points), fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def report_section(data: MarginsStudy, figdir: str | Path) -> str:
    """Markdown section of the report from the margins product (`MarginsStudy`, read
    back from ``margins.json``); draws its figures."""
    figdir = Path(figdir)
    bode = plot_bode(data, figdir / "bode.png")
    nyq = plot_nyquist(data, figdir / "nyquist.png")
    mmap = plot_margin_map(data, figdir / "margin-map.png")
    zeta = {name: _dominant_damping(lp.closed_loop_poles_rad_s)
            for name, lp in data.loops.items()}
    return "\n".join([
        *_plant_lines(data.plant, data.conventions),
        *_nominal_margin_lines(data, zeta, bode, nyq),
        *_pid_tuning_lines(data.pid_tuning),
        *_small_step_lines(data.small_step),
        *_operating_point_lines(data.operating_points, mmap),
    ])


# ---------------------------------------------------------------------------


def _plant_lines(pl: PlantSummary, conventions: str) -> list[str]:
    """The section's heading, the linearized plant at the nominal point, the conventions."""
    eq = pl.equilibrium
    return [
        "## Linear analysis: margins of the digital loops",
        "",
        f"Plant at 40 rad/s, -0.7 N m: p_L = {fmt(eq.p_load_mpa)} MPa, "
        f"A_sv = {fmt(eq.valve_area_mm2)} mm^2, u = {fmt(eq.u_v)} V; poles "
        f"{', '.join(fmt(p) for p in pl.poles_rad_s)} rad/s, DC gain "
        f"{fmt(pl.dc_gain_rad_s_per_v)} (rad/s)/V, sqrt(a2 a4) = "
        f"{fmt(pl.hydraulic_natural_frequency_rad_s)} rad/s.",
        "",
        conventions,
        "",
    ]


def _break_point_rows(loops: dict[str, NominalLoop], zeta: dict[str, float | None],
                      ) -> tuple[list[list[str]], list[list[str]]]:
    """Table rows: one per loop and break point, and one per loop's multi-loop disk margin."""
    rows = []
    mrows = []
    # JSON read back sorts its keys: tables in the controllers' and break points' own order.
    order = [n for n in LOOP_CONTROLLERS if n in loops]
    order += [n for n in loops if n not in order]
    for name in order:
        lp = loops[name]
        points = [b for b in BREAK_POINTS if b in lp.break_points]
        for point in points:
            m = lp.break_points[point]
            worst = point == lp.break_point
            rows.append([name, f"**{point}** (worst)" if worst else point,
                         fmt(m.gain_margin_db), fmt(m.phase_crossover_rad_s),
                         fmt(m.phase_margin_deg), fmt(m.crossover_rad_s),
                         fmt(m.delay_margin_s * 1e3),
                         fmt(m.disk_margin.alpha), fmt(m.disk_margin.gain_margin_db),
                         fmt(m.disk_margin.phase_margin_deg),
                         fmt(m.disk_margin.frequency_rad_s),
                         _crossings(m), str(m.open_loop_unstable_poles),
                         "yes" if m.closed_loop_stable else "**no**"])
        ml = lp.multiloop_disk_margin
        if ml is not None:
            mrows.append([name, " + ".join(ml.loops), fmt(ml.alpha),
                          fmt(ml.gain_margin_db), fmt(ml.phase_margin_deg),
                          fmt(ml.frequency_rad_s), fmt(ml.alpha_singular_value_bound),
                          fmt(zeta[name])])
    return rows, mrows


def _nominal_margin_lines(data: MarginsStudy, zeta: dict[str, float | None],
                          bode: Path, nyq: Path) -> list[str]:
    """The margins at the nominal point: every break point, both sensors at once, the
    robustness comparison in words, the Bode and Nyquist figures."""
    rows, mrows = _break_point_rows(data.loops, zeta)
    robust = _robustness_sentence(data.loops, zeta, data.frequency_response)
    return [
        "**Margins at the nominal point** (40 rad/s, -0.7 N m, 10 kHz), at every break "
        "point: the loop cut at the plant input, at the speed sensor or at the pressure "
        "sensor, the other connections closed. A gain or phase margin at a sensor is what "
        "that sensor's gain or phase may change by. The worst break point (smallest disk "
        "margin alpha) is in bold; the figures below and the margin map show the loops "
        "there. Crossings: every phase crossing's gain margin (dB), by frequency, the "
        "listed GM being the one closest to 0 dB. A negative GM is a *lower* gain margin: "
        "a loss of that much gain destabilizes; it comes with open-loop unstable poles "
        "(the loop is conditionally stable).",
        "",
        markdown_table(["loop", "break point", "GM dB", "w180 rad/s", "PM deg", "wc rad/s",
                   "delay margin ms", "disk alpha", "disk GM dB", "disk PM deg",
                   "disk margin at rad/s", "all GMs dB", "open-loop unstable poles",
                   "closed loop stable"], rows),
        "",
        "**Both sensors at once** (multi-loop disk margin): independent, simultaneous gain "
        "and phase changes at the speed and the pressure sensor, each inside the disk of "
        "size alpha (skew 0). Method: alpha = 1/max over frequency of mu(S - I/2) for a "
        "diagonal complex perturbation, mu computed by D-scaling, which is exact for two "
        "scalar blocks. The singular-value column is 1/max sigma_max(S - I/2): "
        "**conservative** (a lower bound on alpha, it allows coupled perturbations), "
        "given for comparison only.",
        "",
        markdown_table(["loop", "sensors", "multi-loop disk alpha", "disk GM dB (both at once)",
                   "disk PM deg (both at once)", "at rad/s",
                   "singular-value bound (conservative)", "dominant damping"], mrows),
        "",
        robust,
        "",
        f"![Bode]({_rel(bode)})",
        "",
        f"![Nyquist]({_rel(nyq)})",
        "",
    ]


def _pid_tuning_lines(tune: PidTuning) -> list[str]:
    """The PID tuning: the rule, and each form's gains, margins and paper cases."""
    trows = []
    for form, dsg in tune.designs.items():
        g, m = dsg.gains, dsg.margins
        cases = dsg.paper_cases
        trows.append([form, fmt(g.kp), fmt(g.ki), fmt(g.kd), fmt(g.tf_s),
                      fmt(m.crossover_rad_s), fmt(m.phase_margin_deg), fmt(m.gain_margin_db),
                      fmt(m.disk_margin.alpha), fmt(dsg.noise_gain_v_per_rad_s),
                      fmt(cases["constant"].overshoot_pct),
                      fmt(cases["constant"].settling_time_s),
                      fmt(cases["torque-step"].peak_deviation_rad_s),
                      fmt(max(c.final_error_pct for c in cases.values()))])
    return [
        "**PID tuning** (`ehvs tune-pid`). " + tune.rule + f" The `pid` controller's default "
        f"is the {tune.default_form} design; {_form_comparison(tune)} Paper cases rerun on the "
        "nonlinear plant:",
        "",
        markdown_table(["form", "kp V/(rad/s)", "ki V/rad", "kd V s^2/rad", "tf s", "wc rad/s",
                   "PM deg", "GM dB", "disk alpha", "HF gain V/(rad/s)", "start-up OS %",
                   "start-up settle s", "torque-step peak dev rad/s", "worst final error %"],
                  trows),
        "",
    ]


def _small_step_lines(small_step: dict[str, SmallStep]) -> list[str]:
    """The small-signal check: nonlinear against linear step responses, per loop."""
    srows = []
    for name, s in small_step.items():
        srows.append([name, fmt(s.step_rad_s), fmt(s.max_difference_pct_of_step),
                      fmt(s.overshoot_pct.linear), fmt(s.overshoot_pct.nonlinear),
                      fmt(s.settling_time_s.linear), fmt(s.settling_time_s.nonlinear),
                      fmt(s.peak_x2_over_phi2)])
    return [
        "**Small-signal check**: the nonlinear loop's response to a small reference step at "
        "1.0 s (minus the same run without the step) against the linear closed loop's "
        "step response.",
        "",
        markdown_table(["loop", "step rad/s", "max difference % of step", "OS % linear",
                   "OS % nonlinear", "settle s linear", "settle s nonlinear", "peak x2/phi2"],
                  srows),
        "",
    ]


def _operating_point_rows(table: MarginTable) -> list[list[str]]:
    """One row per loop: the range of each margin over the operating points."""
    span: dict[str, list[MarginRow]] = {}
    for r in table.rows:
        span.setdefault(r.controller, []).append(r)
    orows = []
    for name, rs in span.items():
        pms = _finite(r.phase_margin_deg for r in rs)
        gms = _finite(r.gain_margin_db for r in rs)
        als = _finite(r.disk_margin_alpha for r in rs)
        pis = _finite(r.plant_input_phase_margin_deg for r in rs)
        mls = _finite(r.multiloop_disk_margin_alpha for r in rs)
        orows.append([name, ", ".join(sorted({r.break_point for r in rs})),
                      f"{fmt(min(pms))} to {fmt(max(pms))}", f"{fmt(min(gms))} to {fmt(max(gms))}",
                      f"{fmt(min(als))} to {fmt(max(als))}",
                      f"{fmt(min(pis))} to {fmt(max(pis))}" if pis else "–",
                      f"{fmt(min(mls))} to {fmt(max(mls))}" if mls else "–",
                      "all" if all(r.closed_loop_stable for r in rs) else "**not all**"])
    return orows


def _finite(values: Iterable[float | None]) -> list[float]:
    """The values that are numbers (not None, NaN or infinite)."""
    return [v for v in values if v is not None and math.isfinite(v)]


def _operating_point_lines(table: MarginTable, mmap: Path) -> list[str]:
    """The margins across operating points, gains fixed, and the margin-map figure."""
    return [
        "**Across operating points**, at each loop's worst break point there (speeds "
        f"{', '.join(fmt(s) for s in table.speeds_rad_s)} rad/s x torques "
        f"{', '.join(fmt(t) for t in table.torques_nm)} N m, gains fixed):",
        "",
        markdown_table(["loop", "worst break point", "PM deg", "GM dB", "disk alpha",
                   "PM deg at the plant input", "multi-loop disk alpha", "stable"],
                  _operating_point_rows(table)),
        "",
        "The DSC family's margins barely move across operating points because its law "
        "inverts the plant model at each one (the controller carries the true model here); "
        "what happens when the model is wrong is in section *Robustness*.",
        "",
        f"![Margins across operating points]({_rel(mmap)})",
        "",
    ]


def _dominant_damping(poles: Iterable[tuple[float, float]]) -> float | None:
    """Smallest damping ratio -Re(s)/|s| among the closed-loop poles (s-plane, rad/s)."""
    z = [-re / math.hypot(re, im) for re, im in poles if im != 0.0 and math.hypot(re, im) > 0]
    return min(z) if z else None


def _pm_after_gain_drop(fr: FrequencyResponse, name: str, drop_db: float) -> float | None:
    """Phase margin if the loop gain fell by ``drop_db``: at the highest frequency of the
    sweep where |L| = drop_db (phase interpolated linearly between the grid points)."""
    mag = np.asarray(fr.loops[name].magnitude_db) - drop_db
    ph = np.asarray(fr.loops[name].phase_deg)
    idx = np.flatnonzero((mag[:-1] >= 0.0) & (mag[1:] < 0.0))
    if idx.size == 0:
        return None
    i = idx[-1]
    f = mag[i] / (mag[i] - mag[i + 1])
    return float(180.0 + ph[i] + f * (ph[i + 1] - ph[i]))


def _crossings(m: Margins) -> str:
    gms = m.gain_margins_db
    return ", ".join(fmt(g) for g in gms) if gms else "–"


def _robustness_sentence(loops: dict[str, NominalLoop], zeta: dict[str, float | None],
                         fr: FrequencyResponse) -> str:
    """What the break points say about the PI against the DSC, in words, from the data."""
    if not {"pid", "dsc"} <= set(loops):
        return ""
    pid, dsc = loops["pid"], loops["dsc"]
    bp = dsc.break_points
    pi_in = bp["plant-input"]
    pr = bp.get("pressure-sensor")
    mp, md = pid.margins, dsc.margins
    ml = dsc.multiloop_disk_margin
    pm6 = {n: _pm_after_gain_drop(fr, n, 6.0) for n in ("pid", "dsc")}
    text = (
        f"The DSC was tuned for the PI's 60 deg at the plant input, and has it there "
        f"({fmt(pi_in.phase_margin_deg)} deg, GM {fmt(pi_in.gain_margin_db)} dB, disk "
        f"alpha {fmt(pi_in.disk_margin.alpha)}). Its worst break point is the "
        f"{dsc.break_point.replace('-', ' ')}: phase margin {fmt(md.phase_margin_deg)} deg "
        f"at {fmt(md.crossover_rad_s)} rad/s, gain margin {fmt(md.gain_margin_db)} dB, "
        f"disk alpha {fmt(md.disk_margin.alpha)} (+-{fmt(md.disk_margin.gain_margin_db)}"
        f" dB or +-{fmt(md.disk_margin.phase_margin_deg)} deg). The PI reads one sensor, "
        f"so its loop is the same at its input and at its sensor: "
        f"{fmt(mp.phase_margin_deg)} deg, alpha {fmt(mp.disk_margin.alpha)}. "
        "\"DSC tuned to the PI's 60 deg\" therefore holds at one break point only; by the "
        "disk margin at the worst break point the PI is the more robust loop. "
    )
    if pr is not None:
        text += (
            f"At the pressure sensor the DSC's loop, with only the speed sensor closed, has "
            f"{pr.open_loop_unstable_poles} open-loop unstable poles: it is "
            f"conditionally stable, and a loss of {fmt(-pr.gain_margin_db)} dB of "
            f"pressure-sensor gain destabilizes it (disk alpha {fmt(pr.disk_margin.alpha)}). "
        )
    if ml is not None:
        text += (
            f"Both sensors perturbed at once leave alpha {fmt(ml.alpha)}: +-"
            f"{fmt(ml.gain_margin_db)} dB or +-{fmt(ml.phase_margin_deg)} deg in both "
            "sensors together (the conservative singular-value bound says "
            f"{fmt(ml.alpha_singular_value_bound)}). "
        )
    text += (
        f"At the worst break points, 6 dB less loop gain leaves {fmt(pm6['dsc'])} deg (DSC) "
        f"and {fmt(pm6['pid'])} deg (PI) of phase margin. The DSC's dominant closed-loop pair "
        f"has damping {fmt(zeta.get('dsc'))} (PI: {fmt(zeta.get('pid'))}), which is the "
        "small-step overshoot below. The two tables give the PI's crossover from different "
        "frequency grids (this one a sweep, the tuning table the tuner's exact solution)."
    )
    return text


def _form_comparison(tune: PidTuning) -> str:
    d = tune.designs
    if not {"PI", "PID"} <= set(d):
        return ""
    pi, pid = d["PI"], d["PID"]
    noise = pid.noise_gain_v_per_rad_s / pi.noise_gain_v_per_rad_s
    delay = pi.margins.delay_margin_s / pid.margins.delay_margin_s
    wc = pid.margins.crossover_rad_s / pi.margins.crossover_rad_s
    return (f"the PID design crosses over {wc:.2g} times higher, at {noise:.2g} times the "
            f"high-frequency (noise) gain and 1/{delay:.2g} of the delay margin.")


def _discrete_step(sys, n: int) -> np.ndarray:
    """Unit-step response of a discrete SISO state space, n samples, y[0] at the step
    (python-control's `step_response` from rest)."""
    return np.asarray(ct.step_response(sys, T=np.arange(n) * sys.dt).outputs, dtype=float).reshape(n)


def _overshoot(y: np.ndarray) -> float:
    return float(max(0.0, np.max(y) - 1.0) * 100.0)


def _settling(t: np.ndarray, y: np.ndarray) -> float:
    return settle_time(t, ~(np.abs(y - 1.0) > SETTLING_BAND), 0.0)


def _sig(x: Any, digits: int = SIGNIFICANT_DIGITS) -> Any:
    if x is None or isinstance(x, bool):
        return x
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        v = float(x)
        if not math.isfinite(v):
            return None
        return float(f"{v:.{digits}g}")
    return x


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(a, dtype=float))


def _rounded(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_rounded(v) for v in obj]
    if isinstance(obj, str | bool) or obj is None:
        return obj
    return _sig(obj)


def _rel(path: Path) -> str:
    return f"figures/{path.name}"
