"""The same bits on every x86-64 CPU: imported first by the package, before numpy loads.

numpy and OpenBLAS pick their kernels by CPU when they load, and their AVX-512 kernels round
differently from their AVX2 ones: on an AVX-512 machine the tuned PI and PID gains moved in
their last bits (OpenBLAS's SkylakeX kernels and numpy's X86_V4 loops, each), and with them
every run made with them, so the committed report did not rebuild byte for byte. This
module asks both for their AVX2 kernels where the CPU has AVX2 (and numpy to leave its
AVX-512 loops aside where the CPU has them). The CLI, the report stages and the process
pool's workers import the package, so this, first; a value the user set is kept, and
nothing is set on other CPUs.
"""

from __future__ import annotations

import os
import platform

__all__ = ["NUMPY_DISABLED", "OPENBLAS_KERNEL", "pin_kernels"]

OPENBLAS_KERNEL = "Haswell"
"""OpenBLAS's name for its AVX2 kernels (``OPENBLAS_CORETYPE``)."""
NUMPY_DISABLED = "X86_V4"
"""numpy's AVX-512 feature group, left aside (``NPY_DISABLE_CPU_FEATURES``)."""


def pin_kernels() -> None:
    """Set ``OPENBLAS_CORETYPE`` and ``NPY_DISABLE_CPU_FEATURES`` (unless set) on x86-64."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = next((line.split() for line in f if line.startswith("flags")), [])
    except OSError:
        return
    if "avx2" in flags:
        os.environ.setdefault("OPENBLAS_CORETYPE", OPENBLAS_KERNEL)
    if "avx512f" in flags:
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_DISABLED)


pin_kernels()
