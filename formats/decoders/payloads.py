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

    def extend(self, batch: Any, start: int = 0, stop: int | None = None) -> None:
        """Messages ``start:stop`` of a :class:`~evade.formats.mcap.batches.MessageBatch` (or any
        object with ``times_s()``, ``payload_bytes()``, ``starts`` and ``ends``), as
        :meth:`append` of each would add them."""
        if start != 0 or (stop is not None and stop != len(batch)):
            batch = _sliced(batch, start, stop)
        if not len(batch):
            return
        t = batch.times_s()
        data = batch.payload_bytes()
        self.ends.frombytes((len(self.buf) + np.cumsum(batch.ends - batch.starts)).astype(np.int64).tobytes())
        self.buf += memoryview(data)
        self.times.frombytes(np.ascontiguousarray(t, dtype=np.float64).tobytes())
        if self.ordered and (t[0] < self._last or (len(t) > 1 and (np.diff(t) < 0).any())):
            self.ordered = False
        self._last = float(t[-1])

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


def _sliced(batch: Any, start: int, stop: int | None) -> Any:
    from evade.formats.mcap.batches import MessageBatch

    sl = slice(start, stop)
    return MessageBatch(batch.channel_id, batch.log_time_ns[sl], batch.buf, batch.starts[sl], batch.ends[sl])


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
