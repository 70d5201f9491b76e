"""The tuning study's figures: the union fronts pairwise, convergence over seeds, the verdict
curves with their seed bands, and how each front point moves out of sample."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter

from ...controllers import ALL_CONTROLLERS
from ...palette import CONTROLLER_COLORS
from ...tuning import OBJECTIVES
from ..figures import log_axis, new_figure
from .tuning_inputs import families_of
from .tuning_product import TuningStudy

__all__ = ["LABELS", "MEASURE_LABELS", "plot_convergence", "plot_fronts", "plot_out_of_sample",
           "plot_verdict_curves"]

LABELS = {"iae_rad": "IAE, paper cases (rad)", "torque_dip_rad_s": "torque dip (rad/s)",
          "tv_u_noise_v": "TV(u) under noise (V)", "worst_iae_rad": "worst IAE, tuning plants (rad)"}
"""Axis label of each objective."""
MEASURE_LABELS = {"iae_rad": "best IAE, paper cases (rad)",
                  "torque_dip_rad_s": "best torque dip (rad/s)",
                  "settling_s": "best settling, start-up (s)",
                  "held_out_worst_iae_rad": "best held-out worst IAE (rad)"}
"""Axis label of each verdict-curve measure (`ehvs_analysis.tuning.verdicts.MEASURES`)."""


def _color(name: str) -> str:
    return CONTROLLER_COLORS.get(name, "#444444")


def _nan(values: Sequence[float | None]) -> np.ndarray:
    return np.array([math.nan if v is None else v for v in values], dtype=float)


def plot_fronts(tuning: Mapping[str, Any], study: TuningStudy) -> Figure:
    """Pairwise projections of every family's union front, defaults (stars) and proposals
    (rings)."""
    names = families_of(tuning)
    keys = list(OBJECTIVES)
    pairs = [(keys[i], keys[j]) for i in range(len(keys)) for j in range(i + 1, len(keys))]
    fig, axes = new_figure(2, 3, figsize=(13, 8))
    for ax, (kx, ky) in zip(axes.ravel(), pairs, strict=True):
        first = (kx, ky) == pairs[0]
        for n in names:
            front = tuning["families"][n]["front"]
            c = _color(n)
            ax.scatter([p["objectives"][kx] for p in front], [p["objectives"][ky] for p in front],
                       s=8, color=c, alpha=0.6, label=f"{n} union front" if first else None)
            d = study.families[n].defaults.objectives
            ax.scatter([d[kx]], [d[ky]], marker="*", s=170, color=c, edgecolor="black",
                       linewidth=0.8, zorder=5, label=f"{n} today's default" if first else None)
            prop = study.families[n].proposal
            if prop is not None:
                ax.scatter([prop.objectives[kx]], [prop.objectives[ky]], marker="o", s=110,
                           facecolor="none", edgecolor=c, linewidth=1.8, zorder=6)
        for which, key in (("x", kx), ("y", ky)):
            log_axis(ax, which, [p["objectives"][key] for n in names
                                 for p in tuning["families"][n]["front"]])
        ax.set_xlabel(LABELS[kx])
        ax.set_ylabel(LABELS[ky])
        ax.grid(True, which="both", alpha=0.3)
    fig.legend(loc="upper center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Union fronts over every seed, pairwise (every objective minimized; log axes). "
                 "Rings: a front point proposed in place of today's default", y=0.93, fontsize=10)
    fig.subplots_adjust(top=0.85, wspace=0.3, hspace=0.3)
    return fig


def _step(history: Sequence[Sequence[float]], grid: np.ndarray) -> np.ndarray:
    """A seed's hypervolume at each of ``grid``'s evaluation counts (the last value reached
    by then; NaN before its first record or after its last)."""
    ev = np.array([h[0] for h in history], dtype=float)
    hv = np.array([h[1] for h in history], dtype=float)
    idx = np.searchsorted(ev, grid, side="right") - 1
    out = np.where(idx >= 0, hv[np.clip(idx, 0, None)], math.nan)
    return np.where(grid > ev[-1], math.nan, out)


def plot_convergence(tuning: Mapping[str, Any]) -> Figure:
    """Hypervolume (fixed normalization) of each seed's archive against evaluations, one
    panel per family: each seed a line (a dot where it converged, a cross at the cap), the
    band between the seeds' lowest and highest, the union front's as a dashed line."""
    names = families_of(tuning)
    fig, axes = new_figure(1, len(names), figsize=(3.4 * len(names), 3.6), squeeze=False)
    for ax, n in zip(axes[0], names, strict=True):
        e = tuning["families"][n]
        hist = e["convergence"]["seeds"]
        c = _color(n)
        lo_ev = max(h[0][0] for h in hist.values())
        hi_ev = min(h[-1][0] for h in hist.values())
        if hi_ev > lo_ev:
            grid = np.linspace(lo_ev, hi_ev, 200)
            vals = np.array([_step(h, grid) for h in hist.values()])
            ax.fill_between(grid, vals.min(axis=0), vals.max(axis=0), color=c, alpha=0.18, lw=0,
                            step="post", label="seeds' range")
        for s, h in hist.items():
            ax.step([r[0] for r in h], [r[1] for r in h], where="post", color=c, lw=0.9, alpha=0.8)
            conv = e["stopped"].get(s) == "converged"
            ax.plot([h[-1][0]], [h[-1][1]], marker="o" if conv else "x", color=c, ms=5,
                    mfc=c if conv else "none")
        ax.axhline(e["hypervolume"], color=c, ls="--", lw=1.0, label="union front")
        ax.set_title(f"{n} ({e['algorithm']}, {len(hist)} seeds)", fontsize=9)
        ax.set_xlabel("evaluations (all stages)")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("hypervolume, fixed normalization")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Convergence: each seed's hypervolume (dot: converged, cross: stopped at the "
                 "cap)", fontsize=10)
    fig.subplots_adjust(top=0.84, bottom=0.16, wspace=0.3, left=0.06, right=0.99)
    return fig


def plot_verdict_curves(study: TuningStudy) -> Figure:
    """Each family's best value of each measure among its front points within each TV(u)
    cap (log x): the union front a line, the band between the seeds' own fronts (where the
    measure has them)."""
    caps = np.array(study.budgets.tv_caps_v)
    measures = list(MEASURE_LABELS)
    fig, axes = new_figure(1, len(measures), figsize=(3.5 * len(measures), 3.8))
    for ax, m in zip(axes, measures, strict=True):
        vals: list[float | None] = []
        for n in [f for f in ALL_CONTROLLERS if f in study.families]:  # JSON sorts the keys
            cur = study.families[n].curves[m]
            c = _color(n)
            ax.plot(caps, _nan(cur.union), color=c, marker=".", lw=1.4, label=n)
            vals += list(cur.union)
            if cur.low is not None and cur.high is not None:
                ax.fill_between(caps, _nan(cur.low), _nan(cur.high), color=c, alpha=0.2, lw=0)
                vals += list(cur.low) + list(cur.high)
        log_axis(ax, "x", list(caps))
        ax.set_xlim(caps[0] / 1.3, caps[-1] * 1.3)
        log_axis(ax, "y", vals)
        ax.set_xlabel("TV(u) cap (V)")
        ax.set_ylabel(MEASURE_LABELS[m])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Verdict curves: the best within each TV(u) cap. Line: union front; band: the "
                 "seeds' own fronts (tuned measures only); settling and held-out worst IAE from "
                 "the held-out runs, TV(u) their fresh-noise mean", fontsize=9)
    fig.subplots_adjust(top=0.86, bottom=0.15, wspace=0.35, left=0.05, right=0.99)
    return fig


def plot_out_of_sample(tuning: Mapping[str, Any], fail_pct: float) -> Figure:
    """Per family: each front point's worst IAE on its tuning plants against the held-out
    plants (top; ringed where a held-out plant failed), and its held-out failed plants
    against its fresh-noise TV(u) (bottom, with the noise seeds' spread); ``fail_pct`` is
    the failure line (% of the reference), for the title."""
    names = families_of(tuning)
    fig, axes = new_figure(2, len(names), figsize=(3.4 * len(names), 6.6), squeeze=False)
    for j, n in enumerate(names):
        e = tuning["families"][n]
        c = _color(n)
        tuned = [p["objectives"] for p in e["front"]]
        held = [v["objectives"] for v in e["validation"]["front"]]
        ax = axes[0][j]
        x = _nan([t["worst_iae_rad"] for t in tuned])
        y = _nan([h.get("worst_iae_rad") for h in held])
        fail = np.array([(h.get("failed_plants") or 0) > 0 for h in held])
        ax.scatter(x, y, s=10, color=c, alpha=0.7)
        if fail.any():
            ax.scatter(x[fail], y[fail], s=40, facecolor="none", edgecolor="#c0392b", lw=1.0,
                       label="a held-out plant failed")
            ax.legend(fontsize=7, loc="upper left")
        both = [v for v in np.concatenate([x, y]) if math.isfinite(v) and v > 0]
        if both:
            lo, hi = min(both), max(both)
            ax.plot([lo, hi], [lo, hi], color="black", lw=0.7, ls=":")
        log_axis(ax, "x", list(x))
        log_axis(ax, "y", list(y))
        ax.set_title(f"{n}: {len(tuned)} front points", fontsize=9)
        ax.set_xlabel(f"worst IAE, {e['plants']['tuned_on']} tuning plants (rad)")
        ax.grid(True, which="both", alpha=0.3)
        ax = axes[1][j]
        tv = _nan([h.get("tv_u_noise_v") for h in held])
        sd = _nan([h.get("tv_u_noise_std_v") for h in held])
        nf = _nan([h.get("failed_plants") for h in held])
        ax.errorbar(tv, nf, xerr=sd, fmt="o", ms=3, color=c, ecolor=c, elinewidth=0.8, alpha=0.7)
        log_axis(ax, "x", list(tv))
        ax.set_yscale("symlog", linthresh=1.0)
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.set_ylim(-0.5, 1.6 * max(1.0, float(np.nanmax(nf, initial=0.0))))
        ax.set_xlabel("TV(u), mean over the noise seeds (V)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"worst IAE, {tuning['families'][names[0]]['validation']['plants']} "
                          "held-out plants (rad)")
    axes[1][0].set_ylabel("held-out plants failed")
    fig.suptitle("Out of sample: tuned against held-out worst IAE (dotted: equal), and the "
                 f"held-out failures (final error above {fail_pct:g} % of the reference, or "
                 "the run left its bounds)", fontsize=9)
    fig.subplots_adjust(top=0.92, hspace=0.32, wspace=0.3, left=0.06, right=0.99)
    return fig
