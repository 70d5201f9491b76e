"""The defects a newcomer hit, each tried the way it was found: one line and exit 2 (or it
works), before any work, and nothing left behind."""

import json
import math
import re
import socket

import numpy as np
import pyarrow.parquet as pq
import pytest

from ehvs_analysis.cli import MOSTLY_NOT_OK_STATUS, main
from ehvs_analysis.sweep import executors
from ehvs_analysis.sweep.worst import MAX_WORST

pytestmark = pytest.mark.xdist_group("defects")  # one worker: the small sweep once

SMALL = """
scenario = "torque-step"
controllers = ["pid", "adaptive-dsc"]
samples = 6
seed = 5
method = "random"
block_size = 2

[set]
"scenario.duration_s" = 1.2

[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 2.45e8
high = 4.55e8

[vary."pid.kp"]
dist = "uniform"
low = 0.12
high = 0.22
"""


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if anything starts workers or connects anywhere."""
    def refuse(*a, **k):
        raise AssertionError("work started before the bad input was refused")

    monkeypatch.setattr(executors, "_LocalPool", refuse)
    monkeypatch.setattr(executors, "_DaskCluster", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


# --- 1, 2, 5: tune's paths and checkpoint, refused before any evaluation ---------------------

def test_tune_out_an_existing_folder_is_refused_before_any_evaluation(tmp_path, capsys, no_work):
    out = tmp_path / "adir"
    out.mkdir()
    assert main(["tune", "pid", "--out", str(out), "--generations", "1",
                 "--population", "4"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"ehvs: error: --out {out} is a folder; allowed: a file path (a new file, or " \
                   "one this command wrote)"
    assert [p.name for p in tmp_path.iterdir()] == ["adir"] and not any(out.iterdir())


def test_tune_out_under_a_file_is_refused_before_any_evaluation(tmp_path, capsys, no_work):
    afile = tmp_path / "AFILE"
    afile.write_text("x")
    assert main(["tune", "pid", "--out", str(afile / "x.json")]) == 2
    assert f"{afile} is a file, not a folder" in one_line(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["AFILE"]


@pytest.mark.parametrize("content, needle", [
    ('{"header": {"code": "another"}, "generatio', "is truncated"),
    ('{"header": {"code": "another"}, "generations": []}', "written for other settings"),
    ("", "is truncated"),
])
def test_a_bad_checkpoint_is_one_line_and_no_bar(tmp_path, capsys, no_work, content, needle):
    ck = tmp_path / "ck.json"
    ck.write_text(content)
    assert main(["tune", "pid", "--out", str(tmp_path / "f.json"), "--checkpoint", str(ck)]) == 2
    line = one_line(capsys.readouterr().err)
    assert needle in line and "allowed:" in line and "--fresh" in line
    assert ck.read_text() == content and sorted(p.name for p in tmp_path.iterdir()) == ["ck.json"]


def test_a_checkpoint_that_is_a_folder_is_one_line(tmp_path, capsys, no_work):
    (tmp_path / "ck").mkdir()
    assert main(["tune", "pid", "--out", str(tmp_path / "f.json"), "--checkpoint",
                 str(tmp_path / "ck")]) == 2
    assert "--checkpoint" in one_line(capsys.readouterr().err)


def test_tune_in_a_log_writes_lines_not_carriage_returns(tmp_path, capfd):
    out = tmp_path / "front.json"
    assert main(["tune", "pid", "--out", str(out), "--generations", "1", "--population", "4",
                 "--workers", "1"]) == 0
    err = capfd.readouterr().err
    assert "\r" not in err
    lines = err.strip().splitlines()
    assert lines[0] == "ehvs tune pid: 4 of 4 evals to do on local process pool, 1 worker"
    assert lines[-1].startswith("ehvs tune pid: 4/4 evals (100 %)")
    assert json.loads(out.read_text())["families"]["pid"]["front"]


# --- 3, 4: a sweep that never started leaves nothing; an impossible port at once --------------

@pytest.fixture
def small_spec(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.mark.parametrize("port", ["99999", "0", "65536"])
def test_an_impossible_port_is_refused_at_once(small_spec, tmp_path, capsys, no_work, port):
    out = tmp_path / "out"
    assert main(["sweep", str(small_spec), "--out", str(out), "--scheduler",
                 f"tcp://127.0.0.1:{port}"]) == 2
    assert "PORT of 1 to 65535" in one_line(capsys.readouterr().err)
    assert not out.exists()


def _closed_port() -> int:
    """A loopback port where nothing listens (bound, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("existed", [False, True])
def test_a_sweep_that_never_started_leaves_out_as_found(small_spec, tmp_path, capsys, existed):
    out = tmp_path / "out"
    if existed:
        out.mkdir()
    port = _closed_port()
    assert main(["sweep", str(small_spec), "--out", str(out), "--scheduler",
                 f"tcp://127.0.0.1:{port}"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"ehvs: error: --scheduler tcp://127.0.0.1:{port}: no dask scheduler "
                           "answered (Connection refused, at once)")
    assert (list(out.iterdir()) == []) if existed else not out.exists()
    # Nothing ran, so another spec is welcome in that folder (it was refused before).
    other = small_spec.with_name("other.toml")
    other.write_text(SMALL.replace("seed = 5", "seed = 6").replace("samples = 6", "samples = 2"))
    assert main(["sweep", str(other), "--out", str(out), "--workers", "1"]) == 0


def test_a_scheduler_without_workers_leaves_out_empty(small_spec, tmp_path, capsys):
    from distributed import LocalCluster

    out = tmp_path / "out"
    with LocalCluster(n_workers=0, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:
        assert main(["sweep", str(small_spec), "--out", str(out), "--scheduler",
                     cluster.scheduler_address]) == 2
    assert "the scheduler has no workers" in one_line(capsys.readouterr().err)
    assert not out.exists()


# --- 6, 9: --worst replaces worst/ whole and is capped; unapplied values are null ------------

@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    spec = folder / "small.toml"
    spec.write_text(SMALL)
    out = folder / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    return spec, out


def test_values_that_do_not_apply_to_a_row_are_null(small_sweep):
    _, out = small_sweep
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 12
    for r in rows:
        assert r["plant.bulk_modulus_pa"] is not None and 2.45e8 <= r["plant.bulk_modulus_pa"]
        if r["controller"] == "pid":
            assert 0.12 <= r["pid.kp"] <= 0.22
        else:
            assert r["pid.kp"] is None, r  # adaptive-dsc has no pid section


def test_worst_one_after_worst_three_leaves_one_run_per_controller(small_sweep, capsys):
    spec, out = small_sweep
    assert main(["sweep", str(spec), "--out", str(out), "--worst", "3"]) == 0
    assert {c: len(list((out / "worst" / c).glob("*.mcap"))) for c in ("pid", "adaptive-dsc")} \
        == {"pid": 3, "adaptive-dsc": 3}
    capsys.readouterr()
    assert main(["sweep", str(spec), "--out", str(out), "--worst", "1"]) == 0
    printed = [line.removeprefix("wrote ") for line in capsys.readouterr().out.splitlines()
               if line.startswith("wrote ")]
    files = sorted(str(p) for p in (out / "worst").rglob("*"))
    assert files == sorted({*printed, str(out / "worst" / "pid"),
                            str(out / "worst" / "adaptive-dsc")})
    assert len(printed) == 2
    assert not [p for p in out.iterdir() if p.name.startswith(".worst")]  # no temporary


def test_worst_beyond_the_cap_is_one_line_before_the_sweep(small_spec, tmp_path, capsys, no_work):
    out = tmp_path / "out"
    assert main(["sweep", str(small_spec), "--out", str(out), "--worst", "100000000"]) == 2
    assert one_line(capsys.readouterr().err) == (
        f"ehvs: error: --worst 100000000; allowed: an integer from 0 to {MAX_WORST} (runs per "
        "controller, each re-simulated and written)")
    assert not out.exists()


# --- 8: a sweep of mostly invalid rows says so and exits 3 -----------------------------------

def test_a_mostly_invalid_sweep_says_so_with_counts_and_exits_3(tmp_path, capsys):
    spec = tmp_path / "dt.toml"
    spec.write_text("""
scenario = "constant"
controllers = ["pid", "dsc"]
samples = 8
seed = 1
method = "random"
block_size = 4
[set]
"scenario.duration_s" = 0.05
[vary."sim.sample_time_s"]
dist = "uniform"
low = 1e-5
high = 1e-3
""")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) \
        == MOSTLY_NOT_OK_STATUS == 3
    t = pq.read_table(out / "results.parquet")
    status = t.column("status").to_pylist()
    n_bad = sum(s != "ok" for s in status)
    assert n_bad > 8  # what the warning is about: more than half of the 16 rows
    warning = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    assert len(warning) == 1
    m = re.match(r"ehvs: warning: (\d+) of 16 rows are not ok \((\d+) invalid: "
                 r"scenario\.duration_s = # s is not a whole number", warning[0])
    assert m and int(m[1]) == n_bad and int(m[2]) == status.count("invalid"), warning[0]


# --- 10: the NEES table is aligned; margins print the open-loop unstable poles ----------------

def test_nees_table_columns_line_up(tmp_path, capsys):
    assert main(["simulate", "torque-step", "--controller", "adaptive-dsc", "--set",
                 "scenario.omega_noise_std_rad_s=0.05", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    run = tmp_path / "torque-step" / "adaptive-dsc.mcap"
    assert main(["estimate", str(run), "--filter", "kf", "--no-write"]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, x in enumerate(lines) if x.startswith("estimator") and "NEES of" in x)
    rows = [x for x in lines[head + 2:] if x.startswith("kf ")]
    assert any("outside_step" in x for x in rows)
    col = lines[head].index("mean") + len("mean")  # right edge of the right-aligned means
    for x in rows:
        assert x[col - 1] != " " and x[col] == " ", (lines[head], x)


def test_margins_print_the_open_loop_unstable_poles_beside_negative_margins(capsys):
    assert main(["margins", "--controller", "dsc", "--json"]) == 0
    bp = json.loads(capsys.readouterr().out)["break_points"]
    assert main(["margins", "--controller", "dsc"]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = lines[1].split()
    assert head[-2:] == ["OL", "unst"]
    negative = 0
    for point, entry in bp.items():
        line = next(x for x in lines if x.startswith(f"dsc @ {point} "))
        cells = line.replace(" <- worst", "").split()
        assert int(cells[-1]) == entry["open_loop_unstable_poles"]
        gm, pm = entry["gain_margin_db"], entry["phase_margin_deg"]
        if (gm is not None and gm < 0) or (pm is not None and pm < 0):
            negative += 1
            assert entry["open_loop_unstable_poles"] > 0 and cells[-2] == "yes"
    assert negative >= 1  # the DSC's pressure-sensor cut: the case that puzzled


def test_a_loop_unstable_open_counts_its_poles():
    from ehvs_analysis.cli import _open_loop_unstable

    class Loop:
        A = np.diag([0.5, 1.0, 1.2, -1.5])  # on the circle (an integrator) does not count

    assert _open_loop_unstable(Loop) == 2
    assert math.isclose(abs(np.linalg.eigvals(Loop.A)).max(), 1.5)
