"""`run_sweep`: draw the rows, run them in blocks wherever the executor says, commit, resume.

A block is ``block_size`` consecutive samples, each run with every controller of the
spec (sample-major rows). The parent draws every row's values (`sampling.draw`)
before anything runs and sends each block its slice, so what a row holds depends on
the spec and its index alone. Blocks run in compiled code (`engine.run_block`) on
the executor's workers and are committed by the parent as they come back; the rows
that a configuration rejects (a drawn value out of a field's range) are rows with
``status = "invalid"`` and the reason, as failed runs are ``status = "failed"``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pyarrow as pa

from ..errors import EhvsError
from .engine import COUNTERS, RUN_METRICS, run_block, segment_columns, warm_up
from .executors import open_executor
from .sampling import draw
from .spec import SweepSpec
from .store import SweepStore

__all__ = ["LOG_INTERVAL_S", "SweepResult", "block_rows", "run_sweep", "value_columns"]

LOG_INTERVAL_S = 5.0
"""Seconds between progress lines when stderr is not a terminal."""


@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` did."""

    path: Path
    """``DIR/results.parquet``."""
    runs: int
    """Rows in the results."""
    ran: int
    """Runs simulated by this call (0 when the sweep was already complete)."""
    elapsed_s: float
    """Wall time of this call's blocks."""
    where: str
    """The executor's description."""
    table: pa.Table


def value_columns(spec: SweepSpec, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns of the varied keys: the value (or its --set text), ``KEY:value`` for formats."""
    cols: dict[str, np.ndarray] = {}
    for v in spec.vary:
        x = values[v.key]
        if v.format is not None:
            cols[v.key] = np.array([v.text(a) for a in x], dtype=object)
            cols[f"{v.key}:value"] = x
        else:
            cols[v.key] = x
    return cols


def _n_segments(spec: SweepSpec, values: dict[str, np.ndarray]) -> int:
    """The most segments a row can have: distinct step times of its scenario."""
    def count(cfg: Any) -> int:
        sc = cfg.scenario
        return len({s[0] for s in sc.reference_steps} | {s[0] for s in sc.torque_steps})

    c = spec.controllers[0]
    n = count(spec.config(c))
    changes = [v for v in spec.vary if v.key.startswith("scenario.")]
    if changes:
        for i in range(spec.samples):
            try:
                n = max(n, count(spec.config(c, {v.key: v.text(values[v.key][i])
                                                  for v in changes})))
            except EhvsError:
                continue
    return n


@dataclass(frozen=True)
class _Task:
    spec: SweepSpec
    index: int
    start: int
    values: dict[str, np.ndarray]
    n_segments: int


def block_rows(spec: SweepSpec, start: int, values: dict[str, np.ndarray],
               n_segments: int) -> dict[str, Any]:
    """The rows of samples ``start .. start + len(values)`` (every controller): a column dict."""
    n = len(next(iter(values.values()))) if values else min(spec.block_size,
                                                           spec.samples - start)
    rows: list[tuple[int, str]] = []
    configs, slots, invalid = [], [], {}
    for i in range(n):
        texts = {v.key: v.text(values[v.key][i]) for v in spec.vary}
        for c in spec.controllers:
            r = len(rows)
            rows.append((start + i, c))
            try:
                configs.append(spec.config(c, texts))
                slots.append(r)
            except EhvsError as exc:
                invalid[r] = str(exc)
    res = run_block(configs, n_segments)
    m = len(rows)
    cols: dict[str, Any] = {
        "sample": np.array([s for s, _ in rows], dtype=np.int64),
        "controller": np.array([c for _, c in rows], dtype=object),
        "scenario": np.full(m, spec.scenario, dtype=object),
    }
    per_sample = value_columns(spec, values)
    reps = len(spec.controllers)
    for k, x in per_sample.items():
        cols[k] = np.repeat(np.asarray(x), reps)
    status = np.full(m, "invalid", dtype=object)
    failure = np.full(m, "", dtype=object)
    for r, text in invalid.items():
        failure[r] = text
    slot = np.array(slots, dtype=np.int64)
    status[slot] = res.status
    failure[slot] = res.failure
    cols["status"], cols["failure"] = status, failure
    for name in (*RUN_METRICS, *COUNTERS):
        src = res.metrics[name]
        dst = np.zeros(m, dtype=src.dtype) if src.dtype.kind == "i" else np.full(m, math.nan)
        dst[slot] = src
        cols[name] = dst
    for name in segment_columns(n_segments):
        src = res.segments[name]
        dst = (np.full(m, "", dtype=object) if name.endswith(".kind")
               else np.full(m, math.nan))
        dst[slot] = src
        cols[name] = dst
    return cols


def _run_task(task: _Task) -> tuple[int, dict[str, Any]]:
    return task.index, block_rows(task.spec, task.start, task.values, task.n_segments)


def _table(cols: dict[str, Any]) -> pa.Table:
    return pa.table({k: pa.array(v) for k, v in cols.items()})


class _Progress:
    """A tqdm bar on a terminal; otherwise a line every `LOG_INTERVAL_S` seconds."""

    def __init__(self, total: int, done: int, stream: TextIO, where: str) -> None:
        self.total, self.done, self.stream = total, done, stream
        self.t0 = time.monotonic()
        self.start_done = done
        self.last = self.t0
        self.bar = None
        if stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="run", file=stream,
                            desc="sweep", smoothing=0.1, dynamic_ncols=True)
        else:
            print(f"ehvs sweep: {total - done} of {total} runs to do on {where}", file=stream,
                  flush=True)

    def update(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            return
        now = time.monotonic()
        if now - self.last >= LOG_INTERVAL_S or self.done == self.total:
            self.last = now
            rate = (self.done - self.start_done) / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            print(f"ehvs sweep: {self.done}/{self.total} runs ({100 * self.done / self.total:.0f} "
                  f"%), {rate:.0f} runs/s, {left:.0f} s left", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_sweep(spec: SweepSpec, out: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, force: bool = False,
              progress: TextIO | None = sys.stderr,
              on_commit: Callable[[int, int], None] | None = None) -> SweepResult:
    """Run (or continue) a sweep into ``out``; see the module docstring.

    Parameters
    ----------
    spec : SweepSpec
        From `load_spec` or `parse_spec`.
    out : path-like
        The sweep's folder (see `store`).
    workers, scheduler
        Where blocks run (`open_executor`).
    force : bool
        Replace another sweep's files in ``out``.
    progress : file, optional
        Where progress goes (a bar on a terminal, lines otherwise); None for none.
    on_commit : callable, optional
        Called with (runs committed, runs in all) after each block (tests use it).

    Returns
    -------
    SweepResult
    """
    executor = open_executor(workers, scheduler)  # checks its arguments before anything runs
    n_blocks = math.ceil(spec.samples / spec.block_size)
    store = SweepStore(out, spec, n_blocks)
    try:
        store.open(force=force)
        if store.complete:
            from .store import read_results

            table = read_results(store.results_path)
            return SweepResult(store.results_path, table.num_rows, 0, 0.0, "", table)
        values = draw(spec)
        n_seg = _n_segments(spec, values)
        done = store.committed()
        reps = len(spec.controllers)

        def rows_in(i: int) -> int:
            return (min(spec.samples, (i + 1) * spec.block_size) - i * spec.block_size) * reps

        todo = [i for i in range(n_blocks) if i not in done]
        committed = sum(rows_in(i) for i in done)
        tasks = (_Task(spec, i, i * spec.block_size,
                       {k: v[i * spec.block_size:(i + 1) * spec.block_size] for k, v in values.items()},
                       n_seg) for i in todo)
        t0 = time.monotonic()
        ran = 0
        where = ""
        if on_commit is not None:
            on_commit(committed, spec.runs)
        if todo:
            if scheduler is None:
                warm_up()  # before the fork: the local workers inherit the compiled engine
            with executor as ex:
                where = ex.description
                bar = _Progress(spec.runs, committed, progress, where) if progress else None
                try:
                    for index, cols in ex.map(_run_task, tasks, ordered=False):
                        store.commit(index, _table(cols))
                        ran += rows_in(index)
                        committed += rows_in(index)
                        if bar is not None:
                            bar.update(rows_in(index))
                        if on_commit is not None:
                            on_commit(committed, spec.runs)
                finally:
                    if bar is not None:
                        bar.close()
        elapsed = time.monotonic() - t0
        table = store.finish()
        return SweepResult(store.results_path, table.num_rows, ran, elapsed, where, table)
    finally:
        store.close()

