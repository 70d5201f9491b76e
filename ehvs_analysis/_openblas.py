"""OpenBLAS's AVX2 kernels on every x86-64 CPU that has AVX2, imported first by the package.

OpenBLAS picks its kernels by CPU when numpy loads it, and its AVX-512 (SkylakeX) kernels
round differently from its AVX2 (Haswell) ones: on an AVX-512 machine the tuned PID gains
moved in their last bits, and with them every run made with them, so the committed report
did not rebuild byte for byte. Importing this module before numpy asks for the AVX2
kernels; the CLI, the report stages and the process pool's workers import the package (so
this) first. A value the user set is kept, and nothing is set on other CPUs.
"""

from __future__ import annotations

import os
import platform

__all__ = ["KERNEL", "pin_kernels"]

KERNEL = "Haswell"
"""OpenBLAS's name for its AVX2 kernels."""


def pin_kernels() -> None:
    """Set ``OPENBLAS_CORETYPE`` to `KERNEL` (unless set) on an x86-64 CPU with AVX2."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            has_avx2 = any(line.startswith("flags") and " avx2" in line for line in f)
    except OSError:
        return
    if has_avx2:
        os.environ.setdefault("OPENBLAS_CORETYPE", KERNEL)


pin_kernels()
