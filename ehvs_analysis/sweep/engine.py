"""The batched engine: a block of run configurations simulated and scored in one compiled call.

`run_block` packs a list of `RunConfig` into arrays and calls `_run_block` (numba),
which for each configuration runs the very loop `simulate` runs (`_loop` of
``simulation.py``, into one reused buffer) and computes the metrics of
`compute_metrics` in compiled code, so a block costs no Python per run beyond the
packing. What comes back is a table: one row per configuration, the scalar metrics
and the segment metrics, never the channels.

Same bits as ``ehvs simulate --json``: the loop is the same function on the same
inputs, and the metrics repeat `compute_metrics` operation for operation. Its sums
are numpy's (``np.sum`` is pairwise, in blocks of eight: `_pairwise_sum` is that
algorithm), its maxima, counts and comparisons are exact whatever the order. The
tests compare rows with `simulate` + `compute_metrics` to the last bit.

Row layout
----------
Per run, the columns of `RUN_METRICS` (the names of ``ehvs simulate --json``) and the
counters of `Run.counters`; per segment ``i`` (in the order of ``segments`` in that
JSON, from 0), ``seg{i}.{name}`` for each name in `SEGMENT_METRICS` plus
``seg{i}.kind`` ("reference" or "torque"). A run that failed has its metrics over
the samples before the failure, as `compute_metrics` gives for a truncated run, and
the segments it did not reach are missing (NaN, kind "").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..analysis.metrics import GROWTH_RESOLUTION, SETTLING_BAND, RunMetrics, SegmentMetrics
from ..model.params import plant_coefficients
from ..model.scenarios import OMEGA_LIMIT_RAD_S
from ..run import CHANNELS, RunConfig
from ..simulation import (
    PRESSURE_LIMIT_FACTOR,
    R_REF,
    R_T,
    R_TQ,
    R_U,
    R_UCMD,
    R_V,
    R_W,
    _loop,
    measurement_noise,
)

__all__ = ["COUNTERS", "RUN_METRICS", "SEGMENT_METRICS", "BlockResult", "run_block",
           "segment_columns", "warm_up"]

RUN_METRICS = ("samples", "duration_s", "iae", "ise", "itae", "u_total_variation_v",
               "u_max_abs_v", "saturated_fraction", "dv_dt_positive_fraction",
               "final_error_rad_s", "final_error_pct")
"""Per-run metrics, named as in `RunMetrics` and ``ehvs simulate --json``."""
SEGMENT_METRICS = ("start_s", "end_s", "target_rad_s", "step_rad_s", "torque_nm",
                   "rise_time_s", "overshoot_pct", "settling_time_s",
                   "steady_state_error_rad_s", "peak_deviation_rad_s", "recovery_time_s",
                   "recovery_10pct_s")
"""Per-segment metrics, named as in `SegmentMetrics`; the columns are ``seg{i}.{name}``."""
COUNTERS = ("plant_radicand_clipped", "controller_radicand_floored", "saturated_samples")
"""`Run.counters`, one integer column each."""

assert set(RUN_METRICS) < {f for f in RunMetrics.__dataclass_fields__}
assert set(SEGMENT_METRICS) < {f for f in SegmentMetrics.__dataclass_fields__}
_N_CHANNELS = len(CHANNELS)
(M_SAMPLES, M_DURATION, M_IAE, M_ISE, M_ITAE, M_TV, M_UMAX, M_SAT, M_DVPOS, M_FERR,
 M_FPCT) = range(len(RUN_METRICS))
(S_START, S_END, S_TARGET, S_STEP, S_TORQUE, S_RISE, S_OS, S_SETTLE, S_SSE, S_PEAK,
 S_RECOV, S_REC10) = range(len(SEGMENT_METRICS))
KIND_NONE, KIND_REFERENCE, KIND_TORQUE = 0, 1, 2
SEGMENT_KINDS = ("", "reference", "torque")


def segment_columns(n_segments: int) -> list[str]:
    """The flattened segment column names for ``n_segments`` segments."""
    return [f"seg{i}.{name}" for i in range(n_segments) for name in ("kind", *SEGMENT_METRICS)]


@njit(cache=True, error_model="numpy")
def _block_sum(a, lo, n):  # pragma: no cover - compiled
    """numpy's leaf: eight running sums for n <= 128 (plain sum below 8)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    m = n - n % 8
    while i < m:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, error_model="numpy")
def _pairwise_sum(a, lo, n):  # pragma: no cover - compiled
    """numpy's float64 ``add.reduce`` of ``a[lo:lo+n]``: pairwise, blocks of 8 (same bits).

    numpy recurses: above 128 values, sum(left) + sum(right) with the left part a
    multiple of 8 long. The recursion is unrolled here on explicit stacks (numba
    cannot cache a recursive function), adding in the same order.
    """
    task_lo = np.empty(128, dtype=np.int64)
    task_n = np.empty(128, dtype=np.int64)
    task_join = np.empty(128, dtype=np.bool_)
    vals = np.empty(128)
    nt = 1
    nv = 0
    task_lo[0], task_n[0], task_join[0] = lo, n, False
    while nt > 0:
        nt -= 1
        tl, tn, join = task_lo[nt], task_n[nt], task_join[nt]
        if join:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif tn <= 128:
            vals[nv] = _block_sum(a, tl, tn)
            nv += 1
        else:
            n2 = tn // 2
            n2 -= n2 % 8
            task_lo[nt], task_n[nt], task_join[nt] = tl, tn, True
            task_lo[nt + 1], task_n[nt + 1], task_join[nt + 1] = tl + n2, tn - n2, False
            task_lo[nt + 2], task_n[nt + 2], task_join[nt + 2] = tl, n2, False
            nt += 3
    return vals[0]


@njit(cache=True, error_model="numpy")
def _sum(a):  # pragma: no cover - compiled
    return 0.0 + _pairwise_sum(a, 0, a.shape[0])


@njit(cache=True, error_model="numpy")
def _round_half_even(x):  # pragma: no cover - compiled
    """Python's ``round(x)`` for a float (ties to even)."""
    f = math.floor(x)
    d = x - f
    if d > 0.5 or (d == 0.5 and f % 2.0 != 0.0):
        f += 1.0
    return int(f)


@njit(cache=True, error_model="numpy")
def _segment(t, w, ref, tq, i0, i1, is_ref, y0, ts, out):  # pragma: no cover - compiled
    """`metrics._segment` on ``[i0, i1)`` into ``out`` (SEGMENT_METRICS order)."""
    nan = math.nan
    m = i1 - i0
    target = ref[i0]
    step = target - y0
    err = np.empty(m)
    for k in range(m):
        err[k] = w[i0 + k] - ref[i0 + k]
    rise = nan
    overshoot = nan
    tail = max(1, _round_half_even(0.1 * m))
    neg = np.empty(tail)
    for k in range(tail):
        neg[k] = -err[m - tail + k]
    sse = _sum(neg) / tail
    peak = nan
    if not is_ref:
        peak = -math.inf
        for k in range(m):
            a = abs(err[k])
            if a > peak or math.isnan(a):
                peak = a
    if is_ref and abs(step) > 0.0:
        i10 = -1
        i90 = -1
        for k in range(m):
            frac = (w[i0 + k] - y0) / step
            if i10 < 0 and frac >= 0.1:
                i10 = k
            if i90 < 0 and frac >= 0.9:
                i90 = k
        if i10 >= 0 and i90 >= 0:
            rise = t[i0 + i90] - t[i0 + i10]
        sgn = 1.0 if step > 0.0 else -1.0
        mx = -math.inf
        for k in range(m):
            d = (w[i0 + k] - target) * sgn
            if d > mx or math.isnan(d):
                mx = d
        overshoot = (mx if mx > 0.0 else 0.0) / abs(step) * 100.0
        band = SETTLING_BAND * abs(step)
    else:
        band = SETTLING_BAND * abs(target)
    last = -1
    for k in range(m):
        if abs(err[k]) > band:
            last = k
    if last < 0:
        t_in = 0.0
    elif last == m - 1:
        t_in = nan
    else:
        t_in = t[i0 + last + 1] - t[i0]
    rec10 = nan
    recovery = nan
    settling = t_in
    if not is_ref:
        recovery = t_in
        last10 = -1
        for k in range(m):
            if abs(err[k]) > 0.1 * peak:
                last10 = k
        if last10 >= 0 and last10 < m - 1:
            rec10 = t[i0 + last10 + 1] - t[i0]
    out[S_START] = t[i0]
    out[S_END] = t[i1 - 1] + ts
    out[S_TARGET] = target
    out[S_STEP] = step
    out[S_TORQUE] = tq[i0]
    out[S_RISE] = rise
    out[S_OS] = overshoot
    out[S_SETTLE] = settling
    out[S_SSE] = sse
    out[S_PEAK] = peak
    out[S_RECOV] = recovery
    out[S_REC10] = rec10


@njit(cache=True, error_model="numpy")
def _run_metrics(t, w, ref, tq, u, ucmd, v, n, ts, umax, y0, seg_idx, seg_isref, nseg,
                 mout, sout, skind):  # pragma: no cover - compiled
    """`compute_metrics` of the first ``n`` samples into ``mout``, ``sout``, ``skind``."""
    nan = math.nan
    mout[:] = nan
    sout[:, :] = nan
    skind[:] = KIND_NONE
    mout[M_SAMPLES] = n
    mout[M_DURATION] = n * ts
    if n < 2:
        return
    # Segment starts at or past the end are dropped; they are sorted, so from the end.
    nvalid = 0
    for j in range(nseg):
        if seg_idx[j] < n:
            nvalid = j + 1
    out_j = 0
    for j in range(nvalid):
        i0 = seg_idx[j]
        i1 = seg_idx[j + 1] if j + 1 < nvalid else n
        if i1 - i0 < 2:
            continue
        y = y0 if i0 == 0 else ref[i0 - 1]
        _segment(t, w, ref, tq, i0, i1, seg_isref[j], y, ts, sout[out_j])
        skind[out_j] = KIND_REFERENCE if seg_isref[j] else KIND_TORQUE
        out_j += 1
    a = np.empty(n)
    for k in range(n):
        a[k] = abs(ref[k] - w[k])
    iae = _sum(a) * ts
    for k in range(n):
        e = ref[k] - w[k]
        a[k] = e * e
    ise = _sum(a) * ts
    for k in range(n):
        a[k] = t[k] * abs(ref[k] - w[k])
    itae = _sum(a) * ts
    for k in range(n - 1):
        a[k] = abs(u[k + 1] - u[k])
    tv = _sum(a[: n - 1])
    umx = 0.0
    nsat = 0
    for k in range(n):
        umx = max(umx, abs(u[k]))
        if abs(ucmd[k]) > umax:
            nsat += 1
    vmax = -math.inf
    allnan = True
    for k in range(n):
        if not math.isnan(v[k]):
            allnan = False
            vmax = max(vmax, v[k])
    dvpos = nan
    if not allnan:
        thr = GROWTH_RESOLUTION * vmax
        grow = 0
        for k in range(n - 1):
            if v[k + 1] - v[k] > thr:
                grow += 1
        dvpos = grow / (n - 1)
    final_ref = ref[n - 1]
    final_err = ref[n - 1] - w[n - 1]
    mout[M_DURATION] = (n - 1) * ts
    mout[M_IAE] = iae
    mout[M_ISE] = ise
    mout[M_ITAE] = itae
    mout[M_TV] = tv
    mout[M_UMAX] = umx
    mout[M_SAT] = nsat / n
    mout[M_DVPOS] = dvpos
    mout[M_FERR] = final_err
    mout[M_FPCT] = abs(final_err) / abs(final_ref) * 100.0 if final_ref != 0.0 else nan


@njit(cache=True, error_model="numpy")
def _run_block(kinds, cps, cms, cs, x0s, ns, nsubs, tss, ref_t, ref_v, ref_len, tq_t, tq_v,
               tq_len, noise_w, noise_p, noise_row, seg_idx, seg_isref, seg_len,
               mout, sout, skind, bad, counters):  # pragma: no cover - compiled
    """Simulate and score each row ``i`` of the packed block (see `run_block`)."""
    m = kinds.shape[0]
    nmax = 0
    for i in range(m):
        nmax = max(nmax, ns[i])
    out = np.empty((_N_CHANNELS, nmax))
    ref = np.empty(nmax)
    zeros = np.zeros(nmax)
    for i in range(m):
        n = ns[i]
        ts = tss[i]
        nr = ref_len[i]
        j = 0
        for k in range(n):  # Scenario.reference_at: searchsorted(times, t + 1e-12, "right") - 1
            tk = k * ts + 1e-12
            while j + 1 < nr and ref_t[i, j + 1] <= tk:
                j += 1
            ref[k] = ref_v[i, j]
        nw = zeros if noise_row[i] < 0 else noise_w[noise_row[i]]
        npr = zeros if noise_row[i] < 0 else noise_p[noise_row[i]]
        b = _loop(kinds[i], cps[i], cms[i], cs[i], x0s[i], n, nsubs[i], ts, ref[:n],
                  tq_t[i, : tq_len[i]], tq_v[i, : tq_len[i]], nw, npr, out, counters[i])
        bad[i] = b
        nn = n if b < 0 else b
        _run_metrics(out[R_T], out[R_W], out[R_REF], out[R_TQ], out[R_U], out[R_UCMD],
                     out[R_V], nn, ts, cs[i, 9], x0s[i, 0], seg_idx[i], seg_isref[i],
                     seg_len[i], mout[i], sout[i], skind[i])


@dataclass(frozen=True)
class BlockResult:
    """What `run_block` returns, one entry per configuration (arrays of equal length)."""

    status: list[str]
    failure: list[str]
    metrics: dict[str, np.ndarray]
    """`RUN_METRICS` and `COUNTERS` columns."""
    segments: dict[str, np.ndarray]
    """``seg{i}.{name}`` columns (`segment_columns`)."""


def _failure_text(bad: int, ts: float) -> str:
    # simulate's words, so that a failed row says what `ehvs simulate` says.
    return (f"state left finite values or plausibility bounds (|omega| <= {OMEGA_LIMIT_RAD_S:g} "
            f"rad/s, |p_L| <= {PRESSURE_LIMIT_FACTOR:g} P_s) at t = {bad * ts:.6g} s")


def _segment_starts(cfg: RunConfig) -> tuple[list[int], list[bool]]:
    sc, ts = cfg.scenario, cfg.settings.sample_time_s
    ref_times = {float(s[0]) for s in sc.reference_steps}
    starts = sorted(ref_times | {float(s[0]) for s in sc.torque_steps})
    return [round(s / ts) for s in starts], [s in ref_times for s in starts]


def run_block(configs: list[RunConfig], n_segments: int) -> BlockResult:
    """Simulate and score ``configs`` in one compiled call.

    Parameters
    ----------
    configs : list of RunConfig
        Validated configurations (any scenario, controller, plant, settings).
    n_segments : int
        Segment columns to return (segments beyond are dropped, missing ones NaN).

    Returns
    -------
    BlockResult
        Per configuration: status "ok"/"failed", the failure text of `simulate`, the
        metrics of `compute_metrics` (same bits) and the counters of the run.
    """
    m = len(configs)
    n_cparams = max(len(c.controller.pack()) for c in configs) if m else 1
    kinds = np.empty(m, dtype=np.int64)
    cps = np.zeros((m, n_cparams))
    cms = np.empty((m, 10))
    cs = np.empty((m, 10))
    x0s = np.empty((m, 3))
    ns = np.empty(m, dtype=np.int64)
    nsubs = np.empty(m, dtype=np.int64)
    tss = np.empty(m)
    kref = max((len(c.scenario.reference_steps) for c in configs), default=1)
    ktq = max((len(c.scenario.torque_steps) for c in configs), default=1)
    ref_t, ref_v = np.zeros((m, kref)), np.zeros((m, kref))
    tq_t, tq_v = np.zeros((m, ktq)), np.zeros((m, ktq))
    ref_len = np.empty(m, dtype=np.int64)
    tq_len = np.empty(m, dtype=np.int64)
    starts = [_segment_starts(c) for c in configs]
    kseg = max((len(s[0]) for s in starts), default=1)
    seg_idx = np.zeros((m, kseg), dtype=np.int64)
    seg_isref = np.zeros((m, kseg), dtype=np.bool_)
    seg_len = np.empty(m, dtype=np.int64)
    noisy = []
    noise_row = np.full(m, -1, dtype=np.int64)
    for i, cfg in enumerate(configs):
        sc, ctrl, st = cfg.scenario, cfg.controller, cfg.settings
        kinds[i] = ctrl.kind
        p = ctrl.pack()
        cps[i, : len(p)] = p
        cs[i] = plant_coefficients(cfg.params)
        cms[i] = plant_coefficients(ctrl.model) if ctrl.model is not None else cs[i]
        x0s[i] = sc.initial_state
        n = round(sc.duration_s / st.sample_time_s) + 1
        ns[i], nsubs[i], tss[i] = n, st.substeps, st.sample_time_s
        ref_len[i] = len(sc.reference_steps)
        ref_t[i, : ref_len[i]] = [s[0] for s in sc.reference_steps]
        ref_v[i, : ref_len[i]] = [s[1] for s in sc.reference_steps]
        tq_len[i] = len(sc.torque_steps)
        tq_t[i, : tq_len[i]] = [s[0] for s in sc.torque_steps]
        tq_v[i, : tq_len[i]] = [s[1] for s in sc.torque_steps]
        idx, isref = starts[i]
        seg_len[i] = len(idx)
        seg_idx[i, : len(idx)] = idx
        seg_isref[i, : len(idx)] = isref
        if sc.omega_noise_std_rad_s > 0.0 or sc.pressure_noise_std_pa > 0.0:
            noise_row[i] = len(noisy)
            noisy.append(measurement_noise(sc, n))
    nmax = int(ns.max()) if m else 1
    noise_w = np.zeros((max(1, len(noisy)), nmax))
    noise_p = np.zeros((max(1, len(noisy)), nmax))
    for j, (nw, npr) in enumerate(noisy):
        noise_w[j, : len(nw)] = nw
        noise_p[j, : len(npr)] = npr
    mout = np.empty((m, len(RUN_METRICS)))
    sout = np.empty((m, kseg, len(SEGMENT_METRICS)))
    skind = np.empty((m, kseg), dtype=np.int64)
    bad = np.empty(m, dtype=np.int64)
    counters = np.zeros((m, 3), dtype=np.int64)
    if m:
        _run_block(kinds, cps, cms, cs, x0s, ns, nsubs, tss, ref_t, ref_v, ref_len, tq_t, tq_v,
                   tq_len, noise_w, noise_p, noise_row, seg_idx, seg_isref, seg_len,
                   mout, sout, skind, bad, counters)
    status = ["ok" if b < 0 else "failed" for b in bad]
    failure = ["" if b < 0 else _failure_text(int(b), float(tss[i])) for i, b in enumerate(bad)]
    metrics: dict[str, np.ndarray] = {}
    for j, name in enumerate(RUN_METRICS):
        metrics[name] = mout[:, j].astype(np.int64) if name == "samples" else mout[:, j].copy()
    for j, name in enumerate(COUNTERS):
        metrics[name] = counters[:, j].copy()
    segments: dict[str, np.ndarray] = {}
    kinds_text = np.array(SEGMENT_KINDS, dtype=object)
    for i in range(n_segments):
        if i < kseg:
            segments[f"seg{i}.kind"] = kinds_text[skind[:, i]]
            for j, name in enumerate(SEGMENT_METRICS):
                segments[f"seg{i}.{name}"] = sout[:, i, j].copy()
        else:
            segments[f"seg{i}.kind"] = np.full(m, "", dtype=object)
            for name in SEGMENT_METRICS:
                segments[f"seg{i}.{name}"] = np.full(m, math.nan)
    return BlockResult(status=status, failure=failure, metrics=metrics, segments=segments)


def warm_up() -> None:
    """Compile (or load from numba's cache) the block entry point, with a two-sample run.

    Processes forked afterwards inherit the compiled code instead of loading it each.
    """
    import dataclasses

    from ..controllers import Pid
    from ..model.scenarios import SCENARIOS
    from ..run import SimSettings

    sc = dataclasses.replace(SCENARIOS["constant"], duration_s=2e-4, omega_noise_std_rad_s=1e-3)
    run_block([RunConfig(scenario=sc, controller=Pid(), settings=SimSettings())], 1)
