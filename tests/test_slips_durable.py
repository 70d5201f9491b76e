"""`atomic_output` makes a file durable before it gets its final name: the temporary's
data is flushed and fsynced, then renamed, then the directory is fsynced; a crash
right after the rename cannot leave an empty or short file under the final name.

Observed by recording the order of ``os.fsync`` and ``os.replace`` (both still done),
and what the temporary holds on disk at each fsync.
"""

from __future__ import annotations

import os
import stat

import pytest

from ehvs_analysis.io.atomic import atomic_output

DATA = b"x" * 100_000 + b"end"


@pytest.fixture
def events(monkeypatch):
    log: list[tuple] = []
    fsync, replace = os.fsync, os.replace

    def rec_fsync(fd):
        st = os.fstat(fd)
        kind = "dir" if stat.S_ISDIR(st.st_mode) else "file"
        log.append(("fsync", kind, st.st_size if kind == "file" else None))
        fsync(fd)

    def rec_replace(src, dst):
        log.append(("replace", os.path.basename(os.fspath(dst)), os.path.getsize(src)))
        replace(src, dst)

    monkeypatch.setattr(os, "fsync", rec_fsync)
    monkeypatch.setattr(os, "replace", rec_replace)
    return log


def test_the_data_is_fsynced_whole_before_the_rename(tmp_path, events):
    target = tmp_path / "sub" / "out.bin"
    with atomic_output(target) as f:
        for i in range(0, len(DATA), 1000):  # small writes: the last ones wait in the buffer
            f.write(DATA[i:i + 1000])
    assert target.read_bytes() == DATA
    kinds = [e[:2] for e in events]
    assert ("replace", "out.bin") in kinds and ("fsync", "file") in kinds, events
    i_file = kinds.index(("fsync", "file"))
    i_rename = kinds.index(("replace", "out.bin"))
    assert i_file < i_rename, f"renamed before its data was fsynced: {events}"
    assert events[i_file][2] == len(DATA), f"fsynced before the data was flushed: {events}"
    assert events[i_rename][2] == len(DATA)
    # and the rename itself is made durable: the directory is fsynced after it
    assert ("fsync", "dir") in kinds[i_rename + 1:], events


def test_a_failed_write_renames_nothing_and_leaves_nothing(tmp_path, events):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_output(target) as f:
        f.write(DATA)
        raise RuntimeError("disk full")
    assert not any(e[0] == "replace" for e in events)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_file_is_whole_until_the_new_one_replaces_it(tmp_path, events):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with atomic_output(target) as f:
        f.write(DATA[:10])
        assert target.read_bytes() == b"old"
        f.write(DATA[10:])
        assert target.read_bytes() == b"old"
    assert target.read_bytes() == DATA
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]
