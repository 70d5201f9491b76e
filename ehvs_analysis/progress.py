"""Progress of a long job on stderr: a tqdm bar on a terminal, a line every few seconds in a log.

A log (stderr not a terminal: CI, ``nohup``, a file) gets whole lines, never carriage
returns: a first line saying what is to do, then one every `LOG_INTERVAL_S` seconds and
one at the end.
"""

from __future__ import annotations

import math
import time
from typing import TextIO

__all__ = ["LOG_INTERVAL_S", "Progress"]

LOG_INTERVAL_S = 5.0
"""Seconds between progress lines when the stream is not a terminal."""


class Progress:
    """Count ``total`` units of work done; a context manager that closes the bar.

    Parameters
    ----------
    total : int
        Units in all.
    stream : file
        Where it is shown (stderr).
    label : str
        What runs, after ``ehvs `` (e.g. ``sweep``, ``tune pid``).
    unit : str
        The unit's name (``run``, ``eval``); an ``s`` is added for the plural.
    done : int
        Units already done (a resumed job).
    where : str, optional
        Where the work runs, said on the first line of a log.
    """

    def __init__(self, total: int, stream: TextIO, label: str, unit: str, *, done: int = 0,
                 where: str | None = None) -> None:
        self.total, self.done, self.stream = total, done, stream
        self.label, self.unit = label, unit
        self.t0 = self.last = time.monotonic()
        self.start_done = done
        self.bar = None
        if stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit=unit, file=stream, desc=label,
                            smoothing=0.1, dynamic_ncols=True)
        else:
            on = f" on {where}" if where else ""
            print(f"ehvs {label}: {total - done} of {total} {unit}s to do{on}", file=stream,
                  flush=True)

    def update(self, n: int) -> None:
        """``n`` more units done."""
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            return
        now = time.monotonic()
        if now - self.last >= LOG_INTERVAL_S or self.done == self.total:
            self.last = now
            rate = (self.done - self.start_done) / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            print(f"ehvs {self.label}: {self.done}/{self.total} {self.unit}s "
                  f"({100 * self.done / max(self.total, 1):.0f} %), {rate:.0f} {self.unit}s/s, "
                  f"{left:.0f} s left", file=self.stream, flush=True)

    def close(self) -> None:
        """End the bar (a log needs nothing more)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
