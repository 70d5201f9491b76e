"""The paper controllers at lower controller rates, and the DSC's linearized rate limit
(``sample_rate.json``; its section continues the robustness section)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ...analysis.metrics import compute_metrics
from ...controllers import CONTROLLERS, PAPER_CONTROLLERS, PAPER_DSC
from ...io.json_safe import from_json
from ...model.scenarios import SCENARIOS
from ...run import SimSettings
from ...tables import format_number, markdown_table
from .base import TRACK_PCT, Page, Runs, Study, StudyRun, config

__all__ = ["SAMPLE_RATES_HZ", "STUDY", "RateLimitLayer", "RateLimits", "SampleRateRow",
           "SampleRateStudy"]

SAMPLE_RATES_HZ = (10_000, 5_000, 2_000, 1_000)
RETUNED_RATE_HZ = 2_000
"""The rate at which the DSC family is rerun with the wider valve-area layer
(`rate_limit.RETUNED_PHI3_M2`)."""


@dataclass(frozen=True, kw_only=True)
class SampleRateRow:
    """One paper controller at one controller rate (Hz; phi_3 None for the PID). The
    tracking figures are None for a run that did not stay finite; the window errors are
    over the run's last `SampleRateStudy.WINDOW_S`, in % of the reference."""

    run: str
    rate_hz: int
    controller: str
    phi_3_m2: float | None
    status: str
    startup_overshoot_pct: float | None
    startup_settling_s: float | None
    torque_peak_deviation_rad_s: float | None
    u_total_variation_v: float
    u_change_per_sample_v: float
    saturated_fraction: float
    final_error_pct: float | None
    window_mean_error_pct: float | None
    window_max_error_pct: float | None


@dataclass(frozen=True, kw_only=True)
class RateLimitLayer:
    """The linearized rate limit of the DSC with one valve-area layer
    (`rate_limit.rate_limit_study`): the observer factor q per rate, keyed by the rate (Hz)
    as text."""

    phi_3_m2: float
    k3_m2_s: float
    observer_limit_hz: float
    linear_limit_hz: float
    observer_factor: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class RateLimits:
    """The DSC's rate limit with its default and with the retuned valve-area layer."""

    default: RateLimitLayer
    retuned: RateLimitLayer


@dataclass(frozen=True, kw_only=True)
class SampleRateStudy:
    """The sample-rate product (``reports/data/sample_rate.json``): the rows, the window
    (s) the tracking verdict rests on, the linearized limit."""

    WINDOW_S: ClassVar[float] = 0.2
    """Tracking at a lower rate is judged on the worst sample of the run's last 0.2 s, not
    on its last sample: a limit cycle's last sample is luck."""
    LIMIT_CYCLE_V: ClassVar[float] = 0.1
    """A change of u by this much per sample (V) and more is a limit cycle."""

    rows: tuple[SampleRateRow, ...]
    window_s: float = WINDOW_S
    linear: RateLimits | None = None


def runs() -> list[StudyRun]:
    """The paper controllers on ``torque-step`` at lower controller rates (same gains), and
    the DSC family at `RETUNED_RATE_HZ` with the valve-area layer widened to
    `rate_limit.RETUNED_PHI3_M2` (everything else the same)."""
    from ...analysis.rate_limit import RETUNED_PHI3_M2, with_phi3

    out = [
        StudyRun(f"studies/sample-rate/{hz}hz/{c}.mcap",
                 config(SCENARIOS["torque-step"], CONTROLLERS[c](),
                        settings=SimSettings(sample_time_s=1.0 / hz)))
        for hz in SAMPLE_RATES_HZ
        for c in PAPER_CONTROLLERS
    ]
    out += [StudyRun(f"studies/sample-rate/{RETUNED_RATE_HZ}hz-phi3={RETUNED_PHI3_M2:g}/{c}.mcap",
                     config(SCENARIOS["torque-step"], with_phi3(c, RETUNED_PHI3_M2),
                            settings=SimSettings(sample_time_s=1.0 / RETUNED_RATE_HZ)))
            for c in PAPER_DSC]
    return out


def compute(runs: Runs, done: Mapping[str, Any]) -> SampleRateStudy:
    """Tracking at lower controller rates with the 10 kHz gains, and the linearized limit.

    Per run: the valve-area layer phi_3 (None for the PID), the usual metrics, and the
    error over the last `SampleRateStudy.WINDOW_S` of the run (mean and worst |ref - omega|
    in % of the reference), on which the tracking verdict rests. ``linear``:
    `rate_limit.rate_limit_study`.
    """
    from ...analysis.rate_limit import rate_limit_study

    window = SampleRateStudy.WINDOW_S
    rows = []
    for rel in sorted(runs):
        run = runs[rel]
        m = compute_metrics(run)
        ok = run.status == "ok"
        t = run["t_s"]
        last = t >= t[-1] - window
        err = 100.0 * np.abs(run["omega_ref_rad_s"][last] - run["omega_rad_s"][last]) / np.abs(
            run["omega_ref_rad_s"][last])
        dsc = getattr(run.controller, "dsc", None)
        rows.append(SampleRateRow(
            run=rel,
            rate_hz=round(1.0 / run.config.settings.sample_time_s),
            controller=run.controller.name,
            phi_3_m2=None if dsc is None else dsc.phi_3_m2,
            status=run.status,
            startup_overshoot_pct=m.segments[0].overshoot_pct if ok else None,
            startup_settling_s=m.segments[0].settling_time_s if ok else None,
            torque_peak_deviation_rad_s=m.segments[-1].peak_deviation_rad_s if ok else None,
            u_total_variation_v=m.u_total_variation_v,
            u_change_per_sample_v=m.u_total_variation_v / max(1, len(run) - 1),
            saturated_fraction=m.saturated_fraction,
            final_error_pct=m.final_error_pct if ok else None,
            window_mean_error_pct=float(np.mean(err)) if ok else None,
            window_max_error_pct=float(np.max(err)) if ok else None,
        ))
    linear = from_json(RateLimits, rate_limit_study(tuple(float(r) for r in SAMPLE_RATES_HZ)))
    return SampleRateStudy(rows=tuple(rows), linear=linear)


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
           f"{format_number(retuned[0].u_total_variation_v, '.3g')} V, {format_number(retuned[0].startup_overshoot_pct, '.3g')} "
           f"% start-up overshoot and {format_number(retuned[0].startup_settling_s, '.3g')} s settling, "
           f"worst error in the last window {format_number(retuned[0].window_max_error_pct, '.3g')} % "
           "(the table's last rows)." if retuned else "")
    return (
        f"**Why the DSC needs its rate.** The linearized closed loop at 40 rad/s loses "
        f"stability below {format_number(d.linear_limit_hz, '.4g')} Hz. The cause is one loop "
        "inside "
        "the controller: the valve-area observer Ahat+ = e Ahat + (1 - e)(a8/a7) u, "
        "e = exp(-a7 Ts), fed by eq (33)'s u = (a7 Ahat + dalpha2 - k3 x3/phi3)/a8, multiplies "
        "Ahat at every sample by q = 1 - (1 - exp(-a7 Ts)) k3/(a7 phi3) ("
        + ", ".join(f"{format_number(q[k], '.3g')} at {float(k) / 1e3:g} kHz" for k in rates)
        + f"), which crosses -1 at {format_number(d.observer_limit_hz, '.4g')} Hz: the ratio "
        "k3/phi3 (the slope of the valve-area layer) against the valve's a7, not the DSC as "
        f"a whole. With phi3 = {format_number(r.phi_3_m2, '.3g')} m^2 instead of {format_number(d.phi_3_m2, '.3g')} the "
        f"same gains give q = {format_number(r.observer_factor.get(str(RETUNED_RATE_HZ)), '.3g')} at "
        f"{RETUNED_RATE_HZ / 1e3:g} kHz; the "
        f"observer's limit drops to {format_number(r.observer_limit_hz, '.4g')} Hz and the whole "
        f"loop's to {format_number(r.linear_limit_hz, '.4g')} Hz." + run
    )


def section(product: SampleRateStudy, page: Page) -> str:
    """The same gains at lower rates (a part of the robustness section): table, the rate
    the DSC needs, and why."""
    window = product.window_s

    def window_tracks(r: SampleRateRow) -> str:
        e = r.window_max_error_pct
        return "–" if e is None else ("yes" if e < TRACK_PCT else "**no**")

    srows = sorted(product.rows, key=lambda r: (-r.rate_hz, r.controller, r.phi_3_m2 or 0.0))
    sr = [[format_number(r.rate_hz, "d"), r.controller,
           "–" if r.phi_3_m2 is None else format_number(r.phi_3_m2, ".3g"), r.status,
           *(format_number(x, ".3g") for x in (
               r.startup_overshoot_pct, r.startup_settling_s, r.torque_peak_deviation_rad_s,
               r.u_total_variation_v, r.u_change_per_sample_v, 100 * r.saturated_fraction,
               r.final_error_pct, r.window_mean_error_pct, r.window_max_error_pct)),
           window_tracks(r)]
          for r in srows]
    default_phi3 = max((r.phi_3_m2 for r in srows if r.controller == "dsc"
                        and r.phi_3_m2 is not None and r.rate_hz == SAMPLE_RATES_HZ[0]),
                       default=None)
    limit = SampleRateStudy.LIMIT_CYCLE_V
    dsc_ok = [r.rate_hz for r in srows if r.controller == "dsc"
              and r.phi_3_m2 == default_phi3
              and r.u_change_per_sample_v < limit and r.window_max_error_pct is not None
              and r.window_max_error_pct < TRACK_PCT]
    pid_tv = [r.u_change_per_sample_v for r in srows if r.controller == "pid"]
    return "\n".join([
        "The same gains at lower controller rates (`torque-step`); the first prototype (docs/model.md) found "
        "that its DSC gains did not hold at 1 kHz. TV(u) per sample shows a limit cycle: "
        "u swinging by volts from one sample to the next. A limit cycle's last sample is "
        f"luck, so tracking is judged on the last {window:g} s: the worst |ref - omega| "
        "there (the mean beside it). The last rows rerun the DSC family at "
        f"{RETUNED_RATE_HZ / 1e3:g} kHz with a wider valve-area layer phi_3, every other gain "
        "the same.",
        "",
        markdown_table(["rate (Hz)", "controller", "phi_3 (m^2)", "status",
                        "start-up overshoot (%)", "settling (s)", "torque-step peak (rad/s)",
                        "TV(u) (V)", "TV(u) per sample (V)", "saturated (%)", "final error (%)",
                        f"mean error, last {window:g} s (%)",
                        f"worst error, last {window:g} s (%)",
                        f"tracks (worst < {TRACK_PCT:g} %)"], sr),
        "",
        (f"The DSC gains need a controller rate of at least {min(dsc_ok):g} Hz here (u changes "
         f"by less than {limit:g} V per sample and the error stays inside {TRACK_PCT:g} %); "
         "below it u limit-cycles. " if dsc_ok else "")
        + (f"The PI's u changes by at most {max(pid_tv):.2g} V per sample at every rate."
           if pid_tv else ""),
        "",
        _rate_limit_text(product),
        "",
    ])


STUDY = Study(name="sample_rate", title="Controller rate", product=SampleRateStudy,
              runs=runs, compute=compute, section=section)
