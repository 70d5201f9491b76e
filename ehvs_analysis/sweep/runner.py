"""`run_sweep`: draw the rows, run them in blocks wherever the executor says, commit, resume.

A block is ``block_size`` consecutive samples, each run with every controller of the
spec (sample-major rows). The parent draws every row's values (`sampling.draw`)
before anything runs and sends each block its slice, so what a row holds depends on
the spec and its index alone. On the executor's workers a block is checked and packed
as arrays (`packing.pack_block`: no configuration per row), runs in compiled code
(`engine.run_packed`), and its file is written into ``DIR`` by the worker itself
(`store.place_block`); the parent commits a block by its checksum as its receipt comes
back, and so never holds more than a block's rows (the drawn values aside). On a dask
cluster a task runs several consecutive blocks where they are small (`blocks_per_task`:
a dask task costs milliseconds of CPU whatever its size); each is committed on its own. The rows
that a configuration rejects (a drawn value out of a field's range) are rows with
``status = "invalid"`` and the reason (the text of ``ehvs simulate --set ...``), as
failed runs are ``status = "failed"``.

Every row names what happened: ``outcome`` and ``outcome_cause`` (and the tail window's
``tail_amplitude_rad_s``, ``tail_period_s``) are `analysis.outcomes.classify_columns` of
the row's status and the engine's tail-window columns, the classification ``ehvs simulate
--json`` gives the same run; nothing is simulated again.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pyarrow as pa

from ..analysis.outcomes import classify_columns
from ..errors import EhvsError, OutputError
from ..progress import LOG_INTERVAL_S, Progress
from ..simulation import samples_of
from .engine import COUNTERS, RUN_METRICS, block_result, run_packed, segment_columns, warm_up
from .executors import ExecutorError, open_executor, warmed
from .packing import array_key, pack_block
from .sampling import draw
from .spec import SweepSpec
from .store import SweepStore, Written, count_rows, encode_block, place_block, read_results

__all__ = ["LOG_INTERVAL_S", "SweepResult", "block_rows", "run_sweep", "value_columns"]



TASK_PLANT_STEPS = 10_000_000
"""The least work of a task on a dask cluster, in plant steps (runs x RK4 steps a run):
about half a second of one core's engine. A dask task costs milliseconds of the scheduler's
and the client's CPU whatever its size, so where blocks are smaller, consecutive blocks
share a task (`blocks_per_task`); each is still written, checksummed and committed on its
own. On the local pool a task is a block."""


def blocks_per_task(block_runs: int, run_steps: int, blocks: int, workers: int) -> int:
    """How many consecutive blocks of ``block_runs`` runs of ``run_steps`` plant steps each
    one task of a dask cluster runs: enough for `TASK_PLANT_STEPS`, but no fewer than 4 tasks
    for each of ``workers`` among ``blocks`` (every worker has work, a lost task is a few
    blocks), and at least 1."""
    want = math.ceil(TASK_PLANT_STEPS / max(1, block_runs * run_steps))
    return max(1, min(want, blocks // (4 * max(1, workers))))


def _run_steps(spec: SweepSpec) -> int:
    """Plant steps of a run of the spec's fixed configuration (its varied keys aside)."""
    cfg = spec.config(spec.controllers[0])
    return (samples_of(cfg) - 1) * cfg.settings.substeps


@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` did (the rows stay on disk: `table` reads them back)."""

    path: Path
    """``DIR/results.parquet``."""
    runs: int
    """Rows in the results."""
    ran: int
    """Runs simulated by this call (0 when the sweep was already complete)."""
    elapsed_s: float
    """Wall time of this call's blocks (the ``N runs in X s`` of ``ehvs sweep``): from the
    first block sent to the last committed, after every worker has compiled or loaded the
    engine (`Executor.warm`), on the local pool and on a cluster alike."""
    where: str
    """The executor's description (and ``, N blocks a task`` where a dask task ran several,
    `blocks_per_task`)."""
    written: Written
    """Rows by status and by (status, failure) reason."""

    @property
    def table(self) -> pa.Table:
        """Every row, read from `path` (the sweep's client never holds them all)."""
        return read_results(self.path)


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
    """The most segments a row can have: distinct step times of its scenario (a sample whose
    scenario is refused has none).

    A scenario key that is an array key (`packing.array_key`: a number, or a step's value)
    changes no step time, so the samples count by the texts of the other scenario keys:
    one configuration for each distinct text, the first of its samples whose scenario is
    valid (whose scenario keys, array keys included, make a valid configuration).
    """
    def count(cfg: Any) -> int:
        sc = cfg.scenario
        return len({s[0] for s in sc.reference_steps} | {s[0] for s in sc.torque_steps})

    c = spec.controllers[0]
    n = count(spec.config(c))
    changes = [v for v in spec.vary if v.key.startswith("scenario.")]
    texts = [v for v in changes if not array_key(v, values[v.key])]
    groups: dict[tuple[str, ...], list[int]] = {}
    for i in range(spec.samples) if changes else ():
        groups.setdefault(tuple(v.text(values[v.key][i]) for v in texts), []).append(i)
    for members in groups.values():
        for i in members:
            try:
                n = max(n, count(spec.config(c, {v.key: v.text(values[v.key][i])
                                                  for v in changes})))
                break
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
    out: str
    """The sweep's folder, absolute (the worker writes the block there)."""
    token: str
    """The running sweep's token (`store.place_block`)."""


@dataclass(frozen=True)
class _Receipt:
    """What a worker returns for a block: its checksum, and its bytes only if it could
    not write them into the sweep's folder itself."""

    index: int
    sha256: str
    data: bytes | None


def block_rows(spec: SweepSpec, start: int, values: dict[str, np.ndarray],
               n_segments: int) -> dict[str, Any]:
    """The rows of samples ``start .. start + len(values)`` (every controller): a column dict."""
    n = len(next(iter(values.values()))) if values else min(spec.block_size,
                                                           spec.samples - start)
    packed = pack_block(spec, values, n)
    res = block_result(run_packed(*packed.inputs), packed.inputs[0].ts, n_segments)
    reps = len(spec.controllers)
    m = n * reps
    cols: dict[str, Any] = {
        "sample": np.repeat(np.arange(start, start + n, dtype=np.int64), reps),
        "controller": np.array(list(spec.controllers) * n, dtype=object),
        "scenario": np.full(m, spec.scenario, dtype=object),
    }
    per_sample = value_columns(spec, values)
    for k, x in per_sample.items():
        cols[k] = np.repeat(np.asarray(x), reps)
    status = np.full(m, "invalid", dtype=object)
    failure = np.full(m, "", dtype=object)
    for r, text in packed.invalid.items():
        failure[r] = text
    slot = packed.slots
    status[slot] = res.status
    failure[slot] = res.failure
    cols["status"], cols["failure"] = status, failure
    for name in (*RUN_METRICS, *COUNTERS):
        src = res.metrics[name]
        dst = np.zeros(m, dtype=src.dtype) if src.dtype.kind == "i" else np.full(m, math.nan)
        dst[slot] = src
        cols[name] = dst
    cols.update(classify_columns(cols))
    for name in segment_columns(n_segments):
        src = res.segments[name]
        dst = (np.full(m, "", dtype=object) if name.endswith(".kind")
               else np.full(m, math.nan))
        dst[slot] = src
        cols[name] = dst
    return cols


def _warm(controllers: tuple[str, ...]) -> None:
    """The engine and the laws of ``controllers`` compiled (or read back out of numba's
    on-disk cache) in this process, once, under the host's compile lock (`executors.warmed`)."""
    warmed(warm_up, controllers)


def _run_tasks(tasks: tuple[_Task, ...]) -> list[_Receipt]:
    """Consecutive blocks in one task (`blocks_per_task`), in turn."""
    return [_run_task(task) for task in tasks]


def _batches(items: Iterator[_Task], size: int) -> Iterator[tuple[_Task, ...]]:
    while batch := tuple(itertools.islice(items, size)):
        yield batch


def _run_task(task: _Task) -> _Receipt:
    _warm(task.spec.controllers)  # done already, unless this worker joined after the start
    table = _table(block_rows(task.spec, task.start, task.values, task.n_segments),
                   _unapplied(task.spec))
    data = encode_block(table)
    placed = place_block(task.out, task.index, data, task.token)
    return _Receipt(task.index, hashlib.sha256(data).hexdigest(), None if placed else data)


def _table(cols: dict[str, Any], unapplied: dict[str, list[str]] | None = None) -> pa.Table:
    """The block's columns as a table; the columns of ``unapplied`` (`_unapplied`) null in
    the rows of the controllers it names."""
    masks: dict[str, np.ndarray] = {}
    for name, skip in (unapplied or {}).items():
        if name in cols:
            masks[name] = np.isin(cols["controller"], np.array(skip, dtype=object))
    return pa.table({k: pa.array(v, mask=masks.get(k)) for k, v in cols.items()})


def _unapplied(spec: SweepSpec) -> dict[str, list[str]]:
    """The varied values that do not apply to a row's controller (``pid.kp`` of an
    adaptive-dsc row): column -> those controllers. The value was drawn for the sample,
    but that run never used it: its cell is null."""
    out: dict[str, list[str]] = {}
    for v in spec.vary:
        skip = [c for c in spec.controllers if not spec.applies(v.key, c)]
        if skip:
            out[v.key] = out[f"{v.key}:value"] = skip
    return out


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
    committed = ran = 0
    try:
        store.open(force=force)
        if store.complete:
            written = count_rows(read_results(store.results_path))
            return SweepResult(store.results_path, written.rows, 0, 0.0, "", written)
        values = draw(spec)
        n_seg = _n_segments(spec, values)
        done = store.committed()
        if store.damaged and progress is not None:
            print(f"ehvs sweep: {len(store.damaged)} committed block"
                  f"{'s' * (len(store.damaged) != 1)} damaged on disk (checksum): "
                  f"{', '.join(map(str, store.damaged[:10]))}"
                  f"{' ...' * (len(store.damaged) > 10)}; run again", file=progress, flush=True)
        reps = len(spec.controllers)

        def rows_in(i: int) -> int:
            return (min(spec.samples, (i + 1) * spec.block_size) - i * spec.block_size) * reps

        todo = [i for i in range(n_blocks) if i not in done]
        committed = sum(rows_in(i) for i in done)
        folder = str(store.out.resolve())
        tasks = (_Task(spec, i, i * spec.block_size,
                       {k: v[i * spec.block_size:(i + 1) * spec.block_size] for k, v in values.items()},
                       n_seg, folder, store.token) for i in todo)
        t0 = time.monotonic()
        where = ""
        if on_commit is not None:
            on_commit(committed, spec.runs)
        if todo:
            with executor as ex:
                where = ex.description
                # Every worker compiles (or loads) the engine and the spec's laws before the
                # clock starts, on either executor (the local pool's forked workers inherit
                # them from this process): the sweep time is the runs' own.
                ex.warm(_warm, spec.controllers)
                per = (blocks_per_task(rows_in(0), _run_steps(spec), len(todo), ex.workers)
                       if ex.remote else 1)
                where += f", {per} blocks a task" if per > 1 else ""
                t0 = time.monotonic()
                bar = (Progress(spec.runs, progress, "sweep", "run", done=committed, where=where)
                       if progress else None)
                try:
                    for receipts in ex.map(_run_tasks, _batches(tasks, per), ordered=False):
                        for receipt in receipts:
                            index = receipt.index
                            if receipt.data is not None:  # a worker without this folder
                                store.place(index, receipt.data)
                            store.record(index, receipt.sha256)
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
        written = store.finish()
        return SweepResult(store.results_path, written.rows, ran, elapsed, where, written)
    except (ExecutorError, OutputError) as exc:
        if committed == 0:
            raise
        # What was committed stays: say so, and how to go on, in the same line.
        raise type(exc)(f"{exc}; {committed} of {spec.runs} runs committed in {store.out} are "
                        "kept: the same command continues (on a cluster or the local "
                        "pool)") from None
    finally:
        store.retire()  # no worker writes into --out any more; blocks in flight are removed
        if committed == 0:
            store.abandon()  # nothing ran: leave --out as it was found
        store.close()
