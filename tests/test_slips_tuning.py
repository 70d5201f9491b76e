"""The tuning front keeps its spread when pruned, and a checkpoint is replayed only when it
was written by this code with these settings and replays exactly.

The optimizer runs on a cheap stand-in evaluation passed as its executor (`tune`'s
``executor`` takes any object with ``map``), so no closed loop is simulated.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehvs_analysis.errors import EhvsError
from ehvs_analysis.tuning import CONSTRAINTS, FAMILIES, OBJECTIVES, tune
from ehvs_analysis.tuning.optimizer import front_of

FEASIBLE = dict.fromkeys(CONSTRAINTS, -1.0)


def _row(s: float, *, feasible: bool = True, name: str = "pid.kp") -> dict:
    """An evaluation on a trade-off along s: f1 and f3 grow with it, f2 and f4 fall."""
    f = [10.0**s, 10.0 ** (1.0 - s), 10.0 ** (2.0 * s), 10.0 ** (1.0 - s) / 2.0]
    cons = FEASIBLE if feasible else {**FEASIBLE, next(iter(CONSTRAINTS)): 1.0}
    return {"gains": {name: s}, "objectives": dict(zip(OBJECTIVES, f, strict=True)),
            "constraints": cons}


def _kept(points) -> list[float]:
    return [round(math.log10(p.objectives[next(iter(OBJECTIVES))]), 9) for p in points]


def test_pruning_drops_the_most_crowded_points_and_keeps_the_extremes():
    spread = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    rows = [_row(s) for s in [0.41, *spread, 0.42]]
    assert _kept(front_of(rows, 6)) == spread
    assert _kept(front_of(rows, 8)) == sorted([*spread, 0.41, 0.42])  # nothing to prune
    # Pruning one at a time, the distances recomputed: of a tight pair, one goes first.
    assert _kept(front_of([_row(s) for s in (0.0, 0.5, 0.51, 1.0)], 3)) in (
        [0.0, 0.5, 1.0], [0.0, 0.51, 1.0])


def test_pruning_keeps_an_even_spread_of_a_dense_front():
    rng = np.random.default_rng(77)
    s = np.concatenate([[0.0, 1.0], rng.uniform(0.0, 0.3, 40), rng.uniform(0.3, 1.0, 8)])
    kept = _kept(front_of([_row(float(x)) for x in s], 10))
    assert kept[0] == 0.0 and kept[-1] == 1.0 and len(kept) == 10
    # The crowded third loses points: it keeps no more than its share plus two.
    assert sum(k < 0.3 for k in kept) <= 5, kept
    assert np.max(np.diff(kept)) < 0.25, kept


def test_pruning_measures_crowding_per_decade():
    """Objectives spanning three decades, points even in their log: pruning keeps them even
    in the log (on the raw values the middle would look crowded and be emptied)."""
    keys = list(OBJECTIVES)

    def row(s: float) -> dict:
        r = _row(s)
        r["objectives"] = dict(zip(keys, [1e3**s, 1e3 ** (1 - s), 1e3**s, 1e3 ** (1 - s)],
                                   strict=True))
        return r

    kept = [k / 3.0 for k in _kept(front_of([row(x) for x in np.linspace(0.0, 1.0, 13)], 7))]
    assert len(kept) == 7 and kept[0] == 0.0 and kept[-1] == pytest.approx(1.0)
    assert np.max(np.diff(kept)) <= 0.25 + 1e-9, kept


def test_the_front_is_the_feasible_non_dominated_evaluations_once():
    rows = [_row(0.0), _row(0.5), _row(1.0), _row(0.5), _row(0.3, feasible=False)]
    worse = {k: 10.0 * v for k, v in _row(0.5)["objectives"].items()}
    rows.append({**_row(0.5), "gains": {"pid.kp": 9.0}, "objectives": worse})  # dominated
    assert _kept(front_of(rows, 48)) == [0.0, 0.5, 1.0]


# --- Checkpoints: replayed only when they are this code's, these settings', and replay ---


class ToyExecutor:
    """A cheap stand-in for the evaluations: a two-objective trade-off of the gains."""

    calls = 0

    def map(self, fn, items):
        for family, gains in items:
            ToyExecutor.calls += 1
            x = [math.log10(gains[b.name] / b.low) / math.log10(b.high / b.low)
                 for b in FAMILIES[family]]
            f1, f2 = x[0], 1.0 - math.sqrt(x[0]) + sum(x[1:])
            yield {"objectives": dict(zip(OBJECTIVES, [f1, f2, f1 + x[1], f2], strict=True)),
                   "constraints": dict(zip(CONSTRAINTS, [0.0, x[1] - 0.9, -1.0], strict=True))}


def _checkpoint(tmp_path):
    ck = tmp_path / "ck.json"
    tune("pid", generations=2, population=8, seed=3, executor=ToyExecutor(), checkpoint=ck)
    return ck, json.loads(ck.read_text())


def test_a_checkpoint_of_this_code_replays_without_evaluating(tmp_path):
    ck, _ = _checkpoint(tmp_path)
    before = ToyExecutor.calls
    again = tune("pid", generations=2, population=8, seed=3, executor=ToyExecutor(),
                 checkpoint=ck)
    assert ToyExecutor.calls == before and again.replayed_generations == 2
    fresh = tune("pid", generations=2, population=8, seed=3, executor=ToyExecutor())
    assert again.points == fresh.points


def _edits():
    def header(key, value):
        def edit(doc):
            doc["header"][key] = value
        return edit

    def gains(doc):
        row = doc["generations"][0][1]
        name = next(iter(row["gains"]))
        row["gains"][name] = row["gains"][name] * 1.5

    def later_gains(doc):
        row = doc["generations"][1][-1]
        name = next(iter(row["gains"]))
        row["gains"][name] = row["gains"][name] * 1.5

    return {
        "other code": (header("code", "0" * 16), "other settings"),
        "another evaluation": (header("evaluation", "0" * 16), "other settings"),
        "another version": (header("package_version", "0.0.0"), "other settings"),
        "other bounds": (header("bounds", {}), "other settings"),
        "another seed": (header("seed", 4), "other settings"),
        "gains that do not replay": (gains, "does not replay"),
        "a later generation that does not replay": (later_gains, "does not replay"),
    }


@pytest.mark.parametrize("what", list(_edits()))
def test_a_foreign_checkpoint_is_refused_and_kept(tmp_path, what):
    edit, match = _edits()[what]
    ck, doc = _checkpoint(tmp_path)
    edit(doc)
    ck.write_text(json.dumps(doc))
    text = ck.read_text()
    with pytest.raises(EhvsError, match=match) as info:
        tune("pid", generations=3, population=8, seed=3, executor=ToyExecutor(), checkpoint=ck)
    assert "\n" not in str(info.value)
    assert ck.read_text() == text  # not overwritten by what a foreign replay would give


def test_a_checkpoint_that_is_not_one_is_refused(tmp_path):
    ck = tmp_path / "ck.json"
    for text in ("{not json", "[]", json.dumps({"generations": []})):
        ck.write_text(text)
        with pytest.raises(EhvsError, match="checkpoint"):
            tune("pid", generations=1, population=8, seed=3, executor=ToyExecutor(),
                 checkpoint=ck)
        assert ck.read_text() == text


def test_a_checkpoint_written_by_other_code_is_refused(tmp_path, monkeypatch):
    """Other code: the library's sources differ (their fingerprint, `code_fingerprint`)."""
    from ehvs_analysis.tuning import optimizer

    ck, _ = _checkpoint(tmp_path)
    assert optimizer.checkpoint_matches(ck, "pid", 8, 3)
    text = ck.read_text()
    monkeypatch.setattr(optimizer, "code_fingerprint", lambda: "f" * 16)
    assert not optimizer.checkpoint_matches(ck, "pid", 8, 3)
    with pytest.raises(EhvsError, match="other settings"):
        tune("pid", generations=3, population=8, seed=3, executor=ToyExecutor(), checkpoint=ck)
    assert ck.read_text() == text
