"""Sweep blocks are written by the workers that ran them: the client records checksums only.

A worker places its block under the running sweep's token (`store.place_block`); a worker
that cannot see the folder hands the bytes back and the client places them; a sweep that
stops removes the blocks placed but not recorded. Rows are the same bits either way.
"""

import hashlib
import os

import pyarrow as pa
import pytest
from test_sweep import SPEC, same_rows

from ehvs_analysis.sweep import runner
from ehvs_analysis.sweep.runner import run_sweep
from ehvs_analysis.sweep.spec import load_spec
from ehvs_analysis.sweep.store import (
    SweepStore,
    block_path,
    encode_block,
    place_block,
)

pytestmark = pytest.mark.xdist_group("sweep")


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "sweep.toml"
    path.write_text(SPEC.format(method="random").replace("samples = 40", "samples = 24"))
    return load_spec(path)


@pytest.fixture(scope="module")
def reference(spec, tmp_path_factory):
    return run_sweep(spec, tmp_path_factory.mktemp("ref"), workers=1, progress=None).table


def _open(spec, out) -> SweepStore:
    store = SweepStore(out, spec, 3)
    store.open()
    return store


def test_a_block_is_placed_only_under_the_running_sweeps_token(spec, tmp_path):
    store = _open(spec, tmp_path / "out")
    data = encode_block(pa.table({"x": [1.0, 2.0]}))
    try:
        assert len(store.token) == 32
        assert not place_block(store.out, 0, data, "0" * 32)  # another sweep's token
        assert not block_path(store.out, 0).exists()
        assert place_block(store.out, 1, data, store.token)
        assert block_path(store.out, 1).read_bytes() == data
        assert store.committed() == set()  # placed, not recorded: not committed
        # committed() removed it as damaged (no checksum line); place and record it again
        assert place_block(store.out, 1, data, store.token)
        store.record(1, hashlib.sha256(data).hexdigest())
        assert place_block(store.out, 2, data, store.token)  # in flight when it stops
        store.retire()
        assert store.token == ""
        assert not place_block(store.out, 0, data, "")  # a stopped sweep takes no block
        assert [p.name for p in (store.out / "blocks").iterdir()] == ["block-000001.parquet"]
        assert store.committed() == {1}
    finally:
        store.close()


def test_the_checksum_line_is_fsynced_and_the_block_file_is_not(spec, tmp_path, monkeypatch):
    """A block's durability is its checksum line's: the line is fsynced at its commit, the
    block file is renamed whole without an fsync of its own (a block lost in a machine crash
    fails its checksum on resume and runs again: tests/test_faults.py), so that a worker
    does not wait for the disk at each block."""
    store = _open(spec, tmp_path / "out")
    synced: list[str] = []
    fsync = os.fsync

    def spy(fd):
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        fsync(fd)

    data = encode_block(pa.table({"x": [1.0, 2.0]}))
    try:
        monkeypatch.setattr(os, "fsync", spy)
        assert place_block(store.out, 0, data, store.token)
        store.place(1, data)  # what the client does for a worker without the folder
        assert synced == [], synced
        assert block_path(store.out, 0).read_bytes() == data == block_path(store.out, 1).read_bytes()
        store.record(0, hashlib.sha256(data).hexdigest())
        assert synced == ["blocks.sha256"], synced
        monkeypatch.undo()
        assert store.committed() == {0}  # 1 placed, never recorded: not committed
    finally:
        store.close()


def test_the_client_gets_a_receipt_not_the_rows(spec, tmp_path, monkeypatch):
    """The workers' results are receipts of blocks they wrote: no bytes, no rows."""
    seen = []
    record = SweepStore.record

    def spy(self, index, sha256):
        data = self.block_path(index).read_bytes()
        seen.append(hashlib.sha256(data).hexdigest() == sha256)
        record(self, index, sha256)

    def refuse(self, index, data):
        raise AssertionError("the client placed a block a worker could write")

    monkeypatch.setattr(SweepStore, "record", spy)
    monkeypatch.setattr(SweepStore, "place", refuse)
    res = run_sweep(spec, tmp_path / "out", workers=2, progress=None)
    assert seen == [True] * 3 and res.runs == spec.runs


def test_a_worker_without_the_folder_hands_the_block_back(spec, reference, tmp_path,
                                                          monkeypatch):
    """Workers that do not see --out (another machine): the client places their bytes; the
    rows are the same bits."""
    monkeypatch.setattr(runner, "place_block", lambda *a: False)  # forked workers inherit it
    got = run_sweep(spec, tmp_path / "out", workers=2, progress=None)
    assert same_rows(got.table, reference)


def test_a_sweep_stopped_mid_way_leaves_only_recorded_blocks(spec, reference, tmp_path):
    out = tmp_path / "out"

    def stop(done: int, total: int) -> None:
        if done >= 16:  # after the first block; the pool's other block is in flight
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, workers=2, progress=None, on_commit=stop)
    sums = (out / "blocks.sha256").read_text().splitlines()
    blocks = sorted(p.name for p in (out / "blocks").glob("block-*.parquet"))
    assert len(blocks) == len(sums) >= 1
    assert (out / ".ehvs-sweep.lock").read_text() == ""  # the token is gone
    again = run_sweep(spec, out, workers=2, progress=None)
    assert again.ran == spec.runs - 16 * len(blocks)
    assert same_rows(again.table, reference)


def test_a_value_that_does_not_apply_is_null_in_that_controllers_rows_only():
    """pyarrow.compute is not imported by a worker any more: the block's table nulls the
    unapplied values from a mask; its bytes equal nulling them with pyarrow.compute."""
    import numpy as np
    import pyarrow.compute as pc

    from ehvs_analysis.sweep.sampling import draw
    from ehvs_analysis.sweep.spec import parse_spec

    spec = parse_spec({
        "scenario": "torque-step", "controllers": ["pid", "adaptive-dsc"], "samples": 3,
        "seed": 3, "method": "random",
        "vary": {"pid.kp": {"dist": "uniform", "low": 0.01, "high": 0.05},
                 "dsc.k1_rad_s2": {"dist": "uniform", "low": 50, "high": 200},
                 "scenario.torque_steps": {"dist": "uniform", "low": -1.0, "high": -0.2,
                                           "format": "0:{}"}}}, "test")
    values = draw(spec)
    cols = runner.block_rows(spec, 0, values, runner._n_segments(spec, values))
    table = runner._table(cols, runner._unapplied(spec))
    pid = np.array(table.column("controller").to_pylist()) == "pid"
    assert table.column("pid.kp").is_null().to_pylist() == list(~pid)
    assert table.column("dsc.k1_rad_s2").is_null().to_pylist() == list(pid)
    assert table.column("scenario.torque_steps").null_count == 0
    assert table.column("scenario.torque_steps:value").null_count == 0
    # the same file as nulling them afterwards with pyarrow.compute
    plain = pa.table({k: pa.array(v) for k, v in cols.items()})
    for name, skip in (("pid.kp", ["adaptive-dsc"]), ("dsc.k1_rad_s2", ["pid"])):
        mask = pc.is_in(plain.column("controller"), value_set=pa.array(skip))
        col = plain.column(name)
        plain = plain.set_column(plain.column_names.index(name), name,
                                 pc.if_else(mask, pa.scalar(None, col.type), col))
    assert encode_block(table) == encode_block(plain)
