"""The ``ehvs simulate`` command line: output forms and one-line errors with exit status 2."""

import json

import pytest

from ehvs_analysis.cli import main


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
