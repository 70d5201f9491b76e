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

Tail window (the last ``max(1, min(n, round(0.2 / ts)))`` samples, ``e = omega - ref``):
``tail_mean_error_rad_s``, ``tail_min_error_rad_s``, ``tail_max_error_rad_s``,
``tail_reference_rad_s`` (the reference at the last sample), ``tail_reversals`` (direction
reversals of e with hysteresis h = 1e-3 max(|tail reference|, 1): the first move of more
than h from the window's first value sets a direction; a new extremum in that direction
extends it; a move back by more than h from the extremum is a reversal and starts the
other direction), ``tail_saturated_samples`` (|u_cmd| >= u_max),
``tail_radicand_clipped_samples`` (samples whose integration clipped the plant's
radicand) and ``tail_authority_samples`` (DSC family: |s(x2/phi2)| == 1; PID: 0).

One definition: the sums run sample by sample in compiled code
(`ehvs_analysis._kernels.metrics_sample`), fed by the engine's loop for every sweep row
and, here, by `_kernels.trace_metrics` from a run's channels; the sums are plain
running sums in time order.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .._kernels import (
    GROWTH_RESOLUTION,
    SETTLING_BAND,
    RunMetric,
    SegmentKind,
    SegmentMetric,
    authority,
    trace_metrics,
)
from ..errors import require_type
from ..io.json_safe import json_safe
from ..run import Run
from ..segments import segment_starts
from ..tables import format_number

__all__ = ["GROWTH_RESOLUTION", "SETTLING_BAND", "RunMetrics", "SegmentMetrics", "compute_metrics",
           "format_metrics_table", "growth_samples"]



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
    tail_mean_error_rad_s: float = math.nan
    tail_min_error_rad_s: float = math.nan
    tail_max_error_rad_s: float = math.nan
    tail_reference_rad_s: float = math.nan
    tail_reversals: float = math.nan
    tail_saturated_samples: float = math.nan
    tail_radicand_clipped_samples: float = math.nan
    tail_authority_samples: float = math.nan
    segments: list[SegmentMetrics] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; NaN becomes None."""
        return json_safe(asdict(self))


RUN_METRIC_NAMES = tuple(m.name.lower() for m in RunMetric)
SEGMENT_METRIC_NAMES = tuple(m.name.lower() for m in SegmentMetric)
SEGMENT_KIND_NAMES = tuple("" if k == SegmentKind.NONE else k.name.lower() for k in SegmentKind)


def growth_samples(v: np.ndarray) -> np.ndarray:
    """``v[k+1] - v[k] > GROWTH_RESOLUTION * max(v)`` for each k: where V grows (length n - 1)."""
    return np.diff(v) > GROWTH_RESOLUTION * np.nanmax(v)


def _clipped_samples(run: Run) -> np.ndarray:
    """Per sample, the RK4 stages that clipped the plant's radicand: from `simulate`
    (`Run.sample_counts`), none for a run whose counter is 0, else unknown (NaN: run
    files keep the counter, not the samples)."""
    n = len(run)
    got = run.sample_counts.get("plant_radicand_clipped")
    if got is not None and len(got) == n:
        return np.asarray(got, dtype=float)
    if run.counters.get("plant_radicand_clipped", 1) == 0:
        return np.zeros(n)
    return np.full(n, math.nan)  # a run read back from a file, which clipped somewhere


def compute_metrics(run: Run) -> RunMetrics:
    """Compute the metrics of a run (see the module docstring for definitions)."""
    require_type("run", run, Run, hint=" (from simulate or load_run)")
    cfg = run.config
    sc = cfg.scenario
    ts = cfg.settings.sample_time_s
    n = len(run)
    ch = {k: np.ascontiguousarray(run[k], dtype=float)
          for k in ("t_s", "omega_rad_s", "omega_ref_rad_s", "torque_nm", "u_v", "u_cmd_v",
                    "lyapunov_v", "x2")}
    auth = np.zeros(n)
    authority(int(cfg.controller.kind), cfg.controller.pack(), ch["x2"], auth)
    clipped = _clipped_samples(run) if n else np.zeros(0)
    starts = segment_starts(sc)
    idx = np.array([round(s / ts) for s, _ in starts], dtype=np.int64)
    isref = np.array([k == "reference" for _, k in starts], dtype=np.bool_)
    mout = np.empty(len(RunMetric))
    sout = np.empty((max(1, len(starts)), len(SegmentMetric)))
    skind = np.empty(max(1, len(starts)), dtype=np.int64)
    trace_metrics(ch["t_s"], ch["omega_rad_s"], ch["omega_ref_rad_s"], ch["torque_nm"], ch["u_v"],
                  ch["u_cmd_v"], ch["lyapunov_v"], auth, np.nan_to_num(clipped, nan=0.0), ts,
                  cfg.params.max_voltage_v, float(sc.initial_state[0]), idx, isref,
                  SETTLING_BAND, GROWTH_RESOLUTION, mout, sout, skind)
    values: dict[str, Any] = dict(zip(RUN_METRIC_NAMES, (float(x) for x in mout), strict=True))
    values["samples"] = int(mout[RunMetric.SAMPLES])
    if n and np.isnan(clipped).any():
        values["tail_radicand_clipped_samples"] = math.nan
    segments = [
        SegmentMetrics(kind=SEGMENT_KIND_NAMES[skind[j]],
                       **dict(zip(SEGMENT_METRIC_NAMES, (float(x) for x in sout[j]), strict=True)))
        for j in range(len(skind)) if skind[j] != SegmentKind.NONE
    ]
    return RunMetrics(scenario=sc.name, controller=cfg.controller.name, status=run.status,
                      segments=segments, **values)


_BIG = 1e5
"""Beyond it in magnitude, a fixed-point column of the text table gives way to 4
significant digits."""


def _cells(*columns: tuple[float, int, str]) -> str:
    """``(value, width, precision)`` as right-aligned `format_number` cells of that width,
    each behind a space that keeps columns apart however wide a number gets."""
    def spec(v: float, precision: str) -> str:
        return ".4g" if v is not None and math.isfinite(v) and abs(v) >= _BIG else precision

    return "".join(f" {format_number(v, spec(v, p)):>{w - 1}}" for v, w, p in columns)


def format_metrics_table(metrics: list[RunMetrics]) -> str:
    """A fixed-width text table: one row per segment of each run, then per-run figures."""
    head = (f"{'scenario':<17}{'controller':<13}{'seg start':>9} {'kind':<9}{'rise s':>8}"
            f"{'OS %':>7}{'settle s':>9}{'ss err':>9}{'peak dev':>9}")
    lines = [head, "-" * len(head)]
    for m in metrics:
        for s in m.segments:
            lines.append(
                f"{m.scenario:<17}{m.controller:<13}{s.start_s:>9.3f} {s.kind:<9}"
                + _cells((s.rise_time_s, 8, ".4f"), (s.overshoot_pct, 7, ".2f"),
                         (s.settling_time_s, 9, ".4f"), (s.steady_state_error_rad_s, 9, ".4f"),
                         (s.peak_deviation_rad_s, 9, ".3f"))
            )
    lines.append("")
    head2 = (f"{'scenario':<17}{'controller':<13}{'status':<7}{'IAE':>9}{'ISE':>10}{'ITAE':>9}"
             f"{'TV(u) V':>10}{'max|u| V':>9}{'sat %':>7}{'dV>0 %':>8}{'final err %':>12}")
    lines += [head2, "-" * len(head2)]
    for m in metrics:
        lines.append(
            f"{m.scenario:<17}{m.controller:<13}{m.status:<7}"
            + _cells((m.iae, 9, ".4f"), (m.ise, 10, ".4f"), (m.itae, 9, ".4f"),
                     (m.u_total_variation_v, 10, ".2f"), (m.u_max_abs_v, 9, ".3f"),
                     (100 * m.saturated_fraction, 7, ".2f"),
                     (100 * m.dv_dt_positive_fraction, 8, ".2f"), (m.final_error_pct, 12, ".4f"))
        )
    return "\n".join(lines)
