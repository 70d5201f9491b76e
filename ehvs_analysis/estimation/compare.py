"""Per-segment comparison of torque estimates with the truth (`compare_estimates`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..io.json_safe import json_safe
from ..run import Run
from ..segments import segment_starts, settle_time
from ..tables import format_number
from .consistency import NeesSummary, nees_summary
from .estimate import check_run, controller_estimate, estimate_torque
from .files import TorqueEstimate
from .noise import SETTLE_BAND, STEADY_FRACTION, TRANSIENT_S

# ---------------------------------------------------------------------------
# Comparison


@dataclass(frozen=True)
class SegmentEstimateMetrics:
    """Scores of one estimator on one segment (N m, s); definitions in the module docstring."""

    estimator: str
    start_s: float
    end_s: float
    kind: str
    torque_nm: float
    rmse_nm: float
    bias_nm: float
    peak_error_nm: float
    settle_time_s: float
    steady_std_nm: float


@dataclass(frozen=True)
class EstimatorReport:
    """One estimator on one run: its segments and its consistency."""

    estimator: str
    rate_hz: float
    segments: list[SegmentEstimateMetrics]
    nees: dict[str, NeesSummary]
    nis_mean: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        return {
            "estimator": self.estimator,
            "rate_hz": self.rate_hz,
            "segments": [json_safe(asdict(s)) for s in self.segments],
            "nees": {k: v.to_dict() for k, v in self.nees.items()},
            "nis_mean": json_safe(self.nis_mean),
        }


@dataclass(frozen=True)
class EstimationComparison:
    """Every estimator scored on one run, side by side."""

    run_name: str
    estimators: list[EstimatorReport]
    noise_free: bool = False
    """The run's measurements carry no noise: the filters' assumed noise is absent, so
    their NEES (and its verdicts) measure model error, not consistency."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        return {"run": self.run_name, "estimators": [e.to_dict() for e in self.estimators],
                "noise_free": self.noise_free}

    def report(self, estimator: str) -> EstimatorReport:
        """The report of one estimator by name."""
        for e in self.estimators:
            if e.estimator == estimator:
                return e
        raise KeyError(
            f"no estimator {estimator!r}; allowed: {', '.join(e.estimator for e in self.estimators)}"
        )


def _segment_bounds(run: Run, t: np.ndarray) -> list[tuple[float, float, str]]:
    """(start, end, kind) of each segment, as `ehvs_analysis.analysis.metrics` cuts them."""
    starts = [(s, kind) for s, kind in segment_starts(run.config.scenario) if s <= t[-1]]
    ts = float(t[1] - t[0]) if len(t) > 1 else 0.0
    ends = [*(s for s, _ in starts[1:]), float(t[-1]) + ts]
    return [(a, b, kind) for (a, kind), b in zip(starts, ends, strict=True)]


def _score_segment(est_name: str, t: np.ndarray, that: np.ndarray, truth: np.ndarray,
                   start: float, end: float, kind: str) -> SegmentEstimateMetrics | None:
    sel = np.nonzero((t >= start - 1e-12) & (t < end - 1e-12))[0]
    if sel.size < 2:
        return None
    tt, e, tq = t[sel], that[sel] - truth[sel], truth[sel]
    ok = np.isfinite(e)
    nan = math.nan
    if not np.any(ok):
        return SegmentEstimateMetrics(est_name, start, end, kind, float(tq[0]), nan, nan, nan, nan,
                                      nan)
    tail = max(2, math.ceil(STEADY_FRACTION * sel.size))
    band = SETTLE_BAND * np.abs(tq)
    settle = settle_time(tt, np.abs(e) <= band, start)
    return SegmentEstimateMetrics(
        estimator=est_name, start_s=float(start), end_s=float(end), kind=kind,
        torque_nm=float(tq[-1]),
        rmse_nm=float(np.sqrt(np.nanmean(e**2))),
        bias_nm=float(np.nanmean(e[-tail:])),
        peak_error_nm=float(np.nanmax(np.abs(e))),
        settle_time_s=settle,
        steady_std_nm=float(np.nanstd(that[sel][-tail:])),
    )


def compare_estimates(
    run: Run,
    estimates: Mapping[str, TorqueEstimate] | None = None,
    *,
    include_controller: bool = True,
    transient_s: float = TRANSIENT_S,
) -> EstimationComparison:
    """Score estimators against the run's true torque, per segment, side by side.

    Parameters
    ----------
    run : Run
        The run (truth: ``torque_nm``; NEES also ``omega_rad_s``, ``p_load_pa``,
        ``valve_area_m2``).
    estimates : mapping of name to TorqueEstimate, optional
        Default: the KF and the EKF with default settings.
    include_controller : bool
        Also score the controller's own estimate (adaptive law, kf-dsc's filter).
    transient_s : float
        Passed to `nees_summary`.

    Returns
    -------
    EstimationComparison
    """
    check_run(run, ("t_s", "torque_nm"))
    if estimates is None:
        estimates = {f: estimate_torque(run, f) for f in ("kf", "ekf")}
    items = dict(estimates)
    if include_controller:
        own = controller_estimate(run)
        if own is not None:
            items[own.estimator] = own
    truth_all = np.asarray(run["torque_nm"], dtype=float)
    reports = []
    for name, est in items.items():
        t = est["t_s"]
        truth = truth_all[est.sample_index]
        segs = [s for s in (_score_segment(name, t, est["torque_hat_nm"], truth, a, b, k)
                            for a, b, k in _segment_bounds(run, np.asarray(run["t_s"])))
                if s is not None]
        nis = est["nis"] if "nis" in est else np.full(1, np.nan)
        nis_mean = float(np.nanmean(nis)) if np.any(np.isfinite(nis)) else math.nan
        reports.append(EstimatorReport(
            estimator=name, rate_hz=float(est.rate_hz), segments=segs,
            nees=nees_summary(run, est, transient_s=transient_s), nis_mean=nis_mean,
        ))
    sc = run.config.scenario
    return EstimationComparison(run_name=run.name, estimators=reports,
                                noise_free=sc.omega_noise_std_rad_s == 0.0
                                and sc.pressure_noise_std_pa == 0.0)


def format_comparison_table(comparison: EstimationComparison) -> str:
    """Fixed-width text: per segment, each estimator's scores; then NEES per estimator."""
    head = (f"{'segment':>13} {'true T':>7} {'estimator':<13}{'RMSE':>8}{'bias':>9}{'peak':>8}"
            f"{'settle s':>9}{'ss std':>9}")
    lines = [f"torque estimates of {comparison.run_name} (N m; settle = within 5 % of the truth)",
             head, "-" * len(head)]
    starts = sorted({s.start_s for e in comparison.estimators for s in e.segments})
    for start in starts:
        for e in comparison.estimators:
            for s in e.segments:
                if s.start_s != start:
                    continue
                lines.append(
                    f"{s.start_s:>6.3f}-{s.end_s:<6.3f} {s.torque_nm:>7.3f} {e.estimator:<13}"
                    f"{format_number(s.rmse_nm, '8.4f'):>8}{format_number(s.bias_nm, '+9.4f'):>9}"
                    f"{format_number(s.peak_error_nm, '8.3f'):>8}{format_number(s.settle_time_s, '9.4f'):>9}"
                    f"{format_number(s.steady_std_nm, '9.5f'):>9}"
                )
    lines.append("")
    # The window column as wide as its longest name ("outside_step" is 12 characters).
    ww = 2 + max((len(s.window) for e in comparison.estimators for s in e.nees.values()),
                 default=len("window"))
    head2 = (f"{'estimator':<13}{'rate Hz':>8} {'NEES of':<8}{'window':<{ww}}{'mean':>10}"
             f"{'95 % interval':>20}{'<chi2_95':>9}  verdict")
    lines += [head2, "-" * len(head2)]
    for e in comparison.estimators:
        if not e.nees:
            lines.append(f"{e.estimator:<13}{e.rate_hz:>8.0f} (no covariance: no NEES)")
        for key, s in e.nees.items():
            what = "torque" if key.startswith("torque") else f"{s.dof} st."
            lines.append(
                f"{e.estimator:<13}{e.rate_hz:>8.0f} {what:<8}{s.window:<{ww}}{s.mean:>10.3g}"
                f"{f'[{s.lower_95:.3g}, {s.upper_95:.3g}]':>20}{s.fraction_below_95:>9.3f}"
                f"  {s.verdict}"
            )
    if comparison.noise_free:
        lines.append("note: the run is noise-free, while the filters assume measurement noise; "
                     "their NEES measures model error here, so the verdicts say little")
    return "\n".join(lines)


