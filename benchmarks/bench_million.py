"""A million two-second runs through ``ehvs sweep`` on a local dask cluster: the record.

The cluster is real processes on 127.0.0.1, started and stopped here: a ``dask scheduler``
and single-thread ``dask worker`` processes (no nanny: the worker is the process whose
memory is read), each in a session of its own and killed with this process however it
ends (Linux's parent-death signal; SIGTERM, SIGHUP and SIGINT stop it through its
``finally``), so no process or port is left behind; the temporary folder of a run killed
by SIGKILL is removed by the next run. The client is ``ehvs sweep SPEC --out DIR
--scheduler tcp://...`` as a user runs it, its own process; its workers write their
blocks into ``DIR`` themselves and the client records their checksums, so its memory
does not grow with the run count.

The spec: bench_sweep's (the torque-step case, 2 s at 10 kHz, the default RK4 step; Sobol
plants over bulk modulus and inertia, each with PID and adaptive DSC) with ``RUNS / 2``
plants, in blocks of ``--block-size`` samples (500: 1,000 runs, about a second of one
core's work).

Measured, in order:

1. the 1-worker point: a shorter sweep (``--scaling-runs``, default a tenth of the runs,
   at least 20,000) on a cluster of one worker;
2. a second worker joins; the whole sweep on 2 workers.

Each point: the client's wall time (process start to exit: imports, drawing, the runs,
the merge into results.parquet), the runs' own time from the summary line (``N runs in
X s``) and runs/s from it, the client's peak RSS (``wait4``), and per worker its peak RSS
(``VmHWM``, over the whole session). Scaling = 2-worker runs/s over 1-worker runs/s (the
two sweeps differ in length, said in the record). Rows equal the local pool's to the bit:
tests/test_sweep.py and benchmarks/bench_sweep.py check that on smaller sweeps.

Usage: ``python benchmarks/bench_million.py [--runs 1000000] [--json PATH]``
(``nox -s benchmark-million -- --runs N`` writes the record into reports/benchmark.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_sweep import SPEC as SWEEP_SPEC  # beside this script
from targets import record_text

import ehvs_analysis  # noqa: F401  (pins numpy's kernels in the environment the cluster inherits)

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 600.0
"""The issue's target: a million runs within 10 minutes on this machine's 2 cores."""
START_TIMEOUT_S = 180.0

def spec_toml(samples: int, block: int) -> str:
    """bench_sweep's spec (the 10,000-run benchmark's) with ``samples`` and ``block``, as
    the TOML ``ehvs sweep`` reads."""
    spec = {**SWEEP_SPEC, "samples": samples, "block_size": block}
    lines = [f"{k} = {json.dumps(v)}" for k, v in spec.items() if not isinstance(v, dict)]
    for key, value in spec.get("set", {}).items():
        lines += ["", "[set]"] if "[set]" not in lines else []
        lines.append(f"{json.dumps(key)} = {json.dumps(value)}")
    for key, table in spec.get("vary", {}).items():
        lines += ["", f"[vary.{json.dumps(key)}]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


try:  # loaded before any fork: the child may only call it
    import ctypes

    _PRCTL = ctypes.CDLL("libc.so.6", use_errno=True).prctl
except OSError:  # pragma: no cover - not glibc Linux
    _PRCTL = None


def _die_with_parent() -> None:  # runs in the child before exec
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


class _Stop(Exception):
    """A signal asked this benchmark to stop (its ``finally`` stops the cluster)."""


def _on_signal(signum, frame):
    raise _Stop(signal.Signals(signum).name)


class Cluster:
    """A scheduler and workers on 127.0.0.1; ``stop`` kills every process group."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        self.address = ""

    def _start(self, args: list[str], log: str) -> subprocess.Popen:
        dask = str(Path(sys.executable).with_name("dask"))
        with open(self.folder / log, "w") as out:
            proc = subprocess.Popen([dask, *args], stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, preexec_fn=_die_with_parent,
                                    env={**os.environ, "OPENBLAS_NUM_THREADS": "1",
                                         "MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        self.procs.append(proc)
        return proc

    def start(self) -> None:
        file = self.folder / "scheduler.json"
        self._start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
                     "127.0.0.1:0", "--scheduler-file", str(file)], "scheduler.log")
        deadline = time.monotonic() + START_TIMEOUT_S
        while not file.exists():
            if time.monotonic() > deadline or self.procs[0].poll() is not None:
                raise RuntimeError("the dask scheduler did not start: "
                                   + (self.folder / "scheduler.log").read_text()[-2000:])
            time.sleep(0.1)
        self.address = json.loads(file.read_text())["address"]

    def add_worker(self) -> None:
        i = len(self.workers)
        self.workers.append(self._start(
            ["worker", self.address, "--nthreads", "1", "--nworkers", "1", "--no-nanny",
             "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"], f"worker-{i}.log"))
        from distributed import Client

        with Client(self.address, timeout=30, set_as_default=False) as c:
            c.wait_for_workers(len(self.workers), timeout=START_TIMEOUT_S)

    def worker_peaks_mb(self) -> list[float]:
        """Each worker's peak resident memory so far (VmHWM), MB."""
        peaks = []
        for w in self.workers:
            with open(f"/proc/{w.pid}/status") as f:
                kb = next(int(x.split()[1]) for x in f if x.startswith("VmHWM:"))
            peaks.append(kb / 1024)
        return peaks

    def stop(self) -> None:
        for proc in reversed(self.procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        for proc in self.procs:
            proc.wait(timeout=60)


def sweep(spec: Path, out: Path, address: str, log: Path) -> dict:
    """``ehvs sweep`` as its own process: wall time, the summary's runs and time, peak RSS."""
    ehvs = str(Path(sys.executable).with_name("ehvs"))
    with open(log, "w") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([ehvs, "sweep", str(spec), "--out", str(out), "--scheduler",
                                 address], stdout=subprocess.PIPE, stderr=err, text=True,
                                start_new_session=True, preexec_fn=_die_with_parent)
        try:
            summary = proc.stdout.read()
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t0
            proc.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if proc.returncode is None:  # stopped while it ran: it stops its own way
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"ehvs sweep exited {proc.returncode}: {log.read_text()[-2000:]}")
    m = re.search(r"(\d+) runs in ([\d.]+) s", summary)
    if m is None:
        raise RuntimeError(f"no 'N runs in X s' in the summary: {summary!r}")
    ran, runs_s = int(m[1]), float(m[2])
    return {"runs": ran, "wall_s": wall, "runs_time_s": runs_s, "runs_per_s": ran / runs_s,
            "client_peak_mb": usage.ru_maxrss / 1024, "summary": summary.strip()}


def git_commit() -> str:
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout
    head = git("rev-parse", "--short", "HEAD").strip() or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", "ehvs_analysis",
                     "benchmarks").strip())
    return head + ("+dirty" if dirty else "")


PREFIX = "ehvs-million-"
"""The temporary folder's prefix; it holds ``owner.pid``, the pid of the run it is for."""


def remove_stale() -> None:
    """Remove the temporary folders of runs that were killed (SIGKILL: no ``finally``); their
    processes died with them (the parent-death signal)."""
    import shutil

    for folder in Path(tempfile.gettempdir()).glob(PREFIX + "*"):
        try:
            pid = int((folder / "owner.pid").read_text())
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(folder, ignore_errors=True)
        except (OSError, ValueError):
            continue  # not ours to judge (no or unreadable pid file, another user's)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1_000_000, help="runs of the 2-worker sweep")
    ap.add_argument("--scaling-runs", type=int, default=None,
                    help="runs of the 1-worker sweep (default: a tenth, at least 20,000)")
    ap.add_argument("--block-size", type=int, default=500, help="samples per block (x 2 runs)")
    ap.add_argument("--json", type=Path, default=None, help="write the record here too")
    args = ap.parse_args()
    if args.runs < 2 or args.runs % 2:
        ap.error(f"--runs {args.runs}; allowed: an even number >= 2 (2 controllers a plant)")
    short = args.scaling_runs or min(args.runs, max(args.runs // 10, 20_000))
    short -= short % 2
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, _on_signal)
    load0 = os.getloadavg()[0]
    remove_stale()
    with tempfile.TemporaryDirectory(prefix=PREFIX) as tmp:
        folder = Path(tmp)
        (folder / "owner.pid").write_text(str(os.getpid()))
        specs = {}
        for name, runs in (("one", short), ("two", args.runs)):
            specs[name] = folder / f"{name}.toml"
            specs[name].write_text(spec_toml(runs // 2, args.block_size))
        cluster = Cluster(folder)
        try:
            cluster.start()
            cluster.add_worker()
            one = sweep(specs["one"], folder / "out-one", cluster.address, folder / "one.log")
            one["worker_peaks_mb"] = cluster.worker_peaks_mb()
            cluster.add_worker()
            two = sweep(specs["two"], folder / "out-two", cluster.address, folder / "two.log")
            two["worker_peaks_mb"] = cluster.worker_peaks_mb()
        finally:
            cluster.stop()
    record = {
        "commit": git_commit(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cores": len(os.sched_getaffinity(0)), "load_before": load0,
        "load_after": os.getloadavg()[0], "block_runs": 2 * args.block_size,
        "one_worker": one, "two_workers": two,
        "scaling": two["runs_per_s"] / one["runs_per_s"],
        "million_wall_s": two["wall_s"] * 1_000_000 / two["runs"],
        "measured_runs": two["runs"], "target_s": TARGET_S,
    }
    if args.json is not None:
        args.json.write_text(json.dumps(record, indent=2) + "\n")
    print(record_text(record))


if __name__ == "__main__":
    try:
        main()
    except _Stop as exc:
        sys.exit(f"bench_million: stopped by {exc}; the cluster is stopped, nothing is kept")
