"""A chunk's messages per channel as arrays (no Python object per message).

A one-hour drive has millions of messages; handing them one by one through Python generators
and calls costs about a microsecond each, more than decompressing and decoding them. A
:class:`MessageBatch` holds one channel's messages of one chunk: their log times and the start
and end offset of each payload in the decompressed chunk (``buf``, shared by the channel batches
of that chunk).

:func:`chunk_batches` finds the message records of a decompressed chunk through the chunk's
MessageIndex records (their offsets point at the records), checked against the bytes: every
indexed offset must hold a Message record of that channel with that log time, the records must
not overlap, and the bytes between them must be whole records that are not messages (Schema,
Channel). Then the result is the one a record-by-record walk gives (:class:`ChunkRecords`), which
is what it falls back to whenever a check fails (no index, a damaged or incomplete one)."""

from __future__ import annotations

import struct
from typing import Iterator

import numpy as np
from mcap.opcode import Opcode

from evade.formats.mcap.records import REC_HDR, ChunkRecords

_MSG_INDEX_HDR = struct.Struct("<HI")          # channel id, byte length of the (log_time, offset) pairs
_INDEX_PAIR = np.dtype([("t", "<u8"), ("o", "<u8")])
_MSG_PAYLOAD_OFFSET = 9 + 22                    # record header + channel id, sequence, log/publish time


class MessageBatch:
    """One channel's messages from one chunk, sorted by log time (stable: equal times keep file
    order): ``log_time_ns`` (int64), and the payload of message k is ``buf[starts[k]:ends[k]]``."""

    __slots__ = ("channel_id", "log_time_ns", "buf", "starts", "ends")

    def __init__(self, channel_id: int, log_time_ns: np.ndarray, buf: bytes | bytearray,
                 starts: np.ndarray, ends: np.ndarray) -> None:
        self.channel_id = channel_id
        self.log_time_ns = log_time_ns
        self.buf = buf
        self.starts = starts
        self.ends = ends

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def times_s(self) -> np.ndarray:
        """Log times [s] as float64 (the same values as ``log_time_ns * 1e-9`` per message)."""
        return self.log_time_ns.astype(np.float64) * 1e-9

    def payload(self, k: int) -> bytes:
        return bytes(self.buf[int(self.starts[k]):int(self.ends[k])])

    def messages(self) -> Iterator[tuple[int, bytes]]:
        """(log_time_ns, payload) per message, in order."""
        buf = self.buf
        for lt, s, e in zip(self.log_time_ns.tolist(), self.starts.tolist(), self.ends.tolist()):
            yield lt, bytes(buf[s:e])

    def payload_bytes(self) -> np.ndarray:
        """Every payload back to back, as one uint8 array (a copy)."""
        arr = np.frombuffer(self.buf, dtype=np.uint8)
        lens = self.ends - self.starts
        if not len(lens):
            return np.empty(0, np.uint8)
        if (lens == lens[0]).all():      # fixed-size payloads (CAN frames, NCOM packets): one gather
            return arr[self.starts[:, None] + np.arange(int(lens[0]))[None, :]].reshape(-1)
        total = int(lens.sum())
        before = np.cumsum(lens) - lens  # where each payload starts in the output
        idx = np.arange(total, dtype=np.int64) + np.repeat(self.starts - before, lens)
        return arr[idx]


def batches_of_messages(messages: list[tuple[int, int, bytes]]) -> list[MessageBatch]:
    """Messages (channel id, log_time, data), as a walk gives them, as one batch per channel (in
    the order the channels first appear; each keeps its messages' order)."""
    per: dict[int, list[tuple[int, bytes]]] = {}
    for cid, lt, data in messages:
        per.setdefault(cid, []).append((lt, data))
    out = []
    for cid, msgs in per.items():
        lens = np.fromiter((len(m[1]) for m in msgs), dtype=np.int64, count=len(msgs))
        ends = np.cumsum(lens)
        out.append(MessageBatch(cid, np.fromiter((m[0] for m in msgs), dtype=np.int64, count=len(msgs)),
                                b"".join(m[1] for m in msgs), ends - lens, ends))
    return out


def parse_message_indexes(region: bytes) -> dict[int, np.ndarray] | None:
    """The MessageIndex records that follow a chunk: channel id -> (log_time, offset) pairs;
    None when the region holds anything else or is cut."""
    out: dict[int, np.ndarray] = {}
    off, n = 0, len(region)
    while off < n:
        if off + 9 + _MSG_INDEX_HDR.size > n:
            return None
        op, length = REC_HDR.unpack_from(region, off)
        if op != Opcode.MESSAGE_INDEX or off + 9 + length > n:
            return None
        cid, n_bytes = _MSG_INDEX_HDR.unpack_from(region, off + 9)
        if n_bytes % _INDEX_PAIR.itemsize or 6 + n_bytes > length or cid in out:
            return None
        out[cid] = np.frombuffer(region, dtype=_INDEX_PAIR, count=n_bytes // _INDEX_PAIR.itemsize,
                                 offset=off + 9 + _MSG_INDEX_HDR.size)
        off += 9 + length
    return out


def _u64_at(arr: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return arr[offsets[:, None] + np.arange(8)[None, :]].copy().view("<u8").reshape(-1)


def _u16_at(arr: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return arr[offsets].astype(np.uint16) | (arr[offsets + 1].astype(np.uint16) << 8)


def _gaps_hold_no_message(buf: bytes, starts: np.ndarray, ends: np.ndarray) -> list[ChunkRecords] | None:
    """The records between the message records (and before the first, after the last): whole
    records none of which is a message; None otherwise."""
    lo = np.r_[0, ends]
    hi = np.r_[starts, len(buf)]
    out = []
    for k in np.flatnonzero(hi != lo).tolist():
        recs = ChunkRecords(buf, int(lo[k]), int(hi[k]))
        if recs.messages or recs.complete_bytes != hi[k]:
            return None
        out.append(recs)
    return out


def indexed_batches(buf: bytes, index: dict[int, np.ndarray],
                    wanted: set[int] | None) -> tuple[list[MessageBatch], list[ChunkRecords]] | None:
    """The message batches of a decompressed chunk through its message indexes, with the other
    records (schemas, channels) of the chunk; None when the index does not describe the bytes
    exactly (see the module docstring)."""
    n = len(buf)
    cids = sorted(index)
    counts = [len(index[c]) for c in cids]
    total = sum(counts)
    if total == 0:
        return None
    pairs = np.concatenate([index[c] for c in cids])
    rec_off = pairs["o"].astype(np.int64)
    if (pairs["o"] > n - _MSG_PAYLOAD_OFFSET).any():
        return None
    order = np.argsort(rec_off, kind="stable")
    rec_off_sorted = rec_off[order]
    arr = np.frombuffer(buf, dtype=np.uint8)
    length = _u64_at(arr, rec_off_sorted + 1)
    if (arr[rec_off_sorted] != Opcode.MESSAGE).any() or (length < 22).any() or (length > n).any():
        return None
    rec_end = rec_off_sorted + 9 + length.astype(np.int64)
    if rec_end[-1] > n or (rec_off_sorted[1:] < rec_end[:-1]).any():
        return None
    cid_of = np.repeat(np.asarray(cids, dtype=np.uint16), counts)[order]
    if (_u16_at(arr, rec_off_sorted + 9) != cid_of).any():
        return None
    log_time = _u64_at(arr, rec_off_sorted + 9 + 6)
    if (log_time != pairs["t"][order]).any():
        return None
    others = _gaps_hold_no_message(buf, rec_off_sorted, rec_end)
    if others is None:
        return None
    # per channel, in file order, then stably by log time (what a walk + sort gives)
    batches = []
    by_cid = np.argsort(cid_of, kind="stable")
    bounds = np.searchsorted(cid_of[by_cid], np.asarray(cids, dtype=np.uint16), side="left")
    first_pos = {}
    for j, c in enumerate(cids):
        if wanted is not None and c not in wanted or counts[j] == 0:
            continue
        sel = by_cid[bounds[j]:bounds[j] + counts[j]]    # positions in file order of channel c
        lt = log_time[sel].astype(np.int64)
        if len(lt) > 1 and (np.diff(lt) < 0).any():
            sub = np.argsort(lt, kind="stable")
            sel, lt = sel[sub], lt[sub]
        first_pos[c] = int(sel.min())
        batches.append(MessageBatch(c, lt, buf, rec_off_sorted[sel] + _MSG_PAYLOAD_OFFSET, rec_end[sel]))
    batches.sort(key=lambda b: first_pos[b.channel_id])
    return batches, others
