"""Provenance of a result: package version, git commit and library versions."""

from __future__ import annotations

import functools
import re
import subprocess
import sys
from importlib import metadata as importlib_metadata
from pathlib import Path

RUN_TOPICS: dict[str, tuple[str, tuple[str, ...]]] = {
    "/servo/state": ("ServoState", ("omega_rad_s", "p_load_pa", "valve_area_m2", "torque_nm")),
    "/servo/reference": ("ServoReference", ("omega_ref_rad_s",)),
    "/servo/command": ("ServoCommand", ("u_cmd_v", "u_v")),
    "/controller/internals": (
        "ControllerInternals",
        ("x1", "x2", "x3", "alpha_1", "alpha_2", "lyapunov_v", "torque_hat_nm",
         "torque_hat_std_nm", "valve_area_hat_m2"),
    ),
    "/servo/measurement": ("ServoMeasurement", ("omega_meas_rad_s", "p_load_meas_pa")),
}
"""Topic -> (message type in package ``ehvs``, its channel fields after ``t_s``)."""

RUN_METADATA_NAME = "ehvs.run"
CONFIG_ATTACHMENT_NAME = "run_config.json"
FORMAT_VERSION = "ehvs-run/1"
TIME_FIELD = "t_s"

_MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = 31  # opcode 1, length 8, channel 2, sequence 4, log_time 8, publish_time 8
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_LIBRARIES = ("numpy", "scipy", "numba", "control", "mcap", "mcap-protobuf-support",
              "protobuf", "zstandard")



@functools.cache
def _package_version() -> str:
    from .. import __version__

    return __version__


@functools.cache
def _git_state() -> tuple[str, str]:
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
def _library_versions() -> tuple[tuple[str, str], ...]:
    out = [("python", sys.version.split()[0])]
    for lib in _LIBRARIES:
        try:
            out.append((lib, importlib_metadata.version(lib)))
        except importlib_metadata.PackageNotFoundError:
            out.append((lib, ""))
    return tuple(out)


