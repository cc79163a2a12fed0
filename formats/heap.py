"""The C heap's free memory handed back to the OS at the points where a decode has just let go of
a large part of it (glibc ``malloc_trim``; nothing elsewhere).

The ``evade`` process keeps freed memory in malloc's heap for the next arrays
(:func:`evade.cli.main.keep_freed_memory_in_this_process`). Where many small arrays are freed
and one large one is made from them (a column joined from its decoded blocks), the large one
cannot reuse the small holes, and without a trim the process would hold both."""

from __future__ import annotations

from typing import Any


# below this, a trim (about a millisecond) is not worth what it gives back (a one-hour drive's
# columns are 2.9 MB and are joined without one; a four-hour drive's 11.5 MB)
TRIM_WORTH_BYTES = 4 * 2**20


def return_free_memory(freed_bytes: int | None = None) -> None:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim``; nothing elsewhere);
    ``freed_bytes``: what was just freed, when nothing is done below :data:`TRIM_WORTH_BYTES`.

    Reading a drive allocates and frees millions of small objects and one decompressed chunk
    after the other; glibc keeps the freed heap (its mmap threshold grows with the chunk size),
    about 50 MB of resident memory for a one-hour drive that the next phase would not reuse."""
    global _MALLOC_TRIM
    if freed_bytes is not None and freed_bytes < TRIM_WORTH_BYTES:
        return
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):  # not glibc
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None
