"""Faults survived, on real processes: a worker or the scheduler killed mid-sweep, blocks
damaged on disk, a full disk, a cold numba cache compiled into by several processes.

The clusters are real ``dask scheduler`` and ``dask worker`` processes (with their nannies)
on 127.0.0.1 (`dask_processes`); every wait is on an event with a bound, and every process
started is stopped (its whole process group) whatever the outcome.
"""

import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from dask_processes import DaskProcesses, alive, wait_for
from test_sweep import SPEC, same_rows

from ehvs_analysis.cli import main
from ehvs_analysis.sweep.executors import open_executor
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import load_spec
from ehvs_analysis.tuning.optimizer import tune

# The tests on the module's cluster share one xdist worker (the cluster starts once); the
# scheduler's test comes last among them, since it kills the scheduler.
on_cluster = pytest.mark.xdist_group("faults-cluster")

SAMPLES = 600  # 75 blocks of 8: the sweep is still running when the fault comes


def _spec(folder: Path, samples: int = SAMPLES, controllers: str = '["pid"]') -> Path:
    path = folder / "faults.toml"
    path.write_text(SPEC.format(method="random").replace("samples = 40", f"samples = {samples}")
                    .replace('controllers = ["pid", "adaptive-dsc"]', f"controllers = {controllers}"))
    return path


def _sweep_cmd(spec: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "ehvs_analysis", "sweep", str(spec), "--out", str(out), *extra]


def _blocks(out: Path) -> list[Path]:
    return sorted((out / "blocks").glob("block-*.parquet"))


def _committed(out: Path) -> bool:
    """Whether a block is committed: its line in ``blocks.sha256`` (a worker writes the
    block's file first, the client then commits it by that line)."""
    try:
        return bool((out / "blocks.sha256").read_text().strip())
    except FileNotFoundError:
        return False


def _verified_blocks(out: Path) -> list[Path]:
    """The committed blocks whose bytes match their line of ``blocks.sha256``."""
    sums = dict(reversed(line.split("  ", 1)) for line in
                (out / "blocks.sha256").read_text().splitlines())
    return [p for p in _blocks(out)
            if sums.get(f"blocks/{p.name}") == hashlib.sha256(p.read_bytes()).hexdigest()]


def _run_to_the_end(cmd: list[str], wait_event, what: str, fault, timeout_s: float = 300):
    """Start ``cmd``; when ``wait_event()`` holds (the sweep still running), call ``fault()``;
    return (returncode, stdout, stderr) of the process, which is never left running."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.poll() is not None or wait_event(), 180, what)
        assert proc.poll() is None, proc.communicate()[1]  # the fault comes mid-sweep
        fault()
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out, err


@pytest.fixture(scope="module")
def reference(tmp_path_factory, shared_sweep):
    """The spec and the rows of an undisturbed local sweep (one worker), run once for the
    suite (tests/test_sweep.py's 600-plant sweep is the same spec)."""
    spec = _spec(tmp_path_factory.mktemp("reference"))
    return spec, shared_sweep(spec.read_text())


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with DaskProcesses(tmp_path_factory.mktemp("cluster"), 2) as c:
        yield c


# --- dead workers: dask's nannies restart them and the scheduler reruns what they held -------

@on_cluster
@pytest.mark.slow(cost_s=30)
def test_a_worker_killed_mid_sweep_changes_no_row(reference, cluster, tmp_path):
    spec, rows = reference
    cluster.wait_workers(2)
    victim = sorted(cluster.worker_pids().values())[0]
    out = tmp_path / "out"
    code, _, err = _run_to_the_end(
        _sweep_cmd(spec, out, "--scheduler", cluster.address), lambda: _committed(out),
        "the first committed block", lambda: os.kill(victim, signal.SIGKILL))
    assert code == 0, err
    assert not alive(victim)
    assert same_rows(pq.read_table(out / "results.parquet"), rows)
    cluster.wait_workers(2)  # the nanny started a new worker in its place
    assert victim not in cluster.worker_pids().values()


class _KillAfter:
    """An executor that kills a worker once ``after`` results have come back: the
    evaluations still in flight then are lost with it."""

    def __init__(self, ex, after: int, victim: int) -> None:
        self.ex, self.after, self.victim, self.seen = ex, after, victim, 0

    def map(self, fn, items):
        for result in self.ex.map(fn, items):
            self.seen += 1
            if self.seen == self.after:
                os.kill(self.victim, signal.SIGKILL)
            yield result


@on_cluster
@pytest.mark.slow(cost_s=30)
def test_a_worker_killed_mid_generation_changes_no_front_point(cluster):
    cluster.wait_workers(2)
    victim = sorted(cluster.worker_pids().values())[-1]
    settings = {"generations": 2, "population": 6, "seed": 3}
    with open_executor(scheduler=cluster.address) as ex:
        killing = _KillAfter(ex, 6 + 1, victim)  # the first result of generation 2
        front = tune("pid", executor=killing, **settings)
    assert killing.seen == 12 and not alive(victim)
    undisturbed = tune("pid", **settings)  # in this process, one evaluation after another
    assert front.to_dict() == undisturbed.to_dict()
    assert (front.evaluations, front.feasible_evaluations) == (
        undisturbed.evaluations, undisturbed.feasible_evaluations)


# --- a lost scheduler: one line, committed blocks kept, the local pool resumes ----------------


@on_cluster
@pytest.mark.slow(cost_s=30)
def test_a_scheduler_killed_mid_sweep_then_the_local_pool_resumes(reference, cluster, tmp_path,
                                                                  capsys):
    spec, rows = reference
    cluster.wait_workers(2)
    out = tmp_path / "out"
    code, _, err = _run_to_the_end(
        _sweep_cmd(spec, out, "--scheduler", cluster.address), lambda: _committed(out),
        "the first committed block", lambda: os.killpg(cluster.scheduler.pid, signal.SIGKILL),
        timeout_s=120)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert all(x.startswith("ehvs") for x in lines), err  # nothing from dask, no traceback
    errors = [x for x in lines if x.startswith("ehvs: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0]
    assert f"--scheduler {cluster.address}: the dask scheduler was lost" in errors[0]
    kept = _verified_blocks(out)
    assert kept == _blocks(out) and 0 < len(kept) < SAMPLES // 8
    assert f"{8 * len(kept)} of {SAMPLES} runs committed in {out} are kept" in errors[0]
    assert not (out / "results.parquet").exists()
    # The same command without --scheduler: the local pool (in this process, warm already).
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    assert f"ehvs sweep: {SAMPLES - 8 * len(kept)} of {SAMPLES} runs to do" \
        in capsys.readouterr().err
    assert same_rows(pq.read_table(out / "results.parquet"), rows)


# --- a block damaged on disk after its commit: found by its checksum, run again --------------

def test_damaged_blocks_are_found_on_resume_and_run_again(tmp_path):
    spec = load_spec(_spec(tmp_path, samples=40, controllers='["pid", "adaptive-dsc"]'))
    rows = run_sweep(spec, tmp_path / "ref", workers=1, progress=None).table
    out = tmp_path / "out"

    def stop_after_four(done: int, total: int) -> None:
        if done >= 4 * 16:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, workers=1, progress=None, on_commit=stop_after_four)
    blocks = _blocks(out)
    assert len(blocks) == 4 and _verified_blocks(out) == blocks
    data = blocks[0].read_bytes()
    blocks[0].write_bytes(data[: len(data) // 2])  # truncated
    data = bytearray(blocks[1].read_bytes())
    data[len(data) // 3] ^= 0x01  # one bit flipped, well inside the file
    blocks[1].write_bytes(bytes(data))
    sums = out / "blocks.sha256"  # block 2 as if the process died between rename and checksum
    sums.write_text("".join(x + "\n" for x in sums.read_text().splitlines()
                            if not x.endswith(blocks[2].name)))
    said = io.StringIO()
    again = run_sweep(spec, out, workers=1, progress=said)
    assert "ehvs sweep: 3 committed blocks damaged on disk (checksum): 0, 1, 2; run again" \
        in said.getvalue()
    assert again.ran == 4 * 16  # the three damaged and the one never run; block 3 kept
    assert same_rows(again.table, rows)
    assert not (out / "blocks").exists() and not sums.exists()


# --- a full disk: one line, exit 2, nothing half-written, nothing committed lost -------------

@pytest.fixture
def small_disk(tmp_path):
    """Mount a tmpfs of a given size (bytes) at a new folder; unmounted at the end."""
    mounted = []

    def mount(size: int) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode}): "
                        "the full-disk tests need root or CAP_SYS_ADMIN")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


@pytest.mark.slow(cost_s=15)
def test_a_full_disk_stops_a_sweep_in_one_line_and_keeps_its_blocks(reference, small_disk,
                                                                     capsys):
    spec, rows = reference
    size = (SAMPLES // 8) * 12 * 1024 // 2  # about half of what the blocks need
    disk = small_disk(size)
    out = disk / "out"
    cmd = ["sweep", str(spec), "--out", str(out), "--workers", "1"]
    assert main(cmd) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"ehvs: error: no space left on the device of {out}/blocks/block-")
    assert "runs committed in" in last and "Traceback" not in err
    assert not (out / "results.parquet").exists()
    assert not [p for p in _files(out) if p.name.endswith(".partial")]
    kept = _verified_blocks(out)
    assert kept == _blocks(out) and kept  # every block left is whole and checked
    subprocess.run(["mount", "-o", f"remount,size={64 * size}", str(disk)], check=True)
    assert main(cmd) == 0
    assert f"{SAMPLES - 8 * len(kept)} of {SAMPLES} runs to do" in capsys.readouterr().err
    assert same_rows(pq.read_table(out / "results.parquet"), rows)


@pytest.mark.slow(cost_s=10)
def test_a_full_disk_when_the_results_are_joined_keeps_every_block(tmp_path, small_disk, capsys):
    """The blocks fit, the joined results.parquet does not: no half file, every block kept."""
    spec = _spec(tmp_path, samples=64)
    ref = run_sweep(load_spec(spec), tmp_path / "ref", workers=1, progress=None)
    need = ref.path.stat().st_size
    disk = small_disk(4096 * (1 + 18 * need // 4096 // 10))  # 1.8 x results: blocks, not both
    out = disk / "out"
    code = main(["sweep", str(spec), "--out", str(out), "--workers", "1"])
    err = capsys.readouterr().err
    if code == 0:
        pytest.skip("the results fitted beside the blocks on this file system's page rounding")
    assert code == 2, err
    assert err.strip().splitlines()[-1].startswith(
        f"ehvs: error: no space left on the device of {out}/results.parquet"), err
    assert not (out / "results.parquet").exists()
    assert len(_verified_blocks(out)) == 8 == len(_blocks(out))


@pytest.mark.slow(cost_s=10)
def test_a_full_disk_under_simulate_and_the_report_stage_is_one_line(tmp_path, small_disk,
                                                                    capsys):
    from ehvs_analysis.report.pipeline import main as report_main

    disk = small_disk(64 * 1024)
    assert main(["simulate", "torque-step", "--controller", "pid", "--out", str(disk)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"ehvs: error: no space left on the device of {disk}/torque-step/pid.mcap (nothing "
        "half-written left); allowed: free space, or another folder"]
    assert _files(disk) == []
    assert report_main(["simulate", "--runs", str(disk)]) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"error: no space left on the device of {disk}/"), err
    assert "Traceback" not in err
    assert not [p for p in _files(disk) if p.name.endswith(".partial")]


# --- a cold numba cache: several processes at once, one compiles, the others load ------------

TINY = """
import numba

@numba.njit(cache=True)
def tiny(n):
    s = 0.0
    for i in range(n):
        s += i * 0.5
    return s
"""

PROBE = """
import json, sys
sys.path.insert(0, sys.argv[1])
from ehvs_analysis.sweep.executors import warmed

def warm():
    import tinykernel
    tinykernel.tiny(10)

warmed(warm)
import tinykernel
s = tinykernel.tiny.stats
print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                  "value": tinykernel.tiny(10)}))
"""


@pytest.mark.slow(cost_s=10)
def test_a_cold_cache_is_compiled_once_while_others_wait(tmp_path):
    """Three processes start at once on an empty NUMBA_CACHE_DIR: under the host's compile
    lock exactly one compiles, the two others load its entry; a fourth, later, loads it
    too (the cache is whole)."""
    (tmp_path / "tinykernel.py").write_text(textwrap.dedent(TINY))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    cmd = [sys.executable, "-c", PROBE, str(tmp_path)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for _ in range(3)]
    try:
        got = []
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
            got.append(json.loads(out))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert sorted(g["misses"] for g in got) == [0, 0, 1]
    assert sorted(g["hits"] for g in got) == [0, 1, 1]
    assert {g["value"] for g in got} == {22.5}  # 0.5 * (0 + 1 + ... + 9)
    later = json.loads(subprocess.run(cmd, capture_output=True, text=True, env=env,
                                      timeout=120, check=True).stdout)
    assert (later["hits"], later["misses"]) == (1, 0)
