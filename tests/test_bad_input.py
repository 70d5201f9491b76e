"""Bad input, from the API and the CLI: a one-line error naming what is wrong and what
is allowed (a ValueError subclass from the API, exit status 2 from the CLI), no
traceback, no file left half-written or overwritten."""

import dataclasses
import os

import numpy as np
import pytest

import ehvs_analysis as e
from ehvs_analysis import (
    SCENARIOS,
    DscGains,
    EhvsError,
    Pid,
    PlantParams,
    RunConfig,
    SimSettings,
    load_run,
    simulate,
    write_run,
)
from ehvs_analysis.cli import main
from ehvs_analysis.errors import RunFileError
from ehvs_analysis.model import plant


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return write_run(simulate("torque-step", "pid"), d / "torque-step" / "pid.mcap")


def _one_line_exit_2(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert needle in err, err


@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda: e.Dsc(dsc="x"), "dsc.dsc is a str; allowed: a DscGains"),
        (lambda: e.Pid(pid=DscGains()), "allowed: a PidGains"),
        (lambda: e.Dsc(model="x"), "allowed: a PlantParams or None"),
        (lambda: simulate("constant", "pid", params="x"), "RunConfig.params is a str"),
        (lambda: simulate(config="x"), "allowed: a RunConfig"),
        (lambda: PlantParams(inertia_kg_m2=True), "is a bool"),
        (lambda: PlantParams(inertia_kg_m2="0.003"), "is a str"),
        (lambda: PlantParams(supply_pressure_pa=10**400), "supply_pressure_pa"),
        (lambda: plant.equilibrium(None, -0.7), "omega_rad_s = None"),
        (lambda: plant.equilibrium(40.0, -0.7, "x"), "allowed: a PlantParams"),
        (lambda: plant.equilibrium(1e308, -0.7), "|omega| <= 10000 rad/s"),
        (lambda: e.linearize("a", -0.7), "omega_rad_s = 'a' is a str"),
        (lambda: plant.plant_rhs(np.zeros(3), "x", 0.0), "u_v = 'x'"),
        (lambda: load_run(None), "not a file path"),
        (lambda: load_run("a\0b"), "not a file path"),
        (lambda: e.estimate_torque("x"), "allowed: a Run"),
        (lambda: e.compute_metrics("x"), "allowed: a Run"),
        (lambda: e.tune_pid(e.linearize(40.0, -0.7), min_gain_margin_db=float("nan")),
         "min_gain_margin_db"),
    ],
)
def test_api_type_and_value_errors_are_value_errors(call, needle):
    with pytest.raises(EhvsError) as info:
        call()
    assert isinstance(info.value, ValueError)
    assert needle in str(info.value) and "\n" not in str(info.value)


def _cfg(**scenario):
    return RunConfig(scenario=dataclasses.replace(SCENARIOS["constant"], **scenario),
                     controller=Pid(), params=PlantParams(), settings=SimSettings())


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda: _cfg(reference_steps=((0.0, 40.0), (1.00005, 60.0))), "not a sample time"),
        (lambda: _cfg(reference_steps=((0.0, 40.0), (2.0, 60.0))), "before the end"),
        (lambda: dataclasses.replace(_cfg(duration_s=0.5), settings=SimSettings(sample_time_s=1.0)),
         "not a whole number"),
        (lambda: dataclasses.replace(_cfg(duration_s=3600.0),
                                     settings=SimSettings(sample_time_s=1e-6)), "at most 1e+07"),
        (lambda: dataclasses.replace(_cfg(), settings=SimSettings(max_substep_s=1.5e-9)),
         "RK4 steps"),
        (lambda: _cfg(name=".."), "not starting with '.'"),
        (lambda: _cfg(reference_steps=((0.0, 1e9),)), "+-10000 rad/s"),
    ],
)
def test_run_configurations_that_cannot_run_as_meant_are_refused(make, needle):
    # Each of these was accepted once and then misreported a step, ran for days,
    # allocated tens of GB or failed at the writer.
    with pytest.raises(EhvsError) as info:
        make()
    assert needle in str(info.value)


def test_a_corrupt_run_file_is_a_run_file_error_everywhere(run_file, tmp_path, capsys):
    bad = tmp_path / "torque-step" / "pid.mcap"
    bad.parent.mkdir()
    data = bytearray(run_file.read_bytes())
    # The first metadata record (opcode 0x0C): its name's length prefix made huge, so
    # mcap's record parser runs off the record (EndOfFile, not a ValueError of its own).
    pos = 8
    while data[pos] != 0x0C:
        pos += 9 + int.from_bytes(data[pos + 1:pos + 9], "little")
    data[pos + 9:pos + 13] = (0xFFFFFF00).to_bytes(4, "little")
    bad.write_bytes(bytes(data))
    with pytest.raises(RunFileError, match="corrupt MCAP file"):
        load_run(bad)
    for argv in (["metrics", str(bad)], ["estimate", str(bad), "--no-write"],
                 ["replay", str(bad), "--save", str(tmp_path / "x.rrd")],
                 ["simulate", "--from-run", str(bad), "--no-write"]):
        _one_line_exit_2(capsys, argv, "corrupt")
    assert not (tmp_path / "x.rrd").exists()
    assert main(["runs", str(tmp_path)]) == 0  # listed as invalid, not a crash
    assert "invalid" in capsys.readouterr().out


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_or_device_is_refused_not_read_forever(tmp_path, capsys):
    fifo = tmp_path / "f.mcap"
    os.mkfifo(fifo)
    _one_line_exit_2(capsys, ["metrics", str(fifo)], "not a regular file")
    _one_line_exit_2(capsys, ["metrics", "/dev/zero"], "not a regular file")
    assert main(["runs", str(tmp_path)]) == 0
    assert "not a regular file" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "constant", "--controller", "pid", "--rerun-save", ""], "path is empty"),
        (["simulate", "constant", "--controller", "pid", "--out", ""], "--out is empty"),
        (["runs", ""], "run folder is empty"),
        (["simulate", "constant", "--controller", "pid", "--no-write",
          "--rerun-save", "/proc/x.rrd"], "cannot save"),
        (["simulate", "constant", "--controller", "dsc", "--no-write",
          "--set", "model.inertia_kg_m2=abc"], "model.inertia_kg_m2 = 'abc' is not a number"),
        (["simulate", "constant", "--controller", "dsc", "--no-write",
          "--set", "model.inertia_kg_m2=-1"], "model.inertia_kg_m2 = -1.0 is out of range"),
        (["simulate", "constant", "--controller", "pid", "--no-write",
          "--set", "sim.sample_time_s=0.3"], "not a whole number"),
        (["margins", "--speed", "1e308"], "|omega| <= 10000"),
        # Negative numbers in exponent form are values, not options (argparse alone
        # would say "expected one argument").
        (["margins", "--torque", "-1e5"], "|T_L| <= 10000 N m"),
        (["tune-pid", "--phase-margin", "-1e1"], "phase_margin_deg = -10.0"),
        (["tune-pid", "--crossover", "31415"], "the plant's phase there leaves no room"),
    ],
)
def test_cli_bad_paths_and_values(capsys, tmp_path, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    _one_line_exit_2(capsys, argv, needle)
    assert not list(tmp_path.rglob("*.mcap")) and not list(tmp_path.rglob("*.rrd"))


def test_from_run_keeps_its_source_and_takes_the_rerun_flags(run_file, tmp_path, capsys):
    before = run_file.read_bytes()
    _one_line_exit_2(capsys, ["simulate", "--from-run", str(run_file), "--set", "pid.kp=0.3",
                              "--out", str(run_file.parents[1])], "would overwrite its source")
    assert run_file.read_bytes() == before
    rrd = tmp_path / "again.rrd"
    assert main(["simulate", "--from-run", str(run_file), "--no-write",
                 "--rerun-save", str(rrd)]) == 0
    assert rrd.is_file() and rrd.stat().st_size > 1000


def test_replay_leaves_out_estimates_of_a_rewritten_run(tmp_path, capsys):
    from ehvs_analysis.viewer import replay_runs

    f = write_run(simulate("torque-step", "pid"), tmp_path / "torque-step" / "pid.mcap")
    assert main(["estimate", str(f), "--filter", "kf"]) == 0
    assert replay_runs([f])[0].estimates  # its own estimates come along
    write_run(simulate("torque-step", Pid(pid=dataclasses.replace(Pid().pid, kp=0.2))), f)
    capsys.readouterr()
    assert replay_runs([f])[0].estimates == {}
    assert "computed from other data" in capsys.readouterr().err


def test_long_default_replay_names_are_shortened(tmp_path):
    from ehvs_analysis.viewer import default_save_path

    paths = [tmp_path / f"run_with_a_long_name_{i}.mcap" for i in range(30)]
    p = default_save_path(paths)
    assert len(p.name) < 255 and p.name == "run_with_a_long_name_0+29-more.rrd"
