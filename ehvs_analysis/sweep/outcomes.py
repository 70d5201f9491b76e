"""Each row's outcome: from the sweep's tail columns, or by simulating the row again.

`row_outcomes` gives ``outcome`` and ``outcome_cause`` (`analysis.outcomes`) for every
row of a results table: the table's own columns (`runner.block_rows` classifies every
row from the engine's tail columns), or, for a table that has only the tail-window
statistics, those classified; `resimulated_outcomes` instead builds
each row's configuration from the spec and the row's values (what ``ehvs simulate
--set ...`` builds), simulates it and computes the statistics from its trace with
numpy: the independent classification a sweep's columns are checked against, and the
way to classify a table written before the tail columns existed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from ..analysis.outcomes import TAIL_STATS, classify_columns, tail_stats_many
from ..errors import EhvsError
from ..run import RunConfig
from ..simulation import simulate
from .executors import open_executor
from .spec import SweepSpec

__all__ = ["CHUNK_ROWS", "resimulated_outcomes", "row_configs", "row_outcomes"]

CHUNK_ROWS = 48
"""Rows simulated per item sent to a worker."""


def row_configs(spec: SweepSpec, table: pa.Table,
                tie: dict[str, str] | None = None) -> list[RunConfig | None]:
    """Each row's configuration (None for a row whose configuration was rejected).

    ``tie`` maps a ``--set`` key to a varied key whose row value it takes too, e.g.
    ``{"model.valve_time_constant_s": "plant.valve_time_constant_s"}``: a controller
    designed on each plant's true time constant.
    """
    tie = tie or {}
    keys = {v.key for v in spec.vary}
    for k, src in tie.items():
        if src not in keys:
            raise EhvsError(f"tie {k} = {src}: not a varied key; allowed: "
                            f"{', '.join(sorted(keys))}")
    cols = {k: table.column(k).to_pylist() for k in ("controller", "status",
                                                     *(v.key for v in spec.vary))}
    out: list[RunConfig | None] = []
    for i, c in enumerate(cols["controller"]):
        if cols["status"][i] == "invalid":
            out.append(None)
            continue
        values = {v.key: (cols[v.key][i] if v.format is not None else v.text(cols[v.key][i]))
                  for v in spec.vary}
        values |= {k: values[src] for k, src in tie.items()}
        try:
            out.append(spec.config(c, values))
        except EhvsError:
            out.append(None)
    return out


@dataclass(frozen=True)
class _Chunk:
    index: int
    configs: tuple[RunConfig, ...]


def _simulate_chunk(chunk: _Chunk) -> tuple[int, dict[str, np.ndarray], list[str]]:
    status: list[str] = []

    def runs() -> Iterator[Any]:
        for cfg in chunk.configs:
            run = simulate(config=cfg)
            status.append(run.status)
            yield run

    stats = tail_stats_many(runs())
    stats["samples"] = np.array([round(c.scenario.duration_s / c.settings.sample_time_s) + 1
                                 for c in chunk.configs], dtype=float)
    return chunk.index, stats, status


def resimulated_outcomes(spec: SweepSpec, table: pa.Table, *, workers: int | None = None,
                         scheduler: str | None = None,
                         tie: dict[str, str] | None = None) -> dict[str, np.ndarray]:
    """Simulate every row again and classify it from its trace (see the module docstring).

    Returns columns aligned with ``table``'s rows: ``outcome``, ``outcome_cause``,
    ``tail_amplitude_rad_s``, ``tail_period_s`` and the `TAIL_STATS`. Rows are run on
    `open_executor` (``workers``, ``scheduler``), in chunks of `CHUNK_ROWS`; ``tie`` as
    in `row_configs`.
    """
    configs = row_configs(spec, table, tie)
    idx = [i for i, c in enumerate(configs) if c is not None]
    m = table.num_rows
    cols: dict[str, np.ndarray] = {k: np.full(m, math.nan) for k in TAIL_STATS}
    status = np.full(m, "invalid", dtype=object)
    samples = np.full(m, math.nan)
    duration = np.full(m, math.nan)
    chunks = [_Chunk(j, tuple(configs[i] for i in idx[s:s + CHUNK_ROWS]))  # type: ignore[misc]
              for j, s in enumerate(range(0, len(idx), CHUNK_ROWS))]
    with open_executor(workers, scheduler) as ex:
        for j, stats, st in ex.map(_simulate_chunk, chunks, ordered=False):
            rows = np.array(idx[j * CHUNK_ROWS:(j + 1) * CHUNK_ROWS], dtype=np.int64)
            for k in TAIL_STATS:
                cols[k][rows] = stats[k]
            status[rows] = st
            samples[rows] = stats["samples"]
    for i in idx:
        cfg = configs[i]
        duration[i] = (samples[i] - 1) * cfg.settings.sample_time_s  # type: ignore[union-attr]
    # A diverged run's trace is truncated; its status decides its outcome.
    out = classify_columns({**cols, "status": status, "samples": samples,
                            "duration_s": duration})
    return {**out, **cols}


def row_outcomes(spec: SweepSpec, table: pa.Table, *, workers: int | None = None,
                 scheduler: str | None = None) -> dict[str, np.ndarray]:
    """``outcome``, ``outcome_cause`` (and the amplitude, period) of every row: the table's
    own columns (every ``ehvs sweep`` writes them), else classified from its tail columns,
    else `resimulated_outcomes` (a table written before either)."""
    names = ("outcome", "outcome_cause", "tail_amplitude_rad_s", "tail_period_s")
    if all(k in table.column_names for k in names):
        return {k: (np.array(table.column(k).to_pylist(), dtype=object) if k.startswith("outcome")
                    else table.column(k).to_numpy(zero_copy_only=False)) for k in names}
    if all(k in table.column_names for k in TAIL_STATS):
        cols = {k: table.column(k).to_numpy(zero_copy_only=False)
                for k in ("samples", "duration_s", *TAIL_STATS)}
        cols["status"] = np.array(table.column("status").to_pylist(), dtype=object)
        return classify_columns(cols)
    return resimulated_outcomes(spec, table, workers=workers, scheduler=scheduler)
