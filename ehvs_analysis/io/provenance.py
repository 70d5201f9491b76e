"""Provenance of a result: package version, git commit and library versions."""

from __future__ import annotations

import functools
import subprocess
import sys
from importlib import metadata as importlib_metadata
from pathlib import Path

__all__ = ["RUN_LIBRARIES", "git_state", "library_versions", "package_version"]

RUN_LIBRARIES = ("numpy", "scipy", "numba", "control", "mcap", "mcap-protobuf-support",
                 "protobuf", "zstandard")
"""The libraries whose versions a run file records."""


@functools.cache
def package_version() -> str:
    """The installed version of ehvs-analysis (its package metadata), or "0+unknown"."""
    try:
        return importlib_metadata.version("ehvs-analysis")
    except importlib_metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "0+unknown"


@functools.cache
def git_state() -> tuple[str, str]:
    """(commit, "true"/"false" dirty) of the package's repository, or ("", "")."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                capture_output=True, text=True, timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return "", ""
    return commit, "true" if status.strip() else "false"


@functools.cache
def library_versions(libraries: tuple[str, ...] = RUN_LIBRARIES, *, python: str = "full",
                     missing: str = "") -> tuple[tuple[str, str], ...]:
    """("python", version) and (name, installed version or ``missing``) of each library.

    ``python="full"`` gives e.g. 3.11.7, ``"minor"`` 3.11.
    """
    version = sys.version.split()[0] if python == "full" else ".".join(map(str, sys.version_info[:2]))
    out = [("python", version)]
    for lib in libraries:
        try:
            out.append((lib, importlib_metadata.version(lib)))
        except importlib_metadata.PackageNotFoundError:
            out.append((lib, missing))
    return tuple(out)


