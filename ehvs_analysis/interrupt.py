"""Signals that end ehvs: SIGINT (Ctrl-C), SIGTERM (``kill``, ``timeout``, a CI job limit)
and SIGHUP (a closed terminal) become one exception, so every ``with``/``finally``
cleanup runs: temporaries are removed, no partial file appears under a final name,
and the Rerun servers and viewers ehvs started are stopped.

Use it in an entry point::

    from ehvs_analysis import interrupt

    def main() -> int:
        with interrupt.handling():
            try:
                return work()
            except interrupt.Interrupted as exc:
                return exc.report()          # one line on stderr; 130, 143 or 129

`handling` installs the handlers (main thread only; elsewhere it does nothing) and
restores the previous ones on leaving. A signal the process inherited as ignored
(``nohup`` ignores SIGHUP; a shell script's ``&`` ignores SIGINT) stays ignored. A signal raises `Interrupted` (a
``KeyboardInterrupt``, so code that already cleans up on Ctrl-C cleans up on SIGTERM
too) in the main thread, after the callbacks registered with `on_interrupt` ran
(e.g. stopping child process groups, which run in sessions of their own and get no
signal from the terminal). Signals arriving while the first is handled are noted
and ignored, so the cleanup itself is not cut short; a third one ends the process
at once (exit status 128 + signal number, what the shell reports for a kill).

`deferred` holds the signals over a few statements that must not be split (creating
a temporary and handing its name to the cleanup: `ehvs_analysis.io.atomic.atomic_output`
and the Rerun file sink do), raising `Interrupted` as the block ends.

Exit status: 128 + the signal number (130 SIGINT, 143 SIGTERM, 129 SIGHUP), the
convention of POSIX shells.

Note: Python runs signal handlers between bytecodes, so a signal arriving during one
long compiled call (a numba loop) takes effect when that call returns.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

__all__ = ["SIGNALS", "Interrupted", "deferred", "exit_status", "handling", "on_interrupt"]

SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))
"""The signals `handling` turns into `Interrupted`."""

_callbacks: dict[int, Callable[[], None]] = {}
_state = {"depth": 0, "received": 0, "deferring": 0, "pending": 0}
_lock = threading.Lock()


class Interrupted(KeyboardInterrupt):
    """ehvs was told to stop by a signal; ``signum`` says which.

    A ``KeyboardInterrupt`` subclass: ``except KeyboardInterrupt`` and
    ``except BaseException`` cleanups see it, ``except Exception`` does not.
    """

    def __init__(self, signum: int = signal.SIGINT) -> None:
        self.signum = int(signum)
        super().__init__(self.signal_name)

    @property
    def signal_name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"

    @property
    def exit_status(self) -> int:
        """128 + the signal number: 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP."""
        return 128 + self.signum

    def report(self, prog: str = "ehvs") -> int:
        """Print the one line ``PROG: interrupted by SIGNAL`` on stderr; return `exit_status`."""
        with contextlib.suppress(OSError, ValueError):
            print(f"{prog}: interrupted by {self.signal_name}; stopped, no partial file or "
                  "process left", file=sys.stderr, flush=True)
        return self.exit_status


def exit_status(exc: BaseException) -> int:
    """Exit status of an interruption: `Interrupted.exit_status`, 130 for a plain Ctrl-C."""
    return exc.exit_status if isinstance(exc, Interrupted) else 130


def on_interrupt(callback: Callable[[], None]) -> Callable[[], None]:
    """Run ``callback()`` when a handled signal arrives, before `Interrupted` is raised.

    For what must happen even if the main thread is slow to unwind: stopping child
    process groups. Returns a function that unregisters it. Callbacks must be quick
    and must not raise (exceptions are swallowed).
    """
    key = id(callback)
    with _lock:
        _callbacks[key] = callback

    def remove() -> None:
        with _lock:
            _callbacks.pop(key, None)

    return remove


def run_callbacks() -> None:
    """Run (and keep) the registered callbacks now; used by the handler and at exit."""
    with _lock:
        todo = list(_callbacks.values())
    for cb in todo:
        with contextlib.suppress(Exception):
            cb()


def _handler(signum: int, frame: object) -> None:
    _state["received"] += 1
    if _state["received"] == 1 and _state["deferring"]:
        _state["pending"] = signum  # raised when the deferred block ends
        return
    if _state["received"] == 1:
        run_callbacks()
        raise Interrupted(signum)
    if _state["received"] >= 3:  # the user insists: leave now
        os._exit(128 + signum)
    # the second: ignored, so the cleanup of the first is not cut short


@contextlib.contextmanager
def handling() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into `Interrupted` inside the block.

    Re-entrant (an inner block leaves the outer handlers in place) and a no-op outside
    the main thread. The previous handlers are restored on leaving.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] > 0:
        _state["depth"] += 1
        try:
            yield
        finally:
            _state["depth"] -= 1
        return
    previous = {}
    for sig in SIGNALS:
        with contextlib.suppress(OSError, ValueError):
            if signal.getsignal(sig) is signal.SIG_IGN:
                continue  # ignored on purpose (nohup; `&` in a script): keep it so
            previous[sig] = signal.signal(sig, _handler)
    _state.update(depth=1, received=0, pending=0)
    try:
        yield
    finally:
        _state["depth"] = 0
        for sig, old in previous.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(sig, old)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT, SIGTERM and SIGHUP for the block; they take effect when it ends.

    For the few statements that must run together or not at all: creating a
    temporary file *and* remembering its name for the cleanup. A signal arriving in
    between would otherwise leave a temporary nobody knows of. Inside `handling`, the
    handler notes a signal arriving in the block and `Interrupted` is raised as the
    block ends (a third signal still ends the process at once). Outside it, the block
    runs as is.
    """
    _state["deferring"] += 1
    try:
        yield
    finally:
        _state["deferring"] -= 1
    pending = _state.get("pending", 0)
    if pending and not _state["deferring"]:
        _state["pending"] = 0
        run_callbacks()
        raise Interrupted(pending)
