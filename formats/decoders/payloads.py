"""Message payloads held between the read loop and the decode: back to back in one buffer (no
Python object per message), and the C heap handed back after a large decode."""

from __future__ import annotations

from typing import Any

import numpy as np


class Payloads:
    """One channel's message payloads as they arrive, back to back in one bytearray with the end
    offset and logger time of each (no Python object per message: a one-hour drive has millions)."""

    __slots__ = ("buf", "ends", "times", "ordered", "_last")

    def __init__(self) -> None:
        from array import array

        self.buf = bytearray()
        self.ends = array("q")
        self.times = array("d")
        self.ordered = True  # log times never went backwards
        self._last = -np.inf

    def append(self, t: float, data: bytes) -> None:
        self.buf += data
        self.ends.append(len(self.buf))
        self.times.append(t)
        if t < self._last:
            self.ordered = False
        self._last = t

    def __len__(self) -> int:
        return len(self.ends)

    def arrays(self) -> tuple[bytearray, np.ndarray, np.ndarray]:
        """(buf, ends, times) in log-time order (a stable sort when the file had them out of
        order, as a log-time-ordered reading would have given them)."""
        ends = np.frombuffer(self.ends, dtype=np.int64) if len(self.ends) else np.empty(0, np.int64)
        times = np.frombuffer(self.times, dtype=np.float64) if len(self.times) else np.empty(0)
        if self.ordered:
            return self.buf, ends, times
        order = np.argsort(times, kind="stable")
        starts = np.r_[0, ends[:-1]]
        mv = memoryview(self.buf)
        buf = bytearray().join(mv[starts[k]:ends[k]] for k in order)
        lengths = (ends - starts)[order]
        return buf, np.cumsum(lengths), times[order]



def return_free_memory() -> None:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim``; nothing elsewhere).

    Reading a drive allocates and frees millions of small objects and one decompressed chunk
    after the other; glibc keeps the freed heap (its mmap threshold grows with the chunk size),
    about 50 MB of resident memory for a one-hour drive that the next phase would not reuse."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):  # not glibc
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None
