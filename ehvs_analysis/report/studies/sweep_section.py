"""The robustness sweep's section: figures from its Parquet file, text from ``sweep.json``
(the write stage of `sweep`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...palette import CONTROLLER_COLORS
from ...tables import format_number, markdown_table
from ..figures import new_figure
from .base import Page
from .sweep_product import (
    CONTROLLERS,
    LIMITS,
    PARAM_LABELS,
    SWEEP_DIR,
    TITLE,
    Share,
    SobolIndex,
    SweepRuns,
    SweepStudy,
    by_controller,
    columns,
)

__all__ = ["WORST_COLUMNS", "section", "share_text", "top_total"]


def _plot_distributions(per: dict[str, dict[str, np.ndarray]]) -> Any:
    fig, axes = new_figure(2, 2, figsize=(9, 6.5))
    for ax, (key, (text, lim)) in zip(axes.ravel(), LIMITS.items(), strict=True):
        data = {c: rows[key].astype(float)[rows["status"] == "ok"] for c, rows in per.items()}
        allv = np.concatenate([v[np.isfinite(v)] for v in data.values()])
        lo, hi = float(np.min(allv)), float(np.max(allv))
        log = key == "final_error_pct"
        if log:
            lo = max(lo, 1e-12)
            bins = np.geomspace(lo, max(hi, lo * 10), 40)
            ax.set_xscale("log")
        else:
            # The few plants far out (a lost loop) go into the last bin, so that the bulk
            # and the limit stay readable.
            hi = min(hi, max(3.0 * lim, float(np.quantile(allv, 0.99))))
            bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 40)
            ax.set_xlim(lo, hi)
        for c, v in data.items():
            ax.hist(np.clip(v[np.isfinite(v)], bins[0], bins[-1]), bins=bins, histtype="step",
                    color=CONTROLLER_COLORS[c], label=c)
        ax.axvline(lim, color="k", ls="--", lw=1)
        ax.set_title(text, fontsize=9)
        ax.set_ylabel("plants")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def top_total(sobol: dict[str, dict[str, SobolIndex]], output: str = "iae", k: int = 2) -> list[str]:
    """The ``k`` parameters of largest total-order index of ``output`` (one controller)."""
    tot = {p: ix.total.value for p, ix in sobol[output].items()}
    return sorted(tot, key=lambda p: (-(tot[p] if math.isfinite(tot[p]) else -1.0), p))[:k]


def _plot_map(per: dict[str, dict[str, np.ndarray]], data: SweepStudy,
              ) -> tuple[Any, dict[str, list[str]]]:
    from matplotlib.colors import LogNorm

    fig, axes = new_figure(1, 3, figsize=(12, 4), layout="constrained")
    top = {}
    iae = np.concatenate([r["iae"].astype(float) for r in per.values()])
    iae = iae[np.isfinite(iae) & (iae > 0)]
    norm = LogNorm(vmin=float(iae.min()), vmax=float(iae.max()))
    sc = None
    for ax, (c, rows) in zip(axes, per.items(), strict=True):
        best = top_total(data.sobol[c])
        top[c] = best
        ok = rows["status"] == "ok"
        sc = ax.scatter(rows[best[0]][ok].astype(float), rows[best[1]][ok].astype(float),
                        c=rows["iae"][ok].astype(float), s=6, norm=norm, cmap="viridis")
        for outcome, marker in (("stall", "x"), ("limit-cycle", "+"), ("diverged", "s")):
            sel = rows["outcome"].astype(str) == outcome
            if np.any(sel):
                ax.scatter(rows[best[0]][sel].astype(float), rows[best[1]][sel].astype(float),
                           marker=marker, color="r", s=24, label=outcome)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
        ax.set_xlabel(PARAM_LABELS[best[0]], fontsize=8)
        ax.set_ylabel(PARAM_LABELS[best[1]], fontsize=8)
        ax.set_title(c, fontsize=10)
    fig.colorbar(sc, ax=list(axes), shrink=0.9, label="IAE (rad)")
    return fig, top


def share_text(s: Share) -> str:
    """``77.3 % (74.7-79.8)``: a share and its 95 % interval, in %."""
    return f"{100 * s.value:.1f} % ({100 * s.lo:.1f}-{100 * s.hi:.1f})"


def _index_text(s: Share) -> str:
    if not math.isfinite(s.value):
        return "–"
    return (f"{format_number(s.value, '.2f')} ({format_number(s.lo, '.2f')}-"
            f"{format_number(s.hi, '.2f')})")


WORST_COLUMNS = (
    ("scenario.torque_steps:value", "T_L after N m", 1.0),
    ("plant.supply_pressure_pa", "P_s MPa", 1e-6),
    ("plant.valve_gain_m2_v", "K_sv 1e-7 m^2/V", 1e7),
    ("plant.leakage_m5_n_s", "C_L 1e-12 m^5/(N s)", 1e12),
    ("plant.bulk_modulus_pa", "beta GPa", 1e-9),
    ("plant.inertia_kg_m2", "J 1e-3 kg m^2", 1e3),
    ("plant.valve_time_constant_s", "tau_v ms", 1e3),
)
"""The worst-plant table's parameter columns: every varied parameter, scaled."""


def section(data: SweepStudy, page: Page) -> str:
    """The report's robustness-sweep section from the sweep product (`SweepStudy`, read
    back from ``sweep.json``) and, for the figures, the results table."""
    per = by_controller(columns(page.runs([SweepRuns()])[SWEEP_DIR]))
    dist = page.figure(_plot_distributions(per), "sweep-distributions.png")
    fig, top = _plot_map(per, data)
    fmap = page.figure(fig, "sweep-map.png")
    ranges = []
    for key, r in data.ranges.items():
        label = PARAM_LABELS.get(key, PARAM_LABELS.get(f"{key}:value", key))
        ranges.append(f"{label} {r.dist} {format_number(r.low, '.3g')} to {format_number(r.high, '.3g')}")
    limits = list(LIMITS)
    rows = [[c, *(share_text(data.fractions[c][k]) for k in limits),
             share_text(data.fractions[c]["all"]), share_text(data.fractions[c]["all_but_overshoot"]),
             f"{data.status[c].failed}"] for c in CONTROLLERS]
    heads = ["controller", *(LIMITS[k][0] for k in limits), "all four", "all but overshoot",
             "failed runs"]
    os_pid = data.quantiles["pid"]["seg0.overshoot_pct"]
    params = [p for p in PARAM_LABELS if p in data.correlation["pid"]]
    sens = [[PARAM_LABELS[p], *(cell for c in CONTROLLERS for cell in (
        format_number(data.correlation[c][p].spearman, "+.2f"),
        format_number(data.correlation[c][p].prcc, "+.2f"),
        _index_text(data.sobol[c]["iae"][p].total)))] for p in params]
    sens_heads = ["parameter", *(f"{c} {h}" for c in CONTROLLERS
                                 for h in ("Spearman", "PRCC", "Sobol total"))]
    first_sum = {c: sum(ix.first.value for ix in data.sobol[c]["iae"].values()
                        if math.isfinite(ix.first.value)) for c in CONTROLLERS}
    worst = [[c, w.sample, w.outcome + (f" ({w.outcome_cause})" if w.outcome_cause else ""),
              format_number(w.iae, ".3g"), format_number(w.final_error_pct, ".3g"),
              *(format_number(w.params[k] * scale, ".3g") for k, _, scale in WORST_COLUMNS)]
             for c in CONTROLLERS for w in data.worst[c]]
    claims = [[c.claim, c.rule, share_text(c.fraction), c.note or ""] for c in data.claims]
    return "\n".join([
        f"## {TITLE}",
        "",
        f"`ehvs sweep` over {data.samples} plants (scrambled Sobol, seed {data.seed}) of "
        "the plausible plant set (docs/model.md), each run with PID, DSC and adaptive DSC on "
        f"the torque-step case ({data.runs} runs); the controllers keep their nominal design "
        "model. Ranges "
        f"(independent): {'; '.join(ranges)}. The spec is "
        "`reports/data/robustness-sweep.toml`; `ehvs sweep reports/data/robustness-sweep.toml "
        "--out DIR` gives the same rows.",
        "",
        "Share of the plants where each controller meets each part of the specification "
        "(final |error| in % of the reference; 2 % settling of the start-up step; peak "
        "|omega - ref| after the torque step, 1 rad/s being 2.5 % of 40 rad/s), with its "
        "Wilson 95 % interval. The shares hold for the plausible set as drawn: each parameter "
        "independent, uniform (leakage log-uniform) within docs/model.md's ranges; another "
        "distribution over the same ranges gives other shares (the next section shows them "
        "with every range shrunk to its middle half). The Sobol design spreads the plants more "
        "evenly than independent draws, so the intervals are conservative.",
        "",
        markdown_table(heads, rows),
        "",
        "\"All four\" is decided for PID by the 10 % overshoot rule, which its tuning never "
        "aims at: the PI is designed for a 60 deg phase margin, and its start-up overshoots "
        f"{format_number(os_pid.p5, '.3g')}-{format_number(os_pid.p95, '.3g')} % (5-95 %) on "
        "these plants; \"all but overshoot\" judges the other three parts alone.",
        "",
        f"![distributions]({dist})",
        "",
        "Sensitivity of each controller's IAE to each parameter: Spearman's rank correlation "
        "and the partial rank correlation (PRCC) over the sweep's finished runs (monotone "
        "association, signed), and the total-order Sobol index with its bootstrap 95 % "
        "interval (the share of the IAE's variance that involves the parameter, alone or "
        "with others; from the pick-freeze design of `nox -s sensitivity` over the same "
        "ranges, committed in `reports/data/sobol.json`). The first-order indices sum to "
        + "; ".join(f"{c} {format_number(first_sum[c], '.2f')}" for c in CONTROLLERS)
        + ": where the sum is far below 1 the variance comes from interactions (a few tail "
        "plants, next section), which a rank correlation cannot show. The map shows each "
        "controller's IAE over its two parameters of largest Sobol total "
        f"({'; '.join(f'{c}: ' + ', '.join(PARAM_LABELS[p] for p in top[c]) for c in CONTROLLERS)}).",
        "",
        markdown_table(sens_heads, sens),
        "",
        f"![map]({fmap})",
        "",
        "The worst plants per controller (diverged first, then the largest IAE; "
        "`ehvs sweep ... --worst K` writes their runs), with each run's outcome and every "
        "varied parameter:",
        "",
        markdown_table(["controller", "sample", "outcome", "IAE rad", "final err %",
                        *(h for _, h, _ in WORST_COLUMNS)], worst),
        "",
        "The paper's claims that the torque-step case can judge, each as the share of the "
        "plants where it holds (all three controllers on the same plant; Wilson 95 %); "
        "settling and rise are judged apart:",
        "",
        markdown_table(["claim", "rule", "holds on", "note"], claims),
        "",
    ])
