"""Where the blocks of a sweep run: a local process pool, or a dask.distributed cluster.

`open_executor` returns a context manager whose ``map(fn, items)`` runs ``fn`` on each
item somewhere else and yields the results as they come. Nothing about a result may
depend on where or in which order it was computed: callers derive every random number
from their own seed and the item itself, so the local pool, one worker or a hundred
give the same rows.

* Local (the default): a `concurrent.futures.ProcessPoolExecutor` of ``workers``
  processes (default: every core this process may use). They are forked when this
  process runs no other thread, so they start at once with what the parent has
  imported and compiled (warm the compiled code before opening the pool); otherwise
  (another thread could hold a lock across the fork) they are spawned, which
  re-imports the package in each (about a second) and needs the usual
  ``if __name__ == "__main__":`` guard in a script. Workers ignore SIGINT and SIGHUP
  and take the default SIGTERM: a Ctrl-C or a closed terminal reaches the whole
  process group, and the parent, not the workers, decides how to stop (it cancels what has not started and lets
  running items finish). Each worker runs its BLAS on one thread (threadpoolctl): the
  pool already has a process per core, and BLAS threads on top oversubscribe the cores
  and spin (they doubled the CPU time of a 2-worker pool re-evaluating tuning fronts).
* ``scheduler="tcp://HOST:PORT"``: a `distributed.Client` connected to a running
  scheduler; its workers must be able to import this package. ``workers`` then
  caps how many items are in flight (default: the cluster's thread count).

Either way at most ``2 * workers`` items are submitted ahead of the results, so a
million-item sweep does not queue a million futures, and an interrupt loses at most
the items in flight.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import queue
import re
import signal
import socket
import tempfile
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any, Protocol, TypeVar

from ..errors import ExecutorError

__all__ = ["LOCAL_CLUSTER_CONFIG", "Executor", "ExecutorError", "compile_lock", "local_cluster",
           "open_executor", "single_thread_blas", "steady_malloc", "warmed"]

T = TypeVar("T")
R = TypeVar("R")

_SCHEDULER = re.compile(r"^tcp://(?P<host>[^\s/:]+):(?P<port>\d{1,5})$")
CONNECT_TIMEOUT_S = 10.0
"""How long to wait for a dask scheduler to answer before giving up (s)."""



class Executor(Protocol):
    """What `open_executor` yields."""

    workers: int
    """How many items run at once."""
    description: str
    """One line saying where items run (for logs and metadata)."""
    remote: bool
    """Items go through a dask scheduler: each costs milliseconds of the scheduler's and the
    client's CPU whatever its size (5.5-7.3 ms for an empty one on a 2-core machine), so
    callers give it items of a good fraction of a second."""

    def map(self, fn: Callable[[T], R], items: Iterable[T], *,
            ordered: bool = True) -> Iterator[R]:
        """``fn(item)`` for each item, in input order (``ordered``) or as completed."""
        ...

    def warm(self, fn: Callable[..., None], *args: Any) -> None:
        """Have ``fn(*args)`` run in every worker before the items (call it before `map`):
        compiling or loading code, so that the items' time is theirs alone."""
        ...


_BLAS_LIMIT: list[object] = []  # the limiter, kept alive with the process


def single_thread_blas() -> None:
    """Run this process's BLAS on one thread, for a process that is one of a process per core.

    The libraries loaded already (threadpoolctl) and, through their variables, those loaded
    later (scipy brings its own OpenBLAS) and those of the processes this one starts.
    Calling it again does nothing more.
    """
    if _BLAS_LIMIT:
        return
    from threadpoolctl import threadpool_limits

    os.environ.update(OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    _BLAS_LIMIT.append(threadpool_limits(limits=1, user_api="blas"))


def compile_lock_path() -> Path:
    """The host's lock file of numba compilation: beside ``NUMBA_CACHE_DIR`` if set, else in
    the temporary folder (one per user)."""
    folder = os.environ.get("NUMBA_CACHE_DIR") or tempfile.gettempdir()
    return Path(folder) / f".ehvs-numba-compile-{os.getuid() if hasattr(os, 'getuid') else 0}.lock"


@contextlib.contextmanager
def compile_lock() -> Iterator[None]:
    """Hold the host-wide lock of numba compilation (`compile_lock_path`, flock).

    numba's on-disk cache has known races when several processes compile the same
    functions into it at once (numba issues 4807 and 10128: a worker loading an entry
    that another is writing can crash). Under this lock one process compiles and writes
    the cache while the others wait, then load what it wrote.
    """
    import fcntl

    path = compile_lock_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


MALLOC_MMAP_THRESHOLD = 32 << 20
"""What `steady_malloc` sets glibc's mmap threshold to (bytes): the ceiling its dynamic
threshold rises to on 64-bit Linux (``DEFAULT_MMAP_THRESHOLD_MAX``); the trim threshold is
twice it, as that dynamic rule sets it."""
_MALLOC_ENVIRON = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_",
                   "MALLOC_MMAP_MAX_")
_STEADY: list[bool] = []  # [whether mallopt set the thresholds], once a process


def steady_malloc() -> bool:
    """Give this process glibc's default reuse of freed memory back, if its environment
    took it away; True if it did so (once a process; later calls return the first answer).

    dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``
    (``distributed.nanny.pre-spawn-environ``). Any of glibc's ``MALLOC_*`` thresholds in the
    environment switches off its dynamic mmap threshold: every allocation of 128 kB or more
    (a block's larger arrays) is then a fresh mmap that page-faults on first touch and is
    unmapped when freed, so each block faults its memory in again
    (about 2,500 minor faults and a tenth more CPU a block of 128 two-second runs,
    benchmarks/bench_sweep.py ``--malloc``). Here the thresholds are set to where the
    dynamic rule would take them (`MALLOC_MMAP_THRESHOLD`, twice it for trimming): a block
    reuses the heap the previous one freed, as in a local pool's worker. Nothing is done
    without one of those variables, or without glibc.
    """
    if not _STEADY:
        _STEADY.append(False)
        if any(name in os.environ for name in _MALLOC_ENVIRON):
            import ctypes
            import ctypes.util

            try:
                mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
            except (OSError, AttributeError):  # pragma: no cover - not glibc
                return False
            m_trim_threshold, m_mmap_threshold = -1, -3  # malloc.h
            _STEADY[0] = bool(mallopt(m_mmap_threshold, MALLOC_MMAP_THRESHOLD)
                              and mallopt(m_trim_threshold, 2 * MALLOC_MMAP_THRESHOLD))
    return _STEADY[0]


_WARMED: set[str] = set()


def warmed(warm: Callable[..., None], *args: Any) -> None:
    """Run ``warm(*args)`` (a small call that compiles numba code, or loads it from the
    cache) once per process and arguments, under `compile_lock`; later calls return at
    once. A process forked after it inherits the compiled code and the mark. The first call
    in a process also runs `steady_malloc` (every worker of either executor warms before
    its first item)."""
    steady_malloc()
    key = f"{warm.__module__}.{warm.__qualname__}{args!r}"
    if key in _WARMED:
        return
    with compile_lock():
        warm(*args)
    _WARMED.add(key)


def _worker_init(warm: list[tuple[Callable[..., None], tuple]] = ()) -> None:  # pragma: no cover - runs in the worker processes
    # A forked worker inherits the parent's handlers; the parent decides how to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _BLAS_LIMIT.clear()  # a forked worker's copy of the parent's list: limit afresh
    single_thread_blas()
    steady_malloc()
    for fn, args in warm:  # a spawned worker's `_LocalPool.warm` calls
        fn(*args)


def _start_method() -> str:
    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        return "fork"
    return "spawn"


def _check_workers(workers: int | None) -> None:
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise ExecutorError(f"--workers {workers!r}; allowed: an integer >= 1")


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _bounded_map(submit: Callable[[Any], Any], cancel: Callable[[Any], None],
                 result: Callable[[Any], Any], items: Iterable[Any], ahead: int,
                 ordered: bool, alive: Callable[[], None] | None = None) -> Iterator[Any]:
    """Keep at most ``ahead`` futures in flight; yield results in order or as completed.

    Completion is signalled through each future's done-callback into a queue (the
    same for concurrent.futures and dask futures, and a wait that a signal handler
    can interrupt). On any exit (exhausted, an error, the consumer closing the
    generator on an interrupt) the futures not yet started are cancelled. ``alive``, called
    while waiting, raises when the results can no longer come (a lost scheduler).
    """
    it = iter(items)
    pending: deque = deque()
    done: queue.SimpleQueue = queue.SimpleQueue()
    try:
        exhausted = False
        while True:
            while not exhausted and len(pending) < ahead:
                try:
                    fut = submit(next(it))
                except StopIteration:
                    exhausted = True
                    break
                fut.add_done_callback(done.put)
                pending.append(fut)
            if not pending:
                return
            if ordered:
                fut = pending[0]
                while not fut.done():
                    try:
                        done.get(timeout=0.2)
                    except queue.Empty:
                        if alive is not None:
                            alive()
                while not done.empty():  # drop the queue's references to finished futures
                    done.get_nowait()
            else:
                while True:
                    try:
                        got = done.get(timeout=0.2)
                    except queue.Empty:
                        if alive is not None:
                            alive()
                        continue
                    if got in pending:
                        fut = got
                        break
            pending.remove(fut)
            yield result(fut)
    finally:
        for fut in pending:
            cancel(fut)


class _LocalPool:
    remote = False

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.start_method = _start_method()
        self.description = f"local process pool, {workers} worker{'s' * (workers != 1)}"
        self._warm: list[tuple[Callable[..., None], tuple]] = []
        self._pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context(self.start_method),
            initializer=_worker_init, initargs=(self._warm,))

    def warm(self, fn: Callable[..., None], *args: Any) -> None:
        # The workers start at the first item: forked ones inherit what runs here now, a
        # spawned one runs the calls as it starts (its initializer's list is read then), so
        # a spawned pool's start (imports, these calls) falls in its first items' time.
        if self.start_method == "fork":
            fn(*args)
        else:
            self._warm.append((fn, args))

    def map(self, fn: Callable[[T], R], items: Iterable[T], *,
            ordered: bool = True) -> Iterator[R]:
        return _bounded_map(lambda item: self._pool.submit(fn, item), Future.cancel,
                            Future.result, items, 2 * self.workers, ordered)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _probe(address: str) -> None:
    """Refuse at once an address where nothing listens (dask's client would retry until its
    timeout, with nothing to say in between)."""
    m = _SCHEDULER.match(address)
    assert m is not None  # checked by _Opened
    try:
        socket.create_connection((m["host"], int(m["port"])), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ExecutorError(
            f"--scheduler {address}: no dask scheduler answered ({exc.strerror or type(exc).__name__},"
            " at once); allowed: the tcp://HOST:PORT of a running `dask scheduler` with "
            "workers") from None


@contextlib.contextmanager
def _quiet_distributed() -> Iterator[None]:
    """dask.distributed logs a lost scheduler or worker at length (reconnection attempts,
    tracebacks of closed comms); ehvs says what happened in one line instead."""
    # distributed gives some of its loggers a level of their own (distributed.client):
    # each is set, not only the parent; those made later inherit the parent's.
    names = [n for n in list(logging.root.manager.loggerDict)
             if n.split(".")[0] in ("distributed", "tornado", "asyncio")]
    loggers = [logging.getLogger(n) for n in {"distributed", "tornado", "asyncio", *names}]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


class _DaskCluster:
    remote = True

    def __init__(self, address: str, workers: int | None) -> None:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - declared dependency
            raise ExecutorError("--scheduler needs dask.distributed; allowed: pip install "
                                "'dask[distributed]', or no --scheduler (local pool)") from None
        self.address = address
        _probe(address)
        self._quiet = _quiet_distributed()
        self._quiet.__enter__()
        try:
            self._client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            self._quiet.__exit__(None, None, None)
            raise ExecutorError(
                f"--scheduler {address}: no dask scheduler answered within "
                f"{CONNECT_TIMEOUT_S:g} s ({type(exc).__name__}); allowed: the tcp://HOST:PORT "
                "of a running `dask scheduler` with workers") from None
        threads = sum(w.get("nthreads", 1)
                      for w in self._client.scheduler_info().get("workers", {}).values())
        if threads == 0:
            self.close()
            raise ExecutorError(f"--scheduler {address}: the scheduler has no workers; "
                                "allowed: a scheduler with at least one `dask worker`")
        self.workers = workers if workers is not None else threads
        self.description = (f"dask cluster at {address}, {threads} worker thread"
                            f"{'s' * (threads != 1)}")

    def _lost(self) -> ExecutorError:
        return ExecutorError(f"--scheduler {self.address}: the dask scheduler was lost "
                             "(its connection closed, no answer to reconnecting)")

    def _alive(self) -> None:
        """Raise once the client gave up reconnecting to a lost scheduler."""
        if self._client.status in ("closing", "closed"):
            raise self._lost()

    def _result(self, fut: Any) -> Any:
        try:
            return fut.result()
        except BaseException as exc:
            # An error of the job itself (or an interrupt) reaches the caller as it is; a
            # future cancelled or a comm closed because the scheduler went away is one line.
            if isinstance(exc, KeyboardInterrupt) or fut.status == "error":
                raise
            raise self._lost() from None

    def warm(self, fn: Callable[..., None], *args: Any) -> None:
        # One task for each worker there now, on it (or, if it left meanwhile, on another:
        # a task held for a worker that is gone would wait for ever); a worker that joins
        # later warms in its first item. Its errors reach the caller as they are.
        addresses = list(self._client.scheduler_info().get("workers", {}))
        for _ in _bounded_map(
                lambda a: self._client.submit(fn, *args, workers=[a], allow_other_workers=True,
                                              pure=False),
                lambda fut: fut.cancel(), self._result, addresses, len(addresses), False,
                self._alive):
            pass

    def map(self, fn: Callable[[T], R], items: Iterable[T], *,
            ordered: bool = True) -> Iterator[R]:
        return _bounded_map(lambda item: self._client.submit(fn, item, pure=False),
                            lambda fut: fut.cancel(), self._result,
                            items, 2 * self.workers, ordered, self._alive)

    def close(self) -> None:
        try:
            with contextlib.suppress(Exception):  # a lost scheduler: nothing to say goodbye to
                self._client.close(timeout=CONNECT_TIMEOUT_S)
        finally:
            self._quiet.__exit__(None, None, None)


LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    # Settled on measurements (benchmarks/bench_sweep.py --idle, side by side in fresh
    # processes): with dask's defaults an idle 2-worker cluster on the 2-core benchmark
    # machine took 10.9-13.2 % of one core (the scheduler and the nannies in the process
    # that starts it 3.9-5.2 %, each worker 3.5-4.1 %), with these settings 3.9-4.5 % (2.1-2.3
    # and 0.9-1.1 %): time the blocks' compute does not get. What takes it, and what for:
    # * the worker's statistical profiler samples every thread's stack 100 times a second,
    #   for the dashboard's profile page: nothing ehvs reads;
    "distributed.worker.profile.enabled": False,
    # * the event-loop health check wakes every process 50 times a second to see whether the
    #   loop was blocked (a warning after 3 s); once a second still warns;
    "distributed.admin.tick.interval": "1s",
    # * the system monitor polls psutil (CPU, memory, network, disk) twice a second for the
    #   dashboard's graphs.
    "distributed.admin.system-monitor.interval": "2s",
    # Kept as dask has them: the memory monitor (every 100 ms; the nanny still restarts a
    # worker past 95 % of its memory limit, the worker still pauses at 80 %), the heartbeats
    # and the scheduler's detection of a lost worker (its connection closes; a nanny
    # starts a new worker and the scheduler runs the lost worker's blocks again).
}
"""The dask configuration of the cluster `local_cluster` starts (scheduler, nannies and
workers), over dask's defaults: what ehvs's own local cluster runs with."""


@contextlib.contextmanager
def local_cluster(workers: int | None = None) -> Iterator[str]:
    """Start a dask cluster on this machine and yield its scheduler's address
    (``tcp://127.0.0.1:PORT``, for ``scheduler=`` or ``--scheduler``); stop it on leaving.

    ``workers`` single-thread worker processes (default: every core this process may use),
    each under a nanny (which restarts a worker that dies and enforces its memory limit);
    the scheduler and the nannies run in this process, the dashboard on a free loopback
    port. Configured by `LOCAL_CLUSTER_CONFIG` (dask's defaults otherwise). Raises
    `ExecutorError` for a bad ``workers``.
    """
    _check_workers(workers)
    import dask
    from distributed import LocalCluster

    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        # dashboard_address=None would still bind port 8787 on every address.
        cluster = LocalCluster(n_workers=workers or _available_cores(), threads_per_worker=1,
                               processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


class _Opened:
    """The context manager `open_executor` returns."""

    def __init__(self, workers: int | None, scheduler: str | None) -> None:
        _check_workers(workers)
        m = _SCHEDULER.match(str(scheduler)) if scheduler is not None else None
        if scheduler is not None and not (m and 1 <= int(m["port"]) <= 65535):
            raise ExecutorError(f"--scheduler {scheduler!r}; allowed: tcp://HOST:PORT with a "
                                "PORT of 1 to 65535, e.g. tcp://127.0.0.1:8786")
        self._workers, self._scheduler = workers, scheduler
        self._impl: _LocalPool | _DaskCluster | None = None

    def __enter__(self) -> Executor:
        if self._scheduler is None:
            self._impl = _LocalPool(self._workers or _available_cores())
        else:
            self._impl = _DaskCluster(self._scheduler, self._workers)
        return self._impl

    def __exit__(self, *exc: object) -> None:
        if self._impl is not None:
            self._impl.close()
            self._impl = None


def open_executor(workers: int | None = None, scheduler: str | None = None) -> _Opened:
    """Open where work runs: a local process pool, or a dask cluster at ``scheduler``.

    Parameters
    ----------
    workers : int, optional
        Local processes (default: every core available), or with ``scheduler`` the
        most items in flight (default: the cluster's worker threads).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running dask.distributed scheduler.

    Returns
    -------
    context manager
        Yields an `Executor` (``.map(fn, items, ordered=True)``, ``.workers``,
        ``.description``); leaving it cancels what has not started, waits for what
        runs, and stops the local processes (a dask cluster is left running).
        ``fn`` and the items must pickle: a module-level function, plain data.

    Raises
    ------
    ExecutorError
        A bad worker count or address (before anything starts), or a scheduler that
        does not answer or has no workers.
    """
    return _Opened(workers, scheduler)
