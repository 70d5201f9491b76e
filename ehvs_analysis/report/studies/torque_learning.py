"""How the in-loop torque estimates learn the torque-step case's step (``torque_learning.json``).

No section of its own: the claims read it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from .base import TORQUE_STEP_S, Runs, Study, time_to_stay_within
from .metrics import paper_runs

__all__ = ["STUDY", "TorqueLearning", "TorqueLearningStudy"]


@dataclass(frozen=True)
class TorqueLearning:
    """How an in-loop torque estimate learned the torque-step case's step (N m, s; None:
    never within the band)."""

    final_torque_hat_nm: float
    time_to_5pct_s: float | None
    time_to_1pct_s: float | None
    torque_hat_before_step_nm: float


@dataclass(frozen=True, kw_only=True)
class TorqueLearningStudy:
    """The torque-learning product (``reports/data/torque_learning.json``): by controller
    (the two with an in-loop estimate), on the torque-step case's step."""

    JSON_ROOT: ClassVar[str] = "controllers"
    CONTROLLERS: ClassVar[tuple[str, ...]] = ("adaptive-dsc", "kf-dsc")
    STEP_S: ClassVar[float] = TORQUE_STEP_S
    """The torque step; the estimate before it is read 1 ms earlier."""

    controllers: dict[str, TorqueLearning]


def compute(runs: Runs, done: Mapping[str, Any]) -> TorqueLearningStudy:
    """How the in-loop torque estimates (adaptive law, KF-DSC) learn the torque step."""
    step = TorqueLearningStudy.STEP_S
    out = {}
    for ctrl in TorqueLearningStudy.CONTROLLERS:
        run = runs[f"torque-step/{ctrl}.mcap"]
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        out[ctrl] = TorqueLearning(
            final_torque_hat_nm=float(th[-1]),
            time_to_5pct_s=time_to_stay_within(t, th, tq, step),
            time_to_1pct_s=time_to_stay_within(t, th, tq, step, 0.01),
            torque_hat_before_step_nm=float(
                th[round((step - 1e-3) / run.config.settings.sample_time_s)]),
        )
    return TorqueLearningStudy(controllers=out)


STUDY = Study(name="torque_learning", title="Torque learning", product=TorqueLearningStudy,
              runs=paper_runs, compute=compute)
