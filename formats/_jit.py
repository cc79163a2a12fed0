"""numba kernels compiled (or loaded from the cache) on first use.

Importing numba costs about 55 MB of resident memory and loading the first compiled kernel about
50 MB more (LLVM); the decoders' common cases are vectorised numpy, so a command whose data never
needs a sequential kernel (``evade import`` of a clean drive) should never pay for numba.
"""

from __future__ import annotations

import functools
from typing import Any, Callable


def lazy_njit(func: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True)(func)``, built on the first call (pure Python without numba).
    The kernel must not call other kernels (they would be plain Python functions to numba)."""
    compiled: Callable[..., Any] | None = None

    @functools.wraps(func)
    def call(*args: Any) -> Any:
        nonlocal compiled
        if compiled is None:
            try:
                from numba import njit
            except ImportError:  # pragma: no cover - numba is a declared dependency
                compiled = func
            else:
                compiled = njit(cache=True)(func)
        return compiled(*args)

    call.py_func = func  # type: ignore[attr-defined]
    return call
