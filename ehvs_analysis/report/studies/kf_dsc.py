"""kf-dsc: DSC with an in-loop Kalman torque estimate, against the paper's controllers, noiseless
and with realistic noise (``kf_dsc.json``; its section continues the estimation section)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ...analysis.metrics import compute_metrics
from ...controllers import ALL_CONTROLLERS, CONTROLLERS, DSC_FAMILY
from ...estimation.noise import SETTLE_BAND
from ...model.scenarios import SCENARIOS
from ...run import RunConfig
from ...tables import format_number, markdown_table
from ..products import resolution
from .base import REALISTIC_NOISE, Page, Runs, Study, StudyRun
from .estimation import NOISE_SEED

__all__ = ["STUDY", "InLoopEstimateScores", "KfDscCase", "KfDscRun", "KfDscStudy",
           "TrackingScores"]


@dataclass(frozen=True, kw_only=True)
class TrackingScores:
    """One segment's tracking in the kf-dsc check (%, s, rad/s; None: not defined)."""

    kind: str
    overshoot_pct: float | None = field(metadata=resolution(4))
    settling_time_s: float | None = field(metadata=resolution(6))
    peak_deviation_rad_s: float | None = field(metadata=resolution(6))
    recovery_time_s: float | None = field(metadata=resolution(6))
    steady_state_error_rad_s: float | None = field(metadata=resolution(6))


@dataclass(frozen=True, kw_only=True)
class InLoopEstimateScores:
    """The in-loop torque estimate on one segment (N m, s; None: not defined)."""

    rmse_nm: float | None = field(metadata=resolution(6))
    bias_nm: float | None = field(metadata=resolution(6))
    settle_time_s: float | None = field(metadata=resolution(6))
    steady_std_nm: float | None = field(metadata=resolution(6))


_NO_ESTIMATE = InLoopEstimateScores(rmse_nm=None, bias_nm=None, settle_time_s=None,
                                    steady_std_nm=None)
"""The in-loop estimate's scores of a controller without one: every cell empty."""


@dataclass(frozen=True, kw_only=True)
class KfDscRun:
    """One controller on one case of the kf-dsc check: IAE (rad), TV(u) (V), tracking per
    segment and the in-loop estimate per segment (empty without one), keyed by the
    segment's start (s, as text)."""

    status: str
    iae: float | None = field(metadata=resolution(6))
    u_total_variation_v: float | None = field(metadata=resolution(3))
    segments: dict[str, TrackingScores]
    estimate: dict[str, InLoopEstimateScores]


@dataclass(frozen=True, kw_only=True)
class KfDscCase:
    """One case (noiseless or noisy) of the kf-dsc check: its noise, and each controller."""

    omega_std_rad_s: float
    pressure_std_pa: float
    controllers: dict[str, KfDscRun]


@dataclass(frozen=True, kw_only=True)
class KfDscStudy:
    """The kf-dsc product (``reports/data/kf_dsc.json``): each case by its name."""

    JSON_ROOT: ClassVar[str] = "cases"
    NOISE: ClassVar[tuple[float, float]] = (REALISTIC_NOISE["omega_noise_std_rad_s"],
                                            REALISTIC_NOISE["pressure_noise_std_pa"])
    """Realistic noise of the noisy cases (the top of the noise study's range)."""

    cases: dict[str, KfDscCase]


def runs() -> list[StudyRun]:
    """kf-dsc, adaptive-dsc, dsc and pid on the three cases, noiseless and with
    `KfDscStudy.NOISE`.

    The noiseless runs are the paper runs (``CASE/CONTROLLER.mcap``); the noisy ones
    ``studies/estimation/CASE-noisy/CONTROLLER.mcap``.
    """
    w, p = KfDscStudy.NOISE
    out = []
    for name, sc in SCENARIOS.items():
        noisy = dataclasses.replace(sc, name=f"{name}-noisy", omega_noise_std_rad_s=w,
                                    pressure_noise_std_pa=p, seed=NOISE_SEED)
        # PI and DSC too: the same noise for every controller, so that the control effort
        # (TV(u)) and the tracking under noise compare like for like.
        for c in ALL_CONTROLLERS:
            ctrl = CONTROLLERS[c]()
            out.append(StudyRun(f"{name}/{ctrl.name}.mcap", RunConfig(scenario=sc, controller=ctrl)))
            out.append(StudyRun(f"studies/estimation/{noisy.name}/{ctrl.name}.mcap",
                                RunConfig(scenario=noisy, controller=ctrl)))
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> KfDscStudy:
    """kf-dsc against adaptive-dsc: tracking and in-loop torque estimates, per run."""
    from ...estimation.compare import compare_estimates
    from ...estimation.estimate import controller_estimate

    noise: dict[str, tuple[float, float]] = {}
    by_case: dict[str, dict[str, KfDscRun]] = {}
    for rel in runs:
        run = runs[rel]
        sc = run.config.scenario
        m = compute_metrics(run)
        own = controller_estimate(run)
        est = {}
        if own is not None:
            rep = compare_estimates(run, {}, include_controller=True).report(own.estimator)
            est = {f"{s.start_s:g}": InLoopEstimateScores(
                rmse_nm=s.rmse_nm, bias_nm=s.bias_nm, settle_time_s=s.settle_time_s,
                steady_std_nm=s.steady_std_nm,
            ) for s in rep.segments}
        noise.setdefault(sc.name, (sc.omega_noise_std_rad_s, sc.pressure_noise_std_pa))
        by_case.setdefault(sc.name, {})[run.config.controller.name] = KfDscRun(
            status=run.status,
            iae=m.iae,
            u_total_variation_v=m.u_total_variation_v,
            segments={f"{s.start_s:g}": TrackingScores(
                kind=s.kind, overshoot_pct=s.overshoot_pct, settling_time_s=s.settling_time_s,
                peak_deviation_rad_s=s.peak_deviation_rad_s, recovery_time_s=s.recovery_time_s,
                steady_state_error_rad_s=s.steady_state_error_rad_s,
            ) for s in m.segments},
            estimate=est,
        )
    return KfDscStudy(cases={name: KfDscCase(omega_std_rad_s=noise[name][0],
                                             pressure_std_pa=noise[name][1],
                                             controllers=by_case[name])
                             for name in sorted(by_case)})


def _effort_sentence(kf: Mapping[str, KfDscCase]) -> str:
    """Control effort under noise, PI against the DSC family, from the kf-dsc table."""
    noisy = [(s, e) for s, e in kf.items() if e.omega_std_rad_s]
    if not noisy or not all("pid" in e.controllers for _, e in noisy):
        return ""
    parts = []
    for scen, e in noisy:
        c = e.controllers
        dsc_tv = [c[k].u_total_variation_v for k in DSC_FAMILY if k in c]
        parts.append(f"{scen} {format_number(c['pid'].u_total_variation_v, '.3g')} V against "
                     f"{format_number(min(dsc_tv), '.3g')}-{format_number(max(dsc_tv), '.3g')} V")
    s0 = noisy[0][1]
    return (f"Under noise (omega sigma {format_number(s0.omega_std_rad_s, '.3g')} rad/s, p_L sigma "
            f"{format_number(s0.pressure_std_pa, '.3g')} Pa) the PI's u moves far less than the DSC family's "
            "(total variation over the run, PI against DSC family: " + "; ".join(parts)
            + "): DSC's steep layers pass the speed and pressure noise on to the valve, the "
            "price of its bandwidth.")


def section(product: KfDscStudy, page: Page) -> str:
    """The kf-dsc check (under the estimation section): the last segment of each run."""
    krows = []
    for scen, entry in product.cases.items():
        for ctrl, c in entry.controllers.items():
            last = list(c.segments.values())[-1]
            est_last = list(c.estimate.values())[-1] if c.estimate else _NO_ESTIMATE
            krows.append([scen, ctrl, *(format_number(x, ".3g") for x in (
                c.iae, c.u_total_variation_v, last.peak_deviation_rad_s,
                last.steady_state_error_rad_s, est_last.rmse_nm, est_last.settle_time_s))])
    return "\n".join([
        f"### {STUDY.title}",
        "",
        "`kf-dsc` replaces the adaptive law by a two-state Kalman filter (omega, T_L) running "
        "in the controller at 10 kHz. The PI and plain DSC run the same cases with the same "
        "noise, so that control effort compares like for like. Last segment of each run:",
        "",
        markdown_table(["case", "controller", "IAE", "TV(u) (V)", "peak deviation (rad/s)",
                        "steady error (rad/s)", "estimate RMSE (N m)",
                        f"estimate within {100 * SETTLE_BAND:g} % after (s)"], krows),
        "",
        _effort_sentence(product.cases),
        "",
    ])


STUDY = Study(name="kf_dsc", title="kf-dsc: DSC with the Kalman estimate in the loop (beyond the paper)",
              product=KfDscStudy, runs=runs, compute=compute, section=section)
