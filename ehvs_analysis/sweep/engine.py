"""The batched engine: a block of run configurations simulated and scored in one compiled call.

`run_block` packs a list of `RunConfig` into arrays (`simulation.pack_runs`, the
packing `simulate` uses), sorts the runs into lanes of `_kernels.LANES` (runs of one
controller kind, switching family and substep count, and of one length and schedule of
steps where they can be, `lane_groups`; the last lane group of a kind is filled with
repeats) and calls `_kernels.engine_block` (numba), which advances each
group of lanes in lockstep: the sample loop outside, the lanes inside, the metrics
as running sums in the loop (`_kernels.metrics_sample`, the one definition
`compute_metrics` runs too). What comes back is a table: one row per configuration,
the scalar metrics and the segment metrics, never the channels.

Same bits as ``ehvs simulate --json``: each lane does the operations of the one-lane
loop `simulate` runs (`_kernels.engine_one`), in the same order, and its neighbours
do not enter its arithmetic. A run that diverges keeps computing in its lane (the
others do not wait for it or see it); it is then scored again over the samples before
its failure, which is what `simulate` returns for it. The tests compare rows with
`simulate` + `compute_metrics` to the last bit.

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
    CP,
    GROWTH_RESOLUTION,
    LANES,
    SETTLING_BAND,
    Counter,
    Noise,
    Profiles,
    RunInputs,
    RunMetric,
    Scores,
    SegmentKind,
    SegmentMetric,
    SegmentStarts,
    engine_block,
)
from ..analysis.metrics import RunMetrics, SegmentMetrics
from ..run import RunConfig
from ..simulation import divergence_failure, new_scores, pack_runs

__all__ = ["COUNTERS", "RUN_METRICS", "SEGMENT_METRICS", "BlockResult", "block_result", "lane_groups",
           "run_block", "run_packed", "segment_columns", "warm_up"]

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


def lane_groups(runs: RunInputs, rows: np.ndarray | None = None,
                segs: SegmentStarts | None = None, noise: Noise | None = None) -> np.ndarray:
    """Rows of ``runs`` (all, or ``rows``) in groups of `LANES` that may share a loop: one
    controller kind, tanh switching or not, one substep count. Shape (groups, LANES);
    a group's free lanes repeat its last run.

    Within those, runs of one length are put together, then (given ``segs`` and ``noise``)
    runs whose segments start at the same samples, noisy runs apart from quiet ones: a
    group runs to its longest lane's end, takes every sample in which one of its lanes
    has an event (a step, a window's edge) through the general path, and copies noise in
    if one lane has any. A tuning generation (evaluations of 20 cases, one of them 3 s
    long, one noisy) ran in 0.63 of the time grouped so, against in row order. Which
    lanes share a group changes no bit of any row."""
    rows = np.arange(len(runs.n)) if rows is None else np.asarray(rows, dtype=np.int64)
    if not len(rows):
        return np.zeros((0, LANES), dtype=np.int64)
    keys = [runs.kind[rows], runs.param[rows, CP.SWITCHING] == 2.0, runs.substeps[rows]]
    cut = len(keys)  # a change of these ends a part: one compiled loop each
    keys.append(runs.n[rows])
    if segs is not None:
        keys.extend(segs.index[rows, j] for j in range(segs.index.shape[1]))
    if noise is not None:
        keys.append(noise.row[rows] >= 0)
    by = np.lexsort(keys[::-1])  # the first key sorts first
    order = rows[by]
    sk = np.stack(keys[:cut])[:, by]
    cuts = np.flatnonzero(np.any(sk[:, 1:] != sk[:, :-1], axis=0)) + 1
    groups = []
    for part in np.split(order, cuts):
        pad = (-len(part)) % LANES
        part = np.concatenate([part, np.full(pad, part[-1])])
        groups.append(part.reshape(-1, LANES))
    return np.concatenate(groups)


def run_packed(runs: RunInputs, prof: Profiles, segs: SegmentStarts, noise: Noise) -> Scores:
    """Score packed runs (`simulation.pack_runs`) in lockstep lanes; a failed run is
    scored again over the samples before its failure (`Scores.bad` keeps its index)."""
    m = len(runs.n)
    scores = new_scores(m, segs.index.shape[1])
    if m:
        engine_block(lane_groups(runs, None, segs, noise), runs, prof, segs, noise,
                     SETTLING_BAND, GROWTH_RESOLUTION, scores)
    bad = scores.bad.copy()
    failed = np.flatnonzero(bad >= 0)
    if len(failed):
        scores.metrics[failed] = math.nan  # what the diverged lanes wrote after their failure
        scores.segments[failed] = math.nan
        scores.segment_kind[failed] = SegmentKind.NONE
        again = runs._replace(n=np.where(bad >= 0, bad, runs.n))
        engine_block(lane_groups(again, failed, segs, noise), again, prof, segs, noise,
                     SETTLING_BAND, GROWTH_RESOLUTION, scores)
        scores.bad[:] = bad
    return scores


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
    packed = pack_runs(configs)
    return block_result(run_packed(*packed), packed[0].ts, n_segments)


def block_result(scores: Scores, ts: np.ndarray, n_segments: int) -> BlockResult:
    """`Scores` as named columns."""
    m = len(scores.bad)
    bad = scores.bad
    status = ["ok" if b < 0 else "failed" for b in bad]
    failure = ["" if b < 0 else divergence_failure(int(b), float(ts[i])) for i, b in enumerate(bad)]
    metrics: dict[str, np.ndarray] = {}
    for j, name in enumerate(RUN_METRICS):
        col = scores.metrics[:, j]
        metrics[name] = col.astype(np.int64) if name == "samples" else col.copy()
    for j, name in enumerate(COUNTERS):
        metrics[name] = scores.counters[:, j].copy()
    segments: dict[str, np.ndarray] = {}
    kinds_text = np.array(SEGMENT_KINDS, dtype=object)
    kseg = scores.segments.shape[1]
    for i in range(n_segments):
        if i < kseg:
            segments[f"seg{i}.kind"] = kinds_text[scores.segment_kind[:, i]]
            for j, name in enumerate(SEGMENT_METRICS):
                segments[f"seg{i}.{name}"] = scores.segments[:, i, j].copy()
        else:
            segments[f"seg{i}.kind"] = np.full(m, "", dtype=object)
            for name in SEGMENT_METRICS:
                segments[f"seg{i}.{name}"] = np.full(m, math.nan)
    return BlockResult(status=status, failure=failure, metrics=metrics, segments=segments)


def warm_up(controllers: tuple[str, ...] = ("pid",)) -> None:
    """Compile the block entry point and the loops of ``controllers`` (or read them back out
    of numba's on-disk cache): a two-sample run of each.

    Processes forked afterwards inherit the compiled code instead of loading it each.
    """
    import dataclasses

    from ..controllers import CONTROLLERS
    from ..model.scenarios import SCENARIOS
    from ..run import SimSettings

    sc = dataclasses.replace(SCENARIOS["constant"], duration_s=2e-4, omega_noise_std_rad_s=1e-3)
    run_block([RunConfig(scenario=sc, controller=CONTROLLERS[c](), settings=SimSettings())
               for c in controllers], 1)
