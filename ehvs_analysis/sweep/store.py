"""Where a sweep's rows live: committed blocks, then one Parquet file, resumable.

Layout of ``DIR``::

    DIR/sweep.json              the spec, its hash and the block count (written first)
    DIR/blocks/block-NNNNNN.parquet   one per committed block (while the sweep runs)
    DIR/results.parquet         every row, sorted by sample then controller (at the end)
    DIR/worst/                  run files of ``--worst K``

Every file appears under its final name only when complete (written to a hidden
temporary and renamed), so a sweep stopped at any point leaves committed blocks and
at most a temporary, which the next start removes. Starting again with the same spec
runs only the blocks not committed; a different spec in the same ``DIR`` is refused
unless ``force`` (which removes this module's files, nothing else).

The Parquet key-value metadata of ``results.parquet`` holds ``ehvs.spec`` (JSON),
``ehvs.spec_sha256``, ``ehvs.version``, ``ehvs.git_commit`` and ``ehvs.git_dirty``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import StoreError
from ..io.atomic import atomic_output
from ..io.provenance import git_state, package_version
from .spec import SweepSpec

__all__ = ["StoreError", "SweepStore", "read_results"]

MANIFEST = "sweep.json"
RESULTS = "results.parquet"
BLOCKS = "blocks"
WORST = "worst"
LOCK = ".ehvs-sweep.lock"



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

    def _take_lock(self) -> None:
        """Hold ``DIR/.ehvs-sweep.lock`` for as long as this sweep runs: a second sweep into
        the same folder is refused in one line instead of deleting the first one's
        temporaries and blocks under it. The lock ends with the process, however it ends."""
        try:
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
        return self.out / BLOCKS / f"block-{index:06d}.parquet"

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
            tmp.unlink(missing_ok=True)
        if not manifest.exists():
            body = {"spec": self.spec.to_dict(), "spec_sha256": self.spec.hash,
                    "blocks": self.n_blocks, "runs": self.spec.runs}
            with atomic_output(manifest) as f:
                f.write((json.dumps(body, indent=2, sort_keys=True) + "\n").encode())

    def _temporaries(self) -> Iterator[Path]:
        for folder in (self.out, self.out / BLOCKS):
            if folder.is_dir():
                yield from folder.glob(".*.partial")

    def _remove_own(self) -> None:
        for name in (MANIFEST, RESULTS):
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

    def committed(self) -> set[int]:
        """Indices of the blocks already committed (and readable)."""
        done = set()
        for i in range(self.n_blocks):
            p = self.block_path(i)
            if p.exists():
                try:
                    pq.read_metadata(p)
                except (OSError, pa.ArrowException):
                    p.unlink()  # damaged (e.g. a disk that filled): run it again
                    continue
                done.add(i)
        return done

    def commit(self, index: int, table: pa.Table) -> None:
        """Write block ``index`` atomically."""
        with atomic_output(self.block_path(index)) as f:
            pq.write_table(table, f)

    def finish(self) -> pa.Table:
        """Join the blocks into ``results.parquet`` (atomically) and remove them."""
        tables = [pq.read_table(self.block_path(i)) for i in range(self.n_blocks)]
        table = pa.concat_tables(tables) if tables else pa.table({})
        commit, dirty = git_state()
        meta = dict(table.schema.metadata or {})
        meta.update({
            b"ehvs.spec": json.dumps(self.spec.to_dict(), sort_keys=True).encode(),
            b"ehvs.spec_sha256": self.spec.hash.encode(),
            b"ehvs.version": package_version().encode(),
            b"ehvs.git_commit": commit.encode(),
            b"ehvs.git_dirty": dirty.encode(),
        })
        table = table.replace_schema_metadata(meta)
        with atomic_output(self.results_path) as f:
            pq.write_table(table, f)
        with contextlib.suppress(OSError):
            shutil.rmtree(self.out / BLOCKS)
        return table
