"""Data products of the torque-estimation part of the report: noise study, kf-dsc check, figures.

Like `ehvs_analysis.report.studies`, each study comes in two halves so that the report can
be rebuilt from ``runs/`` alone: ``*_runs()`` lists the configurations to simulate
(as `StudyRun`, relative path under ``runs/`` and `RunConfig`), and the analysis
function takes the runs *read back from their files* (or their paths) and returns
a deterministic JSON-ready dict, rounded to a resolution (1e-6 N m, 1e-6 s) and
then to 4 significant digits (NEES to 1e-3 and 3), so round-off never shows.

* Noise study (`noise_study`): the torque-step case with ``adaptive-dsc`` at
  `NOISE_LEVELS`, from noiseless to realistic; per level the KF, the EKF and the
  adaptive law, scored by `ehvs_analysis.estimation.compare.compare_estimates`.
* KF-DSC check (`kf_dsc_study`): ``kf-dsc`` against ``adaptive-dsc`` on the three
  paper cases, noiseless and with realistic noise: tracking metrics and the quality
  of each in-loop torque estimate.

Figures (`plot_noise_study`, `plot_estimates`) are drawn with matplotlib's Agg
canvas (no global backend switch) and saved without time or software stamps, so
the same data give the same PNG bytes.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.metrics import compute_metrics
from ..controllers import (
    AdaptiveDsc,
    Dsc,
    KfDsc,
    Pid,
)
from ..estimation.compare import EstimationComparison, compare_estimates
from ..estimation.estimate import controller_estimate, estimate_torque
from ..estimation.files import TorqueEstimate
from ..io.json_safe import from_json
from ..model.params import PlantParams
from ..model.scenarios import SCENARIOS, Scenario
from ..palette import ESTIMATOR_COLORS
from ..run import Run, RunConfig, SimSettings
from .figures import new_figure, save_png
from .studies import StudyRun

__all__ = [
    "KF_DSC_NOISE",
    "NOISE_LEVELS",
    "EstimatorScores",
    "InLoopEstimateScores",
    "KfDscCase",
    "KfDscRun",
    "NeesScores",
    "NoiseLevel",
    "NoiseStudy",
    "SegmentScores",
    "TrackingScores",
    "comparison_dict",
    "kf_dsc_runs",
    "kf_dsc_study",
    "noise_study",
    "noise_study_runs",
    "noise_study_scenarios",
    "plot_estimates",
    "plot_noise_study",
    "read_comparison",
    "read_kf_dsc",
]

NOISE_LEVELS: tuple[tuple[float, float], ...] = (
    (0.0, 0.0), (0.01, 5e3), (0.05, 2e4), (0.1, 5e4),
)
"""(omega sigma [rad/s], p_L sigma [Pa]) of the noise study, noiseless to realistic."""

KF_DSC_NOISE = (0.1, 5e4)
"""Realistic noise of the kf-dsc check (the top of the noise study's range)."""

NOISE_SEED = 1
"""Seed of the measurement noise of every study run."""

STUDY_FILTERS = ("kf", "ekf")
"""Offline estimators of the noise study (the UKF matches the EKF at equal rate)."""

_LABELS = {"kf": "KF (reduced, p as input)", "ekf": "EKF (full servo model)",
           "ukf": "UKF (full servo model)", "adaptive-law": "adaptive law (40)",
           "kf-dsc-loop": "kf-dsc in-loop KF"}


@dataclass(frozen=True, kw_only=True)
class SegmentScores:
    """One estimator on one segment, as the report keeps it (N m, s; None: not defined,
    e.g. never within the 5 % band)."""

    torque_nm: float | None
    rmse_nm: float | None
    bias_nm: float | None
    peak_error_nm: float | None
    settle_time_s: float | None
    steady_std_nm: float | None


@dataclass(frozen=True, kw_only=True)
class NeesScores:
    """A window's time-mean NEES, its 95 % band, the share of samples below the
    single-sample 95 % bound, and the verdict."""

    mean: float | None
    lower_95: float | None
    upper_95: float | None
    dof: int
    fraction_below_95: float | None
    verdict: str


@dataclass(frozen=True, kw_only=True)
class EstimatorScores:
    """One estimator on one run (`comparison_dict`): its rate (Hz), its scores per segment
    keyed by the segment's start (s, as text), its NEES per window (none for the adaptive
    law) and its mean NIS."""

    rate_hz: float
    segments: dict[str, SegmentScores]
    nees: dict[str, NeesScores]
    nis_mean: float | None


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

    step_time_s: float
    band: float
    filters: tuple[str, ...]
    levels: tuple[NoiseLevel, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form, as the analyze stage writes it."""
        d = dataclasses.asdict(self)
        d["filters"], d["levels"] = list(d["filters"]), list(d["levels"])
        return d


@dataclass(frozen=True, kw_only=True)
class TrackingScores:
    """One segment's tracking in the kf-dsc check (%, s, rad/s; None: not defined)."""

    kind: str
    overshoot_pct: float | None
    settling_time_s: float | None
    peak_deviation_rad_s: float | None
    recovery_time_s: float | None
    steady_state_error_rad_s: float | None


@dataclass(frozen=True, kw_only=True)
class InLoopEstimateScores:
    """The in-loop torque estimate on one segment (N m, s; None: not defined)."""

    rmse_nm: float | None
    bias_nm: float | None
    settle_time_s: float | None
    steady_std_nm: float | None


@dataclass(frozen=True, kw_only=True)
class KfDscRun:
    """One controller on one case of the kf-dsc check: IAE (rad), TV(u) (V), tracking per
    segment and the in-loop estimate per segment (empty without one), keyed by the
    segment's start (s, as text)."""

    status: str
    iae: float | None
    u_total_variation_v: float | None
    segments: dict[str, TrackingScores]
    estimate: dict[str, InLoopEstimateScores]


@dataclass(frozen=True, kw_only=True)
class KfDscCase:
    """One case (noiseless or noisy) of the kf-dsc check: its noise, and each controller.
    The product (``reports/data/kf_dsc.json``) maps the case's name to it."""

    omega_std_rad_s: float
    pressure_std_pa: float
    controllers: dict[str, KfDscRun]


def read_comparison(data: Mapping[str, Any]) -> dict[str, EstimatorScores]:
    """`comparison_dict`'s JSON form read back, typed."""
    return {name: from_json(EstimatorScores, e) for name, e in data.items()}


def read_kf_dsc(data: Mapping[str, Any]) -> dict[str, KfDscCase]:
    """`kf_dsc_study`'s JSON form read back, typed, by case name."""
    return {name: from_json(KfDscCase, c) for name, c in data.items()}


def _noise_name(base: str, w: float, p: float) -> str:
    return f"{base}-noise-w{w:g}-p{p:g}"


def noise_study_scenarios() -> list[Scenario]:
    """The torque-step case at each of `NOISE_LEVELS` (seed `NOISE_SEED`)."""
    base = SCENARIOS["torque-step"]
    return [dataclasses.replace(base, name=_noise_name(base.name, w, p), omega_noise_std_rad_s=w,
                                pressure_noise_std_pa=p, seed=NOISE_SEED)
            for w, p in NOISE_LEVELS]


def noise_study_runs() -> list[StudyRun]:
    """``studies/estimation/SCENARIO/adaptive-dsc.mcap`` for each noise-study scenario."""
    return [StudyRun(f"studies/estimation/{sc.name}/adaptive-dsc.mcap",
                     RunConfig(scenario=sc, controller=AdaptiveDsc(), params=PlantParams(),
                               settings=SimSettings()))
            for sc in noise_study_scenarios()]


def kf_dsc_runs() -> list[StudyRun]:
    """kf-dsc, adaptive-dsc, dsc and pid on the three cases, noiseless and with `KF_DSC_NOISE`.

    The noiseless runs are the paper runs (``CASE/CONTROLLER.mcap``, as
    `ehvs_analysis.report.studies.paper_runs` writes them); the noisy ones
    ``studies/estimation/CASE-noisy/CONTROLLER.mcap``.
    """
    runs = []
    for name, sc in SCENARIOS.items():
        noisy = dataclasses.replace(sc, name=f"{name}-noisy", omega_noise_std_rad_s=KF_DSC_NOISE[0],
                                    pressure_noise_std_pa=KF_DSC_NOISE[1], seed=NOISE_SEED)
        # PI and DSC too: the same noise for every controller, so that the control effort
        # (TV(u)) and the tracking under noise compare like for like.
        for ctrl in (Pid(), Dsc(), AdaptiveDsc(), KfDsc()):
            runs.append(StudyRun(f"{name}/{ctrl.name}.mcap", RunConfig(scenario=sc, controller=ctrl)))
            runs.append(StudyRun(f"studies/estimation/{noisy.name}/{ctrl.name}.mcap",
                                 RunConfig(scenario=noisy, controller=ctrl)))
    return runs


def _as_runs(runs: Iterable[Run | str | os.PathLike[str]] | Mapping[Any, Run]) -> list[Run]:
    if isinstance(runs, Mapping):
        runs = list(runs.values())
    out = []
    for r in runs:
        if isinstance(r, Run):
            out.append(r)
        else:
            from ..io.runfile import load_run

            out.append(load_run(r))
    return out


def _quantized(x: float, decimals: int, sig: int = 4) -> float | None:
    """``x`` rounded to ``decimals`` places, then to ``sig`` significant digits.

    The absolute rounding drops what only round-off makes (a bias of 1e-13 N m on a
    noiseless run is 0.0 on every machine); the relative one keeps the text short.
    """
    if x is None or not math.isfinite(x):
        return None
    y = round(float(x), decimals)
    return 0.0 if y == 0.0 else float(f"{y:.{sig}g}")


def comparison_dict(cmp: EstimationComparison) -> dict[str, Any]:
    """Per estimator: rate, per-segment scores keyed by segment start, NEES means.

    Torques to 1e-6 N m, times to 1e-6 s (the run's grid is 1e-4 s), NEES and NIS
    to 1e-3 and 3 significant digits; the NEES mean's 95 % band to 1e-2 (it rests on an
    estimated effective sample size, whose FFT autocorrelation differs in the last bits
    between CPUs).
    """
    return {name: dataclasses.asdict(e) for name, e in _comparison_scores(cmp).items()}


def _comparison_scores(cmp: EstimationComparison) -> dict[str, EstimatorScores]:
    out = {}
    for e in cmp.estimators:
        segs = {f"{s.start_s:g}": SegmentScores(
            torque_nm=_quantized(s.torque_nm, 6), rmse_nm=_quantized(s.rmse_nm, 6),
            bias_nm=_quantized(s.bias_nm, 6), peak_error_nm=_quantized(s.peak_error_nm, 6),
            settle_time_s=_quantized(s.settle_time_s, 6),
            steady_std_nm=_quantized(s.steady_std_nm, 6),
        ) for s in e.segments}
        nees = {k: NeesScores(mean=_quantized(v.mean, 3, 3), lower_95=_quantized(v.lower_95, 2, 2),
                              upper_95=_quantized(v.upper_95, 2, 2), dof=v.dof,
                              fraction_below_95=_quantized(v.fraction_below_95, 3, 3),
                              verdict=v.verdict)
                for k, v in e.nees.items()}
        out[e.estimator] = EstimatorScores(rate_hz=e.rate_hz, segments=segs, nees=nees,
                                           nis_mean=_quantized(e.nis_mean, 3, 3))
    return out


def noise_study(
    runs: Iterable[Run | str | os.PathLike[str]] | Mapping[Any, Run],
    *,
    filters: Sequence[str] = STUDY_FILTERS,
) -> dict[str, Any]:
    """Torque estimation against measurement noise, from the noise-study runs.

    Parameters
    ----------
    runs : iterable of Run or run-file paths, or mapping to Run
        The runs of `noise_study_runs` (read back from their files), any order.
    filters : sequence of str
        Offline estimators to run on each (default KF and EKF, default settings).

    Returns
    -------
    dict
        ``levels``: one entry per run, sorted by noise, with ``omega_std_rad_s``,
        ``pressure_std_pa``, ``run`` (its name) and ``estimators``: for each filter and
        the adaptive law, ``rate_hz``, ``segments`` (keyed by segment start, "0" and "1":
        ``rmse_nm``, ``bias_nm``, ``peak_error_nm``, ``settle_time_s`` (5 % band),
        ``steady_std_nm``), ``nees`` (torque and state, all/steady: mean, 95 %
        interval, verdict) and ``nis_mean``. ``step_time_s``, ``band``, ``filters``.
        Floats rounded to a resolution, then 4 significant digits (see
        `comparison_dict`), NaN as None: the same runs give the same dict.
    """
    levels = []
    step_t = math.nan
    for run in _as_runs(runs):
        sc = run.config.scenario
        if len(sc.torque_steps) > 1:
            step_t = float(sc.torque_steps[1][0])
        est = {f: estimate_torque(run, f) for f in filters}
        cmp = compare_estimates(run, est)
        levels.append(NoiseLevel(
            omega_std_rad_s=sc.omega_noise_std_rad_s,
            pressure_std_pa=sc.pressure_noise_std_pa,
            run=run.name,
            estimators=_comparison_scores(cmp),
        ))
    levels.sort(key=lambda lv: (lv.omega_std_rad_s, lv.pressure_std_pa))
    return NoiseStudy(step_time_s=step_t, band=0.05, filters=tuple(filters),
                      levels=tuple(levels)).to_dict()


def kf_dsc_study(runs: Iterable[Run | str | os.PathLike[str]] | Mapping[Any, Run]) -> dict[str, Any]:
    """kf-dsc against adaptive-dsc: tracking and in-loop torque estimates, per run.

    Parameters
    ----------
    runs : iterable of Run or run-file paths, or mapping to Run
        The runs of `kf_dsc_runs` (read back from their files).

    Returns
    -------
    dict
        Keyed by scenario name, then controller: ``iae``, ``u_total_variation_v``,
        per-segment tracking (``overshoot_pct``, ``settling_time_s``,
        ``peak_deviation_rad_s``, ``recovery_time_s``, ``steady_state_error_rad_s``) and
        the in-loop estimate's per-segment scores (``estimate``), plus the noise levels.
        Rounded like `noise_study`.
    """
    noise: dict[str, tuple[float, float]] = {}
    by_case: dict[str, dict[str, KfDscRun]] = {}
    for run in _as_runs(runs):
        sc = run.config.scenario
        m = compute_metrics(run)
        own = controller_estimate(run)
        est = {}
        if own is not None:
            rep = compare_estimates(run, {}, include_controller=True).report(own.estimator)
            est = {f"{s.start_s:g}": InLoopEstimateScores(
                rmse_nm=_quantized(s.rmse_nm, 6), bias_nm=_quantized(s.bias_nm, 6),
                settle_time_s=_quantized(s.settle_time_s, 6),
                steady_std_nm=_quantized(s.steady_std_nm, 6),
            ) for s in rep.segments}
        noise.setdefault(sc.name, (sc.omega_noise_std_rad_s, sc.pressure_noise_std_pa))
        by_case.setdefault(sc.name, {})[run.config.controller.name] = KfDscRun(
            status=run.status,
            iae=_quantized(m.iae, 6),
            u_total_variation_v=_quantized(m.u_total_variation_v, 3),
            segments={f"{s.start_s:g}": TrackingScores(
                kind=s.kind, overshoot_pct=_quantized(s.overshoot_pct, 4),
                settling_time_s=_quantized(s.settling_time_s, 6),
                peak_deviation_rad_s=_quantized(s.peak_deviation_rad_s, 6),
                recovery_time_s=_quantized(s.recovery_time_s, 6),
                steady_state_error_rad_s=_quantized(s.steady_state_error_rad_s, 6),
            ) for s in m.segments},
            estimate=est,
        )
    return {name: dataclasses.asdict(KfDscCase(omega_std_rad_s=noise[name][0],
                                               pressure_std_pa=noise[name][1],
                                               controllers=by_case[name]))
            for name in sorted(by_case)}


# ---------------------------------------------------------------------------
# Figures


def plot_noise_study(data: NoiseStudy | Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """Figure of `noise_study`'s result (typed, or its JSON form): four panels against the
    noise level.

    RMSE over the step segment, settle time into the 5 % band after the step,
    steady-state standard deviation, and the steady-window torque NEES (filters
    only; the adaptive law has no covariance) with the honest value 1.

    Returns
    -------
    Path
        ``path`` (PNG, written atomically, no time stamp).
    """
    study = data if isinstance(data, NoiseStudy) else from_json(NoiseStudy, data)
    levels = study.levels
    step = f"{study.step_time_s:g}"
    x = np.arange(len(levels))
    labels = [f"σω={lv.omega_std_rad_s:g}\nσp={lv.pressure_std_pa / 1e3:g} kPa"
              for lv in levels]
    names = list(levels[0].estimators) if levels else []
    fig, ax = new_figure(2, 2, figsize=(10.0, 6.5), layout="constrained", squeeze=False)
    panels = (
        (ax[0, 0], lambda s: s.rmse_nm, f"RMSE after the step at {step} s (N m)", False),
        (ax[0, 1], lambda s: s.settle_time_s, "time to stay within 5 % after the step (s)",
         True),
        (ax[1, 0], lambda s: s.steady_std_nm,
         "steady-state std of the estimate (N m; 0: noiseless)", True),
    )
    for a, field, title, logy in panels:
        for name in names:
            y = [_score(lv, name, lambda e: e.segments.get(step), field) for lv in levels]
            a.plot(x, y, "o-", color=ESTIMATOR_COLORS.get(name), label=_LABELS.get(name, name))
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
                       label=f"{_LABELS.get(name, name)}, {what}")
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
    return save_png(fig, path)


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


def plot_estimates(run: Run, estimates: Mapping[str, TorqueEstimate],
                   path: str | os.PathLike[str], *, zoom_s: float = 0.3) -> Path:
    """True torque against the Kalman estimates (with ±2σ bands) and the in-loop estimate.

    Top: the whole run. Bottom: from just before the last torque change to
    ``zoom_s`` after it, with the 5 % band of the true torque.

    Parameters
    ----------
    run : Run
        The run (true torque; in-loop estimate for adaptive-dsc / kf-dsc).
    estimates : mapping of name to TorqueEstimate
        Offline estimates (``estimate_torque``) to draw.
    path : path-like
        PNG to write.
    zoom_s : float
        Length of the zoom window after the change (s).
    """
    t, tq = run["t_s"], run["torque_nm"]
    items = dict(estimates)
    own = controller_estimate(run)
    if own is not None:
        items[own.estimator] = own
    steps = run.config.scenario.torque_steps
    tc = float(steps[-1][0]) if len(steps) > 1 else float(t[0])
    fig, ax = new_figure(2, 1, figsize=(9.0, 6.5), layout="constrained", squeeze=False)
    for a, (lo, hi) in zip(ax[:, 0], ((float(t[0]), float(t[-1])),
                                      (tc - 0.05 * zoom_s, tc + zoom_s)), strict=True):
        sel = (t >= lo) & (t <= hi)
        if a is ax[1, 0]:
            a.fill_between(t[sel], tq[sel] * 0.95, tq[sel] * 1.05, color="0.85", lw=0,
                           label="±5 % of the true torque")
        a.plot(t[sel], tq[sel], color="k", lw=1.2, label="true torque")
        for name, est in items.items():
            te = est["t_s"]
            s = (te >= lo) & (te <= hi)
            color = ESTIMATOR_COLORS.get(name)
            a.plot(te[s], est["torque_hat_nm"][s], color=color, lw=0.8,
                   label=_LABELS.get(name, name))
            std = est["torque_std_nm"][s]
            if np.all(np.isfinite(std)):
                a.fill_between(te[s], est["torque_hat_nm"][s] - 2 * std,
                               est["torque_hat_nm"][s] + 2 * std, color=color, alpha=0.2, lw=0)
        a.set_xlim(lo, hi)
        a.set_ylabel("torque (N m)")
        a.grid(True, alpha=0.3)
    span = max(float(np.ptp(tq)), 0.1 * float(np.max(np.abs(tq))), 1e-3)
    for a in ax[:, 0]:
        a.set_ylim(float(np.min(tq)) - 0.3 * span, float(np.max(tq)) + 0.3 * span)
    ax[1, 0].set_xlabel("t (s)")
    ax[0, 0].legend(fontsize=8, loc="best")
    # The grey band is drawn in the zoom only: its legend entry goes there, not above.
    handles, labels = ax[1, 0].get_legend_handles_labels()
    ax[1, 0].legend(handles[:1], labels[:1], fontsize=8, loc="best")
    sc = run.config.scenario
    ax[0, 0].set_title(f"{run.name}: σω = {sc.omega_noise_std_rad_s:g} rad/s, "
                       f"σp = {sc.pressure_noise_std_pa / 1e3:g} kPa (coloured bands: each "
                       "estimate's ±2σ)", fontsize=10)
    return save_png(fig, path)
