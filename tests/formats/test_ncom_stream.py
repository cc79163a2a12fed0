"""NCOM decoded in blocks (formats.ncom.NcomDecoder) == decoded at once.

The one-hour import decodes the OxTS stream block by block; framing (packets and garbage runs
across a block boundary, the batch-A-only rule that looks at the byte after a packet), the GPS
minute counted from channel 0 through the millisecond wraps, and every counter must come out as
if the whole stream had been decoded in one piece."""

from __future__ import annotations

import struct

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evade.formats import ncom

MINUTE = 23_940_000  # minutes since the GPS epoch (about 2025)


def _packet(ms: int, nav: int = 4, channel: int = 1, status: bytes = bytes(8), acc_x: int = 0) -> bytes:
    """A packet by the published byte layout (independent of encode_ncom)."""
    p = bytearray(72)
    p[0] = 0xE7
    p[1:3] = struct.pack("<H", ms)
    p[3:6] = (acc_x & 0xFFFFFF).to_bytes(3, "little")
    p[21] = nav
    p[22] = sum(p[1:22]) & 0xFF
    p[23:31] = struct.pack("<d", 0.88)
    p[61] = sum(p[1:61]) & 0xFF
    p[62] = channel
    p[63:71] = status
    p[71] = sum(p[1:71]) & 0xFF
    return bytes(p)


def _stream(n: int, rate: float = 100.0, t0_ms: int = 55_000, ch0_every: int = 250, first_ch0: int = 30):
    """n packets at `rate` from `t0_ms` in the GPS minute MINUTE, channel 0 every `ch0_every`
    packets from `first_ch0` on; returns packets and their true GPS time [s]."""
    out, truth = [], []
    for k in range(n):
        total = t0_ms + int(round(k * 1000 / rate))
        minute, ms = divmod(total, 60000)
        is0 = k >= first_ch0 and (k - first_ch0) % ch0_every == 0
        status = struct.pack("<i", MINUTE + minute) + bytes([9, 0x80, 0x80, 0x80]) if is0 else bytes(8)
        out.append(_packet(ms, channel=0 if is0 else 1, status=status, acc_x=k))
        truth.append((MINUTE + minute) * 60 + ms / 1000)
    return out, np.array(truth)


def _decode_in_blocks(chunks, block_bytes: int, feeds: int = 1) -> ncom.NcomResult:
    dec = ncom.NcomDecoder(block_bytes=block_bytes)
    step = max(1, -(-len(chunks) // feeds))
    for a in range(0, len(chunks), step):
        dec.feed(chunks[a:a + step])
    return dec.finish()


def _assert_same(a: ncom.NcomResult, b: ncom.NcomResult) -> None:
    pd.testing.assert_frame_equal(a.table, b.table)
    assert a.counts == b.counts
    assert a.problems == b.problems
    assert sorted(a.status) == sorted(b.status)
    for ch in a.status:
        pd.testing.assert_frame_equal(a.status[ch], b.status[ch])


@pytest.mark.parametrize("block_bytes", [144, 1000, 72 * 250, 72 * 251 + 13])
def test_gps_minute_carries_across_blocks(block_bytes):
    # channel 0 only every 250 packets, minute wraps every 6000: most blocks hold neither
    pk, truth = _stream(20_000, ch0_every=2500)
    chunks = [(k * 0.01, p) for k, p in enumerate(pk)]
    res = _decode_in_blocks(chunks, block_bytes, feeds=7)
    g = res.table.gps_time_s.to_numpy()
    assert np.all(np.isnan(g[:30])) and res.problems["no_gps_minute"] == 30
    np.testing.assert_allclose(g[30:], truth[30:], rtol=0, atol=1e-6)
    assert res.problems["minute_jumps"] == 0
    np.testing.assert_array_equal(res.table.f_x.to_numpy(), np.arange(20_000) * 1e-4)
    _assert_same(res, ncom.decode_ncom(chunks))


def test_logger_gap_and_minute_jump_across_blocks():
    pk, truth = _stream(3000, ch0_every=400, first_ch0=0)
    t = np.arange(3000) * 0.01
    t[1000:] += 100.0  # the logger lost 100 s: the wraps cannot be counted across the gap
    # a channel-0 packet that contradicts the counted minute (a jump)
    wrong = struct.pack("<i", MINUTE + 7) + bytes([9, 0x80, 0x80, 0x80])
    ms = struct.unpack("<H", pk[2000][1:3])[0]
    pk[2000] = _packet(ms, channel=0, status=wrong, acc_x=2000)
    chunks = list(zip(t, pk))
    whole = ncom.decode_ncom(chunks)
    # the wrong minute disagrees with the chain, and the next right one with the wrong chain
    assert whole.problems["minute_jumps"] == 2
    g = whole.table.gps_time_s.to_numpy()
    assert np.all(np.isnan(g[1000:1200])) and np.isfinite(g[1200])
    for bb in (150, 72 * 999 + 5, 72 * 1000, 72 * 1001, 72 * 2000 + 1):
        _assert_same(_decode_in_blocks(chunks, bb, feeds=3), whole)


def _damaged_blob(rng: np.random.Generator, n: int = 300) -> bytes:
    pk, _ = _stream(n, ch0_every=40, first_ch0=5)
    tail = pk[0][:40]  # a packet cut by the end of the data
    pk = [bytearray(p) for p in pk]
    # the last packet stays whole; the first two damaged ones are a cut packet and inserted
    # garbage, so that every stream has both (a draw of byte flips only has no garbage bytes)
    for i, k in enumerate(rng.choice(n - 1, 12, replace=False)):
        kind = (2, 3)[i] if i < 2 else rng.integers(4)
        if kind == 0:
            pk[k][30] ^= 0x10  # batch A corrupted: the packet is garbage
        elif kind == 1:
            pk[k][66] ^= 0x01  # status channel only: batch A kept
        elif kind == 2:
            pk[k] = pk[k][: rng.integers(1, 72)]  # a packet cut short
        else:
            pk[k] = bytearray(rng.integers(0, 256, rng.integers(1, 200), dtype=np.uint8).tobytes()) + pk[k]
    return b"".join(bytes(p) for p in pk) + tail


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), block=st.integers(144, 5000), feeds=st.integers(1, 9),
       n_cuts=st.integers(0, 200))
def test_damaged_stream_in_blocks_equals_at_once(seed, block, feeds, n_cuts):
    rng = np.random.default_rng(seed)
    blob = _damaged_blob(rng)
    cuts = np.sort(rng.choice(np.arange(1, len(blob)), n_cuts, replace=False))
    pieces = [blob[a:b] for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(blob)])]
    chunks = [(float(i) * 0.01, p) for i, p in enumerate(pieces)]
    whole = ncom.decode_ncom(chunks)
    assert whole.problems["garbage_bytes"] > 0 and whole.problems["truncated_bytes"] == 40
    _assert_same(_decode_in_blocks(chunks, block, feeds), whole)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), max_size=8), st.integers(144, 400))
def test_random_bytes_in_blocks_equal_at_once(chunks, block):
    chunks = [(float(i), c) for i, c in enumerate(chunks)]
    _assert_same(_decode_in_blocks(chunks, block, feeds=len(chunks) or 1), ncom.decode_ncom(chunks))


def test_feed_buffer_is_the_columnar_feed():
    pk, _ = _stream(500)
    blob = b"".join(pk)
    ends = np.arange(1, 501) * 72
    dec = ncom.NcomDecoder(block_bytes=1000)
    dec.feed_buffer(np.frombuffer(blob, np.uint8), ends, np.arange(500) * 0.01)
    _assert_same(dec.finish(), ncom.decode_ncom([(k * 0.01, p) for k, p in enumerate(pk)]))
