"""The linear-analysis section and its figures, drawn from the margins product
(`margins.MarginsStudy`) alone."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from matplotlib.figure import Figure

from ...analysis.break_points import BREAK_POINTS
from ...analysis.margins import Margins
from ...controllers import ALL_CONTROLLERS
from ...palette import CONTROLLER_COLORS
from ...tables import format_number, markdown_table
from ..figures import new_figure
from .base import Page
from .margins_product import (
    FrequencyResponse,
    MarginRow,
    MarginsStudy,
    MarginTable,
    NominalLoop,
    PidTuning,
    PlantSummary,
    SmallStep,
)

__all__ = ["plot_bode", "plot_margin_map", "plot_nyquist", "section"]


def plot_bode(data: MarginsStudy) -> Figure:
    """Bode diagram of every loop from ``the margins product`` data; margins marked."""
    fr = data.frequency_response
    w = np.array(fr.omega_rad_s)
    fig, (ax_m, ax_p) = new_figure(2, 1, sharex=True, figsize=(8, 6.5))
    for name, lp in fr.loops.items():
        col = CONTROLLER_COLORS.get(name, "k")
        mag, ph = np.array(lp.magnitude_db), np.array(lp.phase_deg)
        wc, pm = lp.crossover_rad_s, lp.phase_margin_deg
        w180, gm = lp.phase_crossover_rad_s, lp.gain_margin_db
        label = (f"{name} @ {lp.break_point}: PM {format_number(pm)} deg at "
                 f"{format_number(wc)} rad/s, GM {format_number(gm)} dB at {format_number(w180)} rad/s")
        ax_m.semilogx(w, mag, color=col, label=label)
        ax_p.semilogx(w, ph, color=col)
        if math.isfinite(wc) and math.isfinite(pm):
            # The phase-margin bar: from the -180 deg line (mod 360) up to arg L at wc.
            ph_c = float(np.interp(math.log(wc), np.log(w), ph))
            ax_p.plot([wc, wc], [ph_c - pm, ph_c], color=col, lw=3, alpha=0.6)
            ax_m.plot([wc], [0.0], "o", color=col, ms=4)
        if math.isfinite(w180) and math.isfinite(gm):
            ax_m.plot([w180, w180], [0.0, -gm], color=col, lw=3, alpha=0.6)
            ph_180 = float(np.interp(math.log(w180), np.log(w), ph))
            ax_p.plot([w180], [ph_180], "o", color=col, ms=4)
    ax_m.axhline(0.0, color="0.5", lw=0.8)
    for k in (-1, -3):
        ax_p.axhline(180.0 * k, color="0.5", lw=0.8)
    ax_p.set_ylim(-400, 20)
    ax_p.set_yticks(np.arange(-360, 1, 90))
    ax_m.set_ylabel("|L| (dB)")
    ax_p.set_ylabel("arg L (deg)")
    ax_p.set_xlabel("frequency (rad/s)")
    ax_m.set_ylim(-80, 80)
    ax_m.legend(loc="lower left", fontsize=7)
    ax_m.set_title("Loop transfer at each loop's worst break point, 40 rad/s, -0.7 N m, 10 kHz "
                   "digital loop (bars: margins)", fontsize=10)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_p.set_xlim(w[0], w[-1])
    return fig


def plot_nyquist(data: MarginsStudy) -> Figure:
    """Nyquist curves of every loop near -1, unit circle and -1 marked."""
    fr = data.frequency_response
    fig, ax = new_figure(figsize=(6.5, 6))
    th = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.8, label="unit circle")
    for name, lp in fr.loops.items():
        col = CONTROLLER_COLORS.get(name, "k")
        re, im = np.array(lp.real), np.array(lp.imag)
        ax.plot(re, im, color=col, label=f"{name} @ {lp.break_point}")
        ax.plot(re, -im, color=col, ls=":", lw=0.8)
        loop = data.loops.get(name)
        pm = math.nan if loop is None else loop.margins.phase_margin_deg
        if math.isfinite(pm):
            ang = math.radians(pm - 180.0)
            ax.plot([math.cos(ang)], [math.sin(ang)], "o", color=col, ms=4)
        # Direction of increasing frequency, halfway along the visible part of the curve.
        vis = np.flatnonzero((re > -4.0) & (re < 1.5) & (np.abs(im) < 2.5))
        if vis.size > 2:
            k = vis[vis.size // 2]
            ax.annotate("", xy=(re[k + 1], im[k + 1]), xytext=(re[k], im[k]),
                        arrowprops={"arrowstyle": "->", "color": col, "lw": 1.2})
        alpha = math.nan if loop is None else loop.margins.disk_margin.alpha
        if math.isfinite(alpha) and name in ("pid", "dsc") and alpha < 2.0:
            # The disk margin's exclusion disk (skew 0): L must stay outside the disk on
            # [-b, -a] of the real axis, a = (1 - alpha/2)/(1 + alpha/2), b = 1/a.
            a = (1.0 - alpha / 2.0) / (1.0 + alpha / 2.0)
            c, r = -(a + 1.0 / a) / 2.0, (1.0 / a - a) / 2.0
            ax.plot(c + r * np.cos(th), r * np.sin(th), color=col, ls="--", lw=0.9,
                    label=f"{name}: disk margin alpha = {alpha:.3g}")
    ax.plot([-1], [0], "k+", ms=12, mew=2)
    ax.annotate("-1", (-1, 0), textcoords="offset points", xytext=(-14, 6))
    ax.set_xlim(-4.0, 1.5)
    ax.set_ylim(-2.5, 2.5)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.axvline(0, color="0.8", lw=0.6)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title("Nyquist at each loop's worst break point (solid: w > 0 with its direction, "
                 "dotted: w < 0;\ndots: gain crossover; dashed: the disk each loop keeps clear "
                 "of)", fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    return fig


def plot_margin_map(data: MarginsStudy) -> Figure:
    """Phase, gain and disk margins across operating points, gains fixed."""
    table = data.operating_points
    rows = table.rows
    styles = dict(zip(table.torques_nm, ("-", "--", ":"), strict=False))
    fig, axes = new_figure(1, 3, figsize=(12, 4))
    keys = (("phase_margin_deg", "phase margin (deg)"), ("gain_margin_db", "gain margin (dB)"),
            ("disk_margin_alpha", "disk margin alpha"))
    for ax, (key, label) in zip(axes, keys, strict=True):
        for name in dict.fromkeys(r.controller for r in rows):
            for tq in table.torques_nm:
                sel = [r for r in rows if r.controller == name and r.torque_nm == tq]
                x = [r.omega_rad_s for r in sel]
                y = [getattr(r, key) for r in sel]
                ax.plot(x, y, styles.get(tq, "-"), color=CONTROLLER_COLORS.get(name, "k"), marker=".")
        ax.set_xlabel("speed (rad/s)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=CONTROLLER_COLORS.get(n, "k"), label=n)
               for n in dict.fromkeys(r.controller for r in rows)]
    handles += [Line2D([], [], color="0.3", ls=styles.get(tq, "-"), label=f"{tq:g} N m")
                for tq in table.torques_nm]
    axes[0].legend(handles=handles, fontsize=7, ncol=2, loc="best")
    points = sorted({f"{r.controller}: {r.break_point}" for r in rows if r.break_point})
    fig.suptitle("Margins across operating points at each loop's worst break point (gains fixed "
                 "at the 40 rad/s, -0.7 N m design)\n" + "; ".join(points), fontsize=9)
    fig.tight_layout()
    return fig


def section(data: MarginsStudy, page: Page, title: str) -> str:
    """Markdown section of the report from the margins product (`MarginsStudy`, read
    back from ``margins.json``); draws its figures."""
    bode = page.figure(plot_bode(data), "bode.png")
    nyq = page.figure(plot_nyquist(data), "nyquist.png")
    mmap = page.figure(plot_margin_map(data), "margin-map.png")
    zeta = {name: _dominant_damping(lp.closed_loop_poles_rad_s)
            for name, lp in data.loops.items()}
    return "\n".join([
        *_plant_lines(data.plant, data.conventions, title),
        *_nominal_margin_lines(data, zeta, bode, nyq),
        *_pid_tuning_lines(data.pid_tuning),
        *_small_step_lines(data.small_step),
        *_operating_point_lines(data.operating_points, mmap),
    ])


# ---------------------------------------------------------------------------


def _plant_lines(pl: PlantSummary, conventions: str, title: str) -> list[str]:
    """The section's heading, the linearized plant at the nominal point, the conventions."""
    eq = pl.equilibrium
    return [
        f"## {title}",
        "",
        f"Plant at 40 rad/s, -0.7 N m: p_L = {format_number(eq.p_load_mpa)} MPa, "
        f"A_sv = {format_number(eq.valve_area_mm2)} mm^2, u = {format_number(eq.u_v)} V; poles "
        f"{', '.join(format_number(p) for p in pl.poles_rad_s)} rad/s, DC gain "
        f"{format_number(pl.dc_gain_rad_s_per_v)} (rad/s)/V, sqrt(a2 a4) = "
        f"{format_number(pl.hydraulic_natural_frequency_rad_s)} rad/s.",
        "",
        conventions,
        "",
    ]


def _break_point_rows(loops: dict[str, NominalLoop], zeta: dict[str, float | None],
                      ) -> tuple[list[list[str]], list[list[str]]]:
    """Table rows: one per loop and break point, and one per loop's multi-loop disk margin."""
    rows = []
    mrows = []
    # JSON read back sorts its keys: tables in the controllers' and break points' own order.
    order = [n for n in ALL_CONTROLLERS if n in loops]
    order += [n for n in loops if n not in order]
    for name in order:
        lp = loops[name]
        points = [b for b in BREAK_POINTS if b in lp.break_points]
        for point in points:
            m = lp.break_points[point]
            worst = point == lp.break_point
            rows.append([name, f"**{point}** (worst)" if worst else point,
                         format_number(m.gain_margin_db), format_number(m.phase_crossover_rad_s),
                         format_number(m.phase_margin_deg), format_number(m.crossover_rad_s),
                         format_number(m.delay_margin_s * 1e3),
                         format_number(m.disk_margin.alpha), format_number(m.disk_margin.gain_margin_db),
                         format_number(m.disk_margin.phase_margin_deg),
                         format_number(m.disk_margin.frequency_rad_s),
                         _crossings(m), str(m.open_loop_unstable_poles),
                         "yes" if m.closed_loop_stable else "**no**"])
        ml = lp.multiloop_disk_margin
        if ml is not None:
            mrows.append([name, " + ".join(ml.loops), format_number(ml.alpha),
                          format_number(ml.gain_margin_db), format_number(ml.phase_margin_deg),
                          format_number(ml.frequency_rad_s), format_number(ml.alpha_singular_value_bound),
                          format_number(zeta[name])])
    return rows, mrows


def _nominal_margin_lines(data: MarginsStudy, zeta: dict[str, float | None],
                          bode: str, nyq: str) -> list[str]:
    """The margins at the nominal point: every break point, both sensors at once, the
    robustness comparison in words, the Bode and Nyquist figures."""
    rows, mrows = _break_point_rows(data.loops, zeta)
    robust = _robustness_sentence(data.loops, zeta, data.frequency_response)
    return [
        "**Margins at the nominal point** (40 rad/s, -0.7 N m, 10 kHz), at every break "
        "point: the loop cut at the plant input, at the speed sensor or at the pressure "
        "sensor, the other connections closed. A gain or phase margin at a sensor is what "
        "that sensor's gain or phase may change by. The worst break point (smallest disk "
        "margin alpha) is in bold; the figures below and the margin map show the loops "
        "there. Crossings: every phase crossing's gain margin (dB), by frequency, the "
        "listed GM being the one closest to 0 dB. A negative GM is a *lower* gain margin: "
        "a loss of that much gain destabilizes; it comes with open-loop unstable poles "
        "(the loop is conditionally stable).",
        "",
        markdown_table(["loop", "break point", "GM dB", "w180 rad/s", "PM deg", "wc rad/s",
                   "delay margin ms", "disk alpha", "disk GM dB", "disk PM deg",
                   "disk margin at rad/s", "all GMs dB", "open-loop unstable poles",
                   "closed loop stable"], rows),
        "",
        "**Both sensors at once** (multi-loop disk margin): independent, simultaneous gain "
        "and phase changes at the speed and the pressure sensor, each inside the disk of "
        "size alpha (skew 0). Method: alpha = 1/max over frequency of mu(S - I/2) for a "
        "diagonal complex perturbation, mu computed by D-scaling, which is exact for two "
        "scalar blocks. The singular-value column is 1/max sigma_max(S - I/2): "
        "**conservative** (a lower bound on alpha, it allows coupled perturbations), "
        "given for comparison only.",
        "",
        markdown_table(["loop", "sensors", "multi-loop disk alpha", "disk GM dB (both at once)",
                   "disk PM deg (both at once)", "at rad/s",
                   "singular-value bound (conservative)", "dominant damping"], mrows),
        "",
        robust,
        "",
        f"![Bode]({bode})",
        "",
        f"![Nyquist]({nyq})",
        "",
    ]


def _pid_tuning_lines(tune: PidTuning) -> list[str]:
    """The PID tuning: the rule, and each form's gains, margins and paper cases."""
    trows = []
    for form, dsg in tune.designs.items():
        g, m = dsg.gains, dsg.margins
        cases = dsg.paper_cases
        trows.append([form, format_number(g.kp), format_number(g.ki), format_number(g.kd), format_number(g.tf_s),
                      format_number(m.crossover_rad_s), format_number(m.phase_margin_deg), format_number(m.gain_margin_db),
                      format_number(m.disk_margin.alpha), format_number(dsg.noise_gain_v_per_rad_s),
                      format_number(cases["constant"].overshoot_pct),
                      format_number(cases["constant"].settling_time_s),
                      format_number(cases["torque-step"].peak_deviation_rad_s),
                      format_number(max(c.final_error_pct for c in cases.values()))])
    return [
        "**PID tuning** (`ehvs tune-pid`). " + tune.rule + f" The `pid` controller's default "
        f"is the {tune.default_form} design; {_form_comparison(tune)} Paper cases rerun on the "
        "nonlinear plant:",
        "",
        markdown_table(["form", "kp V/(rad/s)", "ki V/rad", "kd V s^2/rad", "tf s", "wc rad/s",
                   "PM deg", "GM dB", "disk alpha", "HF gain V/(rad/s)", "start-up OS %",
                   "start-up settle s", "torque-step peak dev rad/s", "worst final error %"],
                  trows),
        "",
    ]


def _small_step_lines(small_step: dict[str, SmallStep]) -> list[str]:
    """The small-signal check: nonlinear against linear step responses, per loop."""
    srows = []
    for name, s in small_step.items():
        srows.append([name, format_number(s.step_rad_s), format_number(s.max_difference_pct_of_step),
                      format_number(s.overshoot_pct.linear), format_number(s.overshoot_pct.nonlinear),
                      format_number(s.settling_time_s.linear), format_number(s.settling_time_s.nonlinear),
                      format_number(s.peak_x2_over_phi2)])
    return [
        "**Small-signal check**: the nonlinear loop's response to a small reference step at "
        "1.0 s (minus the same run without the step) against the linear closed loop's "
        "step response.",
        "",
        markdown_table(["loop", "step rad/s", "max difference % of step", "OS % linear",
                   "OS % nonlinear", "settle s linear", "settle s nonlinear", "peak x2/phi2"],
                  srows),
        "",
    ]


def _operating_point_rows(table: MarginTable) -> list[list[str]]:
    """One row per loop: the range of each margin over the operating points."""
    span: dict[str, list[MarginRow]] = {}
    for r in table.rows:
        span.setdefault(r.controller, []).append(r)
    orows = []
    for name, rs in span.items():
        pms = _finite(r.phase_margin_deg for r in rs)
        gms = _finite(r.gain_margin_db for r in rs)
        als = _finite(r.disk_margin_alpha for r in rs)
        pis = _finite(r.plant_input_phase_margin_deg for r in rs)
        mls = _finite(r.multiloop_disk_margin_alpha for r in rs)
        orows.append([name, ", ".join(sorted({r.break_point for r in rs})),
                      f"{format_number(min(pms))} to {format_number(max(pms))}", f"{format_number(min(gms))} to {format_number(max(gms))}",
                      f"{format_number(min(als))} to {format_number(max(als))}",
                      f"{format_number(min(pis))} to {format_number(max(pis))}" if pis else "–",
                      f"{format_number(min(mls))} to {format_number(max(mls))}" if mls else "–",
                      "all" if all(r.closed_loop_stable for r in rs) else "**not all**"])
    return orows


def _finite(values: Iterable[float | None]) -> list[float]:
    """The values that are numbers (not None, NaN or infinite)."""
    return [v for v in values if v is not None and math.isfinite(v)]


def _operating_point_lines(table: MarginTable, mmap: str) -> list[str]:
    """The margins across operating points, gains fixed, and the margin-map figure."""
    return [
        "**Across operating points**, at each loop's worst break point there (speeds "
        f"{', '.join(format_number(s) for s in table.speeds_rad_s)} rad/s x torques "
        f"{', '.join(format_number(t) for t in table.torques_nm)} N m, gains fixed):",
        "",
        markdown_table(["loop", "worst break point", "PM deg", "GM dB", "disk alpha",
                   "PM deg at the plant input", "multi-loop disk alpha", "stable"],
                  _operating_point_rows(table)),
        "",
        "The DSC family's margins barely move across operating points because its law "
        "inverts the plant model at each one (the controller carries the true model here); "
        "what happens when the model is wrong is in section *Robustness*.",
        "",
        f"![Margins across operating points]({mmap})",
        "",
    ]


def _dominant_damping(poles: Iterable[tuple[float, float]]) -> float | None:
    """Smallest damping ratio -Re(s)/|s| among the closed-loop poles (s-plane, rad/s)."""
    z = [-re / math.hypot(re, im) for re, im in poles if im != 0.0 and math.hypot(re, im) > 0]
    return min(z) if z else None


def _pm_after_gain_drop(fr: FrequencyResponse, name: str, drop_db: float) -> float | None:
    """Phase margin if the loop gain fell by ``drop_db``: at the highest frequency of the
    sweep where |L| = drop_db (phase interpolated linearly between the grid points)."""
    mag = np.asarray(fr.loops[name].magnitude_db) - drop_db
    ph = np.asarray(fr.loops[name].phase_deg)
    idx = np.flatnonzero((mag[:-1] >= 0.0) & (mag[1:] < 0.0))
    if idx.size == 0:
        return None
    i = idx[-1]
    f = mag[i] / (mag[i] - mag[i + 1])
    return float(180.0 + ph[i] + f * (ph[i + 1] - ph[i]))


def _crossings(m: Margins) -> str:
    gms = m.gain_margins_db
    return ", ".join(format_number(g) for g in gms) if gms else "–"


def _robustness_sentence(loops: dict[str, NominalLoop], zeta: dict[str, float | None],
                         fr: FrequencyResponse) -> str:
    """What the break points say about the PI against the DSC, in words, from the data."""
    if not {"pid", "dsc"} <= set(loops):
        return ""
    pid, dsc = loops["pid"], loops["dsc"]
    bp = dsc.break_points
    pi_in = bp["plant-input"]
    pr = bp.get("pressure-sensor")
    mp, md = pid.margins, dsc.margins
    ml = dsc.multiloop_disk_margin
    pm6 = {n: _pm_after_gain_drop(fr, n, 6.0) for n in ("pid", "dsc")}
    text = (
        f"The DSC was tuned for the PI's 60 deg at the plant input, and has it there "
        f"({format_number(pi_in.phase_margin_deg)} deg, GM {format_number(pi_in.gain_margin_db)} dB, disk "
        f"alpha {format_number(pi_in.disk_margin.alpha)}). Its worst break point is the "
        f"{dsc.break_point.replace('-', ' ')}: phase margin {format_number(md.phase_margin_deg)} deg "
        f"at {format_number(md.crossover_rad_s)} rad/s, gain margin {format_number(md.gain_margin_db)} dB, "
        f"disk alpha {format_number(md.disk_margin.alpha)} (+-{format_number(md.disk_margin.gain_margin_db)}"
        f" dB or +-{format_number(md.disk_margin.phase_margin_deg)} deg). The PI reads one sensor, "
        f"so its loop is the same at its input and at its sensor: "
        f"{format_number(mp.phase_margin_deg)} deg, alpha {format_number(mp.disk_margin.alpha)}. "
        "\"DSC tuned to the PI's 60 deg\" therefore holds at one break point only; by the "
        "disk margin at the worst break point the PI is the more robust loop. "
    )
    if pr is not None:
        text += (
            f"At the pressure sensor the DSC's loop, with only the speed sensor closed, has "
            f"{pr.open_loop_unstable_poles} open-loop unstable poles: it is "
            f"conditionally stable, and a loss of {format_number(-pr.gain_margin_db)} dB of "
            f"pressure-sensor gain destabilizes it (disk alpha {format_number(pr.disk_margin.alpha)}). "
        )
    if ml is not None:
        text += (
            f"Both sensors perturbed at once leave alpha {format_number(ml.alpha)}: +-"
            f"{format_number(ml.gain_margin_db)} dB or +-{format_number(ml.phase_margin_deg)} deg in both "
            "sensors together (the conservative singular-value bound says "
            f"{format_number(ml.alpha_singular_value_bound)}). "
        )
    text += (
        f"At the worst break points, 6 dB less loop gain leaves {format_number(pm6['dsc'])} deg (DSC) "
        f"and {format_number(pm6['pid'])} deg (PI) of phase margin. The DSC's dominant closed-loop pair "
        f"has damping {format_number(zeta.get('dsc'))} (PI: {format_number(zeta.get('pid'))}), which is the "
        "small-step overshoot below. The two tables give the PI's crossover from different "
        "frequency grids (this one a sweep, the tuning table the tuner's exact solution)."
    )
    return text


def _form_comparison(tune: PidTuning) -> str:
    d = tune.designs
    if not {"PI", "PID"} <= set(d):
        return ""
    pi, pid = d["PI"], d["PID"]
    noise = pid.noise_gain_v_per_rad_s / pi.noise_gain_v_per_rad_s
    delay = pi.margins.delay_margin_s / pid.margins.delay_margin_s
    wc = pid.margins.crossover_rad_s / pi.margins.crossover_rad_s
    return (f"the PID design crosses over {wc:.2g} times higher, at {noise:.2g} times the "
            f"high-frequency (noise) gain and 1/{delay:.2g} of the delay margin.")


