"""Chattering: the paper's sign() against sat()/tanh() boundary layers (``chattering.json``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from matplotlib.figure import Figure

from ...analysis.metrics import compute_metrics
from ...controllers import Dsc, DscGains
from ...model.scenarios import SCENARIOS
from ...run import Run
from ...tables import format_number, markdown_table
from ..figures import new_figure
from .base import REALISTIC_NOISE, Page, Runs, Study, StudyRun, config, noise_words

__all__ = ["STUDY", "ChatteringRow", "ChatteringStudy"]

SWITCHINGS = ("sign", "sat", "tanh")
FIGURE_WINDOW_S = (0.5, 0.52)
"""The 20 ms the figure shows."""


@dataclass(frozen=True)
class ChatteringRow:
    """One switching function's run in the chattering study (SI units, % where named)."""

    run: str
    scenario: str
    switching: str
    phi_1_rad_s: float
    u_total_variation_v: float
    u_tv_steady_v_per_s: float
    omega_ripple_pp_rad_s: float
    omega_rms_error_steady_rad_s: float
    overshoot_pct: float
    final_error_pct: float
    saturated_fraction: float


@dataclass(frozen=True, kw_only=True)
class ChatteringStudy:
    """The chattering product (``reports/data/chattering.json``): its rows and the steady
    window (s) of the ripple and RMS figures (TV(u) steady: from its start to the end)."""

    STEADY_WINDOW_S: ClassVar[tuple[float, float]] = (0.5, 1.0)
    NOISE: ClassVar[dict[str, float]] = {"omega_noise_std_rad_s": 0.05,
                                         "pressure_noise_std_pa": 2e4}
    """The noisy case's measurement noise (`Scenario` fields), milder than the realistic."""
    PROTOTYPE_LAYER: ClassVar[dict[str, float]] = {
        "k1_rad_s2": 400.0, "phi_1_rad_s": 2.0, "tau_1_s": 2e-3, "tau_2_s": 1e-3,
        "k2_pa_s": 2e8, "phi_2_pa": 2e5}
    """The first prototype's wide layer (`DscGains` fields; docs/model.md), ``dsc-sat-wide``."""

    rows: tuple[ChatteringRow, ...] = ()
    steady_window_s: tuple[float, float] = STEADY_WINDOW_S


def runs() -> list[StudyRun]:
    """DSC with sign(), sat() and tanh() on ``constant`` and on noisy ``torque-step``.

    Also the prototype's wide layer (phi_1 = 2 rad/s) under noise, since the
    default narrow layer trades noise sensitivity for the torque-step error.
    """
    out = []
    noisy = dataclasses.replace(SCENARIOS["torque-step"], name="torque-step-noisy",
                                **ChatteringStudy.NOISE, seed=1)
    for sc in (SCENARIOS["constant"], noisy):
        for sw in SWITCHINGS:
            out.append(StudyRun(f"studies/chattering/{sc.name}/dsc-{sw}.mcap",
                                config(sc, Dsc(dsc=DscGains(switching=sw)))))
        out.append(StudyRun(f"studies/chattering/{sc.name}/dsc-sat-wide.mcap",
                            config(sc, Dsc(dsc=DscGains(**ChatteringStudy.PROTOTYPE_LAYER)))))
    return out


def _tv_after(run: Run, t0: float) -> float:
    u = run["u_v"][run["t_s"] >= t0]
    return float(np.sum(np.abs(np.diff(u))))


def compute(runs: Runs, done: Mapping[str, Any]) -> ChatteringStudy:
    """Total variation of u, ripple of omega in steady state, per switching function."""
    t0, t1 = ChatteringStudy.STEADY_WINDOW_S
    rows = []
    for rel in sorted(runs):
        run = runs[rel]
        m = compute_metrics(run)
        t = run["t_s"]
        steady = (t >= t0) & (t < t1)
        e = run["omega_rad_s"][steady] - run["omega_ref_rad_s"][steady]
        g = run.controller.dsc
        rows.append(ChatteringRow(
            run=rel,
            scenario=run.scenario.name,
            switching=g.switching,
            phi_1_rad_s=g.phi_1_rad_s,
            u_total_variation_v=m.u_total_variation_v,
            u_tv_steady_v_per_s=_tv_after(run, t0) / (t[-1] - t0),
            omega_ripple_pp_rad_s=float(np.ptp(e)),
            omega_rms_error_steady_rad_s=float(np.sqrt(np.mean(e * e))),
            overshoot_pct=m.segments[0].overshoot_pct,
            final_error_pct=m.final_error_pct,
            saturated_fraction=m.saturated_fraction,
        ))
    return ChatteringStudy(rows=tuple(rows))


def plot_chattering(runs: dict[str, Run]) -> Figure:
    """u and speed error in a steady 20 ms window for each switching function, noise-free
    (left) and with measurement noise (right)."""
    fig, axes = new_figure(2, 2, figsize=(11, 6), sharex="col")
    styles = {"dsc-sign": ("-", 1.0), "dsc-sat": ("-", 1.4), "dsc-tanh": ("--", 1.2),
              "dsc-sat-wide": (":", 1.6)}
    scenarios = sorted({run.scenario.name for run in runs.values()},
                       key=lambda n: (n != "constant", n))[:2]
    w0, w1 = FIGURE_WINDOW_S
    for col, scen in enumerate(scenarios):
        for rel, run in sorted(runs.items()):
            if run.scenario.name != scen:
                continue
            t = run["t_s"]
            sel = (t >= w0) & (t <= w1)
            label = Path(rel).stem
            ls, lw = styles.get(label, ("-", 1.0))
            axes[0, col].plot(t[sel], run["u_v"][sel], ls=ls, lw=lw, label=label)
            axes[1, col].plot(t[sel], (run["omega_rad_s"] - run["omega_ref_rad_s"])[sel], ls=ls,
                              lw=lw, label=label)
        noise = next(r for r in runs.values() if r.scenario.name == scen).scenario
        what = ("noise-free" if not noise.omega_noise_std_rad_s else
                f"σω {noise.omega_noise_std_rad_s:g} rad/s, "
                f"σp {noise.pressure_noise_std_pa / 1e3:g} kPa")
        axes[0, col].set_title(f"{scen}, {w0:.2f}-{w1:.2f} s ({what})", fontsize=9)
        axes[1, col].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("u (V)")
    axes[1, 0].set_ylabel("speed error (rad/s)")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def section(product: ChatteringStudy, page: Page) -> str:
    """The chattering section: the figure and the table."""
    fig = page.figure(plot_chattering(dict(page.runs(runs()).items())), "chattering.png")
    t0, t1 = product.steady_window_s
    rows = [[r.scenario, Path(r.run).stem,
             "–" if r.switching == "sign" else format_number(r.phi_1_rad_s, ".3g"),
             *(format_number(x, ".3g") for x in (
                 r.u_total_variation_v, r.u_tv_steady_v_per_s, r.omega_ripple_pp_rad_s,
                 r.omega_rms_error_steady_rad_s, 100 * r.saturated_fraction,
                 r.final_error_pct))]
            for r in product.rows]
    return "\n".join([
        f"## {STUDY.title}",
        "",
        "DSC with the paper's sign() and with sat()/tanh() boundary layers, on `constant` and "
        f"on `torque-step` with measurement noise ({noise_words(**product.NOISE)}: "
        "this section's `torque-step-noisy`, milder than the estimation section's realistic "
        f"{REALISTIC_NOISE['omega_noise_std_rad_s']:g} rad/s and "
        f"{REALISTIC_NOISE['pressure_noise_std_pa'] / 1e3:g} kPa). "
        "`dsc-sat-wide` is the first prototype's layer (docs/model.md) "
        f"(phi_1 = {product.PROTOTYPE_LAYER['phi_1_rad_s']:g} rad/s): less noise "
        "sensitivity, but a 1 rad/s error after the torque step. The figure shows "
        f"{1e3 * (FIGURE_WINDOW_S[1] - FIGURE_WINDOW_S[0]):.0f} ms; the "
        f"table's steady figures (ripple, RMS error) are over {t0:.1f}-{t1:.1f} s, TV(u) steady from "
        f"{t0:.1f} s to the end.",
        "",
        f"![chattering]({fig})",
        "",
        markdown_table(["scenario", "variant", "phi_1 (rad/s)", "TV(u) whole run (V)",
                        "TV(u) steady (V/s)", "speed ripple p-p (rad/s)", "speed RMS error (rad/s)",
                        "saturated (%)", "final error (%)"], rows),
        "",
    ])


STUDY = Study(name="chattering", title="Chattering: sign() against boundary layers",
              product=ChatteringStudy, runs=runs, compute=compute, section=section)
