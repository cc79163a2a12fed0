"""Socketcan records (DRIVE-FORMAT: a ``/can/<bus>`` message holds one or more of them) <-> Frames.

    ``struct can_frame``   16 bytes: u32 can_id, u8 len, u8 pad, u8 res0, u8 len8_dlc, u8 data[8]
    ``struct canfd_frame`` 72 bytes: u32 can_id, u8 len, u8 flags, u8 res0, u8 res1, u8 data[64]
    ``can_id`` is in little-endian byte order (the host order of every x86/ARM Linux logger) and
    carries the flags CAN_EFF_FLAG (bit 31, 29-bit id), CAN_RTR_FLAG (bit 30, remote request) and
    CAN_ERR_FLAG (bit 29, error frame).

    Record length rule: a payload is read as a sequence of records from offset 0. The record at
    the current offset is a 72-byte ``canfd_frame`` if
      (a) the whole payload length is a multiple of 72 but not of 16 (a pure CAN FD payload, also
          from writers that do not set CANFD_FDF), or
      (b) its ``len`` byte is greater than 8 (impossible for a classic frame), or
      (c) its flags byte has CANFD_FDF (0x04) set (the kernel's mark for FD frames; written by
          :func:`to_socketcan`),
    and a 16-byte ``can_frame`` otherwise. (So a payload that is a multiple of 144 bytes holding
    canfd_frames with len <= 8 and without CANFD_FDF reads as can_frames: write FDF, as the kernel
    and python-can do.) A record that would run past the end of the payload is
    not decoded: its bytes are counted as ``truncated_bytes``. A canfd_frame with ``len`` > 64 is
    counted as ``bad_length`` and skipped; a standard-id frame with id bits above 0x7FF as
    ``bad_id`` and skipped.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

# the record walk over payloads that mix record sizes is sequential: numba, loaded only then
from evade.formats._jit import lazy_njit
from evade.formats.can.frames import (CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_MAX_DLEN, CAN_MTU,
                                      CAN_RTR_FLAG, CAN_SFF_MASK, CANFD_FDF, CANFD_MAX_DLEN, CANFD_MTU,
                                      Frames)


@lazy_njit
def _walk_records(buf, starts, ends):  # pragma: no cover - compiled
    """Split concatenated payloads into records by the record length rule of the module
    docstring. Returns record offsets, is-FD flags and problem counters."""
    n_max = 0
    for p in range(starts.shape[0]):
        n_max += (ends[p] - starts[p]) // CAN_MTU + 1
    rec_off = np.empty(n_max, np.int64)
    rec_fd = np.empty(n_max, np.bool_)
    rec_payload = np.empty(n_max, np.int64)
    n = 0
    truncated_bytes = 0
    for p in range(starts.shape[0]):
        s = starts[p]
        e = ends[p]
        size = e - s
        all_fd = size % CANFD_MTU == 0 and size % CAN_MTU != 0
        o = s
        while o < e:
            if e - o < 8:  # not even the header of a record
                truncated_bytes += e - o
                break
            length = buf[o + 4]
            flags = buf[o + 5]
            fd = all_fd or length > CAN_MAX_DLEN or (flags & CANFD_FDF) != 0
            mtu = CANFD_MTU if fd else CAN_MTU
            if o + mtu > e:
                truncated_bytes += e - o
                break
            rec_off[n] = o
            rec_fd[n] = fd
            rec_payload[n] = p
            n += 1
            o += mtu
    return rec_off[:n], rec_fd[:n], rec_payload[:n], truncated_bytes


def _uniform_records(buf: np.ndarray, ends: np.ndarray):
    """The record walk of :func:`_walk_records`, vectorised, where every payload is whole records
    of one size: canfd_frame records when its length is a multiple of 72 and not of 16, else
    can_frame records without the FD flag and with length <= 8. None when any payload or record
    is otherwise (FD records in a payload of 16-byte multiples, a cut record: the walk decides
    record by record)."""
    sizes = np.diff(np.r_[0, ends])
    all_fd = (sizes % CANFD_MTU == 0) & (sizes % CAN_MTU != 0)
    mtu = np.where(all_fd, CANFD_MTU, CAN_MTU)
    if (sizes % mtu).any():
        return None
    counts = sizes // mtu
    rec_payload = np.repeat(np.arange(sizes.size), counts)
    first = np.cumsum(counts) - counts  # index of each payload's first record
    rec_off = (ends - sizes)[rec_payload] + (np.arange(rec_payload.size) - first[rec_payload]) * mtu[rec_payload]
    rec_fd = all_fd[rec_payload]
    classic = rec_off[~rec_fd]
    if (buf[classic + 4] > CAN_MAX_DLEN).any() or (buf[classic + 5] & CANFD_FDF).any():
        return None
    return rec_off.astype(np.int64), rec_fd, rec_payload.astype(np.int64), 0


_FIRST_BYTES_U64 = np.frombuffer(b"".join(b"\xff" * k + b"\x00" * (8 - k) for k in range(9)),
                                 dtype=np.uint64)  # word masks keeping the first k bytes in memory


def _gather_data(buf: np.ndarray, rec_off: np.ndarray, rec_fd: np.ndarray,
                 keep: np.ndarray) -> np.ndarray:
    """(N, 64) data bytes of the records at ``rec_off`` (8 from a can_frame, 64 from a
    canfd_frame), zero from byte ``keep`` on. Records start at multiples of 8 whenever the
    payloads do (16 and 72 are), so the bytes are moved as 64-bit words; else byte by byte."""
    n = rec_off.shape[0]
    n_words = CANFD_MAX_DLEN // 8
    if n and not (rec_off % 8).any() and buf.shape[0] % 8 == 0:
        words = buf.view(np.uint64)
        base = (rec_off + 8) // 8
        data = np.zeros((n, n_words), np.uint64)
        data[:, 0] = words[base]
        fd = np.flatnonzero(rec_fd)
        if fd.size:
            data[fd, 1:] = words[base[fd, None] + np.arange(1, n_words)[None, :]]
        valid = np.clip(keep[:, None] - 8 * np.arange(n_words)[None, :], 0, 8)
        data &= _FIRST_BYTES_U64[valid]
        return data.view(np.uint8).reshape(n, CANFD_MAX_DLEN)  # the same bytes on any host
    data = np.zeros((n, CANFD_MAX_DLEN), np.uint8)
    data[:, :8] = buf[(rec_off + 8)[:, None] + np.arange(8)[None, :]]
    fd = np.flatnonzero(rec_fd)
    if fd.size:
        data[fd, 8:] = buf[(rec_off[fd] + 16)[:, None] + np.arange(CANFD_MAX_DLEN - 8)[None, :]]
    data[np.arange(CANFD_MAX_DLEN)[None, :] >= keep[:, None]] = 0
    return data


def parse_socketcan(payloads: Iterable[tuple[float, bytes]]) -> Frames:
    """Socketcan payloads ``(t_log_s, bytes)`` -> :class:`Frames` (one row per record, ``t`` the
    payload's time). Damaged records are skipped and counted in ``Frames.problems``; random bytes
    never raise."""
    pairs = payloads if isinstance(payloads, list) else list(payloads)
    chunks = [p[1] for p in pairs]  # bytes-like (bytes, bytearray, memoryview)
    if not chunks:
        return parse_socketcan_buffer(b"", np.empty(0, np.int64), np.empty(0))
    ts = np.fromiter((p[0] for p in pairs), dtype=np.float64, count=len(pairs))
    lengths = np.fromiter(map(len, chunks), dtype=np.int64, count=len(chunks))
    return parse_socketcan_buffer(b"".join(chunks), np.cumsum(lengths), ts)


def parse_socketcan_buffer(buf: bytes | bytearray, ends: np.ndarray, times: np.ndarray) -> Frames:
    """:func:`parse_socketcan` of payloads given as one buffer (the payloads back to back), the
    end offset of each payload in it and each payload's time [s]: the form a reader collects
    without a Python object per message (``buf`` is not modified)."""
    ends = np.asarray(ends, dtype=np.int64)
    ts = np.asarray(times, dtype=np.float64)
    problems = {"truncated_bytes": 0, "bad_length": 0, "bad_id": 0}
    if ends.size == 0:
        f = Frames.empty()
        f.problems = problems
        return f
    starts = np.r_[0, ends[:-1]]
    total = int(ends[-1])
    pad = CANFD_MTU + (-(total + CANFD_MTU)) % 8   # room for a last record's data; whole words
    padded = np.zeros(total + pad, dtype=np.uint8)
    padded[:total] = np.frombuffer(buf, dtype=np.uint8, count=total)
    buf = padded
    rec = _uniform_records(buf, ends)
    if rec is None:
        rec = _walk_records(buf, starts, ends)
    rec_off, rec_fd, rec_payload, truncated = rec
    problems["truncated_bytes"] = int(truncated)

    # header fields of all records at once
    raw_id = (buf[rec_off].astype(np.uint32) | (buf[rec_off + 1].astype(np.uint32) << 8)
              | (buf[rec_off + 2].astype(np.uint32) << 16) | (buf[rec_off + 3].astype(np.uint32) << 24))
    length = buf[rec_off + 4].astype(np.int64)
    is_extended = (raw_id & CAN_EFF_FLAG) != 0
    is_remote = (raw_id & CAN_RTR_FLAG) != 0
    is_error = (raw_id & CAN_ERR_FLAG) != 0
    can_id = np.where(is_extended | is_error, raw_id & CAN_EFF_MASK, raw_id & CAN_SFF_MASK)
    bad_id = ~is_extended & ~is_error & ((raw_id & CAN_EFF_MASK) > CAN_SFF_MASK)
    bad_len = np.where(rec_fd, length > CANFD_MAX_DLEN, length > CAN_MAX_DLEN)
    problems["bad_length"] = int(bad_len.sum())
    problems["bad_id"] = int((bad_id & ~bad_len).sum())
    keep = ~(bad_len | bad_id)
    rec_off, rec_fd, rec_payload = rec_off[keep], rec_fd[keep], rec_payload[keep]
    length, can_id = length[keep], can_id[keep]
    is_extended, is_remote, is_error = is_extended[keep], is_remote[keep], is_error[keep]

    data = _gather_data(buf, rec_off, rec_fd, np.where(is_remote, 0, length))
    t = ts[rec_payload]
    return Frames(t, can_id, is_extended, rec_fd, is_error, is_remote, length, data, problems)


def to_socketcan(frames: Frames) -> list[tuple[float, bytes]]:
    """Frames -> socketcan payloads, one per distinct ``t`` (ascending), records in frame order.

    Classic frames become 16-byte ``can_frame`` records, FD frames 72-byte ``canfd_frame``
    records with CANFD_FDF set, so :func:`parse_socketcan` reads them back unambiguously."""
    n = len(frames)
    if n == 0:
        return []
    raw_id = frames.can_id.astype(np.uint32) & np.uint32(CAN_EFF_MASK)
    raw_id = raw_id | np.where(frames.is_extended, CAN_EFF_FLAG, 0).astype(np.uint32)
    raw_id = raw_id | np.where(frames.is_remote, CAN_RTR_FLAG, 0).astype(np.uint32)
    raw_id = raw_id | np.where(frames.is_error, CAN_ERR_FLAG, 0).astype(np.uint32)
    rec = np.zeros((n, CANFD_MTU), np.uint8)
    rec[:, 0:4] = raw_id.astype("<u4").view(np.uint8).reshape(n, 4)
    rec[:, 4] = frames.dlc
    rec[:, 8:] = frames.data
    is_fd = frames.is_fd | (frames.dlc > CAN_MAX_DLEN)
    rec[:, 5] = np.where(is_fd, CANFD_FDF, 0)
    mtu = np.where(is_fd, CANFD_MTU, CAN_MTU)
    order = np.argsort(frames.t, kind="stable")
    rec, mtu, t = rec[order], mtu[order], frames.t[order]
    flat = rec[np.arange(CANFD_MTU)[None, :] < mtu[:, None]].tobytes()
    ends = np.cumsum(mtu)
    group_start = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
    group_end = np.r_[group_start[1:], n]
    byte_start = np.r_[0, ends][group_start]
    byte_end = ends[group_end - 1]
    return [(float(t[a]), flat[b0:b1])
            for a, b0, b1 in zip(group_start, byte_start, byte_end)]
