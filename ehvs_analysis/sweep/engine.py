"""The batched engine: a block of run configurations simulated and scored in one compiled call.

`run_block` packs a list of `RunConfig` into arrays and calls
`ehvs_analysis._kernels.sweep_block` (numba), which for each configuration runs the
very loop `simulate` runs (`closed_loop`, into one reused buffer) and computes the
metrics of `compute_metrics` in compiled code (`run_metrics`), so a block costs no Python per run beyond the
packing. What comes back is a table: one row per configuration, the scalar metrics
and the segment metrics, never the channels.

Same bits as ``ehvs simulate --json``: the loop is the same function on the same
inputs, and the metrics repeat `compute_metrics` operation for operation. Its sums
are numpy's (``np.sum`` is pairwise, in blocks of eight: `_kernels.pairwise_sum` is
that algorithm), its maxima, counts and comparisons are exact whatever the order. The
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

from .._kernels import (
    PC,
    Counter,
    RunMetric,
    SegmentKind,
    SegmentMetric,
    sweep_block,
)
from ..analysis.metrics import GROWTH_RESOLUTION, SETTLING_BAND, RunMetrics, SegmentMetrics
from ..model.params import plant_coefficients
from ..run import RunConfig
from ..segments import segment_starts
from ..simulation import divergence_failure, measurement_noise

__all__ = ["COUNTERS", "RUN_METRICS", "SEGMENT_METRICS", "BlockResult", "run_block",
           "segment_columns", "warm_up"]

RUN_METRICS = tuple(m.name.lower() for m in RunMetric)
"""Per-run metrics, named as in `RunMetrics` and ``ehvs simulate --json``."""
SEGMENT_METRICS = tuple(m.name.lower() for m in SegmentMetric)
"""Per-segment metrics, named as in `SegmentMetrics`; the columns are ``seg{i}.{name}``."""
COUNTERS = tuple(c.name.lower() for c in Counter)
"""`Run.counters`, one integer column each."""
SEGMENT_KINDS = tuple("" if k == SegmentKind.NONE else k.name.lower() for k in SegmentKind)

if not (set(RUN_METRICS) < set(RunMetrics.__dataclass_fields__)
        and set(SEGMENT_METRICS) < set(SegmentMetrics.__dataclass_fields__)):  # pragma: no cover
    raise ImportError("_kernels.RunMetric/SegmentMetric name metrics that metrics.py does not")


def segment_columns(n_segments: int) -> list[str]:
    """The flattened segment column names for ``n_segments`` segments."""
    return [f"seg{i}.{name}" for i in range(n_segments) for name in ("kind", *SEGMENT_METRICS)]


@dataclass(frozen=True)
class BlockResult:
    """What `run_block` returns, one entry per configuration (arrays of equal length)."""

    status: list[str]
    failure: list[str]
    metrics: dict[str, np.ndarray]
    """`RUN_METRICS` and `COUNTERS` columns."""
    segments: dict[str, np.ndarray]
    """``seg{i}.{name}`` columns (`segment_columns`)."""


def _segment_starts(cfg: RunConfig) -> tuple[list[int], list[bool]]:
    ts = cfg.settings.sample_time_s
    starts = segment_starts(cfg.scenario)
    return [round(s / ts) for s, _ in starts], [kind == "reference" for _, kind in starts]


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
    cms = np.empty((m, len(PC)))
    cs = np.empty((m, len(PC)))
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
        kinds[i] = int(ctrl.kind)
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
    counters = np.zeros((m, len(Counter)), dtype=np.int64)
    if m:
        sweep_block(kinds, cps, cms, cs, x0s, ns, nsubs, tss, ref_t, ref_v, ref_len, tq_t, tq_v,
                    tq_len, noise_w, noise_p, noise_row, seg_idx, seg_isref, seg_len,
                    SETTLING_BAND, GROWTH_RESOLUTION, mout, sout, skind, bad, counters)
    status = ["ok" if b < 0 else "failed" for b in bad]
    failure = ["" if b < 0 else divergence_failure(int(b), float(tss[i])) for i, b in enumerate(bad)]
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
    """Compile the block entry point (or read it back out of numba's on-disk cache): a two-sample run.

    Processes forked afterwards inherit the compiled code instead of loading it each.
    """
    import dataclasses

    from ..controllers import Pid
    from ..model.scenarios import SCENARIOS
    from ..run import SimSettings

    sc = dataclasses.replace(SCENARIOS["constant"], duration_s=2e-4, omega_noise_std_rad_s=1e-3)
    run_block([RunConfig(scenario=sc, controller=Pid(), settings=SimSettings())], 1)
