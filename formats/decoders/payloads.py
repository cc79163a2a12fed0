"""Message payloads held between the read loop and the decode: back to back in one buffer (no
Python object per message), whole or in segments that the decode lets go one by one."""

from __future__ import annotations

from typing import Any, Iterator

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


class PayloadSegments:
    """One channel's payloads as :class:`Payloads` of about ``segment_bytes`` each, so that a
    decoder fed one segment after the other (:meth:`drain`) lets each go once it is decoded: the
    payloads and the table they decode to are then never held whole at the same time (four hours
    of NCOM: 127 MB of packets, 207 MB of table)."""

    __slots__ = ("segments", "segment_bytes")

    def __init__(self, segment_bytes: int = 8 * 2**20) -> None:
        self.segments = [Payloads()]
        self.segment_bytes = segment_bytes

    def _open(self) -> Payloads:
        seg = self.segments[-1]
        if len(seg.buf) >= self.segment_bytes:
            seg = Payloads()
            self.segments.append(seg)
        return seg

    def append(self, t: float, data: bytes) -> None:
        self._open().append(t, data)

    def extend(self, batch: Any) -> None:
        self._open().extend(batch)

    def __len__(self) -> int:
        return sum(len(s) for s in self.segments)

    def _ordered(self) -> bool:
        """Log times never go backwards, within a segment nor from one to the next."""
        last = -np.inf
        for seg in self.segments:
            if not len(seg):
                continue
            if not seg.ordered or seg.times[0] < last:
                return False
            last = seg.times[-1]
        return True

    def drain(self) -> Iterator[tuple[bytearray, np.ndarray, np.ndarray]]:
        """(buf, ends, times) of each segment in turn, in log-time order, each segment dropped
        before the next is given; the payloads stably sorted by log time as one segment when the
        file had them out of order (what :meth:`Payloads.arrays` of them all would give)."""
        if not self._ordered():
            whole = Payloads()
            for seg in self.segments:
                whole.buf += seg.buf
                base = len(whole.ends) and whole.ends[-1]
                whole.ends.frombytes((np.frombuffer(seg.ends, np.int64) + base).tobytes())
                whole.times.extend(seg.times)
            whole.ordered = False
            self.segments = [whole]
        while self.segments:
            seg = self.segments.pop(0)
            if len(seg):
                yield seg.arrays()
            del seg


def _sliced(batch: Any, start: int, stop: int | None) -> Any:
    from evade.formats.mcap.batches import MessageBatch

    sl = slice(start, stop)
    return MessageBatch(batch.channel_id, batch.log_time_ns[sl], batch.buf, batch.starts[sl], batch.ends[sl])
