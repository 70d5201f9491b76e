"""A resumed sweep computes exactly the blocks that are not committed whole, counts them,
and ends with the rows of a sweep that ran at once; every row is what `simulate` and
`compute_metrics` give for its configuration, to the bit, segment by segment.

The sweep is stopped by its own ``on_commit`` callback raising (as a signal would stop
it between two commits), then run again with the same spec.
"""

from __future__ import annotations

import math
import shutil

import pytest
from test_sweep import same_rows  # equal to the bit, NaN included

from ehvs_analysis import simulate
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import parse_spec
from ehvs_analysis.sweep.worst import row_values

pytestmark = pytest.mark.xdist_group("slips-resume")

# 10 plants x 2 controllers in blocks of 3 plants: 4 blocks of 6, 6, 6 and 2 rows. Two
# reference steps and a torque step: three segments of each kind the metrics know.
SPEC = {
    "scenario": "torque-step", "controllers": ["pid", "dsc"], "samples": 10, "seed": 4242,
    "method": "random", "block_size": 3,
    "set": {"scenario.duration_s": 0.3, "scenario.reference_steps": "0:40,0.1:30",
            "scenario.torque_steps": "0:-0.7,0.2:-1.4"},
    "vary": {"plant.bulk_modulus_pa": {"dist": "uniform", "low": 2.45e8, "high": 4.55e8},
             "pid.kp": {"dist": "lognormal", "median": 0.1725, "sigma": 0.3},
             "dsc.k1_rad_s2": {"dist": "uniform", "low": 3000.0, "high": 5000.0}},
}
ROWS = {0: 6, 1: 6, 2: 6, 3: 2}  # rows of each block


class Stop(Exception):
    """Raised by on_commit to stop a sweep between two commits."""


@pytest.fixture(scope="module")
def spec():
    return parse_spec(SPEC)


@pytest.fixture(scope="module")
def whole(spec, tmp_path_factory):
    """The sweep run at once."""
    res = run_sweep(spec, tmp_path_factory.mktemp("whole"), workers=1, progress=None)
    assert res.ran == spec.runs == 20
    return res.table


def _stopped(spec, out, at: int):
    """Run into ``out`` and stop once ``at`` or more runs are committed."""
    def stop(done: int, total: int) -> None:
        if done >= at:
            raise Stop(done)

    with pytest.raises(Stop):
        run_sweep(spec, out, workers=1, progress=None, on_commit=stop)
    assert not (out / "results.parquet").exists()


@pytest.fixture(scope="module")
def committed(spec, tmp_path_factory):
    """A sweep stopped once every run is committed, not yet joined (made once: each test
    that needs one works on its own copy, `_copy`)."""
    out = tmp_path_factory.mktemp("committed") / "out"
    _stopped(spec, out, at=spec.runs)
    return out


def _copy(committed, tmp_path):
    """A copy of the ``committed`` sweep's folder to resume (or damage, then resume)."""
    return shutil.copytree(committed, tmp_path / "out")


def _resume(spec, out):
    """Run again; return the result and the runs it found committed when it started."""
    seen: list[int] = []
    res = run_sweep(spec, out, workers=1, progress=None,
                    on_commit=lambda done, total: seen.append(done))
    return res, seen[0]


def test_every_row_is_simulate_and_compute_metrics_to_the_bit(spec, whole):
    rows = whole.to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 20
    for row in rows:
        run = simulate(config=spec.config(row["controller"], row_values(spec, row)))
        m = compute_metrics(run)
        assert {"iae", "ise", "itae", "u_total_variation_v", "final_error_pct"} <= set(row)
        for name, want in vars(m).items():
            if name in row and isinstance(want, float):
                got = row[name]
                assert got == want or (math.isnan(got) and math.isnan(want)), (
                    row["sample"], row["controller"], name, got, want)
        assert [s.kind for s in m.segments] == ["reference", "reference", "torque"]
        for i, seg in enumerate(m.segments):
            assert row[f"seg{i}.kind"] == seg.kind
            assert {f"seg{i}.{k}" for k in ("rise_time_s", "overshoot_pct", "settling_time_s",
                                            "steady_state_error_rad_s")} <= set(row)
            for name, want in vars(seg).items():
                if name == "kind" or f"seg{i}.{name}" not in row:
                    continue
                got = row[f"seg{i}.{name}"]
                assert got == want or (math.isnan(got) and math.isnan(want)), (
                    row["sample"], row["controller"], i, name, got, want)


def test_the_second_reference_step_is_measured_from_the_first_reference(spec, whole):
    # The step of segment 1 is 30 - 40 rad/s whatever the speed was at 0.1 s.
    steps = whole.column("seg1.step_rad_s").to_pylist()
    assert steps == [-10.0] * 20
    assert whole.column("seg0.step_rad_s").to_pylist() == [40.0] * 20


def test_a_resume_after_the_last_commit_computes_nothing(spec, whole, committed, tmp_path):
    out = _copy(committed, tmp_path)  # every block committed, not yet joined
    res, found = _resume(spec, out)
    assert found == spec.runs
    assert res.ran == 0, "a committed block was computed again"
    assert same_rows(res.table, whole)


def test_a_resume_computes_only_the_blocks_not_committed(spec, whole, tmp_path):
    _stopped(spec, tmp_path, at=6)
    res, found = _resume(spec, tmp_path)
    assert 6 <= found < spec.runs
    assert res.ran == spec.runs - found
    assert same_rows(res.table, whole)


@pytest.mark.parametrize("block", [1, 3])
def test_a_missing_block_is_computed_and_counted(spec, whole, committed, tmp_path, block):
    out = _copy(committed, tmp_path)
    (out / "blocks" / f"block-{block:06d}.parquet").unlink()
    res, found = _resume(spec, out)
    assert found == spec.runs - ROWS[block]
    assert res.ran == ROWS[block]
    assert same_rows(res.table, whole)


@pytest.mark.parametrize(("block", "damage"), [(1, "truncated"), (3, "truncated"),
                                               (0, "garbage"), (2, "empty")])
def test_a_damaged_committed_block_is_computed_again_and_counted(spec, whole, committed,
                                                                 tmp_path, block, damage):
    out = _copy(committed, tmp_path)
    path = out / "blocks" / f"block-{block:06d}.parquet"
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x00" * len(data),
                      "empty": b""}[damage])
    res, found = _resume(spec, out)
    assert found == spec.runs - ROWS[block], "the damaged block was taken as committed"
    assert res.ran == ROWS[block]
    assert same_rows(res.table, whole)
