"""numba's on-disk cache for kernels that inline functions of other modules.

numba keys a cached function on its own source file only: the index file carries the SHA-256 of
that file, the index key adds the function's bytecode and signature (numba/core/caching.py,
``_SourceFileBackedLocatorMixin.get_source_stamp``, ``Cache._index_key``). A kernel of eskf.py
that calls evade.geo or evade.nav.ins has their code compiled into it, so after an edit of geo.py
numba would still load the eskf kernel compiled with the old geo code.

:func:`njit_cached` caches a kernel like ``njit(cache=True)`` (same files, same place), with a
source stamp that also covers the files whose functions it inlines: after an edit of any of them
numba's own index misses and the kernel is recompiled on its first call, then cached again.
Nothing is deleted and nothing runs at import beyond what ``cache=True`` does (hashing the
source files the stamp covers).
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

from numba import njit
from numba.core.caching import CompileResultCacheImpl, FunctionCache, _CacheLocator

_EVADE = Path(__file__).resolve().parent.parent
# the modules whose njit functions the navigation kernels inline (each kernel's own file is
# covered by numba's stamp)
NAV_KERNEL_SOURCES = (_EVADE / "geo.py", _EVADE / "nav" / "ins.py", _EVADE / "nav" / "eskf.py")


@functools.lru_cache(maxsize=None)
def _file_hash(path: str, st_mtime: float, st_size: int) -> bytes:
    return hashlib.sha256(Path(path).read_bytes()).digest()


class _LocatorWithSources(_CacheLocator):
    """numba's locator of the function, with the hashes of further source files in its stamp."""

    def __init__(self, base: _CacheLocator, sources: tuple[str, ...]) -> None:
        self._base = base
        self._sources = sources

    def ensure_cache_path(self) -> None:
        self._base.ensure_cache_path()

    def get_cache_path(self) -> str:
        return self._base.get_cache_path()

    def get_disambiguator(self) -> str:
        return self._base.get_disambiguator()

    def get_source_stamp(self):
        stamps = []
        for p in self._sources:
            st = os.stat(p)
            stamps.append(_file_hash(p, st.st_mtime, st.st_size))
        return self._base.get_source_stamp(), tuple(stamps)

    @classmethod
    def from_function(cls, py_func, py_file):
        return None          # built by _CacheWithSources only, never chosen by numba itself


class _CacheWithSources(FunctionCache):
    """numba's FunctionCache whose locator's stamp covers ``sources`` as well."""

    def __init__(self, py_func, sources: tuple[str, ...]) -> None:
        self.sources = sources
        super().__init__(py_func)

    def _impl_class(self, py_func) -> CompileResultCacheImpl:   # FunctionCache calls it with py_func
        impl = CompileResultCacheImpl(py_func)
        impl._locator = _LocatorWithSources(impl.locator, self.sources)
        return impl


def njit_cached(*sources):
    """``@njit(cache=True)`` whose cache entry is invalidated when any of ``sources`` (paths of the
    modules whose numba functions the kernel calls) changes, not only the kernel's own file."""
    paths = tuple(str(Path(s).resolve()) for s in sources)

    def decorate(func):
        dispatcher = njit(func)
        dispatcher._cache = _CacheWithSources(dispatcher.py_func, paths)   # what enable_caching does
        return dispatcher
    return decorate


nav_kernel = njit_cached(*NAV_KERNEL_SOURCES)
