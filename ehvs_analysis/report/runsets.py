"""The report's run sets: every run it simulates into ``runs/`` and reads back from there."""

from __future__ import annotations

from pathlib import Path

from ..io.runfile import load_run
from ..run import Run
from .estimation_study import kf_dsc_runs, noise_study_runs
from .linear_study import linear_runs
from .studies import (
    StudyRun,
    adaptation_runs,
    chattering_runs,
    gamma_sweep_runs,
    paper_runs,
    robustness_runs,
    sample_rate_runs,
)

__all__ = ["ESTIMATED_RUNS", "REALISTIC_NOISE_RUN", "all_study_runs", "load_runs"]


def all_study_runs() -> dict[str, list[StudyRun]]:
    """Every run the report needs, by study."""
    return {
        "paper": paper_runs(),
        "chattering": chattering_runs(),
        "adaptation": adaptation_runs(),
        "gamma_sweep": gamma_sweep_runs(),
        "robustness": robustness_runs(),
        "sample_rate": sample_rate_runs(),
        "noise": noise_study_runs(),
        "kf_dsc": kf_dsc_runs(),
        "linear": linear_runs(),
    }


REALISTIC_NOISE_RUN = "studies/estimation/torque-step-noise-w0.1-p50000/adaptive-dsc.mcap"
"""The torque-step run with realistic noise (omega 0.1 rad/s, p_L 50 kPa) of the noise study."""
ESTIMATED_RUNS = ("torque-step/adaptive-dsc.mcap", REALISTIC_NOISE_RUN)
"""Runs whose offline Kalman estimates are written beside them and compared in the report."""


def load_runs(runs_dir: Path, group: list[StudyRun]) -> dict[str, Run]:
    """The group's runs read back from ``runs_dir``, by relative path."""
    return {sr.relpath: load_run(sr.path(runs_dir)) for sr in group}
