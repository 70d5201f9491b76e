"""Ending ehvs by a signal: nothing half-written is kept, no process or port is left.

These run the real command line in a child process and signal it: SIGTERM and SIGHUP
(what ``kill``, ``timeout``, a CI job limit and a closed terminal send; SIGINT is
ignored by a process started with ``&`` from a script, so the tests use these), and
two processes writing one path at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from ehvs_analysis import SCENARIOS, load_run, simulate, write_run

ROOT = Path(__file__).resolve().parents[1]


def default_dispositions() -> None:
    """In a child before it runs: SIGINT, SIGTERM and SIGHUP back to their defaults. ehvs
    keeps a signal it inherited as ignored ignored (right under ``nohup``, which ignores
    SIGHUP), so a test that signals its child must not hand it the suite's own."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


@contextlib.contextmanager
def signal_default(sig: int):
    """``sig`` at its default disposition in this process for the block (the suite may run
    under ``nohup``), restored after."""
    old = signal.signal(sig, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(sig, old)


def ehvs(*args: str, cwd: Path) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "ehvs_analysis", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_dispositions)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def leftovers(folder: Path) -> list[str]:
    """Temporaries and partial files anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.name.startswith(".") or p.name.endswith((".partial", ".tmp")))


@pytest.fixture(scope="module")
def short_run_file(tmp_path_factory) -> Path:
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.05,
                             torque_steps=((0.0, -0.7), (0.025, -1.4)))
    d = tmp_path_factory.mktemp("signals")
    return write_run(simulate(sc, "pid"), d / "torque-step" / "pid.mcap")


def _sigterm_when(proc: subprocess.Popen, ready, never: str, *, poll_s: float) -> str:
    """Poll ``ready()`` (at most 120 s), then SIGTERM ``proc``; return its stderr. The
    process is killed if it is still there at the end, whatever happened."""
    deadline = time.monotonic() + 120
    try:
        while not ready():
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, never
            time.sleep(poll_s)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return err


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_to_replay_serve_leaves_no_process_and_no_port(short_run_file, tmp_path,
                                                                 sig, status):
    port, web_port = free_port(), free_port()
    proc = ehvs("replay", str(short_run_file), "--serve", "--port", str(port),
                "--web-port", str(web_port), cwd=tmp_path)
    children: list[psutil.Process] = []
    try:
        line = proc.stdout.readline()  # printed once the server listens and has the runs
        while line and "serving until" not in line:
            line = proc.stdout.readline()
        assert "serving until" in line, proc.communicate()[1]
        assert listening(port) and listening(web_port)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children, "the server is a child process of ehvs"
        # The server is in a session of its own: the signal reaches ehvs only.
        assert all(os.getsid(c.pid) != os.getsid(proc.pid) for c in children)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        if proc.returncode != status:  # failed: stop the server it left, whatever happened
            for c in children:
                with contextlib.suppress(psutil.Error):
                    c.kill()
    err = err.strip()
    assert proc.returncode == status, err
    assert len(err.splitlines()) == 1 and signal.Signals(sig).name in err, err
    _gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, f"left running: {alive}"
    assert not listening(port) and not listening(web_port)


@pytest.mark.slow
def test_killing_a_long_simulate_while_it_writes_leaves_no_file(tmp_path):
    out = tmp_path / "runs"
    proc = ehvs("simulate", "torque-step", "--controller", "pid", "--set",
                "scenario.duration_s=30", "--out", str(out), "--json",
                cwd=tmp_path)
    folder = out / "torque-step"
    # Wait for the writer's temporary to appear, then stop ehvs in the middle of writing.
    err = _sigterm_when(
        proc, lambda: folder.is_dir() and any(p.name.endswith(".partial") for p in folder.iterdir()),
        "the run file was never being written", poll_s=0.002)
    err = err.strip()
    assert proc.returncode == 143, err
    assert err.splitlines()[-1].startswith("ehvs: interrupted by SIGTERM"), err
    assert len([ln for ln in err.splitlines() if ln.startswith("ehvs:")]) == 1, err
    assert list(folder.iterdir()) == [], "a partial run file or temporary was left"


_WRITER = textwrap.dedent("""
    import dataclasses, sys
    from ehvs_analysis import SCENARIOS, simulate, write_run
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.5, torque_steps=((0.0, -0.7), (0.25, -1.4)))
    run = simulate(sc, sys.argv[1])
    print("ready", flush=True)
    sys.stdin.readline()  # both start writing together
    for _ in range(int(sys.argv[3])):
        write_run(run, sys.argv[2])
""")


@pytest.mark.slow
def test_two_processes_writing_one_run_path_leave_one_whole_run(tmp_path):
    target = tmp_path / "torque-step" / "same.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, ctrl, str(target), "6"], env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for ctrl in ("pid", "dsc")]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    for p in procs:
        p.communicate(timeout=120)
    assert [p.returncode for p in procs] == [0, 0]
    run = load_run(target)  # whole: it reads back, footer and summary included
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.5, torque_steps=((0.0, -0.7), (0.25, -1.4)))
    expected = {c: simulate(sc, c).data_hash() for c in ("pid", "dsc")}
    assert run.data_hash() == expected[run.controller.name]
    assert leftovers(tmp_path) == []


_JSON_WRITER = textwrap.dedent("""
    import sys
    from ehvs_analysis.report.pipeline import _write_json
    obj = {"writer": sys.argv[1], "values": list(range(5000))}
    for _ in range(20):
        _write_json(__import__("pathlib").Path(sys.argv[2]), obj)
""")


@pytest.mark.slow
def test_two_report_stages_writing_one_data_file_leave_one_whole_file(tmp_path):
    import json

    target = tmp_path / "data" / "metrics.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", _JSON_WRITER, w, str(target)], env=env,
                              stderr=subprocess.PIPE, text=True) for w in ("a", "b")]
    errs = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    data = json.loads(target.read_text())
    assert data["writer"] in {"a", "b"} and len(data["values"]) == 5000
    assert leftovers(tmp_path) == []


@pytest.mark.slow
def test_a_signal_to_a_report_stage_leaves_whole_files_only(tmp_path):
    """SIGTERM to ``python -m ehvs_analysis.report simulate`` once its first runs are written:
    exit 143, one line, every run file under its name whole, no temporary."""
    runs = tmp_path / "runs"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "ehvs_analysis.report", "simulate", "--runs",
                             str(runs)], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err = _sigterm_when(proc, lambda: len(list(runs.rglob("*.mcap"))) >= 2,
                        "no run file was written", poll_s=0.01)
    assert proc.returncode == 143, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("python -m ehvs_analysis.report: interrupted by SIGTERM"), err
    assert leftovers(tmp_path) == []
    for f in runs.rglob("*.mcap"):
        load_run(f)  # whole: reads back


def test_a_signal_during_a_deferred_block_takes_effect_when_it_ends(tmp_path):
    from ehvs_analysis import interrupt
    from ehvs_analysis.io.atomic import atomic_output

    reached = []
    with interrupt.handling(), pytest.raises(interrupt.Interrupted) as info:
        with interrupt.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            reached.append("inside")  # the block is not cut short
        reached.append("after")
    assert reached == ["inside"] and info.value.exit_status == 143
    assert isinstance(info.value, KeyboardInterrupt)
    # and a writer interrupted at any point leaves nothing behind (SIGHUP at its default
    # first: under nohup it is ignored, and `handling` keeps an ignored signal ignored)
    with signal_default(signal.SIGHUP), interrupt.handling(), pytest.raises(
            interrupt.Interrupted):
        with atomic_output(tmp_path / "x.bin") as f:
            f.write(b"half")
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.05)
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored
