"""The paper's ungated adaptive law over the adaptation gain gamma (``gamma_sweep.json``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ...analysis.metrics import compute_metrics
from ...controllers import AdaptationGains, AdaptiveDsc
from ...estimation.noise import SETTLE_BAND
from ...model.scenarios import Scenario
from ...tables import format_number, markdown_table
from .adaptation import long_case
from .base import TORQUE_STEP_S, TRACK_PCT, Page, Runs, Study, StudyRun, config, time_to_stay_within

__all__ = ["GAMMA_SWEEP", "STUDY", "GammaSweepRow", "GammaSweepStudy"]

GAMMA_SWEEP = (0.3, 0.03, 0.01, 0.003)
"""Adaptation gains for the paper's ungated law (40): the default 0.3 and docs/model.md's
prototype 0.03, then slower."""


@dataclass(frozen=True)
class GammaSweepRow:
    """The paper's ungated law at one adaptation gain."""

    run: str
    gamma: float
    startup_overshoot_pct: float
    final_error_pct: float
    torque_hat_min_nm: float
    torque_hat_at_step_nm: float
    time_to_5pct_s: float | None
    learning_time_constant_s: float
    peak_deviation_rad_s: float


@dataclass(frozen=True, kw_only=True)
class GammaSweepStudy:
    """The gamma-sweep product (``reports/data/gamma_sweep.json``): its rows, by falling
    gamma, and the start-up overshoot (%) a gamma must stay below to pass."""

    CASE: ClassVar[Scenario] = long_case(noisy=False)
    """The adaptive law's clean long case (`adaptation.long_case`)."""
    STEP_S: ClassVar[float] = TORQUE_STEP_S
    """The torque step of that case."""
    OVERSHOOT_LIMIT_PCT: ClassVar[float] = 10.0

    rows: tuple[GammaSweepRow, ...] = ()
    overshoot_limit_pct: float = OVERSHOOT_LIMIT_PCT

    def passes(self, r: GammaSweepRow) -> bool:
        """Whether a gamma passes: final error under `TRACK_PCT`, overshoot under the limit."""
        return r.final_error_pct < TRACK_PCT and r.startup_overshoot_pct < self.overshoot_limit_pct


def runs() -> list[StudyRun]:
    """The paper's ungated law (40) on `GammaSweepStudy.CASE` at each `GAMMA_SWEEP`."""
    sc = GammaSweepStudy.CASE
    return [StudyRun(f"studies/gamma-sweep/gamma={g:g}.mcap",
                     config(sc, AdaptiveDsc(adaptive=AdaptationGains(gamma=g,
                                                                     gate_rad_s=math.inf))))
            for g in GAMMA_SWEEP]


def compute(runs: Runs, done: Mapping[str, Any]) -> GammaSweepStudy:
    """The ungated law over `GAMMA_SWEEP`: overshoot, final error, learning time.

    ``learning_time_constant_s`` is the closed form J^2 k1/(gamma phi_1): inside the
    boundary layer x1 = phi_1 (T_L - That)/(J k1) and dThat/dt = gamma x1/J.
    """
    step = GammaSweepStudy.STEP_S
    rows = []
    for rel in sorted(runs, key=lambda rel: -runs[rel].controller.adaptive.gamma):
        run = runs[rel]
        m = compute_metrics(run)
        g, d = run.controller.adaptive, run.controller.dsc
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        before = t < step
        rows.append(GammaSweepRow(
            run=rel,
            gamma=g.gamma,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            final_error_pct=m.final_error_pct,
            torque_hat_min_nm=float(np.min(th)),
            torque_hat_at_step_nm=float(th[before][-1]),
            time_to_5pct_s=time_to_stay_within(t, th, tq, step),
            learning_time_constant_s=(run.config.params.inertia_kg_m2 ** 2 * d.k1_rad_s2
                                      / (g.gamma * d.phi_1_rad_s)),
            peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
        ))
    return GammaSweepStudy(rows=tuple(rows))


def section(product: GammaSweepStudy, page: Page) -> str | None:
    """The paper's ungated law over gamma (under the adaptive law's section): table and
    trade-off, from the data."""
    if not product.rows:
        return None
    lim = product.overshoot_limit_pct
    rows = [[*(format_number(x, ".3g") for x in (
                r.gamma, r.startup_overshoot_pct, r.final_error_pct, r.torque_hat_min_nm,
                r.torque_hat_at_step_nm, r.learning_time_constant_s, r.time_to_5pct_s)),
             "yes" if product.passes(r) else "**no**"]
            for r in product.rows]
    return "\n".join([
        f"**{STUDY.title}** (clean, {product.CASE.duration_s:g} s, no gate, no projection). The "
        "learning time constant is J^2 k1/(gamma phi_1): inside the boundary layer "
        "x1 = phi_1 (T_L - That)/(J k1), and the law integrates gamma x1/J.",
        "",
        markdown_table(["gamma", "start-up overshoot (%)", "final error (%)", "min estimate (N m)",
                        "estimate at the step (N m)", "learning time constant (s)",
                        f"time to {100 * SETTLE_BAND:g} % after the step (s)",
                        f"passes (final < {TRACK_PCT:g} %, overshoot < {lim:g} %)"], rows),
        "",
        "The trade-off: a large gamma learns the torque in a fraction of a second but "
        "adapts on the start-up error too, winds the estimate up and leaves the loop "
        "oscillating; a small gamma keeps the start-up clean but takes seconds to learn a "
        "torque change (and passes partly by luck: the start-up wind-up had already moved "
        "the estimate towards the new torque before the step). The gate gets both.",
        "",
    ])


STUDY = Study(name="gamma_sweep", title="The paper's ungated law over gamma",
              product=GammaSweepStudy, runs=runs, compute=compute, section=section)
