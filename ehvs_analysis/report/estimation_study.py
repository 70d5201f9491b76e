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
from collections.abc import Iterable, Mapping, Sequence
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
from ..model.params import PlantParams
from ..model.scenarios import SCENARIOS, Scenario
from ..palette import ESTIMATOR_COLORS
from ..run import Run, RunConfig, SimSettings
from .figures import new_figure, save_png
from .studies import StudyRun

__all__ = [
    "KF_DSC_NOISE",
    "NOISE_LEVELS",
    "kf_dsc_runs",
    "kf_dsc_study",
    "noise_study",
    "noise_study_runs",
    "noise_study_scenarios",
    "plot_estimates",
    "plot_noise_study",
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
    out: dict[str, Any] = {}
    for e in cmp.estimators:
        segs = {}
        for s in e.segments:
            segs[f"{s.start_s:g}"] = {
                "torque_nm": _quantized(s.torque_nm, 6), "rmse_nm": _quantized(s.rmse_nm, 6),
                "bias_nm": _quantized(s.bias_nm, 6),
                "peak_error_nm": _quantized(s.peak_error_nm, 6),
                "settle_time_s": _quantized(s.settle_time_s, 6),
                "steady_std_nm": _quantized(s.steady_std_nm, 6),
            }
        nees = {k: {"mean": _quantized(v.mean, 3, 3), "lower_95": _quantized(v.lower_95, 2, 2),
                    "upper_95": _quantized(v.upper_95, 2, 2), "dof": v.dof,
                    "fraction_below_95": _quantized(v.fraction_below_95, 3, 3),
                    "verdict": v.verdict}
                for k, v in e.nees.items()}
        out[e.estimator] = {"rate_hz": e.rate_hz, "segments": segs,
                            "nees": nees, "nis_mean": _quantized(e.nis_mean, 3, 3)}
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
        levels.append({
            "omega_std_rad_s": sc.omega_noise_std_rad_s,
            "pressure_std_pa": sc.pressure_noise_std_pa,
            "run": run.name,
            "estimators": comparison_dict(cmp),
        })
    levels.sort(key=lambda d: (d["omega_std_rad_s"], d["pressure_std_pa"]))
    return {"step_time_s": step_t, "band": 0.05, "filters": list(filters), "levels": levels}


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
    out: dict[str, Any] = {}
    for run in _as_runs(runs):
        sc = run.config.scenario
        m = compute_metrics(run)
        own = controller_estimate(run)
        est = {}
        if own is not None:
            rep = compare_estimates(run, {}, include_controller=True).report(own.estimator)
            est = {f"{s.start_s:g}": {"rmse_nm": _quantized(s.rmse_nm, 6),
                                      "bias_nm": _quantized(s.bias_nm, 6),
                                      "settle_time_s": _quantized(s.settle_time_s, 6),
                                      "steady_std_nm": _quantized(s.steady_std_nm, 6)}
                   for s in rep.segments}
        entry = out.setdefault(sc.name, {"omega_std_rad_s": sc.omega_noise_std_rad_s,
                                         "pressure_std_pa": sc.pressure_noise_std_pa,
                                         "controllers": {}})
        entry["controllers"][run.config.controller.name] = {
            "status": run.status,
            "iae": _quantized(m.iae, 6),
            "u_total_variation_v": _quantized(m.u_total_variation_v, 3),
            "segments": {f"{s.start_s:g}": {
                "kind": s.kind, "overshoot_pct": _quantized(s.overshoot_pct, 4),
                "settling_time_s": _quantized(s.settling_time_s, 6),
                "peak_deviation_rad_s": _quantized(s.peak_deviation_rad_s, 6),
                "recovery_time_s": _quantized(s.recovery_time_s, 6),
                "steady_state_error_rad_s": _quantized(s.steady_state_error_rad_s, 6),
            } for s in m.segments},
            "estimate": est,
        }
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------------
# Figures


def plot_noise_study(data: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """Figure of `noise_study`'s result: four panels against the noise level.

    RMSE over the step segment, settle time into the 5 % band after the step,
    steady-state standard deviation, and the steady-window torque NEES (filters
    only; the adaptive law has no covariance) with the honest value 1.

    Returns
    -------
    Path
        ``path`` (PNG, written atomically, no time stamp).
    """
    levels = data["levels"]
    step = f"{data['step_time_s']:g}"
    x = np.arange(len(levels))
    labels = [f"σω={lv['omega_std_rad_s']:g}\nσp={lv['pressure_std_pa'] / 1e3:g} kPa"
              for lv in levels]
    names = list(levels[0]["estimators"]) if levels else []
    fig, ax = new_figure(2, 2, figsize=(10.0, 6.5), layout="constrained", squeeze=False)
    panels = (
        (ax[0, 0], "rmse_nm", f"RMSE after the step at {step} s (N m)", False),
        (ax[0, 1], "settle_time_s", "time to stay within 5 % after the step (s)", True),
        (ax[1, 0], "steady_std_nm", "steady-state std of the estimate (N m; 0: noiseless)",
         True),
    )
    for a, key, title, logy in panels:
        for name in names:
            y = [_get(lv, name, "segments", step, key) for lv in levels]
            a.plot(x, y, "o-", color=ESTIMATOR_COLORS.get(name), label=_LABELS.get(name, name))
        a.set_title(title, fontsize=10)
        if logy:
            a.set_yscale("symlog", linthresh=1e-4)
        else:
            a.set_ylim(0.0, None)
    a = ax[1, 1]
    for name in names:
        for window, style in (("torque_steady", "o-"), ("torque", "s:")):
            y = np.array([_get(lv, name, "nees", window, "mean") for lv in levels], dtype=float)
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


def _get(level: Mapping[str, Any], *keys: str) -> Any:
    d: Any = level["estimators"]
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return float("nan") if d is None else float(d)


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
