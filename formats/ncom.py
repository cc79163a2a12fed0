"""OxTS NCOM (the RT3003 reference): 72-byte packets <-> the canonical ``reference`` table.

Byte layout, scale factors and the decoding rules follow OxTS' published decoder
(OxfordTechnicalSolutions/NCOMdecoder, ``nav/NComRxC.c``: enum ``PacketIndexes``, the unit
``#define``s, ``PktStatus``, ``UpdateNav`` and ``DecodeExtra0``) and the NCOM manual::

    byte  field                         type    unit / scale             NComRxC.c
    0     sync 0xE7                     u8                               NCOM_SYNC, PI_SYNC
    1     time in the GPS minute        u16     1 ms                     PI_TIME, TIME2SEC
    3     acceleration x (y @6, z @9)   i24     1e-4 m/s^2               PI_ACCEL_X, ACC2MPS2
    12    angular rate x (y @15, z @18) i24     1e-5 rad/s               PI_ANG_RATE_X, RATE2RPS
    21    navigation status             u8                               PI_INS_NAV_MODE
    22    checksum 1 = sum(bytes 1..21)  mod 256                         PI_CHECKSUM_1, PCSR_CHECKSUM_1_*
    23    latitude                      f64     rad                      PI_POS_LAT
    31    longitude                     f64     rad                      PI_POS_LON
    39    altitude                      f32     m                        PI_POS_ALT
    43    velocity north (east @46, down @49)  i24  1e-4 m/s             PI_VEL_N, VEL2MPS
    52    heading (pitch @55, roll @58) i24     1e-6 rad                 PI_ORIEN_H, ANG2RAD
    61    checksum 2 = sum(bytes 1..60)  mod 256                         PI_CHECKSUM_2
    62    status channel number         u8                               PI_CHANNEL_INDEX
    63    status channel, 8 bytes                                        PI_CHANNEL_STATUS
    71    checksum 3 = sum(bytes 1..70)  mod 256                         PI_CHECKSUM_3, PktStatus

The NCOM manual groups the bytes after the sync into three batches, each closed by its checksum:
batch A (bytes 1..21: time, accelerations, angular rates, navigation status; checksum 1), batch B
(bytes 23..60: position, velocity, orientation; checksum 2) and batch S (bytes 62..70: the status
channel; checksum 3). A packet whose batch S fails (checksum 3) keeps batches A and B; one whose
batch B fails (checksum 2, checksum 1 good) keeps batch A with the navigation fields NaN; both are
accepted only when the next packet (or the end of the data) follows exactly 72 bytes later, and
are counted (``batch_s_discarded``, ``batch_b_discarded``). A failing checksum 1 drops the packet.

All multi-byte fields are little-endian; an i24 of -8388608 (``INV_INT_24``) means "invalid".
Checksum k is the 8-bit sum of every byte after the sync up to the byte before it (the
``PacketChecksumRanges`` of NComRxC.c are the incremental ranges [1,22), [22,61), [61,71) of one
running sum, so checksum 2 covers bytes 1..60 including checksum 1).

Navigation status (``UpdateNav``): 1 raw IMU (accelerations and rates only, no time), 2 initialising
(time and approximate navigation), 3 locking, 4 locked (real-time), 10 status only, 20-22 trigger
packets (batch A at an input-trigger time, not part of the regular stream); anything else carries
no data. Time: the packet holds the milliseconds in the GPS minute; the minute itself (minutes since
the GPS epoch 1980-01-06) is status channel 0, bytes 63..66 (``DecodeExtra0``: i32, accepted when
the navigation status is >= 2). Between channel-0 packets the minute advances when the milliseconds
wrap (``UpdateNav``: ms < 2000 after > 2000), so GPS time = minute * 60 + ms / 1000 at any packet
rate. Packets before the first channel 0 get NaN GPS time, never a guessed one.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np
import pandas as pd

from evade.formats.heap import return_free_memory
from evade.schema import TABLES

PACKET_LENGTH = 72  # NOUTPUT_PACKET_LENGTH
SYNC = 0xE7  # NCOM_SYNC

# Packet indexes (NComRxC.c, enum PacketIndexes)
PI_TIME = 1
PI_ACCEL_X, PI_ACCEL_Y, PI_ACCEL_Z = 3, 6, 9
PI_ANG_RATE_X, PI_ANG_RATE_Y, PI_ANG_RATE_Z = 12, 15, 18
PI_INS_NAV_MODE = 21
PI_CHECKSUM_1 = 22
PI_POS_LAT, PI_POS_LON, PI_POS_ALT = 23, 31, 39
PI_VEL_N, PI_VEL_E, PI_VEL_D = 43, 46, 49
PI_ORIEN_H, PI_ORIEN_P, PI_ORIEN_R = 52, 55, 58
PI_CHECKSUM_2 = 61
PI_CHANNEL_INDEX = 62
PI_CHANNEL_STATUS = 63
PI_CHECKSUM_3 = 71

# Scale factors (NComRxC.c #defines), SI units
TIME2SEC = 1e-3  # 1 ms
ACC2MPS2 = 1e-4  # 0.1 mm/s^2
RATE2RPS = 1e-5  # 0.01 mrad/s
VEL2MPS = 1e-4  # 0.1 mm/s
ANG2RAD = 1e-6  # 0.001 mrad
POSA2M = 1e-3  # status channel 3: position accuracy, 1 mm
VELA2MPS = 1e-3  # status channel 4: velocity accuracy, 1 mm/s
ANGA2RAD = 1e-5  # status channel 5: orientation accuracy, 0.01 mrad
TIMECYCLE_MS = 60000  # one GPS minute in ms (TIMECYCLE)
NCOM_COUNT_TOO_OLD = 150  # status channels 3-5: byte 6 is the age; >= 150 means invalid
INV_INT_24 = -8388608
POS_INT_24 = 8388607

# Navigation status values (NComRxC.h, NAVIGATION_STATUS_*)
NAV_RAWIMU, NAV_INIT, NAV_LOCKING, NAV_LOCKED = 1, 2, 3, 4
NAV_STATUSONLY = 10
NAV_TRIGGERS = (20, 21, 22)
REGULAR_NAV = (NAV_RAWIMU, NAV_INIT, NAV_LOCKING, NAV_LOCKED)
# statuses whose status channel UpdateNav decodes (everything else returns before DecodeStatusMsg)
STATUS_DECODED_NAV = REGULAR_NAV + (NAV_STATUSONLY,) + NAV_TRIGGERS

# Beyond this logger-time gap between two timed packets the minute wraps can no longer be
# counted (the RT sends continuously; a gap of a minute would hide a wrap): wait for channel 0.
MAX_WRAP_GAP_S = 30.0

REFERENCE_COLUMNS = list(TABLES["reference"]) + ["gps_time_s"]


# NCOM problem counters as a user reads them (the batches as the NCOM manual names them)
NCOM_PROBLEMS = {
    "bad_checksum": "packets dropped (checksum 1 of batch A failed, or no packet boundary)",
    "batch_b_discarded": "packets with a damaged batch B (navigation, checksum 2): batch A kept (time, "
                         "accelerations, angular rates), position/velocity/orientation NaN",
    "batch_s_discarded": "packets with a damaged batch S (status channel, checksum 3): status channel ignored, "
                         "batches A and B kept",
    "resyncs": "resyncs (runs of bytes outside packets)",
    "garbage_bytes": "bytes outside packets skipped",
    "truncated_bytes": "bytes of a packet cut by the end of the data",
    "no_gps_minute": "rows without a GPS minute (before the first status channel 0, or after a logger gap): "
                     "gps_time_s NaN",
    "minute_jumps": "GPS minutes of status channel 0 that contradict the minute counted from the previous one",
    "no_data_packets": "packets whose navigation status carries no data skipped",
}




def problem_text(key: str) -> str:
    """What an NcomResult.problems counter means, as a warning says it."""
    return NCOM_PROBLEMS.get(key, key.replace("_", " "))


@dataclasses.dataclass
class NcomResult:
    table: pd.DataFrame  # canonical `reference` + gps_time_s, one row per regular packet
    counts: dict[str, int]
    problems: dict[str, int]
    # decoded status channels: 0 (gps_minute, num_sats, pos/vel/att mode), 3 (position
    # accuracy), 4 (velocity accuracy), 5 (orientation accuracy); each with t and gps_time_s
    status: dict[int, pd.DataFrame]


# ---------------------------------------------------------------------------------------------
# byte-level helpers (vectorised over packets: `pk` is an (N, 72) uint8 array)


def _u16(pk: np.ndarray, i: int) -> np.ndarray:
    return pk[:, i].astype(np.int64) | (pk[:, i + 1].astype(np.int64) << 8)


def _i32(pk: np.ndarray, i: int) -> np.ndarray:
    return np.ascontiguousarray(pk[:, i:i + 4]).view("<i4")[:, 0].astype(np.int64)


def _i24(pk: np.ndarray, i: int) -> np.ndarray:
    """Little-endian two's-complement 24-bit integers (cast_3_byte_to_int32)."""
    v = (pk[:, i].astype(np.int64) | (pk[:, i + 1].astype(np.int64) << 8)
         | (pk[:, i + 2].astype(np.int64) << 16))
    return v - ((v & 0x800000) << 1)


def _scaled_i24(pk: np.ndarray, i: int, scale: float) -> np.ndarray:
    """An i24 field in SI units, NaN where it holds the invalid marker INV_INT_24."""
    v = _i24(pk, i)
    out = v * scale
    out[v == INV_INT_24] = np.nan
    return out


def _member(byte_values: np.ndarray, values: tuple[int, ...]) -> np.ndarray:
    """byte_values (0..255) in `values`, by table lookup."""
    table = np.zeros(256, dtype=bool)
    table[list(values)] = True
    return table[byte_values]


def _f64(pk: np.ndarray, i: int) -> np.ndarray:
    return np.ascontiguousarray(pk[:, i:i + 8]).view("<f8")[:, 0].copy()


def _f32(pk: np.ndarray, i: int) -> np.ndarray:
    return np.ascontiguousarray(pk[:, i:i + 4]).view("<f4")[:, 0].astype(np.float64)


def packet_checksum(packet: np.ndarray | bytes, stop: int) -> int:
    """8-bit sum of bytes 1 .. stop-1 (checksum 1: stop=22, 2: stop=61, 3: stop=71)."""
    b = np.frombuffer(bytes(packet), dtype=np.uint8) if isinstance(packet, (bytes, bytearray)) else packet
    return int(np.sum(b[1:stop], dtype=np.int64) & 0xFF)


# ---------------------------------------------------------------------------------------------
# framing


def _checksums_ok(buf: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """For packet starts `pos`: bit 0/1/2 set when checksum 1/2/3 holds (PktStatus: 8-bit sum of
    the bytes after the sync up to the byte before the checksum). The sums are differences of one
    running 8-bit sum over the buffer (uint8 arithmetic wraps modulo 256)."""
    out = np.zeros(pos.size, dtype=np.uint8)
    if pos.size == 0:
        return out
    run = np.cumsum(buf[: int(pos[-1]) + PACKET_LENGTH], dtype=np.uint8)  # run[i] = sum(buf[:i+1])
    base = run[pos]  # the sum up to and including the sync byte
    for bit, stop in ((1, PI_CHECKSUM_1), (2, PI_CHECKSUM_2), (4, PI_CHECKSUM_3)):
        ok = (run[pos + stop - 1] - base) == buf[pos + stop]
        out |= np.where(ok, np.uint8(bit), np.uint8(0))
    return out


def looks_like_ncom(head: bytes) -> bool:
    """Whether ``head`` (the first bytes of a file) is an NCOM stream: three sync bytes one packet
    length apart whose batch A checksums hold (a chance byte passes one such test with probability
    1/256), or, in a head shorter than three packets, one packet with all three checksums."""
    buf = np.frombuffer(head, dtype=np.uint8)
    cand = np.flatnonzero(buf == SYNC)
    cand = cand[cand + PACKET_LENGTH <= buf.size]
    if cand.size == 0:
        return False
    ok = _checksums_ok(buf, cand)
    if buf.size < 3 * PACKET_LENGTH:
        return bool(np.any(ok == 7))
    good = cand[(ok & 1) == 1]
    return bool(np.any(np.isin(good + PACKET_LENGTH, good) & np.isin(good + 2 * PACKET_LENGTH, good)))


def _select_packets(cand: np.ndarray, n_bytes: int) -> np.ndarray:
    """Greedy in-order choice of non-overlapping packet starts among candidate positions
    (the PktStatus/RemoveFromBuffer loop of NComRxC.c: a packet consumes 72 bytes, anything else
    is skipped one byte at a time). Returns indexes into `cand`."""
    fits = cand + PACKET_LENGTH <= n_bytes
    if fits.all() and (np.diff(cand) >= PACKET_LENGTH).all():
        return np.arange(cand.size, dtype=np.int64)  # no two candidates overlap: all of them
    out = []
    next_free = 0
    for j, p in enumerate(cand.tolist()):  # overlaps only around damaged bytes
        if p >= next_free and p + PACKET_LENGTH <= n_bytes:
            out.append(j)
            next_free = p + PACKET_LENGTH
    return np.asarray(out, dtype=np.int64)


def packet_starts(buf: np.ndarray | bytes) -> np.ndarray:
    """Byte offsets of the packets in an NCOM stream as the decoder frames them: sync bytes whose
    batch A checksum holds, chosen greedily in order without overlap (what lies between is
    skipped). ``evade pack`` cuts a bare NCOM file into its packets with it."""
    buf = np.frombuffer(buf, np.uint8) if isinstance(buf, (bytes, bytearray, memoryview)) else buf
    cand = np.flatnonzero(buf[: max(buf.size - PACKET_LENGTH + 1, 0)] == SYNC)
    cand = cand[(_checksums_ok(buf, cand) & 1) == 1]
    return cand[_select_packets(cand, buf.size)].astype(np.int64)


def _concat_chunks(chunks: Iterable[tuple[float, bytes]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All chunk bytes as one stream, with the end offset and logger time of each chunk."""
    chunks = chunks if isinstance(chunks, list) else list(chunks)
    m = len(chunks)
    times = np.fromiter((c[0] for c in chunks), dtype=np.float64, count=m)
    datas = [c[1] for c in chunks]
    ends = np.cumsum(np.fromiter(map(len, datas), dtype=np.int64, count=m))
    buf = np.frombuffer(b"".join(datas), dtype=np.uint8)
    return buf, ends, times


# ---------------------------------------------------------------------------------------------
# time


def gps_minutes(nav: np.ndarray, ms: np.ndarray, timed: np.ndarray, anchor_minute: np.ndarray,
                t_log: np.ndarray) -> tuple[np.ndarray, int]:
    """GPS minute of every packet (NaN where unknown), from the status-channel-0 anchors and the
    millisecond wraps in between (UpdateNav, DecodeExtra0).

    nav, ms, t_log: per packet; timed: packets whose ms field is a time (regular, status >= 2);
    anchor_minute: minute from channel 0 where present, else NaN. Returns (minute, jumps) where
    jumps counts channel-0 minutes that disagree with the minute counted from the previous one.
    """
    minute, jumps, _ = _minute_chain(ms, timed, anchor_minute, t_log, MinuteCarry())
    return minute, jumps


@dataclasses.dataclass(frozen=True)
class MinuteCarry:
    """The GPS-minute chain at the end of the packets decoded so far (what the next block of a
    stream needs): the chain's minute at the last packet (NaN: no channel-0 minute yet, or the
    chain broke at a logger gap), and the ms field and logger time of the last timed packet
    (for the wrap and gap tests against the block's first timed packet)."""

    minute: float = np.nan
    prev_ms: int | None = None
    prev_t_log: float = np.nan


def _minute_chain(ms: np.ndarray, timed: np.ndarray, anchor_minute: np.ndarray, t_log: np.ndarray,
                  carry: MinuteCarry) -> tuple[np.ndarray, int, MinuteCarry]:
    """:func:`gps_minutes` of one block of a stream that continues ``carry``; returns the
    minutes, the jumps and the carry for the next block. The carry acts as an event just before
    the block's first packet: the minute of the chain there."""
    n = ms.size
    if n == 0:
        return np.full(0, np.nan), 0, carry
    tidx = np.flatnonzero(timed)
    wrap = np.zeros(n, dtype=np.int64)
    brk = np.zeros(n, dtype=bool)
    if tidx.size:
        if carry.prev_ms is not None:
            cur = tidx
            prev_ms = np.concatenate([[carry.prev_ms], ms[tidx[:-1]]])
            prev_t = np.concatenate([[carry.prev_t_log], t_log[tidx[:-1]]])
        else:
            cur = tidx[1:]
            prev_ms, prev_t = ms[tidx[:-1]], t_log[tidx[:-1]]
        wrap[cur] = (ms[cur] < 2000) & (prev_ms > 2000)  # "Check if seconds have wrapped"
        brk[cur] = (t_log[cur] - prev_t) > MAX_WRAP_GAP_S
    w = np.cumsum(wrap)  # wraps up to and including each packet (since the block's start)
    is_anchor = np.isfinite(anchor_minute)
    # events that set the chain: anchors (known minute) and breaks (unknown)
    ev = is_anchor | brk
    ev_val = np.where(is_anchor, anchor_minute, np.nan)
    last = np.maximum.accumulate(np.where(ev, np.arange(n), -1))
    have = last >= 0
    idx = np.where(have, last, 0)
    # before the block's first event: the carried chain (NaN when there is none)
    minute = np.where(have, ev_val[idx] + (w - w[idx]), carry.minute + w)
    # consistency: an anchor that follows a known chain should confirm it
    a = np.flatnonzero(is_anchor)
    prev_ev = np.concatenate([[-1], last[:-1]])[a]  # chain state just before the anchor
    pe = np.maximum(prev_ev, 0)
    pred = np.where(prev_ev >= 0, ev_val[pe] + (w[a] - w[pe]), carry.minute + w[a])
    jumps = int(np.sum(np.isfinite(pred) & (pred != anchor_minute[a])))
    if tidx.size:
        carry = MinuteCarry(float(minute[-1]), int(ms[tidx[-1]]), float(t_log[tidx[-1]]))
    else:
        carry = MinuteCarry(float(minute[-1]), carry.prev_ms, carry.prev_t_log)
    return minute, jumps, carry


# ---------------------------------------------------------------------------------------------
# decoder


def _gather_packets(buf: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(n, 72) uint8 packets at ``starts``, without an (n, 72) index array (8 bytes per byte of a
    one-hour drive's NCOM, about 200 MB for 360 k packets)."""
    if starts.size == 0:
        return np.zeros((0, PACKET_LENGTH), np.uint8)
    # rows of a zero-copy (len - 71, 72) window view: one contiguous 72-byte copy per packet
    return np.lib.stride_tricks.sliding_window_view(buf, PACKET_LENGTH)[starts]


def decode_ncom(chunks: Iterable[tuple[float, bytes]]) -> NcomResult:
    """Decode NCOM chunks ``(t_log_s, bytes)`` (any split, any packet rate) into the reference table.

    Never raises on damaged bytes: they are skipped and counted in ``problems``. The stream is
    decoded in blocks by :class:`NcomDecoder` (memory bounded by the block, not the drive)."""
    dec = NcomDecoder()
    dec.feed(chunks)
    return dec.finish()


# problems in the order decode_ncom has always reported them
_PROBLEM_KEYS = ("bad_checksum", "resyncs", "garbage_bytes", "truncated_bytes", "batch_s_discarded",
                 "batch_b_discarded", "no_gps_minute", "minute_jumps", "no_data_packets")


class NcomDecoder:
    """Streaming :func:`decode_ncom`: :meth:`feed` the chunks in stream order, split anywhere
    (across packets, inside a packet, inside garbage), then :meth:`finish`; the result equals
    ``decode_ncom`` of all chunks at once.

    Each block is framed up to the last candidate packet whose following byte has arrived (the
    batch-A-only rule looks at it); the unframed tail, the GPS-minute chain (:class:`MinuteCarry`)
    and an unfinished run of skipped bytes carry over to the next block. ``block_bytes`` bounds
    the bytes decoded at once (the columns of one block are a few times its size)."""

    def __init__(self, block_bytes: int = PACKET_LENGTH * 32768) -> None:
        self.block_bytes = max(int(block_bytes), 2 * PACKET_LENGTH)
        self._pend = np.empty(0, np.uint8)  # stream bytes from absolute offset self._base on
        self._base = 0
        self._chunk_end = np.empty(0, np.int64)  # absolute end offsets of chunks not yet consumed
        self._chunk_t = np.empty(0, np.float64)
        self._total = 0  # stream bytes fed
        self._carry = MinuteCarry()
        self._gap_len = 0  # the current run of bytes outside packets (continues into the next block)
        self._gap_sync = False  # ... and whether it starts with a sync byte
        self._problems = dict.fromkeys(_PROBLEM_KEYS, 0)
        self._nav_hist = np.zeros(256, np.int64)
        self._chan_hist = np.zeros(256, np.int64)
        self._n_packets = 0
        self._triggers = 0
        self._columns: dict[str, list[np.ndarray]] = {c: [] for c in REFERENCE_COLUMNS}
        self._status: dict[int, list[pd.DataFrame]] = {}
        self._finished = False

    def feed(self, chunks: Iterable[tuple[float, bytes]]) -> None:
        """Chunks ``(t_log_s, bytes)`` in stream order."""
        buf, ends, times = _concat_chunks(chunks)
        self.feed_buffer(buf, ends, times)

    def feed_buffer(self, buf: np.ndarray | bytes, ends: np.ndarray, times: np.ndarray) -> None:
        """Chunks given as one byte buffer, each chunk's end offset in it (cumulative) and its
        logger time [s] (the columnar form of :meth:`feed`)."""
        if self._finished:
            raise RuntimeError("NcomDecoder.feed after finish")
        buf = np.frombuffer(buf, np.uint8) if isinstance(buf, (bytes, bytearray, memoryview)) else buf
        ends = np.asarray(ends, np.int64)
        times = np.asarray(times, np.float64)
        nonempty = np.diff(np.r_[0, ends]) > 0  # an empty chunk completes no packet
        self._chunk_end = np.concatenate([self._chunk_end, ends[nonempty] + self._total])
        self._chunk_t = np.concatenate([self._chunk_t, times[nonempty]])
        self._total += int(buf.size)
        for a in range(0, buf.size, self.block_bytes):
            piece = buf[a:a + self.block_bytes]
            self._pend = np.concatenate([self._pend, piece]) if self._pend.size else np.array(piece, np.uint8)
            self._decode_block(final=False)

    def finish(self) -> NcomResult:
        """Decode what is left (a packet cut by the end of the data is truncation) -> result."""
        if not self._finished:
            self._decode_block(final=True)
            self._finished = True
            p = self._problems
            if 0 < self._gap_len < PACKET_LENGTH and self._gap_sync:
                p["truncated_bytes"] += self._gap_len  # an incomplete packet at the very end
            elif self._gap_len:
                p["garbage_bytes"] += self._gap_len
                p["resyncs"] += 1
                p["bad_checksum"] += int(self._gap_sync)
            self._gap_len = 0
        cols: dict[str, np.ndarray] = {}
        for c in REFERENCE_COLUMNS:  # one column at a time: the blocks go as the column is built
            parts = self._columns[c]
            cols[c] = parts[0] if len(parts) == 1 else np.concatenate(parts)
            self._columns[c] = [cols[c]]
            if len(parts) > 1:
                del parts
                return_free_memory(cols[c].nbytes)   # the blocks' small holes cannot hold the next column
        table = pd.DataFrame(cols, columns=REFERENCE_COLUMNS, copy=False)
        status = {ch: (parts[0] if len(parts) == 1 else pd.concat(parts, ignore_index=True))
                  for ch, parts in sorted(self._status.items())}
        counts: dict[str, int] = {"packets": int(self._n_packets), "rows": int(len(table))}
        for name, hist in (("nav_status", self._nav_hist), ("status_channel", self._chan_hist)):
            for v in np.flatnonzero(hist):
                counts[f"{name}_{int(v)}"] = int(hist[v])
        counts["trigger_packets"] = int(self._triggers)
        return NcomResult(table=table, counts=counts, problems=dict(self._problems), status=status)

    def _decode_block(self, final: bool) -> None:
        buf = self._pend
        n = buf.size
        starts, full, nav_ok, stop = self._frame_block(buf, final)
        self._account_gaps(buf, starts, stop)
        # a packet is available at the logger when its last byte has arrived
        ci = np.searchsorted(self._chunk_end, self._base + starts + PACKET_LENGTH - 1, side="right")
        t_log = self._chunk_t[np.minimum(ci, max(self._chunk_t.size - 1, 0))] if starts.size else np.empty(0)
        self._decode_packets(_gather_packets(buf, starts), full, nav_ok, t_log)
        # keep the bytes not framed yet
        self._pend = buf[stop:].copy() if stop < n else np.empty(0, np.uint8)
        self._base += stop
        keep = self._chunk_end > self._base
        self._chunk_end, self._chunk_t = self._chunk_end[keep], self._chunk_t[keep]

    def _frame_block(self, buf: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Packet starts in ``buf``, whether each one's batch S (checksum 3) and batch B
        (checksum 2) hold, and where the next block has to start. Only candidates whose following
        byte is present are judged (``final``: also those ending at the end of the data, which
        counts as a sync)."""
        n = buf.size
        last = n - PACKET_LENGTH if final else n - PACKET_LENGTH - 1  # last judged start
        if last < 0:
            return np.empty(0, np.int64), np.empty(0, bool), np.empty(0, bool), (n if final else 0)
        p = np.flatnonzero(buf[: last + 1] == SYNC)
        flags = _checksums_ok(buf, p)
        c3 = (flags & 4) != 0
        # A packet with a failing checksum 3 (batch S, the status channel) or 2 (batch B, the
        # navigation) is trusted only when the batches before hold and the next packet (or the
        # end of the data) follows exactly 72 bytes later: a corrupted status channel does not
        # cost the navigation, a corrupted navigation not the time, accelerations and rates.
        nxt = p + PACKET_LENGTH
        nxt_sync = np.zeros(p.size, bool)
        inside = nxt < n
        nxt_sync[inside] = buf[nxt[inside]] == SYNC
        nxt_sync[nxt == n] = True
        no_s = ((flags & 3) == 3) & ~c3 & nxt_sync
        # batch A alone only for packets that carry data rows (a status-only packet has nothing
        # outside its batches B and S); the navigation status byte is covered by checksum 1
        a_only = ((flags & 3) == 1) & nxt_sync & _member(buf[p + PI_INS_NAV_MODE], REGULAR_NAV)
        ok = c3 | no_s | a_only
        cand = p[ok]
        sel = _select_packets(cand, n)
        starts = cand[sel]
        full = c3[ok][sel]
        nav_ok = ~a_only[ok][sel]
        self._problems["batch_s_discarded"] += int((~full & nav_ok).sum())
        self._problems["batch_b_discarded"] += int((~nav_ok).sum())
        if final:
            stop = n
        else:  # the first position not judged yet, or the end of the last packet
            stop = max(int(starts[-1]) + PACKET_LENGTH if starts.size else 0, last + 1)
        return starts, full, nav_ok, stop

    def _account_gaps(self, buf: np.ndarray, starts: np.ndarray, stop: int) -> None:
        """Runs of bytes in [0, stop) not covered by a packet: resyncs; a run that starts with a
        sync byte is a packet that failed its checksums. The run reaching ``stop`` stays open."""
        p = self._problems
        if starts.size == 0:
            if stop:
                if self._gap_len == 0:
                    self._gap_sync = bool(buf[0] == SYNC)
                self._gap_len += int(stop)
            return
        gap_start = np.concatenate([[0], starts + PACKET_LENGTH])
        gap_end = np.concatenate([starts, [stop]])
        gap_len = gap_end - gap_start
        first = int(gap_len[0]) + self._gap_len  # the open run closes at the first packet
        if first:
            p["garbage_bytes"] += first
            p["resyncs"] += 1
            p["bad_checksum"] += int(self._gap_sync if self._gap_len else buf[0] == SYNC)
        mid_len = gap_len[1:-1]
        has = mid_len > 0
        p["garbage_bytes"] += int(mid_len.sum())
        p["resyncs"] += int(has.sum())
        p["bad_checksum"] += int((buf[gap_start[1:-1][has]] == SYNC).sum())
        self._gap_len = int(gap_len[-1])
        self._gap_sync = bool(self._gap_len and buf[gap_start[-1]] == SYNC)

    def _decode_packets(self, pk: np.ndarray, full: np.ndarray, nav_ok: np.ndarray, t_log: np.ndarray) -> None:
        """Rows of the packets ``pk``: ``full`` where batch S (checksum 3) holds (the status
        channel is decoded), ``nav_ok`` where batch B (checksum 2) holds (else the navigation
        fields are NaN and only batch A is used)."""
        n = pk.shape[0]
        nav = pk[:, PI_INS_NAV_MODE].astype(np.int64)
        ms = _u16(pk, PI_TIME)
        chan = pk[:, PI_CHANNEL_INDEX].astype(np.int64)
        status_ok = full & _member(nav, STATUS_DECODED_NAV)
        regular = _member(nav, REGULAR_NAV)
        timed = regular & (nav > NAV_RAWIMU)
        is_ch0 = status_ok & (chan == 0) & (nav >= NAV_INIT)
        anchor = np.full(n, np.nan)
        anchor[is_ch0] = _i32(pk[is_ch0], PI_CHANNEL_STATUS)
        minute, jumps, self._carry = _minute_chain(ms, timed, anchor, t_log, self._carry)
        gps_time = np.where(timed, minute * 60.0 + ms * TIME2SEC, np.nan)

        for ch, df in _decode_status(pk, status_ok, chan, t_log, gps_time).items():
            self._status.setdefault(ch, []).append(df)
        self._nav_hist += np.bincount(nav, minlength=256)
        self._chan_hist += np.bincount(chan[status_ok], minlength=256)
        self._n_packets += n
        self._triggers += int(_member(nav, NAV_TRIGGERS).sum())
        p = self._problems
        p["no_gps_minute"] += int(np.sum(timed & ~np.isfinite(minute)))
        p["minute_jumps"] += jumps
        p["no_data_packets"] += int(np.sum(~_member(nav, STATUS_DECODED_NAV)))

        r = pk[regular]
        del pk
        # position, velocity, orientation: from status 2 on, and only where batch B is intact
        navd = (nav[regular] >= NAV_INIT) & nav_ok[regular]
        cols = self._columns
        cols["t"].append(t_log[regular])
        nan = np.full(r.shape[0], np.nan)
        cols["lat"].append(np.where(navd, _f64(r, PI_POS_LAT), nan))
        cols["lon"].append(np.where(navd, _f64(r, PI_POS_LON), nan))
        cols["height"].append(np.where(navd, _f32(r, PI_POS_ALT), nan))
        cols["vel_n"].append(np.where(navd, _scaled_i24(r, PI_VEL_N, VEL2MPS), nan))
        cols["vel_e"].append(np.where(navd, _scaled_i24(r, PI_VEL_E, VEL2MPS), nan))
        cols["vel_d"].append(np.where(navd, _scaled_i24(r, PI_VEL_D, VEL2MPS), nan))
        cols["roll"].append(np.where(navd, _scaled_i24(r, PI_ORIEN_R, ANG2RAD), nan))
        cols["pitch"].append(np.where(navd, _scaled_i24(r, PI_ORIEN_P, ANG2RAD), nan))
        cols["heading"].append(np.where(navd, _scaled_i24(r, PI_ORIEN_H, ANG2RAD), nan))
        cols["f_x"].append(_scaled_i24(r, PI_ACCEL_X, ACC2MPS2))
        cols["f_y"].append(_scaled_i24(r, PI_ACCEL_Y, ACC2MPS2))
        cols["f_z"].append(_scaled_i24(r, PI_ACCEL_Z, ACC2MPS2))
        cols["w_x"].append(_scaled_i24(r, PI_ANG_RATE_X, RATE2RPS))
        cols["w_y"].append(_scaled_i24(r, PI_ANG_RATE_Y, RATE2RPS))
        cols["w_z"].append(_scaled_i24(r, PI_ANG_RATE_Z, RATE2RPS))
        cols["nav_status"].append(nav[regular].astype(np.int16))
        cols["gps_time_s"].append(gps_time[regular])


def _decode_status(pk: np.ndarray, ok: np.ndarray, chan: np.ndarray, t_log: np.ndarray,
                   gps_time: np.ndarray) -> dict[int, pd.DataFrame]:
    """Status channels 0, 3, 4, 5 (DecodeExtra0, DecodeExtra3-5) as tables."""
    out: dict[int, pd.DataFrame] = {}
    sel = ok & (chan == 0)
    if sel.any():
        s = pk[sel]
        b = PI_CHANNEL_STATUS

        def mode(i: int) -> np.ndarray:  # bit 7 set = not valid
            v = s[:, b + i].astype(np.int16)
            return np.where(v & 0x80, -1, v)

        out[0] = pd.DataFrame({"t": t_log[sel], "gps_time_s": gps_time[sel],
                               "gps_minute": _i32(s, b), "num_sats": mode(4), "pos_mode": mode(5),
                               "vel_mode": mode(6), "att_mode": mode(7)})
    for ch, scale, names in ((3, POSA2M, ("acc_n", "acc_e", "acc_d")),
                             (4, VELA2MPS, ("acc_vel_n", "acc_vel_e", "acc_vel_d")),
                             (5, ANGA2RAD, ("acc_heading", "acc_pitch", "acc_roll"))):
        sel = ok & (chan == ch)
        if not sel.any():
            continue
        s = pk[sel]
        b = PI_CHANNEL_STATUS
        valid = s[:, b + 6] < NCOM_COUNT_TOO_OLD
        d = {"t": t_log[sel], "gps_time_s": gps_time[sel], "age": s[:, b + 6].astype(np.int16)}
        for k, name in enumerate(names):
            d[name] = np.where(valid, _u16(s, b + 2 * k) * scale, np.nan)
        out[ch] = pd.DataFrame(d)
    return out


# ---------------------------------------------------------------------------------------------
# encoder (for the simulator)


def _put_i24(pk: np.ndarray, i: int, value: np.ndarray, scale: float) -> None:
    v = np.asarray(value, dtype=np.float64) / scale
    q = np.where(np.isfinite(v), np.clip(np.rint(np.nan_to_num(v)), -POS_INT_24, POS_INT_24), INV_INT_24)
    q = q.astype(np.int64) & 0xFFFFFF
    pk[:, i] = q & 0xFF
    pk[:, i + 1] = (q >> 8) & 0xFF
    pk[:, i + 2] = (q >> 16) & 0xFF


def _put_bytes(pk: np.ndarray, i: int, arr: np.ndarray) -> None:
    raw = np.ascontiguousarray(arr).view(np.uint8).reshape(arr.shape[0], -1)
    pk[:, i:i + raw.shape[1]] = raw


def _col(df: pd.DataFrame, name: str, default: float = np.nan) -> np.ndarray:
    return df[name].to_numpy(np.float64) if name in df else np.full(len(df), default)


def encode_ncom(df: pd.DataFrame, status_cycle: tuple[int, ...] = (0, 3, 4, 5)) -> list[bytes]:
    """One valid NCOM packet per row of a reference-like table.

    Needs ``gps_time_s`` (s since the GPS epoch) and the canonical reference columns (NaN is sent
    as the invalid marker); ``nav_status`` defaults to 4 (locked); optional ``num_sats`` and the
    accuracy columns of :class:`NcomResult.status` (``acc_n`` ... ``acc_roll``) fill status
    channels 0, 3, 4 and 5, which are sent in turn (``status_cycle``) so that channel 0 (the GPS
    minute) comes every ``len(status_cycle)`` packets; missing accuracies are sent as too old.
    """
    from evade.geo import wrap_angle   # here, not at the top: decoding a drive does not load numba
    n = len(df)
    pk = np.zeros((n, PACKET_LENGTH), dtype=np.uint8)
    if n == 0:
        return []
    pk[:, 0] = SYNC
    gps_ms = np.rint(df["gps_time_s"].to_numpy(np.float64) / TIME2SEC).astype(np.int64)
    minute, ms = np.divmod(gps_ms, TIMECYCLE_MS)
    pk[:, PI_TIME] = ms & 0xFF
    pk[:, PI_TIME + 1] = (ms >> 8) & 0xFF
    for col, i in (("f_x", PI_ACCEL_X), ("f_y", PI_ACCEL_Y), ("f_z", PI_ACCEL_Z)):
        _put_i24(pk, i, _col(df, col), ACC2MPS2)
    for col, i in (("w_x", PI_ANG_RATE_X), ("w_y", PI_ANG_RATE_Y), ("w_z", PI_ANG_RATE_Z)):
        _put_i24(pk, i, _col(df, col), RATE2RPS)
    nav = _col(df, "nav_status", NAV_LOCKED)
    pk[:, PI_INS_NAV_MODE] = np.nan_to_num(nav, nan=0).astype(np.uint8)
    _put_bytes(pk, PI_POS_LAT, _col(df, "lat").astype("<f8")[:, None])
    _put_bytes(pk, PI_POS_LON, _col(df, "lon").astype("<f8")[:, None])
    _put_bytes(pk, PI_POS_ALT, _col(df, "height").astype("<f4")[:, None])
    for col, i in (("vel_n", PI_VEL_N), ("vel_e", PI_VEL_E), ("vel_d", PI_VEL_D)):
        _put_i24(pk, i, _col(df, col), VEL2MPS)
    _put_i24(pk, PI_ORIEN_H, wrap_angle(_col(df, "heading")), ANG2RAD)
    _put_i24(pk, PI_ORIEN_P, _col(df, "pitch"), ANG2RAD)
    _put_i24(pk, PI_ORIEN_R, wrap_angle(_col(df, "roll")), ANG2RAD)

    chan = np.asarray(status_cycle, dtype=np.uint8)[np.arange(n) % len(status_cycle)]
    pk[:, PI_CHANNEL_INDEX] = chan
    b = PI_CHANNEL_STATUS
    s0 = chan == 0
    if s0.any():
        sub = pk[s0]
        _put_bytes(sub, b, minute[s0].astype("<i4")[:, None])
        sats = _col(df, "num_sats")[s0]
        sub[:, b + 4] = np.where(np.isfinite(sats), np.clip(np.nan_to_num(sats), 0, 127), 0x80).astype(np.uint8)
        sub[:, b + 5:b + 8] = 0x80  # position/velocity/attitude modes: not given
        pk[s0] = sub
    for ch, scale, names in ((3, POSA2M, ("acc_n", "acc_e", "acc_d")),
                             (4, VELA2MPS, ("acc_vel_n", "acc_vel_e", "acc_vel_d")),
                             (5, ANGA2RAD, ("acc_heading", "acc_pitch", "acc_roll"))):
        sel = chan == ch
        if not sel.any():
            continue
        sub = pk[sel]
        vals = np.column_stack([_col(df, nm)[sel] for nm in names])
        given = np.all(np.isfinite(vals), axis=1)
        q = np.clip(np.rint(np.nan_to_num(vals) / scale), 0, 0xFFFF).astype("<u2")
        _put_bytes(sub, b, q)
        sub[:, b + 6] = np.where(given, 0, 0xFF)  # age of the estimate (>= 150: invalid)
        pk[sel] = sub

    # checksums: 8-bit running sum of bytes after the sync (PktStatus, PacketChecksumRanges)
    cs = np.cumsum(pk[:, 1:PI_CHECKSUM_1], axis=1, dtype=np.int64)[:, -1]
    pk[:, PI_CHECKSUM_1] = cs & 0xFF
    pk[:, PI_CHECKSUM_2] = np.sum(pk[:, 1:PI_CHECKSUM_2], axis=1, dtype=np.int64) & 0xFF
    pk[:, PI_CHECKSUM_3] = np.sum(pk[:, 1:PI_CHECKSUM_3], axis=1, dtype=np.int64) & 0xFF
    flat = pk.tobytes()
    return [flat[i:i + PACKET_LENGTH] for i in range(0, len(flat), PACKET_LENGTH)]
