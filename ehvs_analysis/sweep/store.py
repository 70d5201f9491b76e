"""Where a sweep's rows live: committed blocks, then one Parquet file, resumable.

Layout of ``DIR``::

    DIR/sweep.json              the spec, its hash and the block count (written first)
    DIR/blocks/block-NNNNNN.parquet   one per committed block (while the sweep runs)
    DIR/blocks.sha256           a SHA-256 per committed block (``sha256sum -c`` reads it)
    DIR/results.parquet         every row, sorted by sample then controller (at the end)
    DIR/worst/                  run files of ``--worst K``

Every file appears under its final name only when complete (written to a hidden
temporary and renamed), so a sweep stopped at any point leaves committed blocks and
at most a temporary, which the next start removes. Starting again with the same spec
runs only the blocks not committed; a different spec in the same ``DIR`` is refused
unless ``force`` (which removes this module's files, nothing else).

Blocks are written where they are computed: the worker that ran a block encodes it and
places it under its final name itself (`place_block`, atomically), and the sweep's client
only appends the block's checksum line (`SweepStore.record`) and, at the end, merges the
files one at a time; it never holds more than one block's rows. A worker that cannot see
the client's ``DIR`` (another machine, no shared file system) returns the encoded block and
the client places it. The lock file holds a token of the running sweep: a worker places a
block only under that token, so a worker still busy after its sweep was stopped (a dask
task outlives its client) writes nothing into the folder, and the blocks placed but never
recorded when a sweep stops are removed (`SweepStore.retire`): in flight, not committed.

A block counts as committed when its file is whole and its line in ``blocks.sha256``
(appended and fsynced after the block's rename) matches its bytes: a block truncated or
corrupted on disk after its commit, or one whose line never got written (a crash, a full
disk between the two), is found on resume, removed and run again (`SweepStore.damaged`
lists them). So the block files themselves are not fsynced (`atomic_output`'s
``durable=False``): a block the machine lost in a crash after its line was written fails
its checksum on resume and runs again, and a worker does not wait for the disk at each
block (about a tenth of a block's time, measured on a 2-core machine). A sweep that fails
before its first commit (`SweepStore.abandon`) leaves ``DIR`` as it found it: no
manifest, no lock, no folder it created.

The Parquet key-value metadata of ``results.parquet`` holds ``ehvs.spec`` (JSON),
``ehvs.spec_sha256``, ``ehvs.version``, ``ehvs.git_commit`` and ``ehvs.git_dirty``.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import StoreError
from ..io.atomic import atomic_output
from ..io.provenance import git_state, package_version
from .spec import SweepSpec

__all__ = ["StoreError", "SweepStore", "Written", "block_path", "count_rows", "encode_block",
           "place_block", "read_results"]

MANIFEST = "sweep.json"
RESULTS = "results.parquet"
BLOCKS = "blocks"
WORST = "worst"
LOCK = ".ehvs-sweep.lock"
CHECKSUMS = "blocks.sha256"


@dataclass
class Written:
    """What `SweepStore.finish` wrote: the row count and the rows by status and reason."""

    rows: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    """Rows per ``status`` (ok, failed, invalid)."""
    reasons: dict[tuple[str, str], int] = field(default_factory=dict)
    """Rows per (status, ``failure`` text) of the rows that are not ok."""


def block_path(out: str | Path, index: int) -> Path:
    """Where block ``index`` of the sweep in ``out`` is committed."""
    return Path(out) / BLOCKS / f"block-{index:06d}.parquet"


def encode_block(table: pa.Table) -> bytes:
    """A block's rows as the bytes of its Parquet file (what its checksum is of).

    A block file lives only until `SweepStore.finish` reads it back into
    ``results.parquet`` (written with pyarrow's defaults, the same bytes whatever a block's
    file held): plain pages, no compression, dictionary or statistics, which cut the
    encoding by about a quarter and the reading back by about a sixth (a block of 128 runs,
    measured alternating with the defaults)."""
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="none", use_dictionary=False,
                   write_statistics=False)
    return buf.getvalue()


def _holds(out: Path, token: str) -> bool:
    """Whether the sweep running in ``out`` (its lock file) is the one of ``token``."""
    if not token:  # a stopped sweep's (cleared) token is nobody's
        return False
    try:
        return (out / LOCK).read_text() == token
    except (OSError, UnicodeDecodeError):
        return False


def place_block(out: str | Path, index: int, data: bytes, token: str) -> bool:
    """Write block ``index`` (encoded, `encode_block`) into the sweep in ``out`` whose lock
    holds ``token``, atomically; False, writing nothing, if this process does not see that
    running sweep there (another machine, or the sweep has stopped). The checksum line is
    the client's (`SweepStore.record`): until it is written the block is not committed.

    Raises `OutputError` (one line) on a full disk or a folder that may not be written."""
    out = Path(out)
    if not _holds(out, token):
        return False
    path = block_path(out, index)
    with atomic_output(path, durable=False) as f:  # its checksum line is what is fsynced
        f.write(data)
    if not _holds(out, token):  # stopped while this was written: `retire` may have run
        path.unlink(missing_ok=True)
        return False
    return True


def read_results(path: str | Path) -> pa.Table:
    """Read ``DIR/results.parquet`` (or a Parquet file path) as a pyarrow Table."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULTS
    try:
        return pq.read_table(p)
    except (OSError, pa.ArrowException) as exc:
        raise StoreError(f"{p}: not a sweep result: {exc}") from None


class SweepStore:
    """The files of one sweep in ``out``; `open` checks the spec and prepares a resume."""

    def __init__(self, out: str | Path, spec: SweepSpec, n_blocks: int) -> None:
        self.out = Path(out)
        self.spec = spec
        self.n_blocks = n_blocks
        self._lock: int | None = None
        self._created: list[Path] = []  # folders this store made, outermost first
        self._wrote_manifest = False
        self.token = ""
        """What the lock file holds while this sweep runs (`place_block` checks it)."""
        self.damaged: list[int] = []
        """Blocks found damaged (checksum) by `committed` and removed, to be run again."""

    def _take_lock(self) -> None:
        """Hold ``DIR/.ehvs-sweep.lock`` for as long as this sweep runs: a second sweep into
        the same folder is refused in one line instead of deleting the first one's
        temporaries and blocks under it. The lock ends with the process, however it ends."""
        try:
            self._created = [p for p in (*reversed(self.out.parents), self.out)
                             if not p.exists()]
            self.out.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot write into --out {self.out}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreError(f"{self.out} is in use by another ehvs sweep; allowed: wait for it "
                             "to finish, or another --out") from None
        self._lock = fd
        self.token = secrets.token_hex(16)
        os.ftruncate(fd, 0)
        os.pwrite(fd, self.token.encode(), 0)

    def close(self) -> None:
        """Release the folder's lock."""
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    @property
    def results_path(self) -> Path:
        """``DIR/results.parquet``."""
        return self.out / RESULTS

    @property
    def worst_dir(self) -> Path:
        """``DIR/worst``."""
        return self.out / WORST

    def block_path(self, index: int) -> Path:
        """Where block ``index`` is committed."""
        return block_path(self.out, index)

    def open(self, *, force: bool = False) -> None:
        """Refuse another sweep's folder (unless ``force``), remove temporaries, write the manifest."""
        manifest = self.out / MANIFEST
        if self.out.exists() and not self.out.is_dir():
            raise StoreError(f"--out {self.out} is a file; allowed: a folder")
        self._take_lock()
        if manifest.exists():
            try:
                old = json.loads(manifest.read_text())
                old_hash = old["spec_sha256"]
            except (OSError, ValueError, KeyError, TypeError):
                old_hash = None
            if old_hash != self.spec.hash:
                if not force:
                    what = f"spec {old_hash[:12]}" if old_hash else "an unreadable manifest"
                    raise StoreError(
                        f"{self.out} holds another sweep ({what}, this one is "
                        f"{self.spec.hash[:12]}); allowed: another --out, or --force to replace it")
                self._remove_own()
        elif self.out.is_dir() and any(p.name != LOCK for p in self.out.iterdir()):
            if not force:
                raise StoreError(f"{self.out} is not empty and holds no sweep; allowed: a new or "
                                 "empty folder, or --force to write into it")
            self._remove_own()
        for tmp in self._temporaries():
            if tmp.is_dir():  # a --worst folder being written when it stopped
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
        if not manifest.exists():
            body = {"spec": self.spec.to_dict(), "spec_sha256": self.spec.hash,
                    "blocks": self.n_blocks, "runs": self.spec.runs}
            with atomic_output(manifest) as f:
                f.write((json.dumps(body, indent=2, sort_keys=True) + "\n").encode())
            self._wrote_manifest = True

    def abandon(self) -> None:
        """Undo `open` when nothing was committed: the manifest this call wrote, the lock,
        the folders it created (a sweep that never started leaves nothing behind)."""
        if self._lock is None or (self.out / RESULTS).exists() or any(
                self.block_path(i).exists() for i in range(self.n_blocks)):
            return
        if self._wrote_manifest:
            (self.out / MANIFEST).unlink(missing_ok=True)
            (self.out / CHECKSUMS).unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                (self.out / BLOCKS).rmdir()
        (self.out / LOCK).unlink(missing_ok=True)
        self.close()
        for folder in reversed(self._created):
            with contextlib.suppress(OSError):  # only if empty
                folder.rmdir()

    def _temporaries(self) -> Iterator[Path]:
        for folder in (self.out, self.out / BLOCKS):
            if folder.is_dir():
                yield from folder.glob(".*.partial")

    def _remove_own(self) -> None:
        for name in (MANIFEST, RESULTS, CHECKSUMS):
            (self.out / name).unlink(missing_ok=True)
        for name in (BLOCKS, WORST):
            shutil.rmtree(self.out / name, ignore_errors=True)

    @property
    def complete(self) -> bool:
        """Whether ``results.parquet`` of this spec exists."""
        if not self.results_path.exists():
            return False
        try:
            meta = pq.read_schema(self.results_path).metadata or {}
        except (OSError, pa.ArrowException):
            return False
        return meta.get(b"ehvs.spec_sha256", b"").decode() == self.spec.hash

    def _checksums(self) -> dict[str, str]:
        """``blocks/NAME`` -> SHA-256 of the lines of ``blocks.sha256`` (a torn last line is
        no line: its block is run again)."""
        sums: dict[str, str] = {}
        try:
            text = (self.out / CHECKSUMS).read_text(errors="replace")
        except FileNotFoundError:
            return sums
        for line in text.splitlines():
            digest, _, name = line.partition("  ")
            if len(digest) == 64 and name:
                sums[name] = digest
        return sums

    def _read_block(self, index: int, sums: dict[str, str]) -> bytes | None:
        """The bytes of block ``index`` if committed and matching its checksum, else None."""
        p = self.block_path(index)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            return None
        if sums.get(f"{BLOCKS}/{p.name}") != hashlib.sha256(data).hexdigest():
            return None
        return data

    def committed(self) -> set[int]:
        """Indices of the blocks committed and intact; the others are removed (`damaged`)."""
        done = set()
        sums = self._checksums()
        self.damaged = []
        for i in range(self.n_blocks):
            p = self.block_path(i)
            if not p.exists():
                continue
            if self._read_block(i, sums) is None:
                self.damaged.append(i)
                p.unlink()  # truncated, corrupted, or its checksum never written: run it again
                continue
            done.add(i)
        return done

    def commit(self, index: int, table: pa.Table) -> None:
        """Write block ``index`` atomically, then append its checksum (fsynced)."""
        data = encode_block(table)
        self.place(index, data)
        self.record(index, hashlib.sha256(data).hexdigest())

    def place(self, index: int, data: bytes) -> None:
        """Write block ``index`` (its encoded bytes) atomically, not yet committed."""
        with atomic_output(self.block_path(index), durable=False) as f:
            f.write(data)

    def record(self, index: int, sha256: str) -> None:
        """Commit block ``index``, placed whole with these bytes' SHA-256: append its
        checksum line (fsynced). A full disk removes the block and is one line."""
        path = self.block_path(index)
        line = f"{sha256}  {BLOCKS}/{path.name}\n"
        try:
            fd = os.open(self.out / CHECKSUMS, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, line.encode())
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            path.unlink(missing_ok=True)  # a block without its checksum is not committed
            from ..io.atomic import is_disk_full

            if is_disk_full(exc):
                from ..errors import OutputError

                raise OutputError(f"no space left on the device of {self.out} (nothing "
                                  "half-written left); allowed: free space, or another "
                                  "folder") from None
            raise

    def retire(self) -> None:
        """The sweep stops: no worker may place another block (the token is cleared), and
        the blocks placed but not recorded (in flight when it stopped) are removed."""
        if self._lock is None:
            return
        os.ftruncate(self._lock, 0)
        self.token = ""
        folder = self.out / BLOCKS
        if not folder.is_dir():
            return
        sums = self._checksums()
        for p in folder.glob("block-*.parquet"):
            if f"{BLOCKS}/{p.name}" not in sums:
                p.unlink(missing_ok=True)

    def finish(self) -> Written:
        """Join the blocks into ``results.parquet`` (atomically, one block in memory at a
        time, each checked against its checksum) and remove them."""
        commit, dirty = git_state()
        written = Written()
        sums = self._checksums()
        writer: pq.ParquetWriter | None = None
        with atomic_output(self.results_path) as f:
            try:
                for i in range(self.n_blocks):
                    data = self._read_block(i, sums)
                    if data is None:
                        self.block_path(i).unlink(missing_ok=True)
                        raise StoreError(f"{self.block_path(i)} was damaged after its commit "
                                         "(checksum) and is removed; allowed: the same command "
                                         "again runs it anew")
                    # ParquetFile, not read_table: no pyarrow.dataset to import (a tenth
                    # of a second and more), and one thread for a block of a few rows.
                    table = pq.ParquetFile(io.BytesIO(data)).read(use_threads=False)
                    if writer is None:
                        meta = dict(table.schema.metadata or {})
                        meta.update({
                            b"ehvs.spec": json.dumps(self.spec.to_dict(), sort_keys=True).encode(),
                            b"ehvs.spec_sha256": self.spec.hash.encode(),
                            b"ehvs.version": package_version().encode(),
                            b"ehvs.git_commit": commit.encode(),
                            b"ehvs.git_dirty": dirty.encode(),
                        })
                        writer = pq.ParquetWriter(f, table.schema.with_metadata(meta))
                    writer.write_table(table.replace_schema_metadata(writer.schema.metadata))
                    _count(written, table)
                if writer is None:  # no block at all: an empty table with the metadata
                    raise StoreError(f"{self.out}: a sweep of no blocks; allowed: samples >= 1")
            finally:
                if writer is not None:
                    writer.close()
        with contextlib.suppress(OSError):
            shutil.rmtree(self.out / BLOCKS)
        (self.out / CHECKSUMS).unlink(missing_ok=True)
        return written


def _count(written: Written, table: pa.Table) -> None:
    written.rows += table.num_rows
    for status, failure in zip(table.column("status").to_pylist(),
                               table.column("failure").to_pylist(), strict=True):
        written.statuses[status] = written.statuses.get(status, 0) + 1
        if status != "ok":
            key = (status, failure or "")
            written.reasons[key] = written.reasons.get(key, 0) + 1


def count_rows(table: pa.Table) -> Written:
    """`Written` of a results table read back (a sweep that was already complete)."""
    written = Written()
    _count(written, table)
    return written
