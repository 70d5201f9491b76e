"""A real dask cluster of separate processes on 127.0.0.1 for the fault tests: `dask scheduler`
and `dask worker` (each with its nanny), every one in a session of its own so that stopping
the cluster ends each process group, the nannies' workers included."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

try:  # loaded here: after the fork the child may only call it (no import, no allocation)
    import ctypes

    _PRCTL = ctypes.CDLL("libc.so.6", use_errno=True).prctl
except OSError:  # pragma: no cover - not glibc Linux
    _PRCTL = None


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: SIGKILL this process when the test process dies (even by SIGKILL), so that an
    interrupted run leaves no cluster behind; elsewhere the fixture's stop() only."""
    if _PRCTL is not None:
        _PRCTL(1, 9)  # PR_SET_PDEATHSIG, SIGKILL


START_TIMEOUT_S = 120.0
"""Bound on the start of the scheduler and its workers (a shared 2-core machine is slow)."""


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.05):
    """Return ``condition()`` once it is true; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = condition()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


class DaskProcesses:
    """``dask scheduler`` and ``n`` ``dask worker`` processes (one single-thread worker each,
    under a nanny that restarts it if it dies); a context manager that stops them all."""

    def __init__(self, folder: Path, n_workers: int, env: dict[str, str] | None = None) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.n_workers = n_workers
        self.env = {**os.environ, **(env or {})}
        self.procs: list[subprocess.Popen] = []
        self.address = ""

    def _start(self, *args: str, log: str) -> subprocess.Popen:
        dask = str(Path(sys.executable).with_name("dask"))
        with open(self.folder / log, "w") as out:
            proc = subprocess.Popen([dask, *args], stdout=out, stderr=subprocess.STDOUT,
                                    env=self.env, start_new_session=True,
                                    preexec_fn=_die_with_parent)
        self.procs.append(proc)
        return proc

    def __enter__(self) -> DaskProcesses:
        try:
            file = self.folder / "scheduler.json"
            self.scheduler = self._start("scheduler", "--host", "127.0.0.1", "--port", "0",
                                         "--dashboard-address", "127.0.0.1:0",
                                         "--scheduler-file", str(file), log="scheduler.log")
            wait_for(file.exists, START_TIMEOUT_S, "the scheduler's file")
            self.address = json.loads(file.read_text())["address"]
            for i in range(self.n_workers):
                self._start("worker", self.address, "--nthreads", "1", "--nworkers", "1",
                            "--host", "127.0.0.1", "--no-dashboard", log=f"worker-{i}.log")
            self.wait_workers(self.n_workers)
        except BaseException:
            self.stop()
            raise
        return self

    def client(self):
        from distributed import Client

        return Client(self.address, timeout=30, set_as_default=False)

    def wait_workers(self, n: int) -> None:
        with self.client() as c:
            c.wait_for_workers(n, timeout=START_TIMEOUT_S)

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> pid of the worker process (not its nanny)."""
        with self.client() as c:
            return c.run(os.getpid)

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for proc in self.procs:
            proc.wait(timeout=30)
        for proc in self.procs:  # a nanny's worker is in its nanny's group: gone with it
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def __exit__(self, *exc: object) -> None:
        self.stop()


def alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (and is not a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
