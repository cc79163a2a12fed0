"""Reading through the summary's chunk indexes: one chunk at a time (a damaged one is skipped and
recorded with what its message indexes say it held), merged in log-time order or in file order,
and the per-channel time ranges from the message indexes without decompressing anything."""

from __future__ import annotations

import heapq
import struct
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import numpy as np
from mcap.opcode import Opcode

from evade.formats.bounded import open_bounded
from evade.formats.mcap.batches import MessageBatch, batches_of_messages, indexed_batches, parse_message_indexes
from evade.formats.mcap.catalog import Catalog, select
from evade.formats.mcap.records import REC_HDR, ChunkRecords, chunk_errors, decompress_chunk_body, parse_chunk_body

Message = tuple[int, int, bytes]  # channel id, log_time [ns], data


class ChunkIndexReader:
    """The messages of a file with chunk indexes (``chunk_indexes``: the summary's ChunkIndex
    records); channels and schemas of every chunk read go into ``catalog``."""

    def __init__(self, path: Path, size: int, catalog: Catalog, chunk_indexes: list[Any]) -> None:
        self.path, self.size, self.catalog = path, size, catalog
        self.chunk_indexes = chunk_indexes

    def _chunks(self, wanted: set[int] | None) -> list[Any]:
        return [c for c in self.chunk_indexes
                if wanted is None or not c.message_index_offsets or wanted & set(c.message_index_offsets)]

    def log_time_order(self, wanted: set[int] | None) -> Iterator[Message]:
        """Messages merged in log-time order (a chunk is loaded only when the messages already
        held could be preceded by it)."""
        chunks = sorted(self._chunks(wanted), key=lambda c: (c.message_start_time, c.chunk_start_offset))
        heap: list[tuple[int, int, int, int, bytes]] = []
        seq = 0
        with open_bounded(self.path) as f:
            for k, ci in enumerate(chunks):
                while heap and heap[0][0] < ci.message_start_time:
                    lt, _, _, cid, data = heapq.heappop(heap)
                    yield cid, lt, data
                msgs = self.load_chunk(f, ci, wanted)
                nxt = chunks[k + 1].message_start_time if k + 1 < len(chunks) else None
                if not heap and msgs and (nxt is None or msgs[-1][1] < nxt):
                    yield from msgs  # no overlap with the next chunk: no merge needed
                    continue
                for cid, lt, data in msgs:
                    heapq.heappush(heap, (lt, seq, 0, cid, data))
                    seq += 1
            while heap:
                lt, _, _, cid, data = heapq.heappop(heap)
                yield cid, lt, data

    def file_order(self, wanted: set[int] | None) -> Iterator[Message]:
        """Messages chunk by chunk in file order (no merge)."""
        chunks = sorted(self._chunks(wanted), key=lambda c: c.chunk_start_offset)
        with open_bounded(self.path) as f:
            for ci in chunks:
                msgs = self.load_chunk(f, ci, wanted)
                yield from msgs
                del msgs

    def file_order_batches(self, wanted: set[int] | None) -> Iterator[list[MessageBatch]]:
        """The messages of :meth:`file_order`, chunk by chunk as one batch per channel
        (:mod:`.batches`): the same messages, times and payloads, no Python object per message."""
        chunks = sorted(self._chunks(wanted), key=lambda c: c.chunk_start_offset)
        with open_bounded(self.path) as f:
            for ci in chunks:
                yield self.load_chunk_batches(f, ci, wanted)

    def load_chunk_batches(self, f: BinaryIO, ci: Any, wanted: set[int] | None) -> list[MessageBatch]:
        """:meth:`load_chunk` as batches: through the chunk's message indexes when they describe
        its bytes exactly, else by walking its records; [] when the chunk is damaged."""
        idx_len = int(getattr(ci, "message_index_length", 0) or 0)
        idx_start = ci.chunk_start_offset + ci.chunk_length
        offsets = ci.message_index_offsets or {}
        use_index = bool(offsets) and idx_len > 0 and all(idx_start <= o < idx_start + idx_len for o in offsets.values())
        try:
            f.seek(ci.chunk_start_offset)
            data = f.read(ci.chunk_length + (idx_len if use_index else 0))
            op, length = REC_HDR.unpack_from(data, 0)
            if op != Opcode.CHUNK or len(data) < 9 + length:
                raise ValueError("not a chunk")
            _, buf = decompress_chunk_body(data[9:9 + length], partial=False)
            index = parse_message_indexes(data[ci.chunk_length:]) if use_index else None
            found = indexed_batches(buf, index, wanted) if index else None
            if found is None:
                recs = ChunkRecords(buf)
            del data
        except chunk_errors():
            self._bad(f, ci)
            return []
        if found is None:
            self.catalog.register(recs)
            return batches_of_messages(select(recs.messages, wanted))
        batches, others = found
        for recs in others:
            self.catalog.register(recs)
        return batches

    def _bad(self, f: BinaryIO, ci: Any) -> None:
        """Record the damaged chunk ``ci`` with what its message indexes say it held."""
        cat = self.catalog
        if ci.chunk_start_offset not in cat.bad_chunk_details:
            detail = cat.bad_chunk(ci.chunk_start_offset, ci.message_start_time, ci.message_end_time)
            detail["messages"].update(self.message_index_counts(f, ci))
        cat.problems["bad_chunks"] = len(cat.bad_chunk_details)

    def load_chunk(self, f: BinaryIO, ci: Any, wanted: set[int] | None) -> list[Message]:
        """The (wanted) messages of the chunk ``ci`` indexes, sorted by log time; [] when the
        chunk is damaged (recorded in the catalog)."""
        try:
            f.seek(ci.chunk_start_offset)
            raw = f.read(ci.chunk_length)
            op, length = REC_HDR.unpack_from(raw, 0)
            if op != Opcode.CHUNK or len(raw) < 9 + length:
                raise ValueError("not a chunk")
            _, recs = parse_chunk_body(raw[9:9 + length], partial=False)
        except chunk_errors():
            self._bad(f, ci)
            return []
        self.catalog.register(recs)
        return select(recs.messages, wanted)

    def message_index_counts(self, f: BinaryIO, ci: Any) -> dict[int, int]:
        """Messages per channel of a chunk, from its message index records (empty if damaged)."""
        out: dict[int, int] = {}
        for cid, off in ci.message_index_offsets.items():
            try:
                if not 0 < off < self.size:
                    continue
                f.seek(off)
                hdr = f.read(15)
                op, _length = REC_HDR.unpack_from(hdr, 0)
                mcid, n_bytes = struct.unpack_from("<HI", hdr, 9)
                if op == Opcode.MESSAGE_INDEX and mcid == cid and n_bytes % 16 == 0:
                    out[cid] = n_bytes // 16
            except (OSError, struct.error):
                continue
        return out

    def times_from_message_indexes(self) -> dict[int, tuple[int, int]]:
        """First and last log_time per channel id from the message index records; ValueError
        (or OSError, struct.error) when a chunk has none or one is damaged."""
        first: dict[int, int] = {}
        last: dict[int, int] = {}
        rec_dtype = np.dtype([("t", "<u8"), ("o", "<u8")])
        with open_bounded(self.path) as f:
            for ci in self.chunk_indexes:
                if not ci.message_index_offsets:
                    raise ValueError("chunk without message index")
                for cid, off in ci.message_index_offsets.items():
                    if not 0 < off < self.size:
                        raise ValueError("message index offset outside the file")
                    f.seek(off)
                    hdr = f.read(9 + 6)
                    op, _length = REC_HDR.unpack_from(hdr, 0)
                    if op != Opcode.MESSAGE_INDEX:
                        raise ValueError("not a message index")
                    (n_bytes,) = struct.unpack_from("<I", hdr, 11)
                    if n_bytes == 0:
                        continue
                    if n_bytes % 16 or off + 15 + n_bytes > self.size:
                        raise ValueError("damaged message index")
                    t = np.frombuffer(f.read(n_bytes), dtype=rec_dtype)["t"]
                    lo, hi = int(t.min()), int(t.max())
                    first[cid] = min(first.get(cid, lo), lo)
                    last[cid] = max(last.get(cid, hi), hi)
        return {cid: (first[cid], last[cid]) for cid in first}

    def times_by_reading(self) -> dict[int, tuple[int, int]]:
        """First and last log_time per channel id from the messages themselves."""
        first: dict[int, int] = {}
        last: dict[int, int] = {}
        for cid, lt, _ in self.log_time_order(None):
            first.setdefault(cid, lt)
            last[cid] = lt
        return {cid: (first[cid], last[cid]) for cid in first}
