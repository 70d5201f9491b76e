"""The adaptive law's variants: wind-up, projection, sigma-modification (``adaptation.json``)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...analysis.metrics import compute_metrics
from ...controllers import AdaptationGains, AdaptiveDsc
from ...estimation.noise import SETTLE_BAND
from ...model.scenarios import SCENARIOS, Scenario
from ...run import Run
from ...tables import format_number, markdown_table
from ..figures import new_figure
from .base import (
    REALISTIC_NOISE,
    TORQUE_STEP_S,
    Page,
    Runs,
    Study,
    StudyRun,
    config,
    noise_words,
    time_to_stay_within,
)

__all__ = ["ADAPTATION_VARIANTS", "STUDY", "AdaptationRow", "AdaptationStudy", "label_slug",
           "long_case"]

ADAPTATION_VARIANTS: dict[str, AdaptationGains] = {
    "gated (default)": AdaptationGains(),
    "paper law (no gate)": AdaptationGains(gate_rad_s=math.inf),
    "gated + projection [-3, 0] N m": AdaptationGains(torque_min_nm=-3.0, torque_max_nm=0.0),
    "gated + sigma-mod 1/s": AdaptationGains(sigma_1_s=1.0),
    "no gate + projection [-3, 0] N m": AdaptationGains(gate_rad_s=math.inf, torque_min_nm=-3.0,
                                                         torque_max_nm=0.0),
}


@dataclass(frozen=True)
class AdaptationRow:
    """One variant of the adaptive law in the adaptation study."""

    run: str
    variant: str
    noisy: bool
    startup_overshoot_pct: float
    torque_hat_min_nm: float
    torque_hat_late_mean_nm: float
    torque_hat_late_std_nm: float
    torque_hat_late_drift_nm_s: float
    time_to_5pct_s: float | None
    final_error_pct: float
    peak_deviation_rad_s: float


@dataclass(frozen=True, kw_only=True)
class AdaptationStudy:
    """The adaptation product (``reports/data/adaptation.json``): its rows and the late
    window (s) of the estimate's mean, spread and drift."""

    LATE_WINDOW_S: ClassVar[tuple[float, float]] = (3.0, 4.0)
    STEP_S: ClassVar[float] = TORQUE_STEP_S
    """The torque step, from which the estimate's time to 5 % (`SETTLE_BAND`) counts."""

    rows: tuple[AdaptationRow, ...] = ()
    late_window_s: tuple[float, float] = LATE_WINDOW_S


def label_slug(text: str) -> str:
    """A variant's label as a file stem."""
    return "".join(ch if ch.isalnum() else "-" for ch in text.lower()).strip("-").replace("--", "-")


def long_case(noisy: bool) -> Scenario:
    """The adaptive law's case: ``torque-step`` run to the end of the late window (seed 2),
    clean or with realistic noise (the gamma sweep runs the clean one too)."""
    duration = AdaptationStudy.LATE_WINDOW_S[1]
    return dataclasses.replace(SCENARIOS["torque-step"],
                               name=f"torque-step-{duration:g}s-{'noisy' if noisy else 'clean'}",
                               duration_s=duration, seed=2, **(REALISTIC_NOISE if noisy else {}))


def runs() -> list[StudyRun]:
    """Adaptive-DSC variants on `long_case`, clean and with realistic noise."""
    out = []
    for noise in (False, True):
        sc = long_case(noise)
        for label, gains in ADAPTATION_VARIANTS.items():
            out.append(StudyRun(f"studies/adaptation/{sc.name}/{label_slug(label)}.mcap",
                                config(sc, AdaptiveDsc(adaptive=gains))))
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> AdaptationStudy:
    """Estimate drift and tracking per adaptive-law variant, clean and noisy."""
    rows = []
    labels = {label_slug(k): k for k in ADAPTATION_VARIANTS}
    late0, step = AdaptationStudy.LATE_WINDOW_S[0], AdaptationStudy.STEP_S
    for rel in sorted(runs):
        run = runs[rel]
        t, th, tq = run["t_s"], run["torque_hat_nm"], run["torque_nm"]
        m = compute_metrics(run)
        late = t >= late0
        t5 = time_to_stay_within(t, th, tq, step)
        rows.append(AdaptationRow(
            run=rel,
            variant=labels[Path(rel).stem],
            noisy="noisy" in run.scenario.name,
            startup_overshoot_pct=m.segments[0].overshoot_pct,
            torque_hat_min_nm=float(np.min(th)),
            torque_hat_late_mean_nm=float(np.mean(th[late])),
            torque_hat_late_std_nm=float(np.std(th[late])),
            torque_hat_late_drift_nm_s=float(np.polyfit(t[late], th[late], 1)[0]),
            time_to_5pct_s=t5,
            final_error_pct=m.final_error_pct,
            peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s,
        ))
    return AdaptationStudy(rows=tuple(rows))


def plot_adaptation(runs: Mapping[str, Run]) -> Figure:
    """The torque estimate of each adaptive-law variant, clean and with realistic noise."""
    labels = {label_slug(k): k for k in ADAPTATION_VARIANTS}
    fig, axes = new_figure(3, 1, figsize=(9, 9.5), sharex=True)
    first = next(iter(runs.values()))
    for rel, run in sorted(runs.items()):
        stem = Path(rel).stem
        noisy = "noisy" in run.scenario.name
        if stem.startswith("paper-law"):
            # Its oscillation spans tens of N m: a panel of its own, at full scale.
            ax = axes[2]
            ax.plot(run["t_s"], run["torque_hat_nm"], lw=0.8, color="C3" if noisy else "C0",
                    label=f"{labels.get(stem, stem)}, {'noisy' if noisy else 'clean'}: T̂_L")
            continue
        ax = axes[1] if noisy else axes[0]
        ax.plot(run["t_s"], run["torque_hat_nm"], lw=1.0, label=labels.get(stem, stem))
    for ax, title in zip(axes[:2], ("clean measurements (the gated variants coincide; projection "
                                    "never acts with the gate)",
                                    noise_words(**REALISTIC_NOISE)), strict=True):
        ax.plot(first["t_s"], first["torque_nm"], color="k", lw=1.5, label="true T_L")
        ax.set_ylim(-3.2, 0.2)
        ax.set_title(title, fontsize=9)
    axes[2].plot(first["t_s"], first["torque_nm"], color="k", lw=1.5, label="true T_L")
    axes[2].set_title("the paper's law (adapting on every error), full scale: it never settles",
                      fontsize=9)
    for ax in axes:
        ax.set_ylabel("torque estimate (N m)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def _findings(rows: tuple[AdaptationRow, ...]) -> str:
    """What the adaptation table shows, in words, from its own rows."""
    by = {(r.noisy, r.variant): r for r in rows}
    try:
        g, gp = by[(True, "gated (default)")], by[(True, "gated + projection [-3, 0] N m")]
        gs, np_ = by[(True, "gated + sigma-mod 1/s")], by[(False, "no gate + projection [-3, 0] N m")]
        gc, sc = by[(False, "gated (default)")], by[(False, "gated + sigma-mod 1/s")]
    except KeyError:
        return ""

    def fields(r: AdaptationRow) -> list[float]:
        return [r.torque_hat_late_mean_nm, r.torque_hat_late_std_nm, r.final_error_pct,
                r.startup_overshoot_pct]

    same = all(a == b or (math.isnan(a) and math.isnan(b))  # None == None in the JSON
               for a, b in zip(fields(g), fields(gp), strict=True))
    return (
        ("With the gate, projection never acts: its rows equal the gated default's. "
         if same else "")
        + f"Without the gate, projection stops the wind-up at its bound "
        f"({format_number(np_.torque_hat_min_nm, '.3g')} N m) but leaves "
        f"{format_number(np_.startup_overshoot_pct, '.3g')} % "
        f"start-up overshoot. Over these {AdaptationStudy.LATE_WINDOW_S[1]:g} s, "
        "sigma-modification (sigma = 1 1/s) changes the "
        f"noisy estimate's drift from {format_number(g.torque_hat_late_drift_nm_s, '.3g')} to "
        f"{format_number(gs.torque_hat_late_drift_nm_s, '.3g')} N m/s and its spread from "
        f"{format_number(g.torque_hat_late_std_nm, '.3g')} to {format_number(gs.torque_hat_late_std_nm, '.3g')} N m: "
        "nothing measurable; the gated law shows no drift to bound in this window. It costs "
        f"a bias: the clean estimate ends at {format_number(sc.torque_hat_late_mean_nm, '.3g')} N m, not "
        f"{format_number(gc.torque_hat_late_mean_nm, '.3g')}. The paper law's drift column is a line "
        "fitted through its oscillation (std above 12 N m) and means nothing."
    )


def section(product: AdaptationStudy, page: Page) -> str:
    """The adaptive law's section: the figure, the table and what it shows."""
    fig = page.figure(plot_adaptation(dict(page.runs(runs()).items())), "adaptation.png")
    a, b = product.late_window_s
    rows = [["noisy" if r.noisy else "clean", r.variant,
             *(format_number(x, ".3g") for x in (
                 r.startup_overshoot_pct, r.torque_hat_min_nm, r.time_to_5pct_s,
                 r.torque_hat_late_mean_nm, r.torque_hat_late_std_nm,
                 r.torque_hat_late_drift_nm_s, r.final_error_pct))]
            for r in sorted(product.rows, key=lambda r: (r.noisy, r.variant))]
    return "\n".join([
        f"## {STUDY.title}",
        "",
        f"Adaptive DSC on `torque-step` extended to {b:g} s, clean and with realistic noise "
        f"({noise_words(**REALISTIC_NOISE)}). The paper's law adapts on every error and "
        "winds the estimate up during the start-up transient; gating (adapt only while "
        "|x1| < 1 rad/s) is the default remedy. Projection bounds the estimate; "
        "sigma-modification leaks it towards the nominal torque, meant to bound drift under "
        "noise at the price of a bias (here the 0.7 N m step is not fully learnt).",
        "",
        f"![adaptation]({fig})",
        "",
        markdown_table(["measurements", "variant", "start-up overshoot (%)", "min estimate (N m)",
                        f"time to {100 * SETTLE_BAND:g} % (s)", f"mean {a:g}-{b:g} s (N m)", f"std {a:g}-{b:g} s (N m)",
                        f"drift {a:g}-{b:g} s (N m/s)", "final error (%)"], rows),
        "",
        _findings(product.rows),
        "",
    ])


STUDY = Study(name="adaptation",
              title="The adaptive law: wind-up, projection, sigma-modification",
              product=AdaptationStudy, runs=runs, compute=compute, section=section)
