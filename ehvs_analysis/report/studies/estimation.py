"""Torque estimation: offline Kalman filters against the adaptive law (``estimation.json``).

Offline KF, EKF and UKF read what the controller measured on `ESTIMATED_RUNS` (the paper's
noiseless torque-step run of adaptive-dsc and the noise study's realistic one); the
analyze stage writes their traces beside each run (``FILE.estimates.mcap``, for replay and
the figures) and their scores here. Torques and times to 1e-6, NEES and NIS to 1e-3 and 3
significant digits, the NEES mean's 95 % band to 1e-2 (it rests on an estimated effective
sample size, whose FFT autocorrelation differs in the last bits between CPUs): each score's
`resolution`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...controllers import AdaptiveDsc
from ...estimation.compare import EstimationComparison
from ...estimation.estimate import controller_estimate
from ...estimation.files import TorqueEstimate
from ...estimation.noise import SETTLE_BAND, TRANSIENT_S
from ...model.params import PlantParams
from ...model.scenarios import SCENARIOS, Scenario
from ...palette import ESTIMATOR_COLORS
from ...run import Run, RunConfig, SimSettings
from ...tables import format_number, markdown_table
from ..figures import new_figure
from ..products import resolution
from .base import REALISTIC_NOISE, Page, Runs, Study, StudyRun, noise_words

__all__ = ["ESTIMATED_RUNS", "FILTERS", "LABELS", "REALISTIC_NOISE_RUN", "STUDY",
           "EstimationStudy", "EstimatorScores", "NeesScores", "SegmentScores", "plot_estimates",
           "scores"]

FILTERS = ("kf", "ekf", "ukf")
"""The offline estimators run on `ESTIMATED_RUNS`."""
NOISE_SEED = 1
"""Seed of the measurement noise of every estimation run."""
STEP_SEGMENT = "1"
"""The torque step's segment (its start, s, as text): the scores the tables show."""
LABELS = {"kf": "KF (reduced, p as input)", "ekf": "EKF (full servo model)",
          "ukf": "UKF (full servo model)", "adaptive-law": "adaptive law (40)",
          "kf-dsc-loop": "kf-dsc in-loop KF"}


def noise_name(base: str, w: float, p: float) -> str:
    """A noisy case's name: ``BASE-noise-wW-pP``."""
    return f"{base}-noise-w{w:g}-p{p:g}"


def noisy_run(w: float, p: float) -> StudyRun:
    """adaptive-dsc on ``torque-step`` with omega noise ``w`` (rad/s) and p_L noise ``p`` (Pa)."""
    base = SCENARIOS["torque-step"]
    sc: Scenario = dataclasses.replace(base, name=noise_name(base.name, w, p), omega_noise_std_rad_s=w,
                                       pressure_noise_std_pa=p, seed=NOISE_SEED)
    return StudyRun(f"studies/estimation/{sc.name}/adaptive-dsc.mcap",
                    RunConfig(scenario=sc, controller=AdaptiveDsc(), params=PlantParams(),
                              settings=SimSettings()))


REALISTIC_NOISE_RUN = noisy_run(REALISTIC_NOISE["omega_noise_std_rad_s"],
                                REALISTIC_NOISE["pressure_noise_std_pa"]).relpath
"""The torque-step run with realistic noise (omega 0.1 rad/s, p_L 50 kPa) of the noise study."""
NOISELESS_RUN = "torque-step/adaptive-dsc.mcap"
"""The paper's torque-step run of adaptive-dsc."""
ESTIMATED_RUNS = (NOISELESS_RUN, REALISTIC_NOISE_RUN)
"""Runs whose offline Kalman estimates are written beside them and compared in the report."""


@dataclass(frozen=True, kw_only=True)
class SegmentScores:
    """One estimator on one segment, as the report keeps it (N m, s; None: not defined,
    e.g. never within the 5 % band)."""

    torque_nm: float | None = field(metadata=resolution(6))
    rmse_nm: float | None = field(metadata=resolution(6))
    bias_nm: float | None = field(metadata=resolution(6))
    peak_error_nm: float | None = field(metadata=resolution(6))
    settle_time_s: float | None = field(metadata=resolution(6))
    steady_std_nm: float | None = field(metadata=resolution(6))


@dataclass(frozen=True, kw_only=True)
class NeesScores:
    """A window's time-mean NEES, its 95 % band, the share of samples below the
    single-sample 95 % bound, and the verdict."""

    mean: float | None = field(metadata=resolution(3, 3))
    lower_95: float | None = field(metadata=resolution(2, 2))
    upper_95: float | None = field(metadata=resolution(2, 2))
    dof: int
    fraction_below_95: float | None = field(metadata=resolution(3, 3))
    verdict: str


@dataclass(frozen=True, kw_only=True)
class EstimatorScores:
    """One estimator on one run: its rate (Hz), its scores per segment
    keyed by the segment's start (s, as text), its NEES per window (none for the adaptive
    law) and its mean NIS."""

    rate_hz: float
    segments: dict[str, SegmentScores]
    nees: dict[str, NeesScores]
    nis_mean: float | None = field(metadata=resolution(3, 3))


@dataclass(frozen=True, kw_only=True)
class EstimationStudy:
    """The estimation product (``reports/data/estimation.json``): each of `ESTIMATED_RUNS`
    by its path, each estimator's scores on it by name."""

    JSON_ROOT: ClassVar[str] = "runs"

    runs: dict[str, dict[str, EstimatorScores]]


def runs() -> list[StudyRun]:
    """The two runs estimated: the paper's noiseless one and the realistic noisy one."""
    from .metrics import paper_runs

    return [*(r for r in paper_runs() if r.relpath == NOISELESS_RUN),
            noisy_run(REALISTIC_NOISE["omega_noise_std_rad_s"],
                      REALISTIC_NOISE["pressure_noise_std_pa"])]


def scores(cmp: EstimationComparison) -> dict[str, EstimatorScores]:
    """Per estimator of a comparison: rate, per-segment scores keyed by segment start, NEES."""
    out = {}
    for e in cmp.estimators:
        segs = {f"{s.start_s:g}": SegmentScores(
            torque_nm=s.torque_nm, rmse_nm=s.rmse_nm, bias_nm=s.bias_nm,
            peak_error_nm=s.peak_error_nm, settle_time_s=s.settle_time_s,
            steady_std_nm=s.steady_std_nm,
        ) for s in e.segments}
        nees = {k: NeesScores(mean=v.mean, lower_95=v.lower_95, upper_95=v.upper_95, dof=v.dof,
                              fraction_below_95=v.fraction_below_95, verdict=v.verdict)
                for k, v in e.nees.items()}
        out[e.estimator] = EstimatorScores(rate_hz=e.rate_hz, segments=segs, nees=nees,
                                           nis_mean=e.nis_mean)
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> EstimationStudy:
    """Offline KF / EKF / UKF on the runs' measurements, compared with the truth and the
    adaptive law; their traces written beside each run (FILE.estimates.mcap) for replay
    and the figures."""
    from ...estimation.compare import compare_estimates
    from ...estimation.estimate import estimate_torque
    from ...estimation.files import estimates_path, write_estimates

    out = {}
    for rel in ESTIMATED_RUNS:
        run = runs[rel]
        est = {f: estimate_torque(run, f) for f in FILTERS}
        write_estimates(est, estimates_path(runs.dir / rel), source=rel,
                        source_sha256=run.data_hash())
        out[rel] = scores(compare_estimates(run, est))
    return EstimationStudy(runs=out)


def plot_estimates(run: Run, estimates: Mapping[str, TorqueEstimate],
                   *, zoom_s: float = 0.3) -> Figure:
    """True torque against the Kalman estimates (with ±2σ bands) and the in-loop estimate.

    Top: the whole run. Bottom: from just before the last torque change to
    ``zoom_s`` after it, with the 5 % band of the true torque.

    Parameters
    ----------
    run : Run
        The run (true torque; in-loop estimate for adaptive-dsc / kf-dsc).
    estimates : mapping of name to TorqueEstimate
        Offline estimates (``estimate_torque``) to draw.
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
                   label=LABELS.get(name, name))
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
    return fig


NO_SCORES = SegmentScores(torque_nm=None, rmse_nm=None, bias_nm=None, peak_error_nm=None,
                           settle_time_s=None, steady_std_nm=None)
"""An estimator's scores on a segment it has none for: every cell empty."""
def _estimator_rows(cmp: dict[str, EstimatorScores], seg: str) -> list[list[str]]:
    def nees_text(n: NeesScores | None) -> str:
        return "–" if not n else f"{format_number(n.mean, '.3g')} ({n.verdict})"

    rows = []
    for name, e in cmp.items():
        s = e.segments.get(seg, NO_SCORES)
        nees = e.nees
        whole = nees.get("torque")
        rows.append([name, format_number(e.rate_hz, ".4g"), format_number(s.rmse_nm, ".3g"), format_number(s.bias_nm, ".3g"),
                     format_number(s.peak_error_nm, ".3g"), format_number(s.settle_time_s, ".3g"),
                     format_number(s.steady_std_nm, ".3g"), nees_text(whole),
                     "–" if not whole else format_number(100 * whole.fraction_below_95, ".3g"),
                     nees_text(nees.get("torque_after_step")),
                     nees_text(nees.get("torque_outside_step")),
                     nees_text(nees.get("torque_steady"))])
    return rows


_EST_HEADERS = ["estimator", "rate (Hz)", "RMSE (N m)", "bias (N m)", "peak error (N m)",
                f"within {100 * SETTLE_BAND:g} % after (s)", "steady std (N m)",
                "torque NEES, whole run", "samples inside the 95 % band (%)",
                f"torque NEES, {TRANSIENT_S:g} s after the step",
                "torque NEES, outside that window", "torque NEES, away from changes"]


def _nees_sentence(cmp: dict[str, EstimatorScores]) -> str:
    """Where the whole-run NEES verdicts come from, in words, from the table's data."""
    inside = [100 * n.fraction_below_95 for e in cmp.values() if (n := e.nees.get("torque"))]
    after = [n.mean for e in cmp.values() if (n := e.nees.get("torque_after_step"))]
    outside = [n.mean for e in cmp.values() if (n := e.nees.get("torque_outside_step"))]
    if not (inside and after and outside):
        return ""
    return (f"With realistic noise, {format_number(min(inside), '.3g')} to {format_number(max(inside), '.3g')} % of the "
            "samples lie inside the single-sample 95 % band (chi-square, 1 dof): the "
            f"whole-run \"overconfident\" comes from the {TRANSIENT_S:g} s right after the unmodelled "
            f"step (NEES means {format_number(min(after), '.3g')} to {format_number(max(after), '.3g')} there), not from the "
            f"run; outside that window the means are {format_number(min(outside), '.3g')} to "
            f"{format_number(max(outside), '.3g')}.")


def section(product: EstimationStudy, page: Page) -> str:
    """The estimation section: the figure and the two tables (noisy, noiseless)."""
    from ...estimation.files import estimates_path, load_estimates

    run = page.runs(runs())[REALISTIC_NOISE_RUN]
    est = load_estimates(estimates_path(page.runs_dir / REALISTIC_NOISE_RUN))
    fig = page.figure(plot_estimates(run, est), "estimates-torque-step-noisy.png")
    cmp = product.runs
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "Offline estimators read what the controller measured (omega, p_L, noise included) and "
        "the voltage it applied, never the truth: `kf`, a linear Kalman filter on eq (5) with "
        "the measured pressure as input and the torque as a random walk; `ekf` and `ukf`, "
        "extended and unscented filters over the full servo model (omega, p_L, A_sv, T_L); "
        "all three run as compiled loops, equal to filterpy's filters to 1e-9. Q and R "
        "follow from the run's noise levels and a torque random walk of 0.1 N m/sqrt(s); "
        "see `ehvs_analysis.estimation`. They are compared with the adaptive "
        "law's estimate inside adaptive DSC. The KF runs at the controller's 10 kHz, the EKF "
        "at 2 kHz and the UKF at 1 kHz (decimated to stay well inside the 2 s budget per run; "
        "`benchmarks/bench_estimation.py`: the EKF at 5 kHz gains 0.008 N m of RMSE). The "
        "filters start knowing nothing (T_L = 0, sigma 1 N m), the adaptive law at the "
        "nominal -0.7 N m. Every noisy run is one noise realization (seed 1), so its "
        "standard deviations and NEES carry sampling error of their own. Scores after the "
        "torque step (1.0 s, to -1.4 N m); the peak error there is the step itself "
        "(0.7 N m) for every estimator:",
        "",
        f"![estimates]({fig})",
        "",
        f"**torque-step with realistic noise** ({noise_words(**REALISTIC_NOISE)}):",
        "",
        markdown_table(_EST_HEADERS, _estimator_rows(cmp[REALISTIC_NOISE_RUN], STEP_SEGMENT)),
        "",
        "**torque-step without noise** (R at the sensor-resolution floor, so NEES means "
        "little here):",
        "",
        markdown_table(_EST_HEADERS, _estimator_rows(cmp[NOISELESS_RUN], STEP_SEGMENT)),
        "",
        "NEES near 1 means the filter's covariance matches its actual errors. The step is a "
        "rare event for a random-walk model, so the filters are overconfident right after "
        "it, and that window alone sets the whole run's verdict; away from changes the true "
        "torque is constant while the model lets it drift, so they are pessimistic. Both are "
        "what the model implies. " + _nees_sentence(cmp[REALISTIC_NOISE_RUN]),
        "",
    ])


STUDY = Study(name="estimation", title="Torque estimation: Kalman filters against the adaptive law",
              product=EstimationStudy, runs=runs, compute=compute, section=section)
