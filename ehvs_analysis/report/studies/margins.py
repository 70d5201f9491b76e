"""Linear analysis: margins of the digital loops at every break point, the PID tuning, the
small-signal check against the nonlinear plant, and the margins over the operating points
(``margins.json``).

All loops are the digital ones at 10 kHz (discrete, exact zero-order hold), cut at each
break point in turn (`break_points`: the plant input and each sensor the controller
reads); the tables give every break point and the multi-loop disk margin at both
sensors, the figures and the margin map each loop's worst break point (smallest disk
margin alpha), named. Margins by `margins.stability_margins`. The section and its three
figures (Bode, Nyquist, margin map) are drawn from the product alone
(`margins_section`), so a report can be rebuilt from the JSON file.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ...controllers import ALL_CONTROLLERS, resolve_controller
from ...model.params import PlantParams
from ...model.scenarios import SCENARIOS
from ...run import Run, RunConfig, SimSettings
from .base import Page, Study, StudyRun
from .margins_data import (
    frequency_response_data,
    margin_table,
    nominal_loops,
    pid_tuning_study,
    plant_summary,
    small_step_check,
)
from .margins_product import (
    BODE_POINTS,
    CONVENTIONS,
    NOMINAL_SPEED_RAD_S,
    NOMINAL_TORQUE_NM,
    SAMPLE_TIME_S,
    MarginsStudy,
    OperatingPoint,
    pid_designs,
    pid_run_path,
    small_step_paths,
    small_step_scenarios,
)
from .margins_section import section as _section

__all__ = ["BODE_POINTS", "STUDY", "MarginsStudy", "runs"]


def compute(runs: Mapping[str, Run], done: Mapping[str, Any] | None = None,
            params: PlantParams | None = None) -> MarginsStudy:
    """Everything the report's linear-analysis section shows (`MarginsStudy`).

    ``runs`` are the nonlinear runs it compares with (`runs`, read back from ``runs/``),
    by relative path: ``plant`` (`plant_summary`), ``loops`` (`nominal_loops`),
    ``operating_points`` (`margin_table`), ``pid_tuning`` (`pid_tuning_study`),
    ``small_step`` (`small_step_check`), ``frequency_response`` (`frequency_response_data`).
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
    )


def runs(params: PlantParams | None = None) -> list[StudyRun]:
    """The nonlinear runs the linear-analysis section compares with: each PID design
    (PI, PID) in the three paper cases, and each loop's small-step pair (without and
    with the step)."""
    from ...controllers import Pid

    params = params if params is not None else PlantParams()
    out = []
    for form, gains in pid_designs(params).items():
        for case in SCENARIOS:
            out.append(StudyRun(pid_run_path(form, case), RunConfig(
                scenario=SCENARIOS[case], controller=Pid(pid=gains), params=params,
                settings=SimSettings())))
    for name in ALL_CONTROLLERS:
        ctrl = resolve_controller(name)
        for rel, sc in zip(small_step_paths(name), small_step_scenarios(name), strict=True):
            out.append(StudyRun(rel, RunConfig(scenario=sc, controller=ctrl, params=params,
                                               settings=SimSettings())))
    return out


def section(product: MarginsStudy, page: Page) -> str:
    """The linear-analysis section and its figures (`margins_section.section`)."""
    return _section(product, page, STUDY.title)


STUDY = Study(name="margins", title="Linear analysis: margins of the digital loops",
              product=MarginsStudy, runs=runs, compute=compute, section=section)
