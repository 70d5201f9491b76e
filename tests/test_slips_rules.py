"""Rules decided on numbers, each tested on cases just on either side of its threshold: a
claim's verdict, the ranking of a sweep's worst rows, the count of a loop's unstable poles.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from ehvs_analysis.analysis.break_points import break_point_loop, break_point_margins
from ehvs_analysis.sweep.worst import worst_rows

DATA = Path(__file__).resolve().parents[1] / "reports" / "data"


def _claims_study():
    """The claims study through its public protocol: the products it reads (`Study.after`)
    read back typed from their JSON, its `compute`, its JSON form."""
    from ehvs_analysis.report.products import json_form, read
    from ehvs_analysis.report.studies import STUDIES

    by_name = {s.name: s for s in STUDIES}
    study = by_name["claims"]

    def claims_study(data):
        done = {n: read(by_name[n].product, data[n]) for n in study.after}
        return json_form(study.compute(None, done))

    return claims_study


@pytest.fixture(scope="module")
def committed():
    return {p.stem: json.loads(p.read_text()) for p in DATA.glob("*.json")}


ADAPTIVE = "The adaptive law takes the torque change in."


def _verdict(data, claim: str) -> str:
    (c,) = [c for c in _claims_study()(data)["claims"] if c["claim"] == claim]
    return c["verdict"]


def _torque_segment(data, run):
    return next(s for s in data["metrics"][run]["segments"] if s["kind"] == "torque")


@pytest.mark.parametrize(("ratio", "verdict"), [
    (0.0, "holds"), (0.099, "holds"), (-0.099, "holds"), (0.101, "does not hold"),
    (-0.101, "does not hold"), (0.5, "does not hold"), (0.99, "does not hold"),
    (1.5, "does not hold"),
])
def test_adaptive_claim_needs_a_tenth_of_dscs_steady_error(committed, ratio, verdict):
    """The rule: the adaptive steady speed error at most a tenth of non-adaptive DSC's."""
    data = copy.deepcopy(committed)
    dsc = _torque_segment(data, "torque-step/dsc.mcap")["steady_state_error_rad_s"]
    assert abs(dsc) > 0.1  # DSC's boundary-layer offset, 0.154 rad/s
    _torque_segment(data, "torque-step/adaptive-dsc.mcap")["steady_state_error_rad_s"] = (
        ratio * dsc)
    assert _verdict(data, ADAPTIVE) == verdict


@pytest.mark.parametrize(("edit", "verdict"), [
    pytest.param({"final_torque_hat_nm": -1.4 + 0.0139}, "holds", id="0.99pct-above"),
    pytest.param({"final_torque_hat_nm": -1.4 - 0.0139}, "holds", id="0.99pct-below"),
    pytest.param({"final_torque_hat_nm": -1.4 + 0.0141}, "does not hold", id="1.01pct-above"),
    pytest.param({"final_torque_hat_nm": -1.4 - 0.0141}, "does not hold", id="1.01pct-below"),
    pytest.param({"final_torque_hat_nm": None}, "does not hold", id="no-estimate"),
    pytest.param({"time_to_5pct_s": None}, "does not hold", id="never-within-5pct"),
])
def test_adaptive_claim_needs_the_estimate_within_1_pct(committed, edit, verdict):
    data = copy.deepcopy(committed)
    data["torque_learning"]["adaptive-dsc"].update(edit)
    assert _verdict(data, ADAPTIVE) == verdict


def test_the_committed_numbers_are_on_the_holding_side(committed):
    assert _verdict(committed, ADAPTIVE) == "holds"


# --- The worst rows of a sweep ---

def _table(rows):
    cols = ("sample", "controller", "status", "iae", "seg0.iae")
    return pa.table({c: [r[i] if i < len(r) else 1.0 for r in rows] for i, c in enumerate(cols)})


def test_worst_rows_rank_failed_first_then_by_iae_and_leave_invalid_out():
    nan = math.nan
    table = _table([
        (0, "pid", "ok", 1.0), (1, "pid", "failed", 0.5), (2, "pid", "failed", 2.0),
        (3, "pid", "ok", 3.0), (4, "pid", "invalid", nan), (5, "pid", "ok", 3.0),
        (6, "pid", "failed", nan), (7, "pid", "ok", 2.999), (8, "pid", "failed", 0.5),
        (0, "dsc", "ok", 0.1), (1, "dsc", "ok", 0.2), (2, "dsc", "invalid", nan),
    ])
    worst = worst_rows(table, 10)
    assert {c: [r["sample"] for r in rs] for c, rs in worst.items()} == {
        # failed, by IAE (a NaN one as the largest), ties to the lower sample; then the rest
        "pid": [6, 2, 1, 8, 3, 5, 7, 0],
        "dsc": [1, 0],
    }
    assert [r["sample"] for r in worst_rows(table, 2)["pid"]] == [6, 2]
    assert [r["sample"] for r in worst_rows(table, 1)["dsc"]] == [1]
    assert all(not k.startswith("seg") for r in worst["pid"] for k in r)


def test_worst_rows_docstring_says_what_the_ranking_does():
    from ehvs_analysis.sweep import worst

    doc = " ".join(worst.__doc__.split())
    assert "each group by largest ``iae`` first" in doc  # failed rows too, not by sample
    assert "a NaN counts as the largest" in doc and "Ties go to the lower sample" in doc


# --- Open-loop unstable poles: outside the unit circle by more than round-off ---


def _outside(loop, tol: float) -> int:
    return int(np.sum(np.abs(np.linalg.eigvals(np.asarray(loop.A))) > 1.0 + tol))


@pytest.mark.parametrize("controller", ["pid", "dsc"])
def test_unstable_pole_count_is_the_poles_outside_the_circle(controller):
    r = break_point_margins(controller)
    for bp, n in r.open_loop_unstable_poles.items():
        loop = break_point_loop(controller, bp)
        # The PI's integrator sits on the circle (|z| = 1 to round-off): not unstable.
        assert n == _outside(loop, 1e-6), bp
        on_circle = int(np.sum(np.abs(np.abs(np.linalg.eigvals(np.asarray(loop.A))) - 1) < 1e-6))
        if controller == "pid":
            assert n == 0 and on_circle >= 1, bp
    if controller == "dsc":
        assert r.open_loop_unstable_poles["pressure-sensor"] > 0
        assert r.open_loop_unstable_poles["plant-input"] == 0
