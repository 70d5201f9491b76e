"""numba's on-disk cache, invalidated by every source the compiled code depends on.

numba checks a cached function only against its own file. The simulation loop in
``simulation.py`` calls compiled code from ``controllers.py`` and inlines ``plant.py``'s,
and it freezes module constants (channel rows from ``run.py``, the divergence bound
from ``scenarios.py``) into the machine code, so after an edit or an upgrade of one of
those files numba would load a stale loop and give different numbers (seen: a
checkout updated across the fast-math change reproduced the old bits). Here every
compiled function of the package is stamped with one digest of all the files in
`JIT_SOURCES`: change any of them and every cached function is compiled afresh.

Importing this module registers the stamping locators with numba, in front of its
own; they answer only for files of this package, so other libraries' caches are
untouched. If numba's cache internals change (the hook is ``CacheImpl._locator_classes``,
numba 0.68), the registration is skipped and numba's per-file rule applies.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["JIT_SOURCES", "sources_digest"]

_HERE = Path(__file__).resolve().parent

JIT_SOURCES = ("model/params.py", "model/plant.py", "controllers.py", "simulation.py",
               "estimation/filters.py", "estimation/noise.py", "run.py", "model/scenarios.py",
               "_jit.py")
"""Files whose code or constants reach compiled functions."""


def sources_digest() -> bytes:
    """SHA-256 over the contents of `JIT_SOURCES`, in that order."""
    h = hashlib.sha256()
    for name in JIT_SOURCES:
        h.update(name.encode())
        h.update((_HERE / name).read_bytes())
    return h.digest()


def _register() -> None:
    try:
        from numba.core import caching

        bases = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator,
                 caching.UserWideCacheLocator)
        registry = caching.CacheImpl._locator_classes
    except (ImportError, AttributeError):  # pragma: no cover - other numba versions
        return
    if any(getattr(cls, "_ehvs", False) for cls in registry):
        return
    digest = sources_digest()

    def make(base: type) -> type:
        class PackageLocator(base):  # type: ignore[misc, valid-type]
            _ehvs = True

            def get_source_stamp(self):
                return digest

            @classmethod
            def from_function(cls, py_func, py_file):
                try:
                    if _HERE not in Path(py_file).resolve().parents:
                        return None
                except OSError:
                    return None
                return super().from_function(py_func, py_file)

        PackageLocator.__name__ = PackageLocator.__qualname__ = f"Ehvs{base.__name__}"
        return PackageLocator

    registry[:0] = [make(b) for b in bases]


_register()
