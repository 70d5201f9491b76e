"""Performance metrics of a run: per segment (each reference or torque change opens
one) and per run. Computed from the true speed, not the measurement.

Definitions
-----------
Segment start values: ``y0`` is the speed at the segment's start, the target is the
reference in the segment, ``step`` is the reference change (for the first segment,
the reference minus the initial speed).

* rise time: 10 % to 90 % of the way from ``y0`` to the target (reference segments).
* overshoot: largest excursion past the target in the step's direction, in % of |step|.
* settling time: from the segment start to the last sample outside the band
  ``|omega - ref| <= 2 % |step|``; NaN if still outside at the segment's end.
* torque segments (the torque changes, the reference does not): ``peak_deviation``
  = max |omega - ref|, and ``recovery_time`` = time until |omega - ref| stays within
  2 % of the reference (the band a reference step of that size would get); NaN if
  never. Their settling time is the recovery time. ``recovery_10pct_s``: time until
  |omega - ref| stays within 10 % of the peak deviation (a band tied to the
  disturbance: a controller that keeps an offset of more than a tenth of its dip
  never recovers by it); NaN if never.
* steady-state error: mean of ``ref - omega`` over the last 10 % of the segment.

Per run: IAE, ISE, ITAE of ``e = ref - omega`` (time from the run's start), total
variation of the held u (a chattering measure), max |u|, fraction of samples
saturated, and the fraction of samples where the sampled dV/dt > 0 (DSC family).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import require_type
from ..io.json_safe import json_safe
from ..run import Run
from ..segments import segment_starts, settle_time
from ..tables import format_number

__all__ = ["RunMetrics", "SegmentMetrics", "compute_metrics", "format_metrics_table",
           "growth_samples"]

SETTLING_BAND = 0.02


@dataclass(frozen=True)
class SegmentMetrics:
    """Metrics of one segment of a run (s, rad/s, %)."""

    start_s: float
    end_s: float
    kind: str  # "reference" or "torque"
    target_rad_s: float
    step_rad_s: float
    torque_nm: float
    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    steady_state_error_rad_s: float
    peak_deviation_rad_s: float
    recovery_time_s: float
    recovery_10pct_s: float = math.nan


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of a run: per-run figures and the segment list."""

    scenario: str
    controller: str
    status: str
    samples: int
    duration_s: float
    iae: float
    ise: float
    itae: float
    u_total_variation_v: float
    u_max_abs_v: float
    saturated_fraction: float
    dv_dt_positive_fraction: float
    final_error_rad_s: float
    final_error_pct: float
    segments: list[SegmentMetrics] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; NaN becomes None."""
        return json_safe(asdict(self))


def _segment(t: np.ndarray, w: np.ndarray, ref: np.ndarray, tq: np.ndarray, i0: int, i1: int,
             kind: str, y0: float, ts: float) -> SegmentMetrics:
    tt, ww, rr = t[i0:i1], w[i0:i1], ref[i0:i1]
    target = float(rr[0])
    step = target - y0
    err = ww - rr
    nan = math.nan
    rise = overshoot = settling = recovery = nan
    tail = max(1, round(0.1 * (i1 - i0)))
    sse = float(np.mean(-err[-tail:]))
    peak = float(np.max(np.abs(err))) if kind == "torque" else nan
    if kind == "reference" and abs(step) > 0.0:
        frac = (ww - y0) / step
        i10 = np.argmax(frac >= 0.1) if np.any(frac >= 0.1) else -1
        i90 = np.argmax(frac >= 0.9) if np.any(frac >= 0.9) else -1
        if i10 >= 0 and i90 >= 0:
            rise = float(tt[i90] - tt[i10])
        overshoot = float(max(0.0, np.max((ww - target) * np.sign(step))) / abs(step) * 100.0)
        band = SETTLING_BAND * abs(step)
    else:
        band = SETTLING_BAND * abs(target)
    t_in = settle_time(tt, ~(np.abs(err) > band))
    rec10 = nan
    if kind == "reference":
        settling = t_in
    else:
        recovery = t_in
        settling = t_in
        if peak > 0.0:
            rec10 = settle_time(tt, ~(np.abs(err) > 0.1 * peak))
    return SegmentMetrics(
        start_s=float(tt[0]), end_s=float(tt[-1] + ts), kind=kind, target_rad_s=target,
        step_rad_s=float(step), torque_nm=float(tq[i0]), rise_time_s=rise,
        overshoot_pct=overshoot, settling_time_s=settling, steady_state_error_rad_s=sse,
        peak_deviation_rad_s=peak, recovery_time_s=recovery, recovery_10pct_s=rec10,
    )


GROWTH_RESOLUTION = 1e-9
"""Increments of a Lyapunov function below this fraction of its peak are round-off."""


def growth_samples(v: np.ndarray) -> np.ndarray:
    """``v[k+1] - v[k] > GROWTH_RESOLUTION * max(v)`` for each k: where V grows (length n - 1)."""
    return np.diff(v) > GROWTH_RESOLUTION * np.nanmax(v)


def compute_metrics(run: Run) -> RunMetrics:
    """Compute the metrics of a run (see the module docstring for definitions)."""
    require_type("run", run, Run, hint=" (from simulate or load_run)")
    cfg = run.config
    sc = cfg.scenario
    ts = cfg.settings.sample_time_s
    t, w, ref = run["t_s"], run["omega_rad_s"], run["omega_ref_rad_s"]
    tq, u, ucmd = run["torque_nm"], run["u_v"], run["u_cmd_v"]
    n = len(t)
    nan = math.nan
    if n < 2:
        return RunMetrics(sc.name, cfg.controller.name, run.status, n, n * ts, nan, nan, nan, nan,
                          nan, nan, nan, nan, nan, [])
    starts = segment_starts(sc)
    idx = [round(s / ts) for s, _ in starts]
    idx = [i for i in idx if i < n]
    bounds = [*idx, n]
    segments = []
    for k, (i0, i1) in enumerate(itertools.pairwise(bounds)):
        if i1 - i0 < 2:
            continue
        kind = starts[k][1]
        y0 = float(sc.initial_state[0]) if i0 == 0 else float(ref[i0 - 1])
        segments.append(_segment(t, w, ref, tq, i0, i1, kind, y0, ts))
    e = ref - w
    iae = float(np.sum(np.abs(e)) * ts)
    ise = float(np.sum(e * e) * ts)
    itae = float(np.sum(t * np.abs(e)) * ts)
    umax = cfg.params.max_voltage_v
    v = run["lyapunov_v"]
    if np.all(np.isnan(v)):
        dvpos = nan
    else:
        dvpos = float(np.mean(growth_samples(v)))
    final_ref = float(ref[-1])
    final_err = float(ref[-1] - w[-1])
    return RunMetrics(
        scenario=sc.name,
        controller=cfg.controller.name,
        status=run.status,
        samples=n,
        duration_s=float((n - 1) * ts),
        iae=iae,
        ise=ise,
        itae=itae,
        u_total_variation_v=float(np.sum(np.abs(np.diff(u)))),
        u_max_abs_v=float(np.max(np.abs(u))),
        saturated_fraction=float(np.mean(np.abs(ucmd) > umax)),
        dv_dt_positive_fraction=dvpos,
        final_error_rad_s=final_err,
        final_error_pct=float(abs(final_err) / abs(final_ref) * 100.0) if final_ref else nan,
        segments=segments,
    )


def _fmt(v: float, spec: str) -> str:
    # A leading space keeps columns apart however wide a number gets; beyond 1e5 the
    # fixed-point spec gives way to 4 significant digits.
    precision = "." + spec.split(".")[1]  # "9.4f" -> ".4f"; the caller right-aligns
    big = v is not None and math.isfinite(v) and abs(v) >= 1e5
    return " " + format_number(v, ".4g" if big else precision)


def format_metrics_table(metrics: list[RunMetrics]) -> str:
    """A fixed-width text table: one row per segment of each run, then per-run figures."""
    head = (f"{'scenario':<17}{'controller':<13}{'seg start':>9} {'kind':<9}{'rise s':>8}"
            f"{'OS %':>7}{'settle s':>9}{'ss err':>9}{'peak dev':>9}")
    lines = [head, "-" * len(head)]
    for m in metrics:
        for s in m.segments:
            lines.append(
                f"{m.scenario:<17}{m.controller:<13}{s.start_s:>9.3f} {s.kind:<9}"
                f"{_fmt(s.rise_time_s, '8.4f'):>8}{_fmt(s.overshoot_pct, '7.2f'):>7}"
                f"{_fmt(s.settling_time_s, '9.4f'):>9}{_fmt(s.steady_state_error_rad_s, '9.4f'):>9}"
                f"{_fmt(s.peak_deviation_rad_s, '9.3f'):>9}"
            )
    lines.append("")
    head2 = (f"{'scenario':<17}{'controller':<13}{'status':<7}{'IAE':>9}{'ISE':>10}{'ITAE':>9}"
             f"{'TV(u) V':>10}{'max|u| V':>9}{'sat %':>7}{'dV>0 %':>8}{'final err %':>12}")
    lines += [head2, "-" * len(head2)]
    for m in metrics:
        lines.append(
            f"{m.scenario:<17}{m.controller:<13}{m.status:<7}{_fmt(m.iae, '9.4f'):>9}"
            f"{_fmt(m.ise, '10.4f'):>10}{_fmt(m.itae, '9.4f'):>9}{_fmt(m.u_total_variation_v, '10.2f'):>10}"
            f"{_fmt(m.u_max_abs_v, '9.3f'):>9}{_fmt(100 * m.saturated_fraction, '7.2f'):>7}"
            f"{_fmt(100 * m.dv_dt_positive_fraction, '8.2f'):>8}{_fmt(m.final_error_pct, '12.4f'):>12}"
        )
    return "\n".join(lines)
