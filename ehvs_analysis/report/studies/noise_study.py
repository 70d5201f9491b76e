"""Torque estimation against measurement noise, noiseless to realistic (``noise_study.json``;
its section continues the estimation section)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...estimation.noise import SETTLE_BAND
from ...palette import ESTIMATOR_COLORS
from ...run import Run
from ...tables import format_number, markdown_table
from ..figures import new_figure
from .base import Page, Runs, Study, StudyRun
from .estimation import LABELS, NO_SCORES, STEP_SEGMENT, EstimatorScores, noisy_run, scores

__all__ = ["NOISE_LEVELS", "STUDY", "NoiseLevel", "NoiseStudy", "noise_study", "plot_noise_study",
           "runs"]

NOISE_LEVELS: tuple[tuple[float, float], ...] = (
    (0.0, 0.0), (0.01, 5e3), (0.05, 2e4), (0.1, 5e4),
)
"""(omega sigma [rad/s], p_L sigma [Pa]) of the noise study, noiseless to realistic."""

STUDY_FILTERS = ("kf", "ekf")
"""Offline estimators of the noise study (the UKF matches the EKF at equal rate)."""


@dataclass(frozen=True, kw_only=True)
class NoiseLevel:
    """The noise study at one noise level: every estimator on that run."""

    omega_std_rad_s: float
    pressure_std_pa: float
    run: str
    estimators: dict[str, EstimatorScores]


@dataclass(frozen=True, kw_only=True)
class NoiseStudy:
    """The noise-study product (``reports/data/noise_study.json``): levels sorted by noise,
    the torque step's time (s), the settle band (fraction) and the offline filters run."""

    BAND: ClassVar[float] = SETTLE_BAND

    step_time_s: float
    band: float = BAND
    filters: tuple[str, ...]
    levels: tuple[NoiseLevel, ...]


def runs() -> list[StudyRun]:
    """``studies/estimation/SCENARIO/adaptive-dsc.mcap`` at each of `NOISE_LEVELS`."""
    return [noisy_run(w, p) for w, p in NOISE_LEVELS]


def noise_study(runs: Iterable[Run], *, filters: Sequence[str] = STUDY_FILTERS) -> NoiseStudy:
    """Torque estimation against measurement noise: ``filters`` (offline, default settings)
    and the adaptive law on each run, levels sorted by noise (any order in)."""
    from ...estimation.compare import compare_estimates
    from ...estimation.estimate import estimate_torque

    levels = []
    step_t = math.nan
    for run in runs:
        sc = run.config.scenario
        if len(sc.torque_steps) > 1:
            step_t = float(sc.torque_steps[1][0])
        est = {f: estimate_torque(run, f) for f in filters}
        levels.append(NoiseLevel(
            omega_std_rad_s=sc.omega_noise_std_rad_s,
            pressure_std_pa=sc.pressure_noise_std_pa,
            run=run.name,
            estimators=scores(compare_estimates(run, est)),
        ))
    levels.sort(key=lambda lv: (lv.omega_std_rad_s, lv.pressure_std_pa))
    return NoiseStudy(step_time_s=step_t, filters=tuple(filters), levels=tuple(levels))


def compute(runs: Runs, done: Mapping[str, Any]) -> NoiseStudy:
    """The noise study on its runs (`noise_study`)."""
    return noise_study(runs.values())


def plot_noise_study(study: NoiseStudy) -> Figure:
    """Figure of the noise study: four panels against the noise level.

    RMSE over the step segment, settle time into the 5 % band after the step,
    steady-state standard deviation, and the steady-window torque NEES (filters
    only; the adaptive law has no covariance) with the honest value 1.
    """
    levels = study.levels
    step = f"{study.step_time_s:g}"
    x = np.arange(len(levels))
    labels = [f"σω={lv.omega_std_rad_s:g}\nσp={lv.pressure_std_pa / 1e3:g} kPa"
              for lv in levels]
    names = list(levels[0].estimators) if levels else []
    fig, ax = new_figure(2, 2, figsize=(10.0, 6.5), layout="constrained", squeeze=False)
    panels = (
        (ax[0, 0], lambda s: s.rmse_nm, f"RMSE after the step at {step} s (N m)", False),
        (ax[0, 1], lambda s: s.settle_time_s, f"time to stay within {100 * NoiseStudy.BAND:g} % after the step (s)",
         True),
        (ax[1, 0], lambda s: s.steady_std_nm,
         "steady-state std of the estimate (N m; 0: noiseless)", True),
    )
    for a, field, title, logy in panels:
        for name in names:
            y = [_score(lv, name, lambda e: e.segments.get(step), field) for lv in levels]
            a.plot(x, y, "o-", color=ESTIMATOR_COLORS.get(name), label=LABELS.get(name, name))
        a.set_title(title, fontsize=10)
        if logy:
            a.set_yscale("symlog", linthresh=1e-4)
        else:
            a.set_ylim(0.0, None)
    a = ax[1, 1]
    for name in names:
        for window, style in (("torque_steady", "o-"), ("torque", "s:")):
            y = np.array([_score(lv, name, lambda e, w=window: e.nees.get(w), lambda n: n.mean)
                          for lv in levels], dtype=float)
            y[~(y > 0.0)] = np.nan  # noiseless runs: R is the resolution floor, NEES ~ 0
            if np.any(np.isfinite(y)):
                what = "steady" if window.endswith("steady") else "whole run"
                a.plot(x, y, style, color=ESTIMATOR_COLORS.get(name),
                       label=f"{LABELS.get(name, name)}, {what}")
    a.axhline(1.0, color="k", lw=0.8, ls="--", label="honest (1 dof)")
    a.set_yscale("log")
    a.set_title("torque NEES mean (steady window: noiseless ~0, not drawn)", fontsize=10)
    for a in ax.ravel():
        a.set_xticks(x, labels, fontsize=8)
        a.grid(True, alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    ax[1, 1].legend(fontsize=8)
    fig.suptitle("torque-step, adaptive-dsc: torque estimates against measurement noise",
                 fontsize=11)
    return fig


def _score(level: NoiseLevel, name: str, entry: Callable[[EstimatorScores], Any],
           field: Callable[[Any], float | None]) -> float | None:
    """``field`` of estimator ``name``'s ``entry`` (a segment's scores, a window's NEES) at
    one level: None where the estimator or the entry is absent, NaN where the value is."""
    e = level.estimators.get(name)
    got = None if e is None else entry(e)
    if got is None:
        return None
    v = field(got)
    return float("nan") if v is None else float(v)



def section(product: NoiseStudy, page: Page) -> str:
    """The noise study (under the estimation section): its figure and table."""
    fig = page.figure(plot_noise_study(product), "noise-study.png")
    rows = []
    for lv in product.levels:
        for name, e in lv.estimators.items():
            s = e.segments.get(STEP_SEGMENT, NO_SCORES)
            rows.append([format_number(lv.omega_std_rad_s, ".3g"),
                         format_number(lv.pressure_std_pa, ".3g"), name,
                         *(format_number(x, ".3g") for x in (
                             s.rmse_nm, s.settle_time_s, s.steady_std_nm))])
    return "\n".join([
        f"### {STUDY.title}",
        "",
        f"![noise study]({fig})",
        "",
        markdown_table(["omega sigma (rad/s)", "p_L sigma (Pa)", "estimator", "RMSE (N m)",
                        f"within {100 * product.band:g} % after (s)", "steady std (N m)"], rows),
        "",
    ])


STUDY = Study(name="noise_study", title="Noise study", product=NoiseStudy, runs=runs,
              compute=compute, section=section)
