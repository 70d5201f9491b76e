"""The ``ehvs simulate`` command line: output forms and one-line errors with exit status 2."""


from __future__ import annotations

import dataclasses
import json

import pytest

from ehvs_analysis import SCENARIOS, Pid, RunConfig, SimSettings, simulate, write_run
from ehvs_analysis.cli import main
from ehvs_analysis.errors import EhvsError


def test_simulate_json_one_object_per_run(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "torque-step", "--controller", "all", "--json"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    objs = [json.loads(ln) for ln in lines]
    # all = every controller, in simulate as in margins; paper = the paper's three
    assert [o["controller"] for o in objs] == ["pid", "dsc", "adaptive-dsc", "kf-dsc"]
    for o in objs:
        for key in ("iae", "ise", "itae", "u_total_variation_v", "u_max_abs_v",
                    "saturated_fraction", "dv_dt_positive_fraction", "final_error_pct", "segments"):
            assert key in o
        seg = o["segments"][-1]
        for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad_s",
                    "peak_deviation_rad_s", "recovery_time_s"):
            assert key in seg
    assert objs[2]["final_error_pct"] < 0.5
    # The outcome of each run (analysis.outcomes), its cause in a field of its own.
    assert [o["outcome"] for o in objs] == ["tracks"] * 4
    assert all(o["outcome_cause"] == "" for o in objs)


def test_simulate_json_names_a_stall_and_its_cause(capsys, tmp_path, monkeypatch):
    # A weak valve, high leakage and a low supply under a large load, the DSC designed on
    # Table 1: its pressure layer's cap cannot deliver the flow (analysis.authority).
    monkeypatch.chdir(tmp_path)
    sets = ["plant.valve_gain_m2_v=2.961e-7", "plant.leakage_m5_n_s=1.9e-11",
            "plant.supply_pressure_pa=7e6", "scenario.torque_steps=0:-0.7,1.0:-2.0",
            "model.valve_gain_m2_v=4.23e-7", "model.leakage_m5_n_s=9.5e-12",
            "model.supply_pressure_pa=10e6"]
    assert main(["simulate", "torque-step", "--controller", "dsc", "--json",
                 *(a for s in sets for a in ("--set", s))]) == 0
    o = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (o["outcome"], o["outcome_cause"]) == ("stall", "authority-cap")


def test_simulate_table_and_set(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", "constant", "--controller", "dsc", "--set", "dsc.k1_rad_s2=500",
                 "--set", "scenario.duration_s=0.5"])
    assert code == 0
    out = capsys.readouterr().out
    assert "constant" in out and "dsc" in out and "IAE" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "nope"], "allowed: constant"),
        (["simulate", "constant", "--set", "plant.inertia_kg_m2=-1"], "plant.inertia_kg_m2"),
        (["simulate", "constant", "--set", "plant.nope=1"], "allowed: inertia_kg_m2"),
        (["simulate", "constant", "--set", "bogus"], "SECTION.FIELD=VALUE"),
        (["simulate", "constant", "--controller", "pid", "--set", "dsc.k1_rad_s2=1"], "no 'dsc'"),
        (["simulate", "constant", "--set", "scenario.reference_steps=1:40"], "start at time 0"),
        (["simulate", "constant", "--set", "scenario.reference_steps=0:1e9"], "+-10000 rad/s"),
        (["simulate", "constant", "--set", "scenario.torque_steps=0:-1e5"], "+-10000 N m"),
        (["simulate", "constant", "--set", "dsc.switching=relay"], "allowed: sign, sat, tanh"),
        (["simulate", "constant", "--set", "sim.sample_time_s=0.01",
          "--set", "sim.max_substep_s=0.01", "--controller", "dsc"], "t = "),
        (["simulate", "constant", "--controller", "lqr"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, tmp_path, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) if "lqr" in argv else _nullcontext():
        code = main(argv)
        assert code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err
    assert len(err.splitlines()) == 1
    assert "Traceback" not in err


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

# --- The command-line faults found by trying ehvs as a new user would, each fixed. ---

def one_line_exit_2(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("ehvs: error: "), err
    for n in needles:
        assert n in err, err
    return err


@pytest.fixture(scope="module")
def pid_file(tmp_path_factory):
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.2,
                             torque_steps=((0.0, -0.7), (0.1, -1.4)))
    d = tmp_path_factory.mktemp("faults")
    return write_run(simulate(sc, "pid"), d / "runs" / "torque-step" / "pid.mcap")


# --- one duration limit, stated once --------------------------------------------------

@pytest.mark.parametrize("duration", ["1e9", "3600", "1000.1"])
def test_one_duration_limit_stated_once(capsys, tmp_path, monkeypatch, duration):
    # ehvs simulate constant --set scenario.duration_s=1e9  (and 3600, 1000.1)
    monkeypatch.chdir(tmp_path)
    one_line_exit_2(capsys, ["simulate", "constant", "--no-write", "--set",
                             f"scenario.duration_s={duration}"],
                    "allowed: at most 1e+07 samples, duration_s <= 1000 s at this sample time")


def test_the_stated_limit_is_what_runs():
    # 1000 s at 10 kHz is 1e7 sample intervals: accepted (it was refused, off by one);
    # the same 1e7 at 1 kHz is 10000 s, past the scenario's old 3600 s cap.
    sc = dataclasses.replace(SCENARIOS["constant"], duration_s=1000.0)
    RunConfig(scenario=sc, controller=Pid())
    RunConfig(scenario=dataclasses.replace(sc, duration_s=10000.0), controller=Pid(),
              settings=SimSettings(sample_time_s=1e-3))
    for bad in (float("inf"), float("nan"), 0.0, -1.0):
        with pytest.raises(EhvsError, match=r"scenario\.duration_s"):
            dataclasses.replace(sc, duration_s=bad)


# --- ehvs runs ------------------------------------------------------------------------

def test_runs_columns_never_run_into_each_other(capsys, tmp_path, monkeypatch):
    # ehvs simulate constant --controller pid --set scenario.name=a-very-long-scenario-name-indeed
    # ehvs runs
    monkeypatch.chdir(tmp_path)
    name = "a-very-long-scenario-name-indeed"
    assert main(["simulate", "constant", "--controller", "pid", "--set",
                 f"scenario.name={name}", "--set", "scenario.duration_s=0.05"]) == 0
    capsys.readouterr()
    assert main(["runs"]) == 0
    head, _, row = capsys.readouterr().out.splitlines()
    assert row.split()[:2] == [name, "pid"]  # separated by white space, not glued
    assert row.index("pid") >= len(name) + 2
    assert head.index("controller") == row.index("pid")  # columns align


def test_runs_on_a_file_and_as_json(pid_file, capsys):
    # ehvs runs runs/torque-step/pid.mcap ; ehvs runs --json
    assert main(["runs", str(pid_file)]) == 0
    out = capsys.readouterr().out
    assert "no such" not in out and "torque-step" in out and "pid" in out
    assert main(["runs", "--json", str(pid_file.parents[1])]) == 0
    rows = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert rows == [{"file": "torque-step/pid.mcap", "scenario": "torque-step",
                     "controller": "pid", "duration_s": pytest.approx(0.2), "samples": 2001,
                     "status": "ok", "size_bytes": pid_file.stat().st_size, "failure": "",
                     "error": ""}]
    one_line_exit_2(capsys, ["runs", str(pid_file.parent / "nope")], "no such folder or file")


# --- --spawn without a display --------------------------------------------------------

def test_spawn_without_a_display_says_so_and_suggests_save_or_serve(pid_file, capsys,
                                                                    monkeypatch):
    # DISPLAY= WAYLAND_DISPLAY= ehvs replay runs/torque-step/pid.mcap --spawn
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    from ehvs_analysis.viewer.processes import _accepts

    if _accepts("127.0.0.1", 9876):
        pytest.skip("a viewer listens on 9876 here: it would be reused")
    err = one_line_exit_2(capsys, ["replay", str(pid_file), "--spawn"], "no display")
    assert "--save" in err and "--serve" in err and "winit" not in err


# --- flags that contradict each other -------------------------------------------------

def test_no_write_with_out_is_refused(capsys, tmp_path):
    # ehvs simulate constant --no-write --out DIR
    one_line_exit_2(capsys, ["simulate", "constant", "--no-write", "--out", str(tmp_path)],
                    "--no-write", "--out", "give one of them")
    assert list(tmp_path.iterdir()) == []


def test_from_run_with_set_says_it_is_no_longer_bit_for_bit(pid_file, capsys, tmp_path):
    # ehvs simulate --from-run runs/torque-step/pid.mcap --set pid.kp=0.3 --out other
    assert main(["simulate", "--from-run", str(pid_file), "--set", "pid.kp=0.3",
                 "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "ehvs: note: --set changes the configuration" in captured.err
    assert "not a bit-for-bit reproduction" in captured.err
    assert "bit for bit (sha256" not in captured.out
    assert main(["simulate", "--from-run", str(pid_file), "--no-write"]) == 0
    captured = capsys.readouterr()
    assert "reproduced" in captured.out and captured.err == ""


def test_the_same_set_key_twice_is_refused(capsys):
    # ehvs simulate constant --set pid.kp=0.1 --set pid.kp=0.2
    one_line_exit_2(capsys, ["simulate", "constant", "--no-write", "--set", "pid.kp=0.1",
                             "--set", "pid.kp=0.2"], "pid.kp is given twice", "give it once")


def test_a_substep_longer_than_the_sample_time_is_refused(capsys):
    # ehvs simulate constant --set sim.max_substep_s=1e-3
    one_line_exit_2(capsys, ["simulate", "constant", "--no-write", "--set",
                             "sim.max_substep_s=1e-3"],
                    "sim.max_substep_s = 0.001 s is longer than sim.sample_time_s = 0.0001 s")


# --- one meaning of "all"; --version ---------------------------------------------------

def test_all_means_every_controller_in_every_verb(capsys):
    # ehvs margins --controller paper ; ehvs margins --controller all
    assert main(["margins", "--controller", "paper", "--json"]) == 0
    paper = [json.loads(ln)["controller"] for ln in capsys.readouterr().out.splitlines()]
    assert paper == ["pid", "dsc", "adaptive-dsc"]
    assert main(["margins", "--controller", "all", "--json"]) == 0
    every = [json.loads(ln)["controller"] for ln in capsys.readouterr().out.splitlines()]
    assert every == ["pid", "dsc", "adaptive-dsc", "kf-dsc"]
    # simulate's "all" is the same four (test_cli checks the runs); its default is paper
    from ehvs_analysis.cli import _controller_names

    assert _controller_names("all") == every and _controller_names("paper") == paper


def test_version(capsys):
    # ehvs --version
    from importlib.metadata import version

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ehvs {version('ehvs-analysis')}"


# --- numbers as printed -----------------------------------------------------------------

def test_tables_print_no_negative_zero():
    from ehvs_analysis.analysis.metrics import _cells
    from ehvs_analysis.cli import _margins_row
    from ehvs_analysis.tables import format_number

    assert _cells((-1e-12, 9, ".4f")) == "   0.0000"
    assert _cells((-0.5, 9, ".4f"), (None, 4, ".2f")) == "  -0.5000   –"
    assert _cells((-123456.7, 9, ".4f")) == " -1.235e+05"  # past 1e5: 4 digits, still apart
    assert format_number(-1e-9, "+9.4f").strip() == "+0.0000"
    assert format_number(-1e-9, "8.4f").strip() == "0.0000"
    assert format_number(-0.25, "8.4f").strip() == "-0.2500"

    class M:  # a loop whose margins print -0.0
        gain_margin_db = phase_crossover_rad_s = phase_margin_deg = crossover_rad_s = -0.0
        delay_margin_s = -0.0
        closed_loop_stable = True

        class disk_margin:
            alpha = -0.0

    assert "-0" not in _margins_row("x", M())


@pytest.mark.slow
def test_estimate_notes_noise_free_runs_and_writes_the_same_bytes_however_typed(
        pid_file, capsys, tmp_path, monkeypatch):
    # ehvs estimate runs/torque-step/pid.mcap --filter kf   (twice, the path typed two ways)
    from ehvs_analysis.estimation import estimates_path
    from ehvs_analysis.io.mcap_protobuf import read_protobuf_mcap

    monkeypatch.chdir(pid_file.parents[2])
    rel = pid_file.relative_to(pid_file.parents[2])
    assert main(["estimate", str(rel), "--filter", "kf"]) == 0
    out = capsys.readouterr().out
    assert "note: the run is noise-free" in out and "verdicts say little" in out
    first = estimates_path(pid_file).read_bytes()
    assert main(["estimate", str(pid_file.parent / ".." / "torque-step" / "pid.mcap"),
                 "--filter", "kf"]) == 0
    capsys.readouterr()
    assert estimates_path(pid_file).read_bytes() == first
    meta = read_protobuf_mcap(estimates_path(pid_file)).metadata["ehvs.estimates"]
    assert meta["rate_hz.kf"] == "10000" and meta["source"] == "pid.mcap"  # not 10000.0000000011
