"""Exception types of ehvs-analysis.

Every error raised for bad input is a ``ValueError`` subclass whose message is a
single line naming what is wrong and what is allowed; the CLI prints that line and
exits with status 2.
"""

from typing import Any

__all__ = [
    "DivergenceError",
    "EhvsError",
    "ExecutorError",
    "OutputError",
    "ParameterError",
    "RunFileError",
    "SpecError",
    "StoreError",
    "require_type",
]


class EhvsError(ValueError):
    """Base class of the package's input and data errors (one-line messages)."""


class ParameterError(EhvsError):
    """A parameter, gain, scenario field or setting is unknown or out of range."""


class DivergenceError(EhvsError):
    """A simulation left finite values (or its plausibility bounds)."""


class RunFileError(EhvsError):
    """A run file is missing, truncated, not MCAP, or of another schema."""


class SpecError(EhvsError):
    """A sweep specification is unreadable or names something not allowed."""


class StoreError(EhvsError):
    """A sweep folder holds another sweep or something else, or its files are damaged."""


class ExecutorError(EhvsError):
    """Work cannot be sent anywhere: a bad worker count, an unreachable scheduler."""


class OutputError(EhvsError):
    """An output cannot be written: a folder where a file goes, a file where a folder
    goes, or a full disk (nothing half-written is left under the file's name)."""


def require_type(what: str, value: Any, cls: type, *, error: type[EhvsError] | None = None,
                 hint: str = "") -> None:
    """Raise ``error`` (default `ParameterError`) unless ``value`` is a ``cls``.

    The message reads ``WHAT is a T; allowed: a CLS HINT``, on one line.
    """
    if not isinstance(value, cls):
        raise (error or ParameterError)(
            f"{what} is a {type(value).__name__}; allowed: a {cls.__name__}{hint}")
