"""Figures and ``reports/README.md`` from the run files and ``reports/data`` alone.

Called by the ``write`` stage of `ehvs_analysis.report`. Every number in the text
comes from a data file or a run file; the rules that turn numbers into verdicts live
in `ehvs_analysis.report.claims`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..analysis.metrics import GROWTH_RESOLUTION, RunMetrics, SegmentMetrics, growth_samples
from ..io.json_safe import from_json
from ..model.scenarios import SCENARIOS, Scenario
from ..palette import CONTROLLER_COLORS, ESTIMATOR_COLORS, REFERENCE_COLOR, TRUE_COLOR
from ..run import Run, RunConfig
from ..tables import format_number, markdown_table
from .claims import CASES, TRACK_PCT, Claim, ClaimsStudy
from .estimation_study import (
    EstimatorScores,
    InLoopEstimateScores,
    KfDscCase,
    NeesScores,
    NoiseStudy,
    SegmentScores,
    plot_estimates,
    plot_noise_study,
    read_comparison,
    read_kf_dsc,
)
from .figures import new_figure, save_png
from .studies import (
    AdaptationRow,
    AdaptationStudy,
    ChatteringStudy,
    GammaSweepStudy,
    LyapunovStudy,
    Provenance,
    RobustnessRow,
    RobustnessStudy,
    SampleRateRow,
    SampleRateStudy,
)

__all__ = ["save_figure", "write_report"]


COLORS = {**CONTROLLER_COLORS, **ESTIMATOR_COLORS, "reference": REFERENCE_COLOR, "true": TRUE_COLOR}
"""The package's colour table (`ehvs_analysis.palette`) with the figures' two black lines."""
PAPER = ("pid", "dsc", "adaptive-dsc", "kf-dsc")


def save_figure(fig: Figure, path: Path) -> str:
    """Save a figure of the report (`figures.save_png`); return its path relative to reports/."""
    return f"figures/{save_png(fig, path).name}"



def fmt(x: Any, spec: str = ".3g") -> str:
    """A number as the report's prose and tables print it (3 significant digits)."""
    return format_number(x, spec)


# ---------------------------------------------------------------------------
# Figures from run files


def _estimates_of(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Offline estimates stored beside a run (``FILE.estimates.mcap``), by topic."""
    from ..io.mcap_protobuf import read_protobuf_mcap

    est = path.with_name(path.stem + ".estimates.mcap")
    if not est.exists():
        return {}
    return read_protobuf_mcap(est).topics


LINESTYLES = {"pid": "-", "dsc": "-", "adaptive-dsc": "--", "kf-dsc": ":"}
"""dsc solid and kf-dsc dotted: the two nearly coincide and one would hide the other."""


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


def plot_case(case: str, runs: dict[str, Run], estimates: dict[str, dict[str, np.ndarray]],
              path: Path) -> str:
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
            if ctrl in ("adaptive-dsc", "kf-dsc", "dsc"):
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
    return save_figure(fig, path)


def plot_chattering(runs: dict[str, Run], path: Path) -> str:
    """u and speed error in a steady 20 ms window for each switching function, noise-free
    (left) and with measurement noise (right)."""
    fig, axes = new_figure(2, 2, figsize=(11, 6), sharex="col")
    styles = {"dsc-sign": ("-", 1.0), "dsc-sat": ("-", 1.4), "dsc-tanh": ("--", 1.2),
              "dsc-sat-wide": (":", 1.6)}
    scenarios = sorted({run.scenario.name for run in runs.values()},
                       key=lambda n: (n != "constant", n))[:2]
    for col, scen in enumerate(scenarios):
        for rel, run in sorted(runs.items()):
            if run.scenario.name != scen:
                continue
            t = run["t_s"]
            sel = (t >= 0.5) & (t <= 0.52)
            label = Path(rel).stem
            ls, lw = styles.get(label, ("-", 1.0))
            axes[0, col].plot(t[sel], run["u_v"][sel], ls=ls, lw=lw, label=label)
            axes[1, col].plot(t[sel], (run["omega_rad_s"] - run["omega_ref_rad_s"])[sel], ls=ls,
                              lw=lw, label=label)
        noise = next(r for r in runs.values() if r.scenario.name == scen).scenario
        what = ("noise-free" if not noise.omega_noise_std_rad_s else
                f"σω {noise.omega_noise_std_rad_s:g} rad/s, "
                f"σp {noise.pressure_noise_std_pa / 1e3:g} kPa")
        axes[0, col].set_title(f"{scen}, 0.50-0.52 s ({what})", fontsize=9)
        axes[1, col].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("u (V)")
    axes[1, 0].set_ylabel("speed error (rad/s)")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_lyapunov(runs: dict[str, Run], path: Path) -> str:
    """V along the DSC-family runs, with the samples where it grows marked."""
    fig, axes = new_figure(len(CASES), 1, figsize=(9, 8), sharex=False)
    for ax, case in zip(axes, CASES, strict=True):
        floors = []
        for ctrl in ("dsc", "adaptive-dsc", "kf-dsc"):
            run = runs[f"{case}/{ctrl}.mcap"]
            t, v = run["t_s"], run["lyapunov_v"]
            # Below GROWTH_RESOLUTION of its peak V is round-off (the growth test ignores
            # it too): drawn at that floor instead of as a band of noise.
            floor = GROWTH_RESOLUTION * np.nanmax(v)
            floors.append(floor)
            ax.semilogy(t, np.maximum(v, floor), color=COLORS[ctrl], lw=0.9, label=ctrl)
            grow = growth_samples(v)
            ax.plot(t[1:][grow], np.maximum(v[1:][grow], floor), "o", ms=2.5, mec="none",
                    color=COLORS[ctrl], alpha=0.8, zorder=5,
                    label=f"{ctrl}: V grows ({int(grow.sum())} samples)")
        ax.set_ylim(0.3 * min(floors), None)
        ax.set_ylabel("V (SI units)")
        ax.set_title(f"{case}: V = (x1² + x2² + x3²)/2, dots where it grows; "
                     "below 1e-9 of its peak drawn at that floor", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_adaptation(runs: dict[str, Run], path: Path) -> str:
    """The torque estimate of each adaptive-law variant, clean and with realistic noise."""
    from .studies import ADAPTATION_VARIANTS, label_slug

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
                                    "omega sigma 0.1 rad/s, p_L sigma 50 kPa"), strict=True):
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
    return save_figure(fig, path)


# ---------------------------------------------------------------------------
# Sections


def _model_section(config: RunConfig) -> str:
    p = config.params
    assumed = {"supply_pressure_pa": "assumed (typical 7-21 MPa)",
               "oil_density_kg_m3": "assumed (mineral oil)",
               "max_voltage_v": "assumed (standard servo-valve input)"}
    rows = [[f"`{f.name}`", fmt(getattr(p, f.name), ".4g"), assumed.get(f.name, "Table 1")]
            for f in dataclasses.fields(p)]
    rows.append(["T_L nominal (scenarios, controllers)", "-0.7 N m",
                 "Table 1 gives 0.7 N m; eq (4) counts T_L along the rotation, so a resisting "
                 "load is negative"])
    return "\n".join([
        "## The model",
        "",
        "Rotary hydraulic motor driven by a two-stage servo valve (paper eqs 1-7), states "
        "omega (rad/s), p_L (Pa), A_sv (m^2):",
        "",
        "```",
        "d omega/dt = -a1 omega + a2 p_L + T_L/J",
        "d p_L/dt   = -a4 omega - a5 p_L + a6 sqrt(max(P_s - p_L sign(A_sv), 0)) A_sv",
        "d A_sv/dt  = -a7 A_sv + a8 u,     |u| <= u_max",
        "```",
        "",
        "Corrections to the paper (from the model document, [`docs/model.md`](../docs/model.md), which overrides it):",
        "",
        "- the pressure equation keeps the orifice law's `sign(A_sv)` (the paper's eq 6 drops "
        "it, wrong for a closing valve); a negative radicand is clipped to 0 and counted;",
        "- J_t, J_i and J are one inertia J;",
        "- the adaptive law's Lyapunov function is V + (That_L - T_L)^2/(2 gamma) (the paper's "
        "eq 38 lacks the square); the law (40) is right with lambda = gamma;",
        "- the paper's stability argument drops the filter errors; the runs are checked "
        "numerically instead (section *Lyapunov check*).",
        "",
        markdown_table(["parameter (`PlantParams`)", "value (SI)", "source"], rows),
        "",
        "Controllers are digital at 10 kHz with zero-order hold and see only the measured "
        "omega and p_L. The valve area the DSC law needs is reconstructed from the applied "
        "voltage by the controller's own copy of the valve model (7).",
        "",
    ])


_NONE_MEANS = {"tracking_time_s": "none (kp/ki, the integral time)",
               "initial_torque_nm": "none (the DSC's nominal torque)",
               "model": "none (the true plant)"}


def _counters_paragraph(data: dict[str, Any]) -> str:
    """How often the model's guards acted, over every run of the report (docs/model.md asks)."""
    runs = from_json(Provenance, data["provenance"]).runs

    def where(key: str) -> tuple[int, list[str]]:
        hits = {rel: r.counters.get(key, 0) for rel, r in runs.items()}
        hit = sorted(rel.removesuffix(".mcap") for rel, n in hits.items() if n)
        return sum(hits.values()), hit

    def text(n: int, hit: list[str], unit: str) -> str:
        if not n:
            return f"in 0 {unit}"
        shown = ", ".join(f"`{h}`" for h in hit[:4]) + (f" and {len(hit) - 4} more"
                                                        if len(hit) > 4 else "")
        return f"in {n} {unit}, in {len(hit)} run(s): {shown}"

    clipped, floored = where("plant_radicand_clipped"), where("controller_radicand_floored")
    return (f"Over the {len(runs)} runs of this report the plant's orifice radicand "
            f"P_s - p_L sign(A_sv) was clipped at 0 {text(*clipped, 'RK4 stage evaluations (four per substep)')}, and the "
            f"DSC's eq (29) radicand was floored {text(*floored, 'samples')}.\n")


def _gain_text(v: Any, name: str = "") -> str:
    if v is None:
        return _NONE_MEANS.get(name, "none")
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return fmt(v, ".4g")


def _gains_section(configs: dict[str, RunConfig]) -> str:
    """Gains as the paper runs' stored configurations hold them."""
    def rows(obj: Any) -> list[list[str]]:
        return [[f"`{f.name}`", _gain_text(getattr(obj, f.name), f.name)]
                for f in dataclasses.fields(obj)]

    ad, pid, kf = configs["adaptive-dsc"].controller, configs["pid"].controller, configs["kf-dsc"].controller
    st = configs["pid"].settings
    parts = ["## Controllers and their gains", "",
             f"As stored in the paper runs' configurations (`run_config.json` in each run file). "
             f"Controller sample time {st.sample_time_s * 1e6:g} us, plant RK4 step "
             f"{st.substep_s * 1e6:g} us. The rationale of each default is in the gains' "
             "docstrings (`ehvs_analysis.controllers`); in short:", "",
             "- *PI*: `ehvs tune-pid`'s rule (section *Linear analysis*): 60 deg phase margin "
             "at the crossover that maximizes the integral gain with >= 6 dB gain margin. "
             "Back-calculation anti-windup with the integral time as tracking time; the paper "
             "cases never saturate, the u_max = 3 and 5 V rows of *Robustness* do.",
             "- *DSC*: from the first prototype (docs/model.md), in measured steps: the speed layer steepened "
             "(k1/phi_1 from 200 to 1333 1/s) so that the torque step's offset stays inside "
             "the 0.5 % tracking bound; k1 = 800 rad/s^2 for the start-up time; the filters "
             "and the pressure layer set on the linearized sampled loop for the PI's 60 deg "
             "phase margin at the plant input (its worst break point, the speed sensor, "
             "keeps far less: section *Linear analysis*); k2 five times larger at the same "
             "layer slope so that a 30 % supply-pressure error does not saturate the layer. Tuned on the nominal "
             "`constant` and `torque-step` cases and the linear loop; k2 was raised after the "
             "supply-pressure sweep of *Robustness* showed the prototype's value failing at "
             "+-30 %. Not tuned on the noise studies.",
             "- *Adaptive law*: gamma for a 0.12 s learning time (rate gamma phi_1/(J^2 k1) = "
             "19 1/s), gated at |x1| < 1 rad/s against start-up wind-up.", ""]
    for title, obj in (("DSC (`dsc.*`)", ad.dsc), ("adaptive law (`adaptive.*`)", ad.adaptive),
                       ("PID (`pid.*`, tuned by `ehvs tune-pid`)", pid.pid),
                       ("in-loop Kalman filter of kf-dsc (`kalman.*`)", kf.kalman)):
        parts += [f"**{title}**", "", markdown_table(["field", "value"], rows(obj)), ""]
    return "\n".join(parts)


def _claims_section(data: dict[str, Any]) -> str:
    claims = from_json(ClaimsStudy, data["claims"]).claims
    rows = []
    for c in claims:
        rows.append([c.claim, f"**{c.verdict}**", c.rule, _claim_numbers(c)])
    return "\n".join([
        "## The paper's claims",
        "",
        "One row per claim; the verdict follows from the rule and the numbers shown "
        "(all from `reports/data/`). The DSC judged here is the paper's design as this "
        "project runs it: sat() boundary layers instead of sign() (section *Chattering* has "
        "sign()), a floored radicand in eq (29), the valve area reconstructed from the "
        "applied voltage, and the adaptive law gated (the paper's ungated law has its own "
        "row). \"PID\" in the claims is the tuned PI (kd = 0) of section *Linear analysis*; "
        "the notes below the table compare against the tuner's PID form too. The paper "
        "cases are noise-free: the controllers' measurements equal the truth there.",
        "",
        markdown_table(["claim", "verdict", "rule", "numbers"], rows),
        "",
        *[f"- *{c.claim}* {c.note}" for c in claims if c.note],
        "",
    ])


def _claim_numbers(c: Claim) -> str:
    """The numbers column: the figures the claim's rule read, by the shape of its numbers."""
    n = c.numbers
    if "worst_run" in n and "worst_final_error_pct" in n:
        return f"worst: {n['worst_run']} at {fmt(n['worst_final_error_pct'])} %"
    if "worst_run" in n and "final_error_pct" in n:
        return (f"worst: {n['worst_run']} at {fmt(n['final_error_pct'][n['worst_run']])} %, "
                f"all {len(n['final_error_pct'])} runs finite")
    for key, what in (("settling_ratio_pid_to_dsc", "settling_s"), ("rise_ratio_pid_to_dsc",
                                                                      "rise_s")):
        if key in n:
            ratios = n[key].values()
            pairs = "; ".join(f"{k}: {fmt(v[what][0])} vs {fmt(v[what][1])} s"
                              for k, v in n["steps"].items() if k.endswith("/dsc"))
            return (f"PID/DSC {fmt(min(ratios))} to {fmt(max(ratios))} over "
                    f"{len(n[key])} pairs; " + pairs)
    if "overshoot_pct" in n:
        return "; ".join(f"{k}: {fmt(v[0])} vs {fmt(v[1])} %" for k, v in n["overshoot_pct"].items()
                         if k.endswith("/dsc"))
    if "recovery_time_s" in n:
        return ", ".join(f"{k} {'never' if v is None else fmt(v) + ' s'}"
                         for k, v in n["recovery_time_s"].items())
    if "by_gamma" in n:
        return "; ".join(f"gamma {g}: overshoot {fmt(r['startup_overshoot_pct'])} %, final "
                         f"{fmt(r['final_error_pct'])} %, tau {fmt(r['learning_time_constant_s'])} s"
                         f" ({'passes' if n['passes'][g] else 'fails'})"
                         for g, r in n["by_gamma"].items())
    if "paper_law" in n:
        p = n["paper_law"]
        return (f"start-up overshoot {fmt(p['startup_overshoot_pct'])} %, estimate down to "
                f"{fmt(p['torque_hat_min_nm'])} N m, final error {fmt(p['final_error_pct'])} %, "
                f"peak deviation {fmt(p['peak_deviation_rad_s'])} rad/s")
    if "rms_error_pct" in n:
        return (f"RMS error {fmt(n['rms_error_pct'])} % ({fmt(n['omega_rms_error_steady_rad_s'])} "
                f"rad/s), ripple {fmt(n['omega_ripple_pp_rad_s'])} rad/s p-p, TV(u) "
                f"{fmt(n['u_total_variation_v'])} V, {fmt(100 * n['saturated_fraction'])} % "
                f"saturated, final error {fmt(n['final_error_pct'])} %")
    if "peak_deviation_rad_s" in n:
        p = n["peak_deviation_rad_s"]
        return (", ".join(f"{k} {fmt(v)} rad/s" for k, v in p.items())
                + f" (PID/adaptive = {fmt(n['ratio_pid_to_adaptive'])})")
    if "final_torque_hat_nm" in n:
        s = n["steady_state_error_rad_s"]
        return (f"That_L = {fmt(n['final_torque_hat_nm'], '.4g')} N m, within 5 % after "
                f"{fmt(n['time_to_5pct_s'])} s; steady error {fmt(s['adaptive-dsc'])} rad/s "
                f"vs DSC {fmt(s['dsc'])} rad/s")
    if "dva_dt_positive_fraction" in n:
        return ", ".join(f"{k}: {fmt(100 * v)} %" for k, v in n["dva_dt_positive_fraction"].items())
    if "dv_dt_positive_fraction" in n:
        return ", ".join(f"{k}: {fmt(100 * v)} %" for k, v in n["dv_dt_positive_fraction"].items())
    return ""


def _recovery_text(s: SegmentMetrics) -> str:
    if s.kind != "torque":
        return "–"
    v = s.recovery_10pct_s
    return "never" if math.isnan(v) else fmt(v)


def _case_section(case: str, data: dict[str, Any], fig: str) -> str:
    metrics = {ctrl: from_json(RunMetrics, data["metrics"][f"{case}/{ctrl}.mcap"])
               for ctrl in PAPER}
    rows = []
    for ctrl, m in metrics.items():
        for s in m.segments:
            rows.append([
                ctrl, f"{fmt(s.start_s)} s {s.kind}", fmt(s.rise_time_s),
                fmt(s.overshoot_pct), fmt(s.settling_time_s),
                fmt(s.steady_state_error_rad_s), fmt(s.peak_deviation_rad_s),
                _recovery_text(s),
            ])
    per_run = [[ctrl, fmt(m.iae), fmt(m.ise), fmt(m.itae),
                fmt(m.u_total_variation_v), fmt(m.u_max_abs_v),
                fmt(100 * m.saturated_fraction), fmt(m.final_error_pct)]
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
        markdown_table(["controller", "segment", "rise 10-90 % (s)", "overshoot (%)", "settling 2 % (s)",
                "steady error (rad/s)", "peak deviation (rad/s)",
                "recovery to 10 % of peak (s)"], rows),
        "",
        markdown_table(["controller", "IAE", "ISE", "ITAE", "TV(u) (V)", "max |u| (V)", "saturated (%)",
                "final error (%)"], per_run),
        "",
    ])


def _chattering_section(data: dict[str, Any], fig: str) -> str:
    rows = [[r.scenario, Path(r.run).stem,
             "–" if r.switching == "sign" else fmt(r.phi_1_rad_s),
             fmt(r.u_total_variation_v), fmt(r.u_tv_steady_v_per_s),
             fmt(r.omega_ripple_pp_rad_s), fmt(r.omega_rms_error_steady_rad_s),
             fmt(100 * r.saturated_fraction), fmt(r.final_error_pct)]
            for r in from_json(ChatteringStudy, data["chattering"]).rows]
    return "\n".join([
        "## Chattering: sign() against boundary layers",
        "",
        "DSC with the paper's sign() and with sat()/tanh() boundary layers, on `constant` and "
        "on `torque-step` with measurement noise (omega sigma 0.05 rad/s, p_L sigma 20 kPa: "
        "this section's `torque-step-noisy`, milder than the estimation section's realistic "
        "0.1 rad/s and 50 kPa). "
        "`dsc-sat-wide` is the first prototype's layer (docs/model.md) (phi_1 = 2 rad/s): less noise "
        "sensitivity, but a 1 rad/s error after the torque step. The figure shows 20 ms; the "
        "table's steady figures (ripple, RMS error) are over 0.5-1.0 s, TV(u) steady from "
        "0.5 s to the end.",
        "",
        f"![chattering]({fig})",
        "",
        markdown_table(["scenario", "variant", "phi_1 (rad/s)", "TV(u) whole run (V)",
                "TV(u) steady (V/s)", "speed ripple p-p (rad/s)", "speed RMS error (rad/s)",
                "saturated (%)", "final error (%)"], rows),
        "",
    ])


def _lyapunov_section(data: dict[str, Any], fig: str) -> str:
    def pct(x: float | None) -> float | None:
        return None if x is None else 100 * x

    lyapunov = from_json(LyapunovStudy, data["lyapunov"])
    rows = []
    for r in lyapunov.rows:
        ep = r.episodes[0] if r.episodes else None
        rows.append([r.scenario, r.controller, fmt(100 * r.dv_dt_positive_fraction),
                     fmt(pct(r.dv_dt_positive_fraction_transients)),
                     fmt(pct(r.dv_dt_positive_fraction_steady)),
                     fmt(r.v_share_x2),
                     fmt(100 * r.dv_dt_positive_fraction_scaled),
                     fmt(pct(r.dva_dt_positive_fraction)),
                     fmt(pct(r.dv1a_dt_positive_fraction)),
                     "–" if ep is None else f"{fmt(ep.start_s)} s for {fmt(ep.duration_s)} s, "
                     f"by {fmt(100 * ep.growth_of_peak)} % of V's peak"])
    return "\n".join([
        "## Lyapunov check",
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
                f"in the {lyapunov.transient_window_s:g} s after a change (%)",
                "elsewhere (%)", "share of V from x2", "scaled V: dV/dt > 0 (%)",
                "V + (That - T)^2/(2 gamma) grows (%)",
                "x1^2/2 + (That - T)^2/(2 gamma) grows (%)",
                "largest growth episode"], rows),
        "",
    ])


def _adaptation_section(data: dict[str, Any], fig: str) -> str:
    adaptation = from_json(AdaptationStudy, data["adaptation"])
    rows = [["noisy" if r.noisy else "clean", r.variant, fmt(r.startup_overshoot_pct),
             fmt(r.torque_hat_min_nm), fmt(r.time_to_5pct_s),
             fmt(r.torque_hat_late_mean_nm), fmt(r.torque_hat_late_std_nm),
             fmt(r.torque_hat_late_drift_nm_s), fmt(r.final_error_pct)]
            for r in sorted(adaptation.rows, key=lambda r: (r.noisy, r.variant))]
    return "\n".join([
        "## The adaptive law: wind-up, projection, sigma-modification",
        "",
        "Adaptive DSC on `torque-step` extended to 4 s, clean and with realistic noise "
        "(omega sigma 0.1 rad/s, p_L sigma 50 kPa). The paper's law adapts on every error and "
        "winds the estimate up during the start-up transient; gating (adapt only while "
        "|x1| < 1 rad/s) is the default remedy. Projection bounds the estimate; "
        "sigma-modification leaks it towards the nominal torque, meant to bound drift under "
        "noise at the price of a bias (here the 0.7 N m step is not fully learnt).",
        "",
        f"![adaptation]({fig})",
        "",
        markdown_table(["measurements", "variant", "start-up overshoot (%)", "min estimate (N m)",
                "time to 5 % (s)", "mean 3-4 s (N m)", "std 3-4 s (N m)", "drift 3-4 s (N m/s)",
                "final error (%)"], rows),
        "",
        _adaptation_findings(adaptation.rows),
        "",
        *_gamma_sweep_part(from_json(GammaSweepStudy, data.get("gamma_sweep", {}))),
    ])


def _gamma_sweep_part(sweep: GammaSweepStudy) -> list[str]:
    """The paper's ungated law over gamma: table and trade-off, from the data."""
    if not sweep.rows:
        return []
    lim = sweep.overshoot_limit_pct
    rows = [[fmt(r.gamma), fmt(r.startup_overshoot_pct), fmt(r.final_error_pct),
             fmt(r.torque_hat_min_nm), fmt(r.torque_hat_at_step_nm),
             fmt(r.learning_time_constant_s), fmt(r.time_to_5pct_s),
             "yes" if (r.final_error_pct < TRACK_PCT and r.startup_overshoot_pct < lim)
             else "**no**"]
            for r in sweep.rows]
    return [
        "**The paper's ungated law over gamma** (clean, 4 s, no gate, no projection). The "
        "learning time constant is J^2 k1/(gamma phi_1): inside the boundary layer "
        "x1 = phi_1 (T_L - That)/(J k1), and the law integrates gamma x1/J.",
        "",
        markdown_table(["gamma", "start-up overshoot (%)", "final error (%)", "min estimate (N m)",
                "estimate at the step (N m)", "learning time constant (s)",
                "time to 5 % after the step (s)",
                f"passes (final < {TRACK_PCT:g} %, overshoot < {lim:g} %)"], rows),
        "",
        "The trade-off: a large gamma learns the torque in a fraction of a second but "
        "adapts on the start-up error too, winds the estimate up and leaves the loop "
        "oscillating; a small gamma keeps the start-up clean but takes seconds to learn a "
        "torque change (and passes partly by luck: the start-up wind-up had already moved "
        "the estimate towards the new torque before the step). The gate gets both.",
        "",
    ]


def _adaptation_findings(rows: tuple[AdaptationRow, ...]) -> str:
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
        f"({fmt(np_.torque_hat_min_nm)} N m) but leaves {fmt(np_.startup_overshoot_pct)} % "
        "start-up overshoot. Over these 4 s, sigma-modification (sigma = 1 1/s) changes the "
        f"noisy estimate's drift from {fmt(g.torque_hat_late_drift_nm_s)} to "
        f"{fmt(gs.torque_hat_late_drift_nm_s)} N m/s and its spread from "
        f"{fmt(g.torque_hat_late_std_nm)} to {fmt(gs.torque_hat_late_std_nm)} N m: "
        "nothing measurable; the gated law shows no drift to bound in this window. It costs "
        f"a bias: the clean estimate ends at {fmt(sc.torque_hat_late_mean_nm)} N m, not "
        f"{fmt(gc.torque_hat_late_mean_nm)}. The paper law's drift column is a line "
        "fitted through its oscillation (std above 12 N m) and means nothing."
    )


def _robustness_section(data: dict[str, Any]) -> str:
    def tracks(r: RobustnessRow) -> str:
        e = r.final_error_pct
        return "–" if math.isnan(e) else ("yes" if e < TRACK_PCT else "**no**")

    robustness = from_json(RobustnessStudy, data["robustness"])
    rows = [[r.parameter, fmt(r.value, ".4g"), r.controller, r.status,
             fmt(r.startup_overshoot_pct), fmt(r.startup_settling_s),
             fmt(r.torque_peak_deviation_rad_s), fmt(r.final_error_pct), tracks(r),
             fmt(100 * r.saturated_fraction)]
            for r in robustness.rows]
    sdata = from_json(SampleRateStudy, data["sample_rate"])
    window = sdata.window_s

    def window_tracks(r: SampleRateRow) -> str:
        e = r.window_max_error_pct
        return "–" if e is None else ("yes" if e < TRACK_PCT else "**no**")

    srows = sorted(sdata.rows, key=lambda r: (-r.rate_hz, r.controller, r.phi_3_m2 or 0.0))
    sr = [[fmt(r.rate_hz, "d"), r.controller,
           "–" if r.phi_3_m2 is None else fmt(r.phi_3_m2), r.status,
           fmt(r.startup_overshoot_pct), fmt(r.startup_settling_s),
           fmt(r.torque_peak_deviation_rad_s), fmt(r.u_total_variation_v),
           fmt(r.u_change_per_sample_v), fmt(100 * r.saturated_fraction),
           fmt(r.final_error_pct), fmt(r.window_mean_error_pct),
           fmt(r.window_max_error_pct), window_tracks(r)]
          for r in srows]
    failing = sorted({f"{r.parameter} = {fmt(r.value, '.4g')} ({r.controller})"
                      for r in robustness.rows if r.final_error_pct >= TRACK_PCT})
    default_phi3 = max((r.phi_3_m2 for r in srows if r.controller == "dsc"
                        and r.phi_3_m2 is not None and r.rate_hz == 10_000),
                       default=None)
    dsc_ok = [r.rate_hz for r in srows if r.controller == "dsc"
              and r.phi_3_m2 == default_phi3
              and r.u_change_per_sample_v < 0.1 and r.window_max_error_pct is not None
              and r.window_max_error_pct < TRACK_PCT]
    pid_tv = [r.u_change_per_sample_v for r in srows if r.controller == "pid"]
    return "\n".join([
        "## Robustness: assumed parameters and controller rate",
        "",
        "The paper gives no supply pressure, oil density or voltage limit; docs/model.md assumes "
        "10 MPa, 850 kg/m^3 and 10 V. Of Table 1's values a real drive knows the effective "
        "bulk modulus (entrained air), the valve gain and the load inertia least well; they "
        "are swept by +-30 %, +-30 % and +-20 %. The *true* plant takes the other value while "
        "every controller keeps the nominal values in its law (`torque-step`; the DSC's "
        "valve-area reconstruction then runs on the wrong valve gain too).",
        "",
        markdown_table(["parameter", "true value", "controller", "status", "start-up overshoot (%)",
                "settling (s)", "torque-step peak (rad/s)", "final error (%)",
                f"tracks (< {TRACK_PCT:g} %)", "saturated (%)"], rows),
        "",
        (f"Outside the {TRACK_PCT:g} % tracking rule of the claims: " + ", ".join(failing) + ". "
         if failing else f"Every row keeps the {TRACK_PCT:g} % tracking rule of the claims. ")
        + "\"status ok\" only means the run stayed finite and plausible.",
        "",
        "The same gains at lower controller rates (`torque-step`); the first prototype (docs/model.md) found "
        "that its DSC gains did not hold at 1 kHz. TV(u) per sample shows a limit cycle: "
        "u swinging by volts from one sample to the next. A limit cycle's last sample is "
        f"luck, so tracking is judged on the last {window:g} s: the worst |ref - omega| "
        "there (the mean beside it). The last rows rerun the DSC family at "
        "2 kHz with a wider valve-area layer phi_3, every other gain the same.",
        "",
        markdown_table(["rate (Hz)", "controller", "phi_3 (m^2)", "status", "start-up overshoot (%)",
                "settling (s)", "torque-step peak (rad/s)", "TV(u) (V)", "TV(u) per sample (V)",
                "saturated (%)", "final error (%)", f"mean error, last {window:g} s (%)",
                f"worst error, last {window:g} s (%)",
                f"tracks (worst < {TRACK_PCT:g} %)"], sr),
        "",
        (f"The DSC gains need a controller rate of at least {min(dsc_ok):g} Hz here (u changes "
         f"by less than 0.1 V per sample and the error stays inside {TRACK_PCT:g} %); below it u "
         "limit-cycles. " if dsc_ok else "")
        + (f"The PI's u changes by at most {max(pid_tv):.2g} V per sample at every rate."
           if pid_tv else ""),
        "",
        _rate_limit_text(sdata),
        "",
    ])


def _rate_limit_text(sdata: SampleRateStudy) -> str:
    """The linearized rate limit, its cause and the retuned layer, from the data."""
    lin = sdata.linear
    if not lin:
        return ""
    d, r = lin.default, lin.retuned
    q = d.observer_factor
    rates = sorted(q, key=float, reverse=True)
    retuned = [row for row in sdata.rows if row.phi_3_m2 == r.phi_3_m2
               and row.controller == "dsc"]
    run = (f" On the nonlinear plant at {retuned[0].rate_hz:g} Hz it runs with TV(u) "
           f"{fmt(retuned[0].u_total_variation_v)} V, {fmt(retuned[0].startup_overshoot_pct)} "
           f"% start-up overshoot and {fmt(retuned[0].startup_settling_s)} s settling, "
           f"worst error in the last window {fmt(retuned[0].window_max_error_pct)} % "
           "(the table's last rows)." if retuned else "")
    return (
        f"**Why the DSC needs its rate.** The linearized closed loop at 40 rad/s loses "
        f"stability below {fmt(d.linear_limit_hz, '.4g')} Hz. The cause is one loop inside "
        "the controller: the valve-area observer Ahat+ = e Ahat + (1 - e)(a8/a7) u, "
        "e = exp(-a7 Ts), fed by eq (33)'s u = (a7 Ahat + dalpha2 - k3 x3/phi3)/a8, multiplies "
        "Ahat at every sample by q = 1 - (1 - exp(-a7 Ts)) k3/(a7 phi3) ("
        + ", ".join(f"{fmt(q[k], '.3g')} at {float(k) / 1e3:g} kHz" for k in rates)
        + f"), which crosses -1 at {fmt(d.observer_limit_hz, '.4g')} Hz: the ratio "
        "k3/phi3 (the slope of the valve-area layer) against the valve's a7, not the DSC as "
        f"a whole. With phi3 = {fmt(r.phi_3_m2)} m^2 instead of {fmt(d.phi_3_m2)} the "
        f"same gains give q = {fmt(r.observer_factor.get('2000'), '.3g')} at 2 kHz; the "
        f"observer's limit drops to {fmt(r.observer_limit_hz, '.4g')} Hz and the whole "
        f"loop's to {fmt(r.linear_limit_hz, '.4g')} Hz." + run
    )


_NO_SCORES = SegmentScores(torque_nm=None, rmse_nm=None, bias_nm=None, peak_error_nm=None,
                           settle_time_s=None, steady_std_nm=None)
"""An estimator's scores on a segment it has none for: every cell empty."""
_NO_ESTIMATE = InLoopEstimateScores(rmse_nm=None, bias_nm=None, settle_time_s=None,
                                    steady_std_nm=None)
"""The in-loop estimate's scores of a controller without one: every cell empty."""


def _estimator_rows(cmp: dict[str, EstimatorScores], seg: str) -> list[list[str]]:
    def nees_text(n: NeesScores | None) -> str:
        return "–" if not n else f"{fmt(n.mean)} ({n.verdict})"

    rows = []
    for name, e in cmp.items():
        s = e.segments.get(seg, _NO_SCORES)
        nees = e.nees
        whole = nees.get("torque")
        rows.append([name, fmt(e.rate_hz, ".4g"), fmt(s.rmse_nm), fmt(s.bias_nm),
                     fmt(s.peak_error_nm), fmt(s.settle_time_s),
                     fmt(s.steady_std_nm), nees_text(whole),
                     "–" if not whole else fmt(100 * whole.fraction_below_95),
                     nees_text(nees.get("torque_after_step")),
                     nees_text(nees.get("torque_outside_step")),
                     nees_text(nees.get("torque_steady"))])
    return rows


_EST_HEADERS = ["estimator", "rate (Hz)", "RMSE (N m)", "bias (N m)", "peak error (N m)",
                "within 5 % after (s)", "steady std (N m)", "torque NEES, whole run",
                "samples inside the 95 % band (%)", "torque NEES, 0.3 s after the step",
                "torque NEES, outside that window", "torque NEES, away from changes"]


def _nees_sentence(cmp: dict[str, EstimatorScores]) -> str:
    """Where the whole-run NEES verdicts come from, in words, from the table's data."""
    inside = [100 * n.fraction_below_95 for e in cmp.values() if (n := e.nees.get("torque"))]
    after = [n.mean for e in cmp.values() if (n := e.nees.get("torque_after_step"))]
    outside = [n.mean for e in cmp.values() if (n := e.nees.get("torque_outside_step"))]
    if not (inside and after and outside):
        return ""
    return (f"With realistic noise, {fmt(min(inside))} to {fmt(max(inside))} % of the "
            "samples lie inside the single-sample 95 % band (chi-square, 1 dof): the "
            "whole-run \"overconfident\" comes from the 0.3 s right after the unmodelled "
            f"step (NEES means {fmt(min(after))} to {fmt(max(after))} there), not from the "
            f"run; outside that window the means are {fmt(min(outside))} to "
            f"{fmt(max(outside))}.")


def _estimation_section(runs_dir: Path, data: dict[str, Any], figdir: Path) -> str:
    from ..estimation.files import estimates_path, load_estimates
    from ..io.runfile import load_run
    from .runsets import REALISTIC_NOISE_RUN

    run = load_run(Path(runs_dir) / REALISTIC_NOISE_RUN)
    est = load_estimates(estimates_path(Path(runs_dir) / REALISTIC_NOISE_RUN))
    fig = plot_estimates(run, est, figdir / "estimates-torque-step-noisy.png")
    noise = from_json(NoiseStudy, data["noise_study"])
    nfig = plot_noise_study(noise, figdir / "noise-study.png")
    cmp = {rel: read_comparison(c) for rel, c in data["estimation"].items()}
    parts = [
        "## Torque estimation: Kalman filters against the adaptive law",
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
        f"![estimates]({_rel(fig)})",
        "",
        "**torque-step with realistic noise** (omega sigma 0.1 rad/s, p_L sigma 50 kPa):",
        "",
        markdown_table(_EST_HEADERS, _estimator_rows(cmp[REALISTIC_NOISE_RUN], "1")),
        "",
        "**torque-step without noise** (R at the sensor-resolution floor, so NEES means "
        "little here):",
        "",
        markdown_table(_EST_HEADERS, _estimator_rows(cmp["torque-step/adaptive-dsc.mcap"], "1")),
        "",
        "NEES near 1 means the filter's covariance matches its actual errors. The step is a "
        "rare event for a random-walk model, so the filters are overconfident right after "
        "it, and that window alone sets the whole run's verdict; away from changes the true "
        "torque is constant while the model lets it drift, so they are pessimistic. Both are "
        "what the model implies. " + _nees_sentence(cmp[REALISTIC_NOISE_RUN]),
        "",
        "### Noise study",
        "",
        f"![noise study]({_rel(nfig)})",
        "",
    ]
    rows = []
    for lv in noise.levels:
        for name, e in lv.estimators.items():
            s = e.segments.get("1", _NO_SCORES)
            rows.append([fmt(lv.omega_std_rad_s), fmt(lv.pressure_std_pa), name,
                         fmt(s.rmse_nm), fmt(s.settle_time_s), fmt(s.steady_std_nm)])
    parts += [markdown_table(["omega sigma (rad/s)", "p_L sigma (Pa)", "estimator", "RMSE (N m)",
                      "within 5 % after (s)", "steady std (N m)"], rows), ""]
    kf = read_kf_dsc(data["kf_dsc"])
    krows = []
    for scen, entry in kf.items():
        for ctrl, c in entry.controllers.items():
            last = list(c.segments.values())[-1]
            est_last = list(c.estimate.values())[-1] if c.estimate else _NO_ESTIMATE
            krows.append([scen, ctrl, fmt(c.iae), fmt(c.u_total_variation_v),
                          fmt(last.peak_deviation_rad_s), fmt(last.steady_state_error_rad_s),
                          fmt(est_last.rmse_nm), fmt(est_last.settle_time_s)])
    parts += [
        "### kf-dsc: DSC with the Kalman estimate in the loop (beyond the paper)",
        "",
        "`kf-dsc` replaces the adaptive law by a two-state Kalman filter (omega, T_L) running "
        "in the controller at 10 kHz. The PI and plain DSC run the same cases with the same "
        "noise, so that control effort compares like for like. Last segment of each run:",
        "",
        markdown_table(["case", "controller", "IAE", "TV(u) (V)", "peak deviation (rad/s)",
                "steady error (rad/s)", "estimate RMSE (N m)", "estimate within 5 % after (s)"],
               krows),
        "",
        _effort_sentence(kf),
        "",
    ]
    return "\n".join(parts)


def _effort_sentence(kf: dict[str, KfDscCase]) -> str:
    """Control effort under noise, PI against the DSC family, from the kf-dsc table."""
    noisy = [(s, e) for s, e in kf.items() if e.omega_std_rad_s]
    if not noisy or not all("pid" in e.controllers for _, e in noisy):
        return ""
    parts = []
    for scen, e in noisy:
        c = e.controllers
        dsc_tv = [c[k].u_total_variation_v for k in ("dsc", "adaptive-dsc", "kf-dsc") if k in c]
        parts.append(f"{scen} {fmt(c['pid'].u_total_variation_v)} V against "
                     f"{fmt(min(dsc_tv))}-{fmt(max(dsc_tv))} V")
    s0 = noisy[0][1]
    return (f"Under noise (omega sigma {fmt(s0.omega_std_rad_s)} rad/s, p_L sigma "
            f"{fmt(s0.pressure_std_pa)} Pa) the PI's u moves far less than the DSC family's "
            "(total variation over the run, PI against DSC family: " + "; ".join(parts)
            + "): DSC's steep layers pass the speed and pressure noise on to the valve, the "
            "price of its bandwidth.")


def _rel(path: Path) -> str:
    return f"figures/{Path(path).name}"


def _repro_section(data: dict[str, Any]) -> str:
    prov = from_json(Provenance, data["provenance"])
    libs = markdown_table(["library", "version"], sorted(prov.libraries.items()))
    rows = [[f"`{rel}`", r.scenario, r.controller, r.seed, r.samples, r.status,
             f"`{r.data_sha256}`"] for rel, r in sorted(prov.runs.items())]
    return "\n".join([
        "## Reproducibility",
        "",
        "Rebuild: `python3 -m pip install nox && nox -s report` (installs `constraints.txt`, "
        "simulates into `runs/`, analyzes into `reports/data/`, writes this page). Two builds "
        "on the same code give byte-identical `reports/README.md` and `reports/data/`. Numbers "
        "in `reports/data/` are rounded to 4 significant digits; errors (speed, %, torque "
        "drift) below 1e-9 are round-off, below what the integration resolves (RK4 and Radau "
        "agree to 4e-11 to 2e-7 rad/s), and are "
        "written as 0. Each run's hash is the "
        f"{prov.hash}, the same as the `data_sha256` in each file's metadata: compare a "
        "rebuild's `runs/` against it with `load_run(path).data_hash()`. The compiled loop "
        "uses plain IEEE arithmetic (no fast-math), so any x86-64 CPU rebuilds the same bits; "
        "on another architecture, `data_hash(26)` rounds each value to 26 mantissa bits first.",
        "",
        libs,
        "",
        "<details><summary>Runs and their data hashes</summary>",
        "",
        markdown_table(["run file", "scenario", "controller", "seed", "samples", "status", "hash"], rows),
        "",
        "</details>",
        "",
    ])


def write_report(runs_dir: Path, data: dict[str, Any], out_dir: Path) -> Path:
    """Draw every figure and write ``out_dir/README.md``; return its path."""
    from . import linear_study, tuning_study
    from .runsets import all_study_runs, load_runs

    out_dir = Path(out_dir)
    figdir = out_dir / "figures"
    groups = all_study_runs()
    paper = load_runs(runs_dir, groups["paper"])
    parts = [
        "# ehvs-analysis report: DSC with adaptive torque against PID on an "
        "electro-hydraulic velocity servo",
        "",
        "Generated by `nox -s report` from `runs/` and `reports/data/` alone; do not edit by "
        "hand. The paper is *Dynamic surface control associates adapting external torque "
        "algorithm for electro-hydraulic velocity servo system*; [`docs/model.md`](../docs/model.md) fixes what it "
        "leaves open or gets wrong.",
        "",
        _claims_section(data),
        _model_section(paper["torque-step/pid.mcap"].config),
        _counters_paragraph(data),
        _gains_section({c: paper[f"torque-step/{c}.mcap"].config for c in PAPER}),
        "## The paper's cases",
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
    adaptive_path = Path(runs_dir) / "torque-step" / "adaptive-dsc.mcap"
    for case in CASES:
        runs = {c: paper[f"{case}/{c}.mcap"] for c in PAPER}
        est = _estimates_of(adaptive_path) if case == "torque-step" else {}
        fig = plot_case(case, runs, est, figdir / f"case-{case}.png")
        parts.append(_case_section(case, data, fig))
    parts.append(linear_study.report_section(from_json(linear_study.MarginsStudy,
                                                       data["margins"]), figdir))
    parts.append(_estimation_section(runs_dir, data, figdir))
    parts.append(_chattering_section(
        data, plot_chattering(load_runs(runs_dir, groups["chattering"]), figdir / "chattering.png")))
    parts.append(_lyapunov_section(data, plot_lyapunov(paper, figdir / "lyapunov.png")))
    parts.append(_adaptation_section(
        data, plot_adaptation(load_runs(runs_dir, groups["adaptation"]), figdir / "adaptation.png")))
    parts.append(_robustness_section(data))
    from .sweep_study import SweepStudy
    from .sweep_study import report_section as sweep_section

    parts.append(sweep_section(from_json(SweepStudy, data["sweep"]), runs_dir, figdir))
    parts.append(tuning_study.report_section(
        data["tuning"], from_json(tuning_study.TuningStudy, data["tuning_study"]), figdir))
    parts.append(_repro_section(data))
    text = "\n".join(parts).rstrip() + "\n"
    path = out_dir / "README.md"
    from ..io.atomic import atomic_output

    with atomic_output(path) as f:
        f.write(text.encode())
    return path
