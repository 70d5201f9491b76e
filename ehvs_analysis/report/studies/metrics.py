"""The paper's cases: every case with every controller, its figure and metrics (``metrics.json``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...analysis.metrics import RunMetrics, SegmentMetrics, compute_metrics
from ...controllers import ALL_CONTROLLERS, CONTROLLERS, DSC_FAMILY
from ...model.scenarios import SCENARIOS, Scenario
from ...run import Run
from ...tables import format_number, markdown_table
from ..figures import COLORS, new_figure
from .base import Page, Runs, Study, StudyRun, config

__all__ = ["CASES", "ESTIMATED_CASE", "STUDY", "PaperMetrics", "paper_runs", "plot_case"]

CASES = tuple(SCENARIOS)
"""The paper's three cases, in the paper's order."""
ESTIMATED_CASE = "torque-step"
"""The case whose figure overlays the offline estimates of its adaptive-dsc run."""
LINESTYLES = {"pid": "-", "dsc": "-", "adaptive-dsc": "--", "kf-dsc": ":"}
"""dsc solid and kf-dsc dotted: the two nearly coincide and one would hide the other."""


@dataclass(frozen=True, kw_only=True)
class PaperMetrics:
    """The metrics product (``reports/data/metrics.json``): every paper run's metrics by its
    path under runs/ (``CASE/CONTROLLER.mcap``)."""

    JSON_ROOT: ClassVar[str] = "runs"

    runs: dict[str, RunMetrics]

    def of(self, case: str, controller: str) -> RunMetrics:
        """One paper run's metrics."""
        return self.runs[f"{case}/{controller}.mcap"]


def paper_runs() -> list[StudyRun]:
    """The paper's three cases with every controller: ``CASE/CONTROLLER.mcap``."""
    return [
        StudyRun(f"{name}/{c}.mcap", config(sc, CONTROLLERS[c]()))
        for name, sc in SCENARIOS.items()
        for c in ALL_CONTROLLERS
    ]


def compute(runs: Runs, done: Mapping[str, Any]) -> PaperMetrics:
    """Every paper run's metrics (`ehvs_analysis.analysis.metrics.compute_metrics`)."""
    return PaperMetrics(runs={rel: compute_metrics(runs[rel]) for rel in runs})


def _estimates_of(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Offline estimates stored beside a run (``FILE.estimates.mcap``), by topic."""
    from ...estimation.files import estimates_path
    from ...io.mcap_protobuf import read_protobuf_mcap

    est = estimates_path(path)
    if not est.exists():
        return {}
    return read_protobuf_mcap(est).topics


def _case_windows(sc: Scenario) -> list[tuple[str, float, float]]:
    """The time windows of a case figure: the start-up, then the last change (or all)."""
    changes = sorted({t for t, _ in sc.reference_steps[1:]} | {t for t, _ in sc.torque_steps[1:]})
    windows = [("start-up", 0.0, 0.15)]
    if changes:
        tc = changes[-1]
        windows.append((f"the change at {tc:g} s", tc - 0.01, tc + 0.15))
    else:
        windows.append(("whole run", 0.0, sc.duration_s))
    return windows


def plot_case(case: str, runs: Mapping[str, Run],
              estimates: Mapping[str, Mapping[str, np.ndarray]]) -> Figure:
    """Speed and reference, speed error, u, torque and its estimates for one paper case,
    zoomed on the start-up (left) and on the last change (right)."""
    first = next(iter(runs.values()))
    t = first["t_s"]
    windows = _case_windows(first.scenario)
    fig, axes = new_figure(4, 2, figsize=(11, 10), sharex="col")
    tq = first["torque_nm"]
    for col, (title, t0, t1) in enumerate(windows):
        ax = axes[:, col]
        sel = (t >= t0) & (t <= t1)
        ax[0].plot(t[sel], first["omega_ref_rad_s"][sel], color=COLORS["reference"], lw=1.0,
                   ls="--", label="reference")
        for ctrl, run in runs.items():
            kw = {"color": COLORS[ctrl], "ls": LINESTYLES.get(ctrl, "-"),
                  "lw": 1.6 if ctrl == "dsc" else 1.1}
            ax[0].plot(t[sel], run["omega_rad_s"][sel], label=ctrl, **kw)
            ax[1].plot(t[sel], (run["omega_rad_s"] - run["omega_ref_rad_s"])[sel], label=ctrl, **kw)
            ax[2].plot(t[sel], run["u_v"][sel], label=ctrl, **kw)
            if ctrl in DSC_FAMILY:
                ax[3].plot(t[sel], run["torque_hat_nm"][sel],
                           label=f"{ctrl} (in loop{', nominal' if ctrl == 'dsc' else ''})", **kw)
        ax[3].plot(t[sel], tq[sel], color=COLORS["true"], lw=1.5, label="true T_L")
        for topic, fields in sorted(estimates.items()):
            name = topic.rsplit("/", 1)[-1]
            if "torque_hat_nm" in fields:
                te = fields["t_s"]
                m = (te >= t0) & (te <= t1)
                ax[3].plot(te[m], fields["torque_hat_nm"][m], color=COLORS.get(name, "#7f7f7f"),
                           lw=1.0, ls="-.", label=f"offline {name.upper()} (adaptive-dsc run)")
        ax[0].set_title(f"case {case}: {title}", fontsize=10)
        ax[1].set_ylim(-3, 3)
        ax[3].set_ylim(float(np.min(tq)) - 0.4, float(np.max(tq)) + 0.4)
        ax[3].set_xlabel("time (s)")
        for a in ax:
            a.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("speed (rad/s)")
    axes[1, 0].set_ylabel("speed error (rad/s, clipped at ±3)")
    axes[2, 0].set_ylabel("valve voltage u (V)")
    axes[3, 0].set_ylabel("torque (N m)")
    for r in range(4):
        axes[r, 1].legend(loc="best", fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def _recovery_text(s: SegmentMetrics) -> str:
    if s.kind != "torque":
        return "–"
    v = s.recovery_10pct_s
    return "never" if math.isnan(v) else format_number(v, ".3g")


def _case_section(case: str, product: PaperMetrics, fig: str) -> str:
    metrics = {ctrl: product.of(case, ctrl) for ctrl in ALL_CONTROLLERS}
    rows = []
    for ctrl, m in metrics.items():
        for s in m.segments:
            rows.append([
                ctrl, f"{format_number(s.start_s, '.3g')} s {s.kind}",
                *(format_number(x, ".3g") for x in (
                    s.rise_time_s, s.overshoot_pct, s.settling_time_s,
                    s.steady_state_error_rad_s, s.peak_deviation_rad_s)),
                _recovery_text(s),
            ])
    per_run = [[ctrl, *(format_number(x, ".3g") for x in (
                    m.iae, m.ise, m.itae, m.u_total_variation_v, m.u_max_abs_v,
                    100 * m.saturated_fraction, m.final_error_pct))]
               for ctrl, m in metrics.items()]
    sc = SCENARIOS[case]
    desc = (f"reference {', '.join(f'{v:g} rad/s from {t:g} s' for t, v in sc.reference_steps)}; "
            f"torque {', '.join(f'{v:g} N m from {t:g} s' for t, v in sc.torque_steps)}; "
            f"{sc.duration_s:g} s from rest")
    return "\n".join([
        f"### Case `{case}`",
        "",
        desc + ".",
        "",
        f"![{case}]({fig})",
        "",
        markdown_table(["controller", "segment", "rise 10-90 % (s)", "overshoot (%)",
                        "settling 2 % (s)", "steady error (rad/s)", "peak deviation (rad/s)",
                        "recovery to 10 % of peak (s)"], rows),
        "",
        markdown_table(["controller", "IAE", "ISE", "ITAE", "TV(u) (V)", "max |u| (V)",
                        "saturated (%)", "final error (%)"], per_run),
        "",
    ])


def section(product: PaperMetrics, page: Page) -> str:
    """The paper's cases: the metrics' definitions, then per case its figure and tables."""
    paper = page.runs(paper_runs())
    parts = [
        f"## {STUDY.title}",
        "",
        "Noise-free (the controllers' measurements equal the truth), seed 0, 10 kHz. Metrics "
        "(`ehvs_analysis.metrics`): each reference or torque change opens a segment; rise "
        "time 10-90 % of the step; overshoot in % of the step; settling time from the "
        "segment start until |omega - ref| stays within 2 % of the step (torque segments: "
        "of the reference); steady error the mean of ref - omega over the segment's last "
        "10 %; after a torque step the peak deviation, and recovery within 10 % of it. "
        "IAE (rad), ISE (rad^2/s) and ITAE (rad s) of ref - omega over the run; TV(u) the "
        "sum of |u[k+1] - u[k]|; final error |ref - omega| at the last sample, in % of "
        "the reference.",
        "",
    ]
    for case in CASES:
        runs = {c: paper[f"{case}/{c}.mcap"] for c in ALL_CONTROLLERS}
        est = (_estimates_of(page.runs_dir / f"{case}/adaptive-dsc.mcap")
               if case == ESTIMATED_CASE else {})
        fig = page.figure(plot_case(case, runs, est), f"case-{case}.png")
        parts.append(_case_section(case, product, fig))
    return "\n".join(parts)


STUDY = Study(name="metrics", title="The paper's cases", product=PaperMetrics,
              runs=paper_runs, compute=compute, section=section)
