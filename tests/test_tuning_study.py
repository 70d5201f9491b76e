"""The report's tuning study: its section and figures from a small multi-seed document of the
study's shape (tests/data, two seeds, 8 individuals, 16 held-out plants), its numbers against
the document read independently, and the committed reports/data/tuning.json held to the
issue's checks (skipped while that file is the single-seed one)."""

import json
import statistics
from pathlib import Path

import numpy as np
import pytest

from ehvs_analysis.errors import EhvsError
from ehvs_analysis.report.products import json_form, read, rounded
from ehvs_analysis.report.studies import tuning_study as ts
from ehvs_analysis.report.studies.base import Page, Runs
from ehvs_analysis.report.studies.tuning_inputs import outcomes_of, read_tuning
from ehvs_analysis.tuning import OBJECTIVES

DATA = Path(__file__).parent / "data"
COMMITTED = Path(__file__).parents[1] / "reports" / "data" / "tuning.json"


def _data_dir(tmp_path: Path, edit=None, edit_assessments=None, edit_recheck=None) -> Path:
    """A data folder with the trial document, its assessments and its re-check (edited by
    ``edit(doc)``, ``edit_assessments(doc)``, ``edit_recheck(doc)``)."""
    d = tmp_path / "data"
    d.mkdir()
    for name, target, change in (("tuning-trial.json", "tuning.json", edit),
                                 ("tuning_assessments-trial.json", "tuning_assessments.json",
                                  edit_assessments),
                                 ("tuning_recheck-trial.json", "tuning_recheck.json", edit_recheck)):
        doc = json.loads((DATA / name).read_text())
        if change is not None:
            change(doc)
        (d / target).write_text(json.dumps(doc))
    return d


def _study_and_text(tmp_path: Path, edit=None, render=True, edit_assessments=None):
    """The study written and read back as the pipeline does, its section (None unless
    ``render``: the figures take seconds) and the document."""
    d = _data_dir(tmp_path, edit, edit_assessments)
    study = ts.compute(Runs([], tmp_path / "runs", d), {})
    form = rounded(json_form(study))
    back = read(ts.TuningStudy, form)
    assert rounded(json_form(back)) == form
    page = Page(runs_dir=tmp_path / "runs", data_dir=d, out_dir=tmp_path / "out", products={})
    text = ts.section(back, page) if render else None
    return back, text, json.loads((d / "tuning.json").read_text())


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The trial document's study, section and document, rendered once for the module."""
    tmp = tmp_path_factory.mktemp("tuning-study")
    return tmp, *_study_and_text(tmp)


def test_section_renders_every_figure_and_says_what_it_rests_on(rendered):
    tmp_path, _, text, doc = rendered
    for name in ("tuning-fronts", "tuning-convergence", "tuning-verdicts", "tuning-held-out"):
        png = tmp_path / "out" / "figures" / f"{name}.png"
        assert png.stat().st_size > 10_000 and f"(figures/{name}.png)" in text
    pid = doc["families"]["pid"]
    n_eval = sum(pid["evaluations"].values())
    assert n_eval == 96
    assert f"2 seeds, {n_eval} evaluations, tuned on {pid['plants']['tuned_on']} plants" in text
    assert "on 16 held-out plants" in text and "5 fresh noise seeds (11, 12, 13, 14, 15" in text
    assert "TV(u) caps of 30, 100, 300, 1,000, 3,000, 10,000, 30,000, 100,000 V" in text
    assert text.count("`ehvs_analysis.tuning.budgets`") == 1  # the budgets, stated once
    assert f"not found in {n_eval} evaluations" in text and "seeds disagree" in text
    assert "smsemoa 0.381 against nsga2 0.341" in text and "The fronts here ran: pid nsga2" in text
    assert "not a measure of speed" in text and "settling" in text
    for stale in ("cannot be had", "stands for speed", "winning point exists", "STUDY_SEED"):
        assert stale not in text
    # The proposals' held-out check is in the table, from the assessments file.
    a = json.loads((DATA / "tuning_assessments-trial.json").read_text())
    worst = a["dsc"]["proposal_held_out"]["objectives"]["worst_iae_rad"]
    assert f"| dsc | proposed | {worst:.3g} |" in text


def test_search_and_out_of_sample_numbers_are_the_documents(rendered):
    _, study, _, doc = rendered
    for name, e in doc["families"].items():
        s = study.families[name].search
        assert s.evaluations == sum(e["evaluations"].values())
        assert s.converged == list(e["stopped"].values()).count("converged")
        assert s.front_size == len(e["front"]) == len(e["validation"]["front"])
        assert s.plants_added == s.tuned_on - 16
        np.testing.assert_allclose(s.hypervolume, e["hypervolume"], rtol=1e-3)
        o = study.families[name].out_of_sample
        held = [v["objectives"] for v in e["validation"]["front"]]
        ratios = [h["worst_iae_rad"] / p["objectives"]["worst_iae_rad"]
                  for h, p in zip(held, e["front"], strict=True)]
        np.testing.assert_allclose(o.moves["worst_iae_rad"],
                                   [min(ratios), statistics.median(ratios), max(ratios)], rtol=1e-3)
        # The paper cases are noise-free on the nominal plant: they repeat out of sample.
        np.testing.assert_allclose(o.moves["iae_rad"], [1.0, 1.0, 1.0], rtol=1e-4)
        assert o.failing_points == sum(1 for h in held if h["failed_plants"] > 0)
        assert o.most_failed == max(int(h["failed_plants"]) for h in held)
        assert o.outcome_points is None  # the trial document records no outcomes


def _band(curve, k):
    vals = [v[k] for v in curve["seeds"].values()]
    return None if any(v is None for v in vals) else (min(vals), max(vals))


def test_a_seeded_claim_holds_only_where_every_seed_agrees(rendered):
    """Each verdict of a claim on a tuned measure, read again from the stored curves: holds
    where the better family's worst seed beats the other's best, does not hold the other way
    round, seeds disagree where the bands overlap, not found where a family has no point."""
    _, study, _, doc = rendered
    curves = doc["verdicts"]["curves"]
    checked = set()
    for c in study.claims:
        if not c.seeded:
            assert all(v.startswith(("not found", "holds on the union", "does not hold on the union",
                                     "equal on the union")) for v in c.verdicts)
            continue
        cw, cb = curves[c.worse][c.measure], curves[c.better][c.measure]
        for k, verdict in enumerate(c.verdicts):
            if cw["union"][k] is None or cb["union"][k] is None:
                missing = [f for f, cur in ((c.worse, cw), (c.better, cb)) if cur["union"][k] is None]
                assert verdict.startswith("not found in 96 evaluations") and all(
                    m in verdict for m in missing)
                continue
            bw, bb = _band(cw, k), _band(cb, k)
            expected = ("seeds disagree" if bw is None or bb is None else
                        "holds" if bb[1] < bw[0] else "does not hold" if bw[1] < bb[0]
                        else "seeds disagree")
            assert verdict == expected, (c.claim, k)
            checked.add(verdict)
    assert {"holds", "does not hold", "seeds disagree"} <= checked


@pytest.mark.parametrize("inside", [False, True])
def test_outcome_counts_beside_or_inside_the_objectives(tmp_path, inside):
    def add(doc):
        for e in doc["families"].values():
            for v in e["validation"]["front"]:
                n = int(v["objectives"]["failed_plants"])
                counts = {"tracks": 16 - n, "offset": n // 2, "stall": n - n // 2,
                          "limit-cycle": 0}
                (v["objectives"] if inside else v)["outcomes"] = counts

    study, text, doc = _study_and_text(tmp_path, add, render=not inside)
    for name, e in doc["families"].items():
        o = study.families[name].out_of_sample
        counts = [outcomes_of(v) for v in e["validation"]["front"]]
        assert o.outcome_runs["stall"] == sum(c["stall"] for c in counts)
        assert o.outcome_points["offset"] == sum(1 for c in counts if c["offset"] > 0)
        assert o.outcome_runs["tracks"] + o.outcome_runs["offset"] + o.outcome_runs["stall"] \
            == 16 * len(counts)
    if text is not None:
        assert "Outcomes of the held-out runs" in text and "| dsc | stall |" in text
        assert "| limit-cycle |" not in text  # an outcome no run had


def test_a_candidate_that_fails_out_of_sample_is_not_proposed(tmp_path):
    def fail(a):
        a["kf-dsc"].update(proposed=False, held_out_check="held-out failed plants 3 vs 0 (worse)")

    def cap(doc):
        doc["families"]["pid"]["front_found"] = 345
        for e in doc["families"].values():
            e["settings"]["front_points"] = 200

    study, text, _ = _study_and_text(tmp_path, cap, render=True, edit_assessments=fail)
    assert study.families["dsc"].proposal.proposed and not study.families["kf-dsc"].proposal.proposed
    assert "- **dsc** (2 seeds, 96 evaluations, tuned on 24 plants): proposed (not switched)" in text
    assert ("- **kf-dsc** (2 seeds, 96 evaluations, tuned on 24 plants): nothing is proposed, "
            "since the front point dominating today's default by most does not hold out of "
            "sample (`dsc.k1_rad_s2=") in text
    assert "Held-out check: held-out failed plants 3 vs 0 (worse)." in text
    assert "| kf-dsc | candidate, not proposed |" in text
    assert "| 42 of 345 |" in text and "kept whole up to 200 points" in text


def test_the_recheck_table_is_the_recheck_files(rendered):
    """Every family's re-check row in the section, read from the trial re-check file itself."""
    text = rendered[2]
    rc = json.loads((DATA / "tuning_recheck-trial.json").read_text())
    assert "### The check again, with fresh seeds" in text
    assert "seeds no refinement round used (7001, 7002, 7003, 7004" in text
    for name, e in rc.items():
        cells = []
        for row in e["rows"]:
            bound = f"{100 * row['rate_upper_95']:.2g}" if row["rate_upper_95"] is not None else None
            cells.append(f"{row['found']} of {row['candidates']} ({row['beaten']}; {bound} %)")
        assert f"| {name} | {e['front']} | " + " | ".join(cells) + " |" in text, name
    # the trial's fronts are far from converged: the section says the check does not hold
    assert any(r["found"] for e in rc.values() for r in e["rows"] if r["sigma"] == 0.05)
    assert "the fronts are not converged to 1 % in every objective" in text


def test_a_recheck_of_another_front_is_refused_in_one_line(tmp_path):
    def stale(doc):
        doc["pid"]["front_of"] = "0" * 16

    d = _data_dir(tmp_path, edit_recheck=stale)
    with pytest.raises(EhvsError, match=r"tuning_recheck\.json checked another pid front") as err:
        ts.compute(Runs([], tmp_path / "runs", d), {})
    assert "\n" not in str(err.value)
    (d / "tuning_recheck.json").unlink()
    with pytest.raises(EhvsError, match=r"missing or unreadable.*--recheck-only"):
        ts.compute(Runs([], tmp_path / "runs", d), {})


def test_an_old_single_seed_document_is_refused_in_one_line(tmp_path):
    (tmp_path / "tuning.json").write_text(json.dumps(
        {"families": {"pid": {"front": [], "bounds": {}, "objectives": list(OBJECTIVES)}}}))
    with pytest.raises(EhvsError, match=r"not a multi-seed tuning\.json .*nox -s tune") as err:
        read_tuning(tmp_path)
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------------------
# The committed study (it bites once reports/data/tuning.json is the multi-seed document).

def _committed():
    doc = json.loads(COMMITTED.read_text())
    if not all("seeds" in e for e in doc["families"].values()):
        pytest.skip("reports/data/tuning.json is the single-seed study (no 'seeds'): nox -s tune")
    return doc


def test_committed_document_has_the_issues_shape_and_budgets():
    from ehvs_analysis.tuning.budgets import ALPHA_FLOOR, FAIL_PCT, TV_CAPS_V
    from ehvs_analysis.tuning.convergence import nondominated_mask
    from ehvs_analysis.tuning.fronts import check_document

    doc = _committed()
    assert check_document(doc, min_seeds=5, min_plants=1000) == []
    assert doc["budgets"] == {"tv_caps_v": list(TV_CAPS_V), "alpha_floor": ALPHA_FLOOR,
                              "fail_pct": FAIL_PCT}
    for e in doc["families"].values():
        f = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in e["front"]])
        # No front point dominates another (pairwise, independent of nondominated_mask too).
        le = np.all(f[:, None, :] <= f[None, :, :], axis=2) & np.any(f[:, None, :] < f[None, :, :], axis=2)
        assert not le.any() and nondominated_mask(f).all()


@pytest.mark.slow(cost_s=40)
def test_committed_front_points_reevaluate_and_no_cheap_improvement_is_left():
    """Three points per family re-run on the family's stored plant set give their stored
    objectives; the refinement's finds are on the front (or dominated by it); and 8 random
    in-bounds gain sets (seed printed) beat no front point by 1 % in every objective."""
    from ehvs_analysis.tuning.plants import PlantsJob, plants_from_json
    from ehvs_analysis.tuning.refine import cheap_improvements

    doc = _committed()
    seed = 20261218
    print(f"random candidates' seed: {seed}")
    for name, e in doc["families"].items():
        job = PlantsJob(plants_from_json(e["plants"]["set"]))
        front = e["front"]
        for i in sorted({0, len(front) // 2, len(front) - 1}):
            got = job((name, front[i]["gains"]))
            assert all(v <= 0.0 for v in got["constraints"].values()), (name, i)
            np.testing.assert_allclose([got["objectives"][k] for k in OBJECTIVES],
                                       [front[i]["objectives"][k] for k in OBJECTIVES],
                                       rtol=1e-9, err_msg=f"{name} front point {i}")
        f = np.array([[p["objectives"][k] for k in OBJECTIVES] for p in front])
        on_front = {json.dumps(p["gains"], sort_keys=True) for p in front}
        for c in e.get("refinement", {}).get("found", []):
            g = np.array([c["objectives"][k] for k in OBJECTIVES])
            assert json.dumps(c["gains"], sort_keys=True) in on_front or bool(
                np.any(np.all(f <= g, axis=1))), (name, c["gains"])
        found = cheap_improvements(name, front, job, perturbations=0, random=8, seed=seed)
        assert found == [], (name, seed, found)


@pytest.mark.slow(cost_s=10)
def test_committed_recheck_rederives_its_finds():
    """The committed re-check (tuning_recheck.json) is of the committed fronts, and its finds
    at the refinement's step come back: each family's first two finds' parents and the first
    front point without a find, their candidates drawn again with the row's seed and run on
    the tuning plants, give exactly the recorded finds (gains, objectives, beaten points)."""
    from ehvs_analysis.report.studies.tuning_inputs import front_key, read_recheck
    from ehvs_analysis.tuning.plants import PlantsJob, plants_from_json
    from ehvs_analysis.tuning.refine import _drawn, _objective_rows, _vector, dominates_by

    doc = _committed()
    rc = read_recheck(COMMITTED.parent)
    assert set(rc) == set(doc["families"])
    for name, e in doc["families"].items():
        r = rc[name]
        assert r["front_of"] == front_key(e["front"]) and r["front"] == len(e["front"])
        assert [x["sigma"] for x in r["rows"]] == [0.01, 0.02, 0.05, None]
        row = r["rows"][2]
        per = r["perturbations"]
        cands = _drawn(name, [p["gains"] for p in e["front"]], perturbations=per, random=0,
                       sigma=0.05, seed=row["seed"])
        parents = {f["parent"] for f in row["finds"][:2]}
        parents.add(next(i for i in range(len(e["front"])) if i not in {f["parent"] for f in row["finds"]}))
        job = PlantsJob(plants_from_json(e["plants"]["set"]))
        ff = _objective_rows(e["front"])
        got = []
        for _, g, parent in cands:
            if parent not in parents:
                continue
            res = job((name, g))
            if all(v <= 0.0 for v in res["constraints"].values()):
                beats = [i for i in range(len(ff)) if dominates_by(_vector(res["objectives"]), ff[i])]
                if beats:
                    got.append((parent, json.dumps(g, sort_keys=True), beats))
        want = [(f["parent"], json.dumps(f["gains"], sort_keys=True), f["beats"])
                for f in row["finds"] if f["parent"] in parents]
        assert got == want, name


def test_the_files_beside_tuning_json_keep_the_families_a_run_did_not_tune(tmp_path):
    """After a run of pid alone, the assessments and the re-check are made for pid (and for any
    family the old file lacks) and the other families' entries are kept as they were."""
    from ehvs_analysis.report.tune import _write_beside

    path = tmp_path / "tuning_recheck.json"
    path.write_text(json.dumps({"pid": {"old": 1}, "dsc": {"old": 2}}))
    made = []

    def make(doc, **kw):
        made.append(sorted(doc["families"]))
        return {n: {"new": n} for n in doc["families"]}

    doc = {"families": {"pid": {}, "dsc": {}, "kf-dsc": {}}}
    _write_beside(path, doc, ["pid"], make)
    assert made == [["kf-dsc", "pid"]]
    assert json.loads(path.read_text()) == {"pid": {"new": "pid"}, "dsc": {"old": 2},
                                            "kf-dsc": {"new": "kf-dsc"}}


def test_the_refinement_line_says_how_many_clean_rounds_in_a_row_it_asked(rendered):
    import dataclasses

    from ehvs_analysis.report.studies.tuning_section import _refinement_lines

    study = rendered[1]
    fam = study.families["pid"]
    base = dataclasses.replace(fam.refinement, kinds=("sweep", "polish", "verify", "verify"),
                               rounds=(3, 1, 0, 0), found=4, clean_rounds=2)
    for r, want in ((dataclasses.replace(base, clean=True),
                     "The last 2 rounds over the whole front found none: the check passes on its own rounds"),
                    (dataclasses.replace(base, rounds=(3, 1, 0, 1), clean=False),
                     "It asks 2 whole-front rounds in a row to find none; the last 2 found 0, 1: the check does not pass."),
                    (dataclasses.replace(base, clean=True, clean_rounds=1),
                     "The last round over the whole front found none: the check passes on its own rounds")):
        s2 = dataclasses.replace(study, families={**study.families, "pid": dataclasses.replace(fam, refinement=r)})
        text = "\n".join(_refinement_lines(s2, ["pid"]))
        assert want in text, text
