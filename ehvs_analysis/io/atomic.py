"""Atomic file output: a temporary beside the target, fsynced, renamed when complete."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

# ---------------------------------------------------------------------------
# Atomic files


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """Open ``path`` for binary writing so that it appears only when complete.

    Writes go to a hidden temporary file in the same directory
    (``.NAME.XXXX.partial``); on normal exit it is flushed, fsynced and renamed
    onto ``path`` (``os.replace``, atomic); on any exception, ``KeyboardInterrupt``
    included, it is removed and nothing appears under ``path``. Parent directories
    are created.

    Parameters
    ----------
    path : path-like
        Final file name.

    Yields
    ------
    file
        The open temporary file.
    """
    from .. import interrupt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp: Path | None = None
    f: IO[bytes] | None = None
    try:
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
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if f is not None:
            f.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # make the rename durable where directories can be fsynced
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


