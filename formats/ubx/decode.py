"""UBX byte stream -> one table per decoded message type (:func:`decode_ubx`), damage counted.

Steps 2 and 3 of the package docstring: the payloads of one message type are gathered into a 2-D
``uint8`` array with one fancy index, viewed with a numpy structured dtype (little endian,
packed) and scaled to SI.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Iterator

import numpy as np
import pandas as pd

from evade.formats.ubx.messages import (_BITS, _CODE_TO_NAME, _DTYPES, _HEADER, _LAYOUTS, _LENGTHS,
                                        _OVERHEAD, _PVT_EXTENDED, MAX_PAYLOAD, SYNC1, SYNC2,
                                        _is_known, fletcher_checksum, message_name)
from evade.formats.ubx.scan import _S_BAD_CK, _S_BAD_LEN, _S_NMEA_N, _S_RESUME, _S_TAIL, _scan

_BLOCK_BYTES = 1 << 22   # scan the stream in blocks of about 4 MiB (bounded memory)


def _empty_table(name: str) -> pd.DataFrame:
    return _table_from_records(name, np.zeros(0, _DTYPES[name]), np.zeros(0), np.zeros(0, np.int64),
                               np.zeros(0, np.int64))



@dataclasses.dataclass
class UbxResult:
    """Outcome of :func:`decode_ubx`."""

    messages: dict[str, pd.DataFrame]   # the 8 decoded message types (empty tables when absent)
    counts: dict[str, int]              # good frames by "CLS-ID" name (unknown ids as "0xCC-0xII")
    problems: dict[str, int]            # bad_checksum, bad_length, unexpected_length,
                                        # unknown_frames, garbage_bytes (bytes that are neither
                                        # UBX, NMEA nor RTCM 3), truncated_bytes (UBX tail)
    other: dict[str, int] = dataclasses.field(default_factory=dict)  # nmea_sentences, nmea_bytes,
                                        # rtcm3_frames, rtcm3_bytes (interleaved, not decoded)
    n_bytes: int = 0                    # length of the concatenated stream
    frame_starts: np.ndarray | None = None   # offset and payload length of every good frame
    frame_lengths: np.ndarray | None = None  # (any type), in stream order

    @property
    def n_frames(self) -> int:
        return int(sum(self.counts.values()))


class _Collector:
    """Per-block results, concatenated at the end."""

    def __init__(self) -> None:
        self.codes: list[np.ndarray] = []
        self.spans: list[tuple[np.ndarray, np.ndarray]] = []
        self.frame_bytes = 0
        self.bad_checksum = 0
        self.bad_length = 0
        self.unexpected_length = 0
        self.foreign = np.zeros(4, np.int64)   # NMEA sentences, NMEA bytes, RTCM3 frames, bytes
        self.records: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
            name: [] for name in _LAYOUTS}

    def add_block(self, buf: np.ndarray, base: int, starts: np.ndarray, lengths: np.ndarray) -> None:
        if starts.size == 0:
            return
        cls = buf[starts + 2].astype(np.int64)
        mid = buf[starts + 3].astype(np.int64)
        code = (cls << 8) | mid
        self.codes.append(code)
        self.spans.append((starts + base, lengths.copy()))
        self.frame_bytes += int(lengths.sum()) + _OVERHEAD * starts.size
        for c in np.unique(code):
            name = _CODE_TO_NAME.get(int(c))
            if name is None:
                continue
            sel = code == c
            st, ln = starts[sel], lengths[sel]
            ok_any = np.zeros(st.size, bool)
            itemsize = _DTYPES[name].itemsize
            for plen in _LENGTHS[name]:
                m = ln == plen
                if not m.any():
                    continue
                ok_any |= m
                idx = st[m][:, None] + _HEADER + np.arange(plen)
                pay = buf[idx]
                if plen < itemsize:  # 84-byte NAV-PVT: zero-pad to the 92-byte layout
                    pay = np.concatenate([pay, np.zeros((pay.shape[0], itemsize - plen), np.uint8)], 1)
                rec = np.ascontiguousarray(pay).view(_DTYPES[name]).ravel()
                end = st[m] + _OVERHEAD + plen - 1 + base           # global offset of last byte
                self.records[name].append((rec, st[m] + base, end, np.full(rec.size, plen)))
            self.unexpected_length += int((~ok_any).sum())


def _as_chunks(chunks) -> Iterator[tuple[float, bytes]]:
    if isinstance(chunks, (bytes, bytearray, memoryview)):
        yield (math.nan, bytes(chunks))
        return
    yield from chunks


def decode_ubx(chunks: Iterable[tuple[float, bytes]] | bytes, *, max_payload: int = MAX_PAYLOAD,
               block_bytes: int = _BLOCK_BYTES) -> UbxResult:
    """Decode a UBX byte stream given as (t_log_s, bytes) chunks (or one bytes object, t = NaN).

    Never raises on damaged input: bad checksums, implausible lengths, unknown ids, garbage and
    a truncated tail are counted in ``problems``; the frames around them are still decoded.
    """
    col = _Collector()
    chunk_end: list[int] = []     # global exclusive end offset of each chunk
    chunk_t: list[float] = []      # t_log of each chunk (converted to float64 at the end)
    pending: list[bytes] = []
    pending_n = 0
    carry = np.zeros(0, np.uint8)
    carry_base = 0                # global offset of carry[0]
    total = 0
    cap = 0
    starts = np.zeros(0, np.int64)
    lengths = np.zeros(0, np.int64)

    def scan(final: bool) -> None:
        nonlocal carry, carry_base, pending, pending_n, starts, lengths, cap, tail_bytes
        data = b"".join(pending)
        pending, pending_n = [], 0
        buf = np.concatenate([carry, np.frombuffer(data, np.uint8)]) if carry.size else \
            np.frombuffer(data, np.uint8)
        need = buf.size // _OVERHEAD + 1
        if need > cap:
            cap = need
            starts = np.empty(cap, np.int64)
            lengths = np.empty(cap, np.int64)
        stats = np.zeros(8, np.int64)
        stats[_S_TAIL] = -1
        nf = _scan(buf, final, max_payload, starts, lengths, stats)
        resume, tail = int(stats[_S_RESUME]), int(stats[_S_TAIL])
        col.bad_checksum += int(stats[_S_BAD_CK])
        col.bad_length += int(stats[_S_BAD_LEN])
        col.foreign += stats[_S_NMEA_N:]
        col.add_block(buf, carry_base, starts[:nf].copy(), lengths[:nf].copy())
        if final:
            tail_bytes = buf.size - tail if tail >= 0 else 0
            carry = np.zeros(0, np.uint8)
        else:
            carry = buf[resume:].copy()
            carry_base += resume

    tail_bytes = 0
    for t, data in _as_chunks(chunks):
        if type(data) is not bytes:      # a caller's reused bytearray/memoryview: keep a copy
            data = bytes(data)
        size = len(data)
        if not size:
            continue
        total += size
        chunk_end.append(total)
        chunk_t.append(t)
        if size < block_bytes:
            pending.append(data)
            pending_n += size
            if pending_n >= block_bytes:
                scan(final=False)
            continue
        for a in range(0, size, block_bytes):   # a huge chunk is scanned in blocks too
            piece = data[a:a + block_bytes]
            pending.append(piece)
            pending_n += len(piece)
            if pending_n >= block_bytes:
                scan(final=False)
    scan(final=True)

    ends = np.asarray(chunk_end, np.int64)
    ts = np.asarray(chunk_t, np.float64)
    messages: dict[str, pd.DataFrame] = {}
    for name, parts in col.records.items():
        if not parts:
            messages[name] = _empty_table(name)
            continue
        rec = np.concatenate([p[0] for p in parts])
        off = np.concatenate([p[1] for p in parts])
        last = np.concatenate([p[2] for p in parts])
        plen = np.concatenate([p[3] for p in parts])
        t_avail = ts[np.searchsorted(ends, last, side="right")]
        messages[name] = _table_from_records(name, rec, t_avail, off, plen)

    counts: dict[str, int] = {}
    unknown = 0
    if col.codes:
        code = np.concatenate(col.codes)
        uniq, cnt = np.unique(code, return_counts=True)
        for c, k in zip(uniq.tolist(), cnt.tolist()):
            counts[message_name(c >> 8, c & 0xFF)] = int(k)
            if not _is_known(c >> 8, c & 0xFF):
                unknown += int(k)
    problems = {
        "bad_checksum": col.bad_checksum,
        "bad_length": col.bad_length,
        "unexpected_length": col.unexpected_length,
        "unknown_frames": unknown,
        "garbage_bytes": total - col.frame_bytes - int(col.foreign[1] + col.foreign[3]) - tail_bytes,
        "truncated_bytes": int(tail_bytes),
    }
    other = {"nmea_sentences": int(col.foreign[0]), "nmea_bytes": int(col.foreign[1]),
             "rtcm3_frames": int(col.foreign[2]), "rtcm3_bytes": int(col.foreign[3])}
    f_st = np.concatenate([a for a, _ in col.spans]) if col.spans else np.zeros(0, np.int64)
    f_ln = np.concatenate([b for _, b in col.spans]) if col.spans else np.zeros(0, np.int64)
    return UbxResult(messages=messages, counts=counts, problems=problems, other=other, n_bytes=total,
                     frame_starts=f_st, frame_lengths=f_ln)


def decoded_types() -> tuple[str, ...]:
    """The message types :func:`decode_ubx` decodes into tables (the others are only counted)."""
    return tuple(_LAYOUTS)


def not_decoded(res: UbxResult) -> dict[str, int]:
    """Good frames of types present in the stream but not decoded into tables, by name, most
    frequent first (``{"NAV-SAT": 151, "HNR-PVT": 12, ...}``)."""
    skip = {name for name in _LAYOUTS}
    items = [(k, v) for k, v in res.counts.items() if k not in skip]
    return dict(sorted(items, key=lambda kv: (-kv[1], kv[0])))


def problem_offsets(data: bytes, res: UbxResult, max_payload: int = MAX_PAYLOAD,
                    limit: int = 5) -> dict[str, list[int]]:
    """Byte offsets of the first ``limit`` damaged frames of a stream decoded in one piece
    (``decode_ubx(data)``): ``bad_checksum`` and ``bad_length`` (a ``B5 62`` outside every good
    frame whose checksum fails or whose length field is beyond ``max_payload``, as the scan
    counts them) and ``truncated_bytes`` (where the cut tail starts)."""
    out: dict[str, list[int]] = {}
    n = len(data)
    if res.problems.get("truncated_bytes"):
        out["truncated_bytes"] = [n - int(res.problems["truncated_bytes"])]
    if not (res.problems.get("bad_checksum") or res.problems.get("bad_length")):
        return out
    buf = np.frombuffer(data, np.uint8)
    sync = np.flatnonzero((buf[:-1] == SYNC1) & (buf[1:] == SYNC2))
    st = res.frame_starts if res.frame_starts is not None else np.zeros(0, np.int64)
    ln = res.frame_lengths if res.frame_lengths is not None else np.zeros(0, np.int64)
    if st.size:  # syncs inside a good frame are payload bytes, not frames
        k = np.searchsorted(st, sync, side="right") - 1
        inside = (k >= 0) & (sync < st[np.maximum(k, 0)] + _OVERHEAD + ln[np.maximum(k, 0)])
        sync = sync[~inside]
    tail_at = out.get("truncated_bytes", [n])[0]
    bad_ck: list[int] = []
    bad_len: list[int] = []
    for p in sync.tolist():
        if p + _HEADER > n or p >= tail_at:
            break
        length = data[p + 4] | (data[p + 5] << 8)
        if length > max_payload:
            if len(bad_len) < limit:
                bad_len.append(p)
            continue
        end = p + _HEADER + length
        if end + 2 > n:
            continue
        ck = fletcher_checksum(buf[p + 2:end])[0]
        if ck[0] != buf[end] or ck[1] != buf[end + 1]:
            if len(bad_ck) < limit:
                bad_ck.append(p)
        if len(bad_ck) >= limit and len(bad_len) >= limit:
            break
    if bad_ck:
        out["bad_checksum"] = bad_ck
    if bad_len:
        out["bad_length"] = bad_len
    return out


def _bits(raw: np.ndarray, shift: int, width: int) -> np.ndarray:
    v = (raw.astype(np.int64) >> shift) & ((1 << width) - 1)
    return v.astype(bool) if width == 1 else v.astype(np.int64)


def _table_from_records(name: str, rec: np.ndarray, t_avail: np.ndarray, offset: np.ndarray,
                        plen: np.ndarray) -> pd.DataFrame:
    cols: dict[str, np.ndarray] = {}
    for field, _, scale in _LAYOUTS[name][2]:
        if field.startswith("pad"):
            continue
        raw = rec[field]
        cols[field] = raw.astype(np.float64) * scale if scale is not None else raw.astype(np.int64)
    if name == "NAV-PVT":
        short = plen < 92
        for f in _PVT_EXTENDED:
            cols[f][short] = np.nan
        cols["flags3"][short] = 0
    for column, field, shift, width in _BITS.get(name, ()):
        cols[column] = _bits(cols[field], shift, width)
    cols["t_avail"] = np.asarray(t_avail, np.float64)
    cols["offset"] = np.asarray(offset, np.int64)
    return pd.DataFrame(cols)
