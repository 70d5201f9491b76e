"""Atomic file output: a temporary beside the target, fsynced, renamed when complete."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from ..errors import OutputError

__all__ = ["atomic_output", "check_output_file", "is_disk_full"]

_DISK_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}

# ---------------------------------------------------------------------------
# Atomic files


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the file system is full (or a quota or file size limit is hit).

    Arrow reports the errno in its message, not in ``errno``: both are looked at.
    """
    if not isinstance(exc, OSError):
        return False
    if exc.errno in _DISK_FULL:
        return True
    text = str(exc)
    return "No space left on device" in text or "Disk quota exceeded" in text


def check_output_file(path: str | os.PathLike[str], flag: str) -> Path:
    """Refuse ``path`` as a file to write before any work: a folder, or under a file.

    Raises `OutputError` naming ``flag`` (e.g. ``--out``) and what is allowed.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path} is a folder; allowed: a file path (a new file, or "
                          "one this command wrote)")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{flag} {path}: {parent} is a file, not a folder; allowed: "
                                  "a path whose folders are folders (or do not exist yet)")
            break
    return path


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], *, durable: bool = True) -> Iterator[IO[bytes]]:
    """Open ``path`` for binary writing so that it appears only when complete.

    Writes go to a hidden temporary file in the same directory
    (``.NAME.XXXX.partial``); on normal exit it is flushed, fsynced and renamed
    onto ``path`` (``os.replace``, atomic); on any exception, ``KeyboardInterrupt``
    included, it is removed and nothing appears under ``path``. Parent directories
    are created. A full disk (`is_disk_full`), a parent that is a file or a folder
    that may not be written is raised as `OutputError`, one line naming ``path``;
    whatever was under ``path`` before is left as it was.

    Parameters
    ----------
    path : path-like
        Final file name.
    durable : bool
        Fsync the data before the rename and the folder after it (the default), so that
        the file survives a crash of the machine whole or not at all. False: renamed when
        complete, left to the page cache, for files whose loss a checksum kept elsewhere
        detects (a sweep's block files: `ehvs_analysis.sweep.store`); it saves the
        writer the wait for the disk.

    Yields
    ------
    file
        The open temporary file.
    """
    from .. import interrupt

    path = Path(path)
    tmp: Path | None = None
    f: IO[bytes] | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # Created and remembered together: a signal in between would leave a temporary
        # that no cleanup knows of (seen when SIGTERM hit a run's writer at its start).
        with interrupt.deferred():
            fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial",
                                            dir=path.parent)
            tmp = Path(tmp_name)
            f = open(fd, "wb")  # closed below, on every path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(f.fileno(), 0o666 & ~umask)
        with f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if f is not None:
            with contextlib.suppress(OSError):  # a full disk can fail the close's flush too
                f.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        if is_disk_full(exc):
            raise OutputError(f"no space left on the device of {path} (nothing half-written "
                              "left); allowed: free space, or another folder") from None
        if isinstance(exc, FileExistsError | NotADirectoryError | PermissionError):
            raise OutputError(f"cannot write {path}: {exc.strerror or exc}; allowed: a path "
                              "in a folder this user may write") from None
        raise
    if not durable:
        return
    with contextlib.suppress(OSError):  # make the rename durable where directories can be fsynced
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
