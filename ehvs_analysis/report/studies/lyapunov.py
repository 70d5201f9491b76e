"""The Lyapunov check: where and how often V grows along the DSC-family runs (``lyapunov.json``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...analysis.metrics import GROWTH_RESOLUTION, growth_samples
from ...controllers import DSC_FAMILY
from ...palette import CONTROLLER_COLORS
from ...run import Run
from ...segments import segment_starts
from ...tables import format_number, markdown_table
from ..figures import new_figure
from ..products import omit_none
from .base import Page, Runs, Study
from .metrics import CASES, paper_runs

__all__ = ["STUDY", "LyapunovEpisode", "LyapunovRow", "LyapunovStudy"]


@dataclass(frozen=True, kw_only=True)
class LyapunovEpisode:
    """A run of consecutive samples where V grows: its start and length (s), the growth
    of V (V's SI units) and that growth as a fraction of V's peak."""

    start_s: float
    duration_s: float
    growth: float
    growth_of_peak: float


@dataclass(frozen=True, kw_only=True)
class LyapunovRow:
    """Where and how often V grows along one DSC-family run (fractions of the samples; None:
    no sample in that window). The two ``dv*a`` fractions only for an adaptive law with
    gamma > 0 (None otherwise, and then absent from the JSON)."""

    run: str
    controller: str
    scenario: str
    dv_dt_positive_fraction: float
    dv_dt_positive_fraction_scaled: float
    dv_dt_positive_fraction_transients: float | None
    dv_dt_positive_fraction_steady: float | None
    v_share_x1: float
    v_share_x2: float
    v_share_x3: float
    episodes: tuple[LyapunovEpisode, ...]
    dva_dt_positive_fraction: float | None = field(default=None, metadata=omit_none())
    dv1a_dt_positive_fraction: float | None = field(default=None, metadata=omit_none())


@dataclass(frozen=True, kw_only=True)
class LyapunovStudy:
    """The lyapunov product (``reports/data/lyapunov.json``): one row per DSC-family paper
    run and the window after each change that counts as transient (s)."""

    TRANSIENT_WINDOW_S: ClassVar[float] = 0.2
    EPISODES: ClassVar[int] = 3
    """The largest growth episodes kept per run."""

    rows: tuple[LyapunovRow, ...]
    transient_window_s: float = TRANSIENT_WINDOW_S


def compute(runs: Runs, done: Mapping[str, Any]) -> LyapunovStudy:
    """Where and how often V = (x1^2 + x2^2 + x3^2)/2 grows along the DSC-family runs.

    The paper claims dV/dt = -k1 x1 s(x1) - k2 x2 s(x2) - k3 x3 s(x3) <= 0. The filter
    errors alpha_i - alpha_id and the cross terms it drops make V grow at times; this
    reports the fraction of samples with dV/dt > 0 (round-off excluded), the same for V
    with each error scaled by its boundary-layer width, the share of V carried by each
    term, and the largest growth episodes.
    """
    window = LyapunovStudy.TRANSIENT_WINDOW_S
    rows = []
    for rel in sorted(runs):
        run = runs[rel]
        v = run["lyapunov_v"]
        if np.all(np.isnan(v)):
            continue
        t = run["t_s"]
        pos = growth_samples(v)
        peak = np.nanmax(v)
        ts = run.config.settings.sample_time_s
        # Episodes: runs of consecutive growing samples.
        edges = np.flatnonzero(np.diff(np.concatenate(([0], pos.astype(int), [0]))))
        starts, ends = edges[::2], edges[1::2]
        episodes = sorted(
            (LyapunovEpisode(start_s=float(t[s]), duration_s=float((e - s) * ts),
                             growth=float(v[e] - v[s]),
                             growth_of_peak=float((v[e] - v[s]) / peak))
             for s, e in zip(starts, ends, strict=True)),
            key=lambda ep: -ep.growth,
        )[:LyapunovStudy.EPISODES]
        x1, x2, x3 = run["x1"], run["x2"], run["x3"]
        total = np.sum(x1**2) + np.sum(x2**2) + np.sum(x3**2)
        # The same test on V with each error in units of its boundary layer, so that the
        # speed and valve errors count as much as the pressure error (in SI, x2 in Pa
        # carries all of V): the verdict should not rest on the choice of units.
        g = run.controller.dsc
        vs = 0.5 * ((x1 / g.phi_1_rad_s) ** 2 + (x2 / g.phi_2_pa) ** 2 + (x3 / g.phi_3_m2) ** 2)
        pos_scaled = growth_samples(vs)
        # Where: growth during the first window after a change vs the rest.
        near = np.zeros_like(pos)
        for tc, _ in segment_starts(run.scenario):
            near |= (t[:-1] >= tc) & (t[:-1] < tc + window)
        dva = dv1a = None
        ad = getattr(run.controller, "adaptive", None)
        if ad is not None and ad.gamma > 0:
            # The adaptive case's own function (docs/model.md): V + (That - T_L)^2/(2 gamma), and
            # its speed part x1^2/2 + (That - T_L)^2/(2 gamma), where the adaptive law's
            # cross term is meant to cancel.
            dt2 = (run["torque_hat_nm"] - run["torque_nm"]) ** 2 / (2.0 * ad.gamma)
            dva = float(np.mean(growth_samples(v + dt2)))
            dv1a = float(np.mean(growth_samples(0.5 * x1**2 + dt2)))
        rows.append(LyapunovRow(
            run=rel,
            controller=run.controller.name,
            scenario=run.scenario.name,
            dv_dt_positive_fraction=float(np.mean(pos)),
            dv_dt_positive_fraction_scaled=float(np.mean(pos_scaled)),
            dv_dt_positive_fraction_transients=float(np.mean(pos[near])) if near.any() else None,
            dv_dt_positive_fraction_steady=float(np.mean(pos[~near])) if (~near).any() else None,
            v_share_x1=float(np.sum(x1**2) / total),
            v_share_x2=float(np.sum(x2**2) / total),
            v_share_x3=float(np.sum(x3**2) / total),
            episodes=tuple(episodes),
            dva_dt_positive_fraction=dva,
            dv1a_dt_positive_fraction=dv1a,
        ))
    return LyapunovStudy(rows=tuple(rows))


def plot_lyapunov(runs: Mapping[str, Run]) -> Figure:
    """V along the DSC-family runs, with the samples where it grows marked."""
    fig, axes = new_figure(len(CASES), 1, figsize=(9, 8), sharex=False)
    for ax, case in zip(axes, CASES, strict=True):
        floors = []
        for ctrl in DSC_FAMILY:
            run = runs[f"{case}/{ctrl}.mcap"]
            t, v = run["t_s"], run["lyapunov_v"]
            # Below GROWTH_RESOLUTION of its peak V is round-off (the growth test ignores
            # it too): drawn at that floor instead of as a band of noise.
            floor = GROWTH_RESOLUTION * np.nanmax(v)
            floors.append(floor)
            ax.semilogy(t, np.maximum(v, floor), color=CONTROLLER_COLORS[ctrl], lw=0.9, label=ctrl)
            grow = growth_samples(v)
            ax.plot(t[1:][grow], np.maximum(v[1:][grow], floor), "o", ms=2.5, mec="none",
                    color=CONTROLLER_COLORS[ctrl], alpha=0.8, zorder=5,
                    label=f"{ctrl}: V grows ({int(grow.sum())} samples)")
        ax.set_ylim(0.3 * min(floors), None)
        ax.set_ylabel("V (SI units)")
        ax.set_title(f"{case}: V = (x1² + x2² + x3²)/2, dots where it grows; "
                     "below 1e-9 of its peak drawn at that floor", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def section(product: LyapunovStudy, page: Page) -> str:
    """The Lyapunov check's section: the figure and the table."""
    def pct(x: float | None) -> str:
        return format_number(None if x is None else 100 * x, ".3g")

    fig = page.figure(plot_lyapunov(page.runs(paper_runs())), "lyapunov.png")
    rows = []
    for r in product.rows:
        ep = r.episodes[0] if r.episodes else None
        rows.append([r.scenario, r.controller, pct(r.dv_dt_positive_fraction),
                     pct(r.dv_dt_positive_fraction_transients),
                     pct(r.dv_dt_positive_fraction_steady),
                     format_number(r.v_share_x2, ".3g"),
                     pct(r.dv_dt_positive_fraction_scaled),
                     pct(r.dva_dt_positive_fraction),
                     pct(r.dv1a_dt_positive_fraction),
                     "–" if ep is None else f"{format_number(ep.start_s, '.3g')} s for "
                     f"{format_number(ep.duration_s, '.3g')} s, "
                     f"by {pct(ep.growth_of_peak)} % of V's peak"])
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "V = (x1^2 + x2^2 + x3^2)/2 along each DSC-family run (SI units, as the paper writes "
        "it: x2 in Pa dominates). The paper's eq (36) says dV/dt <= 0 everywhere; the filter "
        "errors alpha_i - alpha_id and the cross terms it drops say otherwise. Samples where the "
        "sampled V grows (by more than 1e-9 of its peak). The last but one column repeats the "
        "test with each error in units of its boundary layer (x1/phi_1, x2/phi_2, x3/phi_3), "
        "so that no term is lost to the choice of units. For adaptive DSC the next two columns "
        "check the adaptive case's own function V + (That_L - T_L)^2/(2 gamma) and its speed "
        "part, where the law's cross term is meant to cancel:",
        "",
        f"![lyapunov]({fig})",
        "",
        markdown_table(["case", "controller", "dV/dt > 0 (% of samples)",
                        f"in the {product.transient_window_s:g} s after a change (%)",
                        "elsewhere (%)", "share of V from x2", "scaled V: dV/dt > 0 (%)",
                        "V + (That - T)^2/(2 gamma) grows (%)",
                        "x1^2/2 + (That - T)^2/(2 gamma) grows (%)",
                        "largest growth episode"], rows),
        "",
    ])


STUDY = Study(name="lyapunov", title="Lyapunov check", product=LyapunovStudy,
              runs=paper_runs, compute=compute, section=section)
