"""Multi-seed fronts: hypervolume and termination against hand-computed numbers, the grown plant
set against independent runs, the held-out validation, the cheap-improvement check, the
verdict curves, and the tuning.json writer's schema on a small run."""

import dataclasses
import itertools
import json

import numpy as np
import pytest

from ehvs_analysis import PlantParams, simulate
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.controllers import Dsc
from ehvs_analysis.errors import EhvsError, ParameterError
from ehvs_analysis.model.scenarios import SCENARIOS
from ehvs_analysis.tuning import OBJECTIVES, assess, non_dominated, plant_set, tune
from ehvs_analysis.tuning.budgets import ALPHA_FLOOR, TV_CAPS_V
from ehvs_analysis.tuning.convergence import (
    NORMALIZATION,
    REFERENCE,
    HypervolumeTermination,
    Normalization,
    hypervolume,
    nondominated_mask,
)
from ehvs_analysis.tuning.fronts import (
    FrontSettings,
    check_document,
    main,
    tune_family,
    write_fronts_json,
)
from ehvs_analysis.tuning.objectives import plausible_plants
from ehvs_analysis.tuning.plants import (
    GROWN_CONSTRAINTS,
    PlantsJob,
    grow_plants,
    plants_from_json,
    sweep_plants,
)
from ehvs_analysis.tuning.refine import cheap_improvements, dominates_by
from ehvs_analysis.tuning.validation import held_out_plants, validate
from ehvs_analysis.tuning.verdicts import best_under_caps, claim, verdict_document

pytestmark = pytest.mark.xdist_group("tuning")

SMALL = FrontSettings(seeds=(1, 2), population=8, max_generations=3, stages=2, stage_generations=2,
                      grow_add=2, grow_points=2, period=1, min_generations=2, validation_plants=4)
"""A trial run: two seeds, two stages, 40 evaluations per seed."""


@pytest.fixture(scope="module")
def pool():
    from ehvs_analysis.sweep.executors import open_executor

    with open_executor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def small_run(pool, tmp_path_factory):
    ck = tmp_path_factory.mktemp("fronts")
    entry = tune_family("pid", SMALL, executor=pool, checkpoints=ck, candidates=sweep_plants()[:6])
    entry["validation"] = validate("pid", entry["front"], n=SMALL.validation_plants, executor=pool)
    return entry, ck


def test_normalization_maps_ideal_and_nadir_and_hypervolume_of_boxes():
    norm = Normalization(ideal=(1.0, 10.0), nadir=(100.0, 20.0), log=(True, False))
    assert norm(np.array([[1.0, 10.0], [100.0, 20.0], [10.0, 15.0]])) == pytest.approx(
        np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]]))
    # One point: a box; two: inclusion-exclusion; a point past the reference adds nothing.
    assert hypervolume(np.array([[10.0, 15.0]]), norm) == pytest.approx(0.6 * 0.6)
    two = np.array([[10.0, 12.0], [1.0, 18.0]])  # normalized (0.5, 0.2), (0, 0.8)
    assert hypervolume(two, norm) == pytest.approx(0.6 * 0.9 + 1.1 * 0.3 - 0.6 * 0.3)
    assert hypervolume(np.vstack([two, [[1e4, 10.0]]]), norm) == pytest.approx(hypervolume(two, norm))
    assert hypervolume(np.zeros((0, 2)), norm) == 0.0
    d = NORMALIZATION.to_dict()
    assert d["reference"] == [REFERENCE] * len(OBJECTIVES) and len(d["ideal"]) == len(OBJECTIVES)


def test_nondominated_mask_agrees_with_the_optimizer():
    rng = np.random.default_rng(7)
    f = rng.random((60, 4)) ** 3
    assert list(np.flatnonzero(nondominated_mask(f))) == list(non_dominated(f))


def _rows(points, feasible=True):
    c = -1.0 if feasible else 1.0
    return [{"objectives": dict(zip(OBJECTIVES, p, strict=True)), "constraints": {"stable": c}}
            for p in points]


def test_termination_records_evaluations_and_stops_on_a_flat_hypervolume():
    term = HypervolumeTermination(period=2, tol=1e-3, min_generations=3, offset=100)
    gens = [_rows([[10.0, 1.0, 1e3, 10.0], [5.0, 2.0, 1e3, 10.0]]),
            _rows([[4.0, 1.0, 1e3, 10.0]]),  # dominates the first two: the volume grows
            _rows([[4.0, 1.0, 1e3, 10.0]], feasible=False),
            _rows([[500.0, 50.0, 1e7, 1e4]]),  # beyond the reference: adds nothing
            _rows([[1.0, 0.1, 10.0, 0.5]])]  # the ideal: the volume grows again
    stops = [term(gens[:g + 1]) for g in range(len(gens))]
    assert [h[0] for h in term.history] == [102, 103, 104, 105, 106]
    hv = [h[1] for h in term.history]
    assert hv[1] > hv[0] and hv[2] == hv[1] == hv[3] and hv[4] == pytest.approx(REFERENCE**4)
    # g = 3 (4 generations run): no gain over two generations; not before min_generations.
    assert stops == [False, False, False, True, False]


def test_plants_job_on_the_fixed_set_is_assess_with_the_margin_floor():
    a = assess("dsc", {})
    r = PlantsJob(plant_set())(("dsc", {}))
    assert r["objectives"] == a.objectives
    assert list(r["constraints"]) == list(GROWN_CONSTRAINTS)
    assert r["constraints"]["disk_margin"] == pytest.approx(ALPHA_FLOOR - a.disk_margin, abs=1e-6)


def test_plant_sets_repeat_and_the_held_out_set_is_fresh():
    assert plausible_plants(16, 14) == plant_set()
    held = held_out_plants(64)
    assert len(held) == 64 and not set(held) & set(plant_set())
    nominal = PlantParams()
    for c in held:
        assert 0.5 <= c.params.leakage_m5_n_s / nominal.leakage_m5_n_s <= 2.0
        assert 7e6 <= c.params.supply_pressure_pa <= 14e6 and -2.0 <= c.load_after_step_nm <= -0.2


def test_sweep_plants_are_the_robustness_sweeps_rows():
    plants = sweep_plants()
    assert len(plants) == 1024
    nominal = PlantParams()
    p = plants[843].params  # a DSC stall of the report's sweep: weak valve, high leakage
    assert 0.70 <= p.valve_gain_m2_v / nominal.valve_gain_m2_v <= 0.74
    assert 1.45 <= p.leakage_m5_n_s / nominal.leakage_m5_n_s <= 1.86
    assert all(-2.0 <= c.load_after_step_nm <= -0.2 for c in plants)


def test_grow_plants_adds_the_stall_plant_of_dsc():
    cands = tuple(sweep_plants()[i] for i in (0, 843, 1, 2))
    a = PlantsJob(plant_set())(("dsc", {}))
    grown, record = grow_plants("dsc", [{}], np.array([[a["objectives"][k] for k in OBJECTIVES]]),
                                plant_set(), cands, add=1, points=1)
    assert grown[:16] == plant_set() and grown[16] == cands[1]
    case = cands[1]
    sc = dataclasses.replace(SCENARIOS["torque-step"], torque_steps=(
        (0.0, -0.7), (1.0, case.load_after_step_nm)))
    iae = compute_metrics(simulate(sc, Dsc(model=PlantParams()), params=case.params)).iae
    assert record["added"][0]["iae_rad"] == pytest.approx(iae, rel=1e-9)
    assert iae > 20.0  # the stall (about 40 rad), far above any plant of the fixed set


def test_tune_stops_where_stop_says_resumes_and_checks_the_algorithm(tmp_path):
    ck = tmp_path / "ck.json"
    calls = []

    def stop(gens):
        calls.append(len(gens))
        return len(gens) >= 2

    whole = tune("pid", generations=5, population=6, seed=3, algorithm="nsga3", stop=stop, checkpoint=ck)
    assert whole.generations == 2 and whole.evaluations == 12 and calls == [1, 2]
    again = tune("pid", generations=5, population=6, seed=3, algorithm="nsga3", stop=stop, checkpoint=ck)
    assert again.points == whole.points and again.replayed_generations == 2
    with pytest.raises(EhvsError, match="other settings"):
        tune("pid", generations=2, population=6, seed=3, algorithm="smsemoa", checkpoint=ck)
    with pytest.raises(ParameterError, match="allowed: nsga2"):
        tune("pid", generations=1, population=6, seed=3, algorithm="nsga4")


@pytest.mark.slow(cost_s=40)  # the small run: about 100 evaluations
def test_small_run_writes_the_issue_shape_and_reevaluates(small_run, tmp_path):
    entry, _ = small_run
    assert entry["seeds"] == [1, 2] and len(entry["plants"]["set"]) == 16 + SMALL.grow_add
    for s in ("1", "2"):
        h = entry["convergence"]["seeds"][s]
        # Stage 0 (16 evaluations) first, then the last stage's generations of 8.
        assert [e for e, _ in h] == [16 + 8 * (g + 1) for g in range(len(h))]
        assert entry["evaluations"][s] == 16 + 8 * len(h)
    assert entry["convergence"]["ideal"] == list(NORMALIZATION.ideal)
    f = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in entry["front"]])
    assert np.all(nondominated_mask(f))
    # The union holds every seed's front point that no other seed's point dominates.
    for s, pts in entry["seed_fronts"].items():
        for p in pts:
            v = np.array([p[k] for k in OBJECTIVES])
            on = any(np.array_equal(v, row) for row in f)
            assert on or any(np.all(row <= v) and np.any(row < v) for row in f), s
    # Three front points re-evaluate to their stored objectives, on the stored plant set.
    job = PlantsJob(plants_from_json(entry["plants"]["set"]))
    for p in entry["front"][:: max(1, len(entry["front"]) // 3)][:3]:
        assert job(("pid", p["gains"]))["objectives"] == p["objectives"]
    doc = {"families": {"pid": entry}}
    doc.update(verdict_document(doc))
    assert check_document(doc, min_seeds=2, min_plants=4) == []
    out = write_fronts_json(tmp_path / "tuning.json", doc, min_seeds=2, min_plants=4)
    back = json.loads(out.read_text())["families"]["pid"]
    assert len(back["validation"]["front"]) == len(back["front"]) and back["validation"]["plants"] == 4
    # The committed study's thresholds refuse it, naming why, and write nothing.
    with pytest.raises(EhvsError, match="fewer than 5") as exc:
        write_fronts_json(tmp_path / "full.json", doc)
    assert "validation.plants: 4, fewer than 1000" in str(exc.value)
    assert not (tmp_path / "full.json").exists()
    broken = json.loads(json.dumps(doc))
    broken["families"]["pid"]["validation"]["front"].pop()
    assert any("entries for" in p for p in check_document(broken, min_seeds=2, min_plants=4))


@pytest.mark.slow(cost_s=40)  # the small run: about 100 evaluations
def test_a_resumed_small_run_replays_to_the_same_entry(small_run, pool):
    entry, ck = small_run
    again = tune_family("pid", SMALL, executor=pool, checkpoints=ck, candidates=sweep_plants()[:6])
    assert again["front"] == entry["front"] and again["convergence"] == entry["convergence"]


@pytest.mark.slow(cost_s=40)  # the small run: about 100 evaluations
def test_validation_repeats_the_nominal_objectives_and_averages_tv(small_run):
    entry, _ = small_run
    p, v = entry["front"][0], entry["validation"]["front"][0]["objectives"]
    assert v["iae_rad"] == pytest.approx(p["objectives"]["iae_rad"], rel=5e-6)
    assert v["torque_dip_rad_s"] == pytest.approx(p["objectives"]["torque_dip_rad_s"], rel=5e-6)
    from ehvs_analysis.tuning.objectives import build_controller

    ctrl = build_controller("pid", p["gains"])
    tvs = [compute_metrics(simulate(dataclasses.replace(
        SCENARIOS["torque-step"], omega_noise_std_rad_s=0.1, pressure_noise_std_pa=5e4, seed=s),
        ctrl)).u_total_variation_v for s in entry["validation"]["noise_seeds"]]
    assert v["tv_u_noise_v"] == pytest.approx(np.mean(tvs), rel=1e-5)
    assert v["tv_u_noise_std_v"] == pytest.approx(np.std(tvs, ddof=1), rel=1e-5)
    settle = compute_metrics(simulate("constant", ctrl)).segments[0].settling_time_s
    assert v["settling_s"] == pytest.approx(settle, rel=5e-6)


@pytest.mark.slow(cost_s=40)  # the small run: about 100 evaluations
def test_validation_names_each_held_out_run_as_simulate_does(small_run):
    from ehvs_analysis.analysis.outcomes import OUTCOMES, metrics_outcome
    from ehvs_analysis.tuning.objectives import build_controller, plant_configs

    entry, _ = small_run
    plants = held_out_plants(SMALL.validation_plants)
    for p, v in zip(entry["front"][:2], entry["validation"]["front"][:2], strict=False):
        counts = dict.fromkeys(OUTCOMES, 0)
        for cfg in plant_configs(build_controller("pid", p["gains"]), plants):
            run = simulate(config=cfg)
            counts[metrics_outcome(run.status, compute_metrics(run))[0]] += 1
        assert v["outcomes"] == counts


def test_cheap_improvements_find_a_point_that_is_worse_than_its_neighbours():
    job = PlantsJob(plant_set())
    real = job(("pid", {"pid.kp": 0.2, "pid.ki": 5.0, "pid.kd": 1e-4, "pid.tf_s": 5e-4}))["objectives"]
    gains = {"pid.kp": 0.2, "pid.ki": 5.0, "pid.kd": 1e-4, "pid.tf_s": 5e-4}
    inflated = [{"gains": gains, "objectives": {k: 1.5 * v for k, v in real.items()}}]
    found = cheap_improvements("pid", inflated, job, perturbations=2, random=0, sigma=0.002, seed=1)
    assert found and all(f["kind"] == "perturbed" and f["beats"] == [0] for f in found)
    honest = [{"gains": gains, "objectives": real}]
    assert cheap_improvements("pid", honest, job, perturbations=0, random=0) == []
    assert dominates_by([0.98, 1.0], [1.0, 1.02]) and not dominates_by([0.995, 0.5], [1.0, 1.0])


def test_screened_candidates_count_as_the_whole_job_counts_them():
    """`refine` runs its candidates without the linear check and checks only those that
    could count: the same finds, objectives and parents as the whole job's, on a front
    some candidates beat and others fail (PID gains around an unstable loop included)."""
    job = PlantsJob(plant_set())

    def whole(item):  # the same job without its ``linear`` switch: every candidate checked
        return job(item)

    gains = {"pid.kp": 0.2, "pid.ki": 5.0, "pid.kd": 1e-4, "pid.tf_s": 5e-4}
    real = job(("pid", gains))["objectives"]
    quick = PlantsJob(plant_set(), linear=False)(("pid", gains))
    assert quick["objectives"] == real and "disk_margin" not in quick["constraints"]
    front = [{"gains": gains, "objectives": {k: 1.02 * v for k, v in real.items()}},
             {"gains": {**gains, "pid.kp": 1.9, "pid.kd": 9e-3}, "objectives": dict.fromkeys(real, 1e9)}]
    kw = {"perturbations": 3, "random": 4, "sigma": 0.05, "seed": 3}
    screened = cheap_improvements("pid", front, job, **kw)
    assert screened == cheap_improvements("pid", front, whole, **kw) and screened
    from ehvs_analysis.tuning.refine import polish

    items = [{**p, "step": None, "base": None} for p in front]
    assert polish("pid", items, front, job, perturbations=3, seed=4) == polish(
        "pid", items, front, whole, perturbations=3, seed=4)


def _sloped(item):
    """A stand-in job: every objective 10 ** (kp's and ki's decades), no constraint."""
    _, g = item
    v = 10.0 ** (np.log10(g["pid.kp"]) + np.log10(g["pid.ki"]))
    return {"objectives": dict.fromkeys(OBJECTIVES, v), "constraints": {}}


def test_polish_doubles_a_step_that_keeps_beating_the_last_point_then_polls_and_stops():
    from ehvs_analysis.tuning.refine import polish
    from ehvs_analysis.tuning.space import decode, encode

    x0 = np.log10([1.0, 50.0, 1e-4, 5e-4])
    g0 = decode("pid", x0)
    step = [-0.1, 0.0, 0.0, 0.0]  # each move lowers every objective by 10 ** -0.1 (-21 %)
    items = [{"gains": g0, "objectives": _sloped(("pid", g0))["objectives"], "step": step, "base": step}]
    xs = []
    while items and len(xs) < 20:
        finds, items, n = polish("pid", items, [], _sloped, perturbations=2, seed=len(xs))
        xs.append((n, [f["kind"] for f in finds], encode("pid", items[0]["gains"])[0] if items else None))
    # x0 - 0.1, then doubling: -0.3, -0.7, -1.5; the next move (-3.1) clips at kp's bound
    # (log10 0.02 = -1.699): still better, then clipped in place (no gain): back to the
    # first step, clipped too; then a poll of 2 perturbations; kp cannot go lower, ki may.
    kp = [x for _, _, x in xs[:5]]
    np.testing.assert_allclose(kp, [-0.1, -0.3, -0.7, -1.5, np.log10(0.02)], atol=2e-4)
    assert [k for _, k, _ in xs[:5]] == [["pattern"]] * 5
    assert xs[5][1] == [] and xs[6][1] == [] and xs[7][0] == 2  # two failed moves, then a poll
    assert not items or len(xs) == 20


def test_polish_drops_a_point_no_move_or_poll_improves():
    from ehvs_analysis.tuning.refine import polish

    def flat(item):
        return {"objectives": dict.fromkeys(OBJECTIVES, 1.0), "constraints": {}}

    g = {"pid.kp": 1.0, "pid.ki": 50.0, "pid.kd": 1e-4, "pid.tf_s": 5e-4}
    front = [{"gains": g, "objectives": dict.fromkeys(OBJECTIVES, 1.0)}]
    items = [{"gains": g, "objectives": front[0]["objectives"], "step": [0.05, 0, 0, 0], "base": [0.05, 0, 0, 0]}]
    finds, items, n = polish("pid", items, front, flat, perturbations=3)
    assert finds == [] and n == 1 and items[0]["step"] is None  # a failed first step: a poll next
    finds, items, n = polish("pid", items, front, flat, perturbations=3)
    assert finds == [] and n == 3 and items == []
    # A poll that beats a front point (not its own item) by the margin counts as a find.
    better = [{"gains": g, "objectives": dict.fromkeys(OBJECTIVES, 1.5)}]
    finds, items, n = polish("pid", [{**front[0], "step": None, "base": None}], better, flat, perturbations=2)
    assert len(finds) == 1 and finds[0]["kind"] == "poll" and finds[0]["beats"] == [0] and len(items) == 1


@pytest.mark.slow(cost_s=20)
def test_refinement_sweeps_polishes_its_finds_and_verifies_the_whole_front(small_run, pool):
    from ehvs_analysis.tuning.fronts import _merge_refinement, _merged, _refine

    entry, _ = small_run
    settings = dataclasses.replace(SMALL, refine_perturbations=1, refine_random=3, refine_rounds=3,
                                   refine_polish=2)
    records = []
    rec = _refine("pid", entry, settings, pool, save=records.append)
    rounds = rec["rounds"]
    kinds = [r["kind"] for r in rounds]
    whole = [r for r in rounds if r["kind"] != "polish"]
    assert [r["seed"] for r in rounds] == list(range(len(rounds)))
    assert kinds[0] == "sweep" and set(kinds[1:]) <= {"polish", "verify"} and 1 <= len(whole) <= 3
    assert rec["candidates"] == sum(r["candidates"] for r in rounds)
    assert rec["clean"] == (kinds[-1] != "polish" and rounds[-1]["found"] == 0)
    assert len(whole) == 3 or rec["clean"]  # it stops at the first whole-front round finding none
    for before, r in itertools.pairwise(rounds):
        if r["kind"] == "polish" and before["kind"] != "polish":
            assert before["found"] > 0  # only finds are polished
    assert [sum(f["round"] == r["seed"] for f in rec["found"]) for r in rounds] == [r["found"] for r in rounds]
    # Each whole-front round perturbs every point of the front the earlier rounds' finds joined.
    front = entry["front"]
    for r in rounds:
        assert r["front"] == len(front)
        if r["kind"] != "polish":
            assert r["candidates"] == len(front) + 3
        front = _merged(front, [f for f in rec["found"] if f["round"] == r["seed"]])
    merged = {**entry, "refinement": rec, "front": list(entry["front"]), "front_seeds": list(entry["front_seeds"])}
    _merge_refinement(merged)
    assert merged["front"] == front  # merging every find at once ends on the same front
    f = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in merged["front"]])
    assert np.all(nondominated_mask(f)) and len(merged["front_seeds"]) == len(merged["front"])
    # Saved after every round; a check stopped after its first round goes on to the same record.
    assert [len(x["rounds"]) for x in records] == list(range(1, len(rounds) + 1)) and records[-1] == rec
    saved = []
    assert _refine("pid", entry, settings, pool, previous=records[0], save=saved.append) == rec
    assert [len(x["rounds"]) for x in saved] == list(range(2, len(rounds) + 1))
    # Two clean whole-front rounds in a row asked (and more rounds allowed): the check goes on
    # from the record, past a single clean round, to two in a row or the cap.
    stricter = dataclasses.replace(settings, refine_rounds=5, refine_clean=2)
    more = _refine("pid", entry, stricter, pool, previous=rec)
    assert more["rounds"][:len(rounds)] == rounds and more["clean_rounds"] == 2
    whole = [r for r in more["rounds"] if r["kind"] != "polish"]
    tail = more["rounds"][-2:]
    assert more["clean"] == (all(r["kind"] != "polish" and r["found"] == 0 for r in tail))
    assert more["clean"] or len(whole) == 5
    assert not any(a["kind"] != "polish" and a["found"] == 0 and b["kind"] != "polish" and b["found"] == 0
                   for a, b in itertools.pairwise(more["rounds"][:-1]))  # it stops at the first pair
    # A record of other settings is not continued: the check starts again.
    other = dataclasses.replace(settings, refine_polish=1)
    assert _refine("pid", entry, other, pool, previous=records[0])["rounds"][0] == rounds[0]


def test_verdict_curves_and_claims():
    pts = [{"iae_rad": 3.0, "tv_u_noise_v": 50.0}, {"iae_rad": 2.0, "tv_u_noise_v": 500.0}]
    assert best_under_caps(pts, "iae_rad", caps=(10.0, 100.0, 1e3)) == [None, 3.0, 2.0]
    a = {"union": [None, 1.0, 1.0], "seeds": {"1": [None, 1.0, 1.0], "2": [None, 1.2, 0.9]}}
    b = {"union": [2.0, 1.1, 0.8], "seeds": {"1": [2.0, 1.3, 0.8], "2": [2.0, 1.4, 0.85]}}
    assert claim("x", "y", a, b, 100, 200) == ["not found in 100 evaluations: x", "x", "y"]
    b2 = {"union": [2.0, 1.1, 0.8], "seeds": {"1": [2.0, 1.1, 0.8], "2": [2.0, 1.4, 0.85]}}
    assert claim("x", "y", a, b2, 100, 200)[1] == "seeds disagree"  # x's 1.2 is not below y's 1.1
    doc = {"families": {n: {"front": [{"objectives": {"iae_rad": 1.0, "torque_dip_rad_s": 1.0,
                                                       "tv_u_noise_v": 40.0}}],
                            "evaluations": {"1": 10}, "seed_fronts": {}} for n in ("p", "q")}}
    v = verdict_document(doc)
    assert v["budgets"]["tv_caps_v"] == list(TV_CAPS_V) and v["budgets"]["alpha_floor"] == ALPHA_FLOOR
    assert len(v["verdicts"]["claims"]) == 4 and all(
        c["better"][0] == "not found in 10 evaluations: p, 10 evaluations: q"
        for c in v["verdicts"]["claims"])
    # Caps of 40 V and above hold the one point: the union-only measures are then equal.
    assert v["verdicts"]["curves"]["p"]["iae_rad"]["union"] == [None] + [1.0] * (len(TV_CAPS_V) - 1)
    assert all(c["better"][1] == "seeds disagree" for c in v["verdicts"]["claims"]
               if c["measure"] == "iae_rad")


@pytest.mark.parametrize(("argv", "needle"), [
    (["--seeds", "1", "1"], "seeds [1, 1]; allowed: distinct integers"),
    (["--algorithm", "nsga4"], "algorithm 'nsga4'; allowed: nsga2"),
    (["--population", "2"], "population 2; allowed: an integer >= 4"),
])
def test_fronts_cli_bad_input(argv, needle, capsys, tmp_path):
    assert main(["--out", str(tmp_path / "t.json"), "--checkpoints", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and not (tmp_path / "t.json").exists()


def test_recheck_bound_is_the_clopper_pearson_upper_bound():
    """The re-check's 95 % upper bound on a rate of k in n: for k = 0 it is 1 - 0.05^(1/n)
    (analytic); for k > 0 the p where the binomial P(X <= k) falls to 0.05, found here by
    bisection on math.comb's sum, to 1e-9."""
    import math

    from ehvs_analysis.tuning.refine import _upper_95

    assert _upper_95(0, 400) == pytest.approx(1.0 - 0.05 ** (1 / 400), rel=1e-9)
    for k, n in ((1, 370), (6, 370), (39, 84)):
        lo, hi = 0.0, 1.0
        for _ in range(200):
            p = 0.5 * (lo + hi)
            cdf = sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))
            lo, hi = (p, hi) if cdf > 0.05 else (lo, p)
        assert _upper_95(k, n) == pytest.approx(lo, abs=1e-9), (k, n)
    assert _upper_95(5, 5) == 1.0 and _upper_95(0, 0) is None


def test_a_run_of_some_families_keeps_the_others_and_refuses_other_settings(tmp_path, monkeypatch, pool):
    """run_fronts for pid alone into a tuning.json holding four families: the other three
    entries stay as they were, byte for byte, and the verdicts are
    judged over all four; a file whose other families were tuned with other settings is
    refused in one line before any tuning (a subset run must not lose or mix families)."""
    from pathlib import Path

    from ehvs_analysis.tuning import fronts

    trial = json.loads((Path(__file__).parent / "data" / "tuning-trial.json").read_text())
    s = dataclasses.replace(SMALL, validation_plants=trial["families"]["pid"]["validation"]["plants"],
                            refine_perturbations=0, refine_random=0)
    for e in trial["families"].values():
        e["settings"] = fronts._settings_json(s)
    out = tmp_path / "tuning.json"
    out.write_text(json.dumps(trial))
    pid = {k: v for k, v in trial["families"]["pid"].items() if k not in ("validation", "refinement")}
    calls = []

    def tuned(name, settings, **kw):
        calls.append(name)
        return json.loads(json.dumps(pid))

    monkeypatch.setattr(fronts, "tune_family", tuned)
    fronts.run_fronts(out, families=["pid"], settings=s, checkpoints=tmp_path / "ck", workers=2,
                      min_seeds=1, min_plants=0)
    doc = json.loads(out.read_text())
    assert calls == ["pid"] and set(doc["families"]) == {"pid", "dsc", "adaptive-dsc", "kf-dsc"}
    for n in ("dsc", "adaptive-dsc", "kf-dsc"):
        assert json.dumps(doc["families"][n], sort_keys=True) == json.dumps(trial["families"][n], sort_keys=True)
    assert {tuple(c["families"]) for c in doc["verdicts"]["claims"]} >= {("pid", "dsc"), ("adaptive-dsc", "kf-dsc")}
    assert len(doc["families"]["pid"]["validation"]["front"]) == len(pid["front"])

    trial["families"]["dsc"]["settings"]["population"] = 16
    out.write_text(json.dumps(trial))
    before = out.read_bytes()
    with pytest.raises(ParameterError, match=r"holds dsc tuned with other settings; allowed: ") as err:
        fronts.run_fronts(out, families=["pid"], settings=s, checkpoints=tmp_path / "ck2", workers=2,
                          min_seeds=1, min_plants=0)
    assert "\n" not in str(err.value) and calls == ["pid"] and out.read_bytes() == before
