"""Shared fixtures of the test suite (the reference loop beside it is on pytest's pythonpath)."""

import os
from pathlib import Path

import pytest

# The package first, before a test module imports numpy: it pins numpy's and OpenBLAS's
# kernels as the command line's processes do (ehvs_analysis._cpu), so that a run of a
# single file without xdist draws the same bits as the CLI processes it compares with.
import ehvs_analysis  # noqa: F401

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One xdist worker per core, as a sweep pool's workers: BLAS threads on top oversubscribe
    # the cores and spin (the suite used about 10 % more CPU with them).
    from ehvs_analysis.sweep.executors import single_thread_blas

    single_thread_blas()


def pytest_configure(config):
    """With xdist workers (``nox -s tests``), compile the loops once, in the controller, before
    the workers start. On a cold numba cache (a fresh clone) each worker, and each child
    process started before the cache is written, would otherwise compile the same loops
    beside the others; on a warm cache this reads them back (a second or two). The loops
    are split over two processes (tests/warm_kernels.py says how): the compilation is
    about 150 CPU seconds, most of the suite's wall time on a fresh clone when one
    process did it while the other core idled."""
    if os.environ.get("PYTEST_XDIST_WORKER") or not config.getoption("numprocesses", None) \
            or config.getoption("collectonly"):
        return
    import subprocess
    import sys
    import tempfile

    script = Path(__file__).with_name("warm_kernels.py")
    with tempfile.TemporaryDirectory(prefix="ehvs-warm-") as folder:
        procs = [subprocess.Popen([sys.executable, str(script), str(part), folder],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                 for part in (0, 1)]
        try:
            errors = [p.communicate()[1] for p in procs]
        finally:
            for p in procs:  # interrupted (Ctrl-C): no compiler left running
                if p.poll() is None:
                    p.kill()
                    p.communicate()
    for p, err in zip(procs, errors, strict=True):
        if p.returncode:  # the tests that need the loops compile them and fail themselves
            print(f"warming the compiled loops failed (exit {p.returncode}):\n{err[-3000:]}",
                  file=sys.stderr)


@pytest.fixture(scope="session")
def shared_sweep(tmp_path_factory):
    """``rows(spec_text)``: the rows of the sweep of a spec run whole, on one local worker,
    once for the whole suite (every xdist worker: the first to ask runs it under a lock in
    the session's shared temporary folder, keyed by the spec's text; the others read its
    results). A read-only reference: a test that sweeps into a folder uses its own."""
    import fcntl
    import hashlib

    from ehvs_analysis.sweep.runner import run_sweep
    from ehvs_analysis.sweep.spec import load_spec
    from ehvs_analysis.sweep.store import read_results

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base

    def rows(spec_text: str):
        folder = root / f"shared-sweep-{hashlib.sha256(spec_text.encode()).hexdigest()[:16]}"
        folder.mkdir(exist_ok=True)
        with open(folder / "lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            done = folder / "done"
            if not done.exists():
                (folder / "spec.toml").write_text(spec_text)
                res = run_sweep(load_spec(folder / "spec.toml"), folder / "out", workers=1,
                                progress=None)
                done.write_text(str(res.path))
            return read_results(Path(done.read_text()))

    return rows


@pytest.fixture(scope="module")
def dask_cluster():
    """The address of a real dask scheduler with 2 single-thread worker processes on 127.0.0.1.

    Module-scoped, and used by the last tests of a module: while its threads run, a local
    pool spawns its workers instead of forking them (slower to start). Every port is a free
    one on the loopback (the scheduler's HTTP routes otherwise take 8787 on every address,
    and fail when another cluster has it).
    """
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address="127.0.0.1:0")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def pytest_collection_modifyitems(items):
    """Longest work first, so that no long unit starts last while the other cores idle:
    ``nox -s tests`` runs ``-n auto --dist loadgroup``, which hands each worker the next
    unit as it frees. First the tests of ``@pytest.mark.slow(cost_s=N)`` with N >= 30 (CPU
    seconds); then the Hypothesis cases, which need almost no compiled code (the loops they
    do need are compiled before the workers start, `pytest_configure`); then the ``xdist_group``
    modules (one unit each: they share a pool and a dask cluster); then the rest."""
    def rank(item) -> tuple[int, float]:
        slow = item.get_closest_marker("slow")
        cost = float(slow.kwargs.get("cost_s", 0.0)) if slow else 0.0
        if cost >= 30:
            return (0, -cost)
        if getattr(getattr(item, "obj", None), "is_hypothesis_test", False):
            return (1, 0.0)
        return (2, 0.0) if item.get_closest_marker("xdist_group") else (3, 0.0)

    items.sort(key=rank)
