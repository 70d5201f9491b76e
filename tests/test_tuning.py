"""The tuning study: evaluate's objectives against independent runs, the optimizer's seeding and
resuming, and the committed fronts (re-evaluated, mutually non-dominated, not beaten at random)."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ehvs_analysis import ParameterError, PlantParams, simulate
from ehvs_analysis.analysis.linearization import loop_transfer
from ehvs_analysis.analysis.margins import stability_margins
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.errors import EhvsError
from ehvs_analysis.model.scenarios import SCENARIOS
from ehvs_analysis.tuning import (
    CONSTRAINTS,
    FAMILIES,
    OBJECTIVES,
    assess,
    dominates,
    evaluate,
    non_dominated,
    plant_set,
    tune,
)
from ehvs_analysis.tuning import optimizer as optimizer_module
from ehvs_analysis.tuning.objectives import FAILED_VALUE, CaseResult, score
from ehvs_analysis.tuning.space import decode, encode

pytestmark = pytest.mark.xdist_group("tuning")  # one worker: the module's pool and cluster once

ROOT = Path(__file__).resolve().parents[1]
TUNING_JSON = ROOT / "reports" / "data" / "tuning.json"
REL = 5e-6  # objectives are rounded to 6 significant digits (half a unit of the 6th)


@pytest.fixture(scope="module")
def pool():
    from ehvs_analysis.sweep.executors import open_executor

    with open_executor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def committed():
    return json.loads(TUNING_JSON.read_text())


def test_objectives_of_the_pid_defaults_equal_independent_runs():
    got = assess("pid", {})
    ms = {c: compute_metrics(simulate(c, "pid")) for c in ("constant", "reference-change",
                                                            "torque-step")}
    assert got.objectives["iae_rad"] == pytest.approx(sum(m.iae for m in ms.values()), rel=REL)
    dip = ms["torque-step"].segments[-1]
    assert dip.kind == "torque"
    assert got.objectives["torque_dip_rad_s"] == pytest.approx(dip.peak_deviation_rad_s, rel=REL)
    noisy = dataclasses.replace(SCENARIOS["torque-step"], omega_noise_std_rad_s=0.1,
                                pressure_noise_std_pa=5e4, seed=1)
    tv = compute_metrics(simulate(noisy, "pid")).u_total_variation_v
    assert got.objectives["tv_u_noise_v"] == pytest.approx(tv, rel=REL)
    from ehvs_analysis.controllers import Pid

    worst = max(compute_metrics(simulate(
        dataclasses.replace(SCENARIOS["torque-step"],
                            torque_steps=((0.0, -0.7), (1.0, c.load_after_step_nm))),
        Pid(model=PlantParams()), params=c.params)).iae for c in plant_set())
    assert got.objectives["worst_iae_rad"] == pytest.approx(worst, rel=REL)
    # The disk margin computed on the grid equals python-control's disk_margins.
    alpha = stability_margins(loop_transfer("pid")).disk_margin.alpha
    assert got.disk_margin == pytest.approx(alpha, rel=REL)
    assert got.feasible and got.failure == ""


def test_missing_gains_take_their_defaults_and_numbers_repeat():
    a = evaluate("adaptive-dsc", {})
    b = evaluate("adaptive-dsc", {"dsc.k1_rad_s2": 800.0, "adaptive.gamma": 0.3})
    assert a == b
    assert list(a) == list(OBJECTIVES)
    assert all(isinstance(v, float) and math.isfinite(v) for v in a.values())


def test_plant_set_is_fixed_and_inside_the_plausible_ranges():
    plants = plant_set()
    assert len(plants) == 16
    nominal = PlantParams()
    for c in plants:
        p = c.params
        assert 0.7 <= p.bulk_modulus_pa / nominal.bulk_modulus_pa <= 1.3
        assert 0.7 <= p.valve_gain_m2_v / nominal.valve_gain_m2_v <= 1.3
        assert 0.8 <= p.inertia_kg_m2 / nominal.inertia_kg_m2 <= 1.2
        assert 0.5 <= p.leakage_m5_n_s / nominal.leakage_m5_n_s <= 2.0
        assert 0.7e-3 <= p.valve_time_constant_s <= 1.5e-3
        assert 7e6 <= p.supply_pressure_pa <= 14e6
        assert -2.0 <= c.load_after_step_nm <= -0.2
    # Sobol points spread: every range is visited on both sides of its middle.
    loads = [c.load_after_step_nm for c in plants]
    assert min(loads) < -1.1 < max(loads)


def test_unstable_gains_get_objectives_that_say_so():
    a = assess("pid", {"pid.kp": 2.0, "pid.ki": 200.0})  # a limit cycle at the valve's stops
    assert a.objectives == dict.fromkeys(OBJECTIVES, FAILED_VALUE)
    assert all(math.isfinite(v) for v in a.constraints.values())
    assert a.constraints["stable"] >= 1 and not a.feasible and a.disk_margin == 0.0
    assert "unstable" in a.failure


def test_failed_runs_score_as_failed_never_nan():
    ok = CaseResult(True, 1.0, 0.5, 100.0, 0.1, 0.0)
    bad = CaseResult(False, math.nan, math.nan, math.nan, math.nan, math.nan)
    obj, con = score([ok, ok, bad, ok, ok, bad], disk_margin=0.5)
    assert obj == {"iae_rad": FAILED_VALUE, "torque_dip_rad_s": FAILED_VALUE,
                   "tv_u_noise_v": 100.0, "worst_iae_rad": FAILED_VALUE}
    assert con["stable"] == 2.0 and con["tracks"] == FAILED_VALUE
    obj, con = score([ok] * 6, disk_margin=0.0)
    assert obj == dict.fromkeys(OBJECTIVES, FAILED_VALUE)
    assert con == {"stable": 1.0, "tracks": pytest.approx(0.1 - 0.5),
                   "saturation": pytest.approx(-0.05)}
    obj, con = score([ok] * 6, disk_margin=0.5)
    assert obj == {"iae_rad": 3.0, "torque_dip_rad_s": 0.5, "tv_u_noise_v": 100.0,
                   "worst_iae_rad": 1.0} and con["stable"] == 0.0


@pytest.mark.parametrize(("controller", "gains", "needle"), [
    ("pi", {}, "allowed: pid"),
    ("pid", {"pid.kq": 1.0}, "no field 'kq'"),
    ("pid", {"dsc.k1_rad_s2": 1.0}, "no 'dsc' section"),
    ("dsc", {"plant.inertia_kg_m2": 1e-3}, "no 'plant' section"),
    ("dsc", {"dsc.k1_rad_s2": "fast"}, "not a number"),
    ("dsc", {"dsc.k1_rad_s2": -5.0}, "out of range"),
    ("dsc", [("dsc.k1_rad_s2", 5.0)], "allowed: a dict"),
])
def test_bad_input_is_one_line(controller, gains, needle):
    with pytest.raises(ParameterError, match=needle) as exc:
        evaluate(controller, gains)
    assert "\n" not in str(exc.value)


def test_decode_rounds_and_clips_encode_inverts():
    for family, space in FAMILIES.items():
        lo = np.array([b.x_bounds[0] for b in space])
        hi = np.array([b.x_bounds[1] for b in space])
        for x in (lo, hi, 0.5 * (lo + hi), lo - 1.0):
            g = decode(family, x)
            assert list(g) == [b.name for b in space]
            for b in space:
                assert b.low <= g[b.name] <= b.high
                assert float(f"{g[b.name]:.4g}") == g[b.name] or g[b.name] in (b.low, b.high)
            assert decode(family, encode(family, g)) == g


def test_dominance():
    assert dominates([1, 2], [1, 3]) and not dominates([1, 3], [1, 3])
    assert not dominates([0, 4], [1, 3])
    f = np.array([[1.0, 3.0], [2.0, 2.0], [2.0, 3.0], [1.0, 3.0], [3.0, 1.0]])
    assert non_dominated(f).tolist() == [0, 1, 4]


def _toy_job(item):
    """Cheap stand-in for an evaluation: a two-objective trade-off on the first two gains."""
    family, gains = item
    x = [math.log10(gains[b.name] / b.low) / math.log10(b.high / b.low) for b in FAMILIES[family]]
    f1, f2 = x[0], 1.0 - math.sqrt(x[0]) + sum(x[1:])
    return {"objectives": dict(zip(OBJECTIVES, [f1, f2, f1 + x[1], f2], strict=True)),
            "constraints": dict(zip(CONSTRAINTS, [0.0, x[1] - 0.9, -1.0], strict=True))}


def test_resumed_and_extended_runs_equal_one_uninterrupted_run(tmp_path, monkeypatch):
    monkeypatch.setattr(optimizer_module, "_assess_job", _toy_job)
    whole = tune("pid", generations=4, population=8, seed=3)
    ck = tmp_path / "ck.json"
    tune("pid", generations=1, population=8, seed=3, checkpoint=ck)
    assert len(json.loads(ck.read_text())["generations"]) == 1
    resumed = tune("pid", generations=4, population=8, seed=3, checkpoint=ck)
    assert resumed.replayed_generations == 1
    assert resumed.points == whole.points and resumed.evaluations == whole.evaluations
    shorter = tune("pid", generations=2, population=8, seed=3, checkpoint=ck)
    assert shorter.points == tune("pid", generations=2, population=8, seed=3).points
    assert len(json.loads(ck.read_text())["generations"]) == 4  # the longer run is kept
    other = tune("pid", generations=2, population=8, seed=4)
    assert other.points != shorter.points
    with pytest.raises(EhvsError, match="other settings"):
        tune("pid", generations=2, population=10, seed=3, checkpoint=ck)
    for name, value in (("generations", 0), ("population", 3), ("seed", -1)):
        kw = {"generations": 1, "population": 8, "seed": 0, name: value}
        with pytest.raises(ParameterError, match=f"--{name}"):
            tune("pid", **kw)


@pytest.mark.slow
def test_same_front_in_process_on_a_pool_and_on_a_dask_cluster(pool, dask_cluster):
    from ehvs_analysis.sweep.executors import open_executor

    serial = tune("dsc", generations=1, population=4, seed=5)
    pooled = tune("dsc", generations=1, population=4, seed=5, executor=pool)
    with open_executor(scheduler=dask_cluster) as ex:
        dask = tune("dsc", generations=1, population=4, seed=5, executor=ex)
    assert serial.points == pooled.points == dask.points and serial.evaluations == 4


def test_committed_tuning_json_has_the_issue_shape(committed):
    # check_document, the budgets and no point dominating another: tests/test_tuning_study.py.
    assert set(committed["families"]) == set(FAMILIES)
    for family, entry in committed["families"].items():
        assert entry["bounds"] == {b.name: [b.low, b.high] for b in FAMILIES[family]}
        assert len(entry["seeds"]) >= 5 and entry["validation"]["plants"] >= 1000
        # 200 spread picks of the union, less those the refinement's finds dominate.
        assert len(entry["front"]) >= min(200, entry["front_found"]) - len(entry["refinement"]["found"])
        for p in entry["front"]:
            for name, (lo, hi) in entry["bounds"].items():
                assert lo <= p["gains"][name] <= hi
        # Each seed's hypervolume history ends where the seed stopped.
        for seed, hist in entry["convergence"]["seeds"].items():
            assert hist[-1][0] == entry["evaluations"][seed], (family, seed)


def _close(a, b):
    """Equal structures, floats to the rounding of the objectives."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_close, a, b))
    if isinstance(a, float) or isinstance(b, float):
        return a == pytest.approx(b, rel=REL, abs=1e-12)
    return a == b


@pytest.mark.slow(cost_s=15)  # two PlantsJob evaluations and two points on 1,024 plants
def test_committed_assessments_are_what_the_study_writes(committed, pool):
    from ehvs_analysis.report.tune import ASSESSMENTS_NAME, defaults_against_fronts

    stored = json.loads((TUNING_JSON.parent / ASSESSMENTS_NAME).read_text())
    assert set(stored) == set(committed["families"])
    one = {"families": {"pid": committed["families"]["pid"]}}
    assert _close(json.loads(json.dumps(defaults_against_fronts(one, workers=2))), {"pid": stored["pid"]})
    assert stored["pid"]["defaults"]["gains"] == {}
    for entry in stored.values():
        assert entry["proposed"] is False or entry["proposal"] is not None


def _three(front):
    return [front[0], front[len(front) // 2], front[-1]]


@pytest.mark.slow(cost_s=30)  # one point per family on 1,024 held-out plants
def test_a_committed_front_point_per_family_validates_to_its_held_out_record(committed, pool):
    from ehvs_analysis.tuning.validation import validate

    for fam, entry in committed["families"].items():
        i = len(entry["front"]) // 2
        v = entry["validation"]
        got = validate(fam, [entry["front"][i]], n=v["plants"], seed=v["seed"],
                       noise_seeds=v["noise_seeds"], executor=pool)["front"][0]
        assert got == v["front"][i], fam


@pytest.mark.slow(cost_s=30)
def test_random_and_perturbed_gains_do_not_dominate_the_front_by_one_percent(committed, pool):
    from ehvs_analysis.tuning.plants import PlantsJob, plants_from_json
    from ehvs_analysis.tuning.refine import MARGIN, candidates, dominates_by

    seed = 2024  # printed in the failure message
    for fam, entry in committed["families"].items():
        job = PlantsJob(plants_from_json(entry["plants"]["set"]))
        cands = candidates(fam, [p["gains"] for p in _three(entry["front"])], perturbations=1,
                           random=5, seed=seed)
        got = list(pool.map(job, [(fam, g) for _, g in cands]))
        front = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in entry["front"]])
        for (kind, g), r in zip(cands, got, strict=True):
            if any(v > 0.0 for v in r["constraints"].values()):
                continue
            f = [r["objectives"][k] for k in OBJECTIVES]
            beaten = [i for i in range(len(front)) if dominates_by(f, front[i], MARGIN)]
            assert not beaten, (fam, kind, g, seed, beaten)


def _ehvs(*args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "ehvs_analysis.cli", *args], cwd=kw["cwd"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.mark.slow
def test_cli_tune_sigterm_keeps_generations_and_the_same_command_continues(tmp_path, capsys):
    import psutil

    from ehvs_analysis.cli import main

    out = tmp_path / "front.json"
    # 12 generations: the signal must land while the run goes on, after the first
    # checkpoint (a generation takes about 0.5 s on one worker; 3 were over before the
    # signal came on a fast machine, and the process was gone past its handlers)
    generations = 12
    args = ["tune", "pid", "--generations", str(generations), "--population", "4",
            "--workers", "1", "--out", str(out)]
    ck = tmp_path / "front.checkpoint.json"
    proc = _ehvs(*args, cwd=tmp_path)
    deadline = time.monotonic() + 120
    while not ck.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    children = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("ehvs: tune stopped by SIGTERM")
    assert not out.exists()
    done = len(json.loads(ck.read_text())["generations"])
    assert 1 <= done < generations
    psutil.wait_procs(children, timeout=30)
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    # The same command again, by its entry point in this process (the signalled one was the
    # real process): it replays the kept generations and finishes.
    code = main(args)
    stdout, err = capsys.readouterr()
    assert code == 0, err
    assert f"{done} generations replayed" in stdout
    doc = json.loads(out.read_text())
    assert list(doc["families"]) == ["pid"]
    assert doc["families"]["pid"]["objectives"] == list(OBJECTIVES)


@pytest.mark.parametrize(("argv", "needle"), [
    (["tune", "pid", "--population", "2"], "--population 2; allowed: an integer >= 4"),
    (["tune", "pid", "--generations", "0"], "--generations 0"),
    (["tune", "pid", "--scheduler", "nowhere"], "allowed: tcp://HOST:PORT"),
])
def test_cli_tune_bad_input(argv, needle, capsys):
    from ehvs_analysis.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
