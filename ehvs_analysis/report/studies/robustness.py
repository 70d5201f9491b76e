"""Robustness to the assumed and uncertain plant parameters, one at a time (``robustness.json``)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...analysis.metrics import compute_metrics
from ...controllers import CONTROLLERS, PAPER_CONTROLLERS
from ...model.params import PlantParams
from ...model.scenarios import SCENARIOS
from ...tables import format_number, markdown_table
from .base import TRACK_PCT, Page, Runs, Study, StudyRun, config

__all__ = ["ROBUSTNESS_SWEEP", "STUDY", "RobustnessRow", "RobustnessStudy"]

ROBUSTNESS_SWEEP: dict[str, tuple[float, ...]] = {
    "supply_pressure_pa": (5e6, 7e6, 14e6, 21e6),
    "oil_density_kg_m3": (800.0, 900.0),
    "max_voltage_v": (5.0, 3.0),
    # Table 1's values that a real drive knows least well: the effective bulk modulus
    # (entrained air) and the valve gain +-30 %, the load inertia +-20 %.
    "bulk_modulus_pa": (2.45e8, 4.55e8),
    "valve_gain_m2_v": (2.961e-7, 5.499e-7),
    "inertia_kg_m2": (2.72e-3, 4.08e-3),
}
"""The assumed parameters of docs/model.md and uncertain ones of Table 1, and the true-plant
values swept (controllers keep their nominal design model)."""


@dataclass(frozen=True, kw_only=True)
class RobustnessRow:
    """One paper controller on ``torque-step`` with one parameter of the true plant off
    its nominal value (SI units; NaN where a run that did not stay finite has no figure)."""

    run: str
    parameter: str
    value: float
    controller: str
    status: str
    startup_overshoot_pct: float
    startup_settling_s: float
    torque_peak_deviation_rad_s: float
    final_error_pct: float
    saturated_fraction: float
    plant_radicand_clipped: int


@dataclass(frozen=True, kw_only=True)
class RobustnessStudy:
    """The robustness product (``reports/data/robustness.json``): its rows and the nominal
    value of each swept parameter (SI units, by `PlantParams` field)."""

    rows: tuple[RobustnessRow, ...]
    nominal: dict[str, float]


def runs() -> list[StudyRun]:
    """The paper controllers on ``torque-step`` with the true plant off the nominal values.

    Every controller keeps the nominal model (Table 1 and P_s = 10 MPa,
    rho = 850 kg/m^3, u_max = 10 V) in its law; only the simulated plant changes.
    """
    out = []
    nominal = PlantParams()
    for field, values in ROBUSTNESS_SWEEP.items():
        for v in values:
            plant = dataclasses.replace(nominal, **{field: v})
            for c in PAPER_CONTROLLERS:
                ctrl = CONTROLLERS[c]()
                if c != "pid":
                    ctrl = dataclasses.replace(ctrl, model=nominal)
                out.append(StudyRun(f"studies/robustness/{field}={v:g}/{c}.mcap",
                                    config(SCENARIOS["torque-step"], ctrl, params=plant)))
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> RobustnessStudy:
    """Tracking with the true plant off the design model (assumed parameters swept)."""
    rows = []
    for rel in sorted(runs):
        run = runs[rel]
        m = compute_metrics(run)
        field, value = Path(rel).parent.name.split("=")
        rows.append(RobustnessRow(
            run=rel,
            parameter=field,
            value=float(value),
            controller=run.controller.name,
            status=run.status,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            startup_settling_s=m.segments[0].settling_time_s,
            torque_peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
            final_error_pct=m.final_error_pct,
            saturated_fraction=m.saturated_fraction,
            plant_radicand_clipped=run.counters.get("plant_radicand_clipped", 0),
        ))
    return RobustnessStudy(rows=tuple(rows), nominal={k: getattr(PlantParams(), k)
                                                      for k in ROBUSTNESS_SWEEP})


def section(product: RobustnessStudy, page: Page) -> str:
    """Robustness to the true plant's parameters: the table and who fails the rule."""
    def tracks(r: RobustnessRow) -> str:
        e = r.final_error_pct
        return "–" if math.isnan(e) else ("yes" if e < TRACK_PCT else "**no**")

    rows = [[r.parameter, format_number(r.value, ".4g"), r.controller, r.status,
             *(format_number(x, ".3g") for x in (
                 r.startup_overshoot_pct, r.startup_settling_s, r.torque_peak_deviation_rad_s,
                 r.final_error_pct)),
             tracks(r), format_number(100 * r.saturated_fraction, ".3g")]
            for r in product.rows]
    failing = sorted({f"{r.parameter} = {format_number(r.value, '.4g')} ({r.controller})"
                      for r in product.rows if r.final_error_pct >= TRACK_PCT})
    nominal = product.nominal

    def spread(name: str) -> str:
        """How far the sweep moves a parameter, as +-% of its nominal value."""
        return f"+-{100 * (max(ROBUSTNESS_SWEEP[name]) / nominal[name] - 1):.2g} %"
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "The paper gives no supply pressure, oil density or voltage limit; docs/model.md assumes "
        f"{nominal['supply_pressure_pa'] / 1e6:g} MPa, {nominal['oil_density_kg_m3']:g} kg/m^3 "
        f"and {nominal['max_voltage_v']:g} V. Of Table 1's values a real drive knows the effective "
        "bulk modulus (entrained air), the valve gain and the load inertia least well; they "
        f"are swept by {spread('bulk_modulus_pa')}, {spread('valve_gain_m2_v')} and "
        f"{spread('inertia_kg_m2')}. The *true* plant takes the other value while "
        "every controller keeps the nominal values in its law (`torque-step`; the DSC's "
        "valve-area reconstruction then runs on the wrong valve gain too).",
        "",
        markdown_table(["parameter", "true value", "controller", "status",
                        "start-up overshoot (%)", "settling (s)", "torque-step peak (rad/s)",
                        "final error (%)", f"tracks (< {TRACK_PCT:g} %)", "saturated (%)"], rows),
        "",
        (f"Outside the {TRACK_PCT:g} % tracking rule of the claims: " + ", ".join(failing) + ". "
         if failing else f"Every row keeps the {TRACK_PCT:g} % tracking rule of the claims. ")
        + "\"status ok\" only means the run stayed finite and plausible.",
        "",
    ])


STUDY = Study(name="robustness", title="Robustness: assumed parameters and controller rate",
              product=RobustnessStudy, runs=runs, compute=compute, section=section)
