"""What happened in a run, named: `classify` turns a run's tail-window statistics into an
``outcome`` and `outcome_cause` into the limit that held it there.

Outcomes (`OUTCOMES`, exactly these strings):

* ``tracks``: the mean speed error over the tail window is inside the tracking band
  (`TRACK_BAND` of the reference) and the speed does not oscillate beyond it.
* ``offset``: settled with a steady error beyond the tracking band but short of a stall
  (`STALL_BAND`); its size is ``tail_mean_error_rad_s``.
* ``limit-cycle``: a sustained oscillation: at least `CYCLE_REVERSALS` direction
  reversals inside the window with an amplitude ``(max - min) / 2`` beyond the tracking
  band; its amplitude and period (`amplitude`, `period_s`) come from the window, never
  from one sample.
* ``stall``: far from the reference for good: the mean error beyond the settling band
  (`STALL_BAND` of the reference), so the run never settles.
* ``diverged``: the run left finite values or its plausibility bounds (status
  ``failed``), or its tail holds no finite number.
* ``invalid``: the configuration was rejected (status ``invalid``), nothing ran.

Causes (`CAUSES`; ``""`` when none holds or the outcome is ``tracks``, ``diverged`` or
``invalid``), in this order of precedence, each when it held on at least `CAUSE_SHARE`
of the window's samples: ``u-saturated`` (the held voltage at its limit), ``radicand-
clipped`` (the valve's orifice radicand P_s - p_L sign(A_sv) clipped at 0: the supply
cannot drive the flow), ``authority-cap`` (the controller's correction at its cap; for
the DSC family the pressure-surface term k2 s(x2/phi2) at |s| = 1). A physical limit
outranks a design limit: when the valve is saturated the cap does not matter.

The statistics (`TAIL_STATS`, names of the per-run metric layout) are defined over the
tail window W, the last ``max(1, min(n, round(0.2 / ts)))`` samples, with
``e = omega - omega_ref`` (the true speed); see `tail_stats`, which computes them from a
run's logged channels with numpy alone, the independent check of the compiled ones.

`classify` and `outcome_cause` take numpy arrays (a whole block's columns, no Python
per run) or scalars (then they return a ``str``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from ..errors import ParameterError, require_type
from ..run import Run
from .metrics import SETTLING_BAND

__all__ = [
    "CAUSES",
    "CAUSE_SHARE",
    "CYCLE_REVERSALS",
    "OUTCOMES",
    "STALL_BAND",
    "TAIL_STATS",
    "TAIL_WINDOW_S",
    "TRACK_BAND",
    "amplitude",
    "classify",
    "classify_columns",
    "count_reversals",
    "metrics_outcome",
    "outcome_cause",
    "period_s",
    "run_outcome",
    "tail_samples",
    "tail_stats",
    "tail_stats_many",
]

OUTCOMES = ("tracks", "offset", "limit-cycle", "stall", "diverged", "invalid")
CAUSES = ("", "u-saturated", "radicand-clipped", "authority-cap")

TAIL_WINDOW_S = 0.2
"""The tail window (s): the report's settling band is reached within 0.15 s of a change,
so 0.2 s at a run's end is past every transient a tracking run has, and holds at least
two periods of any oscillation faster than 10 Hz (the limit cycles seen are 75-100 Hz)."""

TRACK_BAND = 0.005
"""Tracking band: |mean error| < 0.5 % of the reference (the report's tracking limit,
``final |error| < 0.5 %``), which also bounds an oscillation that still counts as
tracking (amplitude within the band)."""

STALL_BAND = SETTLING_BAND
"""A mean error beyond the 2 % settling band (`metrics.SETTLING_BAND`) is a stall: the run
never settles. Inside it, beyond the tracking band, it is an offset. On the plausible set
the DSC family's boundary-layer offsets end below 0.9 % (bounded by the layer, phi_1 =
0.6 rad/s, 1.5 % of 40 rad/s) and the runs held at the pressure layer's cap sit at 6.5-104 %:
the band lies in the empty gap between."""

CYCLE_REVERSALS = 4
"""Reversals that make an oscillation sustained: two full periods inside the window. A
settling transient's overshoot and undershoot give at most two."""

CAUSE_SHARE = 0.5
"""A limit is the cause when it held on at least half of the window's samples: the state
the run ends in, not a touch in passing."""

REVERSAL_HYSTERESIS = 1e-3
"""Hysteresis of a reversal, as a fraction of max(|reference|, 1 rad/s): far below the
tracking band, far above round-off and the loop's sample-to-sample ripple."""

TAIL_STATS = (
    "tail_mean_error_rad_s",
    "tail_min_error_rad_s",
    "tail_max_error_rad_s",
    "tail_reference_rad_s",
    "tail_reversals",
    "tail_saturated_samples",
    "tail_radicand_clipped_samples",
    "tail_authority_samples",
)
"""The tail-window statistics, named as in the per-run metric layout."""


def _scale(reference: Any) -> np.ndarray:
    """max(|reference|, 1 rad/s): the size bands are fractions of (1 rad/s near zero)."""
    return np.maximum(np.abs(np.asarray(reference, dtype=float)), 1.0)


def tail_samples(n: Any, sample_time_s: Any) -> Any:
    """Samples of the tail window of a run of ``n`` samples: max(1, min(n, round(0.2 / ts)))."""
    m = np.maximum(1, np.minimum(np.asarray(n), np.rint(TAIL_WINDOW_S / np.asarray(
        sample_time_s, dtype=float)).astype(np.int64)))
    return int(m) if np.ndim(m) == 0 else m


def amplitude(tail_min_error_rad_s: Any, tail_max_error_rad_s: Any) -> Any:
    """(max - min) / 2 over the window (rad/s)."""
    a = (np.asarray(tail_max_error_rad_s, dtype=float)
         - np.asarray(tail_min_error_rad_s, dtype=float)) / 2.0
    return float(a) if np.ndim(a) == 0 else a


def period_s(tail_reversals: Any) -> Any:
    """2 W / reversals when reversals >= 2 (two reversals a period), else NaN (s)."""
    r = np.asarray(tail_reversals, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(r >= 2, 2.0 * TAIL_WINDOW_S / r, math.nan)
    return float(p) if np.ndim(p) == 0 else p


def _out(x: np.ndarray, scalar: bool) -> Any:
    return str(x.reshape(-1)[0]) if scalar else x


def classify(status: Any, tail_mean_error_rad_s: Any, tail_min_error_rad_s: Any,
             tail_max_error_rad_s: Any, tail_reference_rad_s: Any, tail_reversals: Any) -> Any:
    """The outcome of each run (see the module docstring) from its status and tail statistics.

    Arrays of one length (or scalars, broadcast) in, an object array of `OUTCOMES` out; all
    scalars in, a ``str`` out. ``status`` is ``"ok"``, ``"failed"`` or ``"invalid"``.
    """
    scalar = all(np.ndim(x) == 0 for x in (status, tail_mean_error_rad_s, tail_min_error_rad_s,
                                           tail_max_error_rad_s, tail_reference_rad_s,
                                           tail_reversals))
    st = np.asarray(status, dtype=object)
    mean, lo, hi, ref, rev = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (tail_mean_error_rad_s, tail_min_error_rad_s,
                                               tail_max_error_rad_s, tail_reference_rad_s,
                                               tail_reversals)))
    st = np.broadcast_to(st, mean.shape)
    bad = set(np.unique(st.astype(str))) - {"ok", "failed", "invalid"}
    if bad:
        raise ParameterError(f"status {str(sorted(bad)[0])!r}; allowed: ok, failed, invalid")
    scale = _scale(ref)
    finite = np.isfinite(mean) & np.isfinite(lo) & np.isfinite(hi) & np.isfinite(ref)
    amp = (hi - lo) / 2.0
    cycle = (rev >= CYCLE_REVERSALS) & (amp > TRACK_BAND * scale)
    err = np.abs(mean)
    out = np.select(
        [st == "invalid", (st == "failed") | ~finite, cycle, err > STALL_BAND * scale,
         err >= TRACK_BAND * scale],
        ["invalid", "diverged", "limit-cycle", "stall", "offset"], default="tracks",
    ).astype(object)
    return _out(out, scalar)


def outcome_cause(outcome: Any, window_samples: Any, tail_saturated_samples: Any,
                  tail_radicand_clipped_samples: Any, tail_authority_samples: Any) -> Any:
    """The limit that held a run at its outcome (`CAUSES`), for offsets, limit cycles and
    stalls; ``""`` otherwise. Arrays or scalars, as `classify`."""
    scalar = all(np.ndim(x) == 0 for x in (outcome, window_samples, tail_saturated_samples,
                                           tail_radicand_clipped_samples, tail_authority_samples))
    oc = np.asarray(outcome, dtype=object)
    m, sat, clip, auth = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (window_samples, tail_saturated_samples,
                                               tail_radicand_clipped_samples,
                                               tail_authority_samples)))
    oc = np.broadcast_to(oc, m.shape)
    held = np.isin(oc.astype(str), ("offset", "limit-cycle", "stall"))
    need = CAUSE_SHARE * m
    out = np.select(
        [held & (sat >= need), held & (clip >= need), held & (auth >= need)],
        ["u-saturated", "radicand-clipped", "authority-cap"], default="",
    ).astype(object)
    return _out(out, scalar)


def classify_columns(cols: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """``outcome``, ``outcome_cause``, ``tail_amplitude_rad_s`` and ``tail_period_s`` of a
    block's (or a results table's) columns: ``status``, ``samples``, ``duration_s`` and the
    `TAIL_STATS`. Rows that never ran (``invalid``) may hold NaN."""
    missing = [k for k in ("status", "samples", "duration_s", *TAIL_STATS) if k not in cols]
    if missing:
        raise ParameterError(f"columns lack {', '.join(missing)}; allowed: a sweep's rows with "
                             "the tail-window statistics")
    n = np.asarray(cols["samples"], dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.asarray(cols["duration_s"], dtype=float) / np.maximum(n - 1.0, 1.0)
    m = np.where(np.isfinite(ts) & (ts > 0) & (n >= 1),
                 np.maximum(1.0, np.minimum(n, np.rint(TAIL_WINDOW_S / np.where(ts > 0, ts, 1.0)))),
                 1.0)
    s = {k: np.asarray(cols[k]) for k in TAIL_STATS}
    outcome = classify(np.asarray(cols["status"], dtype=object), s["tail_mean_error_rad_s"],
                       s["tail_min_error_rad_s"], s["tail_max_error_rad_s"],
                       s["tail_reference_rad_s"], s["tail_reversals"])
    cause = outcome_cause(outcome, m, s["tail_saturated_samples"],
                          s["tail_radicand_clipped_samples"], s["tail_authority_samples"])
    return {"outcome": np.asarray(outcome, dtype=object),
            "outcome_cause": np.asarray(cause, dtype=object),
            "tail_amplitude_rad_s": np.asarray(amplitude(s["tail_min_error_rad_s"],
                                                         s["tail_max_error_rad_s"])),
            "tail_period_s": np.asarray(period_s(s["tail_reversals"]))}


def metrics_outcome(status: str, metrics: Any) -> tuple[str, str]:
    """``(outcome, outcome_cause)`` of one run from its `RunMetrics` (the compiled tail
    statistics `compute_metrics` already holds): the rule `classify_columns` applies to a
    sweep's rows, so a run and its sweep row are named alike by construction."""
    cols = {k: np.array([getattr(metrics, k)], dtype=float)
            for k in ("samples", "duration_s", *TAIL_STATS)}
    got = classify_columns({"status": np.array([status], dtype=object), **cols})
    return str(got["outcome"][0]), str(got["outcome_cause"][0])


# ---------------------------------------------------------------------------
# The statistics from a logged trace (numpy; the independent check of the compiled ones)


def count_reversals(e: np.ndarray, hysteresis: Any) -> Any:
    """Direction reversals of each row of ``e`` (1-D: one series) with hysteresis ``h``.

    State (direction, extremum): the first move of more than h from the first sample sets
    the direction (not a reversal); then the extremum follows e while e moves on, and a
    move back from it of more than h is a reversal (the direction flips, the extremum
    restarts at e). NaN samples are skipped.
    """
    x = np.atleast_2d(np.asarray(e, dtype=float))
    h = np.broadcast_to(np.asarray(hysteresis, dtype=float), x.shape[:1])
    direction = np.zeros(x.shape[0])
    ext = x[:, 0].copy()
    count = np.zeros(x.shape[0], dtype=np.int64)
    for k in range(1, x.shape[1]):
        v = x[:, k]
        ok = np.isfinite(v)
        start_nan = ~np.isfinite(ext) & ok
        ext = np.where(start_nan, v, ext)
        up = ok & (direction > 0)
        down = ok & (direction < 0)
        flat = ok & (direction == 0)
        ext = np.where(up & (v > ext), v, ext)
        ext = np.where(down & (v < ext), v, ext)
        back = (up & (v < ext - h)) | (down & (v > ext + h))
        count += back
        direction = np.where(back, -direction, direction)
        first_up = flat & (v > ext + h)
        first_down = flat & (v < ext - h)
        direction = np.where(first_up, 1.0, np.where(first_down, -1.0, direction))
        ext = np.where(back | first_up | first_down, v, ext)
    return int(count[0]) if np.ndim(e) == 1 else count


def _switch(x: np.ndarray, phi: float, mode: str) -> np.ndarray:
    if mode == "sign":
        return np.sign(x)
    if mode == "sat":
        return np.clip(x / phi, -1.0, 1.0)
    return np.tanh(x / phi)


def _rhs(w: np.ndarray, p: np.ndarray, a: np.ndarray, u: np.ndarray, tl: np.ndarray,
         c: np.ndarray) -> tuple[np.ndarray, ...]:
    from .._kernels import PC

    s = np.sign(a)
    rad = c[PC.PS] - p * s
    clipped = rad < 0.0
    rad = np.where(clipped, 0.0, rad)
    dw = -c[PC.A1] * w + c[PC.A2] * p + tl / c[PC.J]
    dp = -c[PC.A4] * w - c[PC.A5] * p + c[PC.A6] * np.sqrt(rad) * a
    da = -c[PC.A7] * a + c[PC.A8] * u
    return dw, dp, da, clipped


def _clipped_samples(run: Run, k0: int, *, counts: bool = False) -> np.ndarray:
    """Per sample from ``k0``: whether any RK4 stage of its substeps clipped the plant's
    radicand (``counts``: how many stages did), integrating again from the logged state
    with the held u (numpy)."""
    from ..model.params import plant_coefficients

    cfg = run.config
    c = plant_coefficients(cfg.params)
    ts, nsub = cfg.settings.sample_time_s, cfg.settings.substeps
    h = ts / nsub
    w = run["omega_rad_s"][k0:].copy()
    p = run["p_load_pa"][k0:].copy()
    a = run["valve_area_m2"][k0:].copy()
    u = run["u_v"][k0:]
    t = run["t_s"][k0:]
    clips = np.zeros(len(w), dtype=np.int64)
    for j in range(nsub):
        tl = cfg.scenario.torque_at(t + j * h)
        d1 = _rhs(w, p, a, u, tl, c)
        d2 = _rhs(w + 0.5 * h * d1[0], p + 0.5 * h * d1[1], a + 0.5 * h * d1[2], u, tl, c)
        d3 = _rhs(w + 0.5 * h * d2[0], p + 0.5 * h * d2[1], a + 0.5 * h * d2[2], u, tl, c)
        d4 = _rhs(w + h * d3[0], p + h * d3[1], a + h * d3[2], u, tl, c)
        clips += d1[3].astype(np.int64) + d2[3] + d3[3] + d4[3]
        w = w + h / 6.0 * (d1[0] + 2.0 * d2[0] + 2.0 * d3[0] + d4[0])
        p = p + h / 6.0 * (d1[1] + 2.0 * d2[1] + 2.0 * d3[1] + d4[1])
        a = a + h / 6.0 * (d1[2] + 2.0 * d2[2] + 2.0 * d3[2] + d4[2])
    return clips if counts else clips > 0


def _window_stats(run: Run) -> tuple[dict[str, float], np.ndarray, float]:
    """The statistics but the reversals, the window's error and its reversal hysteresis."""
    require_type("run", run, Run, hint=" (from simulate or load_run)")
    n = len(run)
    cfg = run.config
    if n == 0:
        return ({k: (math.nan if k.endswith("_rad_s") else 0.0) for k in TAIL_STATS},
                np.full(1, math.nan), 1.0)
    m = tail_samples(n, cfg.settings.sample_time_s)
    k0 = n - m
    e = run["omega_rad_s"][k0:] - run["omega_ref_rad_s"][k0:]
    ref = float(run["omega_ref_rad_s"][-1])
    umax = cfg.params.max_voltage_v
    sat = int(np.sum(np.abs(run["u_cmd_v"][k0:]) >= umax))
    gains = getattr(cfg.controller, "dsc", None)
    if gains is None:
        auth = 0
    else:
        s = _switch(run["x2"][k0:], gains.phi_2_pa, gains.switching)
        auth = int(np.sum(np.abs(s) == 1.0))
    stats = {
        "tail_mean_error_rad_s": float(np.mean(e)),
        "tail_min_error_rad_s": float(np.min(e)),
        "tail_max_error_rad_s": float(np.max(e)),
        "tail_reference_rad_s": ref,
        "tail_reversals": 0.0,
        "tail_saturated_samples": float(sat),
        "tail_radicand_clipped_samples": float(np.sum(_clipped_samples(run, k0))),
        "tail_authority_samples": float(auth),
    }
    return stats, e, REVERSAL_HYSTERESIS * max(abs(ref), 1.0)


def tail_stats(run: Run) -> dict[str, float]:
    """The `TAIL_STATS` of a run from its logged channels (numpy alone).

    The radicand is checked by integrating each window sample again from its logged
    state (the RK4 stages the loop evaluated); the authority cap from the logged x2 and
    the gains (|s(x2/phi_2)| = 1; never for PID). A run of no sample gives NaN and zeros.
    """
    stats, e, h = _window_stats(run)
    stats["tail_reversals"] = float(count_reversals(e, h))
    return stats


def tail_stats_many(runs: Iterable[Run]) -> dict[str, np.ndarray]:
    """`tail_stats` of many runs as columns (one pass; the reversals counted for all the
    windows at once). The runs are consumed one by one, so an iterator of simulations
    holds one run at a time."""
    rows, windows, hs = [], [], []
    for run in runs:
        stats, e, h = _window_stats(run)
        rows.append(stats)
        windows.append(e)
        hs.append(h)
    cols = {k: np.array([r[k] for r in rows], dtype=float) for k in TAIL_STATS}
    if rows:
        width = max(len(e) for e in windows)
        x = np.full((len(rows), width), math.nan)
        for i, e in enumerate(windows):
            x[i, : len(e)] = e
        cols["tail_reversals"] = count_reversals(x, np.array(hs)).astype(float)
    return cols


def run_outcome(run: Run) -> tuple[str, str, dict[str, float]]:
    """``(outcome, outcome_cause, tail statistics)`` of one run, from its trace (`tail_stats`)."""
    s = tail_stats(run)
    oc = classify(run.status, s["tail_mean_error_rad_s"], s["tail_min_error_rad_s"],
                  s["tail_max_error_rad_s"], s["tail_reference_rad_s"], s["tail_reversals"])
    m = tail_samples(len(run), run.config.settings.sample_time_s) if len(run) else 1
    cause = outcome_cause(oc, m, s["tail_saturated_samples"], s["tail_radicand_clipped_samples"],
                          s["tail_authority_samples"])
    return oc, cause, s
