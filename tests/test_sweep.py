"""Sweeps end to end: rows equal `ehvs simulate`, executors agree, SIGTERM then resume, bad specs."""


import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ehvs_analysis.analysis.outcomes import OUTCOMES
from ehvs_analysis.cli import main
from ehvs_analysis.errors import SpecError, StoreError
from ehvs_analysis.io.runfile import load_run
from ehvs_analysis.sweep.engine import RUN_METRICS, SEGMENT_METRICS
from ehvs_analysis.sweep.executors import ExecutorError, open_executor
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.sampling import draw
from ehvs_analysis.sweep.spec import load_spec, parse_spec

EVENT_TIMEOUT_S = 600.0
"""Bound of a wait on a child's event: generous, since a child on a busy machine with a
cold numba cache compiles for minutes before its first block (a bound only: a passing
wait returns as soon as the event happens)."""

pytestmark = pytest.mark.xdist_group("sweep")  # one worker: the module's pool and cluster once

# Short torque-step runs (1.2 s, the step at 1.0 s) over plant, load, gains and noise
# seed; one valve time constant in four makes RK4 unstable (h/tau = 5 > 2.8: failed
# rows), and an untruncated normal on the inertia draws some negative ones (invalid).
SPEC = """
scenario = "torque-step"
controllers = ["pid", "adaptive-dsc"]
samples = 40
seed = 9173
method = "{method}"
block_size = 8

[set]
"scenario.duration_s" = 1.2
"scenario.omega_noise_std_rad_s" = 0.05
"sim.max_substep_s" = 1e-4

[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 2.45e8
high = 4.55e8

[vary."plant.inertia_kg_m2"]
dist = "normal"
mean = 3.4e-3
std = 2.5e-3

[vary."scenario.torque_steps"]
dist = "uniform"
low = -2.0
high = -0.2
format = "0:-0.7,1.0:{{}}"

[vary."plant.valve_time_constant_s"]
dist = "choice"
values = [1e-3, 7e-4, 1.5e-3, 2e-5]

[vary."pid.kp"]
dist = "lognormal"
median = 0.1725
sigma = 0.3

[vary."scenario.seed"]
dist = "uniform"
low = 0
high = 1000
"""


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "sweep.toml"
    path.write_text(SPEC.format(method="sobol"))
    return path


@pytest.fixture(scope="module")
def local(spec_file, tmp_path_factory):
    """The reference sweep: the local pool, two workers."""
    return run_sweep(load_spec(spec_file), tmp_path_factory.mktemp("local"), workers=2,
                     progress=None)


def test_rows_cover_every_sample_and_controller_with_status(local):
    t = local.table
    assert t.num_rows == 80 and local.ran == 80
    assert t.column("sample").to_pylist() == [i // 2 for i in range(80)]
    assert t.column("controller").to_pylist() == ["pid", "adaptive-dsc"] * 40
    status = t.column("status").to_pylist()
    failure = t.column("failure").to_pylist()
    assert {"ok", "failed", "invalid"} <= set(status)
    for s, f in zip(status, failure, strict=True):
        assert (s == "ok") == (f == "")
    tau = np.array(t.column("plant.valve_time_constant_s").to_pylist())
    bad = np.array(status) == "failed"
    assert np.all(tau[bad] == 2e-5)
    j = np.array(t.column("plant.inertia_kg_m2").to_pylist())
    assert np.all((np.array(status) == "invalid") == (j <= 0))
    assert "plant.inertia_kg_m2" in failure[status.index("invalid")]
    outcome = np.array(t.column("outcome").to_pylist())
    assert t.schema.field("outcome").type == pa.string() == t.schema.field("outcome_cause").type
    assert set(outcome) <= set(OUTCOMES)
    assert np.all((outcome == "invalid") == (np.array(status) == "invalid"))
    assert np.all((outcome == "diverged") == bad)
    assert set(outcome[np.array(status) == "ok"]) <= {"tracks", "offset", "limit-cycle", "stall"}
    meta = pq.read_schema(local.path).metadata
    assert json.loads(meta[b"ehvs.spec"])["samples"] == 40
    assert meta[b"ehvs.spec_sha256"].decode() == load_spec_hash(local.path)
    assert meta[b"ehvs.version"] and b"ehvs.git_commit" in meta


def same_rows(a, b) -> bool:
    """Equal column names and values to the bit (NaN included)."""
    if a.column_names != b.column_names or a.num_rows != b.num_rows:
        return False
    for name in a.column_names:
        x, y = a.column(name), b.column(name)
        if x.type != y.type:
            return False
        if pa.types.is_floating(x.type):
            if not np.array_equal(x.to_numpy().view(np.int64), y.to_numpy().view(np.int64)):
                return False
        elif x.to_pylist() != y.to_pylist():
            return False
    return True


def load_spec_hash(path: Path) -> str:
    return json.loads((path.parent / "sweep.json").read_text())["spec_sha256"]


ROW_PICK_SEED = 20261217


@pytest.mark.slow
def test_random_rows_equal_ehvs_simulate_json(local, spec_file, capsys):
    spec = load_spec(spec_file)
    rows = local.table.to_pylist()
    seed = ROW_PICK_SEED  # fixed, and in every failure message, so a failure replays
    rng = np.random.default_rng(seed)
    picks = [r for r in rows if r["status"] == "failed"][:1]
    picks += [rows[i] for i in rng.choice(len(rows), 6, replace=False)
              if rows[i]["status"] != "invalid"]
    for row in picks:
        c = row["controller"]
        sets = []
        for key, text in spec.fixed:
            sets += ["--set", f"{key}={text}"]
        for v in spec.vary:
            if spec.applies(v.key, c):
                sets += ["--set", f"{v.key}={row[v.key] if v.format else v.text(row[v.key])}"]
        code = main(["simulate", spec.scenario, "--controller", c, "--json", "--no-write", *sets])
        out = json.loads(capsys.readouterr().out)
        assert code == (0 if row["status"] == "ok" else 2)
        assert out["status"] == row["status"]
        for name in RUN_METRICS:
            want = math.nan if out[name] is None else out[name]
            assert row[name] == want or (math.isnan(row[name]) and math.isnan(want)), (seed, row, name)
        for i, seg in enumerate(out["segments"]):
            assert row[f"seg{i}.kind"] == seg["kind"]
            for name in SEGMENT_METRICS:
                want = math.nan if seg[name] is None else seg[name]
                got = row[f"seg{i}.{name}"]
                assert got == want or (math.isnan(got) and math.isnan(want)), (seed, row, i, name)
        assert len(out["segments"]) == (2 if row["status"] == "ok" else 1)
        # The row's outcome is the CLI's, which classifies the run's own trace (numpy).
        assert (row["outcome"], row["outcome_cause"]) == (out["outcome"], out["outcome_cause"]), \
            (seed, row)


def test_worker_count_does_not_change_rows(local, spec_file, tmp_path):
    res = run_sweep(load_spec(spec_file), tmp_path, workers=1, progress=None)
    assert same_rows(res.table, local.table)


def test_same_command_again_is_complete_and_another_spec_is_refused(local, spec_file):
    again = run_sweep(load_spec(spec_file), local.path.parent, progress=None)
    assert again.ran == 0 and same_rows(again.table, local.table)
    other = parse_spec({**_spec_dict(spec_file), "seed": 1})
    with pytest.raises(StoreError, match=r"holds another sweep .*allowed: another --out, or --force"):
        run_sweep(other, local.path.parent, progress=None)


def _spec_dict(path):
    import tomllib

    return tomllib.loads(Path(path).read_text())


def _long_sweep(tmp_path, samples: int) -> tuple[Path, Path, list[str]]:
    """A PID-only spec of ``samples`` plants, its --out folder, and the one-worker command."""
    spec = tmp_path / "long.toml"
    spec.write_text(SPEC.format(method="random").replace("samples = 40", f"samples = {samples}")
                    .replace('controllers = ["pid", "adaptive-dsc"]', 'controllers = ["pid"]'))
    out = tmp_path / "out"
    return spec, out, [sys.executable, "-m", "ehvs_analysis", "sweep", str(spec), "--out",
                       str(out), "--workers", "1"]


@pytest.fixture(scope="module")
def long_alone(tmp_path_factory, shared_sweep):
    """The rows of the 600-plant `_long_sweep`, run alone and whole (on one worker), once
    for the suite (tests/test_faults.py's reference is the same spec)."""
    spec, _, _ = _long_sweep(tmp_path_factory.mktemp("long"), 600)
    return shared_sweep(spec.read_text())


@pytest.mark.slow
def test_sigterm_then_the_same_command_gives_the_uninterrupted_rows(tmp_path, long_alone,
                                                                    capsys):
    _, out, cmd = _long_sweep(tmp_path, 600)
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while len(list((out / "blocks").glob("block-*.parquet"))) < 3:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=EVENT_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = log.read_text()
    assert proc.returncode == 143, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("ehvs: sweep stopped by SIGTERM: ") and "the same command continues" in last
    assert "Traceback" not in err
    blocks = sorted((out / "blocks").iterdir())
    assert not (out / "results.parquet").exists()
    assert all(p.name.startswith("block-") for p in blocks)  # no temporary left
    for p in blocks:
        pq.read_table(p)  # every block under a final name is whole
    assert len(blocks) < 75
    # The same command again, by its entry point in this process (the signalled one was the
    # real process): it continues and gives the rows of the sweep that ran alone.
    code = main(cmd[3:])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "ehvs sweep: " in err  # progress lines (not a terminal)
    resumed = pq.read_table(out / "results.parquet")
    assert resumed.num_rows == 600
    assert same_rows(resumed, long_alone)


@pytest.mark.slow
def test_a_second_sweep_into_the_same_folder_is_refused_while_one_runs(tmp_path, long_alone,
                                                                     capsys):
    """Two processes on one --out: the second (the same command by its entry point, in this
    process) is refused in one line (exit 2) and touches nothing; the first finishes with
    exactly the rows of a sweep that ran alone. The first is stopped (SIGSTOP) while the
    second tries, so it is still running however fast the machine, and continued (SIGCONT)
    after."""
    _, out, cmd = _long_sweep(tmp_path, 600)
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while not list((out / "blocks").glob("block-*.parquet")):
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        first.send_signal(signal.SIGSTOP)
        try:
            capsys.readouterr()
            second = main(cmd[3:])
            second_err = capsys.readouterr().err
        finally:
            first.send_signal(signal.SIGCONT)
        _, err = first.communicate(timeout=EVENT_TIMEOUT_S)
    finally:
        if first.poll() is None:
            first.kill()
        first.communicate()  # reaped, its pipe closed
    assert second == 2, second_err
    assert second_err.strip().splitlines() == [
        f"ehvs: error: {out} is in use by another ehvs sweep; allowed: wait for it to "
        "finish, or another --out"]
    assert first.returncode == 0, err.decode()[-2000:]
    assert same_rows(pq.read_table(out / "results.parquet"), long_alone)


@pytest.mark.slow
def test_worst_runs_are_written_and_replayable(local, spec_file, capsys):
    out = local.path.parent  # complete: nothing runs again, the worst are re-simulated
    assert main(["sweep", str(spec_file), "--out", str(out), "--worst", "2"]) == 0
    printed = capsys.readouterr().out
    assert "is complete: 80 rows" in printed
    files = sorted((out / "worst").rglob("*.mcap"))
    assert {p.parent.name for p in files} == {"pid", "adaptive-dsc"}
    assert len(files) == 4 and str(files[0]) in printed
    rows = {(r["sample"], r["controller"]): r for r in local.table.to_pylist()}
    for p in files:
        run = load_run(p)
        row = rows[(int(p.stem.split("-")[1]), p.parent.name)]
        assert run.status == row["status"] == "failed"  # 1 in 4 diverge: they rank first


@pytest.mark.parametrize(("edit", "match"), [
    ({"scenario": "nope"}, "scenario = 'nope'; allowed: constant"),
    ({"controllers": ["pid", "lqr"]}, "controllers = .*allowed: a list of distinct names"),
    ({"method": "halton"}, "method = 'halton'; allowed: random, sobol, lhs, grid, saltelli"),
    ({"samples": 0}, "samples = 0; allowed: an integer > 0"),
    ({"colour": 1}, "unknown key 'colour'; allowed: scenario"),
    ({"set": {"plant.inertia": 1.0}}, 'plant has no field .inertia.; allowed: inertia_kg_m2'),
    ({"set": {"plant.bulk_modulus_pa": -1.0}}, "plant.bulk_modulus_pa = -1.0 is out of range"),
    ({"set": {"plant.inertia_kg_m2": 3e-3}}, "is both in \\[set\\] and \\[vary\\]"),
    ({"vary": {"plant.bulk_modulus_pa": {"dist": "beta"}}}, "dist = 'beta'; allowed: uniform"),
    ({"vary": {"plant.bulk_modulus_pa": {"dist": "uniform", "low": 1.0}}}, "needs 'high'"),
    ({"vary": {"plant.bulk_modulus_pa": {"dist": "uniform", "low": 1e8, "high": 2e12}}},
     r'\[vary."plant.bulk_modulus_pa"\] at 2000000000000.0 with pid: .*out of range'),
    ({"vary": {"plant.bulk_modulus_pa": {"dist": "normal", "mean": 1e8, "sd": 1.0}}},
     "unknown key 'sd' for dist = 'normal'; allowed: dist, mean, std, low, high"),
    ({"vary": {"dsc.k1_rad_s2": {"dist": "uniform", "low": 1.0, "high": 2.0}}},
     '"dsc.k1_rad_s2" reaches none of pid'),
    ({"vary": {"scenario.torque_steps": {"dist": "uniform", "low": 1.0, "high": 2.0}}},
     'scenario.torque_steps is not a number; allowed: dist = "choice"'),
    ({"method": "grid"}, 'method = "grid" needs levels'),
])
def test_bad_spec_is_one_line_naming_the_key(edit, match):
    base = {"scenario": "torque-step", "controllers": ["pid"], "samples": 4, "seed": 1,
            "method": "random",
            "vary": {"plant.inertia_kg_m2": {"dist": "uniform", "low": 3e-3, "high": 4e-3}}}
    data = {**base, **edit}
    with pytest.raises(SpecError, match=match) as info:
        parse_spec(data)
    assert "\n" not in str(info.value)


def test_bad_spec_from_the_cli_exits_2_before_anything_is_written(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('scenario = "torque-step"\ncontrollers = ["pid"]\nsamples = 3\nseed = 1\n'
                    'method = "random"\n[vary."plant.bulk_modulus_pa"]\ndist = "uniform"\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs 'low'" in err
    assert not (tmp_path / "o").exists()
    spec.write_text("scenario = [")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "not a TOML file" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text(SPEC.format(method="random"))
    assert main(["sweep", str(good), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "--workers 0; allowed: an integer >= 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_sampling_methods_and_distributions(spec_file):
    base = _spec_dict(spec_file)
    for method in ("random", "sobol", "lhs"):
        spec = parse_spec({**base, "method": method})
        v = draw(spec)
        b = v["plant.bulk_modulus_pa"]
        assert np.all((b >= 2.45e8) & (b <= 4.55e8)) and b.std() > 4e7
        assert set(np.unique(v["plant.valve_time_constant_s"])) <= {1e-3, 7e-4, 1.5e-3, 2e-5}
        s = v["scenario.seed"]
        assert s.dtype == np.int64 and s.min() >= 0 and s.max() <= 1000
        assert np.any(v["plant.inertia_kg_m2"] < 0)  # untruncated: some are not plants
    # Row i of "random" depends on the seed and i only, not on how many samples.
    a = draw(parse_spec({**base, "method": "random"}))
    b = draw(parse_spec({**base, "method": "random", "samples": 80}))
    for k in a:
        assert np.array_equal(a[k], b[k][:40])
    grid = parse_spec({"scenario": "constant", "controllers": ["pid"], "samples": 6, "seed": 0,
                       "method": "grid", "vary": {
                           "plant.inertia_kg_m2": {"dist": "uniform", "low": 3e-3, "high": 4e-3,
                                                   "levels": 3},
                           "pid.kp": {"dist": "choice", "values": [0.1, 0.2]}}})
    g = draw(grid)
    assert g["plant.inertia_kg_m2"].tolist() == [3e-3, 3e-3, 3.5e-3, 3.5e-3, 4e-3, 4e-3]
    assert g["pid.kp"].tolist() == [0.1, 0.2] * 3
    trunc = parse_spec({**base, "vary": {"plant.inertia_kg_m2": {
        "dist": "normal", "mean": 3.4e-3, "std": 0.34e-3, "low": 2.72e-3, "high": 4.08e-3}}})
    j = draw(trunc)["plant.inertia_kg_m2"]
    assert j.min() >= 2.72e-3 and j.max() <= 4.08e-3 and abs(np.median(j) - 3.4e-3) < 1e-4


@pytest.mark.slow
def test_dask_cluster_gives_identical_rows(local, spec_file, dask_cluster, tmp_path):
    res = run_sweep(load_spec(spec_file), tmp_path, scheduler=dask_cluster, progress=None)
    assert "dask" in res.where
    assert same_rows(res.table, local.table)


def test_blocks_per_task_gives_a_dask_task_half_a_second_and_every_worker_tasks():
    from ehvs_analysis.sweep.runner import TASK_PLANT_STEPS, blocks_per_task

    # 10,000 two-second runs at 10 kHz in blocks of 64 samples x 2 controllers: 79 blocks
    # of 2.56e6 plant steps, 4 a task (10.2e6 >= TASK_PLANT_STEPS); in blocks of 256, one.
    assert TASK_PLANT_STEPS == 10_000_000
    assert blocks_per_task(128, 20_000, 79, 2) == 4
    assert blocks_per_task(512, 20_000, 20, 2) == 1
    # short runs want many blocks a task, but every worker keeps 4 tasks or more
    assert blocks_per_task(2, 12_000, 32, 2) == 4 and blocks_per_task(2, 12_000, 5, 2) == 1
    assert blocks_per_task(2, 12_000, 400, 2) == 50  # 417 wanted, 50 leave 8 tasks
    assert blocks_per_task(10**6, 10**6, 0, 0) == 1  # never fewer than one


@pytest.mark.slow
def test_dask_tasks_of_several_blocks_give_identical_rows(dask_cluster, tmp_path):
    """Blocks of 1 sample (2 short runs): a dask task runs 4 consecutive blocks, each still
    written, checksummed and committed on its own; the rows are the local pool's."""
    spec = tmp_path / "small.toml"
    spec.write_text(SPEC.format(method="random").replace("samples = 40", "samples = 32")
                    .replace("block_size = 8", "block_size = 1"))
    commits = []
    res = run_sweep(load_spec(spec), tmp_path / "dask", scheduler=dask_cluster, progress=None,
                    on_commit=lambda done, total: commits.append(done))
    assert res.where.endswith(", 4 blocks a task") and res.runs == 64
    assert commits == list(range(0, 65, 2))  # one commit a block, 2 rows each
    ref = run_sweep(load_spec(spec), tmp_path / "local", workers=2, progress=None)
    assert "blocks a task" not in ref.where
    assert same_rows(res.table, ref.table)

# --- Executors of sweeps: the local pool and a real dask cluster on 127.0.0.1 give the same results. ---

_BLAS_THREADS = """
import json
from threadpoolctl import threadpool_info
from ehvs_analysis.sweep.executors import open_executor

def blas_threads(_):
    import scipy.linalg  # scipy's own OpenBLAS, loaded after the worker started
    return sorted(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

if __name__ == "__main__":
    with open_executor(2) as ex:
        print(json.dumps([blas_threads(0), *ex.map(blas_threads, [0, 1])]))
"""


def test_local_pool_workers_run_blas_on_one_thread(tmp_path):
    """A pool has a process per core: BLAS threads inside each would oversubscribe the cores.
    Run where no variable limits them (the suite's own processes are limited)."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    (tmp_path / "blas.py").write_text(_BLAS_THREADS)
    out = subprocess.run([sys.executable, "blas.py"], cwd=tmp_path, env=env, check=True,
                         capture_output=True, text=True, timeout=120).stdout
    parent, *workers = json.loads(out)
    if os.cpu_count() > 1:
        assert max(parent) > 1  # unlimited here, so the check below can fail
    assert workers == [[1, 1], [1, 1]]


def _fresh_allocation_faults(_: object = None, rounds: int = 40, mb: int = 2) -> int:
    """Minor page faults of this process over ``rounds`` arrays of ``mb`` MB, each written
    whole and freed: about ``mb * 256`` a round where every one is a fresh mmap, about none
    where the heap is reused."""
    import resource

    import numpy as np

    np.ones(mb << 17)  # the first one may fault anyway
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        np.ones(mb << 17)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


_MALLOC = """
import json
from test_sweep import _fresh_allocation_faults
from ehvs_analysis.sweep.executors import steady_malloc

before = _fresh_allocation_faults()
done = steady_malloc()
print(json.dumps([before, done, steady_malloc(), _fresh_allocation_faults()]))
"""


def test_steady_malloc_reuses_the_heap_under_a_nannys_trim_threshold(tmp_path):
    """Under dask's nanny environment (MALLOC_TRIM_THRESHOLD_=65536) every large array is a
    fresh mmap that faults its pages in; after `steady_malloc` the heap is reused. Faults
    counted by the kernel (getrusage) in a process of its own."""
    import os

    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent),
                                          os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", _MALLOC], cwd=tmp_path, env=env, check=True,
                         capture_output=True, text=True, timeout=120).stdout
    before, done, again, after = json.loads(out)
    assert done is True and again is True  # the second call answers the first's result
    assert before >= 0.9 * 40 * 2 * 256  # every round faulted its 2 MB in (so this can fail)
    assert after <= 0.05 * before


def test_local_pool_maps_in_order_and_as_completed():
    items = list(range(40))
    with open_executor(workers=2) as ex:
        assert ex.workers == 2 and "local" in ex.description
        assert list(ex.map(math.factorial, items)) == [math.factorial(i) for i in items]
        assert sorted(ex.map(math.factorial, items, ordered=False)) == sorted(
            math.factorial(i) for i in items)


def test_an_error_in_a_worker_reaches_the_caller():
    with open_executor(workers=1) as ex, pytest.raises(ValueError, match="math domain"):
        list(ex.map(math.sqrt, [4.0, -1.0]))


@pytest.mark.parametrize(("kw", "match"), [
    ({"workers": 0}, "--workers 0; allowed: an integer >= 1"),
    ({"workers": 1.5}, "allowed: an integer"),
    ({"scheduler": "127.0.0.1:8786"}, "allowed: tcp://HOST:PORT"),
])
def test_bad_arguments_are_one_line_before_anything_starts(kw, match):
    with pytest.raises(ExecutorError, match=match):
        open_executor(**kw)


def test_unreachable_scheduler_is_one_line(monkeypatch):
    from ehvs_analysis.sweep import executors

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(ExecutorError, match="no dask scheduler answered"), \
            open_executor(scheduler="tcp://127.0.0.1:9"):
        pass


def _warm_marks(_: object) -> tuple[int, list[str]]:
    """In a worker: its pid and what `executors.warmed` has run in it."""
    import os

    from ehvs_analysis.sweep import executors

    return os.getpid(), sorted(executors._WARMED)


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_warm_has_run_in_every_local_worker_before_the_items(start, monkeypatch):
    """A forked worker inherits what `warm` ran in the parent, a spawned one runs it as it
    starts: either way each worker's first item finds it done (a key no other test warms)."""
    import os

    from ehvs_analysis.sweep import executors

    n = 7 if start == "fork" else 8
    key = f"math.factorial({n},)"
    monkeypatch.setattr(executors, "_start_method", lambda: start)
    with open_executor(workers=2) as ex:
        assert ex.start_method == start
        ex.warm(executors.warmed, math.factorial, n)
        marks = list(ex.map(_warm_marks, range(8)))
    assert all(key in warm for _, warm in marks)
    assert os.getpid() not in {pid for pid, _ in marks}
    assert (key in executors._WARMED) == (start == "fork")  # spawn: only in the workers


@pytest.mark.slow
def test_warm_has_run_in_every_dask_worker(dask_cluster):
    """One warm task for each worker of the cluster, on it: every worker has the mark before
    any item is sent (read from each worker by the client, not through an item)."""
    from distributed import Client

    from ehvs_analysis.sweep.executors import warmed

    with open_executor(scheduler=dask_cluster) as ex:
        ex.warm(warmed, math.factorial, 9)
    with Client(dask_cluster, set_as_default=False) as client:
        def marks() -> list[str]:
            from ehvs_analysis.sweep import executors

            return sorted(executors._WARMED)

        def trim() -> str | None:
            import os

            return os.environ.get("MALLOC_TRIM_THRESHOLD_")

        per_worker = client.run(marks)
        environ = client.run(trim)
        faults = client.run(_fresh_allocation_faults)
    assert len(per_worker) == 2
    assert all("math.factorial(9,)" in m for m in per_worker.values())
    # The nanny's environment is there, and the warm undid its effect (`steady_malloc`):
    # 40 arrays of 2 MB, about 20,000 faults each under the nanny's threshold.
    assert set(environ.values()) == {"65536"}
    assert all(f <= 1000 for f in faults.values()), faults


@pytest.mark.slow
def test_dask_cluster_gives_the_local_results(dask_cluster):
    items = list(range(30))
    with open_executor(scheduler=dask_cluster) as ex:
        assert ex.workers == 2 and "dask" in ex.description
        assert list(ex.map(math.factorial, items)) == [math.factorial(i) for i in items]


def _worker_settings(_: object = None) -> tuple[bool, str, str, int]:
    import dask

    return (dask.config.get("distributed.worker.profile.enabled"),
            dask.config.get("distributed.admin.tick.interval"),
            dask.config.get("distributed.admin.system-monitor.interval"), os.getpid())


@pytest.mark.slow
def test_local_cluster_runs_with_its_configuration_and_leaves_nothing(local, spec_file,
                                                                      tmp_path):
    """`local_cluster`: its workers run `LOCAL_CLUSTER_CONFIG` (not dask's defaults: profiler
    on, 20 ms ticks, 500 ms monitor), a sweep on it gives the local pool's rows to the bit,
    and leaving it stops its worker processes and frees its port."""
    import psutil

    from ehvs_analysis.sweep.executors import LOCAL_CLUSTER_CONFIG, local_cluster

    with pytest.raises(ExecutorError, match="allowed: an integer >= 1"):
        with local_cluster(0):
            pass
    with local_cluster(2) as address:
        assert address.startswith("tcp://127.0.0.1:")
        with open_executor(scheduler=address) as ex:
            assert ex.workers == 2
            got = list(ex.map(_worker_settings, range(2)))
        res = run_sweep(load_spec(spec_file), tmp_path, scheduler=address, progress=None)
    want = tuple(LOCAL_CLUSTER_CONFIG[k] for k in (
        "distributed.worker.profile.enabled", "distributed.admin.tick.interval",
        "distributed.admin.system-monitor.interval"))
    assert want == (False, "1s", "2s")
    assert {g[:3] for g in got} == {want}
    assert same_rows(res.table, local.table)
    for pid in {g[3] for g in got}:  # stopped by the nannies as the cluster closed
        with contextlib.suppress(psutil.NoSuchProcess):
            psutil.Process(pid).wait(timeout=30)
        assert not psutil.pid_exists(pid)
    host, port = address.removeprefix("tcp://").split(":")
    with pytest.raises(OSError):
        socket.create_connection((host, int(port)), timeout=5).close()
